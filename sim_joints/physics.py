"""MuJoCo physics of the cCub lower body: six pitch joints, the crane hanger, the payload.

:class:`CcubPhysics` wraps ``sim_joints/model/ccub_lower_body.xml`` (whose comments, and
``sim_joints/README.md``, give the masses, lengths and joint parameters with their reasons).
It knows nothing of CAN or boards: the board emulator reads ``q_rad``/``dq_rad_s`` and hands
the torques of its six boards to :meth:`CcubPhysics.step`, which holds them over the sub-steps
of one control period (zero-order hold).

Support modes (:class:`~tdarc_hil.model.scenario.Mode`): the pelvis slides vertically only; the
lower limit of that slide is the hanger, a rope from a crane. ``HUNG``: the stop sits at
:data:`HANGER_HUNG_M` (soles 10 cm above the ground in the zero pose) and carries the robot.
``GROUND``: the crane lowers the stop at :data:`HANGER_SPEED_M_S` to :data:`HANGER_SLACK_M`,
far below the lowest squat, so the feet take the weight and the rope goes slack (it still
catches a collapsing robot). Back to ``HUNG``: the slack is taken up at once (the stop jumps
to just below the pelvis, which changes nothing physically) and the crane pulls the pelvis
up to the hung height. Crane moves have smooth (C2 velocity) ramps of :data:`HANGER_RAMP_S`.

Joint order of every (6,) array: right hip, knee, ankle, left hip, knee, ankle.
"""

from __future__ import annotations

import ctypes
import math
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import ArrayLike, NDArray

from sim_joints.drive import Drives
from tdarc_hil.base.errors import ConfigError, SimulationDivergedError
from tdarc_hil.base.extras import require
from tdarc_hil.model.scenario import Mode

if TYPE_CHECKING:
    import mujoco
else:  # without the emulator extra: one line naming it, not a bare ModuleNotFoundError
    mujoco = require("mujoco", "the cCub emulator")

FloatArray = NDArray[np.float64]


def _stop_profiling_timers() -> None:
    """Point MuJoCo's profiling clock (``mjcb_time``) at a native function that reads no clock.

    MuJoCo 4 times every stage of a step for ``mjData.timer`` with ``clock_gettime``: some 20
    readings a step. Natively they are vDSO calls (8.3 us a step with them, 7.2 us without,
    measured); where a clock reading is a system call, as inside User-Mode Linux (about
    90 us each), they made a 0.5 ms step cost 2.4 ms, five times real time. Nothing here reads
    ``mjData.timer``, so its figures are left meaningless for the whole process: the callback
    is libc's ``drand48``, a native ``double (void)`` (a Python callable would cost 7 us a
    step). It leaves MuJoCo's numerics untouched.
    """
    if mujoco.get_mjcb_time() is None:  # a clock someone set on purpose is kept
        mujoco.set_mjcb_time(_NO_CLOCK)


def _load_model(path: Path) -> mujoco.MjModel:
    _stop_profiling_timers()
    return mujoco.MjModel.from_xml_path(str(path))


#: libc's ``drand48`` as a native ``double (void)``, kept alive for MuJoCo's callback.
_NO_CLOCK = ctypes.CFUNCTYPE(ctypes.c_double)(("drand48", ctypes.CDLL(None)))

__all__ = [
    "DEFAULT_MODEL_PATH",
    "CcubPhysics",
    "Mode",
    "SimulationDivergedError",
]

DEFAULT_MODEL_PATH = Path(__file__).resolve().parent / "model" / "ccub_lower_body.xml"

DEFAULT_TIMESTEP_S = 0.0005
"""MuJoCo step; 2 sub-steps per 1 ms control period (README: energy and cost)."""
DEFAULT_SUBSTEPS = 2

HANGER_HUNG_M = 0.776
"""Height of the hip axes when hung: soles 0.10 m above the ground in the zero pose."""
HANGER_SLACK_M = 0.45
"""Where the hanger stop rests on the ground: 0.15 m below the lowest squat (0.60 m)."""
HANGER_SPEED_M_S = 0.15
"""Crane speed: touch-down at <= 0.15 m/s, like a drop of about 1 mm."""
HANGER_RAMP_S = 0.1
"""Time of the crane's smooth speed-up and slow-down."""
HANGER_TAKEUP_M = 0.005
"""On lift-off the slack rope is taken up to this distance below the pelvis before pulling."""

_PELVIS_JOINT = "pelvis_z"
_SOLES = ("r_sole", "l_sole")


class _CraneMove:
    """A 1-D move from ``z0`` to ``z1`` starting at ``t0_s``: smootherstep speed ramps.

    The speed rises from 0 to ``v`` over ``ramp_s`` as ``6u^5 - 15u^4 + 10u^3``, cruises,
    and falls back symmetrically, so position, speed and acceleration are continuous.
    """

    __slots__ = ("_cruise_s", "_dir", "_dist", "_ramp_s", "_speed", "duration_s", "t0_s", "z1")

    def __init__(self, z0: float, z1: float, t0_s: float, speed: float, ramp_s: float) -> None:
        self.t0_s = t0_s
        self.z1 = z1
        self._dist = abs(z1 - z0)
        self._dir = 1.0 if z1 >= z0 else -1.0
        if self._dist < speed * ramp_s:  # too short to reach full speed
            speed = self._dist / ramp_s
        self._speed = speed
        self._ramp_s = ramp_s
        self._cruise_s = (self._dist - speed * ramp_s) / speed if speed > 0.0 else 0.0
        self.duration_s = 2.0 * ramp_s + self._cruise_s

    @staticmethod
    def _ramp_distance(u: float) -> float:
        """Integral over [0, u] of the smootherstep (1/2 at u = 1)."""
        return u**4 * (2.5 + u * (u - 3.0))

    def position(self, t_s: float) -> float:
        tau = t_s - self.t0_s
        z0 = self.z1 - self._dir * self._dist
        if tau <= 0.0:
            return z0
        if tau >= self.duration_s:
            return self.z1
        v, tr = self._speed, self._ramp_s
        if tau < tr:
            s = v * tr * self._ramp_distance(tau / tr)
        elif tau < tr + self._cruise_s:
            s = 0.5 * v * tr + v * (tau - tr)
        else:
            s = self._dist - v * tr * self._ramp_distance((self.duration_s - tau) / tr)
        return z0 + self._dir * s


class CcubPhysics:
    """The cCub lower body in MuJoCo, stepped one control period at a time.

    Parameters
    ----------
    model_path
        The MJCF file; default :data:`DEFAULT_MODEL_PATH`.
    timestep_s
        MuJoCo's integration step (overrides the file's).
    substeps
        Sub-steps per control period: ``period_s = timestep_s * substeps``.
    hanger_speed_m_s
        Crane speed when lowering or lifting the robot.
    """

    def __init__(
        self,
        model_path: str | Path | None = None,
        *,
        timestep_s: float = DEFAULT_TIMESTEP_S,
        substeps: int = DEFAULT_SUBSTEPS,
        hanger_speed_m_s: float = HANGER_SPEED_M_S,
    ) -> None:
        if not timestep_s > 0.0:
            raise ConfigError(f"timestep_s must be > 0 s, got {timestep_s!r}")
        if substeps < 1:
            raise ConfigError(f"substeps must be >= 1, got {substeps!r}")
        if not hanger_speed_m_s > 0.0:
            raise ConfigError(f"hanger_speed_m_s must be > 0 m/s, got {hanger_speed_m_s!r}")
        path = DEFAULT_MODEL_PATH if model_path is None else Path(model_path)
        self._model = _load_model(path)
        m = self._model
        m.opt.timestep = timestep_s
        m.opt.enableflags |= mujoco.mjtEnableBit.mjENBL_ENERGY
        self._data = mujoco.MjData(m)
        self._scratch = mujoco.MjData(m)  # for mj_setConst and static torques
        self._substeps = substeps
        self._hanger_speed = hanger_speed_m_s

        # the model's own joint table: the joints its six actuators drive, in actuator order
        if m.nu != 6:
            raise ConfigError(f"{path}: {m.nu} actuators; the model must drive six leg joints")
        names = tuple(str(m.joint(int(m.actuator_trnid[i, 0])).name) for i in range(m.nu))
        qadr = [int(m.joint(n).qposadr[0]) for n in names]
        vadr = [int(m.joint(n).dofadr[0]) for n in names]
        if qadr != list(range(qadr[0], qadr[0] + 6)) or vadr != list(range(vadr[0], vadr[0] + 6)):
            raise ConfigError(f"{path}: the joints of actuators 0-5 ({', '.join(names)}) must be"
                              " consecutive in the model")
        self._joint_names = names
        self._q = slice(qadr[0], qadr[0] + 6)
        self._v = slice(vadr[0], vadr[0] + 6)
        pelvis = m.joint(_PELVIS_JOINT)
        self._pelvis_jnt = int(pelvis.id)
        self._pelvis_q = int(pelvis.qposadr[0])
        self._pelvis_v = int(pelvis.dofadr[0])
        self._soles = frozenset(int(m.geom(n).id) for n in _SOLES)
        self._payload_body = int(m.body("payload").id)
        self._payload_mass_kg = float(m.numeric("payload_mass_kg").data[0])
        self._payload_inertia = np.array(m.numeric("payload_inertia_kgm2").data, dtype=float)
        self._payload_inertia_per_kg = self._payload_inertia / self._payload_mass_kg
        self._robot_mass_kg = float(np.sum(m.body_mass)) - float(m.body_mass[self._payload_body])
        self._contact_force = np.zeros(6)
        self._bias = np.zeros(m.nv)
        self._badqacc = int(mujoco.mjtWarning.mjWARN_BADQACC)
        self._drives: Drives | None = None
        self._coulomb = np.array(m.dof_frictionloss[self._v], dtype=np.float64)
        # the Coulomb levels as floats; whether the model's friction limits are those now (a
        # write skipped); the (dq / v)^2 beyond which the drives' Stribeck friction is them
        self._coulomb_f, self._at_coulomb, self._coulomb_beyond = (
            self._coulomb_floats(), False, math.inf)
        # views into the model and data, taken once: MuJoCo's accessors cost 0.1-0.8 us each
        d = self._data
        self._h_s = float(m.opt.timestep)
        self._ctrl, self._qpos_j = d.ctrl, d.qpos[self._q]
        self._qvel_j, self._friction_j = d.qvel[self._v], m.dof_frictionloss[self._v]
        self._badqacc_stat = d.warning[self._badqacc]

        self._mode = Mode.HUNG
        self._payload = False
        self._crane: _CraneMove | None = None
        self.reset(np.zeros(6))

    # -- set-up ---------------------------------------------------------------------------

    def reset(self, q0_rad: ArrayLike, *, mode: Mode = Mode.HUNG) -> None:
        """Restart at time 0 at rest in pose ``q0_rad`` (6,), hung or standing.

        ``mode=Mode.GROUND`` places the pelvis so that the lowest sole just touches the
        ground (it then settles by the contact's give, well under a millimetre). The payload
        state is kept.
        """
        q0 = self._joint_vector(q0_rad, "q0_rad")
        m, d = self._model, self._data
        mujoco.mj_resetData(m, d)
        d.qpos[self._q] = q0
        d.qpos[self._pelvis_q] = HANGER_HUNG_M
        self._crane = None
        self._mode = mode
        if mode is Mode.GROUND:
            mujoco.mj_kinematics(m, d)
            d.qpos[self._pelvis_q] -= self._lowest_sole_m()
            self._set_stop(HANGER_SLACK_M)
        else:
            self._set_stop(HANGER_HUNG_M)
        mujoco.mj_forward(m, d)

    def set_joint_losses(
        self,
        *,
        damping_nms: float | None = None,
        frictionloss_nm: float | None = None,
        armature_kgm2: float | None = None,
    ) -> None:
        """Override viscous damping, dry friction and/or armature of all six joints."""
        m = self._model
        for value, field, name in (
            (damping_nms, m.dof_damping, "damping_nms"),
            (frictionloss_nm, m.dof_frictionloss, "frictionloss_nm"),
            (armature_kgm2, m.dof_armature, "armature_kgm2"),
        ):
            if value is None:
                continue
            if not value >= 0.0:
                raise ValueError(f"{name} must be >= 0, got {value!r}")
            field[self._v] = value
        self._coulomb = np.array(m.dof_frictionloss[self._v], dtype=np.float64)
        self._coulomb_f = self._coulomb_floats()
        self._at_coulomb = False
        if self._drives is not None:
            self._coulomb_beyond = self._drives.coulomb_beyond(self._coulomb_f)
        self._set_const()

    def set_drives(self, drives: Drives | None) -> None:
        """Put a drive model (torque lag, ripple, Stribeck friction) between the torques
        handed to :meth:`step` and the joints; None: the torques act as given."""
        if drives is not None and drives.n != 6:
            raise ValueError(f"drives must model 6 joints, got {drives.n}")
        if drives is None or drives.params.stribeck_nm == 0.0:
            self._model.dof_frictionloss[self._v] = self._coulomb
        self._drives = drives
        self._at_coulomb = False
        self._coulomb_beyond = (math.inf if drives is None
                                else drives.coulomb_beyond(self._coulomb_f))

    @property
    def drives(self) -> Drives | None:
        """The drive model in use, if any."""
        return self._drives

    def set_payload_mass(self, mass_kg: float) -> None:
        """The payload's mass when attached (the same plate, its inertia scaled with it)."""
        if not (math.isfinite(mass_kg) and mass_kg > 0.0):
            raise ValueError(f"payload mass_kg must be finite and > 0, got {mass_kg!r}")
        self._payload_mass_kg = float(mass_kg)
        self._payload_inertia = self._payload_inertia_per_kg * mass_kg
        if self._payload:
            b = self._payload_body
            self._model.body_mass[b] = self._payload_mass_kg
            self._model.body_inertia[b] = self._payload_inertia
            self._set_const()

    # -- modes ----------------------------------------------------------------------------

    @property
    def mode(self) -> Mode:
        """The support mode last requested (the crane may still be moving)."""
        return self._mode

    def set_mode(self, mode: Mode) -> None:
        """Lower the robot to the ground or lift it off, starting now (no-op if unchanged)."""
        if mode is self._mode:
            return
        stop = self.hanger_height_m
        if mode is Mode.GROUND:
            target = HANGER_SLACK_M
        else:  # take up the slack, then pull
            stop = max(stop, self.pelvis_height_m - HANGER_TAKEUP_M)
            target = max(HANGER_HUNG_M, stop)
        self._mode = mode
        self._crane = _CraneMove(stop, target, self.time_s, self._hanger_speed, HANGER_RAMP_S)
        self._set_stop(stop)

    @property
    def crane_moving(self) -> bool:
        """Whether the hanger is still being lowered or raised."""
        return self._crane is not None

    @property
    def payload_attached(self) -> bool:
        """Whether the 3.3 kg payload sits on the pelvis."""
        return self._payload

    def set_payload(self, attached: bool) -> None:
        """Put the payload on the pelvis or take it off, instantly (its mass and inertia)."""
        attached = bool(attached)
        if attached == self._payload:
            return
        m = self._model
        b = self._payload_body
        m.body_mass[b] = self._payload_mass_kg if attached else 0.0
        m.body_inertia[b] = self._payload_inertia if attached else 0.0
        self._payload = attached
        self._set_const()

    # -- stepping -------------------------------------------------------------------------

    def step(self, tau_nm: ArrayLike, dt_s: float | None = None) -> None:
        """Apply the joint torques ``tau_nm`` (6,) for ``dt_s`` (default one control period).

        ``dt_s`` must be a whole number of MuJoCo steps. The torques are held constant over
        the sub-steps (zero-order hold, as a board holds its latest setpoint).

        Raises
        ------
        ValueError
            A torque is not finite, the shape is wrong or ``dt_s`` is not a whole number of
            steps.
        SimulationDivergedError
            MuJoCo found non-finite accelerations (it resets its state when it does).
        """
        m, d = self._model, self._data
        n = self._substeps if dt_s is None else self._steps_for(dt_s)
        ctrl = self._ctrl
        try:
            ctrl[:] = tau_nm
        except (ValueError, TypeError) as err:
            raise ValueError(
                f"tau_nm must be 6 finite torques ({', '.join(self._joint_names)}), "
                f"got {np.asarray(tau_nm)!r}"
            ) from err
        cmd = ctrl.tolist()
        if not all(map(math.isfinite, cmd)):
            bad = np.asarray(tau_nm)
            ctrl[:] = 0.0
            raise ValueError(f"tau_nm must be 6 finite torques, got {bad!r}")
        warning = self._badqacc_stat
        bad_before = warning.number
        crane = self._crane
        drives = self._drives
        if crane is None:
            if drives is None:
                mujoco.mj_step(m, d, n)
            else:
                self._drive_steps(drives, cmd, n)
        else:
            step = mujoco.mj_step
            for _ in range(n):
                self._set_stop(crane.position(d.time))
                if drives is not None:
                    self._drive_steps(drives, cmd, 1)
                else:
                    step(m, d)
            if d.time - crane.t0_s >= crane.duration_s:
                self._set_stop(crane.z1)
                self._crane = None
        if warning.number != bad_before:
            raise SimulationDivergedError(
                f"MuJoCo reported unstable accelerations at t = {d.time:.4f} s "
                f"(tau_nm = {np.asarray(tau_nm)!r}); the state was reset by MuJoCo"
            )

    def _coulomb_floats(self) -> list[float]:
        levels: list[float] = self._coulomb.tolist()
        return levels

    def _drive_steps(self, drives: Drives, cmd: list[float], n: int) -> None:
        """``n`` MuJoCo steps, each after the drives' motor torques for the setpoints ``cmd``
        and their friction limits for it (the friction limits written only when they
        change)."""
        m, d = self._model, self._data
        step, substep = mujoco.mj_step, drives.core.substep
        h_s, qpos, qvel, ctrl = self._h_s, self._qpos_j, self._qvel_j, self._ctrl
        friction, coulomb, beyond = self._friction_j, self._coulomb_f, self._coulomb_beyond
        for _ in range(n):
            self._at_coulomb = substep(cmd, h_s, qpos, qvel, ctrl, friction, coulomb, beyond,
                                       self._at_coulomb)
            step(m, d)

    def _steps_for(self, dt_s: float) -> int:
        h = float(self._model.opt.timestep)
        n = round(dt_s / h)
        if n < 1 or abs(n * h - dt_s) > 1e-9 * max(1.0, dt_s):
            raise ValueError(
                f"dt_s = {dt_s!r} s is not a positive whole number of MuJoCo steps of {h!r} s"
            )
        return n

    # -- state ----------------------------------------------------------------------------

    @property
    def joint_names(self) -> tuple[str, ...]:
        """The six joints, in the order of every (6,) array."""
        return self._joint_names

    @property
    def q_rad(self) -> FloatArray:
        """Joint angles (6,), rad (a copy)."""
        return np.array(self._data.qpos[self._q], dtype=np.float64)

    def joint_state(self) -> tuple[list[float], list[float]]:
        """``q_rad`` and ``dq_rad_s`` as lists of Python floats (the boards' sampling)."""
        return self._qpos_j.tolist(), self._qvel_j.tolist()

    @property
    def dq_rad_s(self) -> FloatArray:
        """Joint velocities (6,), rad/s (a copy)."""
        return np.array(self._data.qvel[self._v], dtype=np.float64)

    @property
    def time_s(self) -> float:
        """Simulated time since :meth:`reset`, s."""
        return float(self._data.time)

    @property
    def timestep_s(self) -> float:
        """MuJoCo's integration step, s."""
        return float(self._model.opt.timestep)

    @property
    def substeps(self) -> int:
        """MuJoCo steps per control period."""
        return self._substeps

    @property
    def period_s(self) -> float:
        """The control period one :meth:`step` advances by default, s."""
        return self.timestep_s * self._substeps

    @property
    def pelvis_height_m(self) -> float:
        """Height of the hip axes above the ground, m."""
        return float(self._data.qpos[self._pelvis_q])

    @property
    def pelvis_velocity_m_s(self) -> float:
        """Vertical velocity of the pelvis, m/s."""
        return float(self._data.qvel[self._pelvis_v])

    @property
    def hanger_height_m(self) -> float:
        """Where the hanger stop is now (the pelvis cannot go lower), m."""
        return float(self._model.jnt_range[self._pelvis_jnt, 0])

    @property
    def robot_mass_kg(self) -> float:
        """The robot's mass without the payload (18.3 kg)."""
        return self._robot_mass_kg

    @property
    def payload_mass_kg(self) -> float:
        """The payload's mass when attached (3.3 kg)."""
        return self._payload_mass_kg

    @property
    def total_mass_kg(self) -> float:
        """Robot plus payload, if attached."""
        return self._robot_mass_kg + (self._payload_mass_kg if self._payload else 0.0)

    @property
    def model(self) -> mujoco.MjModel:
        """The MuJoCo model (for viewers and diagnostics; change it through this class)."""
        return self._model

    @property
    def data(self) -> mujoco.MjData:
        """The MuJoCo data (for viewers and diagnostics)."""
        return self._data

    # -- derived quantities (one mj_forward each: not for the 1 kHz path) ----------------

    def gravity_torques(self, q_rad: ArrayLike) -> FloatArray:
        """Joint torques (6,) that hold the hung legs still in pose ``q_rad``, N m.

        The gravity part of the bias forces at zero velocity with the pelvis held: hung, the
        equilibrium torques; the boards' losses (friction) are not included.
        """
        q = self._joint_vector(q_rad, "q_rad")
        m, s = self._model, self._scratch
        s.qpos[:] = self._data.qpos
        s.qpos[self._q] = q
        s.qvel[:] = 0.0
        mujoco.mj_kinematics(m, s)
        mujoco.mj_comPos(m, s)
        mujoco.mj_rne(m, s, 0, self._bias)
        return self._bias[self._v].copy()

    def static_torques(self) -> FloatArray:
        """:meth:`gravity_torques` at the current pose, N m."""
        return self.gravity_torques(self._data.qpos[self._q])

    def ground_force_n(self) -> float:
        """Total normal contact force of the ground on the soles now, N."""
        m, d = self._model, self._data
        mujoco.mj_forward(m, d)
        total = 0.0
        for i in range(d.ncon):
            c = d.contact[i]
            if c.efc_address < 0 or not ({int(c.geom1), int(c.geom2)} & self._soles):
                continue
            mujoco.mj_contactForce(m, d, i, self._contact_force)
            total += float(self._contact_force[0])
        return total

    def energy_j(self) -> float:
        """Kinetic plus gravitational potential energy now, J (zero potential at z = 0)."""
        mujoco.mj_forward(self._model, self._data)
        return float(self._data.energy[0] + self._data.energy[1])

    # -- internals ------------------------------------------------------------------------

    def _set_stop(self, z_m: float) -> None:
        self._model.jnt_range[self._pelvis_jnt, 0] = z_m

    def _set_const(self) -> None:
        """Recompute the model's derived constants after a mass/inertia/armature change."""
        mujoco.mj_setConst(self._model, self._scratch)

    def _lowest_sole_m(self) -> float:
        """Height of the lowest sole corner (after mj_kinematics on the live data)."""
        m, d = self._model, self._data
        low = math.inf
        for g in self._soles:
            half = m.geom_size[g]
            corners = np.array(
                [[sx, sy, -half[2]] for sx in (-half[0], half[0]) for sy in (-half[1], half[1])]
            )
            z = d.geom_xpos[g, 2] + corners @ d.geom_xmat[g].reshape(3, 3)[2]
            low = min(low, float(z.min()))
        return low

    def _joint_vector(self, value: ArrayLike, name: str) -> FloatArray:
        q = np.asarray(value, dtype=np.float64)
        if q.shape != (6,) or not np.isfinite(q).all():
            raise ValueError(
                f"{name} must be 6 finite values ({', '.join(self._joint_names)}), got {q!r}"
            )
        return q
