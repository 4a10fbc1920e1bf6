"""MCAP recording: counts per channel, schemas Foxglove reads, truncated files, old files."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any, Literal

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory

from drivers import protocol
from tdarc_hil.base.errors import RecordingError
from tdarc_hil.base.resources import config_path
from tdarc_hil.loop.daemon import DaemonState
from tdarc_hil.model.config import RobotConfig
from tdarc_hil.model.scenario import Scenario
from tdarc_hil.service.inprocess import InProcessRun, run_in_process
from tdarc_hil.telemetry import schemas
from tdarc_hil.telemetry.contract import cycle_dtype, run_meta
from tdarc_hil.telemetry.recording import McapRunWriter, read_run
from tdarc_hil.telemetry.sink import TelemetryOptions
from tests.helpers.robot import recorded_run, scenario, shipped_robot

TOPICS = {"/tdarc/ccub/cycle", "/tdarc/ccub/state_changes",
          "/tdarc/ccub/faults", "/tdarc/ccub/status"}


@pytest.fixture(scope="module")
def robot() -> tuple[RobotConfig, Scenario]:
    return shipped_robot(), scenario()


@pytest.fixture(scope="module")
def recorded(robot: tuple[RobotConfig, Scenario],
             tmp_path_factory: pytest.TempPathFactory) -> tuple[InProcessRun, Path]:
    path = tmp_path_factory.mktemp("rec") / "run.mcap"
    return recorded_run(path), path


def test_clean_stop_reads_back_every_message_per_channel(
        recorded: tuple[InProcessRun, Path]) -> None:
    run, path = recorded
    written = run.telemetry["mcap_counts"]
    assert set(written) == TOPICS
    assert written["/tdarc/ccub/cycle"] == 1000 and written["/tdarc/ccub/state_changes"] == 3
    rec = read_run(path)
    assert rec.complete and rec.lost == ""
    assert rec.counts == written == rec.summary_counts
    assert rec.end is not None and rec.end["messages"] == written
    assert [c["state"] for c in rec.state_changes] == ["ARMED", "RUNNING", "DISARMED"]
    # the recording holds what the loop did, cycle for cycle: q exactly (as the STATE frames
    # carried it), the torque as the TORQUE frames carried it, q_d in float32, the gains
    # rounded to 8 significant bits
    np.testing.assert_array_equal(rec.recorder.view("q"), run.recorder.view("q"))
    tau = run.recorder.view("tau")
    framed = [_framed(row) for row in tau.reshape(-1, 3).tolist()]
    np.testing.assert_array_equal(rec.recorder.view("tau"), np.reshape(framed, tau.shape))
    gains = run.recorder.view("gains")
    np.testing.assert_array_equal(rec.recorder.view("gains"),
                                  schemas.round_significand(gains, 8))
    assert float(np.abs(gains[..., :5]).max()) > 0.1  # the run adapted
    np.testing.assert_allclose(rec.recorder.view("gains"), gains, rtol=2.0**-8, atol=0)
    # their share of the torque, Mbar alpha c, within an eighth of the TORQUE frame's step
    c = run.daemon.cfg.controller
    share = c.mbar * c.alpha * np.abs(rec.recorder.view("gains")[..., 2] - gains[..., 2])
    assert float(share.max()) <= 0.005 / 8
    np.testing.assert_array_equal(rec.recorder.view("state"), run.recorder.view("state"))
    np.testing.assert_array_equal(rec.recorder.view("q_d"),
                                  run.recorder.view("q_d").astype(np.float32))
    # so the error q_d - q is the loop's to float32's rounding of q_d (0.06 urad below 2 rad:
    # far finer than the file's e_urad at the encoder's 1 urad, there for viewers)
    e_run = run.recorder.view("q_d") - run.recorder.view("q")
    e_rec = rec.recorder.view("q_d") - rec.recorder.view("q")
    assert float(np.abs(e_run).max()) > 1e-5
    np.testing.assert_allclose(e_rec, e_run, rtol=0, atol=2.0**-24 * 2)
    assert rec.scenario is not None and rec.scenario.phases == run.daemon.scenario.phases


def _framed(tau_nm: list[float]) -> tuple[float, float, float]:
    """The torques a TORQUE frame carries for ``tau_nm``, as the board decodes them."""
    frame = protocol.decode(*protocol.make_torque_frame(0, tau_nm, 0, enable=True))
    assert isinstance(frame, protocol.TorqueFrame)
    return frame.tau_nm


def _decoded(path: Path) -> list[tuple[str, str, int, Any]]:
    """(topic, message encoding, log time, message) for every message: JSON (recordings
    before) parsed, CDR decoded by ``mcap-ros2-support`` from the schema text alone, as a
    viewer would."""
    factory = DecoderFactory()
    decoders: dict[int, Any] = {}
    out = []
    with path.open("rb") as f:
        for schema, channel, message in make_reader(f).iter_messages():
            if channel.message_encoding == "json":
                msg = json.loads(message.data)
            else:
                if channel.id not in decoders:
                    decoders[channel.id] = factory.decoder_for(channel.message_encoding,
                                                               schema)
                msg = decoders[channel.id](message.data)
            out.append((channel.topic, channel.message_encoding, message.log_time, msg))
    return out


def test_per_cycle_channels_are_ros2_cdr_and_log_time_is_unix_plus_loop_time(
        recorded: tuple[InProcessRun, Path]) -> None:
    run, path = recorded
    with path.open("rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None
    encodings = {}
    for ch in summary.channels.values():
        schema = summary.schemas[ch.schema_id]
        encodings[ch.topic] = (ch.message_encoding, schema.encoding)
    # every channel a ROS 2 message, in a file of the ROS 2 profile
    assert encodings == dict.fromkeys(TOPICS, ("cdr", "ros2msg"))
    assert {s.name for s in summary.schemas.values()} == {
        "tdarc/msg/Cycle", "tdarc/msg/StateChange", "tdarc/msg/Fault", "tdarc/msg/Status"}
    with path.open("rb") as f:
        assert make_reader(f).get_header().profile == "ros2"
    seen: dict[str, Any] = {}
    epoch = read_run(path).epoch_ns  # lock-step: the start's Unix time
    assert epoch is not None and epoch > 1_700_000_000 * 10**9
    for topic, _, log_time, msg in _decoded(path):
        t_ns = msg["t_ns"] if isinstance(msg, dict) else msg.t_ns
        assert log_time == epoch + t_ns
        seen.setdefault(topic, msg)
    # the rare channels, decoded by a viewer from their schema text, as the reader has them
    rec = read_run(path)
    change = seen["/tdarc/ccub/state_changes"]
    assert (change.cycle, change.state, change.why) == (
        rec.state_changes[0]["cycle"], DaemonState.ARMED, rec.state_changes[0]["why"])
    status = seen["/tdarc/ccub/status"]
    assert [leg.leg for leg in status.legs] == ["right", "left"]
    assert status.legs[0].state_frames == rec.statuses[0]["legs"]["right"]["counters"][
        "state_frames"] > 0
    first = seen["/tdarc/ccub/cycle"]
    joint = first.right.joints.r_knee
    assert set(joint.__slots__) == {"q_urad", "dq_2mrad_s", "q_d_rad", "dq_d_2mrad_s",
                                    "e_urad", "tau_5mnm"}
    # the protocol's units, with their scale in the schema a viewer reads
    cycle_schema = next(s for s in summary.schemas.values()
                        if s.name == "tdarc/msg/Cycle").data.decode()
    for line in ("float64 RAD_PER_URAD=0.000001", "float64 RAD_S_PER_2MRAD_S=0.002",
                 "float64 NM_PER_5MNM=0.005", "int32 q_urad", "int32 e_urad",
                 "int16 dq_2mrad_s", "int16 dq_d_2mrad_s", "int16 tau_5mnm"):
        assert f"\n{line}" in cycle_schema, line
    assert {"beta0_hat", "beta1_hat", "c", "s_norm", "xi_norm", "at_upper"} == set(
        first.left.gains.__slots__)
    assert first.state == run.recorder.state[0] == DaemonState.ARMED
    assert {"lateness_us", "compute_us", "end_to_end_us", "overruns",
            "skipped_periods"} <= set(first.__slots__)
    # the first message is the first cycle, the values as the loop had them
    assert first.cycle == 0
    assert first.left.joints.l_knee.q_urad * 1e-6 == run.recorder.q[0, 4]
    assert first.left.joints.l_knee.q_d_rad == np.float32(run.recorder.q_d[0, 4])


def test_a_viewer_decodes_every_field_as_the_reader_does(
        recorded: tuple[InProcessRun, Path]) -> None:
    # mcap-ros2-support decodes the CDR from the schema text alone (its own alignment rules,
    # padding included); numpy's layout must give the same value for every field of every
    # message, and the error and the desired velocity are the loop's at 1 urad and 2 mrad/s
    run, path = recorded
    rec = read_run(path)
    meta = rec.meta
    mtype = schemas.cycle_type([(leg["name"], leg["joints"]) for leg in meta["legs"]])
    with path.open("rb") as f:
        msgs = [m for _, ch, m in make_reader(f).iter_messages()
                if ch.topic == "/tdarc/ccub/cycle"]
    ours = schemas.decode(mtype, [m.data for m in msgs])
    # the cycle numbers the messages (MCAP's sequence 0: none), in the file's order
    assert {m.sequence for m in msgs} == {0}
    assert (np.diff(ours["cycle"]) > 0).all()
    viewed = [msg for topic, _, _, msg in _decoded(path) if topic == "/tdarc/ccub/cycle"]
    assert len(viewed) == len(ours) == 1000
    names = list(meta["joint_names"])
    q, q_d = run.recorder.view("q"), run.recorder.view("q_d")
    for k in (0, 1, 500, 999):
        msg, row = viewed[k], ours[k]
        for field in ("cycle", "t_ns", "lateness_us", "compute_us", "end_to_end_us",
                      "overruns", "skipped_periods", "state"):
            assert getattr(msg, field) == row[field], field
        for leg in meta["legs"]:
            mine, theirs = row[leg["name"]], getattr(msg, leg["name"])
            for g, value in zip(("beta0_hat", "beta1_hat", "c", "s_norm", "xi_norm",
                                 "at_upper"), mine["gains"], strict=True):
                assert getattr(theirs.gains, g) == value, g
            for j, joint in enumerate(leg["joints"]):
                sample = getattr(theirs.joints, joint)
                for field in mine["joints"].dtype.names or ():
                    assert getattr(sample, field) == mine["joints"][field][j], field
                i = names.index(joint)
                assert sample.e_urad == round((q_d[k, i] - q[k, i]) * 1e6)


def test_a_recording_made_before_the_cdr_channels_still_reads() -> None:
    # tests/data/recording-json-v1.mcap: 200 synthetic cycles written by the JSON writer
    rec = read_run(Path(__file__).parent / "data" / "recording-json-v1.mcap")
    assert rec.complete and rec.lost == ""
    assert rec.recorder.n == 200 and rec.cycles.tolist() == list(range(200))
    k = np.arange(200)
    q = 0.2 + 0.001 * k[:, None] + 0.01 * np.arange(6)
    np.testing.assert_allclose(rec.recorder.view("q"), q, rtol=1e-12)
    np.testing.assert_allclose(rec.recorder.view("q_d") - rec.recorder.view("q"),
                               np.repeat(1e-4 * np.sin(k)[:, None], 6, axis=1), atol=1e-15)
    tau = rec.recorder.view("tau")
    assert math.isnan(tau[7, 2]) and tau[8, 2] == pytest.approx(3 * math.cos(8))
    np.testing.assert_allclose(rec.recorder.view("gains")[:, 1, 4], 5e-3 * k)
    assert rec.recorder.view("lateness_ns").tolist() == (1000 + k).tolist()
    assert [c["state"] for c in rec.state_changes] == ["ARMED"]
    # its scenario, in the form recordings had then, goes through the scenario reader too
    assert rec.scenario is not None and rec.problems == []


def test_a_float32_cdr_recording_still_reads() -> None:
    # tests/data/recording-cdr-v1.mcap: 200 synthetic cycles written by the first CDR writer
    # (every value float32, e = q_d - q in the file, q rebuilt as q_d - e)
    rec = read_run(Path(__file__).parent / "data" / "recording-cdr-v1.mcap")
    assert rec.complete and rec.lost == ""
    assert rec.recorder.n == 200 and rec.cycles.tolist() == list(range(200))
    k = np.arange(200)
    q = 0.2 + 0.001 * k[:, None] + 0.01 * np.arange(6)
    np.testing.assert_allclose(rec.recorder.view("q"), q, rtol=0, atol=1e-7)
    np.testing.assert_allclose(rec.recorder.view("q_d") - rec.recorder.view("q"),
                               np.repeat(1e-4 * np.sin(k)[:, None], 6, axis=1), rtol=1e-6,
                               atol=1e-15)
    tau = rec.recorder.view("tau")
    assert math.isnan(tau[7, 2]) and tau[8, 2] == pytest.approx(3 * math.cos(8) + 0.2)
    np.testing.assert_allclose(rec.recorder.view("gains")[:, 1, 4], 5e-3 * k, rtol=1e-7)
    np.testing.assert_allclose(rec.recorder.view("gains")[:, 0, 2], 1e-3 * k, rtol=1e-7)
    assert rec.recorder.view("lateness_ns").tolist() == (1000 + k).tolist()
    assert [c["state"] for c in rec.state_changes] == ["ARMED"]
    assert rec.epoch_ns == 1_765_000_000_000_000_000
    assert rec.scenario is not None and rec.problems == []


def test_an_int_unit_cdr_recording_still_reads() -> None:
    # tests/data/recording-cdr-v2.mcap: 200 synthetic cycles written by the CDR writer with
    # q, dq and tau in the protocol's integer units and state, gains and timing on three
    # channels per cycle (e = q_d - q float32, q_d rebuilt as q + e)
    rec = read_run(Path(__file__).parent / "data" / "recording-cdr-v2.mcap")
    assert rec.complete and rec.lost == ""
    assert rec.recorder.n == 200 and rec.cycles.tolist() == list(range(200))
    assert "/tdarc/ccub/right/gains" in rec.counts
    k = np.arange(200)
    q = 0.2 + 0.001 * k[:, None] + 0.01 * np.arange(6)
    np.testing.assert_allclose(rec.recorder.view("q"), q, rtol=0, atol=0.5e-6)
    np.testing.assert_allclose(rec.recorder.view("q_d") - rec.recorder.view("q"),
                               np.repeat(1e-4 * np.sin(k)[:, None], 6, axis=1), rtol=1e-6,
                               atol=1e-15)
    np.testing.assert_allclose(rec.recorder.view("tau"),
                               np.repeat(3 * np.cos(k)[:, None] + 0.2, 6, axis=1), atol=0.0025)
    np.testing.assert_allclose(rec.recorder.view("gains")[:, 1, 4], 5e-3 * k, rtol=1e-7)
    np.testing.assert_allclose(rec.recorder.view("gains")[:, 0, 2], 1e-3 * k, rtol=1e-7)
    assert rec.recorder.view("lateness_ns").tolist() == (1000 + k).tolist()
    assert rec.recorder.view("compute_ns").tolist() == (20_000 + k).tolist()
    assert [c["state"] for c in rec.state_changes] == ["ARMED"]
    assert rec.epoch_ns == 1_765_000_000_000_000_000
    assert rec.scenario is not None and rec.problems == []


def test_a_one_message_a_cycle_recording_with_timing_in_ns_still_reads() -> None:
    # tests/data/recording-cdr-v3.mcap: 200 synthetic cycles written by the writer of one CDR
    # message a cycle with the timing in int64 ns (the joints in the protocol's units, the
    # error at 1 urad, q_d float32, the gains to 11 significant bits)
    rec = read_run(Path(__file__).parent / "data" / "recording-cdr-v3.mcap")
    assert rec.complete and rec.lost == ""
    assert rec.recorder.n == 200 and rec.cycles.tolist() == list(range(200))
    assert set(rec.counts) == TOPICS
    k = np.arange(200)
    q = np.round((0.2 + 0.001 * k[:, None] + 0.01 * np.arange(6)) * 1e6) * 1e-6
    np.testing.assert_array_equal(rec.recorder.view("q"), q)
    np.testing.assert_allclose(rec.recorder.view("q_d"),
                               q + np.repeat(1e-4 * np.sin(k)[:, None], 6, axis=1), rtol=1e-7)
    np.testing.assert_allclose(rec.recorder.view("tau"),
                               np.repeat(3 * np.cos(k)[:, None] + 0.2, 6, axis=1), atol=0.0025)
    np.testing.assert_allclose(rec.recorder.view("gains")[:, 1, 4], 5e-3 * k, rtol=2**-11)
    np.testing.assert_allclose(rec.recorder.view("gains")[:, 0, 2], 1e-3 * k, rtol=2**-11)
    assert rec.recorder.view("lateness_ns").tolist() == (1000 + k).tolist()
    assert rec.recorder.view("compute_ns").tolist() == (20_000 + k).tolist()
    assert rec.recorder.view("t_s").tolist() == (k * 1_000_000 * 1e-9).tolist()
    assert [c["state"] for c in rec.state_changes] == ["ARMED"]
    assert rec.epoch_ns == 1_765_000_000_000_000_000
    assert rec.scenario is not None and rec.problems == []


def test_a_recording_with_json_events_and_no_message_indexes_still_reads() -> None:
    # tests/data/recording-cdr-v4.mcap: 200 synthetic cycles written by the writer of one CDR
    # message a cycle with the timing in us (the layout before the ROS 2 profile: no message
    # indexes, an empty profile, state changes, faults and status in JSON)
    rec = read_run(Path(__file__).parent / "data" / "recording-cdr-v4.mcap")
    assert rec.complete and rec.lost == ""
    assert rec.recorder.n == 200 and rec.cycles.tolist() == list(range(200))
    k = np.arange(200)
    q = np.round((0.2 + 0.001 * k[:, None] + 0.01 * np.arange(6)) * 1e6) * 1e-6
    np.testing.assert_array_equal(rec.recorder.view("q"), q)
    np.testing.assert_allclose(rec.recorder.view("tau"),
                               np.repeat(3 * np.cos(k)[:, None] + 0.2, 6, axis=1), atol=0.0025)
    np.testing.assert_allclose(rec.recorder.view("gains")[:, 1, 4], 5e-3 * k, rtol=2**-8)
    assert rec.recorder.view("lateness_ns").tolist() == (1_000_000 + 1000 * k).tolist()
    assert rec.recorder.view("compute_ns").tolist() == (20_000 + 1000 * k).tolist()
    assert rec.state_changes == [{"cycle": 0, "t_ns": 0, "state": "ARMED",
                                  "why": "arm requested"}]
    assert rec.faults == [{"cycle": 150, "t_ns": 150_000_000, "reason": "STALE_FEEDBACK",
                           "message": 'joint "r_knee" feedback stale'}]
    assert rec.statuses[0]["legs"]["right"]["counters"]["state_frames"] == 300
    assert rec.epoch_ns == 1_765_000_000_000_000_000
    assert rec.scenario is not None and rec.problems == []


def test_events_read_back_as_the_worker_wrote_them(
        robot: tuple[RobotConfig, Scenario], tmp_path: Path) -> None:
    cfg, sc = robot
    path = tmp_path / "events.mcap"
    w = McapRunWriter(path, run_meta(cfg, sc, lockstep=True))
    body = {"state": "RUNNING", "ring_dropped": 2, "events_dropped": 1,
            "legs": {"right": {"counters": {"state_frames": 7, "tx_failed": 1}},
                     "left": {"counters": {"missed_replies": 3}}},
            "late_cycles_by_cause": {"scheduler": 4, "unknown": 0}}
    w.write_state_change(0, 0, "ARMED", "arm requested: \u00e9t\u00e9")
    w.write_status(100, 100_000_000, body)
    w.write_fault(150, 150_000_000, "BOARD_FAULT", "")
    w.close()
    rec = read_run(path)
    assert rec.state_changes == [{"cycle": 0, "t_ns": 0, "state": "ARMED",
                                  "why": "arm requested: \u00e9t\u00e9"}]
    assert rec.faults == [{"cycle": 150, "t_ns": 150_000_000, "reason": "BOARD_FAULT",
                           "message": ""}]
    (status,) = rec.statuses
    assert status["late_cycles_by_cause"] == {"scheduler": 4, "unknown": 0}
    assert status["legs"]["right"]["counters"]["tx_failed"] == 1
    assert status["legs"]["left"]["counters"]["missed_replies"] == 3
    assert status["legs"]["left"]["counters"]["state_frames"] == 0
    assert (status["state"], status["ring_dropped"], status["events_dropped"]) == (
        "RUNNING", 2, 1)


def test_a_state_the_daemon_has_not_is_refused_by_name(
        robot: tuple[RobotConfig, Scenario], tmp_path: Path) -> None:
    cfg, sc = robot
    w = McapRunWriter(tmp_path / "bad.mcap", run_meta(cfg, sc, lockstep=True))
    with pytest.raises(ValueError, match="daemon state 'PAUSED' is none of DISARMED, ARMED"):
        w.write_state_change(0, 0, "PAUSED", "")
    w.close()


def test_a_recorded_scenario_is_checked_like_a_file(
        robot: tuple[RobotConfig, Scenario], tmp_path: Path) -> None:
    cfg, sc = robot
    meta = run_meta(cfg, sc, lockstep=True)
    meta["scenario"]["faults"] = [{"kind": "drop_state", "t_start_s": 1.0, "fraction": 1.5}]
    path = tmp_path / "bad.mcap"
    McapRunWriter(path, meta).close()
    rec = read_run(path)
    assert rec.scenario is None
    assert rec.problems == [f"the recorded scenario cannot be rebuilt: {path} (recorded"
                            " scenario): faults[0].fraction = 1.5: out of range (0, 1]"]


def _synthetic(path: Path, cycles: int, robot: tuple[RobotConfig, Scenario], *,
               flush_every: int = 100, finish: bool = True) -> None:
    cfg, sc = robot
    w = McapRunWriter(path, run_meta(cfg, sc, lockstep=True))
    recs = np.zeros(cycles, dtype=cycle_dtype(6, 2))
    recs["cycle"] = np.arange(cycles)
    recs["t_ns"] = recs["cycle"] * 1_000_000
    recs["state"] = int(DaemonState.RUNNING)
    recs["q"] = np.linspace(0, 1, cycles)[:, None]
    for start in range(0, cycles, flush_every):
        w.write_cycles(recs[start:start + flush_every])
        w.flush()
    if finish:
        w.close()
    else:
        w.abandon()


@pytest.mark.parametrize("keep", [0.3, 0.6, -10], ids=["30pc", "60pc", "summary-cut"])
def test_a_truncated_file_reads_up_to_the_damage(
        robot: tuple[RobotConfig, Scenario], tmp_path: Path, keep: float) -> None:
    path = tmp_path / "full.mcap"
    _synthetic(path, 1000, robot)
    data = path.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: int(len(data) * keep)] if keep > 0 else data[: int(keep)])
    rec = read_run(cut)
    assert not rec.complete and "truncated" in rec.lost
    n = rec.recorder.n
    assert n % 100 == 0  # whole flushed chunks, nothing half
    assert (0 < n < 1000) if keep > 0 else n == 1000
    assert rec.cycles.tolist() == list(range(n))


def test_a_file_never_finished_is_readable(robot: tuple[RobotConfig, Scenario],
                                            tmp_path: Path) -> None:
    path = tmp_path / "open.mcap"
    _synthetic(path, 500, robot, finish=False)
    rec = read_run(path)
    assert rec.recorder.n == 500 and not rec.complete and rec.lost


def test_non_finite_values_are_recorded_as_they_are_or_counted(
        robot: tuple[RobotConfig, Scenario], tmp_path: Path) -> None:
    cfg, sc = robot
    path = tmp_path / "nan.mcap"
    w = McapRunWriter(path, run_meta(cfg, sc, lockstep=True))
    recs = np.zeros(3, dtype=cycle_dtype(6, 2))
    recs["cycle"] = [0, 1, 2]
    recs["q_d"][0, 5] = math.nan
    recs["gains"][2, 1, 2] = math.inf
    # what no STATE or TORQUE frame can carry (the daemon faults before it frames such a
    # torque), nor the error in urad of a NaN q_d: written as the nearest limit, and the
    # file says how many
    recs["tau"][1, 0] = math.nan
    recs["tau"][2, 1] = 1e6
    recs["dq"][2, 3] = -math.inf
    # a wake-up 40 minutes late (a stopped process) is beyond int32's us
    recs["lateness_ns"][1] = 2400 * 10**9
    recs["compute_ns"][1] = 2_147_483_647_499  # the last ns that rounds into range
    w.write_cycles(recs)
    w.close()
    rec = read_run(path)
    assert math.isnan(rec.recorder.q_d[0, 5]) and rec.recorder.q_d[1, 5] == 0.0
    assert rec.recorder.gains[2, 1, 2] == math.inf
    assert rec.recorder.tau[1, 0] == 0.0 and rec.recorder.tau[2, 1] == 32767 * 0.005
    assert rec.recorder.lateness_ns[1] == rec.recorder.compute_ns[1] == (2**31 - 1) * 1000
    assert rec.end is not None and rec.end["values_unrepresentable"] == 5
    assert rec.problems == ["5 joint or timing values were not finite or beyond the range of"
                            " their recorded type and were recorded as the nearest limit"]


def test_not_a_recording_is_an_error(tmp_path: Path) -> None:
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"hello, not mcap" * 10)
    with pytest.raises(RecordingError, match="not a tdarc-hil recording"):
        read_run(junk)
    with pytest.raises(RecordingError, match="no such recording file"):
        read_run(tmp_path / "missing.mcap")


def test_the_foxglove_layout_plots_recorded_fields(
        recorded: tuple[InProcessRun, Path]) -> None:
    _, path = recorded
    layout = json.loads(config_path("foxglove/tdarc.json").read_text())
    first: dict[str, Any] = {}
    for topic, _, _, msg in _decoded(path):
        first.setdefault(topic, msg)
    paths = [p["value"] for panel in layout["configById"].values()
             for p in panel.get("paths", [])]
    paths += [panel["topicPath"] for panel in layout["configById"].values()
              if "topicPath" in panel]
    assert len(paths) > 20
    for p in paths:
        topic, _, field_path = p.partition(".")
        assert topic in first or topic in ("/tdarc/ccub/faults",), p  # no fault in this run
        node: Any = first.get(topic, {})
        # Lichtblick's message-path grammar takes one modifier, ".@name", at the end and no
        # arguments (".@div(200)" is Foxglove's alone): the layout uses none, so that both
        # apps open it; the panels' titles name the protocol's units
        assert "@" not in p, p
        for part in (x for x in field_path.split(".") if x and not x.startswith("@")):
            if isinstance(node, dict):
                assert part in node, p
                node = node[part]
            else:
                assert part in node.__slots__, p
                node = getattr(node, part)
        if field_path:
            assert isinstance(node, float | int | str), p


def _messages(path: Path) -> list[tuple[str, int, bytes]]:
    """(topic, log time since the run's time base, payload) of every message."""
    epoch = read_run(path).epoch_ns or 0
    with path.open("rb") as f:
        return [(channel.topic, message.log_time - epoch, message.data)
                for _, channel, message in make_reader(f).iter_messages()]


def test_the_in_process_and_the_virtual_bus_record_the_same_run(
        robot: tuple[RobotConfig, Scenario], tmp_path: Path) -> None:
    cfg, sc = robot
    recorded: dict[str, list[tuple[str, int, bytes]]] = {}
    transports: tuple[Literal["inprocess", "virtual"], ...] = ("inprocess", "virtual")
    for bus in transports:
        path = tmp_path / f"{bus}.mcap"
        run_in_process(cfg, sc, 1.0, bus=bus,
                       telemetry=TelemetryOptions(publish=False, record_path=path))
        recorded[bus] = _messages(path)
    assert len(recorded["inprocess"]) > 1000
    # message for message, byte for byte (only the run's metadata, its start time and
    # channel names, differ); per channel, since the worker interleaves the channels of one
    # cycle as its two rings (cycles, events) happen to be read, which a loaded machine changes
    assert sorted(recorded["inprocess"]) == sorted(recorded["virtual"])



def test_the_recorded_torque_is_the_torque_frames_own_rounding() -> None:
    # ties included (x.5 LSB: half to even in both), and the ends of the frame's range
    lsb = 0.005
    taus = [k * lsb / 2 for k in range(-41, 42)] + [163.835, -163.84, 12.3456789, -0.0024999]
    taus += np.random.default_rng(7).uniform(-160, 160, 300).tolist()
    taus = taus[: len(taus) // 3 * 3]
    recs = np.zeros(len(taus) // 3, dtype=cycle_dtype(3, 1))
    recs["tau"] = np.reshape(taus, (-1, 3))
    mtype = schemas.cycle_type([("right", ["a", "b", "c"])])
    payloads, bad = schemas.encode_cycle(mtype, recs, [[0, 1, 2]])
    assert bad == 0
    framed = np.array([_framed(row) for row in recs["tau"].tolist()])
    np.testing.assert_array_equal(payloads["right"]["joints"]["tau_5mnm"] * lsb, framed)


def test_a_real_time_recording_compresses_harder_and_reads_back_the_same(
        robot: tuple[RobotConfig, Scenario], tmp_path: Path) -> None:
    cfg, sc = robot
    n = 3000
    rng = np.random.default_rng(7)
    recs = np.zeros(n, dtype=cycle_dtype(6, 2))
    recs["cycle"] = np.arange(n)
    recs["t_ns"] = recs["cycle"] * 1_000_000 + rng.integers(0, 50_000, n)
    recs["state"] = int(DaemonState.RUNNING)
    t = np.arange(n)[:, None] * 1e-3
    recs["q_d"] = 0.3 * np.sin(2 * np.pi * 0.5 * t + np.arange(6))
    recs["q"] = recs["q_d"] + rng.normal(0, 1e-4, (n, 6))
    recs["tau"] = np.round(rng.normal(0, 2, (n, 6)), 2)
    recs["lateness_ns"] = rng.integers(0, 80_000, n)
    files = {}
    for lockstep in (True, False):
        path = tmp_path / f"lockstep-{lockstep}.mcap"
        w = McapRunWriter(path, run_meta(cfg, sc, lockstep=lockstep))
        w.write_cycles(recs)
        w.close()
        files[lockstep] = path
    assert files[False].stat().st_size < files[True].stat().st_size
    a, b = read_run(files[True]).recorder, read_run(files[False]).recorder
    assert a.n == b.n == n
    for name in ("q", "q_d", "tau", "lateness_ns", "t_s", "gains"):
        assert np.array_equal(getattr(a, name)[:n], getattr(b, name)[:n]), name
    # mcap's own reader (what Foxglove's readers follow) decompresses it as well
    with files[False].open("rb") as f:
        assert sum(1 for _ in make_reader(f).iter_messages()) == n
