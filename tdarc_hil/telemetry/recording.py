"""MCAP recording of a run: the writer (in the telemetry worker) and the reader (``report``).

One file per run, ``log_time`` = ``publish_time`` = Unix time in ns: in real time the Unix
time of the loop's first cycle plus the loop's (monotonic) time since, so that the file lines
up with ``candump -L`` logs and Foxglove shows the date of the run; in lock-step the Unix time
at the start plus simulated time. The base is the ``tdarc.time`` metadata record
(``{"epoch_ns"}``); every message also carries ``t_ns``, the loop time since its first cycle,
which is what ``report`` uses, so recordings made before (log times from 0) read the same.
Channels, for robot ``R`` (names, fields and metadata records:
:mod:`tdarc_hil.telemetry.contract`)::

    /tdarc/R/cycle         every cycle   the loop: overruns, skipped_periods,
                                         lateness_us, compute_us, end_to_end_us,
                                         state; per leg L:
                                         L.joints.<joint>: q_urad, dq_2mrad_s (as the
                                         STATE frame), q_d_rad, dq_d_2mrad_s, e_urad
                                         (= q_d - q), tau_5mnm (the command, as the
                                         TORQUE frame); L.gains: beta0_hat, beta1_hat, c,
                                         s_norm, xi_norm, at_upper
    /tdarc/R/state_changes on change     state, why
    /tdarc/R/faults        on fault      reason, message
    /tdarc/R/status        10 Hz         frame counters per leg, ring drops

Every channel is a ROS 2 message in CDR, in a file of the ``ros2`` profile, so that Foxglove,
rosbags and the ROS 2 tools read all of it (:mod:`tdarc_hil.telemetry.schemas`: the ``ros2msg``
schema texts). The per-cycle channel is one fixed-size message a cycle (each field at a
resolution given there), written a block of cycles at a time by
:class:`~tdarc_hil.telemetry.mcapwrite.McapWriter`; the rare ones (``tdarc/msg/StateChange``,
``Fault``, ``Status``) are encoded field by field (:mod:`tdarc_hil.telemetry.cdr`). Each chunk
is followed by its message indexes, which indexed readers (Foxglove's ``@mcap/core``, rosbags,
rosbag2) select and seek messages by. The recording's channels are the recorder's choice:
Zenoh publishes per leg (``tdarc/R/L/state``, ``.../gains``), the file holds a cycle in one
message (a third of the record headers of a channel per leg and kind). Recordings made before
are read as well: those with the rare channels in JSON and no message indexes, those with
state, gains and timing on channels of their own (``/tdarc/R/L/state`` with the joints in
protocol units, or, the first CDR ones, every joint value float32) and the JSON ones (JSON on
every channel, with ``e_deg``).

Metadata records: ``tdarc.run`` (key ``json``: robot, legs, controller parameters, scenario
with its phases; written first), ``tdarc.time`` (the time base, before the first cycle),
``tdarc.end`` (key ``json``: messages written per channel, cycles dropped by the ring,
joint and timing values their recorded units could not hold) and ``rosbag2`` (key
``serialized_metadata``: the bag's description as rosbag2 writes it, :func:`rosbag2_metadata`;
:func:`rosbag2_folder` makes a bag folder of it); the last two are written by a clean stop
only.

The writer finishes a chunk at least every ``flush_s`` (<= 1 s) of wall-clock time and flushes
the file, so a killed worker or daemon leaves everything up to the last flush readable.
:func:`read_run` reads a complete or a truncated file: it stops at the first damaged record,
keeps what precedes it and says what was lost.
"""

from __future__ import annotations

import contextlib
import errno
import io
import json
import logging
import math
import os
import struct
import time
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

import numpy as np
import zstandard
from numpy.typing import NDArray

from drivers.protocol import SCALES
from tdarc_hil.analysis.record import RunRecorder
from tdarc_hil.base.errors import ConfigError, RecordingError
from tdarc_hil.loop.daemon import DaemonState
from tdarc_hil.model.config import JointTable
from tdarc_hil.model.scenario import Scenario
from tdarc_hil.telemetry import schemas
from tdarc_hil.telemetry.contract import (
    GAIN_FIELDS,
    JOINT_FIELDS,
    META_END,
    META_RUN,
    META_TIME,
    scenario_from_dict,
    topic_cycle,
    topic_faults,
    topic_gains,
    topic_state,
    topic_state_changes,
    topic_status,
    topic_timing,
)
from tdarc_hil.telemetry.mcapwrite import McapWriter

log = logging.getLogger(__name__)

#: Cycles the writer gathers before it encodes them (a flush encodes what there is): the
#: encoding is some forty numpy operations a block whatever its length, so one block a
#: chunk (0.5 s at 1 kHz, what a real-time worker finds at a wake-up) costs the least.
BLOCK_CYCLES = 500
#: Uncompressed bytes after which a chunk is finished and the file flushed, whatever the
#: time (a block of 500 cycles of two legs is about 121 KiB): a lock-step run faster than
#: real time still leaves a file readable up to a few hundred cycles from where it stops.
CHUNK_BYTES = 64 * 1024
#: zstd for real-time runs: the optimal parser (``btopt``) at nearly its cheapest settings
#: that still find the short repeats of the cycle messages (matches from 3 bytes, a 32 KiB
#: window, one candidate searched, parsing stopped at an 8-byte match). Its entropy-aware
#: choice of matches and literals is what helps: zstd's levels 1-12 and the greedy, lazy
#: and btlazy2 parsers, at any of these settings, stay within 1 % of level 3. Measured on
#: the chunks of 20 s real-time recordings (the cost in a tight loop, one core of this VM):
#: at a target length of 6, S1-slow 89.6 against 97.8 bytes a cycle (-8 %), S1-fast 93.7
#: against 101.8, for 6.8 against 0.8 us of compression a cycle; 8 costs 0.5 us more and
#: writes a 60 s S1-fast recording 2.5 % smaller again (``recorder_cost.py --reencode``:
#: 5.90 against 6.05 MB a minute); a 128 KiB window changes nothing. In a real-time run the
#: worker's CPU goes from 5.5-6.6 to 11.5-13.1 us a cycle (issue #14: <= 15 us, <= 6 MB a
#: minute; the figures in README's Benchmarks).
REALTIME_ZSTD: dict[str, int] = {
    "strategy": zstandard.STRATEGY_BTOPT, "window_log": 15, "min_match": 3, "search_log": 1,
    "chain_log": 6, "hash_log": 16, "target_length": 8}
#: zstd for lock-step runs (their size is met, and their worker shares the host with a loop
#: running faster than real time): level 3, with the parameters zstd itself takes for an input
#: of at most 128 KiB (``ZstdCompressionParameters.from_level(3, source_size=100_000)``). A
#: chunk of one 500-cycle block is just over that (about 121 KiB of cycle records and the
#: events), where level 3 switches to 4-byte matches and a 256 KiB window and writes these
#: records about 4 % larger (S1-slow 5.43 against 5.21 MB a minute, 20 s); fixed here, a
#: chunk's compression does not depend on which side of that line it falls.
#: The MCAP Header's profile: the ROS 2 profile (every channel a ROS 2 message in CDR).
ROS2_PROFILE = "ros2"
#: The Metadata record rosbag2 writes at the end of its MCAP files (key ``serialized_metadata``,
#: the bag's ``rosbag2_bagfile_information`` as YAML): see :func:`rosbag2_metadata`.
META_ROSBAG2 = "rosbag2"
#: The version of rosbag2's metadata written (8: Jazzy's; QoS profiles as a YAML string).
ROSBAG2_VERSION = 8
LOCKSTEP_ZSTD: dict[str, int] = {
    "strategy": zstandard.STRATEGY_DFAST, "window_log": 17, "chain_log": 15, "hash_log": 16,
    "search_log": 2, "min_match": 5, "target_length": 0}


# -- the channels, once: the recording's and the live server's ------------------------------

@dataclass(frozen=True)
class ChannelDef:
    """One channel of a run: topic, schema and message encoding (MCAP's and Foxglove's)."""

    topic: str
    schema_name: str
    schema_encoding: str  #: ``ros2msg``
    schema_data: bytes
    message_encoding: str  #: ``cdr``
    mtype: schemas.MessageType | None = None  #: the fixed CDR layout, per-cycle channels only


def _legs(meta: dict[str, Any]) -> list[tuple[str, list[str]]]:
    return [(str(leg["name"]), [str(j) for j in leg["joints"]]) for leg in meta["legs"]]


def channel_definitions(meta: dict[str, Any]) -> list[ChannelDef]:
    """The channels of a run described by ``meta`` (:func:`tdarc_hil.telemetry.contract.run_meta`):
    the per-cycle channel, then state changes, faults and status.

    Raises
    ------
    ConfigError
        A leg or joint name cannot name a ROS 2 message field.
    """
    robot = str(meta["robot"])
    cycle = schemas.cycle_type(_legs(meta))

    def ros2(topic: str, mtype: tuple[str, str]) -> ChannelDef:
        name, definition = mtype
        return ChannelDef(topic, name, schemas.SCHEMA_ENCODING, definition.encode(),
                          schemas.MESSAGE_ENCODING)

    return [ChannelDef(topic_cycle(robot), cycle.name, schemas.SCHEMA_ENCODING,
                       cycle.schema_data, schemas.MESSAGE_ENCODING, cycle),
            ros2(topic_state_changes(robot), schemas.STATE_CHANGE_TYPE),
            ros2(topic_faults(robot), schemas.FAULT_TYPE),
            ros2(topic_status(robot), schemas.STATUS_TYPE)]


def state_change_payload(cycle: int, t_ns: int, state: str, why: str) -> bytes:
    return schemas.encode_state_change(cycle, t_ns, state, why)


def fault_payload(cycle: int, t_ns: int, reason: str, message: str) -> bytes:
    return schemas.encode_fault(cycle, t_ns, reason, message)


def status_payload(cycle: int, t_ns: int, body: dict[str, Any]) -> bytes:
    return schemas.encode_status(cycle, t_ns, body)


def rosbag2_metadata(file_name: str, topics: list[tuple[str, str, int]], start_ns: int,
                     end_ns: int) -> dict[str, Any]:
    """rosbag2's description of a bag of one MCAP file (``rosbag2_bagfile_information``, the
    content of a bag folder's ``metadata.yaml``, and of the file's ``rosbag2`` Metadata
    record): ``topics`` as (topic, ROS 2 type, messages), log times ``start_ns``-``end_ns``."""
    count = sum(n for _, _, n in topics)
    start = start_ns if count else 0
    duration = end_ns - start_ns if count else 0
    return {
        "version": ROSBAG2_VERSION, "storage_identifier": "mcap",
        "relative_file_paths": [file_name],
        "duration": {"nanoseconds": duration},
        "starting_time": {"nanoseconds_since_epoch": start},
        "message_count": count,
        "topics_with_message_count": [
            {"topic_metadata": {"name": topic, "type": mtype,
                                "serialization_format": schemas.MESSAGE_ENCODING,
                                "offered_qos_profiles": "", "type_description_hash": ""},
             "message_count": n}
            for topic, mtype, n in topics],
        "compression_format": "", "compression_mode": "",
        "files": [{"path": file_name, "starting_time": {"nanoseconds_since_epoch": start},
                   "duration": {"nanoseconds": duration}, "message_count": count}],
        # read by rosbag2 from version 6 and 8 on: present, empty (no ROS 2 distribution)
        "custom_data": {}, "ros_distro": "",
    }


def leg_joint_indexes(meta: dict[str, Any]) -> list[list[int]]:
    """Per leg of ``meta``, its joints' indexes in the ring records' joint order."""
    joint_names: list[str] = list(meta["joint_names"])
    return [[joint_names.index(j) for j in joints] for _, joints in _legs(meta)]


def encode_cycles(defs: list[ChannelDef], meta: dict[str, Any],
                  recs: NDArray[Any]) -> list[tuple[ChannelDef, NDArray[Any]]]:
    """The CDR payloads of a block of ring records, per per-cycle channel of ``defs``."""
    cycle = defs[0]
    assert cycle.mtype is not None
    return [(cycle, schemas.encode_cycle(cycle.mtype, recs, leg_joint_indexes(meta))[0])]


# -- writer -------------------------------------------------------------------------------

class McapRunWriter:
    """Writes one run (see the module docstring); used by the telemetry worker.

    Cycles handed to :meth:`write_cycles` are kept and encoded, a block at a time, when
    :data:`BLOCK_CYCLES` have gathered or the chunk is flushed.

    Parameters
    ----------
    path
        The MCAP file (created or truncated).
    meta
        The run's description (:func:`tdarc_hil.telemetry.contract.run_meta`).
    flush_s
        Wall-clock seconds between two chunk flushes.
    """

    def __init__(self, path: Path, meta: dict[str, Any], *, flush_s: float = 0.5):
        self.path = Path(path)
        self.flush_s = flush_s
        self.robot = str(meta["robot"])
        self.legs: list[dict[str, Any]] = list(meta["legs"])
        # checked before the file is created: a name ROS 2 cannot carry is a config error
        self.defs = channel_definitions(meta)
        #: Unix time (ns) of loop time 0: log_time = epoch_ns + t_ns (see set_epoch)
        self.epoch_ns = 0
        try:
            # never through a symbolic link (a dangling one included: ELOOP)
            fd = os.open(self.path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC | os.O_NOFOLLOW
                         | os.O_CLOEXEC, 0o666)
        except OSError as err:
            hint = (": it is a symbolic link, not followed (remove it or choose another path)"
                    if err.errno == errno.ELOOP else f": {err.strerror}")
            raise RecordingError(f"cannot write MCAP file {self.path}{hint}") from err
        self._file: IO[bytes] = os.fdopen(fd, "wb")
        # no sequence numbers: every message carries its cycle; the message indexes are
        # what indexed readers (Foxglove's, rosbags, rosbag2) select and seek messages by
        self._w = McapWriter(self._file, library="tdarc-hil", profile=ROS2_PROFILE,
                             message_index=True, sequence=False,
                             zstd_params=LOCKSTEP_ZSTD if meta.get("lockstep") else REALTIME_ZSTD)
        self.counts: dict[str, int] = {}
        #: joint and timing values their recorded units could not hold (non-finite or out
        #: of range):
        #: written as the nearest limit, counted here and in the end record
        self.unrepresentable = 0
        self._channels: dict[str, int] = {}

        for d in self.defs:
            sid = self._w.register_schema(d.schema_name, d.schema_encoding, d.schema_data)
            self._channels[d.topic] = self._w.register_channel(d.topic, d.message_encoding, sid)
            self.counts[d.topic] = 0

        cycle = self.defs[0]
        assert cycle.mtype is not None
        self._cycle_type: schemas.MessageType = cycle.mtype
        self._cycle_topic = cycle.topic
        self._cycle = self._channels[cycle.topic]
        self._leg_idx = leg_joint_indexes(meta)
        self._changes = self._channels[topic_state_changes(self.robot)]
        self._faults = self._channels[topic_faults(self.robot)]
        self._status = self._channels[topic_status(self.robot)]
        self._topic_of = {cid: topic for topic, cid in self._channels.items()}
        self._pending: NDArray[Any] | None = None  # cycles not yet encoded: [:_pending_n]
        self._pending_n = 0
        self._w.add_metadata(META_RUN, {"json": json.dumps(meta)})
        self._last_flush = time.monotonic()
        self._unflushed = 0
        self.flush()
        self._closed = False

    def set_epoch(self, epoch_ns: int) -> None:
        """Log and publish times from now on: ``epoch_ns + t_ns`` (Unix time in ns).

        Real time: the Unix time of the loop's first cycle; lock-step: the Unix time at
        the start, plus simulated time. Recorded as the ``tdarc.time`` metadata record.
        """
        self._encode_pending()  # anything gathered so far keeps the time it was given
        self.epoch_ns = int(epoch_ns)
        self._w.add_metadata(META_TIME, {"json": json.dumps({"epoch_ns": self.epoch_ns})})

    def _add(self, cid: int, t_ns: int, data: bytes) -> None:
        self.counts[self._topic_of[cid]] += 1
        self._w.add_message(cid, self.epoch_ns + max(0, t_ns), data)
        self._unflushed += 1

    def write_cycles(self, recs: NDArray[Any]) -> None:
        """Take a block of ring records (``cycle_dtype``) for the per-cycle channel; encoded
        at the latest by the next flush. A backlog (the worker behind, or started after the
        loop) is taken :data:`BLOCK_CYCLES` at a time, so that its chunks stay near
        :data:`CHUNK_BYTES` as when the worker keeps up."""
        for start in range(0, int(recs.shape[0]), BLOCK_CYCLES):
            self._write_block(recs[start:start + BLOCK_CYCLES])

    def _write_block(self, recs: NDArray[Any]) -> None:
        n = int(recs.shape[0])
        k = self._pending_n
        if self._pending is None or k + n > self._pending.shape[0]:
            grown = np.empty(max(2 * BLOCK_CYCLES, k + n), dtype=recs.dtype)
            if self._pending is not None:
                grown[:k] = self._pending[:k]
            self._pending = grown
        self._pending[k:k + n] = recs
        self._pending_n = k + n
        self.counts[self._cycle_topic] += n
        self._unflushed += n
        if self._pending_n >= BLOCK_CYCLES:
            self._encode_pending()
            if self._w.pending_bytes >= CHUNK_BYTES:
                self.flush()

    def _encode_pending(self) -> None:
        if self._pending is None or not self._pending_n:
            return
        recs = self._pending[:self._pending_n]
        self._pending_n = 0
        t = np.maximum(recs["t_ns"], 0) + self.epoch_ns
        payloads, bad = schemas.encode_cycle(self._cycle_type, recs, self._leg_idx)
        if bad:
            if not self.unrepresentable:
                log.warning("%s: %d joint or timing values are not finite or beyond the"
                            " range of their recorded type; recorded as the nearest limit"
                            " (counted in tdarc.end)",
                            self.path, bad)
            self.unrepresentable += bad
        self._w.add_block(self._cycle, t, payloads)

    def write_state_change(self, cycle: int, t_ns: int, state: str, why: str) -> None:
        self._add(self._changes, t_ns, state_change_payload(cycle, t_ns, state, why))

    def write_fault(self, cycle: int, t_ns: int, reason: str, message: str) -> None:
        self._add(self._faults, t_ns, fault_payload(cycle, t_ns, reason, message))

    def write_status(self, cycle: int, t_ns: int, body: dict[str, Any]) -> None:
        self._add(self._status, t_ns, status_payload(cycle, t_ns, body))

    def maybe_flush(self, now: float | None = None) -> bool:
        """Finish the chunk and flush the file if ``flush_s`` has passed since the last time."""
        now = time.monotonic() if now is None else now
        if self._unflushed and now - self._last_flush >= self.flush_s:
            self.flush()
            return True
        return False

    def flush(self) -> None:
        """Encode what is pending, finish the chunk and flush the file."""
        self._encode_pending()
        self._w.flush()
        self._last_flush = time.monotonic()
        self._unflushed = 0

    def close(self, end: dict[str, Any] | None = None) -> dict[str, int]:
        """Write the end record and the summary (index, statistics); safe twice."""
        if self._closed:
            return dict(self.counts)
        self._closed = True
        try:
            self._encode_pending()
            body = {"messages": dict(self.counts),
                    "values_unrepresentable": self.unrepresentable, **(end or {})}
            self._w.add_metadata(META_END, {"json": json.dumps(body)})
            counts = self._w.message_counts()
            first, last = self._w.time_span()
            bag = rosbag2_metadata(self.path.name, [
                (d.topic, d.schema_name, counts[self._channels[d.topic]]) for d in self.defs],
                first, last)
            # JSON is YAML: what rosbag2 and rosbags read
            self._w.add_metadata(META_ROSBAG2, {"serialized_metadata": json.dumps(bag)})
            self._w.finish()
        except BaseException:
            with contextlib.suppress(OSError):  # the error above is the one to tell
                self._file.close()
            raise
        self._file.close()
        return dict(self.counts)

    def abandon(self) -> None:
        """Close the file without a summary (after an error); what was flushed stays."""
        if not self._closed:
            self._closed = True
            try:
                self._file.close()
            except OSError as err:  # what is still buffered cannot be written (full disk)
                log.warning("%s: closed without its last buffered bytes (%s)", self.path,
                            err.strerror or err)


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
    #: Unix time (ns) of loop time 0 (the ``tdarc.time`` record); None in recordings made
    #: before it, whose log times count from 0
    epoch_ns: int | None = None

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
    #: per topic: message encoding and schema name
    encodings: dict[str, tuple[str, str]] = field(default_factory=dict)
    schemas: dict[int, str] = field(default_factory=dict)
    #: per schema id: its definition (which layout of a per-cycle message the file has)
    schema_data: dict[int, bytes] = field(default_factory=dict)
    #: per topic: the definition of its schema
    definitions: dict[str, bytes] = field(default_factory=dict)
    raw: dict[str, list[bytes]] = field(default_factory=dict)
    meta: dict[str, Any] | None = None
    end: dict[str, Any] | None = None
    epoch_ns: int | None = None
    stats: Any = None
    complete: bool = False
    problems: list[str] = field(default_factory=list)


#: The largest chunk the reader decompresses, whatever the file says: a chunk declaring more
#: is refused before any of it is decompressed, one that turns out larger as soon as it
#: passes its declared size (the writer's chunks are 64-130 KiB; other writers' 1-4 MiB).
MAX_CHUNK_BYTES = 16 << 20
#: All chunks of a file decompress to at most this many times its size (plus one chunk):
#: the recordings compress about 3:1, a zstd bomb 1000:1 and more.
MAX_EXPANSION = 64
#: The largest JSON record (metadata, event message) read.
MAX_JSON_RECORD_BYTES = 1 << 20
#: The most legs and joints a recording's tdarc.run may describe.
MAX_LEGS = 16
MAX_JOINTS = 64


class _ChunkError(Exception):
    """One chunk cannot be used: why, in a sentence."""


class _BudgetError(_ChunkError):
    """The file's chunks decompress to more than :data:`MAX_EXPANSION` times its size."""


def _decompress(chunk: Any, limit: int) -> bytes:
    """A chunk's records, at most ``limit`` bytes decompressed, streamed (a frame without a
    content size is never trusted: it is read ``limit + 1`` bytes at most)."""
    if chunk.compression == "":
        return bytes(chunk.data)
    if chunk.compression == "zstd":
        reader = zstandard.ZstdDecompressor().stream_reader(chunk.data, read_across_frames=True)
        parts: list[bytes] = []
        got = 0
        while got <= limit:
            part = reader.read(min(1 << 20, limit + 1 - got))
            if not part:
                break
            parts.append(part)
            got += len(part)
        return b"".join(parts)
    if chunk.compression == "lz4":
        try:
            import lz4.frame  # type: ignore[import-untyped]
        except ImportError as err:
            raise _ChunkError("lz4-compressed, and the lz4 package is not installed") from err
        out: bytes = lz4.frame.LZ4FrameDecompressor().decompress(bytes(chunk.data),
                                                                 max_length=limit + 1)
        return out
    raise _ChunkError(f"compression {chunk.compression[:20]!r} is unknown")


def _chunk_records(chunk: Any, budget: int) -> list[Any]:
    """The schema, channel and message records of one chunk, or _ChunkError: beyond the cap
    or the budget, not decompressible, another size than declared, a CRC mismatch."""
    declared = int(chunk.uncompressed_size)
    if declared > MAX_CHUNK_BYTES:
        raise _ChunkError(f"declares {declared} bytes decompressed, beyond the reader's cap"
                          f" of {MAX_CHUNK_BYTES} a chunk; not decompressed")
    if declared > budget:
        raise _BudgetError(f"declares {declared} bytes decompressed, beyond the {budget} left"
                           f" of {MAX_EXPANSION} x the file's size (a compression bomb?)")
    try:
        data = _decompress(chunk, declared)
    except (zstandard.ZstdError, RuntimeError, ValueError) as err:
        raise _ChunkError(f"does not decompress ({type(err).__name__}: {err})") from err
    if len(data) != declared:
        more = "more" if len(data) > declared else f"{len(data)},"
        raise _ChunkError(f"decompresses to {more} bytes than the {declared} it declares")
    if chunk.uncompressed_crc != 0:
        crc = zlib.crc32(data)
        if crc != chunk.uncompressed_crc:
            raise _ChunkError(f"CRC mismatch: {crc:08x}, the chunk says"
                            f" {chunk.uncompressed_crc:08x} (damaged)")
    return _chunk_parse(data)


def _chunk_parse(data: bytes) -> list[Any]:
    """The schema, channel and message records in a chunk's decompressed bytes."""
    from mcap.data_stream import ReadDataStream
    from mcap.opcode import Opcode
    from mcap.records import Channel, Message, Schema

    stream = ReadDataStream(io.BytesIO(data))
    records: list[Any] = []
    try:
        while stream.count < len(data):
            opcode = stream.read1()
            length = stream.read8()
            if opcode == 0:  # reserved: never a record (a run of zeros, say)
                raise _ChunkError(f"holds an invalid record (opcode 0) at byte {stream.count - 9}")
            if length > len(data) - stream.count:
                raise _ChunkError(f"a record of {length} bytes runs past the chunk's end")
            if opcode == Opcode.CHANNEL:
                records.append(Channel.read(stream))
            elif opcode == Opcode.MESSAGE:
                records.append(Message.read(stream, length))
            elif opcode == Opcode.SCHEMA:
                records.append(Schema.read(stream))
            else:
                stream.read(length)
    except _damage_errors() as err:
        raise _ChunkError(f"holds a malformed record ({type(err).__name__})") from err
    return records


def _json_record(name: str, metadata: dict[str, str], where: str) -> Any:
    from tdarc_hil.base.inputs import read_json

    if "json" not in metadata:
        raise ConfigError(f"{where}: {name}: no key \"json\"")
    return read_json(metadata["json"], where=f"{where}: {name}", max_bytes=MAX_JSON_RECORD_BYTES)


def check_run_meta(meta: Any, where: str) -> dict[str, Any]:
    """The ``tdarc.run`` record through the strict reader: what the reader and ``report``
    use of it must be there with its type (robot, legs with their names, controllers and
    joints, joint_names the legs' joints in order); one ConfigError line otherwise."""
    from tdarc_hil.base.inputs import NAME_RE, Table, fmt_value

    top = Table(meta, where)
    top.name("robot")
    names: list[str] = []
    for leg in top.tables("legs", max_count=MAX_LEGS,
                          hint="the run's legs, each with name, controller and joints"):
        leg.name("name")
        leg.string("controller", max_len=32)
        joints = leg.get("joints")
        if (not isinstance(joints, list) or not joints or len(joints) > MAX_JOINTS
                or not all(isinstance(j, str) and NAME_RE.fullmatch(j) for j in joints)):
            raise leg.error("joints", f"must be a list of 1 to {MAX_JOINTS} joint names")
        names += joints
    joint_names = top.get("joint_names")
    if joint_names != names:
        raise ConfigError(f"{where}: joint_names = {fmt_value(joint_names)}: must be the legs'"
                          f" joints in order, {fmt_value(names)}")
    if len(set(names)) != len(names):
        raise ConfigError(f"{where}: joint_names = {fmt_value(names)}: a joint is named twice")
    if "scenario" in meta and not isinstance(meta["scenario"], dict):
        raise top.error("scenario", "must be a table")
    return dict(meta)


def _metadata(out: _Scan, name: str, metadata: dict[str, str], where: str) -> None:
    from tdarc_hil.base.inputs import Table

    if name == META_RUN:
        out.meta = check_run_meta(_json_record(name, metadata, where), f"{where}: {name}")
    elif name == META_END:
        end = Table(_json_record(name, metadata, where), f"{where}: {name}")
        messages = end.get("messages", {})
        if not isinstance(messages, dict) or not all(
                isinstance(k, str) and isinstance(v, int) and not isinstance(v, bool)
                for k, v in messages.items()):
            raise end.error("messages", "must be a table of message counts")
        end.integer("cycles_dropped", 0, ge=0)
        end.integer("values_unrepresentable", 0, ge=0)
        out.end = dict(end._data)
    elif name == META_TIME:
        out.epoch_ns = Table(_json_record(name, metadata, where),
                             f"{where}: {name}").integer("epoch_ns", ge=0, le=2**63 - 1)


def _take(out: _Scan, rec: Any, where: str) -> None:
    """One record of the file (or of one of its chunks) into ``out``."""
    from mcap.records import Channel, Footer, Message, Metadata, Schema, Statistics

    if isinstance(rec, Message):
        topic = out.channels.get(rec.channel_id)
        if topic is not None:
            out.raw[topic].append(rec.data)
    elif isinstance(rec, Channel):
        if rec.id not in out.channels:
            out.channels[rec.id] = rec.topic
            out.encodings[rec.topic] = (rec.message_encoding, out.schemas.get(rec.schema_id, ""))
            out.definitions[rec.topic] = out.schema_data.get(rec.schema_id, b"")
            out.raw.setdefault(rec.topic, [])
    elif isinstance(rec, Schema):
        out.schemas[rec.id] = rec.name
        out.schema_data[rec.id] = bytes(rec.data)
    elif isinstance(rec, Metadata):
        _metadata(out, rec.name, rec.metadata, where)
    elif isinstance(rec, Statistics):
        out.stats = rec
    elif isinstance(rec, Footer):
        out.complete = True


def _scan(f: IO[bytes], size: int, where: str) -> _Scan:
    from mcap.records import Chunk
    from mcap.stream_reader import StreamReader

    out = _Scan()
    reader = StreamReader(f, record_size_limit=max(size, 1 << 20), emit_chunks=True)
    budget = MAX_EXPANSION * size + MAX_CHUNK_BYTES  # all chunks, decompressed
    chunks = 0
    try:
        for item in reader.records:
            if not isinstance(item, Chunk):
                _take(out, item, where)
                continue
            chunks += 1
            declared = int(item.uncompressed_size)
            spent = declared if declared <= min(MAX_CHUNK_BYTES, budget) else 0
            try:
                inner = _chunk_records(item, budget)
            except _ChunkError as bad:
                budget -= spent  # decompressed, even if refused then
                out.problems.append(f"chunk {chunks} (ending at byte {f.tell()}) {bad}:"
                                    " its messages are left out")
                if isinstance(bad, _BudgetError):
                    out.problems.append("the rest of the file is not read")
                    break
                continue
            budget -= spent
            for rec in inner:
                _take(out, rec, where)
    except _damage_errors() as err:
        if isinstance(err, ConfigError):
            raise
        out.problems.append(
            f"file damaged or truncated near byte {f.tell()} of {size}"
            f" ({type(err).__name__}{': ' + str(err) if str(err) else ''}): the writer did"
            " not finish it (killed?), so messages after its last flush are lost")
    return out


#: The largest recording read back: a day at 1 kHz is about 10 GB.
MAX_RECORDING_BYTES = 1 << 36


def read_run(path: str | Path) -> RecordedRun:
    """Read a recording, complete or truncated (it never blocks: it reads to end of file).

    Raises
    ------
    RecordingError
        The file cannot be opened, is not MCAP, or holds no ``tdarc.run`` metadata.
    """
    from tdarc_hil.base.inputs import check_file

    path = Path(path)
    try:
        check_file(path, what="recording", max_bytes=MAX_RECORDING_BYTES)
    except ConfigError as err:
        raise RecordingError(str(err)) from err
    try:
        with path.open("rb") as f:
            sc = _scan(f, path.stat().st_size, str(path))
    except ConfigError as err:  # a metadata record the strict reader refused
        raise RecordingError(str(err)) from err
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
    if sc.end and sc.end.get("values_unrepresentable"):
        problems.append(f"{sc.end['values_unrepresentable']} joint or timing values were not"
                        " finite or beyond the range of their recorded type and were recorded"
                        " as the nearest limit")
    run = _assemble(path, sc.meta, sc.raw, sc.encodings, sc.definitions, counts,
                    summary_counts, sc.end, sc.complete, problems)
    run.epoch_ns = sc.epoch_ns
    return run


def rosbag2_folder(recording: str | Path, folder: str | Path) -> Path:
    """A rosbag2 bag folder of ``recording``: ``folder`` (created) with the file linked into it
    (copied across file systems) and ``metadata.yaml`` from the file's ``rosbag2`` record, for
    readers that open a bag folder only (rosbags' ``Reader`` and ``AnyReader``, ``ros2 bag``
    before Iron). Returns the folder.

    Raises
    ------
    RecordingError
        The file cannot be read, or has no ``rosbag2`` record (a recording made before it, or
        one whose writer did not stop cleanly: ``ros2 bag reindex`` rebuilds the metadata).
    """
    import shutil

    from mcap.reader import make_reader

    src, dst = Path(recording), Path(folder)
    try:
        with src.open("rb") as f:
            records = {m.name: m.metadata for m in make_reader(f).iter_metadata()}
    except _damage_errors() as err:  # OSError among them
        raise RecordingError(f"cannot read {src}: {err}") from err
    text = records.get(META_ROSBAG2, {}).get("serialized_metadata")
    if text is None:
        raise RecordingError(f"{src}: no {META_ROSBAG2} metadata record (recorded before it, or"
                             " the writer did not stop cleanly): `ros2 bag reindex` on a folder"
                             " holding the file writes its metadata.yaml")
    info = json.loads(text)
    info["relative_file_paths"] = [src.name]
    for item in info.get("files", []):
        item["path"] = src.name
    try:
        dst.mkdir(parents=True, exist_ok=True)
        target = dst / src.name
        if not target.exists():
            try:
                os.link(src, target)
            except OSError:
                shutil.copyfile(src, target)
        (dst / "metadata.yaml").write_text(
            json.dumps({"rosbag2_bagfile_information": info}, indent=1) + "\n",
            encoding="utf-8")
    except OSError as err:
        raise RecordingError(f"cannot write the bag folder {dst}: {err.strerror}") from err
    return dst


def _loads(msgs: list[bytes]) -> list[dict[str, Any]]:
    """JSON messages of the per-cycle channels of the first recordings: one bad one is a
    ConfigError (the per-cycle data cannot be trusted then)."""
    from tdarc_hil.base.inputs import read_json

    out = [read_json(m, where=f"message {i}", max_bytes=MAX_JSON_RECORD_BYTES)
           for i, m in enumerate(msgs)]
    if not all(isinstance(m, dict) for m in out):
        raise ConfigError("a JSON message is not an object")
    return out


#: The fields of the event channels that are used, and their types.
_EVENT_FIELDS: dict[str, dict[str, type]] = {
    "state_changes": {"cycle": int, "state": str, "why": str},
    "faults": {"cycle": int, "reason": str, "message": str},
    "status": {"cycle": int},
}


#: The CDR decoders of the event channels, by the topic's last part.
_EVENT_DECODERS = {"state_changes": schemas.decode_state_change, "faults": schemas.decode_fault,
                   "status": schemas.decode_status}


def _events(topic: str, msgs: list[bytes], encoding: str,
            problems: list[str]) -> list[dict[str, Any]]:
    """The event messages of ``topic``: ROS 2 CDR (``encoding`` ``cdr``) or, in recordings
    made before, JSON through the strict reader. A message that does not decode, or a JSON
    one that is not an object with its fields (:data:`_EVENT_FIELDS`), is left out, and said
    once."""
    from tdarc_hil.base.inputs import read_json

    kind = topic.rsplit("/", 1)[-1]
    fields = _EVENT_FIELDS[kind]
    cdr = encoding == schemas.MESSAGE_ENCODING
    out: list[dict[str, Any]] = []
    bad: list[str] = []
    for i, raw in enumerate(msgs):
        where = f"{topic} message {i}"
        if cdr:
            try:
                out.append(_EVENT_DECODERS[kind](raw, where))
            except ValueError as err:
                bad.append(str(err))
            continue
        try:
            m = read_json(raw, where=where, max_bytes=MAX_JSON_RECORD_BYTES)
        except ConfigError as err:
            bad.append(str(err))
            continue
        if not isinstance(m, dict) or not all(
                isinstance(m.get(k), t) and not isinstance(m.get(k), bool)
                for k, t in fields.items()):
            bad.append(f"{where}: not an object with"
                       f" {', '.join(f'{k} ({t.__name__})' for k, t in fields.items())}")
            continue
        out.append(m)
    if bad:
        problems.append(f"{len(bad)} message(s) on {topic} left out, the first: {bad[0]}")
    return out


@dataclass
class _Columns:
    """The per-cycle channels of a file as arrays, whatever their encoding."""

    timing_cycle: NDArray[np.int64]
    t_ns: NDArray[np.int64]
    state: NDArray[np.int64]
    lateness_ns: NDArray[np.int64]
    compute_ns: NDArray[np.int64]
    #: per leg: (cycles, q (n, joints), q_d, tau)
    states: list[tuple[NDArray[np.int64], NDArray[np.float64], NDArray[np.float64],
                       NDArray[np.float64]]]
    #: per leg: (cycles, gains (n, 5))
    gains: list[tuple[NDArray[np.int64], NDArray[np.float64]]]


def _columns_cycle(meta: dict[str, Any], raw: dict[str, list[bytes]],
                   definitions: dict[str, bytes]) -> _Columns:
    """One message a cycle (:func:`~tdarc_hil.telemetry.schemas.cycle_type`), or its layout
    before the timing was in us (:func:`~tdarc_hil.telemetry.schemas.cycle_type_v3`)."""
    legs = _legs(meta)
    topic = topic_cycle(str(meta["robot"]))
    mtype = schemas.cycle_type(legs)
    v3 = schemas.cycle_type_v3(legs)
    # told apart by a field (comments in the schema text changed between versions)
    in_ns = b"\nint64 lateness_ns " in definitions.get(topic, b"")
    msgs = schemas.decode(v3 if in_ns else mtype, raw.get(topic, []))
    cycles = msgs["cycle"].astype(np.int64)
    if in_ns:
        lateness, compute = msgs["lateness_ns"], msgs["compute_ns"]
    else:  # us in the file: the loop's ns to within 0.5 us
        lateness = msgs["lateness_us"].astype(np.int64) * 1000
        compute = msgs["compute_us"].astype(np.int64) * 1000
    col = _Columns(cycles, msgs["t_ns"].astype(np.int64), msgs["state"].astype(np.int64),
                   lateness.astype(np.int64), compute.astype(np.int64), [], [])
    for leg, _ in legs:
        j = msgs[leg]["joints"]
        # q exactly as the loop had it (decoded from the STATE frame: raw * LSB), q_d as the
        # daemon computed it to float32's 7 digits (the tracking error q_d - q finer than the
        # file's e_urad at 1 urad, which is there for viewers), the torque as the TORQUE
        # frame carried it
        q = j["q_urad"].astype(np.float64) * SCALES["Position"].lsb
        tau = j["tau_5mnm"].astype(np.float64) * SCALES["Torque"].lsb
        col.states.append((cycles, q, j["q_d_rad"].astype(np.float64), tau))
        col.gains.append((cycles, msgs[leg]["gains"].astype(np.float64)))
    return col


def _columns_cdr(robot: str, legs: list[dict[str, Any]], raw: dict[str, list[bytes]],
                 definitions: dict[str, bytes]) -> _Columns:
    """State, gains and timing on channels of their own (recordings made before)."""
    timing = schemas.decode(schemas.TIMING, raw.get(topic_timing(robot), []))
    col = _Columns(timing["cycle"].astype(np.int64), timing["t_ns"].astype(np.int64),
                   timing["state"].astype(np.int64),
                   timing["timing"][:, 0].astype(np.int64),
                   timing["timing"][:, 1].astype(np.int64), [], [])
    for leg in legs:
        name, joints = str(leg["name"]), list(leg["joints"])
        topic = topic_state(robot, name)
        current = schemas.leg_state_type_v2(name, joints)
        first = schemas.leg_state_type_v1(name, joints)
        if definitions.get(topic, current.schema_data) == first.schema_data:
            col.states.append(_states_v1(schemas.decode(first, raw.get(topic, []))))
        else:
            col.states.append(_states(schemas.decode(current, raw.get(topic, []))))
        g = schemas.decode(schemas.GAINS, raw.get(topic_gains(robot, name), []))
        col.gains.append((g["cycle"].astype(np.int64), g["gains"].astype(np.float64)))
    return col


def _states(st: NDArray[Any]) -> tuple[NDArray[np.int64], NDArray[np.float64],
                                       NDArray[np.float64], NDArray[np.float64]]:
    """q exactly as the loop had it (decoded from the STATE frame: raw * LSB), the tracking
    error with its own 7 digits, so q_d = q + e (nearer the loop's double than the float32
    q_d of the file, which is there for viewers), the torque as the TORQUE frame carried it."""
    j = st["joints"]
    q = j["q_urad"].astype(np.float64) * SCALES["Position"].lsb
    q_d = q + j["e_rad"].astype(np.float64)
    tau = j["tau_5mnm"].astype(np.float64) * SCALES["Torque"].lsb
    return st["cycle"].astype(np.int64), q, q_d, tau


def _states_v1(st: NDArray[Any]) -> tuple[NDArray[np.int64], NDArray[np.float64],
                                          NDArray[np.float64], NDArray[np.float64]]:
    """The first CDR recordings: every value float32; q rebuilt from q_d and the error,
    which keeps the precision it was recorded with."""
    j = st["joints"].astype(np.float64)
    q_d = j[:, :, JOINT_FIELDS.index("q_d_rad")]
    q = q_d - j[:, :, JOINT_FIELDS.index("e_rad")]
    return st["cycle"].astype(np.int64), q, q_d, j[:, :, JOINT_FIELDS.index("tau_nm")]


def _columns_json(robot: str, legs: list[dict[str, Any]],
                  raw: dict[str, list[bytes]]) -> _Columns:
    """Recordings written before the CDR channels: JSON on every channel."""
    timing = _loads(raw.get(topic_timing(robot), []))
    col = _Columns(
        np.array([m["cycle"] for m in timing], dtype=np.int64),
        np.array([m["t_ns"] for m in timing], dtype=np.int64),
        np.array([DaemonState[m["state"]].value for m in timing], dtype=np.int64),
        np.array([m["lateness_ns"] for m in timing], dtype=np.int64),
        np.array([m["compute_ns"] for m in timing], dtype=np.int64), [], [])
    for leg in legs:
        msgs = _loads(raw.get(topic_state(robot, leg["name"]), []))
        joints = list(leg["joints"])
        cycles = np.array([m["cycle"] for m in msgs], dtype=np.int64)
        vals = np.array([[[_num_or_nan(m["joints"][name][k])
                           for k in ("q_d_rad", "q_rad", "tau_nm")] for name in joints]
                         for m in msgs], dtype=np.float64).reshape(len(msgs), len(joints), 3)
        col.states.append((cycles, vals[:, :, 1], vals[:, :, 0], vals[:, :, 2]))
        gmsgs = _loads(raw.get(topic_gains(robot, leg["name"]), []))
        col.gains.append((
            np.array([m["cycle"] for m in gmsgs], dtype=np.int64),
            np.array([[_num_or_nan(m.get(g)) for g in GAIN_FIELDS] for m in gmsgs],
                     dtype=np.float64).reshape(len(gmsgs), len(GAIN_FIELDS))))
    return col


def _assemble(
    path: Path,
    meta: dict[str, Any],
    raw: dict[str, list[bytes]],
    encodings: dict[str, tuple[str, str]],
    definitions: dict[str, bytes],
    counts: dict[str, int],
    summary_counts: dict[str, int] | None,
    end: dict[str, Any] | None,
    complete: bool,
    problems: list[str],
) -> RecordedRun:
    robot = str(meta["robot"])
    joint_names: list[str] = list(meta["joint_names"])
    legs = list(meta["legs"])
    cdr = encodings.get(topic_timing(robot), ("json", ""))[0] == schemas.MESSAGE_ENCODING
    try:
        if topic_cycle(robot) in encodings:
            col = _columns_cycle(meta, raw, definitions)
        elif cdr:
            col = _columns_cdr(robot, legs, raw, definitions)
        else:
            col = _columns_json(robot, legs, raw)
    except (ValueError, KeyError, TypeError) as err:  # ConfigError too: names the
        # recorded meta cannot type; a JSON message of the first recordings without a field
        raise RecordingError(f"{path}: a per-cycle message does not match its schema: {err}"
                             ) from err
    common = col.timing_cycle
    for cycles, *_ in (*col.states, *col.gains):
        common = np.intersect1d(common, cycles)
    n = int(common.size)
    rec = RunRecorder(n, n_joints=len(joint_names), n_legs=len(legs))

    def rows(cycles: NDArray[np.int64]) -> tuple[NDArray[np.intp], NDArray[np.intp]]:
        """(rows of ``cycles`` that are common, their row in the recorder), first of each."""
        _, first = np.unique(cycles, return_index=True)
        keep = first[np.isin(cycles[first], common)]
        return keep, np.searchsorted(common, cycles[keep])

    src, dst = rows(col.timing_cycle)
    rec.t_s[dst] = col.t_ns[src] * 1e-9
    rec.state[dst] = col.state[src]
    rec.lateness_ns[dst] = col.lateness_ns[src]
    rec.compute_ns[dst] = col.compute_ns[src]
    for li, leg in enumerate(legs):
        idx = np.array([joint_names.index(j) for j in leg["joints"]], dtype=np.intp)
        cycles, q, q_d, tau = col.states[li]
        src, dst = rows(cycles)
        rec.q_d[np.ix_(dst, idx)] = q_d[src]
        rec.q[np.ix_(dst, idx)] = q[src]
        rec.tau[np.ix_(dst, idx)] = tau[src]
        gcycles, g = col.gains[li]
        src, dst = rows(gcycles)
        rec.gains[dst, li] = g[src]
    rec.n = n
    lost_cycles = len(col.timing_cycle) - n
    if lost_cycles:
        problems.append(f"{lost_cycles} cycles lack a message on some channel and were left out")
    def events(topic: str) -> list[dict[str, Any]]:
        return _events(topic, raw.get(topic, []), encodings.get(topic, ("json", ""))[0],
                       problems)

    scenario = None
    if "scenario" in meta:
        try:
            joints = JointTable.of_legs([(str(leg["name"]), [str(j) for j in leg["joints"]])
                                         for leg in legs])
            scenario = scenario_from_dict(meta["scenario"], source=f"{path} (recorded scenario)",
                                          joints=joints)
        except ValueError as err:  # ConfigError: named file, key, value and limit
            problems.append(f"the recorded scenario cannot be rebuilt: {err}")
    return RecordedRun(
        path=path, meta=meta, recorder=rec, scenario=scenario, counts=counts,
        summary_counts=summary_counts, end=end, complete=complete, problems=problems,
        state_changes=events(topic_state_changes(robot)),
        faults=events(topic_faults(robot)),
        statuses=events(topic_status(robot)),
        cycles=common,
    )


def _num_or_nan(v: Any) -> float:
    return math.nan if v is None else float(v)
