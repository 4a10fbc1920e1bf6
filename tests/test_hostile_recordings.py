"""``report`` and :func:`read_run` on hostile recordings: compression bombs, chunks claiming
sizes beyond any memory, bit flips in chunk data, crafted metadata and event messages.

Each file is a real recording (a 1 s in-process run) rewritten record by record with the
mcap library, one thing changed. What a user sees is checked: the exit code, one line on
stderr and no traceback, the memory the reading process used (``ru_maxrss``, from a wrapper
process whose only child is the report), and that no damaged chunk's numbers are used.
"""

from __future__ import annotations

import json
import random
import subprocess
import sys
import zlib
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
import zstandard
from mcap.data_stream import RecordBuilder
from mcap.records import Chunk, Message, Metadata
from mcap.stream_reader import StreamReader

from tdarc_hil.telemetry import recording
from tdarc_hil.telemetry.recording import read_run
from tests.helpers.robot import recorded_run

MAGIC = b"\x89MCAP0\r\n"
#: The report process's peak resident memory allowed (it is about 150 MB reading a good file:
#: Python, numpy, mcap; a 1 GiB chunk decompressed would be beyond it).
MAX_RSS_MB = 300


@pytest.fixture(scope="module")
def original(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("rec") / "run.mcap"
    recorded_run(path, seconds=1.0)
    return path


def _records(path: Path) -> list[object]:
    with path.open("rb") as f:
        return list(StreamReader(f, emit_chunks=True).records)


def _chunk_inner(chunk: Chunk) -> list[object]:
    return recording._chunk_parse(zstandard.decompress(chunk.data, chunk.uncompressed_size))


def _make_chunk(inner: list[object]) -> Chunk:
    b = RecordBuilder()
    for rec in inner:
        rec.write(b)  # type: ignore[attr-defined]
    data = bytes(b.end())  # type: ignore[no-untyped-call]
    return Chunk(compression="zstd", data=zstandard.compress(data), message_start_time=0,
                 message_end_time=0, uncompressed_crc=zlib.crc32(data),
                 uncompressed_size=len(data))


def _write(records: list[object], path: Path) -> Path:
    b = RecordBuilder()
    for rec in records:
        rec.write(b)  # type: ignore[attr-defined]
    path.write_bytes(MAGIC + bytes(b.end()) + MAGIC)  # type: ignore[no-untyped-call]
    return path


def _rewrite(src: Path, dst: Path, change: Callable[[list[object]], None]) -> Path:
    records = _records(src)
    change(records)
    return _write(records, dst)


def _first_chunk(records: list[object]) -> int:
    return next(i for i, r in enumerate(records) if isinstance(r, Chunk))


def _zeros_zstd(n: int, *, content_size: bool = True) -> bytes:
    c = zstandard.ZstdCompressor(level=1, write_content_size=content_size).compressobj()
    step = 1 << 20
    parts = [c.compress(bytes(min(step, n - i))) for i in range(0, n, step)]
    return b"".join(parts) + c.flush()


def _report(path: Path) -> tuple[int, str, int]:
    """``tdarc-hil report --no-plots PATH`` in a wrapper process: exit code, stderr and the
    report process's peak RSS in MB."""
    wrapper = (
        "import resource, subprocess, sys\n"
        "p = subprocess.run([sys.executable, '-m', 'tdarc_hil', 'report', '--no-plots',"
        " sys.argv[1]], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)\n"
        "sys.stderr.write(p.stderr)\n"
        "print(p.returncode, resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss // 1024)\n")
    out = subprocess.run([sys.executable, "-c", wrapper, str(path)], capture_output=True,
                         text=True, timeout=120, check=True)
    code, rss = out.stdout.split()
    return int(code), out.stderr, int(rss)


def _one_line(stderr: str) -> str:
    assert "Traceback" not in stderr, stderr
    lines = [line for line in stderr.splitlines() if line.strip()]
    assert len(lines) == 1, stderr
    return lines[0]


# -- compression bombs and sizes ----------------------------------------------------------

def _bomb(records: list[object], data: bytes, declared: int) -> None:
    i = _first_chunk(records)
    c = records[i]
    assert isinstance(c, Chunk)
    records[i] = Chunk(compression="zstd", data=data, message_start_time=c.message_start_time,
                       message_end_time=c.message_end_time, uncompressed_crc=0,
                       uncompressed_size=declared)


@pytest.mark.parametrize(("gib", "declared", "content_size", "expect"), [
    (1, 1 << 30, True, "beyond the reader's cap"),
    (1, 1000, True, "decompresses to more bytes than the 1000 it declares"),
    (1, 1000, False, "decompresses to more bytes than the 1000 it declares"),
    (0, 1 << 33, False, "declares 8589934592 bytes"),
    (0, 1 << 40, False, "declares 1099511627776 bytes"),
], ids=["1GiB-declared", "1GiB-declared-1000", "1GiB-no-content-size", "claims-2^33",
        "claims-2^40"])
def test_a_bomb_chunk_is_refused_in_bounded_memory(
        original: Path, tmp_path: Path, gib: int, declared: int, content_size: bool,
        expect: str) -> None:
    data = _zeros_zstd(max(gib << 30, 1000), content_size=content_size)
    assert len(data) < 64 * 1024  # a small file that would expand beyond memory
    path = _rewrite(original, tmp_path / "bomb.mcap", lambda r: _bomb(r, data, declared))
    code, stderr, rss_mb = _report(path)
    line = _one_line(stderr)
    assert code == 0, stderr  # the other chunks are read and reported, with the warning
    assert line.startswith("tdarc-hil report: warning:") and "chunk 1 " in line, line
    assert expect in line and "its messages are left out" in line, line
    assert rss_mb < MAX_RSS_MB, rss_mb


def test_many_chunks_within_the_cap_stop_at_the_files_budget(original: Path,
                                                            tmp_path: Path) -> None:
    """64 chunks of 16 MiB of zeros each (1 GiB in all, 200 KB of file): the reader stops
    once 64 x the file's size is spent, without decompressing the rest."""
    data = _zeros_zstd(recording.MAX_CHUNK_BYTES)

    def change(records: list[object]) -> None:
        i = _first_chunk(records)
        bombs = [Chunk(compression="zstd", data=data, message_start_time=0, message_end_time=0,
                       uncompressed_crc=0, uncompressed_size=recording.MAX_CHUNK_BYTES)
                 for _ in range(64)]
        records[i:i] = bombs

    path = _rewrite(original, tmp_path / "bombs.mcap", change)
    run = read_run(path)
    assert any("a compression bomb?" in p for p in run.problems), run.problems
    assert any("the rest of the file is not read" in p for p in run.problems), run.problems
    code, stderr, rss_mb = _report(path)
    assert code == 0, stderr
    assert "Traceback" not in stderr
    assert rss_mb < MAX_RSS_MB, rss_mb


# -- bit flips ----------------------------------------------------------------------------

def test_bit_flips_in_chunk_data_never_change_the_numbers_unseen(original: Path,
                                                                tmp_path: Path) -> None:
    """20 single bit flips in the compressed data of one chunk (a fixed seed): each is named
    as a damaged chunk whose messages are left out, or changes nothing."""
    good = read_run(original)
    records = _records(original)
    chunks = [i for i, r in enumerate(records) if isinstance(r, Chunk)]
    rng = random.Random(27)
    noticed = 0
    for k in range(20):
        i = rng.choice(chunks)
        c = records[i]
        assert isinstance(c, Chunk)
        data = bytearray(c.data)
        bit = rng.randrange(len(data) * 8)
        data[bit // 8] ^= 1 << (bit % 8)
        flipped = list(records)
        flipped[i] = Chunk(compression=c.compression, data=bytes(data),
                           message_start_time=c.message_start_time,
                           message_end_time=c.message_end_time,
                           uncompressed_crc=c.uncompressed_crc,
                           uncompressed_size=c.uncompressed_size)
        run = read_run(_write(flipped, tmp_path / f"flip{k}.mcap"))
        named = [p for p in run.problems if f"chunk {chunks.index(i) + 1} " in p]
        if named:
            noticed += 1
            assert "its messages are left out" in named[0]
            assert run.recorder.n < good.recorder.n
        else:
            for name in ("q", "q_d", "tau", "gains"):
                assert np.array_equal(run.recorder.view(name), good.recorder.view(name)), k
    assert noticed >= 15  # nearly every flip breaks the frame or its CRC


def test_a_crc_mismatch_is_one_warning_naming_the_chunk(original: Path, tmp_path: Path) -> None:
    """The chunk's decompressed bytes changed and recompressed, its CRC left as it was."""
    def change(records: list[object]) -> None:
        i = _first_chunk(records)
        c = records[i]
        assert isinstance(c, Chunk)
        raw = bytearray(zstandard.decompress(c.data, c.uncompressed_size))
        raw[-1] ^= 0x01  # the last payload byte of the chunk's last message
        records[i] = Chunk(compression="zstd", data=zstandard.compress(bytes(raw)),
                           message_start_time=0, message_end_time=0,
                           uncompressed_crc=c.uncompressed_crc, uncompressed_size=len(raw))

    path = _rewrite(original, tmp_path / "crc.mcap", change)
    code, stderr, _ = _report(path)
    line = _one_line(stderr)
    assert code == 0
    assert "chunk 1 " in line and "CRC mismatch" in line and "left out" in line, line


# -- metadata and event messages ------------------------------------------------------------

def _meta(original: Path) -> dict[str, object]:
    for r in _records(original):
        if isinstance(r, Metadata) and r.name == "tdarc.run":
            return dict(json.loads(r.metadata["json"]))
    raise AssertionError("no tdarc.run")


def _with_meta(text: str) -> Callable[[list[object]], None]:
    def change(records: list[object]) -> None:
        for i, r in enumerate(records):
            if isinstance(r, Metadata) and r.name == "tdarc.run":
                records[i] = Metadata(name="tdarc.run", metadata={"json": text})
    return change


def _variants(meta: dict[str, object]) -> dict[str, tuple[str, str]]:
    names = list(meta["joint_names"])  # type: ignore[call-overload]
    return {
        "empty-object": ("{}", "tdarc.run: robot: missing"),
        "empty-list": ("[]", "tdarc.run: top level = []: must be a table"),
        "legs-5": (json.dumps({**meta, "legs": 5}),
                   "tdarc.run: legs = 5: must be an array of tables"),
        "short-joint-names": (json.dumps({**meta, "joint_names": names[:2]}),
                              "joint_names = [\"r_hip_pitch\", \"r_knee\"]: must be the legs'"),
        "deep-nesting": ("[" * 100_000 + "]" * 100_000, "tdarc.run: not JSON: nested too deep"),
        "deep-within-limits": ('{"x": ' + "[" * 40 + "]" * 40 + "}",
                               "tdarc.run: nested more than 32 deep"),
        "not-json": ("{robot: ccub", "tdarc.run: not JSON: Expecting property name"),
        "joints-not-names": (json.dumps({**meta, "legs": [{"name": "right", "controller":
                                                            "tdarc", "joints": [1, 2]}]}),
                             "legs[0].joints = [1, 2]: must be a list of 1 to 64 joint names"),
    }


@pytest.mark.parametrize("variant", ["empty-object", "empty-list", "legs-5",
                                     "short-joint-names", "deep-nesting",
                                     "deep-within-limits", "not-json", "joints-not-names"])
def test_crafted_run_metadata_is_one_line_and_exit_2(original: Path, tmp_path: Path,
                                                     variant: str) -> None:
    text, expect = _variants(_meta(original))[variant]
    path = _rewrite(original, tmp_path / f"{variant}.mcap", _with_meta(text))
    code, stderr, _ = _report(path)
    line = _one_line(stderr)
    assert code == 2
    assert line.startswith(f"tdarc-hil: error: {path}: tdarc.run"), line
    assert expect in line, line


def test_a_malformed_state_change_is_left_out_with_one_warning(original: Path,
                                                              tmp_path: Path) -> None:
    good = read_run(original)
    changes = [cid for cid, topic in _channels(original).items()
               if topic.endswith("/state_changes")]

    def change(records: list[object]) -> None:
        i = _first_chunk(records)
        c = records[i]
        assert isinstance(c, Chunk)
        inner = _chunk_inner(c)
        for j, r in enumerate(inner):
            if isinstance(r, Message) and r.channel_id in changes:
                inner[j] = Message(channel_id=r.channel_id, sequence=r.sequence,
                                   log_time=r.log_time, publish_time=r.publish_time,
                                   # CDR, but the reason not UTF-8
                                   data=r.data[:-3] + b"\xff\xfe\x00")
                break
        else:
            raise AssertionError("no state change in the first chunk")
        records[i] = _make_chunk(inner)

    path = _rewrite(original, tmp_path / "event.mcap", change)
    run = read_run(path)
    assert len(run.state_changes) == len(good.state_changes) - 1
    code, stderr, _ = _report(path)
    line = _one_line(stderr)
    assert code == 0
    assert "1 message(s) on /tdarc/ccub/state_changes left out" in line, line
    assert "a string that is not UTF-8" in line, line


def _channels(path: Path) -> dict[int, str]:
    from mcap.records import Channel

    out: dict[int, str] = {}
    for r in _records(path):
        inner = _chunk_inner(r) if isinstance(r, Chunk) else [r]
        out.update({c.id: c.topic for c in inner if isinstance(c, Channel)})
    return out


def test_the_good_file_reads_as_before(original: Path) -> None:
    run = read_run(original)
    assert run.complete and not run.problems, run.problems
    assert run.recorder.n == 1000
