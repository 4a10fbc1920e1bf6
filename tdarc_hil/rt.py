"""Real-time set-up of the control process: SCHED_FIFO, mlockall, CPU affinity, timer slack.

Each step is tried only when configured and reported as obtained or not (with the reason);
nothing here is fatal: a daemon without privileges still runs, with minimal timer slack.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import logging
import os
from dataclasses import dataclass, field

log = logging.getLogger(__name__)

_MCL_CURRENT = 1
_MCL_FUTURE = 2
_PR_SET_TIMERSLACK = 29
_PR_GET_TIMERSLACK = 30


@dataclass(slots=True)
class RealtimeReport:
    """What the process obtained; logged once and published with the loop statistics."""

    scheduler: str = "SCHED_OTHER"
    priority: int = 0
    mlockall: bool = False
    affinity: tuple[int, ...] = ()
    timer_slack_ns: int | None = None
    notes: list[str] = field(default_factory=list)

    def as_dict(self) -> dict[str, object]:
        return {"scheduler": self.scheduler, "priority": self.priority,
                "mlockall": self.mlockall, "affinity": list(self.affinity),
                "timer_slack_ns": self.timer_slack_ns, "notes": list(self.notes)}


def _libc() -> ctypes.CDLL:
    return ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)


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
