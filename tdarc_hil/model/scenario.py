"""Experiment scenarios: phases by time, the desired joint trajectories and injected faults.

A scenario file (``configs/scenarios/*.toml``) describes one run of the paper's Section V-B:

``[scenario]``
    ``name``, optional ``description``, ``duration_s``.
``[trajectory]``
    The squat-like desired motion of the six pitch joints, the same law for every joint::

        q_d(t) = home + amplitude * r(t) * (1 - cos(2 pi t / period_s)) / 2

    ``home_rad`` and ``amplitude_rad`` hold 3 values (hip, knee, ankle; both legs alike) or 6
    (right hip, knee, ankle, then left). ``r(t)`` is the C2 "smootherstep" ramp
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
legs and joints in ``configs/ccub.toml``), see :data:`JOINT_NAMES`.
"""

from __future__ import annotations

import bisect
import dataclasses
import enum
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from tdarc_hil.base.errors import ConfigError
from tdarc_hil.base.inputs import did_you_mean, value_error

FloatArray = NDArray[np.float64]
Desired = tuple[FloatArray, FloatArray, FloatArray]

JOINT_NAMES: tuple[str, ...] = (
    "r_hip_pitch",
    "r_knee",
    "r_ankle_pitch",
    "l_hip_pitch",
    "l_knee",
    "l_ankle_pitch",
)
"""The six controlled joints in the order of every (6,) array of this project."""

LEG_JOINTS: Mapping[str, tuple[int, ...]] = {"right": (0, 1, 2), "left": (3, 4, 5)}
"""Indices into :data:`JOINT_NAMES` of each leg's hip, knee and ankle."""

N_JOINTS = len(JOINT_NAMES)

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


# the parameter keys each kind requires (and the only ones it accepts)
_FAULT_PARAMS: Mapping[InjectionKind, tuple[str, ...]] = {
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

    ``joints`` holds the indices (into :data:`JOINT_NAMES`) of the boards ``target`` names.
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


def _smootherstep(u: float) -> tuple[float, float, float]:
    """The C2 ramp ``6u^5 - 15u^4 + 10u^3`` on [0, 1] and its first two derivatives in u."""
    if u <= 0.0:
        return 0.0, 0.0, 0.0
    if u >= 1.0:
        return 1.0, 0.0, 0.0
    v = 1.0 - u
    return (
        u * u * u * (10.0 + u * (6.0 * u - 15.0)),
        30.0 * u * u * v * v,
        60.0 * u * v * (v - u),
    )


class Scenario:
    """A loaded scenario; build it with :meth:`load` (or :meth:`from_dict` in tests).

    Parameters
    ----------
    name, description, duration_s
        From ``[scenario]``.
    home_q_rad, amplitude_rad
        (6,) arrays of the trajectory, in :data:`JOINT_NAMES` order.
    period_s, ramp_s, start_blend_s
        From ``[trajectory]``.
    phases, injections
        Validated phases (covering ``[0, duration_s)``) and injections (``[[faults]]``).
    """

    __slots__ = (
        "_amp",
        "_home",
        "_omega",
        "_phase_starts",
        "description",
        "duration_s",
        "injections",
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
    ) -> None:
        self.name = name
        self.description = description
        self.duration_s = duration_s
        self.period_s = period_s
        self.ramp_s = ramp_s
        self.start_blend_s = start_blend_s
        self.phases = phases
        self.injections = injections
        self._home = np.array(home_q_rad, dtype=np.float64).reshape(N_JOINTS)
        self._amp = np.array(amplitude_rad, dtype=np.float64).reshape(N_JOINTS)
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
    ) -> Scenario:
        """Read and validate a scenario file (through :mod:`tdarc_hil.base.inputs`).

        Parameters
        ----------
        path
            The TOML file.
        q_min_rad, q_max_rad
            Optional (6,) joint limits (from the robot config); the trajectory must stay
            inside them.
        dq_max_rad_s
            Optional (6,) velocity limits; the trajectory's peak velocity must stay within.

        Raises
        ------
        ConfigError
            The file is missing, not TOML, or a key is unknown, mistyped or out of range.
        """
        from tdarc_hil.base.inputs import read_toml

        data = read_toml(path, what="scenario")
        return cls.from_dict(data, source=str(path), q_min_rad=q_min_rad, q_max_rad=q_max_rad,
                             dq_max_rad_s=dq_max_rad_s)

    @classmethod
    def from_dict(
        cls,
        data: Mapping[str, Any],
        *,
        source: str = "<scenario>",
        q_min_rad: ArrayLike | None = None,
        q_max_rad: ArrayLike | None = None,
        dq_max_rad_s: ArrayLike | None = None,
    ) -> Scenario:
        """Validate an already parsed scenario (``source`` names it in error messages)."""
        sc = _Parser(source).scenario(data, q_min_rad, q_max_rad)
        if dq_max_rad_s is not None:
            _check_velocity(sc, source, data, np.broadcast_to(
                np.asarray(dq_max_rad_s, dtype=np.float64), (N_JOINTS,)))
        return sc

    def repeated(self, seconds: float) -> Scenario:
        """This scenario played over and over for ``seconds`` (a long run); itself if shorter.

        The phases and injections repeat every ``duration_s``; the trajectory is periodic anyway
        (its start ramp plays once). A repetition's phase that continues the previous one
        (same name, mode and payload, as s1's single ``hung``) is merged with it.
        """
        if not (math.isfinite(seconds) and seconds > 0.0):
            raise ValueError(f"seconds = {seconds!r} must be finite and > 0")
        if seconds <= self.duration_s:
            return self
        reps = math.ceil(seconds / self.duration_s - 1e-9)
        d = self.duration_s
        phases: list[Phase] = []
        for i in range(reps):
            for ph in self.phases:
                t0, t1 = ph.t0_s + i * d, ph.t1_s + i * d
                last = phases[-1] if phases else None
                if last is not None and (last.name, last.mode, last.payload) == (
                        ph.name, ph.mode, ph.payload):
                    phases[-1] = dataclasses.replace(last, t1_s=t1)
                else:
                    phases.append(dataclasses.replace(ph, t0_s=t0, t1_s=t1))
        injections = tuple(dataclasses.replace(f, t_start_s=f.t_start_s + i * d,
                                               t_end_s=f.t_end_s + i * d)
                           for i in range(reps) for f in self.injections)
        return Scenario(
            name=self.name, description=f"{self.description} (x{reps})",
            duration_s=reps * d, home_q_rad=self._home, amplitude_rad=self._amp,
            period_s=self.period_s, ramp_s=self.ramp_s, start_blend_s=self.start_blend_s,
            phases=tuple(phases), injections=injections,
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
        """The scalar ``g = r(t) (1 - cos wt) / 2`` and its first two time derivatives."""
        if t_s <= 0.0:
            return 0.0, 0.0, 0.0
        w = self._omega
        c = math.cos(w * t_s)
        s = 0.5 * (1.0 - c)
        s1 = 0.5 * w * math.sin(w * t_s)
        s2 = 0.5 * w * w * c
        r, r1, r2 = _smootherstep(t_s / self.ramp_s)
        r1 /= self.ramp_s
        r2 /= self.ramp_s * self.ramp_s
        return r * s, r1 * s + r * s1, r2 * s + 2.0 * r1 * s1 + r * s2

    def desired(self, t_s: float, out: Desired | None = None) -> Desired:
        """Desired ``(q, dq, ddq)`` at scenario time ``t_s``, each (6,), rad, rad/s, rad/s^2.

        Before 0 the trajectory holds ``home``; it stays periodic after ``duration_s``. With
        ``out`` the three given arrays are filled and returned (no allocation).
        """
        g0, g1, g2 = self._shape(t_s)
        if out is None:
            out = (np.empty(N_JOINTS), np.empty(N_JOINTS), np.empty(N_JOINTS))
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
        if q0.shape != (N_JOINTS,) or not np.all(np.isfinite(q0)):
            raise ValueError(
                f"q_start_rad must be {N_JOINTS} finite angles, got {np.asarray(q_start_rad)!r}"
            )
        blend = scenario.start_blend_s if blend_s is None else float(blend_s)
        if not blend >= 0.0:
            raise ValueError(f"blend_s must be >= 0 s, got {blend_s!r}")
        q0.flags.writeable = False
        self.scenario = scenario
        self.q_start_rad = q0
        self.t_start_s = float(t_start_s)
        self.blend_s = blend
        self._out: Desired = (np.empty(N_JOINTS), np.empty(N_JOINTS), np.empty(N_JOINTS))
        self._lo = np.broadcast_to(np.asarray(
            -np.inf if q_min_rad is None else q_min_rad, dtype=np.float64), (N_JOINTS,))
        self._hi = np.broadcast_to(np.asarray(
            np.inf if q_max_rad is None else q_max_rad, dtype=np.float64), (N_JOINTS,))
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
        without numpy's per-call cost on 6-element arrays; it counts :attr:`holds` alike.
        """
        g0, g1, g2 = self.scenario._shape(t_s)
        amp, home, lo, hi = self._amp_f, self._home_f, self._lo_f, self._hi_f
        q = [a * g0 + h for a, h in zip(amp, home, strict=True)]
        dq = [a * g1 for a in amp]
        ddq = [a * g2 for a in amp]
        held = False
        for i, x in enumerate(q):
            if x < lo[i] or x > hi[i]:
                q[i] = min(max(x, lo[i]), hi[i])  # np.clip
                dq[i] = ddq[i] = 0.0
                held = True
        if held:
            self.holds += 1
        blend = self.blend_s
        u = (t_s - self.t_start_s) / blend if blend > 0.0 else 1.0
        if u >= 1.0:
            return q, dq, ddq
        b, b1, b2 = _smootherstep(u)
        b1 /= blend
        b2 /= blend * blend
        k1 = 2.0 * b1  # :meth:`Scenario.blend_into`, element by element
        for i, q0 in enumerate(self._q0_f):
            e = q[i] - q0
            ddq[i] = ddq[i] * b + k1 * dq[i] + b2 * e
            dq[i] = dq[i] * b + b1 * e
            q[i] = e * b + q0
        return q, dq, ddq


# -- strict parsing -----------------------------------------------------------------------


def parse_injection(row: Mapping[str, Any], *, source: str, where: str,
                    duration_s: float) -> Injection:
    """One ``[[faults]]`` entry, checked as in a scenario file (also the emulator's injection)."""
    return _Parser(source).injection(row, where, duration_s)


def _check_velocity(sc: Scenario, source: str, data: Mapping[str, Any],
                    dq_max: FloatArray) -> None:
    """The trajectory's peak velocity (ramp and steady swing, sampled at 1 ms) within limits."""
    horizon = min(sc.duration_s, sc.ramp_s + 2.0 * sc.period_s)
    t = np.linspace(0.0, horizon, max(2, min(200_000, round(horizon * 1000.0) + 1)))
    peak = np.abs(sc.sample(t)[1]).max(axis=0)
    for j, joint in enumerate(JOINT_NAMES):
        if peak[j] > dq_max[j]:
            raise value_error(
                source, "trajectory.period_s", data["trajectory"]["period_s"],
                f"joint {joint} would move at up to {peak[j]:.3g} rad/s, beyond its limit"
                f" {dq_max[j]:g} rad/s", "a longer period_s or ramp_s, or a smaller amplitude")


class _Parser:
    """Validates one scenario document, naming ``source`` in every error."""

    def __init__(self, source: str) -> None:
        self.source = source

    def error(self, key: str, value: object, problem: str, hint: str = "") -> ConfigError:
        return value_error(self.source, key, value, problem, hint)

    def missing(self, key: str, hint: str) -> ConfigError:
        return ConfigError(f"{self.source}: {key}: missing; {hint}")

    def table(
        self,
        data: Mapping[str, Any],
        where: str,
        required: Mapping[str, str],
        optional: Sequence[str] = (),
    ) -> Mapping[str, Any]:
        """Check a table's keys: all ``required`` present, nothing outside required/optional."""
        known = (*required, *optional)
        prefix = f"{where}." if where else ""
        for key, value in data.items():
            if key not in known:
                raise self.error(f"{prefix}{key}", value, "unknown key",
                                 did_you_mean(str(key), sorted(known)))
        for key, hint in required.items():
            if key not in data:
                raise self.missing(f"{prefix}{key}", hint)
        return data

    def sub_table(self, data: Mapping[str, Any], key: str) -> Mapping[str, Any]:
        if key not in data:
            raise self.missing(key, f"the file needs a [{key}] table")
        value = data[key]
        if not isinstance(value, Mapping):
            raise self.error(key, value, f"must be a table [{key}]")
        return value

    def array_of_tables(self, data: Mapping[str, Any], key: str) -> list[Mapping[str, Any]]:
        value = data.get(key, [])
        if not isinstance(value, list) or not all(isinstance(v, Mapping) for v in value):
            raise self.error(key, value, f"must be an array of tables [[{key}]]")
        return value

    def string(self, value: object, key: str, choices: Sequence[str] = ()) -> str:
        if not isinstance(value, str):
            raise self.error(key, value, "must be a string")
        if choices and value not in choices:
            raise self.error(key, value, f"must be one of {', '.join(choices)}",
                             did_you_mean(value, choices, list_known=False))
        if not choices and not value.strip():
            raise self.error(key, value, "must not be empty")
        return value

    def boolean(self, value: object, key: str) -> bool:
        if not isinstance(value, bool):
            raise self.error(key, value, "must be true or false")
        return value

    def number(
        self,
        value: object,
        key: str,
        lo: float,
        hi: float,
        *,
        lo_open: bool = False,
        hi_open: bool = False,
        unit: str = "",
    ) -> float:
        """A finite float in the interval ``lo..hi`` (ints accepted, bools not)."""
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise self.error(key, value, "must be a number")
        try:
            x = float(value)
        except OverflowError:  # an integer beyond any float
            x = math.inf
        below = x <= lo if lo_open else x < lo
        above = x >= hi if hi_open else x > hi
        if not math.isfinite(x) or below or above:
            interval = f"{'(' if lo_open else '['}{lo:g}, {hi:g}{')' if hi_open else ']'}"
            raise self.error(key, value, f"out of range {interval}{unit}")
        return x

    def integer(self, value: object, key: str, lo: int, hi: int) -> int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise self.error(key, value, "must be an integer")
        if not lo <= value <= hi:
            raise self.error(key, value, f"out of range [{lo}, {hi}]")
        return value

    def joint_vector(self, value: object, key: str, lo: float, hi: float) -> FloatArray:
        """3 values (hip, knee, ankle of both legs) or 6 (right leg, then left leg)."""
        if not isinstance(value, list) or len(value) not in (3, N_JOINTS):
            raise self.error(
                key, value, "must be a list of 3 (hip, knee, ankle) or 6 (right, left) numbers"
            )
        xs = [self.number(v, f"{key}[{i}]", lo, hi, unit=" rad") for i, v in enumerate(value)]
        if len(xs) == 3:
            xs = xs * 2
        return np.array(xs, dtype=np.float64)

    # -- the document -----------------------------------------------------------------------

    def scenario(
        self,
        data: Mapping[str, Any],
        q_min_rad: ArrayLike | None,
        q_max_rad: ArrayLike | None,
    ) -> Scenario:
        self.table(
            data,
            "",
            {
                "scenario": "the file needs a [scenario] table",
                "trajectory": "the file needs a [trajectory] table",
                "phases": "the file needs at least one [[phases]] entry",
            },
            ("faults",),
        )
        head = self.table(
            self.sub_table(data, "scenario"),
            "scenario",
            {"name": "a string", "duration_s": "the run length in seconds"},
            ("description",),
        )
        name = self.string(head["name"], "scenario.name")
        description = ""
        if "description" in head:
            if not isinstance(head["description"], str):
                raise self.error("scenario.description", head["description"], "must be a string")
            description = head["description"].strip()
        duration_s = self.number(
            head["duration_s"], "scenario.duration_s", 0.0, 86400.0, lo_open=True, unit=" s"
        )

        traj = self.table(
            self.sub_table(data, "trajectory"),
            "trajectory",
            {
                "period_s": "the squat period in seconds",
                "home_rad": "3 or 6 angles",
                "amplitude_rad": "3 or 6 angles",
            },
            ("ramp_s", "start_blend_s"),
        )
        period_s = self.number(traj["period_s"], "trajectory.period_s", 0.1, 600.0, unit=" s")
        ramp_s = self.number(
            traj.get("ramp_s", period_s), "trajectory.ramp_s", 0.0, 600.0, lo_open=True, unit=" s"
        )
        start_blend_s = self.number(
            traj.get("start_blend_s", DEFAULT_START_BLEND_S),
            "trajectory.start_blend_s",
            0.0,
            60.0,
            unit=" s",
        )
        home = self.joint_vector(
            traj["home_rad"], "trajectory.home_rad", -_MAX_ANGLE_RAD, _MAX_ANGLE_RAD
        )
        amp = self.joint_vector(
            traj["amplitude_rad"], "trajectory.amplitude_rad", -_MAX_ANGLE_RAD, _MAX_ANGLE_RAD
        )
        self.check_limits(traj, home, amp, q_min_rad, q_max_rad)

        phases = self.phases(data, duration_s)
        injections = tuple(
            self.injection(f, f"faults[{i}]", duration_s)
            for i, f in enumerate(self.array_of_tables(data, "faults"))
        )
        return Scenario(
            name=name,
            description=description,
            duration_s=duration_s,
            home_q_rad=home,
            amplitude_rad=amp,
            period_s=period_s,
            ramp_s=ramp_s,
            start_blend_s=start_blend_s,
            phases=phases,
            injections=injections,
        )

    def check_limits(
        self,
        traj: Mapping[str, Any],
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
        for j, joint in enumerate(JOINT_NAMES):
            for key, q in (("home_rad", home[j]), ("amplitude_rad", home[j] + amp[j])):
                if not lo[j] <= q <= hi[j]:
                    raise self.error(
                        f"trajectory.{key}",
                        traj[key],
                        f"joint {joint} reaches {q:.3f} rad, outside its limits "
                        f"[{lo[j]:g}, {hi[j]:g}] rad",
                    )

    def phases(self, data: Mapping[str, Any], duration_s: float) -> tuple[Phase, ...]:
        rows = self.array_of_tables(data, "phases")
        if not rows:
            raise self.error("phases", [], "needs at least one [[phases]] entry")
        parsed: list[tuple[str, float, Mode, bool]] = []
        for i, row in enumerate(rows):
            where = f"phases[{i}]"
            self.table(
                row,
                where,
                {"name": "a string", "t0_s": "the phase start in seconds", "mode": "hung/ground"},
                ("payload",),
            )
            name = self.string(row["name"], f"{where}.name")
            if any(name == p[0] for p in parsed):
                raise self.error(f"{where}.name", name, "duplicate phase name")
            t0 = self.number(row["t0_s"], f"{where}.t0_s", 0.0, duration_s, hi_open=True, unit=" s")
            if i == 0 and t0 != 0.0:
                raise self.error(f"{where}.t0_s", row["t0_s"], "the first phase must start at 0")
            if parsed and t0 <= parsed[-1][1]:
                raise self.error(
                    f"{where}.t0_s",
                    row["t0_s"],
                    f"must be later than the previous phase's start {parsed[-1][1]:g} s",
                )
            mode = Mode(self.string(row["mode"], f"{where}.mode", [m.value for m in Mode]))
            payload = self.boolean(row.get("payload", False), f"{where}.payload")
            parsed.append((name, t0, mode, payload))
        ends = [p[1] for p in parsed[1:]] + [duration_s]
        return tuple(
            Phase(name=n, t0_s=t0, t1_s=t1, mode=m, payload=pl)
            for (n, t0, m, pl), t1 in zip(parsed, ends, strict=True)
        )

    def injection(self, row: Mapping[str, Any], where: str, duration_s: float) -> Injection:
        if "kind" not in row:
            raise self.missing(f"{where}.kind",
                               f"one of {', '.join(k.value for k in InjectionKind)}")
        kind = InjectionKind(self.string(row["kind"], f"{where}.kind",
                                         [k.value for k in InjectionKind]))
        params = _FAULT_PARAMS[kind]
        for key, value in row.items():
            if key in ("fraction", "delay_s", "code") and key not in params:
                raise self.error(
                    f"{where}.{key}",
                    value,
                    f"not a parameter of {kind.value} (it takes: {', '.join(params) or 'none'})",
                )
        self.table(
            row,
            where,
            {
                "t_start_s": "the start time in seconds",
                **dict.fromkeys(params, f"for {kind.value}"),
            },
            ("kind", "t_end_s", "target"),
        )
        t_start = self.number(
            row["t_start_s"], f"{where}.t_start_s", 0.0, duration_s, hi_open=True, unit=" s"
        )
        t_end = self.number(
            row.get("t_end_s", duration_s),
            f"{where}.t_end_s",
            t_start,
            duration_s,
            lo_open=True,
            unit=" s",
        )
        joint_only = kind in _JOINT_TARGET_KINDS
        choices = list(JOINT_NAMES) if joint_only else ["all", *LEG_JOINTS, *JOINT_NAMES]
        if "target" not in row and joint_only:
            raise self.missing(f"{where}.target", f"{kind.value} needs the joint of one board")
        target = self.string(row.get("target", "all"), f"{where}.target", choices)
        if target == "all":
            joints: tuple[int, ...] = tuple(range(N_JOINTS))
        elif target in LEG_JOINTS:
            joints = LEG_JOINTS[target]
        else:
            joints = (JOINT_NAMES.index(target),)
        fraction = delay_s = None
        code = None
        if "fraction" in params:
            fraction = self.number(row["fraction"], f"{where}.fraction", 0.0, 1.0, lo_open=True)
        if "delay_s" in params:
            delay_s = self.number(
                row["delay_s"], f"{where}.delay_s", 0.0, _MAX_DELAY_S, lo_open=True, unit=" s"
            )
        if "code" in params:
            code = self.integer(row["code"], f"{where}.code", 1, 255)
        return Injection(
            kind=kind,
            t_start_s=t_start,
            t_end_s=t_end,
            target=target,
            joints=joints,
            fraction=fraction,
            delay_s=delay_s,
            code=code,
        )
