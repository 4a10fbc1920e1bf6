"""Telemetry and recording of the control loop, kept off the control process's GIL.

The loop's side (:class:`TelemetrySink`, a :class:`~tdarc_hil.loop.daemon.DaemonSink`) writes
one fixed-size record per cycle (:func:`~tdarc_hil.telemetry.contract.cycle_dtype`) into a
shared-memory ring (:mod:`tdarc_hil.telemetry.shm`), and the daemon's rare events (state
changes, faults, its frame-counter snapshots) into a second, small ring, as the daemon pushes
them: nothing of the daemon is read. That costs the loop a few microseconds and never blocks:
a full ring counts a drop. A worker *process*
(:mod:`tdarc_hil.telemetry.worker`, started as ``python -m tdarc_hil.telemetry.worker`` and
reset to ``SCHED_OTHER``) reads both rings, publishes batches over Zenoh with the DROP congestion
policy, and writes the MCAP file (:mod:`tdarc_hil.telemetry.recording`).

Safety does not depend on telemetry: the worker's death is logged once and reported in
:meth:`TelemetrySink.status`; the loop carries on. The daemon's process holds no Zenoh session
at all, so nothing received over Zenoh can reach the control law.

The keys, topics, payload schemas and record layouts are :mod:`tdarc_hil.telemetry.contract`'s
(payloads: ``docs/telemetry.md``).

Default Zenoh configuration (:func:`zenoh_config`): peer mode, listening on
``tcp/127.0.0.1:7460`` only, multicast scouting and gossip off, no connect endpoints, and
access control (:func:`access_control_json`) that drops any put or delete on
``tdarc/<robot>/**`` arriving from another session: subscribers receive only what the daemon
published. A user-supplied Zenoh configuration file replaces it entirely (it should carry the
same ``access_control`` block, plus authentication where the network is not loopback only).
"""

from __future__ import annotations

import json
import logging
import os
import pickle
import select
import subprocess
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from tdarc_hil.base.errors import TelemetryError
from tdarc_hil.loop.daemon import (
    CounterSnapshot,
    CycleSample,
    DaemonEvent,
    DaemonSink,
    Fault,
    LoopStarted,
    StateChange,
)
from tdarc_hil.loop.timing import Window
from tdarc_hil.telemetry.contract import (
    CYCLE_ARRAY_FIELDS,
    CYCLE_INT_FIELDS,
    DEFAULT_PORT,
    EVENT_DTYPE,
    EventKind,
    PipeKind,
    counters_record,
    cycle_dtype,
    event_json,
    frame,
    parse_pipe_line,
    run_meta,
)
from tdarc_hil.telemetry.ros2 import Ros2Options
from tdarc_hil.telemetry.shm import DROPPED, HEAD, TAIL, USER, ShmRing

if TYPE_CHECKING:
    from tdarc_hil.model.config import RobotConfig
    from tdarc_hil.model.scenario import Scenario

log = logging.getLogger(__name__)

#: Zenoh transmission queue of the data priority, in batches of up to 64 KiB.
TX_QUEUE_BATCHES = 16
#: Wall-clock seconds :meth:`TelemetrySink.start` waits for the worker to report ready.
START_TIMEOUT_S = 30.0


def access_control_json(own_keys: str | Sequence[str]) -> dict[str, Any]:
    """Zenoh access control refusing every put or delete on ``own_keys`` from other sessions.

    Applied to the daemon's telemetry session: its own publications leave (egress is not
    filtered), subscribers still declare and receive, but a publication on the daemon's keys
    arriving from any other session (ingress) is dropped there, so it never reaches a
    subscriber routed through the daemon's endpoint. A subject with no attribute matches every
    remote session, authenticated or not.
    """
    return {
        "enabled": True,
        "default_permission": "allow",
        "rules": [{"id": "daemon-keys-read-only", "permission": "deny", "flows": ["ingress"],
                   "messages": ["put", "delete"],
                   "key_exprs": [own_keys] if isinstance(own_keys, str) else list(own_keys)}],
        "subjects": [{"id": "every-remote-session"}],
        "policies": [{"rules": ["daemon-keys-read-only"], "subjects": ["every-remote-session"]}],
    }


def zenoh_config_json(
    *, mode: str = "peer", listen: Sequence[str] = (), connect: Sequence[str] = (),
    own_keys: str | Sequence[str] | None = None,
) -> dict[str, Any]:
    """The project's safe defaults as Zenoh configuration keys (see the module docstring).

    With ``own_keys`` (the daemon's ``tdarc/<robot>/**``), :func:`access_control_json` too.
    """
    acl = {} if own_keys is None else {"access_control": access_control_json(own_keys)}
    return {
        **acl,
        "mode": mode,
        "listen/endpoints": list(listen),
        "connect/endpoints": list(connect),
        "scouting/multicast/enabled": False,
        "scouting/gossip/enabled": False,
        # room for a scheduling hiccup of the sending thread before DROP drops a batch
        # (zenoh's default is 2 batches): a subscriber that keeps up gets every sample
        "transport/link/tx/queue/size/data": TX_QUEUE_BATCHES,
    }


def zenoh_config(
    *,
    mode: str = "peer",
    listen: Sequence[str] = (),
    connect: Sequence[str] = (),
    config_file: Path | None = None,
    own_keys: str | Sequence[str] | None = None,
) -> Any:
    """A ``zenoh.Config``: the user's file as it is, or the safe defaults with these endpoints."""
    import zenoh

    if config_file is not None:
        from tdarc_hil.base.errors import ConfigError
        from tdarc_hil.base.inputs import read_text

        try:
            text = read_text(config_file, what="Zenoh config")
            return zenoh.Config.from_json5(text)
        except ConfigError as err:
            raise TelemetryError(f"--zenoh-config {err}") from err
        except (zenoh.ZError, ValueError) as err:
            raise TelemetryError(f"--zenoh-config {config_file}: {_first_line(err)}") from err
    cfg = zenoh.Config()
    for key, value in zenoh_config_json(mode=mode, listen=listen, connect=connect,
                                        own_keys=own_keys).items():
        try:
            cfg.insert_json5(key, json.dumps(value))
        except zenoh.ZError as err:
            raise TelemetryError(f"Zenoh {key} = {value!r}: {_first_line(err)} (an endpoint reads"
                                 " like tcp/127.0.0.1:7460)") from err
    return cfg


def _first_line(err: BaseException) -> str:
    """Zenoh's messages carry Rust source locations after " at /": keep the useful part."""
    text = str(err).splitlines()[0] if str(err) else type(err).__name__
    return text.split(" at /")[0][:200]


@dataclass(frozen=True, slots=True)
class TelemetryOptions:
    """What the telemetry worker does; ``TelemetryOptions()`` publishes on the default port.

    Parameters
    ----------
    publish
        Publish over Zenoh.
    listen
        Zenoh listen endpoints (default ``tcp/127.0.0.1:7460``); ignored with ``zenoh_config``.
    zenoh_config
        A Zenoh configuration file used as it is (routers, TLS, access control).
    record_path
        Write an MCAP file of the whole run here.
    batch_cycles
        Cycles per state/gains message (1-100); a partial batch goes out after ``batch_s``.
    ring_cycles
        Ring capacity in cycles (a power of two): how far the worker may fall behind.
    flush_s
        Wall-clock seconds between MCAP chunk flushes (at most 1 s of data lost on a crash).
    measure_cost
        Time every sink call (adds about 0.2 us) into :attr:`TelemetrySink.cost`.
    ros2
        Also publish the run as ROS 2 topics in rmw_zenoh's format
        (:mod:`tdarc_hil.telemetry.ros2`); implies ``publish``.
    """

    publish: bool = True
    listen: tuple[str, ...] = (f"tcp/127.0.0.1:{DEFAULT_PORT}",)
    zenoh_config: Path | None = None
    record_path: Path | None = None
    batch_cycles: int = 20
    batch_s: float = 0.05
    ring_cycles: int = 1 << 14
    event_slots: int = 256
    flush_s: float = 0.5
    #: Serve the run live over the Foxglove WebSocket protocol on 127.0.0.1:<port>.
    foxglove_port: int | None = None
    measure_cost: bool = False
    ros2: Ros2Options | None = None

    def __post_init__(self) -> None:
        if self.ros2 is not None and not self.publish:
            raise TelemetryError("telemetry ros2 publishes on the Zenoh session: it needs"
                                 " publish = True (--ros2 implies --telemetry)")
        if not 1 <= self.batch_cycles <= 100:
            raise TelemetryError(f"telemetry batch_cycles = {self.batch_cycles} must be in"
                                 " 1..100")
        if not 0 < self.flush_s <= 1.0:
            raise TelemetryError(f"telemetry flush_s = {self.flush_s} must be in (0, 1] s")
        if self.ring_cycles < 16 or self.ring_cycles & (self.ring_cycles - 1):
            raise TelemetryError(f"telemetry ring_cycles = {self.ring_cycles} must be a power"
                                 " of two >= 16")
        if self.zenoh_config is not None:  # checked here, before anything starts
            from tdarc_hil.base.errors import ConfigError
            from tdarc_hil.base.inputs import check_file

            try:
                check_file(self.zenoh_config, what="Zenoh config")
            except ConfigError as err:
                raise TelemetryError(f"--zenoh-config {err}") from err

    @classmethod
    def for_port(cls, port: int, **kw: Any) -> TelemetryOptions:
        """Publish on ``tcp/127.0.0.1:<port>``."""
        return cls(listen=(f"tcp/127.0.0.1:{port}",), **kw)

    @property
    def enabled(self) -> bool:
        return self.publish or self.record_path is not None or self.foxglove_port is not None


@dataclass(frozen=True, slots=True)
class WorkerSpec:
    """Everything the worker process needs (pickled to it)."""

    cycle_ring: str
    event_ring: str
    n_joints: int
    n_legs: int
    options: TelemetryOptions
    meta: dict[str, Any]
    avoid_cpus: tuple[int, ...] = ()


@dataclass(slots=True)
class _WorkerState:
    alive: bool = True
    error: str | None = None
    stats: dict[str, Any] = field(default_factory=dict)


class TelemetrySink(DaemonSink):
    """The loop's side of telemetry and recording: a daemon sink writing the shared rings.

    Build it with :meth:`start` (which starts the worker and waits until it is ready), give it
    to the daemon as one of its ``sinks``, and :meth:`close` it after ``daemon.shutdown()``:
    the worker then drains both rings, finishes the MCAP file and exits. A context manager;
    ``close()`` is safe twice.
    """

    #: Calls between two checks that the worker is alive (about 1 s at 1 kHz).
    CHECK_EVERY = 1000

    def __init__(self, spec: WorkerSpec, cycles: ShmRing, events: ShmRing,
                 proc: subprocess.Popen[bytes]):
        self.spec = spec
        self.options = spec.options
        self._cycles = cycles
        self._events = events
        self._proc = proc
        self._pipe = _LineReader(proc.stdout.fileno() if proc.stdout else -1)
        self._worker = _WorkerState()
        #: Spawned, READY not read yet (``start(wait=False)``).
        self._starting = True
        #: the loop's clock at loop time 0 (LoopStarted; None before the loop starts)
        self._t_start_ns: int | None = None
        self._calls = 0
        self.written = 0
        self.dropped = 0
        self.events_written = 0
        self.events_dropped = 0
        self.cost = Window(100_000) if spec.options.measure_cost else None
        self._closed = False
        #: What the worker reported when it was ready (pid, listen, record, foxglove URL).
        self.ready: dict[str, Any] = {}
        # producer state and field views (the hot path writes through these)
        self._head = 0
        self._tail = 0
        self._cap = cycles.capacity
        self._mask = cycles.mask
        self._hdr = cycles.header
        recs = cycles.records
        self._ints = np.ndarray((self._cap, len(CYCLE_INT_FIELDS)), dtype="<i8", buffer=recs,
                                strides=(recs.dtype.itemsize, 8))
        self._f = [recs[name] for name in CYCLE_ARRAY_FIELDS]
        # the float arrays of a record as one row: the daemon's sample block in one copy
        off = 8 * len(CYCLE_INT_FIELDS)  # the int64 fields come first, packed
        width = (recs.dtype.itemsize - off) // 8
        self._floats = np.ndarray((self._cap, width), dtype="<f8", buffer=recs, offset=off,
                                  strides=(recs.dtype.itemsize, 8))

    # -- construction -------------------------------------------------------------------

    @classmethod
    def start(
        cls,
        cfg: RobotConfig,
        scenario: Scenario,
        options: TelemetryOptions,
        *,
        lockstep: bool,
        avoid_cpus: tuple[int, ...] = (),
        wait: bool = True,
    ) -> TelemetrySink:
        """Create the rings, spawn the worker and wait until it reports ready.

        With ``wait=False`` (lock-step runs: their loop may run while the worker starts) it
        returns at once: the loop writes into the rings while the worker imports and opens
        its outputs, :meth:`check` (every :attr:`CHECK_EVERY` cycles), a ring about to fill
        and :meth:`close` wait for it or raise its start-up error, the same
        :class:`TelemetryError` as here; :meth:`wait_ready` waits for it at once.

        Raises
        ------
        TelemetryError
            The worker could not open Zenoh or the MCAP file (the message says why).
        """
        n_joints, n_legs = len(cfg.joints), len(cfg.legs)
        cycles = ShmRing(cycle_dtype(n_joints, n_legs), options.ring_cycles)
        try:
            events = ShmRing(EVENT_DTYPE, max(16, 1 << (options.event_slots - 1).bit_length()))
        except BaseException:
            cycles.close()
            raise
        spec = WorkerSpec(cycles.name, events.name, n_joints, n_legs, options,
                          run_meta(cfg, scenario, lockstep=lockstep), avoid_cpus)
        try:
            proc = spawn_worker(spec)
        except BaseException:
            cycles.close()
            events.close()
            raise
        sink = cls(spec, cycles, events, proc)
        if wait:
            try:
                sink.wait_ready()
            except BaseException:
                sink.close()
                raise
        return sink

    def wait_ready(self) -> None:
        """Wait until the worker reports ready (at once if it has).

        Raises
        ------
        TelemetryError
            The worker failed to start, or did not report ready within
            :data:`START_TIMEOUT_S`.
        """
        deadline = time.monotonic() + START_TIMEOUT_S
        while not self._poll_ready(0.05):
            if time.monotonic() >= deadline:
                raise TelemetryError(f"telemetry worker not ready within"
                                     f" {START_TIMEOUT_S:.0f} s")

    def _poll_ready(self, timeout_s: float) -> bool:
        """Whether the worker has reported ready, reading its pipe for up to ``timeout_s``;
        raises its start-up error."""
        if not self._starting:
            return True
        for kind, body in self._pipe.read(timeout_s):
            self._note(kind, body)  # every line: what follows READY is the run's
            if not self._starting:
                continue
            if kind is PipeKind.READY:
                self._starting = False
                self.ready = dict(body)
                log.info("telemetry worker pid %s ready: %s", self._proc.pid, body)
            elif kind is PipeKind.ERROR:
                self._start_failed()
                raise TelemetryError(f"telemetry worker failed to start: {body}")
        if not self._starting:
            return True
        if self._proc.poll() is not None:
            self._start_failed()
            raise TelemetryError(f"telemetry worker exited with code {self._proc.returncode}"
                                 " before it was ready (see its log above)")
        return False

    def _start_failed(self) -> None:
        """The worker will not run: the loop stops writing, :meth:`close` logs nothing more."""
        self._starting = False
        self._worker.alive = False

    def _note(self, kind: PipeKind, body: Any) -> None:
        if kind is PipeKind.ERROR:
            self._worker.error = str(body)
        elif kind is PipeKind.DONE:
            self._worker.stats = dict(body)

    def _drain_pipe(self, timeout_s: float = 0.0) -> None:
        for kind, body in self._pipe.read(timeout_s):
            self._note(kind, body)

    @property
    def pid(self) -> int | None:
        return self._proc.pid

    # -- the hot path -----------------------------------------------------------------------

    def on_cycle(self, s: CycleSample) -> None:
        if self.cost is not None:
            t0 = time.perf_counter_ns()
            self._write(s)
            self.cost.add(time.perf_counter_ns() - t0)
        else:
            self._write(s)

    def _write(self, s: CycleSample) -> None:
        if not self._worker.alive:
            return
        self._calls += 1
        head = self._head
        if head - self._tail >= self._cap:
            self._tail = int(self._hdr[TAIL])
            if head - self._tail >= self._cap and self._starting:
                self._await_room(head)  # lock-step, the worker still starting: no drop
        if head - self._tail >= self._cap:
            self.dropped += 1
            self._hdr[DROPPED] = self.dropped
        else:
            j = head & self._mask
            # CYCLE_INT_FIELDS, in order
            self._ints[j] = (head, s.cycle, s.t_ns, s.lateness_ns, s.compute_ns,
                             s.end_to_end_ns, s.overruns, s.skipped_periods, s.state)
            if s.block is not None:
                self._floats[j] = s.block
            else:
                f = self._f
                f[0][j] = s.q
                f[1][j] = s.q_d
                f[2][j] = s.dq
                f[3][j] = s.dq_d
                f[4][j] = s.tau
                f[5][j] = s.gains
            if head == 0:  # before the first record is published: the worker's time base
                self._hdr[USER] = self.epoch_ns(s.t_ns)
            self._head = head + 1
            self._hdr[HEAD] = head + 1
            self.written += 1
        if self._calls % self.CHECK_EVERY == 0:
            self.check()

    def epoch_ns(self, t_ns: int) -> int:
        """Unix time in ns of loop time 0, given the loop time ``t_ns`` of the cycle at hand.

        Real time: the first cycle's wake-up (the daemon's monotonic start) carried to the
        Unix clock by reading both clocks back to back, so the recording's times line up
        with ``candump -L`` logs; lock-step: the run's start (``started_unix_ns``), to which
        simulated time is added.
        """
        if self.spec.meta.get("lockstep"):
            return int(self.spec.meta["started_unix_ns"])
        mono0 = self._t_start_ns if self._t_start_ns is not None else time.monotonic_ns() - t_ns
        return time.time_ns() - time.monotonic_ns() + mono0

    # -- events -----------------------------------------------------------------------------

    def on_event(self, event: DaemonEvent) -> None:
        """The daemon's events into the event ring (see :class:`EventKind`)."""
        if isinstance(event, LoopStarted):
            self._t_start_ns = event.t_start_ns
        elif not self._worker.alive or self._closed:
            return
        elif isinstance(event, StateChange):
            self._write_event(EventKind.STATE_CHANGE, event.cycle, event.t_ns,
                              event_json({"state": event.state.name, "why": event.why}))
        elif isinstance(event, Fault):
            t0 = self._t_start_ns or 0
            self._write_event(EventKind.FAULT, event.cycle, event.t_ns - t0,
                              event_json({"reason": event.reason.name,
                                          "message": event.message}))
        elif isinstance(event, CounterSnapshot):
            self._write_event(EventKind.COUNTERS, event.cycle, event.t_ns, counters_record(
                int(event.state), self.dropped, self.events_dropped, event.legs,
                event.late_by_cause))

    def _write_event(self, kind: EventKind, cycle: int, t_ns: int, data: bytes) -> None:
        ev = self._events
        head = ev.head
        if head - ev.tail >= ev.capacity:
            ev.header[DROPPED] += 1
            self.events_dropped += 1
            return
        rec = ev.records[head & ev.mask]
        rec["kind"], rec["cycle"], rec["t_ns"], rec["length"] = kind, cycle, t_ns, len(data)
        rec["data"][: len(data)] = np.frombuffer(data, dtype=np.uint8)
        rec["seq"] = head
        ev.header[HEAD] = head + 1
        self.events_written += 1

    # -- supervision ------------------------------------------------------------------------

    def _await_room(self, head: int) -> None:
        """A full ring before the worker is ready (``start(wait=False)``): wait for it to
        start and make room, rather than drop the cycles a recording is for."""
        self.wait_ready()
        deadline = time.monotonic() + START_TIMEOUT_S
        while (head - int(self._hdr[TAIL]) >= self._cap and self._proc.poll() is None
               and time.monotonic() < deadline):
            time.sleep(0.001)
        self._tail = int(self._hdr[TAIL])

    def check(self) -> bool:
        """Whether the worker is alive; on its death log once and stop writing.

        Raises
        ------
        TelemetryError
            A worker started with ``wait=False`` failed to start (see :meth:`start`).
        """
        if self._starting and not self._poll_ready(0.0):
            return self._worker.alive
        if not self._worker.alive:
            return False
        if self._proc.poll() is None:
            return True
        self._worker.alive = False
        self._drain_pipe()
        why = self._worker.error or f"exit code {self._proc.returncode}"
        log.error("telemetry worker pid %s died (%s): telemetry and recording stopped;"
                  " the control loop carries on", self._proc.pid, why)
        return False

    def status(self) -> dict[str, Any]:
        """JSON-able state of telemetry (for the control socket and the run summary)."""
        out: dict[str, Any] = {
            "worker_pid": self._proc.pid,
            "worker_alive": self._worker.alive and not self._closed and self._proc.poll() is None,
            "worker_error": self._worker.error,
            "publish": self.options.publish,
            "listen": list(self.options.listen) if self.options.zenoh_config is None else [],
            "zenoh_config": None if self.options.zenoh_config is None
            else str(self.options.zenoh_config),
            "record_path": None if self.options.record_path is None
            else str(self.options.record_path),
            "foxglove": self.ready.get("foxglove"),
            "cycles_written": self.written,
            "cycles_dropped": self.dropped,
            "events_written": self.events_written,
            "events_dropped": self.events_dropped,
        }
        if self.cost is not None:
            out["sink_cost"] = self.cost.percentiles().as_dict()
        if self._worker.stats:
            out["worker"] = self._worker.stats
        return out

    # -- lifecycle --------------------------------------------------------------------------

    def close(self, timeout_s: float = 30.0) -> dict[str, Any]:
        """Hand over the last events, let the worker drain and finish, then release the rings.

        Returns the worker's final statistics (empty if it had died). Safe to call twice.

        Raises
        ------
        TelemetryError
            A worker started with ``wait=False`` failed to start (the rings are released
            all the same).
        """
        if self._closed:
            return self._worker.stats
        self._closed = True
        failed: TelemetryError | None = None
        if self._starting:  # started with wait=False: it has the rings' whole content to read
            try:
                self.wait_ready()
            except TelemetryError as err:
                failed = err
        self._events.finish()
        self._cycles.finish()
        deadline = time.monotonic() + timeout_s
        while self._proc.poll() is None and time.monotonic() < deadline:
            self._drain_pipe(0.05)
        if self._proc.poll() is None:
            log.error("telemetry worker pid %s did not finish within %.0f s: terminating it"
                      " (the MCAP file keeps what was flushed)", self._proc.pid, timeout_s)
            self._proc.terminate()
            try:
                self._proc.wait(2.0)
            except subprocess.TimeoutExpired:
                self._proc.kill()
        self._proc.wait()
        self._drain_pipe()
        code = self._proc.returncode
        if code != 0 and self._worker.alive:
            log.error("telemetry worker pid %s exited with code %s%s", self._proc.pid, code,
                      f": {self._worker.error}" if self._worker.error else "")
        self._worker.alive = False
        for stream in (self._proc.stdin, self._proc.stdout):
            if stream is not None:
                stream.close()
        self._f = []
        self._floats = np.zeros((0, 0))
        self._ints = np.zeros((0, len(CYCLE_INT_FIELDS)), dtype="<i8")
        self._hdr = np.zeros(8, dtype="<u8")
        self._cycles.close()
        self._events.close()
        if failed is not None:
            raise failed
        return self._worker.stats

    def __enter__(self) -> TelemetrySink:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def percentiles_us(values_ns: np.ndarray[Any, Any]) -> dict[str, float | None]:
    """p50/p99/max of a window of nanosecond values, in microseconds (null when empty)."""
    if values_ns.size == 0:
        return {"p50": None, "p99": None, "max": None}
    p50, p99 = np.percentile(values_ns, [50.0, 99.0]) / 1e3
    return {"p50": float(p50), "p99": float(p99), "max": float(values_ns.max()) / 1e3}


def spawn_worker(spec: WorkerSpec) -> subprocess.Popen[bytes]:
    """Start ``python -m tdarc_hil.telemetry.worker`` and hand it ``spec`` on its stdin.

    The worker keeps its stdin open: end of file there means the daemon's process is gone.
    It answers on its stdout with one line per message
    (:func:`~tdarc_hil.telemetry.contract.pipe_line`); its log goes to stderr.
    """
    root = str(Path(__file__).resolve().parents[2])
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([root, *filter(None, [env.get("PYTHONPATH")])])
    proc = subprocess.Popen(
        [sys.executable, "-m", "tdarc_hil.telemetry.worker"], stdin=subprocess.PIPE,
        stdout=subprocess.PIPE, env=env, close_fds=True)
    assert proc.stdin is not None
    data = pickle.dumps(spec)
    try:
        proc.stdin.write(frame(data))
        proc.stdin.flush()
    except BrokenPipeError as err:
        proc.wait()
        raise TelemetryError(f"telemetry worker exited at once (code {proc.returncode})") from err
    return proc


class _LineReader:
    """The worker's messages from its pipe, read without blocking past ``timeout_s``."""

    def __init__(self, fd: int):
        self.fd = fd
        self.buf = b""
        self.eof = False

    def read(self, timeout_s: float) -> list[tuple[PipeKind, Any]]:
        out: list[tuple[PipeKind, Any]] = []
        while not self.eof and self.fd >= 0:
            ready, _, _ = select.select([self.fd], [], [], timeout_s)
            if not ready:
                break
            chunk = os.read(self.fd, 65536)
            if not chunk:
                self.eof = True
                break
            self.buf += chunk
            timeout_s = 0.0
        *lines, self.buf = self.buf.split(b"\n")
        for line in lines:
            try:
                out.append(parse_pipe_line(line))
            except ValueError:
                log.warning("telemetry worker wrote an unexpected line: %r", line[:200])
        return out


def free_loopback_port() -> int:
    """A TCP port free on 127.0.0.1 right now (for tests and benchmarks)."""
    import socket

    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        port: int = s.getsockname()[1]
        return port


def bench_sink_factory(cfg: RobotConfig,
                       scenario: Scenario) -> tuple[TelemetrySink, Callable[[], None]]:
    """For ``tdarc-hil bench``: publishing (free loopback port) and recording (temp file) on.

    The sink times its own calls; ``close()`` logs that cost and the worker's statistics.
    """
    import shutil
    import tempfile

    folder = Path(tempfile.mkdtemp(prefix="tdarc-bench-"))
    opts = TelemetryOptions.for_port(free_loopback_port(), record_path=folder / "bench.mcap",
                                     measure_cost=True)
    try:
        sink = TelemetrySink.start(cfg, scenario, opts, lockstep=False)
    except BaseException:
        shutil.rmtree(folder, ignore_errors=True)
        raise

    def close() -> None:
        try:
            stats = sink.close()
            log.info("telemetry during the benchmark: sink %s; worker %s",
                     sink.status().get("sink_cost"), stats)
        finally:
            shutil.rmtree(folder, ignore_errors=True)

    return sink, close
