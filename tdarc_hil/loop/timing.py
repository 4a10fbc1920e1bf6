"""Loop timing: the clocks the loop runs on and windowed statistics of its timing.

Time is integer nanoseconds on CLOCK_MONOTONIC. :class:`MonotonicClock` sleeps to absolute
deadlines (``time.sleep`` to shortly before the deadline, then an optional spin);
:class:`SimulatedClock` is the lock-step clock: "sleeping" just advances simulated time, so the
same loop code runs back to back on simulated time.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray


class MonotonicClock:
    """CLOCK_MONOTONIC with absolute-deadline sleeps.

    Parameters
    ----------
    spin_ns : int
        Sleep until this long before a deadline, then busy-wait the rest (0: sleep only).
    """

    simulated = False

    def __init__(self, spin_ns: int = 0):
        self.spin_ns = spin_ns

    def now_ns(self) -> int:
        return time.monotonic_ns()

    def sleep_until(self, deadline_ns: int) -> int:
        """Return the wake-up time, as close after ``deadline_ns`` as the kernel allows."""
        remaining = deadline_ns - time.monotonic_ns() - self.spin_ns
        if remaining > 0:
            time.sleep(remaining * 1e-9)
        now = time.monotonic_ns()
        while now < deadline_ns:
            now = time.monotonic_ns()
        return now


class SimulatedClock:
    """Lock-step time: starts at 0 and jumps to each deadline when the loop "sleeps"."""

    simulated = True

    def __init__(self) -> None:
        self._now_ns = 0

    def now_ns(self) -> int:
        return self._now_ns

    def sleep_until(self, deadline_ns: int) -> int:
        self._now_ns = max(self._now_ns, deadline_ns)
        return self._now_ns


Clock = MonotonicClock | SimulatedClock


@dataclass(frozen=True, slots=True)
class Percentiles:
    """p50/p99/p99.9/max of a window, in microseconds."""

    count: int
    p50_us: float
    p99_us: float
    p999_us: float
    max_us: float

    def as_dict(self) -> dict[str, float]:
        return {"count": self.count, "p50_us": self.p50_us, "p99_us": self.p99_us,
                "p999_us": self.p999_us, "max_us": self.max_us}


def percentiles_of(values_ns: NDArray[np.int64]) -> Percentiles:
    """p50, p99, p99.9 and max in microseconds of samples in ns (zeros for none): numpy's
    linear interpolation on one sort (a quarter of ``np.percentile``'s cost on int64)."""
    if values_ns.size == 0:
        return Percentiles(0, 0.0, 0.0, 0.0, 0.0)
    s = np.sort(values_ns)
    last = s.size - 1
    p = []
    for q in (0.5, 0.99, 0.999):
        x = q * last
        lo = int(x)
        hi = min(lo + 1, last)
        p.append((float(s[lo]) + (x - lo) * (float(s[hi]) - float(s[lo]))) / 1e3)
    return Percentiles(int(values_ns.size), p[0], p[1], p[2], float(s[last]) / 1e3)


class Window:
    """The last ``size`` samples of one timing quantity (ns), kept without allocation."""

    __slots__ = ("_buf", "_i", "_size", "count", "peak_ns")

    def __init__(self, size: int = 10_000):
        self._buf: NDArray[np.int64] = np.zeros(size, dtype=np.int64)
        self._size = size
        self._i = 0
        self.count = 0
        #: the largest value added since :meth:`take_peak` (O(1): for once-a-second reports,
        #: where :meth:`percentiles` would sort the whole window inside the loop)
        self.peak_ns = 0

    def add(self, value_ns: int) -> None:
        i = self._i
        self._buf[i] = value_ns
        i += 1
        self._i = 0 if i == self._size else i
        self.count += 1
        if value_ns > self.peak_ns:  # noqa: PLR1730 - a compare costs less than max() here
            self.peak_ns = value_ns

    def take_peak(self) -> int:
        """The largest value since the last call (0 if none); then start again."""
        peak, self.peak_ns = self.peak_ns, 0
        return peak

    def values_ns(self, last: int | None = None) -> NDArray[np.int64]:
        """The samples held (with ``last``, only the newest ``last`` of them), oldest first
        once the window has wrapped, in arrival order before."""
        size = self._buf.size
        n = min(self.count, size)
        if last is not None and last < n:
            if self.count <= size:
                return self._buf[n - last:n]
            start = (self._i - last) % size
            if start < self._i:
                return self._buf[start:self._i]
            return np.concatenate((self._buf[start:], self._buf[:self._i]))
        return self._buf[:n] if self.count <= size else self._buf.copy()

    def percentiles(self, last: int | None = None) -> Percentiles:
        """p50, p99, p99.9 and max in microseconds, over the window or its newest ``last``."""
        return percentiles_of(self.values_ns(last))

    def reset(self) -> None:
        self._i = 0
        self.count = 0
        self.peak_ns = 0
