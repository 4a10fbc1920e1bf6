"""The emulator's core: the boards, the physics and the fault injection, as both clocks drive them.

:class:`EmulatorCore` holds the state of the board side (the joint boards on their
:class:`~sim_joints.ports.Port` s, the :class:`~sim_joints.physics.CcubPhysics` and its
drives, the :class:`~sim_joints.injection.Injector`, the simulated time) and the steps of a
period that the lock-step driver (:mod:`sim_joints.lockstep`) and the real-time driver
(:mod:`sim_joints.realtime`) share: faults, timers and phase before a step, one physics step,
a SYNC's replies, delayed replies due, a received frame decoded and delivered. It has no clock
and no loop of its own: the drivers call it, holding :attr:`EmulatorCore.lock`.
"""

from __future__ import annotations

import heapq
import logging
import math
import threading
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from drivers import cia402, odrive
from drivers import protocol as p
from drivers.bus import CanBus
from drivers.cia402 import Cia402Config
from sim_joints.boards import (
    JointBoard,
    answer_sync,
    applied_torques,
    deliver_torque,
    measure,
    tick_boards,
)
from sim_joints.drive import DriveParams, Drives
from sim_joints.drive_boards import RawDrive, commission, deliver, drives_for, inject
from sim_joints.injection import Injector
from sim_joints.physics import DEFAULT_SUBSTEPS, CcubPhysics
from sim_joints.ports import BusFactory, Port, leg_slots, open_ports
from tdarc_hil.base.errors import ConfigError, DecodeError
from tdarc_hil.model.config import RobotConfig
from tdarc_hil.model.scenario import Mode, Phase, Scenario

log = logging.getLogger(__name__)

__all__ = ["EmulatorCore", "EmulatorSnapshot", "EmulatorStats", "drives_of", "physics_for"]

#: The frames the boards take every period, by id: (kind, the protocol's parser).
_HOT_PARSERS: dict[int, tuple[str, Callable[[int, bytes], p.DecodedFrame]]] = {
    p.SYNC_ID: ("SYNC", p.parse_sync),
    **{p.TORQUE_BASE + slot: ("TORQUE", p.parse_torque) for slot in range(p.MAX_LEG_SLOTS)},
}
#: The decoded frames boards act on, by type: their kind (the others are ignored).
_KIND_OF: dict[type, str] = {p.SyncFrame: "SYNC", p.TorqueFrame: "TORQUE",
                             p.CommandFrame: "COMMAND"}

FloatArray = NDArray[np.float64]
_ODRIVE_CMD_MASK = (1 << odrive.CMD_BITS) - 1


@dataclass(slots=True)
class EmulatorStats:
    """Counters of the emulator, for tests and the closing log line; never reset."""

    rx_frames: int = 0  #: frames read from the buses
    rx_decode_errors: int = 0  #: frames that failed to decode (not protocol frames)
    rx_ignored: int = 0  #: decoded frames boards do not act on (STATE, HEARTBEAT, EMCY)
    syncs: int = 0  #: SYNC frames received
    sync_replies: int = 0  #: SYNC frames answered (one per bus per SYNC; replies may be delayed)
    sync_mismatches: int = 0  #: lock-step periods whose buses sent different counters
    tx_frames: int = 0  #: frames the buses accepted
    tx_dropped: int = 0  #: frames refused by a full transmit queue
    physics_steps: int = 0  #: calls of the physics step (periods, or real-time sub-steps)
    lockstep_periods: int = 0  #: lock-step periods simulated and answered on every bus
    overruns: int = 0  #: real time: times the physics fell behind and dropped time
    dropped_s: float = 0.0  #: real time: the time dropped at those overruns, s
    #: CPU time of the thread(s) that ran :meth:`Emulator.run`, s; served in-process, the
    #: time of its turns in the caller's thread (no system call per turn: a CPU-time clock
    #: costs a few microseconds a call there, a measurable share of a lock-step period)
    cpu_s: float = 0.0
    rx_by_kind: Counter[str] = field(default_factory=Counter)  #: frames received, by type
    tx_by_kind: Counter[str] = field(default_factory=Counter)  #: frames sent, by type


@dataclass(frozen=True, slots=True)
class EmulatorSnapshot:
    """The emulator's state at one instant (arrays are copies), in the config's joint order."""

    time_s: float  #: simulated time
    q_rad: FloatArray  #: true joint angles
    dq_rad_s: FloatArray  #: true joint velocities
    tau_nm: FloatArray  #: torques the boards applied in the last physics step
    board_states: tuple[p.BoardState, ...]
    board_faults: tuple[p.FaultCode, ...]
    phase: str  #: name of the scenario phase
    mode: Mode
    payload: bool
    pelvis_height_m: float


def drives_of(robot: RobotConfig, seed: int) -> Drives | None:
    """The drive model of ``robot.plant``; None for an ideal drive."""
    drive = DriveParams.of(robot.plant)
    return None if drive.ideal else Drives(drive, len(robot.joints), seed=seed)


def physics_for(robot: RobotConfig, physics: CcubPhysics | None,
                 drives: Drives | None) -> CcubPhysics:
    """The physics of one control period of ``robot``, with its drives and payload."""
    period_s = robot.period_s
    if physics is None:
        physics = CcubPhysics(timestep_s=period_s / DEFAULT_SUBSTEPS, substeps=DEFAULT_SUBSTEPS)
    if abs(physics.period_s - period_s) > 1e-12:
        raise ConfigError(
            f"physics period {physics.period_s!r} s differs from robot.period_s"
            f" = {period_s!r} s"
        )
    physics.set_drives(drives)
    physics.set_payload_mass(robot.plant.payload_mass_kg)
    return physics


def check_joints(robot: RobotConfig, scenario: Scenario | None, physics: CcubPhysics) -> None:
    """The config's joint table mapped onto the model's joints, and the scenario's onto it."""
    names = robot.joint_names
    if names != physics.joint_names:
        raise ConfigError(
            f"{robot.source}: the emulator's model drives the joints"
            f" {', '.join(physics.joint_names)}, in that order; the config has {', '.join(names)}"
        )
    if scenario is not None:
        scenario.check_joints(names, robot.source)


class EmulatorCore:
    """The board side of the cCub for one emulator: see the module docstring.

    The parameters are those of :class:`sim_joints.emulator.Emulator` (checked there).
    """

    def __init__(
        self,
        robot: RobotConfig,
        scenario: Scenario | None,
        buses: Sequence[CanBus] | BusFactory | None,
        *,
        lockstep: bool,
        seed: int,
        noise_rad: float,
        damping_nms: float,
        physics: CcubPhysics | None,
    ) -> None:
        names = tuple(j.name for j in robot.joints)
        self.robot = robot
        self.scenario = scenario
        self.lockstep = lockstep
        self.stats = EmulatorStats()

        seeds = np.random.SeedSequence(seed).spawn(len(names) + 1)
        self.injector = Injector(
            scenario.injections if scenario is not None else (), seed=seeds[-1], joint_names=names
        )

        self.drives = drives_of(robot, seed)
        self.physics = physics_for(robot, physics, self.drives)
        check_joints(robot, scenario, self.physics)
        self.period_ns = round(robot.period_s * 1e9)
        self.sub_ns = round(self.physics.timestep_s * 1e9)

        channels, slots = leg_slots(robot)
        self.ports = open_ports(robot, channels, slots, buses)

        #: The boards, in the config's joint order (:attr:`RobotConfig.joint_names`).
        self.boards = self._make_boards(slots, damping_nms, noise_rad, seeds)
        #: Their states (:attr:`JointBoard.core`), in the same order.
        self.cores = [board.core for board in self.boards]
        self.port_of_joint = {b.core.joint: port for port in self.ports for b in port.boards}
        #: The joints played by drives of another protocol: (joint, its drive), and each
        #: drive port's frames of the set-up, sent in the first period
        self.drive_joints: list[tuple[int, RawDrive]] = []
        self._startup: dict[int, list[p.Frame]] = {}
        self._commanded: dict[int, set[int]] = {}  # ODrive: axes commanded since the period
        self._make_drives(slots)

        self.phases: tuple[Phase, ...] = scenario.phases if scenario is not None else ()
        self.phase_index = 0
        self.tau = np.zeros(len(self.boards))
        self.t_ns = 0
        #: Replies waiting for their time: (due ns, seq, port index, frame).
        self.pending: list[tuple[float, int, int, p.Frame]] = []
        self._pending_seq = 0
        #: Held by whoever drives the core (a loop, a test, :meth:`snapshot`).
        self.lock = threading.RLock()
        self.reset_physics()

    def _make_boards(
        self,
        slots: Sequence[tuple[int, int]],
        damping_nms: float,
        noise_rad: float,
        seeds: Sequence[np.random.SeedSequence],
    ) -> tuple[JointBoard, ...]:
        robot = self.robot
        boards: list[JointBoard] = []
        for leg, (port_index, leg_slot) in zip(robot.legs, slots, strict=True):
            for k, joint in enumerate(leg.joints):
                j = len(boards)
                board = JointBoard(
                    joint.node_id,
                    leg_slot,
                    k,
                    joint.tau_max_nm,
                    robot.boards.watchdog_s,
                    robot.boards.heartbeat_period_s,
                    damping_nms,
                    robot.boards.encoder_counts_per_rev,
                    noise_rad=noise_rad,
                    rng=np.random.default_rng(seeds[j]),
                    joint=j,
                )
                boards.append(board)
                if leg.drive is None:  # (a drive leg's bus has its drives: _make_drives)
                    self.ports[port_index].add(board)
        return tuple(boards)

    def _make_drives(self, slots: Sequence[tuple[int, int]]) -> None:
        """The drive legs' emulated drives on their ports (one leg per such bus); in lock-step
        set up as lock-step runs set them up (:func:`sim_joints.drive_boards.commission`), in
        real time as they power up."""
        robot = self.robot
        first = 0
        for leg, (port_index, _) in zip(robot.legs, slots, strict=True):
            n = len(leg.joints)
            port = self.ports[port_index]
            if leg.drive is not None:
                if port.boards or port.drives:
                    raise ConfigError(f"leg {leg.name!r} ({leg.protocol}) shares bus"
                                      f" {leg.channel} with another leg: the emulator plays"
                                      " one leg of drives per bus")
                port.protocol = leg.protocol
                port.drives = drives_for(leg.drive, [j.tau_max_nm for j in leg.joints],
                                         robot.boards.watchdog_s)
                self.drive_joints += list(zip(range(first, first + n), port.drives,
                                              strict=True))
                # in real time the master sets them up over the bus (drivers.cia402's
                # configure() through canopen, as `tdarc-hil run` does), as on a robot
                if self.lockstep and isinstance(leg.drive, Cia402Config):
                    self._startup[port_index] = [
                        frame for drive in port.drives
                        for frame in commission(drive, leg.drive,  # type: ignore[arg-type]
                                                robot.period_s, 0)]
            first += n

    def reset_physics(self) -> None:
        """The physics at the scenario's home pose and first phase; the boards sample it."""
        scen = self.scenario
        home = scen.home_q_rad if scen is not None else np.zeros(len(self.boards))
        first = scen.phase_at(0.0) if scen is not None else None
        phys = self.physics
        phys.set_payload(first.payload if first is not None else False)
        phys.reset(home, mode=first.mode if first is not None else Mode.HUNG)
        if self.drives is not None:
            self.drives.reset()
        self.phase_index = 0
        self.measure()

    def measure(self) -> None:
        """The boards sample the physics' joint state."""
        qs, dqs = self.physics.joint_state()
        measure(self.cores, qs, dqs)
        cores = self.cores
        for joint, drive in self.drive_joints:
            # the [plant] encoder noise, as a board adds it to its sample (from the joint's
            # own generator); the drive quantises to its own encoder
            q, noise = qs[joint], cores[joint].noise_rad
            if noise:
                q += noise * cores[joint].rng.standard_normal()
            drive.set_joint_state(q, dqs[joint])

    def begin_step(self, t_ns: int) -> None:
        """Faults, board timers and scenario phase at board time ``t_ns``, before a step."""
        t_s = t_ns * 1e-9
        for trig in self.injector.update(t_s):
            if trig.joint not in self.port_of_joint:  # a drive of another protocol
                self._inject_drive(trig.joint, trig.fault)
                continue
            port = self.port_of_joint[trig.joint]
            for frame in self.boards[trig.joint].inject_fault(trig.fault, trig.detail):
                self.send_other(port, trig.joint, frame)
        for port in self.ports:
            for joint, frame in tick_boards(port.cores, t_ns):
                self.send_other(port, joint, frame)
        phases = self.phases
        i = self.phase_index
        if i + 1 < len(phases) and t_s >= phases[i + 1].t0_s:
            while i + 1 < len(phases) and t_s >= phases[i + 1].t0_s:
                i += 1
            self.phase_index = i
            phase = phases[i]
            log.info(
                "t = %.3f s: phase %r (%s%s)",
                t_s,
                phase.name,
                phase.mode.value,
                ", payload" if phase.payload else "",
            )
            self.physics.set_mode(phase.mode)
            self.physics.set_payload(phase.payload)

    def step(self, dt_ns: int) -> None:
        """One physics step of ``dt_ns`` with the torques the boards apply now."""
        tau = self.tau
        tau[:] = applied_torques(self.cores)
        for joint, drive in self.drive_joints:
            tau[joint] = drive.applied_torque()
        whole = dt_ns == self.period_ns
        drives = self.drives
        motor = (tau if drives is None or not drives.params.transport_delay_periods
                 else drives.delayed(tau, 1 if whole else self.physics.substeps))
        if whole:
            self.physics.step(motor)
        else:
            self.physics.step(motor, dt_ns * 1e-9)
        self.t_ns += dt_ns
        self.stats.physics_steps += 1
        self.measure()

    def send(self, port: Port, frame: p.Frame, kind: str) -> None:
        """Send ``frame`` on ``port``, counted by ``kind`` (or as dropped by a full queue)."""
        if port.bus.send(frame[0], frame[1]):
            self.stats.tx_frames += 1
            self.stats.tx_by_kind[kind] += 1
        else:
            self.stats.tx_dropped += 1

    def send_other(self, port: Port, joint: int, frame: p.Frame) -> None:
        """Send a HEARTBEAT or EMCY frame unless the board is silenced."""
        if self.injector.other_frame(joint):
            self.send(port, frame, p.frame_name(frame[0]) or "?")

    def reply(
        self, port: Port, counter: int, now_ns: int, base_ns: int, latency_ns: float
    ) -> None:
        """Every board of ``port`` answers SYNC ``counter`` (board time ``now_ns``).

        The replies go out now, or ``latency_ns`` plus any injected delay after ``base_ns``
        (simulated ns in lock-step, the SYNC's monotonic receipt stamp in real time).
        """
        pre, batch = answer_sync(port.cores, counter, now_ns)
        for joint, frame in pre:
            self.send_other(port, joint, frame)
        stats = self.stats
        stats.sync_replies += 1
        if latency_ns <= 0 and not self.injector.touches_state:  # all of them, now
            self._send_states(port, batch)
            return
        period = self.period_ns
        for delay_s, frame in self.injector.state_frames(batch):
            wait_ns = latency_ns
            if delay_s:
                if self.lockstep:  # whole periods of simulated time
                    wait_ns += math.ceil(delay_s * 1e9 / period - 1e-9) * period
                else:
                    wait_ns += delay_s * 1e9
            if wait_ns <= 0:
                self.send(port, frame, "STATE")
            else:
                self._pending_seq += 1
                heapq.heappush(
                    self.pending, (base_ns + wait_ns, self._pending_seq, port.index, frame)
                )

    def _send_states(self, port: Port, batch: Sequence[tuple[int, p.Frame]]) -> None:
        """Send the STATE frames of ``batch`` on ``port`` now, counted as :meth:`send` does."""
        stats = self.stats
        send = port.bus.send
        sent = 0
        try:
            for _, (can_id, data) in batch:
                if send(can_id, data):
                    sent += 1
                else:
                    stats.tx_dropped += 1
        finally:
            if sent:
                stats.tx_frames += sent
                stats.tx_by_kind["STATE"] += sent

    def flush_due(self, now_ns: float) -> None:
        """Send the delayed replies due at ``now_ns``."""
        pending = self.pending
        while pending and pending[0][0] <= now_ns:
            _, _, index, frame = heapq.heappop(pending)
            self.send(self.ports[index], frame, "STATE")

    def receive(self, port: Port, can_id: int, data: bytes) -> p.DecodedFrame | None:
        """Decode and count a received frame; None when boards have nothing to do with it."""
        stats = self.stats
        stats.rx_frames += 1
        hot = _HOT_PARSERS.get(can_id)
        try:
            # SYNC and TORQUE straight to their parsers (decode's own dispatch, without the
            # checks of flags a bus here never sets; the parsers check the length)
            frame = p.decode(can_id, data) if hot is None else hot[1](can_id, data)
        except DecodeError:
            stats.rx_decode_errors += 1
            return None
        kind = hot[0] if hot is not None else _KIND_OF.get(type(frame))
        if kind is None:
            stats.rx_ignored += 1
            return None
        if kind == "SYNC":
            stats.syncs += 1
        stats.rx_by_kind[kind] += 1
        return frame

    def receive_torque(self, port: Port, can_id: int, data: bytes, now_ns: int) -> None:
        """:meth:`receive` and :meth:`deliver` of a frame with a TORQUE id, without a frame
        object (lock-step's hot path; the same counts)."""
        stats = self.stats
        stats.rx_frames += 1
        try:
            slot, tau, counter8, enable = p.parse_torque_fields(can_id, data)
        except DecodeError:
            stats.rx_decode_errors += 1
            return
        stats.rx_by_kind["TORQUE"] += 1
        for joint, frame in deliver_torque(port.cores, slot, tau, counter8, enable, now_ns):
            self.send_other(port, joint, frame)

    def receive_sync(self, can_id: int, data: bytes) -> int | None:
        """:meth:`receive` of a frame with the SYNC id, without a frame object (lock-step's
        hot path; the same counts): its counter, None when it fails to decode."""
        stats = self.stats
        stats.rx_frames += 1
        try:
            counter = p.parse_sync_counter(can_id, data)
        except DecodeError:
            stats.rx_decode_errors += 1
            return None
        stats.syncs += 1
        stats.rx_by_kind["SYNC"] += 1
        return counter

    def deliver(self, port: Port, frame: p.DecodedFrame, now_ns: int) -> None:
        """A TORQUE or COMMAND frame to every board of the bus."""
        if type(frame) is p.TorqueFrame:
            for joint, out in deliver_torque(port.cores, frame.leg_slot, frame.tau_nm,
                                             frame.counter8, frame.enable, now_ns):
                self.send_other(port, joint, out)
            return
        for board in port.boards:
            for out_frame in board.receive(frame, now_ns):
                self.send_other(port, board.core.joint, out_frame)

    # -- the drives of the other protocols (sim_joints.drive_boards) -------------------------

    def _inject_drive(self, joint: int, fault: p.FaultCode) -> None:
        for port in self.ports:
            for j, drive in self.drive_joints:
                if j == joint and drive in port.drives:
                    self._send_drive_frames(port, inject(drive, fault))

    def _send_drive_frames(self, port: Port, frames: Sequence[p.Frame]) -> None:
        for frame in frames:
            self.send(port, frame, port.protocol)

    def receive_drive(self, port: Port, can_id: int, data: bytes) -> bool:
        """One received frame to the drives of ``port`` (their replies sent now); True for
        the frame that opens a lock-step period there: a CiA 402 bus's SYNC (the drives answer
        it in :meth:`reply_drives`, after the physics step); on an ODrive bus, which has no
        SYNC, the master's cycle is its torque commands, one per axis every cycle: the last
        axis's Set_Input_Torque since the previous period (what the emulator's own thread
        goes by; an arm or a disarm, which add zero torques of their own, then costs one
        extra period. Served in process, the lock-step driver goes by the master's waits:
        :meth:`sim_joints.lockstep.LockstepDriver.serve_queued`)."""
        stats = self.stats
        stats.rx_frames += 1
        if port.protocol == "cia402" and can_id == cia402.SYNC_ID:
            stats.syncs += 1
            stats.rx_by_kind["SYNC"] += 1
            return True
        out, errors = deliver(port.drives, can_id, data, self.t_ns)
        stats.rx_decode_errors += errors
        stats.rx_by_kind[port.protocol] += 1
        self._send_drive_frames(port, out)
        if port.protocol != "odrive" or errors or \
                can_id & _ODRIVE_CMD_MASK != odrive.Cmd.SET_INPUT_TORQUE:
            return False
        commanded = self._commanded.setdefault(port.index, set())
        commanded.add(can_id >> odrive.CMD_BITS)
        if len(commanded) < len(port.drives):
            return False
        commanded.clear()
        return True

    def reply_drives(self, port: Port, now_ns: int) -> None:
        """A drive port's lock-step period, after the physics step: the set-up's frames the
        first time, the SYNC's TPDOs (CiA 402), then every drive's timers."""
        startup = self._startup.pop(port.index, None)
        if startup:
            self._send_drive_frames(port, startup)
        if port.protocol == "cia402":
            self.answer_drive_sync(port, now_ns)
        self.tick_drives(port, now_ns)

    def answer_drive_sync(self, port: Port, now_ns: int) -> None:
        """A CiA 402 bus's SYNC: every drive's synchronous TPDOs, of the joint state now."""
        self._send_drive_frames(port, deliver(port.drives, cia402.SYNC_ID, b"", now_ns)[0])

    def tick_drives(self, port: Port, now_ns: int) -> None:
        """Every drive's timers at ``now_ns``: its boot-up message first, heartbeats, an
        ODrive axis's cyclic estimates, the watchdogs."""
        for drive in port.drives:
            self._send_drive_frames(port, drive.tick(now_ns))

    # -- what the facade shows ------------------------------------------------------------

    def snapshot(self) -> EmulatorSnapshot:
        """A consistent copy of the state (between two frames or steps of the loop)."""
        with self.lock:
            phys = self.physics
            return EmulatorSnapshot(
                time_s=self.t_ns * 1e-9,
                q_rad=phys.q_rad,
                dq_rad_s=phys.dq_rad_s,
                tau_nm=self.tau.copy(),
                board_states=tuple(b.state for b in self.boards),
                board_faults=tuple(b.fault for b in self.boards),
                phase=self.phases[self.phase_index].name if self.phases else "",
                mode=phys.mode,
                payload=phys.payload_attached,
                pelvis_height_m=phys.pelvis_height_m,
            )

