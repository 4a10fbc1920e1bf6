"""The benchmark's board responders on the virtual bus: the loop's scheduling, and answers."""

from __future__ import annotations

import os
import threading

from drivers import protocol as p
from drivers.bus import RxFrame, daemon_filters, open_bus
from tdarc_hil.bench.responders import Responder
from tdarc_hil.service.rt import RealtimeReport, join_realtime
from tests.helpers.robot import virtual_robot


def _fifo_allowed() -> bool:
    """Whether this process may use SCHED_FIFO (tried in a thread that then ends)."""
    ok: list[bool] = []

    def probe() -> None:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(1))
            ok.append(True)
        except OSError:
            ok.append(False)

    t = threading.Thread(target=probe)
    t.start()
    t.join()
    return ok[0]


def test_virtual_responders_take_the_loops_scheduling_and_cpu_and_answer_each_sync() -> None:
    cfg = virtual_robot("resp")
    cpu = max(os.sched_getaffinity(0))
    fifo = _fifo_allowed()
    rt = RealtimeReport(scheduler="SCHED_FIFO" if fifo else "SCHED_OTHER",
                        priority=1 if fifo else 0, affinity=(cpu,), timer_slack_ns=1)
    names = {f"bench-responder-{leg.channel}" for leg in cfg.legs}
    responder = Responder(cfg, rt)
    try:
        tids = [t.native_id for t in threading.enumerate() if t.name in names]
        assert len(tids) == len(cfg.legs)
        for tid in tids:
            assert tid is not None
            assert os.sched_getaffinity(tid) == {cpu}
            assert os.sched_getscheduler(tid) == (os.SCHED_FIFO if fifo else os.SCHED_OTHER)
        sched = "SCHED_FIFO 1" if fifo else "SCHED_OTHER"
        assert responder.describe() == (
            f"2 threads, the loop's scheduling ({sched}, CPUs {cpu})")
        for k, leg in enumerate(cfg.legs):
            with open_bus("virtual", leg.channel, filters=daemon_filters(leg.node_ids)) as bus:
                assert bus.send(*p.make_sync_frame(40 + k))
                got: list[RxFrame] = []
                while len(got) < len(leg.node_ids) and bus.wait(10.0):
                    got += bus.drain()
                replies = [p.parse_state(f.can_id, f.data) for f in got]
                assert [r.node_id for r in replies] == list(leg.node_ids)
                assert {r.counter for r in replies} == {40 + k}
    finally:
        responder.close()
    assert not any(t.name in names for t in threading.enumerate())


def test_join_realtime_reports_what_it_could_not_take() -> None:
    notes: list[list[str]] = []
    impossible = RealtimeReport(affinity=(4096,))  # no such CPU
    t = threading.Thread(target=lambda: notes.append(join_realtime(impossible)))
    t.start()
    t.join()
    assert len(notes[0]) == 1
    assert notes[0][0].startswith("CPU affinity [4096] not set: ")


def test_the_bench_reports_the_responders_cpu_and_run_queue_time() -> None:
    from tdarc_hil.bench.suite import bench
    from tests.helpers.robot import scenario

    result = bench(virtual_robot("resphost"), scenario(), 0.3, slices=1)
    for name in ("tdarc", "bare"):
        host = result["variants"][name]["host"]
        assert host["responders_cpu_ms"] > 0  # they answered every SYNC
        assert host["responders_run_queue_ms"] >= 0
    assert result["machine"]["responders"].startswith("2 threads")
