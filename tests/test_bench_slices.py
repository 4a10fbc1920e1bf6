"""The benchmark's interleaved slices: their order, the pooling of their samples, the ratio's
spread, the host figures beside them, the overran cycles by phase, and the report's shape."""

from __future__ import annotations

import numpy as np
import pytest

from tdarc_hil.base.errors import TdarcError
from tdarc_hil.bench import host as bh
from tdarc_hil.bench import suite as b
from tdarc_hil.cli.main import main
from tdarc_hil.loop.timing import Window
from tests.helpers.robot import scenario, shipped_robot


def _variant(name: str, lateness: list[int], e2e: list[int], *, t_s: float,
             host: dict[str, object] | None = None, overruns: int = 0) -> b.VariantResult:
    """A slice's result with the given samples (ns); compute and reply latency a fixed share."""
    samples = {"lateness": np.array(lateness, dtype=np.int64),
               "end_to_end": np.array(e2e, dtype=np.int64),
               "compute": np.array(e2e, dtype=np.int64) // 4,
               "reply_latency": np.array(e2e, dtype=np.int64) // 2}
    fig = {w: b.percentiles_us(v) for w, v in samples.items()}
    return b.VariantResult(
        name=name, cycles=len(e2e), overruns=overruns, skipped_periods=overruns,
        lateness=fig["lateness"], compute=fig["compute"], reply_latency=fig["reply_latency"],
        end_to_end=fig["end_to_end"], missed_replies=1, late_cycles={"steal": 1, "gc": 0},
        gc_while_running=[2, 0, 0], host=host or {"wall_s": 1.0}, samples=samples, t_start_s=t_s)


@pytest.mark.parametrize("n", [1, 2, 7, 1000, 12_345])
def test_percentiles_of_a_pool_are_those_a_window_of_the_same_samples_gives(n: int) -> None:
    rng = np.random.default_rng(n)
    values = rng.integers(10_000, 900_000, size=n)
    window = Window(size=max(n, 1))
    for v in values:
        window.add(int(v))
    assert b.percentiles_us(values.astype(np.int64)) == window.percentiles().as_dict()


def test_slices_alternate_and_swap_the_pairs_order() -> None:
    assert b.slice_order(1) == [("tdarc", 0), ("bare", 0)]  # today's order
    order = b.slice_order(4)
    assert [v for v, _ in order] == ["tdarc", "bare", "bare", "tdarc",
                                     "tdarc", "bare", "bare", "tdarc"]
    assert [k for _, k in order] == [0, 0, 1, 1, 2, 2, 3, 3]


def test_pooled_slices_give_the_percentiles_of_all_their_samples_and_summed_counts() -> None:
    a = _variant("tdarc", [40_000] * 5, [50_000, 60_000, 70_000, 80_000, 90_000], t_s=0.0,
                 host={"wall_s": 1.0, "steal_ms": 10.0, "busy_cpus": 0.5,
                       "loadavg_1min": 1.0, "probe_us": [500.0, 520.0]}, overruns=2)
    c = _variant("tdarc", [50_000] * 3, [100_000, 200_000, 300_000], t_s=2.0,
                 host={"wall_s": 3.0, "steal_ms": 20.0, "busy_cpus": 1.5,
                       "loadavg_1min": 2.0, "probe_us": [700.0, 900.0]}, overruns=1)
    pooled = b.pool("tdarc", [a, c])
    everything = np.concatenate([a.samples["end_to_end"], c.samples["end_to_end"]])
    assert pooled.end_to_end == b.percentiles_us(everything)
    assert pooled.end_to_end["p50_us"] == 85.0  # the median of the eight, not of the medians
    assert pooled.cycles == 8
    assert (pooled.overruns, pooled.skipped_periods, pooled.missed_replies) == (3, 3, 2)
    assert pooled.late_cycles == {"steal": 2, "gc": 0}
    assert pooled.gc_while_running == [4, 0, 0]
    assert pooled.t_start_s == 0.0
    host = pooled.host
    assert host["wall_s"] == 4.0 and host["slices"] == 2
    assert host["steal_ms"] == 30.0
    assert host["busy_cpus"] == 1.25  # weighted by each slice's wall time
    assert host["loadavg_1min"] == [1.0, 2.0]
    assert host["probe_us"] == [500.0, 610.0, 900.0]
    # one slice is itself
    assert b.pool("bare", [a]).end_to_end == a.end_to_end


def test_the_ratio_of_each_slice_pair_and_its_spread() -> None:
    t = [_variant("tdarc", [1] * 3, [130_000] * 3, t_s=0.0),
         _variant("tdarc", [1] * 3, [260_000] * 3, t_s=3.0)]
    z = [_variant("bare", [1] * 3, [100_000] * 3, t_s=1.0),
         _variant("bare", [1] * 3, [100_000] * 3, t_s=2.0)]
    report = b.slice_report(t, z, 0.5)
    ratio = report["end_to_end_p50_tdarc_over_bare"]
    assert ratio["per_slice"] == [1.3, 2.6]
    assert (ratio["median"], ratio["min"], ratio["max"]) == (pytest.approx(1.95), 1.3, 2.6)
    assert [s["variant"] for s in report["per_slice"]] == ["tdarc", "bare", "bare", "tdarc"]
    assert report["count"] == 2 and report["seconds_each"] == 0.5


def _snapshot(wall_s: float, process_s: float, cpu_ticks: list[list[int]],
              rt: dict[int, tuple[int, str, int, int, int]] | None = None) -> bh.HostSnapshot:
    return bh.HostSnapshot(
        wall_ns=int(wall_s * 1e9), thread_cpu_ns=int(process_s * 0.5e9),
        process_cpu_ns=int(process_s * 1e9), cpus=cpu_ticks,
        sched={"involuntary_switches": 3, "nr_migrations": 1, "wait_ns": 0, "cpu": 1},
        loadavg_1min=1.5, rt=rt or {})


def test_host_figures_steal_others_load_and_real_time_competitors() -> None:
    hz = 1e9 / bh._NS_PER_TICK  # ticks a second
    # user nice system idle iowait irq softirq steal: all CPUs, then cpu0, cpu1
    a = _snapshot(0.0, 0.0, [[0] * 8, [0] * 8, [0] * 8],
                  rt={7: (7, "other-bench", 80, 5, 1)})
    one_s = int(hz)
    busy0 = [one_s // 2, 0, 0, one_s // 2, 0, 0, 0, 0]  # cpu0 half busy
    busy1 = [one_s, 0, 0, 0, 0, 0, 0, 0]  # cpu1 all busy
    total = [x + y for x, y in zip(busy0, busy1, strict=True)]
    total[7] = 2  # two ticks of steal
    c = _snapshot(1.0, 0.5, [total, busy0, busy1],
                  rt={7: (7, "other-bench", 80, 5 + one_s // 10, 1),
                      9: (9, "idle-rt", 90, 0, 0)})
    h = bh.host_figures(a, c, 1000, (500.0, 510.0))
    assert h["steal_ms"] == 2 * bh._NS_PER_TICK / 1e6
    assert h["busy_cpus"] == 1.5
    assert h["others_busy_cpus"] == 1.0  # 1.5 busy, 0.5 of it this process
    assert h["busy_by_cpu"] == [0.5, 1.0]
    assert h["thread_cpu_per_cycle_us"] == 250.0
    assert h["probe_us"] == [500.0, 510.0]
    assert h["rt_others_cpu_ms"] == 100.0
    assert [t["name"] for t in h["rt_others"]] == ["other-bench"]  # the idle one used none


def test_overruns_by_phase_and_against_the_steal_buckets() -> None:
    def over(wake: float, replies: float, steal: float | None) -> b.Overrun:
        return b.Overrun(cycle=1, t_s=0.1, past_deadline_us=10.0, wake_us=wake,
                         replies_us=replies, compute_us=20.0, after_us=30.0, run_us=100.0,
                         wait_us=900.0, involuntary_switches=0, gc_ms=0.0, steal_ms=steal,
                         cause="preempted")

    records = [over(1200.0, 100.0, 0.0), over(50.0, 1500.0, 10.0), over(900.0, 200.0, None)]
    assert [o.phase for o in records] == ["wake", "replies", "wake"]
    s = b.overrun_summary(records, [0.0, 10.0, 0.0, 0.0])
    assert s["count"] == 3
    assert s["by_phase"] == {"wake": 2, "replies": 1, "compute": 0, "after": 0}
    assert s["by_cause"]["preempted"] == 3
    assert s["steal_buckets"] == {"cycles_each": b.STEAL_BUCKET_CYCLES, "buckets": 4,
                                  "with_steal": 1, "overruns_in_them": 1}
    assert s["kept"][1]["phase"] == "replies"


EXISTING_VARIANT_KEYS = {"cycles", "overruns", "skipped_periods", "lateness", "compute",
                         "reply_latency", "end_to_end", "missed_replies", "late_cycles",
                         "gc_while_running_by_generation"}


def test_the_sleep_reference_counts_the_wake_ups_that_would_overrun_a_usual_cycle() -> None:
    tdarc = _variant("tdarc", [1] * 3, [200_000] * 3, t_s=0.0)
    tdarc.overrun_cycles = [
        b.Overrun(cycle=1, t_s=0.1, past_deadline_us=10.0, wake_us=wake, replies_us=100.0,
                  compute_us=20.0, after_us=30.0, run_us=None, wait_us=None,
                  involuntary_switches=0, gc_ms=0.0, steal_ms=None, cause="unknown")
        for wake in (900.0, 50.0)]
    late = np.array([10_000, 250_000, 790_000, 800_000, 1_200_000], dtype=np.int64)
    s = b.sleep_report(late, [{"wall_s": 1.0}], tdarc, 0.001)
    assert s["threshold_us"] == 800.0  # 1 ms less tdarc's 200 us end-to-end
    assert s["wakes_that_would_overrun_tdarc"] == 2
    assert s["wakes_later_than_us"] == {"200": 4, "500": 3, "800": 2, "1000": 1}
    assert s["tdarc_overruns_in_the_wake"] == 1
    assert s["cycles"] == 5 and s["lateness"]["max_us"] == 1200.0


@pytest.mark.parametrize("slices", [1, 2])
def test_the_report_keeps_its_shape_and_pools_the_slices(slices: int) -> None:
    result = b.bench(shipped_robot(), scenario(), 0.4, echo=True, slices=slices,
                     sleep_reference=slices == 2)
    assert ("sleep_reference" in result) == (slices == 2)
    if slices == 2:
        ref = result["sleep_reference"]
        assert ref["cycles"] == 400  # one slice of the clock alone after each pair
        assert ref["host"]["slices"] == 2
    assert list(result["variants"]) == ["tdarc", "bare", "tdarc+ctl-flood"]
    for v in result["variants"].values():
        assert set(v) >= EXISTING_VARIANT_KEYS
        assert "wall_s" in v["host"] and "probe_us" in v["host"]
        assert v["overrun_cycles"]["count"] == v["overruns"]
    assert {"compute_p50_tdarc_over_bare", "end_to_end_p50_tdarc_over_bare",
            "lateness_p99_ctl_flood_over_quiet", "overruns_ctl_flood_extra"} <= set(
        result["ratios"])
    sl = result["slices"]
    assert sl["count"] == slices
    assert sl["seconds_each"] == pytest.approx(0.4 / slices)
    per = sl["per_slice"]
    assert [s["variant"] for s in per] == [v for v, _ in b.slice_order(slices)]
    assert [s["t_s"] for s in per] == sorted(s["t_s"] for s in per)
    t = result["variants"]["tdarc"]
    assert t["cycles"] == sum(s["cycles"] for s in per if s["variant"] == "tdarc")
    assert len(sl["end_to_end_p50_tdarc_over_bare"]["per_slice"]) == slices
    ratio = result["ratios"]["end_to_end_p50_tdarc_over_bare"]
    assert ratio == t["end_to_end"]["p50_us"] / result["variants"]["bare"]["end_to_end"]["p50_us"]


def test_slices_too_short_are_refused_before_anything_runs(
        capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(TdarcError, match=r"0\.05 s a slice, below the least of 0\.1 s"):
        b.bench(shipped_robot(), scenario(), 0.5, echo=True, slices=10)
    assert main(["bench", "--interface", "echo", "--seconds", "0.5", "--slices", "10"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1
    assert "--seconds 0.5 in --slices 10 is 0.05 s a slice, below the least of 0.1 s" in err
    with pytest.raises(SystemExit) as info:
        main(["bench", "--slices", "0"])
    assert info.value.code == 2
    assert "argument --slices: '0' must be an integer in [1, 1000]" in capsys.readouterr().err
