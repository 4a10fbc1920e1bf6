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

The state machine itself is written once, in :mod:`sim_joints.boardcore` (plain typed code,
compiled where a build exists): a :class:`JointBoard` is one board's interface over one
:class:`~sim_joints.boardcore.BoardCore` (checked parameters, the protocol's enums, decoded
frames), and the emulator runs the same cores a bus at a time (:func:`answer_sync`,
:func:`deliver_torque`, :func:`tick_boards`, :func:`applied_torques`).
"""

from __future__ import annotations

from typing import Final

import numpy as np

from drivers import protocol as p
from sim_joints.boardcore import (
    BoardCore,
    answer_sync,
    applied_torques,
    deliver_torque,
    measure,
    tick_boards,
)
from tdarc_hil.base.errors import ConfigError

__all__ = ["DEFAULT_DAMPING_NMS", "BoardCore", "JointBoard", "answer_sync", "applied_torques",
           "deliver_torque", "measure", "tick_boards"]

#: Fall-back damping of a board whose watchdog expired, N m s/rad (the value of
#: ``safety.fault_damping_nms`` in ``configs/ccub.toml``, the daemon's own fault damping).
DEFAULT_DAMPING_NMS: Final = 0.5

_LATCHED: Final = frozenset({p.BoardState.FAULT, p.BoardState.WATCHDOG_TIMEOUT})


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
    joint:
        The board's joint, its index in the emulator's joint order (the first element of the
        ``(joint, frame)`` pairs of the bus functions).
    """

    __slots__ = ("core",)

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
        *,
        joint: int = 0,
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
        if rng is None and noise_rad != 0.0:
            rng = np.random.default_rng()
        #: The board's state, as the emulator's bus functions run it.
        self.core = BoardCore(
            int(node_id), int(leg_slot), int(slot_index), float(tau_max_nm),
            round(watchdog_s * 1e9), round(heartbeat_period_s * 1e9), float(damping_nms),
            int(encoder_counts_per_rev), float(noise_rad), rng, int(joint))

    # -- inputs ---------------------------------------------------------------------------

    def set_joint_state(self, q_rad: float, dq_rad_s: float) -> None:
        """Give the board the joint's true angle and velocity (after each physics step)."""
        core = self.core
        core.q_rad = float(q_rad)
        core.dq_rad_s = float(dq_rad_s)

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
            core = self.core
            if frame.node_id in (0, core.node_id):
                core.command(int(frame.command), now_ns)
            return core.take_emcy()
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
                deliver_torque((self.core,), leg_slot, tau_nm, counter8, enable, now_ns)]

    def sync(self, counter: int, now_ns: int) -> tuple[list[p.Frame], p.Frame]:
        """Handle SYNC ``counter`` at ``now_ns``: (frames due first, e.g. EMCY; STATE reply).

        The STATE frame samples the encoder now, so call :meth:`set_joint_state` first.
        """
        pre, states = answer_sync((self.core,), counter, now_ns)
        return [frame for _, frame in pre], states[0][1]

    def tick(self, now_ns: int) -> list[p.Frame]:
        """Advance the board's timers to ``now_ns``: watchdog, heartbeat; frames to send."""
        return self.core.tick(now_ns)

    def inject_fault(self, fault: p.FaultCode, detail: int = 0) -> list[p.Frame]:
        """Enter FAULT with ``fault`` (zero torque) and return the EMCY frame, sent once.

        A board already in FAULT keeps its first fault and sends nothing.
        """
        return self.core.inject(int(fault), detail)

    # -- outputs --------------------------------------------------------------------------

    def applied_torque(self, dq_rad_s: float | None = None) -> float:
        """The torque the motor applies now, N m, given the joint velocity ``dq_rad_s``.

        ``dq_rad_s`` defaults to the velocity last given to :meth:`set_joint_state`; it
        matters only in WATCHDOG_TIMEOUT, where the board brakes with joint damping.
        """
        core = self.core
        return core.applied(core.dq_rad_s if dq_rad_s is None else float(dq_rad_s))

    def status(self) -> p.StatusBits:
        """The STATUS byte of the next STATE frame."""
        return p.StatusBits(self.core.status())

    @property
    def state(self) -> p.BoardState:
        """The board's state."""
        return p.BoardState(self.core.state)

    @property
    def fault(self) -> p.FaultCode:
        """The latched fault code (NONE unless FAULT or WATCHDOG_TIMEOUT)."""
        return p.FaultCode(self.core.fault)

    @property
    def saturated(self) -> bool:
        """Whether the last applied setpoint was clipped at ``tau_max_nm``."""
        return self.core.saturated

    @property
    def stale_setpoint(self) -> bool:
        """Whether the last TORQUE frame's counter did not match the last SYNC."""
        return self.core.stale_setpoint

    @property
    def setpoint_nm(self) -> float:
        """The latest received setpoint of this joint, before saturation, N m."""
        return self.core.setpoint_nm

    @property
    def latched(self) -> bool:
        """Whether the board is in FAULT or WATCHDOG_TIMEOUT (needs CLEAR_FAULT)."""
        return self.state in _LATCHED

    @property
    def q_rad(self) -> float:
        """The joint's true angle, as last given (:meth:`set_joint_state`), rad."""
        return self.core.q_rad

    @property
    def dq_rad_s(self) -> float:
        """The joint's true velocity, as last given, rad/s."""
        return self.core.dq_rad_s

    @property
    def node_id(self) -> int:
        return self.core.node_id

    @property
    def leg_slot(self) -> int:
        return self.core.leg_slot

    @property
    def slot_index(self) -> int:
        return self.core.slot_index

    @property
    def tau_max_nm(self) -> float:
        return self.core.tau_max_nm

    def __repr__(self) -> str:
        return (
            f"JointBoard(node_id={self.node_id}, slot={self.leg_slot}.{self.slot_index},"
            f" {self.state.name}, fault={self.fault.name})"
        )

