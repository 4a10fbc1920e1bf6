"""The bus base: frame types, counters, the registry of open buses, and waiting.

:class:`CanBus` writes once what every backend shares (state and counters, ``wait`` on a
descriptor, ``drain``, ``close`` and the context manager, the registry of open buses); a
backend implements ``send``, ``recv`` and ``_close`` in a module of its own
(:mod:`drivers.bus.socketcan`, :mod:`drivers.bus.pythoncan`, :mod:`drivers.bus.inprocess`).
This module knows none of them.
"""

from __future__ import annotations

import logging
import select
import time
import weakref
from abc import ABCMeta, abstractmethod
from collections.abc import Sequence
from dataclasses import dataclass
from enum import IntEnum
from types import TracebackType
from typing import Any, ClassVar, Final, NamedTuple, Self

from tdarc_hil.base.errors import BusError, EncodeError

log = logging.getLogger(__name__)

# linux/can.h
CAN_EFF_FLAG: Final = 0x80000000
CAN_RTR_FLAG: Final = 0x40000000
CAN_ERR_FLAG: Final = 0x20000000
CAN_SFF_MASK: Final = 0x000007FF
CAN_EFF_MASK: Final = 0x1FFFFFFF
CAN_ERR_MASK: Final = 0x1FFFFFFF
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

#: Frames :meth:`CanBus.drain` reads at most per call.
DRAIN_MAX_FRAMES: Final = 256
#: :func:`wait_any` over buses without a file descriptor (python-can ``virtual`` where
#: :mod:`drivers.bus.virtual` cannot give it one): the longest blocking wait on one bus before
#: the others are looked at again, s.
WAIT_SLICE_S: Final = 0.0005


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


def filter_pairs(filters: Sequence[CanFilter]) -> tuple[tuple[int, int], ...]:
    """``filters`` as 11-bit ``(can_id, mask)`` pairs, ``can_id`` already masked: a frame
    passes one when ``frame_id & mask == can_id`` (what a bus without kernel filters tests)."""
    return tuple((f.can_id & f.can_mask & CAN_SFF_MASK, f.can_mask & CAN_SFF_MASK)
                 for f in filters)


def check_frame(can_id: int, data: bytes) -> None:
    """Raise :class:`~tdarc_hil.base.errors.EncodeError` unless ``can_id`` fits 11 bits and
    ``data`` 8 bytes."""
    if not 0 <= can_id <= CAN_SFF_MASK:
        raise EncodeError(f"can id 0x{can_id:x} does not fit 11 bits")
    if len(data) > 8:
        raise EncodeError(f"frame 0x{can_id:03x} has {len(data)} data bytes, at most 8")


#: The buses constructed and not closed yet, oldest first (a dict as an ordered set). The
#: references are weak: a bus dropped without ``close()`` is collected (its socket or
#: python-can bus with it) and leaves the registry, with a warning in the log.
_UNCLOSED: weakref.WeakKeyDictionary[CanBus, None] = weakref.WeakKeyDictionary()
#: The ``repr`` of every bus collected without ``close()``, oldest first: a leak the registry
#: no longer holds, kept (as a string, not the bus) for the leak check of the test suite.
_COLLECTED_UNCLOSED: list[str] = []


def _collected_unclosed(name: str) -> None:
    _COLLECTED_UNCLOSED.append(name)
    log.warning("%s was collected without close()", name)


class _BusMeta(ABCMeta):
    """Registers a bus once its constructor has returned (one that raised is not open)."""

    def __call__(cls, *args: Any, **kwargs: Any) -> Any:
        bus = super().__call__(*args, **kwargs)
        if not bus.closed:
            _UNCLOSED[bus] = None
            bus._finalizer = weakref.finalize(bus, _collected_unclosed, repr(bus))
            bus._finalizer.atexit = False
        return bus


def unclosed_buses() -> list[CanBus]:
    """The buses of this process constructed, not closed yet and still referenced, oldest
    first."""
    return list(_UNCLOSED)


def collected_unclosed() -> list[str]:
    """The buses of this process collected without ``close()``, as their ``repr`` at open,
    oldest first (one line per leak; what :func:`unclosed_buses` no longer lists)."""
    return list(_COLLECTED_UNCLOSED)


class CanBus(metaclass=_BusMeta):
    """A classic CAN bus carrying the joint-board protocol (see :mod:`drivers.bus`)."""

    interface: str
    channel: str
    #: True where nothing can arrive unless the owner waits (an in-process bus): a wait that
    #: finds nothing means nothing is coming, and there is no point in waiting longer.
    synchronous: ClassVar[bool] = False

    def __init__(self, interface: str, channel: str) -> None:
        self.interface = interface
        self.channel = channel
        self.stats = BusStats()
        self._state = BusState.ERROR_ACTIVE
        self._closed = False
        self._finalizer: weakref.finalize[..., None] | None = None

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
            if self._finalizer is not None:
                self._finalizer.detach()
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
