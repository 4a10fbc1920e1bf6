"""``tdarc-hil monitor``: every board's frames decoded, nothing sent (``--sync``: SYNC only).

The emulator plays the boards in real time on python-can's virtual bus; a spy bus on the same
channels sees every frame anyone sends, so "nothing sent" is checked on the wire.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Iterator

import pytest

from drivers import protocol as p
from drivers.bus import CanBus, RxFrame, open_bus
from sim_joints.emulator import Emulator
from tdarc_hil.base.errors import ListenOnlyError
from tdarc_hil.base.resources import config_path
from tdarc_hil.cli.main import main
from tdarc_hil.model.config import RobotConfig
from tdarc_hil.model.scenario import Scenario
from tdarc_hil.service.monitor import BusMonitor, open_monitor_buses, render
from tests.helpers.robot import scenario, virtual_robot

BOARD_FRAMES = {"STATE", "HEARTBEAT", "EMCY"}


@pytest.fixture
def cfg() -> RobotConfig:
    return virtual_robot("mon")


@pytest.fixture
def boards(cfg: RobotConfig) -> Iterator[list[CanBus]]:
    """The emulated boards (real time) and one spy bus per channel."""
    spies = [open_bus("virtual", leg.channel) for leg in cfg.legs]
    try:
        with Emulator(cfg, scenario("s1-slow"), lockstep=False):
            yield spies
    finally:
        for spy in spies:
            spy.close()


def _not_from_boards(spy: CanBus) -> list[RxFrame]:
    return [f for f in spy.drain(100_000) if p.frame_name(f.can_id) not in BOARD_FRAMES]


def test_listen_only_hears_every_board_and_sends_nothing(
        cfg: RobotConfig, boards: list[CanBus]) -> None:
    buses = open_monitor_buses(cfg)
    try:
        mon = BusMonitor(cfg, buses)
        mon.run(0.8)
        snap = mon.snapshot()
    finally:
        for bus in buses:
            bus.close()
    assert snap["all_heard"]
    for b in snap["boards"]:
        assert b["heartbeats"] >= 3 and b["board_state"] == "DISABLED", b
        assert b["state_frames"] == 0  # no SYNC, so no STATE
    for spy in boards:
        assert _not_from_boards(spy) == []
    assert "try --sync" in render(snap)


def test_sync_sends_sync_frames_only_and_the_boards_answer_with_their_state(
        cfg: RobotConfig, boards: list[CanBus]) -> None:
    buses = open_monitor_buses(cfg)
    try:
        mon = BusMonitor(cfg, buses, sync=True)
        deadline = time.monotonic() + 30.0  # 200 periods, however loaded the machine
        while mon.bus_views[-1].sync_sent < 200 and time.monotonic() < deadline:
            mon.poll(0.001)
        mon.sync = False
        deadline = time.monotonic() + 10.0  # the replies still on their way
        while any(b.state_frames < 200 for b in mon.boards.values()) \
                and time.monotonic() < deadline:
            mon.poll(0.01)
        mon.run(0.1)  # and nothing beyond one reply per SYNC
        snap = mon.snapshot()
    finally:
        for bus in buses:
            bus.close()
    for spy, view in zip(boards, snap["buses"], strict=True):
        sent = _not_from_boards(spy)
        assert {f.can_id for f in sent} == {p.SYNC_ID}
        assert len(sent) == view["sync_sent"] >= 200
    home = Scenario.load(config_path("scenarios/s1-slow.toml")).home_q_rad
    for b, q_home in zip(snap["boards"], home, strict=True):
        assert b["state_frames"] == 200 and b["status"] == "-", b  # one each; disabled, healthy
        assert b["q_rad"] == pytest.approx(q_home, abs=math.radians(1.0)), b
        assert b["limits"] is None


def test_the_monitor_cannot_send_anything_else(cfg: RobotConfig) -> None:
    buses = open_monitor_buses(cfg)
    try:
        for sync in (False, True):
            mon = BusMonitor(cfg, buses, sync=sync)
            for frame in (p.make_torque_frame(0, [0.0, 0.0, 0.0], 1, enable=True),
                          p.make_command_frame(p.Command.ARM, 0)):
                with pytest.raises(ListenOnlyError, match="refused to send frame"):
                    mon.buses[0].send(*frame)
        with pytest.raises(ListenOnlyError, match="listen-only"):
            BusMonitor(cfg, buses).buses[1].send(*p.make_sync_frame(0))
    finally:
        for bus in buses:
            bus.close()


def test_another_master_an_unknown_node_and_a_position_beyond_the_limits_are_shown(
        cfg: RobotConfig) -> None:
    buses = open_monitor_buses(cfg)
    try:
        mon = BusMonitor(cfg, buses)
        knee = cfg.legs[0].joints[1]
        q_bad = knee.q_max_rad + math.radians(5.0)
        for can_id, data in (p.make_sync_frame(7),
                             p.make_torque_frame(0, [1.0, 0, 0], 7, enable=False),
                             p.make_state_frame(knee.node_id, q_bad, 0.0, 7, p.StatusBits(0)),
                             p.make_state_frame(9, 0.0, 0.0, 7, p.StatusBits(0))):
            mon.handle(0, RxFrame(can_id, data, mon.t0_ns))
        mon.handle(1, RxFrame(0x123, b"\x00", mon.t0_ns))
        text = render(mon.snapshot(mon.t0_ns + 2_000_000_000))
    finally:
        for bus in buses:
            bus.close()
    assert "ANOTHER MASTER: 1 SYNC, 1 TORQUE, 0 COMMAND frames; unknown nodes 9 (1)" in text
    assert f"outside [{math.degrees(knee.q_min_rad):.1f}, {math.degrees(knee.q_max_rad):.1f}]" \
        in text
    assert "1 undecodable (last: unknown id 291" in text
    assert text.count("not heard") == 5


def test_the_cli_prints_one_json_view_and_says_which_boards_were_not_heard(
        cfg: RobotConfig, boards: list[CanBus], capsys: pytest.CaptureFixture[str]) -> None:
    chans = ",".join(leg.channel for leg in cfg.legs)
    assert main(["monitor", "--interface", "virtual", "--channel", chans, "--sync", "--once",
                 "--seconds", "0.5", "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["all_heard"] and doc["sync"]
    assert [b["joint"] for b in doc["boards"]] == [j.name for j in cfg.joints]
    assert main(["monitor", "--interface", "virtual", "--channel", "nobody0,nobody1",
                 "--once", "--seconds", "0.2"]) == 1
    err = capsys.readouterr().err
    assert err == ("tdarc-hil monitor: not heard within 0.2 s: r_hip_pitch, r_knee,"
                   " r_ankle_pitch, l_hip_pitch, l_knee, l_ankle_pitch\n")
