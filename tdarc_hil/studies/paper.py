"""The academic example of Sections II-B and V-A: system (12) under TDC, ARTDC and TDARC.

The plant is ``m(t) qdd + b qd^2 |q| + k q = tau`` with ``m = 2 + 0.5 sin t``, ``k = 10``,
``q(0) = 0.1``, tracking ``q_d = sin 3t``. The controller (nominal ``mbar = 2``) samples the
plant every ``L`` seconds and holds its torque in between (zero-order hold); the plant is
integrated between samples by classical RK4 in steps of at most :data:`MAX_STEP_S` (0.5 ms;
``substeps`` overrides the count). The controller sees what a
robot's controller sees: the sampled position and velocity; ``qdd_L`` comes from backward
differences of the sampled positions over ``L``
(:class:`tdarc_hil.control.estimation.DelayEstimator`).

A run is *bounded* until ``|q|`` exceeds :data:`DIVERGENCE_LIMIT` or turns non-finite; the run
stops there.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from tdarc_hil.base.errors import ParameterError
from tdarc_hil.control.laws import JointController
from tdarc_hil.model.params import ControllerKind, ControlParams

#: |q| beyond this (or a non-finite q) counts as diverged.
DIVERGENCE_LIMIT = 1e3

#: The longest RK4 step of the plant between two controller samples (s).
MAX_STEP_S = 0.0005

M_NOMINAL = 2.0  # mbar
K_SPRING = 10.0
Q0 = 0.1


@dataclass(frozen=True, slots=True)
class AdaptiveSettings:
    """Section V-A's parameters of the adaptive-robust laws, "selected for parity"."""

    gamma: tuple[float, float] = (20.0, 20.0)
    eps: float = 0.1
    alpha: float = 1.0
    beta_init: tuple[float, float] = (0.01, 0.01)
    beta_lower: tuple[float, float] = (1e-4, 1e-4)


@dataclass(frozen=True, slots=True)
class RunResult:
    """One simulated run; ``t``, ``q``, ``e``, ``tau`` are sampled at the controller's rate."""

    controller: str
    kp: float
    kd: float
    L: float
    b: float
    T: float
    bounded: bool
    rms_error: float
    max_abs_error: float
    steps: int
    t: NDArray[np.float64]
    q: NDArray[np.float64]
    e: NDArray[np.float64]
    tau: NDArray[np.float64]
    c: NDArray[np.float64]
    #: (steps, 2): beta0_hat, beta1_hat of TDARC; ARTDC keeps c in column 0; unused by TDC.
    beta: NDArray[np.float64]

    def summary(self) -> dict[str, object]:
        """The run as the JSON object of ``tdarc-hil paper run --json``."""
        d = asdict(self)
        for key in ("t", "q", "e", "tau", "c", "beta"):
            del d[key]
        return d


def mass(t: float) -> float:
    """The true, time-varying mass of system (12)."""
    return 2.0 + 0.5 * math.sin(t)


def _accel(t: float, q: float, dq: float, tau: float, b: float) -> float:
    return (tau - b * dq * dq * abs(q) - K_SPRING * q) / mass(t)


def _rk4(t: float, q: float, dq: float, tau: float, b: float, h: float) -> tuple[float, float]:
    half = 0.5 * h
    k1q, k1v = dq, _accel(t, q, dq, tau, b)
    k2q, k2v = dq + half * k1v, _accel(t + half, q + half * k1q, dq + half * k1v, tau, b)
    k3q, k3v = dq + half * k2v, _accel(t + half, q + half * k2q, dq + half * k2v, tau, b)
    k4q, k4v = dq + h * k3v, _accel(t + h, q + h * k3q, dq + h * k3v, tau, b)
    return (
        q + h / 6.0 * (k1q + 2.0 * k2q + 2.0 * k3q + k4q),
        dq + h / 6.0 * (k1v + 2.0 * k2v + 2.0 * k3v + k4v),
    )


def make_controller(
    controller: str, kp: float, kd: float, adaptive: AdaptiveSettings | None = None
) -> JointController:
    """A one-joint controller with the example's nominal mass and Section V-A's settings."""
    a = adaptive if adaptive is not None else AdaptiveSettings()
    with warnings.catch_warnings():
        # Section V-A uses alpha = 1 "for parity"; the warning is for users' own configs.
        warnings.filterwarnings("ignore", message="alpha = ", category=UserWarning)
        params = ControlParams.build(
            controller, 1, mbar=M_NOMINAL, kp=kp, kd=kd, q_lyap=1.0, eps=a.eps, alpha=a.alpha,
            gamma=a.gamma, beta_lower=a.beta_lower, beta_init=a.beta_init,
        )
    return JointController(params)


def simulate(
    controller: str = "tdc",
    *,
    kp: float,
    kd: float,
    L: float = 0.001,
    b: float = 1.0,
    T: float = 10.0,
    substeps: int | None = None,
    adaptive: AdaptiveSettings | None = None,
) -> RunResult:
    """Simulate system (12) for ``T`` seconds under one controller sampled every ``L``."""
    for name, value in (("L", L), ("T", T)):
        if not (math.isfinite(value) and value > 0.0):
            raise ParameterError(f"{name} = {value!r} must be a finite number > 0")
    if not (math.isfinite(b) and b >= 0.0):
        raise ParameterError(f"b = {b!r} must be a finite number >= 0")
    if substeps is None:
        substeps = max(1, math.ceil(L / MAX_STEP_S - 1e-9))
    if substeps < 1:
        raise ParameterError(f"substeps = {substeps!r} must be >= 1")
    ctrl = make_controller(controller, kp, kd, adaptive)
    steps = round(T / L)
    t_log = np.zeros(steps)
    q_log = np.zeros(steps)
    e_log = np.zeros(steps)
    tau_log = np.zeros(steps)
    c_log = np.zeros(steps)
    beta_log = np.zeros((steps, 2))
    q_meas = np.zeros(1)
    dq_meas = np.zeros(1)
    qd = np.zeros(1)
    dqd = np.zeros(1)
    ddqd = np.zeros(1)
    q, dq = Q0, 0.0
    h = L / substeps
    bounded = True
    done = 0
    for k in range(steps):
        t = k * L
        q_meas[0], dq_meas[0] = q, dq
        qd[0], dqd[0], ddqd[0] = math.sin(3 * t), 3 * math.cos(3 * t), -9 * math.sin(3 * t)
        tau_arr = ctrl.update(q_meas, dq_meas, qd, dqd, ddqd, L)
        ctrl.applied(tau_arr)  # no saturation in the example: applied = commanded
        tau = float(tau_arr[0])
        t_log[k], q_log[k], e_log[k], tau_log[k] = t, q, qd[0] - q, tau
        c_log[k] = ctrl.state.c
        beta_log[k] = ctrl.state.beta
        done = k + 1
        if not (math.isfinite(q) and abs(q) <= DIVERGENCE_LIMIT and math.isfinite(tau)):
            bounded = False
            break
        for i in range(substeps):
            q, dq = _rk4(t + i * h, q, dq, tau, b, h)
    if bounded and not (math.isfinite(q) and abs(q) <= DIVERGENCE_LIMIT):
        bounded = False
    # Over the samples within the divergence limit: finite even for a diverged run.
    inside = np.abs(q_log[:done]) <= DIVERGENCE_LIMIT
    e_valid = e_log[:done][inside]
    rms = float(np.sqrt(np.mean(e_valid**2))) if e_valid.size else math.nan
    max_abs = float(np.max(np.abs(e_valid))) if e_valid.size else math.nan
    return RunResult(
        controller=ControllerKind(controller).value, kp=kp, kd=kd, L=L, b=b, T=T,
        bounded=bounded, rms_error=rms, max_abs_error=max_abs, steps=done,
        t=t_log[:done], q=q_log[:done], e=e_log[:done], tau=tau_log[:done], c=c_log[:done],
        beta=beta_log[:done],
    )


@dataclass(frozen=True, slots=True)
class PaperScenario:
    """One curve of Fig. 1 or Fig. 2."""

    label: str
    controller: str
    kp: float
    kd: float
    L: float
    b: float


@dataclass(frozen=True, slots=True)
class FigureSpec:
    """A figure's scenarios, from ``configs/paper/fig1.toml`` or ``fig2.toml``."""

    title: str
    T: float
    scenarios: tuple[PaperScenario, ...]


def load_figure(path: str | Path) -> FigureSpec:
    """Load a figure's scenario file (strict: unknown keys and bad values are errors)."""
    from tdarc_hil.base.inputs import Table, read_toml

    top = Table(read_toml(path, what="figure"), path)
    title = top.string("title")
    T = top.number("T", gt=0.0, le=600.0)
    scenarios = []
    for sec in top.tables("scenarios"):
        sc = PaperScenario(
            label=sec.string("label"),
            controller=sec.choice("controller", ControllerKind).value,
            kp=sec.number("kp", gt=0.0),
            kd=sec.number("kd", gt=0.0),
            L=sec.number("L", gt=0.0, le=1.0),
            b=sec.number("b", ge=0.0),
        )
        sec.done()
        scenarios.append(sc)
    top.done()
    return FigureSpec(title, T, tuple(scenarios))


def run_figure(spec: FigureSpec) -> list[tuple[PaperScenario, RunResult]]:
    """Simulate every scenario of a figure."""
    return [
        (sc, simulate(sc.controller, kp=sc.kp, kd=sc.kd, L=sc.L, b=sc.b, T=spec.T))
        for sc in spec.scenarios
    ]


def figure_table(results: list[tuple[PaperScenario, RunResult]]) -> str:
    """A Markdown table: scenario, parameters, bounded or diverged, RMS error."""
    rows = [
        "| scenario | controller | KP | KD | L (s) | b | result | RMS error (rad) |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for sc, r in results:
        outcome = "bounded" if r.bounded else f"diverged at t = {r.t[-1]:.3f} s"
        rms = f"{r.rms_error:.4g}" if r.bounded else "-"
        rows.append(
            f"| {sc.label} | {r.controller.upper()} | {sc.kp:g} | {sc.kd:g} | {sc.L:g} |"
            f" {sc.b:g} | {outcome} | {rms} |"
        )
    return "\n".join(rows) + "\n"


def plot_figure(
    spec: FigureSpec, results: list[tuple[PaperScenario, RunResult]], png: Path
) -> None:
    """Tracking error against time per scenario; log scale of |e| where a run diverges."""
    from tdarc_hil.analysis.plots import pyplot

    plt = pyplot()
    n = len(results)
    fig, axes = plt.subplots(n, 1, figsize=(8, 1.9 * n + 0.6), sharex=True, squeeze=False)
    for ax, (sc, r) in zip(axes[:, 0], results, strict=True):
        if r.bounded:
            ax.plot(r.t, r.e, lw=0.8)
            ax.set_ylabel("e (rad)")
        else:
            inside = np.abs(r.q) <= DIVERGENCE_LIMIT  # up to where the run was stopped
            ax.semilogy(r.t[inside], np.maximum(np.abs(r.e[inside]), 1e-12), lw=0.8,
                        color="tab:red")
            ax.set_ylabel("|e| (rad)")
        state = "bounded" if r.bounded else "diverged"
        ax.set_title(
            f"{sc.label}: {r.controller.upper()}, KP={sc.kp:g}, KD={sc.kd:g}, L={sc.L:g} s,"
            f" b={sc.b:g}: {state}",
            fontsize=9,
        )
        ax.grid(True, alpha=0.3)
        ax.set_xlim(0.0, spec.T)
    axes[-1, 0].set_xlabel("t (s)")
    fig.suptitle(spec.title)
    fig.tight_layout()
    from tdarc_hil.base.outputs import atomic_output

    try:
        with atomic_output(png, what="figure") as f:  # complete or not at all, no symlink
            fig.savefig(f, dpi=110, format="png")
    finally:
        plt.close(fig)
