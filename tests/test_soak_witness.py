"""The soak's verdict on a stall: what the stall witnesses saw at the same moment decides."""

from __future__ import annotations

import numpy as np

from benchmarks.census import RtNote, competitors
from benchmarks.soak import stall_verdict
from benchmarks.witness import WitnessReport, overlap
from tdarc_hil.loop.latency import Cause, LateCycle

MS = 1_000_000


def stall(delay_ms: float, cause: Cause) -> LateCycle:
    d = int(delay_ms * MS)
    return LateCycle(cycle=5, t_ns=0, delay_ns=d, lateness_ns=d, cause=cause, gc_ns=0,
                     gc_generation=-1, minor_faults=0, major_faults=0, involuntary_switches=0,
                     run_ns=d, wait_ns=0, steal_ns=0, window_ns=d + MS, end_ns=0)


def witness(cpu: int, *notes: tuple[int, int]) -> WitnessReport:
    arr = np.array([(t, late, 0) for t, late in notes], dtype=np.int64).reshape(-1, 3)
    return WitnessReport(cpu, "SCHED_FIFO 99", True, 1000, 1.0, arr, 0)


def test_a_witness_late_at_the_same_moment_puts_the_stall_outside_the_process() -> None:
    reports = [witness(0, (100 * MS, 9 * MS)), witness(1)]
    seen = overlap(reports, 95 * MS, 110 * MS)
    assert seen == {"0": {"late_ms": 9.0, "steal_ms": 0.0}, "1": {"late_ms": 0.0, "steal_ms": 0.0}}
    assert stall_verdict(stall(10, Cause.ON_CPU), seen).startswith(
        "outside the process: the witness on CPU 0 was 9.0 ms late")


def test_a_witness_late_at_another_moment_does_not() -> None:
    reports = [witness(0, (300 * MS, 9 * MS)), witness(1, (50 * MS, 40 * MS))]
    seen = overlap(reports, 95 * MS, 110 * MS)
    assert seen["0"]["late_ms"] == 0.0 and seen["1"]["late_ms"] == 0.0
    assert stall_verdict(stall(10, Cause.OFF_CPU), seen).startswith("not seen by a witness")


def test_the_process_own_causes_come_first() -> None:
    seen = overlap([witness(0, (100 * MS, 9 * MS))], 95 * MS, 110 * MS)
    assert stall_verdict(stall(10, Cause.GC), seen) == "the process: gc"


def test_a_stall_no_witness_saw_is_put_on_another_real_time_process_that_ran_then() -> None:
    notes = [RtNote(90 * MS, 340 * MS, 4242, 4243, "python", 80, 120 * MS),
             RtNote(400 * MS, 650 * MS, 77, 77, "other", 90, 10 * MS)]
    others = competitors(notes, 95 * MS, 110 * MS)
    assert [o["pid"] for o in others] == [4242]
    seen = overlap([witness(0), witness(1)], 95 * MS, 110 * MS)
    assert stall_verdict(stall(10, Cause.PREEMPTED), seen, others) == (
        "outside the process: another real-time process ran then: python pid 4242"
        " (FIFO 80, 120 ms CPU)")
    assert stall_verdict(stall(10, Cause.PREEMPTED), seen, []).startswith("not seen")
