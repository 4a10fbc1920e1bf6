"""An ODrive axis (firmware 0.6, CANSimple), as a pure state machine like the joint board.

:class:`OdriveAxis` plays one axis of :mod:`drivers.odrive`: raw frames and integer-ns time in,
frames to send out, no I/O and no clock, every frame built by :mod:`drivers.odrive`. It is
driven the way :class:`sim_joints.boards.JointBoard` is (:meth:`OdriveAxis.set_joint_state`
after each physics step, :meth:`OdriveAxis.receive`, :meth:`OdriveAxis.tick` each period,
:meth:`OdriveAxis.applied_torque` into the physics), with the axis's own timers::

    IDLE ──Set_Axis_State 8 (no error)──▶ CLOSED_LOOP_CONTROL ──Set_Axis_State 1──▶ IDLE
      ▲                                        │ no command for watchdog_timeout_s:
      └─────────────── Clear_Errors ◀── IDLE + WATCHDOG_TIMER_EXPIRED (or an injected error)

* Get_Encoder_Estimates every ``encoder_rate_ms`` and a Heartbeat every ``heartbeat_rate_ms``,
  on the axis's own schedule (no SYNC), motor side (turns, turns/s), float32.
* In CLOSED_LOOP_CONTROL with TORQUE_CONTROL the motor applies the last Set_Input_Torque,
  clipped at ``tau_max_nm`` (motor side); zero torque in IDLE.
* Every frame addressed to the axis feeds the watchdog, as the firmware's does.
"""

from __future__ import annotations

from typing import Final

from drivers import odrive as o
from drivers.drive import Frame, GearedAxis
from tdarc_hil.base.errors import ConfigError, DecodeError

__all__ = ["OdriveAxis"]

_CLOSED: Final = o.AxisState.CLOSED_LOOP_CONTROL
_IDLE: Final = o.AxisState.IDLE


class OdriveAxis:
    """One emulated ODrive axis with CAN node id ``node_id`` driving one joint through
    ``axis`` (gear ratio, sign)."""

    def __init__(self, node_id: int, axis: GearedAxis, *, tau_max_nm: float,
                 encoder_rate_ms: int = 1, heartbeat_rate_ms: int = 100,
                 watchdog_timeout_s: float = 0.02) -> None:
        if not 0 <= node_id <= o.NODE_ID_MAX:
            raise ConfigError(f"node_id = {node_id!r} out of range [0, {o.NODE_ID_MAX}]")
        if not tau_max_nm > 0.0:
            raise ConfigError(f"tau_max_nm = {tau_max_nm!r} must be > 0")
        if encoder_rate_ms < 1 or heartbeat_rate_ms < 1 or not watchdog_timeout_s > 0.0:
            raise ConfigError(
                f"encoder_rate_ms = {encoder_rate_ms!r}, heartbeat_rate_ms ="
                f" {heartbeat_rate_ms!r} must be >= 1, watchdog_timeout_s ="
                f" {watchdog_timeout_s!r} > 0")
        self.node_id = node_id
        self.axis = axis
        self.tau_max_nm = float(tau_max_nm)
        self.encoder_ns = encoder_rate_ms * 1_000_000
        self.heartbeat_ns = heartbeat_rate_ms * 1_000_000
        self.watchdog_ns = round(watchdog_timeout_s * 1e9)
        self.state = _IDLE
        self.error = 0
        self.control_mode = o.ControlMode.VOLTAGE_CONTROL
        self.input_torque_nm = 0.0
        self.q_rad = 0.0
        self.dq_rad_s = 0.0
        self._fed_ns = 0
        self._next_estimate_ns: int | None = None
        self._next_heartbeat_ns: int | None = None
        self._ids = {o.message_id(node_id, c): c for c in o.Cmd}

    def set_joint_state(self, q_rad: float, dq_rad_s: float) -> None:
        """Give the axis the joint's true angle and velocity (after each physics step)."""
        self.q_rad = float(q_rad)
        self.dq_rad_s = float(dq_rad_s)

    def receive(self, can_id: int, data: bytes, now_ns: int) -> list[Frame]:
        """Handle one frame; frames of other axes are ignored. A malformed frame of this
        axis raises DecodeError (and does not feed the watchdog)."""
        cmd = self._ids.get(can_id)
        if cmd is None:
            return []
        if cmd is o.Cmd.SET_INPUT_TORQUE:
            self.input_torque_nm = o.parse_set_input_torque(can_id, data)
        elif cmd is o.Cmd.SET_AXIS_STATE:
            self._request(o.parse_set_axis_state(can_id, data), now_ns)
        elif cmd is o.Cmd.SET_CONTROLLER_MODE:
            if len(data) != 8:
                raise DecodeError(f"ODrive Set_Controller_Mode frame 0x{can_id:03x} has"
                                    f" {len(data)} data bytes, expected 8")
            self.control_mode = o.ControlMode(int.from_bytes(data[:4], "little"))
        elif cmd is o.Cmd.CLEAR_ERRORS:
            self.error = 0
        elif cmd is o.Cmd.ESTOP:
            self.error |= o.OdriveError.ESTOP_REQUESTED
            self.state = _IDLE
        else:
            return []
        self._fed_ns = now_ns
        return []

    def _request(self, state: o.AxisState, now_ns: int) -> None:
        if state is _CLOSED:
            if not self.error:
                self.state = _CLOSED
                self._fed_ns = now_ns
        elif state is _IDLE:
            self.state = _IDLE

    def tick(self, now_ns: int) -> list[Frame]:
        """Advance the timers to ``now_ns``: watchdog, estimates, heartbeat; frames to send."""
        out: list[Frame] = []
        if self.state is _CLOSED and now_ns - self._fed_ns > self.watchdog_ns:
            self.error |= o.OdriveError.WATCHDOG_TIMER_EXPIRED
            self.state = _IDLE
        if self._next_estimate_ns is None:
            self._next_estimate_ns = now_ns
            self._next_heartbeat_ns = now_ns
        if now_ns >= self._next_estimate_ns:
            axis = self.axis
            out.append(o.make_encoder_estimates(self.node_id, axis.motor_turns(self.q_rad),
                                                axis.motor_turns(self.dq_rad_s)))
            self._next_estimate_ns += self.encoder_ns * max(
                1, (now_ns - self._next_estimate_ns) // self.encoder_ns + 1)
        assert self._next_heartbeat_ns is not None
        if now_ns >= self._next_heartbeat_ns:
            out.append(o.make_heartbeat(self.node_id, self.error, self.state))
            self._next_heartbeat_ns += self.heartbeat_ns * max(
                1, (now_ns - self._next_heartbeat_ns) // self.heartbeat_ns + 1)
        return out

    def inject_fault(self, error: o.OdriveError) -> None:
        """Set ``error`` and drop to IDLE (the next heartbeat reports it)."""
        self.error |= int(error)
        self.state = _IDLE

    def motor_torque(self) -> float:
        """The torque the motor applies now, motor side N m."""
        if self.state is not _CLOSED or self.control_mode is not o.ControlMode.TORQUE_CONTROL:
            return 0.0
        return max(-self.tau_max_nm, min(self.tau_max_nm, self.input_torque_nm))

    def applied_torque(self, dq_rad_s: float | None = None) -> float:
        """The torque on the joint now, joint side N m (``dq_rad_s`` unused: no damping)."""
        return self.axis.joint_nm(self.motor_torque())
