"""The emulator: the board side as the daemon meets it.

A minimal master in the test plays the daemon's frames (SYNC on both legs' buses, one TORQUE
frame per leg, COMMAND) and reads what the emulator sends back through the daemon's filters.
Lock-step runs on in-process buses (the emulator serves them in the test's thread), real time
on python-can's virtual interface (the emulator in its thread); one test holds both lock-step
transports to the same frames.
"""

from __future__ import annotations

import math
import threading
import time
from collections import Counter
from collections.abc import Iterator, Sequence
from typing import Any

import pytest

from drivers import protocol as p
from drivers.bus import CanBus, InProcessNetwork, daemon_filters, open_bus, wait_any
from sim_joints import testing
from sim_joints.emulator import Emulator
from tdarc_hil.base.errors import BusError, ConfigError, DecodeError, EmulatorError
from tdarc_hil.model.config import RobotConfig
from tdarc_hil.model.scenario import InjectionKind, Mode, Scenario, default_joints
from tests.helpers.robot import scenario, virtual_robot

#: The shipped robot's joints (configs/ccub.toml), the order of every per-joint array.
JOINT_NAMES = default_joints().names

TIMEOUT_S = 5.0
NODES = (1, 2, 3)
THREADS_AT_IMPORT = threading.active_count()


@pytest.fixture
def robot() -> RobotConfig:
    return virtual_robot("emu")  # fresh channels: frames of one test never reach another


@pytest.fixture(scope="module")
def s1() -> Scenario:
    return scenario("s1-slow")


def scenario_with(
    faults: Sequence[dict[str, Any]] = (), phases: Sequence[dict[str, Any]] | None = None
) -> Scenario:
    return Scenario.from_dict(
        {
            "scenario": {"name": "test", "duration_s": 10.0},
            "trajectory": {
                "period_s": 4.0,
                "home_rad": [0.2, -0.4, 0.2],
                "amplitude_rad": [0.3, -0.6, 0.3],
            },
            "phases": list(phases or [{"name": "hung", "t0_s": 0.0, "mode": "hung"}]),
            "faults": list(faults),
        }
    )


Raw = tuple[int, bytes]


class Master:
    """The daemon's side of the two buses, frame by frame (on ``net``, or python-can virtual)."""

    def __init__(self, robot: RobotConfig, emu: Emulator,
                 net: InProcessNetwork | None = None) -> None:
        self.emu = emu
        self.buses: list[CanBus] = [
            open_bus("virtual", ch, filters=daemon_filters(NODES)) if net is None
            else net.open(ch, filters=daemon_filters(NODES))
            for ch in robot.channels
        ]
        self.answered = 0  # SYNCs the emulator answered, summed over buses

    def close(self) -> None:
        for bus in self.buses:
            bus.close()

    def command(self, cmd: p.Command, node_id: int = 0) -> None:
        for bus in self.buses:
            assert bus.send(*p.make_command_frame(cmd, node_id))

    def torque(self, k: int, tau: Sequence[float] = (0.0,) * 6, *, enable: bool = True) -> None:
        for leg, bus in enumerate(self.buses):
            frame = p.make_torque_frame(0, tau[3 * leg : 3 * leg + 3], k, enable=enable)
            assert bus.send(*frame)

    def sync(self, k: int, buses: Sequence[int] = (0, 1)) -> list[list[Raw]]:
        """SYNC ``k`` on ``buses``; in lock-step wait until answered; the frames per bus."""
        for i in buses:
            assert self.buses[i].send(*p.make_sync_frame(k & p.COUNTER_MASK))
        if self.emu.lockstep and len(buses) == len(self.buses):
            self.answered += len(buses)
            want = self.answered
            assert testing.wait(self.emu, lambda e: e.stats.sync_replies >= want, TIMEOUT_S)
        return self.drain()

    def drain(self) -> list[list[Raw]]:
        return [[(rx.can_id, rx.data) for rx in bus.drain()] for bus in self.buses]

    def cycle(
        self, k: int, tau: Sequence[float] = (0.0,) * 6, *, enable: bool = True
    ) -> list[list[Raw]]:
        """One daemon period: SYNC k, the replies, TORQUE k."""
        frames = self.sync(k)
        self.torque(k, tau, enable=enable)
        return frames


def states(frames: list[Raw]) -> list[p.StateFrame]:
    out = []
    for can_id, data in frames:
        if p.frame_name(can_id) == "STATE":
            frame = p.decode(can_id, data)
            assert isinstance(frame, p.StateFrame)
            out.append(frame)
    return out


def of_kind(frames: list[Raw], kind: type[Any]) -> list[Any]:
    return [
        f
        for f in (p.decode(*raw) for raw in frames if p.frame_name(raw[0]) != "STATE")
        if isinstance(f, kind)
    ]


@pytest.fixture
def net() -> InProcessNetwork:
    return InProcessNetwork()


@pytest.fixture
def lockstep(
    robot: RobotConfig, s1: Scenario, net: InProcessNetwork
) -> Iterator[tuple[Emulator, Master]]:
    emu = Emulator(robot, s1, net.factory, lockstep=True, seed=3)
    master = Master(robot, emu, net)
    try:
        with emu:
            yield emu, master
    finally:
        master.close()


def run_armed(
    master: Master, n: int, k0: int = 0, tau: Sequence[float] = (0.0,) * 6
) -> list[list[list[Raw]]]:
    return [master.cycle(k, tau) for k in range(k0, k0 + n)]


# -- lock-step basics ----------------------------------------------------------------------


def test_sync_replies_echo_the_counter_on_both_buses(lockstep: tuple[Emulator, Master]) -> None:
    emu, master = lockstep
    for k in (0, 1, 2, 65535):
        frames = master.cycle(k)
        for bus_frames in frames:
            got = states(bus_frames)
            assert [s.node_id for s in got] == [1, 2, 3]
            assert {s.counter for s in got} == {k}
    assert emu.time_s == pytest.approx(4 * 0.001)
    assert emu.stats.physics_steps == 4
    assert emu.stats.syncs == 8
    # the first replies report the scenario's home pose
    q = emu.snapshot().q_rad
    assert q[:3] == pytest.approx([0.2, -0.4, 0.2], abs=0.01)


def test_lockstep_waits_for_the_sync_of_every_bus(lockstep: tuple[Emulator, Master]) -> None:
    emu, master = lockstep
    assert master.sync(0, buses=[0]) == [[], []]
    time.sleep(0.05)
    assert master.drain() == [[], []]
    assert emu.time_s == 0.0
    master.answered += 2
    frames = master.sync(0, buses=[1])
    assert testing.wait(emu, lambda e: e.stats.sync_replies >= 2, TIMEOUT_S)
    frames = [a + b for a, b in zip(frames, master.drain(), strict=True)]
    assert [len(states(f)) for f in frames] == [3, 3]
    assert emu.time_s == pytest.approx(0.001)


def test_frames_after_a_sync_belong_to_the_next_period(lockstep: tuple[Emulator, Master]) -> None:
    emu, master = lockstep
    master.command(p.Command.ARM)
    master.cycle(0)
    # right leg: SYNC 1 then a torque frame; it must not act before the SYNC-1 step
    master.buses[0].send(*p.make_sync_frame(1))
    master.buses[0].send(*p.make_torque_frame(0, (5.0, 0.0, 0.0), 1, enable=True))
    time.sleep(0.02)
    master.buses[1].send(*p.make_sync_frame(1))
    assert testing.wait(emu, lambda e: e.stats.sync_replies >= 4, TIMEOUT_S)
    assert emu.applied_tau_nm[0] == 0.0
    master.answered = 4
    master.sync(2)
    assert emu.applied_tau_nm[0] == 5.0


def test_boards_start_disabled_and_apply_torque_once_armed(
    lockstep: tuple[Emulator, Master],
) -> None:
    emu, master = lockstep
    tau = (1.0, -2.0, 3.0, -1.0, 2.0, -3.0)
    master.cycle(0, tau)
    master.cycle(1, tau)
    assert list(emu.applied_tau_nm) == [0.0] * 6
    assert {s.status for f in master.cycle(2, tau) for s in states(f)} == {p.StatusBits(0)}
    master.command(p.Command.ARM)
    master.cycle(3, tau)  # armed; TORQUE 3 is the first setpoint after arming
    frames = master.cycle(4, tau)
    assert list(emu.applied_tau_nm) == pytest.approx(tau)
    assert {s.status for f in frames for s in states(f)} == {p.StatusBits.ENABLED}
    assert emu.snapshot().board_states == (p.BoardState.ENABLED,) * 6


def test_board_side_saturation_over_the_bus(lockstep: tuple[Emulator, Master]) -> None:
    emu, master = lockstep
    master.command(p.Command.ARM)
    tau = (100.0, 0.0, -100.0, 0.0, 0.0, 0.0)  # hip and knee limit 40, ankle 30
    master.cycle(0, tau)
    frames = master.cycle(1, tau)
    assert list(emu.applied_tau_nm) == pytest.approx([40.0, 0.0, -30.0, 0.0, 0.0, 0.0])
    right = states(frames[0])
    assert [bool(s.status & p.StatusBits.SATURATED) for s in right] == [True, False, True]


def test_watchdog_latch_over_the_bus_and_clear(lockstep: tuple[Emulator, Master]) -> None:
    emu, master = lockstep
    master.command(p.Command.ARM)
    run_armed(master, 5, tau=(1.0,) * 6)
    seen: list[Raw] = []
    k = 5
    for k in range(5, 40):  # SYNCs without TORQUE frames
        frames = master.sync(k)
        seen += frames[0] + frames[1]
        if all(st is p.BoardState.WATCHDOG_TIMEOUT for st in emu.snapshot().board_states):
            break
    # the last TORQUE (4) came after the replies at t = 5 ms; the boards latch 20 ms later,
    # seen by the replies to SYNC 24 at t = 25 ms
    assert emu.time_s == pytest.approx(0.025)
    assert k == 24
    emcy = of_kind(seen, p.EmcyFrame)
    assert len(emcy) == 6
    assert {(e.fault, e.state) for e in emcy} == {
        (p.FaultCode.WATCHDOG_TIMEOUT, p.BoardState.WATCHDOG_TIMEOUT)
    }
    frames = master.cycle(k + 1, (1.0,) * 6)
    assert {s.status for f in frames for s in states(f)} == {p.StatusBits.WATCHDOG}
    # torque replaced by damping: -d * dq
    snap = emu.snapshot()
    assert emu.applied_tau_nm == pytest.approx(-0.5 * snap.dq_rad_s, abs=0.01)
    master.command(p.Command.ARM)  # refused while latched
    master.cycle(k + 2)
    assert emu.snapshot().board_states == (p.BoardState.WATCHDOG_TIMEOUT,) * 6
    master.command(p.Command.CLEAR_FAULT)
    master.cycle(k + 3)
    assert emu.snapshot().board_states == (p.BoardState.DISABLED,) * 6
    master.command(p.Command.ARM)
    master.cycle(k + 4)
    assert emu.snapshot().board_states == (p.BoardState.ENABLED,) * 6
    assert of_kind(master.cycle(k + 5)[0], p.EmcyFrame) == []


def test_heartbeats_at_their_period(lockstep: tuple[Emulator, Master]) -> None:
    _, master = lockstep
    beats: Counter[int] = Counter()
    for k in range(250):
        for f in master.sync(k):
            for hb in of_kind(f, p.HeartbeatFrame):
                beats[hb.node_id] += 1
    # 0, 100, 200 ms on each of two buses
    assert beats == Counter({1: 6, 2: 6, 3: 6})


# -- fault injection -----------------------------------------------------------------------


def test_drop_state_frames(lockstep: tuple[Emulator, Master]) -> None:
    emu, master = lockstep
    testing.inject(emu, "drop_state", "r_knee", fraction=0.5)
    got = [s.node_id for k in range(200) for s in states(master.cycle(k)[0])]
    dropped = 200 - got.count(2)
    assert 60 < dropped < 140
    assert got.count(1) == got.count(3) == 200
    assert emu.injected == Counter({(InjectionKind.DROP_STATE, "r_knee"): dropped})


def test_delay_replies_in_whole_periods(lockstep: tuple[Emulator, Master]) -> None:
    emu, master = lockstep
    testing.inject(emu, "delay_reply", "left", delay_s=0.0025)  # 3 periods in lock-step
    seen = [[(s.node_id, s.counter) for s in states(master.cycle(k)[1])] for k in range(6)]
    assert seen[:3] == [[], [], []]
    assert seen[3] == [(1, 0), (2, 0), (3, 0)]
    assert seen[5] == [(1, 2), (2, 2), (3, 2)]
    assert emu.injected[InjectionKind.DELAY_REPLY, "l_hip_pitch"] == 6
    assert emu.injector.total(InjectionKind.DELAY_REPLY) == 18


def test_corrupt_frames_fail_to_decode(lockstep: tuple[Emulator, Master]) -> None:
    emu, master = lockstep
    testing.inject(emu, "corrupt", "r_ankle_pitch", fraction=1.0)
    errors = 0
    for k in range(50):
        for can_id, data in master.cycle(k)[0]:
            if can_id == p.STATE_BASE + 3:
                with pytest.raises(DecodeError):
                    p.decode(can_id, data)
                errors += 1
            else:
                p.decode(can_id, data)
    assert errors == 50
    assert emu.injected == Counter({(InjectionKind.CORRUPT, "r_ankle_pitch"): 50})


def test_duplicate_frames(lockstep: tuple[Emulator, Master]) -> None:
    emu, master = lockstep
    testing.inject(emu, "duplicate", "l_knee", fraction=1.0)
    left = states(master.cycle(0)[1])
    assert [s.node_id for s in left] == [1, 2, 2, 3]
    assert left[1] == left[2]
    assert emu.injected == Counter({(InjectionKind.DUPLICATE, "l_knee"): 1})


def test_reorder_frames(lockstep: tuple[Emulator, Master]) -> None:
    emu, master = lockstep
    testing.inject(emu, "reorder", "r_hip_pitch", fraction=1.0)
    assert [s.node_id for s in states(master.cycle(0)[0])] == [2, 1, 3]
    assert [s.node_id for s in states(master.cycle(1)[1])] == [1, 2, 3]
    assert emu.injected == Counter({(InjectionKind.REORDER, "r_hip_pitch"): 2})


def test_silence_one_board(lockstep: tuple[Emulator, Master]) -> None:
    emu, master = lockstep
    testing.inject(emu, "silence_board", "l_ankle_pitch", duration_s=0.150)
    frames = [master.cycle(k) for k in range(200)]
    left = [raw for f in frames for raw in f[1]]
    from_3 = [raw for raw in left if raw[0] - p.STATE_BASE == 3 or raw[0] - p.HEARTBEAT_BASE == 3]
    # silent for 150 periods (STATE) and the heartbeats at 0 and 100 ms
    assert len([r for r in from_3 if p.frame_name(r[0]) == "STATE"]) == 50
    assert len([r for r in from_3 if p.frame_name(r[0]) == "HEARTBEAT"]) == 0
    assert emu.injected == Counter({(InjectionKind.SILENCE_BOARD, "l_ankle_pitch"): 152})
    assert len(states([r for f in frames for r in f[0]])) == 600  # the other leg unaffected


def test_stop_answering_altogether(lockstep: tuple[Emulator, Master]) -> None:
    emu, master = lockstep
    master.cycle(0)
    testing.inject(emu, "stop_answering")
    for k in range(1, 11):
        assert master.cycle(k) == [[], []]
    assert emu.injector.total(InjectionKind.STOP_ANSWERING) == 60
    assert emu.time_s == pytest.approx(0.011)  # it still simulates


def test_fault_frame_sends_emcy_then_fault_state(lockstep: tuple[Emulator, Master]) -> None:
    emu, master = lockstep
    master.command(p.Command.ARM)
    run_armed(master, 3, tau=(2.0,) * 6)
    testing.inject(emu, "fault_frame", "r_knee", code=int(p.FaultCode.OVER_CURRENT))
    frames = master.cycle(3, (2.0,) * 6)
    assert of_kind(frames[0], p.EmcyFrame) == [
        p.EmcyFrame(2, p.FaultCode.OVER_CURRENT, p.BoardState.FAULT, 0x10)
    ]
    frames = master.cycle(4, (2.0,) * 6)
    assert [s.status for s in states(frames[0])] == [
        p.StatusBits.ENABLED,
        p.StatusBits.FAULT,
        p.StatusBits.ENABLED,
    ]
    assert list(emu.applied_tau_nm) == [2.0, 0.0, 2.0, 2.0, 2.0, 2.0]
    assert emu.injected == Counter({(InjectionKind.FAULT_FRAME, "r_knee"): 1})
    assert of_kind(master.cycle(5)[0], p.EmcyFrame) == []  # once


def test_unknown_fault_code_is_internal_with_the_code_as_detail(
    lockstep: tuple[Emulator, Master],
) -> None:
    emu, master = lockstep
    testing.inject(emu, "fault_frame", "l_hip_pitch", code=0x77)
    assert of_kind(master.cycle(0)[1], p.EmcyFrame) == [
        p.EmcyFrame(1, p.FaultCode.INTERNAL, p.BoardState.FAULT, 0x77)
    ]


def test_scenario_fault_entries_act_by_simulated_time(
    robot: RobotConfig, net: InProcessNetwork
) -> None:
    scen = scenario_with(
        [
            {
                "kind": "drop_state",
                "t_start_s": 0.010,
                "t_end_s": 0.020,
                "target": "right",
                "fraction": 1.0,
            },
            {"kind": "fault_frame", "t_start_s": 0.030, "target": "l_knee", "code": 0x20},
        ]
    )
    emu = Emulator(robot, scen, net.factory, lockstep=True)
    master = Master(robot, emu, net)
    try:
        with emu:
            frames = [master.cycle(k) for k in range(40)]
    finally:
        master.close()
    right = [len(states(f[0])) for f in frames]
    # SYNC k is answered at t = (k + 1) ms after the step started at t = k ms
    assert right[:10] == [3] * 10
    assert right[10:20] == [0] * 10
    assert right[20:] == [3] * 20
    emcy_at = [k for k, f in enumerate(frames) if of_kind(f[1], p.EmcyFrame)]
    assert emcy_at == [30]
    assert emu.injected == Counter(
        {
            (InjectionKind.DROP_STATE, "r_hip_pitch"): 10,
            (InjectionKind.DROP_STATE, "r_knee"): 10,
            (InjectionKind.DROP_STATE, "r_ankle_pitch"): 10,
            (InjectionKind.FAULT_FRAME, "l_knee"): 1,
        }
    )


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (("drop_state", "r_knee"), r"^inject: fault.fraction: missing; for drop_state$"),
        (("drop_state", "r_knee", {"fraction": 1.5}),
         r"^inject: fault.fraction = 1.5: out of range \(0, 1\]$"),
        (("silence_board", "all"), r'^inject: fault.target = "all": must be one of r_hip_pitch,'),
        (("silence_board", "left"), r'^inject: fault.target = "left": must be one of r_hip_pitch'),
        (("delay_reply", "all", {"fraction": 0.1}),
         r"fault.fraction = 0.1: not a parameter of delay_reply \(it takes: delay_s\)"),
        (("explode", "all"), r'^inject: fault.kind = "explode": must be one of drop_state,'),
    ],
    ids=["missing", "range", "joint-kind", "leg-for-joint-kind", "misplaced", "kind"],
)
def test_inject_checks_its_arguments(
    lockstep: tuple[Emulator, Master], args: tuple[Any, ...], message: str
) -> None:
    emu, _ = lockstep
    kw = args[2] if len(args) > 2 else {}
    with pytest.raises(ConfigError, match=message):
        testing.inject(emu, args[0], args[1], **kw)


# -- determinism -----------------------------------------------------------------------------


def _lockstep_run(robot: RobotConfig, scen: Scenario, seed: int, transport: str) -> list[Raw]:
    net = InProcessNetwork() if transport == "inprocess" else None
    emu = Emulator(robot, scen, None if net is None else net.factory, lockstep=True, seed=seed,
                   noise_rad=2e-4)
    master = Master(robot, emu, net)
    out: list[Raw] = []
    try:
        with emu:
            testing.inject(emu, "drop_state", "all", fraction=0.2)
            testing.inject(emu, "duplicate", "left", fraction=0.2)
            master.command(p.Command.ARM)
            for k in range(300):
                tau = [3.0 * math.sin(0.02 * k + j) for j in range(6)]
                for f in master.cycle(k, tau):
                    out += f
    finally:
        master.close()
    return out


def test_lockstep_runs_with_the_same_seed_are_identical_on_either_transport(
    s1: Scenario
) -> None:
    def run(seed: int, transport: str = "inprocess") -> list[Raw]:
        return _lockstep_run(virtual_robot("det"), s1, seed, transport)

    a, b, c = run(7), run(7), run(8)
    assert len(a) > 1500
    assert a == b
    assert a != c
    # python-can's virtual bus, the emulator in its thread: the same frames in the same order
    assert run(7, "virtual") == a


def test_direct_stepping_without_the_loop(
    robot: RobotConfig, s1: Scenario, net: InProcessNetwork
) -> None:
    emu = Emulator(robot, s1, net.factory, lockstep=True)
    master = Master(robot, emu, net)
    try:
        master.command(p.Command.ARM)
        assert testing.process_frames(emu) == 2
        master.torque(0, (1.0,) * 6)
        testing.process_frames(emu)
        testing.step_lockstep(emu, 0)
        frames = master.drain()
        assert [len(states(f)) for f in frames] == [3, 3]
        assert list(emu.applied_tau_nm) == [1.0] * 6  # TORQUE 0, received after arming
    finally:
        master.close()
        emu.close()


# -- phases ----------------------------------------------------------------------------------


def test_scenario_phases_switch_mode_and_payload(
    robot: RobotConfig, net: InProcessNetwork
) -> None:
    scen = scenario_with(
        phases=[
            {"name": "hung", "t0_s": 0.0, "mode": "hung"},
            {"name": "ground", "t0_s": 0.005, "mode": "ground", "payload": True},
        ]
    )
    emu = Emulator(robot, scen, net.factory, lockstep=True)
    master = Master(robot, emu, net)
    try:
        with emu:
            master.cycle(0)
            snap = emu.snapshot()
            assert (snap.phase, snap.mode, snap.payload) == ("hung", Mode.HUNG, False)
            for k in range(1, 10):
                master.cycle(k)
            snap = emu.snapshot()
            assert (snap.phase, snap.mode, snap.payload) == ("ground", Mode.GROUND, True)
    finally:
        master.close()


# -- real time -------------------------------------------------------------------------------


def test_real_time_answers_after_the_reply_latency(robot: RobotConfig, s1: Scenario) -> None:
    emu = Emulator(robot, s1, lockstep=False, reply_latency_s=0.002)
    master = Master(robot, emu)
    try:
        t0 = time.monotonic()  # before the emulator's clock starts, so that sim <= elapsed
        with emu:
            time.sleep(0.1)
            sent_ns = time.monotonic_ns()
            master.sync(12)
            got: list[Any] = []
            deadline = time.monotonic() + TIMEOUT_S
            while len(got) < 6 and time.monotonic() < deadline:
                for bus in master.buses:
                    rx = bus.recv(0.01)
                    if rx is not None and p.frame_name(rx.can_id) == "STATE":
                        got.append(rx)
            sim = emu.time_s
            steps = emu.stats.physics_steps
            dropped = emu.stats.dropped_s
            elapsed = time.monotonic() - t0
        assert len(got) == 6
        assert {p.decode(rx.can_id, rx.data).counter for rx in got} == {12}  # type: ignore[union-attr]
        assert min(rx.stamp_ns for rx in got) - sent_ns >= 2_000_000
        # the physics follows the wall clock (within the sub-step and the test's slack), but for
        # the time a stalled host made the emulator drop (counted as overruns, and dropped_s)
        assert 0.05 < sim + dropped <= elapsed + 0.001
        assert abs(steps - round(sim / 0.0005)) <= 1  # 0.5 ms sub-steps (read a moment apart)
    finally:
        master.close()


def test_real_time_watchdog_latches_without_torque_frames(robot: RobotConfig, s1: Scenario) -> None:
    emu = Emulator(robot, s1, lockstep=False)
    master = Master(robot, emu)
    try:
        with emu:
            master.command(p.Command.ARM)
            assert testing.wait(
                emu, lambda e: p.BoardState.ENABLED in e.snapshot().board_states, 1.0)
            latched = {p.BoardState.WATCHDOG_TIMEOUT}
            assert testing.wait(emu, lambda e: set(e.snapshot().board_states) == latched, 2.0)
            time.sleep(0.01)
            emcy = [f for fs in master.drain() for f in of_kind(fs, p.EmcyFrame)]
            assert len(emcy) == 6
    finally:
        master.close()


# -- lifecycle -------------------------------------------------------------------------------


def test_a_failing_thread_hands_its_error_to_stop(robot: RobotConfig, s1: Scenario) -> None:
    buses = [open_bus("virtual", ch) for ch in robot.channels]
    emu = Emulator(robot, s1, buses, lockstep=True)
    emu.start()
    buses[0].close()  # the emulator's next read fails
    deadline = time.monotonic() + TIMEOUT_S
    while emu.running and time.monotonic() < deadline:
        time.sleep(0.005)
    assert not emu.running
    with pytest.raises(BusError, match="is closed"):
        emu.stop()
    emu.close()
    emu.close()  # idempotent
    buses[1].close()


def test_close_is_idempotent_and_closes_owned_buses(robot: RobotConfig, s1: Scenario) -> None:
    emu = Emulator(robot, s1, lockstep=True)
    with emu:
        pass
    assert all(bus.closed for bus in emu.buses)
    emu.close()


def test_wrong_number_of_buses(robot: RobotConfig, s1: Scenario) -> None:
    bus = open_bus("virtual", robot.channels[0])
    try:
        with pytest.raises(ConfigError, match=r"needs 2 bus\(es\)"):
            Emulator(robot, s1, [bus], lockstep=True)
    finally:
        bus.close()


def test_joint_names_in_physics_order(robot: RobotConfig) -> None:
    emu = Emulator(robot, None, lockstep=True)
    try:
        assert emu.board("r_knee").node_id == 2
        assert [b.node_id for b in emu.boards] == [1, 2, 3, 1, 2, 3]
        assert tuple(JOINT_NAMES) == emu.physics.joint_names
    finally:
        emu.close()


def test_in_process_service_hands_its_error_to_stop(
    robot: RobotConfig, s1: Scenario, net: InProcessNetwork
) -> None:
    emu = Emulator(robot, s1, net.factory, lockstep=True)
    master = Master(robot, emu, net)
    try:
        emu.start()
        assert threading.active_count() == THREADS_AT_IMPORT  # no thread of its own
        serving = emu.running
        assert serving
        with pytest.raises(EmulatorError, match="while the emulator serves"):
            emu.run()
        master.cycle(0)
        emu.buses[0].close()  # its next read fails, inside the master's wait
        for bus in master.buses:
            bus.send(*p.make_sync_frame(1))
        assert not wait_any(master.buses, TIMEOUT_S)  # at once: nothing is coming
        assert not emu.running
        with pytest.raises(BusError, match="is closed"):
            emu.stop()
        assert emu.time_s == pytest.approx(0.001)
    finally:
        master.close()
        emu.close()
