"""PNG plots of a run in the manner of the paper's Figs. 5-7 and 9-10."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from tdarc_hil.record import RunRecorder
from tdarc_hil.scenario import JOINT_NAMES, Scenario


def _pyplot() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _phase_lines(ax: Any, scenario: Scenario) -> None:
    for ph in scenario.phases[1:]:
        ax.axvline(ph.t0_s, color="0.6", lw=0.6, ls="--")


def plot_run(rec: RunRecorder, scenario: Scenario, out: Path, title: str,
             leg_names: tuple[str, ...] = ("right", "left")) -> list[Path]:
    """Tracking error and torque per joint, and the switching gains per leg; returns the PNGs."""
    plt = _pyplot()
    t = rec.view("t_s")
    e_deg = np.degrees(rec.view("q_d") - rec.view("q"))
    tau = rec.view("tau")
    gains = rec.view("gains")
    written = []

    for values, ylabel, color, what, fname in (
        (e_deg, "e (deg)", "tab:blue", "tracking error", "tracking_error.png"),
        (tau, "tau (N m)", "tab:orange", "commanded torque", "torque.png"),
    ):
        fig, axes = plt.subplots(3, 2, figsize=(11, 7), sharex=True)
        for j, name in enumerate(JOINT_NAMES):
            ax = axes[j % 3, j // 3]
            ax.plot(t, values[:, j], lw=0.6, color=color)
            ax.set_title(name, fontsize=9)
            ax.set_ylabel(ylabel)
            ax.grid(True, alpha=0.3)
            _phase_lines(ax, scenario)
        for ax in axes[-1]:
            ax.set_xlabel("t (s)")
        fig.suptitle(f"{title}: {what}")
        fig.tight_layout()
        path = out / fname
        fig.savefig(path, dpi=100)
        plt.close(fig)
        written.append(path)

    fig, axes = plt.subplots(3, len(leg_names), figsize=(11, 7), sharex=True, squeeze=False)
    for li, leg in enumerate(leg_names[: gains.shape[1]]):
        for row, (k, label) in enumerate(((0, "beta0_hat"), (1, "beta1_hat"), (2, "c"))):
            ax = axes[row, li]
            ax.plot(t, gains[:, li, k], lw=0.8, color="tab:green")
            ax.set_title(f"{leg} leg: {label}", fontsize=9)
            ax.grid(True, alpha=0.3)
            _phase_lines(ax, scenario)
        axes[-1, li].set_xlabel("t (s)")
    fig.suptitle(f"{title}: switching-gain evolution")
    fig.tight_layout()
    path = out / "gains.png"
    fig.savefig(path, dpi=100)
    plt.close(fig)
    written.append(path)
    return written
