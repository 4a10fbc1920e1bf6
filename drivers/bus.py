"""The bus layer: one small interface, two implementations, and the receive filters.

:class:`CanBus` is all the daemon and the board emulator see of a CAN bus::

    with open_bus("socketcan", "vcan0", filters=daemon_filters([1, 2, 3])) as bus:
        bus.send(*make_sync_frame(counter))          # -> bool, never blocks
        frame = bus.recv(timeout_s=0.0005)           # -> RxFrame | None
        frames = bus.drain()                         # everything already queued
        bus.state, bus.stats                         # BusState, BusStats counters

* :class:`RawSocketBus`: ``socket.AF_CAN`` / ``CAN_RAW`` directly, for SocketCAN (``can0``,
  ``vcan0``). The default for ``interface="socketcan"``: it skips python-can's
  :class:`can.Message` objects, the cost that matters at 1 kHz (``drivers/README.md``).
* :class:`PythonCanBus`: through python-can, for ``interface="virtual"`` (the channel is
  any string; frames cross threads; python-can's bus with a descriptor to wait on and a
  cheap copy per receiver, :mod:`drivers.virtual`) and, on request, ``"socketcan"``.
* :class:`InProcessBus`: the buses of one :class:`InProcessNetwork`, for lock-step runs in one
  thread (the demo, ``compare``, the emulator tests): a frame is one tuple appended to each
  receiver's queue, with no copy, no lock and no thread. Nothing arrives while its owner does
  not wait: a wait gives the other side's *service* (the emulator's lock-step step) its turn.

Waiting on several buses: :func:`wait_any` (``select`` where every bus has a file descriptor,
:meth:`CanBus.fileno`: sockets, and the virtual bus's eventfd; each bus's own
:meth:`CanBus.wait` otherwise).

Behaviour common to both
------------------------
* **Sending never blocks.** A full transmit queue (``ENOBUFS``, ``EAGAIN``; python-can's
  "Transmit buffer full") is counted in :attr:`BusStats.tx_dropped` and ``send`` returns
  ``False``; it is never retried. The caller sends fresh values next cycle.
* **Own frames are not echoed** (``CAN_RAW_RECV_OWN_MSGS`` off, python-can
  ``receive_own_messages=False``). Local loopback stays on, so other processes on the same
  host (the emulator on ``vcan0``) do see them.
* **Kernel receive filters**: pass :func:`daemon_filters` or :func:`board_filters`; only
  11-bit data frames match (the filter masks include the EFF and RTR flags).
* **Error frames** never reach the caller: they update :attr:`CanBus.state`
  (:class:`BusState`, from the controller-state bits and bus-off of SocketCAN error frames)
  and the counters of :attr:`CanBus.stats`. RTR and extended-id frames that get through a
  filterless bus are counted in :attr:`BusStats.rx_ignored` and dropped.
* **Receive time** is ``time.monotonic_ns()`` taken right after the frame is read
  (:attr:`RxFrame.stamp_ns`): the daemon measures staleness on ``CLOCK_MONOTONIC``.
  The kernel's ``SO_TIMESTAMP`` is ``CLOCK_REALTIME`` and is not used; the monotonic stamp
  includes the wake-up latency of the reader, which errs on the safe side for staleness.
* **A down interface is an error**, at open (``/sys/class/net/<ch>/flags`` and
  ``operstate``) and on use (``ENETDOWN``): :class:`~tdarc_hil.base.errors.InterfaceDownError`
  ``"vcan0 is down (...)"`` with the command that brings it up. A missing interface is a
  :class:`~tdarc_hil.base.errors.BusError` ``"no such CAN interface vcan9"``.
* ``close()`` is idempotent; the buses are context managers. Using a closed bus is a
  :class:`~tdarc_hil.base.errors.BusError`.
* **Open buses are known**: every bus, once constructed, is in a registry of the process
  until it is closed (:func:`unclosed_buses`); the test suite fails a test that leaves one
  open. It costs one dict entry per open bus, touched at open and close only.
"""

from __future__ import annotations

import errno
import logging
import select
import socket
import struct
import time
from abc import ABCMeta, abstractmethod
from collections import deque
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from enum import IntEnum
from pathlib import Path
from types import TracebackType
from typing import TYPE_CHECKING, Any, ClassVar, Final, NamedTuple, Self

from drivers import protocol as p
from tdarc_hil.base.errors import BusError, ConfigError, EncodeError, InterfaceDownError

if TYPE_CHECKING:
    from drivers.virtual import SignalledVirtualBus

log = logging.getLogger(__name__)

__all__ = [
    "BusState",
    "BusStats",
    "CanBus",
    "CanFilter",
    "InProcessBus",
    "InProcessNetwork",
    "PythonCanBus",
    "RawSocketBus",
    "RxFrame",
    "board_filters",
    "check_interface",
    "daemon_filters",
    "open_bus",
    "unclosed_buses",
    "wait_any",
]

# linux/can.h
CAN_EFF_FLAG: Final = 0x80000000
CAN_RTR_FLAG: Final = 0x40000000
CAN_ERR_FLAG: Final = 0x20000000
CAN_SFF_MASK: Final = 0x000007FF
CAN_EFF_MASK: Final = 0x1FFFFFFF
CAN_ERR_MASK: Final = 0x1FFFFFFF
# linux/can/raw.h (socket exposes some of them, not all Python builds do)
SOL_CAN_RAW: Final = getattr(socket, "SOL_CAN_RAW", 101)
CAN_RAW_FILTER: Final = getattr(socket, "CAN_RAW_FILTER", 1)
CAN_RAW_ERR_FILTER: Final = getattr(socket, "CAN_RAW_ERR_FILTER", 2)
CAN_RAW_LOOPBACK: Final = getattr(socket, "CAN_RAW_LOOPBACK", 3)
CAN_RAW_RECV_OWN_MSGS: Final = getattr(socket, "CAN_RAW_RECV_OWN_MSGS", 4)
# linux/can/error.h: error classes in can_id, details in data[]
CAN_ERR_TX_TIMEOUT: Final = 0x001
CAN_ERR_LOSTARB: Final = 0x002
CAN_ERR_CRTL: Final = 0x004
CAN_ERR_PROT: Final = 0x008
CAN_ERR_TRX: Final = 0x010
CAN_ERR_ACK: Final = 0x020
CAN_ERR_BUSOFF: Final = 0x040
CAN_ERR_BUSERROR: Final = 0x080
CAN_ERR_RESTARTED: Final = 0x100
CAN_ERR_CNT: Final = 0x200
CAN_ERR_CRTL_RX_OVERFLOW: Final = 0x01
CAN_ERR_CRTL_TX_OVERFLOW: Final = 0x02
CAN_ERR_CRTL_RX_WARNING: Final = 0x04
CAN_ERR_CRTL_TX_WARNING: Final = 0x08
CAN_ERR_CRTL_RX_PASSIVE: Final = 0x10
CAN_ERR_CRTL_TX_PASSIVE: Final = 0x20
CAN_ERR_CRTL_ACTIVE: Final = 0x40
ARPHRD_CAN: Final = 280
IFF_UP: Final = 0x1

# struct can_frame: | 0-3 can_id u32 (host order, with flags) | 4 len u8 | 5 pad | 6 res0 |
#                   | 7 len8_dlc | 8-15 data[8] |
_CAN_FRAME: Final = struct.Struct("=IB3x8s")
_CAN_FRAME_SIZE: Final = _CAN_FRAME.size  # 16
# struct can_filter: | can_id u32 | can_mask u32 |
_CAN_FILTER: Final = struct.Struct("=II")

#: Frames :meth:`CanBus.drain` reads at most per call.
DRAIN_MAX_FRAMES: Final = 256
#: :func:`wait_any` over buses without a file descriptor (python-can ``virtual`` where
#: :mod:`drivers.virtual` cannot give it one): the longest blocking wait on one bus before
#: the others are looked at again, s.
WAIT_SLICE_S: Final = 0.0005
#: Where Linux describes network interfaces; tests may point it elsewhere.
SYSFS_NET: Final = Path("/sys/class/net")


_new_tuple = tuple.__new__


class RxFrame(NamedTuple):
    """A received data frame: 11-bit id, payload, ``time.monotonic_ns()`` at receipt."""

    can_id: int
    data: bytes
    stamp_ns: int


class CanFilter(NamedTuple):
    """A receive filter: a frame matches when ``frame_id & can_mask == can_id & can_mask``."""

    can_id: int
    can_mask: int = CAN_SFF_MASK


class BusState(IntEnum):
    """The CAN controller's fault-confinement state, from SocketCAN error frames."""

    ERROR_ACTIVE = 0  #: normal
    ERROR_WARNING = 1  #: an error counter passed 96
    ERROR_PASSIVE = 2  #: an error counter passed 127
    BUS_OFF = 3  #: the transmit error counter passed 255; the controller stopped


@dataclass(slots=True)
class BusStats:
    """Counters of one bus, for telemetry; never reset by the bus itself."""

    tx_frames: int = 0  #: frames handed to the kernel / python-can
    tx_dropped: int = 0  #: frames refused because the transmit queue was full (ENOBUFS)
    rx_frames: int = 0  #: data frames returned by recv / drain
    rx_ignored: int = 0  #: RTR and extended-id frames dropped
    rx_filtered: int = 0  #: frames the software filters refused (python-can's virtual bus)
    error_frames: int = 0  #: SocketCAN error frames seen
    bus_off: int = 0  #: bus-off events
    lost_arbitration: int = 0  #: error frames reporting lost arbitration
    rx_overflow: int = 0  #: controller receive buffer overflows
    last_error_class: int = 0  #: error class bits (CAN_ERR_*) of the last error frame
    tx_error_counter: int = 0  #: last reported transmit error counter (CAN_ERR_CNT)
    rx_error_counter: int = 0  #: last reported receive error counter (CAN_ERR_CNT)


def interpret_error_frame(
    err_class: int, data: bytes, state: BusState, stats: BusStats
) -> BusState:
    """Count a SocketCAN error frame in ``stats``; return the bus state it implies.

    ``err_class`` is the error frame's id without ``CAN_ERR_FLAG``, ``data`` its 8 bytes.
    """
    stats.error_frames += 1
    stats.last_error_class = err_class
    ctrl = data[1] if len(data) > 1 else 0
    if err_class & CAN_ERR_LOSTARB:
        stats.lost_arbitration += 1
    if err_class & CAN_ERR_CNT and len(data) >= 8:
        stats.tx_error_counter, stats.rx_error_counter = data[6], data[7]
    if err_class & CAN_ERR_BUSOFF:
        if state is not BusState.BUS_OFF:
            stats.bus_off += 1
        return BusState.BUS_OFF
    if err_class & CAN_ERR_RESTARTED:
        return BusState.ERROR_ACTIVE
    if err_class & CAN_ERR_CRTL:
        if ctrl & (CAN_ERR_CRTL_RX_OVERFLOW | CAN_ERR_CRTL_TX_OVERFLOW):
            stats.rx_overflow += 1
        if ctrl & (CAN_ERR_CRTL_RX_PASSIVE | CAN_ERR_CRTL_TX_PASSIVE):
            return BusState.ERROR_PASSIVE
        if ctrl & (CAN_ERR_CRTL_RX_WARNING | CAN_ERR_CRTL_TX_WARNING):
            return BusState.ERROR_WARNING
        if ctrl & CAN_ERR_CRTL_ACTIVE:
            return BusState.ERROR_ACTIVE
    return state


# --------------------------------------------------------------------------------------
# Filters
# --------------------------------------------------------------------------------------


def daemon_filters(node_ids: Iterable[int]) -> list[CanFilter]:
    """Receive filters of the daemon on one bus: STATE, HEARTBEAT and EMCY of its boards,
    and the master's own frames (SYNC, COMMAND, TORQUE of any leg slot): own frames are not
    echoed, so one that arrives was sent by another master, which the daemon must see."""
    filters = [CanFilter(p.SYNC_ID), CanFilter(p.COMMAND_ID),
               CanFilter(p.TORQUE_BASE, CAN_SFF_MASK & ~(p.MAX_LEG_SLOTS - 1))]
    for node in node_ids:
        if not p.NODE_ID_MIN <= node <= p.NODE_ID_MAX:
            raise ConfigError(
                f"node id {node} out of range [{p.NODE_ID_MIN}, {p.NODE_ID_MAX}]"
            )
        filters += [
            CanFilter(p.STATE_BASE + node),
            CanFilter(p.HEARTBEAT_BASE + node),
            CanFilter(p.EMCY_BASE + node),
        ]
    return filters


def board_filters(leg_slots: Iterable[int] = (0,)) -> list[CanFilter]:
    """Receive filters of the board side: SYNC, COMMAND and the TORQUE frames of its legs.

    The emulator playing several boards of one leg on one bus needs the same filters as a
    single board: none of these frames is addressed by node id.
    """
    filters = [CanFilter(p.SYNC_ID), CanFilter(p.COMMAND_ID)]
    for slot in leg_slots:
        if not 0 <= slot < p.MAX_LEG_SLOTS:
            raise ConfigError(f"leg slot {slot} out of range [0, {p.MAX_LEG_SLOTS - 1}]")
        filters.append(CanFilter(p.TORQUE_BASE + slot))
    return filters


# --------------------------------------------------------------------------------------
# Interface checks
# --------------------------------------------------------------------------------------


def _up_hint(channel: str) -> str:
    if channel.startswith("vcan"):
        return (
            f"create and bring it up with `sudo ip link add dev {channel} type vcan;"
            f" sudo ip link set up {channel}`"
        )
    return f"bring it up with `sudo ip link set {channel} up type can bitrate 1000000`"


def _down_error(channel: str, detail: str) -> InterfaceDownError:
    return InterfaceDownError(f"{channel} is down ({detail}); {_up_hint(channel)}")


def check_interface(channel: str, sysfs: Path = SYSFS_NET) -> None:
    """Check that ``channel`` is an existing CAN network interface that is up.

    Raises
    ------
    BusError
        No such interface, or not a CAN interface.
    InterfaceDownError
        The interface exists but is administratively or operationally down.
    """
    base = sysfs / channel
    if not channel or "/" in channel or not base.is_dir():
        no_can = "" if _kernel_has_can() else " (and this kernel has no SocketCAN support)"
        raise BusError(f"no such CAN interface {channel}; {_up_hint(channel)}{no_can}")
    try:
        dev_type = int((base / "type").read_text())
        flags = int((base / "flags").read_text(), 16)
        operstate = (base / "operstate").read_text().strip()
    except (OSError, ValueError) as err:
        raise BusError(f"cannot read the state of {channel} under {base}: {err}") from err
    if dev_type != ARPHRD_CAN:
        raise BusError(f"{channel} is not a CAN interface (link type {dev_type}, CAN is 280)")
    if not flags & IFF_UP:
        raise _down_error(channel, "administratively down")
    if operstate in ("down", "lowerlayerdown", "notpresent"):
        raise _down_error(channel, f"operstate {operstate}")


def _kernel_has_can() -> bool:
    try:
        socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW).close()
    except OSError:
        return False
    return True


def _check_frame(can_id: int, data: bytes) -> None:
    if not 0 <= can_id <= CAN_SFF_MASK:
        raise EncodeError(f"can id 0x{can_id:x} does not fit 11 bits")
    if len(data) > 8:
        raise EncodeError(f"frame 0x{can_id:03x} has {len(data)} data bytes, at most 8")


# --------------------------------------------------------------------------------------
# The interface
# --------------------------------------------------------------------------------------


#: The buses constructed and not closed yet, oldest first (a dict as an ordered set).
_UNCLOSED: dict[CanBus, None] = {}


class _BusMeta(ABCMeta):
    """Registers a bus once its constructor has returned (one that raised is not open)."""

    def __call__(cls, *args: Any, **kwargs: Any) -> Any:
        bus = super().__call__(*args, **kwargs)
        if not bus.closed:
            _UNCLOSED[bus] = None
        return bus


def unclosed_buses() -> list[CanBus]:
    """The buses of this process constructed and not closed yet, oldest first."""
    return list(_UNCLOSED)


class CanBus(metaclass=_BusMeta):
    """A classic CAN bus carrying the joint-board protocol (see the module docstring)."""

    interface: str
    channel: str
    #: True where nothing can arrive unless the owner waits (:class:`InProcessBus`): a wait
    #: that finds nothing means nothing is coming, and there is no point in waiting longer.
    synchronous: ClassVar[bool] = False

    def __init__(self, interface: str, channel: str) -> None:
        self.interface = interface
        self.channel = channel
        self.stats = BusStats()
        self._state = BusState.ERROR_ACTIVE
        self._closed = False

    @property
    def state(self) -> BusState:
        """The controller state last reported by an error frame (ERROR_ACTIVE at first)."""
        return self._state

    @property
    def closed(self) -> bool:
        """Whether :meth:`close` has been called."""
        return self._closed

    @abstractmethod
    def send(self, can_id: int, data: bytes) -> bool:
        """Queue one frame for transmission without blocking.

        Returns ``False`` (and counts ``stats.tx_dropped``) when the transmit queue is full.

        Raises
        ------
        InterfaceDownError
            The interface is down.
        BusError
            Any other failure, or the bus is closed.
        EncodeError
            The id does not fit 11 bits or the payload is longer than 8 bytes.
        """

    @abstractmethod
    def recv(self, timeout_s: float = 0.0) -> RxFrame | None:
        """Return the next data frame, waiting at most ``timeout_s`` (0: poll), or None."""

    def link_frames(self) -> int | None:
        """Every frame the bus has carried so far as far as this host can tell (others' and
        this bus's own, whatever the receive filters took), or None where it cannot: what
        tells a flooded bus from a silent board. Not for the 1 kHz path (SocketCAN: a read
        of the interface's statistics in sysfs)."""
        return None

    def fileno(self) -> int | None:
        """The file descriptor a caller may ``select`` on, or None where there is none."""
        return None

    def wait(self, timeout_s: float) -> bool:
        """Wait at most ``timeout_s`` until a frame may be read; True if one may be.

        True can be a frame the next :meth:`recv` drops (an error frame, or one the filters
        refuse); False means nothing arrived. This default selects on :meth:`fileno`.
        """
        if self._closed:
            raise self._closed_error()
        fd = self.fileno()
        if fd is None:
            raise NotImplementedError(f"{type(self).__name__} has no file descriptor to wait on")
        return self._select(fd, timeout_s)

    def _select(self, fd: int, timeout_s: float) -> bool:
        """Whether ``fd`` became readable within ``timeout_s``; a bus closed meanwhile (by
        another thread: EBADF) is a BusError."""
        return _select_all((self,), [fd], timeout_s)

    def drain(self, max_frames: int = DRAIN_MAX_FRAMES) -> list[RxFrame]:
        """Return the data frames already received, without waiting (at most ``max_frames``)."""
        frames = []
        for _ in range(max_frames):
            frame = self.recv(0.0)
            if frame is None:
                break
            frames.append(frame)
        return frames

    def close(self) -> None:
        """Release the bus; safe to call more than once."""
        if not self._closed:
            self._closed = True
            _UNCLOSED.pop(self, None)
            self._close()

    @abstractmethod
    def _close(self) -> None: ...

    def _closed_error(self) -> BusError:
        return BusError(f"bus {self.channel} ({self.interface}) is closed")

    def __enter__(self) -> Self:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    def __repr__(self) -> str:
        status = "closed" if self._closed else self._state.name
        return f"{type(self).__name__}({self.interface!r}, {self.channel!r}, {status})"


# --------------------------------------------------------------------------------------
# Raw SocketCAN
# --------------------------------------------------------------------------------------


def sysfs_link_frames(channel: str) -> int | None:
    """The frames interface ``channel`` has received (``statistics/rx_packets``: on vcan
    every frame sent on it, on a CAN controller every frame of other nodes), or None."""
    try:
        return int((SYSFS_NET / channel / "statistics" / "rx_packets").read_text())
    except (OSError, ValueError):
        return None


class RawSocketBus(CanBus):
    """SocketCAN through a nonblocking ``AF_CAN`` / ``CAN_RAW`` socket.

    Parameters
    ----------
    channel:
        Interface name (``can0``, ``vcan0``).
    filters:
        Kernel receive filters; None receives every frame.
    """

    def __init__(self, channel: str, *, filters: Sequence[CanFilter] | None = None) -> None:
        super().__init__("socketcan", channel)
        check_interface(channel)
        try:
            sock = socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW)
        except OSError as err:
            raise BusError(
                f"cannot open a CAN_RAW socket for {channel}: {err.strerror}"
                " (kernel without CAN support?)"
            ) from err
        try:
            if filters is not None:
                packed = b"".join(
                    _CAN_FILTER.pack(
                        f.can_id & CAN_SFF_MASK,
                        (f.can_mask & CAN_SFF_MASK) | CAN_EFF_FLAG | CAN_RTR_FLAG,
                    )
                    for f in filters
                )
                sock.setsockopt(SOL_CAN_RAW, CAN_RAW_FILTER, packed)
            sock.setsockopt(SOL_CAN_RAW, CAN_RAW_ERR_FILTER, struct.pack("=I", CAN_ERR_MASK))
            sock.setsockopt(SOL_CAN_RAW, CAN_RAW_RECV_OWN_MSGS, 0)
            sock.setsockopt(SOL_CAN_RAW, CAN_RAW_LOOPBACK, 1)
            sock.bind((channel,))
            sock.setblocking(False)
        except OSError as err:
            sock.close()
            raise self._os_error("open", err) from err
        self._sock = sock
        self._fileno = sock.fileno()
        log.debug("opened raw CAN socket on %s with %s filters", channel,
                  "no" if filters is None else len(filters))

    def link_frames(self) -> int | None:
        return sysfs_link_frames(self.channel)

    def fileno(self) -> int:
        """The socket's file descriptor, for a caller's own select / poll."""
        return self._fileno

    def _os_error(self, action: str, err: OSError) -> BusError:
        if err.errno == errno.ENETDOWN:
            return _down_error(self.channel, f"{action} failed with ENETDOWN")
        if err.errno in (errno.ENODEV, errno.ENXIO):
            return InterfaceDownError(
                f"{self.channel} disappeared ({action} failed: {err.strerror});"
                f" {_up_hint(self.channel)}"
            )
        return BusError(f"{action} on {self.channel} failed: {err.strerror} (errno {err.errno})")

    def send(self, can_id: int, data: bytes) -> bool:
        if self._closed:
            raise self._closed_error()
        if not 0 <= can_id <= CAN_SFF_MASK or len(data) > 8:
            _check_frame(can_id, data)
        try:
            self._sock.send(_CAN_FRAME.pack(can_id, len(data), data))
        except BlockingIOError:
            self.stats.tx_dropped += 1
            return False
        except OSError as err:
            if err.errno == errno.ENOBUFS:
                self.stats.tx_dropped += 1
                return False
            raise self._os_error("send", err) from err
        self.stats.tx_frames += 1
        return True

    def recv(self, timeout_s: float = 0.0) -> RxFrame | None:
        if self._closed:
            raise self._closed_error()
        sock = self._sock
        left_s = timeout_s
        deadline_ns = time.monotonic_ns() + int(timeout_s * 1e9) if timeout_s > 0.0 else 0
        while True:
            # With a timeout, wait first: select + recv whether or not the frame is queued.
            if deadline_ns and (
                left_s <= 0.0 or not select.select((self._fileno,), (), (), left_s)[0]
            ):
                return None
            try:
                raw = sock.recv(_CAN_FRAME_SIZE)
            except BlockingIOError:
                if not deadline_ns:
                    return None
                left_s = (deadline_ns - time.monotonic_ns()) * 1e-9
                continue
            except OSError as err:
                raise self._os_error("recv", err) from err
            stamp_ns = time.monotonic_ns()
            can_id, length, payload = _CAN_FRAME.unpack(raw)
            if can_id & (CAN_ERR_FLAG | CAN_RTR_FLAG | CAN_EFF_FLAG):
                self._other_frame(can_id, payload)
                if not deadline_ns:
                    continue
                left_s = (deadline_ns - stamp_ns) * 1e-9
                continue
            self.stats.rx_frames += 1
            return RxFrame(can_id, payload[:length], stamp_ns)

    def _other_frame(self, can_id: int, payload: bytes) -> None:
        if can_id & CAN_ERR_FLAG:
            old = self._state
            self._state = interpret_error_frame(
                can_id & CAN_ERR_MASK, payload, old, self.stats
            )
            if self._state is not old:
                log.warning("%s: bus state %s -> %s", self.channel, old.name, self._state.name)
        else:
            self.stats.rx_ignored += 1

    def _close(self) -> None:
        self._sock.close()


# --------------------------------------------------------------------------------------
# python-can
# --------------------------------------------------------------------------------------


class PythonCanBus(CanBus):
    """A bus through python-can's ``can.Bus``.

    Parameters
    ----------
    interface:
        ``"virtual"`` (in-process; any channel name) or ``"socketcan"``.
    channel:
        Channel name.
    filters:
        Receive filters (kernel filters on socketcan, applied in :meth:`recv` on virtual).
    rx_queue_size:
        Virtual interface only: bound each receiver's queue (0 = unbounded), so that tests
        can provoke a full queue.
    """

    def __init__(
        self,
        interface: str,
        channel: str,
        *,
        filters: Sequence[CanFilter] | None = None,
        rx_queue_size: int = 0,
    ) -> None:
        super().__init__(interface, channel)
        import can

        self._can = can
        kwargs: dict[str, Any] = {"receive_own_messages": False}
        # Filters are software filters here on "virtual"; python-can's own would make
        # recv(0) return None at the first filtered-out frame even with more queued.
        self._soft_filters: tuple[tuple[int, int], ...] | None = None
        if interface == "socketcan":
            check_interface(channel)
            if filters is not None:
                kwargs["can_filters"] = [
                    {"can_id": f.can_id, "can_mask": f.can_mask, "extended": False}
                    for f in filters
                ]
        elif interface == "virtual":
            kwargs["rx_queue_size"] = rx_queue_size
            if filters is not None:
                self._soft_filters = tuple(
                    (f.can_id & f.can_mask & CAN_SFF_MASK, f.can_mask & CAN_SFF_MASK)
                    for f in filters
                )
        else:
            raise ConfigError(
                f"CAN interface {interface!r} not supported; use 'socketcan' or 'virtual'"
            )
        #: on virtual: python-can's bus with a descriptor (None where it cannot be given one)
        self._signalled: SignalledVirtualBus | None = None
        try:
            if interface == "virtual":
                self._signalled = self._open_signalled(channel, rx_queue_size)
            self._bus = self._signalled or can.Bus(interface=interface, channel=channel,
                                                   **kwargs)
        except (can.CanError, OSError) as err:
            raise self._can_error("open", err) from err
        self._message = can.Message
        # a frame :meth:`wait` read while waiting, handed out first by :meth:`recv` (only on
        # a virtual bus without a descriptor)
        self._waited: deque[RxFrame] = deque()
        self._fileno: int | None = None
        if interface == "socketcan" or self._signalled is not None:
            self._fileno = self._bus.fileno()

    @staticmethod
    def _open_signalled(channel: str, rx_queue_size: int) -> SignalledVirtualBus | None:
        import can

        from drivers.virtual import open_signalled

        bus = open_signalled(channel, rx_queue_size)
        if bus is None:
            log.warning("python-can %s: no descriptor for virtual channel %s; waiting on it"
                        " polls", can.__version__, channel)
        return bus

    def fileno(self) -> int | None:
        """The socket's descriptor on ``socketcan``; on ``virtual``, an ``eventfd`` readable
        while a frame is queued (:mod:`drivers.virtual`)."""
        return self._fileno

    def wait(self, timeout_s: float) -> bool:
        if self._closed:
            raise self._closed_error()
        bus = self._signalled
        if bus is not None:  # queued already, or the eventfd (cleared when found empty)
            return bus.rx.settle() or self._select(bus.fileno(), timeout_s)
        if self._fileno is not None:
            return super().wait(timeout_s)
        if self._waited:
            return True
        # python-can's own virtual queue can only be waited on by reading it
        frame = self.recv(timeout_s)
        if frame is None:
            return False
        self._waited.append(frame)
        return True

    def _can_error(self, action: str, err: Exception) -> BusError:
        code = getattr(err, "error_code", None) or getattr(err, "errno", None)
        if code == errno.ENETDOWN:
            return _down_error(self.channel, f"{action} failed with ENETDOWN")
        if code in (errno.ENODEV, errno.ENXIO):
            return BusError(f"no such CAN interface {self.channel} ({action}: {err})")
        return BusError(f"{action} on {self.channel} ({self.interface}) failed: {err}")

    def send(self, can_id: int, data: bytes) -> bool:
        if self._closed:
            raise self._closed_error()
        _check_frame(can_id, data)
        signalled = self._signalled
        if signalled is not None:
            if signalled.send_frame(can_id, bytes(data)):
                self.stats.tx_frames += 1
                return True
            self.stats.tx_dropped += 1  # a receiver's queue is full
            return False
        msg = self._message(arbitration_id=can_id, data=data, is_extended_id=False, check=False)
        try:
            self._bus.send(msg, timeout=0.0)
        except self._can.CanOperationError as err:
            # socketcan: ENOBUFS, or "Transmit buffer full" (no code) when not writable;
            # virtual: "Could not send message to one or more recipients" (queue full).
            code = err.error_code
            if code in (errno.ENOBUFS, errno.EAGAIN) or (
                code is None and ("buffer full" in str(err) or "recipients" in str(err))
            ):
                self.stats.tx_dropped += 1
                return False
            raise self._can_error("send", err) from err
        self.stats.tx_frames += 1
        return True

    def recv(self, timeout_s: float = 0.0) -> RxFrame | None:
        if self._closed:
            raise self._closed_error()
        if self._waited:
            return self._waited.popleft()
        deadline_ns = time.monotonic_ns() + int(max(timeout_s, 0.0) * 1e9)
        while True:
            try:
                msg = self._next_message(deadline_ns)
            except self._can.CanError as err:
                raise self._can_error("recv", err) from err
            if msg is None:
                return None
            frame = self._accept(msg, time.monotonic_ns())
            if frame is not None:
                return frame
            # Not for us: look at the next frame, which may already be queued.

    def drain(self, max_frames: int = DRAIN_MAX_FRAMES) -> list[RxFrame]:
        signalled = self._signalled
        if signalled is None:
            return super().drain(max_frames)
        if self._closed:
            raise self._closed_error()
        try:
            msgs = signalled.take_all(max_frames)  # one pass under the queue's lock
        except self._can.CanError as err:
            raise self._can_error("recv", err) from err
        if not msgs:
            return []
        stamp_ns = time.monotonic_ns()
        frames = []
        for msg in msgs:
            frame = self._accept(msg, stamp_ns)
            if frame is not None:
                frames.append(frame)
        return frames

    def _accept(self, msg: Any, stamp_ns: int) -> RxFrame | None:
        """``msg`` as the caller's data frame, or None: an error frame (the state and counters
        follow it), an RTR, extended or FD frame (ignored), one the filters refuse."""
        if msg.is_error_frame:
            old = self._state
            self._state = interpret_error_frame(
                msg.arbitration_id & CAN_ERR_MASK, bytes(msg.data), old, self.stats
            )
            if self._state is not old:
                log.warning("%s: bus state %s -> %s", self.channel, old.name,
                            self._state.name)
        elif msg.is_remote_frame or msg.is_extended_id or msg.is_fd:
            self.stats.rx_ignored += 1
        elif self._soft_filters is None or any(
            msg.arbitration_id & mask == can_id for can_id, mask in self._soft_filters
        ):
            self.stats.rx_frames += 1
            return RxFrame(msg.arbitration_id, bytes(msg.data), stamp_ns)
        else:
            self.stats.rx_filtered += 1
        return None

    def link_frames(self) -> int | None:
        if self.interface == "socketcan":
            return sysfs_link_frames(self.channel)
        st = self.stats  # virtual: every other bus's frame comes through recv, filtered here
        return st.rx_frames + st.rx_ignored + st.rx_filtered + st.tx_frames

    def _next_message(self, deadline_ns: int) -> Any:
        """python-can's next message, waiting until ``deadline_ns`` at most, or None: with a
        descriptor, a ``select`` on it between reads that do not wait; python-can's blocking
        ``recv`` otherwise."""
        bus = self._signalled
        if bus is None:
            return self._bus.recv(max(deadline_ns - time.monotonic_ns(), 0) * 1e-9)
        while True:
            got = bus.take_all(1)
            if got:
                return got[0]
            left_s = (deadline_ns - time.monotonic_ns()) * 1e-9
            if left_s <= 0.0 or not self._select(bus.fileno(), left_s):
                return None

    def _close(self) -> None:
        self._bus.shutdown()


# --------------------------------------------------------------------------------------
# In-process
# --------------------------------------------------------------------------------------

#: A service: the work the owner of a bus does when another bus of its channel waits.
Service = Callable[[], None]


class _Medium:
    """One channel of an :class:`InProcessNetwork`: the buses attached to it."""

    __slots__ = ("buses", "name", "sent", "serving")

    def __init__(self, name: str) -> None:
        self.name = name
        self.buses: list[InProcessBus] = []
        self.serving = False
        self.sent = 0  #: frames sent on the channel, by any bus


class InProcessNetwork:
    """CAN channels inside one process, for lock-step runs in one thread.

    Each :meth:`open` attaches a new :class:`InProcessBus` to a channel (created by its first
    bus); a frame sent on one bus goes to every other bus of the channel whose filters take
    it, in the order sent, as python-can's ``virtual`` interface delivers it. The network is
    an object, not a registry: two networks never share a channel::

        net = InProcessNetwork()
        daemon_side = net.open("right", filters=daemon_filters([1, 2, 3]))
        board_side = net.open("right", filters=board_filters())
        board_side.set_service(emulator_step)   # run when daemon_side waits
    """

    def __init__(self) -> None:
        self._media: dict[str, _Medium] = {}

    def open(
        self,
        channel: str,
        *,
        filters: Sequence[CanFilter] | None = None,
        rx_queue_size: int = 0,
    ) -> InProcessBus:
        """A new bus on ``channel`` (see :class:`InProcessBus` for the parameters)."""
        medium = self._media.get(channel)
        if medium is None:
            medium = self._media[channel] = _Medium(channel)
        return InProcessBus(self, medium, filters=filters, rx_queue_size=rx_queue_size)

    def factory(self, interface: str, channel: str, filters: Sequence[CanFilter]) -> CanBus:
        """:meth:`open` with the signature of the emulator's bus factory (interface unused)."""
        return self.open(channel, filters=filters)

    @property
    def channels(self) -> tuple[str, ...]:
        """The channels with at least one open bus."""
        return tuple(name for name, medium in self._media.items() if medium.buses)

    def _detach(self, bus: InProcessBus) -> None:
        medium = bus._medium
        medium.buses.remove(bus)
        for other in medium.buses:
            other._peers = tuple(b for b in medium.buses if b is not other)
        if not medium.buses:
            del self._media[medium.name]


class InProcessBus(CanBus):
    """A bus of an :class:`InProcessNetwork` (open it with :meth:`InProcessNetwork.open`).

    Single-threaded: ``send`` appends ``(id, data)`` to the queue of every other bus of the
    channel whose filters take it (the ``bytes`` object itself: it is immutable, so nothing is
    copied); ``recv`` pops its own queue. Nothing arrives by itself: :meth:`wait` (and
    ``recv`` with a timeout) first gives every other bus's *service* its turn
    (:meth:`set_service`; the emulator registers its lock-step step), then returns at once.
    A wait that finds nothing therefore means that nothing is coming (:attr:`synchronous`).

    There are no error frames: :attr:`state` stays ERROR_ACTIVE. ``rx_queue_size`` bounds
    this bus's queue (0: unbounded); a frame that finds it full is lost for this bus and the
    sender's ``send`` returns False, as on python-can's ``virtual`` interface.
    """

    synchronous = True
    _peers: tuple[InProcessBus, ...]  #: the other buses of the channel

    def __init__(
        self,
        network: InProcessNetwork,
        medium: _Medium,
        *,
        filters: Sequence[CanFilter] | None = None,
        rx_queue_size: int = 0,
    ) -> None:
        super().__init__("inprocess", medium.name)
        if rx_queue_size < 0:
            raise ConfigError(f"rx_queue_size {rx_queue_size} must be >= 0 (0: unbounded)")
        self._network = network
        self._medium = medium
        self._queue: deque[tuple[int, bytes]] = deque()
        self._limit = rx_queue_size
        #: the 11-bit ids the filters take, None: every id
        self._accept: frozenset[int] | None = None
        if filters is not None:
            pairs = [(f.can_id & f.can_mask & CAN_SFF_MASK, f.can_mask & CAN_SFF_MASK)
                     for f in filters]
            self._accept = frozenset(i for i in range(CAN_SFF_MASK + 1)
                                     if any(i & mask == can_id for can_id, mask in pairs))
        self._service: Service | None = None
        medium.buses.append(self)
        for bus in medium.buses:
            bus._peers = tuple(b for b in medium.buses if b is not bus)

    def set_service(self, service: Service | None) -> None:
        """Run ``service()`` whenever another bus of this channel waits (None: no longer)."""
        self._service = service

    def send(self, can_id: int, data: bytes) -> bool:
        if self._closed:
            raise self._closed_error()
        if not 0 <= can_id <= CAN_SFF_MASK or len(data) > 8:
            _check_frame(can_id, data)
        if type(data) is not bytes:
            data = bytes(data)  # a caller's bytearray must not change under the receiver
        frame = (can_id, data)
        self._medium.sent += 1
        delivered = True
        for peer in self._peers:
            accept = peer._accept
            if accept is None or can_id in accept:
                queue = peer._queue
                if peer._limit and len(queue) >= peer._limit:
                    delivered = False
                else:
                    queue.append(frame)
        if not delivered:
            self.stats.tx_dropped += 1
            return False
        self.stats.tx_frames += 1
        return True

    def recv(self, timeout_s: float = 0.0) -> RxFrame | None:
        if self._closed:
            raise self._closed_error()
        queue = self._queue
        if not queue:
            if timeout_s <= 0.0:
                return None
            self._serve_peers()
            if not queue:
                return None
        can_id, data = queue.popleft()
        self.stats.rx_frames += 1
        return RxFrame(can_id, data, time.monotonic_ns())

    def take(self) -> tuple[int, bytes] | None:
        """The next queued frame as ``(can_id, data)`` (no stamp, no service turn), or None:
        what a service on this bus reads in lock-step, where a receipt time means nothing."""
        if self._closed:
            raise self._closed_error()
        queue = self._queue
        if not queue:
            return None
        self.stats.rx_frames += 1
        return queue.popleft()

    def drain(self, max_frames: int = DRAIN_MAX_FRAMES) -> list[RxFrame]:
        if self._closed:
            raise self._closed_error()
        queue = self._queue
        if not queue:
            return []
        stamp_ns = time.monotonic_ns()
        # tuple.__new__: RxFrame's own __new__ is Python code, a third of a drain's cost
        if len(queue) <= max_frames:
            frames = [_new_tuple(RxFrame, (can_id, data, stamp_ns)) for can_id, data in queue]
            queue.clear()
        else:
            pop = queue.popleft
            frames = [_new_tuple(RxFrame, (*pop(), stamp_ns)) for _ in range(max_frames)]
        self.stats.rx_frames += len(frames)
        return frames

    def wait(self, timeout_s: float) -> bool:
        """Give the other buses' services their turn; True if a frame is queued then."""
        if self._closed:
            raise self._closed_error()
        if not self._queue:
            self._serve_peers()
        return bool(self._queue)

    def link_frames(self) -> int | None:
        return self._medium.sent

    def pending(self) -> int:
        """Frames queued for this bus."""
        return len(self._queue)

    def _serve_peers(self) -> None:
        medium = self._medium
        if medium.serving:  # a service waiting on its own channel: nothing more to run
            return
        medium.serving = True
        try:
            for peer in self._peers:
                service = peer._service
                if service is not None:
                    service()
        finally:
            medium.serving = False

    def _close(self) -> None:
        self._service = None
        self._queue.clear()
        self._network._detach(self)


def _select_all(buses: Sequence[CanBus], fds: list[int], timeout_s: float) -> bool:
    """Whether one of ``fds`` (the descriptors of ``buses``) became readable within
    ``timeout_s``; a bus closed meanwhile is its closed-bus error, another failure a BusError
    naming the buses."""
    try:
        return bool(select.select(fds, (), (), max(timeout_s, 0.0))[0])
    except OSError as err:  # EBADF: closed by another thread since
        for bus in buses:
            if bus._closed:
                raise bus._closed_error() from err
        raise BusError(f"waiting on {', '.join(bus.channel for bus in buses)} failed:"
                       f" {err.strerror}") from err


def wait_any(buses: Sequence[CanBus], timeout_s: float) -> bool:
    """Wait at most ``timeout_s`` until one of ``buses`` may have a frame; True if one may.

    One ``select`` where every bus has a file descriptor (:meth:`CanBus.fileno`); otherwise
    each bus's own :meth:`CanBus.wait`, all of them first without waiting (an in-process bus
    gives its peers their turn there), then in turn for slices of :data:`WAIT_SLICE_S`.
    Over :attr:`~CanBus.synchronous` buses only, it returns at once: nothing can come later.
    A closed bus is a :class:`~tdarc_hil.base.errors.BusError` (its descriptor may already
    be another file's).
    """
    fds = []
    for bus in buses:
        if bus._closed:
            raise bus._closed_error()
        fd = bus.fileno()
        if fd is not None:
            fds.append(fd)
    if buses and len(fds) == len(buses):
        return _select_all(buses, fds, timeout_s)
    for bus in buses:
        if bus.wait(0.0):
            return True
    if timeout_s <= 0.0 or all(bus.synchronous for bus in buses):
        return False
    slow = [bus for bus in buses if not bus.synchronous]
    deadline = time.monotonic() + timeout_s
    while True:
        for bus in slow:
            left = deadline - time.monotonic()
            if bus.wait(max(min(left, WAIT_SLICE_S), 0.0)):
                return True
            if left <= 0.0:
                return False


# --------------------------------------------------------------------------------------
# Factory
# --------------------------------------------------------------------------------------


def open_bus(
    interface: str,
    channel: str,
    *,
    filters: Sequence[CanFilter] | None = None,
    backend: str = "auto",
) -> CanBus:
    """Open the bus named by the config's ``[bus] interface`` and a leg's ``channel``.

    Parameters
    ----------
    interface:
        ``"socketcan"`` or ``"virtual"``.
    channel:
        ``can0``, ``vcan0``...; any string for ``virtual``.
    filters:
        Receive filters, typically :func:`daemon_filters` or :func:`board_filters`.
    backend:
        ``"auto"`` (raw sockets for socketcan, python-can for virtual), ``"raw"`` or
        ``"python-can"``.
    """
    if backend not in ("auto", "raw", "python-can"):
        raise ConfigError(f"bus backend {backend!r} unknown; use 'auto', 'raw' or 'python-can'")
    if interface == "socketcan" and backend in ("auto", "raw"):
        return RawSocketBus(channel, filters=filters)
    if interface == "virtual" and backend == "raw":
        raise ConfigError("the raw socket backend needs interface 'socketcan', not 'virtual'")
    return PythonCanBus(interface, channel, filters=filters)

