"""JointBoard alone: scripted frame conversations with the pure board model (no bus)."""

from __future__ import annotations

import math
import struct
from typing import Any

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as hs

from drivers import protocol as p
from sim_joints import boardcore
from sim_joints.boards import JointBoard, applied_torques
from tdarc_hil.base.errors import DecodeError
from tests.helpers.builds import needs_build

MS = 1_000_000  # ns
TAU_MAX = 40.0
DAMPING = 0.5


def make_board(**kw: object) -> JointBoard:
    args: dict[str, object] = {
        "node_id": 2,
        "leg_slot": 0,
        "slot_index": 1,
        "tau_max_nm": TAU_MAX,
        "watchdog_s": 0.020,
        "heartbeat_period_s": 0.100,
        "damping_nms": DAMPING,
        "encoder_counts_per_rev": 1 << 19,
    }
    args.update(kw)
    return JointBoard(**args)  # type: ignore[arg-type]


def torque(
    tau_knee: float, counter: int = 0, *, enable: bool = True, slot: int = 0
) -> p.TorqueFrame:
    """The TORQUE frame of leg ``slot`` as the board decodes it off the wire."""
    return p.decode(*p.make_torque_frame(slot, (0.0, tau_knee, 0.0), counter, enable=enable))  # type: ignore[return-value]


def command(cmd: p.Command, node_id: int = 0) -> p.CommandFrame:
    return p.decode(*p.make_command_frame(cmd, node_id))  # type: ignore[return-value]


def state_of(board: JointBoard, counter: int, now_ns: int) -> p.StateFrame:
    out = board.receive(p.SyncFrame(counter), now_ns)
    states = [f for f in out if p.STATE_BASE < f[0] < p.HEARTBEAT_BASE]
    assert len(states) == 1
    frame = p.decode(*states[0])
    assert isinstance(frame, p.StateFrame)
    return frame


def st(board: JointBoard) -> p.BoardState:
    """The board's state (a call, so that the type checker does not narrow it)."""
    return board.state


def emcys(frames: list[p.Frame]) -> list[p.EmcyFrame]:
    out = [p.decode(*f) for f in frames]
    return [f for f in out if isinstance(f, p.EmcyFrame)]


def armed(board: JointBoard | None = None, now_ns: int = 0) -> JointBoard:
    board = board or make_board()
    assert board.receive(command(p.Command.ARM), now_ns) == []
    assert st(board) is p.BoardState.ENABLED
    return board


# -- start-up and arming -------------------------------------------------------------------


def test_starts_disabled_and_applies_no_torque_until_armed() -> None:
    board = make_board()
    assert st(board) is p.BoardState.DISABLED
    board.receive(torque(10.0), 0)
    assert board.applied_torque(1.0) == 0.0
    assert state_of(board, 0, 0).status == p.StatusBits(0)
    board.receive(command(p.Command.ARM), MS)
    # a setpoint received before arming is not applied after it
    assert board.applied_torque() == 0.0
    board.receive(torque(10.0, 0), 2 * MS)  # answers SYNC 0
    assert board.applied_torque() == 10.0
    assert state_of(board, 2, 2 * MS).status == p.StatusBits.ENABLED


@pytest.mark.parametrize(
    ("node_id", "armed_after"),
    [(0, True), (2, True), (3, False)],
    ids=["broadcast", "mine", "other"],
)
def test_command_addressing(node_id: int, armed_after: bool) -> None:
    board = make_board()
    board.receive(command(p.Command.ARM, node_id), 0)
    assert (st(board) is p.BoardState.ENABLED) is armed_after


def test_setpoint_without_enable_flag_or_of_another_leg_is_not_applied() -> None:
    board = armed()
    board.receive(torque(5.0, enable=False), MS)
    assert board.applied_torque() == 0.0
    board.receive(torque(7.0), MS)
    board.receive(torque(-9.0, slot=1), MS)  # the other leg's frame
    assert board.applied_torque() == 7.0
    assert board.setpoint_nm == 7.0


def test_disarm_returns_to_disabled_with_zero_torque() -> None:
    board = armed()
    board.receive(torque(5.0), MS)
    board.receive(command(p.Command.DISARM), 2 * MS)
    assert st(board) is p.BoardState.DISABLED
    assert board.applied_torque() == 0.0


# -- SYNC replies --------------------------------------------------------------------------


@pytest.mark.parametrize("counter", [0, 1, 255, 256, 65535])
def test_sync_reply_echoes_the_counter(counter: int) -> None:
    board = make_board()
    board.set_joint_state(0.5, -1.25)
    state = state_of(board, counter, 0)
    assert state.node_id == 2
    assert state.counter == counter
    assert state.q_rad == pytest.approx(0.5, abs=2 * math.pi / (1 << 19))
    assert state.dq_rad_s == pytest.approx(-1.25, abs=0.001)


def test_encoder_is_quantised_to_its_counts_per_revolution() -> None:
    board = make_board(encoder_counts_per_rev=4096)  # coarse: 1.53 mrad per count
    lsb = 2 * math.pi / 4096
    for q in (0.0, 0.001, 0.3, -1.2345, 3.0):
        board.set_joint_state(q, 0.0)
        reported = state_of(board, 0, 0).q_rad
        assert reported == pytest.approx(round(q / lsb) * lsb, abs=1e-6)  # 1 urad wire LSB
        assert abs(reported - q) <= lsb / 2 + 1e-6


def test_encoder_noise_is_gaussian_and_seeded() -> None:
    def readings(seed: int) -> np.ndarray:
        board = make_board(noise_rad=1e-3, rng=np.random.default_rng(seed))
        board.set_joint_state(0.2, 0.0)
        return np.array([state_of(board, k, 0).q_rad for k in range(2000)])

    a, b, c = readings(1), readings(1), readings(2)
    assert np.array_equal(a, b)
    assert not np.array_equal(a, c)
    assert np.mean(a) == pytest.approx(0.2, abs=1e-4)
    assert np.std(a) == pytest.approx(1e-3, rel=0.1)


def test_velocity_beyond_the_wire_range_is_reported_saturated() -> None:
    board = make_board()
    board.set_joint_state(0.0, 100.0)
    assert state_of(board, 0, 0).dq_rad_s == pytest.approx(p.SCALES["Velocity"].maximum)


def test_stale_setpoint_bit_when_the_torque_counter_misses_the_sync() -> None:
    board = armed()
    state_of(board, 300, 0)
    board.receive(torque(1.0, counter=300), MS)  # low byte 44 matches
    assert not state_of(board, 301, MS).status & p.StatusBits.STALE_SETPOINT
    board.receive(torque(1.0, counter=299), MS)  # answers an older SYNC
    assert state_of(board, 302, MS).status & p.StatusBits.STALE_SETPOINT


# -- saturation ------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("setpoint", "applied", "saturated"),
    [(39.995, 39.995, False), (40.0, 40.0, False), (55.0, 40.0, True), (-80.0, -40.0, True)],
    ids=["below", "at-limit", "above", "below-minus"],
)
def test_board_side_saturation(setpoint: float, applied: float, saturated: bool) -> None:
    board = armed()
    board.receive(torque(setpoint), MS)
    assert board.applied_torque() == pytest.approx(applied)
    assert board.saturated is saturated
    status = state_of(board, 0, MS).status
    assert bool(status & p.StatusBits.SATURATED) is saturated
    board.receive(torque(1.0), 2 * MS)
    assert not state_of(board, 0, 2 * MS).status & p.StatusBits.SATURATED


# -- watchdog --------------------------------------------------------------------------------


def test_watchdog_latches_after_20_ms_without_torque_frames() -> None:
    board = armed(now_ns=0)
    board.set_joint_state(0.1, 2.0)
    board.receive(torque(3.0), 1 * MS)
    assert emcys(board.tick(20 * MS)) == []  # 19 ms since the last frame
    assert st(board) is p.BoardState.ENABLED
    out = board.tick(21 * MS)
    assert emcys(out) == [
        p.EmcyFrame(2, p.FaultCode.WATCHDOG_TIMEOUT, p.BoardState.WATCHDOG_TIMEOUT, 0)
    ]
    assert st(board) is p.BoardState.WATCHDOG_TIMEOUT
    # latched: damping instead of the setpoint, EMCY only once
    assert board.applied_torque() == pytest.approx(-DAMPING * 2.0)
    assert board.applied_torque(-4.0) == pytest.approx(DAMPING * 4.0)
    assert emcys(board.tick(22 * MS)) == []
    board.receive(torque(3.0), 23 * MS)
    assert st(board) is p.BoardState.WATCHDOG_TIMEOUT
    assert state_of(board, 5, 23 * MS).status == p.StatusBits.WATCHDOG


def test_watchdog_damping_respects_the_torque_limit() -> None:
    board = armed()
    board.tick(50 * MS)
    assert st(board) is p.BoardState.WATCHDOG_TIMEOUT
    assert board.applied_torque(1000.0) == -TAU_MAX


def test_torque_frames_keep_the_watchdog_fed() -> None:
    board = armed()
    for t in range(1, 200):
        board.receive(torque(1.0, t), t * MS)
        assert emcys(board.tick(t * MS + MS // 2)) == []
    assert st(board) is p.BoardState.ENABLED


def test_arm_and_disarm_refused_while_latched_clear_needed() -> None:
    board = armed()
    board.tick(25 * MS)
    assert st(board) is p.BoardState.WATCHDOG_TIMEOUT
    for cmd in (p.Command.ARM, p.Command.DISARM):
        board.receive(command(cmd), 26 * MS)
        assert st(board) is p.BoardState.WATCHDOG_TIMEOUT
    board.receive(command(p.Command.CLEAR_FAULT), 27 * MS)
    assert st(board) is p.BoardState.DISABLED
    assert board.fault is p.FaultCode.NONE
    assert board.applied_torque(5.0) == 0.0
    armed(board, 28 * MS)
    board.receive(torque(2.0), 28 * MS)
    assert board.applied_torque() == 2.0


def test_watchdog_does_not_run_while_disabled() -> None:
    board = make_board()
    assert emcys(board.tick(10_000 * MS)) == []
    assert st(board) is p.BoardState.DISABLED


# -- faults and heartbeat ------------------------------------------------------------------


def test_injected_fault_sends_emcy_once_and_zeroes_torque() -> None:
    board = armed()
    board.receive(torque(5.0), MS)
    out = board.inject_fault(p.FaultCode.OVER_CURRENT, 0x10)
    assert emcys(out) == [p.EmcyFrame(2, p.FaultCode.OVER_CURRENT, p.BoardState.FAULT, 0x10)]
    assert board.inject_fault(p.FaultCode.OVER_TEMPERATURE) == []
    assert st(board) is p.BoardState.FAULT
    assert board.applied_torque(3.0) == 0.0
    assert state_of(board, 1, 2 * MS).status == p.StatusBits.FAULT
    board.receive(command(p.Command.ARM), 3 * MS)
    assert st(board) is p.BoardState.FAULT
    board.receive(command(p.Command.CLEAR_FAULT), 4 * MS)
    assert st(board) is p.BoardState.DISABLED


def test_heartbeat_at_its_period_with_state_sequence_and_fault() -> None:
    board = make_board()
    beats: list[tuple[int, p.HeartbeatFrame]] = []
    for t in range(0, 350):
        if t == 150:
            board.receive(command(p.Command.ARM), t * MS)
        if t >= 150:
            board.receive(torque(1.0), t * MS)  # keeps the watchdog fed
        if t == 260:
            board.inject_fault(p.FaultCode.ENCODER)
        for f in board.tick(t * MS):
            frame = p.decode(*f)
            if isinstance(frame, p.HeartbeatFrame):
                beats.append((t, frame))
    assert [t for t, _ in beats] == [0, 100, 200, 300]
    assert [hb.seq for _, hb in beats] == [0, 1, 2, 3]
    assert [hb.state for _, hb in beats] == [
        p.BoardState.DISABLED,
        p.BoardState.DISABLED,
        p.BoardState.ENABLED,
        p.BoardState.FAULT,
    ]
    assert beats[-1][1].fault is p.FaultCode.ENCODER


def test_heartbeat_sequence_wraps() -> None:
    board = make_board(heartbeat_period_s=0.001)
    seqs = [p.decode(*board.tick(t * MS)[0]).seq for t in range(300)]  # type: ignore[union-attr]
    assert seqs[255] == 255
    assert seqs[256] == 0


def test_frames_boards_do_not_take_are_ignored() -> None:
    board = armed()
    other = p.decode(*p.make_state_frame(1, 0.0, 0.0, 0))
    assert board.receive(other, MS) == []
    assert st(board) is p.BoardState.ENABLED


@pytest.mark.parametrize(
    ("kw", "message"),
    [
        ({"node_id": 0}, "node_id = 0"),
        ({"slot_index": 3}, "slot_index = 3"),
        ({"tau_max_nm": 0.0}, "tau_max_nm = 0.0 must be > 0"),
        ({"watchdog_s": -1.0}, "watchdog_s = -1.0 must be > 0"),
        ({"damping_nms": -0.1}, "damping_nms = -0.1 must be >= 0"),
    ],
    ids=["node", "slot", "tau", "watchdog", "damping"],
)
def test_bad_parameters(kw: dict[str, object], message: str) -> None:
    with pytest.raises(ValueError, match=message):
        make_board(**kw)


def test_a_bus_pass_applies_what_each_board_applies() -> None:
    """boards.applied_torques, the emulator's pass over its boards, in every state."""
    boards = [make_board() for _ in range(6)]  # the knee of leg slot 0, as torque() sets
    for b in boards[1:]:
        armed(b)
    boards[2].receive(torque(2 * TAU_MAX), MS)  # saturated
    boards[3].receive(torque(-5.0, enable=False), MS)  # enabled, not applied
    boards[4].receive(torque(-3.0), MS)
    boards[4].set_joint_state(0.1, -300.0)
    boards[4].tick(100 * MS)  # watchdog: damping, clipped
    boards[5].inject_fault(p.FaultCode.INTERNAL)
    for b in boards:
        b.set_joint_state(0.1, 1.5)
    want = [b.applied_torque() for b in boards]
    assert applied_torques([b.core for b in boards]) == want
    assert want[2] == TAU_MAX and want[4] == -DAMPING * 1.5 and want[5] == 0.0


def test_a_board_frame_is_what_the_protocol_decodes() -> None:
    # the board only ever emits protocol frames: every output decodes
    board = armed()
    frames = board.tick(0) + board.inject_fault(p.FaultCode.INTERNAL)
    frames += board.receive(p.SyncFrame(7), MS)
    for f in frames:
        try:
            p.decode(*f)
        except DecodeError as err:  # pragma: no cover - the assertion's message
            pytest.fail(f"board sent an undecodable frame {f!r}: {err}")


# -- the compiled state machine and its interpreted source -----------------------------------

#: The interpreted definitions, run beside the compiled ones (when those are what the module's
#: names are): the two must send the very same frames and hold the very same state.
TWIN = boardcore.IMPLEMENTATION == "compiled"


def _fields(b: Any) -> tuple[object, ...]:
    """Everything a board holds, the floats as their bits."""
    return (b.state, b.fault, b.saturated, b.stale_setpoint, b.setpoint_enable,
            b.last_torque_ns, b.last_sync8, b.hb_started, b.hb_next_ns, b.hb_seq,
            tuple(b.emcy), len(b.normals),
            struct.pack("<3d", b.setpoint_nm, b.q_rad, b.dq_rad_s))


def _bus(api: dict[str, Any], noise: float) -> list[Any]:
    """Six boards on one bus (two legs, slots 0 and 1), each with its own seeded noise."""
    return [api["BoardCore"](node, slot, k, 20.0 + 10.0 * k, 20 * MS, 100 * MS, DAMPING,
                             1 << 19, noise, np.random.default_rng(j) if noise else None, j)
            for j, (node, slot, k) in enumerate(
                (n, s, k) for s in (0, 1) for k, n in enumerate((3 * s + 1, 3 * s + 2,
                                                                 3 * s + 3)))]


_ARM = int(p.Command.ARM)
_COMMAND = hs.tuples(hs.just("command"),
                     hs.sampled_from([_ARM, _ARM, _ARM, *map(int, p.Command), 0, 9]),
                     hs.sampled_from([-1, -1, -1, 0, 1, 2, 3, 4, 5]))
_TORQUE = hs.tuples(hs.just("torque"), hs.sampled_from([0, 1, 0, 1, 2]),
                    hs.tuples(*[hs.floats(-80.0, 80.0)] * 3), hs.integers(0, 255),
                    hs.sampled_from([True, True, False]))
_OPS = hs.one_of(
    _COMMAND, _TORQUE, _TORQUE,
    hs.tuples(hs.just("sync"), hs.integers(0, p.COUNTER_MASK)),
    hs.tuples(hs.just("tick")),
    hs.tuples(hs.just("inject"), hs.integers(0, 5),
              hs.sampled_from([int(f) for f in p.FaultCode if f]), hs.integers(0, 255)),
    hs.tuples(hs.just("measure"), hs.lists(hs.floats(-8.0, 8.0), min_size=6, max_size=6),
              hs.lists(hs.floats(-400.0, 400.0), min_size=6, max_size=6)),
)


def _run(api: dict[str, Any], ops: list[tuple[Any, ...]], steps: list[int],
         noise: float) -> list[object]:
    """What a bus of boards of one build sends and holds along ``ops``."""
    boards = _bus(api, noise)
    now = 0
    seen: list[object] = []
    for op, dt in zip(ops, steps, strict=True):
        now += dt
        kind = op[0]
        if kind == "command":
            for b in boards if op[2] < 0 else boards[op[2]:op[2] + 1]:
                b.command(op[1], now)
                seen.append(b.take_emcy())
        elif kind == "torque":
            seen.append(api["deliver_torque"](boards, op[1], op[2], op[3], op[4], now))
        elif kind == "sync":
            seen.append(api["answer_sync"](boards, op[1], now))
        elif kind == "tick":
            seen.append(api["tick_boards"](boards, now))
        elif kind == "inject":
            seen.append(boards[op[1]].inject(op[2], op[3]))
        else:
            api["measure"](boards, op[1], op[2])
        torques = api["applied_torques"](boards)
        seen.append(struct.pack("<6d", *torques))
        seen.append([b.status() for b in boards])
        seen.append([_fields(b) for b in boards])
    return seen


@needs_build("sim_joints.boardcore", boardcore.IMPLEMENTATION, boardcore.WHY)
@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(ops=hs.lists(_OPS, min_size=1, max_size=60), data=hs.data(),
       noise=hs.sampled_from([0.0, 2e-5]))
def test_the_compiled_board_core_is_its_interpreted_source_bit_for_bit(
        ops: list[tuple[Any, ...]], data: hs.DataObject, noise: float) -> None:
    """Compiled by scripts/build_compiled.py (CI builds it: there a missing build fails), a
    bus of boards must send the frames of its source and hold its state, along any
    conversation: commands to each board or all, TORQUE frames of every slot (saturating
    ones), SYNCs, ticks across watchdog and heartbeat times, injected faults and joint states
    beyond the wire's ranges."""
    assert TWIN, boardcore.WHY
    steps = data.draw(hs.lists(hs.sampled_from([0, 1, MS, MS, 7 * MS, 21 * MS, 150 * MS]),
                               min_size=len(ops), max_size=len(ops)))
    compiled_api = {name: getattr(boardcore, name) for name in boardcore.API}
    assert compiled_api["BoardCore"] is not boardcore.interpreted["BoardCore"]
    assert _run(compiled_api, ops, steps, noise) == _run(boardcore.interpreted, ops, steps,
                                                         noise)
