"""PNG plots of a run in the manner of the paper's Figs. 5-7 and 9-10.

Every panel has its quantity and unit on the y axis. When the two legs ran identically (the
emulated cCub is symmetric and both legs follow the same trajectory, so they usually do) the
figures show one leg's panels and say that the other's are the same; when they differ (a fault
injected on one leg, different controllers, a real robot) both legs are drawn.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from drivers.protocol import JOINTS_PER_LEG
from tdarc_hil.analysis.record import RunRecorder
from tdarc_hil.base.extras import require
from tdarc_hil.model.scenario import Scenario

#: Panel labels of the gains figure, in :data:`tdarc_hil.analysis.record.GAIN_NAMES` order.
#: ``c`` (and so each beta) is an acceleration: ``alpha Mbar c sig(s)`` is the robust torque.
GAIN_LABELS = ("beta0_hat (rad/s^2)", "beta1_hat (rad/s^2 / ||xi||)", "c (rad/s^2)")
#: Two legs' traces that differ by less than this (relative to their peak) are "the same".
MIRROR_RTOL = 1e-6
#: Points per line at most; longer runs are decimated for the plots.
MAX_POINTS = 200_000


def pyplot() -> Any:
    """matplotlib's pyplot on the Agg backend (no display needed)."""
    require("matplotlib", "plotting").use("Agg")
    return require("matplotlib.pyplot", "plotting")


def _finish(plt: Any, fig: Any, title: str, path: Path) -> Path:
    """Title, lay out, write ``path`` (100 dpi) and close one figure; the path written."""
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def _phase_lines(ax: Any, scenario: Scenario) -> None:
    for ph in scenario.phases[1:]:
        ax.axvline(ph.t0_s, color="0.6", lw=0.6, ls="--")


def _same(a: NDArray[Any], b: NDArray[Any]) -> bool:
    peak = max(float(np.max(np.abs(a), initial=0.0)), float(np.max(np.abs(b), initial=0.0)))
    return bool(np.all(np.abs(a - b) <= MIRROR_RTOL * peak + 1e-12))


def legs_mirror(rec: RunRecorder) -> bool:
    """Whether both legs ran identically: positions, set-points, torques and gains."""
    n = rec.view("q").shape[1] // 2
    gains = rec.view("gains")
    if gains.shape[1] != 2 or rec.n == 0:
        return False
    return all(_same(rec.view(k)[:, :n], rec.view(k)[:, n:]) for k in ("q", "q_d", "tau")) \
        and _same(gains[:, 0], gains[:, 1])


def plot_run(rec: RunRecorder, scenario: Scenario, out: Path, title: str,
             leg_names: tuple[str, ...] = ("right", "left")) -> list[Path]:
    """Tracking error and torque per joint, and the switching gains per leg; returns the PNGs.

    Raises
    ------
    MissingExtraError
        matplotlib is not installed (``pip install 'tdarc-hil[plots]'``).
    """
    plt = pyplot()
    step = max(1, rec.n // MAX_POINTS)  # a long run is drawn from every step-th cycle
    t = rec.view("t_s")[::step]
    e_deg = np.degrees(rec.view("q_d") - rec.view("q"))[::step]
    tau = rec.view("tau")[::step]
    gains = rec.view("gains")[::step]
    mirror = len(leg_names) == 2 and legs_mirror(rec)
    n_legs = 1 if mirror else gains.shape[1]
    note = f" ({leg_names[1]} leg identical)" if mirror else ""
    per_leg = JOINTS_PER_LEG
    names = scenario.joints.names  # the robot's joint table, as the run's scenario read it
    written = []

    for values, ylabel, color, what, fname in (
        (e_deg, "e = q_d - q (deg)", "tab:blue", "tracking error", "tracking_error.png"),
        (tau, "tau (N m)", "tab:orange", "commanded torque", "torque.png"),
    ):
        fig, axes = plt.subplots(per_leg, n_legs, figsize=(5.5 * n_legs + 0.5, 7),
                                 sharex=True, squeeze=False)
        for j, name in enumerate(names[: per_leg * n_legs]):
            ax = axes[j % per_leg, j // per_leg]
            ax.plot(t, values[:, j], lw=0.6, color=color)
            ax.set_title(name, fontsize=9)
            ax.set_ylabel(ylabel)
            ax.grid(True, alpha=0.3)
            _phase_lines(ax, scenario)
        for ax in axes[-1]:
            ax.set_xlabel("t (s)")
        written.append(_finish(plt, fig, f"{title}: {what}{note}", out / fname))

    fig, axes = plt.subplots(3, n_legs, figsize=(5.5 * n_legs + 0.5, 7), sharex=True,
                             squeeze=False)
    for li, leg in enumerate(leg_names[:n_legs]):
        for row, label in enumerate(GAIN_LABELS):
            ax = axes[row, li]
            ax.plot(t, gains[:, li, row], lw=0.8, color="tab:green")
            ax.set_title(f"{leg} leg: {label.split()[0]}", fontsize=9)
            ax.set_ylabel(label)
            ax.grid(True, alpha=0.3)
            _phase_lines(ax, scenario)
        axes[-1, li].set_xlabel("t (s)")
    written.append(_finish(plt, fig, f"{title}: switching-gain evolution{note}",
                           out / "gains.png"))
    return written


#: Line colours of the three laws in the overlay plots.
LAW_COLOURS = {"tdc": "tab:gray", "artdc": "tab:blue", "tdarc": "tab:red"}


def plot_compare(series: dict[str, dict[str, Any]], scenario: Scenario, out: Path,
                 title: str, joints: tuple[int, ...] = (0, 1, 2)) -> list[Path]:
    """The three laws overlaid, one panel per joint (the right leg by default): tracking
    error (Fig. 5), torque (Fig. 6) and the switching gains of ARTDC and TDARC (Fig. 7).

    ``series`` is ``{law: {"t_s", "e_deg", "tau_nm", "gains"}}`` as ``compare`` collects it.
    """
    plt = pyplot()
    written = []
    for key, ylabel, what, fname in (
        ("e_deg", "e (deg)", "tracking error (Fig. 5)", "compare_tracking_error.png"),
        ("tau_nm", "tau (N m)", "control input (Fig. 6)", "compare_torque.png"),
    ):
        fig, axes = plt.subplots(len(joints), 1, figsize=(11, 8), sharex=True, squeeze=False)
        for row, j in enumerate(joints):
            ax = axes[row, 0]
            for law in ("tdc", "artdc", "tdarc"):
                if law in series:
                    s = series[law]
                    ax.plot(s["t_s"], s[key][:, j], lw=0.6, color=LAW_COLOURS[law],
                            label=law.upper(), alpha=0.85)
            ax.set_title(scenario.joints.names[j], fontsize=9)
            ax.set_ylabel(ylabel)
            ax.grid(True, alpha=0.3)
            _phase_lines(ax, scenario)
        axes[0, 0].legend(loc="upper right", fontsize=8, ncol=3)
        axes[-1, 0].set_xlabel("t (s)")
        written.append(_finish(plt, fig, f"{title}: {what}", out / fname))
    fig, axes = plt.subplots(3, 1, figsize=(11, 8), sharex=True)
    panels = ((2, "c", ("artdc", "tdarc")), (0, "beta0_hat (TDARC)", ("tdarc",)),
              (1, "beta1_hat (TDARC)", ("tdarc",)))
    for ax, (k, label, laws) in zip(axes, panels, strict=True):
        for law in laws:
            if law in series:
                s = series[law]
                ax.plot(s["t_s"], s["gains"][:, 0, k], lw=0.8, color=LAW_COLOURS[law],
                        label=law.upper())
        ax.set_title(f"right leg: {label}", fontsize=9)
        ax.grid(True, alpha=0.3)
        _phase_lines(ax, scenario)
    axes[0].legend(loc="upper left", fontsize=8)
    axes[-1].set_xlabel("t (s)")
    written.append(_finish(plt, fig, f"{title}: switching gains (Fig. 7)",
                           out / "compare_gains.png"))
    return written
