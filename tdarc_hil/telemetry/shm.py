"""A single-producer single-consumer ring of fixed-size records in POSIX shared memory.

The control loop writes one record per cycle; a worker process reads them. The layout of one
segment (``multiprocessing.shared_memory``)::

    offset 0     64-byte header, 8 little-endian uint64 words:
                   [0] magic ("TDARCRNG" as an integer)   [1] capacity (records, power of 2)
                   [2] record size (bytes)                [3] head: records ever written
                   [4] tail: records ever read            [5] dropped: records refused (full)
                   [6] stop: the producer has finished    [7] user word (the telemetry
                                                              ring: Unix time of t_ns = 0)
    offset 64    capacity records of the ring's numpy structured dtype; record ``k`` lives in
                 slot ``k % capacity``, and its first field ``seq`` holds ``k``.

Only the producer writes ``head``, ``dropped`` and ``stop``; only the consumer writes ``tail``.
The producer never blocks: when ``head - tail == capacity`` it counts a drop and returns. The
producer writes a record and then advances ``head``; the consumer reads ``head``, copies the
records below it and then advances ``tail``. On x86-64 (total store order) the stores become
visible in program order; the consumer also checks each record's ``seq`` and stops at the
first one that does not match, so a torn read on a weaker memory model is retried, not used.
"""

from __future__ import annotations

import contextlib
from multiprocessing import shared_memory
from typing import Any

import numpy as np
from numpy.typing import NDArray

from tdarc_hil.base.errors import RingError

MAGIC = int.from_bytes(b"TDARCRNG", "little")
HEADER_BYTES = 64
_MAGIC, _CAPACITY, _RECORD, HEAD, TAIL, DROPPED, STOP, USER = range(8)


class ShmRing:
    """One SPSC ring over a shared-memory segment (see the module docstring).

    Parameters
    ----------
    dtype
        Record type; its first field must be ``seq`` (uint64).
    capacity
        Records in the ring, a power of two (producer side; the consumer reads it).
    name
        Attach to this existing segment (consumer side); ``None`` creates a new one.
    """

    def __init__(self, dtype: np.dtype[Any], capacity: int = 0, *, name: str | None = None):
        if dtype.names is None or dtype.names[0] != "seq":
            raise RingError(f"ring dtype {dtype} must start with a 'seq' field")
        self.dtype = dtype
        self.owner = name is None
        if self.owner:
            if capacity < 2 or capacity & (capacity - 1):
                raise RingError(f"ring capacity {capacity} must be a power of two >= 2")
            size = HEADER_BYTES + capacity * dtype.itemsize
            from tdarc_hil.base.stopsignals import start_resource_tracker

            start_resource_tracker()  # before the segment registers with it
            try:
                self._shm = shared_memory.SharedMemory(create=True, size=size)
            except OSError as err:  # /dev/shm full, a file-size limit
                raise RingError(f"shared-memory ring of {size} bytes cannot be made:"
                                f" {err.strerror} (is /dev/shm full?)") from err
        else:
            try:
                self._shm = shared_memory.SharedMemory(name=name)
            except FileNotFoundError as err:
                raise RingError(f"shared-memory ring {name!r} does not exist"
                                " (was the daemon stopped?)") from err
        self.name = self._shm.name
        self.header: NDArray[np.uint64] = np.ndarray(
            (8,), dtype="<u8", buffer=self._shm.buf)
        if self.owner:
            self.header[:] = 0
            self.header[_CAPACITY] = capacity
            self.header[_RECORD] = dtype.itemsize
            self.header[_MAGIC] = MAGIC
        elif int(self.header[_MAGIC]) != MAGIC or int(self.header[_RECORD]) != dtype.itemsize:
            got = int(self.header[_RECORD])
            self._release()
            raise RingError(f"shared-memory segment {name!r} is not a ring of {dtype.itemsize}"
                            f"-byte records (record size {got})")
        self.capacity = int(self.header[_CAPACITY])
        self.mask = self.capacity - 1
        self.records: NDArray[Any] = np.ndarray(
            (self.capacity,), dtype=dtype, buffer=self._shm.buf, offset=HEADER_BYTES)
        self._closed = False

    # -- producer -------------------------------------------------------------------------

    def push(self, record: NDArray[Any] | tuple[Any, ...]) -> bool:
        """Write one record (its ``seq`` is set here); False, counted as a drop, if full.

        Convenient, not fast: the control loop's sink writes fields in place instead.
        """
        head = int(self.header[HEAD])
        if head - int(self.header[TAIL]) >= self.capacity:
            self.header[DROPPED] += 1
            return False
        slot = head & self.mask
        self.records[slot] = record
        self.records["seq"][slot] = head
        self.header[HEAD] = head + 1
        return True

    def finish(self) -> None:
        """Tell the consumer that nothing more will be written."""
        self.header[STOP] = 1

    # -- consumer -------------------------------------------------------------------------

    @property
    def head(self) -> int:
        return int(self.header[HEAD])

    @property
    def tail(self) -> int:
        return int(self.header[TAIL])

    @property
    def dropped(self) -> int:
        return int(self.header[DROPPED])

    @property
    def stopped(self) -> bool:
        return bool(self.header[STOP])

    def pending(self) -> int:
        return self.head - self.tail

    def pop(self, max_records: int) -> NDArray[Any]:
        """Copy out up to ``max_records`` records in order and release their slots."""
        tail = self.tail
        n = min(self.head - tail, max_records)
        if n <= 0:
            return np.empty(0, dtype=self.dtype)
        first = tail & self.mask
        if first + n <= self.capacity:
            out = self.records[first:first + n].copy()
        else:
            k = self.capacity - first
            out = np.concatenate((self.records[first:], self.records[: n - k]))
        good = out["seq"] == np.arange(tail, tail + n, dtype=np.uint64)
        if not good.all():  # a record not yet fully visible: take what precedes it
            n = int(np.argmin(good))
            out = out[:n]
        self.header[TAIL] = tail + n
        return out

    # -- lifecycle ------------------------------------------------------------------------

    def _release(self) -> None:
        # the numpy views must go before the mapping can be closed
        self.header = np.zeros(8, dtype="<u8")
        self.records = np.zeros(0, dtype=self.dtype)
        self._shm.close()

    def close(self) -> None:
        """Unmap the segment (and unlink it, on the side that created it); safe twice."""
        if self._closed:
            return
        self._closed = True
        self._release()
        if self.owner:
            with contextlib.suppress(FileNotFoundError):
                self._shm.unlink()

    def __enter__(self) -> ShmRing:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
