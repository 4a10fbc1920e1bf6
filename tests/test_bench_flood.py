"""The benchmark's control-socket flood variant: it runs, it floods, and it reports its ratios."""

from __future__ import annotations

from tdarc_hil.base.resources import config_path
from tdarc_hil.bench.suite import bench
from tdarc_hil.model.config import load_robot
from tdarc_hil.model.scenario import Scenario


def test_bench_reports_the_ctl_flood_ratio_and_extra_overruns() -> None:
    cfg = load_robot(config_path("ccub.toml"))
    sc = Scenario.load(config_path("scenarios/s1-slow.toml"))
    result = bench(cfg, sc, 0.5, echo=True, slices=1)
    ratios = result["ratios"]
    assert ratios["lateness_p99_ctl_flood_over_quiet"] is not None
    assert isinstance(ratios["overruns_ctl_flood_extra"], int)
    flood = result["ctl_flood"]
    # the flood reached the server and was held at the cap, not served without limit
    assert flood["idle_connections"] == 1000
    assert flood["server"]["accepted"] > 64
    assert flood["server"]["evicted_idle"] + flood["server"]["refused_busy"] > 0
    assert flood["server"]["errors"] == 0
    assert result["variants"]["tdarc+ctl-flood"]["cycles"] > 0
    # the socket's share of each cycle is measured (its figures are the benchmark's to judge)
    cost = result["variants"]["tdarc+ctl-flood"]["control_cost"]
    assert cost["count"] == result["variants"]["tdarc+ctl-flood"]["cycles"]
    assert cost["max_us"] > 0
    assert "control_cost" not in result["variants"]["tdarc"]


def test_the_flood_is_a_client_under_normal_scheduling() -> None:
    """Started by the loop's process it would inherit SCHED_FIFO and the loop's CPU; it drops
    both (here in a thread that first takes SCHED_FIFO where this process may)."""
    import multiprocessing
    import os
    import threading

    from tdarc_hil.bench.responders import _ctl_flood

    seen: list[int] = []
    cpus = tuple(sorted(os.sched_getaffinity(0)))

    def client() -> None:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(1))
            os.sched_setaffinity(0, cpus[:1])
        except OSError:
            pass
        stop, ready = threading.Event(), threading.Event()
        stop.set()  # no flood: only its set-up
        _ctl_flood("/nonexistent/ctl.sock", stop, ready, multiprocessing.Array("q", 3), cpus)
        seen.extend([os.sched_getscheduler(0), *sorted(os.sched_getaffinity(0))])

    t = threading.Thread(target=client)
    t.start()
    t.join()
    assert seen == [os.SCHED_OTHER, *cpus]
