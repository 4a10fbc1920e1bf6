"""A bus through python-can: its ``virtual`` interface, and ``socketcan`` on request.

On ``virtual`` the bus is :class:`drivers.bus.virtual.SignalledVirtualBus` where python-can
allows it (a descriptor to wait on, a cheap copy per receiver), python-can's own otherwise.
python-can is imported when the first such bus opens.
"""

from __future__ import annotations

import errno
import logging
import time
from collections import deque
from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

from drivers.bus.base import (
    CAN_ERR_MASK,
    DRAIN_MAX_FRAMES,
    CanBus,
    CanFilter,
    RxFrame,
    check_frame,
    filter_pairs,
    interpret_error_frame,
)
from drivers.bus.netdev import check_interface, down_error, sysfs_link_frames
from tdarc_hil.base.errors import BusError, ConfigError

if TYPE_CHECKING:
    from drivers.bus.virtual import SignalledVirtualBus

log = logging.getLogger(__name__)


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
                self._soft_filters = filter_pairs(filters)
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

        from drivers.bus.virtual import open_signalled

        bus = open_signalled(channel, rx_queue_size)
        if bus is None:
            log.warning("python-can %s: no descriptor for virtual channel %s; waiting on it"
                        " polls", can.__version__, channel)
        return bus

    def fileno(self) -> int | None:
        """The socket's descriptor on ``socketcan``; on ``virtual``, an ``eventfd`` readable
        while a frame is queued (:mod:`drivers.bus.virtual`)."""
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
            return down_error(self.channel, f"{action} failed with ENETDOWN")
        if code in (errno.ENODEV, errno.ENXIO):
            return BusError(f"no such CAN interface {self.channel} ({action}: {err})")
        return BusError(f"{action} on {self.channel} ({self.interface}) failed: {err}")

    def send(self, can_id: int, data: bytes) -> bool:
        if self._closed:
            raise self._closed_error()
        check_frame(can_id, data)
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
