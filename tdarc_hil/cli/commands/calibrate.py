"""``tdarc-hil calibrate``: the plant fitted to Table I's TDC row, the other rows predicted
(:mod:`tdarc_hil.studies.calibrate`)."""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

NAME = "calibrate"
HELP = ("fit the emulator's plant parameters to the paper's TDC row only, then predict the"
        " ARTDC and TDARC rows on it")
EPILOG = """\
examples:
  tdarc-hil calibrate calibrate-tdc             the shipped spec (configs/studies/),
                                                out/calibrate/calibrate-tdc/report.md
  tdarc-hil calibrate calibrate-tdc --workers 0 in this process, without Dask
"""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from tdarc_hil.cli.commands.tune import add_study_arguments

    add_study_arguments(parser, "calibration", "calibrate-tdc", "out/calibrate")


def run(args: argparse.Namespace) -> int:
    from tdarc_hil.cli.commands.tune import (
        CpuMeter,
        command_line,
        conditions,
        interrupted,
        out_folder,
        progress,
        study_path,
        study_runner,
        write_report,
    )
    from tdarc_hil.studies import calibrate

    spec = calibrate.load_calibration_spec(study_path(args))
    out = out_folder(args, Path("out/calibrate") / spec.name)
    t0, load0 = time.time(), os.getloadavg()
    say = progress(args, f"calibrate {spec.name}")
    say(f"{spec.run_count()} runs in all; results in {out}")
    meter: list[CpuMeter] = []
    try:
        with study_runner(args.workers, out, say, meter) as runner:
            result = calibrate.run_calibration(spec, out, runner)
    except KeyboardInterrupt:
        return interrupted(f"calibrate {spec.name}", out)
    write_report(out, calibrate.report_markdown(spec, result, command_line(),
                                                conditions(t0, load0, meter)),
                 {"spec": spec.name, **result}, args.json)
    return 0
