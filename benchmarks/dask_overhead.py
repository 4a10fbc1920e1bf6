"""What the local Dask cluster of a sweep costs beside its busy workers.

Starts the sweep engine's local cluster (:class:`~tdarc_hil.studies.sweep.dask_engine.DaskEngine`)
with ``--workers`` processes and gives each worker ``--tasks-per-worker`` tasks that spin for
``--seconds`` of wall time each, as a pure-Python run does. Reported, over the tasks' span:

- ``tasks``: the CPU time the tasks' threads got (all of the span on an idle machine with one
  core per worker; what the rest takes comes out of it);
- ``workers' other threads``: the rest of the worker processes' CPU time (Dask's profiler,
  event loop, heartbeats, monitors);
- ``this process``: the client, the scheduler and the nannies, which live in the calling process.

``--dask-defaults`` runs the same with Dask's own settings in place of the engine's
(:data:`~tdarc_hil.studies.sweep.dask_engine.LOCAL_SCHEDULER_CONFIG`, worker saturation
kept), to compare.

Usage: ``python benchmarks/dask_overhead.py [--workers 2] [--seconds 10]
[--tasks-per-worker 2] [--dask-defaults]``.
"""

from __future__ import annotations

import argparse
import os
import resource
import time
from unittest import mock


def spin(seconds: float) -> float:
    """Spin for ``seconds`` of wall time; the CPU time this thread got meanwhile."""
    t0, w0 = time.thread_time(), time.perf_counter()
    x = 0
    while time.perf_counter() - w0 < seconds:
        for i in range(10_000):
            x += i
    return time.thread_time() - t0


def _self_cpu_s() -> float:
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def measure(workers: int, seconds: float, per_worker: int) -> dict[str, float]:
    from tdarc_hil.studies.sweep.dask_engine import DaskEngine

    with DaskEngine(workers=workers) as engine:
        time.sleep(1.0)  # the workers' start-up out of the span
        cpu0, self0, t0 = engine.worker_cpu_s(), _self_cpu_s(), time.perf_counter()
        futures = [engine.client.submit(spin, seconds, pure=False)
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
    ap.add_argument("--dask-defaults", action="store_true",
                    help="Dask's own settings in place of the engine's")
    args = ap.parse_args()
    from tdarc_hil.studies.sweep import dask_engine

    settings = dict(dask_engine.LOCAL_SCHEDULER_CONFIG)
    if args.dask_defaults:
        settings = {k: v for k, v in settings.items() if k.endswith("worker-saturation")}
    with mock.patch.object(dask_engine, "LOCAL_SCHEDULER_CONFIG", settings):
        m = measure(args.workers, args.seconds, args.tasks_per_worker)
    span, other = m["span_s"], m["workers_other_s"] + m["self_s"]
    print(f"{'Dask defaults' if args.dask_defaults else 'the engine settings'}:"
          f" {args.workers} workers, span {span:.1f} s, load average {os.getloadavg()[0]:.1f}")
    print(f"  tasks                  {m['tasks_s']:7.2f} s CPU"
          f" ({m['tasks_s'] / (span * args.workers) * 100:.1f} % of the workers' cores)")
    print(f"  workers' other threads {m['workers_other_s']:7.2f} s CPU")
    print(f"  this process           {m['self_s']:7.2f} s CPU")
    print(f"  the cluster beside the tasks: {other / span * 1e3:.0f} ms CPU a second")


if __name__ == "__main__":
    main()
