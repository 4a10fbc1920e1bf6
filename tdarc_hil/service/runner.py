"""The daemon's shell: open the buses, set up real time, serve control, run the loop, stop safely.

Start-up checks everything that can be checked before anything is opened (config, scenario,
bus load), then opens the run's :class:`~tdarc_hil.service.session.Session` (buses, control
socket, telemetry, daemon: nothing is left half-started, and its shutdown order holds on every
exit path), sets up real time and enters the loop DISARMED. systemd is told READY=1 once
every board has been heard, WATCHDOG=1 from the loop while it keeps its schedule, STATUS= once
a second and STOPPING=1 on the way out. Every terminating signal of
:data:`~tdarc_hil.base.stopsignals.STOP_SIGNALS` (HUP, INT, QUIT, USR1, USR2, TERM), from
the start of :func:`run` to its end, disarms (zero, disabled torque frames, then DISARM, last
on every bus), closes the recording and exits 0; more of them change nothing.
"""

from __future__ import annotations

import json
import logging
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

from drivers.bus import CanBus
from tdarc_hil.base.errors import ConfigError
from tdarc_hil.base.outputs import check_output, write_text
from tdarc_hil.base.stopsignals import StopSignals
from tdarc_hil.loop.daemon import Daemon, DaemonSink, DaemonState
from tdarc_hil.loop.latency import GcPolicy
from tdarc_hil.loop.timing import MonotonicClock, SimulatedClock
from tdarc_hil.loop.tracking import TrackingStats
from tdarc_hil.model.config import RobotConfig
from tdarc_hil.model.scenario import Scenario
from tdarc_hil.service.drive_setup import set_up_drives
from tdarc_hil.service.rt import RealtimeReport, setup_realtime
from tdarc_hil.service.sdnotify import Notifier
from tdarc_hil.service.session import Session

if TYPE_CHECKING:
    from tdarc_hil.telemetry.sink import TelemetryOptions, TelemetrySink

__all__ = ["EXIT_SAFETY_FAULT", "RunOptions", "check_startup", "parse_channels", "run"]

log = logging.getLogger(__name__)

#: Exit status when a run ends (``--seconds``) with a latched safety fault; the systemd unit
#: lists it in RestartPreventExitStatus so that a faulted robot is not restarted blindly.
EXIT_SAFETY_FAULT = 3


@dataclass(frozen=True, slots=True)
class RunOptions:
    seconds: float | None = None
    arm: bool = False
    lockstep: bool = False
    control_socket: Path | None = None
    summary_path: Path | None = None
    rt_priority: int = 0
    lock_memory: bool = False
    cpus: tuple[int, ...] = ()
    spin_us: int = 0
    #: Zenoh telemetry and/or MCAP recording from a worker process (None: neither).
    telemetry: TelemetryOptions | None = None


def check_startup(cfg: RobotConfig) -> None:
    """What must hold before any bus is opened: the bus-load budget of every bus."""
    try:
        from drivers.busload import check_bus_load
    except ImportError:  # pragma: no cover - busload ships with drivers
        return
    check_bus_load(cfg)


def run(
    cfg: RobotConfig,
    scenario: Scenario,
    opts: RunOptions,
    *,
    buses: Sequence[CanBus] | None = None,
    sinks: Sequence[DaemonSink] = (),
) -> int:
    """Run the daemon until ``opts.seconds`` pass or a signal arrives; return the exit code."""
    with StopSignals() as stop:  # from here on a signal is an orderly stop, even in start-up
        return _run(cfg, scenario, opts, stop, buses, sinks)


def _run(cfg: RobotConfig, scenario: Scenario, opts: RunOptions, stop: StopSignals,
         buses: Sequence[CanBus] | None, sinks: Sequence[DaemonSink]) -> int:
    check_startup(cfg)
    if opts.summary_path is not None:  # refused now, not after the run
        check_output(opts.summary_path, what="--summary")
    if buses is None and not opts.lockstep:  # real drives: their set-up, then the loop's bus
        set_up_drives(cfg)
    notifier = Notifier()
    clock = SimulatedClock() if opts.lockstep else MonotonicClock(opts.spin_us * 1000)
    tracking = TrackingStats(cfg.joint_names) if opts.summary_path is not None else None
    session = Session(
        cfg, scenario, clock, buses=buses, telemetry=opts.telemetry, avoid_cpus=opts.cpus,
        control=opts.control_socket, sinks=[*sinks, *([] if tracking is None else [tracking])],
        auto_arm=opts.arm, gc_policy=None if opts.lockstep else GcPolicy())
    try:
        with session:
            # after the telemetry worker started: it must not start out with SCHED_FIFO
            rt = (RealtimeReport() if opts.lockstep else
                  setup_realtime(priority=opts.rt_priority, lock_memory=opts.lock_memory,
                                 cpus=opts.cpus))
            code = _loop(session, opts, notifier, stop, rt)
    finally:
        notifier.stopping()
        notifier.close()
    if opts.summary_path is not None:  # after the session: the telemetry has drained
        _write_summary(opts.summary_path, session.daemon, rt, tracking, session.telemetry)
    return code


def _write_summary(path: Path, daemon: Daemon, rt: RealtimeReport,
                   tracking: TrackingStats | None, tele: TelemetrySink | None) -> None:
    """``--summary``: status, real-time set-up, faults, state changes, tracking, telemetry."""
    summary = daemon.status()
    summary["realtime"] = rt.as_dict()
    summary["faults"] = [{"reason": f.reason.name, "message": f.message, "cycle": f.cycle}
                         for f in daemon.faults]
    summary["state_changes"] = [{"cycle": c, "state": s.name, "why": w}
                                for c, s, w in daemon.state_changes]
    if tracking is not None:
        summary["tracking"] = {"running_cycles": tracking.samples, "joints": tracking.as_dict()}
    if tele is not None:
        summary["telemetry"] = tele.status()
    write_text(path, json.dumps(summary, indent=1), what="--summary")


def _loop(
    session: Session,
    opts: RunOptions,
    notifier: Notifier,
    stop: StopSignals,
    rt: RealtimeReport,
) -> int:
    daemon = session.daemon
    period_ns = daemon.period_ns
    end_cycle = None if opts.seconds is None else round(opts.seconds * 1e9 / period_ns)
    cycles_per_s = max(1, round(1e9 / period_ns))
    watchdog_every = (max(1, notifier.watchdog_usec * 1000 // (2 * period_ns))
                      if notifier.watchdog_usec else 0)
    ready_sent = False
    log.info(
        "running %s: %d legs at %.0f Hz, %s, controllers %s, torque scale %g",
        daemon.cfg.name, len(daemon.legs), 1e9 / period_ns,
        "lock-step" if opts.lockstep else f"real time ({rt.scheduler})",
        ", ".join(f"{leg.cfg.name}={leg.cfg.controller.value}" for leg in daemon.legs),
        daemon.torque_scale,
    )
    overruns_seen = 0
    try:
        while stop.signal is None and (end_cycle is None or daemon.cycle < end_cycle):
            session.step()  # the control socket in the cycle's slack: never past its deadline
            cycle = daemon.cycle
            if not ready_sent and all(all(leg.heard) for leg in daemon.legs):
                ready_sent = True
                log.info("every board heard after %d cycles", cycle)
                notifier.ready(f"{daemon.state.name}, boards heard")
            if watchdog_every and cycle % watchdog_every == 0:
                # healthy: the loop keeps its schedule (no new overrun since the last ping)
                if daemon.overruns == overruns_seen:
                    notifier.watchdog()
                overruns_seen = daemon.overruns
            if cycle % cycles_per_s == 0 and notifier.enabled:
                # O(1): the window's peak since the last report, not its percentiles (a sort
                # of 10,000 values, once a second at the same phase, inside the loop)
                late = daemon.latency.late_cycles if daemon.latency is not None else 0
                notifier.status(
                    f"{daemon.state.name} cycle {cycle} lateness max"
                    f" {daemon.lateness.take_peak() / 1e3:.0f} us in the last second,"
                    f" late cycles {late}, overruns {daemon.overruns}"
                    + (f" torque scale {daemon.torque_scale:g}" if daemon.torque_scale != 1
                       else "")
                    + (f" fault: {daemon.fault.message}" if daemon.fault else "")
                )
    finally:
        # whatever ends the loop, an exception included: zero, disabled torque, DISARM
        # (the session would on its way out; here the log below follows it)
        session.shutdown()
    if stop.signal is not None:
        log.info("%s: disarmed and stopping (%d signal(s) received)", stop.name,
                 stop.received)
    log.info("stopped after %d cycles, %d overruns, state %s", daemon.cycle, daemon.overruns,
             daemon.state.name)
    if stop.signal is None and daemon.state is DaemonState.FAULT:
        return EXIT_SAFETY_FAULT
    return 0


def parse_channels(text: str | None) -> list[str] | None:
    if text is None:
        return None
    channels = [c.strip() for c in text.split(",") if c.strip()]
    if not channels:
        raise ConfigError(f"--channel {text!r} names no channel")
    return channels
