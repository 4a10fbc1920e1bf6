"""The recorder's cost: the telemetry worker's CPU time per cycle and the file size per minute.

Runs the demo's loop in lock-step (S1-slow by default) with recording on and publishing off,
``--repeat`` times, and prints what the worker reports at its end: the CPU time of its loop
(``cpu_s``: popping the rings, encoding, writing, compressing, idle wake-ups included) per
recorded cycle, and the MCAP file's bytes per simulated minute at 1 kHz. ``--publish`` adds
the Zenoh batches (JSON) on 127.0.0.1, whose cost is then included.

Usage: ``python benchmarks/recorder_cost.py [--seconds 20] [--repeat 3] [--scenario s2]
[--publish]``.

Targets of issue #14: <= 15 us of worker time per cycle, <= 6 MB per minute.
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
from pathlib import Path

from tdarc_hil.base.resources import config_path
from tdarc_hil.model.config import load_robot
from tdarc_hil.model.scenario import Scenario
from tdarc_hil.service.inprocess import run_in_process
from tdarc_hil.telemetry.sink import TelemetryOptions


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--scenario", default="s1-slow")
    ap.add_argument("--publish", action="store_true")
    args = ap.parse_args()
    cfg = load_robot(config_path("ccub.toml"))
    sc = Scenario.load(config_path(f"scenarios/{args.scenario}.toml"))
    cpu, size = [], []
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "run.mcap"
        for _ in range(args.repeat):
            opts = TelemetryOptions(publish=args.publish, record_path=path,
                                    listen=("tcp/127.0.0.1:17463",))
            stats = run_in_process(cfg, sc, args.seconds, telemetry=opts).telemetry
            cpu.append(stats["cpu_s"] / stats["cycles_read"] * 1e6)
            size.append(path.stat().st_size / 1e6 / (args.seconds / 60.0))
    print(f"{args.scenario}, {args.seconds:g} s, {'Zenoh and MCAP' if args.publish else 'MCAP'}:"
          f" worker CPU {statistics.median(cpu):.1f} us per cycle"
          f" ({min(cpu):.1f}-{max(cpu):.1f}), {statistics.median(size):.2f} MB per minute"
          f" ({min(size):.2f}-{max(size):.2f}) over {args.repeat} runs")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
