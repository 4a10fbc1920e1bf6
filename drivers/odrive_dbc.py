"""Generate ``drivers/odrive.dbc`` from :mod:`drivers.odrive`'s message table.

The messages the ODrive link uses, for node ids :data:`DBC_NODE_IDS`, named as ODrive's own
DBC names them (``Axis0_Heartbeat``, ``Axis0_Get_Encoder_Estimates``...), with the bit
positions written from the byte layout of :mod:`drivers.odrive`'s docstring, independently of
its ``struct`` formats; ``tests/test_odrive.py`` proves the two agree and that the checked-in
file is this generator's output. Regenerate with::

    python -m drivers.odrive_dbc > drivers/odrive.dbc

    candump -L can0 | python -m cantools decode drivers/odrive.dbc
"""

from __future__ import annotations

import sys
from collections import OrderedDict
from enum import IntEnum
from pathlib import Path
from typing import Any, Final

from drivers import odrive as o
from drivers.dbc import _signal, text_of
from tdarc_hil.base.extras import require

#: Node ids (axes) that get their own messages in the DBC.
DBC_NODE_IDS: Final = range(6)
DBC_PATH: Final = Path(__file__).resolve().parent / "odrive.dbc"
_MASTER: Final = "DAEMON"


def _choices(enum: type[IntEnum]) -> OrderedDict[int, Any]:
    return OrderedDict((int(m), m.name) for m in enum)


def _float(name: str, start: int, unit: str, comment: str, to: list[str]) -> Any:
    return _signal(name, start, 32, is_float=True, unit=unit, comment=comment, receivers=to)


def _messages(node: int) -> list[Any]:
    from cantools.database.can import Message

    axis, master = [f"ODRIVE_AXIS{node}"], [_MASTER]

    def msg(cmd: o.Cmd, name: str, length: int, signals: list[Any], senders: list[str],
            comment: str, cycle_time: int | None = None) -> Any:
        return Message(frame_id=o.message_id(node, cmd), name=f"Axis{node}_{name}",
                       length=length, signals=signals, senders=senders, comment=comment,
                       cycle_time=cycle_time)

    return [
        msg(o.Cmd.HEARTBEAT, "Heartbeat", 8, [
            _signal("Axis_Error", 0, 32, comment="active error bits (ODriveError)",
                    receivers=master),
            _signal("Axis_State", 32, 8, choices=_choices(o.AxisState), maximum=14,
                    comment="axis.current_state", receivers=master),
            _signal("Procedure_Result", 40, 8, comment="result of the last procedure",
                    receivers=master),
            _signal("Trajectory_Done_Flag", 48, 1, comment="trajectory done",
                    receivers=master),
        ], axis, "Axis status at heartbeat_msg_rate_ms.", 100),
        msg(o.Cmd.SET_AXIS_STATE, "Set_Axis_State", 4, [
            _signal("Axis_Requested_State", 0, 32, choices=_choices(o.AxisState), maximum=14,
                    comment="8 CLOSED_LOOP_CONTROL on arm, 1 IDLE on disarm", receivers=axis),
        ], master, "Requested axis state."),
        msg(o.Cmd.GET_ENCODER_ESTIMATES, "Get_Encoder_Estimates", 8, [
            _float("Pos_Estimate", 0, "rev", "motor position", master),
            _float("Vel_Estimate", 32, "rev/s", "motor velocity", master),
        ], axis, "Encoder estimates at encoder_msg_rate_ms (no SYNC).", 1),
        msg(o.Cmd.SET_CONTROLLER_MODE, "Set_Controller_Mode", 8, [
            _signal("Control_Mode", 0, 32, choices=_choices(o.ControlMode), maximum=3,
                    comment="1 TORQUE_CONTROL", receivers=axis),
            _signal("Input_Mode", 32, 32, choices=_choices(o.InputMode), maximum=1,
                    comment="1 PASSTHROUGH", receivers=axis),
        ], master, "Controller modes, sent on arm."),
        msg(o.Cmd.SET_INPUT_TORQUE, "Set_Input_Torque", 4, [
            _float("Input_Torque", 0, "Nm", "motor torque setpoint", axis),
        ], master, "Torque setpoint, every cycle; feeds the axis watchdog.", 1),
        msg(o.Cmd.CLEAR_ERRORS, "Clear_Errors", 1, [
            _signal("Identify", 0, 8, maximum=1, comment="0: clear only", receivers=axis),
        ], master, "Clear the axis errors."),
        msg(o.Cmd.GET_TORQUES, "Get_Torques", 8, [
            _float("Torque_Target", 0, "Nm", "motor torque target", master),
            _float("Torque_Estimate", 32, "Nm", "motor torque estimate", master),
        ], axis, "Torque target and estimate (optional feedback)."),
    ]


def build_database() -> Any:
    """The ODrive messages as a ``cantools.database.can.Database``."""
    require("cantools", "the ODrive DBC generator")
    from cantools.database.can import Database, Node

    messages = [m for node in DBC_NODE_IDS for m in _messages(node)]
    nodes = [Node(_MASTER, comment="tdarc-hil daemon, the bus master")]
    nodes += [Node(f"ODRIVE_AXIS{n}", comment=f"ODrive axis with node id {n}")
              for n in DBC_NODE_IDS]
    return Database(messages=messages, nodes=nodes, version="0.6")


def dbc_text() -> str:
    """The DBC file's text as generated now."""
    return text_of(build_database())


if __name__ == "__main__":
    sys.stdout.write(dbc_text())
