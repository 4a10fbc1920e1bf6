"""``tdarc-hil tune``: the fair study of the laws (:mod:`tdarc_hil.studies.tune`)."""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import platform
import shlex
import sys
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any

from tdarc_hil.base.errors import ConfigError

NAME = "tune"
HELP = ("tune every law with the same budget on training seeds, then compare the winners on"
        " held-out seeds (transient and steady state, robustness, a mid-run change)")
EPILOG = """\
examples:
  tdarc-hil tune fair-s1-slow                   the shipped study (configs/studies/), one worker
                                                process per core, out/tune/fair-s1-slow/
  tdarc-hil tune fair-s1-fast --workers 2
  tdarc-hil tune my-study.toml --workers 0      in this process, without Dask

Each phase's runs are a sweep of their own under DIR (train/<law>, heldout/<law>,
robust/<variation>/<law>, midrun/<law>): an interrupted study goes on where it stopped when the
same command runs again. DIR/report.md and DIR/report.json hold the tables.
"""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_study_arguments(parser, "study", "fair-s1-slow, fair-s1-fast", "out/tune")


def add_study_arguments(parser: argparse.ArgumentParser, what: str, shipped: str,
                        out_root: str) -> None:
    """The options every study command takes (``tune``, ``calibrate``)."""
    parser.add_argument("spec", metavar="SPEC",
                        help=f"{what} spec: a TOML file, or a shipped name in configs/studies"
                             f" ({shipped})")
    parser.add_argument("--workers", type=int, default=None, metavar="N",
                        help="worker processes of the local Dask cluster (default: one per"
                             " core); 0 runs in this process without Dask")
    parser.add_argument("--out", type=Path, default=None, metavar="DIR",
                        help=f"results folder (default {out_root}/<spec name>)")
    parser.add_argument("--json", action="store_true",
                        help="print report.json's content instead of the markdown report")
    parser.add_argument("--quiet", action="store_true", help="no progress lines on stderr")


def conditions(t0: float, load0: tuple[float, float, float],
               meter: Sequence[CpuMeter] = ()) -> str:
    """What a study's figures were measured under: when, how long, the load, the machine, and
    the CPU time its runs took."""
    load1 = os.getloadavg()
    spent = ""
    if meter and meter[0].last:
        n = len(meter[0].last)
        spent = (f" The runs took {meter[0].seconds / 60:.1f} min of CPU time in {n}"
                 f" {'process' if n == 1 else 'processes'}"
                 f" ({meter[0].seconds / 60 / n:.1f} min each).")
    cpu = ""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return (f"Run {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime(t0))}, "
            f"{(time.time() - t0) / 60:.1f} min wall; load average (1 min) {load0[0]:.1f}"
            f" at the start, {load1[0]:.1f} at the end; {platform.machine()}"
            f" {os.cpu_count()} CPUs{f' ({cpu})' if cpu else ''}, Python"
            f" {platform.python_version()}.{spent}")


class CpuMeter:
    """The CPU time a study's runs cost: the workers' (each process counted from when it was
    first seen), or this process's when the runs are in it."""

    def __init__(self, engine: Any) -> None:
        self.engine = engine
        self.first: dict[int, float] = {}
        self.last: dict[int, float] = {}
        self.sample()

    def sample(self) -> None:
        now = (self.engine.worker_cpu_s() if self.engine is not None
               else {os.getpid(): time.process_time()})
        for pid, cpu in now.items():
            self.first.setdefault(pid, cpu)
            self.last[pid] = cpu

    @property
    def seconds(self) -> float:
        return sum(self.last[pid] - self.first[pid] for pid in self.last)


@contextlib.contextmanager
def study_runner(workers: int | None, out: Path, say: Callable[[str], None],
                 meter: list[CpuMeter] | None = None) -> Iterator[Callable[..., Any]]:
    """A runner for a study's sweeps (:data:`tdarc_hil.studies.tune.Runner`): every sweep on
    one Dask cluster of ``workers`` processes (0: in this process), each into its folder,
    its records in the spec's order. ``meter``: a list to receive the study's
    :class:`CpuMeter`."""
    from tdarc_hil.studies import sweep as sw

    with contextlib.ExitStack() as stack:
        engine = None
        if workers != 0:
            from tdarc_hil.studies.sweep.dask_engine import DaskEngine

            engine = stack.enter_context(DaskEngine(workers=workers))
        cpu = CpuMeter(engine)
        if meter is not None:
            meter.append(cpu)

        def runner(jobs: Sequence[tuple[sw.SweepSpec, Path]]
                   ) -> list[Sequence[Mapping[str, Any]]]:
            t = time.perf_counter()
            try:
                reports = sw.run_sweeps(jobs, workers=0 if engine is None else None,
                                        engine=engine, plots=False)
            finally:
                cpu.sample()
            ran = sum(r.ran for r in reports)
            if ran:
                where = (str(jobs[0][1].relative_to(out)) if len(jobs) == 1
                         else f"{len(jobs)} sweeps")
                say(f"{where}: {ran} runs in {time.perf_counter() - t:.0f} s"
                    f" ({sum(r.failed for r in reports)} failed)")
            return [sw.ResultStore(folder, sweep).ordered() for sweep, folder in jobs]

        yield runner


def write_report(out: Path, markdown: str, data: Mapping[str, Any], as_json: bool) -> None:
    """report.md and report.json into ``out``, and one of them to stdout."""
    from tdarc_hil.base.outputs import write_text

    write_text(out / "report.md", markdown, what="the study's report")
    write_text(out / "report.json", json.dumps(data, indent=1, default=str) + "\n",
               what="the study's numbers")
    if as_json:
        json.dump(data, sys.stdout, default=str)
        sys.stdout.write("\n")
    else:
        sys.stdout.write(markdown)


def study_path(args: argparse.Namespace) -> Path:
    """SPEC as a file or a shipped name in configs/studies, once --workers is checked."""
    from tdarc_hil.base.errors import SweepError
    from tdarc_hil.base.resources import resolve_named

    if args.workers is not None and args.workers < 0:
        raise ConfigError(f"--workers {args.workers} must be >= 0 (0: in this process)")
    try:
        return resolve_named(args.spec, "studies")
    except ConfigError as err:
        raise SweepError(f"SPEC {args.spec!r}: {err}") from err


def out_folder(args: argparse.Namespace, default: Path) -> Path:
    """--out (or ``default``), made and proven writable before the first run."""
    from tdarc_hil.base.outputs import check_output_dir

    return check_output_dir(args.out or default, what="--out")


def progress(args: argparse.Namespace, what: str) -> Callable[[str], None]:
    """A study's progress lines on stderr (none with --quiet)."""
    def say(text: str) -> None:
        if not args.quiet:
            print(f"{what}: {text}", file=sys.stderr, flush=True)

    return say


def interrupted(what: str, out: Path) -> int:
    print(f"{what}: interrupted; the finished runs are in {out}, run the same command again"
          " to go on", file=sys.stderr)
    return 130


def command_line() -> str:
    """The command as typed, for the report."""
    return "tdarc-hil " + " ".join(shlex.quote(a) for a in sys.argv[1:])


def run(args: argparse.Namespace) -> int:
    from tdarc_hil.studies import tune

    spec = tune.load_tune_spec(study_path(args))
    out = out_folder(args, Path("out/tune") / spec.name)
    t0, load0 = time.time(), os.getloadavg()
    say = progress(args, f"tune {spec.name}")
    say(f"{spec.run_count()} runs in all ({len(spec.laws)} laws, budget {spec.budget}); "
        f"results in {out}")
    meter: list[CpuMeter] = []
    try:
        with study_runner(args.workers, out, say, meter) as runner:
            result = tune.run_study(spec, out, runner, say)
    except KeyboardInterrupt:
        return interrupted(f"tune {spec.name}", out)
    result.wall_s = time.time() - t0
    result.cpu_s = meter[0].seconds
    write_report(out, tune.report_markdown(result, command_line(),
                                           conditions(t0, load0, meter)),
                 result.as_dict(), args.json)
    return 0 if result.winners else 1
