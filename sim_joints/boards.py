"""The joint board, as a pure state machine: decoded frames in, frames to send out.

One :class:`JointBoard` plays the micro-controller of one joint. It does no I/O and reads no
clock: the caller (:mod:`sim_joints.emulator`, or a unit test) hands it decoded frames with
the board's own time in integer nanoseconds and the joint's measured state, and sends the
frames it returns. Every frame is built by :mod:`drivers.protocol`, the one copy of the wire
format.

States (:class:`~drivers.protocol.BoardState`) and what the motor applies in each::

    DISABLED ──ARM──▶ ENABLED ──no valid TORQUE for watchdog_s──▶ WATCHDOG_TIMEOUT
       ▲  ◀──DISARM──┘   │                                         (torque -d * dq,
       │                 └──injected fault──▶ FAULT (zero torque)   EMCY once)
       └────────────────────CLEAR_FAULT────────┴───────────────────────────┘

* DISABLED: zero torque, waiting for ARM.
* ENABLED: the latest TORQUE setpoint of the board's leg slot and joint index, applied only
  when that frame carries the ENABLE flag, clipped at ``+-tau_max_nm`` (status SATURATED).
* WATCHDOG_TIMEOUT: latched; the motor brakes with joint damping ``-damping_nms * dq``
  (clipped at ``tau_max_nm``). ARM and DISARM are refused; only CLEAR_FAULT leaves it, to
  DISABLED. (The protocol module lets DISARM leave every state but FAULT; the board treats
  the latched timeout like a fault, as the emulator issue asks: "it leaves that state only
  on an explicit clear".)
* FAULT: latched (an injected fault, :meth:`JointBoard.inject_fault`); zero torque; ARM and
  DISARM refused; CLEAR_FAULT -> DISABLED (the injected cause is momentary, so it is gone).

The board sends an EMCY frame once on entering WATCHDOG_TIMEOUT or FAULT, a HEARTBEAT every
``heartbeat_period_s`` (the first one on the first :meth:`JointBoard.tick`) and, in reply to
each SYNC, a STATE frame echoing the SYNC's counter. The reported position is the joint angle
plus optional Gaussian noise, quantised to the encoder's ``encoder_counts_per_rev``; the
velocity is reported as measured (the protocol's 2 mrad/s LSB quantises it). Both are held
inside the protocol's ranges, as a board's fixed-point fields would saturate.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Final

import numpy as np

from drivers import protocol as p
from tdarc_hil.base.errors import ConfigError

__all__ = ["DEFAULT_DAMPING_NMS", "JointBoard", "answer_sync", "applied_torques",
           "deliver_torque", "tick_boards"]

#: Fall-back damping of a board whose watchdog expired, N m s/rad (the value of
#: ``safety.fault_damping_nms`` in ``configs/ccub.toml``, the daemon's own fault damping).
DEFAULT_DAMPING_NMS: Final = 0.5

_TWO_PI: Final = 2.0 * math.pi
_Q_LIMIT_RAD: Final = p.SCALES["Position"].maximum
_DQ_MIN: Final = p.SCALES["Velocity"].minimum
_DQ_MAX: Final = p.SCALES["Velocity"].maximum
#: Encoder-noise draws taken from the generator at a time (see ``JointBoard._normals``).
_NOISE_BLOCK: Final = 1024
_LATCHED: Final = frozenset({p.BoardState.FAULT, p.BoardState.WATCHDOG_TIMEOUT})
# status bits of each state, and the two flags, as plain ints (the 1 kHz path)
_STATE_BITS: Final = {
    p.BoardState.DISABLED: 0,
    p.BoardState.ENABLED: int(p.StatusBits.ENABLED),
    p.BoardState.FAULT: int(p.StatusBits.FAULT),
    p.BoardState.WATCHDOG_TIMEOUT: int(p.StatusBits.WATCHDOG),
}
_SATURATED: Final = int(p.StatusBits.SATURATED)
_STALE: Final = int(p.StatusBits.STALE_SETPOINT)
_ENABLED: Final = p.BoardState.ENABLED
_WATCHDOG: Final = p.BoardState.WATCHDOG_TIMEOUT
_COUNTER8: Final = p.COUNTER8_MASK
_make_state_frame: Final = p.make_state_frame_in_range


class JointBoard:
    """The board of one joint: state machine, watchdog, saturation, encoder and heartbeat.

    Parameters
    ----------
    node_id:
        The board's node id (1..127) on its bus.
    leg_slot:
        The slot of its leg's TORQUE frame (``TORQUE_BASE + leg_slot``).
    slot_index:
        Which of the three setpoints of that frame is this joint's (0 hip, 1 knee, 2 ankle).
    tau_max_nm:
        Board-side torque limit, N m (> 0).
    watchdog_s:
        Time without a valid TORQUE frame, while ENABLED, after which the board latches
        WATCHDOG_TIMEOUT, s.
    heartbeat_period_s:
        HEARTBEAT period, s.
    damping_nms:
        Joint damping applied in WATCHDOG_TIMEOUT, N m s/rad (>= 0).
    encoder_counts_per_rev:
        Encoder resolution (2^19 on the cCub config).
    noise_rad:
        Standard deviation of Gaussian position noise added before quantisation, rad.
    rng:
        Random generator of the noise (required for reproducible noise; a fresh unseeded
        one is made when noise is on and none is given). The board's own: it draws from it
        in blocks.
    """

    __slots__ = (
        "_counts_per_rad",
        "_damping",
        "_emcy_pending",
        "_hb_next_ns",
        "_hb_seq",
        "_heartbeat_ns",
        "_last_sync8",
        "_last_torque_ns",
        "_noise",
        "_normals",
        "_rad_per_count",
        "_rng",
        "_setpoint_enable",
        "_setpoint_nm",
        "_watchdog_ns",
        "dq_rad_s",
        "fault",
        "leg_slot",
        "node_id",
        "q_rad",
        "saturated",
        "slot_index",
        "stale_setpoint",
        "state",
        "tau_max_nm",
    )

    def __init__(
        self,
        node_id: int,
        leg_slot: int,
        slot_index: int,
        tau_max_nm: float,
        watchdog_s: float,
        heartbeat_period_s: float,
        damping_nms: float,
        encoder_counts_per_rev: int,
        noise_rad: float = 0.0,
        rng: np.random.Generator | None = None,
    ) -> None:
        if not p.NODE_ID_MIN <= node_id <= p.NODE_ID_MAX:
            raise ConfigError(
                f"node_id = {node_id!r} out of range [{p.NODE_ID_MIN}, {p.NODE_ID_MAX}]")
        if not 0 <= leg_slot < p.MAX_LEG_SLOTS:
            raise ConfigError(f"leg_slot = {leg_slot!r} out of range [0, {p.MAX_LEG_SLOTS - 1}]")
        if not 0 <= slot_index < p.JOINTS_PER_LEG:
            raise ConfigError(
                f"slot_index = {slot_index!r} out of range [0, {p.JOINTS_PER_LEG - 1}]")
        for name, value in (
            ("tau_max_nm", tau_max_nm),
            ("watchdog_s", watchdog_s),
            ("heartbeat_period_s", heartbeat_period_s),
        ):
            if not value > 0.0:
                raise ConfigError(f"{name} = {value!r} must be > 0")
        if not damping_nms >= 0.0:
            raise ConfigError(f"damping_nms = {damping_nms!r} must be >= 0")
        if not noise_rad >= 0.0:
            raise ConfigError(f"noise_rad = {noise_rad!r} must be >= 0")
        if encoder_counts_per_rev < 1:
            raise ConfigError(
                f"encoder_counts_per_rev = {encoder_counts_per_rev!r} must be >= 1")
        self.node_id = node_id
        self.leg_slot = leg_slot
        self.slot_index = slot_index
        self.tau_max_nm = float(tau_max_nm)
        self._watchdog_ns = round(watchdog_s * 1e9)
        self._heartbeat_ns = round(heartbeat_period_s * 1e9)
        self._damping = float(damping_nms)
        self._counts_per_rad = encoder_counts_per_rev / _TWO_PI
        self._rad_per_count = _TWO_PI / encoder_counts_per_rev
        self._noise = float(noise_rad)
        self._rng = rng if rng is not None or noise_rad == 0.0 else np.random.default_rng()
        #: standard normal draws of ``rng`` not used yet, newest last (drawn in blocks: one
        #: scalar draw costs about 0.5 us, a block of them a tenth of that each; the sequence
        #: is the same, so ``rng`` must be this board's own)
        self._normals: list[float] = []
        #: The board's state (:class:`~drivers.protocol.BoardState`).
        self.state = p.BoardState.DISABLED
        #: The latched fault code (NONE unless FAULT or WATCHDOG_TIMEOUT).
        self.fault = p.FaultCode.NONE
        #: Whether the last applied setpoint was clipped at ``tau_max_nm``.
        self.saturated = False
        #: Whether the last TORQUE frame's counter did not match the last SYNC.
        self.stale_setpoint = False
        self._setpoint_nm = 0.0
        self._setpoint_enable = False
        self._last_torque_ns = 0
        self._last_sync8: int | None = None
        self._hb_next_ns: int | None = None
        self._hb_seq = 0
        self._emcy_pending: list[p.Frame] = []
        #: The joint's true angle and velocity, as last given (:meth:`set_joint_state`).
        self.q_rad = 0.0
        self.dq_rad_s = 0.0

    # -- inputs ---------------------------------------------------------------------------

    def set_joint_state(self, q_rad: float, dq_rad_s: float) -> None:
        """Give the board the joint's true angle and velocity (after each physics step)."""
        self.q_rad = q_rad
        self.dq_rad_s = dq_rad_s

    def receive(self, frame: p.DecodedFrame, now_ns: int) -> list[p.Frame]:
        """Handle one decoded frame received at board time ``now_ns``; return frames to send.

        A SYNC is answered with this board's STATE frame (its counter echoed); COMMAND and
        TORQUE frames change the state and the setpoint. Frames addressed to other boards or
        legs, and frames a board does not receive (STATE, HEARTBEAT, EMCY), are ignored.
        """
        if isinstance(frame, p.TorqueFrame):
            return self.torque(frame, now_ns)
        if isinstance(frame, p.SyncFrame):
            out, state = self.sync(frame.counter, now_ns)
            out.append(state)
            return out
        if isinstance(frame, p.CommandFrame):
            if frame.node_id in (0, self.node_id):
                self._command(frame.command, now_ns)
            return self._take_emcy()
        return []

    def torque(self, frame: p.TorqueFrame, now_ns: int) -> list[p.Frame]:
        """:meth:`receive` of a TORQUE frame (no dispatch)."""
        return self.torque_fields(frame.leg_slot, frame.tau_nm, frame.counter8, frame.enable,
                                  now_ns)

    def torque_fields(self, leg_slot: int, tau_nm: tuple[float, float, float], counter8: int,
                      enable: bool, now_ns: int) -> list[p.Frame]:
        """:meth:`torque` of the fields of a TORQUE frame (the emulator's hot path, where no
        frame object is built: :func:`drivers.protocol.parse_torque_fields`)."""
        return [frame for _, frame in
                deliver_torque(((0, self),), leg_slot, tau_nm, counter8, enable, now_ns)]

    def sync(self, counter: int, now_ns: int) -> tuple[list[p.Frame], p.Frame]:
        """Handle SYNC ``counter`` at ``now_ns``: (frames due first, e.g. EMCY; STATE reply).

        The STATE frame samples the encoder now, so call :meth:`set_joint_state` first.
        """
        pre, states = answer_sync(((0, self),), counter, now_ns)
        return [frame for _, frame in pre], states[0][1]

    def tick(self, now_ns: int) -> list[p.Frame]:
        """Advance the board's timers to ``now_ns``: watchdog, heartbeat; frames to send."""
        if self.state is _ENABLED and now_ns - self._last_torque_ns >= self._watchdog_ns:
            self._enter(_WATCHDOG, p.FaultCode.WATCHDOG_TIMEOUT, 0)
        hb_next = self._hb_next_ns
        if hb_next is not None and now_ns < hb_next and not self._emcy_pending:
            return []  # the common case: nothing due
        out = self._take_emcy()
        if self._hb_next_ns is None:
            self._hb_next_ns = now_ns
        if now_ns >= self._hb_next_ns:
            out.append(p.make_heartbeat_frame(self.node_id, self.state, self._hb_seq, self.fault))
            self._hb_seq = (self._hb_seq + 1) & 0xFF
            self._hb_next_ns += self._heartbeat_ns
            if self._hb_next_ns <= now_ns:  # a long gap: do not send a burst of heartbeats
                self._hb_next_ns = now_ns + self._heartbeat_ns
        return out

    def inject_fault(self, fault: p.FaultCode, detail: int = 0) -> list[p.Frame]:
        """Enter FAULT with ``fault`` (zero torque) and return the EMCY frame, sent once.

        A board already in FAULT keeps its first fault and sends nothing.
        """
        if self.state is p.BoardState.FAULT:
            return []
        self._enter(p.BoardState.FAULT, fault, detail)
        return self._take_emcy()

    # -- outputs --------------------------------------------------------------------------

    def applied_torque(self, dq_rad_s: float | None = None) -> float:
        """The torque the motor applies now, N m, given the joint velocity ``dq_rad_s``.

        ``dq_rad_s`` defaults to the velocity last given to :meth:`set_joint_state`; it
        matters only in WATCHDOG_TIMEOUT, where the board brakes with joint damping.
        """
        state = self.state
        if state is p.BoardState.ENABLED:
            if not self._setpoint_enable:
                return 0.0
            tau = self._setpoint_nm
            lim = self.tau_max_nm
            return lim if tau > lim else -lim if tau < -lim else tau
        if state is p.BoardState.WATCHDOG_TIMEOUT:
            dq = self.dq_rad_s if dq_rad_s is None else dq_rad_s
            tau = -self._damping * dq
            lim = self.tau_max_nm
            return lim if tau > lim else -lim if tau < -lim else tau
        return 0.0

    def status(self) -> p.StatusBits:
        """The STATUS byte of the next STATE frame."""
        return p.StatusBits(self._status_raw())

    def _status_raw(self) -> int:
        bits = _STATE_BITS[self.state]
        if self.saturated:
            bits |= _SATURATED
        if self.stale_setpoint:
            bits |= _STALE
        return bits

    @property
    def setpoint_nm(self) -> float:
        """The latest received setpoint of this joint, before saturation, N m."""
        return self._setpoint_nm

    @property
    def latched(self) -> bool:
        """Whether the board is in FAULT or WATCHDOG_TIMEOUT (needs CLEAR_FAULT)."""
        return self.state in _LATCHED

    def __repr__(self) -> str:
        return (
            f"JointBoard(node_id={self.node_id}, slot={self.leg_slot}.{self.slot_index},"
            f" {self.state.name}, fault={self.fault.name})"
        )

    # -- internals ------------------------------------------------------------------------

    def _command(self, command: p.Command, now_ns: int) -> None:
        state = self.state
        if command is p.Command.ARM:
            if state is p.BoardState.DISABLED:
                self.state = p.BoardState.ENABLED
                self._last_torque_ns = now_ns  # the watchdog starts at arming
                self._setpoint_nm = 0.0
                self._setpoint_enable = False
                self.saturated = False
        elif command is p.Command.DISARM:
            if state is p.BoardState.ENABLED:
                self.state = p.BoardState.DISABLED
                self.saturated = False
        elif command is p.Command.CLEAR_FAULT and state in _LATCHED:
            self.state = p.BoardState.DISABLED
            self.fault = p.FaultCode.NONE
            self.saturated = False

    def _enter(self, state: p.BoardState, fault: p.FaultCode, detail: int) -> None:
        self.state = state
        self.fault = fault
        self.saturated = False
        self._emcy_pending.append(p.make_emcy_frame(self.node_id, fault, state, detail))

    def _take_emcy(self) -> list[p.Frame]:
        if not self._emcy_pending:
            return []
        out = self._emcy_pending
        self._emcy_pending = []
        return out


# -- one pass over the boards of a bus (the emulator's per-period path) ----------------------
#
# A port's boards, ``(joint index, board)`` pairs, in one loop each: the per-board methods
# above written out over the pairs, without a call per board. The boards stay separate
# state machines; these only iterate them. Every frame they return is (joint index, frame).

BoardPairs = Sequence[tuple[int, JointBoard]]


def answer_sync(
    boards: BoardPairs, counter: int, now_ns: int
) -> tuple[list[tuple[int, p.Frame]], list[tuple[int, p.Frame]]]:
    """Every board handles SYNC ``counter`` at ``now_ns`` (:meth:`JointBoard.sync`): the
    frames due first (EMCY of a watchdog that expired now), and the STATE replies in board
    order.

    A STATE frame samples the encoder now: the angle plus noise, quantised to whole counts
    and held inside the wire's range, the velocity held inside it, and the status bits of
    :meth:`JointBoard.status`.
    """
    c8 = counter & _COUNTER8
    pre: list[tuple[int, p.Frame]] = []
    states: list[tuple[int, p.Frame]] = []
    for joint, b in boards:
        b._last_sync8 = c8
        state = b.state
        if state is _ENABLED and now_ns - b._last_torque_ns >= b._watchdog_ns:
            b._enter(_WATCHDOG, p.FaultCode.WATCHDOG_TIMEOUT, 0)
            state = b.state
        if b._emcy_pending:
            pre += [(joint, frame) for frame in b._take_emcy()]
        dq = b.dq_rad_s
        dq = _DQ_MIN if dq < _DQ_MIN else _DQ_MAX if dq > _DQ_MAX else dq
        q = b.q_rad
        if b._noise:
            normals = b._normals
            if not normals:
                assert b._rng is not None
                normals[:] = b._rng.standard_normal(_NOISE_BLOCK)[::-1].tolist()
            q += b._noise * normals.pop()
        q = round(q * b._counts_per_rad) * b._rad_per_count
        if not -_Q_LIMIT_RAD <= q <= _Q_LIMIT_RAD:
            q = math.copysign(_Q_LIMIT_RAD, q)
        bits = _STATE_BITS[state]
        if b.saturated:
            bits |= _SATURATED
        if b.stale_setpoint:
            bits |= _STALE
        states.append((joint, _make_state_frame(b.node_id, q, dq, counter, bits)))
    return pre, states


def deliver_torque(
    boards: BoardPairs, leg_slot: int, tau_nm: tuple[float, float, float], counter8: int,
    enable: bool, now_ns: int,
) -> list[tuple[int, p.Frame]]:
    """Every board takes the fields of one TORQUE frame (:meth:`JointBoard.torque_fields`)."""
    out: list[tuple[int, p.Frame]] = []
    for joint, b in boards:
        if leg_slot == b.leg_slot:
            b._last_torque_ns = now_ns
            tau = tau_nm[b.slot_index]
            b._setpoint_nm = tau
            b._setpoint_enable = enable
            last = b._last_sync8
            b.stale_setpoint = last is not None and counter8 != last
            if b.state is _ENABLED:
                b.saturated = enable and abs(tau) > b.tau_max_nm
        if b._emcy_pending:
            out += [(joint, frame) for frame in b._take_emcy()]
    return out


def applied_torques(boards: Sequence[JointBoard]) -> list[float]:
    """Every board's :meth:`JointBoard.applied_torque`, an enabled board's written out."""
    out: list[float] = []
    for b in boards:
        if b.state is _ENABLED:
            if b._setpoint_enable:
                tau, lim = b._setpoint_nm, b.tau_max_nm
                out.append(lim if tau > lim else -lim if tau < -lim else tau)
            else:
                out.append(0.0)
        else:
            out.append(b.applied_torque())
    return out


def tick_boards(boards: BoardPairs, now_ns: int) -> list[tuple[int, p.Frame]]:
    """Every board's :meth:`JointBoard.tick`, the common case (no watchdog expiry, no
    heartbeat due) checked here without a call."""
    out: list[tuple[int, p.Frame]] = []
    for joint, b in boards:
        if b.state is _ENABLED and now_ns - b._last_torque_ns >= b._watchdog_ns:
            pass  # expired now: tick() enters the timeout and returns its EMCY
        elif b._hb_next_ns is not None and now_ns < b._hb_next_ns and not b._emcy_pending:
            continue
        out += [(joint, frame) for frame in b.tick(now_ns)]
    return out
