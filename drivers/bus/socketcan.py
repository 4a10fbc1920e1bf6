"""SocketCAN directly: a nonblocking ``AF_CAN`` / ``CAN_RAW`` socket, without python-can.

The default for ``interface="socketcan"``: it skips python-can's :class:`can.Message` objects,
the cost that matters at 1 kHz (``drivers/README.md``).
"""

from __future__ import annotations

import errno
import logging
import select
import socket
import struct
import time
from collections.abc import Sequence
from typing import Final

from drivers.bus.base import (
    CAN_EFF_FLAG,
    CAN_ERR_FLAG,
    CAN_ERR_MASK,
    CAN_RTR_FLAG,
    CAN_SFF_MASK,
    DRAIN_MAX_FRAMES,
    CanBus,
    CanFilter,
    RxFrame,
    check_frame,
    interpret_error_frame,
)
from drivers.bus.netdev import check_interface, down_error, sysfs_link_frames, up_hint
from tdarc_hil.base.errors import BusError, InterfaceDownError

log = logging.getLogger(__name__)

# linux/can/raw.h (socket exposes some of them, not all Python builds do)
SOL_CAN_RAW: Final = getattr(socket, "SOL_CAN_RAW", 101)
CAN_RAW_FILTER: Final = getattr(socket, "CAN_RAW_FILTER", 1)
CAN_RAW_ERR_FILTER: Final = getattr(socket, "CAN_RAW_ERR_FILTER", 2)
CAN_RAW_LOOPBACK: Final = getattr(socket, "CAN_RAW_LOOPBACK", 3)
CAN_RAW_RECV_OWN_MSGS: Final = getattr(socket, "CAN_RAW_RECV_OWN_MSGS", 4)

# struct can_frame: | 0-3 can_id u32 (host order, with flags) | 4 len u8 | 5 pad | 6 res0 |
#                   | 7 len8_dlc | 8-15 data[8] |
_CAN_FRAME: Final = struct.Struct("=IB3x8s")
_CAN_FRAME_SIZE: Final = _CAN_FRAME.size  # 16
# struct can_filter: | can_id u32 | can_mask u32 |
_CAN_FILTER: Final = struct.Struct("=II")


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
            return down_error(self.channel, f"{action} failed with ENETDOWN")
        if err.errno in (errno.ENODEV, errno.ENXIO):
            return InterfaceDownError(
                f"{self.channel} disappeared ({action} failed: {err.strerror});"
                f" {up_hint(self.channel)}"
            )
        return BusError(f"{action} on {self.channel} failed: {err.strerror} (errno {err.errno})")

    def send(self, can_id: int, data: bytes) -> bool:
        if self._closed:
            raise self._closed_error()
        if not 0 <= can_id <= CAN_SFF_MASK or len(data) > 8:
            check_frame(can_id, data)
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
            frame = self._data(raw)
            if frame is None:
                if deadline_ns:
                    left_s = (deadline_ns - stamp_ns) * 1e-9
                continue
            self.stats.rx_frames += 1
            return RxFrame(frame[0], frame[1], stamp_ns)

    def drain(self, max_frames: int = DRAIN_MAX_FRAMES) -> list[RxFrame]:
        """The data frames already queued, at most ``max_frames`` reads (error frames count: a
        flood of them cannot hold the caller); one receive time for the batch, read after it
        (a clock reading is a system call on some hosts: inside User-Mode Linux, 10-90 us)."""
        if self._closed:
            raise self._closed_error()
        recv, data = self._sock.recv, self._data
        frames: list[tuple[int, bytes]] = []
        for _ in range(max_frames):
            try:
                raw = recv(_CAN_FRAME_SIZE)
            except BlockingIOError:
                break
            except OSError as err:
                raise self._os_error("recv", err) from err
            frame = data(raw)
            if frame is not None:
                frames.append(frame)
        if not frames:
            return []
        self.stats.rx_frames += len(frames)
        stamp_ns = time.monotonic_ns()
        return [RxFrame(can_id, data, stamp_ns) for can_id, data in frames]

    def _data(self, raw: bytes) -> tuple[int, bytes] | None:
        """A read ``struct can_frame`` as (id, data) of a data frame, or None: an error frame
        (the state and counters follow it), an RTR or extended frame (counted, dropped)."""
        can_id, length, payload = _CAN_FRAME.unpack(raw)
        if can_id & (CAN_ERR_FLAG | CAN_RTR_FLAG | CAN_EFF_FLAG):
            self._other_frame(can_id, payload)
            return None
        return can_id, payload[:length]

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
