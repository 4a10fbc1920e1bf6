"""Generate ``drivers/joint_board.dbc`` from the protocol definition.

The DBC is the contract for tools outside the project (``candump -L vcan0 | python -m
cantools decode drivers/joint_board.dbc``). It has one message per concrete id, for node
ids :data:`DBC_NODE_IDS` and leg slots :data:`DBC_LEG_SLOTS`, because a DBC cannot say
"0x180 + node id". The bit positions below are written from the byte layout of
:mod:`drivers.protocol` independently of its ``struct`` format strings;
``tests/test_protocol_dbc.py`` proves the two agree and that the checked-in file is this
generator's output. Regenerate after a protocol change with::

    python -m drivers.dbc > drivers/joint_board.dbc
"""

from __future__ import annotations

import sys
from collections import OrderedDict
from collections.abc import Mapping
from enum import IntEnum
from pathlib import Path
from typing import Any, Final

from drivers import protocol as p
from tdarc_hil.base.extras import require

#: Node ids that get their own EMCY / STATE / HEARTBEAT messages in the DBC.
DBC_NODE_IDS: Final = range(1, 7)
#: Leg slots that get their own TORQUE message in the DBC.
DBC_LEG_SLOTS: Final = range(2)
#: Path of the checked-in DBC.
DBC_PATH: Final = Path(__file__).resolve().parent / "joint_board.dbc"

_MASTER: Final = "DAEMON"
_JOINT_NAMES: Final = ("hip", "knee", "ankle")


def _board(node_id: int) -> str:
    return f"BOARD_{node_id}"


def _choices(enum: type[IntEnum]) -> OrderedDict[int, Any]:
    return OrderedDict((int(member), member.name) for member in enum)


def _signal(
    name: str,
    start: int,
    length: int,
    *,
    signed: bool = False,
    scale: float = 1,
    unit: str | None = None,
    minimum: float | None = None,
    maximum: float | None = None,
    choices: Mapping[int, Any] | None = None,
    comment: str,
    receivers: list[str],
    is_float: bool = False,
) -> Any:
    require("cantools", "the DBC generator")
    from cantools.database.can import Signal
    from cantools.database.conversion import BaseConversion

    if is_float:
        minimum = -3.4e38 if minimum is None else minimum
        maximum = 3.4e38 if maximum is None else maximum
    if minimum is None:
        raw_min = -(1 << (length - 1)) if signed else 0
        minimum = raw_min * scale
    if maximum is None:
        raw_max = (1 << (length - 1)) - 1 if signed else (1 << length) - 1
        maximum = raw_max * scale
    return Signal(
        name,
        start,
        length,
        byte_order="little_endian",
        is_signed=signed,
        conversion=BaseConversion.factory(
            scale=scale, offset=0, choices=OrderedDict(choices) if choices else None,
            is_float=is_float,
        ),
        minimum=minimum,
        maximum=maximum,
        unit=unit,
        comment=comment,
        receivers=receivers,
    )


def _scaled(name: str, start: int, key: str, comment: str, receivers: list[str]) -> Any:
    scaling = p.SCALES[key]
    length = (scaling.raw_max + 1).bit_length()  # 2**(n-1) has n bits
    return _signal(
        name,
        start,
        length,
        signed=True,
        scale=scaling.lsb,
        unit=scaling.unit.replace(" ", "."),
        minimum=scaling.minimum,
        maximum=scaling.maximum,
        comment=comment,
        receivers=receivers,
    )


def build_database() -> Any:
    """Build the joint-board protocol as a ``cantools.database.can.Database``."""
    require("cantools", "the DBC generator")
    from cantools.database.can import Database, Message, Node

    boards = [_board(n) for n in DBC_NODE_IDS]
    master = [_MASTER]
    messages = [
        Message(
            frame_id=p.COMMAND_ID,
            name="COMMAND",
            length=2,
            signals=[
                _signal("Command", 0, 8, choices=_choices(p.Command), minimum=1, maximum=3,
                        comment="arm / disarm / clear fault", receivers=boards),
                _signal("NodeId", 8, 8, maximum=p.NODE_ID_MAX,
                        comment="addressed board; 0 = every board on the bus",
                        receivers=boards),
            ],
            senders=master,
            comment="Board state command from the daemon.",
        ),
        Message(
            frame_id=p.SYNC_ID,
            name="SYNC",
            length=2,
            signals=[
                _signal("Counter", 0, 16, comment="cycle counter, +1 per control period, wraps",
                        receivers=boards),
            ],
            senders=master,
            cycle_time=1,
            comment="Start of a control cycle: every board answers with its STATE frame.",
        ),
    ]
    for node in DBC_NODE_IDS:
        board = _board(node)
        messages.append(Message(
            frame_id=p.EMCY_BASE + node,
            name=f"EMCY_{node}",
            length=4,
            signals=[
                _signal("FaultCode", 0, 16, choices=_choices(p.FaultCode),
                        comment="cause of the fault", receivers=master),
                _signal("BoardState", 16, 8, choices=_choices(p.BoardState), maximum=3,
                        comment="state the board entered", receivers=master),
                _signal("Detail", 24, 8, comment="fault-specific detail, 0 if unused",
                        receivers=master),
            ],
            senders=[board],
            comment=f"Sent once by board {node} when it enters a fault.",
        ))
    for node in DBC_NODE_IDS:
        board = _board(node)
        messages.append(Message(
            frame_id=p.STATE_BASE + node,
            name=f"STATE_{node}",
            length=8,
            signals=[
                _scaled("Position", 0, "Position", "joint position", master),
                _scaled("Velocity", 24, "Velocity", "joint velocity", master),
                _signal("Counter", 40, 16, comment="counter of the SYNC this frame answers",
                        receivers=master),
                _signal("Enabled", 56, 1, comment="the board is applying torque",
                        receivers=master),
                _signal("Fault", 57, 1, comment="a fault is latched", receivers=master),
                _signal("Watchdog", 58, 1, comment="the torque watchdog expired (latched)",
                        receivers=master),
                _signal("Saturated", 59, 1,
                        comment="the last setpoint was limited by the board",
                        receivers=master),
                _signal("StaleSetpoint", 60, 1,
                        comment="the last TORQUE counter did not match the last SYNC",
                        receivers=master),
            ],
            senders=[board],
            cycle_time=1,
            comment=f"Joint state of board {node}, once per SYNC.",
        ))
    for slot in DBC_LEG_SLOTS:
        signals = [
            _scaled(f"Torque{i}", 16 * i, "Torque", f"torque setpoint of joint {i} ({joint})",
                    boards)
            for i, joint in enumerate(_JOINT_NAMES)
        ]
        signals += [
            _signal("Counter8", 48, 8, comment="low byte of the cycle counter",
                    receivers=boards),
            _signal("Enable", 56, 1, comment="apply the setpoints", receivers=boards),
        ]
        messages.append(Message(
            frame_id=p.TORQUE_BASE + slot,
            name=f"TORQUE_{slot}",
            length=8,
            signals=signals,
            senders=master,
            cycle_time=1,
            comment=f"Torque setpoints of the leg in slot {slot} (hip, knee, ankle).",
        ))
    for node in DBC_NODE_IDS:
        board = _board(node)
        messages.append(Message(
            frame_id=p.HEARTBEAT_BASE + node,
            name=f"HEARTBEAT_{node}",
            length=4,
            signals=[
                _signal("BoardState", 0, 8, choices=_choices(p.BoardState), maximum=3,
                        comment="board state", receivers=master),
                _signal("Seq", 8, 8, comment="+1 per heartbeat, wraps", receivers=master),
                _signal("FaultCode", 16, 16, choices=_choices(p.FaultCode),
                        comment="latched fault code, NONE if no fault", receivers=master),
            ],
            senders=[board],
            cycle_time=100,
            comment=f"Status of board {node} at a low rate.",
        ))
    nodes = [Node(_MASTER, comment="tdarc-hil daemon, the bus master")]
    nodes += [Node(b, comment=f"joint board with node id {b[6:]}") for b in boards]
    return Database(messages=messages, nodes=nodes, version="1")


def text_of(database: Any) -> str:
    """A cantools database as DBC text with ``\n`` line ends (which cantools reads)."""
    text: str = database.as_dbc_string()
    return text.replace("\r\n", "\n")


def dbc_text() -> str:
    """The DBC file's text as generated now."""
    return text_of(build_database())


def main() -> int:
    """Write the DBC to stdout."""
    sys.stdout.write(dbc_text())
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
