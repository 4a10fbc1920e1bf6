"""Real-time census: which other processes ran under a real-time policy at the loop's priority.

A stall witness (:mod:`benchmarks.witness`) runs above the loop, at ``SCHED_FIFO`` 99, so it
does not see a task that runs at the loop's own priority or between the two: under
``SCHED_FIFO`` such a task keeps the CPU until it blocks, and the loop waits on the run queue.
On a shared machine other people's benchmarks and tests may run at ``SCHED_FIFO`` 80 too.
The census is a separate process under normal scheduling that reads every task's
``/proc/<pid>/task/<tid>/stat`` every :data:`PERIOD_S` and notes each real-time task at or
above a priority, outside the processes it is told to ignore, whose CPU time grew since the
previous reading (in 10 ms ticks). A stall that no witness saw and during which such a task
ran was most likely that task's doing.
"""

from __future__ import annotations

import multiprocessing
import os
import time
from dataclasses import dataclass
from multiprocessing.connection import Connection
from typing import Any

from tdarc_hil.bench.host import rt_tasks

#: Seconds between two readings of /proc.
PERIOD_S = 0.25
_NS_PER_TICK = 1_000_000_000 // os.sysconf("SC_CLK_TCK")


def _census(min_priority: int, ignore: list[int], conn: Connection, stop: Any) -> None:
    ignore_set = {*ignore, os.getpid()}
    notes: list[tuple[int, int, int, int, str, int, int]] = []
    prev = rt_tasks(min_priority, ignore_set)
    t_prev = time.monotonic_ns()
    conn.send("ready")
    while not stop.wait(PERIOD_S):
        now_tasks = rt_tasks(min_priority, ignore_set)
        t = time.monotonic_ns()
        for tid, (pid, comm, prio, ticks, _cpu) in now_tasks.items():
            grown = ticks - prev[tid][3] if tid in prev else 0
            if grown > 0:
                notes.append((t_prev, t, pid, tid, comm, prio, grown * _NS_PER_TICK))
        prev, t_prev = now_tasks, t
    conn.send(notes)
    conn.close()


@dataclass(frozen=True, slots=True)
class RtNote:
    start_ns: int
    end_ns: int
    pid: int
    tid: int
    comm: str
    priority: int
    cpu_ns: int


class Census:
    """The census process (see the module docstring); :meth:`stop` returns its notes."""

    def __init__(self, min_priority: int, ignore_pids: list[int]):
        ctx = multiprocessing.get_context("spawn")
        self._stop = ctx.Event()
        parent, child = ctx.Pipe(duplex=False)
        self._conn = parent
        self._proc = ctx.Process(target=_census, name="rt-census", daemon=True,
                                 args=(min_priority, ignore_pids, child, self._stop))
        self._proc.start()
        child.close()
        self.ready = parent.poll(30.0) and parent.recv() == "ready"

    def stop(self) -> list[RtNote]:
        self._stop.set()
        notes: list[RtNote] = []
        if self._conn.poll(30.0):
            notes = [RtNote(*n) for n in self._conn.recv()]
        self._proc.join(5.0)
        if self._proc.is_alive():
            self._proc.kill()
            self._proc.join()
        self._conn.close()
        return notes


def competitors(notes: list[RtNote], start_ns: int, end_ns: int) -> list[dict[str, Any]]:
    """The real-time tasks that ran in a census interval overlapping ``[start_ns, end_ns]``."""
    return [{"pid": n.pid, "tid": n.tid, "comm": n.comm, "priority": n.priority,
             "cpu_ms_in_interval": round(n.cpu_ns / 1e6, 1),
             "interval_ms": round((n.end_ns - n.start_ns) / 1e6, 1)}
            for n in notes if n.start_ns < end_ns and n.end_ns > start_ns]
