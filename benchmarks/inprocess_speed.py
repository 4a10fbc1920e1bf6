"""In-process speed: ``tdarc-hil demo`` and ``tdarc-hil compare`` as a user runs them.

Each command runs ``--repeat`` times as a fresh process (imports included, as a user sees
it); printed per command: the wall time of every run, its median and spread, the simulated
seconds per wall second, the CPU time of the run (user + system of the child processes,
the telemetry worker and compare's per-law processes included) and the host's load average
and steal time over the runs, because the machine these figures come from is shared.
A second figure per command, ``loop``, is the in-process lock-step loop alone
(:func:`tdarc_hil.service.inprocess.run_in_process`, no plots, no recording): its wall time and the
CPU time of its one thread per simulated cycle. Where the demo's wall time goes, phase by
phase: ``benchmarks/demo_phases.py``.

Usage::

    python benchmarks/inprocess_speed.py [--repeat 3] [--seconds 30] [--json]

Targets of issue #14: the demo's 30 s (S1-slow, recording on) in <= 4 s wall; ``compare``
of the three laws over 30 s in <= 10 s.
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any


def _steal_ticks() -> int:
    with open("/proc/stat") as f:
        fields = f.readline().split()
    return int(fields[8]) if len(fields) > 8 else 0


def _children_cpu_s() -> float:
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def _run(argv: list[str]) -> tuple[float, float]:
    """Wall and CPU seconds of one run of ``tdarc-hil argv``."""
    cpu0 = _children_cpu_s()
    t0 = time.perf_counter()
    subprocess.run([sys.executable, "-m", "tdarc_hil", "--log-level", "WARNING", *argv],
                   check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    return time.perf_counter() - t0, _children_cpu_s() - cpu0


def _loop(seconds: float) -> tuple[float, float]:
    """Wall seconds and thread CPU microseconds per cycle of the bare lock-step loop."""
    from tdarc_hil.base.resources import config_path
    from tdarc_hil.model.config import load_robot
    from tdarc_hil.model.scenario import Scenario
    from tdarc_hil.service.inprocess import run_in_process

    cfg = load_robot(config_path("ccub.toml"))
    sc = Scenario.load(config_path("scenarios/s1-slow.toml"))
    cpu0 = time.thread_time()
    run = run_in_process(cfg, sc, seconds)
    cpu = time.thread_time() - cpu0
    return run.wall_s, cpu / run.daemon.cycle * 1e6


def _repeat(measure: Callable[[], tuple[float, float]], times: int,
            load: list[float]) -> tuple[list[float], list[float]]:
    """``times`` runs of ``measure``: its two figures as two lists; the load after each
    run appended to ``load``."""
    firsts, seconds = [], []
    for _ in range(times):
        a, b = measure()
        firsts.append(a)
        seconds.append(b)
        load.append(os.getloadavg()[0])
    return firsts, seconds


def _summary(values: list[float]) -> dict[str, float]:
    return {"median": statistics.median(values), "min": min(values), "max": max(values)}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--seconds", type=float, default=30.0)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    secs = args.seconds
    out: dict[str, Any] = {"seconds": secs, "repeat": args.repeat, "cpus": os.cpu_count(),
                           "python": sys.version.split()[0]}
    steal0, t0 = _steal_ticks(), time.monotonic()
    load = [os.getloadavg()[0]]
    with tempfile.TemporaryDirectory() as tmp:
        commands = {
            "demo": ["demo", "--seconds", f"{secs:g}", "--out", str(Path(tmp) / "demo")],
            "compare": ["compare", "--scenario", "s1-slow", "--seconds", f"{secs:g}",
                        "--json"],
        }
        for name, argv in commands.items():
            walls, cpus = _repeat(functools.partial(_run, argv), args.repeat, load)
            out[name] = {"wall_s": walls, "wall": _summary(walls),
                         "realtime_factor": secs / statistics.median(walls),
                         "cpu_s": _summary(cpus)}
    walls, per_cycle = _repeat(lambda: _loop(secs), args.repeat, load)
    out["loop"] = {"wall": _summary(walls), "realtime_factor": secs / statistics.median(walls),
                   "cpu_us_per_cycle": _summary(per_cycle)}
    ticks = os.sysconf("SC_CLK_TCK")
    out["host"] = {"load_1min": _summary(load),
                   "steal_s_per_s": (_steal_ticks() - steal0) / ticks
                   / max(time.monotonic() - t0, 1e-9)}
    if args.json:
        print(json.dumps(out, indent=1))
        return 0
    for name in ("demo", "compare"):
        r = out[name]
        print(f"{name:8s} {secs:g} s simulated: wall median {r['wall']['median']:.1f} s"
              f" (min {r['wall']['min']:.1f}, max {r['wall']['max']:.1f}),"
              f" {r['realtime_factor']:.1f}x real time; CPU median {r['cpu_s']['median']:.1f} s")
    r = out["loop"]
    print(f"loop     {secs:g} s simulated: wall median {r['wall']['median']:.1f} s,"
          f" {r['realtime_factor']:.1f}x real time; thread CPU"
          f" {r['cpu_us_per_cycle']['median']:.0f} us per cycle"
          f" ({r['cpu_us_per_cycle']['min']:.0f}-{r['cpu_us_per_cycle']['max']:.0f})")
    h = out["host"]
    print(f"host: load average {h['load_1min']['min']:.1f}-{h['load_1min']['max']:.1f} on"
          f" {out['cpus']} CPUs, steal {100 * h['steal_s_per_s']:.1f} % of a CPU")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
