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
    """python-can's virtual bus with :meth:`fileno`, :meth:`take` and a cheaper :meth:`send`
    (the module docstring); :func:`open_signalled` opens one."""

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

    def take(self) -> can.Message | None:
        """The next queued message without waiting; None, with the eventfd cleared, if none."""
        self._check_if_open()
        rx = self.rx
        while rx.queue or rx.settle():
            try:
                return rx.get_nowait()
            except queue.Empty:  # another reader of this bus took it
                continue
        return None

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        """python-can's ``VirtualBus.send``, each receiver's copy built directly."""
        self._check_if_open()
        timestamp = msg.timestamp if self.preserve_timestamps else time.time()
        own = self.queue
        all_sent = True
        # a snapshot: a bus opened or closed meanwhile must not make the loop skip a receiver
        for bus_queue in tuple(self.channel):
            if bus_queue is own and not self.receive_own_messages:
                continue
            copy = can.Message(
                timestamp=timestamp, arbitration_id=msg.arbitration_id,
                is_extended_id=msg.is_extended_id, is_remote_frame=msg.is_remote_frame,
                is_error_frame=msg.is_error_frame, channel=self.channel_id, dlc=msg.dlc,
                data=bytearray(msg.data), is_fd=msg.is_fd, is_rx=bus_queue is not own,
                bitrate_switch=msg.bitrate_switch,
                error_state_indicator=msg.error_state_indicator,
            )
            try:
                bus_queue.put(copy, block=True, timeout=timeout)
            except queue.Full:
                all_sent = False
        if not all_sent:
            raise can.CanOperationError("Could not send message to one or more recipients")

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
