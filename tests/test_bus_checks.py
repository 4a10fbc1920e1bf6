"""The CAN bus as an input: implausible values, a second board on one id, another master, a
board disabled under a running daemon, and a flood, on the in-process bus.

Scripted boards for the exact faults and messages (each frame through the hot path's common
case or the daemon's general path, both checked); the joint emulator in lock-step for what the
true joints do meanwhile (their worst excursion beyond a limit: none).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterator

import numpy as np
import pytest

from drivers import protocol as p
from drivers.bus import CanBus, CanFilter, InProcessNetwork, daemon_filters, open_bus
from tdarc_hil.loop.daemon import DaemonState, FaultReason
from tdarc_hil.model.config import FaultTorque
from tests.helpers.peers import Rig, rig
from tests.helpers.robot import emulated_robot, virtual_robot

ENABLED = p.StatusBits.ENABLED


@pytest.fixture
def r() -> Iterator[Rig]:
    yield from rig()


def running(rg: Rig) -> Rig:
    """The rig RUNNING, every joint at 0 rad, for a few cycles (the hot path's common case)."""
    rg.run_to_running()
    for _ in range(3):
        rg.cycle()
    assert rg.daemon.state is DaemonState.RUNNING
    return rg


def knee_torques(frames: list[list[p.DecodedFrame]]) -> list[float]:
    return [f.tau_nm[1] for f in frames[0] if isinstance(f, p.TorqueFrame)]


def fault_of(rg: Rig) -> tuple[FaultReason, str, int]:
    f = rg.daemon.fault
    assert f is not None, rg.daemon.state
    return f.reason, f.message, f.cycle


# -- plausibility -------------------------------------------------------------------------------

ROGUE_STATES = [
    # (the knee's frame: position, velocity), the fault's message after the joint's name
    ((-8.388608, 0.0), "position -8.388608 rad outside [-2, 0.05] rad by more than its margin"
                       " 0.1 rad"),
    ((8.388607, 0.0), "position 8.388607 rad outside [-2, 0.05] rad by more than its margin"
                      " 0.1 rad"),
    ((1.05, 0.0), "position 1.050000 rad outside [-2, 0.05] rad by more than its margin 0.1 rad"),
    ((-0.1, 15.002), "velocity 15.002 rad/s beyond +-10 rad/s by more than its margin 5 rad/s"),
    ((-0.06, 0.0), "position -0.060000 rad, -0.060000 rad from its last sample 1.0 ms before:"
                   " more than the 0.050000 rad its speed limit allows (15 rad/s x (1.0 + 1)"
                   " ms + 0.02 rad)"),
]
ROGUE_IDS = ["int24-min", "int24-max", "knee-1.05", "velocity", "jump"]


@pytest.mark.parametrize("ahead", [True, False], ids=["ahead-of-the-board", "instead"])
@pytest.mark.parametrize(("values", "text"), ROGUE_STATES, ids=ROGUE_IDS)
def test_an_implausible_state_frame_faults_in_its_cycle_and_never_reaches_the_law(
    r: Rig, values: tuple[float, float], text: str, ahead: bool
) -> None:
    running(r)
    cycle = r.daemon.cycle
    q, dq = values
    r.boards.send(0, p.make_state_frame(2, q, dq, cycle, ENABLED))
    frames = r.cycle(skip=[] if ahead else ["r_knee"])
    reason, message, at = fault_of(r)
    assert (reason, at) == (FaultReason.IMPLAUSIBLE_FEEDBACK, cycle)
    assert message == f"joint 'r_knee' (board 2 on {r.cfg.legs[0].channel}): received {text}"
    leg = r.daemon.legs[0]
    assert leg.q[1] != q  # never taken; the real board's reply after it: taken or a duplicate
    # the safe state in the same cycle: damping from fresh joints only, at rest here
    assert knee_torques(frames) == [0.0]


def test_an_implausible_first_frame_faults_while_disarmed_and_arming_is_refused(r: Rig) -> None:
    r.cycle(skip=["r_knee"])
    r.boards.send(0, p.make_state_frame(2, 1.05, 0.0, r.daemon.cycle, 0))
    r.cycle(skip=["r_knee"])
    reason, message, _ = fault_of(r)
    assert reason is FaultReason.IMPLAUSIBLE_FEEDBACK and "position 1.050000 rad" in message
    assert not r.daemon.legs[0].heard[1]
    assert not r.daemon.request("arm")["ok"]


def test_a_joint_moving_at_its_limit_is_plausible(r: Rig) -> None:
    running(r)
    # 10 rad/s for 1 ms each cycle, with its velocity: what the limit explains
    for k in range(1, 6):
        r.cycle(q_rad=-0.01 * k, dq_rad_s=-10.0)
    assert r.daemon.state is DaemonState.RUNNING, r.daemon.fault


def test_late_frames_are_checked_for_range_too(r: Rig) -> None:
    running(r)
    r.boards.send(0, p.make_state_frame(2, -8.388608, 0.0, (r.daemon.cycle - 3) & 0xFFFF,
                                        ENABLED))
    r.cycle()
    assert fault_of(r)[0] is FaultReason.IMPLAUSIBLE_FEEDBACK


# -- one board per id ---------------------------------------------------------------------------


def test_a_second_board_answering_as_one_node_with_other_values_is_a_duplicate_node(
    r: Rig,
) -> None:
    running(r)
    cycle = r.daemon.cycle
    r.boards.reply(cycle)  # the real boards first (the hot path takes them)
    r.boards.send(0, p.make_state_frame(2, 0.0005, 0.0, cycle, ENABLED))  # a second knee
    r.daemon.step()
    reason, message, at = fault_of(r)
    assert (reason, at) == (FaultReason.DUPLICATE_NODE, cycle)
    assert message == (f"joint 'r_knee': two boards answer as node 2 on"
                       f" {r.cfg.legs[0].channel}: SYNC {cycle} answered with 0.000000 rad,"
                       " 0.000 rad/s and 0.000500 rad, 0.000 rad/s")


def test_a_second_board_from_the_start_is_a_duplicate_node_before_arming(r: Rig) -> None:
    r.boards.send(0, p.make_state_frame(2, 0.1, 0.0, 0, 0))  # first contact: taken
    r.cycle()  # the real knee at 0 rad
    assert fault_of(r)[0] is FaultReason.DUPLICATE_NODE
    assert not r.daemon.request("arm")["ok"]


def test_the_same_frame_twice_is_only_counted(r: Rig) -> None:
    running(r)
    r.boards.send(0, p.make_state_frame(2, 0.0, 0.0, r.daemon.cycle, ENABLED))
    r.cycle()
    assert r.daemon.state is DaemonState.RUNNING
    assert r.daemon.legs[0].counters.duplicate_frames == 1


# -- one master ---------------------------------------------------------------------------------

FOREIGN = [
    (p.make_sync_frame(77), "a SYNC 77 frame (id 0x080)"),
    (p.make_command_frame(p.Command.DISARM, 0), "a COMMAND DISARM (node all) frame (id 0x000)"),
    (p.make_command_frame(p.Command.ARM, 2), "a COMMAND ARM (node 2) frame (id 0x000)"),
    (p.make_torque_frame(0, (0.0, 5.0, 0.0), 3, enable=True),
     "a TORQUE enabled for slot 0 (0, 5, 0 N m) frame (id 0x200)"),
]


@pytest.mark.parametrize("when", ["running", "disarmed"])
@pytest.mark.parametrize(("frame", "text"), FOREIGN, ids=["sync", "disarm", "arm", "torque"])
def test_a_frame_only_a_master_sends_is_another_master(
    r: Rig, frame: tuple[int, bytes], text: str, when: str
) -> None:
    if when == "running":
        running(r)
    else:
        r.cycle()
    r.boards.drain()
    cycle = r.daemon.cycle
    r.boards.send(0, frame)
    sent = r.cycle()
    reason, message, at = fault_of(r)
    assert (reason, at) == (FaultReason.ANOTHER_MASTER, cycle)
    assert message == (f"leg 'right': {text} on {r.cfg.legs[0].channel} that this daemon did"
                       " not send: another master on the bus")
    commands = [f.command for leg in sent for f in leg if isinstance(f, p.CommandFrame)]
    # boards that should be disabled are disarmed again on both buses, whatever enabled them
    assert commands == ([] if when == "running" else [p.Command.DISARM] * 2)


@pytest.mark.parametrize("mode", [FaultTorque.ZERO, FaultTorque.DAMPING], ids=lambda m: m.value)
def test_another_masters_arm_while_faulted_is_disarmed_again_with_zero_torque(
    mode: FaultTorque,
) -> None:
    cfg = virtual_robot()
    cfg = dataclasses.replace(cfg, safety=dataclasses.replace(cfg.safety, fault_torque=mode))
    for rg in rig(cfg):
        running(rg)
        rg.daemon.raise_fault(FaultReason.BUS_ERROR, "scripted")
        rg.boards.drain()
        rg.boards.send(0, p.make_command_frame(p.Command.ARM, 0))
        sent = rg.cycle()
        commands = [f.command for leg in sent for f in leg if isinstance(f, p.CommandFrame)]
        # zero torque: the boards must stay disabled; damping: they are meant to be enabled
        assert commands == ([p.Command.DISARM] * 2 if mode is FaultTorque.ZERO else [])
        assert [f.reason for f in rg.daemon.faults] == [FaultReason.BUS_ERROR]  # latched
        assert rg.daemon.legs[0].counters.unexpected_frames == 1


def test_a_board_disabled_under_a_running_daemon_is_a_fault(r: Rig) -> None:
    running(r)
    cycle = r.daemon.cycle
    r.cycle(status=p.StatusBits(0))
    reason, message, at = fault_of(r)
    assert (reason, at) == (FaultReason.BOARD_DISABLED, cycle)
    assert message == (f"board of joint 'r_hip_pitch' (node 1 on {r.cfg.legs[0].channel})"
                       " reports itself disabled (status 0x00) while the daemon is RUNNING:"
                       " disarmed by another master, or reset?")


# -- a flood ------------------------------------------------------------------------------------


@pytest.mark.parametrize("flood", [True, False], ids=["flooded", "silent"])
def test_stale_feedback_names_a_flood_as_a_flood(r: Rig, flood: bool) -> None:
    running(r)
    rogue = open_bus("virtual", r.cfg.legs[0].channel)
    try:
        for _ in range(r.cfg.safety.stale_periods + 1):
            for _ in range(40 if flood else 0):  # ids no board uses: the filters drop them
                rogue.send(0x7A0, bytes(8))
            r.cycle(skip=["r_knee"])
    finally:
        rogue.close()
    reason, message, _ = fault_of(r)
    assert reason is FaultReason.STALE_FEEDBACK
    channel = r.cfg.legs[0].channel
    if flood:
        assert message.endswith(
            # since the mark at cycle 0: 2 sent, 2 or 3 replies a cycle, 160 of the flood
            f"ms (bus {channel} flooded: 196 frames on it in the last 8 cycles, 24 a cycle"
            " where its own traffic is 5.0; 0 frames received that were not replies; board 2"
            " may be answering unheard)"), message
    else:
        assert message.endswith(f"ms (board 2 on {channel} silent?)"), message


@pytest.mark.parametrize("kind", ["inprocess", "virtual"])
def test_link_frames_counts_every_frame_on_the_channel_whatever_the_filters_take(
    kind: str,
) -> None:
    channel = virtual_robot().legs[0].channel
    net = InProcessNetwork()
    def bus(filters: list[CanFilter] | None = None) -> CanBus:
        return (net.open(channel, filters=filters) if kind == "inprocess"
                else open_bus("virtual", channel, filters=filters))
    with bus(daemon_filters([1, 2, 3])) as daemon, bus() as other:
        daemon.send(*p.make_sync_frame(0))
        for node in (1, 2, 9):  # node 9 is no board of this leg: filtered out
            other.send(*p.make_state_frame(node, 0.0, 0.0, 0, 0))
        other.send(0x7A0, bytes(8))
        assert len(daemon.drain()) == 2
        assert daemon.link_frames() == 5


# -- what the true joints do ---------------------------------------------------------------------


def _excursion(q: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> float:
    return float(np.max(np.maximum(q - hi, lo - q).clip(min=0.0)))


@pytest.mark.parametrize(
    ("case", "reason"),
    [("int24-min", FaultReason.IMPLAUSIBLE_FEEDBACK),
     ("int24-max", FaultReason.IMPLAUSIBLE_FEEDBACK),
     ("knee-1.05", FaultReason.IMPLAUSIBLE_FEEDBACK),
     ("dup+0.3", FaultReason.IMPLAUSIBLE_FEEDBACK)],  # ahead of the real board: a jump first
)
def test_rogue_frames_against_the_emulator_fault_at_once_and_no_joint_leaves_its_range(
    case: str, reason: FaultReason
) -> None:
    cfg = virtual_robot()
    lo = np.array([j.q_min_rad for j in cfg.joints])
    hi = np.array([j.q_max_rad for j in cfg.joints])
    knee = cfg.joint_names.index("r_knee")
    with emulated_robot(cfg) as rob:
        rogue = open_bus("virtual", cfg.legs[0].channel)
        try:
            rob.run_to_running()
            rob.run(200)
            first = rob.daemon.cycle
            worst = 0.0
            for n in range(600):
                counter = rob.daemon.cycle & p.COUNTER_MASK
                q = {"int24-min": -8.388608, "int24-max": 8.388607, "knee-1.05": 1.05}.get(
                    case, float(rob.emu.snapshot().q_rad[knee]) + 0.3)
                if n < 50 if case.startswith("int24") else n == 0 or case == "dup+0.3":
                    rogue.send(*p.make_state_frame(2, q, 0.0, counter, ENABLED))
                rob.daemon.step()
                worst = max(worst, _excursion(rob.emu.snapshot().q_rad, lo, hi))
        finally:
            rogue.close()
    f = rob.daemon.faults[0]
    assert (f.reason, f.cycle) == (reason, first)
    assert worst == 0.0
