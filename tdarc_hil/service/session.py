"""One run's resources, opened in one order and closed in one order on every exit path.

:class:`Session` is the shell ``tdarc-hil run`` (:mod:`tdarc_hil.service.runner`), the
in-process lock-step runs (:mod:`tdarc_hil.service.inprocess`: demo, compare, sweeps, tests)
and every variant of ``tdarc-hil bench`` (:mod:`tdarc_hil.bench`) run in::

    with Session(cfg, scenario, clock, telemetry=opts, control=path, auto_arm=True) as s:
        while ...:
            s.step()  # the daemon's cycle, then the control socket in its slack
    # the robot is safe, every resource closed, the telemetry drained

Entering opens, in this order (nothing is left half-started: a failure closes what was
opened and raises):

1. the buses, one per leg (:func:`open_buses`, or the ``open_buses`` given; ``buses``
   given are the caller's, used and not closed);
2. the control socket (a path: bound here, before any recording begins, so that a socket in
   use stops start-up; a :class:`~tdarc_hil.service.ctlsocket.ControlServer` given is the
   caller's, answered and not closed);
3. telemetry (:class:`~tdarc_hil.telemetry.sink.TelemetrySink`: options start its worker,
   before the caller takes real-time scheduling; a sink given is handed over and closed here);
4. the daemon, pushing to ``sinks`` and then to the telemetry sink; the control socket's
   handler is its ``request``, each reply with the telemetry's status when there is one.

Leaving, by return or exception (``KeyboardInterrupt`` included), in this order, each step
whatever the previous ones raised:

1. :meth:`shutdown`: zero, disabled torque frames, then DISARM, on every bus (once; a caller
   may do it first, as ``run``'s loop does);
2. the control socket closed (if it is the session's);
3. the buses closed (if they are the session's);
4. telemetry last: the worker drains both rings, finishes the MCAP file and exits
   (:attr:`telemetry_stats`).

The first error raised while leaving is raised once all steps have run (the one the ``with``
body raised, if any, takes precedence).
"""

from __future__ import annotations

import logging
import time
import types
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from drivers.bus import CanBus, CanFilter, daemon_filters, open_bus
from drivers.links import link_of
from tdarc_hil.loop.daemon import Daemon, DaemonSink
from tdarc_hil.loop.timing import Clock
from tdarc_hil.model.config import LegConfig, RobotConfig
from tdarc_hil.model.scenario import Scenario
from tdarc_hil.service.ctlsocket import ControlServer
from tdarc_hil.telemetry.sink import TelemetryOptions, TelemetrySink

log = logging.getLogger(__name__)


def leg_filters(leg: LegConfig) -> list[CanFilter]:
    """The daemon's receive filters on one leg's bus: the project's own
    (:func:`drivers.bus.daemon_filters`), or every id the leg's drive link reads."""
    if leg.drive is None:
        return daemon_filters(leg.node_ids)
    return [CanFilter(can_id) for can_id in link_of(leg.drive, leg=leg.name).receive_ids()]


def open_buses(cfg: RobotConfig) -> list[CanBus]:
    """Open one bus per leg with the daemon's receive filters; all or nothing."""
    buses: list[CanBus] = []
    try:
        for leg in cfg.legs:
            buses.append(open_bus(cfg.bus.interface.value, leg.channel,
                                  filters=leg_filters(leg)))
    except BaseException:
        for bus in buses:
            bus.close()
        raise
    return buses


def with_telemetry(request: Callable[[str], dict[str, Any]],
                   tele: TelemetrySink | None) -> Callable[[str], dict[str, Any]]:
    """A control-socket handler: ``request``'s replies extended by the telemetry's status."""
    if tele is None:
        return request

    def handle(command: str) -> dict[str, Any]:
        reply = request(command)
        reply["telemetry"] = tele.status()
        return reply

    return handle


class Session:
    """Buses, control socket, telemetry and daemon of one run (see the module docstring).

    Parameters
    ----------
    cfg, scenario, clock
        The run: the daemon's config, scenario and clock (simulated: lock-step).
    buses
        The caller's buses, one per leg (not closed here); default: ``open_buses(cfg)``.
    open_buses
        Opens the session's own buses (default :func:`open_buses`).
    telemetry
        Options to start a :class:`~tdarc_hil.telemetry.sink.TelemetrySink` with (nothing
        if they enable nothing), or a started one, which the session then closes.
    avoid_cpus
        CPUs the telemetry worker stays off (the loop's).
    control
        A control-socket path to bind, or the caller's server; None: no control socket.
    sinks
        The daemon's other sinks, pushed to before the telemetry sink.
    daemon_options
        Passed to :class:`~tdarc_hil.loop.daemon.Daemon` (``auto_arm``, ``gc_policy``, ...).
    """

    def __init__(
        self,
        cfg: RobotConfig,
        scenario: Scenario,
        clock: Clock,
        *,
        buses: Sequence[CanBus] | None = None,
        open_buses: Callable[[RobotConfig], Sequence[CanBus]] = open_buses,
        telemetry: TelemetryOptions | TelemetrySink | None = None,
        avoid_cpus: tuple[int, ...] = (),
        control: Path | ControlServer | None = None,
        sinks: Sequence[DaemonSink] = (),
        **daemon_options: Any,
    ) -> None:
        self.cfg = cfg
        self.scenario = scenario
        self.clock = clock
        self._given_buses = None if buses is None else list(buses)
        self._open_buses = open_buses
        self._telemetry_arg = telemetry
        self._avoid_cpus = avoid_cpus
        self._control_arg = control
        self._sinks = tuple(sinks)
        self._daemon_options = daemon_options
        self.buses: list[CanBus] = []
        self.control: ControlServer | None = None
        self.telemetry: TelemetrySink | None = None
        #: The telemetry worker's final statistics (after the session; empty without).
        self.telemetry_stats: dict[str, Any] = {}
        self._daemon: Daemon | None = None
        self._own_buses = False
        self._own_control = False
        self._shut_down = False
        self._closed = False

    @property
    def daemon(self) -> Daemon:
        """The daemon (once the session is entered; it stays readable after)."""
        if self._daemon is None:
            raise RuntimeError("the session has no daemon: enter it first")
        return self._daemon

    # -- opening ------------------------------------------------------------------------

    def __enter__(self) -> Session:
        try:
            self._open()
        except BaseException:
            self.close()
            raise
        return self

    def _open(self) -> None:
        opts = self._telemetry_arg
        if isinstance(opts, TelemetrySink):
            self.telemetry = opts  # handed over: closed here, whatever happens
        if self._given_buses is not None:
            self.buses = self._given_buses
        else:
            self._own_buses = True
            self.buses = list(self._open_buses(self.cfg))
        if isinstance(self._control_arg, ControlServer):
            self.control = self._control_arg
        elif self._control_arg is not None:
            self.control = ControlServer(self._control_arg)
            self._own_control = True
        if isinstance(opts, TelemetryOptions) and opts.enabled:
            self.telemetry = TelemetrySink.start(self.cfg, self.scenario, opts,
                                                 lockstep=self.clock.simulated,
                                                 avoid_cpus=self._avoid_cpus)
        sinks = self._sinks if self.telemetry is None else (*self._sinks, self.telemetry)
        self._daemon = Daemon(self.cfg, self.scenario, self.buses, self.clock, sinks=sinks,
                              **self._daemon_options)
        if self.control is not None:
            self.control.handler = with_telemetry(self._daemon.request, self.telemetry)

    # -- the cycle ----------------------------------------------------------------------

    def step(self) -> None:
        """One cycle: the daemon's :meth:`~tdarc_hil.loop.daemon.Daemon.step`, then
        :meth:`serve_control`."""
        self.daemon.step()
        if self.control is not None:
            self.serve_control()

    def serve_control(self) -> None:
        """Answer the control socket in what is left of the cycle (once its torque frames
        are out: :meth:`ControlServer.on_cycle`), if the session has one.

        The server's time is the wall clock's (``time.monotonic_ns``) whatever the daemon's
        clock: its clients and its connections' lifetimes are, and a lock-step run's
        simulated time goes at the run's pace. In real time its work is bounded by the
        loop's next deadline; in lock-step by its counts alone.
        """
        if self.control is not None:
            daemon = self.daemon
            self.control.on_cycle(time.monotonic_ns(),
                                  None if daemon.lockstep else daemon.deadline_ns)

    # -- closing ------------------------------------------------------------------------

    def shutdown(self) -> None:
        """Leave the robot safe (zero, disabled torque, then DISARM, on every bus), once."""
        if self._shut_down or self._daemon is None:
            return
        self._shut_down = True
        self._daemon.shutdown()

    def close(self) -> None:
        """Shut down, then close the control socket, the buses and telemetry (module
        docstring); safe to call twice."""
        if self._closed:
            return
        self._closed = True
        first: BaseException | None = None
        for step in (self.shutdown, self._close_control, self._close_buses,
                     self._close_telemetry):
            try:
                step()
            except BaseException as err:  # every step runs; the first error is raised
                if first is None:
                    first = err
                else:
                    log.error("while closing the session, after %r: %r", first, err)
        if first is not None:
            raise first

    def _close_control(self) -> None:
        if self.control is not None and self._own_control:
            self.control.close()

    def _close_buses(self) -> None:
        if not self._own_buses:
            return
        first: BaseException | None = None
        for bus in self.buses:
            try:
                bus.close()
            except BaseException as err:
                first = first or err
        if first is not None:
            raise first

    def _close_telemetry(self) -> None:
        if self.telemetry is not None:
            self.telemetry_stats = self.telemetry.close()

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: types.TracebackType | None) -> None:
        if exc is None:
            self.close()
            return
        try:
            self.close()
        except BaseException as err:  # the body's exception is the one that matters
            log.error("while closing the session after %r: %r", exc, err)

