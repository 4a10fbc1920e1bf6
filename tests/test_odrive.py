"""ODrive CANSimple: golden bytes, the DBC against cantools, the link against emulated axes."""

from __future__ import annotations

import math
import struct
from typing import Any

import cantools
import pytest
from hypothesis import given
from hypothesis import strategies as st

from drivers import odrive as o
from drivers import odrive_dbc
from drivers.drive import GearedAxis, LinkState, stale_joints
from sim_joints.odrive_axis import OdriveAxis
from tdarc_hil.base.errors import ConfigError, DecodeError, EncodeError
from tdarc_hil.base.inputs import Table
from tests.helpers.drivebus import Wire, candump, cantools_describer

DB: Any = cantools.database.load_file(str(odrive_dbc.DBC_PATH))
MS = 1_000_000
NODES = (0, 1, 2)
RATIOS = (100.0, 100.0, 50.0)
f32 = st.floats(-1e6, 1e6, width=32)


def _config(**changes: Any) -> o.OdriveConfig:
    values: dict[str, Any] = {"node_ids": NODES, "axes": tuple(GearedAxis(r) for r in RATIOS)}
    values.update(changes)
    return o.OdriveConfig(**values)


# --------------------------------------------------------------------------------------
# golden bytes
# --------------------------------------------------------------------------------------

GOLDEN = [
    # node 1 << 5 | 0x07, requested state 8 = CLOSED_LOOP_CONTROL, u32 little-endian
    ("set-axis-state-closed", o.make_set_axis_state(1, o.AxisState.CLOSED_LOOP_CONTROL),
     0x027, "08 00 00 00"),
    # node 2, IDLE
    ("set-axis-state-idle", o.make_set_axis_state(2, o.AxisState.IDLE), 0x047, "01 00 00 00"),
    # node 0, Set_Input_Torque 1.5 N m = 0x3fc00000 float32
    ("input-torque", o.make_set_input_torque(0, 1.5), 0x00E, "00 00 c0 3f"),
    # the 8-byte form of ODrive's DBC: bytes 4-7 zero
    ("input-torque-8", o.make_set_input_torque(0, -2.0, length=8), 0x00E,
     "00 00 00 c0 00 00 00 00"),
    # node 3, torque control (1), passthrough (1)
    ("controller-mode", o.make_controller_mode(3), 0x06B, "01 00 00 00 01 00 00 00"),
    # node 63 (the highest), Clear_Errors, identify 0
    ("clear-errors-63", o.make_clear_errors(63), 0x7F8, "00"),
    # heartbeat: WATCHDOG_TIMER_EXPIRED (0x01000000), IDLE, result 0, trajectory done
    ("heartbeat", o.make_heartbeat(1, 0x01000000, o.AxisState.IDLE, 0, True), 0x021,
     "00 00 00 01 01 00 01 00"),
    # estimates: 0.25 turns, -4.0 turns/s
    ("estimates", o.make_encoder_estimates(2, 0.25, -4.0), 0x049,
     "00 00 80 3e 00 00 80 c0"),
]


@pytest.mark.parametrize(("frame", "can_id", "hex_bytes"), [g[1:] for g in GOLDEN],
                         ids=[g[0] for g in GOLDEN])
def test_golden_bytes(frame: tuple[int, bytes], can_id: int, hex_bytes: str) -> None:
    assert frame == (can_id, bytes.fromhex(hex_bytes))


def test_ids_are_node_shifted_by_five() -> None:
    assert o.message_id(5, o.Cmd.GET_ENCODER_ESTIMATES) == 5 << 5 | 9 == 0x0A9
    assert o.split_id(0x0A9) == (5, 9)


# --------------------------------------------------------------------------------------
# bad input
# --------------------------------------------------------------------------------------


@pytest.mark.parametrize(("call", "message"), [
    (lambda: o.message_id(64, o.Cmd.HEARTBEAT), "ODrive node id = 64 out of range [0, 63]"),
    (lambda: o.message_id(-1, o.Cmd.HEARTBEAT), "ODrive node id = -1 out of range [0, 63]"),
    (lambda: o.message_id(1, 32), "ODrive command id = 32 out of range [0, 31]"),
    (lambda: o.make_set_input_torque(0, math.nan),
     "Set_Input_Torque torque = nan N m out of range [-10000, 10000] N m"),
    (lambda: o.make_set_input_torque(0, 2e4),
     "Set_Input_Torque torque = 20000.0 N m out of range [-10000, 10000] N m"),
    (lambda: o.make_set_input_torque(0, 1.0, length=6),
     "Set_Input_Torque length = 6: must be 4 or 8 bytes"),
], ids=["node-64", "node-neg", "cmd-32", "torque-nan", "torque-big", "length-6"])
def test_encode_errors_name_the_value_and_the_limit(call: Any, message: str) -> None:
    with pytest.raises(EncodeError) as err:
        call()
    assert str(err.value) == message


@pytest.mark.parametrize(("can_id", "data", "message"), [
    (0x029, struct.pack("<ff", math.nan, 0.0),
     "ODrive Get_Encoder_Estimates frame 0x029: position = nan is not finite (the axis has"
     " no valid estimate?)"),
    (0x029, struct.pack("<ff", 0.0, math.inf),
     "ODrive Get_Encoder_Estimates frame 0x029: velocity = inf is not finite (the axis has"
     " no valid estimate?)"),
    (0x029, bytes(7), "ODrive Get_Encoder_Estimates frame 0x029 has 7 data bytes, expected 8"),
    (0x021, bytes(4), "ODrive Heartbeat frame 0x021 has 4 data bytes, expected 8"),
    (0x021, bytes([0, 0, 0, 0, 5, 0, 0, 0]),
     "ODrive Heartbeat frame 0x021: unknown axis state 5"),
    (0x03C, struct.pack("<f", 1.0) + bytes(2),
     "ODrive Get_Torques frame 0x03c has 6 data bytes, expected 8"),
], ids=["nan-pos", "inf-vel", "estimates-dlc7", "heartbeat-dlc4", "state-5", "torques-dlc6"])
def test_link_rejects_malformed_frames(can_id: int, data: bytes, message: str) -> None:
    link = o.OdriveLink(_config())
    with pytest.raises(DecodeError) as err:
        link.receive(can_id, data, 0)
    assert str(err.value) == message
    assert link.samples()[1] is None


def test_axis_rejects_a_torque_frame_of_the_wrong_length() -> None:
    axis = OdriveAxis(0, GearedAxis(), tau_max_nm=1.0)
    with pytest.raises(DecodeError, match=r"Set_Input_Torque frame 0x00e has 5 data bytes"):
        axis.receive(0x00E, bytes(5), 0)


# --------------------------------------------------------------------------------------
# the DBC: generated, and cantools reads what the codec writes
# --------------------------------------------------------------------------------------


def test_checked_in_dbc_is_the_generators_output() -> None:
    # after a change: python -m drivers.odrive_dbc > drivers/odrive.dbc
    assert odrive_dbc.DBC_PATH.read_text() == odrive_dbc.dbc_text()


#: Start bit, length and float-ness of the signals of ODrive's published CANSimple DBC
#: (odrive-cansimple.dbc of the ODrive repository) for the messages both use; held here as
#: facts, the file is not copied.
ODRIVE_PUBLISHED = {
    "Heartbeat": {"Axis_Error": (0, 32, False), "Axis_State": (32, 8, False)},
    "Set_Axis_State": {"Axis_Requested_State": (0, 32, False)},
    "Get_Encoder_Estimates": {"Pos_Estimate": (0, 32, True), "Vel_Estimate": (32, 32, True)},
    "Set_Input_Torque": {"Input_Torque": (0, 32, True)},
    "Set_Controller_Mode": {"Control_Mode": (0, 32, False), "Input_Mode": (32, 32, False)},
}


def test_dbc_agrees_with_odrives_published_signal_layout() -> None:
    for name, signals in ODRIVE_PUBLISHED.items():
        message = DB.get_message_by_name(f"Axis0_{name}")
        for signal, (start, length, is_float) in signals.items():
            sig = message.get_signal_by_name(signal)
            assert (sig.start, sig.length, sig.is_float, sig.byte_order) == (
                start, length, is_float, "little_endian"), f"{name}.{signal}"


@given(st.sampled_from(list(odrive_dbc.DBC_NODE_IDS)), f32, f32)
def test_estimates_agree_with_cantools(node: int, pos: float, vel: float) -> None:
    can_id, data = o.make_encoder_estimates(node, pos, vel)
    values = DB.decode_message(can_id, data)
    parsed = o.parse_encoder_estimates(can_id, data)
    assert (values["Pos_Estimate"], values["Vel_Estimate"]) == (parsed.pos_turns,
                                                                parsed.vel_turns_s) == (pos, vel)


@given(st.sampled_from(list(odrive_dbc.DBC_NODE_IDS)), st.floats(-1e4, 1e4, width=32))
def test_torque_agrees_with_cantools(node: int, tau: float) -> None:
    can_id, data = o.make_set_input_torque(node, tau)
    assert DB.decode_message(can_id, data) == {"Input_Torque": tau}
    assert DB.encode_message(can_id, {"Input_Torque": tau}) == data


@given(st.sampled_from(list(odrive_dbc.DBC_NODE_IDS)), st.integers(0, 0xFFFFFFFF),
       st.sampled_from(list(o.AxisState)), st.booleans())
def test_heartbeat_agrees_with_cantools(node: int, error: int, state: o.AxisState,
                                        done: bool) -> None:
    can_id, data = o.make_heartbeat(node, error, state, 0, done)
    values = DB.decode_message(can_id, data, decode_choices=False)
    beat = o.parse_heartbeat(can_id, data)
    assert (values["Axis_Error"], values["Axis_State"], values["Trajectory_Done_Flag"]) == (
        beat.axis_error, beat.axis_state, beat.trajectory_done) == (error, state, done)


def test_set_axis_state_agrees_with_cantools() -> None:
    can_id, data = o.make_set_axis_state(4, o.AxisState.CLOSED_LOOP_CONTROL)
    assert DB.decode_message(can_id, data) == {"Axis_Requested_State": "CLOSED_LOOP_CONTROL"}


# --------------------------------------------------------------------------------------
# the link against emulated axes, over python-can's virtual bus
# --------------------------------------------------------------------------------------


class Bench:
    """Three emulated axes and a link on one virtual bus; one ``step`` is one millisecond."""

    def __init__(self, wire: Wire, config: o.OdriveConfig) -> None:
        self.wire = wire
        self.link = o.OdriveLink(config, leg="right")
        self.axes = [OdriveAxis(n, a, tau_max_nm=2.0, encoder_rate_ms=config.encoder_rate_ms,
                                heartbeat_rate_ms=10, watchdog_timeout_s=0.02)
                     for n, a in zip(config.node_ids, config.axes, strict=True)]
        self.now_ns = 0
        self.counter = 0
        self.sending = True

    def step(self, tau_nm: tuple[float, ...] = (0.0, 0.0, 0.0), *, master: bool = True) -> None:
        wire, now = self.wire, self.now_ns
        for msg in wire.received(wire.drives):
            for axis in self.axes:
                axis.receive(msg.arbitration_id, bytes(msg.data), now)
        for axis in self.axes:
            wire.send(wire.drives, axis.tick(now), now)
        if master:
            for msg in wire.received(wire.master):
                self.link.receive(msg.arbitration_id, bytes(msg.data), now)
            out = self.link.poll(now) + self.link.begin_cycle(self.counter, now)  # after rx
            out += self.link.command(self.counter, tau_nm, now)
            wire.send(wire.master, out, now)
        self.counter = (self.counter + 1) & 0xFFFF
        self.now_ns += MS

    def run(self, ms: int, tau_nm: tuple[float, ...] = (0.0, 0.0, 0.0), **kw: Any) -> None:
        for _ in range(ms):
            self.step(tau_nm, **kw)


@pytest.fixture
def bench() -> Any:
    with Wire() as wire:
        yield Bench(wire, _config())


def test_arm_reaches_closed_loop_and_torque_arrives_joint_side(bench: Bench) -> None:
    bench.wire.send(bench.wire.master, bench.link.arm(0), 0)
    bench.run(30)
    assert bench.link.state is LinkState.ARMED
    assert [a.state for a in bench.axes] == [o.AxisState.CLOSED_LOOP_CONTROL] * 3
    bench.run(2, (10.0, -20.0, 5.0))
    # joint 10 N m through 100:1 is 0.1 N m on the motor; float32 rounding only
    assert [a.applied_torque() for a in bench.axes] == pytest.approx([10.0, -20.0, 5.0],
                                                                     rel=1e-6)
    assert [a.input_torque_nm for a in bench.axes] == pytest.approx([0.1, -0.2, 0.1], rel=1e-6)


def test_estimates_become_joint_samples_after_the_gear(bench: Bench) -> None:
    for axis, q in zip(bench.axes, (0.5, -1.0, 0.25), strict=True):
        axis.set_joint_state(q, 2 * q)
    bench.run(3)
    samples = bench.link.samples()
    assert [s.q_rad for s in samples if s] == pytest.approx([0.5, -1.0, 0.25], abs=1e-5)
    assert [s.dq_rad_s for s in samples if s] == pytest.approx([1.0, -2.0, 0.5], abs=1e-5)
    assert all(s is not None and s.counter is None for s in samples)
    # no SYNC: freshness is age; the estimates of the last millisecond are fresh
    assert stale_joints(bench.link, bench.counter, bench.now_ns, 2 * MS) == []
    assert stale_joints(bench.link, bench.counter, bench.now_ns + 5 * MS, 2 * MS) == [0, 1, 2]


def test_disarm_zeroes_the_torque_then_idles_every_axis(bench: Bench) -> None:
    bench.wire.send(bench.wire.master, bench.link.arm(0), 0)
    bench.run(30, (10.0, 10.0, 10.0))
    out = bench.link.disarm(bench.now_ns)
    assert [o.split_id(i)[1] for i, _ in out] == [o.Cmd.SET_INPUT_TORQUE] * 3 + [
        o.Cmd.SET_AXIS_STATE] * 3
    assert all(struct.unpack_from("<f", d)[0] == 0.0 for _, d in out[:3])
    bench.wire.send(bench.wire.master, out, bench.now_ns)
    bench.run(1, (10.0, 10.0, 10.0))
    assert [a.state for a in bench.axes] == [o.AxisState.IDLE] * 3
    assert [a.applied_torque() for a in bench.axes] == [0.0, 0.0, 0.0]
    bench.run(20)
    assert bench.link.state is LinkState.DISARMED


def test_the_axis_watchdog_idles_it_and_the_link_reports_the_error(bench: Bench) -> None:
    bench.wire.send(bench.wire.master, bench.link.arm(0), 0)
    bench.run(30, (10.0, 10.0, 10.0))
    bench.run(25, master=False)  # the master stops: no command for 25 ms > 20 ms
    assert all(a.state is o.AxisState.IDLE for a in bench.axes)
    assert all(a.applied_torque() == 0.0 for a in bench.axes)
    bench.run(12)
    states = [bench.link.state]
    faults = bench.link.take_faults()
    assert faults[0].message == ("right joint 0 (ODrive node 0): axis error 0x01000000"
                                 " (WATCHDOG_TIMER_EXPIRED), axis IDLE")
    # clear, then arm again
    bench.wire.send(bench.wire.master, bench.link.clear(bench.now_ns), bench.now_ns)
    bench.run(20)
    states.append(bench.link.state)
    bench.wire.send(bench.wire.master, bench.link.arm(bench.now_ns), bench.now_ns)
    bench.run(20)
    states.append(bench.link.state)
    assert states == [LinkState.FAULT, LinkState.DISARMED, LinkState.ARMED]


def test_a_drive_fault_idles_the_other_axes(bench: Bench) -> None:
    bench.wire.send(bench.wire.master, bench.link.arm(0), 0)
    bench.run(30, (10.0, 10.0, 10.0))
    bench.axes[1].inject_fault(o.OdriveError.DC_BUS_UNDER_VOLTAGE)
    bench.run(15, (10.0, 10.0, 10.0))
    assert bench.link.state is LinkState.FAULT
    assert [a.state for a in bench.axes] == [o.AxisState.IDLE] * 3
    assert "DC_BUS_UNDER_VOLTAGE" in bench.link.take_faults()[0].message


def test_arming_times_out_when_an_axis_refuses(bench: Bench) -> None:
    bench.axes[2].error = int(o.OdriveError.BAD_CONFIG)  # an axis with an error stays IDLE
    bench.wire.send(bench.wire.master, bench.link.arm(0), 0)
    bench.run(1100)
    faults = bench.link.take_faults()
    assert bench.link.state is LinkState.FAULT
    assert "axis error 0x00000010 (BAD_CONFIG)" in faults[0].message


def test_setup_transcript_decodes_through_the_dbc(bench: Bench) -> None:
    bench.wire.send(bench.wire.master, bench.link.arm(0), 0)
    bench.run(12, (1.0, 1.0, 1.0))
    text = candump(bench.wire.log, cantools_describer(DB), limit=24)
    assert "Axis0_Set_Axis_State Axis_Requested_State=CLOSED_LOOP_CONTROL" in text
    assert "Axis2_Heartbeat Axis_Error=0 Axis_State=CLOSED_LOOP_CONTROL" in text


# --------------------------------------------------------------------------------------
# config
# --------------------------------------------------------------------------------------


def _load(**keys: Any) -> o.OdriveConfig:
    table = {"node_ids": [0, 1, 2], "gear_ratio": [100, 100, 50], **keys}
    return o.load_config(Table(table, "leg.toml", "legs[0].odrive"), 3, 0.001)


def test_config_reads_the_keys() -> None:
    cfg = _load(sign=[1, -1, 1], encoder_rate_ms=1, torque_bytes=8)
    assert cfg.node_ids == (0, 1, 2)
    assert cfg.axes[1] == GearedAxis(100.0, -1)
    assert cfg.torque_bytes == 8


@pytest.mark.parametrize(("keys", "message"), [
    ({"node_ids": [0, 1, 64]},
     "leg.toml: legs[0].odrive.node_ids = [0, 1, 64]: node id 64 out of range [0, 63]"),
    ({"node_ids": [0, 1, 1]},
     "leg.toml: legs[0].odrive.node_ids = [0, 1, 1]: node ids must differ (one per drive)"),
    ({"node_ids": [0, 1]},
     "leg.toml: legs[0].odrive.node_ids = [0, 1]: must be a list of 3 integers (one per joint)"),
    ({"gear_ratio": [100, 0, 50]},
     "leg.toml: legs[0].odrive.gear_ratio[1] = 0: must be > 0"),
    ({"encoder_rate_ms": 10},
     "leg.toml: legs[0].odrive.encoder_rate_ms = 10: estimates every 10 ms are older than two"
     " control periods (2 ms); set axis.config.can.encoder_msg_rate_ms to the control period"),
    ({"watchdog_timeout_s": 0.002},
     "leg.toml: legs[0].odrive.watchdog_timeout_s = 0.002: below three control periods"
     " (0.003 s): one late cycle would idle the axis"),
    ({"torque_bytes": 6}, "leg.toml: legs[0].odrive.torque_bytes = 6: must be 4 or 8"),
    ({"encoder_rate": 1}, "leg.toml: legs[0].odrive.encoder_rate = 1: unknown key; did you"
                          " mean encoder_rate_ms?"),
], ids=["id-64", "id-twice", "ids-short", "ratio-0", "rate-slow", "watchdog-short",
        "torque-bytes", "typo"])
def test_config_errors_name_key_value_and_limit(keys: dict[str, Any], message: str) -> None:
    with pytest.raises(ConfigError) as err:
        _load(**keys)
    assert str(err.value) == message
