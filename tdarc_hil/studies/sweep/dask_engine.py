"""The Dask distributed engine of :mod:`tdarc_hil.studies.sweep` (the optional ``[sweep]`` extra).

By default a ``LocalCluster`` on 127.0.0.1: one single-threaded worker *process* per core
(the runs are pure Python and hold the GIL), each under a nanny that restarts it if it dies;
no dashboard. With ``scheduler="tcp://HOST:PORT"`` the runs go to an existing cluster,
started on the machines that should do the work::

    dask scheduler --host 0.0.0.0 --port 8786          # on one machine
    dask worker tcp://HOST:8786 --nthreads 1 --nworkers auto  # on each worker machine

Every worker needs the same tdarc-hil version installed (with the ``[sweep]`` extra); this is
checked before anything is submitted.

Each run is one task (:func:`tdarc_hil.studies.sweep.kinds.execute`, keyed by the run's key);
results are taken in the order they finish (``as_completed``) and handed to the caller at once,
and each result that comes back lets the next run go out (one per worker thread ahead on the local
cluster, two on an existing one). A run
whose worker dies (killed, out of memory, a crash in a native library) is rescheduled by the
scheduler on another worker; after ``allowed_failures`` such losses (the scheduler's
``distributed.scheduler.allowed-failures``; on an existing cluster, its own setting) it comes
back as ``KilledWorker`` and is recorded as failed. An exception that escapes a run (none
should: :func:`~tdarc_hil.studies.sweep.kinds.execute` records the run's own errors) is retried
``retries`` times.
"""

from __future__ import annotations

import logging
import os
import re
import socket
import time
from collections.abc import Generator, Sequence
from types import TracebackType
from typing import Any

from tdarc_hil import __version__
from tdarc_hil.base.errors import SweepError
from tdarc_hil.studies.sweep.kinds import execute, failed_record
from tdarc_hil.studies.sweep.spec import Record, Run, SweepSpec

log = logging.getLogger(__name__)

#: How long to wait for the scheduler of ``--scheduler`` to answer, and for a first worker, s.
CONNECT_TIMEOUT_S = 20.0
#: The local cluster's settings. No second run queued behind a worker's running one (so no
#: work to steal either). The rest quietens what a long run of pure-Python tasks on as many
#: workers as cores does not need, and what takes its CPU time: each of them wakes a thread
#: that must take the GIL or a core from a run. Dask's defaults sample every worker's stacks
#: every 10 ms for the dashboard's profile (nobody looks at it), check each event loop every
#: 20 ms, read the processes' memory every 100 ms (a run uses some 200 MB, so once a second
#: still stops a runaway worker in time) and the system every 500 ms. With them, the local
#: cluster took 56-102 ms of CPU a second beside 2 busy workers, with these 13-15
#: (``benchmarks/dask_overhead.py``).
LOCAL_SCHEDULER_CONFIG: dict[str, object] = {
    "distributed.scheduler.worker-saturation": 1.0,
    "distributed.scheduler.work-stealing": False,
    "distributed.worker.profile.enabled": False,
    "distributed.admin.tick.interval": "1s",
    "distributed.admin.system-monitor.interval": "5s",
    "distributed.worker.memory.monitor-interval": "1s",
}
#: Runs submitted ahead per worker thread: the client hands out a run when one comes back.
#: On the local cluster one, so that a worker's death puts no run at risk but its own (the
#: scheduler assigns a small batch of tasks to workers at once, queueing only large ones);
#: on an existing cluster two, to hide the network's round trip.
IN_FLIGHT_PER_THREAD_LOCAL = 1
IN_FLIGHT_PER_THREAD_REMOTE = 2


def _worker_info() -> dict[str, Any]:
    import tdarc_hil

    return {"version": tdarc_hil.__version__, "pid": os.getpid()}


def _worker_cpu() -> tuple[int, float]:
    return os.getpid(), time.process_time()


def _import_dask() -> tuple[Any, Any]:
    try:
        import dask
        import distributed
    except ModuleNotFoundError as err:
        raise SweepError(
            f"the sweep engine needs Dask distributed ({err.name} is not installed): pip"
            " install 'tdarc-hil[sweep]', or run in this process with --workers 0") from err
    return dask, distributed


class DaskEngine:
    """A Dask client (and, without ``scheduler``, its LocalCluster), as a context manager."""

    def __init__(self, *, workers: int | None = None, scheduler: str | None = None,
                 allowed_failures: int = 3, retries: int = 1):
        if workers is not None and workers < 1:
            raise SweepError(f"--workers {workers} must be >= 1 for the Dask engine")
        if scheduler is not None and workers is not None:
            raise SweepError("--workers applies to the local cluster only; an existing"
                             f" cluster ({scheduler}) has the workers it has")
        self.workers = workers
        self.scheduler = scheduler
        self.allowed_failures = allowed_failures
        self.retries = retries
        self.cluster: Any = None
        self.client: Any = None
        self.n_workers = 0
        self.n_threads = 0
        self.description = ""

    def __enter__(self) -> DaskEngine:
        try:
            self.start()
        except BaseException:
            self.close()
            raise
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()

    def start(self) -> None:
        dask, distributed = _import_dask()
        if not log.isEnabledFor(logging.DEBUG):
            # Dask's INFO lines (ports, nanny start and stop) are noise in a sweep's output;
            # its warnings (a worker lost, restarted) are kept.
            logging.getLogger("distributed").setLevel(logging.WARNING)
        if self.scheduler is None:
            n = self.workers or default_workers()
            with dask.config.set(LOCAL_SCHEDULER_CONFIG | {
                    "distributed.scheduler.allowed-failures": self.allowed_failures}):
                self.cluster = distributed.LocalCluster(
                    n_workers=n, threads_per_worker=1, processes=True, host="127.0.0.1",
                    dashboard_address="127.0.0.1:0", scheduler_port=0)
                self.client = distributed.Client(self.cluster)
            self.description = f"dask LocalCluster ({n} worker processes)"
        else:
            _probe(self.scheduler)
            try:
                self.client = distributed.Client(self.scheduler,
                                                 timeout=f"{CONNECT_TIMEOUT_S}s")
            except (OSError, TimeoutError) as err:
                raise SweepError(f"--scheduler {self.scheduler}: cannot reach the Dask"
                                 f" scheduler within {CONNECT_TIMEOUT_S:g} s ({err}); is"
                                 " `dask scheduler` running there?") from err
            try:
                self.client.wait_for_workers(1, timeout=CONNECT_TIMEOUT_S)
            except (TimeoutError, OSError) as err:
                raise SweepError(f"--scheduler {self.scheduler}: no worker joined within"
                                 f" {CONNECT_TIMEOUT_S:g} s (start `dask worker"
                                 f" {self.scheduler}` on the worker machines)") from err
            self.description = f"dask cluster at {self.scheduler}"
        self._check_workers()

    def _check_workers(self) -> None:
        info: dict[str, Any] = self.client.run(_worker_info)
        wrong = {addr: i["version"] for addr, i in info.items() if i["version"] != __version__}
        if wrong:
            addr, version = next(iter(wrong.items()))
            raise SweepError(f"worker {addr} has tdarc-hil {version}, this client"
                             f" {__version__} ({len(wrong)} of {len(info)} workers differ):"
                             " install the same version on every worker")
        self.n_workers = len(info)
        self.n_threads = sum(self.client.nthreads().values())
        if self.scheduler is not None:
            self.description += f" ({self.n_workers} workers)"

    def worker_cpu_s(self) -> dict[int, float]:
        """Each worker process's CPU time so far (seconds, all its threads), by process id:
        a study adds up what its sweeps cost the workers, whatever else shares the cores."""
        return {int(pid): float(cpu) for pid, cpu in self.client.run(_worker_cpu).values()}

    def worker_pids(self) -> dict[str, int]:
        """The worker processes by address (the tests kill one)."""
        return {addr: int(i["pid"]) for addr, i in self.client.run(_worker_info).items()}

    def map(self, spec: SweepSpec, runs: Sequence[Run]) -> Generator[Record, None, None]:
        """Submit the runs; yield each run's record as soon as it finishes.

        Leaving the generator early (an exception in the caller, Ctrl-C) cancels the runs
        not yet finished.
        """
        jobs = self.map_jobs([(spec, runs)])
        try:
            for _, record in jobs:
                yield record
        finally:
            jobs.close()

    def map_jobs(self, jobs: Sequence[tuple[SweepSpec, Sequence[Run]]]
                 ) -> Generator[tuple[int, Record], None, None]:
        """The runs of several sweeps as one stream of work: yield ``(job index, record)`` as
        each run finishes, so that the workers never wait for the tail of one small sweep
        before the next begins. Runs are submitted in the jobs' order, a few ahead of the
        workers; leaving the generator early cancels what is not finished."""
        _, distributed = _import_dask()
        order = [(j, run) for j, (_, runs) in enumerate(jobs) for run in runs]
        by_key = {f"run-{j}-{r.key}": (j, r) for j, r in order}
        live: dict[str, Any] = {}

        def submit(batch: Sequence[tuple[int, Run]]) -> list[Any]:
            futs = []
            for j, r in batch:
                spec = jobs[j][0]
                futs.append(self.client.submit(
                    execute, spec.kind, r.key, r.params, spec.context, spec.metrics,
                    spec.function, key=f"run-{j}-{r.key}", pure=False, retries=self.retries))
            live.update((f.key, f) for f in futs)
            return futs

        per = (IN_FLIGHT_PER_THREAD_LOCAL if self.scheduler is None
               else IN_FLIGHT_PER_THREAD_REMOTE)
        ahead = max(1, per * self.n_threads)
        first, pending = order[:ahead], order[ahead:]
        if not first:
            return
        ac = distributed.as_completed(submit(first), with_results=True, raise_errors=False)
        try:
            for fut, result in ac:
                j, run = by_key[fut.key]
                if fut.status == "finished" and isinstance(result, dict):
                    record: Record = result
                else:
                    record = failed_record(run, _describe(
                        result, self.allowed_failures if self.scheduler is None else None))
                live.pop(fut.key, None)
                fut.release()
                if pending:
                    ac.update(submit(pending[:1]))
                    pending = pending[1:]
                yield j, record
        finally:
            if live and self.client is not None:
                self.client.cancel(list(live.values()))

    def close(self) -> None:
        for thing in (self.client, self.cluster):
            if thing is None:
                continue
            try:
                thing.close()
            except Exception as err:  # closing must not hide the sweep's own outcome
                log.warning("closing %s: %s", type(thing).__name__, err)
        self.client = None
        self.cluster = None


def _probe(address: str) -> None:
    """Refuse an address nothing listens on before Dask tries (its loop thread would stay)."""
    m = re.fullmatch(r"(tcp|tls)://\[?([^\]]+?)\]?:(\d+)", address)
    if m is None:
        if "://" not in address:
            raise SweepError(f"--scheduler {address}: not an address; give tcp://HOST:PORT")
        return  # another protocol (inproc, ucx): left to Dask
    host, port = m.group(2), int(m.group(3))
    try:
        with socket.create_connection((host, port), timeout=CONNECT_TIMEOUT_S):
            pass
    except OSError as err:
        reason = err.strerror or type(err).__name__
        raise SweepError(f"--scheduler {address}: cannot reach the Dask scheduler ({reason});"
                         " is `dask scheduler` running there?") from err


def _describe(result: object, allowed_failures: int | None) -> str:
    """The error of a task that came back failed (as_completed gives (type, exc, tb))."""
    exc = result[1] if isinstance(result, tuple) and len(result) == 3 else result
    name = type(exc).__name__
    if name == "KilledWorker":
        times = f"{allowed_failures + 1} times" if allowed_failures is not None else (
            "more often than the scheduler's distributed.scheduler.allowed-failures")
        return (f"KilledWorker: the run's worker died {times} while running it (a crash in"
                " the run, or out of memory); not retried again")
    return f"{name}: {exc}"


def default_workers() -> int:
    """One worker per core this process may run on."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not Linux
        return max(1, os.cpu_count() or 1)
