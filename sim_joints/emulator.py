"""The cCub joint emulator: six :class:`~sim_joints.boards.JointBoard` s on the legs' buses,
driving one :class:`~sim_joints.physics.CcubPhysics`.

The emulator plays the boards' side of the protocol exactly as the daemon meets it on the
robot: it receives SYNC, TORQUE and COMMAND frames on each leg's bus and answers with STATE,
HEARTBEAT and EMCY frames, all built and parsed by :mod:`drivers.protocol`. The scenario's
phases (hung, on the ground, payload) switch the physics by simulated time, its home pose is
the initial pose, and its ``[[faults]]`` (plus those a test adds,
:func:`sim_joints.testing.inject`) go through a :class:`~sim_joints.injection.Injector`.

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
    ``time.monotonic_ns``, stepped when a frame arrives (before it is handled) and at least
    every :data:`~sim_joints.realtime.MAX_SLEEP_SUBSTEPS` sub-steps. A
    SYNC samples the encoders at once and the STATE frames leave ``reply_latency_s`` (plus
    any injected delay) later. If the emulator falls more than
    :data:`MAX_CATCHUP_SUBSTEPS` sub-steps behind (a stalled host), it counts an overrun and
    drops the lost time rather than racing to catch up.

Parts
-----
==============================  ==========================================================
module                          job
==============================  ==========================================================
:mod:`sim_joints.emulator`      this facade: checks, lifecycle (thread, in-process service),
                                what callers see (stats, snapshot)
:mod:`sim_joints.ports`         the buses and the boards on each, the multi-bus wait
:mod:`sim_joints.core`          boards, physics and faults: the steps both clocks share
:mod:`sim_joints.lockstep`      the lock-step clock
:mod:`sim_joints.realtime`      the real-time clock
:mod:`sim_joints.testing`       driving and poking the emulator from tests and benchmarks
==============================  ==========================================================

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

import logging
import math
import threading
import time
from collections import Counter
from collections.abc import Sequence
from types import TracebackType
from typing import Self

from drivers.bus import CanBus, InProcessBus
from sim_joints import boardcore
from sim_joints.boards import DEFAULT_DAMPING_NMS, JointBoard
from sim_joints.core import EmulatorCore, EmulatorSnapshot, EmulatorStats, FloatArray
from sim_joints.lockstep import LockstepDriver
from sim_joints.physics import CcubPhysics
from sim_joints.ports import BusFactory
from sim_joints.realtime import MAX_CATCHUP_SUBSTEPS, RealtimeDriver
from tdarc_hil.base.errors import ConfigError, EmulatorError
from tdarc_hil.model.config import RobotConfig
from tdarc_hil.model.scenario import InjectionKind, Scenario

log = logging.getLogger(__name__)

__all__ = [
    "MAX_CATCHUP_SUBSTEPS",
    "BusFactory",
    "Emulator",
    "EmulatorError",
    "EmulatorSnapshot",
    "EmulatorStats",
]


class Emulator:
    """The board side of the cCub: one board per joint, the physics, the fault injection.

    Parameters
    ----------
    robot:
        The robot config; its joint table (:attr:`RobotConfig.joint_names`) must be that of
        the emulator's model, the joints its actuators drive, in order.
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
        #: The board side both clocks drive (:mod:`sim_joints.core`).
        self.core = core = EmulatorCore(
            robot, scenario, buses, lockstep=lockstep, seed=seed, noise_rad=noise_rad,
            damping_nms=damping_nms, physics=physics,
        )
        self.stats = core.stats
        self.injector = core.injector
        self.drives = core.drives
        self.physics = core.physics
        #: The boards, in the config's joint order (:attr:`RobotConfig.joint_names`).
        self.boards = core.boards
        #: The clock: :class:`LockstepDriver` or :class:`RealtimeDriver`.
        self.driver: LockstepDriver | RealtimeDriver = (
            LockstepDriver(core) if lockstep else RealtimeDriver(core, reply_latency_s)
        )
        self._closed = False
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._error: BaseException | None = None
        #: _served: lock-step on in-process buses, served from their waits instead of a thread
        self._running = self._served = False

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
        ports = self.core.ports
        if isinstance(self.driver, LockstepDriver) and all(
            isinstance(port.bus, InProcessBus) for port in ports
        ):
            self._served = self._running = True
            self.driver.waiting = list(ports)
            for port in ports:
                port.bus.set_service(self._serve)  # type: ignore[attr-defined]
            log.info("emulating %d boards on %s (lock-step, in-process; board core %s)",
                     len(self.boards), ", ".join(self.channels), boardcore.IMPLEMENTATION)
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
            for port in self.core.ports:
                if not port.bus.closed:
                    port.bus.set_service(None)  # type: ignore[attr-defined]

    def _serve(self) -> None:
        """In-process lock-step: take every frame queued, as the loop would take them.

        An error ends the service (the other side then hears nothing more) and is raised
        by :meth:`stop` or :meth:`check`, as the thread's would be.
        """
        driver = self.driver
        if not self._served or not isinstance(driver, LockstepDriver):
            return
        t0_ns = time.perf_counter_ns()
        try:
            with self.core.lock:
                driver.serve_queued()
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
        for port in self.core.ports:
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
        until_ns = math.inf if duration_s is None else self.core.t_ns + duration_s * 1e9
        self._running = True
        cpu0 = time.thread_time()
        log.info(
            "emulating %d boards on %s (%s; board core %s)",
            len(self.boards),
            ", ".join(self.channels),
            "lock-step" if self.lockstep else "real time",
            boardcore.IMPLEMENTATION,
        )
        try:
            self.driver.run(stop, until_ns)
        finally:
            self._running = False
            s = self.stats
            s.cpu_s += time.thread_time() - cpu0
            log.info(
                "emulator stopped at t = %.3f s: %d syncs, %d frames in (%d undecodable),"
                " %d out (%d dropped by full queues), %d overruns (%.3f s dropped),"
                " %d faults injected",
                self.time_s,
                s.syncs,
                s.rx_frames,
                s.rx_decode_errors,
                s.tx_frames,
                s.tx_dropped,
                s.overruns,
                s.dropped_s,
                self.injector.total(),
            )

    # -- what callers see -----------------------------------------------------------------

    @property
    def time_s(self) -> float:
        """Simulated time, s."""
        return self.core.t_ns * 1e-9

    @property
    def channels(self) -> tuple[str, ...]:
        """The channels served, one per bus."""
        return tuple(port.channel for port in self.core.ports)

    @property
    def buses(self) -> tuple[CanBus, ...]:
        """The buses served, one per channel."""
        return tuple(port.bus for port in self.core.ports)

    @property
    def served(self) -> bool:
        """Whether the emulator serves in-process buses from their waits (no thread)."""
        return self._served

    @property
    def injected(self) -> Counter[tuple[InjectionKind, str]]:
        """Faults injected so far, by (kind, joint name); see :mod:`sim_joints.injection`."""
        return self.injector.injected

    @property
    def applied_tau_nm(self) -> FloatArray:
        """The torques the boards applied in the last physics step (6,), N m (a copy)."""
        with self.core.lock:
            return self.core.tau.copy()

    def board(self, joint: str | int) -> JointBoard:
        """The board of a joint, by name or index."""
        return self.boards[self.robot.joint_names.index(joint) if isinstance(joint, str)
                           else joint]

    def snapshot(self) -> EmulatorSnapshot:
        """A consistent copy of the state (between two frames or steps of the loop)."""
        return self.core.snapshot()

    def serve_pending(self) -> None:
        """In-process lock-step: answer now what the other side has sent (else nothing)."""
        self._serve()
