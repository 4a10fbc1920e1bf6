"""Stall witnesses: one tiny process per CPU that says when the CPU itself was not available.

A witness is a separate process pinned to one CPU under ``SCHED_FIFO`` 99 (above the loop),
with its memory locked and its garbage collector off; it sleeps to absolute deadlines
:data:`PERIOD_NS` apart (not a divisor of the loop's millisecond, so that its wake-ups drift
across the loop's phase instead of landing on the loop's own wake-up every time) and
notes every wake-up later than :data:`NOTE_NS`, with the steal time of its CPU (``/proc/stat``)
before and after. It shares nothing with the daemon: no GIL, no collector, no allocation in its
loop. So when the daemon's loop stalls and the witness of a CPU stalled at the same moment by a
similar amount, the CPU was unavailable to any process of this machine (the host took the
virtual CPU, or the kernel ran something that cannot be preempted): the stall came from
outside the daemon. A stall that no witness saw is the daemon's own (or that of another task
between the loop's priority and 99).

A witness costs about 1 % of a CPU (about 500 wake-ups of some 10 us a second) and, at
priority 99, delays the loop by those microseconds when it wakes on the loop's CPU; a stall of
5 ms or more always spans at least two of its deadlines.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import gc
import multiprocessing
import os
import time
from dataclasses import dataclass
from multiprocessing.connection import Connection
from typing import Any

import numpy as np
from numpy.typing import NDArray

#: The witness's period (ns).
PERIOD_NS = 1_900_000
#: Wake-ups this late (ns) are noted.
NOTE_NS = 500_000
#: At most this many notes per witness (all are counted).
MAX_NOTES = 100_000
_USER_HZ = os.sysconf("SC_CLK_TCK")


def _cpu_steal_ns(fd: int, cpu: int) -> int:
    prefix = f"cpu{cpu} ".encode()
    for line in os.pread(fd, 4096, 0).split(b"\n"):
        if line.startswith(prefix):
            return int(line.split()[8]) * (1_000_000_000 // _USER_HZ)
    return -1


def _witness(cpu: int, priority: int, period_ns: int, conn: Connection, stop: Any) -> None:
    gc.disable()
    os.sched_setaffinity(0, {cpu})
    notes: NDArray[np.int64] = np.zeros((MAX_NOTES, 3), dtype=np.int64)  # wake, late, steal
    sched = "SCHED_OTHER"
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
        sched = f"SCHED_FIFO {priority}"
    except OSError:
        pass
    libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
    locked = libc.mlockall(3) == 0
    libc.prctl(29, 1, 0, 0, 0)  # timer slack 1 ns
    stat = os.open("/proc/stat", os.O_RDONLY)
    conn.send(("ready", sched, locked))
    n = dropped = wakes = 0
    steal = _cpu_steal_ns(stat, cpu)
    deadline = time.monotonic_ns() + period_ns
    t_begin = deadline
    while not stop.is_set():
        remaining = deadline - time.monotonic_ns()
        if remaining > 0:
            time.sleep(remaining * 1e-9)
        wake = time.monotonic_ns()
        wakes += 1
        late = wake - deadline
        if late >= NOTE_NS:
            now_steal = _cpu_steal_ns(stat, cpu)
            if n < MAX_NOTES:
                notes[n] = (deadline, late, now_steal - steal)
                n += 1
            else:
                dropped += 1
            steal = now_steal
        elif wakes % 10 == 0:
            steal = _cpu_steal_ns(stat, cpu)
        deadline += period_ns
        if deadline < wake:  # skip what was missed, no burst
            deadline += ((wake - deadline) // period_ns + 1) * period_ns
    conn.send(("done", notes[:n].tobytes(), dropped, wakes, time.monotonic_ns() - t_begin))
    conn.close()


@dataclass
class WitnessReport:
    cpu: int
    scheduling: str
    mlockall: bool
    wakes: int
    seconds: float
    notes: NDArray[np.int64]  # (n, 3): deadline ns (CLOCK_MONOTONIC), lateness ns, steal ns
    dropped: int

    def as_dict(self) -> dict[str, Any]:
        late = self.notes[:, 1] if self.notes.size else np.zeros(0, dtype=np.int64)
        return {"cpu": self.cpu, "scheduling": self.scheduling, "mlockall": self.mlockall,
                "wakes": self.wakes, "seconds": round(self.seconds, 3),
                "late_over_0.5ms": int(late.size) + self.dropped,
                "late_over_1ms": int((late >= 1_000_000).sum()),
                "late_over_5ms": int((late >= 5_000_000).sum()),
                "max_late_ms": round(float(late.max()) / 1e6, 3) if late.size else 0.0,
                "steal_in_late_wakeups_ms": round(float(self.notes[:, 2].clip(0).sum()) / 1e6, 1)
                if self.notes.size else 0.0}


class Witnesses:
    """One witness process per CPU (see the module docstring); :meth:`stop` collects them."""

    def __init__(self, cpus: tuple[int, ...] | None = None, *, priority: int = 99,
                 period_ns: int = PERIOD_NS):
        ctx = multiprocessing.get_context("spawn")
        self._stop = ctx.Event()
        self._procs: list[tuple[int, Any, Connection]] = []
        self.started: dict[int, tuple[str, bool]] = {}
        for cpu in sorted(cpus if cpus is not None else os.sched_getaffinity(0)):
            parent, child = ctx.Pipe(duplex=False)
            proc = ctx.Process(target=_witness, name=f"stall-witness-{cpu}",
                               args=(cpu, priority, period_ns, child, self._stop), daemon=True)
            proc.start()
            child.close()
            self._procs.append((cpu, proc, parent))
        for cpu, _, conn in self._procs:
            if conn.poll(30.0):
                _, sched, locked = conn.recv()
                self.started[cpu] = (sched, locked)

    def pids(self) -> list[int]:
        return [proc.pid for _, proc, _ in self._procs if proc.pid is not None]

    def stop(self) -> list[WitnessReport]:
        self._stop.set()
        out = []
        for cpu, proc, conn in self._procs:
            if conn.poll(10.0):
                _, raw, dropped, wakes, span_ns = conn.recv()
                sched, locked = self.started.get(cpu, ("?", False))
                notes = np.frombuffer(raw, dtype=np.int64).reshape(-1, 3).copy()
                out.append(WitnessReport(cpu, sched, locked, wakes, span_ns * 1e-9, notes,
                                         dropped))
            proc.join(5.0)
            if proc.is_alive():
                proc.kill()
                proc.join()
            conn.close()
        self._procs = []
        return out


def overlap(reports: list[WitnessReport], start_ns: int, end_ns: int) -> dict[str, Any]:
    """What the witnesses saw between ``start_ns`` and ``end_ns`` (CLOCK_MONOTONIC).

    A witness note covers ``[deadline, deadline + lateness]``; per CPU the largest lateness of
    a note that intersects the interval, and the steal noted with it.
    """
    per_cpu: dict[str, Any] = {}
    for rep in reports:
        if rep.notes.size == 0:
            per_cpu[str(rep.cpu)] = {"late_ms": 0.0, "steal_ms": 0.0}
            continue
        d, late, steal = rep.notes[:, 0], rep.notes[:, 1], rep.notes[:, 2]
        hit = (d < end_ns) & (d + late > start_ns)
        per_cpu[str(rep.cpu)] = {
            "late_ms": round(float(late[hit].max()) / 1e6, 3) if hit.any() else 0.0,
            "steal_ms": round(float(steal[hit].clip(0).sum()) / 1e6, 1) if hit.any() else 0.0}
    return per_cpu
