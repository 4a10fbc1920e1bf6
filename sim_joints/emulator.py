"""The cCub joint emulator: six :class:`~sim_joints.boards.JointBoard` s on the legs' buses,
driving one :class:`~sim_joints.physics.CcubPhysics`.

The emulator plays the boards' side of the protocol exactly as the daemon meets it on the
robot: it receives SYNC, TORQUE and COMMAND frames on each leg's bus and answers with STATE,
HEARTBEAT and EMCY frames, all built and parsed by :mod:`drivers.protocol`. The scenario's
phases (hung, on the ground, payload) switch the physics by simulated time, its home pose is
the initial pose, and its ``[[faults]]`` (plus those a test adds, :meth:`Emulator.inject`) go
through a :class:`~sim_joints.injection.Injector`.

Clocks
------
Lock-step (``lockstep=True``)
    The physics advances by exactly one control period per SYNC, and only once the SYNC of
    *every* bus it serves has arrived (the legs are coupled through the pelvis). A bus whose
    SYNC has arrived is not read further until the period is simulated, so frames sent after
    a SYNC belong to the next period. With SYNC ``k`` in from all buses, in this order:

    1. the fault entries are brought to the simulated time ``t``; ``fault_frame`` entries
       now due put their boards in FAULT (EMCY sent);
    2. every board's timers run at ``t`` (watchdog expiry -> EMCY; heartbeat if due);
    3. the scenario phase at ``t`` sets the support mode and the payload;
    4. the physics steps one period with the torques the boards apply now: those of the
       setpoints received before SYNC ``k`` (zero-order hold); ``t += period``;
    5. the boards sample the new joint state; delayed replies now due go out; then each
       board answers with its STATE frame echoing its bus's counter ``k`` (bus by bus, joint
       order), through the fault injector.

    The boards' clock is the simulated time, so a run depends on the frames received and
    the seed only: two runs with the same inputs send the same frames. ``reply_latency_s``
    is not used; injected reply delays count in simulated time, rounded up to whole periods.
Real time (``lockstep=False``)
    The physics advances in fixed sub-steps of MuJoCo's time step (0.5 ms) on
    ``time.monotonic_ns``; between sub-steps the emulator answers frames as they arrive. A
    SYNC samples the encoders at once and the STATE frames leave ``reply_latency_s`` (plus
    any injected delay) later. If the emulator falls more than
    :data:`MAX_CATCHUP_SUBSTEPS` sub-steps behind (a stalled host), it counts an overrun and
    drops the lost time rather than racing to catch up.

Use
---
In-process (the tests and the demo, on python-can's ``virtual`` interface)::

    with Emulator(robot, scenario, lockstep=True, seed=1) as emu:   # starts a thread
        ...                                   # the daemon talks to it on the same channels
        emu.snapshot()                        # physics and board states, applied torques
    # leaving stops the thread, re-raises its error if it failed, closes the buses

or ``emu.start()`` / ``emu.stop()``, or ``emu.run(stop_event)`` in the caller's thread. As a
process: ``sim-joints`` (:mod:`sim_joints.cli`).
"""

from __future__ import annotations

import heapq
import logging
import math
import threading
import time
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from types import TracebackType
from typing import Final, Self

import numpy as np
from numpy.typing import NDArray

from drivers import protocol as p
from drivers.bus import CanBus, CanFilter, InProcessBus, board_filters, open_bus, wait_any
from sim_joints.boards import DEFAULT_DAMPING_NMS, JointBoard
from sim_joints.drive import DriveParams, Drives
from sim_joints.injection import Injector, make_injection
from sim_joints.physics import DEFAULT_SUBSTEPS, CcubPhysics
from tdarc_hil.base.errors import ConfigError, DecodeError, EmulatorError
from tdarc_hil.model.config import RobotConfig
from tdarc_hil.model.scenario import JOINT_NAMES, Injection, InjectionKind, Mode, Phase, Scenario

log = logging.getLogger(__name__)

__all__ = [
    "MAX_CATCHUP_SUBSTEPS",
    "BusFactory",
    "Emulator",
    "EmulatorError",
    "EmulatorSnapshot",
    "EmulatorStats",
]

FloatArray = NDArray[np.float64]

#: Opens the bus of one channel: ``factory(interface, channel, filters)``.
BusFactory = Callable[[str, str, Sequence[CanFilter]], CanBus]

#: Real time: sub-steps the emulator catches up at most before it drops the lost time.
MAX_CATCHUP_SUBSTEPS: Final = 20
#: Frames the real-time loop handles in a row before it looks at the physics clock again.
MAX_FRAMES_PER_WAKE: Final = 64
#: Longest single wait for a frame, s: how quickly the loop notices its stop event.
IDLE_WAIT_S: Final = 0.05

_NO_DUE: Final = math.inf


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
    #: CPU time of the thread(s) that ran :meth:`Emulator.run`, s; served in-process, the
    #: time of its turns in the caller's thread (no system call per turn: a CPU-time clock
    #: costs a few microseconds a call there, a measurable share of a lock-step period)
    cpu_s: float = 0.0
    rx_by_kind: Counter[str] = field(default_factory=Counter)  #: frames received, by type
    tx_by_kind: Counter[str] = field(default_factory=Counter)  #: frames sent, by type


@dataclass(frozen=True, slots=True)
class EmulatorSnapshot:
    """The emulator's state at one instant (arrays are copies), joint order of JOINT_NAMES."""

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


class _Port:
    """One bus and the boards on it."""

    __slots__ = ("boards", "bus", "channel", "index", "owned", "sync")

    def __init__(self, index: int, channel: str, bus: CanBus, owned: bool) -> None:
        self.index = index
        self.channel = channel
        self.bus = bus
        self.owned = owned
        self.boards: list[tuple[int, JointBoard]] = []  # (joint index, board)
        self.sync: int | None = None  # lock-step: counter of the SYNC this bus waits at


def _drives_of(robot: RobotConfig, seed: int) -> Drives | None:
    """The drive model of ``robot.plant``; None for an ideal drive."""
    plant = robot.plant
    drive = DriveParams(
        torque_lag_s=plant.torque_lag_s,
        transport_delay_periods=plant.transport_delay_periods,
        ripple_nm=plant.ripple_nm,
        ripple_cycles_per_rev=plant.ripple_cycles_per_rev,
        stribeck_nm=plant.stribeck_nm,
        stribeck_velocity_rad_s=plant.stribeck_velocity_rad_s,
    )
    return None if drive.ideal else Drives(drive, len(robot.joints), seed=seed)


def _physics_for(robot: RobotConfig, physics: CcubPhysics | None,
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


def _default_factory(interface: str, channel: str, filters: Sequence[CanFilter]) -> CanBus:
    return open_bus(interface, channel, filters=filters)


class Emulator:
    """The board side of the cCub: one board per joint, the physics, the fault injection.

    Parameters
    ----------
    robot:
        The robot config; its six joints must be those of :data:`JOINT_NAMES`, in order.
    scenario:
        Phases, home pose and fault entries; None: hung at the zero pose, no faults.
    buses:
        One open bus per distinct channel of ``robot.legs`` (in the legs' order; not closed by
        the emulator), or a :data:`BusFactory` (its buses are the emulator's, closed by
        :meth:`close`), or None: :func:`drivers.bus.open_bus` on ``robot.bus.interface``
        with :func:`drivers.bus.board_filters`.
    lockstep:
        Lock-step (True) or real time (False); see the module docstring.
    seed:
        Seeds the encoder noise, the ripple phases and the fault draws.
    reply_latency_s:
        Real time only: delay from a SYNC to the STATE replies, s.
    noise_rad:
        Standard deviation of the Gaussian encoder noise, rad; None: the robot config's
        ``plant.encoder_noise_rad``.
    damping_nms:
        Joint damping a board applies after its watchdog expired, N m s/rad.
    physics:
        A physics to use instead of a new :class:`CcubPhysics` (it is reset).
    """

    def __init__(
        self,
        robot: RobotConfig,
        scenario: Scenario | None = None,
        buses: Sequence[CanBus] | BusFactory | None = None,
        *,
        lockstep: bool,
        seed: int = 0,
        reply_latency_s: float = 0.0,
        noise_rad: float | None = None,
        damping_nms: float = DEFAULT_DAMPING_NMS,
        physics: CcubPhysics | None = None,
    ) -> None:
        names = tuple(j.name for j in robot.joints)
        if names != JOINT_NAMES:
            raise ConfigError(
                f"{robot.source}: the emulator plays the joints {', '.join(JOINT_NAMES)};"
                f" the config has {', '.join(names)}"
            )
        if not reply_latency_s >= 0.0:
            raise ConfigError(f"reply_latency_s = {reply_latency_s!r} must be >= 0 s")
        plant = robot.plant
        if noise_rad is None:
            noise_rad = plant.encoder_noise_rad
        if not noise_rad >= 0.0:
            raise ConfigError(f"noise_rad = {noise_rad!r} must be >= 0 rad")
        self.robot = robot
        self.scenario = scenario
        self.lockstep = lockstep
        self.seed = seed
        self.reply_latency_s = reply_latency_s
        self.stats = EmulatorStats()

        seeds = np.random.SeedSequence(seed).spawn(len(names) + 1)
        self.injector = Injector(
            scenario.injections if scenario is not None else (), seed=seeds[-1], joint_names=names
        )

        self.drives = _drives_of(robot, seed)
        self.physics = _physics_for(robot, physics, self.drives)
        self._period_ns = round(robot.period_s * 1e9)
        self._sub_ns = round(self.physics.timestep_s * 1e9)

        # channels in the legs' order; a leg's slot is its index among the legs of its bus
        channels: list[str] = []
        slots: list[tuple[int, int]] = []  # per leg: (port index, leg slot)
        per_channel: Counter[str] = Counter()
        for leg in robot.legs:
            if leg.channel not in channels:
                channels.append(leg.channel)
            slots.append((channels.index(leg.channel), per_channel[leg.channel]))
            per_channel[leg.channel] += 1

        self._ports: list[_Port] = []
        self._closed = False
        self._open_ports(channels, slots, buses)

        #: The boards, in joint order (:data:`JOINT_NAMES`).
        self.boards = self._make_boards(slots, damping_nms, noise_rad, seeds)
        self._port_of_joint = {j: port for port in self._ports for j, _ in port.boards}

        self._phases: tuple[Phase, ...] = scenario.phases if scenario is not None else ()
        self._phase_index = 0
        self._tau = np.zeros(len(self.boards))
        self._t_ns = 0
        self._wall0_ns = self._lag_ns = 0
        self._pending: list[tuple[float, int, int, p.Frame]] = []  # (due ns, seq, port, frame)
        self._pending_seq = 0
        self._rr = 0
        self._lock = threading.RLock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._error: BaseException | None = None
        #: _served: lock-step on in-process buses, served from their waits instead of a thread
        self._running = self._served = False
        self._waiting = list(self._ports)  # lock-step: the buses whose SYNC has not come yet
        self._reset_physics()

    # -- set-up -----------------------------------------------------------------------------

    def _open_ports(
        self,
        channels: Sequence[str],
        slots: Sequence[tuple[int, int]],
        buses: Sequence[CanBus] | BusFactory | None,
    ) -> None:
        if buses is not None and not callable(buses):
            given = list(buses)
            if len(given) != len(channels):
                raise ConfigError(
                    f"the emulator needs {len(channels)} bus(es), one per channel"
                    f" ({', '.join(channels)}); got {len(given)}"
                )
            for i, (channel, bus) in enumerate(zip(channels, given, strict=True)):
                self._ports.append(_Port(i, channel, bus, owned=False))
            return
        factory = _default_factory if buses is None else buses
        try:
            for i, channel in enumerate(channels):
                leg_slots = [slot for port, slot in slots if port == i]
                interface = str(self.robot.bus.interface.value)
                bus = factory(interface, channel, board_filters(leg_slots))
                self._ports.append(_Port(i, channel, bus, owned=True))
        except BaseException:
            for port in self._ports:
                port.bus.close()
            raise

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
                )
                boards.append(board)
                self._ports[port_index].boards.append((j, board))
        return tuple(boards)

    def _reset_physics(self) -> None:
        scen = self.scenario
        home = scen.home_q_rad if scen is not None else np.zeros(len(self.boards))
        first = scen.phase_at(0.0) if scen is not None else None
        phys = self.physics
        phys.set_payload(first.payload if first is not None else False)
        phys.reset(home, mode=first.mode if first is not None else Mode.HUNG)
        if self.drives is not None:
            self.drives.reset()
        self._phase_index = 0
        self._measure()

    # -- lifecycle --------------------------------------------------------------------------

    def start(self) -> None:
        """Run the emulator in a background thread (see :meth:`stop`).

        In lock-step on :class:`~drivers.bus.InProcessBus` es there is no thread: the
        emulator becomes the buses' service, run whenever the other side waits on a bus
        (:meth:`~drivers.bus.InProcessBus.set_service`), in the caller's thread.
        """
        if self._closed:
            raise EmulatorError("emulator is closed")
        if self._thread is not None or self._served:
            raise EmulatorError("emulator already started")
        self._stop.clear()
        if self.lockstep and all(isinstance(port.bus, InProcessBus) for port in self._ports):
            self._served = self._running = True
            self._waiting = list(self._ports)
            for port in self._ports:
                port.bus.set_service(self._serve)  # type: ignore[attr-defined]
            log.info("emulating %d boards on %s (lock-step, in-process)", len(self.boards),
                     ", ".join(port.channel for port in self._ports))
            return
        self._thread = threading.Thread(
            target=self._thread_main, name="sim-joints-emulator", daemon=True
        )
        self._thread.start()

    def _thread_main(self) -> None:
        try:
            self.run(self._stop)
        except BaseException as err:  # handed to stop() / check()
            self._error = err
            log.debug("emulator thread failed", exc_info=True)

    def stop(self, timeout_s: float = 5.0) -> None:
        """Stop the background thread; re-raise the error that ended it, if one did.

        Raises
        ------
        EmulatorError
            The thread did not end within ``timeout_s``.
        """
        self._stop.set()
        self._unserve()
        thread = self._thread
        if thread is not None:
            thread.join(timeout_s)
            if thread.is_alive():
                raise EmulatorError(f"emulator thread did not stop within {timeout_s} s")
            self._thread = None
        self.check()

    def _unserve(self) -> None:
        if self._served:
            self._served = self._running = False
            for port in self._ports:
                if not port.bus.closed:
                    port.bus.set_service(None)  # type: ignore[attr-defined]

    def _serve(self) -> None:
        """In-process lock-step: take every frame queued, as the loop would take them.

        An error ends the service (the other side then hears nothing more) and is raised
        by :meth:`stop` or :meth:`check`, as the thread's would be.
        """
        if not self._served:
            return
        t0_ns = time.perf_counter_ns()
        try:
            with self._lock:
                while (got := self._poll(self._waiting)) is not None:
                    self._lockstep_take(*got)
        except Exception as err:
            self._error = err
            self._unserve()
            log.debug("emulator service failed", exc_info=True)
        finally:
            self.stats.cpu_s += (time.perf_counter_ns() - t0_ns) * 1e-9

    def check(self) -> None:
        """Re-raise the error that ended the background thread, if one did (once)."""
        err, self._error = self._error, None
        if err is not None:
            raise err

    @property
    def running(self) -> bool:
        """Whether :meth:`run` is executing (in the background thread or elsewhere)."""
        return self._running

    def close(self) -> None:
        """Stop the thread if it runs and close the buses the emulator opened; idempotent.

        An error of the thread is not raised here: call :meth:`stop` first to see it.
        """
        if self._closed:
            return
        self._stop.set()
        self._unserve()
        thread = self._thread
        if thread is not None:
            thread.join(5.0)
            self._thread = None
        self._closed = True
        for port in self._ports:
            if port.owned:
                port.bus.close()

    def __enter__(self) -> Self:
        """Start the background thread (unless started already)."""
        if self._thread is None:
            self.start()
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        try:
            if exc is None:
                self.stop()
            else:
                try:
                    self.stop()
                except Exception as err:
                    exc.add_note(f"the emulator thread failed too: {err!r}")
        finally:
            self.close()

    def serve_forever(self) -> None:
        """Run in this thread until :meth:`request_stop` (or another thread's :meth:`stop`)."""
        self.run(self._stop)

    def request_stop(self) -> None:
        """Ask :meth:`run` / :meth:`serve_forever` to return (safe from a signal handler)."""
        self._stop.set()

    def run(
        self, stop_event: threading.Event | None = None, *, duration_s: float | None = None
    ) -> None:
        """Serve the buses in this thread until ``stop_event`` is set or, if given,
        ``duration_s`` of simulated time have passed.

        Raises
        ------
        BusError
            A bus failed (an interface went down).
        SimulationDivergedError
            The physics became unstable.
        """
        if self._closed:
            raise EmulatorError("emulator is closed")
        if self._served:
            raise EmulatorError("run() while the emulator serves in-process buses")
        stop = stop_event if stop_event is not None else self._stop
        until_ns = math.inf if duration_s is None else self._t_ns + duration_s * 1e9
        self._running = True
        cpu0 = time.thread_time()
        log.info(
            "emulating %d boards on %s (%s)",
            len(self.boards),
            ", ".join(port.channel for port in self._ports),
            "lock-step" if self.lockstep else "real time",
        )
        try:
            if self.lockstep:
                self._run_lockstep(stop, until_ns)
            else:
                self._run_realtime(stop, until_ns)
        finally:
            self._running = False
            s = self.stats
            s.cpu_s += time.thread_time() - cpu0
            log.info(
                "emulator stopped at t = %.3f s: %d syncs, %d frames in (%d undecodable),"
                " %d out (%d dropped by full queues), %d overruns, %d faults injected",
                self.time_s,
                s.syncs,
                s.rx_frames,
                s.rx_decode_errors,
                s.tx_frames,
                s.tx_dropped,
                s.overruns,
                self.injector.total(),
            )

    # -- what tests see -------------------------------------------------------------------

    @property
    def time_s(self) -> float:
        """Simulated time, s."""
        return self._t_ns * 1e-9

    @property
    def channels(self) -> tuple[str, ...]:
        """The channels served, one per bus."""
        return tuple(port.channel for port in self._ports)

    @property
    def buses(self) -> tuple[CanBus, ...]:
        """The buses served, one per channel."""
        return tuple(port.bus for port in self._ports)

    @property
    def injected(self) -> Counter[tuple[InjectionKind, str]]:
        """Faults injected so far, by (kind, joint name); see :mod:`sim_joints.injection`."""
        return self.injector.injected

    @property
    def applied_tau_nm(self) -> FloatArray:
        """The torques the boards applied in the last physics step (6,), N m (a copy)."""
        with self._lock:
            return self._tau.copy()

    def board(self, joint: str | int) -> JointBoard:
        """The board of a joint, by name or index."""
        return self.boards[JOINT_NAMES.index(joint) if isinstance(joint, str) else joint]

    def snapshot(self) -> EmulatorSnapshot:
        """A consistent copy of the state (between two frames or steps of the loop)."""
        with self._lock:
            phys = self.physics
            return EmulatorSnapshot(
                time_s=self.time_s,
                q_rad=phys.q_rad,
                dq_rad_s=phys.dq_rad_s,
                tau_nm=self._tau.copy(),
                board_states=tuple(b.state for b in self.boards),
                board_faults=tuple(b.fault for b in self.boards),
                phase=self._phases[self._phase_index].name if self._phases else "",
                mode=phys.mode,
                payload=phys.payload_attached,
                pelvis_height_m=phys.pelvis_height_m,
            )

    def wait(self, predicate: Callable[[Self], bool], timeout_s: float) -> bool:
        """Poll ``predicate(self)`` (under the state lock) until true or ``timeout_s``.

        Re-raises the background thread's error if it failed meanwhile.
        """
        deadline = time.monotonic() + timeout_s
        while True:
            self._serve()  # in-process: what has been sent is answered now
            with self._lock:
                if predicate(self):
                    return True
            self.check()
            if self._served:
                return False  # in-process, nothing changes until the caller sends more
            if time.monotonic() >= deadline:
                return False
            time.sleep(0.001)

    def inject(
        self,
        kind: InjectionKind | str,
        target: str = "all",
        *,
        duration_s: float | None = None,
        fraction: float | None = None,
        delay_s: float | None = None,
        code: int | None = None,
    ) -> Injection:
        """Inject a fault from now (simulated time) for ``duration_s`` (None: for good).

        ``target`` is ``"all"``, a leg or a joint name; the parameters are those of the
        scenario file (:func:`sim_joints.injection.make_injection`). Returns the entry added.
        """
        t0 = self.time_s
        inj = make_injection(
            kind,
            target,
            t_start_s=t0,
            t_end_s=math.inf if duration_s is None else t0 + duration_s,
            fraction=fraction,
            delay_s=delay_s,
            code=code,
        )
        self.injector.add(inj)
        return inj

    def clear_injections(self) -> None:
        """Remove every injection (the scenario's too); the counts are kept."""
        self.injector.clear()

    # -- the period: shared by both clocks -------------------------------------------------

    def _measure(self) -> None:
        qs, dqs = self.physics.joint_state()
        for q, dq, board in zip(qs, dqs, self.boards, strict=True):
            board.set_joint_state(q, dq)

    def _begin_step(self, t_ns: int) -> None:
        """Faults, board timers and scenario phase at board time ``t_ns``, before a step."""
        t_s = t_ns * 1e-9
        for trig in self.injector.update(t_s):
            port = self._port_of_joint[trig.joint]
            for frame in self.boards[trig.joint].inject_fault(trig.fault, trig.detail):
                self._send_other(port, trig.joint, frame)
        for port in self._ports:
            for joint, board in port.boards:
                for frame in board.tick(t_ns):
                    self._send_other(port, joint, frame)
        phases = self._phases
        i = self._phase_index
        if i + 1 < len(phases) and t_s >= phases[i + 1].t0_s:
            while i + 1 < len(phases) and t_s >= phases[i + 1].t0_s:
                i += 1
            self._phase_index = i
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

    def _step(self, dt_ns: int) -> None:
        tau = self._tau
        for j, board in enumerate(self.boards):
            tau[j] = board.applied_torque()
        whole = dt_ns == self._period_ns
        motor = tau if self.drives is None else self.drives.delayed(
            tau, 1 if whole else self.physics.substeps)
        if whole:
            self.physics.step(motor)
        else:
            self.physics.step(motor, dt_ns * 1e-9)
        self._t_ns += dt_ns
        self.stats.physics_steps += 1
        self._measure()

    def _send(self, port: _Port, frame: p.Frame, kind: str) -> None:
        if port.bus.send(frame[0], frame[1]):
            self.stats.tx_frames += 1
            self.stats.tx_by_kind[kind] += 1
        else:
            self.stats.tx_dropped += 1

    def _send_other(self, port: _Port, joint: int, frame: p.Frame) -> None:
        """Send a HEARTBEAT or EMCY frame unless the board is silenced."""
        if self.injector.other_frame(joint):
            self._send(port, frame, p.frame_name(frame[0]) or "?")

    def _reply(
        self, port: _Port, counter: int, now_ns: int, base_ns: int, latency_ns: float
    ) -> None:
        """Every board of ``port`` answers SYNC ``counter`` (board time ``now_ns``).

        The replies go out now, or ``latency_ns`` plus any injected delay after ``base_ns``
        (simulated ns in lock-step, the SYNC's monotonic receipt stamp in real time).
        """
        batch = []
        for joint, board in port.boards:
            pre, state = board.sync(counter, now_ns)
            for frame in pre:
                self._send_other(port, joint, frame)
            batch.append((joint, state))
        period = self._period_ns
        self.stats.sync_replies += 1
        for delay_s, frame in self.injector.state_frames(batch):
            wait_ns = latency_ns
            if delay_s:
                if self.lockstep:  # whole periods of simulated time
                    wait_ns += math.ceil(delay_s * 1e9 / period - 1e-9) * period
                else:
                    wait_ns += delay_s * 1e9
            if wait_ns <= 0:
                self._send(port, frame, "STATE")
            else:
                self._pending_seq += 1
                heapq.heappush(
                    self._pending, (base_ns + wait_ns, self._pending_seq, port.index, frame)
                )

    def _flush_due(self, now_ns: float) -> None:
        pending = self._pending
        while pending and pending[0][0] <= now_ns:
            _, _, index, frame = heapq.heappop(pending)
            self._send(self._ports[index], frame, "STATE")

    def _receive(self, port: _Port, can_id: int, data: bytes) -> p.DecodedFrame | None:
        """Decode and count a received frame; None when boards have nothing to do with it."""
        stats = self.stats
        stats.rx_frames += 1
        try:
            frame = p.decode(can_id, data)
        except DecodeError:
            stats.rx_decode_errors += 1
            return None
        if isinstance(frame, p.SyncFrame):
            stats.syncs += 1
            stats.rx_by_kind["SYNC"] += 1
            return frame
        if isinstance(frame, p.TorqueFrame):
            stats.rx_by_kind["TORQUE"] += 1
            return frame
        if isinstance(frame, p.CommandFrame):
            stats.rx_by_kind["COMMAND"] += 1
            return frame
        stats.rx_ignored += 1
        return None

    def _deliver(self, port: _Port, frame: p.DecodedFrame, now_ns: int) -> None:
        """A TORQUE or COMMAND frame to every board of the bus."""
        for joint, board in port.boards:
            for out in board.receive(frame, now_ns):
                self._send_other(port, joint, out)

    # -- waiting for frames -----------------------------------------------------------------

    def _next_frame(
        self, ports: Sequence[_Port], timeout_s: float
    ) -> tuple[_Port, bytes, int, int] | None:
        """The next frame of any of ``ports``: (port, data, id, stamp), or None on timeout."""
        if len(ports) == 1:
            port = ports[0]
            rx = port.bus.recv(timeout_s)
            return None if rx is None else (port, rx.data, rx.can_id, rx.stamp_ns)
        got = self._poll(ports)
        if got is not None or timeout_s <= 0.0:
            return got
        buses = [port.bus for port in ports]
        deadline = time.monotonic() + timeout_s
        while wait_any(buses, timeout_s):
            got = self._poll(ports)
            if got is not None:
                return got
            # what woke us was dropped by the bus (an error frame, a filtered one): wait on
            timeout_s = deadline - time.monotonic()
            if timeout_s <= 0.0:
                break
        return None

    def _poll(self, ports: Sequence[_Port]) -> tuple[_Port, bytes, int, int] | None:
        """A frame already received on one of ``ports`` (taken in turn), or None."""
        n = len(ports)
        start = self._rr
        for k in range(n):
            port = ports[(start + k) % n]
            rx = port.bus.recv(0.0)
            if rx is not None:
                self._rr = start + k + 1
                return port, rx.data, rx.can_id, rx.stamp_ns
        return None

    # -- lock-step ------------------------------------------------------------------------

    def _run_lockstep(self, stop: threading.Event, until_ns: float) -> None:
        self._waiting = list(self._ports)
        lock = self._lock
        while not stop.is_set() and self._t_ns < until_ns:
            got = self._next_frame(self._waiting, IDLE_WAIT_S)
            if got is None:
                continue
            with lock:
                self._lockstep_take(*got)

    def _lockstep_take(self, port: _Port, data: bytes, can_id: int, _stamp_ns: int) -> None:
        """One frame in lock-step: a SYNC holds its bus until every bus has sent one."""
        frame = self._receive(port, can_id, data)
        if frame is None:
            return
        if isinstance(frame, p.SyncFrame):
            port.sync = frame.counter
            self._waiting.remove(port)
            if not self._waiting:
                self._lockstep_period()
                self._waiting = list(self._ports)
        else:
            self._deliver(port, frame, self._t_ns)

    def _lockstep_period(self) -> None:
        """Every bus has sent its SYNC: simulate one period, then answer them all."""
        self._begin_step(self._t_ns)
        self._step(self._period_ns)
        now = self._t_ns
        self._flush_due(now)
        counters = {port.sync for port in self._ports}
        if len(counters) > 1:
            self.stats.sync_mismatches += 1
        for port in self._ports:
            assert port.sync is not None
            self._reply(port, port.sync, now, now, 0.0)
            port.sync = None
        self.stats.lockstep_periods += 1  # after every reply of the period has been sent

    def step_lockstep(self, counters: Sequence[int] | int) -> None:
        """Simulate one lock-step period as if SYNC ``counters`` (one per bus) had arrived.

        For tests and benchmarks that drive the emulator without its loop (``run`` must not
        be running); the replies go out on the buses as usual.
        """
        if self._running:
            raise EmulatorError("step_lockstep() while the emulator loop runs")
        values = [counters] * len(self._ports) if isinstance(counters, int) else counters
        with self._lock:
            for port, counter in zip(self._ports, values, strict=True):
                port.sync = counter & p.COUNTER_MASK
                self.stats.syncs += 1
            self._lockstep_period()

    def process_frames(self) -> int:
        """Lock-step without the loop: handle the TORQUE/COMMAND frames already received.

        Reads every bus until it is empty (a SYNC read here is counted and ignored; use
        :meth:`step_lockstep`). Returns the number of frames read.
        """
        if self._running:
            raise EmulatorError("process_frames() while the emulator loop runs")
        n = 0
        with self._lock:
            for port in self._ports:
                for rx in port.bus.drain():
                    n += 1
                    frame = self._receive(port, rx.can_id, rx.data)
                    if frame is not None and not isinstance(frame, p.SyncFrame):
                        self._deliver(port, frame, self._t_ns)
        return n

    # -- real time ------------------------------------------------------------------------

    def _run_realtime(self, stop: threading.Event, until_ns: float) -> None:
        sub_ns = self._sub_ns
        latency_ns = self.reply_latency_s * 1e9
        ports = self._ports
        lock = self._lock
        self._wall0_ns = time.monotonic_ns() - self._t_ns
        self._lag_ns = 0
        next_ns = time.monotonic_ns() + sub_ns
        while not stop.is_set() and self._t_ns < until_ns:
            now = time.monotonic_ns()
            if now >= next_ns:
                behind = (now - next_ns) // sub_ns + 1
                with lock:
                    if behind > MAX_CATCHUP_SUBSTEPS:
                        self.stats.overruns += 1
                        self._lag_ns += (behind - 1) * sub_ns
                        next_ns += (behind - 1) * sub_ns
                        behind = 1
                    for _ in range(behind):
                        self._begin_step(self._t_ns)
                        self._step(sub_ns)
                next_ns += behind * sub_ns
                now = time.monotonic_ns()
            if self._pending:
                with lock:
                    self._flush_due(now)
            wake = next_ns if not self._pending else min(next_ns, self._pending[0][0])
            got = self._next_frame(ports, max(wake - now, 0) * 1e-9)
            # what has arrived is answered before the physics steps again (up to a bound, so a
            # flood cannot stop the physics): on a host too slow for real time, stepping between
            # single frames would let them pile up and every reply come late
            handled = 0
            while got is not None:
                port, data, can_id, stamp_ns = got
                with lock:
                    frame = self._receive(port, can_id, data)
                    if frame is not None:
                        board_ns = stamp_ns - self._wall0_ns - self._lag_ns
                        if isinstance(frame, p.SyncFrame):
                            self._reply(port, frame.counter, board_ns, stamp_ns, latency_ns)
                        else:
                            self._deliver(port, frame, board_ns)
                handled += 1
                if handled == MAX_FRAMES_PER_WAKE:
                    break  # the rest after the physics has had its turn
                got = self._next_frame(ports, 0.0)
