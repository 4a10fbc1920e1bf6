"""Where ``tdarc-hil demo``'s wall time goes, phase by phase, as a user runs it.

Each run is a fresh ``python -m tdarc_hil demo`` process (S1-slow, recording on, the plots)
in which a few of the command's own functions are wrapped to note the time: nothing else of
the command changes. Printed per phase, over ``--repeat`` runs, the median and spread of its
wall time and of the demo process's CPU time (user + system, its threads included), and at
the end the CPU of the other processes (telemetry worker, plot processes) and the host's load:

- ``start``: interpreter and imports, until the command's ``run`` begins;
- ``set-up``: config, plot and telemetry processes spawned, emulator and daemon built, until
  the first cycle;
- ``loop``: first to last cycle (lock-step; the telemetry worker starts during it);
- ``recording``: the robot left safe and the plots handed over, until the telemetry worker
  has finished the MCAP file;
- ``plots``: until the PNGs are written (drawn by the plot processes meanwhile);
- ``exit``: the report, closing, and the interpreter's exit.

Usage::

    python benchmarks/demo_phases.py [--repeat 3] [--seconds 30] [--json]
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

PHASES = ("start", "set-up", "loop", "recording", "plots", "exit")

#: Runs inside the demo's process: notes (wall, own CPU) at each mark, then the command.
_DRIVER = r"""
import json, os, sys, time

marks = {}
def mark(name):
    if name not in marks:
        t = os.times()
        marks[name] = (time.time(), t.user + t.system)

import tdarc_hil.cli.commands.demo as demo
import tdarc_hil.analysis.plots as plots
import tdarc_hil.loop.daemon as daemon
import tdarc_hil.service.session as session
import tdarc_hil.telemetry.sink as sink

def noting(owner, name, before=None, after=None):
    f = getattr(owner, name)
    def wrapped(*a, **k):
        if before: mark(before)
        try:
            return f(*a, **k)
        finally:
            if after: mark(after)
    setattr(owner, name, wrapped)

noting(demo, "run", before="run")
step = daemon.Daemon.step
def first_step(self):
    mark("first cycle")
    return step(self)
daemon.Daemon.step = first_step
noting(session.Session, "shutdown", before="last cycle")
noting(sink.TelemetrySink, "close", after="recording closed")
noting(plots.PlotJob, "result", after="plots written")
from tdarc_hil.cli.main import main
try:
    code = main()  # as the program: its arguments from sys.argv
finally:
    with open(os.environ["DEMO_PHASES_OUT"], "w") as f:
        json.dump(marks, f)
sys.exit(code)
"""


def _one(seconds: float, out: Path) -> dict[str, Any]:
    marks_path = out / "marks.json"
    env = dict(os.environ, DEMO_PHASES_OUT=str(marks_path))
    r0 = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.time()
    subprocess.run([sys.executable, "-c", _DRIVER, "--log-level", "WARNING", "demo",
                    "--seconds", f"{seconds:g}", "--out", str(out / "demo")],
                   check=True, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    t_end = time.time()
    r1 = resource.getrusage(resource.RUSAGE_CHILDREN)
    marks = json.loads(marks_path.read_text())
    order = ["run", "first cycle", "last cycle", "recording closed", "plots written"]
    walls = [t0] + [marks[m][0] for m in order] + [t_end]
    all_cpu = (r1.ru_utime + r1.ru_stime) - (r0.ru_utime + r0.ru_stime)
    cpus = [0.0] + [marks[m][1] for m in order]
    wall = {p: walls[i + 1] - walls[i] for i, p in enumerate(PHASES)}
    cpu = {p: cpus[i + 1] - cpus[i] for i, p in enumerate(PHASES[:-1])}
    return {"wall_s": wall, "cpu_s": cpu, "total_wall_s": t_end - t0,
            "demo_cpu_s": cpus[-1], "all_cpu_s": all_cpu}


def _summary(values: list[float]) -> dict[str, float]:
    return {"median": statistics.median(values), "min": min(values), "max": max(values)}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--seconds", type=float, default=30.0)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    load = [os.getloadavg()[0]]
    runs = []
    with tempfile.TemporaryDirectory() as tmp:
        for _ in range(args.repeat):
            runs.append(_one(args.seconds, Path(tmp)))
            load.append(os.getloadavg()[0])
    out: dict[str, Any] = {
        "seconds": args.seconds, "repeat": args.repeat, "cpus": os.cpu_count(),
        "wall_s": {p: _summary([r["wall_s"][p] for r in runs]) for p in PHASES},
        "cpu_s": {p: _summary([r["cpu_s"][p] for r in runs]) for p in PHASES[:-1]},
        "total_wall_s": _summary([r["total_wall_s"] for r in runs]),
        "other_processes_cpu_s": _summary([r["all_cpu_s"] - r["demo_cpu_s"] for r in runs]),
        "load_1min": _summary(load),
    }
    if args.json:
        print(json.dumps(out, indent=1))
        return 0
    print(f"tdarc-hil demo, {args.seconds:g} s simulated, {args.repeat} runs: median"
          " (min-max)")
    print(f"{'phase':10s} {'wall s':>22s} {'demo process CPU s':>24s}")
    for p in PHASES:
        w = out["wall_s"][p]
        c = out["cpu_s"].get(p)
        cpu = "" if c is None else f"{c['median']:.3f} ({c['min']:.3f}-{c['max']:.3f})"
        print(f"{p:10s} {w['median']:8.3f} ({w['min']:.3f}-{w['max']:.3f}) {cpu:>24s}")
    t, o, h = out["total_wall_s"], out["other_processes_cpu_s"], out["load_1min"]
    print(f"{'total':10s} {t['median']:8.3f} ({t['min']:.3f}-{t['max']:.3f})")
    print(f"telemetry worker and plot processes: {o['median']:.2f} s CPU"
          f" ({o['min']:.2f}-{o['max']:.2f}); load average {h['min']:.1f}-{h['max']:.1f} on"
          f" {out['cpus']} CPUs")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
