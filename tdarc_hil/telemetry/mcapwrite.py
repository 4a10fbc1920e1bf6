"""A small MCAP writer that adds a block of fixed-size messages in one numpy pass.

The ``mcap`` package's writer costs several microseconds of Python per message; at 1 kHz with
five messages a cycle that is most of a core's tenth. Here a block of ``n`` messages of one
channel (the same payload size) becomes one packed structured array whose bytes are the
``n`` Message records, appended to the open chunk in one copy. Everything else is what the
MCAP specification (https://mcap.dev/spec) asks of a writer, and what ``mcap``'s own reader
and Foxglove read back: magic, Header, Schema and Channel records, chunks (zstd) each
followed by its Message Index records, Metadata, Data End, and a summary (schemas, channels,
statistics, chunk and metadata indexes, summary offsets) with the Footer.

Chunks are compressed with zstd, level 3 by default (about 0.8 us a cycle at 1 kHz for the
recorder's ~250 bytes of records a cycle, to ~98 bytes); ``zstd_params`` sets zstd's
parameters one by one instead, which is how real-time recordings use its optimal parser
(:data:`tdarc_hil.telemetry.recording.REALTIME_ZSTD`: 8-10 % smaller for ~7 us a cycle;
:data:`~tdarc_hil.telemetry.recording.LOCKSTEP_ZSTD`: level 3 pinned to its parameters for
chunks up to 128 KiB).

Records in a chunk are grouped by channel, not interleaved by time (allowed by the
specification); grouped, zstd finds more in the fixed-size payloads. Message Index records
(``message_index``, on by default) follow each chunk: 16 uncompressed bytes per message, 0.96
MB a minute at one message a cycle at 1 kHz. They are what indexed readers select and seek
messages by: without them Foxglove's ``@mcap/core`` ``McapIndexedReader`` refuses the file
and rosbags reads none of its messages (``mcap``'s own reader decompresses whole chunks and
reads it either way).
"""

from __future__ import annotations

import struct
import zlib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import IO, Any, Final

import numpy as np
from numpy.typing import NDArray

MAGIC: Final = b"\x89MCAP0\r\n"

# opcodes (the specification's table)
OP_HEADER: Final = 0x01
OP_FOOTER: Final = 0x02
OP_SCHEMA: Final = 0x03
OP_CHANNEL: Final = 0x04
OP_MESSAGE: Final = 0x05
OP_CHUNK: Final = 0x06
OP_MESSAGE_INDEX: Final = 0x07
OP_CHUNK_INDEX: Final = 0x08
OP_STATISTICS: Final = 0x0B
OP_METADATA: Final = 0x0C
OP_METADATA_INDEX: Final = 0x0D
OP_SUMMARY_OFFSET: Final = 0x0E
OP_DATA_END: Final = 0x0F

# | opcode u8 | record length u64 |
_RECORD_HEAD: Final = struct.Struct("<BQ")
# Message: | channel_id u16 | sequence u32 | log_time u64 | publish_time u64 | data... |
_MESSAGE_HEAD: Final = struct.Struct("<BQHIQQ")
_MESSAGE_FIXED: Final = 2 + 4 + 8 + 8
#: the Message record header as a packed dtype, for blocks
_MESSAGE_FIELDS: Final = [("opcode", "u1"), ("length", "<u8"), ("channel_id", "<u2"),
                          ("sequence", "<u4"), ("log_time", "<u8"), ("publish_time", "<u8")]


def _str(s: str) -> bytes:
    b = s.encode()
    return struct.pack("<I", len(b)) + b


def _bytes(b: bytes) -> bytes:
    return struct.pack("<I", len(b)) + b


def _str_map(m: Mapping[str, str]) -> bytes:
    body = b"".join(_str(k) + _str(v) for k, v in sorted(m.items()))
    return struct.pack("<I", len(body)) + body


def _record(opcode: int, body: bytes) -> bytes:
    return _RECORD_HEAD.pack(opcode, len(body)) + body


@dataclass
class _Chunk:
    parts: list[bytes] = field(default_factory=list)
    size: int = 0
    start: int = -1
    end: int = -1
    #: per channel: (log times, offsets in the uncompressed records), in the order added
    index: dict[int, list[tuple[NDArray[np.uint64], NDArray[np.uint64]]]] = field(
        default_factory=dict)

    def add(self, data: bytes, channel: int, log_times: NDArray[np.uint64],
            offsets: NDArray[np.uint64]) -> None:
        self.parts.append(data)
        self.size += len(data)
        lo, hi = int(log_times.min()), int(log_times.max())
        self.start = lo if self.start < 0 else min(self.start, lo)
        self.end = max(self.end, hi)
        self.index.setdefault(channel, []).append((log_times, offsets))


@dataclass(frozen=True)
class _ChunkInfo:
    start: int
    end: int
    offset: int
    length: int
    index_offsets: dict[int, int]
    index_length: int
    compressed: int
    uncompressed: int


class McapWriter:
    """Writes one MCAP file to ``out`` (a binary file opened for writing, not closed here).

    Parameters
    ----------
    out:
        The file.
    library:
        Written in the Header record.
    compression:
        ``"zstd"`` or ``""`` (none).
    level:
        zstd compression level (when ``zstd_params`` is not given).
    zstd_params:
        zstd's parameters one by one (the names of ``zstandard.ZstdCompressionParameters``:
        ``strategy``, ``window_log``, ``min_match``, ...), instead of a level.
    message_index:
        Write a Message Index record per channel after each chunk.
    sequence:
        Number each channel's messages 0, 1, 2, ... in their Message records; False: 0 in
        every one, which the specification reads as "no sequence number" (for messages that
        carry their own, as the per-cycle ones their ``cycle``).
    """

    def __init__(self, out: IO[bytes], *, library: str, profile: str = "",
                 compression: str = "zstd", level: int = 3,
                 zstd_params: Mapping[str, int] | None = None,
                 message_index: bool = True, sequence: bool = True) -> None:
        if compression not in ("zstd", ""):
            raise ValueError(f"MCAP compression {compression!r}: 'zstd' or '' (none)")
        self._out = out
        self._message_index = message_index
        self._sequence = sequence
        self._pos = 0
        self._crc = 0
        self._compression = compression
        self._zstd: Any = None
        if compression == "zstd":
            import zstandard

            if zstd_params is None:
                self._zstd = zstandard.ZstdCompressor(level=level)
            else:
                self._zstd = zstandard.ZstdCompressor(
                    compression_params=zstandard.ZstdCompressionParameters(**zstd_params))
        self._schemas: list[bytes] = []
        self._channels: list[bytes] = []
        self._channel_ids: set[int] = set()
        self._chunks: list[_ChunkInfo] = []
        self._metadata: list[tuple[int, int, str]] = []
        self._counts: dict[int, int] = {}
        self._first = -1
        self._last = -1
        self._chunk = _Chunk()
        self._finished = False
        self._write(MAGIC)
        self._write(_record(OP_HEADER, _str(profile) + _str(library)))

    # -- set-up ----------------------------------------------------------------------------

    def register_schema(self, name: str, encoding: str, data: bytes) -> int:
        """Write a Schema record; returns its id (1, 2, ...)."""
        sid = len(self._schemas) + 1
        rec = _record(OP_SCHEMA, struct.pack("<H", sid) + _str(name) + _str(encoding)
                      + _bytes(data))
        self._schemas.append(rec)
        self._write(rec)
        return sid

    def register_channel(self, topic: str, message_encoding: str, schema_id: int,
                         metadata: Mapping[str, str] | None = None) -> int:
        """Write a Channel record; returns its id (1, 2, ...)."""
        cid = len(self._channels) + 1
        rec = _record(OP_CHANNEL, struct.pack("<HH", cid, schema_id) + _str(topic)
                      + _str(message_encoding) + _str_map(metadata or {}))
        self._channels.append(rec)
        self._channel_ids.add(cid)
        self._counts[cid] = 0
        self._write(rec)
        return cid

    def add_metadata(self, name: str, metadata: Mapping[str, str]) -> None:
        """A Metadata record, outside any chunk (the open chunk is written first)."""
        self.flush()
        rec = _record(OP_METADATA, _str(name) + _str_map(metadata))
        self._metadata.append((self._pos, len(rec), name))
        self._write(rec)

    # -- messages --------------------------------------------------------------------------

    def add_message(self, channel_id: int, log_time: int, data: bytes,
                    publish_time: int | None = None) -> None:
        """One message into the open chunk; its sequence number is its index on the channel."""
        seq = self._next_sequence(channel_id, 1)  # counted whether numbered or not
        seq = seq if self._sequence else 0
        pub = log_time if publish_time is None else publish_time
        rec = _MESSAGE_HEAD.pack(OP_MESSAGE, _MESSAGE_FIXED + len(data), channel_id,
                                 seq & 0xFFFFFFFF, log_time, pub) + data
        self._chunk.add(rec, channel_id, np.array([log_time], dtype=np.uint64),
                        np.array([self._chunk.size], dtype=np.uint64))
        self._span(log_time, log_time)

    def add_block(self, channel_id: int, log_times: NDArray[Any],
                  payloads: NDArray[Any]) -> None:
        """Messages of one channel, one per row of ``payloads`` (a fixed-size structured array
        or 2-D uint8), at ``log_times`` (ns; publish time the same), into the open chunk."""
        n = int(payloads.shape[0])
        if n == 0:
            return
        size = payloads.dtype.itemsize if payloads.ndim == 1 else payloads.shape[1]
        recs = np.empty(n, dtype=np.dtype([*_MESSAGE_FIELDS, ("data", f"V{size}")]))
        recs["opcode"] = OP_MESSAGE
        recs["length"] = _MESSAGE_FIXED + size
        recs["channel_id"] = channel_id
        seq0 = self._next_sequence(channel_id, n)
        if self._sequence:
            recs["sequence"] = (np.arange(seq0, seq0 + n, dtype=np.uint64) & 0xFFFFFFFF)
        else:
            recs["sequence"] = 0
        times = np.asarray(log_times, dtype=np.uint64)
        recs["log_time"] = times
        recs["publish_time"] = times
        recs["data"] = np.ascontiguousarray(payloads).view(f"V{size}").reshape(n)
        offsets = (self._chunk.size
                   + np.arange(n, dtype=np.uint64) * np.uint64(recs.dtype.itemsize))
        self._chunk.add(recs.tobytes(), channel_id, times, offsets)
        self._span(int(times.min()), int(times.max()))

    def _next_sequence(self, channel_id: int, n: int) -> int:
        if channel_id not in self._channel_ids:
            raise ValueError(f"MCAP channel {channel_id} is not registered")
        seq = self._counts[channel_id]
        self._counts[channel_id] = seq + n
        return seq

    def _span(self, lo: int, hi: int) -> None:
        self._first = lo if self._first < 0 else min(self._first, lo)
        self._last = max(self._last, hi)

    @property
    def pending_bytes(self) -> int:
        """Uncompressed bytes of the open chunk."""
        return self._chunk.size

    def time_span(self) -> tuple[int, int]:
        """The first and the last log time written so far (0, 0 before any message)."""
        return max(self._first, 0), max(self._last, 0)

    def message_counts(self) -> dict[int, int]:
        """Messages written so far, per channel id."""
        return dict(self._counts)

    # -- chunks ----------------------------------------------------------------------------

    def flush(self) -> None:
        """Write the open chunk (if any) with its message indexes, and flush the file."""
        chunk = self._chunk
        if chunk.size:
            self._chunk = _Chunk()
            self._write_chunk(chunk)
        self._out.flush()

    def _write_chunk(self, chunk: _Chunk) -> None:
        raw = b"".join(chunk.parts)
        data = self._zstd.compress(raw) if self._zstd is not None else raw
        body = (struct.pack("<QQQI", chunk.start, chunk.end, len(raw), zlib.crc32(raw))
                + _str(self._compression) + struct.pack("<Q", len(data)) + data)
        offset = self._pos
        head = _RECORD_HEAD.pack(OP_CHUNK, len(body))
        self._write(head)
        self._write(body)
        length = len(head) + len(body)
        index_offsets: dict[int, int] = {}
        index_start = self._pos
        for cid, parts in sorted(chunk.index.items()) if self._message_index else ():
            times = np.concatenate([t for t, _ in parts])
            offs = np.concatenate([o for _, o in parts])
            order = np.argsort(times, kind="stable")
            pairs = np.empty(times.size, dtype=[("t", "<u8"), ("o", "<u8")])
            pairs["t"], pairs["o"] = times[order], offs[order]
            entries = pairs.tobytes()
            index_offsets[cid] = self._pos
            self._write(_record(OP_MESSAGE_INDEX,
                                struct.pack("<HI", cid, len(entries)) + entries))
        self._chunks.append(_ChunkInfo(chunk.start, chunk.end, offset, length, index_offsets,
                                       self._pos - index_start, len(data), len(raw)))

    # -- end -------------------------------------------------------------------------------

    def finish(self) -> None:
        """Write the last chunk, Data End, the summary, the Footer and the closing magic."""
        if self._finished:
            return
        self._finished = True
        self.flush()
        self._write(_record(OP_DATA_END, struct.pack("<I", self._crc)))
        summary_start = self._pos
        groups: list[tuple[int, int, int]] = []

        def group(opcode: int, records: Sequence[bytes]) -> None:
            if records:
                start = self._pos
                for rec in records:
                    self._write(rec)
                groups.append((opcode, start, self._pos - start))

        self._crc = 0  # from here on: the summary's CRC
        group(OP_SCHEMA, self._schemas)
        group(OP_CHANNEL, self._channels)
        group(OP_STATISTICS, [self._statistics()])
        group(OP_CHUNK_INDEX, [self._chunk_index(c) for c in self._chunks])
        group(OP_METADATA_INDEX, [
            _record(OP_METADATA_INDEX, struct.pack("<QQ", off, length) + _str(name))
            for off, length, name in self._metadata])
        offsets_start = self._pos
        for opcode, start, length in groups:
            self._write(_record(OP_SUMMARY_OFFSET, struct.pack("<BQQ", opcode, start, length)))
        footer_head = _RECORD_HEAD.pack(OP_FOOTER, 8 + 8 + 4) + struct.pack(
            "<QQ", summary_start, offsets_start)
        self._write(footer_head)
        self._write(struct.pack("<I", self._crc))  # CRC of the summary through the footer
        self._write(MAGIC)
        self._out.flush()

    def _statistics(self) -> bytes:
        counts = b"".join(struct.pack("<HQ", cid, n) for cid, n in sorted(self._counts.items()))
        body = struct.pack(
            "<QHIIIIQQ", sum(self._counts.values()), len(self._schemas), len(self._channels),
            0, len(self._metadata), len(self._chunks), max(self._first, 0), max(self._last, 0),
        ) + struct.pack("<I", len(counts)) + counts
        return _record(OP_STATISTICS, body)

    def _chunk_index(self, c: _ChunkInfo) -> bytes:
        offsets = b"".join(struct.pack("<HQ", cid, off)
                           for cid, off in sorted(c.index_offsets.items()))
        body = (struct.pack("<QQQQ", c.start, c.end, c.offset, c.length)
                + struct.pack("<I", len(offsets)) + offsets
                + struct.pack("<Q", c.index_length) + _str(self._compression)
                + struct.pack("<QQ", c.compressed, c.uncompressed))
        return _record(OP_CHUNK_INDEX, body)

    def _write(self, data: bytes) -> None:
        self._out.write(data)
        self._pos += len(data)
        self._crc = zlib.crc32(data, self._crc)
