"""What the local Dask cluster of a sweep costs beside its busy workers.

Starts the sweep engine's local cluster (:class:`~tdarc_hil.studies.sweep.dask_engine.DaskEngine`)
with ``--workers`` processes and gives each worker ``--tasks-per-worker`` tasks: loops that
spin for ``--seconds`` of wall time each, or with ``--study-runs`` the fair study's runs
(``fair-s1-slow``'s TDC with the paper's gains, ``--seconds`` simulated, seed 0), whose cost
per simulated millisecond is reported too. Reported, over the tasks' span:

- ``tasks``: the CPU time the tasks' threads got (with spinning tasks, all of the span on an
  idle machine with one core per worker; what the rest takes comes out of it);
- ``workers' other threads``: the rest of the worker processes' CPU time (Dask's profiler,
  event loop, heartbeats, monitors);
- ``this process``: the client, the scheduler and the nannies, which live in the calling process.

``--dask-defaults`` runs the same with Dask's own settings in place of the engine's
(:data:`~tdarc_hil.studies.sweep.dask_engine.LOCAL_SCHEDULER_CONFIG`, worker saturation
kept), to compare.

Usage: ``python benchmarks/dask_overhead.py [--workers 2] [--seconds 10]
[--tasks-per-worker 2] [--study-runs] [--dask-defaults]``.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import os
import resource
import time
from collections.abc import Callable, Mapping, Sequence
from typing import Any
from unittest import mock


def spin(seconds: float) -> float:
    """Spin for ``seconds`` of wall time; the CPU time this thread got meanwhile."""
    t0, w0 = time.thread_time(), time.perf_counter()
    x = 0
    while time.perf_counter() - w0 < seconds:
        for i in range(10_000):
            x += i
    return time.thread_time() - t0


def study_task(seconds: float) -> Callable[[float], float]:
    """One of the fair study's runs (``seconds`` simulated), prepared here, run by a worker as
    the study's workers run it; the task returns its thread's CPU time."""
    from tdarc_hil.base.resources import resolve_named
    from tdarc_hil.studies import tune

    spec = tune.load_tune_spec(resolve_named("fair-s1-slow", "studies"))
    # a held-out run of TDC with the paper's gains (its winner: nothing to tune), as long as asked
    one = dataclasses.replace(spec, heldout_seeds=(0,), heldout_seconds=seconds)
    sweep = tune.heldout_spec(one, spec.laws[0], {})
    run = sweep.runs[0]
    return functools.partial(_timed_execute, sweep.kind, run.key, run.params, sweep.context,
                             sweep.metrics, sweep.function)


def _timed_execute(kind: str, key: str, params: dict[str, Any], context: Mapping[str, Any],
                   groups: Sequence[str], function: str, _seconds: float) -> float:
    from tdarc_hil.studies import sweep as sw

    t0 = time.thread_time()
    record = sw.execute(kind, key, params, context, groups, function)
    if record["status"] != "ok":
        raise RuntimeError(f"the study run failed: {record['error']}")
    return time.thread_time() - t0


def _self_cpu_s() -> float:
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def measure(workers: int, seconds: float, per_worker: int,
            task: Callable[[float], float]) -> dict[str, float]:
    from tdarc_hil.studies.sweep.dask_engine import DaskEngine

    with DaskEngine(workers=workers) as engine:
        engine.client.run(task, 0.2)  # the workers' imports and start-up out of the span
        time.sleep(1.0)
        cpu0, self0, t0 = engine.worker_cpu_s(), _self_cpu_s(), time.perf_counter()
        futures = [engine.client.submit(task, seconds, pure=False)
                   for _ in range(workers * per_worker)]
        tasks = sum(f.result() for f in futures)
        span = time.perf_counter() - t0
        cpu1, self1 = engine.worker_cpu_s(), _self_cpu_s()
    workers_cpu = sum(cpu1.values()) - sum(cpu0.values())
    return {"span_s": span, "tasks_s": tasks, "workers_other_s": workers_cpu - tasks,
            "self_s": self1 - self0}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--tasks-per-worker", type=int, default=2)
    ap.add_argument("--study-runs", action="store_true",
                    help="the fair study's runs (--seconds simulated) in place of spinning")
    ap.add_argument("--dask-defaults", action="store_true",
                    help="Dask's own settings in place of the engine's")
    args = ap.parse_args()
    from tdarc_hil.studies.sweep import dask_engine

    settings = dict(dask_engine.LOCAL_SCHEDULER_CONFIG)
    if args.dask_defaults:
        settings = {k: v for k, v in settings.items() if k.endswith("worker-saturation")}
    with mock.patch.object(dask_engine, "LOCAL_SCHEDULER_CONFIG", settings):
        m = measure(args.workers, args.seconds, args.tasks_per_worker,
                    study_task(args.seconds) if args.study_runs else spin)
    span, other = m["span_s"], m["workers_other_s"] + m["self_s"]
    print(f"{'Dask defaults' if args.dask_defaults else 'the engine settings'}:"
          f" {args.workers} workers, span {span:.1f} s, load average {os.getloadavg()[0]:.1f}")
    print(f"  tasks                  {m['tasks_s']:7.2f} s CPU"
          f" ({m['tasks_s'] / (span * args.workers) * 100:.1f} % of the workers' cores)")
    if args.study_runs:
        n = args.workers * args.tasks_per_worker
        per_ms = m["tasks_s"] / (n * args.seconds) * 1e3
        span_ms = span * args.workers / (n * args.seconds) * 1e3
        print(f"  a study run: {per_ms:.1f} us of CPU per simulated ms; the span per worker"
              f" {span_ms:.1f} us")
    print(f"  workers' other threads {m['workers_other_s']:7.2f} s CPU")
    print(f"  this process           {m['self_s']:7.2f} s CPU")
    print(f"  the cluster beside the tasks: {other / span * 1e3:.0f} ms CPU a second")


if __name__ == "__main__":
    main()
