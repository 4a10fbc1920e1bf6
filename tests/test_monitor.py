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


# the legs of other drives: decoded by their links


@pytest.mark.parametrize("protocol", ["cia402", "odrive"])
def test_a_leg_of_other_drives_is_decoded_by_its_link(protocol: str) -> None:

    from drivers.cia402 import Cia402Config
    from sim_joints.drive_boards import commission, drives_for
    from tdarc_hil.model.config import BusInterface, load_robot
    from tests.helpers.drivebus import DrivePump

    cfg = load_robot(config_path(f"ccub-{protocol}.toml"))
    cfg = cfg.with_interface(BusInterface.VIRTUAL).with_channels(
        [f"mon-{protocol}-{id(cfg)}-{leg.name}" for leg in cfg.legs])
    spies = [open_bus("virtual", leg.channel) for leg in cfg.legs]
    pumps = []
    try:
        for leg in cfg.legs:
            assert leg.drive is not None
            drives = drives_for(leg.drive, [j.tau_max_nm for j in leg.joints])
            for k, drive in enumerate(drives):
                if isinstance(leg.drive, Cia402Config):
                    commission(drive, leg.drive, cfg.period_s, 0)  # type: ignore[arg-type]
                drive.set_joint_state(0.1 * (k + 1), -0.5)
            pumps.append(DrivePump(leg.channel, drives))
        buses = open_monitor_buses(cfg)
        try:
            mon = BusMonitor(cfg, buses, sync=True)
            mon.run(0.5)
            snap = mon.snapshot()
        finally:
            for bus in buses:
                bus.close()
        sent = [f for spy in spies for f in spy.drain(100_000)
                if f.can_id in (0x080, 0x000) or f.can_id & 0x780 in (0x200, 0x600)]
    finally:
        for pump in pumps:
            pump.close()
        for spy in spies:
            spy.close()
    assert snap["all_heard"], render(snap)
    # a CiA 402 drive's statusword TPDO goes out on change only (none since its start): its
    # NMT state from the heartbeat; an ODrive axis's state from its heartbeat
    state = "OPERATIONAL" if protocol == "cia402" else "IDLE"
    for b in snap["boards"]:
        k = [j.name for j in cfg.joints].index(b["joint"]) % 3
        # joint side, through the gear ratio and the drive's units (8192 increments and rpm,
        # float32 turns)
        assert math.isclose(b["q_rad"], 0.1 * (k + 1), abs_tol=2e-5), b
        assert math.isclose(b["dq_rad_s"], -0.5, abs_tol=0.002), b
        assert b["board_state"] == state and b["heartbeats"] >= 1 and b["state_frames"] > 10, b
    assert "not heard" not in render(snap)
    # what the monitor sent: a CiA 402 bus's SYNC (no data) and nothing else; an ODrive bus
    # nothing at all (its axes send their estimates on their own timers)
    if protocol == "cia402":
        assert sent and {(f.can_id, bytes(f.data)) for f in sent} == {(0x080, b"")}
    else:
        assert sent == []
