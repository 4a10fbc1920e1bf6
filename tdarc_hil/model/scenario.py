"""Experiment scenarios: phases by time, the desired joint trajectories and injected faults.

A scenario file (``configs/scenarios/*.toml``) describes one run of the paper's Section V-B:

``[scenario]``
    ``name``, optional ``description``, ``duration_s``.
``[trajectory]``
    The squat-like desired motion of the six pitch joints, the same law for every joint::

        q_d(t) = home + amplitude * r(t) * (1 - cos(2 pi t / period_s)) / 2

    ``home_rad`` and ``amplitude_rad`` hold 3 values (hip, knee, ankle: every leg alike, a
    leg's torque-frame slots) or one per joint of the robot (for the cCub 6: right hip, knee,
    ankle, then left). ``r(t)`` is the C2 "smootherstep" ramp
    ``6u^5 - 15u^4 + 10u^3``, ``u = t / ramp_s``, so that q, dq, ddq (and the jerk) start at
    ``home`` and zero. The derivatives are analytic. ``start_blend_s`` is the default blend
    time of :class:`SmoothStart` (arming from the measured pose).
``[[phases]]``
    ``name``, ``t0_s``, ``mode`` (``"hung"`` or ``"ground"``), ``payload`` (bool, default
    false). The first phase starts at 0; each lasts until the next one starts.
``[[faults]]``
    ``kind``, ``t_start_s``, optional ``t_end_s`` (default: the end of the run), ``target``
    (``"all"``, a leg ``"right"``/``"left"`` or a joint name; default ``"all"``) and the
    parameters of the kind: ``drop_state``/``corrupt``/``duplicate``/``reorder`` take
    ``fraction`` in (0, 1], ``delay_reply`` takes ``delay_s`` in (0, 10], ``silence_board``
    takes a joint as ``target``, ``fault_frame`` a joint as ``target`` and ``code`` in
    [1, 255], ``stop_answering`` nothing. They are parsed here and applied by the emulator.

Loading is strict: an unknown key, a wrong type or an out-of-range value raises
:class:`~tdarc_hil.base.errors.ConfigError` whose message reads
``<file>: <key> = <value>: <problem>``, keys written as ``trajectory.period_s`` or
``faults[0].fraction`` (indices count from 0).

Joint order everywhere: right hip, knee, ankle, then left hip, knee, ankle (the order of the
legs and joints in ``configs/ccub.toml``). A scenario resolves its joint names (``target``,
the per-joint arrays) against the joint table of the robot it is run on
(:attr:`tdarc_hil.model.config.RobotConfig.joint_table`, given as ``joints``); read without
one, against the shipped robot's (:func:`default_joints`).
"""

from __future__ import annotations

import bisect
import dataclasses
import enum
import functools
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from drivers.protocol import JOINTS_PER_LEG
from tdarc_hil.base.errors import ConfigError
from tdarc_hil.base.inputs import Table, value_error
from tdarc_hil.model import trajectory
from tdarc_hil.model.config import JointTable

FloatArray = NDArray[np.float64]
Desired = tuple[FloatArray, FloatArray, FloatArray]

@functools.cache
def default_joints() -> JointTable:
    """The joint table of the shipped robot (``configs/ccub.toml``), for a scenario read
    without naming the robot it is for."""
    from tdarc_hil.base.resources import config_path
    from tdarc_hil.model.config import load_robot

    return load_robot(config_path("ccub.toml")).joint_table

DEFAULT_START_BLEND_S = 2.0
"""Blend time from the measured pose to the trajectory at arming, when the file gives none."""

_MAX_ANGLE_RAD = math.pi
_MAX_DELAY_S = 10.0


class Mode(enum.Enum):
    """How the robot is supported: hung from the crane, or standing on the ground."""

    HUNG = "hung"
    GROUND = "ground"


class InjectionKind(enum.Enum):
    """The kinds of fault the board emulator can inject (their parameters: module docstring)."""

    DROP_STATE = "drop_state"
    DELAY_REPLY = "delay_reply"
    CORRUPT = "corrupt"
    DUPLICATE = "duplicate"
    REORDER = "reorder"
    SILENCE_BOARD = "silence_board"
    STOP_ANSWERING = "stop_answering"
    FAULT_FRAME = "fault_frame"


#: The most [[phases]] or [[faults]] entries a scenario may have.
_MAX_ROWS = 100_000

# the parameter keys each kind requires (and the only ones it accepts)
_INJECTION_PARAMS: Mapping[InjectionKind, tuple[str, ...]] = {
    InjectionKind.DROP_STATE: ("fraction",),
    InjectionKind.DELAY_REPLY: ("delay_s",),
    InjectionKind.CORRUPT: ("fraction",),
    InjectionKind.DUPLICATE: ("fraction",),
    InjectionKind.REORDER: ("fraction",),
    InjectionKind.SILENCE_BOARD: (),
    InjectionKind.STOP_ANSWERING: (),
    InjectionKind.FAULT_FRAME: ("code",),
}
_JOINT_TARGET_KINDS = frozenset({InjectionKind.SILENCE_BOARD, InjectionKind.FAULT_FRAME})


@dataclass(frozen=True, slots=True)
class Phase:
    """One phase of a scenario, from ``t0_s`` (inclusive) to ``t1_s`` (exclusive)."""

    name: str
    t0_s: float
    t1_s: float
    mode: Mode
    payload: bool


@dataclass(frozen=True, slots=True)
class Injection:
    """A fault to inject on the boards (a ``[[faults]]`` entry), in [``t_start_s``, ``t_end_s``).

    ``joints`` holds the indices (into the robot's joint table) of the boards ``target``
    names.
    The parameters a kind does not take are ``None``.
    """

    kind: InjectionKind
    t_start_s: float
    t_end_s: float
    target: str
    joints: tuple[int, ...]
    fraction: float | None = None
    delay_s: float | None = None
    code: int | None = None

    def active(self, t_s: float) -> bool:
        """Whether the injection applies at scenario time ``t_s``."""
        return self.t_start_s <= t_s < self.t_end_s


_smootherstep = trajectory.smootherstep  # the C2 ramp and its first two derivatives in u


class Scenario:
    """A loaded scenario; build it with :meth:`load` (or :meth:`from_dict` in tests).

    Parameters
    ----------
    name, description, duration_s
        From ``[scenario]``.
    home_q_rad, amplitude_rad
        Per-joint arrays of the trajectory, in the order of ``joints``.
    period_s, ramp_s, start_blend_s
        From ``[trajectory]``.
    phases, injections
        Validated phases (covering ``[0, duration_s)``) and injections (``[[faults]]``).
    joints
        The joint table the scenario was resolved against (None: :func:`default_joints`).
    """

    __slots__ = (
        "_amp",
        "_home",
        "_omega",
        "_phase_starts",
        "description",
        "duration_s",
        "injections",
        "joints",
        "name",
        "period_s",
        "phases",
        "ramp_s",
        "start_blend_s",
    )

    def __init__(
        self,
        *,
        name: str,
        description: str,
        duration_s: float,
        home_q_rad: FloatArray,
        amplitude_rad: FloatArray,
        period_s: float,
        ramp_s: float,
        start_blend_s: float,
        phases: tuple[Phase, ...],
        injections: tuple[Injection, ...],
        joints: JointTable | None = None,
    ) -> None:
        self.joints = default_joints() if joints is None else joints
        n = len(self.joints)
        self.name = name
        self.description = description
        self.duration_s = duration_s
        self.period_s = period_s
        self.ramp_s = ramp_s
        self.start_blend_s = start_blend_s
        self.phases = phases
        self.injections = injections
        self._home = np.array(home_q_rad, dtype=np.float64).reshape(n)
        self._amp = np.array(amplitude_rad, dtype=np.float64).reshape(n)
        self._home.flags.writeable = False
        self._amp.flags.writeable = False
        self._omega = 2.0 * math.pi / period_s
        self._phase_starts = [p.t0_s for p in phases]

    # -- construction ---------------------------------------------------------------------

    @classmethod
    def load(
        cls,
        path: str | Path,
        *,
        q_min_rad: ArrayLike | None = None,
        q_max_rad: ArrayLike | None = None,
        dq_max_rad_s: ArrayLike | None = None,
        joints: JointTable | None = None,
    ) -> Scenario:
        """Read and validate a scenario file (through :mod:`tdarc_hil.base.inputs`).

        Parameters
        ----------
        path
            The TOML file.
        joints
            The joint table of the robot it is for (:attr:`RobotConfig.joint_table`);
            None: the shipped robot's.
        q_min_rad, q_max_rad
            Optional per-joint limits (from the robot config); the trajectory must stay
            inside them.
        dq_max_rad_s
            Optional per-joint velocity limits; the trajectory's peak velocity must stay within.

        Raises
        ------
        ConfigError
            The file is missing, not TOML, or a key is unknown, mistyped or out of range.
        """
        from tdarc_hil.base.inputs import read_toml

        data = read_toml(path, what="scenario")
        return cls.from_dict(data, source=str(path), q_min_rad=q_min_rad, q_max_rad=q_max_rad,
                             dq_max_rad_s=dq_max_rad_s, joints=joints)

    @classmethod
    def from_dict(
        cls,
        data: Mapping[str, Any],
        *,
        source: str = "<scenario>",
        q_min_rad: ArrayLike | None = None,
        q_max_rad: ArrayLike | None = None,
        dq_max_rad_s: ArrayLike | None = None,
        joints: JointTable | None = None,
    ) -> Scenario:
        """Validate an already parsed scenario (``source`` names it in error messages)."""
        table = default_joints() if joints is None else joints
        sc = _scenario(data, source, q_min_rad, q_max_rad, table)
        if dq_max_rad_s is not None:
            _check_velocity(sc, source, data, np.broadcast_to(
                np.asarray(dq_max_rad_s, dtype=np.float64), (len(table),)))
        return sc

    @classmethod
    def from_record(cls, data: Mapping[str, Any], *, source: str = "<recording>",
                    joints: JointTable | None = None) -> Scenario:
        """Rebuild the scenario a recording ran (:meth:`to_document`), validated like a file.

        The document is checked by the scenario file's own reader; only a run's phases may
        repeat their names (a long run plays its scenario over and over, see
        :meth:`repeated`). The form recordings had before (``home_q_rad``, phases with
        ``t1_s``, faults with their ``joints``) is read too. ``joints``: the recorded robot's
        joint table (None: the shipped robot's).
        """
        doc = data if "scenario" in data else _document_of_old_record(data, source)
        return _scenario(doc, source, None, None, default_joints() if joints is None
                         else joints, recorded=True)

    def to_document(self) -> dict[str, Any]:
        """This scenario as the document of a scenario file (JSON-able; what a run records).

        :meth:`from_record` (or, for a scenario that does not repeat, :meth:`from_dict`)
        reads it back to an equal scenario.
        """
        faults: list[dict[str, Any]] = []
        for inj in self.injections:
            row: dict[str, Any] = {"kind": inj.kind.value, "t_start_s": inj.t_start_s,
                                   "target": inj.target}
            if math.isfinite(inj.t_end_s):
                row["t_end_s"] = inj.t_end_s
            for key in _INJECTION_PARAMS[inj.kind]:
                row[key] = getattr(inj, key)
            faults.append(row)
        return {
            "scenario": {"name": self.name, "description": self.description,
                         "duration_s": self.duration_s},
            "trajectory": {"period_s": self.period_s, "ramp_s": self.ramp_s,
                           "start_blend_s": self.start_blend_s,
                           "home_rad": self._home.tolist(),
                           "amplitude_rad": self._amp.tolist()},
            "phases": [{"name": p.name, "t0_s": p.t0_s, "mode": p.mode.value,
                        "payload": p.payload} for p in self.phases],
            "faults": faults,
        }

    def check_joints(self, names: Sequence[str], robot: str) -> None:
        """Fail unless this scenario was read for the joints ``names`` of ``robot``."""
        if self.joints.names != tuple(names):
            raise ConfigError(
                f"scenario {self.name!r} was read for the joints {', '.join(self.joints.names)};"
                f" {robot} has {', '.join(names)} (read it with the robot's joint table)"
            )

    def repeated(self, seconds: float) -> Scenario:
        """This scenario played over and over for ``seconds`` (a long run); itself if shorter.

        The phases and injections repeat every ``duration_s``; the trajectory is periodic anyway
        (its start ramp plays once). A repetition's phase that continues the previous one
        (same name, mode and payload, as s1's single ``hung``) is merged with it.
        """
        if not (math.isfinite(seconds) and seconds > 0.0):
            raise ConfigError(f"seconds = {seconds!r} must be finite and > 0")
        if seconds <= self.duration_s:
            return self
        reps = math.ceil(seconds / self.duration_s - 1e-9)
        d = self.duration_s
        total = reps * d  # a time shifted by i * d ends there, not an ulp beyond
        phases: list[Phase] = []
        for i in range(reps):
            for ph in self.phases:
                t0, t1 = ph.t0_s + i * d, min(ph.t1_s + i * d, total)
                last = phases[-1] if phases else None
                if last is not None and (last.name, last.mode, last.payload) == (
                        ph.name, ph.mode, ph.payload):
                    phases[-1] = dataclasses.replace(last, t1_s=t1)
                else:
                    phases.append(dataclasses.replace(ph, t0_s=t0, t1_s=t1))
        injections = tuple(dataclasses.replace(f, t_start_s=f.t_start_s + i * d,
                                               t_end_s=min(f.t_end_s + i * d, total))
                           for i in range(reps) for f in self.injections)
        return Scenario(
            name=self.name, description=f"{self.description} (x{reps})",
            duration_s=total, home_q_rad=self._home, amplitude_rad=self._amp,
            period_s=self.period_s, ramp_s=self.ramp_s, start_blend_s=self.start_blend_s,
            phases=tuple(phases), injections=injections, joints=self.joints,
        )

    # -- queries ----------------------------------------------------------------------------

    @property
    def home_q_rad(self) -> FloatArray:
        """(6,) home pose, where the trajectory starts (read-only)."""
        return self._home

    @property
    def amplitude_rad(self) -> FloatArray:
        """(6,) squat amplitude: the trajectory spans ``home`` to ``home + amplitude``."""
        return self._amp

    def phase_at(self, t_s: float) -> Phase:
        """The phase at scenario time ``t_s`` (the first before 0, the last after the end)."""
        i = bisect.bisect_right(self._phase_starts, t_s) - 1
        return self.phases[max(i, 0)]

    def injections_at(self, t_s: float) -> tuple[Injection, ...]:
        """The injections active at ``t_s``."""
        return tuple(f for f in self.injections if f.active(t_s))

    def _shape(self, t_s: float) -> tuple[float, float, float]:
        """The scalar ``g = r(t) (1 - cos wt) / 2`` and its first two time derivatives
        (:func:`tdarc_hil.model.trajectory.shape`)."""
        return trajectory.shape(t_s, self._omega, self.ramp_s)

    def desired(self, t_s: float, out: Desired | None = None) -> Desired:
        """Desired ``(q, dq, ddq)`` at scenario time ``t_s``, each (6,), rad, rad/s, rad/s^2.

        Before 0 the trajectory holds ``home``; it stays periodic after ``duration_s``. With
        ``out`` the three given arrays are filled and returned (no allocation).
        """
        g0, g1, g2 = self._shape(t_s)
        if out is None:
            n = len(self.joints)
            out = (np.empty(n), np.empty(n), np.empty(n))
        q, dq, ddq = out
        np.multiply(self._amp, g0, out=q)
        q += self._home
        np.multiply(self._amp, g1, out=dq)
        np.multiply(self._amp, g2, out=ddq)
        return out

    def sample(self, t_s: ArrayLike) -> Desired:
        """Vectorised :meth:`desired` over times ``t_s`` (n,): three (n, 6) arrays."""
        t = np.atleast_1d(np.asarray(t_s, dtype=np.float64))
        w = self._omega
        tp = np.maximum(t, 0.0)
        c = np.cos(w * tp)
        s = 0.5 * (1.0 - c)
        s1 = 0.5 * w * np.sin(w * tp)
        s2 = 0.5 * w * w * c
        u = np.clip(tp / self.ramp_s, 0.0, 1.0)
        v = 1.0 - u
        r = u**3 * (10.0 + u * (6.0 * u - 15.0))
        r1 = 30.0 * u * u * v * v / self.ramp_s
        r2 = 60.0 * u * v * (v - u) / self.ramp_s**2
        g0 = r * s
        g1 = r1 * s + r * s1
        g2 = r2 * s + 2.0 * r1 * s1 + r * s2
        amp = self._amp[np.newaxis, :]
        return (
            self._home[np.newaxis, :] + amp * g0[:, np.newaxis],
            amp * g1[:, np.newaxis],
            amp * g2[:, np.newaxis],
        )

    def desired_from(
        self,
        t_s: float,
        q_start_rad: FloatArray,
        t_start_s: float,
        blend_s: float | None = None,
        out: Desired | None = None,
    ) -> Desired:
        """Desired ``(q, dq, ddq)`` blended from a measured pose held at ``t_start_s``.

        ``q = q_start + b(u) (q_traj(t) - q_start)`` with the C2 ramp ``b`` and
        ``u = (t - t_start) / blend_s``: at ``t_start`` the command is the measured pose with
        zero velocity and acceleration; after ``blend_s`` it is the trajectory, joined with
        continuous q, dq and ddq. ``blend_s`` defaults to the file's ``start_blend_s``.
        """
        out = self.desired(t_s, out)
        return self.blend_into(out, t_s, q_start_rad, t_start_s, blend_s)

    def blend_into(
        self,
        out: Desired,
        t_s: float,
        q_start_rad: FloatArray,
        t_start_s: float,
        blend_s: float | None = None,
    ) -> Desired:
        """Blend a target ``(q, dq, ddq)`` held in ``out`` from ``q_start_rad`` (in place)."""
        blend = self.start_blend_s if blend_s is None else blend_s
        u = (t_s - t_start_s) / blend if blend > 0.0 else 1.0
        if u >= 1.0:
            return out
        q, dq, ddq = out
        b, b1, b2 = _smootherstep(u)
        b1 /= blend
        b2 /= blend * blend
        # with e = q_traj - q_start: ddq = b'' e + 2 b' dq_traj + b ddq_traj, dq = b' e + b dq
        ddq *= b
        ddq += 2.0 * b1 * dq
        dq *= b
        q -= q_start_rad  # q now holds e
        ddq += b2 * q
        dq += b1 * q
        q *= b
        q += q_start_rad
        return out

    def smooth_start(
        self,
        q_start_rad: ArrayLike,
        t_start_s: float,
        blend_s: float | None = None,
        *,
        q_min_rad: ArrayLike | None = None,
        q_max_rad: ArrayLike | None = None,
    ) -> SmoothStart:
        """A :class:`SmoothStart` from the measured pose ``q_start_rad`` at ``t_start_s``."""
        return SmoothStart(self, q_start_rad, t_start_s, blend_s, q_min_rad=q_min_rad,
                           q_max_rad=q_max_rad)

    def __repr__(self) -> str:
        return (
            f"Scenario(name={self.name!r}, duration_s={self.duration_s}, "
            f"period_s={self.period_s}, phases={[p.name for p in self.phases]})"
        )


class SmoothStart:
    """The trajectory of a scenario as seen by a daemon armed at ``t_start_s``.

    Holds the measured pose and fills preallocated arrays, so :meth:`desired` allocates
    nothing; see :meth:`Scenario.desired_from` for the blend.

    With ``q_min_rad`` and ``q_max_rad``, a trajectory position beyond a limit is *held at the
    limit* (clipped, with zero velocity and acceleration for that joint) before the blend, so
    the command never asks for more than the envelope and a start from outside it still moves
    smoothly inwards; :attr:`holds` counts the calls that had to.
    """

    __slots__ = ("_amp_f", "_hi", "_hi_f", "_home_f", "_lo", "_lo_f", "_out", "_q0_f",
                 "blend_s", "holds", "q_start_rad", "scenario", "t_start_s")

    def __init__(
        self,
        scenario: Scenario,
        q_start_rad: ArrayLike,
        t_start_s: float,
        blend_s: float | None = None,
        *,
        q_min_rad: ArrayLike | None = None,
        q_max_rad: ArrayLike | None = None,
    ) -> None:
        q0 = np.array(q_start_rad, dtype=np.float64)
        n = len(scenario.joints)
        if q0.shape != (n,) or not np.all(np.isfinite(q0)):
            raise ConfigError(
                f"q_start_rad must be {n} finite angles, got {np.asarray(q_start_rad)!r}"
            )
        blend = scenario.start_blend_s if blend_s is None else float(blend_s)
        if not blend >= 0.0:
            raise ConfigError(f"blend_s must be >= 0 s, got {blend_s!r}")
        q0.flags.writeable = False
        self.scenario = scenario
        self.q_start_rad = q0
        self.t_start_s = float(t_start_s)
        self.blend_s = blend
        self._out: Desired = (np.empty(n), np.empty(n), np.empty(n))
        self._lo = np.broadcast_to(np.asarray(
            -np.inf if q_min_rad is None else q_min_rad, dtype=np.float64), (n,))
        self._hi = np.broadcast_to(np.asarray(
            np.inf if q_max_rad is None else q_max_rad, dtype=np.float64), (n,))
        self.holds = 0
        # the same, as Python floats, for :meth:`desired_floats`
        self._amp_f: list[float] = scenario.amplitude_rad.tolist()
        self._home_f: list[float] = scenario.home_q_rad.tolist()
        self._lo_f: list[float] = self._lo.tolist()
        self._hi_f: list[float] = self._hi.tolist()
        self._q0_f: list[float] = q0.tolist()

    def desired(self, t_s: float) -> Desired:
        """Blended ``(q, dq, ddq)`` at ``t_s``; the arrays are reused by the next call."""
        out = self.scenario.desired(t_s, self._out)
        q, dq, ddq = out
        lo, hi = self._lo, self._hi
        if (q < lo).any() or (q > hi).any():
            beyond = (q < lo) | (q > hi)
            np.clip(q, lo, hi, out=q)
            dq[beyond] = 0.0
            ddq[beyond] = 0.0
            self.holds += 1
        return self.scenario.blend_into(out, t_s, self.q_start_rad, self.t_start_s,
                                        self.blend_s)

    def desired_floats(self, t_s: float) -> tuple[list[float], list[float], list[float]]:
        """:meth:`desired` as three new lists of Python floats (the daemon's 1 kHz path).

        The same operations in the same order on the same IEEE doubles, so the values are
        bit for bit those of :meth:`desired` (``tests/test_scenario.py`` holds them to it),
        without numpy's per-call cost on 6-element arrays; it counts :attr:`holds` alike. The
        arithmetic is :func:`tdarc_hil.model.trajectory.desired` (compiled where built).
        """
        sc = self.scenario
        q, dq, ddq, held = trajectory.desired(
            t_s, sc._omega, sc.ramp_s, self._amp_f, self._home_f, self._lo_f, self._hi_f,
            self._q0_f, self.t_start_s, self.blend_s)
        if held:
            self.holds += 1
        return q, dq, ddq


# -- strict parsing (through :class:`tdarc_hil.base.inputs.Table`) ---------------------------


def parse_injection(row: Mapping[str, Any], *, source: str, where: str, duration_s: float,
                    joints: JointTable | None = None) -> Injection:
    """One ``[[faults]]`` entry, checked as in a scenario file (also the emulator's injection);
    ``target`` resolved against ``joints`` (None: the shipped robot's)."""
    return _injection(Table(dict(row), source, where), duration_s,
                      default_joints() if joints is None else joints)


def _check_velocity(sc: Scenario, source: str, data: Mapping[str, Any],
                    dq_max: FloatArray) -> None:
    """The trajectory's peak velocity (ramp and steady swing, sampled at 1 ms) within limits."""
    horizon = min(sc.duration_s, sc.ramp_s + 2.0 * sc.period_s)
    t = np.linspace(0.0, horizon, max(2, min(200_000, round(horizon * 1000.0) + 1)))
    peak = np.abs(sc.sample(t)[1]).max(axis=0)
    for j, joint in enumerate(sc.joints.names):
        if peak[j] > dq_max[j]:
            raise value_error(
                source, "trajectory.period_s", data["trajectory"]["period_s"],
                f"joint {joint} would move at up to {peak[j]:.3g} rad/s, beyond its limit"
                f" {dq_max[j]:g} rad/s", "a longer period_s or ramp_s, or a smaller amplitude")


def _document_of_old_record(d: Mapping[str, Any], source: str) -> dict[str, Any]:
    """The scenario document of a recording made before :meth:`Scenario.to_document`."""
    top = Table(dict(d), source)
    try:
        doc = {
            "scenario": {k: d[k] for k in ("name", "description", "duration_s") if k in d},
            "trajectory": {"period_s": d["period_s"], "ramp_s": d["ramp_s"],
                           "start_blend_s": d["start_blend_s"], "home_rad": d["home_q_rad"],
                           "amplitude_rad": d["amplitude_rad"]},
            "phases": [{k: p[k] for k in ("name", "t0_s", "mode", "payload")}
                       for p in d["phases"]],
            "faults": [{k: v for k, v in f.items() if k != "joints" and v is not None}
                       for f in d.get("faults", [])],
        }
    except KeyError as err:
        raise top.error(str(err.args[0]), "missing") from err
    except (TypeError, AttributeError) as err:
        raise top.error("phases", "must be an array of tables") from err
    return doc


def _joint_vector(traj: Table, key: str, n_joints: int, per_leg: int) -> FloatArray:
    """``per_leg`` values (hip, knee, ankle of every leg alike) or one per joint.

    ``per_leg`` is the torque frame's :data:`drivers.protocol.JOINTS_PER_LEG`: every leg of a
    robot config has that many joints.
    """
    xs = traj.numbers(key, (per_leg, n_joints), ge=-_MAX_ANGLE_RAD, le=_MAX_ANGLE_RAD,
                      unit="rad", hint=f"{per_leg} or {n_joints} angles",
                      what=f"{per_leg} (hip, knee, ankle) or {n_joints} (one per joint) numbers")
    if len(xs) == per_leg:
        xs = xs * (n_joints // per_leg)
    return np.array(xs, dtype=np.float64)


def _scenario(
    data: Mapping[str, Any],
    source: str,
    q_min_rad: ArrayLike | None,
    q_max_rad: ArrayLike | None,
    joints: JointTable,
    *,
    recorded: bool = False,
) -> Scenario:
    """Validate a scenario document (``recorded``: a run's, whose phases may repeat)."""
    top = Table(dict(data), source)
    head = top.table("scenario", hint="the file needs a [scenario] table")
    name = head.string("name", hint="a string")
    description = head.get("description", "")
    if not isinstance(description, str):
        raise head.error("description", "must be a string")
    duration_s = head.number("duration_s", gt=0.0, le=86400.0, unit="s",
                             hint="the run length in seconds")
    head.done()

    traj = top.table("trajectory", hint="the file needs a [trajectory] table")
    period_s = traj.number("period_s", ge=0.1, le=600.0, unit="s",
                           hint="the squat period in seconds")
    ramp_s = traj.number("ramp_s", period_s, gt=0.0, le=600.0, unit="s")
    start_blend_s = traj.number("start_blend_s", DEFAULT_START_BLEND_S, ge=0.0, le=60.0,
                                unit="s")
    home = _joint_vector(traj, "home_rad", len(joints), JOINTS_PER_LEG)
    amp = _joint_vector(traj, "amplitude_rad", len(joints), JOINTS_PER_LEG)
    _check_limits(traj, joints, home, amp, q_min_rad, q_max_rad)
    traj.done()

    phases = _phases(top, duration_s, recorded=recorded)
    injections = tuple(_injection(row, duration_s, joints)
                       for row in top.tables("faults", min_count=0, max_count=_MAX_ROWS))
    top.done()
    return Scenario(
        name=name,
        description=description.strip(),
        duration_s=duration_s,
        home_q_rad=home,
        amplitude_rad=amp,
        period_s=period_s,
        ramp_s=ramp_s,
        start_blend_s=start_blend_s,
        phases=phases,
        injections=injections,
        joints=joints,
    )


def _check_limits(
    traj: Table,
    joints: JointTable,
    home: FloatArray,
    amp: FloatArray,
    q_min_rad: ArrayLike | None,
    q_max_rad: ArrayLike | None,
) -> None:
    """The trajectory spans ``home`` .. ``home + amp``: both ends inside the limits."""
    if q_min_rad is None and q_max_rad is None:
        return
    lo = np.broadcast_to(np.asarray(-np.inf if q_min_rad is None else q_min_rad), home.shape)
    hi = np.broadcast_to(np.asarray(np.inf if q_max_rad is None else q_max_rad), home.shape)
    for j, joint in enumerate(joints.names):
        for key, q in (("home_rad", home[j]), ("amplitude_rad", home[j] + amp[j])):
            if not lo[j] <= q <= hi[j]:
                raise traj.error(key, f"joint {joint} reaches {q:.3f} rad, outside its limits "
                                      f"[{lo[j]:g}, {hi[j]:g}] rad")


def _phases(top: Table, duration_s: float, *, recorded: bool) -> tuple[Phase, ...]:
    parsed: list[tuple[str, float, Mode, bool]] = []
    for i, row in enumerate(top.tables("phases", max_count=_MAX_ROWS,
                                       hint="the file needs at least one [[phases]] entry")):
        name = row.string("name", hint="a string")
        # a recorded run played its scenario over and over: its phases repeat
        if not recorded and any(name == p[0] for p in parsed):
            raise row.error("name", "duplicate phase name")
        t0 = row.number("t0_s", ge=0.0, lt=duration_s, unit="s",
                        hint="the phase start in seconds")
        if i == 0 and t0 != 0.0:
            raise row.error("t0_s", "the first phase must start at 0")
        if parsed and t0 <= parsed[-1][1]:
            raise row.error("t0_s", "must be later than the previous phase's start"
                                    f" {parsed[-1][1]:g} s")
        mode = Mode(row.one_of("mode", [m.value for m in Mode], hint="hung/ground"))
        payload = row.boolean("payload", False)
        row.done()
        parsed.append((name, t0, mode, payload))
    ends = [p[1] for p in parsed[1:]] + [duration_s]
    return tuple(
        Phase(name=n, t0_s=t0, t1_s=t1, mode=m, payload=pl)
        for (n, t0, m, pl), t1 in zip(parsed, ends, strict=True)
    )


def _injection(row: Table, duration_s: float, joints: JointTable) -> Injection:
    """One ``[[faults]]`` entry; ``target`` resolved against the robot's joints and legs."""
    joint_names, legs = joints.names, joints.legs
    kinds = [k.value for k in InjectionKind]
    kind = InjectionKind(row.one_of("kind", kinds, hint=f"one of {', '.join(kinds)}"))
    params = _INJECTION_PARAMS[kind]
    for key in ("fraction", "delay_s", "code"):
        if row.has(key) and key not in params:
            raise row.error(key, f"not a parameter of {kind.value} (it takes:"
                                 f" {', '.join(params) or 'none'})")
    t_start = row.number("t_start_s", ge=0.0, lt=duration_s, unit="s",
                         hint="the start time in seconds")
    t_end = row.number("t_end_s", duration_s, gt=t_start, le=duration_s, unit="s")
    if kind in _JOINT_TARGET_KINDS:
        row.need("target", f"{kind.value} needs the joint of one board")
        target = row.one_of("target", list(joint_names))
    else:
        target = row.one_of("target", ["all", *legs, *joint_names], "all")
    if target == "all":
        joints_hit: tuple[int, ...] = tuple(range(len(joint_names)))
    elif target in legs:
        joints_hit = tuple(legs[target])
    else:
        joints_hit = (joint_names.index(target),)
    hint = f"for {kind.value}"
    fraction = (row.number("fraction", gt=0.0, le=1.0, hint=hint)
                if "fraction" in params else None)
    delay_s = (row.number("delay_s", gt=0.0, le=_MAX_DELAY_S, unit="s", hint=hint)
               if "delay_s" in params else None)
    code = row.integer("code", ge=1, le=255, hint=hint) if "code" in params else None
    row.done()
    return Injection(kind=kind, t_start_s=t_start, t_end_s=t_end, target=target,
                     joints=joints_hit, fraction=fraction, delay_s=delay_s, code=code)
