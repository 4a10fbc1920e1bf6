"""Why a cycle was late, and the garbage collector kept out of the 1 kHz path.

:class:`Attribution` samples, once per cycle at its end, what the kernel and the interpreter
say about the loop's thread: garbage-collector runs and their duration (``gc.callbacks``),
minor and major page faults and involuntary context switches (``getrusage(RUSAGE_THREAD)``),
the thread's time on the CPU and waiting on the run queue (``/proc/thread-self/schedstat``,
where the kernel has it) and the host's steal time (``/proc/stat``, every
:data:`STEAL_EVERY` cycles and after every late cycle; the kernel reports it in 10 ms ticks).
A cycle is *late* when it woke, or ended past the next deadline, by :data:`LATE_NS` or more;
its likely cause (:class:`Cause`, decided from what changed since the previous cycle's end) is
counted, and logged in one line (at most one line per cause per :data:`LOG_INTERVAL_S`, the
next one saying how many were not logged). The cost is about
2 us per cycle (two system calls), and nothing that outlives the cycle is allocated.

:class:`GcPolicy` removes the collector's own stalls from RUNNING: when the daemon is made
and again at arm (the boards are still disabled) a full collection, then ``gc.freeze()``
(the start-up objects move to the permanent generation and are never scanned again); while
RUNNING automatic collection is off and the loop collects the young generations itself,
after the cycle's torque frames are sent, each collection bounded by the generation's
threshold (700 objects by default, 0.02-0.09 ms measured); the old generation is collected
only outside RUNNING (automatic collection is back on there).
"""

from __future__ import annotations

import contextlib
import dataclasses
import enum
import gc
import logging
import os
import resource
import threading
import time
import weakref
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

log = logging.getLogger(__name__)

#: A cycle that woke, or ended past the next deadline, this late (ns) is a late cycle.
LATE_NS = 1_000_000
#: Late cycles this late or later are kept one by one (see :attr:`Attribution.stalls`).
STALL_NS = 5_000_000
#: At most this many stalls are kept (all are counted).
MAX_STALLS = 1000
#: Cycles between two readings of the steal time (it is reported in 10 ms ticks).
STEAL_EVERY = 10
#: At most one log line about late cycles of one cause per this many seconds.
LOG_INTERVAL_S = 1.0
#: This many minor page faults in one cycle are a cause (memory touched for the first time).
MINOR_FAULTS_MIN = 100

_USER_HZ = os.sysconf("SC_CLK_TCK") if hasattr(os, "sysconf") else 100
_NS_PER_TICK = 1_000_000_000 // _USER_HZ


class Cause(enum.IntEnum):
    """The likely cause of a late cycle, first match in this order."""

    GC = 0  # a garbage collection (in any thread) took at least half of the delay
    MAJOR_FAULT = 1  # a page had to be read from disk
    STEAL = 2  # the host ran something else on our virtual CPU (steal time advanced)
    MINOR_FAULTS = 3  # many pages touched for the first time (memory not locked, pre-faulted)
    PREEMPTED = 4  # runnable but another task ran: run-queue wait or involuntary switches
    ON_CPU = 5  # the thread was on the CPU: its own work, or a host stall the guest cannot see
    OFF_CPU = 6  # neither running nor runnable: the GIL or a lock held by another thread
    UNKNOWN = 7  # the kernel reports no per-thread scheduler times (no schedstat)


CAUSES = tuple(c.name.lower() for c in Cause)


@dataclass(frozen=True, slots=True)
class LateCycle:
    """One late cycle and what changed since the end of the cycle before it."""

    cycle: int
    t_ns: int  # its wake-up, since the loop's start
    delay_ns: int  # how late it woke, or ended past the next deadline
    lateness_ns: int
    cause: Cause
    gc_ns: int
    gc_generation: int  # the oldest generation collected (-1: none)
    minor_faults: int
    major_faults: int
    involuntary_switches: int
    run_ns: int  # on the CPU (-1: unknown)
    wait_ns: int  # runnable, waiting on the run queue (-1: unknown)
    steal_ns: int  # the host's steal time, all CPUs, 10 ms resolution (-1: unknown)
    window_ns: int  # wall time the figures cover
    end_ns: int  # the end of that window (the cycle's end), since the loop's start

    def as_dict(self) -> dict[str, Any]:
        return {"cycle": self.cycle, "t_s": round(self.t_ns * 1e-9, 4),
                "delay_ms": round(self.delay_ns / 1e6, 3),
                "lateness_ms": round(self.lateness_ns / 1e6, 3), "cause": self.cause.name.lower(),
                "gc_ms": round(self.gc_ns / 1e6, 3), "gc_generation": self.gc_generation,
                "minor_faults": self.minor_faults, "major_faults": self.major_faults,
                "involuntary_switches": self.involuntary_switches,
                "run_ms": None if self.run_ns < 0 else round(self.run_ns / 1e6, 3),
                "wait_ms": None if self.wait_ns < 0 else round(self.wait_ns / 1e6, 3),
                "steal_ms": None if self.steal_ns < 0 else round(self.steal_ns / 1e6, 1),
                "window_ms": round(self.window_ns / 1e6, 3),
                "end_s": round(self.end_ns * 1e-9, 4)}

    def describe(self) -> str:
        parts = [f"gc {self.gc_ns / 1e6:.1f} ms (gen {self.gc_generation})"
                 if self.gc_generation >= 0 else "no gc",
                 f"page faults {self.minor_faults} minor / {self.major_faults} major",
                 f"{self.involuntary_switches} involuntary switches"]
        if self.run_ns >= 0:
            parts.append(f"on CPU {self.run_ns / 1e6:.1f} ms,"
                         f" run queue {self.wait_ns / 1e6:.1f} ms")
        if self.steal_ns >= 0:
            parts.append(f"steal {self.steal_ns / 1e6:.0f} ms")
        return (f"cycle {self.cycle} {self.delay_ns / 1e6:.1f} ms late, likely"
                f" {self.cause.name.lower()}: " + ", ".join(parts)
                + f" over {self.window_ns / 1e6:.1f} ms")


def read_steal_ns(fd: int) -> int:
    """All CPUs' steal time (ns) from an open ``/proc/stat`` (8th field of its ``cpu`` line)."""
    line = os.pread(fd, 128, 0).split(b"\n", 1)[0].split()
    return int(line[8]) * _NS_PER_TICK if len(line) > 8 else -1


def _open(path: str) -> int:
    try:
        return os.open(path, os.O_RDONLY | os.O_CLOEXEC)
    except OSError:
        return -1


class GcMonitor:
    """Collections by generation (all, and while RUNNING) and their time, from ``gc.callbacks``.

    The callback holds the monitor weakly and removes itself once the monitor is gone, so a
    daemon that is dropped without :meth:`close` leaves nothing behind in ``gc.callbacks``.
    """

    def __init__(self) -> None:
        self.runs = [0, 0, 0]
        self.runs_running = [0, 0, 0]
        self.total_ns = [0, 0, 0]
        self.max_ns = [0, 0, 0]
        self.running = False
        #: collection time and oldest generation since :meth:`take_window` last ran
        self.window_ns = 0
        self.window_gen = -1
        self._t0 = 0
        ref = weakref.ref(self)

        def callback(phase: str, info: dict[str, int]) -> None:
            me = ref()
            if me is None:
                gc.callbacks.remove(callback)
            elif phase == "start":
                me._t0 = time.monotonic_ns()
            else:
                me._stop(info["generation"])

        self._callback: Callable[[str, dict[str, int]], None] | None = callback
        gc.callbacks.append(callback)

    def _stop(self, gen: int) -> None:
        dt = time.monotonic_ns() - self._t0
        self.runs[gen] += 1
        self.total_ns[gen] += dt
        self.max_ns[gen] = max(self.max_ns[gen], dt)
        if self.running:
            self.runs_running[gen] += 1
        self.window_ns += dt
        self.window_gen = max(self.window_gen, gen)

    def take_window(self) -> tuple[int, int]:
        """Collection time (ns) and oldest generation since the last call; then reset."""
        ns, gen = self.window_ns, self.window_gen
        if gen >= 0:
            self.window_ns, self.window_gen = 0, -1
        return ns, gen

    def close(self) -> None:
        if self._callback is not None:
            with contextlib.suppress(ValueError):
                gc.callbacks.remove(self._callback)
            self._callback = None

    def as_dict(self) -> dict[str, Any]:
        return {"runs": list(self.runs), "runs_while_running": list(self.runs_running),
                "total_ms": [round(v / 1e6, 3) for v in self.total_ns],
                "max_ms": [round(v / 1e6, 3) for v in self.max_ns],
                "automatic": gc.isenabled()}


class Attribution:
    """Late cycles of one loop, each with its likely cause (see the module docstring).

    :meth:`end_cycle` is called by the loop's own thread at the end of every cycle; the
    per-thread files are opened on its first call, in that thread.
    """

    def __init__(self, period_ns: int, *, late_ns: int = LATE_NS, stall_ns: int = STALL_NS,
                 log_interval_s: float = LOG_INTERVAL_S, steal_path: str = "/proc/stat"):
        self.period_ns = period_ns
        self.late_ns = late_ns
        self.stall_ns = stall_ns
        self.gc = GcMonitor()
        self.by_cause = [0] * len(Cause)
        self.late_cycles = 0
        self.stalls: list[LateCycle] = []
        self.stalls_dropped = 0
        self.worst: LateCycle | None = None
        self._log_interval_ns = int(log_interval_s * 1e9)
        self._logged_at_ns = [-(1 << 62)] * len(Cause)
        self._unlogged = [0] * len(Cause)
        self._steal_path = steal_path
        self._sched_fd = -2  # -2: not opened yet; -1: not available
        self._steal_fd = -2
        self._n = 0
        self._t = 0
        self._minflt = self._majflt = self._nivcsw = 0
        self._run = self._wait = 0
        self._steal = -1
        self._finalizer: weakref.finalize[Any, Any] | None = None

    def _open(self) -> None:
        self._sched_fd = _open(f"/proc/self/task/{threading.get_native_id()}/schedstat")
        self._steal_fd = _open(self._steal_path)
        self._finalizer = weakref.finalize(self, _close_fds, (self._sched_fd, self._steal_fd))
        self._steal = read_steal_ns(self._steal_fd) if self._steal_fd >= 0 else -1

    def _sched(self) -> tuple[int, int]:
        if self._sched_fd < 0:
            return -1, -1
        f = os.pread(self._sched_fd, 64, 0).split()
        return int(f[0]), int(f[1])

    def end_cycle(self, cycle: int, deadline_ns: int, wake_ns: int, end_ns: int,
                  t0_ns: int = 0) -> None:
        """Take the figures of the cycle that woke at ``wake_ns`` for ``deadline_ns`` and ends
        at ``end_ns`` (the loop's clock; ``t0_ns``: the loop's start, for the reports)."""
        if self._sched_fd == -2:
            self._open()
        ru = resource.getrusage(resource.RUSAGE_THREAD)
        run, wait = self._sched()
        now = time.monotonic_ns()
        lateness = wake_ns - deadline_ns
        delay = max(lateness, end_ns - deadline_ns - self.period_ns)
        self._n += 1
        if delay >= self.late_ns and self._t:
            steal = self._steal
            if self._steal_fd >= 0:
                self._steal = read_steal_ns(self._steal_fd)
            gc_ns, gc_gen = self.gc.take_window()
            self._late(LateCycle(
                cycle=cycle, t_ns=wake_ns - t0_ns, delay_ns=delay, lateness_ns=lateness,
                cause=Cause.UNKNOWN,
                gc_ns=gc_ns, gc_generation=gc_gen, minor_faults=ru.ru_minflt - self._minflt,
                major_faults=ru.ru_majflt - self._majflt,
                involuntary_switches=ru.ru_nivcsw - self._nivcsw,
                run_ns=run - self._run if run >= 0 else -1,
                wait_ns=wait - self._wait if wait >= 0 else -1,
                steal_ns=self._steal - steal if steal >= 0 else -1, window_ns=now - self._t,
                end_ns=end_ns - t0_ns))
        else:
            self.gc.take_window()
            if self._n % STEAL_EVERY == 0 and self._steal_fd >= 0:
                self._steal = read_steal_ns(self._steal_fd)
        self._t = now
        self._minflt, self._majflt, self._nivcsw = ru.ru_minflt, ru.ru_majflt, ru.ru_nivcsw
        self._run, self._wait = run, wait

    def _late(self, rec: LateCycle) -> None:
        rec = dataclasses.replace(rec, cause=classify(rec))
        self.late_cycles += 1
        self.by_cause[rec.cause] += 1
        if self.worst is None or rec.delay_ns > self.worst.delay_ns:
            self.worst = rec
        if rec.delay_ns >= self.stall_ns:
            if len(self.stalls) < MAX_STALLS:
                self.stalls.append(rec)
            else:
                self.stalls_dropped += 1
        now = time.monotonic_ns()
        c = rec.cause
        if now - self._logged_at_ns[c] >= self._log_interval_ns:
            more = f" ({self._unlogged[c]} more with this cause since the last report)" \
                if self._unlogged[c] else ""
            log.warning("late %s%s", rec.describe(), more)
            self._logged_at_ns[c] = now
            self._unlogged[c] = 0
        else:
            self._unlogged[c] += 1

    def counts(self) -> dict[str, int]:
        """Late cycles by cause."""
        return dict(zip(CAUSES, self.by_cause, strict=True))

    def as_dict(self) -> dict[str, Any]:
        return {"late_ms": self.late_ns / 1e6, "late_cycles": self.late_cycles,
                "by_cause": self.counts(),
                "worst": None if self.worst is None else self.worst.as_dict(),
                "stalls_over_ms": self.stall_ns / 1e6, "stalls": len(self.stalls)
                + self.stalls_dropped, "gc": self.gc.as_dict(),
                "schedstat": self._sched_fd >= 0, "steal": self._steal_fd >= 0}

    def close(self) -> None:
        """Stop counting collections and close the files (reopened if a cycle follows)."""
        self.gc.close()
        if self._finalizer is not None:
            self._finalizer()
            self._finalizer = None
        self._sched_fd = self._steal_fd = -2


def _close_fds(fds: tuple[int, ...]) -> None:
    for fd in fds:
        if fd >= 0:
            os.close(fd)


def classify(rec: LateCycle) -> Cause:  # noqa: PLR0911 - one return per cause
    """The likely cause of a late cycle from its figures (first match in :class:`Cause`)."""
    half = rec.delay_ns // 2
    if rec.gc_generation >= 0 and rec.gc_ns >= half:
        return Cause.GC
    if rec.major_faults > 0:
        return Cause.MAJOR_FAULT
    if rec.steal_ns > 0:
        return Cause.STEAL
    if rec.minor_faults >= MINOR_FAULTS_MIN:
        return Cause.MINOR_FAULTS
    if rec.run_ns < 0:
        return Cause.PREEMPTED if rec.involuntary_switches > 0 else Cause.UNKNOWN
    if rec.wait_ns >= half or (rec.involuntary_switches > 0 and rec.wait_ns >= rec.run_ns):
        return Cause.PREEMPTED
    if rec.run_ns >= half:
        return Cause.ON_CPU
    return Cause.OFF_CPU


class GcPolicy:
    """No automatic collection while RUNNING; young ones at the loop's safe point instead.

    :meth:`prepare` (when the daemon is made, and at arm): a full collection, then
    ``gc.freeze()``. :meth:`running` on
    entering RUNNING turns automatic collection off, and on leaving RUNNING back on (if it was
    on before). :meth:`safe_point` (after the cycle's torque frames are sent): a collection of
    generation 0 once its count reaches the threshold, of generation 1 once that one's does;
    each scans at most a threshold's worth of objects (``gc.get_threshold()``), and the
    old generation is left alone until RUNNING ends.
    """

    def __init__(self) -> None:
        self.active = False
        self._was_enabled = gc.isenabled()
        self.prepared = 0
        self.safe_collections = [0, 0]
        #: Objects frozen by the first :meth:`prepare` (``gc.get_freeze_count()`` walks the
        #: whole permanent generation, some 20 ms: it is read then, outside the loop, never
        #: again; a status answer inside the loop must not pay it).
        self.frozen_objects = -1

    def prepare(self) -> None:
        gc.collect()
        gc.freeze()
        if self.prepared == 0:
            self.frozen_objects = gc.get_freeze_count()
        self.prepared += 1

    def running(self, on: bool) -> None:
        if on and not self.active:
            self._was_enabled = gc.isenabled()
            gc.disable()
            self.active = True
        elif not on and self.active:
            if self._was_enabled:
                gc.enable()
            self.active = False

    def safe_point(self) -> None:
        if not self.active:
            return
        c0, c1, _ = gc.get_count()
        t0, t1, _ = gc.get_threshold()
        if c1 >= t1:
            gc.collect(1)
            self.safe_collections[1] += 1
        elif c0 >= t0:
            gc.collect(0)
            self.safe_collections[0] += 1

    def as_dict(self) -> dict[str, Any]:
        return {"prepared": self.prepared, "active": self.active,
                "safe_point_collections": list(self.safe_collections),
                "frozen_objects": self.frozen_objects}
