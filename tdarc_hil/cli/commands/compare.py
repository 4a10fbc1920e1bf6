"""``tdarc-hil compare``: TDC, ARTDC and TDARC on one scenario, the paper's comparison.

The three laws run with the same parameters (the robot config's, as the paper does for parity)
on the emulator in lock-step (:func:`tdarc_hil.service.inprocess.run_in_process`), each in its own
process so that both cores are used; their progress is shown on stderr while they run. The
metrics are those of Tables I and II over every RUNNING cycle: RMS tracking error and maximum
absolute error in degrees, RMS torque in N m; TDARC's improvement over a law is
``100 (other - tdarc) / other`` percent (positive: TDARC is better, or uses less torque), per
joint and as the minimum over the joints (the paper's "minimum performance improvements").
For s1-slow and s1-fast the paper's Table I stands beside ours. The overlay plots of the three
laws (tracking error, torque, switching gains: the paper's Figs. 5-7) go to ``--out``.

``--baseline`` adds runs beside the three: ``tdc-robust-fixed:c=X`` (TDC plus the robust term
with the constant gain X) and ``tdc:bandwidth=W`` (TDC with KP = W^2, KD = 2 W), each printed
with TDARC's difference from it. They are what any claim for the adaptation must beat; the
tuned comparison of all of them is ``tdarc-hil tune``.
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
from pathlib import Path
from typing import Any

import numpy as np

from tdarc_hil.analysis.paper_tables import METRICS, PAPER_JOINTS, TABLE_I
from tdarc_hil.analysis.plots import Plotter, compare_layouts, plot_compare
from tdarc_hil.base.errors import ConfigError, TdarcError
from tdarc_hil.cli import argtypes
from tdarc_hil.cli.common import add_robot_arguments, load_robot_and_scenario

NAME = "compare"
HELP = "run TDC, ARTDC and TDARC on one scenario (lock-step) and print the Table I analogue"
KINDS = ("tdc", "artdc", "tdarc")
SCENARIOS = ("s1-slow", "s1-fast", "s2")
#: Differences in RMS error below this (percent) are called negligible by the verdict.
NEGLIGIBLE_PCT = 1.0


#: Series points per run handed back for the plots (decimated from 1 kHz).
PLOT_POINTS = 6000


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_robot_arguments(parser, scenario_default="s1-slow", controller=False)
    parser.add_argument("--seconds", type=argtypes.seconds(argtypes.MAX_INPROCESS_S), default=None,
                        help="simulated seconds (default: the scenario's duration)")
    parser.add_argument("--seed", type=argtypes.integer(0, 2**32 - 1),
                        default=0, help="seed of the emulator")
    parser.add_argument("--jobs", type=argtypes.integer(1, 64), default=3,
                        help="runs in parallel processes (default 3; 1: one after the other)")
    parser.add_argument("--json", action="store_true",
                        help='print {"scenario", "controllers": {...}, "improvements": {...},'
                             ' "paper": {...}} only')
    parser.add_argument("--out", type=Path, default=None,
                        help="folder for the overlay plots (default out/compare-<scenario>)")
    parser.add_argument("--no-plots", action="store_true", help="skip the overlay plots")
    parser.add_argument("--baseline", type=baseline, action="append", default=[],
                        metavar="LAW[:KEY=VALUE,...]",
                        help="a baseline run beside the three laws (repeatable):"
                             " tdc-robust-fixed:c=X (a constant robust gain, default the"
                             " config's c_fixed; eps=E too), tdc:bandwidth=W (KP = W^2,"
                             " KD = 2 W, rad/s)")


#: The keys each baseline law takes, with their ranges.
BASELINE_KEYS = {"tdc-robust-fixed": {"c": (0.0, 1e3), "eps": (1e-12, 1.0)},
                 "tdc": {"bandwidth": (1e-3, 500.0)}}


def baseline(text: str) -> dict[str, Any]:
    """``--baseline`` text -> ``{"label", "kind", <key>: float}``; argparse's error naming the
    law, key and range otherwise."""
    law, _, rest = text.partition(":")
    if law not in BASELINE_KEYS:
        raise argparse.ArgumentTypeError(
            f"{text!r}: the law must be one of {', '.join(BASELINE_KEYS)}")
    out: dict[str, Any] = {"kind": law}
    for item in filter(None, rest.split(",")):
        key, eq, value = item.partition("=")
        if key not in BASELINE_KEYS[law] or not eq:
            raise argparse.ArgumentTypeError(
                f"{text!r}: {law} takes {', '.join(f'{k}=VALUE' for k in BASELINE_KEYS[law])}")
        lo, hi = BASELINE_KEYS[law][key]
        try:
            x = float(value)
        except ValueError:
            x = math.nan
        if not (math.isfinite(x) and lo <= x <= hi):
            raise argparse.ArgumentTypeError(
                f"{text!r}: {key} = {value} is not in [{lo:g}, {hi:g}]")
        out[key] = x
    if law == "tdc" and "bandwidth" not in out:
        raise argparse.ArgumentTypeError(f"{text!r}: tdc as a baseline needs bandwidth=W")
    out["label"] = law + ("(" + ",".join(f"{k}={out[k]:g}" for k in BASELINE_KEYS[law]
                                         if k in out) + ")" if len(out) > 1 else "")
    return out


def whole_run_metrics(recorder: Any, joint_names: tuple[str, ...]) -> dict[str, Any]:
    """Per joint metrics over every RUNNING cycle (the rows of Table I)."""
    from tdarc_hil.analysis.record import joint_metrics
    from tdarc_hil.loop.daemon import DaemonState

    sel = recorder.view("state") == DaemonState.RUNNING
    e = recorder.view("q_d")[sel] - recorder.view("q")[sel]
    tau = recorder.view("tau")[sel]
    return {name: joint_metrics(e[:, j], tau[:, j]).as_dict()
            for j, name in enumerate(joint_names)}


def _child(kind: str, args: dict[str, Any], out: Any) -> None:
    """One law's run in its own process (``kind``: a law of :data:`KINDS` or a baseline's
    label, ``args["baselines"]``); reports progress and the result on ``out``."""
    try:
        import dataclasses

        from tdarc_hil.control.kernel import GAIN_NAMES
        from tdarc_hil.model.params import ControllerKind
        from tdarc_hil.service.inprocess import run_in_process

        ns = argparse.Namespace(**args)  # the same options as the parent's
        cfg, scenario = load_robot_and_scenario(ns)
        base = args["baselines"].get(kind)
        if base is None:
            cfg = cfg.with_controller(ControllerKind(kind))
        else:
            ctl = cfg.controller
            if "bandwidth" in base:
                wn = base["bandwidth"]
                ctl = dataclasses.replace(ctl, kp=wn * wn, kd=2.0 * wn)
            ctl = dataclasses.replace(ctl, c_fixed=base.get("c", ctl.c_fixed),
                                      eps=base.get("eps", ctl.eps))
            cfg = dataclasses.replace(cfg, controller=ctl).with_controller(
                ControllerKind(base["kind"]))
        last = [0.0]

        def progress(done: float, total: float) -> None:
            now = time.monotonic()
            if now - last[0] >= 0.2 or done >= total:
                last[0] = now
                out.put(("progress", kind, done))

        result = run_in_process(cfg, scenario, args["seconds"], seed=args["seed"],
                                progress=progress)
        rec = result.recorder
        gains = rec.view("gains")
        d = result.daemon
        step = max(1, rec.n // PLOT_POINTS)
        from tdarc_hil.studies.sweep import window_metrics

        seconds = float(args["seconds"])
        out.put(("result", kind, {
            "joints": whole_run_metrics(rec, cfg.joint_names),
            "windows": window_metrics(rec, cfg, *windows_s(seconds)),
            "wall_s": result.wall_s, "cycles": d.cycle,
            "fault": None if d.fault is None else d.fault.message,
            "gains_max": dict(zip(GAIN_NAMES, gains.max(axis=(0, 1)).tolist(), strict=True))
            if gains.size else {},
            "gains_end": dict(zip(GAIN_NAMES, gains[-1].max(axis=0).tolist(), strict=True))
            if gains.size else {},
            "series": {"t_s": rec.view("t_s")[::step].copy(),
                       "e_deg": np.degrees(rec.view("q_d") - rec.view("q"))[::step].copy(),
                       "tau_nm": rec.view("tau")[::step].copy(),
                       "gains": gains[::step].copy()},
        }))
    except BaseException as err:  # handed back to the parent, which reports it
        out.put(("error", kind, f"{type(err).__name__}: {err}"))
        raise


def windows_s(seconds: float) -> tuple[float, float]:
    """The first and the last window of a run of ``seconds``: the first 30 s (a third of a
    shorter run) and the last third, the transient and the steady state apart."""
    return min(30.0, seconds / 3.0), seconds / 3.0


def window_table(results: dict[str, dict[str, Any]], seconds: float,
                 labels: list[str], side: str = "r") -> str:
    """Per law: the leg's mean RMS error in the first and the last window, and in the last
    the mean c and the share of cycles c sat on an upper bound (beta_max or c_max)."""
    first, last = windows_s(seconds)
    leg = "right" if side == "r" else "left"
    lines = [f"| run | {leg} leg RMS error, first {first:g} s (deg) | last {last:g} s |"
             " mean c, last | on an upper bound, last |", "|---|---|---|---|---|"]
    for k in (*KINDS, *labels):
        w = results[k]["windows"]

        def leg_mean(window: str, w: dict[str, Any] = w) -> str:
            vals = [v for key, v in w.items() if key.startswith(side + "_")
                    and key.endswith(f".{window}.rms_error_deg") and v is not None]
            return f"{sum(vals) / len(vals):.4f}" if vals else "-"

        c, cap = w.get(f"{leg}.steady.mean_c"), w.get(f"{leg}.steady.upper_share")
        lines.append(f"| {k} | {leg_mean('transient')} | {leg_mean('steady')} | "
                     f"{'-' if c is None else f'{c:.3g}'} | "
                     f"{'-' if cap is None else f'{100 * cap:.1f} %'} |")
    return "\n".join(lines) + "\n"


def _progress_line(done: dict[str, float], total: float, t0: float) -> str:
    parts = [f"{k} {done.get(k, 0.0):5.1f}/{total:g} s" for k in dict.fromkeys([*KINDS, *done])]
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
    child_args = {"config": args.config, "scenario": args.scenario, "seconds": seconds,
                  "seed": args.seed, "literal": args.literal,
                  "adaptive_units": args.adaptive_units, "ideal_plant": args.ideal_plant,
                  "baselines": {b["label"]: b for b in getattr(args, "baseline", [])}}
    waiting = list(dict.fromkeys([*KINDS, *child_args["baselines"]]))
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


def improvements(values: dict[str, dict[str, dict[str, float]]]) -> dict[str, Any]:
    """TDARC over TDC and over ARTDC, per joint and metric, and the minimum over the joints.

    ``values`` is ``{law: {joint: {metric: value}}}``.
    """
    names = list(values["tdarc"])
    out: dict[str, Any] = {}
    for other in ("tdc", "artdc"):
        per_joint = {n: {key: improvement_pct(values["tdarc"][n][key], values[other][n][key])
                         for key, _ in METRICS} for n in names}
        out[f"vs_{other}"] = {
            "joints": per_joint,
            "min": {key: min(per_joint[n][key] for n in names) for key, _ in METRICS},
        }
    return out


def paper_values(scenario: str) -> dict[str, dict[str, dict[str, float]]] | None:
    """The paper's Table I for ``scenario`` in the shape of :func:`improvements`' input,
    the right leg's joint names; None for a scenario the paper has no Table I for."""
    table = TABLE_I.get(scenario)
    if table is None:
        return None
    joints = PAPER_JOINTS
    return {law: {n: {key: table[law][key][j] for key, _ in METRICS}
                  for j, n in enumerate(joints)} for law in KINDS}


def table(results: dict[str, dict[str, Any]], scenario: str = "") -> str:
    names = list(results["tdarc"]["joints"])
    paper = paper_values(scenario)
    paper_imp = improvements(paper) if paper is not None else None
    head = "| joint | metric | TDC | ARTDC | TDARC | TDARC vs TDC | TDARC vs ARTDC |"
    rule = "|---|---|---|---|---|---|---|"
    if paper is not None:
        head += " paper TDC | paper ARTDC | paper TDARC | paper vs TDC | paper vs ARTDC |"
        rule += "---|---|---|---|---|"
    lines = [head, rule]
    for name in names:
        p_name = "r" + name[1:] if name.startswith("l_") else name  # the paper shows one leg
        for key, label in METRICS:
            v = {k: results[k]["joints"][name][key] for k in KINDS}
            fmt = "{:.3f}" if key == "rms_tau_nm" else "{:.4f}"
            line = (f"| {name} | {label} | " + " | ".join(fmt.format(v[k]) for k in KINDS)
                    + f" | {improvement_pct(v['tdarc'], v['tdc']):+.1f} %"
                    + f" | {improvement_pct(v['tdarc'], v['artdc']):+.1f} % |")
            if paper is not None and paper_imp is not None and p_name in paper["tdc"]:
                pv = {k: paper[k][p_name][key] for k in KINDS}
                pfmt = "{:.3f}"
                line += (" " + " | ".join(pfmt.format(pv[k]) for k in KINDS)
                         + f" | {paper_imp['vs_tdc']['joints'][p_name][key]:+.1f} %"
                         + f" | {paper_imp['vs_artdc']['joints'][p_name][key]:+.1f} % |")
            lines.append(line)
    return "\n".join(lines) + "\n"


def minimum_line(results: dict[str, dict[str, Any]], scenario: str, side: str = "r") -> str:
    """The paper's headline: TDARC's minimum improvement over the joints, ours beside its."""
    ours = improvements({k: {n: m for n, m in results[k]["joints"].items()
                             if n.startswith(side)} for k in KINDS})
    paper = paper_values(scenario)
    theirs = improvements(paper) if paper is not None else None
    parts = []
    for key, label in METRICS[:2]:
        for other in ("tdc", "artdc"):
            text = f"{label} vs {other.upper()} {ours[f'vs_{other}']['min'][key]:+.1f} %"
            if theirs is not None:
                text += f" (paper {theirs[f'vs_{other}']['min'][key]:+.1f} %)"
            parts.append(text)
    leg = "right" if side == "r" else "left"
    return f"TDARC's minimum improvement over the {leg} leg's joints: " + "; ".join(parts)


def baseline_table(results: dict[str, dict[str, Any]], labels: list[str]) -> str:
    """Each baseline's RMS error and torque per joint, and TDARC's difference from it."""
    names = list(results["tdarc"]["joints"])
    lines = ["| joint | run | RMS error (deg) | TDARC vs it | RMS tau (N m) |",
             "|---|---|---|---|---|"]
    for name in names:
        ref = results["tdarc"]["joints"][name]["rms_error_deg"]
        lines.append(f"| {name} | tdarc | {ref:.4f} | | "
                     f"{results['tdarc']['joints'][name]['rms_tau_nm']:.3f} |")
        for label in labels:
            m = results[label]["joints"][name]
            lines.append(f"| {name} | {label} | {m['rms_error_deg']:.4f} |"
                         f" {improvement_pct(ref, m['rms_error_deg']):+.1f} % |"
                         f" {m['rms_tau_nm']:.3f} |")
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


def json_doc(results: dict[str, dict[str, Any]], scenario: str,
             labels: list[str]) -> dict[str, Any]:
    """``--json``'s document: the three laws, TDARC's improvements, the paper's, the
    baselines."""
    values = {k: results[k]["joints"] for k in KINDS}
    paper = paper_values(scenario)
    doc: dict[str, Any] = {
        "scenario": scenario,
        "controllers": {k: {"joints": results[k]["joints"]} for k in KINDS},
        "improvements": improvements(values),
        "runs": {k: {"cycles": results[k]["cycles"], "fault": results[k]["fault"],
                     "gains_max": results[k]["gains_max"]} for k in KINDS},
        "windows": {k: results[k]["windows"] for k in (*KINDS, *labels)},
        "paper": None if paper is None else {
            "controllers": {k: {"joints": paper[k]} for k in KINDS},
            "improvements": improvements(paper)},
    }
    if labels:
        doc["baselines"] = {b: {"joints": results[b]["joints"], "cycles": results[b]["cycles"],
                                "fault": results[b]["fault"]} for b in labels}
    return doc


def run(args: argparse.Namespace) -> int:
    import sim_joints.emulator  # noqa: F401  (without mujoco: one line naming the extra)
    from tdarc_hil.base.resources import resolve_named

    if args.scenario not in SCENARIOS:
        try:
            resolve_named(args.scenario, "scenarios")
        except TdarcError as err:
            raise ConfigError(f"--scenario {args.scenario!r}: one of {', '.join(SCENARIOS)}"
                              " or a scenario file") from err
    cfg, scenario = load_robot_and_scenario(args)
    seconds = scenario.duration_s if args.seconds is None else args.seconds
    if not seconds > 0:
        raise ConfigError(f"--seconds {seconds} must be > 0")
    out: Path | None = None
    if not args.no_plots:
        out = args.out or Path("out") / f"compare-{scenario.name}"
        try:
            out.mkdir(parents=True, exist_ok=True)
        except OSError as err:
            raise ConfigError(f"--out {out}: cannot create the folder: {err.strerror}") from err
    units = cfg.controller.adaptive_units.value
    c = cfg.controller
    law = ("the paper's literal law" if c == c.literal() else
           f"adaptive units {units}, dead zone {c.deadzone:g}, leakage"
           f" {list(c.leakage)}, beta_max {list(c.beta_max)}, c_max {c.c_max:g}")
    plant = "ideal plant" if cfg.plant == cfg.plant.ideal() else "the config's plant"
    title = f"{scenario.name}, {seconds:g} s, {law}"
    # the plots' processes import matplotlib and build the figures while the laws run,
    # then fill them in and draw them side by side
    with Plotter(0 if out is None else 3) as plotter:
        if out is not None:
            plotter.prepare(compare_layouts(scenario, out, title))
        results = run_all(args, seconds)
        labels = list(dict.fromkeys(b["label"] for b in args.baseline))
        pngs: list[Path] = []
        if out is not None:
            pngs = plot_compare({k: results[k]["series"] for k in KINDS}, scenario, out,
                                title, plotter=plotter)
    if args.json:
        print(json.dumps(json_doc(results, scenario.name, labels), indent=1))
        return 0 if all(r["fault"] is None for r in results.values()) else 1
    print(f"# {scenario.name}: TDC, ARTDC and TDARC, {seconds:g} s simulated each, lock-step,"
          f" same parameters ({max(r['wall_s'] for r in results.values()):.1f} s wall for the"
          f" slowest); {law}; {plant}")
    _print_text(results, scenario.name, seconds, labels)
    if pngs:
        print(f"wrote {', '.join(str(p) for p in pngs)}")
    return 0 if all(r["fault"] is None for r in results.values()) else 1


def _print_text(results: dict[str, dict[str, Any]], scenario: str, seconds: float,
                labels: list[str]) -> None:
    """The text report after its title line: the runs, Table I, the verdict, the windows and
    the baselines."""
    for k in KINDS:
        r = results[k]
        g = r["gains_max"]
        print(f"{k}: {r['cycles']} cycles, {'fault: ' + r['fault'] if r['fault'] else 'no fault'}"
              + (f", max c {g['c']:.3g}, max beta0_hat {g['beta0_hat']:.3g}"
                 if k != "tdc" and g else ""))
    print()
    print(table(results, scenario))
    print(minimum_line(results, scenario))
    print(verdict(results))
    print()
    print("The first and the last part of the run apart (a gain still adapting, or held by a"
          " bound, shows here):")
    print(window_table(results, seconds, labels))
    if labels:
        print()
        print("Baselines (TDARC vs it: positive where TDARC tracks better):")
        print(baseline_table(results, labels))
