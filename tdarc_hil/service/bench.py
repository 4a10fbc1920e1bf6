"""``tdarc-hil bench``: the real-time loop's timing, its cost, and its ratio to the bare exchange.

Every variant runs the daemon's own loop (:class:`tdarc_hil.loop.daemon.Daemon` on
:class:`~tdarc_hil.loop.timing.MonotonicClock`, real time, armed and RUNNING) for the same time
against the same responder, one after the other in one process:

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

import collections
import dataclasses
import multiprocessing
import os
import platform
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from drivers import protocol as p
from drivers.bus import CanBus, CanFilter, RxFrame, open_bus
from tdarc_hil.base import compiled
from tdarc_hil.base.errors import TdarcError
from tdarc_hil.control import kernel
from tdarc_hil.loop.daemon import DaemonState
from tdarc_hil.loop.latency import GcPolicy
from tdarc_hil.loop.timing import MonotonicClock, Window
from tdarc_hil.model.config import BusInterface, RobotConfig
from tdarc_hil.model.scenario import Scenario
from tdarc_hil.service.ctlsocket import ControlServer
from tdarc_hil.service.rt import RealtimeReport, join_realtime, setup_realtime
from tdarc_hil.service.session import Session, open_buses
from tdarc_hil.telemetry.sink import TelemetrySink

#: Seconds a variant runs before its figures are taken (arming, settling).
WARMUP_S = 0.3
#: The control-socket flood: idle connections held open, and status requests per second.
FLOOD_IDLE = 1000
FLOOD_STATUS_HZ = 100.0


def _ctl_flood(path: str, stop: Any, ready: Any, counts: Any) -> None:  # noqa: PLR0912, PLR0915
    """Hold FLOOD_IDLE idle connections to ``path`` and ask ``status`` FLOOD_STATUS_HZ a second.

    Connections the server closes (busy, expired) are opened again; ``counts`` gets the number
    of status replies that were answers (``ok``) and refusals (``busy``), and of status
    connections the kernel refused because the listen queue was full.
    """
    import resource
    import socket

    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    want = FLOOD_IDLE + 64
    if soft < want:
        resource.setrlimit(resource.RLIMIT_NOFILE, (min(want, hard), hard))
    idle: list[socket.socket] = []

    def connect() -> socket.socket | None:
        s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        s.setblocking(False)
        try:
            s.connect(path)
        except OSError:
            s.close()
            return None
        return s

    ready.set()
    period = 1.0 / FLOOD_STATUS_HZ
    next_status = time.monotonic()
    pending: list[socket.socket] = []
    next_check = 0.0
    while not stop.is_set():
        now = time.monotonic()
        # the status request first, retried like ctl until its slot ends: it competes for the
        # listen queue with the idle connections, which take every place left
        if now >= next_status:
            s = connect()
            if s is not None:
                next_status += period
                try:
                    s.send(b"status\n")
                    pending.append(s)
                except OSError:
                    s.close()
            elif now >= next_status + period:
                next_status += period
                counts[2] += 1  # the listen queue stayed full (EAGAIN) for a whole period
        while len(idle) < FLOOD_IDLE:
            s = connect()
            if s is None:
                break
            idle.append(s)
        for s in list(pending):
            try:
                data = s.recv(65536)
            except BlockingIOError:
                continue
            except OSError:
                data = b""
            counts[0 if b'"ok": true' in data else 1] += 1
            pending.remove(s)
            s.close()
        if now < next_check:
            time.sleep(0.002)
            continue
        next_check = now + 0.5
        # drop the idle ones the server closed (busy or expired), to open them again
        alive = []
        for s in idle:
            try:
                gone = s.recv(4096, socket.MSG_DONTWAIT | socket.MSG_PEEK) == b""
            except BlockingIOError:
                gone = False
            except OSError:
                gone = True
            if gone:
                s.close()
            else:
                alive.append(s)
        idle = alive
        time.sleep(0.002)
    for s in idle + pending:
        s.close()


def _respond(interface: str, channel: str, nodes: tuple[int, ...], stop: Any,
             ready: Any, rt: RealtimeReport | None = None,
             notes: list[str] | None = None) -> None:
    """Answer SYNC on one bus with a STATE frame per node, ENABLED once armed.

    It blocks in ``recv`` between frames (on the virtual bus a ``select`` on the bus's
    descriptor): a polling responder would hold the GIL of the daemon's process (on the
    virtual bus they share it) and distort what is measured. With ``rt`` (a thread of the
    loop's process), it first takes the loop's scheduling (:func:`join_realtime`), and what
    was refused goes to ``notes``.
    """
    if rt is not None:
        refused = join_realtime(rt)
        if notes is not None:
            notes.extend(refused)
    filters = [CanFilter(p.SYNC_ID), CanFilter(p.COMMAND_ID)]
    with open_bus(interface, channel, filters=filters) as bus:
        enabled = False
        ready.set()
        while not stop.is_set():
            frame = bus.recv(0.05)
            if frame is None:
                continue
            if frame.can_id == p.SYNC_ID:
                counter = p.parse_sync(frame.can_id, frame.data).counter
                status = p.StatusBits.ENABLED if enabled else p.StatusBits(0)
                for node in nodes:
                    bus.send(*p.make_state_frame(node, 0.1, 0.0, counter, status))
            elif frame.can_id == p.COMMAND_ID:
                cmd = p.parse_command(frame.can_id, frame.data).command
                enabled = cmd is p.Command.ARM or (enabled and cmd is not p.Command.DISARM)


class Responder:
    """The board side for a benchmark, one worker per bus: threads on the virtual bus (they
    share the daemon's process), processes on SocketCAN.

    With ``rt`` (the loop's :class:`RealtimeReport`), the threads take the loop's scheduling
    and CPUs: they hold the loop's interpreter lock while they answer, so under normal
    scheduling the host's load would stall the loop through them, and on another CPU every
    reply would wake the loop there only for it to wait for the lock. On one CPU at the
    loop's priority, a SYNC is answered by a switch on that CPU: the loop sends it and blocks,
    the responder answers and blocks, the loop reads the replies. Processes ignore ``rt``:
    they share no lock with the loop.
    """

    def __init__(self, cfg: RobotConfig, rt: RealtimeReport | None = None):
        interface = cfg.bus.interface.value
        self._workers: list[threading.Thread | multiprocessing.process.BaseProcess] = []
        ready: list[Any] = []
        #: what the threads could not take of ``rt``
        self.notes: list[str] = []
        self.threads = cfg.bus.interface is BusInterface.VIRTUAL
        self.rt = rt if self.threads else None
        if self.threads:
            self._stop: Any = threading.Event()
            for leg in cfg.legs:
                ready.append(threading.Event())
                self._workers.append(threading.Thread(
                    target=_respond, name=f"bench-responder-{leg.channel}",
                    args=(interface, leg.channel, leg.node_ids, self._stop, ready[-1], rt,
                          self.notes)))
        else:
            ctx = multiprocessing.get_context("spawn")
            self._stop = ctx.Event()
            for leg in cfg.legs:
                ready.append(ctx.Event())
                self._workers.append(ctx.Process(
                    target=_respond, name=f"bench-responder-{leg.channel}",
                    args=(interface, leg.channel, leg.node_ids, self._stop, ready[-1])))
        for worker in self._workers:
            worker.start()
        if not all(r.wait(30.0) for r in ready):
            self.close()
            raise TdarcError("the benchmark's board responders did not start within 30 s")

    def describe(self) -> str:
        """How the responders run, for the benchmark's report."""
        kind = "threads" if self.threads else "processes"
        if self.rt is None:
            return f"{len(self._workers)} {kind}, normal scheduling"
        cpus = ",".join(map(str, self.rt.affinity))
        sched = (f"{self.rt.scheduler} {self.rt.priority}" if self.rt.priority
                 else self.rt.scheduler)
        refused = "".join(f"; {n}" for n in dict.fromkeys(self.notes))
        return f"{len(self._workers)} {kind}, the loop's scheduling ({sched}, CPUs {cpus}){refused}"

    def close(self) -> None:
        self._stop.set()
        for worker in self._workers:
            worker.join(10.0)


class EchoBus(CanBus):
    """``--interface echo``: the boards answered inside ``send``, without any transport.

    Sending a SYNC queues one pre-encoded STATE frame per node (ENABLED once an ARM command
    was sent), ``recv`` hands them back. No thread, no copy, no system call: what remains is
    the daemon's own cost (estimation, law, safety, codec, bookkeeping) and the precision of
    its sleeps: the figures the loop would show over a bus that costs nothing.
    """

    def __init__(self, channel: str, nodes: tuple[int, ...]):
        super().__init__("echo", channel)
        self._nodes = nodes
        self._enabled = False
        self._queue: collections.deque[RxFrame] = collections.deque()

    def send(self, can_id: int, data: bytes) -> bool:
        self.stats.tx_frames += 1
        if can_id == p.SYNC_ID:
            counter = p.parse_sync(can_id, data).counter
            status = p.StatusBits.ENABLED if self._enabled else p.StatusBits(0)
            now = time.monotonic_ns()
            for node in self._nodes:
                self._queue.append(RxFrame(*p.make_state_frame(node, 0.1, 0.0, counter, status),
                                           now))
        elif can_id == p.COMMAND_ID:
            cmd = p.parse_command(can_id, data).command
            self._enabled = cmd is p.Command.ARM or (self._enabled and cmd is not p.Command.DISARM)
        return True

    synchronous = True  # every reply is queued inside send: nothing comes later

    def recv(self, timeout_s: float = 0.0) -> RxFrame | None:
        if self._queue:
            self.stats.rx_frames += 1
            return self._queue.popleft()
        return None

    def wait(self, timeout_s: float) -> bool:
        return bool(self._queue)

    def _close(self) -> None:
        self._queue.clear()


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
                "gc_while_running_by_generation": self.gc_while_running}


SinkFactory = Callable[[RobotConfig, Scenario], tuple[TelemetrySink, Callable[[], None]]]


def _echo_buses(cfg: RobotConfig) -> list[CanBus]:
    return [EchoBus(leg.channel, leg.node_ids) for leg in cfg.legs]


def run_variant(
    cfg: RobotConfig, scenario: Scenario, name: str, seconds: float, *,
    bypass_law: bool = False, telemetry: TelemetrySink | None = None, spin_ns: int = 0,
    echo: bool = False,
    control: ControlServer | None = None,
) -> VariantResult:
    """Run one variant for ``seconds`` after the warm-up; figures from the measured part.

    With ``control``, its socket is served as ``tdarc-hil run`` serves it; ``telemetry`` (a
    started sink) records the variant and is closed with it.
    """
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
        for w in (daemon.lateness, daemon.compute, daemon.reply_latency, daemon.end_to_end,
                  ctl_cost):
            w.reset()
        past[0] = 0
        overruns0, skipped0, cycle0 = daemon.overruns, daemon.skipped_periods, daemon.cycle
        missed0 = sum(leg.counters.missed_replies for leg in daemon.legs)
        assert daemon.latency is not None  # real time
        late0 = daemon.latency.counts()
        gc0 = list(daemon.latency.gc.runs_running)
        end = cycle0 + round(seconds / cfg.period_s)
        while daemon.cycle < end:
            step()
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
            control_past_deadline=past[0],
        )


def _flood_variant(cfg: RobotConfig, scenario: Scenario, seconds: float,
                   common: dict[str, Any]) -> tuple[VariantResult, dict[str, Any]]:
    """``tdarc`` with its control socket flooded from another process (module docstring)."""
    import tempfile

    ctx = multiprocessing.get_context("spawn")
    with tempfile.TemporaryDirectory(prefix="tdarc-bench-") as tmp:
        path = os.path.join(tmp, "ctl.sock")
        with ControlServer(path) as server:
            stop, ready = ctx.Event(), ctx.Event()
            counts = ctx.Array("q", 3)
            proc = ctx.Process(target=_ctl_flood, name="bench-ctl-flood",
                               args=(path, stop, ready, counts))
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
                    "status_answered": int(counts[0]), "status_refused": int(counts[1]),
                    "status_queue_full": int(counts[2]),
                    "server": stats}


def _ratio(a: float, b: float) -> float | None:
    return a / b if b > 0 else None


def bench(
    cfg: RobotConfig, scenario: Scenario, seconds: float, *,
    rt_priority: int = 0, lock_memory: bool = False, cpus: tuple[int, ...] = (),
    spin_us: int = 0, telemetry: SinkFactory | None = None, echo: bool = False,
) -> dict[str, Any]:
    """All variants, their ratios and the machine's configuration, as one JSON-able dict.

    Overruns and late replies are measured, not faults here: those safety limits are lifted.
    """
    cfg = dataclasses.replace(cfg, safety=dataclasses.replace(
        cfg.safety, max_overruns=1 << 30, stale_periods=1000))
    threads = not echo and cfg.bus.interface is BusInterface.VIRTUAL
    # processes (SocketCAN) start first, under normal scheduling: the boards are not the loop;
    # threads (virtual) after the loop's real-time set-up, to take it (Responder)
    responder = Responder(cfg) if not echo and not threads else None
    common: dict[str, Any] = {"spin_ns": spin_us * 1000, "echo": echo}
    try:
        if threads and not cpus:
            cpus = (max(os.sched_getaffinity(0)),)  # the loop and its responders: one CPU
        rt: RealtimeReport = setup_realtime(priority=rt_priority, lock_memory=lock_memory,
                                            cpus=cpus)
        if threads:
            responder = Responder(cfg, rt)
        variants = {"tdarc": run_variant(cfg, scenario, "tdarc", seconds, **common)}
        if telemetry is not None:
            sink, close = telemetry(cfg, scenario)
            try:
                variants["tdarc+telemetry"] = run_variant(
                    cfg, scenario, "tdarc+telemetry", seconds, telemetry=sink, **common)
            finally:
                close()
        variants["bare"] = run_variant(cfg, scenario, "bare", seconds, bypass_law=True, **common)
        variants["tdarc+ctl-flood"], flood = _flood_variant(cfg, scenario, seconds, common)
    finally:
        if responder is not None:
            responder.close()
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
    return {
        "seconds": seconds,
        "variants": {k: v.as_dict() for k, v in variants.items()},
        "ratios": ratios,
        "ctl_flood": flood,
        "machine": {
            "interface": "echo" if echo else cfg.bus.interface.value,
            "channels": list(cfg.channels),
            "cpus_online": os.cpu_count(), "python": platform.python_version(),
            "kernel": platform.release(), "in_uml": bool(os.environ.get("TDARC_IN_UML")),
            "spin_us": spin_us, "telemetry": telemetry is not None, **rt.as_dict(),
            # which build of the control kernel ran: "compiled" (mypyc) or "interpreted"; and
            # of every compiled module (tdarc_hil.base.compiled.MODULES), why
            "control_kernel": kernel.IMPLEMENTATION, "control_kernel_build": kernel.describe(),
            "compiled_modules": dict(compiled.status),
            "responders": "none (echo)" if responder is None else responder.describe(),
        },
    }
