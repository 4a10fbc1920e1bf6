"""CiA 402 over CANopen, cyclic synchronous torque (mode 10): codec, config, set-up, link.

The drive (Maxon EPOS4, Nanotec PD4-E, ...) is set up once with the ``canopen`` package
(:func:`configure`: NMT pre-operational, SDO writes of the PDO mapping, mode 10, the
interpolation period and the heartbeat, NMT start); the cycle's frames then go through this
module's own codec, as the project's own protocol does (canopen's state changes block for
tenths of a second and its PDO callbacks are not made for 1 kHz). ``drivers/cia402.eds`` is
the object dictionary the master sets up and the emulated drive serves.

Frames (node id ``n`` 1..127, classic CAN 2.0A)::

    NMT          0x000        [command u8, node u8]        (0x01 start, 0x80 pre-operational)
    SYNC         0x080        no data                      (the master, once per cycle)
    EMCY         0x080 + n    [error code u16, error register u8, 5 bytes manufacturer]
    TPDO1        0x180 + n    position actual 0x6064 i32, velocity actual 0x606C i32 (SYNC)
    TPDO2        0x280 + n    lean: statusword 0x6041 u16 (on change);
                              full: statusword u16, torque actual 0x6077 i16 (SYNC)
    RPDO1        0x200 + n    lean: target torque 0x6071 i16; full: controlword 0x6040 u16,
                              target torque i16
    SDO          0x600 + n / 0x580 + n   expedited transfers (the controlword while arming)
    heartbeat    0x700 + n    [NMT state u8]               (0x05 operational, 0x7F pre-op)

Units: the target torque and the torque actual are in 0.1 % (per mille) of the motor rated
torque 0x6076; the position actual is in encoder increments of the motor; the velocity actual
in the drive's velocity unit (``velocity_lsb_rpm``: 1 rpm by default, EPOS4's default).

The device state machine is kept as data (as ``canopen.profiles.p402`` does): the statusword
masks of :data:`STATE_MASKS`, the controlword of each step toward operation enabled in
:data:`ARM_STEPS`, toward switch on disabled in :data:`DISARM_STEPS`.
"""

from __future__ import annotations

import math
import struct
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from enum import Enum, IntEnum
from pathlib import Path
from types import MappingProxyType
from typing import TYPE_CHECKING, Any, Final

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
from tdarc_hil.base.errors import ConfigError, DecodeError, EncodeError
from tdarc_hil.base.extras import require
from tdarc_hil.base.inputs import Table

if TYPE_CHECKING:
    import canopen

__all__ = [
    "ARM_STEPS",
    "DISARM_STEPS",
    "EDS_PATH",
    "STATE_MASKS",
    "Cia402Config",
    "Cia402Link",
    "Controlword",
    "DriveState",
    "Mapping402",
    "NmtState",
    "configure",
    "describe_emcy",
    "describe_frame",
    "drive_state",
    "load_config",
    "make_nmt",
    "make_sdo_download",
    "make_sync",
    "parse_emcy",
    "parse_sdo_response",
    "period_record",
]

#: The object dictionary shared by the master's set-up and the emulated drive.
EDS_PATH: Final = Path(__file__).resolve().parent / "cia402.eds"

NODE_ID_MIN: Final = 1
NODE_ID_MAX: Final = 127

NMT_ID: Final = 0x000
SYNC_ID: Final = 0x080
EMCY_BASE: Final = 0x080
TPDO1_BASE: Final = 0x180
RPDO1_BASE: Final = 0x200
TPDO2_BASE: Final = 0x280
SDO_TX_BASE: Final = 0x580  #: server (drive) -> client (master)
SDO_RX_BASE: Final = 0x600  #: client -> server
HEARTBEAT_BASE: Final = 0x700

#: Modes of operation 0x6060: cyclic synchronous torque.
MODE_CST: Final = 10

# objects
CONTROLWORD: Final = 0x6040
STATUSWORD: Final = 0x6041
MODES_OF_OPERATION: Final = 0x6060
MODES_DISPLAY: Final = 0x6061
POSITION_ACTUAL: Final = 0x6064
VELOCITY_ACTUAL: Final = 0x606C
TARGET_TORQUE: Final = 0x6071
RATED_TORQUE: Final = 0x6076
TORQUE_ACTUAL: Final = 0x6077
INTERPOLATION_PERIOD: Final = 0x60C2
PRODUCER_HEARTBEAT: Final = 0x1017


class NmtCommand(IntEnum):
    START = 0x01
    STOP = 0x02
    PRE_OPERATIONAL = 0x80
    RESET_NODE = 0x81
    RESET_COMMUNICATION = 0x82


class NmtState(IntEnum):
    """The heartbeat's byte 0."""

    BOOT_UP = 0x00
    STOPPED = 0x04
    OPERATIONAL = 0x05
    PRE_OPERATIONAL = 0x7F


class Controlword(IntEnum):
    """Controlword 0x6040 commands (bits 0-3 and 7)."""

    DISABLE_VOLTAGE = 0x00
    QUICK_STOP = 0x02
    SHUTDOWN = 0x06
    SWITCH_ON = 0x07  #: also "disable operation" from OPERATION_ENABLED
    ENABLE_OPERATION = 0x0F
    FAULT_RESET = 0x80


class DriveState(IntEnum):
    """The CiA 402 device states, as the statusword 0x6041 shows them."""

    NOT_READY_TO_SWITCH_ON = 0
    SWITCH_ON_DISABLED = 1
    READY_TO_SWITCH_ON = 2
    SWITCHED_ON = 3
    OPERATION_ENABLED = 4
    QUICK_STOP_ACTIVE = 5
    FAULT_REACTION_ACTIVE = 6
    FAULT = 7


#: (mask, value) of the statusword per state (CiA 402-2 table 30).
STATE_MASKS: Final[Mapping[DriveState, tuple[int, int]]] = MappingProxyType({
    DriveState.NOT_READY_TO_SWITCH_ON: (0x4F, 0x00),
    DriveState.SWITCH_ON_DISABLED: (0x4F, 0x40),
    DriveState.READY_TO_SWITCH_ON: (0x6F, 0x21),
    DriveState.SWITCHED_ON: (0x6F, 0x23),
    DriveState.OPERATION_ENABLED: (0x6F, 0x27),
    DriveState.QUICK_STOP_ACTIVE: (0x6F, 0x07),
    DriveState.FAULT_REACTION_ACTIVE: (0x4F, 0x0F),
    DriveState.FAULT: (0x4F, 0x08),
})
#: The statusword bits a drive sets for each state (the emulated drive's, the tests').
STATUSWORD_OF: Final[Mapping[DriveState, int]] = MappingProxyType(
    {state: value for state, (_, value) in STATE_MASKS.items()})

#: The controlword that takes a drive one step from each state toward OPERATION_ENABLED.
ARM_STEPS: Final[Mapping[DriveState, Controlword]] = MappingProxyType({
    DriveState.SWITCH_ON_DISABLED: Controlword.SHUTDOWN,
    DriveState.READY_TO_SWITCH_ON: Controlword.SWITCH_ON,
    DriveState.SWITCHED_ON: Controlword.ENABLE_OPERATION,
})
#: ... and toward SWITCH_ON_DISABLED: quick stop first from OPERATION_ENABLED.
DISARM_STEPS: Final[Mapping[DriveState, Controlword]] = MappingProxyType({
    DriveState.OPERATION_ENABLED: Controlword.QUICK_STOP,
    DriveState.QUICK_STOP_ACTIVE: Controlword.DISABLE_VOLTAGE,
    DriveState.SWITCHED_ON: Controlword.DISABLE_VOLTAGE,
    DriveState.READY_TO_SWITCH_ON: Controlword.DISABLE_VOLTAGE,
})


def drive_state(statusword: int, *, node_id: int | None = None) -> DriveState:
    """The device state the statusword shows; a DecodeError for a pattern of none."""
    for state, (mask, value) in STATE_MASKS.items():
        if statusword & mask == value:
            return state
    who = f"drive {node_id}: " if node_id is not None else ""
    raise DecodeError(f"{who}statusword 0x{statusword:04x} shows no CiA 402 state"
                      " (bits 0-3, 5, 6 match no row of the state table)")


# --------------------------------------------------------------------------------------
# EMCY
# --------------------------------------------------------------------------------------

#: CiA 301 / 402 emergency error codes the message names (exact codes, then classes).
EMCY_CODES: Final[Mapping[int, str]] = MappingProxyType({
    0x0000: "error reset or no error",
    0x1000: "generic error",
    0x2310: "continuous over-current",
    0x2320: "short circuit at the outputs",
    0x3210: "DC link over-voltage",
    0x3220: "DC link under-voltage",
    0x4210: "excess temperature of the device",
    0x4310: "excess temperature of the drive",
    0x5113: "supply voltage too low",
    0x6100: "internal software error",
    0x7305: "incremental sensor 1 fault",
    0x8110: "CAN overrun (objects lost)",
    0x8120: "CAN in error passive mode",
    0x8130: "life guard or heartbeat error",
    0x8140: "recovered from bus off",
    0x8250: "RPDO timeout",
    0x8611: "following error",
    0xFF00: "device specific",
})
_EMCY_CLASSES: Final = {0x1: "generic", 0x2: "current", 0x3: "voltage", 0x4: "temperature",
                        0x5: "device hardware", 0x6: "device software",
                        0x7: "additional modules", 0x8: "monitoring", 0x9: "external",
                        0xF: "device specific"}

# EMCY: | 0-1 error code u16 | 2 error register u8 | 3-7 manufacturer specific |
_EMCY: Final = struct.Struct("<HB5s")


@dataclass(frozen=True, slots=True)
class Emcy:
    node_id: int
    code: int
    register: int
    manufacturer: bytes


def make_emcy(node_id: int, code: int, register: int = 0x01,
              manufacturer: bytes = bytes(5)) -> Frame:
    return EMCY_BASE + _node(node_id), _EMCY.pack(code, register, manufacturer)


def parse_emcy(can_id: int, data: bytes) -> Emcy:
    if len(data) != _EMCY.size:
        raise DecodeError(f"EMCY frame 0x{can_id:03x} has {len(data)} data bytes, expected 8")
    code, register, rest = _EMCY.unpack(data)
    return Emcy(can_id - EMCY_BASE, code, register, rest)


def describe_emcy(code: int) -> str:
    """``"0x3220 DC link under-voltage"``; a code not in the table by its class."""
    name = EMCY_CODES.get(code)
    if name is None:
        name = f"{_EMCY_CLASSES.get(code >> 12, 'unknown')} error (class 0x{code >> 12:x}xxx)"
    return f"0x{code:04x} {name}"


# --------------------------------------------------------------------------------------
# NMT, SYNC, SDO (expedited)
# --------------------------------------------------------------------------------------


def _node(node_id: int) -> int:
    if type(node_id) is not int or not NODE_ID_MIN <= node_id <= NODE_ID_MAX:
        raise EncodeError(f"CANopen node id = {node_id!r} out of range"
                          f" [{NODE_ID_MIN}, {NODE_ID_MAX}]")
    return node_id


def make_nmt(command: NmtCommand, node_id: int = 0) -> Frame:
    """An NMT command for ``node_id`` (0 = every node)."""
    if node_id != 0:
        _node(node_id)
    return NMT_ID, bytes((NmtCommand(command), node_id))


def make_sync() -> Frame:
    """The SYNC frame (no counter: 0x1019 is 0)."""
    return SYNC_ID, b""


# SDO expedited download: | 0 command specifier | 1-2 index u16 | 3 subindex u8 | 4-7 data |
_SDO: Final = struct.Struct("<BHB4s")
_DOWNLOAD_CS: Final = {1: 0x2F, 2: 0x2B, 3: 0x27, 4: 0x23}
SDO_DOWNLOAD_OK: Final = 0x60
SDO_ABORT: Final = 0x80
SDO_UPLOAD_REQUEST: Final = 0x40
#: An expedited upload response's command specifier bits (0x43, 0x47, 0x4B, 0x4F by size).
SDO_UPLOAD_EXPEDITED: Final = 0x42

#: CiA 301 SDO abort codes the messages name.
SDO_ABORTS: Final[Mapping[int, str]] = MappingProxyType({
    0x05040000: "SDO protocol timed out",
    0x05040001: "command specifier not valid or unknown",
    0x06010000: "unsupported access to an object",
    0x06010002: "attempt to write a read only object",
    0x06020000: "object does not exist in the object dictionary",
    0x06040041: "object cannot be mapped to the PDO",
    0x06040042: "the number and length of the objects would exceed the PDO length",
    0x06070010: "data type does not match, length of service parameter does not match",
    0x06090011: "sub-index does not exist",
    0x06090030: "invalid value for parameter",
    0x08000020: "data cannot be transferred or stored to the application",
    0x08000022: "data cannot be transferred because of the present device state",
})


def make_sdo_download(node_id: int, index: int, subindex: int, value: int, size: int) -> Frame:
    """An expedited SDO download (write) of ``value`` (``size`` bytes, little-endian)."""
    cs = _DOWNLOAD_CS.get(size)
    if cs is None:
        raise EncodeError(f"expedited SDO size = {size!r} out of range [1, 4] bytes")
    data = (value & ((1 << (8 * size)) - 1)).to_bytes(size, "little").ljust(4, b"\0")
    return SDO_RX_BASE + _node(node_id), _SDO.pack(cs, index, subindex, data)


def make_sdo_upload_request(node_id: int, index: int, subindex: int) -> Frame:
    return SDO_RX_BASE + _node(node_id), _SDO.pack(SDO_UPLOAD_REQUEST, index, subindex, bytes(4))


@dataclass(frozen=True, slots=True)
class SdoResponse:
    """A server's answer: ``abort_code`` 0 for a confirmed download."""

    node_id: int
    command: int
    index: int
    subindex: int
    abort_code: int
    data: bytes


def parse_sdo_response(can_id: int, data: bytes) -> SdoResponse:
    if len(data) != 8:
        raise DecodeError(f"SDO response frame 0x{can_id:03x} has {len(data)} data bytes,"
                          " expected 8")
    cs, index, sub, payload = _SDO.unpack(data)
    abort = int.from_bytes(payload, "little") if cs == SDO_ABORT else 0
    return SdoResponse(can_id - SDO_TX_BASE, cs, index, sub, abort, payload)


def describe_abort(code: int) -> str:
    return f"0x{code:08x} {SDO_ABORTS.get(code, 'unknown abort code')}"


# --------------------------------------------------------------------------------------
# PDO mappings
# --------------------------------------------------------------------------------------


class Mapping402(Enum):
    """Which objects the cycle's PDOs carry (the bus-load budget reads the same table)."""

    #: RPDO1 target torque; TPDO1 position + velocity on SYNC; TPDO2 statusword on change.
    LEAN = "lean"
    #: RPDO1 controlword + target torque; TPDO1 position + velocity; TPDO2 statusword +
    #: torque actual, both on SYNC.
    FULL = "full"


@dataclass(frozen=True, slots=True)
class PdoLayout:
    """One PDO: the objects it carries ``(index, bits)`` and its transmission type (1 =
    every SYNC, 255 = on change)."""

    objects: tuple[tuple[int, int], ...]
    transmission: int

    @property
    def data_bytes(self) -> int:
        return sum(bits for _, bits in self.objects) // 8


#: The PDOs of each mapping: (RPDO1, TPDO1, TPDO2).
LAYOUTS: Final[Mapping[Mapping402, tuple[PdoLayout, PdoLayout, PdoLayout]]] = MappingProxyType({
    Mapping402.LEAN: (
        PdoLayout(((TARGET_TORQUE, 16),), 1),
        PdoLayout(((POSITION_ACTUAL, 32), (VELOCITY_ACTUAL, 32)), 1),
        PdoLayout(((STATUSWORD, 16),), 255),
    ),
    Mapping402.FULL: (
        PdoLayout(((CONTROLWORD, 16), (TARGET_TORQUE, 16)), 1),
        PdoLayout(((POSITION_ACTUAL, 32), (VELOCITY_ACTUAL, 32)), 1),
        PdoLayout(((STATUSWORD, 16), (TORQUE_ACTUAL, 16)), 1),
    ),
})

_I16: Final = struct.Struct("<h")
_CW_TORQUE: Final = struct.Struct("<Hh")
_POS_VEL: Final = struct.Struct("<ii")
_SW: Final = struct.Struct("<H")
_SW_TORQUE: Final = struct.Struct("<Hh")


# --------------------------------------------------------------------------------------
# Config
# --------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class Cia402Config:
    """The CiA 402 keys of one leg (``[legs.cia402]``)."""

    node_ids: tuple[int, ...]
    axes: tuple[GearedAxis, ...]
    #: motor rated torque 0x6076 as the drive holds it, N m (the unit of target torque)
    rated_torque_nm: tuple[float, ...]
    #: encoder increments per motor turn (the unit of position actual 0x6064)
    encoder_counts_per_rev: tuple[int, ...]
    mapping: Mapping402 = Mapping402.LEAN
    #: the velocity actual 0x606C's unit, rpm per LSB (EPOS4: 1 rpm; 0.001 with its
    #: velocity factor set to milli-rpm)
    velocity_lsb_rpm: float = 1.0
    #: 0x6076's unit, N m per LSB (CiA 402: mN m)
    rated_torque_lsb_nm: float = 0.001
    heartbeat_ms: int = 100
    arm_timeout_s: float = 1.0

    @property
    def layouts(self) -> tuple[PdoLayout, PdoLayout, PdoLayout]:
        return LAYOUTS[self.mapping]

    def torque_lsb_nm(self, joint: int) -> float:
        """One LSB of target torque, joint side N m."""
        return self.axes[joint].gear_ratio * self.rated_torque_nm[joint] / 1000.0


def load_config(table: Table, joints: int) -> Cia402Config:
    """Read and check ``[legs.cia402]`` for a leg of ``joints`` joints."""
    node_ids = load_node_ids(table, joints, NODE_ID_MIN, NODE_ID_MAX)
    axes = load_axes(table, joints)
    rated = table.numbers("rated_torque_nm", joints, gt=0.0, le=1000.0, unit="N m",
                          what=f"{joints} motor rated torques (0x6076), N m")
    counts = table.get("encoder_counts_per_rev", hint="increments per motor turn")
    if (not isinstance(counts, list) or len(counts) != joints
            or any(isinstance(c, bool) or not isinstance(c, int) for c in counts)):
        raise table.error("encoder_counts_per_rev", f"must be a list of {joints} integers")
    for c in counts:
        if not 1 <= c <= 1 << 30:
            raise table.error("encoder_counts_per_rev",
                              f"{c} increments per turn out of range [1, {1 << 30}]")
    cfg = Cia402Config(
        node_ids=node_ids,
        axes=axes,
        rated_torque_nm=rated,
        encoder_counts_per_rev=tuple(counts),
        mapping=Mapping402(table.one_of("mapping", [m.value for m in Mapping402], "lean")),
        velocity_lsb_rpm=table.number("velocity_lsb_rpm", 1.0, gt=0.0, le=1000.0, unit="rpm"),
        rated_torque_lsb_nm=table.number("rated_torque_lsb_nm", 0.001, gt=0.0, le=1.0,
                                         unit="N m"),
        heartbeat_ms=table.integer("heartbeat_ms", 100, ge=1, le=65535),
        arm_timeout_s=table.number("arm_timeout_s", 1.0, gt=0.0, le=30.0, unit="s"),
    )
    table.done()
    return cfg


# --------------------------------------------------------------------------------------
# Set-up (canopen, before the cycle)
# --------------------------------------------------------------------------------------


def period_record(period_s: float) -> tuple[int, int]:
    """0x60C2: (value u8, index i8) with value * 10**index = period_s."""
    for index in (-3, -4, -5, -6):
        value = period_s * 10.0 ** -index
        if abs(value - round(value)) < 1e-6 and 1 <= round(value) <= 255:
            return round(value), index
    raise ConfigError(f"control period {period_s!r} s has no 0x60C2 interpolation period"
                      " (value 1..255 times 10^-3..10^-6 s)")


def configure(node: canopen.RemoteNode, config: Cia402Config, joint: int,
              period_s: float) -> None:
    """Set up drive ``joint`` of ``config`` through canopen: before the cycle, blocking.

    Order: NMT pre-operational; check 0x6076 against ``rated_torque_nm``; mode 10 (0x6060);
    interpolation period 0x60C2 = the control period; producer heartbeat 0x1017; the PDO
    mapping (RPDO1, TPDO1, TPDO2: disable, transmission type, entries, enable); NMT start,
    and a heartbeat that says OPERATIONAL. The drive stays in SWITCH_ON_DISABLED: the link's
    arming sequence enables it.

    Raises
    ------
    ConfigError
        The drive's rated torque differs from the config's, the period has no 0x60C2 form,
        or the drive is not OPERATIONAL after the start; canopen's ``SdoAbortedError``,
        ``SdoCommunicationError`` and ``NmtError`` (no heartbeat) pass.
    """
    require("canopen", "the CiA 402 set-up")
    node_id = config.node_ids[joint]
    node.nmt.state = "PRE-OPERATIONAL"
    raw = node.sdo[RATED_TORQUE].raw
    held = float(raw) * config.rated_torque_lsb_nm
    want = config.rated_torque_nm[joint]
    if not math.isclose(held, want, rel_tol=1e-3):
        raise ConfigError(f"drive {node_id}: motor rated torque 0x6076 = {raw} ="
                          f" {held:g} N m, config rated_torque_nm[{joint}] = {want:g} N m;"
                          " set the config to the drive's motor data")
    node.sdo[MODES_OF_OPERATION].raw = MODE_CST
    value, index = period_record(period_s)
    node.sdo[INTERPOLATION_PERIOD][1].raw = value
    node.sdo[INTERPOLATION_PERIOD][2].raw = index
    node.sdo[PRODUCER_HEARTBEAT].raw = config.heartbeat_ms
    rpdo1, tpdo1, tpdo2 = config.layouts
    node.rpdo.read(from_od=True)  # type: ignore[no-untyped-call]
    node.tpdo.read(from_od=True)  # type: ignore[no-untyped-call]
    for maps, number, layout in ((node.rpdo, 1, rpdo1), (node.tpdo, 1, tpdo1),
                                 (node.tpdo, 2, tpdo2)):
        pdo = maps[number]
        pdo.clear()
        for obj, _bits in layout.objects:
            pdo.add_variable(obj)
        pdo.trans_type = layout.transmission
        pdo.enabled = True
    for maps, number in ((node.rpdo, 1), (node.tpdo, 1), (node.tpdo, 2)):
        maps[number].save()
    node.nmt.state = "OPERATIONAL"
    # the next heartbeat (the one written above) tells whether the drive started
    state = node.nmt.wait_for_heartbeat(timeout=3 * config.heartbeat_ms / 1000.0 + 0.1)
    if state != "OPERATIONAL":
        raise ConfigError(f"drive {node_id}: NMT state {state} after the set-up's start,"
                          " expected OPERATIONAL (the drive refused the configuration?)")


# --------------------------------------------------------------------------------------
# The link
# --------------------------------------------------------------------------------------


class Cia402Link(DriveLink):
    """The CiA 402 drives of one leg (see :class:`drivers.drive.DriveLink`), set up by
    :func:`configure`.

    Arm: every drive is walked along :data:`ARM_STEPS` by expedited SDO writes of the
    controlword, one outstanding per drive, each sent when the statusword (TPDO2) shows the
    state it starts from; ARMED when all show OPERATION_ENABLED. A drive whose statusword the
    link has not heard (the set-up's TPDO2 went to canopen's connection) is asked for it
    first, by an expedited SDO read of 0x6041. Disarm and fault: target
    torque 0, then :data:`DISARM_STEPS` (quick stop, disable voltage) to SWITCH_ON_DISABLED.
    Clear: FAULT_RESET to the drives in FAULT. A statusword showing FAULT, an EMCY with a
    non-zero code (decoded into the message), an SDO abort, a heartbeat not OPERATIONAL or
    older than three periods, or a drive leaving OPERATION_ENABLED while armed is a fault.
    """

    protocol = "cia402"
    synchronous = True

    def __init__(self, config: Cia402Config, *, leg: str = "leg") -> None:
        super().__init__()
        self.config = config
        self.leg = leg
        n = len(config.node_ids)
        self._joint_of: dict[int, tuple[int, str]] = {}
        for j, node in enumerate(config.node_ids):
            for base, kind in ((TPDO1_BASE, "tpdo1"), (TPDO2_BASE, "tpdo2"), (EMCY_BASE, "emcy"),
                               (SDO_TX_BASE, "sdo"), (HEARTBEAT_BASE, "heartbeat")):
                self._joint_of[base + node] = (j, kind)
        self._samples: list[JointSample | None] = [None] * n
        self._fresh: list[bool] = [False] * n
        self._drive: list[DriveState | None] = [None] * n
        self._beat: list[tuple[int, NmtState] | None] = [None] * n
        self._busy: list[bool] = [False] * n  #: an SDO write is outstanding
        self._cw: list[int] = [int(Controlword.DISABLE_VOLTAGE)] * n
        #: the state each drive's last controlword step started from (one step per state)
        self._stepped: list[DriveState | None] = [None] * n
        self._counter = 0
        self._deadline_ns = 0
        self._outbox: list[Frame] = []
        self._counts_per_rad = [c / (2 * math.pi) for c in config.encoder_counts_per_rev]
        self._rad_s_per_lsb = [config.velocity_lsb_rpm * 2 * math.pi / 60.0] * n
        self._raw_per_nm = [1000.0 / r for r in config.rated_torque_nm]
        rpdo1 = config.layouts[0]
        self._full = len(rpdo1.objects) == 2

    @property
    def joints(self) -> int:
        return len(self.config.node_ids)

    def receive_ids(self) -> tuple[int, ...]:
        return tuple(sorted(self._joint_of))

    def drive_states(self) -> list[DriveState | None]:
        """The device state of each drive as its last statusword showed it."""
        return list(self._drive)

    def _name(self, j: int) -> str:
        return f"{self.leg} joint {j} (CiA 402 node {self.config.node_ids[j]})"

    # -- sequences --------------------------------------------------------------------

    def _start(self, state: LinkState, now_ns: int) -> list[Frame]:
        self.state = state
        self._deadline_ns = now_ns + round(self.config.arm_timeout_s * 1e9)
        self._stepped = [None] * self.joints
        return self.poll(now_ns)

    def arm(self, now_ns: int) -> list[Frame]:
        if self.state is not LinkState.DISARMED:
            return []
        return self._start(LinkState.ARMING, now_ns)

    def disarm(self, now_ns: int) -> list[Frame]:
        if self.state is LinkState.FAULT:
            return self._steps(DISARM_STEPS)
        return self._start(LinkState.DISARMING, now_ns)

    def clear(self, now_ns: int) -> list[Frame]:
        if self.state is not LinkState.FAULT:
            return []
        return self._start(LinkState.CLEARING, now_ns)

    def _write_cw(self, j: int, cw: Controlword) -> Frame:
        self._busy[j] = True
        self._cw[j] = int(cw)
        return make_sdo_download(self.config.node_ids[j], CONTROLWORD, 0, int(cw), 2)

    def _steps(self, table: Mapping[DriveState, Controlword]) -> list[Frame]:
        out = []
        for j, state in enumerate(self._drive):
            if self._busy[j]:
                continue
            if state is None:
                # no statusword heard since this link listens: TPDO2 comes on a change only,
                # and the set-up's (at NMT start) went to the set-up's own connection. Read it
                self._busy[j] = True
                out.append(make_sdo_upload_request(self.config.node_ids[j], STATUSWORD, 0))
                continue
            cw = table.get(state)
            if cw is not None and self._stepped[j] is not state:
                self._stepped[j] = state
                out.append(self._write_cw(j, cw))
        return out

    def _timeout(self, what: str, waiting: list[int]) -> None:
        states = ", ".join(f"{self._name(j)} in {getattr(self._drive[j], 'name', 'no state')}"
                           for j in waiting)
        self._fault(DriveFault(None, None, 0, f"{self.leg}: {what} timed out after"
                                              f" {self.config.arm_timeout_s:g} s: {states}"))

    def poll(self, now_ns: int) -> list[Frame]:
        out, self._outbox = self._outbox, []
        state = self.state
        sequence = _SEQUENCES.get(state)
        if sequence is not None:
            done, steps, what = sequence
            waiting = [j for j, s in enumerate(self._drive) if s not in done]
            if not waiting:
                self.state = LinkState.ARMED if state is LinkState.ARMING else \
                    LinkState.DISARMED
            elif now_ns > self._deadline_ns:
                self._timeout(what, waiting)
            else:
                out += self._steps(steps)
        elif state is LinkState.FAULT:
            out += self._steps(DISARM_STEPS)
        if self.state is not LinkState.DISARMED:
            self._check_heartbeats(now_ns)
        return out

    def _check_heartbeats(self, now_ns: int) -> None:
        limit_ns = 3 * self.config.heartbeat_ms * 1_000_000
        for j, beat in enumerate(self._beat):
            if beat is not None and now_ns - beat[0] > limit_ns \
                    and self.state is not LinkState.FAULT:
                self._lost(j, f"heartbeat {(now_ns - beat[0]) / 1e6:.1f} ms old, limit"
                              f" {limit_ns / 1e6:g} ms (drive powered? wired?)")

    def _lost(self, j: int, why: str, code: int = 0) -> None:
        self._stepped = [None] * self.joints
        self._fault(DriveFault(j, self.config.node_ids[j], code, f"{self._name(j)}: {why}"))

    # -- the cycle --------------------------------------------------------------------

    def begin_cycle(self, counter: int, now_ns: int) -> list[Frame]:
        self._counter = counter
        self._fresh = [False] * self.joints
        return [make_sync()]

    def receive(self, can_id: int, data: bytes, stamp_ns: int) -> None:
        entry = self._joint_of.get(can_id)
        if entry is not None:
            j, kind = entry
            getattr(self, f"_rx_{kind}")(j, can_id, data, stamp_ns)

    def _size(self, what: str, j: int, can_id: int, data: bytes, size: int) -> None:
        if len(data) != size:
            raise DecodeError(f"{what} frame 0x{can_id:03x} of drive {self.config.node_ids[j]}"
                              f" has {len(data)} data bytes, expected {size}")

    def _rx_tpdo1(self, j: int, can_id: int, data: bytes, stamp_ns: int) -> None:
        self._size("TPDO1", j, can_id, data, _POS_VEL.size)
        counts, vel = _POS_VEL.unpack(data)
        axis = self.config.axes[j]
        self._samples[j] = JointSample(
            j, axis.sign * counts / self._counts_per_rad[j] / axis.gear_ratio,
            axis.sign * vel * self._rad_s_per_lsb[j] / axis.gear_ratio, stamp_ns,
            self._counter)
        self._fresh[j] = True

    def _rx_tpdo2(self, j: int, can_id: int, data: bytes, stamp_ns: int) -> None:
        self._size("TPDO2", j, can_id, data, _SW_TORQUE.size if self._full else _SW.size)
        self._statusword(j, _SW.unpack_from(data)[0])

    def _rx_emcy(self, j: int, can_id: int, data: bytes, stamp_ns: int) -> None:
        emcy = parse_emcy(can_id, data)
        if emcy.code and self.state is not LinkState.FAULT:
            self._lost(j, f"EMCY {describe_emcy(emcy.code)}, error register"
                          f" 0x{emcy.register:02x}", emcy.code)

    def _rx_sdo(self, j: int, can_id: int, data: bytes, stamp_ns: int) -> None:
        reply = parse_sdo_response(can_id, data)
        self._busy[j] = False
        if reply.command == SDO_ABORT:
            self._lost(j, f"SDO transfer of 0x{reply.index:04x}.{reply.subindex} aborted:"
                          f" {describe_abort(reply.abort_code)}", reply.abort_code)
        elif reply.command & SDO_UPLOAD_EXPEDITED == SDO_UPLOAD_EXPEDITED and \
                reply.index == STATUSWORD:  # the statusword read by _steps
            self._statusword(j, _SW.unpack_from(reply.data)[0])

    def _rx_heartbeat(self, j: int, can_id: int, data: bytes, stamp_ns: int) -> None:
        self._size("heartbeat", j, can_id, data, 1)
        try:
            nmt = NmtState(data[0])
        except ValueError:
            raise DecodeError(f"heartbeat frame 0x{can_id:03x} of drive"
                              f" {self.config.node_ids[j]}: unknown NMT state 0x{data[0]:02x}"
                              ) from None
        self._beat[j] = (stamp_ns, nmt)
        if nmt is not NmtState.OPERATIONAL and self.state in (LinkState.ARMED,
                                                               LinkState.ARMING):
            self._lost(j, f"NMT state {nmt.name} while {self.state.name.lower()}"
                          " (drive reset?)")

    def _statusword(self, j: int, statusword: int) -> None:
        state = drive_state(statusword, node_id=self.config.node_ids[j])
        before, self._drive[j] = self._drive[j], state
        if self.state is LinkState.FAULT or state is before:
            return
        if state in (DriveState.FAULT, DriveState.FAULT_REACTION_ACTIVE):
            if self.state is not LinkState.CLEARING:
                self._lost(j, f"statusword 0x{statusword:04x}: {state.name}")
        elif self.state is LinkState.ARMED and state is not DriveState.OPERATION_ENABLED:
            self._lost(j, f"left OPERATION_ENABLED for {state.name} while armed"
                          f" (statusword 0x{statusword:04x})")

    def complete(self, counter: int) -> bool:
        return counter == self._counter and all(self._fresh)

    def samples(self) -> list[JointSample | None]:
        return list(self._samples)

    def command(self, counter: int, tau_nm: Sequence[float], now_ns: int) -> list[Frame]:
        if len(tau_nm) != self.joints:
            raise EncodeError(f"{self.leg}: {len(tau_nm)} torques for {self.joints} joints")
        armed = self.state is LinkState.ARMED
        out = []
        for j, node in enumerate(self.config.node_ids):
            raw = 0
            if armed:
                tau = self.config.axes[j].motor_nm(tau_nm[j]) * self._raw_per_nm[j]
                try:
                    raw = round(tau)
                except (ValueError, OverflowError, TypeError) as err:
                    raise EncodeError(f"{self._name(j)}: torque = {tau_nm[j]!r} N m is not a"
                                      " finite number") from err
                if not -0x8000 <= raw <= 0x7FFF:
                    lsb = self.config.torque_lsb_nm(j)
                    raise EncodeError(
                        f"{self._name(j)}: torque = {tau_nm[j]!r} N m out of range"
                        f" [{-0x8000 * lsb:.6g}, {0x7FFF * lsb:.6g}] N m (int16 target"
                        " torque in per mille of the rated torque)")
            if self._full:
                out.append((RPDO1_BASE + node, _CW_TORQUE.pack(self._cw[j], raw)))
            else:
                out.append((RPDO1_BASE + node, _I16.pack(raw)))
        return out


#: The sequences of :meth:`Cia402Link.poll`: the states that end each, its steps, its name.
_SEQUENCES: Final[Mapping[LinkState, tuple[frozenset[DriveState],
                                           Mapping[DriveState, Controlword], str]]] = {
    LinkState.ARMING: (frozenset({DriveState.OPERATION_ENABLED}), ARM_STEPS,
                       "arming (OPERATION_ENABLED)"),
    LinkState.DISARMING: (frozenset({DriveState.SWITCH_ON_DISABLED, DriveState.FAULT}),
                          DISARM_STEPS, "disarming (SWITCH_ON_DISABLED)"),
    LinkState.CLEARING: (frozenset({DriveState.SWITCH_ON_DISABLED}),
                         MappingProxyType({DriveState.FAULT: Controlword.FAULT_RESET}),
                         "clearing the faults"),
}


_NMT_NAMES: Final = {0x01: "start", 0x02: "stop", 0x80: "pre-operational", 0x81: "reset node",
                     0x82: "reset communication"}
_OBJECT_NAMES: Final = {CONTROLWORD: "controlword", STATUSWORD: "statusword",
                        MODES_OF_OPERATION: "modes of operation", TARGET_TORQUE: "target torque",
                        RATED_TORQUE: "motor rated torque", INTERPOLATION_PERIOD:
                        "interpolation period", PRODUCER_HEARTBEAT: "producer heartbeat",
                        0x1400: "RPDO1 comm", 0x1600: "RPDO1 mapping", 0x1800: "TPDO1 comm",
                        0x1801: "TPDO2 comm", 0x1A00: "TPDO1 mapping", 0x1A01: "TPDO2 mapping"}


def describe_frame(can_id: int, data: bytes, mapping: Mapping402 = Mapping402.LEAN) -> str:
    """One frame of a CiA 402 bus in words, for transcripts and ``monitor`` (never raises)."""
    try:
        return _describe(can_id, data, mapping)
    except (DecodeError, struct.error, ValueError, IndexError) as err:
        return f"malformed ({len(data)} data bytes): {err}"


def _describe(can_id: int, data: bytes, mapping: Mapping402) -> str:  # noqa: PLR0911, PLR0912 - one frame type after another
    base, node = can_id & 0x780, can_id & 0x7F
    if can_id == NMT_ID:
        return f"NMT {_NMT_NAMES.get(data[0], hex(data[0]))} node {data[1] or 'all'}"
    if can_id == SYNC_ID:
        return "SYNC"
    full = mapping is Mapping402.FULL
    if base == EMCY_BASE:
        return f"EMCY node {node}: {describe_emcy(parse_emcy(can_id, data).code)}"
    if base == TPDO1_BASE:
        counts, vel = _POS_VEL.unpack(data)
        return f"TPDO1 node {node}: position actual {counts} inc, velocity actual {vel}"
    if base == TPDO2_BASE:
        word = _SW.unpack_from(data)[0]
        text = f"TPDO2 node {node}: statusword 0x{word:04x} {drive_state(word).name}"
        return text + (f", torque actual {_SW_TORQUE.unpack(data)[1]}" if full else "")
    if base == RPDO1_BASE:
        if full:
            cw, raw = _CW_TORQUE.unpack(data)
            return f"RPDO1 node {node}: controlword 0x{cw:04x}, target torque {raw} permille"
        return f"RPDO1 node {node}: target torque {_I16.unpack(data)[0]} permille"
    if base in (SDO_RX_BASE, SDO_TX_BASE):
        cs, index, sub, payload = _SDO.unpack(data)
        what = f"0x{index:04x}.{sub} {_OBJECT_NAMES.get(index, '')}".rstrip()
        if base == SDO_RX_BASE:
            size = {v: k for k, v in _DOWNLOAD_CS.items()}.get(cs)
            if size is None:
                return f"SDO request node {node}: read {what}"
            return (f"SDO request node {node}: write {what} ="
                    f" 0x{int.from_bytes(payload[:size], 'little'):0{2 * size}x}")
        if cs == SDO_ABORT:
            return f"SDO response node {node}: {what} aborted" \
                   f" {describe_abort(int.from_bytes(payload, 'little'))}"
        if cs == SDO_DOWNLOAD_OK:
            return f"SDO response node {node}: {what} written"
        size = {0x4F: 1, 0x4B: 2, 0x47: 3, 0x43: 4}.get(cs, 4)
        return (f"SDO response node {node}: {what} ="
                f" 0x{int.from_bytes(payload[:size], 'little'):0{2 * size}x}")
    if base == HEARTBEAT_BASE:
        return f"heartbeat node {node}: {NmtState(data[0]).name}"
    return "not a CiA 402 frame"


def objects_of(layout: PdoLayout) -> list[str]:
    """``["0x6064", "0x606c"]``: the objects of a PDO, for messages and docs."""
    return [f"0x{index:04x}" for index, _ in layout.objects]


def layout_table() -> dict[str, Any]:
    """Each mapping's PDOs as plain data (index, bits, transmission), for tools."""
    return {m.value: [{"objects": [(f"0x{i:04x}", b) for i, b in lay.objects],
                       "transmission": lay.transmission} for lay in LAYOUTS[m]]
            for m in Mapping402}
