"""The buses of an :class:`InProcessNetwork`: CAN channels inside one process, one thread.

For lock-step runs (the demo, ``compare``, the emulator tests): a frame is one tuple appended
to each receiver's queue, with no copy, no lock and no thread. Nothing arrives while its owner
does not wait: a wait gives the other side's *service* (the emulator's lock-step step) its
turn.
"""

from __future__ import annotations

import time
from collections import deque
from collections.abc import Callable, Sequence

from drivers.bus.base import (
    CAN_SFF_MASK,
    DRAIN_MAX_FRAMES,
    CanBus,
    CanFilter,
    RxFrame,
    check_frame,
    filter_pairs,
)
from tdarc_hil.base.errors import ConfigError

_new_tuple = tuple.__new__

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
        _link(medium)
        if not medium.buses:
            del self._media[medium.name]


def _link(medium: _Medium) -> None:
    """Every bus of ``medium`` told its peers (the other buses) and their routes."""
    for bus in medium.buses:
        bus._peers = tuple(b for b in medium.buses if b is not bus)
        bus._routes = tuple((b._queue, b._accept, b._limit) for b in bus._peers)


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
    #: where a frame sent goes: each peer's (queue, ids its filters take or None, queue bound)
    _routes: tuple[tuple[deque[tuple[int, bytes]], frozenset[int] | None, int], ...]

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
            pairs = filter_pairs(filters)
            self._accept = frozenset(i for i in range(CAN_SFF_MASK + 1)
                                     if any(i & mask == can_id for can_id, mask in pairs))
        self._service: Service | None = None
        medium.buses.append(self)
        _link(medium)

    def set_service(self, service: Service | None) -> None:
        """Run ``service()`` whenever another bus of this channel waits (None: no longer)."""
        self._service = service

    def send(self, can_id: int, data: bytes) -> bool:
        if self._closed:
            raise self._closed_error()
        if not 0 <= can_id <= CAN_SFF_MASK or len(data) > 8:
            check_frame(can_id, data)
        if type(data) is not bytes:
            data = bytes(data)  # a caller's bytearray must not change under the receiver
        frame = (can_id, data)
        self._medium.sent += 1
        delivered = True
        for queue, accept, limit in self._routes:
            if accept is None or can_id in accept:
                if limit and len(queue) >= limit:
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
