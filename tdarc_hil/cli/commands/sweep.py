"""``tdarc-hil sweep``: run a sweep spec (stability maps, Monte Carlo) on Dask or in-process."""

from __future__ import annotations

import argparse
import json
import logging
import math
import sys
import time
from pathlib import Path

from tdarc_hil.base.errors import ConfigError

log = logging.getLogger(__name__)

NAME = "sweep"
HELP = "run a parameter sweep (stability map, Monte Carlo study) on a Dask cluster"
EPILOG = """\
examples:
  tdarc-hil sweep fig1-map                      the shipped Fig. 1 map (configs/sweeps/), one
                                                worker process per core, out/sweeps/fig1-map/
  tdarc-hil sweep my.toml --workers 4 --out out/my
  tdarc-hil sweep my.toml --scheduler tcp://10.0.0.5:8786    on an existing Dask cluster
  tdarc-hil sweep my.toml --workers 0           in this process, without Dask
  tdarc-hil sweep fig1-map                      again: skips what is done, redraws the plots

A rerun of the same spec into the same folder runs only what is missing; results stream to
DIR/results.jsonl and DIR/results.csv as runs finish, DIR/sweep.json and the plots are written
at the end. The spec format is in tdarc_hil/studies/sweep/__init__.py and the shipped examples.
"""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("spec", metavar="SPEC",
                        help="sweep spec: a TOML file, or a shipped name in configs/sweeps"
                             " (fig1-map, fig1-map-L, fig2-map, emulator-robustness)")
    parser.add_argument("--workers", type=int, default=None, metavar="N",
                        help="worker processes of the local Dask cluster (default: one per"
                             " core); 0 runs in this process without Dask")
    parser.add_argument("--scheduler", default=None, metavar="ADDRESS",
                        help="an existing Dask scheduler, tcp://HOST:PORT (default: none, a"
                             " local cluster is started)")
    parser.add_argument("--out", type=Path, default=None, metavar="DIR",
                        help="results folder (default out/sweeps/<spec name>)")
    parser.add_argument("--retry-failed", action="store_true",
                        help="run again the runs recorded as failed (default: keep them)")
    parser.add_argument("--no-plots", action="store_true",
                        help="do not draw the spec's plots (default: draw them at the end)")
    parser.add_argument("--json", action="store_true",
                        help="print one JSON object (what ran, counts, files) and nothing else")
    parser.add_argument("--quiet", action="store_true",
                        help="no progress and no summary (default: a progress bar on a"
                             " terminal, a log line per tenth elsewhere, the summary at the end)")


class _Bar:
    """A progress line on stderr, only on a terminal, redrawn at most 5 times a second."""

    def __init__(self, name: str) -> None:
        self.name = name
        self.last = 0.0
        self.shown = False

    def __call__(self, record: dict[str, object], prog: object) -> None:
        from tdarc_hil.studies.sweep import Progress

        assert isinstance(prog, Progress)
        now = time.perf_counter()
        todo = prog.total - prog.skipped
        if now - self.last < 0.2 and prog.done < todo:
            return
        self.last = now
        frac = prog.done / todo if todo else 1.0
        bar = "#" * round(30 * frac) + "." * (30 - round(30 * frac))
        rate = prog.rate
        eta = (todo - prog.done) / rate if rate > 0 else float("nan")
        failed = f", {prog.failed} failed" if prog.failed else ""
        sys.stderr.write(f"\r{self.name} [{bar}] {prog.done}/{todo} runs{failed},"
                         f" {rate:5.1f}/s, {_duration(eta)} left ")
        sys.stderr.flush()
        self.shown = True

    def end(self) -> None:
        if self.shown:
            sys.stderr.write("\n")
            sys.stderr.flush()


class _LogLines:
    """Off a terminal: one log line per tenth of the sweep, no redraws."""

    def __init__(self, name: str) -> None:
        self.name = name
        self.next_tenth = 1

    def __call__(self, record: dict[str, object], prog: object) -> None:
        from tdarc_hil.studies.sweep import Progress

        assert isinstance(prog, Progress)
        todo = prog.total - prog.skipped
        if todo and prog.done * 10 >= self.next_tenth * todo:
            self.next_tenth = prog.done * 10 // todo + 1
            log.info("sweep %s: %d/%d runs done (%d failed), %.2f runs/s", self.name,
                     prog.done, todo, prog.failed, prog.rate)


def _duration(s: float) -> str:
    if math.isnan(s):
        return "?"
    if s < 90:
        return f"{s:.0f} s"
    if s < 5400:
        return f"{s / 60:.0f} min"
    return f"{s / 3600:.1f} h"


def run(args: argparse.Namespace) -> int:
    from tdarc_hil.base.errors import SweepError
    from tdarc_hil.base.resources import resolve_named
    from tdarc_hil.studies.sweep import load_spec, run_sweep

    if args.workers is not None and args.workers < 0:
        raise ConfigError(f"--workers {args.workers} must be >= 0 (0: in this process)")
    if args.workers == 0 and args.scheduler is not None:
        raise ConfigError("--workers 0 runs in this process: it cannot go with --scheduler")
    try:
        path = resolve_named(args.spec, "sweeps")
    except ConfigError as err:
        raise SweepError(f"SPEC {args.spec!r}: {err}") from err
    spec = load_spec(path)
    out: Path = args.out or Path("out/sweeps") / spec.name
    quiet = args.quiet or args.json
    bar = _Bar(spec.name) if sys.stderr.isatty() and not quiet else None
    on_result = bar if bar is not None or quiet else _LogLines(spec.name)
    try:
        report = run_sweep(spec, out, workers=args.workers, scheduler=args.scheduler,
                           retry_failed=args.retry_failed, on_result=on_result,
                           plots=not args.no_plots)
    except KeyboardInterrupt:
        if bar is not None:
            bar.end()
        print(f"sweep {spec.name}: interrupted; the finished runs are in {out}, run the same"
              " command again to go on", file=sys.stderr)
        return 130
    if bar is not None:
        bar.end()
    if args.json:
        json.dump(report.as_dict(), sys.stdout)
        sys.stdout.write("\n")
        return 1 if report.failed else 0
    if not args.quiet:
        rate = report.as_dict()["runs_per_s"]
        print(f"sweep {spec.name} ({path}): {report.runs} runs, {report.skipped} done before,"
              f" {report.ran} run now ({report.ok} ok, {report.failed} failed) in"
              f" {report.wall_s:.1f} s" + (f" on {report.engine}" if report.ran else "")
              + (f", {rate:.2f} runs/s after {report.startup_s:.1f} s of start-up"
                 if rate else ""))
        summary = out / "summary.md"
        if summary.is_file():
            print()
            print(summary.read_text().rstrip())
        print(f"\nresults in {out}: " + ", ".join(report.files))
    return 1 if report.failed else 0
