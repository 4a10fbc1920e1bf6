"""``tdarc-hil demo``: daemon and emulator in one process, lock-step, over in-process buses.

A terminating signal (:data:`~tdarc_hil.base.stopsignals.STOP_SIGNALS`) ends the run after
the cycle under way, the orderly way (the robot left safe, the recording finished, the plots'
processes closed), with one line on stderr and exit 128 + its number (130 for Ctrl-C, 143 for
SIGTERM); the report of a run cut short is not written.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import sys
from pathlib import Path

from tdarc_hil.analysis.plots import PlotJob, Plotter, run_figures, run_layouts
from tdarc_hil.analysis.record import (
    RunRecorder,
    long_run_summary,
    metrics_table,
    phase_metrics,
)
from tdarc_hil.base.errors import ConfigError, MissingExtraError
from tdarc_hil.base.outputs import check_output_dir, write_text
from tdarc_hil.base.stopsignals import StopSignals, exit_code_for
from tdarc_hil.cli import argtypes
from tdarc_hil.cli.common import (
    add_robot_arguments,
    add_telemetry_arguments,
    load_robot_and_scenario,
    telemetry_options,
)
from tdarc_hil.control.kernel import GAIN_NAMES
from tdarc_hil.model.config import RobotConfig
from tdarc_hil.model.scenario import Scenario
from tdarc_hil.service.ctlsocket import ControlServer
from tdarc_hil.service.inprocess import InProcessRun, progress_bar, run_in_process

#: A run of at least two of these is a long run: its first and last are compared, s.
LONG_RUN_MINUTE_S = 60.0

NAME = "demo"
HELP = "run daemon + cCub emulator in one process (in-process bus, lock-step) and report"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_robot_arguments(parser, scenario_default="s1-slow")
    parser.add_argument("--seconds", type=argtypes.seconds(argtypes.MAX_INPROCESS_S), default=None,
                        help="simulated seconds (default: the scenario's duration)")
    parser.add_argument("--out", type=Path, default=Path("out/demo"),
                        help="folder for the report and plots (default out/demo)")
    parser.add_argument("--seed", type=argtypes.integer(0, 2**32 - 1),
                        default=0, help="seed of the emulator")
    parser.add_argument("--no-record", action="store_true",
                        help="do not record the run to <out>/run.mcap")
    parser.add_argument("--control-socket", type=Path, default=None, metavar="PATH",
                        help="answer `tdarc-hil ctl --socket PATH` (status, arm, disarm, clear)"
                             " during the run (default: no control socket)")
    add_telemetry_arguments(parser, record=False)


def run(args: argparse.Namespace) -> int:
    with StopSignals() as stop:  # from the start: a signal in start-up is an orderly stop too
        return _run(args, stop)


def _run(args: argparse.Namespace, stop: StopSignals) -> int:
    import sim_joints.emulator  # noqa: F401  (without mujoco: one line naming the extra)

    cfg, scenario = load_robot_and_scenario(args)
    seconds = scenario.duration_s if args.seconds is None else args.seconds
    if not seconds > 0:
        raise ConfigError(f"--seconds {seconds} must be > 0")
    out: Path = check_output_dir(args.out, what="--out")
    kinds = sorted({leg.controller.value for leg in cfg.legs})
    label = f"{scenario.name} {'/'.join(k.upper() for k in kinds)}"
    mcap = None if args.no_record else out / "run.mcap"
    # the plots' processes import matplotlib and build the figures while the run runs,
    # then fill them in and draw them side by side
    with Plotter() as plotter:
        plotter.prepare(run_layouts(scenario, out, label))
        plots: list[PlotJob] = []  # handed over as soon as the last cycle is recorded

        def draw(rec: RunRecorder) -> None:
            plots.append(plotter.submit(run_figures(rec, scenario, out, label)))

        with contextlib.ExitStack() as stack:
            control = (None if args.control_socket is None
                       else stack.enter_context(ControlServer(args.control_socket)))
            result = run_in_process(cfg, scenario, seconds, seed=args.seed,
                                    progress=progress_bar(label, quiet=args.quiet),
                                    telemetry=telemetry_options(args, cfg, record=mcap),
                                    control=control, on_end=draw, stop=stop)
        if result.signal is not None:
            d = result.daemon
            recording = "" if mcap is None else f", the recording {mcap} finished"
            print(f"tdarc-hil demo: stopped by {stop.name} at cycle {d.cycle}"
                  f" ({result.sim_s:.3f} s of {seconds:g} s simulated): the robot was left"
                  f" safe (zero torque, DISARM){recording}; no report", file=sys.stderr)
            return exit_code_for(result.signal)
        code = _report(result, cfg, scenario, seconds, label, kinds, out, mcap, plots[0])
    # a signal once the run was over: its report is written, the exit code still says so
    return exit_code_for(stop.signal) if stop.signal is not None else code


def _report(result: InProcessRun, cfg: RobotConfig, scenario: Scenario, seconds: float,
            label: str, kinds: list[str], out: Path, mcap: Path | None, plots: PlotJob) -> int:
    """The report of a run: printed, and written to ``out`` with the plots."""
    phases = phase_metrics(result.recorder, scenario)
    table = metrics_table(phases)
    d = result.daemon
    fault = f"fault: {d.fault.message}" if d.fault else "no fault"
    header = (f"# {label}: {seconds:g} s simulated in {result.wall_s:.1f} s"
              f" ({result.realtime_factor:.1f}x real time), {d.cycle} cycles, {fault}\n")
    gains = result.recorder.view("gains")
    gains_max = {leg.cfg.name: dict(zip(GAIN_NAMES, gains[:, i, :].max(axis=0).tolist(),
                                        strict=True))
                 for i, leg in enumerate(d.legs)} if gains.size else {}
    frames = {leg.cfg.name: dataclasses.asdict(leg.counters) for leg in d.legs}
    header += "".join(
        f"{name} leg: max c = {g['c']:.3g}, max beta0_hat = {g['beta0_hat']:.3g},"
        f" max beta1_hat = {g['beta1_hat']:.3g}; state frames {frames[name]['state_frames']},"
        f" missed {frames[name]['missed_replies']}\n"
        for name, g in gains_max.items())
    if mcap is not None:
        counts = result.telemetry.get("mcap_counts", {})
        header += (f"recorded {sum(counts.values())} messages on {len(counts)} channels to"
                   f" {mcap.name} ({mcap.stat().st_size / 1e6:.1f} MB);"
                   f" `tdarc-hil report {mcap}` reads it back\n")
    long_run = None
    if seconds >= 2 * LONG_RUN_MINUTE_S and d.fault is None:
        long_run = long_run_summary(result.recorder, cfg.joint_names, LONG_RUN_MINUTE_S)
        header += "\nfirst vs last minute, RMS error (deg): " + ", ".join(
            f"{name} {long_run['first_minute'][name]['rms_error_deg']:.4f} ->"
            f" {long_run['last_minute'][name]['rms_error_deg']:.4f}"
            f" (x{long_run['ratio'][name]:.2f})" for name in long_run["ratio"]) + "\n"
        header += "".join(
            f"{leg.cfg.name} leg: max c {g['c_max']:.3g} (first minute"
            f" {g['c_max_first_minute']:.3g}, last minute {g['c_max_last_minute']:.3g});"
            f" a gain on beta_max for"
            f" {g['at_upper_s']:.1f} s\n" for leg, g in zip(d.legs, long_run["gains"], strict=True))
    try:
        pngs = plots.result()
    except MissingExtraError as err:
        print(f"tdarc-hil demo: no plots: {err}", file=sys.stderr)
        pngs = []
    write_text(out / "report.md", header + "\n" + table + "\n"
               + "".join(f"![{p.stem}]({p.name})\n" for p in pngs), what="report")
    write_text(out / "report.json", json.dumps({
        "scenario": scenario.name, "controllers": kinds, "seconds": seconds,
        "wall_s": result.wall_s, "cycles": d.cycle,
        "fault": None if d.fault is None else d.fault.message,
        "phases": [ph.as_dict() for ph in phases],
        "gains_max": gains_max, "frames": frames, "long_run": long_run,
        "mcap": None if mcap is None else {
            "path": mcap.name, "bytes": mcap.stat().st_size,
            "messages": result.telemetry.get("mcap_counts", {}),
            "cycles_dropped": result.telemetry.get("ring_dropped", 0)},
    }, indent=1), what="report")
    print(header)
    print(table)
    print(f"wrote {out / 'report.md'}, {out / 'report.json'} and"
          f" {', '.join(p.name for p in pngs)}")
    return 0 if d.fault is None else 1
