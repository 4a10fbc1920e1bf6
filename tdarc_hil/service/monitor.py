"""Listen-only bring-up view of the joint boards: every frame decoded, nothing sent.

:class:`BusMonitor` reads every frame on each leg's bus (no receive filter), decodes it with
:mod:`drivers.protocol` and keeps, per configured board, its last STATE (position, velocity,
status bits, echoed counter), HEARTBEAT (board state, latched fault, sequence) and EMCY, with
frame counts and the time of the last frame; per bus, the SYNC, TORQUE and COMMAND frames of
some other master, frames of unknown ids and undecodable frames, and the bus state from
SocketCAN's error frames. Positions are checked against the config's joint limits.

The buses are wrapped in :class:`ListenOnlyBus`, which refuses every send: the monitor cannot
put a frame on the wire even by mistake. With ``sync=True`` it sends SYNC frames only, at the
config's period (normal scheduling, absolute deadlines), so that the boards answer with STATE
frames; a board never enables without an ARM command, which the monitor cannot send.

A leg of CiA 402 drives or ODrive axes (``protocol`` in the robot config) is decoded by its
own link (:mod:`drivers.drive`, listen-only: the link's frames are never sent): each drive's
joint-side position and velocity from its PDO or estimates, its state (a CiA 402 drive's from
its statusword, else its NMT state; an ODrive axis's from its heartbeat), its heartbeats and
the faults the link reads (an EMCY decoded, an axis error named). ``--sync`` sends a CiA 402
bus its SYNC (no data; the drives answer with their TPDOs) and an ODrive bus nothing (the axes
send on their own timers).

Note on the wire: sending nothing also means acknowledging nothing on a bus whose controller is
in listen-only mode (``ip link set can0 type can bitrate 1000000 listen-only on``); in normal
mode the controller still acknowledges the frames it receives, as every CAN node does.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

from drivers import cia402, odrive
from drivers import protocol as p
from drivers.bus import BusState, CanBus, RxFrame, open_bus
from drivers.drive import DriveLink, JointSample
from drivers.links import link_of
from tdarc_hil.base.errors import ConfigError, DecodeError, ListenOnlyError
from tdarc_hil.model.config import JointConfig, RobotConfig


def open_monitor_buses(cfg: RobotConfig) -> list[CanBus]:
    """One bus per leg without receive filters (every frame on the wire); all or nothing."""
    buses: list[CanBus] = []
    try:
        for leg in cfg.legs:
            buses.append(open_bus(cfg.bus.interface.value, leg.channel))
    except BaseException:
        for bus in buses:
            bus.close()
        raise
    return buses


class ListenOnlyBus:
    """A bus that receives and refuses to send; ``allow_sync`` lets SYNC frames through."""

    def __init__(self, bus: CanBus, *, allow_sync: bool = False) -> None:
        self.bus = bus
        self.allow_sync = allow_sync
        self.channel = bus.channel
        self.sent = 0

    def send(self, can_id: int, data: bytes) -> bool:
        if not (self.allow_sync and can_id == p.SYNC_ID):
            raise ListenOnlyError(f"monitor on {self.channel}: refused to send frame 0x"
                                  f"{can_id:03x} (listen-only{', SYNC only' * self.allow_sync})")
        self.sent += 1
        return self.bus.send(can_id, data)

    def recv(self, timeout_s: float = 0.0) -> RxFrame | None:
        return self.bus.recv(timeout_s)

    def drain(self) -> list[RxFrame]:
        return self.bus.drain()

    @property
    def state(self) -> BusState:
        return self.bus.state

    def close(self) -> None:
        self.bus.close()


@dataclass(slots=True)
class BoardView:
    """What has been heard from one board."""

    joint: JointConfig
    channel: str
    state_frames: int = 0
    heartbeats: int = 0
    emcys: int = 0
    last_ns: int | None = None
    state: p.StateFrame | None = None
    heartbeat: p.HeartbeatFrame | None = None
    emcy: p.EmcyFrame | None = None
    #: a drive of another protocol: its last sample, state and fault (the link's words)
    sample: JointSample | None = None
    drive_state: str | None = None
    drive_fault: str | None = None

    @property
    def q_dq(self) -> tuple[float, float] | None:
        """The last reported position and velocity, joint side, or None."""
        if self.state is not None:
            return self.state.q_rad, self.state.dq_rad_s
        if self.sample is not None:
            return self.sample.q_rad, self.sample.dq_rad_s
        return None

    def limits_problem(self) -> str | None:
        """Why the last reported position is outside the config's limits, or None."""
        if self.q_dq is None:
            return None
        q, dq = self.q_dq
        if q < self.joint.q_min_rad or q > self.joint.q_max_rad:
            lo, hi = math.degrees(self.joint.q_min_rad), math.degrees(self.joint.q_max_rad)
            return f"q {math.degrees(q):.2f} deg outside [{lo:.1f}, {hi:.1f}] deg"
        if abs(dq) > self.joint.dq_max_rad_s:
            return (f"|dq| {abs(dq):.2f} rad/s above"
                    f" {self.joint.dq_max_rad_s:g} rad/s")
        return None


@dataclass(slots=True)
class BusView:
    """Per bus: frames that are not a configured board's, and the controller state."""

    channel: str
    frames: int = 0
    foreign_sync: int = 0
    foreign_torque: int = 0
    commands: int = 0
    unknown_nodes: dict[int, int] = field(default_factory=dict)
    undecodable: int = 0
    last_error: str = ""
    sync_sent: int = 0
    state: str = "ERROR_ACTIVE"


class BusMonitor:
    """Decode every frame of each leg's bus (see the module docstring)."""

    def __init__(self, cfg: RobotConfig, buses: Sequence[CanBus], *, sync: bool = False):
        if len(buses) != len(cfg.legs):
            raise ConfigError(f"{len(buses)} buses for {len(cfg.legs)} legs")
        self.cfg = cfg
        self.sync = sync
        self.buses = [ListenOnlyBus(b, allow_sync=sync) for b in buses]
        self.boards: dict[tuple[int, int], BoardView] = {}
        for i, leg in enumerate(cfg.legs):
            for j in leg.joints:
                self.boards[(i, j.node_id)] = BoardView(j, leg.channel)
        self.bus_views = [BusView(leg.channel) for leg in cfg.legs]
        #: per leg, the link that decodes a leg of other drives (None: the project's own)
        self.links: list[DriveLink | None] = [
            None if leg.drive is None else link_of(leg.drive, leg=leg.name) for leg in cfg.legs]
        self._drive_ids = [frozenset(() if link is None else link.receive_ids())
                           for link in self.links]
        self.period_ns = round(cfg.period_s * 1e9)
        self.t0_ns = time.monotonic_ns()
        self._next_sync_ns = self.t0_ns
        self._counter = 0

    def handle(self, index: int, frame: RxFrame) -> None:
        """Account one received frame of bus ``index``."""
        view = self.bus_views[index]
        view.frames += 1
        link = self.links[index]
        if link is not None:
            self._handle_drive(index, link, frame)
            return
        try:
            msg = p.decode(frame.can_id, frame.data)
        except DecodeError as err:
            view.undecodable += 1
            view.last_error = str(err)
            return
        if isinstance(msg, p.SyncFrame):
            view.foreign_sync += 1
            return
        if isinstance(msg, p.TorqueFrame):
            view.foreign_torque += 1
            return
        if isinstance(msg, p.CommandFrame):
            view.commands += 1
            return
        board = self.boards.get((index, msg.node_id))
        if board is None:
            view.unknown_nodes[msg.node_id] = view.unknown_nodes.get(msg.node_id, 0) + 1
            return
        board.last_ns = frame.stamp_ns
        if isinstance(msg, p.StateFrame):
            board.state_frames += 1
            board.state = msg
        elif isinstance(msg, p.HeartbeatFrame):
            board.heartbeats += 1
            board.heartbeat = msg
        else:
            board.emcys += 1
            board.emcy = msg

    def _handle_drive(self, index: int, link: DriveLink, frame: RxFrame) -> None:
        """One frame of a bus of other drives, through its link (module docstring)."""
        view = self.bus_views[index]
        can_id, data = frame.can_id, frame.data
        if can_id not in self._drive_ids[index]:  # a master's frame: the daemon's, or another's
            view.commands += 1
            return
        node, beat = ((can_id & 0x7F, can_id & 0x780 == cia402.HEARTBEAT_BASE)
                      if link.protocol == "cia402" else
                      (can_id >> odrive.CMD_BITS,
                       can_id & ((1 << odrive.CMD_BITS) - 1) == odrive.Cmd.HEARTBEAT))
        board = self.boards.get((index, node))
        if board is None:
            view.unknown_nodes[node] = view.unknown_nodes.get(node, 0) + 1
            return
        try:
            link.receive(can_id, data, frame.stamp_ns)
            if beat and link.protocol == "odrive":
                board.drive_state = odrive.parse_heartbeat(can_id, data).axis_state.name
        except DecodeError as err:
            view.undecodable += 1
            view.last_error = str(err)
            return
        board.last_ns = frame.stamp_ns
        joint = next(j for j, b in enumerate(self._leg_boards(index)) if b is board)
        sample = link.samples()[joint]
        if sample is not None and sample is not board.sample:
            board.state_frames += 1
            board.sample = sample
        if beat:
            board.heartbeats += 1
            if link.protocol == "cia402" and data:
                board.drive_state = cia402.NmtState(data[0]).name
        if isinstance(link, cia402.Cia402Link):
            state = link.drive_states()[joint]
            if state is not None:
                board.drive_state = state.name
        for fault in link.take_faults():
            if fault.joint is not None:
                self._leg_boards(index)[fault.joint].drive_fault = fault.message

    def _leg_boards(self, index: int) -> list[BoardView]:
        return [self.boards[(index, j.node_id)] for j in self.cfg.legs[index].joints]

    def poll(self, timeout_s: float) -> int:
        """Send a SYNC if one is due (``sync`` only), then read what has arrived; frames read."""
        now = time.monotonic_ns()
        if self.sync and now >= self._next_sync_ns:
            sync = p.make_sync_frame(self._counter & p.COUNTER_MASK)
            for bus, view, link in zip(self.buses, self.bus_views, self.links, strict=True):
                # a bus of other drives: its protocol's SYNC (CiA 402), or none (ODrive)
                for out in [sync] if link is None else link.begin_cycle(self._counter, now):
                    if bus.send(*out):
                        view.sync_sent += 1
            self._counter += 1
            self._next_sync_ns += self.period_ns
            if self._next_sync_ns <= now:  # behind (a slow machine): no burst of SYNCs
                self._next_sync_ns = now + self.period_ns
        if self.sync:
            timeout_s = min(timeout_s, max(0.0, (self._next_sync_ns - now) * 1e-9))
        n = 0
        wait = timeout_s / max(1, len(self.buses))
        for i, bus in enumerate(self.buses):
            first = bus.recv(wait)
            frames: list[RxFrame] = [] if first is None else [first, *bus.drain()]
            for frame in frames:
                self.handle(i, frame)
            n += len(frames)
            self.bus_views[i].state = bus.state.name
        return n

    def run(self, seconds: float) -> None:
        """Listen (and SYNC) for ``seconds``."""
        end = time.monotonic() + seconds
        while (left := end - time.monotonic()) > 0:
            self.poll(min(left, 0.005))

    def all_heard(self) -> bool:
        return all(b.last_ns is not None for b in self.boards.values())

    def snapshot(self, now_ns: int | None = None) -> dict[str, Any]:
        """A JSON-able view of everything heard (``monitor --json``)."""
        now = time.monotonic_ns() if now_ns is None else now_ns
        boards = []
        for (leg_i, node), b in self.boards.items():
            st, hb = b.state, b.heartbeat
            q_dq = b.q_dq
            boards.append({
                "joint": b.joint.name, "leg": self.cfg.legs[leg_i].name, "channel": b.channel,
                "node_id": node,
                "age_s": None if b.last_ns is None else (now - b.last_ns) * 1e-9,
                "state_frames": b.state_frames, "heartbeats": b.heartbeats, "emcys": b.emcys,
                "q_rad": None if q_dq is None else q_dq[0],
                "dq_rad_s": None if q_dq is None else q_dq[1],
                "status": None if st is None else _flags(st.status),
                "board_state": b.drive_state if hb is None else hb.state.name,
                "board_fault": b.drive_fault if hb is None else hb.fault.name,
                "emcy": None if b.emcy is None else {"fault": b.emcy.fault.name,
                                                     "state": b.emcy.state.name},
                "limits": b.limits_problem(),
            })
        buses = [{"channel": v.channel, "state": v.state, "frames": v.frames,
                  "sync_sent": v.sync_sent, "foreign_sync": v.foreign_sync,
                  "foreign_torque": v.foreign_torque, "commands": v.commands,
                  "unknown_nodes": {str(k): n for k, n in v.unknown_nodes.items()},
                  "undecodable": v.undecodable, "last_error": v.last_error or None}
                 for v in self.bus_views]
        return {"robot": self.cfg.name, "listened_s": (now - self.t0_ns) * 1e-9,
                "sync": self.sync, "all_heard": self.all_heard(), "boards": boards,
                "buses": buses}


def _flags(bits: p.StatusBits) -> str:
    names = [f.name or "" for f in p.StatusBits if f & bits]
    return "|".join(names) if names else "-"


def _num(v: float | None, fmt: str, scale: float = 1.0) -> str:
    return "-" if v is None else format(v * scale, fmt)


#: A board whose last frame is older than this (s) is marked stale in the view.
STALE_S = 0.5


def render(snap: dict[str, Any]) -> str:
    """The text of one monitor view (pure: the tests check it)."""
    mode = "SYNC only, nothing else sent" if snap["sync"] else "listen-only, nothing sent"
    lines = [f"tdarc-hil monitor: robot {snap['robot']}, {mode},"
             f" {snap['listened_s']:.1f} s listened"]
    for bus in snap["buses"]:
        extra = []
        if bus["foreign_sync"] or bus["foreign_torque"] or bus["commands"]:
            extra.append(f"ANOTHER MASTER: {bus['foreign_sync']} SYNC, {bus['foreign_torque']}"
                         f" TORQUE, {bus['commands']} COMMAND frames")
        if bus["unknown_nodes"]:
            extra.append("unknown nodes " + ", ".join(
                f"{k} ({n})" for k, n in bus["unknown_nodes"].items()))
        if bus["undecodable"]:
            extra.append(f"{bus['undecodable']} undecodable (last: {bus['last_error']})")
        lines.append(f"bus {bus['channel']}: {bus['state']}, {bus['frames']} frames"
                     + (f", {bus['sync_sent']} SYNC sent" if snap["sync"] else "")
                     + "".join(f"; {e}" for e in extra))
    lines.append(f"  {'joint':<15}{'node':>5} {'board':<17}{'q (deg)':>9}{'dq (rad/s)':>11}"
                 f"  {'status':<14}{'STATE':>7}{'HB':>5}{'age (s)':>9}  check")
    for b in snap["boards"]:
        age = b["age_s"]
        board = b["board_state"] or ("(no heartbeat)" if age is not None else "UNHEARD")
        if b["board_fault"] not in (None, "NONE"):
            board += f" {b['board_fault']}"
        check = b["limits"] or ("STALE" if age is not None and age > STALE_S else "ok"
                                if age is not None else "not heard")
        if b["emcy"]:
            check += f"; EMCY {b['emcy']['fault']}"
        lines.append(f"  {b['joint']:<15}{b['node_id']:>5} {board:<17}"
                     f"{_num(b['q_rad'], '.2f', 180 / math.pi):>9}"
                     f"{_num(b['dq_rad_s'], '.3f'):>11}  {b['status'] or '-':<14}"
                     f"{b['state_frames']:>7}{b['heartbeats']:>5}{_num(age, '.2f'):>9}  {check}")
    if not snap["sync"] and not any(b["state_frames"] for b in snap["boards"]):
        lines.append("(no STATE frames without SYNC: boards answer SYNC only; try --sync)")
    return "\n".join(lines) + "\n"
