"""CAN bus load of the joint-board protocol: wire time per control cycle.

Frame lengths follow the Linux kernel's ``include/linux/can/length.h`` (``can_frame_bits``):
the header (SOF, id, RTR, IDE, r0/FDF, DLC: 19 bits for an 11-bit id, 39 for a 29-bit
one), the data and the 16-bit CRC field (CRC and its delimiter) are subject to bit stuffing,
counted at its worst case (one stuff bit after every four bits: ``n + (n - 1) // 4``); the
ACK slot, ACK delimiter and end of frame (9 bits) and the 3-bit intermission are not.
A classic frame with an 11-bit id and 8 data bytes is therefore 111 bits nominal and 135
bits worst case, 111-135 us on the wire at 1 Mbit/s.

What one bus carries per cycle (:func:`bus_load`), all at worst-case stuffing:

* 1 SYNC (2 bytes), one STATE (8 bytes) per board, one TORQUE (8 bytes) per leg on the bus;
* HEARTBEAT frames (4 bytes) of every board, amortised: ``period_s / heartbeat_period_s``
  of a frame per board per cycle.

Not counted: COMMAND and EMCY frames (sporadic, outside steady state), error frames and
retransmissions, and the blocking of the cycle by a heartbeat frame already on the wire.
The limit (``[bus] load_limit_percent``, default 80 %) leaves room for them.

The drive protocols (:mod:`drivers.cia402`, :mod:`drivers.odrive`) count their frames from
their mapping instead (:func:`cia402_traffic`, :func:`odrive_traffic`, :func:`link_traffic`),
with the same frame lengths and the same worst-case rule (:func:`check_drive_loads`), and
report the nominal figure beside it. Three drives at 1 kHz on 1 Mbit/s:

===============================================  ===============  ==============
traffic                                          nominal bits/ms  worst case
===============================================  ===============  ==============
CiA 402 lean: RPDO torque, TPDO1 pos + vel        569 (56.9 %)     685 (68.5 %)
CiA 402 full: + controlword, TPDO2 sw + torque    854 (85.4 %)     1030 (103 %)
ODrive: 8-byte Set_Input_Torque + estimates       666 (66.6 %)     810 (81.0 %)
ODrive: the same + Get_Torques                    999 (99.9 %)     1215 (121.5 %)
ODrive: 4-byte Set_Input_Torque (the default)     570 (57.0 %)     690 (69.0 %)
===============================================  ===============  ==============

The lean mapping's statusword TPDO goes on change only, and is not counted.
Heartbeats at 100 ms add 1.65 (CiA 402, 1 byte) and 3.33 (ODrive, 8 bytes) nominal bits per
cycle. Under the worst-case rule the 8-byte Set_Input_Torque of ODrive's own DBC is over
the default 80 % limit (814 bits with heartbeats): the link sends the 4-byte form.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import Final, Protocol

from tdarc_hil.base.errors import ConfigError

# include/linux/can/length.h
CAN_FRAME_HEADER_SFF_BITS: Final = 19
CAN_FRAME_HEADER_EFF_BITS: Final = 39
CAN_FRAME_CRC_FIELD_BITS: Final = 16
CAN_FRAME_FOOTER_BITS: Final = 9
CAN_INTERMISSION_BITS: Final = 3
CAN_MAX_DLEN: Final = 8

#: Payload lengths of the protocol's frames (bytes), see :mod:`drivers.protocol`.
SYNC_BYTES: Final = 2
STATE_BYTES: Final = 8
TORQUE_BYTES: Final = 8
HEARTBEAT_BYTES: Final = 4

#: The daemon refuses a config over this load unless the config sets another limit.
DEFAULT_LIMIT_PERCENT: Final = 80.0


def can_bitstuffing_len(destuffed_bits: int) -> int:
    """Worst-case length of a stuffed bit field: a stuff bit after every four bits."""
    return destuffed_bits + (destuffed_bits - 1) // 4


def can_frame_bits(
    data_len: int, *, extended: bool = False, bitstuffing: bool = True, intermission: bool = True
) -> int:
    """Bits on the wire of a classic CAN data frame (the kernel's ``can_frame_bits``).

    >>> can_frame_bits(8, bitstuffing=False), can_frame_bits(8)
    (111, 135)
    """
    if not 0 <= data_len <= CAN_MAX_DLEN:
        raise ValueError(f"classic CAN data length {data_len} out of range [0, 8]")
    header = CAN_FRAME_HEADER_EFF_BITS if extended else CAN_FRAME_HEADER_SFF_BITS
    stuffed = header + 8 * data_len + CAN_FRAME_CRC_FIELD_BITS
    if bitstuffing:
        stuffed = can_bitstuffing_len(stuffed)
    return stuffed + CAN_FRAME_FOOTER_BITS + (CAN_INTERMISSION_BITS if intermission else 0)


@dataclass(frozen=True, slots=True)
class BusLoad:
    """Worst-case wire use of one bus per control cycle.

    Attributes
    ----------
    channel, bitrate:
        The bus and its bit rate in bit/s.
    period_s:
        Control period.
    boards, legs:
        STATE frames (boards) and TORQUE frames (legs) per cycle.
    frames_per_cycle:
        Frames per cycle, heartbeats amortised (so not an integer in general).
    bits_per_cycle:
        Worst-case stuffed bits per cycle, heartbeats amortised.
    load_percent:
        ``bits_per_cycle / (bitrate * period_s)`` in percent.
    """

    channel: str
    bitrate: int
    period_s: float
    boards: int
    legs: int
    frames_per_cycle: float
    bits_per_cycle: float
    load_percent: float

    @property
    def wire_time_s(self) -> float:
        """Worst-case wire time per cycle."""
        return self.bits_per_cycle / self.bitrate


def bus_load(
    channel: str,
    *,
    boards: int,
    legs: int = 1,
    bitrate: int,
    period_s: float,
    heartbeat_period_s: float | None = None,
) -> BusLoad:
    """Worst-case load of one bus carrying ``boards`` joint boards of ``legs`` legs."""
    if bitrate <= 0 or period_s <= 0:
        raise ConfigError(
            f"bus {channel}: bitrate {bitrate} bit/s and period {period_s} s must be positive"
        )
    if heartbeat_period_s is not None and heartbeat_period_s <= 0:
        raise ConfigError(f"bus {channel}: heartbeat period {heartbeat_period_s} s must be > 0")
    heartbeats = boards * period_s / heartbeat_period_s if heartbeat_period_s else 0.0
    frames = 1 + boards + legs + heartbeats
    bits = (
        can_frame_bits(SYNC_BYTES)
        + boards * can_frame_bits(STATE_BYTES)
        + legs * can_frame_bits(TORQUE_BYTES)
        + heartbeats * can_frame_bits(HEARTBEAT_BYTES)
    )
    return BusLoad(
        channel=channel,
        bitrate=bitrate,
        period_s=period_s,
        boards=boards,
        legs=legs,
        frames_per_cycle=frames,
        bits_per_cycle=bits,
        load_percent=100.0 * bits / (bitrate * period_s),
    )


def robot_bus_loads(
    legs: Iterable[tuple[str, int]],
    *,
    bitrate: int,
    period_s: float,
    heartbeat_period_s: float | None = None,
) -> list[BusLoad]:
    """Loads of every bus of a robot, from ``(channel, joints)`` per leg.

    Legs that share a channel share a bus (one TORQUE frame each), in first-seen order.
    """
    per_bus: dict[str, list[int]] = {}
    for channel, joints in legs:
        per_bus.setdefault(channel, []).append(joints)
    return [
        bus_load(channel, boards=sum(joints), legs=len(joints), bitrate=bitrate,
                 period_s=period_s, heartbeat_period_s=heartbeat_period_s)
        for channel, joints in per_bus.items()
    ]


class _Leg(Protocol):
    @property
    def channel(self) -> str: ...
    @property
    def joints(self) -> Sequence[object]: ...


class _Bus(Protocol):
    @property
    def bitrate(self) -> int: ...
    @property
    def load_limit_percent(self) -> float: ...


class _Boards(Protocol):
    @property
    def heartbeat_period_s(self) -> float: ...


class RobotLike(Protocol):
    """What the bus-load budget reads of a robot config (a
    ``tdarc_hil.model.config.RobotConfig``)."""

    @property
    def period_s(self) -> float: ...
    @property
    def bus(self) -> _Bus: ...
    @property
    def boards(self) -> _Boards: ...
    @property
    def legs(self) -> Sequence[_Leg]: ...


def config_bus_loads(config: RobotLike) -> list[BusLoad]:
    """Loads of every bus of the project's own protocol in a robot config, one entry per
    distinct channel (the buses of other drives: :func:`config_drive_loads`)."""
    return robot_bus_loads(
        ((leg.channel, len(leg.joints)) for leg in config.legs
         if getattr(leg, "drive", None) is None),
        bitrate=config.bus.bitrate,
        period_s=config.period_s,
        heartbeat_period_s=config.boards.heartbeat_period_s,
    )


def check_loads(loads: Sequence[BusLoad], limit_percent: float = DEFAULT_LIMIT_PERCENT) -> None:
    """Raise ConfigError naming every bus whose worst-case load exceeds ``limit_percent``."""
    over = [load for load in loads if load.load_percent > limit_percent]
    if over:
        details = "; ".join(
            f"bus {load.channel}: {load.load_percent:.1f} % > limit {limit_percent:g} %"
            f" ({load.bits_per_cycle:.0f} bits = {load.wire_time_s * 1e6:.0f} us of"
            f" {load.period_s * 1e6:.0f} us per cycle at {load.bitrate} bit/s,"
            f" {load.boards} boards, {load.legs} torque frame(s))"
            for load in over
        )
        raise ConfigError(
            f"CAN bus load over the limit: {details}; use fewer boards per bus, a longer"
            " period or a higher bitrate"
        )


def check_bus_load(config: RobotLike, limit_percent: float | None = None) -> list[BusLoad]:
    """Refuse a robot config whose worst-case load on any bus exceeds its limit.

    The daemon calls this before opening anything. ``limit_percent`` defaults to the
    config's ``[bus] load_limit_percent``. Returns the loads when they are within it.

    The buses of other drives are held to the same limit (:func:`config_drive_loads`,
    :func:`check_drive_loads`); the loads returned are the project's own buses'.

    Raises
    ------
    ConfigError
        Naming each bus over the limit with its load, bits and wire time per cycle.
    """
    limit = config.bus.load_limit_percent if limit_percent is None else limit_percent
    loads = config_bus_loads(config)
    check_loads(loads, limit)
    check_drive_loads(config_drive_loads(config), limit)
    return loads


# --------------------------------------------------------------------------------------
# The drive protocols (CiA 402, ODrive CANSimple): the budget from the mapping
# --------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class Traffic:
    """One kind of frame on a bus: ``data_bytes`` long, ``per_cycle`` of them per cycle
    (fractional where a frame comes at a lower rate than the cycle's)."""

    name: str
    data_bytes: int
    per_cycle: float


@dataclass(frozen=True, slots=True)
class DriveBusLoad:
    """Wire use of one bus of drives per control cycle, worst case (the budget) and nominal.

    Attributes
    ----------
    protocol, channel, bitrate, period_s:
        What runs where.
    traffic:
        The frames counted.
    bits_per_cycle, load_percent:
        At worst-case bit stuffing: what :func:`check_drive_loads` holds to the limit.
    nominal_bits_per_cycle, nominal_percent:
        Without stuffing (the figure data sheets quote).
    """

    protocol: str
    channel: str
    bitrate: int
    period_s: float
    traffic: tuple[Traffic, ...]
    frames_per_cycle: float
    bits_per_cycle: float
    nominal_bits_per_cycle: float
    load_percent: float
    nominal_percent: float

    @property
    def wire_time_s(self) -> float:
        return self.bits_per_cycle / self.bitrate


def drive_bus_load(protocol: str, channel: str, traffic: Sequence[Traffic], *, bitrate: int,
                   period_s: float) -> DriveBusLoad:
    """The load of ``traffic`` on one bus."""
    if bitrate <= 0 or period_s <= 0:
        raise ConfigError(
            f"bus {channel}: bitrate {bitrate} bit/s and period {period_s} s must be positive")
    worst = sum(t.per_cycle * can_frame_bits(t.data_bytes) for t in traffic)
    nominal = sum(t.per_cycle * can_frame_bits(t.data_bytes, bitstuffing=False)
                  for t in traffic)
    per_cycle_bits = bitrate * period_s
    return DriveBusLoad(protocol, channel, bitrate, period_s, tuple(traffic),
                        sum(t.per_cycle for t in traffic), worst, nominal,
                        100.0 * worst / per_cycle_bits, 100.0 * nominal / per_cycle_bits)


def cia402_traffic(mapping: object, drives: int, *, period_s: float,
                   heartbeat_ms: int | None = None) -> list[Traffic]:
    """A bus of ``drives`` CiA 402 drives in ``mapping`` (a :class:`drivers.cia402.Mapping402`):
    one SYNC (no data), each drive's RPDO1, and its SYNC-driven TPDOs; a TPDO sent on change
    (the lean mapping's statusword) and the SDO of arming are outside steady state and not
    counted; heartbeats (1 byte) amortised when ``heartbeat_ms`` is given."""
    from drivers import cia402

    rpdo1, tpdo1, tpdo2 = cia402.LAYOUTS[cia402.Mapping402(mapping)]
    out = [Traffic("SYNC", 0, 1.0), Traffic("RPDO1", rpdo1.data_bytes, float(drives))]
    out += [Traffic(name, pdo.data_bytes, float(drives)) for name, pdo in
            (("TPDO1", tpdo1), ("TPDO2", tpdo2)) if 1 <= pdo.transmission <= 240]
    if heartbeat_ms:
        out.append(Traffic("heartbeat", 1, drives * period_s * 1000.0 / heartbeat_ms))
    return out


def odrive_traffic(axes: int, *, period_s: float, torque_bytes: int = 4,
                   encoder_rate_ms: int = 1, heartbeat_rate_ms: int | None = None,
                   torques_feedback: bool = False) -> list[Traffic]:
    """A bus of ``axes`` ODrive axes: a Set_Input_Torque per axis per cycle, the estimates
    (and Get_Torques, if on) at ``encoder_rate_ms``, heartbeats (8 bytes) amortised when
    ``heartbeat_rate_ms`` is given. No SYNC."""
    rate = period_s * 1000.0 / encoder_rate_ms
    out = [Traffic("Set_Input_Torque", torque_bytes, float(axes)),
           Traffic("Get_Encoder_Estimates", 8, axes * rate)]
    if torques_feedback:
        out.append(Traffic("Get_Torques", 8, axes * rate))
    if heartbeat_rate_ms:
        out.append(Traffic("Heartbeat", 8, axes * period_s * 1000.0 / heartbeat_rate_ms))
    return out


def link_traffic(config: object, period_s: float) -> tuple[str, list[Traffic]]:
    """``(protocol, traffic)`` of one leg's drive config (a
    :class:`drivers.cia402.Cia402Config` or :class:`drivers.odrive.OdriveConfig`)."""
    from drivers import cia402, odrive

    if isinstance(config, cia402.Cia402Config):
        return "cia402", cia402_traffic(config.mapping, len(config.node_ids),
                                        period_s=period_s, heartbeat_ms=config.heartbeat_ms)
    if isinstance(config, odrive.OdriveConfig):
        return "odrive", odrive_traffic(
            len(config.node_ids), period_s=period_s, torque_bytes=config.torque_bytes,
            encoder_rate_ms=config.encoder_rate_ms, heartbeat_rate_ms=config.heartbeat_rate_ms,
            torques_feedback=config.torques_feedback)
    raise ConfigError(f"no bus-load budget for a {type(config).__name__}")


def config_drive_loads(config: RobotLike) -> list[DriveBusLoad]:
    """Loads of the buses of other drives (CiA 402, ODrive) in a robot config: one per leg
    whose ``drive`` is a protocol config, from its mapping and rates."""
    loads = []
    for leg in config.legs:
        drive = getattr(leg, "drive", None)
        if drive is not None:
            protocol, traffic = link_traffic(drive, config.period_s)
            loads.append(drive_bus_load(protocol, leg.channel, traffic,
                                        bitrate=config.bus.bitrate, period_s=config.period_s))
    return loads


def check_drive_loads(loads: Sequence[DriveBusLoad],
                      limit_percent: float = DEFAULT_LIMIT_PERCENT) -> None:
    """Raise ConfigError naming every bus of drives over ``limit_percent`` (worst case)."""
    over = [load for load in loads if load.load_percent > limit_percent]
    if over:
        details = "; ".join(
            f"bus {load.channel} ({load.protocol}): {load.load_percent:.1f} % > limit"
            f" {limit_percent:g} % ({load.bits_per_cycle:.0f} bits worst case,"
            f" {load.nominal_bits_per_cycle:.0f} nominal, of"
            f" {load.bitrate * load.period_s:.0f} per cycle: "
            + ", ".join(f"{t.per_cycle:g} x {t.name} ({t.data_bytes} B)" for t in load.traffic)
            + ")"
            for load in over
        )
        raise ConfigError(f"CAN bus load over the limit: {details}; map fewer objects, use"
                          " fewer drives per bus, a longer period or a higher bitrate")
