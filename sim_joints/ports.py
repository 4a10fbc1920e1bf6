"""The emulator's ports: one bus per channel of the robot's legs and the boards on it.

A port is one leg bus as the boards see it; :func:`open_ports` opens them (or wraps the buses
a caller gives) in the legs' order, and :class:`FrameWait` takes the next frame of any of
them, bus by bus in turn, through :func:`drivers.bus.wait_any`.
"""

from __future__ import annotations

import time
from collections import Counter
from collections.abc import Callable, Sequence

from drivers.bus import CanBus, CanFilter, board_filters, open_bus, wait_any
from sim_joints.boards import BoardCore, JointBoard
from sim_joints.drive_boards import RawDrive, drive_filters
from tdarc_hil.base.errors import ConfigError
from tdarc_hil.model.config import RobotConfig

__all__ = ["BusFactory", "FrameWait", "Port", "Received", "leg_slots", "open_ports"]

#: Opens the bus of one channel: ``factory(interface, channel, filters)``.
BusFactory = Callable[[str, str, Sequence[CanFilter]], CanBus]


class Port:
    """One bus and the boards on it (:meth:`add`)."""

    __slots__ = ("boards", "bus", "channel", "cores", "drives", "index", "owned", "protocol",
                 "sync")

    def __init__(self, index: int, channel: str, bus: CanBus, owned: bool) -> None:
        self.index = index
        self.channel = channel
        self.bus = bus
        self.owned = owned
        self.boards: list[JointBoard] = []
        self.cores: list[BoardCore] = []  # their states, which the per-period passes run
        self.sync: int | None = None  # lock-step: counter of the SYNC this bus waits at
        #: the board protocol on this bus (:data:`drivers.links.PROTOCOLS`), and the drives
        #: that take raw frames where it is not the project's own (``"tdarc"``)
        self.protocol = "tdarc"
        self.drives: list[RawDrive] = []


    def add(self, board: JointBoard) -> None:
        """Put ``board`` on this bus."""
        self.boards.append(board)
        self.cores.append(board.core)


#: A frame taken from a port: (port, data, id, stamp).
Received = tuple[Port, bytes, int, int]


def _default_factory(interface: str, channel: str, filters: Sequence[CanFilter]) -> CanBus:
    return open_bus(interface, channel, filters=filters)


def leg_slots(robot: RobotConfig) -> tuple[list[str], list[tuple[int, int]]]:
    """The channels in the legs' order, and per leg its (port index, slot on its bus).

    A leg's slot is its index among the legs of its bus.
    """
    channels: list[str] = []
    slots: list[tuple[int, int]] = []  # per leg: (port index, leg slot)
    per_channel: Counter[str] = Counter()
    for leg in robot.legs:
        if leg.channel not in channels:
            channels.append(leg.channel)
        slots.append((channels.index(leg.channel), per_channel[leg.channel]))
        per_channel[leg.channel] += 1
    return channels, slots


def open_ports(
    robot: RobotConfig,
    channels: Sequence[str],
    slots: Sequence[tuple[int, int]],
    buses: Sequence[CanBus] | BusFactory | None,
) -> list[Port]:
    """One port per channel: the buses given (not owned), or opened by the factory (owned).

    None opens :func:`drivers.bus.open_bus` on ``robot.bus.interface`` with
    :func:`drivers.bus.board_filters`. Nothing stays open when a bus fails to open.
    """
    ports: list[Port] = []
    if buses is not None and not callable(buses):
        given = list(buses)
        if len(given) != len(channels):
            raise ConfigError(
                f"the emulator needs {len(channels)} bus(es), one per channel"
                f" ({', '.join(channels)}); got {len(given)}"
            )
        for i, (channel, bus) in enumerate(zip(channels, given, strict=True)):
            ports.append(Port(i, channel, bus, owned=False))
        return ports
    factory = _default_factory if buses is None else buses
    try:
        for i, channel in enumerate(channels):
            slots_here = [slot for port, slot in slots if port == i]
            interface = str(robot.bus.interface.value)
            drive = next((leg.drive for leg in robot.legs if leg.channel == channel), None)
            filters = board_filters(slots_here) if drive is None else drive_filters(drive)
            bus = factory(interface, channel, filters)
            ports.append(Port(i, channel, bus, owned=True))
    except BaseException:
        for port in ports:
            port.bus.close()
        raise
    return ports


class FrameWait:
    """The next frame of any of a set of ports, the ports taken in turn."""

    __slots__ = ("_rr",)

    def __init__(self) -> None:
        self._rr = 0

    def next_frame(self, ports: Sequence[Port], timeout_s: float) -> Received | None:
        """The next frame of any of ``ports``: (port, data, id, stamp), or None on timeout."""
        if len(ports) == 1:
            port = ports[0]
            rx = port.bus.recv(timeout_s)
            return None if rx is None else (port, rx.data, rx.can_id, rx.stamp_ns)
        got = self.poll(ports)
        if got is not None or timeout_s <= 0.0:
            return got
        buses = [port.bus for port in ports]
        deadline = time.monotonic() + timeout_s
        while wait_any(buses, timeout_s):
            got = self.poll(ports)
            if got is not None:
                return got
            # what woke us was dropped by the bus (an error frame, a filtered one): wait on
            timeout_s = deadline - time.monotonic()
            if timeout_s <= 0.0:
                break
        return None

    def poll(self, ports: Sequence[Port]) -> Received | None:
        """A frame already received on one of ``ports`` (taken in turn), or None."""
        n = len(ports)
        start = self._rr
        for k in range(n):
            port = ports[(start + k) % n]
            rx = port.bus.recv(0.0)
            if rx is not None:
                self._rr = start + k + 1
                return port, rx.data, rx.can_id, rx.stamp_ns
        return None
