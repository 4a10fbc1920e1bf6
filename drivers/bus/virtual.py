"""python-can's ``virtual`` interface with a descriptor to wait on and a cheap copy per receiver.

python-can's :class:`~can.interfaces.virtual.VirtualBus` delivers a frame by putting a
``copy.deepcopy`` of it on the ``queue.Queue`` of every other bus of the channel, and a reader
can only wait by blocking in its own queue's ``get``: one bus at a time, so a daemon with a
bus per leg waited on them in turn, in slices, and each waiting thread parks in the queue's
``Condition`` (a new lock per wait). :class:`SignalledVirtualBus` is that bus, on the same
channels (it exchanges frames with any ``can.Bus(interface="virtual")`` of the process, in
the same order and with the same fields), with two changes:

* its receive queue has an ``eventfd`` (:meth:`SignalledVirtualBus.fileno`) that is readable
  while a frame is queued: a reader ``select`` s on several buses (and sockets) at once, and a
  sender's enqueue wakes it, as a socket would;
* :meth:`SignalledVirtualBus.send` gives each receiver its own :class:`can.Message` built
  field by field with a fresh ``bytearray`` of the payload, instead of ``copy.deepcopy``
  (about ten times the work for the same result).

It relies on what python-can's ``VirtualBus`` has been since 3.x (``self.queue``, a
``queue.Queue`` on the channel's list ``self.channel``): :func:`open_signalled` returns None
otherwise, and :class:`drivers.bus.PythonCanBus` then falls back to python-can's own bus.
"""

from __future__ import annotations

import ctypes
import os
import queue
import select
import time
from typing import Any

import can
from can.interfaces.virtual import VirtualBus

__all__ = ["SignalledQueue", "SignalledVirtualBus", "open_signalled"]

# The eventfd is written and read through libc with the GIL held (ctypes.PyDLL), not with
# os.eventfd_write and os.eventfd_read, which release it: a sender's burst of frames then
# stays one step for the other Python threads, as with python-can's own Condition hand-off
# (its notify never releases the GIL). Released in the middle of a burst, the GIL would let
# a woken reader run between two frames of one reply and take a part of it.
_LIBC = ctypes.PyDLL(None, use_errno=True)
_eventfd_write = _LIBC.eventfd_write
_eventfd_write.argtypes = [ctypes.c_int, ctypes.c_uint64]
_eventfd_write.restype = ctypes.c_int
_eventfd_read = _LIBC.eventfd_read
_eventfd_read.argtypes = [ctypes.c_int, ctypes.POINTER(ctypes.c_uint64)]
_eventfd_read.restype = ctypes.c_int


def _signal(efd: int) -> None:
    if _eventfd_write(efd, 1) != 0:
        err = ctypes.get_errno()
        raise OSError(err, f"eventfd write: {os.strerror(err)}")


def _clear(efd: int) -> None:
    if _eventfd_read(efd, ctypes.byref(ctypes.c_uint64())) != 0:
        err = ctypes.get_errno()
        raise OSError(err, f"eventfd read: {os.strerror(err)}")


class SignalledQueue(queue.Queue[can.Message]):
    """The receive queue of one virtual bus, with an eventfd readable while a frame is queued.

    The eventfd is written only on the first frame after the reader found the queue empty
    (:meth:`settle`), so a burst of frames costs one ``write``. The write and the clearing
    both happen under the queue's mutex, so *a frame queued* implies *readable*; readable
    with nothing queued (the reader took the frames without coming back empty yet) is a
    spurious wake-up, as sockets have.
    """

    efd: int  #: the eventfd; -1 once released
    signalled: bool  #: the eventfd's counter is not zero

    @classmethod
    def attach(cls, q: queue.Queue[can.Message]) -> SignalledQueue:
        """Give ``q`` (python-can's, already on its channel, a plain ``queue.Queue``) an
        eventfd; return it.

        The queue object stays where python-can put it (senders may be putting frames on it
        already): its class changes, under its mutex, so that no frame is lost or unsignalled.
        """
        efd = os.eventfd(0, os.EFD_NONBLOCK | os.EFD_CLOEXEC)
        with q.mutex:
            q.__class__ = cls
            sq: SignalledQueue = q  # type: ignore[assignment]
            sq.efd, sq.signalled = efd, False
            if sq.queue:
                _signal(efd)
                sq.signalled = True
        return sq

    def _put(self, item: can.Message) -> None:  # put() holds the mutex
        self.queue.append(item)
        if not self.signalled and self.efd >= 0:
            _signal(self.efd)
            self.signalled = True

    def offer(self, item: can.Message) -> bool:
        """``put_nowait`` without the condition variables: False if the queue is full.

        Nobody waits in ``get`` on this queue (its bus reads through the eventfd,
        :meth:`SignalledVirtualBus.take_all`), so there is no reader to notify.
        """
        with self.mutex:
            if 0 < self.maxsize <= len(self.queue):
                return False
            self._put(item)
            self.unfinished_tasks += 1
            return True

    def take_all(self, max_items: int) -> list[can.Message]:
        """Up to ``max_items`` queued frames, oldest first; the eventfd cleared once the queue
        is empty (so that it is readable again on the next frame)."""
        with self.mutex:
            q = self.queue
            n = min(len(q), max_items)
            items = [q.popleft() for _ in range(n)]
            if n and self.maxsize > 0:
                self.not_full.notify(n)  # a python-can sender may be waiting for room
            if not q and self.signalled:
                _clear(self.efd)
                self.signalled = False
            return items

    def settle(self) -> bool:
        """True if a frame is queued; otherwise clear the eventfd until the next one."""
        with self.mutex:
            if self.queue:
                return True
            if self.signalled:
                _clear(self.efd)
                self.signalled = False
            return False

    def release(self) -> None:
        """Close the eventfd; a frame a sender still puts (it took the channel's list before
        the bus left it) is queued without a signal."""
        with self.mutex:
            efd, self.efd, self.signalled = self.efd, -1, False
        if efd >= 0:
            os.close(efd)


class SignalledVirtualBus(VirtualBus):
    """python-can's virtual bus with :meth:`fileno`, :meth:`take_all`, :meth:`send_frame` and
    a cheaper :meth:`send` (the module docstring); :func:`open_signalled` opens one."""

    rx: SignalledQueue  #: this bus's receive queue

    def attach(self) -> bool:
        """Give the receive queue its eventfd; False if python-can's bus is built otherwise."""
        if type(getattr(self, "queue", None)) is not queue.Queue or not isinstance(
                getattr(self, "channel", None), list):
            return False
        self.rx = SignalledQueue.attach(self.queue)
        return True

    def fileno(self) -> int:
        """The eventfd, readable while a frame is queued (:class:`SignalledQueue`)."""
        return self.rx.efd

    def take_all(self, max_items: int) -> list[can.Message]:
        """Up to ``max_items`` queued messages without waiting, oldest first; the eventfd
        cleared once none is left."""
        self._check_if_open()
        return self.rx.take_all(max_items)

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        # python-can's recv() on this bus: a select on the eventfd, not a wait in the queue
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            got = self.take_all(1)
            if got:
                return got[0], False
            left = None if deadline is None else deadline - time.monotonic()
            if left is not None and left <= 0.0:
                return None, False
            select.select((self.rx.efd,), (), (), left)

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        """python-can's ``VirtualBus.send``, each receiver's copy built directly."""
        self._check_if_open()
        timestamp = msg.timestamp if self.preserve_timestamps else time.time()
        if not self._deliver(timestamp, msg.arbitration_id, bytes(msg.data), msg.dlc,
                             timeout, msg.is_extended_id, msg.is_remote_frame,
                             msg.is_error_frame, msg.is_fd, msg.bitrate_switch,
                             msg.error_state_indicator):
            raise can.CanOperationError("Could not send message to one or more recipients")

    def send_frame(self, can_id: int, data: bytes) -> bool:
        """A classic 11-bit data frame, as :meth:`send` of its ``can.Message`` with timeout 0
        would deliver it, without that message; False if a receiver's queue was full."""
        self._check_if_open()
        return self._deliver(time.time(), can_id, data, len(data), 0.0)

    def _deliver(self, timestamp: float, arbitration_id: int, data: bytes, dlc: int,
                 timeout: float | None, is_extended_id: bool = False,
                 is_remote_frame: bool = False, is_error_frame: bool = False,
                 is_fd: bool = False, bitrate_switch: bool = False,
                 error_state_indicator: bool = False) -> bool:
        own = self.queue
        channel = self.channel_id
        all_sent = True
        # a snapshot: a bus opened or closed meanwhile must not make the loop skip a receiver
        for bus_queue in tuple(self.channel):
            if bus_queue is own and not self.receive_own_messages:
                continue
            # each message makes its own bytearray of the (immutable) payload
            copy = can.Message(
                timestamp=timestamp, arbitration_id=arbitration_id,
                is_extended_id=is_extended_id, is_remote_frame=is_remote_frame,
                is_error_frame=is_error_frame, channel=channel, dlc=dlc,
                data=data, is_fd=is_fd, is_rx=bus_queue is not own,
                bitrate_switch=bitrate_switch, error_state_indicator=error_state_indicator,
            )
            if type(bus_queue) is SignalledQueue and (timeout == 0.0 or not bus_queue.maxsize):
                all_sent = bus_queue.offer(copy) and all_sent
                continue
            try:
                bus_queue.put(copy, block=True, timeout=timeout)
            except queue.Full:
                all_sent = False
        return all_sent

    def shutdown(self) -> None:
        super().shutdown()  # off the channel's list first: no new sender finds the queue
        rx: Any = getattr(self, "rx", None)
        if rx is not None:
            rx.release()


def open_signalled(channel: str, rx_queue_size: int = 0) -> SignalledVirtualBus | None:
    """A :class:`SignalledVirtualBus` on ``channel``, or None (nothing left open) where this
    python-can's virtual bus is not built as it expects."""
    bus = SignalledVirtualBus(channel=channel, receive_own_messages=False,
                              rx_queue_size=rx_queue_size)
    if not bus.attach():
        bus.shutdown()
        return None
    return bus
