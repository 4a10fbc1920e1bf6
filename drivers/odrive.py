"""ODrive CANSimple (firmware 0.6, ODrive S1 / Pro): codec, config and the leg's link.

Ids are ``node_id << 5 | cmd`` (node ids 0..63, command ids 0..31), classic CAN 2.0A, all
fields little-endian. The messages the link uses (``drivers/odrive.dbc`` is generated from
this table by :mod:`drivers.odrive_dbc` and held equal to it by the tests):

=====  ======================  =========  =====  ===========================================
cmd    message                 dir        bytes  layout (byte offset: field)
=====  ======================  =========  =====  ===========================================
0x01   Heartbeat               axis ->    8      0-3: axis error uint32 (:class:`OdriveError`);
                                                 4: axis state uint8 (:class:`AxisState`);
                                                 5: procedure result uint8; 6: bit 0
                                                 trajectory done; 7: reserved
0x03   Get_Error               axis ->    8      0-3: active errors uint32; 4-7: disarm
                                                 reason uint32 (both :class:`OdriveError`)
0x07   Set_Axis_State          -> axis    4      0-3: requested state uint32
0x09   Get_Encoder_Estimates   axis ->    8      0-3: position float32, turns; 4-7: velocity
                                                 float32, turns/s (motor side)
0x0B   Set_Controller_Mode     -> axis    8      0-3: control mode uint32 (1 torque); 4-7:
                                                 input mode uint32 (1 passthrough)
0x0E   Set_Input_Torque        -> axis    4 | 8  0-3: torque float32, N m (motor side);
                                                 4-7 zero when 8 bytes are sent
0x18   Clear_Errors            -> axis    1      0: identify uint8 (0)
0x1C   Get_Torques             axis ->    8      0-3: torque target float32; 4-7: torque
                                                 estimate float32, N m
=====  ======================  =========  =====  ===========================================

There is no SYNC: the axis sends its estimates on its own timer (``encoder_rate_ms``) and
its heartbeat at ``heartbeat_rate_ms``; the master sends Set_Input_Torque every cycle, which
feeds the axis's watchdog (``watchdog_timeout``): a master that stops sending finds the axis
IDLE with WATCHDOG_TIMER_EXPIRED. A sample is therefore judged by its age, not by a counter
(:func:`drivers.drive.stale_joints`).

Floats: a non-finite value in a received frame is a DecodeError (an axis reports no NaN in
normal operation); a non-finite or out-of-range torque to send is an EncodeError.
"""

from __future__ import annotations

import math
import struct
from collections.abc import Sequence
from dataclasses import dataclass
from enum import IntEnum, IntFlag
from typing import Final

from drivers.drive import (
    DriveFault,
    DriveLink,
    Frame,
    GearedAxis,
    JointSample,
    LinkState,
    load_axes,
    load_node_ids,
)
from tdarc_hil.base.errors import DecodeError, EncodeError
from tdarc_hil.base.inputs import Table

__all__ = [
    "CMD_BITS",
    "NODE_ID_MAX",
    "AxisState",
    "Cmd",
    "ControlMode",
    "EncoderEstimates",
    "Heartbeat",
    "InputMode",
    "OdriveConfig",
    "OdriveError",
    "OdriveLink",
    "Torques",
    "describe_errors",
    "load_config",
    "make_clear_errors",
    "make_controller_mode",
    "make_encoder_estimates",
    "make_heartbeat",
    "make_set_axis_state",
    "make_set_input_torque",
    "make_torques",
    "message_id",
    "parse_encoder_estimates",
    "parse_heartbeat",
    "parse_torques",
    "split_id",
]

#: The command id is the low 5 bits of the CAN id, the node id the 6 above them.
CMD_BITS: Final = 5
NODE_ID_MAX: Final = 0x3F
_CMD_MASK: Final = 0x1F


class Cmd(IntEnum):
    """CANSimple command ids (the low 5 bits of the CAN id)."""

    HEARTBEAT = 0x01
    ESTOP = 0x02
    GET_ERROR = 0x03
    SET_AXIS_STATE = 0x07
    GET_ENCODER_ESTIMATES = 0x09
    SET_CONTROLLER_MODE = 0x0B
    SET_INPUT_TORQUE = 0x0E
    CLEAR_ERRORS = 0x18
    GET_TORQUES = 0x1C


class AxisState(IntEnum):
    """``axis.current_state`` / ``requested_state``."""

    UNDEFINED = 0
    IDLE = 1
    STARTUP_SEQUENCE = 2
    FULL_CALIBRATION_SEQUENCE = 3
    MOTOR_CALIBRATION = 4
    ENCODER_INDEX_SEARCH = 6
    ENCODER_OFFSET_CALIBRATION = 7
    CLOSED_LOOP_CONTROL = 8
    LOCKIN_SPIN = 9
    ENCODER_DIR_FIND = 10
    HOMING = 11
    ENCODER_HALL_POLARITY_CALIBRATION = 12
    ENCODER_HALL_PHASE_CALIBRATION = 13
    ANTICOGGING_CALIBRATION = 14


class ControlMode(IntEnum):
    VOLTAGE_CONTROL = 0
    TORQUE_CONTROL = 1
    VELOCITY_CONTROL = 2
    POSITION_CONTROL = 3


class InputMode(IntEnum):
    INACTIVE = 0
    PASSTHROUGH = 1


class OdriveError(IntFlag):
    """ODrive 0.6 error bits (Heartbeat's axis error, Get_Error's active errors)."""

    INITIALIZING = 0x1
    SYSTEM_LEVEL = 0x2
    TIMING_ERROR = 0x4
    MISSING_ESTIMATE = 0x8
    BAD_CONFIG = 0x10
    DRV_FAULT = 0x20
    MISSING_INPUT = 0x40
    DC_BUS_OVER_VOLTAGE = 0x100
    DC_BUS_UNDER_VOLTAGE = 0x200
    DC_BUS_OVER_CURRENT = 0x400
    DC_BUS_OVER_REGEN_CURRENT = 0x800
    CURRENT_LIMIT_VIOLATION = 0x1000
    MOTOR_OVER_TEMP = 0x2000
    INVERTER_OVER_TEMP = 0x4000
    VELOCITY_LIMIT_VIOLATION = 0x8000
    POSITION_LIMIT_VIOLATION = 0x10000
    WATCHDOG_TIMER_EXPIRED = 0x1000000
    ESTOP_REQUESTED = 0x2000000
    SPINOUT_DETECTED = 0x4000000
    BRAKE_RESISTOR_DISARMED = 0x8000000
    THERMISTOR_DISCONNECTED = 0x10000000
    CALIBRATION_ERROR = 0x40000000


_KNOWN_ERRORS: Final = int(sum(OdriveError))


def describe_errors(bits: int) -> str:
    """``"DC_BUS_UNDER_VOLTAGE|WATCHDOG_TIMER_EXPIRED"`` for the bits set (unknown bits in
    hex: a newer firmware's)."""
    names = [e.name or "" for e in OdriveError if bits & e]
    rest = bits & ~_KNOWN_ERRORS
    if rest:
        names.append(f"0x{rest:x}")
    return "|".join(names) or "none"


# --------------------------------------------------------------------------------------
# Byte layouts
# --------------------------------------------------------------------------------------

# Heartbeat: | 0-3 axis error u32 | 4 axis state u8 | 5 procedure result u8 |
#            | 6 trajectory done u8 (bit 0) | 7 reserved |
_HEARTBEAT: Final = struct.Struct("<IBBBx")
# Set_Axis_State: | 0-3 requested state u32 |
_U32: Final = struct.Struct("<I")
# Get_Encoder_Estimates, Get_Torques: | 0-3 float32 | 4-7 float32 |
_TWO_FLOATS: Final = struct.Struct("<ff")
# Set_Controller_Mode: | 0-3 control mode u32 | 4-7 input mode u32 |
_TWO_U32: Final = struct.Struct("<II")
# Set_Input_Torque: | 0-3 torque float32 | (4-7 zero) |
_FLOAT: Final = struct.Struct("<f")
_FLOAT_PAD: Final = struct.Struct("<f4x")
# Clear_Errors: | 0 identify u8 |
_U8: Final = struct.Struct("<B")

#: The largest torque a float32 field carries here, N m: far above any axis, it keeps
#: inf and overflow out of the frame.
TORQUE_LIMIT_NM: Final = 1.0e4


def message_id(node_id: int, cmd: Cmd | int) -> int:
    """The CAN id of ``cmd`` for axis ``node_id``."""
    if type(node_id) is not int or not 0 <= node_id <= NODE_ID_MAX:
        raise EncodeError(f"ODrive node id = {node_id!r} out of range [0, {NODE_ID_MAX}]")
    if isinstance(cmd, bool) or not isinstance(cmd, int) or not 0 <= cmd <= _CMD_MASK:
        raise EncodeError(f"ODrive command id = {cmd!r} out of range [0, {_CMD_MASK}]")
    return node_id << CMD_BITS | int(cmd)


def split_id(can_id: int) -> tuple[int, int]:
    """``(node_id, cmd)`` of an 11-bit id."""
    if type(can_id) is not int or not 0 <= can_id <= 0x7FF:
        raise DecodeError(f"id {can_id!r} does not fit an 11-bit standard identifier")
    return can_id >> CMD_BITS, can_id & _CMD_MASK


@dataclass(frozen=True, slots=True)
class Heartbeat:
    node_id: int
    axis_error: int
    axis_state: AxisState
    procedure_result: int
    trajectory_done: bool


@dataclass(frozen=True, slots=True)
class EncoderEstimates:
    """Motor side: ``pos_turns``, ``vel_turns_s``."""

    node_id: int
    pos_turns: float
    vel_turns_s: float


@dataclass(frozen=True, slots=True)
class Torques:
    node_id: int
    target_nm: float
    estimate_nm: float


def _length(name: str, can_id: int, data: bytes, expected: int) -> None:
    if len(data) != expected:
        raise DecodeError(f"ODrive {name} frame 0x{can_id:03x} has {len(data)} data bytes,"
                          f" expected {expected}")


def _finite(name: str, can_id: int, what: str, value: float) -> float:
    if not math.isfinite(value):
        raise DecodeError(f"ODrive {name} frame 0x{can_id:03x}: {what} = {value!r} is not"
                          " finite (the axis has no valid estimate?)")
    return value


def _torque(what: str, tau_nm: float) -> float:
    if not (isinstance(tau_nm, int | float) and math.isfinite(tau_nm)
            and -TORQUE_LIMIT_NM <= tau_nm <= TORQUE_LIMIT_NM):
        raise EncodeError(f"{what} = {tau_nm!r} N m out of range"
                          f" [{-TORQUE_LIMIT_NM:g}, {TORQUE_LIMIT_NM:g}] N m")
    return float(tau_nm)


def make_heartbeat(node_id: int, axis_error: int, state: AxisState,
                   procedure_result: int = 0, trajectory_done: bool = False) -> Frame:
    if not 0 <= axis_error <= 0xFFFFFFFF:
        raise EncodeError(f"axis error = {axis_error!r} out of range [0, 0xffffffff]")
    return message_id(node_id, Cmd.HEARTBEAT), _HEARTBEAT.pack(
        axis_error, AxisState(state), procedure_result, 1 if trajectory_done else 0)


def parse_heartbeat(can_id: int, data: bytes) -> Heartbeat:
    _length("Heartbeat", can_id, data, _HEARTBEAT.size)
    error, state, result, done = _HEARTBEAT.unpack(data)
    try:
        axis_state = AxisState(state)
    except ValueError:
        raise DecodeError(f"ODrive Heartbeat frame 0x{can_id:03x}: unknown axis state {state}"
                          ) from None
    return Heartbeat(can_id >> CMD_BITS, error, axis_state, result, bool(done & 1))


def make_set_axis_state(node_id: int, state: AxisState) -> Frame:
    return message_id(node_id, Cmd.SET_AXIS_STATE), _U32.pack(AxisState(state))


def make_controller_mode(node_id: int, control: ControlMode = ControlMode.TORQUE_CONTROL,
                         input_mode: InputMode = InputMode.PASSTHROUGH) -> Frame:
    return message_id(node_id, Cmd.SET_CONTROLLER_MODE), _TWO_U32.pack(control, input_mode)


def make_set_input_torque(node_id: int, tau_nm: float, *, length: int = 4) -> Frame:
    """Set_Input_Torque of ``tau_nm`` (motor side), 4 bytes or, with ``length=8``, the 8 of
    ODrive's DBC (bytes 4-7 zero)."""
    value = _torque("Set_Input_Torque torque", tau_nm)
    packer = _FLOAT if length == 4 else _FLOAT_PAD if length == 8 else None
    if packer is None:
        raise EncodeError(f"Set_Input_Torque length = {length!r}: must be 4 or 8 bytes")
    return message_id(node_id, Cmd.SET_INPUT_TORQUE), packer.pack(value)


def make_clear_errors(node_id: int) -> Frame:
    return message_id(node_id, Cmd.CLEAR_ERRORS), _U8.pack(0)


def make_encoder_estimates(node_id: int, pos_turns: float, vel_turns_s: float) -> Frame:
    return message_id(node_id, Cmd.GET_ENCODER_ESTIMATES), _TWO_FLOATS.pack(pos_turns,
                                                                           vel_turns_s)


def parse_encoder_estimates(can_id: int, data: bytes) -> EncoderEstimates:
    _length("Get_Encoder_Estimates", can_id, data, _TWO_FLOATS.size)
    pos, vel = _TWO_FLOATS.unpack(data)
    return EncoderEstimates(
        can_id >> CMD_BITS,
        _finite("Get_Encoder_Estimates", can_id, "position", pos),
        _finite("Get_Encoder_Estimates", can_id, "velocity", vel))


def make_torques(node_id: int, target_nm: float, estimate_nm: float) -> Frame:
    return message_id(node_id, Cmd.GET_TORQUES), _TWO_FLOATS.pack(target_nm, estimate_nm)


def parse_torques(can_id: int, data: bytes) -> Torques:
    _length("Get_Torques", can_id, data, _TWO_FLOATS.size)
    target, estimate = _TWO_FLOATS.unpack(data)
    return Torques(can_id >> CMD_BITS,
                   _finite("Get_Torques", can_id, "torque target", target),
                   _finite("Get_Torques", can_id, "torque estimate", estimate))


def parse_set_input_torque(can_id: int, data: bytes) -> float:
    """The torque of a Set_Input_Torque frame (4 or 8 bytes), N m (the axis side's parser)."""
    if len(data) not in (4, 8):
        raise DecodeError(f"ODrive Set_Input_Torque frame 0x{can_id:03x} has {len(data)} data"
                          " bytes, expected 4 or 8")
    value: float = _FLOAT.unpack_from(data)[0]
    return _finite("Set_Input_Torque", can_id, "torque", value)


def parse_set_axis_state(can_id: int, data: bytes) -> AxisState:
    _length("Set_Axis_State", can_id, data, _U32.size)
    raw = _U32.unpack(data)[0]
    try:
        return AxisState(raw)
    except ValueError:
        raise DecodeError(f"ODrive Set_Axis_State frame 0x{can_id:03x}: unknown state {raw}"
                          ) from None


# --------------------------------------------------------------------------------------
# Config
# --------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class OdriveConfig:
    """The ODrive keys of one leg (``[legs.odrive]``), one entry per joint where a list.

    ``encoder_rate_ms``, ``heartbeat_rate_ms`` and ``watchdog_timeout_s`` are the axes' own
    settings (``axis.config.can.encoder_msg_rate_ms``, ``heartbeat_msg_rate_ms``,
    ``axis.config.watchdog_timeout``, set with odrivetool): the link checks the traffic
    against them and the bus-load budget counts them.
    """

    node_ids: tuple[int, ...]
    axes: tuple[GearedAxis, ...]
    encoder_rate_ms: int = 1
    heartbeat_rate_ms: int = 100
    watchdog_timeout_s: float = 0.02
    arm_timeout_s: float = 1.0
    #: Set_Input_Torque frames of 4 bytes (the float alone) or 8 (ODrive's DBC).
    torque_bytes: int = 4
    #: Get_Torques at the encoder rate too (the budget counts it; the link ignores it).
    torques_feedback: bool = False

    @property
    def heartbeat_timeout_s(self) -> float:
        """A heartbeat older than this is a lost axis: three periods."""
        return 3 * self.heartbeat_rate_ms / 1000.0


def load_config(table: Table, joints: int, period_s: float) -> OdriveConfig:
    """Read and check ``[legs.odrive]`` for a leg of ``joints`` joints at ``period_s``."""
    node_ids = load_node_ids(table, joints, 0, NODE_ID_MAX)
    axes = load_axes(table, joints)
    encoder_rate_ms = table.integer("encoder_rate_ms", 1, ge=1, le=1000)
    if encoder_rate_ms / 1000.0 > 2 * period_s + 1e-12:
        raise table.error("encoder_rate_ms",
                          f"estimates every {encoder_rate_ms} ms are older than two control"
                          f" periods ({2 * period_s * 1e3:g} ms)",
                          "set axis.config.can.encoder_msg_rate_ms to the control period")
    heartbeat_rate_ms = table.integer("heartbeat_rate_ms", 100, ge=1, le=10000)
    watchdog = table.number("watchdog_timeout_s", 0.02, gt=0.0, le=1.0, unit="s")
    if watchdog < 3 * period_s:
        raise table.error("watchdog_timeout_s",
                          f"below three control periods ({3 * period_s:g} s): one late cycle"
                          " would idle the axis")
    cfg = OdriveConfig(
        node_ids=node_ids,
        axes=axes,
        encoder_rate_ms=encoder_rate_ms,
        heartbeat_rate_ms=heartbeat_rate_ms,
        watchdog_timeout_s=watchdog,
        arm_timeout_s=table.number("arm_timeout_s", 1.0, gt=0.0, le=30.0, unit="s"),
        torque_bytes=_torque_bytes(table),
        torques_feedback=table.boolean("torques_feedback", False),
    )
    table.done()
    return cfg


def _torque_bytes(table: Table) -> int:
    value = table.integer("torque_bytes", 4)
    if value not in (4, 8):
        raise table.error("torque_bytes", "must be 4 or 8")
    return value


# --------------------------------------------------------------------------------------
# The link
# --------------------------------------------------------------------------------------


class OdriveLink(DriveLink):
    """The ODrive axes of one leg (see :class:`drivers.drive.DriveLink`).

    Arm: Set_Controller_Mode (torque, passthrough), Set_Input_Torque 0 and Set_Axis_State
    CLOSED_LOOP_CONTROL per axis, then wait for every heartbeat to say CLOSED_LOOP_CONTROL.
    Disarm and fault: Set_Input_Torque 0, Set_Axis_State IDLE, wait for IDLE. Clear:
    Clear_Errors per axis, wait for heartbeats with no error. A heartbeat with an error, an
    axis that leaves closed loop while armed, or a heartbeat older than three periods is a
    fault naming the axis and the decoded error bits.
    """

    protocol = "odrive"
    synchronous = False

    def __init__(self, config: OdriveConfig, *, leg: str = "leg") -> None:
        super().__init__()
        self.config = config
        self.leg = leg
        self._joint_of = {node: j for j, node in enumerate(config.node_ids)}
        self._samples: list[JointSample | None] = [None] * len(config.node_ids)
        self._beats: list[Heartbeat | None] = [None] * len(config.node_ids)
        self._beat_ns: list[int | None] = [None] * len(config.node_ids)
        self._outbox: list[Frame] = []
        self._deadline_ns = 0
        self._zero = [make_set_input_torque(n, 0.0, length=config.torque_bytes)
                      for n in config.node_ids]

    @property
    def joints(self) -> int:
        return len(self.config.node_ids)

    def receive_ids(self) -> tuple[int, ...]:
        return tuple(message_id(n, c) for n in self.config.node_ids
                     for c in (Cmd.HEARTBEAT, Cmd.GET_ENCODER_ESTIMATES, Cmd.GET_TORQUES))

    def _name(self, joint: int) -> str:
        return f'{self.leg} joint {joint} (ODrive node {self.config.node_ids[joint]})'

    def _all_state(self, state: AxisState) -> list[Frame]:
        return [make_set_axis_state(n, state) for n in self.config.node_ids]

    def arm(self, now_ns: int) -> list[Frame]:
        if self.state is not LinkState.DISARMED:
            return []
        self.state = LinkState.ARMING
        self._deadline_ns = now_ns + round(self.config.arm_timeout_s * 1e9)
        out = [make_controller_mode(n) for n in self.config.node_ids]
        return out + self._zero + self._all_state(AxisState.CLOSED_LOOP_CONTROL)

    def disarm(self, now_ns: int) -> list[Frame]:
        if self.state in (LinkState.DISARMED, LinkState.FAULT):
            return self._zero + self._all_state(AxisState.IDLE)
        self.state = LinkState.DISARMING
        self._deadline_ns = now_ns + round(self.config.arm_timeout_s * 1e9)
        return self._zero + self._all_state(AxisState.IDLE)

    def clear(self, now_ns: int) -> list[Frame]:
        if self.state is not LinkState.FAULT:
            return []
        self.state = LinkState.CLEARING
        self._deadline_ns = now_ns + round(self.config.arm_timeout_s * 1e9)
        return [make_clear_errors(n) for n in self.config.node_ids]

    def _timeout(self, step: str, waiting: list[int]) -> None:
        names = ", ".join(self._name(j) for j in waiting)
        self._fault(DriveFault(None, None, 0,
                               f"{self.leg}: {step} timed out after"
                               f" {self.config.arm_timeout_s:g} s waiting for {names}"))
        self._outbox += self._zero + self._all_state(AxisState.IDLE)

    def _waiting(self, want: AxisState, *, no_error: bool = False) -> list[int]:
        return [j for j, beat in enumerate(self._beats)
                if beat is None or beat.axis_state is not want
                or (no_error and beat.axis_error)]

    def poll(self, now_ns: int) -> list[Frame]:
        state = self.state
        if state is LinkState.ARMING:
            waiting = self._waiting(AxisState.CLOSED_LOOP_CONTROL)
            if not waiting:
                self.state = LinkState.ARMED
            elif now_ns > self._deadline_ns:
                self._timeout("arming (CLOSED_LOOP_CONTROL)", waiting)
        elif state is LinkState.DISARMING:
            waiting = self._waiting(AxisState.IDLE)
            if not waiting:
                self.state = LinkState.DISARMED
            elif now_ns > self._deadline_ns:
                self._timeout("disarming (IDLE)", waiting)
        elif state is LinkState.CLEARING:
            waiting = self._waiting(AxisState.IDLE, no_error=True)
            if not waiting:
                self.state = LinkState.DISARMED
            elif now_ns > self._deadline_ns:
                self._timeout("clearing the errors", waiting)
        if state is not LinkState.DISARMED:
            limit_ns = round(self.config.heartbeat_timeout_s * 1e9)
            for j, seen in enumerate(self._beat_ns):
                if seen is not None and now_ns - seen > limit_ns \
                        and self.state is not LinkState.FAULT:
                    self._fault(DriveFault(j, self.config.node_ids[j], 0,
                                           f"{self._name(j)}: heartbeat"
                                           f" {(now_ns - seen) / 1e6:.1f} ms old, limit"
                                           f" {limit_ns / 1e6:g} ms (axis powered? wired?)"))
                    self._outbox += self._zero + self._all_state(AxisState.IDLE)
        out, self._outbox = self._outbox, []
        return out

    def begin_cycle(self, counter: int, now_ns: int) -> list[Frame]:
        return []

    def receive(self, can_id: int, data: bytes, stamp_ns: int) -> None:
        node, cmd = split_id(can_id)
        joint = self._joint_of.get(node)
        if joint is None:
            return
        if cmd == Cmd.GET_ENCODER_ESTIMATES:
            est = parse_encoder_estimates(can_id, data)
            axis = self.config.axes[joint]
            self._samples[joint] = JointSample(
                joint, axis.joint_rad(est.pos_turns), axis.joint_rad(est.vel_turns_s),
                stamp_ns)
        elif cmd == Cmd.HEARTBEAT:
            beat = parse_heartbeat(can_id, data)
            self._beats[joint] = beat
            self._beat_ns[joint] = stamp_ns
            self._check_beat(joint, beat)
        elif cmd == Cmd.GET_TORQUES:
            parse_torques(can_id, data)

    def _check_beat(self, joint: int, beat: Heartbeat) -> None:
        if self.state in (LinkState.FAULT, LinkState.CLEARING):
            return
        if beat.axis_error:
            self._fault(DriveFault(joint, beat.node_id, beat.axis_error,
                                   f"{self._name(joint)}: axis error 0x{beat.axis_error:08x}"
                                   f" ({describe_errors(beat.axis_error)}), axis"
                                   f" {beat.axis_state.name}"))
            self._outbox += self._zero + self._all_state(AxisState.IDLE)
        elif self.state is LinkState.ARMED and beat.axis_state is not \
                AxisState.CLOSED_LOOP_CONTROL:
            self._fault(DriveFault(joint, beat.node_id, 0,
                                   f"{self._name(joint)}: left CLOSED_LOOP_CONTROL for"
                                   f" {beat.axis_state.name} while armed"))
            self._outbox += self._zero + self._all_state(AxisState.IDLE)

    def complete(self, counter: int) -> bool:
        return True

    def samples(self) -> list[JointSample | None]:
        return list(self._samples)

    def command(self, counter: int, tau_nm: Sequence[float], now_ns: int) -> list[Frame]:
        if len(tau_nm) != self.joints:
            raise EncodeError(f"{self.leg}: {len(tau_nm)} torques for {self.joints} joints")
        if self.state is not LinkState.ARMED:
            return list(self._zero)
        length = self.config.torque_bytes
        return [make_set_input_torque(node, axis.motor_nm(tau), length=length)
                for node, axis, tau in zip(self.config.node_ids, self.config.axes, tau_nm,
                                           strict=True)]
