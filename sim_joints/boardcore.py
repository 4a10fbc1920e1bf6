"""The board side's per-period work as plain typed code: the boards' state machine, the drives.

:class:`BoardCore` is the state of one joint board and its methods are the one definition of
what the board does: ARM, DISARM and CLEAR_FAULT (:meth:`BoardCore.command`), the watchdog's
expiry (:meth:`BoardCore.expire`), a latched fault (:meth:`BoardCore.enter`,
:meth:`BoardCore.inject`), the status bits (:meth:`BoardCore.status`), the torque the
motor applies (:meth:`BoardCore.applied`), a TORQUE frame's setpoint
(:meth:`BoardCore.torque`), a SYNC's STATE reply (:meth:`BoardCore.sync`) and the timers
of a period (:meth:`BoardCore.tick`). The functions
below run them over the boards of one bus in one pass each (the emulator's per-period path:
:func:`answer_sync`, :func:`deliver_torque`, :func:`tick_boards`, :func:`applied_torques`,
:func:`measure`); :class:`sim_joints.boards.JointBoard` is one board's interface (checked
parameters, the protocol's enums, decoded frames) over one :class:`BoardCore`.

:class:`DriveCore` is the state and the per-sub-step arithmetic of the drives between the
boards' setpoints and the joints (:class:`sim_joints.drive.Drives`, which holds one): the
torque lag, the ripple and the Stribeck friction limits, written into MuJoCo's arrays
(:meth:`DriveCore.substep`, which the physics calls before each MuJoCo step).

States, fault codes and commands are the protocol's codes as plain ints here (the enums stay in
:mod:`drivers.protocol`, so that they are the same objects whichever build of this module
runs); every frame is built by :mod:`drivers.protocol`, the one copy of the wire format.

Compiled build. The same source, compiled by mypyc (``scripts/build_compiled.py``, which
``scripts/setup.sh`` runs): on import this source looks for its compiled copy and uses its
names only if it was built from exactly this file (:func:`tdarc_hil.base.compiled.load`;
``TDARC_KERNEL=interpreted`` keeps the source). The arithmetic is the same IEEE double
operations in the same order (built without fused multiply-add, ``round`` the built-in):
``tests/test_boards.py`` and ``tests/test_drive.py`` hold the two builds bit for bit equal.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any, Final

from drivers import protocol as p
from tdarc_hil.base import compiled

__all__ = ["BoardCore", "DriveCore", "answer_sync", "applied_torques", "deliver_torque",
           "measure", "tick_boards"]

Frame = tuple[int, bytes]
#: A frame of the board of joint ``joint`` (its index in the emulator's joint order).
JointFrame = tuple[int, Frame]

# the protocol's codes, as ints
DISABLED: Final = int(p.BoardState.DISABLED)
ENABLED: Final = int(p.BoardState.ENABLED)
FAULT: Final = int(p.BoardState.FAULT)
WATCHDOG: Final = int(p.BoardState.WATCHDOG_TIMEOUT)
ARM: Final = int(p.Command.ARM)
DISARM: Final = int(p.Command.DISARM)
CLEAR_FAULT: Final = int(p.Command.CLEAR_FAULT)
NO_FAULT: Final = int(p.FaultCode.NONE)
WATCHDOG_FAULT: Final = int(p.FaultCode.WATCHDOG_TIMEOUT)
_BIT_ENABLED: Final = int(p.StatusBits.ENABLED)
_BIT_FAULT: Final = int(p.StatusBits.FAULT)
_BIT_WATCHDOG: Final = int(p.StatusBits.WATCHDOG)
_BIT_SATURATED: Final = int(p.StatusBits.SATURATED)
_BIT_STALE: Final = int(p.StatusBits.STALE_SETPOINT)
_COUNTER8: Final = p.COUNTER8_MASK

_Q_LIMIT_RAD: Final = p.SCALES["Position"].maximum
_DQ_MIN: Final = p.SCALES["Velocity"].minimum
_DQ_MAX: Final = p.SCALES["Velocity"].maximum
#: Encoder-noise draws taken from a board's generator at a time (see ``BoardCore.normals``).
NOISE_BLOCK: Final = 1024
_TWO_PI: Final = 2.0 * math.pi

_state_frame: Final = p.make_state_frame_in_range
_emcy_frame: Final = p.make_emcy_frame
_heartbeat_frame: Final = p.make_heartbeat_frame
_BoardState: Final = p.BoardState
_FaultCode: Final = p.FaultCode


class BoardCore:
    """The state of one joint board (see the module docstring); the parameters are those of
    :class:`sim_joints.boards.JointBoard`, checked there, with the times in integer ns."""

    # the board's parameters
    node_id: int
    leg_slot: int
    slot_index: int
    #: the board's joint, its index in the emulator's joint order (the joint of its frames)
    joint: int
    tau_max_nm: float
    watchdog_ns: int
    heartbeat_ns: int
    damping_nms: float
    counts_per_rad: float
    rad_per_count: float
    noise_rad: float
    #: the noise's generator (a numpy Generator; None without noise)
    rng: Any
    #: standard normal draws of ``rng`` not used yet, newest last (drawn in blocks: one scalar
    #: draw costs about 0.5 us, a block of them a tenth of that each; the sequence is the
    #: same, so ``rng`` must be this board's own)
    normals: list[float]
    # its state
    state: int  #: a :class:`~drivers.protocol.BoardState` value
    fault: int  #: a :class:`~drivers.protocol.FaultCode` value (NONE unless latched)
    saturated: bool  #: whether the last applied setpoint was clipped at ``tau_max_nm``
    stale_setpoint: bool  #: whether the last TORQUE counter did not match the last SYNC
    setpoint_nm: float
    setpoint_enable: bool
    last_torque_ns: int
    last_sync8: int  #: the low byte of the last SYNC's counter; -1 before the first
    hb_started: bool  #: whether the first tick has set the heartbeat's schedule
    hb_next_ns: int
    hb_seq: int
    emcy: list[Frame]  #: EMCY frames not handed out yet
    q_rad: float  #: the joint's true angle, as last measured
    dq_rad_s: float  #: and its velocity

    def __init__(self, node_id: int, leg_slot: int, slot_index: int, tau_max_nm: float,
                 watchdog_ns: int, heartbeat_ns: int, damping_nms: float,
                 encoder_counts_per_rev: int, noise_rad: float, rng: Any,
                 joint: int = 0) -> None:
        self.node_id = node_id
        self.leg_slot = leg_slot
        self.slot_index = slot_index
        self.joint = joint
        self.tau_max_nm = tau_max_nm
        self.watchdog_ns = watchdog_ns
        self.heartbeat_ns = heartbeat_ns
        self.damping_nms = damping_nms
        self.counts_per_rad = encoder_counts_per_rev / _TWO_PI
        self.rad_per_count = _TWO_PI / encoder_counts_per_rev
        self.noise_rad = noise_rad
        self.rng = rng
        self.normals = []
        self.state = DISABLED
        self.fault = NO_FAULT
        self.saturated = False
        self.stale_setpoint = False
        self.setpoint_nm = 0.0
        self.setpoint_enable = False
        self.last_torque_ns = 0
        self.last_sync8 = -1
        self.hb_started = False
        self.hb_next_ns = 0
        self.hb_seq = 0
        self.emcy = []
        self.q_rad = 0.0
        self.dq_rad_s = 0.0

    # -- the state machine ----------------------------------------------------------------

    def command(self, command: int, now_ns: int) -> None:
        """A COMMAND addressed to this board at ``now_ns``: ARM from DISABLED (the watchdog
        starts), DISARM from ENABLED, CLEAR_FAULT from a latched state; others are refused."""
        state = self.state
        if command == ARM:
            if state == DISABLED:
                self.state = ENABLED
                self.last_torque_ns = now_ns
                self.setpoint_nm = 0.0
                self.setpoint_enable = False
                self.saturated = False
        elif command == DISARM:
            if state == ENABLED:
                self.state = DISABLED
                self.saturated = False
        elif command == CLEAR_FAULT and state in (FAULT, WATCHDOG):
            self.state = DISABLED
            self.fault = NO_FAULT
            self.saturated = False

    def enter(self, state: int, fault: int, detail: int) -> None:
        """Latch ``state`` (FAULT or WATCHDOG_TIMEOUT) with ``fault``; its EMCY is pending."""
        self.state = state
        self.fault = fault
        self.saturated = False
        self.emcy.append(_emcy_frame(self.node_id, _FaultCode(fault), _BoardState(state),
                                     detail))

    def expire(self, now_ns: int) -> None:
        """The watchdog at ``now_ns``: an ENABLED board without a TORQUE frame for
        ``watchdog_ns`` latches WATCHDOG_TIMEOUT."""
        if self.state == ENABLED and now_ns - self.last_torque_ns >= self.watchdog_ns:
            self.enter(WATCHDOG, WATCHDOG_FAULT, 0)

    def inject(self, fault: int, detail: int) -> list[Frame]:
        """An injected fault: FAULT with ``fault`` (zero torque) and its EMCY frame, sent
        once; a board already in FAULT keeps its first fault and sends nothing."""
        if self.state == FAULT:
            return []
        self.enter(FAULT, fault, detail)
        return self.take_emcy()

    def take_emcy(self) -> list[Frame]:
        """The pending EMCY frames, handed out once."""
        out = self.emcy
        if not out:
            return []
        self.emcy = []
        return out

    def status(self) -> int:
        """The STATUS byte of the next STATE frame (:class:`~drivers.protocol.StatusBits`)."""
        state = self.state
        bits = (_BIT_ENABLED if state == ENABLED else _BIT_FAULT if state == FAULT
                else _BIT_WATCHDOG if state == WATCHDOG else 0)
        if self.saturated:
            bits |= _BIT_SATURATED
        if self.stale_setpoint:
            bits |= _BIT_STALE
        return bits

    def applied(self, dq_rad_s: float) -> float:
        """The torque the motor applies now at joint velocity ``dq_rad_s``, N m: ENABLED the
        setpoint (if its frame carried ENABLE), WATCHDOG_TIMEOUT joint damping, each clipped
        at ``tau_max_nm``; otherwise zero."""
        state = self.state
        if state == ENABLED:
            if not self.setpoint_enable:
                return 0.0
            tau = self.setpoint_nm
        elif state == WATCHDOG:
            tau = -self.damping_nms * dq_rad_s
        else:
            return 0.0
        lim = self.tau_max_nm
        return lim if tau > lim else -lim if tau < -lim else tau

    def torque(self, leg_slot: int, tau_nm: tuple[float, float, float], counter8: int,
               enable: bool, now_ns: int) -> None:
        """The fields of a TORQUE frame at ``now_ns``: the setpoint of this board's slot
        restarts the watchdog (the frames of other leg slots are not this board's)."""
        if leg_slot != self.leg_slot:
            return
        self.last_torque_ns = now_ns
        tau = tau_nm[self.slot_index]
        self.setpoint_nm = tau
        self.setpoint_enable = enable
        last = self.last_sync8
        self.stale_setpoint = last >= 0 and counter8 != last
        if self.state == ENABLED:
            self.saturated = enable and abs(tau) > self.tau_max_nm

    def sync(self, counter: int, now_ns: int) -> Frame:
        """SYNC ``counter`` at ``now_ns``: the watchdog, then the STATE reply (an EMCY of a
        watchdog that expired now is pending, to go first).

        The STATE frame samples the encoder: the angle plus noise, quantised to whole counts
        and held inside the wire's range, the velocity held inside it, and :meth:`status`.
        """
        self.last_sync8 = counter & _COUNTER8
        self.expire(now_ns)
        dq = self.dq_rad_s
        dq = _DQ_MIN if dq < _DQ_MIN else _DQ_MAX if dq > _DQ_MAX else dq
        q = self.q_rad
        noise = self.noise_rad
        if noise:
            normals = self.normals
            if not normals:
                self.normals = normals = self.rng.standard_normal(NOISE_BLOCK)[::-1].tolist()
            q += noise * normals.pop()
        q = round(q * self.counts_per_rad) * self.rad_per_count
        if not -_Q_LIMIT_RAD <= q <= _Q_LIMIT_RAD:
            q = math.copysign(_Q_LIMIT_RAD, q)
        return _state_frame(self.node_id, q, dq, counter, self.status())

    def tick(self, now_ns: int) -> list[Frame]:
        """The timers at ``now_ns``: the watchdog, the HEARTBEAT when due (the first on the
        first tick; after a long gap the next one period on, not a burst); the frames due."""
        self.expire(now_ns)
        if self.hb_started and now_ns < self.hb_next_ns and not self.emcy:
            return []  # the common case: nothing due
        out = self.take_emcy()
        if not self.hb_started:
            self.hb_started = True
            self.hb_next_ns = now_ns
        if now_ns >= self.hb_next_ns:
            out.append(_heartbeat_frame(self.node_id, _BoardState(self.state), self.hb_seq,
                                        _FaultCode(self.fault)))
            self.hb_seq = (self.hb_seq + 1) & 0xFF
            self.hb_next_ns += self.heartbeat_ns
            if self.hb_next_ns <= now_ns:
                self.hb_next_ns = now_ns + self.heartbeat_ns
        return out


# -- the boards of one bus, one pass each ------------------------------------------------------


def answer_sync(boards: Sequence[BoardCore], counter: int,
                now_ns: int) -> tuple[list[JointFrame], list[JointFrame]]:
    """Every board answers SYNC ``counter`` at ``now_ns`` (:meth:`BoardCore.sync`): the
    frames due first (EMCY of a watchdog that expired now), and the STATE replies in board
    order."""
    pre: list[JointFrame] = []
    states: list[JointFrame] = []
    for b in boards:
        frame = b.sync(counter, now_ns)
        if b.emcy:
            for emcy in b.take_emcy():
                pre.append((b.joint, emcy))
        states.append((b.joint, frame))
    return pre, states


def deliver_torque(boards: Sequence[BoardCore], leg_slot: int,
                   tau_nm: tuple[float, float, float], counter8: int, enable: bool,
                   now_ns: int) -> list[JointFrame]:
    """Every board takes the fields of one TORQUE frame (:meth:`BoardCore.torque`); the
    EMCY frames pending."""
    out: list[JointFrame] = []
    for b in boards:
        b.torque(leg_slot, tau_nm, counter8, enable, now_ns)
        if b.emcy:
            for emcy in b.take_emcy():
                out.append((b.joint, emcy))
    return out


def tick_boards(boards: Sequence[BoardCore], now_ns: int) -> list[JointFrame]:
    """Every board's :meth:`BoardCore.tick`: the frames due."""
    out: list[JointFrame] = []
    for b in boards:
        for frame in b.tick(now_ns):
            out.append((b.joint, frame))
    return out


def applied_torques(boards: Sequence[BoardCore]) -> list[float]:
    """Every board's :meth:`BoardCore.applied` at its joint's velocity."""
    return [b.applied(b.dq_rad_s) for b in boards]


def measure(boards: Sequence[BoardCore], q_rad: Sequence[float],
            dq_rad_s: Sequence[float]) -> None:
    """The boards take their joints' true angles and velocities (``boards[i]`` the i-th)."""
    for i, b in enumerate(boards):
        b.q_rad = q_rad[i]
        b.dq_rad_s = dq_rad_s[i]


# -- the drives between the boards' setpoints and the joints, per sub-step -------------------


class DriveCore:
    """The state and the per-sub-step arithmetic of :class:`sim_joints.drive.Drives` (its
    parameters, checked there): the torque lag, the ripple and the Stribeck friction limits,
    on Python floats, element by element the operations of the array form. The exponential
    is numpy's (``exp``, one call on the six values through ``work``): it is not the C
    library's to the last bit."""

    n: int
    lag_s: float
    #: the lag's state; whether the first setpoint since :meth:`reset` has started it
    lag: list[float]
    started: bool
    #: the lag's gain ``1 - exp(-h / T)`` for the sub-step ``gain_h_s`` it was made for
    gain: float
    gain_h_s: float
    ripple_nm: float
    cycles: float
    phase: list[float]
    neg_v: float
    v: float
    peak_nm: float
    work: Any  #: a numpy array of ``n`` doubles
    exp: Any  #: ``numpy.exp``

    def __init__(self, n: int, lag_s: float, ripple_nm: float, cycles: float,
                 phase: list[float], stribeck_velocity_rad_s: float, stribeck_nm: float,
                 work: Any, exp: Any) -> None:
        self.n = n
        self.lag_s = lag_s
        self.lag = [0.0] * n
        self.started = False
        self.gain = 0.0
        self.gain_h_s = math.nan
        self.ripple_nm = ripple_nm
        self.cycles = cycles
        self.phase = phase
        self.neg_v = -stribeck_velocity_rad_s
        self.v = stribeck_velocity_rad_s
        self.peak_nm = stribeck_nm
        self.work = work
        self.exp = exp

    def reset(self) -> None:
        """Forget the lag's state (the next setpoint starts it)."""
        self.lag = [0.0] * self.n
        self.started = False

    def motor(self, tau_nm: list[float], q_rad: list[float], h_s: float) -> list[float]:
        """The motor torques over one sub-step of ``h_s``: each setpoint through the torque
        lag (``lag += gain (tau - lag)``), plus the ripple ``ripple_nm sin(cycles q + phi)``."""
        lagging = self.lag_s > 0.0
        ripple = self.ripple_nm
        if lagging:
            if not self.started:
                self.lag = [0.0] * self.n
                self.started = True
            if h_s != self.gain_h_s:
                self.gain = 1.0 - math.exp(-h_s / self.lag_s)
                self.gain_h_s = h_s
        elif not ripple > 0.0:
            return list(tau_nm)
        k = self.gain
        lag = self.lag
        cycles = self.cycles
        phase = self.phase
        out: list[float] = []
        for i in range(self.n):
            y = tau_nm[i]
            if lagging:
                y = lag[i]
                y += k * (tau_nm[i] - y)
                lag[i] = y
            if ripple > 0.0:
                y = y + math.sin(q_rad[i] * cycles + phase[i]) * ripple
            out.append(y)
        return out

    def friction_limits(self, coulomb_nm: list[float], dq_rad_s: list[float],
                        beyond: float) -> list[float] | None:
        """The dry-friction limits ``coulomb + stribeck exp((dq / -v) (dq / v))`` (that is
        ``-(dq / v)^2`` exactly: a sign changes no rounding); None when that is
        ``coulomb_nm`` exactly, every joint's ``(dq / v)^2`` being beyond ``beyond``
        (:meth:`sim_joints.drive.Drives.coulomb_beyond`): moving joints cost no exponential."""
        neg_v = self.neg_v
        v = self.v
        lim = -beyond
        coulomb_only = True
        args: list[float] = []
        for x in dq_rad_s:
            a = (x / neg_v) * (x / v)
            if not a < lim:  # (a NaN is never beyond)
                coulomb_only = False
            args.append(a)
        if coulomb_only:
            return None
        w = self.work
        w[:] = args
        self.exp(w, w)
        e: list[float] = w.tolist()
        peak = self.peak_nm
        return [coulomb_nm[i] + e[i] * peak for i in range(len(e))]

    def substep(self, cmd: list[float], h_s: float, qpos: Any, qvel: Any, ctrl: Any,
                friction: Any, coulomb_nm: list[float], beyond: float,
                at_coulomb: bool) -> bool:
        """One sub-step of the physics: the motor torques of the setpoints ``cmd`` into
        ``ctrl``, the friction limits into ``friction`` (MuJoCo's arrays; ``qpos`` and
        ``qvel`` the joints' state), written only when they change: whether they are the
        Coulomb levels now (``at_coulomb``, whether they were)."""
        ctrl[:] = self.motor(cmd, qpos.tolist(), h_s)
        if not self.peak_nm:
            return at_coulomb
        limits = self.friction_limits(coulomb_nm, qvel.tolist(), beyond)
        if limits is not None:
            friction[:] = limits
            return False
        if not at_coulomb:
            friction[:] = coulomb_nm
        return True


#: The names a compiled build replaces, and what they are in this source.
API: Final = ("BoardCore", "DriveCore", "answer_sync", "applied_torques", "deliver_torque",
              "measure", "tick_boards")
#: The interpreted source's definitions of :data:`API`, whichever build the names are.
interpreted: Final = {name: globals()[name] for name in API}
#: ``"compiled"`` or ``"interpreted"``: which build the module's names are; and why, in one
#: line (:func:`tdarc_hil.base.compiled.adopt`).
IMPLEMENTATION, WHY = compiled.adopt(globals(), API)
