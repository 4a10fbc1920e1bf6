"""Scripted peers for daemon tests: the boards' side of a virtual bus played by hand
(:class:`ScriptedBoards`, with the daemon in a :class:`Rig`), and a control socket served the
way the loop serves it (:class:`Served`)."""

from __future__ import annotations

import threading
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path

from drivers import protocol as p
from drivers.bus import CanBus, board_filters, open_bus
from tdarc_hil.loop.daemon import Daemon
from tdarc_hil.loop.timing import Clock, SimulatedClock
from tdarc_hil.model.config import RobotConfig
from tdarc_hil.service.ctlsocket import ControlServer
from tdarc_hil.service.session import open_buses
from tests.helpers.robot import scenario, virtual_robot

__all__ = ["Rig", "ScriptedBoards", "Served", "rig"]


@dataclass
class ScriptedBoards:
    """The board side of every leg's bus; each call queues frames for the daemon."""

    cfg: RobotConfig
    buses: list[CanBus]
    status: p.StatusBits = field(default_factory=lambda: p.StatusBits(0))
    sent: list[list[p.DecodedFrame]] = field(default_factory=list)

    @classmethod
    def open(cls, cfg: RobotConfig) -> ScriptedBoards:
        buses = [open_bus("virtual", leg.channel, filters=board_filters()) for leg in cfg.legs]
        return cls(cfg, buses, sent=[[] for _ in cfg.legs])

    def reply(self, counter: int, *, skip: Sequence[str] = (), q_rad: float = 0.0,
              dq_rad_s: float = 0.0, status: p.StatusBits | None = None) -> None:
        """One state frame per joint (except ``skip``) answering SYNC ``counter``."""
        bits = self.status if status is None else status
        for leg, bus in zip(self.cfg.legs, self.buses, strict=True):
            for j in leg.joints:
                if j.name not in skip:
                    bus.send(*p.make_state_frame(j.node_id, q_rad, dq_rad_s,
                                                 counter & p.COUNTER_MASK, bits))

    def send(self, leg_index: int, frame: tuple[int, bytes]) -> None:
        self.buses[leg_index].send(*frame)

    def drain(self) -> list[list[p.DecodedFrame]]:
        """What the daemon sent since the last call, per leg (also kept in ``sent``)."""
        out = []
        for i, bus in enumerate(self.buses):
            frames = [p.decode(f.can_id, f.data) for f in bus.drain()]
            self.sent[i].extend(frames)
            out.append(frames)
        return out

    def torques(self) -> list[p.TorqueFrame]:
        return [f for leg in self.drain() for f in leg if isinstance(f, p.TorqueFrame)]

    def close(self) -> None:
        for bus in self.buses:
            bus.close()


@dataclass
class Rig:
    cfg: RobotConfig
    daemon: Daemon
    boards: ScriptedBoards

    def cycle(self, **reply: object) -> list[list[p.DecodedFrame]]:
        """Queue the boards' replies to the coming SYNC, run one cycle, return what was sent."""
        self.boards.reply(self.daemon.cycle, **reply)  # type: ignore[arg-type]
        self.daemon.step()
        return self.boards.drain()

    def run_to_running(self) -> None:
        self.cycle()
        assert self.daemon.request("arm")["ok"], self.daemon.request("status")
        self.boards.status = p.StatusBits.ENABLED
        self.cycle()


def rig(cfg: RobotConfig | None = None, clock: Clock | None = None,
        **kwargs: object) -> Iterator[Rig]:
    """A daemon on virtual buses with scripted boards (a generator for pytest fixtures)."""
    cfg = cfg or virtual_robot()
    boards = ScriptedBoards.open(cfg)
    buses = open_buses(cfg)
    daemon = Daemon(cfg, scenario(), buses, clock or SimulatedClock(),
                    lockstep_reply_timeout_s=0.002, **kwargs)  # type: ignore[arg-type]
    try:
        yield Rig(cfg, daemon, boards)
    finally:
        for bus in buses:
            bus.close()
        boards.close()


class Served:
    """A control server polled by a thread, as the loop would; it refuses ``arm``."""

    def __init__(self, path: Path) -> None:
        self.calls: list[str] = []
        self.server = ControlServer(path, self.handle)
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._poll, daemon=True)
        self.thread.start()

    def handle(self, command: str) -> dict[str, object]:
        self.calls.append(command)
        return {"ok": command != "arm", "state": "DISARMED"}

    def _poll(self) -> None:
        while not self.stop.wait(0.001):
            self.server.poll(0)

    def close(self) -> None:
        self.stop.set()
        self.thread.join()
        self.server.close()
