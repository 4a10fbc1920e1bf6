"""The joint-board CAN protocol: ids, codes, scalings and the hot-path codec.

One module, shared by the daemon (``tdarc_hil``) and the board emulator (``sim_joints``),
so the two sides can never drift apart. ``drivers/joint_board.dbc`` describes the same
frames for tools outside the project (``candump | cantools decode``); the tests prove that
this codec and cantools' reading of the DBC agree.

Bus and cycle
-------------
Classic CAN 2.0A (11-bit identifiers, at most 8 data bytes), one bus per leg, three boards
per bus (hip, knee and ankle pitch), node ids 1..127 from the robot config. Every control
period the daemon (the master) sends one SYNC frame carrying the 16-bit cycle counter;
each board answers with one STATE frame echoing that counter; the daemon then sends one
TORQUE frame per leg carrying the three setpoints, the low byte of the counter and the
enable flag. Besides the cycle: a HEARTBEAT per board at a low rate, a COMMAND frame
(arm / disarm / clear fault) and an EMCY frame that a board sends once when it enters a
fault. All multi-byte fields are little-endian, signed fields are two's complement.

==========  ===============  =====  =========================================================
frame       id               bytes  layout (byte offset: field)
==========  ===============  =====  =========================================================
COMMAND     0x000            2      0: command uint8 (:class:`Command`);
                                    1: node id uint8 (0 = every board on the bus)
SYNC        0x080            2      0-1: cycle counter uint16
EMCY        0x080 + node     4      0-1: fault code uint16 (:class:`FaultCode`);
                                    2: board state uint8 (:class:`BoardState`);
                                    3: detail uint8 (fault specific, 0 if unused)
STATE       0x180 + node     8      0-2: position int24, 1 urad/LSB;
                                    3-4: velocity int16, 2 mrad/s per LSB;
                                    5-6: echoed cycle counter uint16;
                                    7: status bits uint8 (:class:`StatusBits`)
TORQUE      0x200 + slot     8      0-1, 2-3, 4-5: torque setpoint int16 of joint 0, 1, 2
                                    of the leg (hip, knee, ankle), 5 mN m/LSB;
                                    6: low byte of the cycle counter uint8;
                                    7: flags uint8 (:class:`TorqueFlags`, bit 0 enable)
HEARTBEAT   0x700 + node     4      0: board state uint8 (:class:`BoardState`);
                                    1: sequence uint8 (+1 per heartbeat, wraps);
                                    2-3: fault code uint16 (:class:`FaultCode`)
==========  ===============  =====  =========================================================

``slot`` is the leg's index on its bus (0 when, as on the cCub, each leg has its own bus;
at most :data:`MAX_LEG_SLOTS`). Joint ``i`` of a leg, in the order of the robot config,
owns setpoint ``i`` of the leg's TORQUE frame.

Scalings (the one table is :data:`SCALES`):

=========  ========  ============  ==========================  ==========================
signal     type      LSB           range                       needed by the cCub
=========  ========  ============  ==========================  ==========================
position   int24     1e-6 rad      [-8.388608, 8.388607] rad   +-pi rad at <= 20 urad
velocity   int16     0.002 rad/s   [-65.536, 65.534] rad/s     +-40 rad/s
torque     int16     0.005 N m     [-163.84, 163.835] N m      +-100 N m at <= 5 mN m
=========  ========  ============  ==========================  ==========================

Encoding rounds to the nearest LSB (half to even). A value outside its range, or a
non-finite one, is an :class:`~tdarc_hil.base.errors.EncodeError` naming the signal, the value
and the limit: never a silent wrap-around or clip. Counters are encoded as given and must
already be in range; the daemon wraps its cycle counter explicitly (``& COUNTER_MASK``).

Choices made beyond the first proposal, and why
-----------------------------------------------
* The id bases follow CANopen's priority order (NMT 0x000, SYNC 0x080, EMCY 0x080+n,
  TPDO1 0x180+n, RPDO1 0x200+n, heartbeat 0x700+n): on arbitration a COMMAND beats a
  SYNC, faults beat cyclic traffic, and heartbeats never delay the cycle except for the
  one frame already on the wire (a classic CAN frame cannot be pre-empted).
* TORQUE is addressed by leg slot, not by node, so one frame carries the three setpoints
  of a leg: 1 + 3 + 1 frames per cycle per bus instead of 1 + 3 + 3 (see
  :mod:`drivers.busload`).
* The STATE frame echoes the full 16-bit counter so the daemon can tell a reply to this
  cycle from a late one; the TORQUE frame carries only the low byte, enough for a board to
  detect a stale or repeated setpoint (``STALE_SETPOINT`` status bit).
* EMCY and HEARTBEAT are 4 bytes, not 8: they are sent rarely, and shorter frames cost
  less wire time when they do collide with the cycle.
* Reserved bits of the STATUS and FLAGS bytes must be zero; a frame with one set comes
  from an incompatible firmware and is a :class:`~tdarc_hil.base.errors.DecodeError`, as are
  unknown command, state and fault codes.

Decoding
--------
:func:`decode` is the single entry point for received frames: it returns one of the frozen
dataclasses below or raises :class:`~tdarc_hil.base.errors.DecodeError`, never anything else.
Remote (RTR), error, CAN FD and extended-id frames, unknown ids and wrong lengths are all
decode errors with a message naming the frame.
"""

from __future__ import annotations

import struct
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from enum import IntEnum, IntFlag
from types import MappingProxyType
from typing import Final, TypeAlias, TypeVar

from tdarc_hil.base.errors import DecodeError, EncodeError

__all__ = [
    "COMMAND_ID",
    "COUNTER_MASK",
    "EMCY_BASE",
    "HEARTBEAT_BASE",
    "MAX_LEG_SLOTS",
    "NODE_ID_MAX",
    "NODE_ID_MIN",
    "SCALES",
    "STATE_BASE",
    "SYNC_ID",
    "TORQUE_BASE",
    "BoardState",
    "Command",
    "CommandFrame",
    "DecodedFrame",
    "EmcyFrame",
    "FaultCode",
    "HeartbeatFrame",
    "Scaling",
    "StateFrame",
    "StatusBits",
    "SyncFrame",
    "TorqueFlags",
    "TorqueFrame",
    "decode",
    "frame_name",
    "make_command_frame",
    "make_emcy_frame",
    "make_heartbeat_frame",
    "make_state_frame",
    "make_state_frame_in_range",
    "make_sync_frame",
    "make_torque_frame",
    "parse_command",
    "parse_emcy",
    "parse_heartbeat",
    "parse_state",
    "parse_sync",
    "parse_sync_counter",
    "parse_torque",
    "parse_torque_fields",
]

# --------------------------------------------------------------------------------------
# Identifiers
# --------------------------------------------------------------------------------------

#: COMMAND frame id (arm / disarm / clear fault), daemon -> boards.
COMMAND_ID: Final = 0x000
#: SYNC frame id, daemon -> boards, once per cycle per bus.
SYNC_ID: Final = 0x080
#: EMCY frame id base: ``EMCY_BASE + node_id``, board -> daemon, once per fault.
EMCY_BASE: Final = 0x080
#: STATE frame id base: ``STATE_BASE + node_id``, board -> daemon, once per cycle.
STATE_BASE: Final = 0x180
#: TORQUE frame id base: ``TORQUE_BASE + leg_slot``, daemon -> boards, once per cycle.
TORQUE_BASE: Final = 0x200
#: HEARTBEAT frame id base: ``HEARTBEAT_BASE + node_id``, board -> daemon, low rate.
HEARTBEAT_BASE: Final = 0x700

#: Valid node ids (7 bits, 0 is the broadcast address of COMMAND).
NODE_ID_MIN: Final = 1
NODE_ID_MAX: Final = 127
#: Legs (TORQUE frames) a single bus may carry: slots 0 .. MAX_LEG_SLOTS - 1.
MAX_LEG_SLOTS: Final = 16
#: Joints per leg, i.e. setpoints per TORQUE frame.
JOINTS_PER_LEG: Final = 3
#: The cycle counter is 16 bits; the TORQUE frame carries its low 8 bits.
COUNTER_MASK: Final = 0xFFFF
COUNTER8_MASK: Final = 0xFF

_SFF_MASK: Final = 0x7FF
_EFF_MASK: Final = 0x1FFFFFFF


# --------------------------------------------------------------------------------------
# Codes
# --------------------------------------------------------------------------------------


class Command(IntEnum):
    """COMMAND frame byte 0."""

    ARM = 1  #: DISABLED -> ENABLED: the board applies TORQUE setpoints that carry ENABLE.
    DISARM = 2  #: ENABLED -> DISABLED: zero torque. FAULT and WATCHDOG_TIMEOUT stay latched.
    CLEAR_FAULT = 3  #: FAULT or WATCHDOG_TIMEOUT -> DISABLED, if the cause is gone.


class BoardState(IntEnum):
    """Board state, in HEARTBEAT byte 0 and EMCY byte 2."""

    DISABLED = 0  #: powered, zero torque, waiting for ARM
    ENABLED = 1  #: applying torque setpoints
    FAULT = 2  #: latched fault, zero torque until CLEAR_FAULT
    WATCHDOG_TIMEOUT = 3  #: no valid TORQUE frame for the watchdog time; latched


class FaultCode(IntEnum):
    """Fault code, in EMCY bytes 0-1 and HEARTBEAT bytes 2-3."""

    NONE = 0x0000
    WATCHDOG_TIMEOUT = 0x0001  #: no valid TORQUE frame within the board's watchdog time
    OVER_CURRENT = 0x0010
    OVER_TEMPERATURE = 0x0011
    UNDER_VOLTAGE = 0x0012
    OVER_VOLTAGE = 0x0013
    ENCODER = 0x0020  #: encoder read failure or implausible jump
    POSITION_LIMIT = 0x0030  #: joint outside its hard position limits
    VELOCITY_LIMIT = 0x0031
    TORQUE_LIMIT = 0x0032  #: setpoint beyond the board's own torque limit
    COMMUNICATION = 0x0040  #: malformed or out-of-sequence frames from the master
    INTERNAL = 0x00FF


class StatusBits(IntFlag):
    """STATE frame byte 7. Bits 5-7 are reserved and must be zero."""

    ENABLED = 0x01  #: the board is applying torque
    FAULT = 0x02  #: a fault is latched (see HEARTBEAT / EMCY for the code)
    WATCHDOG = 0x04  #: the TORQUE watchdog has expired (latched)
    SATURATED = 0x08  #: the last setpoint was limited by the board's own torque limit
    STALE_SETPOINT = 0x10  #: the last TORQUE counter did not match the last SYNC


class TorqueFlags(IntFlag):
    """TORQUE frame byte 7. Bits 1-7 are reserved and must be zero."""

    ENABLE = 0x01  #: apply the setpoints (boards ignore them while DISABLED)


_STATUS_RESERVED: Final = 0xFF & ~int(StatusBits(0x1F))
_FLAGS_RESERVED: Final = 0xFF & ~int(TorqueFlags.ENABLE)


# --------------------------------------------------------------------------------------
# Scalings: the one table
# --------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class Scaling:
    """Linear integer scaling ``physical = raw * lsb`` of one signal.

    Attributes
    ----------
    name:
        Signal name used in error messages (``"torque"``).
    unit:
        Physical unit (``"N m"``).
    lsb:
        Physical value of one raw step, in ``unit``.
    raw_min, raw_max:
        Inclusive raw integer range of the field.
    """

    name: str
    unit: str
    lsb: float
    raw_min: int
    raw_max: int

    @property
    def minimum(self) -> float:
        """Smallest encodable physical value."""
        return self.raw_min * self.lsb

    @property
    def maximum(self) -> float:
        """Largest encodable physical value."""
        return self.raw_max * self.lsb

    @property
    def per_unit(self) -> float:
        """Raw steps per physical unit (the encoder's multiplier)."""
        return 1.0 / self.lsb


#: The signal scalings of the protocol, keyed by the name used in the DBC.
SCALES: Final[Mapping[str, Scaling]] = MappingProxyType(
    {
        "Position": Scaling("position", "rad", 1e-6, -(1 << 23), (1 << 23) - 1),
        "Velocity": Scaling("velocity", "rad/s", 0.002, -(1 << 15), (1 << 15) - 1),
        "Torque": Scaling("torque", "N m", 0.005, -(1 << 15), (1 << 15) - 1),
    }
)

_POS: Final = SCALES["Position"]
_VEL: Final = SCALES["Velocity"]
_TAU: Final = SCALES["Torque"]
# Exact reciprocals of the LSBs (1e6, 500, 200): multiplying is faster than dividing.
_POS_PER_RAD: Final = 1_000_000.0
_VEL_PER_RAD_S: Final = 500.0
_TAU_PER_NM: Final = 200.0
_TAU_RAW_MIN: Final = _TAU.raw_min
_TAU_RAW_MAX: Final = _TAU.raw_max
_POS_RAW_MIN: Final = _POS.raw_min
_POS_RAW_MAX: Final = _POS.raw_max
_VEL_RAW_MIN: Final = _VEL.raw_min
_VEL_RAW_MAX: Final = _VEL.raw_max


def _range_error(what: str, value: float, scaling: Scaling) -> EncodeError:
    return EncodeError(
        f"{what} = {value!r} {scaling.unit} out of range"
        f" [{scaling.minimum:.10g}, {scaling.maximum:.10g}] {scaling.unit}"
    )


def _to_raw(value: float, per_unit: float, scaling: Scaling, what: str) -> int:
    """Scale and round ``value``; raise EncodeError when it is non-finite or out of range."""
    try:
        raw = round(value * per_unit)
    except (ValueError, OverflowError, TypeError) as err:  # nan, inf, not a number
        raise EncodeError(f"{what} = {value!r} is not a finite number in {scaling.unit}") from err
    if raw < scaling.raw_min or raw > scaling.raw_max:
        raise _range_error(what, value, scaling)
    return raw


def _check_int(what: str, value: int, low: int, high: int) -> int:
    if not isinstance(value, int) or isinstance(value, bool) or not low <= value <= high:
        raise EncodeError(f"{what} = {value!r} out of range [{low}, {high}]")
    return value


# --------------------------------------------------------------------------------------
# Byte layouts
# --------------------------------------------------------------------------------------

# COMMAND: | 0 command u8 | 1 node id u8 (0 = all) |
_COMMAND: Final = struct.Struct("<BB")
# SYNC: | 0-1 cycle counter u16 |
_SYNC: Final = struct.Struct("<H")
# EMCY: | 0-1 fault code u16 | 2 board state u8 | 3 detail u8 |
_EMCY: Final = struct.Struct("<HBB")
# STATE: | 0-1 position bits 0-15 u16 | 2 position bits 16-23 i8 | 3-4 velocity i16 |
#        | 5-6 echoed counter u16 | 7 status u8 |    (position int24 = lo + (hi << 16))
_STATE: Final = struct.Struct("<HbhHB")
_STATE_PACK: Final = _STATE.pack
# TORQUE: | 0-1 tau0 i16 | 2-3 tau1 i16 | 4-5 tau2 i16 | 6 counter low byte u8 | 7 flags u8 |
_TORQUE: Final = struct.Struct("<hhhBB")
# HEARTBEAT: | 0 board state u8 | 1 sequence u8 | 2-3 fault code u16 |
_HEARTBEAT: Final = struct.Struct("<BBH")


# --------------------------------------------------------------------------------------
# Decoded frames
# --------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class CommandFrame:
    """A COMMAND frame: ``command`` for board ``node_id`` (0 = all boards on the bus)."""

    command: Command
    node_id: int


@dataclass(frozen=True, slots=True)
class SyncFrame:
    """A SYNC frame: the master's cycle counter (0..65535, wraps)."""

    counter: int


@dataclass(frozen=True, slots=True)
class EmcyFrame:
    """An EMCY frame: board ``node_id`` entered ``state`` because of ``fault``."""

    node_id: int
    fault: FaultCode
    state: BoardState
    detail: int


@dataclass(frozen=True, slots=True)
class StateFrame:
    """A STATE frame: the joint state of board ``node_id`` in reply to SYNC ``counter``."""

    node_id: int
    q_rad: float
    dq_rad_s: float
    counter: int
    status: StatusBits


@dataclass(frozen=True, slots=True)
class TorqueFrame:
    """A TORQUE frame: the setpoints of the leg in ``leg_slot``, joint order hip, knee, ankle.

    ``counter8`` is the low byte of the cycle counter the setpoints were computed for.
    """

    leg_slot: int
    tau_nm: tuple[float, float, float]
    counter8: int
    enable: bool


@dataclass(frozen=True, slots=True)
class HeartbeatFrame:
    """A HEARTBEAT frame: board ``node_id`` is in ``state``; ``fault`` is the latched code."""

    node_id: int
    state: BoardState
    seq: int
    fault: FaultCode


DecodedFrame: TypeAlias = (
    CommandFrame | SyncFrame | EmcyFrame | StateFrame | TorqueFrame | HeartbeatFrame
)
Frame: TypeAlias = tuple[int, bytes]


# --------------------------------------------------------------------------------------
# Encoders (pure: they build a frame, never send it)
# --------------------------------------------------------------------------------------


def _check_node(node_id: int) -> int:
    return _check_int("node id", node_id, NODE_ID_MIN, NODE_ID_MAX)


def make_command_frame(command: Command, node_id: int = 0) -> Frame:
    """Build a COMMAND frame for ``node_id`` (0 = every board on the bus)."""
    if not isinstance(command, Command):
        raise EncodeError(f"command = {command!r} is not a Command")
    _check_int("node id", node_id, 0, NODE_ID_MAX)
    return COMMAND_ID, _COMMAND.pack(command, node_id)


def make_sync_frame(counter: int) -> Frame:
    """Build the SYNC frame of cycle ``counter`` (0..65535; wrap it before calling)."""
    if type(counter) is not int or not 0 <= counter <= COUNTER_MASK:  # (sent every cycle)
        _check_int("sync counter", counter, 0, COUNTER_MASK)
    return SYNC_ID, _SYNC.pack(counter)


def make_emcy_frame(
    node_id: int, fault: FaultCode, state: BoardState = BoardState.FAULT, detail: int = 0
) -> Frame:
    """Build the EMCY frame board ``node_id`` sends once when it enters a fault."""
    _check_node(node_id)
    if not isinstance(fault, FaultCode):
        raise EncodeError(f"fault = {fault!r} is not a FaultCode")
    if not isinstance(state, BoardState):
        raise EncodeError(f"board state = {state!r} is not a BoardState")
    _check_int("emcy detail", detail, 0, 0xFF)
    return EMCY_BASE + node_id, _EMCY.pack(fault, state, detail)


def make_state_frame(
    node_id: int, q_rad: float, dq_rad_s: float, counter: int, status: StatusBits | int = 0
) -> Frame:
    """Build the STATE frame of board ``node_id`` answering SYNC ``counter``."""
    # every board sends one each period: the checks of _to_raw and _check_int are written
    # out for the valid case, and those functions run only to raise their errors
    if type(node_id) is not int or not NODE_ID_MIN <= node_id <= NODE_ID_MAX:
        _check_node(node_id)
    try:
        q = round(q_rad * _POS_PER_RAD)
        dq = round(dq_rad_s * _VEL_PER_RAD_S)
    except (ValueError, OverflowError, TypeError):  # nan, inf, not a number
        q = _to_raw(q_rad, _POS_PER_RAD, _POS, "position")
        dq = _to_raw(dq_rad_s, _VEL_PER_RAD_S, _VEL, "velocity")
    if not _POS_RAW_MIN <= q <= _POS_RAW_MAX:
        raise _range_error("position", q_rad, _POS)
    if not _VEL_RAW_MIN <= dq <= _VEL_RAW_MAX:
        raise _range_error("velocity", dq_rad_s, _VEL)
    if type(counter) is not int or not 0 <= counter <= COUNTER_MASK:
        _check_int("state counter", counter, 0, COUNTER_MASK)
    if not isinstance(status, int) or status & ~0x1F or status < 0:
        raise EncodeError(f"status = {status!r} has reserved bits set (allowed mask 0x1f)")
    return STATE_BASE + node_id, _STATE_PACK(q & 0xFFFF, q >> 16, dq, counter, status)


def make_state_frame_in_range(
    node_id: int, q_rad: float, dq_rad_s: float, counter: int, status: int
) -> Frame:
    """:func:`make_state_frame` for a caller that holds every field inside its range (the
    emulator's boards: a node id checked when the board was made, an angle and a velocity
    already held inside the wire's ranges, a counter of a decoded SYNC, status bits of its
    own). A value that is not raises all the same (``round`` or ``struct``), only not
    :class:`EncodeError` with a message naming it."""
    q = round(q_rad * _POS_PER_RAD)
    return STATE_BASE + node_id, _STATE_PACK(q & 0xFFFF, q >> 16, round(dq_rad_s * _VEL_PER_RAD_S),
                                             counter, status)


def make_torque_frame(
    leg_slot: int, tau_nm: Sequence[float], cycle_counter: int, *, enable: bool
) -> Frame:
    """Build the TORQUE frame of the leg in ``leg_slot``.

    Parameters
    ----------
    leg_slot:
        The leg's index on its bus (0 when each leg has its own bus).
    tau_nm:
        Three torque setpoints in N m, joint order of the leg (hip, knee, ankle).
    cycle_counter:
        The 16-bit counter of the SYNC the setpoints answer; its low byte is sent.
    enable:
        Whether the boards shall apply the setpoints.
    """
    if type(leg_slot) is not int or not 0 <= leg_slot < MAX_LEG_SLOTS:
        _check_int("leg slot", leg_slot, 0, MAX_LEG_SLOTS - 1)
    if len(tau_nm) != JOINTS_PER_LEG:
        raise EncodeError(f"torque frame needs {JOINTS_PER_LEG} setpoints, got {len(tau_nm)}")
    t0, t1, t2 = tau_nm
    # the 1 kHz path: three roundings and one range test; anything else (NaN, inf, not a
    # number, out of range) goes through _to_raw slot by slot, which raises naming the slot
    try:
        r0, r1, r2 = round(t0 * _TAU_PER_NM), round(t1 * _TAU_PER_NM), round(t2 * _TAU_PER_NM)
    except (ValueError, OverflowError, TypeError):
        r0 = r1 = r2 = _TAU_RAW_MAX + 1
    if not (_TAU_RAW_MIN <= r0 <= _TAU_RAW_MAX and _TAU_RAW_MIN <= r1 <= _TAU_RAW_MAX
            and _TAU_RAW_MIN <= r2 <= _TAU_RAW_MAX):
        r0 = _to_raw(t0, _TAU_PER_NM, _TAU, "torque slot 0")
        r1 = _to_raw(t1, _TAU_PER_NM, _TAU, "torque slot 1")
        r2 = _to_raw(t2, _TAU_PER_NM, _TAU, "torque slot 2")
    if type(cycle_counter) is not int or not 0 <= cycle_counter <= COUNTER_MASK:
        _check_int("torque cycle counter", cycle_counter, 0, COUNTER_MASK)
    return TORQUE_BASE + leg_slot, _TORQUE.pack(
        r0, r1, r2, cycle_counter & COUNTER8_MASK, 1 if enable else 0
    )


def make_heartbeat_frame(
    node_id: int, state: BoardState, seq: int, fault: FaultCode = FaultCode.NONE
) -> Frame:
    """Build the HEARTBEAT frame of board ``node_id``; ``seq`` is 0..255 (wrap it)."""
    _check_node(node_id)
    if not isinstance(state, BoardState):
        raise EncodeError(f"board state = {state!r} is not a BoardState")
    if not isinstance(fault, FaultCode):
        raise EncodeError(f"fault = {fault!r} is not a FaultCode")
    _check_int("heartbeat sequence", seq, 0, 0xFF)
    return HEARTBEAT_BASE + node_id, _HEARTBEAT.pack(state, seq, fault)


# --------------------------------------------------------------------------------------
# Parsers (the caller has matched the id; they check the length and the codes)
# --------------------------------------------------------------------------------------

_COMMANDS: Final = {int(c): c for c in Command}
_STATES: Final = {int(s): s for s in BoardState}
_FAULTS: Final = {int(f): f for f in FaultCode}
_STATUS_BY_RAW: Final = tuple(StatusBits(i) for i in range(0x20))


def _length_error(name: str, can_id: int, data: bytes, expected: int) -> DecodeError:
    return DecodeError(
        f"{name} frame 0x{can_id:03x} has {len(data)} data bytes, expected {expected}"
    )


_E = TypeVar("_E", bound=IntEnum)


def _code(table: Mapping[int, _E], raw: int, what: str, name: str, can_id: int) -> _E:
    try:
        return table[raw]
    except KeyError:
        raise DecodeError(
            f"{name} frame 0x{can_id:03x}: unknown {what} {raw} (0x{raw:x})"
        ) from None


def parse_command(can_id: int, data: bytes) -> CommandFrame:
    """Decode a COMMAND frame."""
    if len(data) != _COMMAND.size:
        raise _length_error("COMMAND", can_id, data, _COMMAND.size)
    cmd, node = _COMMAND.unpack(data)
    if node > NODE_ID_MAX:
        raise DecodeError(f"COMMAND frame 0x{can_id:03x}: node id {node} above {NODE_ID_MAX}")
    return CommandFrame(_code(_COMMANDS, cmd, "command", "COMMAND", can_id), node)


def parse_sync(can_id: int, data: bytes) -> SyncFrame:
    """Decode a SYNC frame."""
    return SyncFrame(parse_sync_counter(can_id, data))


def parse_sync_counter(can_id: int, data: bytes) -> int:
    """:func:`parse_sync` without the frame object (the boards' hot path): the counter."""
    if len(data) != _SYNC.size:
        raise _length_error("SYNC", can_id, data, _SYNC.size)
    counter: int = _SYNC.unpack(data)[0]
    return counter


def parse_emcy(can_id: int, data: bytes) -> EmcyFrame:
    """Decode the EMCY frame of board ``can_id - EMCY_BASE``."""
    if len(data) != _EMCY.size:
        raise _length_error("EMCY", can_id, data, _EMCY.size)
    fault, state, detail = _EMCY.unpack(data)
    return EmcyFrame(
        can_id - EMCY_BASE,
        _code(_FAULTS, fault, "fault code", "EMCY", can_id),
        _code(_STATES, state, "board state", "EMCY", can_id),
        detail,
    )


def parse_state(can_id: int, data: bytes) -> StateFrame:
    """Decode the STATE frame of board ``can_id - STATE_BASE``."""
    node, q, dq, counter, status = parse_state_fields(can_id, data)
    return StateFrame(node, q, dq, counter, _STATUS_BY_RAW[status])


def parse_state_fields(can_id: int, data: bytes) -> tuple[int, float, float, int, int]:
    """:func:`parse_state` without the frame object (the daemon's hot path):
    ``(node id, q_rad, dq_rad_s, counter, status bits as an int)``, the same checks."""
    if len(data) != 8:
        raise _length_error("STATE", can_id, data, 8)
    lo, hi, dq, counter, status = _STATE.unpack(data)
    if status & _STATUS_RESERVED:
        raise DecodeError(
            f"STATE frame 0x{can_id:03x}: reserved status bits set (0x{status:02x})"
        )
    return can_id - STATE_BASE, (lo + (hi << 16)) * 1e-6, dq * 0.002, counter, status


def parse_torque(can_id: int, data: bytes) -> TorqueFrame:
    """Decode the TORQUE frame of leg slot ``can_id - TORQUE_BASE``."""
    return TorqueFrame(*parse_torque_fields(can_id, data))


def parse_torque_fields(
    can_id: int, data: bytes
) -> tuple[int, tuple[float, float, float], int, bool]:
    """:func:`parse_torque` without the frame object (the boards' hot path): its fields
    ``(leg_slot, tau_nm, counter8, enable)``, the same checks."""
    if len(data) != 8:
        raise _length_error("TORQUE", can_id, data, 8)
    t0, t1, t2, counter8, flags = _TORQUE.unpack(data)
    if flags & _FLAGS_RESERVED:
        raise DecodeError(f"TORQUE frame 0x{can_id:03x}: reserved flag bits set (0x{flags:02x})")
    return can_id - TORQUE_BASE, (t0 * 0.005, t1 * 0.005, t2 * 0.005), counter8, bool(flags)


def parse_heartbeat(can_id: int, data: bytes) -> HeartbeatFrame:
    """Decode the HEARTBEAT frame of board ``can_id - HEARTBEAT_BASE``."""
    if len(data) != _HEARTBEAT.size:
        raise _length_error("HEARTBEAT", can_id, data, _HEARTBEAT.size)
    state, seq, fault = _HEARTBEAT.unpack(data)
    return HeartbeatFrame(
        can_id - HEARTBEAT_BASE,
        _code(_STATES, state, "board state", "HEARTBEAT", can_id),
        seq,
        _code(_FAULTS, fault, "fault code", "HEARTBEAT", can_id),
    )


_Parser: TypeAlias = Callable[[int, bytes], DecodedFrame]


def _build_dispatch() -> dict[int, tuple[str, _Parser]]:
    table: dict[int, tuple[str, _Parser]] = {
        COMMAND_ID: ("COMMAND", parse_command),
        SYNC_ID: ("SYNC", parse_sync),
    }
    for node in range(NODE_ID_MIN, NODE_ID_MAX + 1):
        table[EMCY_BASE + node] = ("EMCY", parse_emcy)
        table[STATE_BASE + node] = ("STATE", parse_state)
        table[HEARTBEAT_BASE + node] = ("HEARTBEAT", parse_heartbeat)
    for slot in range(MAX_LEG_SLOTS):
        table[TORQUE_BASE + slot] = ("TORQUE", parse_torque)
    return table


#: can_id -> (frame name, parser) for every id of the protocol.
_DISPATCH: Final = _build_dispatch()


def frame_name(can_id: int) -> str | None:
    """The protocol's name of the frame type with this 11-bit id, or None if it is not ours."""
    entry = _DISPATCH.get(can_id)
    return entry[0] if entry else None


def decode(
    can_id: int,
    data: bytes,
    *,
    is_rtr: bool = False,
    is_error: bool = False,
    is_extended: bool = False,
    is_fd: bool = False,
) -> DecodedFrame:
    """Decode a received frame of the joint-board protocol.

    Parameters
    ----------
    can_id:
        The frame's identifier without flag bits (11 bits, or 29 if ``is_extended``).
    data:
        The payload (0..8 bytes for classic CAN).
    is_rtr, is_error, is_extended, is_fd:
        The frame's kind as the bus reported it; none of them is part of the protocol.

    Returns
    -------
    One of :class:`CommandFrame`, :class:`SyncFrame`, :class:`EmcyFrame`,
    :class:`StateFrame`, :class:`TorqueFrame`, :class:`HeartbeatFrame`.

    Raises
    ------
    DecodeError
        For anything that is not a well-formed frame of the protocol; never another error.
    """
    if is_error:
        raise DecodeError(f"error frame (id 0x{can_id:x}) is not a protocol frame")
    if is_extended:
        raise DecodeError(f"extended (29-bit) id 0x{can_id:08x} is not part of the protocol")
    if is_fd:
        raise DecodeError(f"CAN FD frame 0x{can_id:03x} is not part of the protocol")
    entry = _DISPATCH.get(can_id) if type(can_id) is int else None
    if entry is None:
        if isinstance(can_id, int) and not 0 <= can_id <= _SFF_MASK:
            raise DecodeError(f"id 0x{can_id:x} does not fit an 11-bit standard identifier")
        raise DecodeError(f"unknown id {can_id!r:.20}: not a frame of the joint-board protocol")
    name, parser = entry
    if is_rtr:
        raise DecodeError(f"remote (RTR) {name} frame 0x{can_id:03x} is not used by the protocol")
    if len(data) > 8:
        raise DecodeError(
            f"{name} frame 0x{can_id:03x} has {len(data)} data bytes, classic CAN carries 8"
        )
    return parser(can_id, data)
