"""Real-time set-up of the control process: SCHED_FIFO, mlockall, CPU affinity, timer slack.

Each step is tried only when configured and reported as obtained or not (with the reason);
nothing here is fatal: a daemon without privileges still runs, with minimal timer slack.

Locking memory comes with pre-faulting, so that the loop never takes a page fault once it runs:
glibc is told to keep what it has (no trimming of the heap's top, no ``mmap`` for large
blocks), :data:`HEAP_PREFAULT_MIB` of heap are allocated, touched and freed (they stay mapped),
and about :data:`STACK_PREFAULT_KIB` of the calling thread's C stack are touched (C-level
recursion through ``repr`` of nested lists); then ``mlockall(MCL_CURRENT | MCL_FUTURE)`` locks
all of it and every later mapping. Call it from the thread that runs the loop.

A thread that shares the loop's interpreter lock (the benchmark's board responders on
python-can's virtual bus) takes the loop's scheduling with :func:`join_realtime`: left under
normal scheduling, it would make the loop wait whenever the host preempts it while it holds
the lock; on another CPU, each frame it hands over would wake the loop there only for the loop
to wait for the lock.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import logging
import os
import sys
from dataclasses import dataclass, field

log = logging.getLogger(__name__)

_MCL_CURRENT = 1
_MCL_FUTURE = 2
_PR_SET_TIMERSLACK = 29
_PR_GET_TIMERSLACK = 30
_M_TRIM_THRESHOLD = -1
_M_MMAP_MAX = -4

#: Heap allocated, touched and freed before locking (kept mapped: no trimming).
HEAP_PREFAULT_MIB = 32
#: C stack of the loop's thread touched before locking.
STACK_PREFAULT_KIB = 512
_STACK_BYTES_PER_LEVEL = 128  # C stack per nesting level of repr(list) (CPython 3.11, x86-64)


@dataclass(slots=True)
class RealtimeReport:
    """What the process obtained; logged once and published with the loop statistics."""

    scheduler: str = "SCHED_OTHER"
    priority: int = 0
    mlockall: bool = False
    affinity: tuple[int, ...] = ()
    timer_slack_ns: int | None = None
    prefaulted_heap_mib: int = 0
    prefaulted_stack_kib: int = 0
    notes: list[str] = field(default_factory=list)

    def as_dict(self) -> dict[str, object]:
        return {"scheduler": self.scheduler, "priority": self.priority,
                "mlockall": self.mlockall, "affinity": list(self.affinity),
                "timer_slack_ns": self.timer_slack_ns,
                "prefaulted_heap_mib": self.prefaulted_heap_mib,
                "prefaulted_stack_kib": self.prefaulted_stack_kib, "notes": list(self.notes)}


def _libc() -> ctypes.CDLL:
    return ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)


def prefault_heap(libc: ctypes.CDLL, mib: int = HEAP_PREFAULT_MIB) -> bool:
    """Keep glibc's heap from shrinking or mmapping, then grow it by ``mib`` and touch it."""
    if not (libc.mallopt(_M_TRIM_THRESHOLD, ctypes.c_int(2**31 - 1))
            and libc.mallopt(_M_MMAP_MAX, 0)):
        return False
    libc.malloc.restype = ctypes.c_void_p
    libc.free.argtypes = [ctypes.c_void_p]
    size = mib << 20
    block = libc.malloc(ctypes.c_size_t(size))
    if not block:
        return False
    ctypes.memset(block, 1, size)  # every page written: present from now on
    libc.free(block)
    return True


def prefault_stack(kib: int = STACK_PREFAULT_KIB) -> None:
    """Touch about ``kib`` of the calling thread's C stack (nested reprs recurse in C)."""
    depth = kib * 1024 // _STACK_BYTES_PER_LEVEL
    nested: list[object] = []
    for _ in range(depth):
        nested = [nested]
    limit = sys.getrecursionlimit()
    sys.setrecursionlimit(max(limit, depth + 100))
    try:
        repr(nested)
    finally:
        sys.setrecursionlimit(limit)


def setup_realtime(
    *, priority: int = 0, lock_memory: bool = False, cpus: tuple[int, ...] = ()
) -> RealtimeReport:
    """Try SCHED_FIFO at ``priority`` (0: skip), mlockall and CPU affinity; set timer slack.

    The timer slack is set to 1 ns whatever else is obtained: it removes the kernel's default
    50 us rounding of sleeps, without privileges.
    """
    rep = RealtimeReport()
    libc = _libc()
    if cpus:
        try:
            os.sched_setaffinity(0, cpus)
        except OSError as err:
            rep.notes.append(f"CPU affinity {list(cpus)} not set: {err.strerror}")
    rep.affinity = tuple(sorted(os.sched_getaffinity(0)))
    if lock_memory:
        if prefault_heap(libc):
            rep.prefaulted_heap_mib = HEAP_PREFAULT_MIB
        else:
            rep.notes.append("heap not pre-faulted (mallopt or malloc refused)")
        prefault_stack()
        rep.prefaulted_stack_kib = STACK_PREFAULT_KIB
        if libc.mlockall(_MCL_CURRENT | _MCL_FUTURE) == 0:
            rep.mlockall = True
        else:
            rep.notes.append(f"mlockall failed: {os.strerror(ctypes.get_errno())}"
                             " (needs CAP_IPC_LOCK or LimitMEMLOCK)")
    if priority > 0:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
            rep.scheduler, rep.priority = "SCHED_FIFO", priority
        except OSError as err:
            rep.notes.append(f"SCHED_FIFO {priority} refused: {err.strerror}"
                             " (needs CAP_SYS_NICE or LimitRTPRIO)")
    if libc.prctl(_PR_SET_TIMERSLACK, 1, 0, 0, 0) == 0:
        rep.timer_slack_ns = int(libc.prctl(_PR_GET_TIMERSLACK, 0, 0, 0, 0))
    else:
        rep.notes.append(f"PR_SET_TIMERSLACK failed: {os.strerror(ctypes.get_errno())}")
    log.info(
        "real-time: %s priority %d, mlockall %s, CPUs %s, timer slack %s ns%s",
        rep.scheduler, rep.priority, "on" if rep.mlockall else "off",
        ",".join(map(str, rep.affinity)), rep.timer_slack_ns,
        "".join(f"; {n}" for n in rep.notes),
    )
    return rep


def join_realtime(rep: RealtimeReport) -> list[str]:
    """Put the calling thread under the loop's scheduling as ``rep`` reports it: the same
    policy and priority, the same CPUs, minimal timer slack. Returns what was refused.

    For threads of the loop's process that it waits for (see the module docstring); call it
    from the thread itself, before it starts serving.
    """
    notes: list[str] = []
    if rep.affinity:
        try:
            os.sched_setaffinity(0, rep.affinity)
        except OSError as err:
            notes.append(f"CPU affinity {list(rep.affinity)} not set: {err.strerror}")
    if rep.scheduler == "SCHED_FIFO":
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(rep.priority))
        except OSError as err:
            notes.append(f"SCHED_FIFO {rep.priority} refused: {err.strerror}")
    if rep.timer_slack_ns is not None and _libc().prctl(_PR_SET_TIMERSLACK, 1, 0, 0, 0) != 0:
        notes.append(f"PR_SET_TIMERSLACK failed: {os.strerror(ctypes.get_errno())}")
    return notes
