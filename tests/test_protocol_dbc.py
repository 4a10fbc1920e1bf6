"""The DBC contract: cantools reads the traffic exactly as the hot-path codec does."""

from __future__ import annotations

import subprocess
import sys
from typing import Any

import cantools
import pytest
from hypothesis import given
from hypothesis import strategies as st

from drivers import dbc
from drivers import protocol as p
from drivers.protocol import BoardState, Command, FaultCode, StateFrame, TorqueFrame

DB: Any = cantools.database.load_file(str(dbc.DBC_PATH))

POS, VEL, TAU = p.SCALES["Position"], p.SCALES["Velocity"], p.SCALES["Torque"]
nodes = st.sampled_from(list(dbc.DBC_NODE_IDS))
slots = st.sampled_from(list(dbc.DBC_LEG_SLOTS))
counters = st.integers(0, p.COUNTER_MASK)
STATUS_SIGNALS = ("Enabled", "Fault", "Watchdog", "Saturated", "StaleSetpoint")


def _phys(s: p.Scaling) -> st.SearchStrategy[float]:
    return st.floats(s.minimum + s.lsb / 2, s.maximum - s.lsb / 2)


def test_checked_in_dbc_is_the_generators_output() -> None:
    # A protocol change must be followed by `python -m drivers.dbc > drivers/joint_board.dbc`.
    assert dbc.DBC_PATH.read_text() == dbc.dbc_text()


def test_dbc_has_a_message_for_every_protocol_id_it_covers() -> None:
    expected = {p.COMMAND_ID, p.SYNC_ID}
    for node in dbc.DBC_NODE_IDS:
        expected |= {p.EMCY_BASE + node, p.STATE_BASE + node, p.HEARTBEAT_BASE + node}
    expected |= {p.TORQUE_BASE + slot for slot in dbc.DBC_LEG_SLOTS}
    assert {m.frame_id for m in DB.messages} == expected
    for message in DB.messages:
        assert p.frame_name(message.frame_id) == message.name.split("_")[0]
        assert not message.is_extended_frame
        assert message.comment


def test_dbc_signals_carry_units_ranges_and_comments() -> None:
    state = DB.get_message_by_name("STATE_1")
    position = state.get_signal_by_name("Position")
    assert (position.scale, position.unit) == (POS.lsb, "rad")
    assert (position.minimum, position.maximum) == (POS.minimum, POS.maximum)
    velocity = state.get_signal_by_name("Velocity")
    assert (velocity.scale, velocity.unit) == (VEL.lsb, "rad/s")
    torque = DB.get_message_by_name("TORQUE_0").get_signal_by_name("Torque1")
    assert (torque.scale, torque.unit, torque.minimum, torque.maximum) == (
        TAU.lsb, "N.m", TAU.minimum, TAU.maximum)
    for message in DB.messages:
        for signal in message.signals:
            assert signal.comment, f"{message.name}.{signal.name} has no comment"


# --------------------------------------------------------------------------------------
# codec bytes -> cantools values, and cantools bytes -> codec values, per frame type
# --------------------------------------------------------------------------------------


@given(nodes, _phys(POS), _phys(VEL), counters, st.integers(0, 0x1F))
def test_state_agrees_with_dbc(node: int, q: float, dq: float, counter: int, status: int) -> None:
    can_id, data = p.make_state_frame(node, q, dq, counter, status)
    values = DB.decode_message(can_id, data)
    assert abs(values["Position"] - q) <= POS.lsb
    assert abs(values["Velocity"] - dq) <= VEL.lsb
    assert values["Counter"] == counter
    assert [values[name] for name in STATUS_SIGNALS] == [(status >> i) & 1 for i in range(5)]
    # and back: cantools' encoding of the physical values decodes to the same frame
    again = p.decode(can_id, DB.encode_message(can_id, values))
    assert isinstance(again, StateFrame)
    assert abs(again.q_rad - q) <= POS.lsb
    assert abs(again.dq_rad_s - dq) <= VEL.lsb
    assert (again.counter, int(again.status)) == (counter, status)


@given(slots, st.tuples(_phys(TAU), _phys(TAU), _phys(TAU)), counters, st.booleans())
def test_torque_agrees_with_dbc(
    slot: int, tau: tuple[float, float, float], counter: int, enable: bool
) -> None:
    can_id, data = p.make_torque_frame(slot, tau, counter, enable=enable)
    values = DB.decode_message(can_id, data)
    for i in range(3):
        assert abs(values[f"Torque{i}"] - tau[i]) <= TAU.lsb
    assert values["Counter8"] == counter & 0xFF
    assert values["Enable"] == int(enable)
    again = p.decode(can_id, DB.encode_message(can_id, values))
    assert isinstance(again, TorqueFrame)
    assert again.tau_nm == pytest.approx(tau, abs=TAU.lsb)
    assert (again.counter8, again.enable) == (counter & 0xFF, enable)


@given(nodes, st.sampled_from(BoardState), st.integers(0, 255), st.sampled_from(FaultCode))
def test_heartbeat_agrees_with_dbc(
    node: int, state: BoardState, seq: int, fault: FaultCode
) -> None:
    can_id, data = p.make_heartbeat_frame(node, state, seq, fault)
    values = DB.decode_message(can_id, data)
    assert (values["BoardState"], values["Seq"], values["FaultCode"]) == (
        state.name, seq, fault.name)
    assert DB.encode_message(can_id, values) == data


@given(nodes, st.sampled_from(FaultCode), st.sampled_from(BoardState), st.integers(0, 255))
def test_emcy_agrees_with_dbc(node: int, fault: FaultCode, state: BoardState, detail: int) -> None:
    can_id, data = p.make_emcy_frame(node, fault, state, detail)
    values = DB.decode_message(can_id, data)
    assert (values["FaultCode"], values["BoardState"], values["Detail"]) == (
        fault.name, state.name, detail)
    assert DB.encode_message(can_id, values) == data


@given(st.sampled_from(Command), st.integers(0, p.NODE_ID_MAX))
def test_command_agrees_with_dbc(command: Command, node: int) -> None:
    can_id, data = p.make_command_frame(command, node)
    values = DB.decode_message(can_id, data)
    assert (values["Command"], values["NodeId"]) == (command.name, node)
    assert DB.encode_message(can_id, values) == data


@given(counters)
def test_sync_agrees_with_dbc(counter: int) -> None:
    can_id, data = p.make_sync_frame(counter)
    assert DB.decode_message(can_id, data) == {"Counter": counter}
    assert DB.encode_message(can_id, {"Counter": counter}) == data


def test_cantools_decode_reads_candump_log_lines() -> None:
    # What `candump -L vcan0 | python -m cantools decode drivers/joint_board.dbc` shows.
    cycle = [
        p.make_sync_frame(7),
        p.make_state_frame(2, -1.2, 0.5, 7, p.StatusBits.ENABLED),
        p.make_torque_frame(0, (1.5, -2.0, 0.25), 7, enable=True),
        p.make_heartbeat_frame(2, BoardState.ENABLED, 3),
    ]
    log = "".join(
        f"(1700000000.{i:06d}) vcan0 {can_id:03X}#{data.hex().upper()}\n"
        for i, (can_id, data) in enumerate(cycle)
    )
    out = subprocess.run(
        [sys.executable, "-m", "cantools", "decode", "--single-line", str(dbc.DBC_PATH)],
        input=log, capture_output=True, text=True, check=True, timeout=60,
    ).stdout
    lines = out.splitlines()
    assert "SYNC(Counter: 7)" in lines[0]
    assert "STATE_2(Position: -1.2 rad, Velocity: 0.5 rad/s, Counter: 7, Enabled: 1" in lines[1]
    assert "TORQUE_0(Torque0: 1.5 N.m, Torque1: -2.0 N.m, Torque2: 0.25 N.m" in lines[2]
    assert "HEARTBEAT_2(BoardState: ENABLED, Seq: 3, FaultCode: NONE)" in lines[3]
