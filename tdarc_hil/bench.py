"""``tdarc-hil bench``: the real-time loop's timing, its cost, and its ratio to the bare exchange.

Every variant runs the daemon's own loop (:class:`tdarc_hil.daemon.Daemon` on
:class:`~tdarc_hil.timing.MonotonicClock`, real time, armed and RUNNING) for the same time
against the same responder, one after the other in one process:

``tdarc``
    the configured control law (estimation + TDARC + safety + codec);
``tdarc+telemetry``
    the same with the telemetry and recording sink on, when it is available;
``bare``
    the controller replaced by a constant (zero) torque: the bare frame exchange.

The responder plays the boards as cheaply as possible (a state frame per joint per SYNC, from
pre-encoded frames), so that the figures are the daemon's: a thread on python-can's virtual
bus (it shares the GIL, which the figures then include), a separate process on SocketCAN.
"""

from __future__ import annotations

import dataclasses
import multiprocessing
import os
import platform
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from drivers import protocol as p
from drivers.bus import CanBus, board_filters, open_bus
from tdarc_hil.config import BusInterface, RobotConfig
from tdarc_hil.daemon import Daemon, DaemonState, Sink
from tdarc_hil.errors import TdarcError
from tdarc_hil.rt import RealtimeReport, setup_realtime
from tdarc_hil.runner import open_buses
from tdarc_hil.scenario import Scenario
from tdarc_hil.timing import MonotonicClock

#: Seconds a variant runs before its figures are taken (arming, settling).
WARMUP_S = 0.3


def _respond(interface: str, channels: list[tuple[str, tuple[int, ...]]],
             stop: Any, ready: Any) -> None:
    """Answer SYNC with one STATE frame per node, ENABLED once armed, until ``stop`` is set."""
    buses = [open_bus(interface, ch, filters=board_filters()) for ch, _ in channels]
    try:
        enabled = False
        ready.set()
        while not stop.is_set():
            idle = True
            for bus, (_, nodes) in zip(buses, channels, strict=True):
                frame = bus.recv(0.0005 if len(buses) == 1 else 0.0)
                if frame is None:
                    continue
                idle = False
                if frame.can_id == p.SYNC_ID:
                    counter = p.parse_sync(frame.can_id, frame.data).counter
                    status = p.StatusBits.ENABLED if enabled else p.StatusBits(0)
                    for node in nodes:
                        bus.send(*p.make_state_frame(node, 0.1, 0.0, counter, status))
                elif frame.can_id == p.COMMAND_ID:
                    cmd = p.parse_command(frame.can_id, frame.data).command
                    enabled = cmd is p.Command.ARM or (enabled and cmd is not p.Command.DISARM)
            if idle and len(buses) > 1:
                time.sleep(0.00005)
    finally:
        for bus in buses:
            bus.close()


class Responder:
    """The board side for a benchmark: a thread (virtual bus) or a process (SocketCAN)."""

    def __init__(self, cfg: RobotConfig):
        channels = [(leg.channel, leg.node_ids) for leg in cfg.legs]
        interface = cfg.bus.interface.value
        self._worker: threading.Thread | multiprocessing.process.BaseProcess
        if cfg.bus.interface is BusInterface.VIRTUAL:
            self._stop: Any = threading.Event()
            ready: Any = threading.Event()
            self._worker = threading.Thread(target=_respond, name="bench-responder",
                                            args=(interface, channels, self._stop, ready))
        else:
            ctx = multiprocessing.get_context("spawn")
            self._stop = ctx.Event()
            ready = ctx.Event()
            self._worker = ctx.Process(target=_respond, name="bench-responder",
                                       args=(interface, channels, self._stop, ready))
        self._worker.start()
        if not ready.wait(30.0):
            self.close()
            raise TdarcError("the benchmark's board responder did not start within 30 s")

    def close(self) -> None:
        self._stop.set()
        self._worker.join(10.0)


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

    def as_dict(self) -> dict[str, object]:
        return {"cycles": self.cycles, "overruns": self.overruns,
                "skipped_periods": self.skipped_periods, "lateness": self.lateness,
                "compute": self.compute, "reply_latency": self.reply_latency,
                "end_to_end": self.end_to_end, "missed_replies": self.missed_replies}


SinkFactory = Callable[[RobotConfig, Scenario], tuple[Sink, Callable[[], None]]]


def run_variant(
    cfg: RobotConfig, scenario: Scenario, name: str, seconds: float, *,
    bypass_law: bool = False, sink: Sink | None = None, spin_ns: int = 0,
) -> VariantResult:
    """Run one variant for ``seconds`` after the warm-up; figures from the measured part."""
    buses: list[CanBus] = open_buses(cfg)
    try:
        daemon = Daemon(cfg, scenario, buses, MonotonicClock(spin_ns), auto_arm=True,
                        sink=sink, bypass_law=bypass_law)
        warm_end = time.monotonic() + WARMUP_S
        while time.monotonic() < warm_end or daemon.state is not DaemonState.RUNNING:
            daemon.step()
            if daemon.state is DaemonState.FAULT:
                raise TdarcError(f"benchmark {name}: the daemon faulted: {daemon.fault}")
            if time.monotonic() > warm_end + 5.0:
                raise TdarcError(f"benchmark {name}: not RUNNING after {WARMUP_S + 5} s")
        for w in (daemon.lateness, daemon.compute, daemon.reply_latency, daemon.end_to_end):
            w.reset()
        overruns0, skipped0, cycle0 = daemon.overruns, daemon.skipped_periods, daemon.cycle
        missed0 = sum(leg.counters.missed_replies for leg in daemon.legs)
        end = cycle0 + round(seconds / cfg.period_s)
        while daemon.cycle < end:
            daemon.step()
        daemon.shutdown()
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
        )
    finally:
        for bus in buses:
            bus.close()


def _ratio(a: float, b: float) -> float | None:
    return a / b if b > 0 else None


def bench(
    cfg: RobotConfig, scenario: Scenario, seconds: float, *,
    rt_priority: int = 0, lock_memory: bool = False, cpus: tuple[int, ...] = (),
    spin_us: int = 0, telemetry: SinkFactory | None = None,
) -> dict[str, Any]:
    """All variants, their ratios and the machine's configuration, as one JSON-able dict.

    Overruns and late replies are measured, not faults here: those safety limits are lifted.
    """
    cfg = dataclasses.replace(cfg, safety=dataclasses.replace(
        cfg.safety, max_overruns=1 << 30, stale_periods=1000))
    responder = Responder(cfg)  # started first: it keeps normal scheduling
    try:
        rt: RealtimeReport = setup_realtime(priority=rt_priority, lock_memory=lock_memory,
                                            cpus=cpus)
        variants = {"tdarc": run_variant(cfg, scenario, "tdarc", seconds, spin_ns=spin_us * 1000)}
        if telemetry is not None:
            sink, close = telemetry(cfg, scenario)
            try:
                variants["tdarc+telemetry"] = run_variant(
                    cfg, scenario, "tdarc+telemetry", seconds, sink=sink, spin_ns=spin_us * 1000)
            finally:
                close()
        variants["bare"] = run_variant(cfg, scenario, "bare", seconds, bypass_law=True,
                                       spin_ns=spin_us * 1000)
    finally:
        responder.close()
    t, b = variants["tdarc"], variants["bare"]
    ratios: dict[str, float | None] = {
        "compute_p50_tdarc_over_bare": _ratio(t.compute["p50_us"], b.compute["p50_us"]),
        "end_to_end_p50_tdarc_over_bare": _ratio(t.end_to_end["p50_us"],
                                                 b.end_to_end["p50_us"]),
    }
    if "tdarc+telemetry" in variants:
        on = variants["tdarc+telemetry"]
        ratios["lateness_p999_telemetry_on_over_off"] = _ratio(on.lateness["p999_us"],
                                                               t.lateness["p999_us"])
    return {
        "seconds": seconds,
        "variants": {k: v.as_dict() for k, v in variants.items()},
        "ratios": ratios,
        "machine": {
            "interface": cfg.bus.interface.value, "channels": list(cfg.channels),
            "cpus_online": os.cpu_count(), "python": platform.python_version(),
            "kernel": platform.release(), "in_uml": bool(os.environ.get("TDARC_IN_UML")),
            "spin_us": spin_us, "telemetry": telemetry is not None, **rt.as_dict(),
        },
    }
