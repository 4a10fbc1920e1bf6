"""The daemon's shell: open the buses, set up real time, serve control, run the loop, stop safely.

Start-up checks everything that can be checked before anything is opened (config, scenario,
bus load), then opens the buses (closing those already open if one fails: nothing is left
half-started), the control socket, and enters the loop DISARMED. systemd is told READY=1 once
every board has been heard, WATCHDOG=1 from the loop while it keeps its schedule, STATUS= once
a second and STOPPING=1 on the way out. SIGTERM and SIGINT disarm (zero, disabled torque
frames last on every bus) and exit 0.
"""

from __future__ import annotations

import contextlib
import json
import logging
import signal
import types
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from drivers.bus import CanBus, daemon_filters, open_bus
from tdarc_hil.base.errors import ConfigError
from tdarc_hil.loop.daemon import Daemon, DaemonSink, DaemonState
from tdarc_hil.loop.latency import GcPolicy
from tdarc_hil.loop.timing import MonotonicClock, SimulatedClock
from tdarc_hil.loop.tracking import TrackingStats
from tdarc_hil.model.config import RobotConfig
from tdarc_hil.model.scenario import Scenario
from tdarc_hil.service.ctlsocket import ControlServer
from tdarc_hil.service.rt import RealtimeReport, setup_realtime
from tdarc_hil.service.sdnotify import Notifier

if TYPE_CHECKING:
    from tdarc_hil.telemetry.sink import TelemetryOptions, TelemetrySink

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


def open_buses(cfg: RobotConfig) -> list[CanBus]:
    """Open one bus per leg with the daemon's receive filters; all or nothing."""
    buses: list[CanBus] = []
    try:
        for leg in cfg.legs:
            buses.append(open_bus(cfg.bus.interface.value, leg.channel,
                                  filters=daemon_filters(leg.node_ids)))
    except BaseException:
        for bus in buses:
            bus.close()
        raise
    return buses


class _Stop:
    """SIGTERM/SIGINT set a flag the loop checks once per cycle."""

    def __init__(self) -> None:
        self.signal: int | None = None

    def __call__(self, signum: int, frame: types.FrameType | None) -> None:
        self.signal = signum


@contextlib.contextmanager
def _signals(stop: _Stop) -> Iterator[None]:
    old = {s: signal.signal(s, stop) for s in (signal.SIGTERM, signal.SIGINT)}
    try:
        yield
    finally:
        for s, h in old.items():
            signal.signal(s, h)


def run(
    cfg: RobotConfig,
    scenario: Scenario,
    opts: RunOptions,
    *,
    buses: Sequence[CanBus] | None = None,
    sinks: Sequence[DaemonSink] = (),
) -> int:
    """Run the daemon until ``opts.seconds`` pass or a signal arrives; return the exit code."""
    check_startup(cfg)
    own_buses = buses is None
    bus_list = list(buses) if buses is not None else open_buses(cfg)
    notifier = Notifier()
    server: ControlServer | None = None
    tele: TelemetrySink | None = None
    try:
        clock = SimulatedClock() if opts.lockstep else MonotonicClock(opts.spin_us * 1000)
        tracking = TrackingStats() if opts.summary_path is not None else None
        if opts.control_socket is not None:
            # bound before anything else starts: a socket in use stops start-up before any
            # recording begins (it is served from the loop only, once the daemon exists)
            server = ControlServer(opts.control_socket)
        if opts.telemetry is not None and opts.telemetry.enabled:
            from tdarc_hil.telemetry.sink import TelemetrySink

            # before setup_realtime: the worker must not start out with SCHED_FIFO
            tele = TelemetrySink.start(cfg, scenario, opts.telemetry, lockstep=opts.lockstep,
                                       avoid_cpus=opts.cpus)
        daemon = Daemon(cfg, scenario, bus_list, clock, auto_arm=opts.arm,
                        gc_policy=None if opts.lockstep else GcPolicy(),
                        sinks=[s for s in (*sinks, tracking, tele) if s is not None])
        if server is not None:
            server.handler = _with_telemetry(daemon.request, tele)
        rt = (RealtimeReport() if opts.lockstep else
              setup_realtime(priority=opts.rt_priority, lock_memory=opts.lock_memory,
                             cpus=opts.cpus))
        stop = _Stop()
        with _signals(stop):
            code = _loop(daemon, opts, notifier, server, stop, rt)
        if tele is not None:
            tele.close()
        if opts.summary_path is not None:
            _write_summary(opts.summary_path, daemon, rt, tracking, tele)
        return code
    finally:
        notifier.stopping()
        notifier.close()
        if server is not None:
            server.close()
        if tele is not None:
            tele.close()
        if own_buses:
            for bus in bus_list:
                bus.close()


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
    path.write_text(json.dumps(summary, indent=1))


def _with_telemetry(
    request: Callable[[str], dict[str, Any]], tele: TelemetrySink | None
) -> Callable[[str], dict[str, Any]]:
    """The control socket's handler, its replies extended by the telemetry worker's status."""
    if tele is None:
        return request

    def handle(command: str) -> dict[str, Any]:
        reply = request(command)
        reply["telemetry"] = tele.status()
        return reply

    return handle


def _loop(
    daemon: Daemon,
    opts: RunOptions,
    notifier: Notifier,
    server: ControlServer | None,
    stop: _Stop,
    rt: RealtimeReport,
) -> int:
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
            daemon.step()
            cycle = daemon.cycle
            if server is not None:  # in the cycle's slack: never past the next deadline
                server.on_cycle(cycle, daemon.clock.now_ns(),
                                None if daemon.lockstep else daemon.deadline_ns)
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
        daemon.shutdown()
    if stop.signal is not None:
        log.info("signal %d: disarmed and stopping", stop.signal)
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
