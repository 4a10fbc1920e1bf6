"""Running sweeps: in this process or on a Dask engine, results streamed to their folders.

:func:`run_sweep` runs one spec, :func:`run_sweeps` several on one engine, their runs one
stream of work.
"""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import time
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from tdarc_hil import __version__
from tdarc_hil.base.errors import SweepError
from tdarc_hil.studies.sweep.dask_engine import DaskEngine
from tdarc_hil.studies.sweep.kinds import execute
from tdarc_hil.studies.sweep.plots import draw_plots
from tdarc_hil.studies.sweep.spec import (
    RESULTS_CSV,
    RESULTS_JSONL,
    SWEEP_JSON,
    Record,
    Run,
    SweepSpec,
    short_params,
)
from tdarc_hil.studies.sweep.store import ResultStore, write_json

log = logging.getLogger(__name__)


@dataclass
class Progress:
    """Where a running sweep stands (passed to the progress callback after every run)."""

    total: int
    skipped: int
    done: int = 0
    failed: int = 0
    started: float = field(default_factory=time.perf_counter)

    @property
    def elapsed_s(self) -> float:
        return time.perf_counter() - self.started

    @property
    def rate(self) -> float:
        """Runs per second so far."""
        e = self.elapsed_s
        return self.done / e if e > 0 else 0.0


OnResult = Callable[[Record, Progress], None]


@dataclass
class SweepReport:
    """What a call of :func:`run_sweep` did."""

    name: str
    out: Path
    runs: int
    skipped: int
    ran: int
    ok: int
    failed: int
    wall_s: float
    engine: str
    workers: int
    startup_s: float
    files: list[str]
    interrupted: bool = False

    def as_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["out"] = str(self.out)
        d["runs_per_s"] = self.ran / (self.wall_s - self.startup_s) if (
            self.ran and self.wall_s > self.startup_s) else None
        return d


def _serial(runs: Iterable[Run], spec: SweepSpec) -> Iterator[Record]:
    for run in runs:
        yield execute(spec.kind, run.key, run.params, spec.context, spec.metrics,
                      spec.function)


def run_sweep(
    spec: SweepSpec,
    out: Path,
    *,
    workers: int | None = None,
    scheduler: str | None = None,
    retry_failed: bool = False,
    on_result: OnResult | None = None,
    plots: bool = True,
    allowed_failures: int = 3,
    engine: Any = None,
) -> SweepReport:
    """Run what is not yet done of ``spec``, streaming every result to ``out``.

    ``workers=0`` (and no ``scheduler``) runs in this process, without Dask; otherwise a
    :class:`~tdarc_hil.studies.sweep.dask_engine.DaskEngine`: a LocalCluster of ``workers``
    processes (default: one per core), or the cluster of ``scheduler``. ``allowed_failures``: how
    often a run may lose its worker before it is recorded as failed. ``engine``: an open
    :class:`~tdarc_hil.studies.sweep.dask_engine.DaskEngine` to use (and leave open) instead of
    starting one, for a study of several sweeps on one cluster. A KeyboardInterrupt
    (or an exception of ``on_result``) stops the sweep: what finished is kept, and a rerun
    goes on from there.
    """
    return run_sweeps([(spec, out)], workers=workers, scheduler=scheduler,
                      retry_failed=retry_failed, on_result=on_result, plots=plots,
                      allowed_failures=allowed_failures, engine=engine)[0]


def run_sweeps(
    jobs: Sequence[tuple[SweepSpec, Path]],
    *,
    workers: int | None = None,
    scheduler: str | None = None,
    retry_failed: bool = False,
    on_result: OnResult | None = None,
    plots: bool = True,
    allowed_failures: int = 3,
    engine: Any = None,
) -> list[SweepReport]:
    """:func:`run_sweep` for several sweeps at once, each into its own folder, their runs one
    stream of work on one engine (a study's small sweeps would otherwise leave workers idle
    at the end of each). Returns one report per job, in order; ``on_result`` is called with
    the progress of the run's own sweep. The folders must differ."""
    folders = [Path(out).resolve() for _, out in jobs]
    if len(set(folders)) != len(folders):
        raise SweepError("two sweeps of one call write into the same folder")
    t0 = time.perf_counter()
    stores = [ResultStore(out, spec) for spec, out in jobs]  # reads; creates nothing yet
    todos = [store.pending(retry_failed) for store in stores]
    progs = [Progress(total=len(spec.runs), skipped=len(spec.runs) - len(todo))
             for (spec, _), todo in zip(jobs, todos, strict=True)]
    any_todo = any(todos)
    interrupted = False
    reports: list[SweepReport] = []
    with contextlib.ExitStack() as stack:
        given = engine
        engine, engine_name, n_workers = _engine_for(
            stack, any_todo, engine, workers, scheduler, allowed_failures)
        # the start-up is the cluster's this call started (none for an engine passed in)
        started = engine is not None and engine is not given
        startup = time.perf_counter() - t0 if started else 0.0
        metas = []
        for (spec, out), store in zip(jobs, stores, strict=True):
            store.open()
            stack.callback(store.close)
            meta_start = {"spec": spec.as_dict(), "started": _now(), "status": "running",
                          "version": __version__}
            write_json(out / SWEEP_JSON, meta_start)
            metas.append(meta_start)
        for prog in progs:
            prog.started = time.perf_counter()
        try:
            if engine is not None and any_todo:
                results = engine.map_jobs([(spec, todo) for (spec, _), todo
                                           in zip(jobs, todos, strict=True)])
                try:
                    _consume(results, stores, progs, on_result)
                finally:
                    results.close()  # cancels what is left, while the client lives
            elif any_todo:
                _consume(((j, rec) for j, ((spec, _), todo) in enumerate(zip(jobs, todos,
                                                                              strict=True))
                          for rec in _serial(todo, spec)), stores, progs, on_result)
        except KeyboardInterrupt:
            interrupted = True
        wall = time.perf_counter() - t0
        for (spec, out), store, prog, meta_start in zip(jobs, stores, progs, metas,
                                                        strict=True):
            files = [RESULTS_JSONL, RESULTS_CSV, SWEEP_JSON]
            report = SweepReport(spec.name, out, len(spec.runs), prog.skipped, prog.done,
                                 prog.done - prog.failed, prog.failed, wall, engine_name,
                                 n_workers, startup, files, interrupted)
            meta = {**meta_start, "finished": _now(),
                    "status": "interrupted" if interrupted else "done",
                    "counts": _counts(store), "last_call": report.as_dict()}
            write_json(out / SWEEP_JSON, meta)
            reports.append(report)
    if interrupted:
        raise KeyboardInterrupt
    if plots:
        for (spec, out), store, report in zip(jobs, stores, reports, strict=True):
            if spec.plots:
                report.files += draw_plots(spec, store.ordered(), out)
    return reports


def _engine_for(stack: contextlib.ExitStack[Any], any_todo: bool, engine: Any,
                workers: int | None, scheduler: str | None,
                allowed_failures: int) -> tuple[Any, str, int]:
    """The engine to run on (None: in this process), its name and its worker count."""
    if not any_todo:
        return engine, "none", 0
    if engine is not None:
        return engine, engine.description, engine.n_workers
    if workers == 0 and scheduler is None:
        return None, "serial", 1
    # the cluster first: one that cannot be reached leaves no half-begun sweep
    engine = stack.enter_context(DaskEngine(workers=workers, scheduler=scheduler,
                                            allowed_failures=allowed_failures))
    return engine, engine.description, engine.n_workers


def _consume(records: Iterator[tuple[int, Record]], stores: Sequence[ResultStore],
             progs: Sequence[Progress], on_result: OnResult | None) -> None:
    for j, rec in records:
        stores[j].add(rec)
        prog = progs[j]
        prog.done += 1
        if rec.get("status") != "ok":
            prog.failed += 1
            log.warning("run %s (%s) failed: %s", rec["key"], short_params(rec["params"]),
                        rec.get("error"))
        if on_result is not None:
            on_result(rec, prog)


def _counts(store: ResultStore) -> dict[str, int]:
    recs = list(store.records.values())
    out = {"runs": len(store.spec.runs), "recorded": len(recs),
           "ok": sum(r.get("status") == "ok" for r in recs),
           "failed": sum(r.get("status") != "ok" for r in recs)}
    div = [r for r in recs if r.get("metrics", {}).get("diverged") is not None]
    if div:
        out["diverged"] = sum(bool(r["metrics"]["diverged"]) for r in div)
    return out


def _now() -> str:
    return time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())
