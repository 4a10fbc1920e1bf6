"""The loop's side of telemetry, alone: CPU time of one ``TelemetrySink.on_cycle`` call.

A started sink (its worker recording to a temporary file, no Zenoh) is handed ``--calls``
samples in a row, laid out as the daemon lays them out (one block, :data:`CycleSample.block`),
``--repeat`` times with a pause between for the worker to drain; the figure is the process's
CPU time per call (``time.process_time``), the sample's construction included (about 0.7 us of
it). ``tdarc-hil bench --interface echo`` gives the same call's wall-clock percentiles inside
the real-time loop (``sink_cost`` in its log, at INFO).

Usage: ``python benchmarks/sink_cost.py [--calls 20000] [--repeat 5]``.
"""

from __future__ import annotations

import argparse
import json
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np

from tdarc_hil.base.resources import config_path
from tdarc_hil.loop.daemon import SAMPLE_ARRAYS, CycleSample, DaemonState
from tdarc_hil.model.config import load_robot
from tdarc_hil.model.scenario import Scenario
from tdarc_hil.telemetry.sink import TelemetryOptions, TelemetrySink


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--calls", type=int, default=20_000)
    ap.add_argument("--repeat", type=int, default=5)
    args = ap.parse_args()
    cfg = load_robot(config_path("ccub.toml"))
    sc = Scenario.load(config_path("scenarios/s1-slow.toml"))
    n, legs = len(cfg.joints), len(cfg.legs)
    block = np.zeros((len(SAMPLE_ARRAYS) - 1) * n + 6 * legs)
    arrays = [block[i * n:(i + 1) * n] for i in range(len(SAMPLE_ARRAYS) - 1)]
    gains = block[(len(SAMPLE_ARRAYS) - 1) * n:].reshape(legs, 6)
    us: list[float] = []
    with tempfile.TemporaryDirectory(prefix="tdarc-sink-cost-") as tmp:
        opts = TelemetryOptions(publish=False, record_path=Path(tmp) / "run.mcap",
                                ring_cycles=1 << 16)
        with TelemetrySink.start(cfg, sc, opts, lockstep=True) as sink:
            k = 0
            for _ in range(args.repeat):
                t0 = time.process_time()
                for _ in range(args.calls):
                    sink.on_cycle(CycleSample(
                        cycle=k, t_ns=k * 1_000_000, state=DaemonState.RUNNING, q=arrays[0],
                        q_d=arrays[1], dq=arrays[2], dq_d=arrays[3], tau=arrays[4],
                        gains=gains, lateness_ns=1, compute_ns=2, end_to_end_ns=3,
                        block=block))
                    k += 1
                us.append((time.process_time() - t0) / args.calls * 1e6)
                time.sleep(0.3)  # the worker drains the ring
            dropped = sink.dropped
    print(json.dumps({"calls": args.calls, "cpu_us_per_call": [round(u, 3) for u in us],
                      "median_us": round(statistics.median(us), 3),
                      "cycles_dropped": dropped}))


if __name__ == "__main__":
    main()
