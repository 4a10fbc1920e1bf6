"""``tdarc-hil compare``: TDC, ARTDC and TDARC on one scenario, the Table I analogue.

The three laws run with the same parameters (the robot config's, as the paper does for parity)
on the emulator in lock-step (:func:`tdarc_hil.inprocess.run_in_process`), each in its own
process so that both cores are used; their progress is shown on stderr while they run. The
metrics are those of Tables I and II over every RUNNING cycle: RMS tracking error and maximum
absolute error in degrees, RMS torque in N m; TDARC's improvement over a law is
``100 (other - tdarc) / other`` percent (positive: TDARC is better, or uses less torque).
"""

from __future__ import annotations

import argparse
import json
import math
import multiprocessing
import queue
import sys
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from tdarc_hil.commands import argtypes
from tdarc_hil.commands.common import add_robot_arguments, load_robot_and_scenario
from tdarc_hil.errors import ConfigError, TdarcError

NAME = "compare"
HELP = "run TDC, ARTDC and TDARC on one scenario (lock-step) and print the Table I analogue"
KINDS = ("tdc", "artdc", "tdarc")
SCENARIOS = ("s1-slow", "s1-fast", "s2")
#: Differences in RMS error below this (percent) are called negligible by the verdict.
NEGLIGIBLE_PCT = 1.0
METRICS = (("rms_error_deg", "RMS error (deg)"), ("max_abs_error_deg", "max abs error (deg)"),
           ("rms_tau_nm", "RMS tau (N m)"))


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_robot_arguments(parser, scenario_default="s1-slow")
    parser.set_defaults(controller=None)
    parser.add_argument("--seconds", type=argtypes.seconds(argtypes.MAX_INPROCESS_S), default=None,
                        help="simulated seconds (default: the scenario's duration)")
    parser.add_argument("--seed", type=argtypes.integer(0, 2**32 - 1),
                        default=0, help="seed of the emulator")
    parser.add_argument("--jobs", type=argtypes.integer(1, 64), default=3,
                        help="runs in parallel processes (default 3; 1: one after the other)")
    parser.add_argument("--json", action="store_true",
                        help='print {"scenario", "controllers": {...}} only')


def whole_run_metrics(recorder: Any, joint_names: tuple[str, ...]) -> dict[str, Any]:
    """Per joint metrics over every RUNNING cycle (the rows of Table I)."""
    from tdarc_hil.daemon import DaemonState
    from tdarc_hil.record import joint_metrics

    sel = recorder.view("state") == DaemonState.RUNNING
    e = recorder.view("q_d")[sel] - recorder.view("q")[sel]
    tau = recorder.view("tau")[sel]
    return {name: joint_metrics(e[:, j], tau[:, j]).as_dict()
            for j, name in enumerate(joint_names)}


def _child(kind: str, args: dict[str, Any], out: Any) -> None:
    """One law's run in its own process; reports progress and the result on ``out``."""
    try:
        from tdarc_hil.control import ControllerKind
        from tdarc_hil.inprocess import run_in_process
        from tdarc_hil.record import GAIN_NAMES
        from tdarc_hil.scenario import JOINT_NAMES

        ns = argparse.Namespace(**args)
        cfg, scenario = load_robot_and_scenario(ns)
        cfg = cfg.with_controller(ControllerKind(kind))
        last = [0.0]

        def progress(done: float, total: float) -> None:
            now = time.monotonic()
            if now - last[0] >= 0.2 or done >= total:
                last[0] = now
                out.put(("progress", kind, done))

        result = run_in_process(cfg, scenario, args["seconds"], seed=args["seed"],
                                progress=progress)
        gains = result.recorder.view("gains")
        d = result.daemon
        out.put(("result", kind, {
            "joints": whole_run_metrics(result.recorder, JOINT_NAMES),
            "wall_s": result.wall_s, "cycles": d.cycle,
            "fault": None if d.fault is None else d.fault.message,
            "gains_max": dict(zip(GAIN_NAMES, gains.max(axis=(0, 1)).tolist(), strict=True))
            if gains.size else {},
        }))
    except BaseException as err:  # handed back to the parent, which reports it
        out.put(("error", kind, f"{type(err).__name__}: {err}"))
        raise


def _progress_line(done: dict[str, float], total: float, t0: float) -> str:
    parts = [f"{k} {done.get(k, 0.0):5.1f}/{total:g} s" for k in KINDS]
    return f"\rcompare: {' | '.join(parts)}  ({time.monotonic() - t0:.0f} s)"


def _progress_writer(args: argparse.Namespace) -> Callable[[str], None]:
    """Writes the progress line to stderr on a terminal; nothing elsewhere or with --quiet."""
    show = sys.stderr.isatty() and not getattr(args, "quiet", False)

    def say(text: str) -> None:
        if show:
            sys.stderr.write(text)
            sys.stderr.flush()

    return say


def run_all(args: argparse.Namespace, seconds: float) -> dict[str, dict[str, Any]]:
    """The three runs, ``args.jobs`` at a time, in spawned processes; results by kind."""
    ctx = multiprocessing.get_context("spawn")
    out = ctx.Queue()
    say = _progress_writer(args)
    child_args = {"config": args.config, "scenario": args.scenario, "controller": None,
                  "seconds": seconds, "seed": args.seed, "literal": args.literal,
                  "adaptive_units": args.adaptive_units, "ideal_plant": args.ideal_plant}
    waiting = list(KINDS)
    running: dict[str, Any] = {}
    results: dict[str, dict[str, Any]] = {}
    errors: dict[str, str] = {}
    done: dict[str, float] = {}
    t0 = time.monotonic()
    try:
        while waiting or running:
            while waiting and len(running) < max(1, args.jobs):
                kind = waiting.pop(0)
                proc = ctx.Process(target=_child, args=(kind, child_args, out),
                                   name=f"compare-{kind}", daemon=True)
                proc.start()
                running[kind] = proc
            try:
                what, kind, body = out.get(timeout=0.5)
            except queue.Empty:
                for kind, proc in list(running.items()):
                    if not proc.is_alive() and kind not in results and kind not in errors:
                        errors[kind] = f"exited with code {proc.exitcode}"
                        proc.join()
                        del running[kind]
                continue
            if what == "progress":
                done[kind] = float(body)
                say(_progress_line(done, seconds, t0))
                continue
            if what == "result":
                results[kind] = body
                done[kind] = seconds
            else:
                errors[kind] = str(body)
            proc = running.pop(kind)
            proc.join()
            say(_progress_line(done, seconds, t0))
    finally:
        for proc in running.values():
            proc.terminate()
            proc.join()
        out.close()
        out.join_thread()
        say("\n")
    if errors:
        raise TdarcError("compare: " + "; ".join(f"{k} run failed: {v}"
                                                 for k, v in errors.items()))
    return results


def improvement_pct(tdarc: float, other: float) -> float:
    """TDARC's improvement over ``other`` in percent (positive: TDARC lower)."""
    return 100.0 * (other - tdarc) / other if other and math.isfinite(other) else math.nan


def table(results: dict[str, dict[str, Any]]) -> str:
    names = list(results["tdarc"]["joints"])
    lines = ["| joint | metric | TDC | ARTDC | TDARC | TDARC vs TDC | TDARC vs ARTDC |",
             "|---|---|---|---|---|---|---|"]
    for name in names:
        for key, label in METRICS:
            v = {k: results[k]["joints"][name][key] for k in KINDS}
            fmt = "{:.3f}" if key == "rms_tau_nm" else "{:.4f}"
            lines.append(
                f"| {name} | {label} | " + " | ".join(fmt.format(v[k]) for k in KINDS)
                + f" | {improvement_pct(v['tdarc'], v['tdc']):+.1f} %"
                + f" | {improvement_pct(v['tdarc'], v['artdc']):+.1f} % |")
    return "\n".join(lines) + "\n"


def verdict(results: dict[str, dict[str, Any]]) -> str:
    """One honest sentence on what the numbers show."""
    names = list(results["tdarc"]["joints"])
    rms = {k: np.array([results[k]["joints"][n]["rms_error_deg"] for n in names])
           for k in KINDS}
    order = all((rms["tdarc"] < rms["artdc"]) & (rms["artdc"] < rms["tdc"]))
    spread = float(np.max(np.abs(rms["tdarc"] - rms["tdc"]) / rms["tdc"])) * 100.0
    c_max = results["tdarc"]["gains_max"].get("c", math.nan)
    if order and spread >= NEGLIGIBLE_PCT:
        return (f"TDARC < ARTDC < TDC in RMS error on every joint (the paper's ordering);"
                f" largest TDARC/TDC difference {spread:.2f} %; max c (TDARC) {c_max:.3g}.")
    if order:
        return (f"TDARC < ARTDC < TDC in RMS error on every joint, but by at most"
                f" {spread:.2f} %: the three laws track practically identically here (max c"
                f" of TDARC {c_max:.3g}: the adaptive-robust term stays small on this"
                " emulator).")
    return (f"the paper's ordering TDARC < ARTDC < TDC does not hold on every joint here;"
            f" the laws differ by at most {spread:.2f} % in RMS error (max c of TDARC"
            f" {c_max:.3g}: the adaptive-robust term stays small on this emulator).")


def run(args: argparse.Namespace) -> int:
    import sim_joints.emulator  # noqa: F401  (without mujoco: one line naming the extra)
    from tdarc_hil.resources import resolve_named

    if args.scenario not in SCENARIOS:
        try:
            resolve_named(args.scenario, "scenarios")
        except TdarcError as err:
            raise ConfigError(f"--scenario {args.scenario!r}: one of {', '.join(SCENARIOS)}"
                              " or a scenario file") from err
    _, scenario = load_robot_and_scenario(args)
    seconds = scenario.duration_s if args.seconds is None else args.seconds
    if not seconds > 0:
        raise ConfigError(f"--seconds {seconds} must be > 0")
    results = run_all(args, seconds)
    if args.json:
        print(json.dumps({"scenario": scenario.name, "controllers": {
            k: {"joints": results[k]["joints"]} for k in KINDS}}, indent=1))
        return 0
    wall = max(r["wall_s"] for r in results.values())
    print(f"# {scenario.name}: TDC, ARTDC and TDARC, {seconds:g} s simulated each, lock-step,"
          f" same parameters ({wall:.1f} s wall for the slowest)")
    for k in KINDS:
        r = results[k]
        g = r["gains_max"]
        print(f"{k}: {r['cycles']} cycles, {'fault: ' + r['fault'] if r['fault'] else 'no fault'}"
              + (f", max c {g['c']:.3g}, max beta0_hat {g['beta0_hat']:.3g}"
                 if k != "tdc" and g else ""))
    print()
    print(table(results))
    print(verdict(results))
    return 0 if all(r["fault"] is None for r in results.values()) else 1
