"""A master and its drives on one python-can virtual bus, in-process, with the frames seen.

The drive protocols' tests run a link (:mod:`drivers.drive`) against emulated drives, or
against the ``canopen`` library, over python-can's ``virtual`` interface: every frame goes
through python-can's own bus, and :attr:`Wire.log` keeps what was on it, in order, for the
candump-style transcripts (:func:`candump`).
"""

from __future__ import annotations

import itertools
import threading
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from typing import Any

import can

from sim_joints.drive_boards import RawDrive

_CHANNELS = itertools.count()

Frame = tuple[int, bytes]


@dataclass
class Wire:
    """Two python-can virtual buses on a fresh channel: ``master`` and ``drives``."""

    channel: str = field(default_factory=lambda: f"drives-{next(_CHANNELS)}")
    log: list[tuple[int, str, int, bytes]] = field(default_factory=list)

    def __post_init__(self) -> None:
        self.master = can.Bus(interface="virtual", channel=self.channel)
        self.drives = can.Bus(interface="virtual", channel=self.channel)

    def send(self, bus: can.BusABC, frames: Iterable[Frame], now_ns: int) -> None:
        side = "M" if bus is self.master else "D"
        for can_id, data in frames:
            bus.send(can.Message(arbitration_id=can_id, data=data, is_extended_id=False))
            self.log.append((now_ns, side, can_id, bytes(data)))

    @staticmethod
    def received(bus: can.BusABC) -> list[can.Message]:
        out = []
        while (msg := bus.recv(timeout=0)) is not None:
            out.append(msg)
        return out

    def close(self) -> None:
        self.master.shutdown()
        self.drives.shutdown()

    def __enter__(self) -> Wire:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def candump(log: Iterable[tuple[int, str, int, bytes]], describe: Callable[[int, bytes], str],
            *, channel: str = "can0", limit: int | None = None,
            skip: Callable[[int, bytes], bool] | None = None) -> str:
    """``(0.001000) can0 207#08000000  ; Axis0_Set_Axis_State Axis_Requested_State=...`` lines."""
    lines = []
    for stamp_ns, _side, can_id, data in log:
        if skip is not None and skip(can_id, data):
            continue
        lines.append(f"({stamp_ns / 1e9:.6f}) {channel} {can_id:03X}#{data.hex().upper():<16}"
                     f"  ; {describe(can_id, data)}")
        if limit is not None and len(lines) >= limit:
            break
    return "\n".join(lines)


def cantools_describer(db: Any) -> Callable[[int, bytes], str]:
    """A describer that decodes through a cantools database (the DBC), for :func:`candump`."""

    def describe(can_id: int, data: bytes) -> str:
        try:
            message = db.get_message_by_frame_id(can_id)
        except KeyError:
            return "?"
        values = message.decode(data, decode_choices=True)
        return f"{message.name} " + " ".join(f"{k}={v}" for k, v in values.items())

    return describe


class DrivePump:
    """Emulated drives answering on a python-can virtual bus from a thread (canopen's SDO
    client blocks for each answer), with every frame kept for the transcript."""

    def __init__(self, channel: str, drives: Sequence[RawDrive]) -> None:
        self.bus = can.Bus(interface="virtual", channel=channel)
        self.drives = drives
        self.log: list[tuple[int, str, int, bytes]] = []
        self._stop = threading.Event()
        self._t0 = time.monotonic_ns()
        self._thread = threading.Thread(target=self._run, name="drive-pump")
        self._thread.start()

    def _send(self, frames: list[tuple[int, bytes]], now: int, side: str = "D") -> None:
        for can_id, data in frames:
            self.bus.send(can.Message(arbitration_id=can_id, data=data, is_extended_id=False))
            self.log.append((now, side, can_id, bytes(data)))

    def _run(self) -> None:
        while not self._stop.is_set():
            now = time.monotonic_ns() - self._t0
            msg = self.bus.recv(timeout=0.001)
            if msg is not None:
                self.log.append((now, "M", msg.arbitration_id, bytes(msg.data)))
                for drive in self.drives:
                    self._send(drive.receive(msg.arbitration_id, bytes(msg.data), now), now)
            for drive in self.drives:
                self._send(drive.tick(now), now)

    def close(self) -> None:
        self._stop.set()
        self._thread.join()
        self.bus.shutdown()
