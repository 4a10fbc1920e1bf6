"""The joint-board codec: golden bytes, round trips, and the errors a user sees."""

from __future__ import annotations

import math

import pytest
from hypothesis import given
from hypothesis import strategies as st

from drivers import protocol as p
from drivers.protocol import (
    BoardState,
    Command,
    CommandFrame,
    DecodedFrame,
    EmcyFrame,
    FaultCode,
    HeartbeatFrame,
    StateFrame,
    StatusBits,
    SyncFrame,
    TorqueFrame,
)
from tdarc_hil.base.errors import DecodeError, EncodeError

S = StatusBits

# (id, frame built by the codec, expected id, expected bytes, decoded frame)
GOLDEN: list[tuple[str, tuple[int, bytes], int, str, DecodedFrame]] = [
    # ARM broadcast: command 1, node 0 = every board
    ("command-arm-all", p.make_command_frame(Command.ARM), 0x000, "01 00",
     CommandFrame(Command.ARM, 0)),
    # CLEAR_FAULT (3) addressed to node 3
    ("command-clear-3", p.make_command_frame(Command.CLEAR_FAULT, 3), 0x000, "03 03",
     CommandFrame(Command.CLEAR_FAULT, 3)),
    # SYNC counter 0x1234, little-endian
    ("sync-1234", p.make_sync_frame(0x1234), 0x080, "34 12", SyncFrame(0x1234)),
    # SYNC counter at its wrap point 65535
    ("sync-max", p.make_sync_frame(0xFFFF), 0x080, "ff ff", SyncFrame(0xFFFF)),
    # EMCY of node 2: OVER_CURRENT 0x0010, state FAULT 2, detail 7
    ("emcy-2", p.make_emcy_frame(2, FaultCode.OVER_CURRENT, BoardState.FAULT, 7), 0x082,
     "10 00 02 07", EmcyFrame(2, FaultCode.OVER_CURRENT, BoardState.FAULT, 7)),
    # EMCY of node 1: watchdog, state WATCHDOG_TIMEOUT 3
    ("emcy-1-watchdog",
     p.make_emcy_frame(1, FaultCode.WATCHDOG_TIMEOUT, BoardState.WATCHDOG_TIMEOUT), 0x081,
     "01 00 03 00", EmcyFrame(1, FaultCode.WATCHDOG_TIMEOUT, BoardState.WATCHDOG_TIMEOUT, 0)),
    # STATE node 1: q 1.0 rad = 1_000_000 = 0x0f4240, dq -3 rad/s = -1500 = 0xfa24,
    # counter 0x0102, status ENABLED|SATURATED = 0x09
    ("state-1", p.make_state_frame(1, 1.0, -3.0, 0x0102, S.ENABLED | S.SATURATED), 0x181,
     "40 42 0f 24 fa 02 01 09", StateFrame(1, 1.0, -3.0, 0x0102, S.ENABLED | S.SATURATED)),
    # STATE node 3: q -pi = -3141593 = 0xd01027 (int24), dq 40 rad/s = 20000 = 0x4e20,
    # counter 0xffff, status FAULT|WATCHDOG = 0x06
    ("state-3-minus-pi", p.make_state_frame(3, -math.pi, 40.0, 0xFFFF, S.FAULT | S.WATCHDOG),
     0x183, "27 10 d0 20 4e ff ff 06",
     StateFrame(3, -3.141593, 40.0, 0xFFFF, S.FAULT | S.WATCHDOG)),
    # STATE node 127 at the ends of the ranges: q +8.388607 = 0x7fffff, dq -65.536 = 0x8000,
    # every defined status bit (0x1f)
    ("state-127-limits", p.make_state_frame(127, 8.388607, -65.536, 0, 0x1F), 0x1FF,
     "ff ff 7f 00 80 00 00 1f", StateFrame(127, 8.388607, -65.536, 0, S(0x1F))),
    # TORQUE slot 0: 10 N m = 2000 = 0x07d0, -20.5 N m = -4100 = 0xeffc, 0; counter 0x1234
    # sends its low byte 0x34; flags ENABLE
    ("torque-0", p.make_torque_frame(0, (10.0, -20.5, 0.0), 0x1234, enable=True), 0x200,
     "d0 07 fc ef 00 00 34 01", TorqueFrame(0, (10.0, -20.5, 0.0), 0x34, True)),
    # TORQUE slot 1 at the ends of the range: +163.835 = 0x7fff, -163.84 = 0x8000,
    # one LSB 0.005 = 0x0001; counter 0xff; disabled
    ("torque-1-limits", p.make_torque_frame(1, (163.835, -163.84, 0.005), 0xFF, enable=False),
     0x201, "ff 7f 00 80 01 00 ff 00", TorqueFrame(1, (163.835, -163.84, 0.005), 0xFF, False)),
    # HEARTBEAT node 3: state FAULT 2, seq 7, fault ENCODER 0x0020
    ("heartbeat-3", p.make_heartbeat_frame(3, BoardState.FAULT, 7, FaultCode.ENCODER), 0x703,
     "02 07 20 00", HeartbeatFrame(3, BoardState.FAULT, 7, FaultCode.ENCODER)),
    # HEARTBEAT node 127: ENABLED 1, seq 255, no fault
    ("heartbeat-127", p.make_heartbeat_frame(127, BoardState.ENABLED, 255), 0x77F,
     "01 ff 00 00", HeartbeatFrame(127, BoardState.ENABLED, 255, FaultCode.NONE)),
]


@pytest.mark.parametrize(
    ("built", "can_id", "hexbytes"),
    [(g[1], g[2], g[3]) for g in GOLDEN],
    ids=[g[0] for g in GOLDEN],
)
def test_golden_encode(built: tuple[int, bytes], can_id: int, hexbytes: str) -> None:
    assert built == (can_id, bytes.fromhex(hexbytes))


def _assert_frames_close(got: DecodedFrame, want: DecodedFrame) -> None:
    assert type(got) is type(want)
    if isinstance(got, StateFrame) and isinstance(want, StateFrame):
        assert (got.node_id, got.counter, got.status) == (want.node_id, want.counter, want.status)
        assert got.q_rad == pytest.approx(want.q_rad, abs=1e-9)
        assert got.dq_rad_s == pytest.approx(want.dq_rad_s, abs=1e-9)
    elif isinstance(got, TorqueFrame) and isinstance(want, TorqueFrame):
        assert (got.leg_slot, got.counter8, got.enable) == (
            want.leg_slot, want.counter8, want.enable)
        assert got.tau_nm == pytest.approx(want.tau_nm, abs=1e-9)
    else:
        assert got == want


@pytest.mark.parametrize(
    ("can_id", "hexbytes", "expected"),
    [(g[2], g[3], g[4]) for g in GOLDEN],
    ids=[g[0] for g in GOLDEN],
)
def test_golden_decode(can_id: int, hexbytes: str, expected: DecodedFrame) -> None:
    _assert_frames_close(p.decode(can_id, bytes.fromhex(hexbytes)), expected)


def test_decoded_codes_are_enums_not_ints() -> None:
    hb = p.decode(0x703, bytes.fromhex("02 07 20 00"))
    assert isinstance(hb, HeartbeatFrame)
    assert hb.state is BoardState.FAULT
    assert hb.fault is FaultCode.ENCODER
    st_ = p.decode(0x181, bytes.fromhex("40 42 0f 24 fa 02 01 09"))
    assert isinstance(st_, StateFrame)
    assert isinstance(st_.status, StatusBits)
    assert S.SATURATED in st_.status
    assert S.FAULT not in st_.status


def test_frames_are_frozen() -> None:
    frame = SyncFrame(1)
    with pytest.raises(AttributeError):
        frame.counter = 2  # type: ignore[misc]


def test_scalings_cover_the_robot() -> None:
    pos, vel, tau = p.SCALES["Position"], p.SCALES["Velocity"], p.SCALES["Torque"]
    assert pos.lsb <= 20e-6
    assert pos.minimum < -math.pi
    assert pos.maximum > math.pi
    assert vel.minimum <= -40.0
    assert vel.maximum >= 40.0
    assert tau.lsb <= 0.005
    assert tau.minimum <= -100.0
    assert tau.maximum >= 100.0


# --------------------------------------------------------------------------------------
# Encode errors: named signal, value and limit; never wrap or clip
# --------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("build", "message"),
    [
        (lambda: p.make_torque_frame(0, (1.0, 170.0, 2.0), 0, enable=True),
         "torque slot 1 = 170.0 N m out of range [-163.84, 163.835] N m"),
        (lambda: p.make_torque_frame(0, (-163.845, 0.0, 0.0), 0, enable=True),
         "torque slot 0 = -163.845 N m out of range [-163.84, 163.835] N m"),
        (lambda: p.make_torque_frame(0, (0.0, 0.0, math.inf), 0, enable=True),
         "torque slot 2 = inf is not a finite number in N m"),
        (lambda: p.make_torque_frame(0, (0.0, 0.0), 0, enable=True),
         "torque frame needs 3 setpoints, got 2"),
        (lambda: p.make_torque_frame(16, (0.0, 0.0, 0.0), 0, enable=True),
         "leg slot = 16 out of range [0, 15]"),
        (lambda: p.make_torque_frame(0, (0.0, 0.0, 0.0), 65536, enable=True),
         "torque cycle counter = 65536 out of range [0, 65535]"),
        (lambda: p.make_state_frame(1, 9.0, 0.0, 0),
         "position = 9.0 rad out of range [-8.388608, 8.388607] rad"),
        (lambda: p.make_state_frame(1, math.nan, 0.0, 0),
         "position = nan is not a finite number in rad"),
        (lambda: p.make_state_frame(1, 0.0, -70.0, 0),
         "velocity = -70.0 rad/s out of range [-65.536, 65.534] rad/s"),
        (lambda: p.make_state_frame(0, 0.0, 0.0, 0), "node id = 0 out of range [1, 127]"),
        (lambda: p.make_state_frame(128, 0.0, 0.0, 0), "node id = 128 out of range [1, 127]"),
        (lambda: p.make_state_frame(1, 0.0, 0.0, -1),
         "state counter = -1 out of range [0, 65535]"),
        (lambda: p.make_state_frame(1, 0.0, 0.0, 0, 0x20),
         "status = 32 has reserved bits set (allowed mask 0x1f)"),
        (lambda: p.make_sync_frame(0x10000), "sync counter = 65536 out of range [0, 65535]"),
        (lambda: p.make_heartbeat_frame(1, BoardState.ENABLED, 256),
         "heartbeat sequence = 256 out of range [0, 255]"),
        (lambda: p.make_command_frame(Command.ARM, 128), "node id = 128 out of range [0, 127]"),
        (lambda: p.make_emcy_frame(1, 7),  # type: ignore[arg-type]
         "fault = 7 is not a FaultCode"),
    ],
    ids=[
        "torque-over", "torque-under-half-lsb", "torque-inf", "torque-two-setpoints",
        "leg-slot", "torque-counter", "position-over", "position-nan", "velocity-under",
        "node-0", "node-128", "counter-negative", "status-reserved", "sync-counter",
        "heartbeat-seq", "command-node", "emcy-code-not-enum",
    ],
)
def test_encode_errors_name_signal_value_and_limit(
    build: object, message: str
) -> None:
    assert callable(build)
    with pytest.raises(EncodeError) as info:
        build()
    assert str(info.value) == message


def test_torque_rounds_to_nearest_lsb_at_the_edge() -> None:
    # 163.8374 N m rounds to 32767 (in range); 163.8376 rounds to 32768 (out): no clip.
    assert p.make_torque_frame(0, (163.8374, 0, 0), 0, enable=True)[1][:2] == b"\xff\x7f"
    with pytest.raises(EncodeError, match=r"torque slot 0 = 163\.8376 N m out of range"):
        p.make_torque_frame(0, (163.8376, 0, 0), 0, enable=True)


def test_numpy_setpoints_encode_like_floats() -> None:
    np = pytest.importorskip("numpy")
    assert p.make_torque_frame(0, np.array([10.0, -20.5, 0.0]), 0x1234, enable=True) == (
        p.make_torque_frame(0, (10.0, -20.5, 0.0), 0x1234, enable=True)
    )


# --------------------------------------------------------------------------------------
# Decode errors
# --------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("can_id", "hexbytes", "flags", "message"),
    [
        (0x181, "40 42 0f 24 fa 02 01", {}, "STATE frame 0x181 has 7 data bytes, expected 8"),
        (0x080, "", {}, "SYNC frame 0x080 has 0 data bytes, expected 2"),
        (0x703, "02 07 20 00 00", {}, "HEARTBEAT frame 0x703 has 5 data bytes, expected 4"),
        (0x181, "", {"is_rtr": True},
         "remote (RTR) STATE frame 0x181 is not used by the protocol"),
        (0x004, "00 00 00 00 00 00 00 00", {"is_error": True},
         "error frame (id 0x4) is not a protocol frame"),
        (0x181, "40 42 0f 24 fa 02 01 09", {"is_extended": True},
         "extended (29-bit) id 0x00000181 is not part of the protocol"),
        (0x181, "40 42 0f 24 fa 02 01 09", {"is_fd": True},
         "CAN FD frame 0x181 is not part of the protocol"),
        (0x300, "00", {}, "unknown id 768: not a frame of the joint-board protocol"),
        (0x180, "00 00 00 00 00 00 00 00", {},
         "unknown id 384: not a frame of the joint-board protocol"),
        (0x800, "00", {}, "id 0x800 does not fit an 11-bit standard identifier"),
        (0x181, "00" * 12, {}, "STATE frame 0x181 has 12 data bytes, classic CAN carries 8"),
        (0x181, "40 42 0f 24 fa 02 01 29", {},
         "STATE frame 0x181: reserved status bits set (0x29)"),
        (0x200, "00 00 00 00 00 00 00 03", {},
         "TORQUE frame 0x200: reserved flag bits set (0x03)"),
        (0x703, "04 00 00 00", {}, "HEARTBEAT frame 0x703: unknown board state 4 (0x4)"),
        (0x082, "99 00 02 00", {}, "EMCY frame 0x082: unknown fault code 153 (0x99)"),
        (0x000, "09 00", {}, "COMMAND frame 0x000: unknown command 9 (0x9)"),
        (0x000, "01 80", {}, "COMMAND frame 0x000: node id 128 above 127"),
    ],
    ids=[
        "short-state", "empty-sync", "long-heartbeat", "rtr", "error-frame", "extended",
        "fd", "unknown-id", "state-base-node-0", "id-over-11-bits", "nine-plus-bytes",
        "status-reserved", "flags-reserved", "unknown-state", "unknown-fault",
        "unknown-command", "command-node-128",
    ],
)
def test_decode_errors(can_id: int, hexbytes: str, flags: dict[str, bool], message: str) -> None:
    with pytest.raises(DecodeError) as info:
        p.decode(can_id, bytes.fromhex(hexbytes), **flags)
    assert str(info.value) == message


def test_frame_name() -> None:
    assert p.frame_name(0x183) == "STATE"
    assert p.frame_name(0x080) == "SYNC"
    assert p.frame_name(0x081) == "EMCY"
    assert p.frame_name(0x300) is None


# --------------------------------------------------------------------------------------
# Round trips
# --------------------------------------------------------------------------------------

nodes = st.integers(p.NODE_ID_MIN, p.NODE_ID_MAX)
counters = st.integers(0, p.COUNTER_MASK)


def _phys(key: str) -> st.SearchStrategy[float]:
    s = p.SCALES[key]
    # Stay half an LSB inside the range so that rounding cannot leave it.
    return st.floats(s.minimum + s.lsb / 2, s.maximum - s.lsb / 2)


@given(nodes, _phys("Position"), _phys("Velocity"), counters, st.integers(0, 0x1F))
def test_state_round_trip(node: int, q: float, dq: float, counter: int, status: int) -> None:
    frame = p.decode(*p.make_state_frame(node, q, dq, counter, status))
    assert isinstance(frame, StateFrame)
    assert frame.node_id == node
    assert frame.counter == counter
    assert frame.status == status
    assert abs(frame.q_rad - q) <= 0.5e-6 + 1e-12
    assert abs(frame.dq_rad_s - dq) <= 0.001 + 1e-12


@given(nodes, st.floats(-p.SCALES["Position"].maximum, p.SCALES["Position"].maximum),
       st.floats(p.SCALES["Velocity"].minimum, p.SCALES["Velocity"].maximum), counters,
       st.integers(0, 0x1F))
def test_the_boards_state_encoder_builds_the_checked_encoders_frame(
    node: int, q: float, dq: float, counter: int, status: int
) -> None:
    """Over the whole range a board holds its fields in, its end points included."""
    assert p.make_state_frame_in_range(node, q, dq, counter, status) == p.make_state_frame(
        node, q, dq, counter, status)


@given(
    st.integers(0, p.MAX_LEG_SLOTS - 1),
    st.tuples(_phys("Torque"), _phys("Torque"), _phys("Torque")),
    counters,
    st.booleans(),
)
def test_torque_round_trip(
    slot: int, tau: tuple[float, float, float], counter: int, enable: bool
) -> None:
    frame = p.decode(*p.make_torque_frame(slot, tau, counter, enable=enable))
    assert isinstance(frame, TorqueFrame)
    assert frame.leg_slot == slot
    assert frame.counter8 == counter & 0xFF
    assert frame.enable is enable
    for got, want in zip(frame.tau_nm, tau, strict=True):
        assert abs(got - want) <= 0.0025 + 1e-12


@given(
    nodes, st.sampled_from(BoardState), st.integers(0, 255), st.sampled_from(FaultCode)
)
def test_heartbeat_round_trip(node: int, state: BoardState, seq: int, fault: FaultCode) -> None:
    assert p.decode(*p.make_heartbeat_frame(node, state, seq, fault)) == HeartbeatFrame(
        node, state, seq, fault
    )


@given(nodes, st.sampled_from(FaultCode), st.sampled_from(BoardState), st.integers(0, 255))
def test_emcy_round_trip(node: int, fault: FaultCode, state: BoardState, detail: int) -> None:
    assert p.decode(*p.make_emcy_frame(node, fault, state, detail)) == EmcyFrame(
        node, fault, state, detail
    )


@given(st.sampled_from(Command), st.integers(0, p.NODE_ID_MAX))
def test_command_round_trip(command: Command, node: int) -> None:
    assert p.decode(*p.make_command_frame(command, node)) == CommandFrame(command, node)


@given(counters)
def test_sync_round_trip(counter: int) -> None:
    assert p.decode(*p.make_sync_frame(counter)) == SyncFrame(counter)


@given(
    st.floats(allow_nan=True, allow_infinity=True)
    .filter(lambda v: not (-163.845 < v < 163.8375))
)
def test_any_torque_outside_the_range_is_refused(value: float) -> None:
    with pytest.raises(EncodeError, match="torque slot 2"):
        p.make_torque_frame(0, (0.0, 0.0, value), 0, enable=True)
