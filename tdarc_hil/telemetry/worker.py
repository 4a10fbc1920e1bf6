"""The telemetry worker process: shared rings in, Zenoh batches and an MCAP file out.

Started by :meth:`tdarc_hil.telemetry.sink.TelemetrySink.start` as ``python -m
tdarc_hil.telemetry.worker`` (a fresh interpreter: no lock, thread or GIL shared with the
control loop), its :class:`~tdarc_hil.telemetry.sink.WorkerSpec` arriving on stdin as a
:func:`~tdarc_hil.telemetry.contract.frame`. It first leaves any real-time scheduling the daemon
may have (``SCHED_OTHER``, nice +5, off the daemon's CPUs: those it is told, or the inherited
affinity if that is restricted), opens the MCAP file and the Zenoh session, reports
:attr:`~tdarc_hil.telemetry.contract.PipeKind.READY` on stdout
(:func:`~tdarc_hil.telemetry.contract.pipe_line`), then loops:

- pop every cycle and event record the loop has written;
- MCAP: every cycle on its channels, every event; a chunk flush every ``flush_s`` (at the
  first wake-up after it);
- Zenoh: per leg, state and gains in batches of ``batch_cycles`` (a partial batch after
  ``batch_s``), the loop statistics at 10 Hz and the status at 2 Hz and on every event, all
  with congestion control DROP: a slow subscriber costs samples, never a stall;
- sleep until the next wake-up, every :data:`WAKE_PERIOD_S` (at once if it fell behind); a
  real-time run that is only recorded (no Zenoh, no live Foxglove server) every
  :data:`RECORD_WAKE_PERIOD_S`.

It stops when the loop's side marks the rings finished (after draining them completely) or when
the daemon's process is gone (end of file on stdin); either way it finishes the MCAP file
(summary and index) and reports ``DONE`` with its statistics. A failure is reported as
``ERROR`` with the traceback, and exit code 1. The terminating signals that stop the daemon
(:data:`~tdarc_hil.base.stopsignals.STOP_SIGNALS`) are ignored here: the daemon, which
gets them too when they go to the process group, finishes the worker in its own shutdown.
"""

from __future__ import annotations

import errno
import json
import logging
import os
import pickle
import select
import signal
import sys
import time
import traceback
from multiprocessing import resource_tracker
from typing import IO, TYPE_CHECKING, Any

import numpy as np
import orjson
from numpy.typing import NDArray

from tdarc_hil.telemetry.contract import (
    EVENT_DTYPE,
    GAIN_FIELDS,
    JOINT_FIELDS,
    SCHEMA_GAINS,
    SCHEMA_LOOP,
    SCHEMA_STATE,
    SCHEMA_STATUS,
    STATE_NAMES,
    EventKind,
    PipeKind,
    cycle_dtype,
    gains_key,
    loop_key,
    parse_counters,
    pipe_line,
    read_frame,
    robot_keys,
    state_key,
    status_key,
)
from tdarc_hil.telemetry.recording import McapRunWriter
from tdarc_hil.telemetry.ros2 import own_key_patterns
from tdarc_hil.telemetry.shm import USER, ShmRing
from tdarc_hil.telemetry.sink import WorkerSpec, percentiles_us, zenoh_config

if TYPE_CHECKING:
    from tdarc_hil.telemetry.foxglove_live import FoxgloveLive
    from tdarc_hil.telemetry.ros2 import Ros2Bridge

log = logging.getLogger(__name__)

#: The worker wakes this often and takes what the loop wrote meanwhile (20 cycles at 1 kHz):
#: each wake costs tens of microseconds of Python whatever it finds, so it finds many cycles.
#: A pop that comes back full (it fell behind) is followed at once by the next.
WAKE_PERIOD_S = 0.02
#: A real-time run only recorded: nothing waits on the worker between flushes (every
#: ``flush_s``, 0.5 s by default) and the ring holds 16 s, so it wakes once a flush (500
#: cycles at 1 kHz, a chunk's worth), never more than ``flush_s`` nor a quarter of the
#: ring's time apart. Each wake-up finds the caches cold (the worker slept while the loop
#: and the emulator ran on the host's two cores): it pays its ring pops, its status events
#: and the start of the encoding several times over what they cost in a tight loop, which is
#: why a real-time run cost twice a lock-step one's worker CPU. Measured, real-time S1-slow,
#: 20 s, level-3 zstd, load 1.2-1.7: 8.6-9.4 us of worker CPU a cycle waking every 0.1 s,
#: 6.4-6.6 every 0.25 s, 5.5-6.2 every 0.5 s (and 20.6 against 11.4 us at 20 ms and 0.1 s
#: before, load 3). A stop is seen up to one wake-up later. Lock-step runs keep
#: :data:`WAKE_PERIOD_S`: their end waits for the worker to see the rings finished.
RECORD_WAKE_PERIOD_S = 0.5
LOOP_PERIOD_S = 0.1
STATUS_PERIOD_S = 0.5
#: Cycles of the loop-statistics window.
WINDOW_CYCLES = 1000
POP_MAX = 4096


def leave_realtime(avoid_cpus: tuple[int, ...]) -> list[str]:
    """Drop SCHED_FIFO/RR, lower the priority and move off the loop's CPUs; notes on failure."""
    notes = []
    try:
        if os.sched_getscheduler(0) != os.SCHED_OTHER:
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    except OSError as err:
        notes.append(f"could not reset to SCHED_OTHER: {err.strerror}")
    try:
        os.nice(5)
    except OSError as err:  # pragma: no cover - raising niceness is always allowed
        notes.append(f"nice failed: {err.strerror}")
    online = set(range(os.cpu_count() or 1))
    inherited = set(os.sched_getaffinity(0))
    # a restricted inherited affinity is the loop's pinning (the daemon set it before us)
    avoid = set(avoid_cpus) or (inherited if inherited != online else set())
    if avoid:
        others = online - avoid
        if others:
            try:
                os.sched_setaffinity(0, others)
            except OSError as err:
                notes.append(f"CPU affinity {sorted(others)} not set: {err.strerror}")
    return notes


class Worker:
    """One worker's state; :meth:`run` is its loop (see the module docstring)."""

    def __init__(self, spec: WorkerSpec) -> None:
        self.spec = spec
        self.opts = spec.options
        self.meta = spec.meta
        self.robot = str(spec.meta["robot"])
        joint_names: list[str] = list(spec.meta["joint_names"])
        self.legs: list[tuple[str, list[str], list[int]]] = [
            (str(leg["name"]), list(leg["joints"]),
             [joint_names.index(j) for j in leg["joints"]]) for leg in spec.meta["legs"]]
        self.cycles = _attach(cycle_dtype(spec.n_joints, spec.n_legs), spec.cycle_ring)
        self.events = _attach(EVENT_DTYPE, spec.event_ring)
        self.mcap: McapRunWriter | None = None
        self.live: FoxgloveLive | None = None
        self.epoch_ns = 0  # Unix time of loop time 0, from the ring's header (0: not yet)
        self.session: Any = None
        self.pubs: dict[str, Any] = {}
        self.ros2: Ros2Bridge | None = None
        self.stats: dict[str, Any] = {
            "cycles_read": 0, "events_read": 0, "zenoh_puts": 0, "zenoh_samples": 0,
            "mcap_messages": 0, "mcap_flushes": 0, "busy_s": 0.0, "started": time.time(),
        }
        self.pending: list[NDArray[Any]] = []
        self.pending_n = 0
        self.pending_since = 0.0
        #: the last WINDOW_CYCLES cycles' lateness, compute and end-to-end (a ring, rows)
        self.window = np.zeros((3, WINDOW_CYCLES), dtype=np.int64)
        self.window_n = 0
        self.last: NDArray[Any] | None = None
        self.state_changes: list[dict[str, Any]] = []
        self.faults: list[dict[str, Any]] = []
        self.counters: dict[str, Any] = {}
        self.late_cycles: dict[str, int] = {}
        self.status_dirty = True
        self.next_loop = 0.0
        self.next_status = 0.0
        self.rate_mark = (time.monotonic(), 0)
        self.cycles_per_s = 0.0
        try:
            if self.opts.record_path is not None:
                self.mcap = McapRunWriter(self.opts.record_path, spec.meta,
                                          flush_s=self.opts.flush_s)
            if self.opts.foxglove_port is not None:
                from tdarc_hil.telemetry.foxglove_live import FoxgloveLive

                self.live = FoxgloveLive(spec.meta, self.opts.foxglove_port)
            if self.opts.publish:
                self._open_zenoh()
        except BaseException:
            self.close(finish=False)
            raise
        only_recorded = self.session is None and self.live is None
        #: the sleep between two wake-ups: ``flush_s`` and a quarter of the ring's time at most
        self.wake_s = WAKE_PERIOD_S
        if only_recorded and not spec.meta.get("lockstep"):
            ring_s = self.cycles.capacity * float(spec.meta.get("period_s", 0.001))
            self.wake_s = max(WAKE_PERIOD_S, min(RECORD_WAKE_PERIOD_S, self.opts.flush_s,
                                                 ring_s / 4))

    def _open_zenoh(self) -> None:
        import zenoh

        cfg = zenoh_config(listen=self.opts.listen, config_file=self.opts.zenoh_config,
                           own_keys=[robot_keys(self.robot), *(
                               () if self.opts.ros2 is None
                               else own_key_patterns(self.opts.ros2))])
        self.session = zenoh.open(cfg)
        drop = zenoh.CongestionControl.DROP
        keys = [loop_key(self.robot), status_key(self.robot)]
        for leg, _, _ in self.legs:
            keys += [state_key(self.robot, leg), gains_key(self.robot, leg)]
        for key in keys:
            self.pubs[key] = self.session.declare_publisher(
                key, encoding=zenoh.Encoding.APPLICATION_JSON, congestion_control=drop)
        if self.opts.ros2 is not None:
            from tdarc_hil.telemetry.ros2 import Ros2Bridge

            self.ros2 = Ros2Bridge(self.session, self.opts.ros2)

    # -- the loop ---------------------------------------------------------------------------

    def run(self, parent_fd: int) -> dict[str, Any]:
        """Loop until the rings are finished or ``parent_fd`` (the daemon's pipe) closes."""
        parent_gone = False
        cpu0 = time.process_time()
        while True:
            t0 = time.perf_counter()
            got = self._step()
            now = time.monotonic()
            self._periodic(now, final=False)
            if got:
                self.stats["busy_s"] += time.perf_counter() - t0
                if self.cycles.pending() >= POP_MAX:
                    continue  # behind: take the rest now
            elif self.cycles.stopped and self.cycles.pending() == 0:
                break
            if _closed(parent_fd):
                parent_gone = True
                break
            time.sleep(max(0.0, t0 + self.wake_s - time.perf_counter()))
        while self._step():  # whatever was written before the stop mark
            pass
        self._periodic(time.monotonic(), final=True)
        self.stats["parent_gone"] = parent_gone
        # CPU time of the loop, idle wake-ups included (busy_s is wall time while busy)
        self.stats["cpu_s"] = time.process_time() - cpu0
        return self._finish()

    @property
    def outputs(self) -> list[McapRunWriter | FoxgloveLive]:
        """Where cycles and events go: the MCAP file and the live server, as configured."""
        return [out for out in (self.mcap, self.live) if out is not None]

    def _take_epoch(self) -> None:
        """The time base, once the loop's side has written it (before its first record)."""
        epoch = int(self.cycles.header[USER])
        if epoch:
            self.epoch_ns = epoch
            for out in self.outputs:
                out.set_epoch(epoch)

    def _step(self) -> bool:
        evs = self.events.pop(256) if self.events.pending() else None
        recs = self.cycles.pop(POP_MAX)
        if not self.epoch_ns:  # written before the first record was: there if records are
            self._take_epoch()
        if evs is not None and evs.size:
            self._on_events(evs)
        if recs.size:
            self._on_cycles(recs)
        return bool((evs is not None and evs.size) or recs.size)

    def _on_cycles(self, recs: NDArray[Any]) -> None:
        self.stats["cycles_read"] += int(recs.size)
        for out in self.outputs:
            out.write_cycles(recs)
        self.last = recs[-1]  # recs is the worker's own copy
        if self.session is not None:
            self._window_add(recs)
            if not self.pending:
                self.pending_since = time.monotonic()
            self.pending.append(recs)
            self.pending_n += int(recs.size)
            if self.pending_n >= self.opts.batch_cycles:
                self._publish_batches(partial=False)
        if self.ros2 is not None:
            self._ros2_cycles(self.ros2, recs)

    def _ros2_cycles(self, ros2: Ros2Bridge, recs: NDArray[Any]) -> None:
        """JointState and AdaptiveGains of the cycles their decimations pick."""
        opts = ros2.opts
        cycles = recs["cycle"]
        names = self.meta["joint_names"]
        for rec in recs[cycles % opts.joint_states_every == 0]:
            ros2.joint_states(self.epoch_ns + int(rec["t_ns"]), names, rec["q"].tolist(),
                              rec["dq"].tolist(), rec["tau"].tolist())
        legs = [leg for leg, _, _ in self.legs]
        for rec in recs[cycles % opts.gains_every == 0]:
            ros2.adaptive_gains(self.epoch_ns + int(rec["t_ns"]), int(rec["cycle"]), legs,
                                rec["gains"].tolist())

    def _window_add(self, recs: NDArray[Any]) -> None:
        """Into the loop-statistics window (only published: kept only with Zenoh on)."""
        tail = recs[-WINDOW_CYCLES:]
        k = int(tail.size)
        at = np.arange(self.window_n, self.window_n + k) % WINDOW_CYCLES
        for row, name in enumerate(("lateness_ns", "compute_ns", "end_to_end_ns")):
            self.window[row, at] = tail[name]
        self.window_n += k

    def _windowed(self, row: int) -> NDArray[np.int64]:
        return self.window[row, :min(self.window_n, WINDOW_CYCLES)]

    def _on_events(self, evs: NDArray[Any]) -> None:
        self.stats["events_read"] += int(evs.size)
        for ev in evs:
            kind, cycle, t_ns = int(ev["kind"]), int(ev["cycle"]), int(ev["t_ns"])
            data = ev["data"][: int(ev["length"])].tobytes()
            if kind == EventKind.COUNTERS:
                self._on_counters(cycle, t_ns, data)
                continue
            body = json.loads(data.decode())
            if kind == EventKind.STATE_CHANGE:
                item = {"cycle": cycle, "t_ns": t_ns, **body}
                self.state_changes.append(item)
                self.state_changes = self.state_changes[-20:]
                for out in self.outputs:
                    out.write_state_change(cycle, t_ns, body["state"], body["why"])
                self._event_status(cycle, t_ns, body["state"])
            elif kind == EventKind.FAULT:
                self.faults.append({"cycle": cycle, "t_ns": t_ns, **body})
                self.faults = self.faults[-50:]
                for out in self.outputs:
                    out.write_fault(cycle, t_ns, body["reason"], body["message"])
                self._event_status(cycle, t_ns, None)

    def _event_status(self, cycle: int, t_ns: int, state: str | None) -> None:
        """A status as of an event's cycle, published as the event is read.

        One wake-up reads every event and every cycle the loop wrote since the last one: a
        status built at the end of it would say the last cycle's state, thousands of cycles
        on when the worker was behind (a lock-step run starts before its worker is ready).
        """
        if self.session is None:
            return
        if state is None:
            state = self.state_changes[-1]["state"] if self.state_changes else None
        self._put_status(self._status_payload(at=(cycle, t_ns, state)))

    def _unix_ns(self, t_ns: int | None) -> int:
        return time.time_ns() if t_ns is None or not self.epoch_ns else self.epoch_ns + t_ns

    def _put_status(self, payload: dict[str, Any]) -> None:
        self._put(status_key(self.robot), payload)
        if self.ros2 is not None:
            self.ros2.diagnostics(self._unix_ns(payload["t_ns"]), payload)

    def _on_counters(self, cycle: int, t_ns: int, data: bytes) -> None:
        c = parse_counters(data, [name for name, _, _ in self.legs])
        self.late_cycles = c.late_cycles_by_cause
        self.counters = {"state": c.state, "legs": c.legs, "ring_dropped": c.ring_dropped,
                         "events_dropped": c.events_dropped}
        body = {"state": c.state, "legs": {n: {"counters": v} for n, v in c.legs.items()},
                "ring_dropped": c.ring_dropped, "events_dropped": c.events_dropped,
                "late_cycles_by_cause": self.late_cycles}
        for out in self.outputs:
            out.write_status(cycle, t_ns, body)

    # -- zenoh ------------------------------------------------------------------------------

    def _put(self, key: str, payload: dict[str, Any]) -> None:
        # orjson: a tenth of the json module's time on these float lists (25 us of the
        # worker's CPU a cycle, measured); NaN and infinity become null, as JSON has neither
        self.pubs[key].put(orjson.dumps(payload, option=orjson.OPT_SERIALIZE_NUMPY))
        self.stats["zenoh_puts"] += 1

    def _publish_batches(self, *, partial: bool) -> None:
        if not self.pending:
            return
        recs = np.concatenate(self.pending) if len(self.pending) > 1 else self.pending[0]
        b = self.opts.batch_cycles
        n_full = (recs.size // b) * b
        upto = recs.size if partial else n_full
        for start in range(0, upto, b):
            self._publish_batch(recs[start:min(start + b, upto)])
        rest = recs[upto:]
        self.pending = [rest] if rest.size else []
        self.pending_n = int(rest.size)
        self.pending_since = time.monotonic()

    def _publish_batch(self, recs: NDArray[Any]) -> None:
        cycles = recs["cycle"].tolist()
        t_ns = recs["t_ns"].tolist()
        dropped = self.cycles.dropped
        head = {"robot": self.robot, "dropped_total": dropped}
        for li, (leg, joints, idx) in enumerate(self.legs):
            q, q_d = recs["q"][:, idx], recs["q_d"][:, idx]
            # (cycle, field, joint) in JOINT_FIELDS order, one conversion to lists
            vals = np.stack([q, recs["dq"][:, idx], q_d, recs["dq_d"][:, idx], q_d - q,
                             recs["tau"][:, idx]], axis=1).tolist()
            samples = [[c, t, *v] for c, t, v in zip(cycles, t_ns, vals, strict=True)]
            self._put(state_key(self.robot, leg), {
                "schema": SCHEMA_STATE, **head, "leg": leg, "joints": joints,
                "fields": ["cycle", "t_ns", *JOINT_FIELDS], "samples": samples})
            g = recs["gains"][:, li, :].tolist()
            self._put(gains_key(self.robot, leg), {
                "schema": SCHEMA_GAINS, **head, "leg": leg,
                "fields": ["cycle", "t_ns", *GAIN_FIELDS],
                "samples": [[c, t, *row] for c, t, row in zip(cycles, t_ns, g, strict=True)]})
        self.stats["zenoh_samples"] += len(cycles)

    def _loop_payload(self) -> dict[str, Any]:
        last = self.last
        return {
            "schema": SCHEMA_LOOP, "robot": self.robot,
            "cycle": None if last is None else int(last["cycle"]),
            "t_ns": None if last is None else int(last["t_ns"]),
            "state": None if last is None else _state_name(int(last["state"])),
            "window_cycles": min(self.window_n, WINDOW_CYCLES),
            "lateness_us": percentiles_us(self._windowed(0)),
            "compute_us": percentiles_us(self._windowed(1)),
            "end_to_end_us": percentiles_us(self._windowed(2)),
            "overruns": None if last is None else int(last["overruns"]),
            "skipped_periods": None if last is None else int(last["skipped_periods"]),
            "cycles_per_s": self.cycles_per_s,
            "telemetry": self._telemetry_stats(),
        }

    def _telemetry_stats(self) -> dict[str, Any]:
        return {"ring_dropped": self.cycles.dropped, "events_dropped": self.events.dropped,
                "cycles_read": self.stats["cycles_read"],
                "zenoh_puts": self.stats["zenoh_puts"],
                "mcap_messages": self.mcap_count(), "worker_pid": os.getpid()}

    def _status_payload(self, at: tuple[int, int, str | None] | None = None
                        ) -> dict[str, Any]:
        """The status as of the last cycle read, or ``at`` (an event's cycle, time, state)."""
        last = self.last
        state = self.counters.get("state") if last is None else _state_name(int(last["state"]))
        if self.state_changes and (last is None
                                   or self.state_changes[-1]["cycle"] > int(last["cycle"])):
            state = self.state_changes[-1]["state"]
        cycle = None if last is None else int(last["cycle"])
        t_ns = None if last is None else int(last["t_ns"])
        if at is not None:
            cycle, t_ns, state = at
        legs = {
            leg["name"]: {"channel": leg["channel"], "controller": leg["controller"],
                          "joints": leg["joints"],
                          "counters": self.counters.get("legs", {}).get(leg["name"], {})}
            for leg in self.meta["legs"]}
        return {
            "schema": SCHEMA_STATUS, "robot": self.robot, "cycle": cycle, "t_ns": t_ns,
            "state": state,
            "fault": self.faults[-1] if self.faults and state == "FAULT" else None,
            "faults": self.faults, "state_changes": self.state_changes, "legs": legs,
            "late_cycles_by_cause": self.late_cycles,
            "lockstep": self.meta.get("lockstep"), "period_s": self.meta.get("period_s"),
            "scenario": self.meta.get("scenario", {}).get("name"),
            "torque_scale": self.meta.get("torque_scale", 1.0),
            "telemetry": self._telemetry_stats(),
        }

    def mcap_count(self) -> int:
        return 0 if self.mcap is None else sum(self.mcap.counts.values())

    def _periodic(self, now: float, *, final: bool) -> None:
        if self.session is not None:
            if self.pending and (final or now - self.pending_since >= self.opts.batch_s):
                self._publish_batches(partial=True)
            if final or now >= self.next_loop:
                t_mark, c_mark = self.rate_mark
                if now > t_mark:
                    self.cycles_per_s = (self.stats["cycles_read"] - c_mark) / (now - t_mark)
                self.rate_mark = (now, self.stats["cycles_read"])
                loop = self._loop_payload()
                self._put(loop_key(self.robot), loop)
                if self.ros2 is not None:
                    self.ros2.loop_timing(self._unix_ns(loop["t_ns"]), loop)
                self.next_loop = now + LOOP_PERIOD_S
            if final or self.status_dirty or now >= self.next_status:
                self._put_status(self._status_payload())
                self.status_dirty = False
                self.next_status = now + STATUS_PERIOD_S
        if self.mcap is not None and (self.mcap.maybe_flush(now) or final):
            self.stats["mcap_flushes"] += 1

    # -- end --------------------------------------------------------------------------------

    def _finish(self) -> dict[str, Any]:
        self.stats["ring_dropped"] = self.cycles.dropped
        self.stats["events_dropped"] = self.events.dropped
        if self.mcap is not None:
            counts = self.mcap.close({"cycles_read": self.stats["cycles_read"],
                                      "cycles_dropped": self.cycles.dropped,
                                      "events_dropped": self.events.dropped})
            self.stats["mcap_counts"] = counts
            self.stats["mcap_messages"] = sum(counts.values())
            self.stats["mcap_bytes"] = self.mcap.path.stat().st_size
        self.stats["wall_s"] = time.time() - self.stats.pop("started")
        return dict(self.stats)

    def close(self, *, finish: bool = True) -> None:
        if self.live is not None:
            self.live.close()
            self.live = None
        if self.ros2 is not None:
            self.stats["ros2_messages"] = dict(self.ros2.counts)
            self.ros2.close()
            self.ros2 = None
        if self.session is not None:
            for pub in self.pubs.values():
                pub.undeclare()
            self.pubs.clear()
            self.session.close()
            self.session = None
        if self.mcap is not None and not finish:
            try:  # keep the file whole if the writer itself is fine
                self.mcap.close({"error": "the telemetry worker failed (see its log)"})
            except OSError as err:  # a full disk: said once, above, by worker_main
                log.error("could not finish %s (%s); it keeps what was flushed",
                          self.mcap.path, err.strerror or err)
                self.mcap.abandon()
            except Exception:
                log.exception("could not finish %s; it keeps what was flushed", self.mcap.path)
                self.mcap.abandon()
        self.cycles.close()
        self.events.close()


#: errno values of a full disk or file-size limit: the environment, said in one line.
_NO_ROOM = frozenset({errno.ENOSPC, errno.EDQUOT, errno.EFBIG})


def _state_name(value: int) -> str:
    return STATE_NAMES[value] if 0 <= value < len(STATE_NAMES) else "?"


def _attach(dtype: np.dtype[Any], name: str) -> ShmRing:
    """Attach to the daemon's ring; the daemon's side owns (and unlinks) the segment."""
    ring = ShmRing(dtype, name=name)
    # Python < 3.13 registers every attached segment with this process's resource tracker,
    # which would unlink it when the worker exits (bpo-38119): the owner is the daemon.
    resource_tracker.unregister(ring._shm._name, "shared_memory")  # type: ignore[attr-defined]
    return ring


def _closed(fd: int) -> bool:
    """Whether the other end of pipe ``fd`` has gone (readable at end of file)."""
    ready, _, _ = select.select([fd], [], [], 0)
    return bool(ready) and os.read(fd, 4096) == b""


def _send(out: IO[bytes], kind: PipeKind, body: Any) -> None:
    try:
        out.write(pipe_line(kind, body))
        out.flush()
    except (BrokenPipeError, OSError):  # the daemon is gone; the file is finished anyway
        pass


def _read_spec(stream: IO[bytes]) -> WorkerSpec:
    data = read_frame(stream)
    if data is None:
        raise SystemExit("tdarc_hil.telemetry.worker: no worker spec on stdin"
                         " (it is started by the daemon, not by hand)")
    spec = pickle.loads(data)
    if not isinstance(spec, WorkerSpec):
        raise SystemExit("tdarc_hil.telemetry.worker: stdin did not hold a WorkerSpec")
    return spec


def worker_main(stdin: IO[bytes], stdout: IO[bytes]) -> int:
    """The worker process (see the module docstring); returns its exit code."""
    from tdarc_hil.base.stopsignals import STOP_SIGNALS

    for s in STOP_SIGNALS:  # a Ctrl-C or systemd's stop to the process group is the
        signal.signal(s, signal.SIG_IGN)  # daemon's to act on: it finishes this worker
    logging.basicConfig(level=logging.INFO, stream=sys.stderr,
                        format="%(levelname)s %(name)s: %(message)s")
    spec = _read_spec(stdin)
    notes = leave_realtime(spec.avoid_cpus)
    try:
        worker = Worker(spec)
    except Exception as err:
        _send(stdout, PipeKind.ERROR, f"{type(err).__name__}: {err}")
        return 1
    try:
        _send(stdout, PipeKind.READY, {"pid": os.getpid(), "notes": notes,
                                "listen": list(spec.options.listen) if worker.session else [],
                                "record": str(spec.options.record_path or ""),
                                "foxglove": None if worker.live is None
                                else f"ws://127.0.0.1:{worker.live.port}"})
        stats = worker.run(stdin.fileno())
    except OSError as err:
        # the environment, not a bug (a full disk, say): one line for the daemon's status and
        # log, the traceback in the worker's own log
        where = f" {err.filename}" if err.filename else ""
        _send(stdout, PipeKind.ERROR, f"recording or publishing stopped:{where}"
                                      f" {err.strerror or err} ({type(err).__name__})")
        if err.errno in _NO_ROOM:  # not a bug: no traceback
            log.error("telemetry worker stopped:%s %s", where, err.strerror)
        else:
            log.exception("telemetry worker stopped")
        worker.close(finish=False)
        return 1
    except Exception:
        _send(stdout, PipeKind.ERROR, traceback.format_exc())
        log.exception("telemetry worker failed")
        worker.close(finish=False)
        return 1
    worker.close()
    _send(stdout, PipeKind.DONE, stats)
    return 0


if __name__ == "__main__":
    sys.exit(worker_main(sys.stdin.buffer, sys.stdout.buffer))
