"""The drive seam: the project's own protocol behind it against the emulator's joint boards,
and what every protocol's link must do alike (zero torque unless armed, faults handed out
once, the units at the seam)."""

from __future__ import annotations

import struct
from collections.abc import Callable
from typing import Any

import pytest

from drivers import cia402, odrive
from drivers import protocol as p
from drivers.drive import DriveLink, GearedAxis, LinkState, stale_joints
from drivers.links import make_link
from drivers.tdarc_link import TdarcLink
from sim_joints.boards import JointBoard
from sim_joints.drive_boards import deliver, drives_for
from tdarc_hil.base.errors import ConfigError, DecodeError
from tdarc_hil.base.inputs import Table

MS = 1_000_000


def state_of(link: DriveLink) -> LinkState:
    """The link's state now (a call, so that a type checker does not carry an earlier
    assertion's narrowing past the steps that change it)."""
    return link.state


class Bench:
    """Three joint boards of the emulator and a TdarcLink, frames handed across directly
    (the protocol's own codec on both sides); one ``step`` is one cycle."""

    def __init__(self) -> None:
        self.link = TdarcLink((1, 2, 3), leg="right")
        self.boards = [JointBoard(n, 0, i, 50.0, 0.01, 0.1, 0.5, 1 << 19)
                       for i, n in enumerate((1, 2, 3))]
        self.now_ns = 0
        self.counter = 0
        self.to_master: list[p.Frame] = []

    def _to_boards(self, frames: list[p.Frame]) -> None:
        for can_id, data in frames:
            frame = p.decode(can_id, data)
            for board in self.boards:
                self.to_master += board.receive(frame, self.now_ns)

    def step(self, tau: tuple[float, float, float] = (0.0, 0.0, 0.0), *,
             master: bool = True) -> None:
        link, now = self.link, self.now_ns
        for board in self.boards:
            self.to_master += board.tick(now)
        if master:
            for can_id, data in self.to_master:
                link.receive(can_id, data, now)
            self.to_master = []
            self._to_boards(link.poll(now) + link.begin_cycle(self.counter, now))
            for can_id, data in self.to_master:
                link.receive(can_id, data, now)
            self.to_master = []
            assert link.complete(self.counter)
            self._to_boards(link.command(self.counter, tau, now))
        self.counter = (self.counter + 1) & p.COUNTER_MASK
        self.now_ns += MS


def test_tdarc_link_arms_commands_and_disarms_the_joint_boards() -> None:
    bench = Bench()
    bench._to_boards(bench.link.arm(0))
    bench.step()
    bench.step((1.0, -2.0, 3.0))
    assert bench.link.state is LinkState.ARMED
    assert [b.applied_torque() for b in bench.boards] == [1.0, -2.0, 3.0]
    for board, q in zip(bench.boards, (0.1, 0.2, 0.3), strict=True):
        board.set_joint_state(q, -q)
    bench.step((1.0, -2.0, 3.0))
    samples = bench.link.samples()
    assert [s.q_rad for s in samples if s] == pytest.approx([0.1, 0.2, 0.3], abs=2e-5)
    assert [s.counter for s in samples if s] == [bench.counter - 1] * 3
    bench._to_boards(bench.link.disarm(bench.now_ns))
    assert [b.applied_torque() for b in bench.boards] == [0.0, 0.0, 0.0]  # at once
    bench.step((1.0, -2.0, 3.0))
    bench.step((1.0, -2.0, 3.0))  # the STATEs of the last cycle say so
    assert state_of(bench.link) is LinkState.DISARMED
    assert [b.applied_torque() for b in bench.boards] == [0.0, 0.0, 0.0]


def test_tdarc_link_reports_the_board_watchdog_and_clears_it() -> None:
    bench = Bench()
    bench._to_boards(bench.link.arm(0))
    for _ in range(3):
        bench.step((1.0, 1.0, 1.0))
    for _ in range(15):
        bench.step(master=False)  # no TORQUE for 15 ms > the boards' 10 ms
    bench.step()
    faults = bench.link.take_faults()
    assert bench.link.state is LinkState.FAULT
    assert faults[0].message == "right joint 0 (board 1): EMCY WATCHDOG_TIMEOUT" \
                                " (WATCHDOG_TIMEOUT, detail 0)"
    assert bench.link.take_faults() == []  # handed out once
    bench._to_boards(bench.link.clear(bench.now_ns))
    bench.step()
    bench.step()
    assert state_of(bench.link) is LinkState.DISARMED


def test_tdarc_link_rejects_a_malformed_state_frame() -> None:
    link = TdarcLink((1, 2, 3))
    with pytest.raises(DecodeError, match="STATE frame 0x181 has 7 data bytes, expected 8"):
        link.receive(0x181, bytes(7), 0)
    with pytest.raises(ConfigError, match="2 node ids, the protocol's TORQUE frame carries 3"):
        TdarcLink((1, 2))


# --------------------------------------------------------------------------------------
# every protocol alike
# --------------------------------------------------------------------------------------


def _tdarc() -> DriveLink:
    return TdarcLink((1, 2, 3))


def _cia402() -> DriveLink:
    return cia402.Cia402Link(cia402.Cia402Config(
        node_ids=(1, 2, 3), axes=(GearedAxis(100.0),) * 3, rated_torque_nm=(0.5,) * 3,
        encoder_counts_per_rev=(4096,) * 3))


def _odrive() -> DriveLink:
    return odrive.OdriveLink(odrive.OdriveConfig(node_ids=(0, 1, 2),
                                                 axes=(GearedAxis(100.0),) * 3))


def _torques(link: DriveLink, frames: list[p.Frame]) -> list[float]:
    """The torque values the frames carry, raw, whatever the protocol."""
    if isinstance(link, TdarcLink):
        return [t for can_id, data in frames for t in p.parse_torque(can_id, data).tau_nm]
    if isinstance(link, cia402.Cia402Link):
        return [struct.unpack("<h", data)[0] for _, data in frames]
    return [struct.unpack_from("<f", data)[0] for _, data in frames]


LINKS: list[Callable[[], DriveLink]] = [_tdarc, _cia402, _odrive]


@pytest.mark.parametrize("make", LINKS, ids=["tdarc", "cia402", "odrive"])
def test_torque_is_zero_unless_armed(make: Callable[[], DriveLink]) -> None:
    link = make()
    for state in (LinkState.DISARMED, LinkState.ARMING, LinkState.DISARMING, LinkState.FAULT,
                  LinkState.CLEARING):
        link.state = state
        assert _torques(link, link.command(0, (5.0, -5.0, 5.0), 0)) == [0.0, 0.0, 0.0], state
    link.state = LinkState.ARMED
    assert all(_torques(link, link.command(0, (5.0, -5.0, 5.0), 0)))


@pytest.mark.parametrize("make", LINKS, ids=["tdarc", "cia402", "odrive"])
def test_a_link_ignores_frames_of_other_ids(make: Callable[[], DriveLink]) -> None:
    link = make()
    ours = set(link.receive_ids())
    for can_id in range(0x800):
        if can_id not in ours:
            link.receive(can_id, bytes(3), 0)  # never a DecodeError: not ours
    assert link.samples() == [None, None, None]
    assert stale_joints(link, 0, 0, MS) == [0, 1, 2]


@pytest.mark.parametrize("make", LINKS, ids=["tdarc", "cia402", "odrive"])
def test_arm_is_refused_outside_disarmed(make: Callable[[], DriveLink]) -> None:
    link: Any = make()
    link.state = LinkState.FAULT
    assert link.arm(0) == []
    assert link.state is LinkState.FAULT


# --------------------------------------------------------------------------------------
# from the config tables to armed drives, the same cycle for every protocol
# --------------------------------------------------------------------------------------

TABLES: dict[str, dict[str, Any]] = {
    "cia402": {"node_ids": [1, 2, 3], "gear_ratio": [100, 100, 50],
               "rated_torque_nm": [0.5, 0.5, 0.5], "encoder_counts_per_rev": [4096] * 3,
               "heartbeat_ms": 10},
    "odrive": {"node_ids": [0, 1, 2], "gear_ratio": [100, 100, 50], "heartbeat_rate_ms": 10},
}


def _startup(protocol: str) -> list[p.Frame]:
    """What the set-up leaves behind (configure() for CiA 402; nothing for ODrive)."""
    if protocol != "cia402":
        return []
    out = [cia402.make_nmt(cia402.NmtCommand.START)]
    for node in (1, 2, 3):
        out.append(cia402.make_sdo_download(node, cia402.PRODUCER_HEARTBEAT, 0, 10, 2))
        out.append(cia402.make_sdo_download(node, cia402.MODES_OF_OPERATION, 0, 10, 1))
    return out


@pytest.mark.parametrize("protocol", ["cia402", "odrive"])
def test_config_to_armed_drives_through_one_cycle(protocol: str) -> None:
    table = Table(dict(TABLES[protocol]), "robot.toml", f"legs[0].{protocol}")
    link = make_link(protocol, table, node_ids=(1, 2, 3), leg="right", period_s=0.001)
    cfg = cia402.load_config(Table(dict(TABLES[protocol]), "t", "t"), 3) \
        if protocol == "cia402" else odrive.load_config(Table(dict(TABLES[protocol]), "t",
                                                               "t"), 3, 0.001)
    drives = drives_for(cfg, (50.0, 50.0, 25.0))
    to_master: list[p.Frame] = []
    errors = 0

    def to_drives(frames: list[p.Frame], now: int) -> None:
        nonlocal errors
        for can_id, data in frames:
            replies, bad = deliver(drives, can_id, data, now)
            to_master.extend(replies)
            errors += bad

    for d in drives:
        to_master.extend(d.tick(0))
    to_drives(_startup(protocol), 0)
    for can_id, data in to_master:  # the boot-up and the set-up's replies
        link.receive(can_id, data, 0)
    to_master.clear()
    to_drives(link.arm(0), 0)
    tau = (5.0, -5.0, 2.5)
    for cycle in range(40):
        now = cycle * MS
        for d in drives:
            to_master.extend(d.tick(now))
        for can_id, data in to_master:
            link.receive(can_id, data, now)
        to_master.clear()
        to_drives(link.poll(now) + link.begin_cycle(cycle, now), now)
        for can_id, data in to_master:
            link.receive(can_id, data, now)
        to_master.clear()
        to_drives(link.command(cycle, tau, now), now)
    assert link.state is LinkState.ARMED, link.take_faults()
    assert errors == 0
    assert [d.applied_torque() for d in drives] == pytest.approx(tau, rel=1e-6)
    to_drives(link.disarm(40 * MS), 40 * MS)
    assert [d.applied_torque() for d in drives] == [0.0, 0.0, 0.0]


def test_make_link_refuses_an_unknown_protocol_and_a_missing_table() -> None:
    with pytest.raises(ConfigError, match=r"right: protocol = 'canopen': must be one of tdarc,"
                                          r" cia402, odrive"):
        make_link("canopen", None, node_ids=(1, 2, 3), leg="right", period_s=0.001)
    with pytest.raises(ConfigError, match=r"right: protocol = 'odrive' needs its \[odrive\]"):
        make_link("odrive", None, node_ids=(1, 2, 3), leg="right", period_s=0.001)
