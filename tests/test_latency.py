"""Real-time discipline: late cycles attributed, the collector kept out, nothing retained.

The daemon runs against :class:`tdarc_hil.bench.responders.EchoBus` (the boards answered inside
``send``), on a clock that does not sleep (so 10,000 cycles take seconds, while the loop still
runs its real-time path: attribution on, overruns counted) or on the real monotonic clock.
"""

from __future__ import annotations

import argparse
import dataclasses
import gc
import json
import logging
import subprocess
import sys
import tracemalloc
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest

from tdarc_hil.base.resources import config_path
from tdarc_hil.bench.responders import EchoBus
from tdarc_hil.cli.commands import run as run_command
from tdarc_hil.loop.daemon import CycleSample, Daemon, DaemonState, OnCycle
from tdarc_hil.loop.latency import Cause, GcPolicy, LateCycle, classify
from tdarc_hil.loop.timing import Clock, MonotonicClock, SimulatedClock
from tdarc_hil.model.config import load_robot
from tdarc_hil.model.scenario import Scenario

REPO_ROOT = Path(__file__).resolve().parents[1]
STEADY_CYCLES = 10_000
MAX_ONE_OFF_BLOCKS = 8


class NoSleepClock(SimulatedClock):
    """Simulated time that the daemon takes for real time: the real-time path (attribution,
    overrun accounting) runs, cycles follow one another at once and none is ever late."""

    simulated = False


@pytest.fixture
def restore_gc() -> Iterator[None]:
    """Whatever a test does to the collector, the next test gets it back as it was."""
    enabled = gc.isenabled()
    yield
    gc.unfreeze()
    if enabled:
        gc.enable()
    else:
        gc.disable()


#: Makes a daemon of the shipped robot on echo buses: ``make(clock, sink=None, gc_policy=None)``.
EchoDaemon = Callable[..., Daemon]


@pytest.fixture
def echo_daemon() -> Iterator[EchoDaemon]:
    """The shipped robot on echo buses (closed after the test); the staleness and overrun
    limits lifted, so that a machine busy with other work delays these tests instead of
    faulting them."""
    buses: list[EchoBus] = []

    def make(clock: Clock, sink: Callable[[CycleSample], None] | None = None,
             gc_policy: GcPolicy | None = None) -> Daemon:
        cfg = load_robot(config_path("ccub.toml"))
        cfg = dataclasses.replace(cfg, safety=dataclasses.replace(
            cfg.safety, max_overruns=1 << 30, stale_periods=1 << 20))
        made = [EchoBus(leg.channel, leg.node_ids) for leg in cfg.legs]
        buses.extend(made)
        scenario = Scenario.load(config_path("scenarios/s1-slow.toml"))
        return Daemon(cfg, scenario, made, clock, auto_arm=True,
                      sinks=() if sink is None else (OnCycle(sink),), gc_policy=gc_policy)

    yield make
    for bus in buses:
        bus.close()


def run_until_running(d: Daemon, limit: int = 200) -> None:
    for _ in range(limit):
        d.step()
        if d.state is DaemonState.RUNNING:
            return
    raise AssertionError(f"not RUNNING after {limit} cycles: {d.state.name}, {d.fault}")


def keep_nothing(sample: CycleSample) -> None:
    """A sink that reads the sample, as the recorder does, and keeps nothing."""
    float(sample.tau.sum())


def test_a_steady_state_cycle_retains_no_memory(restore_gc: None,
                                                 echo_daemon: EchoDaemon) -> None:
    d = echo_daemon(NoSleepClock(), sink=keep_nothing, gc_policy=GcPolicy())
    run_until_running(d)
    for _ in range(3_000):  # past the start blend (2 s)
        d.step()
    gc.collect()  # this empties the interpreter's free lists: let them fill again
    for _ in range(1_000):
        d.step()
    assert d.state is DaemonState.RUNNING
    blocks0 = sys.getallocatedblocks()
    for _ in range(STEADY_CYCLES):
        d.step()
    grown = sys.getallocatedblocks() - blocks0
    assert d.state is DaemonState.RUNNING
    # A counter that passes 256 leaves the small-int cache: one block for good, once. Memory
    # kept per cycle would be 10,000 blocks here (1 every 1,000 cycles: 10).
    if grown > MAX_ONE_OFF_BLOCKS:  # name what keeps memory, for whoever breaks this
        tracemalloc.start(5)
        before = tracemalloc.take_snapshot()
        for _ in range(1_000):
            d.step()
        top = tracemalloc.take_snapshot().compare_to(before, "traceback")[:3]
        tracemalloc.stop()
        where = "\n".join(f"{s.size_diff} B in {s.count_diff} blocks:\n"
                          + "\n".join(s.traceback.format()) for s in top)
        pytest.fail(f"{grown} memory blocks kept over {STEADY_CYCLES} RUNNING cycles"
                    f" ({grown / STEADY_CYCLES:.3f} per cycle); growth over 1,000 more:\n{where}")
    d.shutdown()


def test_no_old_generation_collection_while_running(restore_gc: None,
                                                    echo_daemon: EchoDaemon) -> None:
    """Cyclic garbage made every cycle is collected young, at the safe point; the old
    generation is never collected while RUNNING, and automatic collection comes back after."""

    def make_garbage(sample: CycleSample) -> None:
        for _ in range(20):
            a: list[object] = []
            a.append(a)  # a reference cycle: only the collector frees it

    policy = GcPolicy()
    d = echo_daemon(NoSleepClock(), sink=make_garbage, gc_policy=policy)
    assert d.latency is not None
    run_until_running(d)
    assert policy.prepared == 2 and gc.get_freeze_count() > 0  # at start-up and at arm
    assert not gc.isenabled()
    young0 = d.latency.gc.runs_running[0]
    for _ in range(5_000):
        d.step()
    runs = d.latency.gc.runs_running
    assert runs[2] == 0
    assert runs[0] - young0 > 100  # 100,000 cycles of garbage, collected 700 at a time
    assert gc.get_count()[0] < 2 * gc.get_threshold()[0]  # nothing piles up
    d.shutdown()
    assert gc.isenabled()


def test_a_collection_that_makes_a_cycle_late_is_counted_and_logged_once(
        restore_gc: None, caplog: pytest.LogCaptureFixture, echo_daemon: EchoDaemon) -> None:
    """Two cycles made late by a long collection within a second: both counted as gc, the
    first logged with its figures, the second only counted (rate limit)."""
    hoard = [[i] for i in range(200_000)]  # tracked objects for the collector to scan
    calls = [0]

    def collect_at(sample: CycleSample) -> None:
        calls[0] += 1
        if calls[0] in (100, 200):
            gc.collect()

    d = echo_daemon(MonotonicClock(), sink=collect_at)
    assert d.latency is not None
    with caplog.at_level(logging.WARNING, logger="tdarc_hil.loop.latency"):
        while calls[0] < 300:
            d.step()
    del hoard
    counts = d.status()["late_cycles"]["by_cause"]
    assert counts["gc"] == 2, d.status()["late_cycles"]
    lines = [r.getMessage() for r in caplog.records if "likely gc" in r.getMessage()]
    assert len(lines) == 1 and "gc " in lines[0] and "(gen 2)" in lines[0]
    d.shutdown()


def record(delay_ms: float, **kw: int) -> LateCycle:
    base = {"gc_ns": 0, "gc_generation": -1, "minor_faults": 0, "major_faults": 0,
            "involuntary_switches": 0, "run_ns": 100_000, "wait_ns": 0, "steal_ns": 0}
    base.update(kw)
    delay = int(delay_ms * 1e6)
    return LateCycle(cycle=1, t_ns=0, delay_ns=delay, lateness_ns=delay, cause=Cause.UNKNOWN,
                     window_ns=delay + 1_000_000, end_ns=0, **base)


@pytest.mark.parametrize(("rec", "cause"), [
    (record(10, gc_ns=8_000_000, gc_generation=2, steal_ns=10_000_000), Cause.GC),
    (record(10, gc_ns=1_000_000, gc_generation=0, steal_ns=10_000_000), Cause.STEAL),
    (record(3, major_faults=1), Cause.MAJOR_FAULT),
    (record(3, minor_faults=2_000), Cause.MINOR_FAULTS),
    (record(3, minor_faults=10, wait_ns=2_900_000), Cause.PREEMPTED),
    (record(3, involuntary_switches=1, wait_ns=400_000, run_ns=300_000), Cause.PREEMPTED),
    (record(6, run_ns=6_000_000), Cause.ON_CPU),
    (record(6, run_ns=200_000, wait_ns=10_000), Cause.OFF_CPU),
    (record(6, run_ns=-1, wait_ns=-1), Cause.UNKNOWN),
], ids=["gc-first", "steal", "major-fault", "minor-faults", "run-queue", "involuntary",
        "on-cpu", "off-cpu", "no-schedstat"])
def test_the_likely_cause_of_a_late_cycle(rec: LateCycle, cause: Cause) -> None:
    assert classify(rec) is cause


def test_run_locks_memory_by_default_and_can_be_told_not_to() -> None:
    parser = argparse.ArgumentParser()
    run_command.add_arguments(parser)
    assert parser.parse_args([]).mlockall is True
    assert parser.parse_args(["--mlockall"]).mlockall is True
    assert parser.parse_args(["--no-mlockall"]).mlockall is False


PREFAULT_PROBE = """
import json, resource
import numpy as np
from tdarc_hil.service.rt import setup_realtime
rep = setup_realtime(lock_memory=True)
before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
a = np.ones(2_000_000)  # 16 MB, after locking
print(json.dumps({"report": rep.as_dict(),
                  "faults": resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before}))
"""


def test_locked_memory_is_pre_faulted_so_a_later_allocation_takes_no_page_fault() -> None:
    out = subprocess.run([sys.executable, "-c", PREFAULT_PROBE], capture_output=True,
                         text=True, check=True, timeout=60, cwd=REPO_ROOT)
    got = json.loads(out.stdout)
    if not got["report"]["mlockall"]:
        pytest.skip(f"mlockall not permitted here: {got['report']['notes']}")
    assert got["report"]["prefaulted_heap_mib"] == 32
    assert got["report"]["prefaulted_stack_kib"] == 512
    assert got["faults"] < 10, got
