"""``tdarc-hil paper``: the academic example of the paper (Figs. 1 and 2, single runs)."""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from tdarc_hil.base.outputs import check_output_dir, write_text
from tdarc_hil.base.resources import config_path
from tdarc_hil.cli import argtypes
from tdarc_hil.studies import paper

NAME = "paper"
HELP = "simulate the paper's academic example (12): fig1, fig2, or one run"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="paper_command", required=True, metavar="WHAT")
    for fig, text in (("fig1", "Fig. 1: five TDC scenarios"), ("fig2", "Fig. 2: TDARC vs ARTDC")):
        p = sub.add_parser(fig, help=text, description=text)
        p.add_argument("--out", type=Path, default=Path("out/paper"),
                       help="folder for the PNG and the Markdown table")
        p.add_argument(
            "--scenarios", type=Path, default=None,
            help=f"scenario file (default: the shipped configs/paper/{fig}.toml)",
        )
    r = sub.add_parser("run", help="one run of system (12)", description="one run of system (12)")
    r.add_argument("--controller", choices=["tdc", "artdc", "tdarc"], default="tdarc",
                   help="control law")
    r.add_argument("--kp", type=argtypes.bounded(0.0, 1e6), default=4.0,
                   help="proportional gain KP of the error dynamics")
    r.add_argument("--kd", type=argtypes.bounded(0.0, 1e4), default=4.0,
                   help="derivative gain KD of the error dynamics")
    r.add_argument("--L", type=argtypes.bounded(0.0, 1.0),
                   default=0.001, help="sampling period = delay L (s)")
    r.add_argument("--b", type=argtypes.bounded(0.0, 1e3, lo_open=False),
                   default=1.0, help="coefficient b of system (12)")
    r.add_argument("--T", type=argtypes.seconds(600.0), default=10.0, help="simulated time (s)")
    r.add_argument("--json", action="store_true", help="print one JSON object")


def _run_figure(args: argparse.Namespace) -> int:
    source = args.scenarios or config_path(f"paper/{args.paper_command}.toml")
    spec = paper.load_figure(source)
    out: Path = check_output_dir(args.out, what="--out")
    t0 = time.perf_counter()
    results = paper.run_figure(spec)
    elapsed = time.perf_counter() - t0
    png = out / f"{args.paper_command}.png"
    table = paper.figure_table(results)
    paper.plot_figure(spec, results, png)
    write_text(out / f"{args.paper_command}.md", f"# {spec.title}\n\n{table}", what="table")
    print(f"{spec.title} ({source})\n")
    print(table)
    print(f"simulated {len(results)} runs in {elapsed:.2f} s; wrote {png} and"
          f" {out / (args.paper_command + '.md')}")
    return 0


def run(args: argparse.Namespace) -> int:
    if args.paper_command != "run":
        return _run_figure(args)
    result = paper.simulate(
        args.controller, kp=args.kp, kd=args.kd, L=args.L, b=args.b, T=args.T
    )
    if args.json:
        json.dump(result.summary(), sys.stdout)
        sys.stdout.write("\n")
    else:
        state = "bounded" if result.bounded else "DIVERGED"
        print(
            f"{result.controller} KP={args.kp:g} KD={args.kd:g} L={args.L:g} b={args.b:g}"
            f" T={args.T:g}: {state}, RMS error {result.rms_error:.4g} rad,"
            f" max |e| {result.max_abs_error:.4g} rad, {result.steps} steps"
        )
    return 0
