"""Soak under load: the daemon's real-time loop for minutes, with ``stress-ng`` on every core.

The daemon runs its own loop (:class:`tdarc_hil.loop.daemon.Daemon` on
:class:`~tdarc_hil.loop.timing.MonotonicClock`, armed and RUNNING the configured TDARC law) against
the light board responder of :mod:`tdarc_hil.bench.responders` (a thread on python-can's virtual
bus, a separate process on SocketCAN), while ``stress-ng --cpu N`` keeps the CPUs busy. Every
cycle's wake-up lateness and its SYNC-to-torque time are kept (not only the last window), and every
overrun is listed: the cycle, when, by how much the cycle ended past the next deadline, and how
many periods the schedule skipped. It is a benchmark, not a test: nothing is asserted; the
staleness and overrun limits are lifted so that the run measures instead of faulting, and it
prints one JSON object.

The daemon runs as ``tdarc-hil run`` does: memory locked and pre-faulted (``--no-mlockall``
to compare), the collector kept out of RUNNING (:class:`tdarc_hil.loop.latency.GcPolicy`), every
late cycle attributed (:class:`tdarc_hil.loop.latency.Attribution`). The JSON gives the late
cycles (>= 1 ms) by cause, every stall of 5 ms or more with its figures (collections, page
faults, switches, time on the CPU and on the run queue, steal), what the stall witnesses
(:mod:`benchmarks.witness`: one process per CPU at ``SCHED_FIFO`` 99) saw at that moment and
a verdict, the collections while RUNNING by generation, and the machine's load and steal
time over the run.

``stress-ng`` must be installed for the load (Debian: ``apt-get install stress-ng``; only this
benchmark needs it, the tests do not).

Usage (from the repository root)::

    python -m benchmarks.soak [--minutes 10] [--stress-cpus 2] [--rt-priority 80]
                              [--interface virtual|socketcan] [--channel vcan0,vcan1]
                              [--period-s 0.001] [--spin-us 0] [--telemetry] [--out soak.json]
                              [--no-mlockall] [--no-witness]

Over vcan inside User-Mode Linux (one CPU; 1 kHz does not fit a cross-process round trip
there, so use a longer period)::

    python -m harness.vcan --timeout 900 --module benchmarks.soak -- \\
        --interface socketcan --channel vcan0,vcan1 --period-s 0.004 --minutes 2 --stress-cpus 1
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import multiprocessing
import os
import platform
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from benchmarks.census import Census, RtNote, competitors
from benchmarks.witness import Witnesses, WitnessReport, overlap
from tdarc_hil.base.errors import TdarcError
from tdarc_hil.base.resources import config_path
from tdarc_hil.bench.responders import Responder
from tdarc_hil.loop.daemon import CycleSample, Daemon, DaemonSink, DaemonState
from tdarc_hil.loop.latency import CAUSES, GcPolicy, LateCycle
from tdarc_hil.loop.timing import MonotonicClock
from tdarc_hil.model.config import BusInterface, RobotConfig, load_robot
from tdarc_hil.model.scenario import Scenario
from tdarc_hil.service.rt import setup_realtime
from tdarc_hil.service.session import open_buses

if TYPE_CHECKING:
    from tdarc_hil.telemetry.sink import TelemetrySink

#: Seconds of running before the measurement starts (arming, blending in, settling).
WARMUP_S = 1.0
#: Overruns listed one by one in the JSON (all are counted).
MAX_LISTED_OVERRUNS = 2000
#: The largest overruns kept apart, whenever they happen.
LARGEST_KEPT = 10


class CycleLog(DaemonSink):
    """A daemon sink keeping every cycle's timing in preallocated arrays (no allocation)."""

    def __init__(self, capacity: int) -> None:
        self.cycle = np.zeros(capacity, dtype=np.int64)
        self.lateness_ns = np.zeros(capacity, dtype=np.int64)
        self.end_to_end_ns = np.zeros(capacity, dtype=np.int64)
        self.compute_ns = np.zeros(capacity, dtype=np.int64)
        self.n = 0
        self.recording = False

    def on_cycle(self, s: CycleSample) -> None:
        if not self.recording or self.n >= self.cycle.size:
            return
        i = self.n
        self.cycle[i] = s.cycle
        self.lateness_ns[i] = s.lateness_ns
        self.end_to_end_ns[i] = s.end_to_end_ns
        self.compute_ns[i] = s.compute_ns
        self.n = i + 1


def stats_us(values_ns: NDArray[np.int64]) -> dict[str, float | int | None]:
    """count, mean, p50, p99, p99.9, p99.99 and max of nanosecond values, in microseconds."""
    if values_ns.size == 0:
        return {"count": 0, "mean_us": None, "p50_us": None, "p99_us": None, "p999_us": None,
                "p9999_us": None, "max_us": None}
    p50, p99, p999, p9999 = np.percentile(values_ns, [50.0, 99.0, 99.9, 99.99]) / 1e3
    return {"count": int(values_ns.size), "mean_us": float(values_ns.mean()) / 1e3,
            "p50_us": float(p50), "p99_us": float(p99), "p999_us": float(p999),
            "p9999_us": float(p9999), "max_us": float(values_ns.max()) / 1e3}


def lateness_histogram(values_ns: NDArray[np.int64]) -> dict[str, int]:
    """Cycles by wake-up lateness bucket."""
    edges_us = [0, 10, 50, 100, 250, 500, 1000, 2000, 5000]
    out = {}
    us = values_ns / 1e3
    for lo, hi in zip(edges_us, [*edges_us[1:], None], strict=True):
        mask = us >= lo if hi is None else (us >= lo) & (us < hi)
        out[f">={lo}us" if hi is None else f"{lo}-{hi}us"] = int(mask.sum())
    return out


def machine() -> dict[str, Any]:
    model = ""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return {"cpu_model": model, "cpus_online": os.cpu_count(), "kernel": platform.release(),
            "python": platform.python_version(), "in_uml": bool(os.environ.get("TDARC_IN_UML")),
            "hostname_kind": "User-Mode Linux guest" if os.environ.get("TDARC_IN_UML")
            else "host"}


def load_snapshot() -> dict[str, Any]:
    """The machine's load now: load averages, runnable tasks, steal time per CPU (ms)."""
    out: dict[str, Any] = {"loadavg": [round(v, 2) for v in os.getloadavg()]}
    steal: dict[str, float] = {}
    try:
        for line in Path("/proc/stat").read_text().splitlines():
            f = line.split()
            if f and f[0].startswith("cpu") and len(f) > 8:
                steal[f[0]] = int(f[8]) * 1000.0 / os.sysconf("SC_CLK_TCK")
            elif f and f[0] == "procs_running":
                out["procs_running"] = int(f[1])
    except OSError:
        pass
    out["steal_ms"] = steal
    return out


def load_during(before: dict[str, Any], after: dict[str, Any], seconds: float) -> dict[str, Any]:
    """Steal time accrued per CPU between two snapshots, and the load averages at the end."""
    steal = {k: round(after["steal_ms"].get(k, 0.0) - v, 1)
             for k, v in before["steal_ms"].items()}
    return {"loadavg_before": before["loadavg"], "loadavg_after": after["loadavg"],
            "steal_ms": steal,
            "steal_percent_of_one_cpu": round(steal.get("cpu", 0.0) / (10 * seconds), 3)
            if seconds > 0 else None}


def stall_verdict(rec: LateCycle, seen: dict[str, Any],
                  others: list[dict[str, Any]] | None = None) -> str:
    """Where a stall came from, as far as the figures show (see benchmarks.witness and
    benchmarks.census)."""
    cause = rec.cause.name.lower()
    if cause in ("gc", "major_fault", "minor_faults"):
        return f"the process: {cause}"
    worst = max((v["late_ms"] for v in seen.values()), default=0.0)
    if worst * 1e6 >= rec.delay_ns / 2:
        both = [c for c, v in seen.items() if v["late_ms"] * 1e6 >= rec.delay_ns / 2]
        return (f"outside the process: the witness on CPU {','.join(both)} was"
                f" {worst:.1f} ms late at the same time")
    if cause == "steal":
        return "outside the process: steal time"
    if others:
        who = ", ".join(f"{o['comm']} pid {o['pid']} (FIFO {o['priority']},"
                        f" {o['cpu_ms_in_interval']:.0f} ms CPU)" for o in others[:3])
        return f"outside the process: another real-time process ran then: {who}"
    return f"not seen by a witness ({cause}): the process, or a task above it on its CPU" \
        if seen else f"no witness ran ({cause})"


def stalls_listed(daemon: Daemon, first: int, witnesses: list[WitnessReport],
                  census: list[RtNote] | None = None) -> list[dict[str, Any]]:
    """Every stall kept by the daemon's attribution from index ``first`` on, with a verdict."""
    if daemon.latency is None:
        return []
    out = []
    for rec in daemon.latency.stalls[first:]:
        end = daemon.t_start_ns + rec.end_ns
        seen = overlap(witnesses, end - rec.window_ns, end) if witnesses else {}
        others = competitors(census or [], end - rec.window_ns, end)
        out.append({**rec.as_dict(),
                    # where in CLOCK_MONOTONIC's second and 100 ms the stall ended: a
                    # periodic source (a timer, a CPU quota's period) lines them up
                    "phase_in_second_ms": round(end % 1_000_000_000 / 1e6, 1),
                    "phase_in_100ms_ms": round(end % 100_000_000 / 1e6, 1),
                    "witnesses": seen, "other_realtime_tasks": others,
                    "verdict": stall_verdict(rec, seen, others)})
    return out


def start_stress(cpus: int, seconds: float) -> subprocess.Popen[bytes] | None:
    """``stress-ng --cpu N`` for ``seconds`` (None when N is 0); a TdarcError if it is missing."""
    if cpus <= 0:
        return None
    exe = shutil.which("stress-ng")
    if exe is None:
        raise TdarcError("stress-ng is not installed (Debian: apt-get install stress-ng);"
                         " or pass --stress-cpus 0")
    return subprocess.Popen([exe, "--cpu", str(cpus), "--timeout", f"{int(seconds) + 1}s",
                             "--quiet"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            start_new_session=True)


def stop_stress(proc: subprocess.Popen[bytes] | None) -> int | None:
    if proc is None:
        return None
    if proc.poll() is None:
        os.killpg(proc.pid, signal.SIGTERM)
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    return proc.returncode


def responder_realtime(priority: int) -> str:
    """Put the running board responders (threads or processes) under SCHED_FIFO ``priority``.

    The boards of a robot are micro-controllers that the host's load does not slow down; a
    responder left under normal scheduling next to ``stress-ng`` would measure itself (and, as
    a thread, hold the GIL while preempted, which the loop would then wait for). The
    responders of :class:`tdarc_hil.bench.responders.Responder` are found by their names.
    """
    ids = [t.native_id for t in threading.enumerate()
           if t.name.startswith("bench-responder") and t.native_id is not None]
    ids += [pr.pid for pr in multiprocessing.active_children()
            if pr.name.startswith("bench-responder") and pr.pid is not None]
    if priority <= 0:
        return f"SCHED_OTHER ({len(ids)} responders)"
    if not ids:
        return "SCHED_OTHER (no responder found by name)"
    try:
        for tid in ids:
            os.sched_setscheduler(tid, os.SCHED_FIFO, os.sched_param(priority))
    except OSError as err:
        return f"SCHED_OTHER (SCHED_FIFO {priority} refused: {err.strerror})"
    return f"SCHED_FIFO {priority} ({len(ids)} responders)"


def measure(daemon: Daemon, log: CycleLog, cycles: int) -> dict[str, Any]:
    """Run ``cycles`` periods, logging every cycle; every overrun, listed."""
    overruns: list[dict[str, Any]] = []
    skipped_hist: dict[int, int] = {}
    largest: list[dict[str, Any]] = []
    n_overruns = 0
    biggest_excess_ns = 0
    period_ns = daemon.period_ns
    cycle0 = daemon.cycle
    log.recording = True
    end = cycle0 + cycles
    while daemon.cycle < end:
        before = daemon.cycle
        daemon.step()
        jump = daemon.cycle - before
        if jump > 1:
            n_overruns += 1
            skipped_hist[jump - 1] = skipped_hist.get(jump - 1, 0) + 1
            i = log.n - 1
            excess = int(log.lateness_ns[i] + log.end_to_end_ns[i]) - period_ns
            biggest_excess_ns = max(biggest_excess_ns, excess)
            entry = {
                "cycle": int(before), "t_s": round((before - cycle0) * period_ns * 1e-9, 3),
                "lateness_us": round(int(log.lateness_ns[i]) / 1e3, 1),
                "cycle_us": round(int(log.end_to_end_ns[i]) / 1e3, 1),
                # wake-up lateness + SYNC-to-torque - period: the cycle's end past the
                # next deadline, without the sink's few microseconds after the torque
                "past_next_deadline_us": round(excess / 1e3, 1),
                "skipped_periods": jump - 1}
            if len(overruns) < MAX_LISTED_OVERRUNS:
                overruns.append(entry)
            largest.append(entry)
            if len(largest) > 2 * LARGEST_KEPT:
                largest.sort(key=lambda o: -o["past_next_deadline_us"])
                del largest[LARGEST_KEPT:]
    log.recording = False
    return {"counted_here": n_overruns,
            "largest_past_next_deadline_us": round(biggest_excess_ns / 1e3, 1),
            "max_skipped_in_one": max(skipped_hist, default=0),
            "by_periods_skipped": {str(k): skipped_hist[k] for k in sorted(skipped_hist)},
            "largest": sorted(largest, key=lambda o: -o["past_next_deadline_us"])[:LARGEST_KEPT],
            "listed": overruns}


def warm_up(daemon: Daemon) -> None:
    """Step until RUNNING and at least :data:`WARMUP_S` have passed."""
    t_warm = time.monotonic() + WARMUP_S
    while time.monotonic() < t_warm or daemon.state is not DaemonState.RUNNING:
        daemon.step()
        if daemon.state is DaemonState.FAULT or time.monotonic() > t_warm + 10:
            raise TdarcError(f"soak: not RUNNING after warm-up: {daemon.status()}")


def start_recording(cfg: RobotConfig, scenario: Scenario, path: Path,
                    cpus: tuple[int, ...]) -> TelemetrySink:
    """The telemetry worker recording to ``path`` (no Zenoh publishing)."""
    from tdarc_hil.telemetry.sink import TelemetryOptions, TelemetrySink

    return TelemetrySink.start(cfg, scenario, TelemetryOptions(publish=False, record_path=path),
                               lockstep=False, avoid_cpus=cpus)


def soak(cfg: RobotConfig, scenario: Scenario, seconds: float, *, rt_priority: int,  # noqa: PLR0915
         lock_memory: bool, cpus: tuple[int, ...], spin_us: int, stress_cpus: int,
         telemetry: bool, responder_priority: int, witness: bool = True) -> dict[str, Any]:
    """Run the soak (see the module docstring) and return its figures as a JSON-able dict."""
    cfg = dataclasses.replace(cfg, safety=dataclasses.replace(
        cfg.safety, max_overruns=1 << 30, stale_periods=1 << 20))
    cycles_wanted = round(seconds / cfg.period_s)
    log = CycleLog(cycles_wanted + 16)
    started_utc = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())
    # before the load: spawning them under stress-ng takes long
    witnesses = Witnesses() if witness else None
    witness_reports: list[WitnessReport] = []
    # other processes at the loop's priority or above (the witnesses cannot see those)
    census = (Census(rt_priority, [os.getpid(), *witnesses.pids()] if witnesses else
                     [os.getpid()]) if witness and rt_priority > 0 else None)
    census_notes: list[RtNote] = []
    stress = start_stress(stress_cpus, seconds + WARMUP_S + 30)
    tele_close: TelemetrySink | None = None
    tele_dir: Path | None = None
    responder = Responder(cfg)  # started before the loop's real time
    try:
        responder_sched = responder_realtime(responder_priority)
        if telemetry:
            tele_dir = Path(tempfile.mkdtemp(prefix="tdarc-soak-"))
            tele_close = start_recording(cfg, scenario, tele_dir / "soak.mcap", cpus)
        rt = setup_realtime(priority=rt_priority, lock_memory=lock_memory, cpus=cpus)
        buses = open_buses(cfg)
        try:
            daemon = Daemon(cfg, scenario, buses, MonotonicClock(spin_us * 1000), auto_arm=True,
                            sinks=[log] if tele_close is None else [log, tele_close],
                            gc_policy=GcPolicy())
            warm_up(daemon)
            assert daemon.latency is not None
            late0 = list(daemon.latency.by_cause)
            stalls0 = len(daemon.latency.stalls)
            gc0 = list(daemon.latency.gc.runs_running)
            load0 = load_snapshot()
            overruns0, skipped0, cycle0 = daemon.overruns, daemon.skipped_periods, daemon.cycle
            c0 = {f: sum(getattr(leg.counters, f) for leg in daemon.legs)
                  for f in ("missed_replies", "held_cycles", "tx_failed", "late_frames",
                            "decode_errors", "state_frames")}
            t0 = time.monotonic()
            listing = measure(daemon, log, cycles_wanted)
            wall_s = time.monotonic() - t0
            load = load_during(load0, load_snapshot(), wall_s)
            late = {c: n - n0 for c, n, n0 in zip(CAUSES, daemon.latency.by_cause, late0,
                                                   strict=True)}
            gc_running = [n - n0 for n, n0 in zip(daemon.latency.gc.runs_running, gc0,
                                                  strict=True)]
            gc_state = {"runs_while_running_by_generation": gc_running,
                        "collector": daemon.latency.gc.as_dict(),
                        "policy": daemon.gc_policy.as_dict() if daemon.gc_policy else None}
            daemon.shutdown()
            counters = {f: sum(getattr(leg.counters, f) for leg in daemon.legs) - v
                        for f, v in c0.items()}
            faults = [{"reason": f.reason.name, "message": f.message} for f in daemon.faults]
            state = daemon.state.name
            ran = daemon.cycle - cycle0
            skipped = daemon.skipped_periods - skipped0
            overrun_count = daemon.overruns - overruns0
        finally:
            for bus in buses:
                bus.close()
    finally:
        responder.close()
        stress_rc = stop_stress(stress)
        if witnesses is not None:
            witness_reports = witnesses.stop()
        if census is not None:
            census_notes = census.stop()
        tele_stats: dict[str, Any] = {}
        if tele_close is not None:
            tele_stats = tele_close.close()
            tele_stats = {"sink": tele_close.status(), "worker": tele_stats}
        if tele_dir is not None:
            shutil.rmtree(tele_dir, ignore_errors=True)
    n = log.n
    lat = log.lateness_ns[:n]
    e2e = log.end_to_end_ns[:n]
    return {
        "benchmark": "soak",
        "started_utc": started_utc,
        "seconds": seconds,
        "wall_s": round(wall_s, 3),
        "period_s": cfg.period_s,
        "rate_hz": round(1.0 / cfg.period_s, 3),
        "interface": cfg.bus.interface.value,
        "channels": list(cfg.channels),
        "law": [leg.controller.value for leg in cfg.legs],
        "stress": {"tool": "stress-ng", "cpu_workers": stress_cpus,
                   "exit_code_after_stop": stress_rc},
        "realtime": rt.as_dict(),
        "responder": {"kind": "thread" if cfg.bus.interface is BusInterface.VIRTUAL
                      else "process", "scheduling": responder_sched},
        "machine": machine(),
        "schedule": {
            "cycles_on_the_clock": ran,
            "cycles_run": n,
            "skipped_periods": skipped,
            "clock_accounting_ok": ran == n + skipped,
            "expected_from_wall_clock": round(wall_s / cfg.period_s),
        },
        "lateness": stats_us(lat),
        "lateness_histogram": lateness_histogram(lat),
        "sync_to_torque": stats_us(e2e),
        "compute": stats_us(log.compute_ns[:n]),
        "overruns": {"count": overrun_count, **listing},
        "frames": counters,
        "missed_replies": counters["missed_replies"],
        "late_cycles": {"over_ms": 1.0, "count": sum(late.values()), "by_cause": late},
        "stalls_over_5ms": (stalls := stalls_listed(daemon, stalls0, witness_reports,
                                                    census_notes)),
        "stalls_by_verdict": {
            "count": len(stalls),
            "outside_the_process": sum(s["verdict"].startswith("outside") for s in stalls),
            "the_process": sum(s["verdict"].startswith("the process") for s in stalls),
            "not_seen_by_a_witness": sum(s["verdict"].startswith(("not seen", "no witness"))
                                         for s in stalls)},
        "witnesses": [w.as_dict() for w in witness_reports],
        "other_realtime_tasks": sorted({(n.comm, n.pid, n.priority) for n in census_notes}),
        "load": load,
        "gc": gc_state,
        "faults": faults,
        "final_state": state,
        "telemetry": tele_stats,
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.soak", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--minutes", type=float, default=10.0, help="measured minutes")
    parser.add_argument("--stress-cpus", type=int, default=os.cpu_count() or 1,
                        help="stress-ng --cpu workers (default: one per CPU; 0: no load)")
    is_root = os.geteuid() == 0
    parser.add_argument("--rt-priority", type=int, default=80 if is_root else 0,
                        help="SCHED_FIFO priority of the loop (default 80 as root, else 0)")
    parser.add_argument("--responder-rt-priority", type=int, default=None,
                        help="SCHED_FIFO priority of the board responder (default: the"
                             " loop's minus 1; 0: normal scheduling)")
    parser.add_argument("--mlockall", action="store_true", default=True,
                        help="lock memory (the default; kept for older command lines)")
    parser.add_argument("--no-mlockall", dest="mlockall", action="store_false",
                        help="do not lock memory")
    parser.add_argument("--no-witness", dest="witness", action="store_false",
                        help="no stall witness processes (one per CPU at SCHED_FIFO 99)")
    parser.add_argument("--cpus", default="", help="CPU affinity of the loop, e.g. 1")
    parser.add_argument("--spin-us", type=int, default=0,
                        help="busy-wait this long before each deadline")
    parser.add_argument("--interface", choices=["virtual", "socketcan"], default="virtual")
    parser.add_argument("--channel", default=None, help="channels, one per leg")
    parser.add_argument("--period-s", type=float, default=None,
                        help="control period (default: the config's, 0.001)")
    parser.add_argument("--config", type=Path, default=None, help="robot config (ccub.toml)")
    parser.add_argument("--scenario", default="s1-slow")
    parser.add_argument("--telemetry", action="store_true",
                        help="also record to a temporary MCAP file from the telemetry worker")
    parser.add_argument("--out", type=Path, default=None, help="also write the JSON here")
    args = parser.parse_args(argv)
    if not args.minutes > 0:
        parser.error(f"--minutes {args.minutes} must be > 0")
    cfg = load_robot(args.config or config_path("ccub.toml"))
    cfg = cfg.with_interface(BusInterface(args.interface))
    if args.channel is not None:
        cfg = cfg.with_channels([c.strip() for c in args.channel.split(",")])
    elif args.interface == "virtual":
        cfg = cfg.with_channels([f"soak{os.getpid()}-{leg.name}" for leg in cfg.legs])
    if args.period_s is not None:
        cfg = dataclasses.replace(cfg, period_s=args.period_s, bus=dataclasses.replace(
            cfg.bus, reply_deadline_s=0.85 * args.period_s))
    scenario = Scenario.load(config_path(f"scenarios/{args.scenario}.toml"))
    cpus = tuple(int(c) for c in args.cpus.split(",") if c.strip())
    result = soak(cfg, scenario, args.minutes * 60.0, rt_priority=args.rt_priority,
                  lock_memory=args.mlockall, cpus=cpus, spin_us=args.spin_us,
                  stress_cpus=args.stress_cpus, telemetry=args.telemetry,
                  responder_priority=(max(0, args.rt_priority - 1)
                                      if args.responder_rt_priority is None
                                      else args.responder_rt_priority),
                  witness=args.witness)
    text = json.dumps(result, indent=1)
    if args.out is not None:
        args.out.write_text(text + "\n")
    sys.stdout.write(text + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
