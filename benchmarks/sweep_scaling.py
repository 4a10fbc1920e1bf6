"""Throughput of ``tdarc-hil sweep`` in this process, on one and on two Dask workers.

Every run is the academic example's 10 s at L = 1 ms (TDARC, KP = KD = 4, a different b in
[1, 2] per run so that every run is its own task; all are bounded, so all cost the same).
Per round, in turn: the in-process engine (``--workers 0``), a LocalCluster of one worker,
one of two; each into a fresh folder. Reported per engine over ``--rounds``: throughput in
runs per second after the cluster's start-up, the scaling of two workers over one, and the
scheduling overhead per run, ``wall / runs - mean run time``, against a run's own time. The
load average and the host's steal time during each round say how quiet the machine was.

Usage: ``python benchmarks/sweep_scaling.py [--runs 40] [--rounds 3] [--json]``.
"""

from __future__ import annotations

import argparse
import json
import statistics
import tempfile
import textwrap
import time
from pathlib import Path
from typing import Any

from tdarc_hil.studies import sweep

SPEC = """\
[sweep]
name = "scaling"
kind = "paper"
metrics = ["error", "divergence"]
[fixed]
controller = "tdarc"
kp = 4.0
kd = 4.0
L = 0.001
T = 10.0
[[axes]]
param = "b"
start = 1.0
stop = 2.0
num = {runs}
"""


def _steal_s() -> float:
    with open("/proc/stat") as f:
        fields = f.readline().split()
    return int(fields[8]) / 100.0  # USER_HZ ticks


def _load() -> float:
    with open("/proc/loadavg") as f:
        return float(f.read().split()[0])


def one(spec: sweep.SweepSpec, workers: int, tmp: Path) -> dict[str, Any]:
    out = tmp / f"w{workers}-{time.monotonic_ns()}"
    steal0, load0 = _steal_s(), _load()
    report = sweep.run_sweep(spec, out, workers=workers, plots=False)
    records = [json.loads(line) for line in (out / sweep.RESULTS_JSONL).read_text().splitlines()]
    run_s = statistics.fmean(r["wall_s"] for r in records)
    busy_s = report.wall_s - report.startup_s
    per_run = busy_s / report.ran * max(1, workers)  # wall time a worker spends per run
    return {"workers": workers, "runs": report.ran, "wall_s": report.wall_s,
            "startup_s": report.startup_s, "runs_per_s": report.ran / busy_s,
            "mean_run_s": run_s, "overhead_per_run_s": per_run - run_s,
            "overhead_pct": 100.0 * (per_run - run_s) / run_s,
            "load_before": load0, "load_after": _load(), "steal_s": _steal_s() - steal0}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=40, help="runs per sweep (default 40)")
    parser.add_argument("--rounds", type=int, default=3, help="rounds (default 3)")
    parser.add_argument("--json", action="store_true", help="print JSON only")
    args = parser.parse_args()
    rows: list[dict[str, Any]] = []
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        (tmp / "spec.toml").write_text(textwrap.dedent(SPEC.format(runs=args.runs)))
        spec = sweep.load_spec(tmp / "spec.toml")
        for _ in range(args.rounds):
            for workers in (0, 1, 2):
                rows.append(one(spec, workers, tmp))
    summary: dict[str, Any] = {}
    for w in (0, 1, 2):
        mine = [r for r in rows if r["workers"] == w]
        summary[str(w)] = {k: [round(r[k], 4) for r in mine]
                           for k in ("runs_per_s", "overhead_pct", "mean_run_s", "startup_s",
                                     "load_before", "steal_s")}
    by_round = [(rows[3 * i + 2]["runs_per_s"] / rows[3 * i + 1]["runs_per_s"])
                for i in range(args.rounds)]
    summary["scaling_2_over_1"] = [round(x, 3) for x in by_round]
    if args.json:
        print(json.dumps({"rounds": rows, "summary": summary}, indent=1))
        return
    names = {0: "in-process", 1: "1 Dask worker", 2: "2 Dask workers"}
    for w in (0, 1, 2):
        s = summary[str(w)]
        print(f"{names[w]:15} {', '.join(f'{x:.2f}' for x in s['runs_per_s'])} runs/s;"
              f" overhead per run {', '.join(f'{x:+.1f}' for x in s['overhead_pct'])} % of"
              f" a {statistics.fmean(s['mean_run_s']):.3f} s run; start-up"
              f" {', '.join(f'{x:.1f}' for x in s['startup_s'])} s; load"
              f" {', '.join(f'{x:.1f}' for x in s['load_before'])}")
    print(f"2 workers / 1 worker: {', '.join(f'{x:.2f}x' for x in by_round)}")


if __name__ == "__main__":
    main()
