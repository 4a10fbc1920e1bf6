"""MCAP recording of a run: the writer (in the telemetry worker) and the reader (``report``).

One file per run, JSON messages with JSON-Schema schemas (Foxglove plots them as they are),
``log_time`` = ``publish_time`` = the loop's time in ns since its first cycle (monotonic in
real time, simulated in lock-step). Channels, for robot ``R`` and each leg ``L``::

    /tdarc/R/L/state       every cycle   per joint: q_rad, dq_rad_s, q_d_rad, dq_d_rad_s,
                                         e_rad (= q_d - q), e_deg, tau_nm (the command)
    /tdarc/R/L/gains       every cycle   beta0_hat, beta1_hat, c, s_norm, xi_norm
    /tdarc/R/timing        every cycle   state, lateness_ns, compute_ns, end_to_end_ns,
                                         overruns, skipped_periods
    /tdarc/R/state_changes on change     state, why
    /tdarc/R/faults        on fault      reason, message
    /tdarc/R/status        10 Hz         frame counters per leg, ring drops

Metadata records: ``tdarc.run`` (key ``json``: robot, legs, controller parameters, scenario
with its phases; written first) and ``tdarc.end`` (key ``json``: messages written per channel,
cycles dropped by the ring; written by a clean stop only).

The writer finishes a chunk at least every ``flush_s`` (<= 1 s) of wall-clock time and flushes
the file, so a killed worker or daemon leaves everything up to the last flush readable.
:func:`read_run` reads a complete or a truncated file: it stops at the first damaged record,
keeps what precedes it and says what was lost.
"""

from __future__ import annotations

import json
import logging
import math
import struct
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

import numpy as np
from numpy.typing import NDArray

from tdarc_hil.daemon import DaemonState
from tdarc_hil.errors import TdarcError
from tdarc_hil.record import GAIN_NAMES, RunRecorder
from tdarc_hil.scenario import Scenario

log = logging.getLogger(__name__)

#: Metadata record names.
META_RUN = "tdarc.run"
META_END = "tdarc.end"
_STATE_NAMES = [s.name for s in sorted(DaemonState, key=int)]
_JOINT_STATE_FIELDS = ("q_rad", "dq_rad_s", "q_d_rad", "dq_d_rad_s", "e_rad", "e_deg",
                       "tau_nm")
_TIMING_FIELDS = ("lateness_ns", "compute_ns", "end_to_end_ns", "overruns",
                  "skipped_periods")


class RecordingError(TdarcError, OSError):
    """An MCAP file could not be written or is not a tdarc-hil recording."""


def topic_state(robot: str, leg: str) -> str:
    return f"/tdarc/{robot}/{leg}/state"


def topic_gains(robot: str, leg: str) -> str:
    return f"/tdarc/{robot}/{leg}/gains"


def topic_timing(robot: str) -> str:
    return f"/tdarc/{robot}/timing"


def topic_state_changes(robot: str) -> str:
    return f"/tdarc/{robot}/state_changes"


def topic_faults(robot: str) -> str:
    return f"/tdarc/{robot}/faults"


def topic_status(robot: str) -> str:
    return f"/tdarc/{robot}/status"


# -- schemas ------------------------------------------------------------------------------

def _num(desc: str) -> dict[str, str]:
    return {"type": "number", "description": desc}


def _int(desc: str) -> dict[str, str]:
    return {"type": "integer", "description": desc}


_HEAD = {"cycle": _int("loop cycle number"), "t_ns": _int("loop time since the first cycle")}


def state_schema(joints: list[str]) -> dict[str, Any]:
    joint = {"type": "object", "properties": {
        "q_rad": _num("measured position"), "dq_rad_s": _num("measured velocity"),
        "q_d_rad": _num("desired position"), "dq_d_rad_s": _num("desired velocity"),
        "e_rad": _num("tracking error q_d - q"), "e_deg": _num("tracking error in degrees"),
        "tau_nm": _num("commanded torque (after saturation)")}}
    return {"title": "tdarc.JointStates", "type": "object", "properties": {
        **_HEAD, "joints": {"type": "object", "properties": dict.fromkeys(joints, joint)}}}


def gains_schema() -> dict[str, Any]:
    return {"title": "tdarc.Gains", "type": "object", "properties": {
        **_HEAD, "beta0_hat": _num("adaptive gain beta0_hat"),
        "beta1_hat": _num("adaptive gain beta1_hat"), "c": _num("switching gain c"),
        "s_norm": _num("||s||, sliding variable"), "xi_norm": _num("||xi||")}}


def timing_schema() -> dict[str, Any]:
    return {"title": "tdarc.Timing", "type": "object", "properties": {
        **_HEAD, "state": {"type": "string", "enum": _STATE_NAMES},
        "lateness_ns": _int("wake-up minus deadline"),
        "compute_ns": _int("replies in to torque frames out"),
        "end_to_end_ns": _int("SYNC sent to torque frames sent"),
        "overruns": _int("overruns so far"), "skipped_periods": _int("periods skipped so far")}}


def state_change_schema() -> dict[str, Any]:
    return {"title": "tdarc.StateChange", "type": "object", "properties": {
        **_HEAD, "state": {"type": "string", "enum": _STATE_NAMES},
        "why": {"type": "string"}}}


def fault_schema() -> dict[str, Any]:
    return {"title": "tdarc.Fault", "type": "object", "properties": {
        **_HEAD, "reason": {"type": "string"}, "message": {"type": "string"}}}


def status_schema() -> dict[str, Any]:
    return {"title": "tdarc.Status", "type": "object", "properties": {
        **_HEAD, "state": {"type": "string", "enum": _STATE_NAMES},
        "legs": {"type": "object", "description": "per leg: frame counters"},
        "ring_dropped": _int("cycles the telemetry ring refused (worker behind)"),
        "events_dropped": _int("events the telemetry ring refused"),
        "late_cycles_by_cause": {"type": "object", "description": "cycles late by 1 ms or"
                                 " more, by likely cause (tdarc_hil.latency); real time only"}}}


def _finite_or_none(values: list[Any]) -> list[Any]:
    return [v if not isinstance(v, float) or math.isfinite(v) else None for v in values]


# -- writer -------------------------------------------------------------------------------

class McapRunWriter:
    """Writes one run (see the module docstring); used by the telemetry worker.

    Parameters
    ----------
    path
        The MCAP file (created or truncated).
    meta
        The run's description (:func:`tdarc_hil.telemetry.run_meta`).
    flush_s
        Wall-clock seconds between two chunk flushes.
    """

    def __init__(self, path: Path, meta: dict[str, Any], *, flush_s: float = 0.5):
        from mcap.writer import CompressionType, Writer

        self.path = Path(path)
        try:
            self._file: IO[bytes] = self.path.open("wb")
        except OSError as err:
            raise RecordingError(f"cannot write MCAP file {self.path}: {err.strerror}") from err
        self._w = Writer(self._file, compression=CompressionType.ZSTD)
        self._w.start(profile="", library="tdarc-hil")
        self.flush_s = flush_s
        self.robot = str(meta["robot"])
        self.legs: list[dict[str, Any]] = list(meta["legs"])
        joint_names: list[str] = list(meta["joint_names"])
        self.counts: dict[str, int] = {}
        self._channels: dict[str, int] = {}

        def channel(topic: str, schema: dict[str, Any]) -> int:
            sid = self._w.register_schema(name=str(schema["title"]), encoding="jsonschema",
                                          data=json.dumps(schema).encode())
            cid: int = self._w.register_channel(topic=topic, message_encoding="json",
                                                schema_id=sid)
            self._channels[topic] = cid
            self.counts[topic] = 0
            return cid

        self._legs: list[tuple[int, int, list[int], str, str]] = []
        for leg in self.legs:
            name = str(leg["name"])
            idx = [joint_names.index(j) for j in leg["joints"]]
            cs = channel(topic_state(self.robot, name), state_schema(list(leg["joints"])))
            cg = channel(topic_gains(self.robot, name), gains_schema())
            joints = ",".join(
                f'"{j}":{{' + ",".join(f'"{k}":%r' for k in _JOINT_STATE_FIELDS) + "}"
                for j in leg["joints"])
            state_tpl = '{"cycle":%d,"t_ns":%d,"joints":{' + joints + "}}"
            gains_tpl = ('{"cycle":%d,"t_ns":%d,'
                         + ",".join(f'"{g}":%r' for g in GAIN_NAMES) + "}")
            self._legs.append((cs, cg, idx, state_tpl, gains_tpl))
        self._timing = channel(topic_timing(self.robot), timing_schema())
        self._timing_tpl = ('{"cycle":%d,"t_ns":%d,"state":"%s",'
                            + ",".join(f'"{k}":%d' for k in _TIMING_FIELDS) + "}")
        self._changes = channel(topic_state_changes(self.robot), state_change_schema())
        self._faults = channel(topic_faults(self.robot), fault_schema())
        self._status = channel(topic_status(self.robot), status_schema())
        self._topic_of = {cid: topic for topic, cid in self._channels.items()}
        self._w.add_metadata(META_RUN, {"json": json.dumps(meta)})
        self._last_flush = time.monotonic()
        self._unflushed = 0
        self.flush()
        self._closed = False

    def _add(self, cid: int, t_ns: int, data: bytes) -> None:
        topic = self._topic_of[cid]
        seq = self.counts[topic]
        self.counts[topic] = seq + 1
        t = max(0, t_ns)
        self._w.add_message(channel_id=cid, log_time=t, publish_time=t, data=data,
                            sequence=seq & 0xFFFFFFFF)
        self._unflushed += 1

    def write_cycles(self, recs: NDArray[Any]) -> None:
        """Write the state, gains and timing messages of a block of ring records."""
        n = recs.shape[0]
        if n == 0:
            return
        cycles = recs["cycle"].tolist()
        t_ns = recs["t_ns"].tolist()
        states = [_STATE_NAMES[s] if 0 <= s < len(_STATE_NAMES) else str(s)
                  for s in recs["state"].tolist()]
        timing = np.stack([recs[k] for k in _TIMING_FIELDS], axis=1).tolist()
        q, q_d, dq, dq_d, tau = (recs[k] for k in ("q", "q_d", "dq", "dq_d", "tau"))
        gains = recs["gains"]
        legs = []
        finite = True
        for li, (_, _, idx, _, _) in enumerate(self._legs):
            e = q_d[:, idx] - q[:, idx]
            # per joint, in _JOINT_STATE_FIELDS order: (n, joints, 7) -> rows of floats
            block = np.stack((q[:, idx], dq[:, idx], q_d[:, idx], dq_d[:, idx], e,
                              np.degrees(e), tau[:, idx]), axis=2).reshape(n, -1)
            g = gains[:, li, :]
            finite = finite and bool(np.isfinite(block).all() and np.isfinite(g).all())
            legs.append((block.tolist(), g.tolist()))
        add = self._add
        tpl = self._timing_tpl
        for i in range(n):
            c, t = cycles[i], t_ns[i]
            add(self._timing, t, (tpl % (c, t, states[i], *timing[i])).encode())
            for li, (cs, cg, _, state_tpl, gains_tpl) in enumerate(self._legs):
                rows, grows = legs[li]
                if finite:
                    add(cs, t, (state_tpl % (c, t, *rows[i])).encode())
                    add(cg, t, (gains_tpl % (c, t, *grows[i])).encode())
                else:
                    self._write_slow(li, c, t, rows[i], grows[i])

    def _write_slow(self, li: int, cycle: int, t_ns: int, row: list[float],
                    grow: list[float]) -> None:
        """One cycle with a non-finite value: JSON has no NaN, so it becomes null."""
        cs, cg, _, _, _ = self._legs[li]
        joints = self.legs[li]["joints"]
        k = len(_JOINT_STATE_FIELDS)
        clean = _finite_or_none(row)
        msg = {"cycle": cycle, "t_ns": t_ns, "joints": {
            j: dict(zip(_JOINT_STATE_FIELDS, clean[i * k:(i + 1) * k], strict=True))
            for i, j in enumerate(joints)}}
        self._add(cs, t_ns, json.dumps(msg).encode())
        gmsg = {"cycle": cycle, "t_ns": t_ns,
                **dict(zip(GAIN_NAMES, _finite_or_none(grow), strict=True))}
        self._add(cg, t_ns, json.dumps(gmsg).encode())

    def write_state_change(self, cycle: int, t_ns: int, state: str, why: str) -> None:
        self._add(self._changes, t_ns, json.dumps(
            {"cycle": cycle, "t_ns": t_ns, "state": state, "why": why}).encode())

    def write_fault(self, cycle: int, t_ns: int, reason: str, message: str) -> None:
        self._add(self._faults, t_ns, json.dumps(
            {"cycle": cycle, "t_ns": t_ns, "reason": reason, "message": message}).encode())

    def write_status(self, cycle: int, t_ns: int, body: dict[str, Any]) -> None:
        self._add(self._status, t_ns, json.dumps(
            {"cycle": cycle, "t_ns": t_ns, **body}).encode())

    def maybe_flush(self, now: float | None = None) -> bool:
        """Finish the chunk and flush the file if ``flush_s`` has passed since the last time."""
        now = time.monotonic() if now is None else now
        if self._unflushed and now - self._last_flush >= self.flush_s:
            self.flush()
            return True
        return False

    def flush(self) -> None:
        self._w.flush()  # type: ignore[no-untyped-call]
        self._last_flush = time.monotonic()
        self._unflushed = 0

    def close(self, end: dict[str, Any] | None = None) -> dict[str, int]:
        """Write the end record and the summary (index, statistics); safe twice."""
        if self._closed:
            return dict(self.counts)
        self._closed = True
        try:
            body = {"messages": dict(self.counts), **(end or {})}
            self._w.add_metadata(META_END, {"json": json.dumps(body)})
            self._w.finish()  # type: ignore[no-untyped-call]
        finally:
            self._file.close()
        return dict(self.counts)

    def abandon(self) -> None:
        """Close the file without a summary (after an error); what was flushed stays."""
        if not self._closed:
            self._closed = True
            self._file.close()


# -- reader -------------------------------------------------------------------------------

@dataclass
class RecordedRun:
    """What :func:`read_run` found in one file."""

    path: Path
    meta: dict[str, Any]
    recorder: RunRecorder
    scenario: Scenario | None
    counts: dict[str, int]
    summary_counts: dict[str, int] | None
    end: dict[str, Any] | None
    complete: bool
    problems: list[str]
    state_changes: list[dict[str, Any]] = field(default_factory=list)
    faults: list[dict[str, Any]] = field(default_factory=list)
    statuses: list[dict[str, Any]] = field(default_factory=list)
    cycles: NDArray[np.int64] = field(default_factory=lambda: np.zeros(0, dtype=np.int64))

    @property
    def robot(self) -> str:
        return str(self.meta.get("robot", "?"))

    @property
    def leg_names(self) -> tuple[str, ...]:
        return tuple(str(leg["name"]) for leg in self.meta.get("legs", ()))

    @property
    def lost(self) -> str:
        """A sentence on what the file lacks ('' when it is complete and consistent)."""
        return "; ".join(self.problems)


def _damage_errors() -> tuple[type[BaseException], ...]:
    from mcap.exceptions import McapError

    errors: list[type[BaseException]] = [McapError, struct.error, ValueError, EOFError,
                                         OSError, KeyError]
    try:
        import zstandard

        errors.append(zstandard.ZstdError)
    except ImportError:  # pragma: no cover - mcap's zstd support needs it
        pass
    return tuple(errors)


@dataclass
class _Scan:
    """The raw content of a file, as far as it could be read."""

    channels: dict[int, str] = field(default_factory=dict)
    raw: dict[str, list[bytes]] = field(default_factory=dict)
    meta: dict[str, Any] | None = None
    end: dict[str, Any] | None = None
    stats: Any = None
    complete: bool = False
    problems: list[str] = field(default_factory=list)


def _scan(f: IO[bytes], size: int) -> _Scan:
    from mcap.records import Channel, Footer, Message, Metadata, Statistics
    from mcap.stream_reader import StreamReader

    out = _Scan()
    reader = StreamReader(f, record_size_limit=max(size, 1 << 20))
    try:
        for rec in reader.records:
            if isinstance(rec, Message):
                topic = out.channels.get(rec.channel_id)
                if topic is not None:
                    out.raw[topic].append(rec.data)
            elif isinstance(rec, Channel):
                if rec.id not in out.channels:
                    out.channels[rec.id] = rec.topic
                    out.raw.setdefault(rec.topic, [])
            elif isinstance(rec, Metadata):
                if rec.name == META_RUN:
                    out.meta = json.loads(rec.metadata["json"])
                elif rec.name == META_END:
                    out.end = json.loads(rec.metadata["json"])
            elif isinstance(rec, Statistics):
                out.stats = rec
            elif isinstance(rec, Footer):
                out.complete = True
    except _damage_errors() as err:
        out.problems.append(
            f"file damaged or truncated near byte {f.tell()} of {size}"
            f" ({type(err).__name__}{': ' + str(err) if str(err) else ''}): the writer did"
            " not finish it (killed?), so messages after its last flush are lost")
    return out


def read_run(path: str | Path) -> RecordedRun:
    """Read a recording, complete or truncated (it never blocks: it reads to end of file).

    Raises
    ------
    RecordingError
        The file cannot be opened, is not MCAP, or holds no ``tdarc.run`` metadata.
    """
    path = Path(path)
    try:
        with path.open("rb") as f:
            sc = _scan(f, path.stat().st_size)
    except OSError as err:
        raise RecordingError(f"cannot read {path}: {err.strerror}") from err
    problems = sc.problems
    if sc.meta is None:
        raise RecordingError(f"{path}: not a tdarc-hil recording (no tdarc.run metadata"
                             f"{'; ' + problems[0] if problems else ''})")
    if not sc.complete and not problems:
        problems.append("the file has no footer: the writer did not finish it")
    if sc.complete and sc.end is None:
        problems.append("no tdarc.end record: the writer did not stop cleanly")
    counts = {topic: len(msgs) for topic, msgs in sc.raw.items()}
    summary_counts = None
    if sc.stats is not None:
        summary_counts = {topic: int(sc.stats.channel_message_counts.get(cid, 0))
                          for cid, topic in sc.channels.items()}
    written = (sc.end or {}).get("messages")
    if isinstance(written, dict):
        for topic, n in written.items():
            if counts.get(topic, 0) != n:
                problems.append(f"{topic}: {counts.get(topic, 0)} messages read,"
                                f" {n} written")
    if sc.end and sc.end.get("cycles_dropped"):
        problems.append(f"{sc.end['cycles_dropped']} cycles were dropped by the telemetry ring"
                        " (the worker fell behind); they are missing from every channel")
    return _assemble(path, sc.meta, sc.raw, counts, summary_counts, sc.end, sc.complete,
                     problems)


def _loads(msgs: list[bytes]) -> list[dict[str, Any]]:
    return [json.loads(m) for m in msgs]


def _assemble(
    path: Path,
    meta: dict[str, Any],
    raw: dict[str, list[bytes]],
    counts: dict[str, int],
    summary_counts: dict[str, int] | None,
    end: dict[str, Any] | None,
    complete: bool,
    problems: list[str],
) -> RecordedRun:
    from tdarc_hil.telemetry import scenario_from_dict

    robot = str(meta["robot"])
    joint_names: list[str] = list(meta["joint_names"])
    legs = list(meta["legs"])
    timing = _loads(raw.get(topic_timing(robot), []))
    t_cycles = np.array([m["cycle"] for m in timing], dtype=np.int64)
    per_leg_state = [_loads(raw.get(topic_state(robot, leg["name"]), [])) for leg in legs]
    per_leg_gains = [_loads(raw.get(topic_gains(robot, leg["name"]), [])) for leg in legs]
    common = t_cycles
    for msgs in (*per_leg_state, *per_leg_gains):
        common = np.intersect1d(common, np.array([m["cycle"] for m in msgs], dtype=np.int64))
    n = int(common.size)
    rec = RunRecorder(n, n_joints=len(joint_names), n_legs=len(legs))
    rows = {int(c): i for i, c in enumerate(common.tolist())}
    for m in timing:
        i = rows.get(m["cycle"])
        if i is None:
            continue
        rec.t_s[i] = m["t_ns"] * 1e-9
        rec.state[i] = DaemonState[m["state"]].value
        rec.lateness_ns[i] = m["lateness_ns"]
        rec.compute_ns[i] = m["compute_ns"]
    for li, leg in enumerate(legs):
        idx = [joint_names.index(j) for j in leg["joints"]]
        for m in per_leg_state[li]:
            i = rows.get(m["cycle"])
            if i is None:
                continue
            for j, name in zip(idx, leg["joints"], strict=True):
                js = m["joints"][name]
                rec.q[i, j] = _num_or_nan(js["q_rad"])
                rec.q_d[i, j] = _num_or_nan(js["q_d_rad"])
                rec.tau[i, j] = _num_or_nan(js["tau_nm"])
        for m in per_leg_gains[li]:
            i = rows.get(m["cycle"])
            if i is None:
                continue
            rec.gains[i, li] = [_num_or_nan(m[g]) for g in GAIN_NAMES]
    rec.n = n
    lost_cycles = len(t_cycles) - n
    if lost_cycles:
        problems.append(f"{lost_cycles} cycles lack a message on some channel and were left out")
    scenario = None
    if "scenario" in meta:
        try:
            scenario = scenario_from_dict(meta["scenario"])
        except (KeyError, TypeError, ValueError) as err:
            problems.append(f"the recorded scenario cannot be rebuilt: {err!r}")
    return RecordedRun(
        path=path, meta=meta, recorder=rec, scenario=scenario, counts=counts,
        summary_counts=summary_counts, end=end, complete=complete, problems=problems,
        state_changes=_loads(raw.get(topic_state_changes(robot), [])),
        faults=_loads(raw.get(topic_faults(robot), [])),
        statuses=_loads(raw.get(topic_status(robot), [])),
        cycles=common,
    )


def _num_or_nan(v: Any) -> float:
    return math.nan if v is None else float(v)
