"""The fidelity study of docs/fidelity.md: the three laws on the emulator's physics, fast.

The daemon's path (daemon + emulator over the in-process CAN bus, ``tdarc-hil compare``) costs
about 0.4 ms of CPU per simulated millisecond here. For sweeps this script runs the same pieces
without the bus: the emulator's physics and drive model (:mod:`sim_joints.physics`,
:mod:`sim_joints.drive`), its boards' encoder model (noise, quantisation), the protocol's
position (1 urad) and torque (5 mN m) resolution, the daemon's per-leg
:class:`~tdarc_hil.control.laws.JointController` with its delay estimator and the torque envelope,
in the same order as the lock-step chain: the state sampled after physics step k is answered,
the torque computed from it acts during step k + 1. ``validate`` compares it with the daemon
path on one run; every headline number of docs/fidelity.md is also given by the real commands.

Besides what the daemon records it measures the TDE error ``sigma = qdd - u`` of eq. (19)
(``qdd`` from the true joint velocities over the period the torque acts).

    python -m benchmarks.fidelity_study run --kind tdarc --units deg --seconds 30
    python -m benchmarks.fidelity_study validate
    python -m benchmarks.fidelity_study plant --seconds 30
    python -m benchmarks.fidelity_study units --seconds 30
    python -m benchmarks.fidelity_study noise-floor
    python -m benchmarks.fidelity_study safeguards --seconds 30

Runs go to parallel processes (``--jobs``, default 2). Output: Markdown on stdout, JSON with
``--json PATH``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
import time
from collections.abc import Iterable
from concurrent.futures import ProcessPoolExecutor
from typing import Any

import numpy as np
from numpy.typing import NDArray

from tdarc_hil.base.resources import config_path, resolve_named
from tdarc_hil.control.estimation import DelayEstimator
from tdarc_hil.control.laws import Branch, JointController
from tdarc_hil.control.safety import JointLimits, limit_torque
from tdarc_hil.model.config import RobotConfig, load_robot
from tdarc_hil.model.params import AdaptiveUnits, ControllerKind
from tdarc_hil.model.scenario import Scenario, default_joints

#: The shipped robot's joints (configs/ccub.toml), the order of every per-joint array.
JOINT_NAMES = default_joints().names

FloatArray = NDArray[np.float64]
KINDS = ("tdc", "artdc", "tdarc")
_POS_LSB = 1e-6
_TAU_LSB = 0.005


@dataclasses.dataclass
class Case:
    """One run: a robot config variant, a scenario, a law, a length and a seed."""

    label: str
    kind: str
    scenario: str = "s1-slow"
    seconds: float = 30.0
    seed: int = 0
    units: str | None = None  # None: the config's
    literal: bool = False
    plant: dict[str, float] | None = None  # None: the config's; {} ideal; keys override
    controller: dict[str, Any] | None = None  # overrides of [controller]
    keep: bool = False  # keep the time series (for plots)
    stream: str | None = None  # append one JSON line per simulated minute to this file


def robot_for(case: Case) -> RobotConfig:
    cfg = load_robot(config_path("ccub.toml")).with_controller(ControllerKind(case.kind))
    if case.literal:
        cfg = cfg.with_literal_law()
    if case.units is not None:
        cfg = cfg.with_adaptive_units(AdaptiveUnits(case.units))
    if case.controller:
        ctrl = dataclasses.replace(cfg.controller, **case.controller)
        cfg = dataclasses.replace(cfg, controller=ctrl)
    if case.plant is not None:
        base = cfg.plant.ideal() if "ideal" in case.plant else cfg.plant
        over = {k: v for k, v in case.plant.items() if k != "ideal"}
        cfg = cfg.with_plant(dataclasses.replace(base, **over))
    return cfg


def simulate(case: Case) -> dict[str, Any]:  # noqa: PLR0912, PLR0915 - one loop in one piece
    """Run one case; metrics (and the time series if ``case.keep``)."""
    from sim_joints.boards import JointBoard
    from sim_joints.core import drives_of, physics_for

    cfg = robot_for(case)
    scen = Scenario.load(resolve_named(case.scenario, "scenarios"),
                         q_min_rad=[j.q_min_rad for j in cfg.joints],
                         q_max_rad=[j.q_max_rad for j in cfg.joints])
    if case.seconds > scen.duration_s:
        scen = scen.repeated(case.seconds) if hasattr(scen, "repeated") else scen
    drives = drives_of(cfg, case.seed)
    phys = physics_for(cfg, None, drives)
    seeds = np.random.SeedSequence(case.seed).spawn(len(JOINT_NAMES) + 1)
    boards = [JointBoard(1, 0, 0, j.tau_max_nm, 1.0, 1.0, 0.0, cfg.boards.encoder_counts_per_rev,
                         noise_rad=cfg.plant.encoder_noise_rad,
                         rng=np.random.default_rng(seeds[i]))
              for i, j in enumerate(cfg.joints)]
    first = scen.phase_at(0.0)
    phys.set_payload(first.payload)
    phys.reset(scen.home_q_rad, mode=first.mode)
    if drives is not None:
        drives.reset()
    legs = []
    c = cfg.controller
    for li, leg in enumerate(cfg.legs):
        params = cfg.leg_params[li]
        est = DelayEstimator(len(leg.joints), cfg.safety.velocity_cutoff_hz, c.accel_cutoff_hz)
        limits = JointLimits.of(leg.joints)
        legs.append((slice(3 * li, 3 * li + 3), JointController(params, est), limits))
    dt = cfg.period_s
    n = round(case.seconds / dt)
    e_log = np.zeros((n, 6))
    tau_log = np.zeros((n, 6))
    sig_log = np.zeros((n, 6))
    g_log = np.zeros((n, len(legs), 5))  # beta0, beta1, c, ||s||, ||xi||
    bound = np.zeros((n, len(legs)), dtype=np.int8)  # an upper bound hit
    branches = np.zeros((len(legs), 4), dtype=np.int64)
    q_meas = np.zeros(6)
    tau_cmd = np.zeros(6)
    u = np.zeros(6)
    dq_prev = phys.dq_rad_s
    phases = scen.phases
    pi = 0
    traj = None
    fault = None
    t0 = time.perf_counter()
    minute = round(60.0 / dt)
    for k in range(n):
        t = k * dt
        for j, b in enumerate(boards):
            b.set_joint_state(float(phys.q_rad[j]), 0.0)
            q_meas[j] = round(b.measured_q_rad() / _POS_LSB) * _POS_LSB
        if traj is None:
            traj = scen.smooth_start(q_meas.copy(), 0.0)
        q_d, dq_d, ddq_d = traj.desired(t)
        e_log[k] = q_d - q_meas  # as the daemon records it: from the measured position
        for li, (sel, ctrl, limits) in enumerate(legs):
            tau_l = ctrl.tau_applied.copy()
            tau = ctrl.update(q_meas[sel], None, q_d[sel], dq_d[sel], ddq_d[sel], dt)
            if not np.all(np.isfinite(tau)):
                fault = f"non-finite torque at t = {t:.3f} s"
                break
            out = tau_cmd[sel]
            limit_torque(limits, tau, q_meas[sel], ctrl.estimator.velocity, out)
            # the torque frame's resolution
            np.round(out / _TAU_LSB, out=out)
            out *= _TAU_LSB
            ctrl.applied(out)
            st = ctrl.state
            g_log[k, li] = (st.beta[0], st.beta[1], st.c, st.s_norm, st.xi_norm)
            bound[k, li] = st.upper_bound_hit
            branches[li, int(st.branch)] += 1
            # u of eq. (13) from tau = tau_L - Mbar qdd_L + Mbar u (nan before the law runs)
            u[sel] = ((tau - tau_l) / ctrl.params.mbar + ctrl.estimator.accel_delayed
                      if ctrl.ready else np.nan)
        if fault:
            break
        tau_log[k] = tau_cmd
        if case.stream is not None and (k + 1) % minute == 0:
            _stream_minute(case.stream, k + 1 - minute, k + 1, dt, e_log, tau_log, g_log, bound,
                           time.perf_counter() - t0)
        if pi + 1 < len(phases) and t >= phases[pi + 1].t0_s:
            while pi + 1 < len(phases) and t >= phases[pi + 1].t0_s:
                pi += 1
            phys.set_mode(phases[pi].mode)
            phys.set_payload(phases[pi].payload)
        # the boards' saturation, then the drive and one period of physics
        motor = np.clip(tau_cmd, -np.array([j.tau_max_nm for j in cfg.joints]),
                        np.array([j.tau_max_nm for j in cfg.joints]))
        if drives is not None:
            motor = drives.delayed(motor, 1)
        phys.step(motor)
        dq = phys.dq_rad_s
        sig_log[k] = (dq - dq_prev) / dt - u  # sigma = qdd - u, eq. (19)
        dq_prev = dq
    wall = time.perf_counter() - t0
    done = k + 1 if fault is None else k
    return summarize(case, cfg, scen, e_log[:done], tau_log[:done], g_log[:done],
                     bound[:done], branches, fault, wall, dt, sig_log[:done])


def _stream_minute(path: str, a: int, b: int, dt: float, e: FloatArray, tau: FloatArray,
                   g: FloatArray, bound: NDArray[np.int8], wall_s: float) -> None:
    """One line per simulated minute: RMS error and torque per joint, the gains' extremes."""
    e_deg = np.degrees(e[a:b, :3])
    line = {"t0_s": a * dt, "t1_s": b * dt, "wall_s": wall_s,
            "rms_error_deg": np.sqrt(np.mean(e_deg ** 2, axis=0)).tolist(),
            "max_abs_error_deg": np.max(np.abs(e_deg), axis=0).tolist(),
            "rms_tau_nm": np.sqrt(np.mean(tau[a:b, :3] ** 2, axis=0)).tolist(),
            "c_max": float(g[a:b, 0, 2].max()), "beta0_end": float(g[b - 1, 0, 0]),
            "beta1_end": float(g[b - 1, 0, 1]), "at_upper_s": float(bound[a:b, 0].sum() * dt),
            "finite": bool(np.isfinite(e[a:b]).all() and np.isfinite(tau[a:b]).all())}
    with open(path, "a") as f:
        f.write(json.dumps(line) + "\n")


def summarize(case: Case, cfg: RobotConfig, scen: Scenario, e: FloatArray, tau: FloatArray,
              g: FloatArray, bound: NDArray[np.int8], branches: NDArray[np.int64],
              fault: str | None, wall: float, dt: float,
              sigma: FloatArray) -> dict[str, Any]:
    t = np.arange(e.shape[0]) * dt
    e_deg = np.degrees(e)

    def joint_table(sel: NDArray[np.bool_]) -> dict[str, dict[str, float]]:
        return {name: {"rms_error_deg": float(np.sqrt(np.mean(e_deg[sel, j] ** 2))),
                       "max_abs_error_deg": float(np.max(np.abs(e_deg[sel, j]))),
                       "rms_tau_nm": float(np.sqrt(np.mean(tau[sel, j] ** 2)))}
                for j, name in enumerate(JOINT_NAMES[:3])}

    everything = np.ones(t.size, dtype=bool)
    out: dict[str, Any] = {
        "label": case.label, "kind": case.kind, "scenario": case.scenario,
        "seconds": float(t[-1] + dt) if t.size else 0.0, "seed": case.seed,
        "units": cfg.controller.adaptive_units.value, "fault": fault, "wall_s": wall,
        "joints": joint_table(everything),
        "c_max": float(g[:, 0, 2].max()) if g.size else math.nan,
        "c_end": float(g[-1, 0, 2]) if g.size else math.nan,
        "beta0_end": float(g[-1, 0, 0]) if g.size else math.nan,
        "beta1_end": float(g[-1, 0, 1]) if g.size else math.nan,
        "s_rms": float(np.sqrt(np.mean(g[:, 0, 3] ** 2))) if g.size else math.nan,
        "xi_rms": float(np.sqrt(np.mean(g[:, 0, 4] ** 2))) if g.size else math.nan,
        "upper_bound_s": float(bound[:, 0].sum() * dt),
        "branches": {b.name: int(branches[0, int(b)]) for b in Branch},
        "sigma_rms": [float(np.sqrt(np.nanmean(sigma[:, j] ** 2))) for j in range(3)]
        if t.size else [],
        "tau_jump_rms_nm": float(np.sqrt(np.mean(np.diff(tau[:, :3], axis=0) ** 2)))
        if t.size > 1 else math.nan,
        "config": {"controller": {k: (list(v) if isinstance(v, tuple) else
                                      (v.value if hasattr(v, "value") else v))
                                  for k, v in dataclasses.asdict(cfg.controller).items()},
                   "plant": dataclasses.asdict(cfg.plant)},
    }
    if scen.phases and len(scen.phases) > 1:
        phases = []
        for i, ph in enumerate(scen.phases):
            t1 = scen.phases[i + 1].t0_s if i + 1 < len(scen.phases) else math.inf
            sel = (t >= ph.t0_s) & (t < t1)
            if sel.any():
                phases.append({"name": ph.name, "t0": ph.t0_s, "joints": joint_table(sel)})
        out["phases"] = phases
    minute = round(60.0 / dt)
    if t.size >= 2 * minute:
        out["first_minute"] = joint_table(t < 60.0)
        out["last_minute"] = joint_table(t >= t[-1] - 60.0)
    if case.keep:
        step = 10
        out["series"] = {"t": t[::step].tolist(), "e_deg": e_deg[::step, :3].tolist(),
                         "tau": tau[::step, :3].tolist(), "c": g[::step, 0, 2].tolist(),
                         "beta0": g[::step, 0, 0].tolist(), "beta1": g[::step, 0, 1].tolist(),
                         "s_norm": g[::step, 0, 3].tolist()}
    return out


def noise_floor(noise_rad: float, counts_per_rev: int, seconds: float = 60.0,
                seed: int = 0) -> dict[str, float]:
    """||s||, ||xi|| and |qdd_L| that encoder noise alone makes on a joint at rest (3 joints,
    the daemon's estimator and the config's KP, KD, Q; e and de in degrees)."""
    cfg = load_robot(config_path("ccub.toml"))
    c = cfg.controller
    params = c.params(ControllerKind.TDARC, 3)
    est = DelayEstimator(3, cfg.safety.velocity_cutoff_hz, c.accel_cutoff_hz)
    rng = np.random.default_rng(seed)
    lsb = 2 * math.pi / counts_per_rev
    n = round(seconds / cfg.period_s)
    s_norm = np.zeros(n)
    xi_norm = np.zeros(n)
    acc = np.zeros(n)
    k_deg = 180.0 / math.pi
    q0 = rng.uniform(0.0, lsb, 3)  # the pose within a count
    for k in range(n):
        q = np.round((q0 + noise_rad * rng.standard_normal(3)) / lsb) * lsb
        q = np.round(q / _POS_LSB) * _POS_LSB
        est.update(q, cfg.period_s)
        if not est.ready:
            continue
        xi = k_deg * np.concatenate([-(q - q0), -est.velocity])
        s = params.btp @ xi
        s_norm[k] = np.linalg.norm(s)
        xi_norm[k] = np.linalg.norm(xi)
        acc[k] = abs(est.accel_delayed[0])
    sel = slice(3, None)
    return {"noise_rad": noise_rad, "counts_per_rev": counts_per_rev,
            "s_rms_deg": float(np.sqrt(np.mean(s_norm[sel] ** 2))),
            "s_p99_deg": float(np.percentile(s_norm[sel], 99)),
            "s_max_deg": float(s_norm[sel].max()),
            "xi_rms_deg": float(np.sqrt(np.mean(xi_norm[sel] ** 2))),
            "qdd_rms": float(np.sqrt(np.mean(acc[sel] ** 2)))}


def noise_floor_table() -> str:
    rows = ["| encoder | noise (rad RMS) | RMS ||s|| (deg) | p99 ||s|| | max ||s|| |"
            " RMS ||xi|| (deg, deg/s) | RMS qdd_L noise (rad/s^2) |",
            "|---|---|---|---|---|---|---|"]
    for counts, noise in ((1 << 19, 0.0), (1 << 19, 1.2e-5), (1 << 19, 5e-5),
                          (1 << 19, 2e-4), (1 << 16, 0.0), (1 << 14, 0.0)):
        r = noise_floor(noise, counts)
        rows.append(f"| 2^{int(math.log2(counts))} | {noise:g} | {r['s_rms_deg']:.4f} |"
                    f" {r['s_p99_deg']:.4f} | {r['s_max_deg']:.4f} | {r['xi_rms_deg']:.3f} |"
                    f" {r['qdd_rms']:.1f} |")
    return "\n".join(rows)


def run_cases(cases: Iterable[Case], jobs: int) -> list[dict[str, Any]]:
    cases = list(cases)
    if jobs <= 1:
        return [simulate(c) for c in cases]
    with ProcessPoolExecutor(max_workers=jobs) as pool:
        return list(pool.map(simulate, cases))


def rms_row(r: dict[str, Any]) -> str:
    j = r["joints"]
    rms = " / ".join(f"{j[n]['rms_error_deg']:.4f}" for n in JOINT_NAMES[:3])
    tau = " / ".join(f"{j[n]['rms_tau_nm']:.2f}" for n in JOINT_NAMES[:3])
    fault = r["fault"] or ""
    return (f"| {r['label']} | {r['kind']} | {rms} | {tau} | {r['c_max']:.3g} | {r['c_end']:.3g}"
            f" | {r['s_rms']:.3g} | {r['upper_bound_s']:.1f} | {fault} |")


HEADER = ("| case | law | RMS error hip / knee / ankle (deg) | RMS tau (N m) | max c | c at end"
          " | RMS ||s|| | s at upper bound | fault |\n|---|---|---|---|---|---|---|---|---|")


def safeguard_grid(args: argparse.Namespace, plant: dict[str, float] | None) -> list[Case]:
    """Degree units under the default plant noise, each safeguard alone and together."""
    phi = math.sqrt(5e-5 / (4.0**2 - 1.0))  # eq. (35) with the paper's eps and alpha
    grid: list[tuple[str, dict[str, Any]]] = [
        ("none", {}),
        (f"deadzone {phi:.2g} (35)", {"deadzone": phi}),
        ("deadzone 0.035 (noise p99)", {"deadzone": 0.035}),
        ("leakage 0.01", {"leakage": (0.01, 0.01)}),
        ("leakage 0.1", {"leakage": (0.1, 0.1)}),
        ("beta_max 7", {"beta_max": (7.0, 7.0)}),
        ("dz (35) + leak 0.01 + max 7",
         {"deadzone": phi, "leakage": (0.01, 0.01), "beta_max": (7.0, 7.0)}),
        ("dz (35) + leak 0.1 + max 7",
         {"deadzone": phi, "leakage": (0.1, 0.1), "beta_max": (7.0, 7.0)}),
    ]
    cases = []
    for label, ctrl in grid:
        for kind in ("artdc", "tdarc"):
            cases.append(Case(label, kind, args.scenario, args.seconds, args.seed, "deg",
                              False, plant, controller=ctrl))
    cases.append(Case("-", "tdc", args.scenario, args.seconds, args.seed, "deg", False, plant))
    return cases


def validate(args: argparse.Namespace) -> int:
    """The same case through this loop and through the daemon + emulator (in-process bus)."""
    from tdarc_hil.cli.commands.compare import whole_run_metrics
    from tdarc_hil.service.inprocess import run_in_process

    case = Case("validate", args.kind, args.scenario, args.seconds, args.seed, args.units,
                args.literal, {"ideal": 1.0} if args.ideal_plant else None)
    fast = simulate(case)
    cfg = robot_for(case)
    scen = Scenario.load(resolve_named(case.scenario, "scenarios"),
                         q_min_rad=[j.q_min_rad for j in cfg.joints],
                         q_max_rad=[j.q_max_rad for j in cfg.joints])
    t0 = time.perf_counter()
    res = run_in_process(cfg, scen, case.seconds, seed=case.seed)
    wall = time.perf_counter() - t0
    daemon = whole_run_metrics(res.recorder, JOINT_NAMES)
    gains = res.recorder.view("gains")
    print("| path | RMS error hip / knee / ankle (deg) | RMS tau (N m) | max c | wall (s) |")
    print("|---|---|---|---|---|")
    for label, joints, cmax, w in (("this loop", fast["joints"], fast["c_max"], fast["wall_s"]),
                                   ("daemon + emulator", daemon,
                                    float(gains[:, 0, 2].max()), wall)):
        rms = " / ".join(f"{joints[n]['rms_error_deg']:.4f}" for n in JOINT_NAMES[:3])
        tau = " / ".join(f"{joints[n]['rms_tau_nm']:.3f}" for n in JOINT_NAMES[:3])
        print(f"| {label} | {rms} | {tau} | {cmax:.3g} | {w:.1f} |")
    return 0


def main(argv: list[str] | None = None) -> int:  # noqa: PLR0912 - one branch per study
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("what", choices=["run", "validate", "plant", "units", "noise-floor",
                                     "safeguards"])
    ap.add_argument("--kind", choices=KINDS, default="tdarc")
    ap.add_argument("--scenario", default="s1-slow")
    ap.add_argument("--seconds", type=float, default=30.0)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--units", choices=["rad", "deg"], default=None)
    ap.add_argument("--literal", action="store_true")
    ap.add_argument("--ideal-plant", action="store_true")
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--json", default=None)
    ap.add_argument("--stream", default=None,
                    help="run: append one JSON line per simulated minute to this file")
    args = ap.parse_args(argv)
    plant = {"ideal": 1.0} if args.ideal_plant else None
    cases: list[Case] = []
    if args.what == "run":
        cases = [Case(args.kind, args.kind, args.scenario, args.seconds, args.seed, args.units,
                      args.literal, plant, stream=args.stream)]
    elif args.what == "plant":
        alone = [("ideal", {}), ("torque lag 2 ms", {"torque_lag_s": 0.002}),
                 ("torque lag 5 ms", {"torque_lag_s": 0.005}),
                 ("+1 period delay", {"transport_delay_periods": 1}),
                 ("+2 periods delay", {"transport_delay_periods": 2}),
                 ("noise 1.2e-5 rad", {"encoder_noise_rad": 1.2e-5}),
                 ("noise 5e-5 rad", {"encoder_noise_rad": 5e-5}),
                 ("Stribeck +1 N m", {"stribeck_nm": 1.0}),
                 ("ripple 0.2 N m", {"ripple_nm": 0.2}),
                 ("ripple 1 N m", {"ripple_nm": 1.0}),
                 ("default plant", None)]
        for label, over in alone:
            for kind in KINDS:
                p = None if over is None else {"ideal": 1.0, **over}
                cases.append(Case(label, kind, args.scenario, args.seconds, args.seed,
                                  args.units, args.literal, p))
    elif args.what == "units":
        for units in ("rad", "deg"):
            for label, p in (("ideal plant", {"ideal": 1.0}), ("default plant", None)):
                for kind in KINDS:
                    cases.append(Case(f"{units}, literal, {label}", kind, args.scenario,
                                      args.seconds, args.seed, units, True, p))
    elif args.what == "noise-floor":
        print(noise_floor_table())
        return 0
    elif args.what == "safeguards":
        cases = safeguard_grid(args, plant)
    if args.what == "validate":
        return validate(args)
    results = run_cases(cases, args.jobs)
    print(HEADER)
    for r in results:
        print(rms_row(r))
    if args.json:
        with open(args.json, "w") as f:
            json.dump(results, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
