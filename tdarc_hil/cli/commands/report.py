"""``tdarc-hil report RUN.mcap``: the Table I/II metrics and Figs. 5-7, 9-10 of a recording."""

from __future__ import annotations

import argparse
import datetime
import json
import sys
from pathlib import Path
from typing import Any

from tdarc_hil.analysis.plots import Plotter, plot_run
from tdarc_hil.analysis.record import (
    PhaseMetrics,
    metrics_table,
    paper_phase_spread,
    phase_metrics,
    phase_spread,
    table_ii,
)
from tdarc_hil.base.errors import MissingExtraError, TdarcError
from tdarc_hil.base.outputs import check_output_dir
from tdarc_hil.telemetry.recording import RecordedRun, read_run

NAME = "report"
HELP = "per-phase tracking metrics (Table II for an S2 run) and plots of an MCAP recording"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("mcap", type=Path, metavar="RUN.mcap", help="a recorded run")
    parser.add_argument("--out", type=Path, default=None,
                        help="folder for the PNG plots (default: <RUN>-report next to the file)")
    parser.add_argument("--json", action="store_true",
                        help='print {"phases": [{"name", "t0", "t1", "joints": {...}}]} only')
    parser.add_argument("--no-plots", action="store_true", help="skip the PNG plots")


def phases_json(phases: list[PhaseMetrics]) -> dict[str, Any]:
    """The ``--json`` document: per phase and joint RMS error, max |e| (deg), RMS torque."""
    return {"phases": [{"name": ph.name, "t0": ph.t0, "t1": ph.t1,
                        "joints": {k: m.as_dict() for k, m in ph.joints.items()}}
                       for ph in phases]}


def analyse(run: RecordedRun) -> list[PhaseMetrics]:
    if run.scenario is None:
        raise TdarcError(f"{run.path}: the recording holds no scenario, so no phases"
                         f" ({run.lost or 'tdarc.run metadata without one'})")
    names = tuple(run.meta["joint_names"])
    return phase_metrics(run.recorder, run.scenario, joint_names=names)


def print_table_ii(phases: list[PhaseMetrics], names: tuple[str, ...], scen: str) -> None:
    """The phases in Table II's layout, and how far phases 1 and 5, 2 and 4 are apart."""
    print(f"Table II layout{' (the paper in brackets)' if scen == 's2' else ''}:\n")
    print(table_ii(phases, names, scen))
    if len(phases) == 5:
        for a, b in ((0, 4), (1, 3)):
            ours = phase_spread(phases, a, b, names)
            line = ", ".join(f"{n} {v:.0f} %" for n, v in ours.items())
            text = f"RMS error, phase {a + 1} vs {b + 1} apart by: {line}"
            if scen == "s2":
                theirs = paper_phase_spread(a, b)
                text += " (paper: " + ", ".join(f"{n} {v:.0f} %"
                                                for n, v in theirs.items()) + ")"
            print(text)


def run(args: argparse.Namespace) -> int:
    # the plots' processes import matplotlib while the recording is read, then draw side by
    # side (killed at once if there is nothing to plot)
    with Plotter(0 if args.no_plots else 3) as plotter:
        return _report(args, plotter)


def _report(args: argparse.Namespace, plotter: Plotter) -> int:
    rec = read_run(args.mcap)
    if rec.lost:
        print(f"tdarc-hil report: warning: {args.mcap}: {rec.lost}", file=sys.stderr)
    phases = analyse(rec)
    pngs: list[Path] = []
    if not args.no_plots and rec.recorder.n and rec.scenario is not None:
        out: Path = check_output_dir(args.out or args.mcap.with_name(args.mcap.stem + "-report"),
                                     what="--out")
        kinds = sorted({leg["controller"] for leg in rec.meta["legs"]})
        label = f"{rec.scenario.name} {'/'.join(k.upper() for k in kinds)}"
        try:
            pngs = plot_run(rec.recorder, rec.scenario, out, label, leg_names=rec.leg_names,
                            plotter=plotter)
        except MissingExtraError as err:
            print(f"tdarc-hil report: no plots: {err}", file=sys.stderr)
    if args.json:
        print(json.dumps(phases_json(phases), indent=1))
        return 0
    t = rec.recorder.view("t_s")
    span = f"{t[0]:.3f}-{t[-1]:.3f} s" if t.size else "no cycles"
    legs = ", ".join(f"{leg['name']}={leg['controller']}" for leg in rec.meta["legs"])
    print(f"# {rec.path.name}: robot {rec.robot}, scenario"
          f" {rec.scenario.name if rec.scenario else '?'}, {legs},"
          f" {'lock-step' if rec.meta.get('lockstep') else 'real time'}")
    if rec.epoch_ns is not None:
        start = datetime.datetime.fromtimestamp(rec.epoch_ns / 1e9, datetime.UTC)
        print(f"started {start:%Y-%m-%d %H:%M:%S.%f}"[:-3] + " UTC (log times: Unix time"
              + (", plus simulated time)" if rec.meta.get("lockstep") else ")"))
    else:
        print("log times count from 0 (a recording made before Unix-time log times)")
    print(f"{rec.recorder.n} cycles ({span}),"
          f" {sum(rec.counts.values())} messages on {len(rec.counts)} channels,"
          f" {'complete' if rec.complete and not rec.lost else 'INCOMPLETE: ' + rec.lost}")
    for ch in rec.state_changes:
        print(f"  cycle {ch['cycle']}: -> {ch['state']} ({ch['why']})")
    for f in rec.faults:
        print(f"  cycle {f['cycle']}: FAULT {f['reason']}: {f['message']}")
    print()
    names = tuple(rec.meta["joint_names"])
    print(metrics_table(phases, names) if phases
          else "no RUNNING cycles: nothing to tabulate")
    if len(phases) > 1:
        print_table_ii(phases, names, rec.scenario.name if rec.scenario else "")
    if pngs:
        print(f"wrote {', '.join(str(p) for p in pngs)}")
    return 0
