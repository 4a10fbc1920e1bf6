"""In-memory record of a run and the metrics of the paper's Tables I and II.

:class:`RunRecorder` is a daemon sink that keeps every cycle in preallocated arrays (it grows
by doubling, rarely); :func:`phase_metrics` computes, per scenario phase and joint, the RMS
tracking error and the maximum absolute error in degrees and the RMS torque in N m, over the
cycles in which the daemon was RUNNING.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from tdarc_hil.control.kernel import GAIN_NAMES
from tdarc_hil.loop.daemon import SAMPLE_ARRAYS, CycleSample, DaemonSink, DaemonState
from tdarc_hil.model.scenario import Scenario

FloatArray = NDArray[np.float64]



class RunRecorder(DaemonSink):
    """Keeps every cycle of a run; one of the daemon's ``sinks`` (the columns of
    :attr:`gains` per leg: :data:`GAIN_NAMES`).

    A sample's arrays are kept as its :attr:`~CycleSample.block` is laid out
    (:data:`SAMPLE_ARRAYS`): one row of one array a cycle, a single copy; :attr:`q`,
    :attr:`q_d`, :attr:`tau` and :attr:`gains` are views of those rows."""

    def __init__(self, expected_cycles: int = 1024, *, n_joints: int, n_legs: int = 2):
        cap = max(16, expected_cycles)
        self.n = 0
        self._n_joints, self._n_legs = n_joints, n_legs
        self.t_s = np.zeros(cap)
        self.state = np.zeros(cap, dtype=np.int8)
        self._rows = np.zeros((cap, len(SAMPLE_ARRAYS[:-1]) * n_joints
                               + n_legs * len(GAIN_NAMES)))
        self.lateness_ns = np.zeros(cap, dtype=np.int64)
        self.compute_ns = np.zeros(cap, dtype=np.int64)
        self._views()

    def _views(self) -> None:
        """:attr:`q`, :attr:`q_d`, :attr:`tau` and :attr:`gains` as views of the rows."""
        rows, n = self._rows, self._n_joints

        def part(name: str) -> FloatArray:
            i = SAMPLE_ARRAYS.index(name)
            return rows[:, i * n:(i + 1) * n]

        self.q, self.q_d, self.tau = part("q"), part("q_d"), part("tau")
        gains = rows[:, len(SAMPLE_ARRAYS[:-1]) * n:]
        self.gains = gains.reshape(rows.shape[0], self._n_legs, len(GAIN_NAMES))
        assert np.shares_memory(self.gains, rows)  # a view, never a copy

    def _grow(self) -> None:
        for name in ("t_s", "state", "_rows", "lateness_ns", "compute_ns"):
            old = getattr(self, name)
            new = np.zeros((old.shape[0] * 2, *old.shape[1:]), dtype=old.dtype)
            new[: old.shape[0]] = old
            setattr(self, name, new)
        self._views()

    def on_cycle(self, s: CycleSample) -> None:
        i = self.n
        if i == self.t_s.shape[0]:
            self._grow()
        self.t_s[i] = s.t_ns * 1e-9
        self.state[i] = s.state
        block = s.block
        if block is not None and block.shape[0] == self._rows.shape[1]:
            self._rows[i] = block
        else:  # a sample built by hand
            self.q[i] = s.q
            self.q_d[i] = s.q_d
            self.tau[i] = s.tau
            self.gains[i] = s.gains
        self.lateness_ns[i] = s.lateness_ns
        self.compute_ns[i] = s.compute_ns
        self.n = i + 1

    def view(self, name: str) -> NDArray[Any]:
        """The recorded part of one array."""
        arr: NDArray[Any] = getattr(self, name)[: self.n]
        return arr


@dataclass(frozen=True, slots=True)
class JointMetrics:
    rms_error_deg: float
    max_abs_error_deg: float
    rms_tau_nm: float

    def as_dict(self) -> dict[str, float]:
        return {"rms_error_deg": self.rms_error_deg,
                "max_abs_error_deg": self.max_abs_error_deg,
                "rms_tau_nm": self.rms_tau_nm}


@dataclass(frozen=True, slots=True)
class PhaseMetrics:
    name: str
    t0: float
    t1: float
    samples: int
    joints: dict[str, JointMetrics]

    def as_dict(self) -> dict[str, object]:
        return {"name": self.name, "t0": self.t0, "t1": self.t1, "samples": self.samples,
                "joints": {k: v.as_dict() for k, v in self.joints.items()}}


def joint_metrics(e_rad: FloatArray, tau_nm: FloatArray) -> JointMetrics:
    if e_rad.size == 0:
        return JointMetrics(math.nan, math.nan, math.nan)
    e_deg = np.degrees(e_rad)
    return JointMetrics(
        rms_error_deg=float(np.sqrt(np.mean(e_deg**2))),
        max_abs_error_deg=float(np.max(np.abs(e_deg))),
        rms_tau_nm=float(np.sqrt(np.mean(tau_nm**2))),
    )


def phase_metrics(
    rec: RunRecorder, scenario: Scenario, *, skip_s: float = 0.0,
    joint_names: tuple[str, ...] | None = None,
) -> list[PhaseMetrics]:
    """Metrics per scenario phase (RUNNING cycles only, after ``skip_s`` of running).

    ``joint_names``: the recorded joints' names (None: the scenario's joint table).
    """
    if joint_names is None:
        joint_names = scenario.joints.names
    t = rec.view("t_s").astype(np.float64)
    running = rec.view("state") == DaemonState.RUNNING
    if running.any():
        t_run0 = float(t[np.argmax(running)])
        running &= t >= t_run0 + skip_s
    e = rec.view("q_d").astype(np.float64) - rec.view("q").astype(np.float64)
    tau = rec.view("tau").astype(np.float64)
    t_end = float(t[-1]) if t.size else 0.0
    out = []
    phases = scenario.phases
    for k, ph in enumerate(phases):
        t0 = ph.t0_s
        t1 = phases[k + 1].t0_s if k + 1 < len(phases) else max(t_end, t0)
        sel = running & (t >= t0) & (t < t1 if k + 1 < len(phases) else t <= t1)
        if not sel.any():
            continue
        joints = {name: joint_metrics(e[sel, j], tau[sel, j])
                  for j, name in enumerate(joint_names)}
        out.append(PhaseMetrics(ph.name, t0, min(t1, t_end), int(sel.sum()), joints))
    return out


def _names(phases: list[PhaseMetrics], joint_names: tuple[str, ...] | None) -> tuple[str, ...]:
    """The joints to tabulate: those given, else those of the (first) phase's metrics."""
    if joint_names is not None:
        return joint_names
    return tuple(phases[0].joints) if phases else ()


def metrics_table(phases: list[PhaseMetrics],
                  joint_names: tuple[str, ...] | None = None) -> str:
    """A Markdown table in the manner of Tables I and II (every joint of the metrics by
    default)."""
    joint_names = _names(phases, joint_names)
    lines = ["| phase | joint | RMS error (deg) | max abs error (deg) | RMS tau (N m) |",
             "|---|---|---|---|---|"]
    for ph in phases:
        for name in joint_names:
            m = ph.joints[name]
            lines.append(f"| {ph.name} ({ph.t0:g}-{ph.t1:.1f} s) | {name} |"
                         f" {m.rms_error_deg:.4f} | {m.max_abs_error_deg:.4f} |"
                         f" {m.rms_tau_nm:.3f} |")
    return "\n".join(lines) + "\n"


def table_ii(phases: list[PhaseMetrics], joint_names: tuple[str, ...] | None = None,
             scenario: str = "") -> str:
    """Per-phase metrics laid out as the paper's Table II: a column per phase, a row per
    metric and joint; for ``s2``'s five phases the paper's value follows ours in brackets."""
    from tdarc_hil.analysis.paper_tables import METRICS, PAPER_JOINTS, TABLE_II

    joint_names = _names(phases, joint_names)
    paper = scenario == "s2" and len(phases) == len(TABLE_II["rms_error_deg"])
    head = "| metric | joint | " + " | ".join(
        f"Phase {i + 1}: {ph.name} ({ph.t0:g}-{ph.t1:.0f} s)" for i, ph in enumerate(phases))
    lines = [head + " |", "|---|---|" + "---|" * len(phases)]
    for key, label in METRICS:
        fmt = "{:.3f}"
        for name in joint_names:
            cells = []
            for i, ph in enumerate(phases):
                cell = fmt.format(getattr(ph.joints[name], key))
                p_name = "r" + name[1:] if name.startswith("l_") else name
                if paper and p_name in PAPER_JOINTS:
                    cell += f" ({TABLE_II[key][i][PAPER_JOINTS.index(p_name)]:.3f})"
                cells.append(cell)
            lines.append(f"| {label} | {name} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def phase_spread(phases: list[PhaseMetrics], a: int, b: int,
                 joint_names: tuple[str, ...] | None = None) -> dict[str, float]:
    """Per joint, how far apart phases ``a`` and ``b`` (0-based) are in RMS error:
    ``100 |e_a - e_b| / ((e_a + e_b) / 2)`` percent (the paper's "uniformity")."""
    joint_names = _names(phases, joint_names)
    out = {}
    for name in joint_names:
        ea = phases[a].joints[name].rms_error_deg
        eb = phases[b].joints[name].rms_error_deg
        out[name] = 200.0 * abs(ea - eb) / (ea + eb) if ea + eb > 0 else math.nan
    return out


def paper_phase_spread(a: int, b: int) -> dict[str, float]:
    """:func:`phase_spread` of the paper's Table II (hip, knee, ankle of the right leg)."""
    from tdarc_hil.analysis.paper_tables import PAPER_JOINTS, TABLE_II

    rms = TABLE_II["rms_error_deg"]
    return {name: 200.0 * abs(rms[a][j] - rms[b][j]) / (rms[a][j] + rms[b][j])
            for j, name in enumerate(PAPER_JOINTS)}


def window_metrics(rec: RunRecorder, t0_s: float, t1_s: float,
                   joint_names: tuple[str, ...]) -> dict[str, JointMetrics]:
    """Per joint metrics over the RUNNING cycles with ``t0_s <= t < t1_s``."""
    t = rec.view("t_s")
    sel = (rec.view("state") == DaemonState.RUNNING) & (t >= t0_s) & (t < t1_s)
    e = rec.view("q_d")[sel] - rec.view("q")[sel]
    tau = rec.view("tau")[sel]
    return {name: joint_metrics(e[:, j], tau[:, j]) for j, name in enumerate(joint_names)}


def long_run_summary(rec: RunRecorder, joint_names: tuple[str, ...],
                     minute_s: float = 60.0) -> dict[str, Any]:
    """First and last minute of a long run side by side, and how the gains behaved.

    ``ratio`` is the last minute's RMS error over the first's, per joint; ``gains`` gives per
    leg the largest c of each minute and the time any gain spent on its upper bound.
    """
    t = rec.view("t_s")
    running = rec.view("state") == DaemonState.RUNNING
    t_run = t[running]
    t0, t1 = float(t_run[0]), float(t_run[-1])
    first = window_metrics(rec, t0, t0 + minute_s, joint_names)
    last = window_metrics(rec, t1 - minute_s, t1 + 1.0, joint_names)
    gains = rec.view("gains")
    dt = float(np.median(np.diff(t))) if t.size > 1 else 0.0
    upper = GAIN_NAMES.index("at_upper")
    per_leg = []
    for li in range(gains.shape[1]):
        c = gains[:, li, GAIN_NAMES.index("c")]
        per_leg.append({
            "c_max": float(c.max()),
            "c_max_first_minute": float(c[(t >= t0) & (t < t0 + minute_s)].max()),
            "c_max_last_minute": float(c[t >= t1 - minute_s].max()),
            "at_upper_s": float(np.count_nonzero(gains[:, li, upper]) * dt),
        })
    return {
        "first_minute": {k: v.as_dict() for k, v in first.items()},
        "last_minute": {k: v.as_dict() for k, v in last.items()},
        "ratio": {k: last[k].rms_error_deg / first[k].rms_error_deg
                  if first[k].rms_error_deg > 0 else math.nan for k in joint_names},
        "gains": per_leg,
    }
