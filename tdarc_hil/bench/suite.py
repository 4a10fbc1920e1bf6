"""``tdarc-hil bench``: the real-time loop's timing, its cost, and its ratio to the bare exchange.

Every variant runs the daemon's own loop (:class:`tdarc_hil.loop.daemon.Daemon` on
:class:`~tdarc_hil.loop.timing.MonotonicClock`, real time, armed and RUNNING) for the same time
against the same responder, in one process:

``tdarc``
    the configured control law (estimation + TDARC + safety + codec);
``tdarc+telemetry``
    the same with the telemetry and recording sink on, when it is available;
``bare``
    the controller replaced by a constant (zero) torque: the bare frame exchange;
``tdarc+ctl-flood``
    ``tdarc`` with its control socket served as ``run`` serves it (``ControlServer.on_cycle``
    every cycle) while another process holds :data:`FLOOD_IDLE` idle connections open and
    asks ``status`` :data:`FLOOD_STATUS_HZ` times a second
    (``ratios.lateness_p99_ctl_flood_over_quiet``, ``ratios.overruns_ctl_flood_extra``).

The ratios ``tdarc`` / ``bare`` are measured as A/B comparisons on a shared host are: the two
variants run first, in ``slices`` alternating slices of ``seconds / slices`` each (tdarc bare,
bare tdarc, tdarc bare, ...: :func:`slice_order`), each slice a session of its own with its
own warm-up (:data:`WARMUP_S`); the samples of a variant's slices are pooled (its percentiles
over all of them, its counts summed: :func:`pool`), so that a slow phase of the host, which on
this VM lasts seconds and slows every line of Python alike, falls on both variants instead of
deciding the ratio; ``slices.end_to_end_p50_tdarc_over_bare`` gives each pair's own ratio and
their spread (median, least, greatest). ``slices=1`` is the order of old: tdarc, then
tdarc+telemetry, then bare, each for ``seconds``. The other variants run after, for
``seconds`` each.

Beside each variant's figures (and each slice's), ``host`` says what the host did meanwhile
(:func:`host_figures`): steal time, the CPUs' busy time and how much of it was other
processes', the load average, other processes' real-time tasks at the loop's priority or above
and their CPU time (under ``SCHED_FIFO`` such a task keeps the CPU until it blocks), the loop
thread's CPU time per cycle, switches, migrations and run-queue wait, and a speed probe (the
thread CPU time of a fixed pure-Python loop, before and after: a slow phase shows there).
``overrun_cycles`` takes every overran cycle apart (:class:`Overrun`): which phase of the
cycle ran long (the wake-up, the replies, the compute, or what follows the torque), the
thread's time on the CPU and on the run queue in it, and the steal time around it.

``--interface echo`` replaces the bus by :class:`EchoBus`, which answers inside ``send``: the
daemon's own cost without any transport (this machine kind has no CAN in its kernel, and
python-can's virtual bus costs more than the loop it would measure).

The responder plays the boards as cheaply as possible (a state frame per joint per SYNC), so that
the figures are the daemon's: one thread per bus on python-can's virtual bus (they share the
daemon's process and GIL, which the figures then include; they run under the loop's scheduling
on the loop's CPU, one CPU unless ``cpus`` says otherwise: :class:`Responder`), one process per
bus on SocketCAN (under normal scheduling, started before the loop's real-time set-up).
"""

from __future__ import annotations

import dataclasses
import multiprocessing
import os
import platform
import statistics
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from drivers.bus import CanBus
from tdarc_hil.base import compiled
from tdarc_hil.base.errors import TdarcError
from tdarc_hil.bench.host import (
    HostSnapshot,
    cpufreq_khz,
    host_figures,
    loop_priority,
    pool_host,
    rt_tasks,
    speed_probe_us,
)
from tdarc_hil.bench.responders import FLOOD_IDLE, FLOOD_STATUS_HZ, EchoBus, Responder, _ctl_flood
from tdarc_hil.control import kernel
from tdarc_hil.loop.daemon import DaemonState
from tdarc_hil.loop.latency import Cause, GcPolicy, LateCycle, classify
from tdarc_hil.loop.timing import MonotonicClock, Window, percentiles_of
from tdarc_hil.model.config import BusInterface, RobotConfig
from tdarc_hil.model.scenario import Scenario
from tdarc_hil.service.ctlsocket import ControlServer
from tdarc_hil.service.rt import RealtimeReport, setup_realtime
from tdarc_hil.service.session import Session, open_buses
from tdarc_hil.telemetry.sink import TelemetrySink

#: Seconds a variant, or each slice of one, runs before its figures are taken (arming,
#: settling).
WARMUP_S = 0.3
#: Slices of the ratio variants (``tdarc`` and ``bare``) by default (``--slices``): with
#: 10 s, half a second each (500 cycles). On this VM, nine alternating runs of each at load
#: 2-6 (docs/performance.md): the pooled ratio's spread over runs was alike for 1, 10 and 20
#: slices (sd 0.08-0.10), but the order of 1 gave a lower ratio (median 1.14 against 1.22 and
#: 1.24: the second variant ran in the slower phases more often) and the median of the pairs'
#: ratios varied half as much with 20 as with 10 (sd 0.04 against 0.08).
SLICES = 20
#: The shortest slice: a p50 of fewer cycles says little.
MIN_SLICE_S = 0.1
#: Cycles stepped after the host snapshot that precedes a measured part, before it starts
#: (the snapshot's fraction of a millisecond is taken up here, not in the measured part).
RESYNC_CYCLES = 50
#: Overran cycles kept one by one per variant (all are counted).
MAX_OVERRUN_RECORDS = 200
#: Cycles per bucket of the steal-time series against which overruns are placed.
STEAL_BUCKET_CYCLES = 100


def percentiles_us(values_ns: NDArray[np.int64]) -> dict[str, float]:
    """p50/p99/p99.9/max (us) and count of samples, as :meth:`Window.percentiles` computes
    them: a pool of slices' samples is summed up exactly as one window would be."""
    return percentiles_of(values_ns).as_dict()


#: The phases of a cycle an overrun is put down to (its longest).
PHASES = ("wake", "replies", "compute", "after")


@dataclass(frozen=True, slots=True)
class Overrun:
    """One overran cycle: the phases of its time from the deadline to the end of its step.

    ``wake`` the wake-up's lateness; ``replies`` SYNC sent to every reply (or the reply
    deadline); ``compute`` replies to torque frames sent; ``after`` what the step does after
    the torque (statistics, sinks, the collector's safe point, the late-cycle attribution,
    the next sample's trajectory; with a control socket, its share). ``run_us`` / ``wait_us``
    the thread's time on the CPU and on the run queue from the previous cycle's end to this
    one's, ``involuntary_switches`` over that time; ``steal_ms`` the host's steal time in the
    :data:`STEAL_BUCKET_CYCLES` cycles around it (10 ms ticks); ``cause`` as
    :func:`tdarc_hil.loop.latency.classify` puts it.
    """

    cycle: int
    t_s: float  # since the bench started
    past_deadline_us: float  # how far past the next deadline the step ended
    wake_us: float
    replies_us: float
    compute_us: float
    after_us: float
    run_us: float | None
    wait_us: float | None
    involuntary_switches: int
    gc_ms: float
    steal_ms: float | None
    cause: str

    @property
    def phase(self) -> str:
        times = (self.wake_us, self.replies_us, self.compute_us, self.after_us)
        return PHASES[times.index(max(times))]

    def as_dict(self) -> dict[str, Any]:
        return {**{f.name: getattr(self, f.name) for f in dataclasses.fields(self)},
                "phase": self.phase}


def overrun_summary(overruns: Sequence[Overrun], steal_buckets: Sequence[float],
                    dropped: int = 0) -> dict[str, Any]:
    """Overran cycles by phase and by likely cause, and against the steal time: how many of
    the :data:`STEAL_BUCKET_CYCLES`-cycle buckets saw steal, and how many overruns fell in
    those; the first :data:`MAX_OVERRUN_RECORDS` one by one."""
    by_phase = dict.fromkeys(PHASES, 0)
    by_cause = dict.fromkeys((c.name.lower() for c in Cause), 0)
    for o in overruns:
        by_phase[o.phase] += 1
        by_cause[o.cause] += 1
    return {"count": len(overruns) + dropped, "by_phase": by_phase, "by_cause": by_cause,
            "steal_buckets": {"cycles_each": STEAL_BUCKET_CYCLES, "buckets": len(steal_buckets),
                              "with_steal": sum(1 for s in steal_buckets if s > 0),
                              "overruns_in_them": sum(1 for o in overruns if o.steal_ms)},
            "kept": [o.as_dict() for o in overruns[:MAX_OVERRUN_RECORDS]]}


@dataclass
class VariantResult:
    name: str
    cycles: int
    overruns: int
    skipped_periods: int
    lateness: dict[str, float]
    compute: dict[str, float]
    reply_latency: dict[str, float]
    end_to_end: dict[str, float]
    missed_replies: int
    #: cycles late by 1 ms or more, by likely cause (:mod:`tdarc_hil.loop.latency`)
    late_cycles: dict[str, int] = field(default_factory=dict)
    #: garbage collections while RUNNING, by generation
    gc_while_running: list[int] = field(default_factory=list)
    #: with a control socket: the wall time of its share of each cycle (``on_cycle``), and
    #: the cycles in which it ended past the next deadline
    control_cost: dict[str, float] | None = None
    control_past_deadline: int = 0
    #: the host and the loop thread meanwhile (:func:`host_figures`)
    host: dict[str, Any] = field(default_factory=dict)
    #: every overran cycle (:class:`Overrun`) and the steal time per bucket of cycles (ms)
    overrun_cycles: list[Overrun] = field(default_factory=list)
    steal_buckets_ms: list[float] = field(default_factory=list)
    #: the measured samples (ns) of each timing window, for pooling slices
    samples: dict[str, NDArray[np.int64]] = field(default_factory=dict, repr=False)
    #: when the measured part started, seconds since the bench started
    t_start_s: float = 0.0

    def as_dict(self) -> dict[str, object]:
        extra: dict[str, object] = {} if self.control_cost is None else {
            "control_cost": self.control_cost,
            "control_past_deadline": self.control_past_deadline}
        return {**extra, "cycles": self.cycles, "overruns": self.overruns,
                "skipped_periods": self.skipped_periods, "lateness": self.lateness,
                "compute": self.compute, "reply_latency": self.reply_latency,
                "end_to_end": self.end_to_end, "missed_replies": self.missed_replies,
                "late_cycles": {"count": sum(self.late_cycles.values()),
                                "by_cause": self.late_cycles},
                "gc_while_running_by_generation": self.gc_while_running,
                "host": self.host,
                "overrun_cycles": overrun_summary(self.overrun_cycles, self.steal_buckets_ms)}


#: The timing windows a variant's samples are kept of, by their name in the report.
WINDOWS = ("lateness", "compute", "reply_latency", "end_to_end")


def pool(name: str, parts: Sequence[VariantResult]) -> VariantResult:
    """Slices of one variant as one: their samples pooled (percentiles over all of them),
    their counts summed, their host figures taken together (:func:`pool_host`)."""
    if len(parts) == 1:
        return dataclasses.replace(parts[0], name=name)
    samples = {w: np.concatenate([part.samples[w] for part in parts]) for w in WINDOWS}
    figures = {w: percentiles_us(samples[w]) for w in WINDOWS}
    late: dict[str, int] = {}
    for part in parts:
        for cause, n in part.late_cycles.items():
            late[cause] = late.get(cause, 0) + n
    return VariantResult(
        name=name, cycles=sum(part.cycles for part in parts),
        overruns=sum(part.overruns for part in parts),
        skipped_periods=sum(part.skipped_periods for part in parts),
        lateness=figures["lateness"], compute=figures["compute"],
        reply_latency=figures["reply_latency"], end_to_end=figures["end_to_end"],
        missed_replies=sum(part.missed_replies for part in parts), late_cycles=late,
        gc_while_running=[sum(g) for g in zip(*(part.gc_while_running for part in parts),
                                              strict=True)],
        host=pool_host([part.host for part in parts]),
        overrun_cycles=[o for part in parts for o in part.overrun_cycles],
        steal_buckets_ms=[s for part in parts for s in part.steal_buckets_ms],
        samples=samples, t_start_s=parts[0].t_start_s)


#: Wake-up lateness thresholds (us) the sleep reference counts.
SLEEP_LATE_US = (200, 500, 800, 1000)


def run_sleep_reference(seconds: float, period_s: float, *, spin_ns: int = 0,
                        t0_ns: int | None = None) -> tuple[NDArray[np.int64], dict[str, Any]]:
    """The loop's clock alone for ``seconds``: sleeping to the same absolute deadlines as the
    daemon (:class:`MonotonicClock`, the same spin), in the same thread under the same
    scheduling, and nothing else; a deadline missed is skipped as the daemon skips it.

    Returns the wake-ups' lateness (ns) and the host figures meanwhile. What this loop sees is
    the host's alone: no bus, no daemon, no other thread's work on its behalf.
    """
    t0_ns = time.monotonic_ns() if t0_ns is None else t0_ns
    clock = MonotonicClock(spin_ns)
    period_ns = round(period_s * 1e9)
    n = round(seconds / period_s)
    late = np.zeros(n, dtype=np.int64)
    host0 = HostSnapshot.take(loop_priority())
    deadline = clock.now_ns() + 10 * period_ns  # the snapshot's few ms behind it
    for i in range(n):
        wake = clock.sleep_until(deadline)
        late[i] = wake - deadline
        deadline += period_ns
        now = clock.now_ns()
        if now > deadline:
            deadline += (now - deadline) // period_ns * period_ns + period_ns
    host = host_figures(host0, HostSnapshot.take(loop_priority()), n)
    host["t_s"] = round((host0.wall_ns - t0_ns) / 1e9, 3)
    return late, host


def sleep_report(lateness_ns: NDArray[np.int64], hosts: Sequence[dict[str, Any]],
                 tdarc: VariantResult, period_s: float) -> dict[str, Any]:
    """The sleep reference beside ``tdarc``: its lateness, its wake-ups later than each of
    :data:`SLEEP_LATE_US`, and how many were later than the period less ``tdarc``'s p50
    end-to-end time (a wake-up that late makes a cycle of the usual length overrun), against
    ``tdarc``'s overruns whose longest phase was the wake-up."""
    threshold_us = period_s * 1e6 - tdarc.end_to_end["p50_us"]
    return {
        "cycles": int(lateness_ns.size), "lateness": percentiles_us(lateness_ns),
        "wakes_later_than_us": {str(us): int(np.count_nonzero(lateness_ns >= us * 1000))
                                for us in SLEEP_LATE_US},
        "wakes_that_would_overrun_tdarc": int(np.count_nonzero(
            lateness_ns >= threshold_us * 1000)),
        "threshold_us": round(threshold_us, 1),
        "tdarc_overruns_in_the_wake": sum(1 for o in tdarc.overrun_cycles if o.phase == "wake"),
        "host": pool_host(hosts) if hosts else {},
    }


def slice_order(slices: int) -> list[tuple[str, int]]:
    """The ratio variants' slices in the order they run: pairs of ``tdarc`` and ``bare``, the
    pair's order swapped every other pair (tdarc bare, bare tdarc, tdarc bare, ...), so that
    neither variant is always the first after a pause or the one before a drift."""
    order: list[tuple[str, int]] = []
    for k in range(slices):
        pair = ("tdarc", "bare") if k % 2 == 0 else ("bare", "tdarc")
        order += [(v, k) for v in pair]
    return order


def spread(values: Sequence[float | None]) -> dict[str, Any]:
    """Median, least and greatest of ``values`` (None where a slice had no figure), with them
    all in order."""
    known = [v for v in values if v is not None]
    return {"median": statistics.median(known) if known else None,
            "min": min(known) if known else None, "max": max(known) if known else None,
            "per_slice": [None if v is None else round(v, 4) for v in values]}


def slice_report(tdarc: Sequence[VariantResult], bare: Sequence[VariantResult],
                 seconds_each: float) -> dict[str, Any]:
    """The slices of the ratio variants: each pair's ratios (their spread) and each slice's
    own figures and host figures, in the order they ran."""
    pairs = list(zip(tdarc, bare, strict=True))
    order = sorted([*tdarc, *bare], key=lambda r: r.t_start_s)
    return {
        "count": len(pairs), "seconds_each": seconds_each, "warmup_s": WARMUP_S,
        "end_to_end_p50_tdarc_over_bare": spread(
            [_ratio(t.end_to_end["p50_us"], b.end_to_end["p50_us"]) for t, b in pairs]),
        "compute_p50_tdarc_over_bare": spread(
            [_ratio(t.compute["p50_us"], b.compute["p50_us"]) for t, b in pairs]),
        "per_slice": [{"variant": r.name, "t_s": round(r.t_start_s, 3), "cycles": r.cycles,
                       "end_to_end_p50_us": round(r.end_to_end["p50_us"], 2),
                       "compute_p50_us": round(r.compute["p50_us"], 2),
                       "reply_latency_p50_us": round(r.reply_latency["p50_us"], 2),
                       "lateness_p50_us": round(r.lateness["p50_us"], 2),
                       "overruns": r.overruns, "host": r.host} for r in order],
    }


SinkFactory = Callable[[RobotConfig, Scenario], tuple[TelemetrySink, Callable[[], None]]]


def _echo_buses(cfg: RobotConfig) -> list[CanBus]:
    return [EchoBus(leg.channel, leg.node_ids) for leg in cfg.legs]


def run_variant(
    cfg: RobotConfig, scenario: Scenario, name: str, seconds: float, *,
    bypass_law: bool = False, telemetry: TelemetrySink | None = None, spin_ns: int = 0,
    echo: bool = False,
    control: ControlServer | None = None, t0_ns: int | None = None,
    peers: Sequence[str] = (),
) -> VariantResult:
    """Run one variant for ``seconds`` after the warm-up; figures from the measured part.

    With ``control``, its socket is served as ``tdarc-hil run`` serves it; ``telemetry`` (a
    started sink) records the variant and is closed with it. ``t0_ns`` (monotonic): the
    bench's start, which the times in the result count from (default: this call's);
    ``peers``: the responders' ``schedstat`` files (:meth:`Responder.schedstat_paths`).
    """
    t0_ns = time.monotonic_ns() if t0_ns is None else t0_ns
    # what takes milliseconds is taken before the loop runs: the speed probe, the scan of
    # other processes' real-time tasks (their CPU time counts in 10 ms ticks anyway)
    probe0 = speed_probe_us()
    rt0 = rt_tasks(loop_priority()) if loop_priority() > 0 else {}
    session = Session(cfg, scenario, MonotonicClock(spin_ns),
                      open_buses=_echo_buses if echo else open_buses, telemetry=telemetry,
                      control=control, auto_arm=True, bypass_law=bypass_law,
                      gc_policy=GcPolicy())
    with session:
        daemon = session.daemon
        step = daemon.step
        ctl_cost = Window()
        past = [0]
        if control is not None:
            now_ns = daemon.clock.now_ns
            serve_control = session.serve_control

            def step() -> None:
                daemon.step()
                t0 = now_ns()
                serve_control()
                t1 = now_ns()
                ctl_cost.add(t1 - t0)
                if t1 > daemon.deadline_ns:
                    past[0] += 1

        warm_end = time.monotonic() + WARMUP_S
        while time.monotonic() < warm_end or daemon.state is not DaemonState.RUNNING:
            step()
            if daemon.state is DaemonState.FAULT:
                raise TdarcError(f"benchmark {name}: the daemon faulted: {daemon.fault}")
            if time.monotonic() > warm_end + 5.0:
                raise TdarcError(f"benchmark {name}: not RUNNING after {WARMUP_S + 5} s")
        # the host's state before the measured part, then cycles enough for the schedule to
        # take up the fraction of a millisecond that took
        host0 = HostSnapshot.take(loop_priority(), peers, rt=rt0)
        for _ in range(RESYNC_CYCLES):
            step()
        windows = (daemon.lateness, daemon.compute, daemon.reply_latency, daemon.end_to_end)
        for w in (*windows, ctl_cost):
            w.reset()
        past[0] = 0
        overruns0, skipped0, cycle0 = daemon.overruns, daemon.skipped_periods, daemon.cycle
        missed0 = sum(leg.counters.missed_replies for leg in daemon.legs)
        assert daemon.latency is not None  # real time
        late0 = daemon.latency.counts()
        gc0 = list(daemon.latency.gc.runs_running)
        t_start_s = (time.monotonic_ns() - t0_ns) / 1e9
        end = cycle0 + round(seconds / cfg.period_s)
        overruns, steal = _measure(daemon, step, end, cfg.period_s, t0_ns)
        host1 = HostSnapshot.take(loop_priority(), peers)
        host = host_figures(host0, host1, RESYNC_CYCLES + daemon.lateness.count,
                            (probe0, speed_probe_us()))
        session.shutdown()
        if daemon.fault is not None:
            raise TdarcError(f"benchmark {name}: the daemon faulted: {daemon.fault.message}")
        return VariantResult(
            name=name, cycles=daemon.lateness.count, overruns=daemon.overruns - overruns0,
            skipped_periods=daemon.skipped_periods - skipped0,
            lateness=daemon.lateness.percentiles().as_dict(),
            compute=daemon.compute.percentiles().as_dict(),
            reply_latency=daemon.reply_latency.percentiles().as_dict(),
            end_to_end=daemon.end_to_end.percentiles().as_dict(),
            missed_replies=sum(leg.counters.missed_replies for leg in daemon.legs) - missed0,
            late_cycles={c: n - late0[c] for c, n in daemon.latency.counts().items()},
            gc_while_running=[n - n0 for n, n0 in zip(daemon.latency.gc.runs_running, gc0,
                                                      strict=True)],
            control_cost=None if control is None else ctl_cost.percentiles().as_dict(),
            control_past_deadline=past[0], host=host, overrun_cycles=overruns,
            steal_buckets_ms=steal,
            samples={w: window.values_ns().copy()
                     for w, window in zip(WINDOWS, windows, strict=True)},
            t_start_s=t_start_s,
        )


def _measure(daemon: Any, step: Callable[[], None], end: int, period_s: float,
             t0_ns: int) -> tuple[list[Overrun], list[float]]:
    """Step ``daemon`` until its cycle reaches ``end``; return its overran cycles
    (:class:`Overrun`) and the steal time (ms) of every :data:`STEAL_BUCKET_CYCLES` cycles.

    Per cycle this reads a few attributes: the attribution's readings at the previous
    cycle's end (the thread's CPU and run-queue times, switches, the steal time it reads
    every few cycles: no system call of its own) and the collector's total time; only an
    overran cycle costs more, after its step.
    """
    lat = daemon.latency
    gc_total = lat.gc.total_ns
    period_ns = round(period_s * 1e9)
    overruns: list[Overrun] = []
    pending: list[tuple[int, Overrun]] = []  # overruns waiting for their bucket's steal
    buckets: list[float] = []
    n_over = daemon.overruns
    next_bucket = daemon.cycle + STEAL_BUCKET_CYCLES
    steal_at = lat._steal  # the attribution's last reading (ns; -1: unknown)
    now_ns = time.monotonic_ns
    while daemon.cycle < end:
        deadline = daemon.deadline_ns
        run0, wait0, sw0 = lat._run, lat._wait, lat._nivcsw
        gc0 = gc_total[0] + gc_total[1] + gc_total[2]
        step()
        if daemon.overruns != n_over:
            t1 = now_ns()
            n_over = daemon.overruns
            overruns.append(_overrun(daemon, lat, deadline, period_ns, t1, t0_ns,
                                     run0, wait0, sw0,
                                     gc_total[0] + gc_total[1] + gc_total[2] - gc0))
            pending.append((len(overruns) - 1, overruns[-1]))
        if daemon.cycle >= next_bucket:
            next_bucket += STEAL_BUCKET_CYCLES
            s = lat._steal
            ms = (s - steal_at) / 1e6 if s >= 0 and steal_at >= 0 else -1.0
            buckets.append(ms)
            steal_at = s
            for k, o in pending:
                overruns[k] = dataclasses.replace(o, steal_ms=None if ms < 0 else ms)
            pending.clear()
    return overruns, buckets


def _overrun(daemon: Any, lat: Any, deadline: int, period_ns: int, t1: int, t0_ns: int,
             run0: int, wait0: int, sw0: int, gc_ns: int) -> Overrun:
    """The figures of the cycle just stepped, which overran (:func:`_measure`)."""
    wake = int(daemon.lateness.values_ns(1)[0])
    e2e = int(daemon.end_to_end.values_ns(1)[0])
    compute = int(daemon.compute.values_ns(1)[0])
    run, wait, sw = lat._run, lat._wait, lat._nivcsw
    after = t1 - deadline - wake - e2e
    known = run >= 0 and run0 >= 0
    rec = LateCycle(cycle=daemon.cycle, t_ns=deadline + wake - t0_ns,
                    delay_ns=t1 - deadline - period_ns, lateness_ns=wake, cause=Cause.UNKNOWN,
                    gc_ns=gc_ns, gc_generation=0 if gc_ns else -1, minor_faults=0,
                    major_faults=0, involuntary_switches=sw - sw0,
                    run_ns=run - run0 if known else -1, wait_ns=wait - wait0 if known else -1,
                    steal_ns=-1, window_ns=0, end_ns=t1 - t0_ns)
    return Overrun(cycle=daemon.cycle, t_s=round((deadline - t0_ns) / 1e9, 4),
                   past_deadline_us=round(rec.delay_ns / 1e3, 1), wake_us=round(wake / 1e3, 1),
                   replies_us=round((e2e - compute) / 1e3, 1),
                   compute_us=round(compute / 1e3, 1), after_us=round(after / 1e3, 1),
                   run_us=round(rec.run_ns / 1e3, 1) if known else None,
                   wait_us=round(rec.wait_ns / 1e3, 1) if known else None,
                   involuntary_switches=sw - sw0, gc_ms=round(gc_ns / 1e6, 3), steal_ms=None,
                   cause=classify(rec).name.lower())


def _flood_variant(cfg: RobotConfig, scenario: Scenario, seconds: float,
                   common: dict[str, Any], client_cpus: tuple[int, ...] = (),
                   ) -> tuple[VariantResult, dict[str, Any]]:
    """``tdarc`` with its control socket flooded from another process (module docstring),
    under normal scheduling on ``client_cpus`` (default: all)."""
    import tempfile

    ctx = multiprocessing.get_context("spawn")
    with tempfile.TemporaryDirectory(prefix="tdarc-bench-") as tmp:
        path = os.path.join(tmp, "ctl.sock")
        with ControlServer(path) as server:
            stop, ready = ctx.Event(), ctx.Event()
            counts = ctx.Array("q", 3)
            proc = ctx.Process(target=_ctl_flood, name="bench-ctl-flood",
                               args=(path, stop, ready, counts, client_cpus))
            proc.start()
            try:
                if not ready.wait(30.0):
                    raise TdarcError("the benchmark's control flood did not start in 30 s")
                result = run_variant(cfg, scenario, "tdarc+ctl-flood", seconds, control=server,
                                     **common)
            finally:
                stop.set()
                proc.join(10.0)
                if proc.is_alive():
                    proc.kill()
                    proc.join()
            stats = dict(server.stats)
    return result, {"idle_connections": FLOOD_IDLE, "status_per_s": FLOOD_STATUS_HZ,
                    "client_scheduling": "SCHED_OTHER",
                    "status_answered": int(counts[0]), "status_refused": int(counts[1]),
                    "status_queue_full": int(counts[2]),
                    "server": stats}


def _ratio(a: float, b: float) -> float | None:
    return a / b if b > 0 else None


def _ratios(variants: dict[str, VariantResult]) -> dict[str, float | None]:
    """The report's ratios between variants (``ratios`` in :func:`bench`)."""
    t, b = variants["tdarc"], variants["bare"]
    ratios: dict[str, float | None] = {
        "compute_p50_tdarc_over_bare": _ratio(t.compute["p50_us"], b.compute["p50_us"]),
        "end_to_end_p50_tdarc_over_bare": _ratio(t.end_to_end["p50_us"],
                                                 b.end_to_end["p50_us"]),
    }
    fl = variants["tdarc+ctl-flood"]
    ratios["lateness_p99_ctl_flood_over_quiet"] = _ratio(fl.lateness["p99_us"],
                                                         t.lateness["p99_us"])
    ratios["overruns_ctl_flood_extra"] = fl.overruns - t.overruns
    if "tdarc+telemetry" in variants:
        on = variants["tdarc+telemetry"]
        ratios["lateness_p999_telemetry_on_over_off"] = _ratio(on.lateness["p999_us"],
                                                               t.lateness["p999_us"])
    return ratios


def check_slices(seconds: float, slices: int) -> None:
    """Refuse ``slices`` that are not a count, or slices shorter than :data:`MIN_SLICE_S`."""
    if not (isinstance(slices, int) and slices >= 1):
        raise TdarcError(f"bench: slices {slices!r} must be an integer >= 1")
    if seconds / slices < MIN_SLICE_S:
        raise TdarcError(f"bench: {seconds:g} s in {slices} slices is {seconds / slices:g} s a"
                         f" slice, below the least of {MIN_SLICE_S:g} s (fewer slices or"
                         " more seconds)")


def bench(
    cfg: RobotConfig, scenario: Scenario, seconds: float, *,
    rt_priority: int = 0, lock_memory: bool = False, cpus: tuple[int, ...] = (),
    spin_us: int = 0, telemetry: SinkFactory | None = None, echo: bool = False,
    slices: int = SLICES, sleep_reference: bool = False,
) -> dict[str, Any]:
    """All variants, their ratios and the machine's configuration, as one JSON-able dict.

    ``tdarc`` and ``bare`` run in ``slices`` alternating slices of ``seconds / slices`` each
    (:func:`slice_order`; 1: one after the other, today's order, the telemetry variant
    between them), the other variants after them for ``seconds`` each. With
    ``sleep_reference``, a slice of the loop's clock alone (:func:`run_sleep_reference`)
    follows each pair of slices (``sleep_reference`` in the report). Overruns and late
    replies are measured, not faults here: those safety limits are lifted.
    """
    check_slices(seconds, slices)
    cfg = dataclasses.replace(cfg, safety=dataclasses.replace(
        cfg.safety, max_overruns=1 << 30, stale_periods=1000))
    threads = not echo and cfg.bus.interface is BusInterface.VIRTUAL
    # processes (SocketCAN) start first, under normal scheduling: the boards are not the loop;
    # threads (virtual) after the loop's real-time set-up, to take it (Responder)
    responder = Responder(cfg) if not echo and not threads else None
    t0_ns = time.monotonic_ns()
    client_cpus = tuple(sorted(os.sched_getaffinity(0)))  # before the loop's are set
    common: dict[str, Any] = {"spin_ns": spin_us * 1000, "echo": echo, "t0_ns": t0_ns}
    ratio_kw: dict[str, dict[str, Any]] = {"tdarc": {}, "bare": {"bypass_law": True}}
    parts: dict[str, list[VariantResult]] = {"tdarc": [], "bare": []}
    each = seconds / slices
    variants: dict[str, VariantResult] = {}

    def run_telemetry() -> None:
        assert telemetry is not None
        sink, close = telemetry(cfg, scenario)
        try:
            variants["tdarc+telemetry"] = run_variant(
                cfg, scenario, "tdarc+telemetry", seconds, telemetry=sink, **common)
        finally:
            close()

    try:
        if threads and not cpus:
            cpus = (max(os.sched_getaffinity(0)),)  # the loop and its responders: one CPU
        rt: RealtimeReport = setup_realtime(priority=rt_priority, lock_memory=lock_memory,
                                            cpus=cpus)
        if threads:
            responder = Responder(cfg, rt)
        if responder is not None:
            common["peers"] = responder.schedstat_paths()
        host0 = HostSnapshot.take(loop_priority())
        sleep_parts: list[tuple[NDArray[np.int64], dict[str, Any]]] = []
        for name, k in slice_order(slices):
            parts[name].append(run_variant(cfg, scenario, name, each, **ratio_kw[name],
                                           **common))
            if slices == 1 and name == "tdarc" and telemetry is not None:
                run_telemetry()  # today's order: tdarc, tdarc+telemetry, bare
            if sleep_reference and len(parts["tdarc"]) == len(parts["bare"]) == k + 1:
                sleep_parts.append(run_sleep_reference(each, cfg.period_s,
                                                       spin_ns=spin_us * 1000, t0_ns=t0_ns))
        ratio_host = host_figures(host0, HostSnapshot.take(loop_priority()), 0)
        variants = {"tdarc": pool("tdarc", parts["tdarc"]), **variants,
                    "bare": pool("bare", parts["bare"])}
        if slices > 1 and telemetry is not None:
            run_telemetry()
        variants["tdarc+ctl-flood"], flood = _flood_variant(cfg, scenario, seconds, common,
                                                           client_cpus)
    finally:
        if responder is not None:
            responder.close()
    ratios = _ratios(variants)
    slice_info = slice_report(parts["tdarc"], parts["bare"], each)
    slice_info["host"] = ratio_host  # the whole of the ratio variants' time, set-ups included
    extra = {} if not sleep_reference else {"sleep_reference": sleep_report(
        np.concatenate([s for s, _ in sleep_parts]), [h for _, h in sleep_parts],
        variants["tdarc"], cfg.period_s)}
    return {
        "seconds": seconds,
        "variants": {k: v.as_dict() for k, v in variants.items()},
        "ratios": ratios,
        "slices": slice_info,
        "ctl_flood": flood,
        **extra,
        "machine": {
            "interface": "echo" if echo else cfg.bus.interface.value,
            "channels": list(cfg.channels),
            "cpus_online": os.cpu_count(), "python": platform.python_version(),
            "kernel": platform.release(), "in_uml": bool(os.environ.get("TDARC_IN_UML")),
            "spin_us": spin_us, "telemetry": telemetry is not None, **rt.as_dict(),
            # which build of the control kernel ran: "compiled" (mypyc) or "interpreted"; and
            # of every compiled module (tdarc_hil.base.compiled.MODULES), why
            "control_kernel": kernel.IMPLEMENTATION, "control_kernel_build": kernel.WHY,
            "compiled_modules": dict(compiled.status),
            "responders": "none (echo)" if responder is None else responder.describe(),
            "cpufreq_khz": cpufreq_khz(),
        },
    }
