"""The daemon and the emulator together in one process, in lock-step.

Used by ``tdarc-hil demo`` and ``compare`` and by the tests: no CAN hardware, no vcan, no root.
The daemon runs the same loop code as on the robot, on simulated time, in the calling thread.
By default the buses are :class:`~drivers.bus.InProcessBus` es and the emulator runs in the
same thread, as the buses' service, whenever the daemon waits for replies: no thread, no copy
of a frame. ``bus="virtual"`` runs the same over python-can's virtual interface with the
emulator in a thread; both send the same frames in the same order, so both give the same run.
"""

from __future__ import annotations

import itertools
import logging
import os
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Literal

from drivers.bus import CanBus, InProcessNetwork
from tdarc_hil.analysis.record import RunRecorder
from tdarc_hil.base.stopsignals import StopSignals
from tdarc_hil.loop.daemon import CycleSample, Daemon, DaemonSink, OnCycle
from tdarc_hil.loop.timing import SimulatedClock
from tdarc_hil.model.config import BusInterface, RobotConfig
from tdarc_hil.model.scenario import Scenario
from tdarc_hil.service.ctlsocket import ControlServer
from tdarc_hil.service.session import Session, leg_filters, open_buses
from tdarc_hil.telemetry.sink import TelemetryOptions, TelemetrySink

log = logging.getLogger(__name__)

_runs = itertools.count()

Progress = Callable[[float, float], None]


@dataclass
class InProcessRun:
    daemon: Daemon
    recorder: RunRecorder
    wall_s: float
    sim_s: float
    #: The telemetry worker's final statistics (empty without telemetry).
    telemetry: dict[str, Any] = field(default_factory=dict)
    #: The signal that stopped the run before its end (``stop``), or None.
    signal: int | None = None

    @property
    def realtime_factor(self) -> float:
        return self.sim_s / self.wall_s if self.wall_s > 0 else float("inf")


def run_in_process(
    cfg: RobotConfig,
    scenario: Scenario,
    seconds: float,
    *,
    seed: int = 0,
    noise_rad: float | None = None,
    progress: Progress | None = None,
    telemetry: TelemetryOptions | TelemetrySink | None = None,
    bus: Literal["inprocess", "virtual"] = "inprocess",
    control: ControlServer | None = None,
    on_end: Callable[[RunRecorder], None] | None = None,
    stop: StopSignals | None = None,
) -> InProcessRun:
    """Run daemon and emulator in lock-step for ``seconds`` of simulated time, armed.

    ``bus`` is ``"inprocess"`` (one thread) or ``"virtual"`` (python-can, the emulator in a
    thread); the run is the same on both.

    With ``telemetry``, a :class:`~tdarc_hil.telemetry.sink.TelemetrySink` publishes and records
    the run from its worker process, exactly as in ``tdarc-hil run``: options to start one, or
    one already started (tests connect their subscribers first), which this run then closes.
    ``noise_rad`` overrides the config's ``plant.encoder_noise_rad``.

    With ``control`` (opened by the caller, who closes it), the daemon answers ``tdarc-hil ctl``
    on it as in ``tdarc-hil run`` (:meth:`ControlServer.on_cycle`).

    ``on_end(recorder)`` is called once the last cycle is recorded and the robot left safe,
    before the telemetry worker finishes its recording and the emulator stops (the demo
    hands its plots over there, to draw while those finish).

    With ``stop`` (entered by the caller), a signal it notes ends the run after the cycle
    under way, the orderly way: the robot left safe, the recording finished; ``on_end`` is
    then not called and the result's ``signal`` names it.
    """
    from sim_joints.emulator import Emulator

    tag = f"inproc{os.getpid()}-{next(_runs)}"
    cfg = cfg.with_interface(BusInterface.VIRTUAL).with_channels(
        [f"{tag}-{leg.name}" for leg in cfg.legs])
    cycles = round(seconds / cfg.period_s)
    rec = RunRecorder(cycles + 8, n_joints=len(cfg.joints), n_legs=len(cfg.legs))
    every = max(1, cycles // 200)


    sinks: list[DaemonSink] = [rec]
    if progress is not None:
        sinks.append(_progress_sink(progress, every, seconds))
    if isinstance(telemetry, TelemetryOptions) and telemetry.enabled:
        # first, and not waited for: the worker starts while the emulator is built and the
        # first cycles run (they wait in the ring); a worker that fails to start stops the
        # run with its error (TelemetrySink.start)
        telemetry = TelemetrySink.start(cfg, scenario, telemetry, lockstep=True, wait=False)
    net = InProcessNetwork() if bus == "inprocess" else None
    session = Session(cfg, scenario, SimulatedClock(), open_buses=_opener(net),
                      telemetry=telemetry, control=control, sinks=sinks, auto_arm=True)
    try:
        emulator = Emulator(cfg, scenario, None if net is None else net.factory, lockstep=True,
                            seed=seed, noise_rad=noise_rad)
    except BaseException as err:
        try:
            session.close()  # a telemetry sink handed over is closed all the same
        except BaseException as close_err:
            log.error("while closing the session after %r: %r", err, close_err)
        raise
    t0 = time.perf_counter()
    with emulator, session:
        daemon = session.daemon
        step = session.step if session.control is not None else daemon.step
        if stop is None:
            while daemon.cycle < cycles:
                step()
        else:
            while daemon.cycle < cycles and stop.signal is None:
                step()
        session.shutdown()
        wall = time.perf_counter() - t0
        stopped_by = None if stop is None or daemon.cycle >= cycles else stop.signal
        if on_end is not None and stopped_by is None:
            on_end(rec)
    tele = session.telemetry
    stats = {} if tele is None else {**session.telemetry_stats, "sink": tele.status()}
    if progress is not None:
        progress(seconds, seconds)
    sim_s = seconds if stopped_by is None else daemon.cycle * cfg.period_s
    return InProcessRun(daemon, rec, wall, sim_s, stats, stopped_by)


def _opener(net: InProcessNetwork | None) -> Callable[[RobotConfig], list[CanBus]]:
    """The daemon's buses: on the in-process network, or python-can's virtual interface."""
    if net is None:
        return open_buses

    def open_inprocess(cfg: RobotConfig) -> list[CanBus]:
        buses: list[CanBus] = []
        try:
            for leg in cfg.legs:
                buses.append(net.open(leg.channel, filters=leg_filters(leg)))
        except BaseException:
            for b in buses:
                b.close()
            raise
        return buses

    return open_inprocess


def _progress_sink(progress: Progress, every: int, seconds: float) -> DaemonSink:
    def report(sample: CycleSample) -> None:
        if sample.cycle % every == 0:
            progress(sample.t_ns * 1e-9, seconds)

    return OnCycle(report)


def progress_bar(label: str, *, quiet: bool = False) -> Progress | None:
    """A one-line progress bar on stderr (redrawn at most 10 times a second), or None: only
    on a terminal, never with ``quiet``; a log file or a pipe gets no carriage returns."""
    if quiet or not sys.stderr.isatty():
        return None
    t_start = time.perf_counter()
    last = [0.0]

    def show(done_s: float, total_s: float) -> None:
        now = time.perf_counter()
        if now - last[0] < 0.1 and done_s < total_s:
            return
        last[0] = now
        frac = min(1.0, done_s / total_s) if total_s > 0 else 1.0
        bar = "#" * round(30 * frac) + "." * (30 - round(30 * frac))
        rtf = done_s / (now - t_start) if now > t_start else 0.0
        end = "\n" if done_s >= total_s else ""
        sys.stderr.write(f"\r{label} [{bar}] {done_s:6.1f}/{total_s:.1f} s simulated,"
                         f" {rtf:4.1f}x real time{end}")
        sys.stderr.flush()

    return show
