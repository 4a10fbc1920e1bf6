"""Recordings read by readers this project did not write: rosbags (the ROS 2 bag reader and its
typestore, PyPI) and Foxglove's indexed MCAP reader (``@mcap/core``, npm, run by Node).

A demo recording (``tdarc-hil demo``: S1-slow) and an S2 recording, every message of each read
by both, N of N. Node and the npm packages (``tests/js``, ``npm ci``: ``scripts/setup.sh
--js``) may be missing on a developer's machine: those tests skip then, saying why; with
``CI=true`` they fail instead.
"""

from __future__ import annotations

import json
import subprocess
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from mcap.reader import make_reader
from rosbags.highlevel import AnyReader
from rosbags.rosbag2 import Reader
from rosbags.typesys import Stores, get_types_from_msg, get_typestore

from tdarc_hil.base.errors import RecordingError
from tdarc_hil.cli.main import main
from tdarc_hil.telemetry.recording import read_run, rosbag2_folder
from tests.helpers.node import node_for
from tests.helpers.robot import scenario, shipped_robot

JS = Path(__file__).resolve().parent / "js"
OLD = Path(__file__).resolve().parent / "data" / "recording-cdr-v4.mcap"
TYPES = {"/tdarc/ccub/cycle": "tdarc/msg/Cycle", "/tdarc/ccub/state_changes":
         "tdarc/msg/StateChange", "/tdarc/ccub/faults": "tdarc/msg/Fault",
         "/tdarc/ccub/status": "tdarc/msg/Status"}


@pytest.fixture(scope="module")
def demo(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("demo")
    assert main(["demo", "--seconds", "3", "--out", str(out)]) == 0
    return out / "run.mcap"


@pytest.fixture(scope="module")
def s2(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from tdarc_hil.service.inprocess import run_in_process
    from tdarc_hil.telemetry.sink import TelemetryOptions

    path = tmp_path_factory.mktemp("s2") / "s2.mcap"
    run_in_process(shipped_robot(), scenario("s2"), 3.0,
                   telemetry=TelemetryOptions(publish=False, record_path=path))
    return path


@pytest.fixture(params=["demo", "s2"])
def recording(request: pytest.FixtureRequest) -> Path:
    path: Path = request.getfixturevalue(request.param)
    return path


def _summary(path: Path) -> tuple[dict[str, int], list[int]]:
    """Messages per topic (the file's statistics) and every log time, by mcap-py."""
    with path.open("rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None and summary.statistics is not None
        counts = {summary.channels[cid].topic: n
                  for cid, n in summary.statistics.channel_message_counts.items()}
        times = [m.log_time for _, _, m in reader.iter_messages()]
    return counts, times


# -- rosbags --------------------------------------------------------------------------------

def test_rosbags_reads_and_decodes_every_message(recording: Path, tmp_path: Path) -> None:
    counts, _ = _summary(recording)
    run = read_run(recording)
    bag = rosbag2_folder(recording, tmp_path / "bag")
    with AnyReader([bag], default_typestore=get_typestore(Stores.LATEST)) as reader:
        assert {c.topic: c.msgtype for c in reader.connections} == TYPES
        assert reader.message_count == sum(counts.values())
        got: dict[str, list[Any]] = {}
        for conn, stamp, raw in reader.messages():
            msg = reader.deserialize(raw, conn.msgtype)
            assert stamp == run.epoch_ns + msg.t_ns  # type: ignore[attr-defined]
            got.setdefault(conn.topic, []).append(msg)
    assert {t: len(m) for t, m in got.items()} == {t: n for t, n in counts.items() if n}
    assert sum(len(m) for m in got.values()) == sum(counts.values()) > 3000
    # what it decoded is what the project's reader has, cycle for cycle
    cycles = got["/tdarc/ccub/cycle"]
    assert [m.cycle for m in cycles] == run.cycles.tolist()
    knee = run.meta["joint_names"].index("r_knee")
    np.testing.assert_array_equal([m.right.joints.r_knee.q_urad * 1e-6 for m in cycles],
                                  run.recorder.view("q")[:, knee])
    assert [(m.cycle, m.why) for m in got["/tdarc/ccub/state_changes"]] == [
        (c["cycle"], c["why"]) for c in run.state_changes]
    status = got["/tdarc/ccub/status"][-1]
    assert {leg.leg: leg.state_frames for leg in status.legs} == {
        leg: v["counters"]["state_frames"] for leg, v in run.statuses[-1]["legs"].items()}


def test_rosbags_reader_sees_the_bag_as_rosbag2_describes_it(demo: Path,
                                                             tmp_path: Path) -> None:
    counts, times = _summary(demo)
    bag = rosbag2_folder(demo, tmp_path / "bag")
    # every key rosbag2's version 8 metadata has (its yaml reader asks for each)
    info = json.loads((bag / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    assert set(info) == {"version", "storage_identifier", "relative_file_paths", "duration",
                         "starting_time", "message_count", "topics_with_message_count",
                         "compression_format", "compression_mode", "files", "custom_data",
                         "ros_distro"}
    assert (info["version"], info["storage_identifier"], info["files"][0]["path"]) == (
        8, "mcap", demo.name)
    with Reader(bag) as reader:
        assert reader.message_count == sum(counts.values())
        assert (reader.start_time, reader.end_time) == (min(times), max(times) + 1)
        assert {c.topic: c.msgcount for c in reader.connections} == counts
        # its typestore, from the schema texts the file carries (rosbag2's own msgdefs)
        store = get_typestore(Stores.EMPTY)
        for conn in reader.connections:
            store.register(get_types_from_msg(conn.msgdef.data, conn.msgtype))
        n = 0
        for conn, _, raw in reader.messages():
            store.deserialize_cdr(raw, conn.msgtype)
            n += 1
    assert n == sum(counts.values())


def test_a_recording_without_the_rosbag2_record_is_refused_by_name(tmp_path: Path) -> None:
    with pytest.raises(RecordingError, match=r"recording-cdr-v4\.mcap: no rosbag2 metadata"
                       r" record .*`ros2 bag reindex`"):
        rosbag2_folder(OLD, tmp_path / "bag")


# -- @mcap/core (Foxglove's indexed reader) -------------------------------------------------

def _node() -> str:
    """Node with the npm packages of tests/js, or a skip (a failure with CI=true)."""
    return node_for(JS, "@mcap/core")


def _read_js(path: Path, window: tuple[int, int] | None = None) -> dict[str, Any]:
    args = [_node(), str(JS / "read_mcap.mjs"), str(path)]
    if window is not None:
        args += [str(window[0]), str(window[1])]
    done = subprocess.run(args, cwd=JS, capture_output=True, text=True, timeout=120,
                          check=False)
    assert done.returncode == 0, done.stderr
    out: dict[str, Any] = json.loads(done.stdout)
    return out


def test_mcap_core_indexed_reader_reads_every_message_and_a_time_window(
        recording: Path) -> None:
    counts, times = _summary(recording)
    ts = np.sort(np.array(times, dtype=np.uint64))
    # a window across chunks (a chunk is at most 500 cycles): from 0.8 s to 2.3 s of the run
    lo, hi = int(ts[0]) + 800_000_000, int(ts[0]) + 2_300_000_000
    got = _read_js(recording, (lo, hi))
    assert got["profile"] == "ros2"
    assert got["messages"] == {t: n for t, n in counts.items() if n}
    assert got["cdr"] == sum(counts.values()) > 3000
    assert got["ordered"] and (int(got["first_ns"]), int(got["last_ns"])) == (ts[0], ts[-1])
    with recording.open("rb") as f:
        expect: dict[str, int] = {}
        for _, ch, _ in make_reader(f).iter_messages(starting_at=lo, ending_at=hi):
            expect[ch.topic] = expect.get(ch.topic, 0) + 1
    assert got["window"] == expect
    assert 1400 <= expect["/tdarc/ccub/cycle"] <= 1600


def test_mcap_core_could_not_read_the_layout_before_message_indexes() -> None:
    # the reason the recorder writes them: without, Foxglove's indexed reader reads nothing
    args = [_node(), str(JS / "read_mcap.mjs"), str(OLD)]
    done = subprocess.run(args, cwd=JS, capture_output=True, text=True, timeout=120,
                          check=False)
    assert done.returncode != 0
    assert "chunk index without message indexes" in done.stderr
