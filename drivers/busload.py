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
    """Loads of every bus of a robot config, one entry per distinct channel."""
    return robot_bus_loads(
        ((leg.channel, len(leg.joints)) for leg in config.legs),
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

    Raises
    ------
    ConfigError
        Naming each bus over the limit with its load, bits and wire time per cycle.
    """
    loads = config_bus_loads(config)
    check_loads(loads, config.bus.load_limit_percent if limit_percent is None else limit_percent)
    return loads
