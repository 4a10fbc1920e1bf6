"""The 1 kHz control loop: per leg SYNC, state frames, estimation, control law, safety, torque.

One :class:`Daemon` drives every leg of a robot, each on its own CAN bus, on absolute deadlines
of one clock (:mod:`tdarc_hil.loop.timing`): CLOCK_MONOTONIC in real time, simulated time in
lock-step. A cycle ``k`` at deadline ``t_k``:

1. wake at ``t_k`` (lateness = wake - deadline), send SYNC(k) on every bus;
2. collect the state frames answering SYNC(k) until every joint has replied or the reply
   deadline ``t_k + reply_deadline_s`` passes (lock-step: until all replied, or a wall-clock
   timeout); heartbeats and EMCY frames are handled as they come;
3. check freshness: a joint whose last valid state is older than ``stale_periods`` periods
   (stamped on the loop's clock at receipt) is a fault;
4. per leg whose three joints answered this cycle: estimation, the control law with the
   measured ``dt`` since that leg's previous sample (wake-up to wake-up), and the safety layer;
   a leg with a missing reply holds its previous command for this cycle;
5. one TORQUE frame per leg: the command, enabled, in RUNNING and (with ``fault_torque =
   "damping"``) in FAULT; in every other state, and in FAULT with ``"zero"``, the frame carries
   zero torque, disabled, whatever a command buffer holds (DISARMED means zero);
6. only then what this cycle's torque did not need: the timing statistics (the replies'
   latency and the missed replies among them), the cycle's sample to the sinks, the garbage
   collector's safe point, the late-cycle attribution; the next deadline is ``t_k + period``
   (a cycle that ends past it is an overrun and the schedule skips the missed periods instead
   of bursting); and, while RUNNING, the desired trajectory of the next sample, evaluated
   ahead at that next deadline.

Steps 2-5 are the critical path, SYNC -> replies -> torque frames out; step 6 runs while the
boards apply the torque. The trajectory therefore follows the nominal schedule: sample ``k``
of a run armed at deadline ``t_a`` gets the desired state at ``t_k - t_a``, a multiple of the
period, not at its wake-up time (a late wake-up still tracks the point of the path it was due
for, and the estimator's ``dt``, which must be the interval actually sampled, stays the
measured one). In lock-step the wake-up is the deadline, so the two are the same. A sample
whose desired state is not finite faults in its own cycle, as if evaluated there.

States (:class:`DaemonState`): DISARMED at start (zero torque, boards disabled); ARMED after an
explicit arm once every board has been heard and is healthy (an ARM command is sent and the
daemon waits for every board to report itself enabled); RUNNING once they have, with the
trajectory blended from the measured pose; FAULT, latched, on any :class:`FaultReason`. A fault
commands safe torque (zero and disabled, or damping), resets the adaptive gains and the
estimation history, and is left only by an explicit clear (to DISARMED, boards cleared).
Nothing received over the bus or the control socket can re-enable a faulted daemon by itself.

What the loop did goes out by push, never by polling: every cycle's :class:`CycleSample` to
each of the daemon's ``sinks`` (:class:`DaemonSink`: the telemetry sink, the in-memory recorder,
the tracking statistics), and its events as they happen (:data:`DaemonEvent`: the loop's start,
each state change, each fault, a :class:`CounterSnapshot` every ``counters_every_cycles``
cycles and one at shutdown). A sink needs nothing else of the daemon.

Desired positions beyond a joint's limits are *held at the limit*: the scenario loader refuses
a trajectory outside the envelope, and should one still ask for more (a scenario built without
the limits), the trajectory's position is clipped to ``[q_min_rad, q_max_rad]`` with zero
desired velocity and acceleration for that joint before the blend from the measured pose
(:class:`~tdarc_hil.model.scenario.SmoothStart`), and the cycle is counted in ``envelope_holds``.
Letting the joint go limp there (removing the outward torque only, as the safety layer does)
would let gravity or the payload carry it past its limit; holding it at the limit keeps the
robot where it was asked to stop.
"""

from __future__ import annotations

import dataclasses
import enum
import logging
import math
import operator
import struct
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, NamedTuple, Protocol

import numpy as np
from numpy.typing import NDArray

from drivers import protocol as p
from drivers.bus import BusState, CanBus, RxFrame, wait_any
from tdarc_hil.base.errors import BusError, ConfigError, DecodeError, InterfaceDownError
from tdarc_hil.control import kernel as _kernel
from tdarc_hil.control.kernel import LegKernel
from tdarc_hil.control.safety import JointLimits, first_non_finite
from tdarc_hil.loop import hotpath as _hot
from tdarc_hil.loop.latency import Attribution, GcPolicy
from tdarc_hil.loop.timing import Clock, Window
from tdarc_hil.model.config import FaultTorque, LegConfig, RobotConfig
from tdarc_hil.model.params import ControlParams
from tdarc_hil.model.scenario import Scenario, SmoothStart

log = logging.getLogger(__name__)

FloatArray = NDArray[np.float64]

#: Wall-clock wait for replies in lock-step before a joint counts as missing this cycle. Long,
#: so that a loaded machine does not turn a slow emulator into lost frames (a lock-step run
#: must depend on the frames only); runs that inject losses on purpose pass a shorter one.
LOCKSTEP_REPLY_TIMEOUT_S = 2.0
# Status bits as plain ints: IntFlag's operators cost microseconds each in the 1 kHz path.
_BAD_STATUS = int(p.StatusBits.FAULT | p.StatusBits.WATCHDOG)
_WATCHDOG = int(p.StatusBits.WATCHDOG)
_ENABLED = int(p.StatusBits.ENABLED)
#: Cycles between two marks of each bus's traffic (what a stale fault's hint compares with).
_LOAD_MARK_CYCLES = 100
#: A bus carrying more than this many times its own traffic (SYNC, replies, TORQUE,
#: heartbeats), or the daemon receiving more frames that are not replies than replies, is
#: called flooded in a stale fault's message.
_FLOOD_FACTOR = 2.0
#: The newest cycles whose timing a control-socket answer reports (the summary reports all).
STATUS_TIMING_CYCLES = 1000
_new_tuple = tuple.__new__
#: The ids of STATE frames (any node): the daemon's hot path.
_STATE_FIRST = p.STATE_BASE + p.NODE_ID_MIN
_STATE_LAST = p.STATE_BASE + p.NODE_ID_MAX
#: Every leg has its own bus: its TORQUE frame is slot 0's.
_TORQUE_ID = p.TORQUE_BASE
#: Overruns tolerated within one second of cycles before the loop faults.
_OVERRUN_WINDOW_CYCLES = 1000
#: How often, and how far apart, the shutdown offers each of its final frames to a full
#: transmit queue again (about 100 ms on a running host; tries, not a deadline: a host that
#: stalls the daemon meanwhile does not use them up before the kernel has drained the queue)
_FINAL_FRAME_TRIES = 100
_FINAL_FRAME_GAP_S = 0.001
#: Cycles between two :class:`CounterSnapshot` events (10 Hz at 1 kHz).
COUNTERS_EVERY_CYCLES = 100


class DaemonState(enum.IntEnum):
    DISARMED = 0
    ARMED = 1
    RUNNING = 2
    FAULT = 3


class FaultReason(enum.IntEnum):
    NONE = 0
    STALE_FEEDBACK = 1
    BOARD_FAULT = 2
    BOARD_WATCHDOG = 3
    BUS_ERROR = 4
    INTERFACE_DOWN = 5
    OVERRUNS = 6
    NON_FINITE = 7
    ARM_TIMEOUT = 8
    CLOCK = 9
    IMPLAUSIBLE_FEEDBACK = 10  # a received position, velocity or jump beyond its bound
    DUPLICATE_NODE = 11  # two STATE frames of one node for one SYNC, with different values
    ANOTHER_MASTER = 12  # a SYNC, COMMAND or TORQUE frame that this daemon did not send
    BOARD_DISABLED = 13  # a board reports itself disabled while the daemon is RUNNING


@dataclass(frozen=True, slots=True)
class Fault:
    reason: FaultReason
    message: str
    cycle: int
    t_ns: int


@dataclass(slots=True)
class FrameCounters:
    """What arrived on one leg's bus, for accounting and telemetry."""

    state_frames: int = 0
    heartbeats: int = 0
    emcy_frames: int = 0
    decode_errors: int = 0
    late_frames: int = 0  # a state frame answering an earlier SYNC
    duplicate_frames: int = 0  # a second state frame for the same SYNC and joint
    unexpected_frames: int = 0  # decoded, but nothing the daemon listens to
    missed_replies: int = 0  # joint-cycles with no reply by the deadline
    held_cycles: int = 0  # cycles the leg held its previous command
    tx_failed: int = 0  # frames the bus refused (full queue) or could not send


#: The fields of :class:`FrameCounters`, in order (a snapshot's order).
COUNTER_FIELDS = tuple(f.name for f in dataclasses.fields(FrameCounters))
_read_counters: Callable[[FrameCounters], tuple[int, ...]] = operator.attrgetter(*COUNTER_FIELDS)


@dataclass(slots=True)
class Leg:
    """Runtime of one leg: its bus, joints, controller, latest feedback and command."""

    cfg: LegConfig
    bus: CanBus
    index: tuple[int, ...]  # positions of this leg's joints in the scenario's joint order
    sel: slice | NDArray[np.intp]  # the same, as a slice where contiguous (no copy)
    limits: JointLimits
    kernel: LegKernel  # estimation, control law and safety limits, fused
    node_slot: dict[int, int]
    # Per joint, as Python lists: the loop reads and writes them element by element, which
    # costs a tenth of a numpy array's item access
    q: list[float]  # the latest valid state
    dq: list[float]
    stamp_ns: list[int]  # when it arrived (the loop's clock)
    status: list[int]  # the last StatusBits of each joint, as an int
    fresh: list[bool]  # replied to this cycle's SYNC
    n_fresh: int  # how many have (a plain count: cheaper than reducing the list each time)
    heard: list[bool]  # any plausible state frame ever
    board_state: list[p.BoardState | None]
    tau_cmd: list[float]  # the command framed while enabled
    # the plausibility bounds of a received sample (:meth:`Daemon._implausible`), per joint:
    # the position range with its margin, the speed limit with its margin
    q_lo: list[float] = field(default_factory=list)
    q_hi: list[float] = field(default_factory=list)
    dq_lim: list[float] = field(default_factory=list)
    last_sample_ns: int = -1
    counters: FrameCounters = field(default_factory=FrameCounters)

    @property
    def names(self) -> tuple[str, ...]:
        return self.limits.names


@dataclass(slots=True)
class CycleSample:
    """What one cycle did, handed to every sink's :meth:`DaemonSink.on_cycle`.

    The arrays are the daemon's own buffers, overwritten by the next cycle: a sink copies
    what it keeps.
    """

    cycle: int
    t_ns: int
    state: DaemonState
    q: FloatArray  # (n,) all joints, scenario order
    q_d: FloatArray
    dq: FloatArray
    dq_d: FloatArray
    tau: FloatArray
    gains: FloatArray  # (legs, 6): beta0_hat, beta1_hat, c, ||s||, ||xi||, at_upper
    lateness_ns: int  # wake-up - deadline
    compute_ns: int  # replies in -> torque frames out: estimation, law, safety, codec
    end_to_end_ns: int  # SYNC sent -> torque frames sent
    overruns: int = 0  # overruns so far
    skipped_periods: int = 0  # periods skipped so far
    #: The arrays above as views of this one, in :data:`SAMPLE_ARRAYS` order (q, q_d, dq,
    #: dq_d, tau, then the gains row by row), for a sink that copies them in one go; None
    #: when they are not (a sample built by hand)
    block: FloatArray | None = None


class _Ahead(NamedTuple):
    """The desired state of the sample due at ``deadline_ns``, evaluated a cycle ahead (a
    named tuple: built every cycle, a tenth of a frozen dataclass's cost)."""

    deadline_ns: int
    trajectory: SmoothStart
    q_d: list[float]
    dq_d: list[float]
    ddq_d: list[float]
    held: int  # 1 if a position beyond a limit was held at it (SmoothStart.holds)
    finite: bool


#: The arrays of a :class:`CycleSample`, in the order of its ``block``.
SAMPLE_ARRAYS = ("q", "q_d", "dq", "dq_d", "tau", "gains")


@dataclass(frozen=True, slots=True)
class LoopStarted:
    """The first cycle's deadline on the loop's clock: loop time 0 (``t_ns`` counts from it)."""

    t_start_ns: int
    lockstep: bool


@dataclass(frozen=True, slots=True)
class StateChange:
    """The state machine moved to ``state`` at ``cycle`` (loop time ``t_ns``), and why."""

    cycle: int
    t_ns: int
    state: DaemonState
    why: str


@dataclass(frozen=True, slots=True)
class CounterSnapshot:
    """Every :data:`COUNTERS_EVERY_CYCLES` emitted cycles and at shutdown: the frame counters
    of every leg (:data:`COUNTER_FIELDS` order) and the late cycles by likely cause
    (:data:`tdarc_hil.loop.latency.CAUSES` order; empty in lock-step)."""

    cycle: int
    t_ns: int
    state: DaemonState
    legs: tuple[tuple[int, ...], ...]
    late_by_cause: tuple[int, ...]


#: What the daemon tells its sinks besides the cycles (a :class:`Fault` as it is latched).
DaemonEvent = LoopStarted | StateChange | Fault | CounterSnapshot


class DaemonSink(Protocol):
    """What the daemon pushes to: every cycle's sample, and its events as they happen.

    The telemetry sink, the in-memory recorder, the tracking statistics and the tests' probes
    implement it; the daemon calls them in the order given, from the loop (so a sink must be
    cheap: microseconds). Nothing else of the daemon is read by a sink.
    """

    def on_cycle(self, sample: CycleSample) -> None:
        """One cycle, after its torque frames are out."""
        raise NotImplementedError

    def on_event(self, event: DaemonEvent) -> None:
        """A rare event (start, state change, fault, counter snapshot); ignored by default."""
        return None


class OnCycle(DaemonSink):
    """A function of each cycle's sample as a sink (progress reports, tests)."""

    def __init__(self, fn: Callable[[CycleSample], object]) -> None:
        self._fn = fn

    def on_cycle(self, sample: CycleSample) -> None:
        self._fn(sample)


def _check_inputs(cfg: RobotConfig, scenario: Scenario, buses: Sequence[CanBus]) -> None:
    """One bus per leg, and a scenario read for this robot's joint table."""
    if len(buses) != len(cfg.legs):
        raise ConfigError(f"{len(buses)} buses for {len(cfg.legs)} legs")
    scenario.check_joints(cfg.joint_names, cfg.source)


class Daemon:
    """The control loop of one robot (see the module docstring)."""

    def __init__(
        self,
        cfg: RobotConfig,
        scenario: Scenario,
        buses: Sequence[CanBus],
        clock: Clock,
        *,
        auto_arm: bool = False,
        sinks: Sequence[DaemonSink] = (),
        lockstep_reply_timeout_s: float = LOCKSTEP_REPLY_TIMEOUT_S,
        bypass_law: bool = False,
        lockstep_peer_done: Callable[[int], bool] | None = None,
        gc_policy: GcPolicy | None = None,
        counters_every_cycles: int = COUNTERS_EVERY_CYCLES,
    ):
        _check_inputs(cfg, scenario, buses)
        #: The robot's joints, leg after leg: the order of every per-joint array.
        self.joint_names = cfg.joint_names
        self.cfg = cfg
        self.scenario = scenario
        self.clock = clock
        self.lockstep = clock.simulated
        self.auto_arm = auto_arm
        #: Where every cycle and event goes (:class:`DaemonSink`), in this order.
        self.sinks = tuple(sinks)
        self._on_cycle = tuple(sink.on_cycle for sink in self.sinks)
        # snapshots every so many samples emitted (CounterSnapshot)
        self._counters_every, self._emitted = max(1, counters_every_cycles), 0
        #: Benchmarks only: RUNNING commands zero torque without estimation, law or safety,
        #: so that the bare frame exchange can be timed on the same loop.
        self.bypass_law = bypass_law
        #: ``[safety] torque_scale`` / ``--torque-scale``: the laws' torques, after the limits,
        #: times this; the estimation is told the scaled torque, the one actually applied.
        self.torque_scale = cfg.safety.torque_scale
        #: In-process lock-step only: tells whether the emulator has sent every reply to SYNC
        #: number ``cycle``, so that a reply it did not send (an injected loss) is known to be
        #: missing at once, without waiting for the wall-clock timeout.
        self.lockstep_peer_done = lockstep_peer_done
        self.period_ns = round(cfg.period_s * 1e9)
        self.reply_deadline_ns = round(cfg.bus.reply_deadline_s * 1e9)
        self.stale_ns = cfg.safety.stale_periods * self.period_ns
        #: the jump check's margin, and the receipt jitter it allows for: one period (s)
        self.jump_margin_rad, self._jitter_s = cfg.safety.jump_margin_rad, self.period_ns * 1e-9
        self.arm_timeout_ns = round(cfg.safety.arm_timeout_s * 1e9)
        self._lockstep_timeout_s = lockstep_reply_timeout_s
        # the control parameters were built (and checked) once, with the config
        self.legs = [self._make_leg(leg, params, bus)
                     for leg, params, bus in zip(cfg.legs, cfg.leg_params, buses, strict=True)]
        n = len(self.joint_names)
        self._make_sample_arrays(n)
        self._q_lo, self._q_hi = np.full(n, -np.inf), np.full(n, np.inf)
        for leg in self.legs:
            self._q_lo[leg.sel] = leg.limits.q_min_rad
            self._q_hi[leg.sel] = leg.limits.q_max_rad
        self._holds_before = 0  # envelope holds of the trajectories before this one
        self._zero_tau: dict[int, list[float]] = {len(leg.names): [0.0] * len(leg.names)
                                                  for leg in self.legs}
        self._no_replies = {len(leg.names): [False] * len(leg.names) for leg in self.legs}
        # what _emit records as q_d, dq_d while RUNNING: the trajectory's, from the first cycle
        # the law ran (the cycle that starts RUNNING keeps the previous cycle's record)
        self._desired: tuple[list[float] | FloatArray, list[float] | FloatArray] = (
            self._qd_all, self._dqd_all)
        self._buses = tuple(buses)
        #: nothing arrives on these buses while the loop does not wait (in-process lock-step)
        self._synchronous = all(b.synchronous for b in buses)
        self.state = DaemonState.DISARMED
        self.fault: Fault | None = None
        self.faults: list[Fault] = []
        self.cycle = self.t_start_ns = self.deadline_ns = 0
        self.overruns = self.skipped_periods = 0
        self._overruns_window: list[int] = []
        self._armed_at_cycle = self._t_run_ns = 0
        self._trajectory: SmoothStart | None = None
        #: the next sample's desired state, evaluated after the previous cycle's torque went
        #: out (module docstring, step 6): for which deadline, of which trajectory
        self._ahead: _Ahead | None = None
        #: Timing windows (ns): wake-up lateness; SYNC sent -> last reply received; replies
        #: collected -> torque frames sent (the cycle's compute); SYNC sent -> torque sent.
        self.lateness = Window()
        self.reply_latency = Window()
        self.compute = Window()
        self.end_to_end = Window()
        self.state_changes: list[tuple[int, DaemonState, str]] = []
        self._bus_error_reported: set[str] = set()
        self.latency, self.gc_policy = self._discipline(gc_policy)
        #: per leg: (cycle, frames the link carried, frames not replies) at the last two marks
        self._load_marks = [[self._load_mark(leg)] * 2 for leg in self.legs]
        self._next_mark = 0
        log.info("control kernel: %s", _kernel.WHY)

    # -- construction -------------------------------------------------------------------

    def _discipline(self, gc_policy: GcPolicy | None) -> tuple[Attribution | None,
                                                                GcPolicy | None]:
        """Late cycles and their likely causes (real time only: lock-step is never late);
        the garbage collector kept out of RUNNING (see :mod:`tdarc_hil.loop.latency`: the runner
        passes a policy, tests and tools that step a daemon by hand need not)."""
        if gc_policy is not None:  # outside the loop: the one at arm has little left to scan
            gc_policy.prepare()
        return (None if self.lockstep else Attribution(self.period_ns)), gc_policy

    def _make_sample_arrays(self, n: int) -> None:
        """The arrays of every cycle's sample: views of one block, in :data:`SAMPLE_ARRAYS`
        order (:attr:`CycleSample.block`)."""
        self._block = np.zeros(len(SAMPLE_ARRAYS[:-1]) * n + len(self.legs) * 6)
        self._q_all, self._qd_all, self._dq_all, self._dqd_all, self._tau_all = (
            self._block[i * n:(i + 1) * n] for i in range(len(SAMPLE_ARRAYS[:-1])))
        self._gains = self._block[len(SAMPLE_ARRAYS[:-1]) * n:].reshape(len(self.legs), 6)
        #: the legs' joints, one leg after the other, are the scenario's order
        self._legs_in_order = [i for leg in self.legs for i in leg.index] == list(range(n))
        self._zeros = [0.0] * n  # the desired velocities recorded outside RUNNING
        #: the block's doubles from a list in one copy (the list's floats, bit for bit)
        self._pack_block = struct.Struct(f"={self._block.size}d").pack_into
        self._block_bytes = self._block.data  # its memory, for pack_into

    def _make_leg(self, leg: LegConfig, params: ControlParams, bus: CanBus) -> Leg:
        names = tuple(j.name for j in leg.joints)
        n = len(names)
        c = self.cfg.controller
        limits = JointLimits.of(leg.joints)
        index = tuple(self.joint_names.index(name) for name in names)
        kernel = LegKernel(params, limits, index,
                           velocity_cutoff_hz=self.cfg.safety.velocity_cutoff_hz,
                           accel_cutoff_hz=c.accel_cutoff_hz,
                           torque_scale=self.cfg.safety.torque_scale)
        contiguous = index == tuple(range(index[0], index[0] + n))
        return Leg(
            cfg=leg, bus=bus, index=index,
            sel=slice(index[0], index[0] + n) if contiguous else np.array(index, dtype=np.intp),
            limits=limits, kernel=kernel,
            node_slot={j.node_id: i for i, j in enumerate(leg.joints)},
            q=[0.0] * n, dq=[0.0] * n, stamp_ns=[-(1 << 62)] * n,
            status=[0] * n, fresh=[False] * n, n_fresh=0,
            heard=[False] * n, board_state=[None] * n,
            tau_cmd=[0.0] * n,
            q_lo=[j.q_min_rad - self.cfg.safety.position_margin_rad for j in leg.joints],
            q_hi=[j.q_max_rad + self.cfg.safety.position_margin_rad for j in leg.joints],
            dq_lim=[j.dq_max_rad_s + self.cfg.safety.velocity_margin_rad_s for j in leg.joints],
        )

    # -- commands (control socket, CLI, tests) --------------------------------------------

    def request(self, command: str) -> dict[str, Any]:
        """Handle ``arm``, ``disarm``, ``clear`` or ``status``; returns the JSON reply."""
        ok, message = True, ""
        if command == "arm":
            ok, message = self._request_arm()
        elif command == "disarm":
            if self.state in (DaemonState.ARMED, DaemonState.RUNNING):
                self._disarm("disarm requested")
            elif self.state is DaemonState.FAULT:
                ok, message = False, "faulted: clear the fault first"
        elif command == "clear":
            if self.state is DaemonState.FAULT:
                self._clear()
            elif self.state is DaemonState.DISARMED:
                # the boards may hold a latched fault or watchdog timeout of their own (after a
                # restart of the daemon, say): clearing them is what lets an arm through
                self._command_all(p.Command.CLEAR_FAULT)
                message = "no daemon fault; CLEAR_FAULT sent to the boards"
            else:
                ok, message = False, f"{self.state.name}: disarm first"
        elif command != "status":
            ok, message = False, f"unknown command {command!r}"
        reply = self.status(timing_last=STATUS_TIMING_CYCLES)
        reply["ok"] = ok
        if message:
            reply["message"] = message
        return reply

    def _request_arm(self) -> tuple[bool, str]:
        if self.state is DaemonState.FAULT:
            return False, f"faulted ({self.fault.message if self.fault else ''}): clear first"
        if self.state is not DaemonState.DISARMED:
            return True, f"already {self.state.name}"
        problem = self._not_ready()
        if problem:
            return False, problem
        self._arm()
        return True, ""

    def status(self, timing_last: int | None = None) -> dict[str, Any]:
        """The state, fault, counters and timing percentiles, as one JSON-able dict.

        The percentiles sort each timing window: over all of its 10,000 samples by default
        (the run's summary; 0.2-2 ms), over the newest ``timing_last`` with it (the control
        socket's answers, ``request``: 1000 cycles, a tenth of the cost, inside the loop).
        """
        lat, comp, rep, e2e = (w.percentiles(timing_last) for w in (
            self.lateness, self.compute, self.reply_latency, self.end_to_end))
        return {
            "robot": self.cfg.name,
            "state": self.state.name,
            "torque_scale": self.torque_scale,
            "cycle": self.cycle,
            "fault": None if self.fault is None else {
                "reason": self.fault.reason.name, "message": self.fault.message,
                "cycle": self.fault.cycle},
            "overruns": self.overruns,
            "skipped_periods": self.skipped_periods,
            "envelope_holds": self.envelope_holds,
            "lateness": lat.as_dict(),
            "compute": comp.as_dict(),
            "reply_latency": rep.as_dict(),
            "end_to_end": e2e.as_dict(),
            "late_cycles": None if self.latency is None else self.latency.as_dict(),
            "legs": {
                leg.cfg.name: {
                    "channel": leg.cfg.channel,
                    "controller": leg.cfg.controller.value,
                    "boards": {
                        name: (bs.name if bs is not None else "UNHEARD")
                        for name, bs in zip(leg.names, leg.board_state, strict=True)
                    },
                    "counters": _counters_dict(leg.counters),
                    "bus": {"state": leg.bus.state.name, "tx_dropped": leg.bus.stats.tx_dropped,
                            "error_frames": leg.bus.stats.error_frames},
                }
                for leg in self.legs
            },
        }

    # -- state machine --------------------------------------------------------------------

    @property
    def envelope_holds(self) -> int:
        """Cycles in which a desired position beyond a limit was held at the limit."""
        traj, ahead = self._trajectory, self._ahead
        now = 0 if traj is None else traj.holds
        if ahead is not None and ahead.trajectory is traj:
            now -= ahead.held  # evaluated for the next cycle, which has not run yet
        return self._holds_before + now

    def _set_state(self, new: DaemonState, why: str) -> None:
        if new is not self.state:
            log.info("state %s -> %s: %s", self.state.name, new.name, why)
            self.state_changes.append((self.cycle, new, why))
            self.state = new
            if self.sinks:
                self._event(StateChange(self.cycle, self.cycle * self.period_ns, new, why))
            running = new is DaemonState.RUNNING
            if self.latency is not None:
                self.latency.gc.running = running
            if self.gc_policy is not None:
                self.gc_policy.running(running)

    def _not_ready(self) -> str:
        for leg in self.legs:
            for i, name in enumerate(leg.names):
                if not leg.heard[i]:
                    return f"joint {name!r} (node {leg.cfg.joints[i].node_id} on" \
                           f" {leg.cfg.channel}) not heard yet"
                bits = leg.status[i]
                if bits & _BAD_STATUS:
                    return (f"board of joint {name!r} reports {p.StatusBits(bits)!r}:"
                            " clear it first")
        return ""

    def _command_all(self, command: p.Command) -> None:
        for leg in self.legs:
            self._send(leg, *p.make_command_frame(command, 0))

    def _arm(self) -> None:
        self.auto_arm = False  # one shot: after a fault, re-arming is always explicit
        if self.gc_policy is not None:
            # the boards are still disabled: the one full collection, then freeze
            self.gc_policy.prepare()
        self._command_all(p.Command.ARM)
        self._armed_at_cycle = self.cycle
        self._set_state(DaemonState.ARMED, "arm: boards heard and healthy, ARM sent")

    def _start_running(self, t_run_ns: int) -> None:
        for leg in self.legs:
            leg.kernel.reset()
            leg.tau_cmd[:] = [0.0] * len(leg.tau_cmd)
            leg.last_sample_ns = -1
            self._q_all[leg.sel] = leg.q
        self._t_run_ns = t_run_ns  # the trajectory's time 0: this cycle's deadline
        self._holds_before = self.envelope_holds
        self._trajectory = self.scenario.smooth_start(self._q_all.copy(), 0.0,
                                                      q_min_rad=self._q_lo, q_max_rad=self._q_hi)
        self._set_state(DaemonState.RUNNING, "every board enabled")

    def _disarm(self, why: str) -> None:
        self._command_all(p.Command.DISARM)
        for leg in self.legs:
            leg.tau_cmd[:] = [0.0] * len(leg.tau_cmd)
        self._set_state(DaemonState.DISARMED, why)

    def raise_fault(self, reason: FaultReason, message: str) -> None:
        """Latch a fault: safe torque from this cycle on, gains and history reset."""
        if self.state is DaemonState.FAULT:
            return
        f = Fault(reason, message, self.cycle, self.clock.now_ns())
        self.fault = f
        self.faults.append(f)
        log.error("FAULT %s: %s", reason.name, message)
        # FAULT first: a send that fails below must not latch a second, later fault over it
        self._set_state(DaemonState.FAULT, f"{reason.name}: {message}")
        self._event(f)
        for leg in self.legs:
            leg.kernel.reset()
            leg.tau_cmd[:] = [0.0] * len(leg.tau_cmd)
            leg.last_sample_ns = -1
        self._holds_before = self.envelope_holds
        self._trajectory = None
        if self.cfg.safety.fault_torque is FaultTorque.ZERO:
            self._command_all(p.Command.DISARM)

    def _clear(self) -> None:
        self._command_all(p.Command.CLEAR_FAULT)
        self._command_all(p.Command.DISARM)
        for leg in self.legs:
            # the last damping command must not outlive the fault
            leg.tau_cmd[:] = [0.0] * len(leg.tau_cmd)
        self.fault = None
        self._set_state(DaemonState.DISARMED, "fault cleared")

    # -- I/O ------------------------------------------------------------------------------

    def _send(self, leg: Leg, can_id: int, data: bytes) -> None:
        try:
            if not leg.bus.send(can_id, data):
                leg.counters.tx_failed += 1
        except InterfaceDownError as err:
            leg.counters.tx_failed += 1
            self._bus_fault(leg, FaultReason.INTERFACE_DOWN, err)
        except BusError as err:
            leg.counters.tx_failed += 1
            self._bus_fault(leg, FaultReason.BUS_ERROR, err)

    def _bus_fault(self, leg: Leg, reason: FaultReason, err: Exception) -> None:
        key = f"{leg.cfg.channel}:{reason.name}"
        if key not in self._bus_error_reported:
            self._bus_error_reported.add(key)
            log.error("bus %s: %s", leg.cfg.channel, err)
        self.raise_fault(reason, f"leg {leg.cfg.name!r}: {err}")

    def _handle(self, leg: Leg, frame: RxFrame) -> None:
        """A frame that is not a STATE frame (:meth:`_drain_all` takes those, to the field)."""
        try:
            msg = p.decode(frame.can_id, frame.data)
        except DecodeError:
            leg.counters.decode_errors += 1
            return
        if isinstance(msg, p.SyncFrame | p.CommandFrame | p.TorqueFrame):
            self._another_master(leg, frame.can_id, msg)
            return
        slot = leg.node_slot.get(getattr(msg, "node_id", -1))
        if slot is None or not isinstance(msg, p.HeartbeatFrame | p.EmcyFrame):
            leg.counters.unexpected_frames += 1
        elif isinstance(msg, p.HeartbeatFrame):
            self._on_heartbeat(leg, slot, msg)
        else:
            self._on_emcy(leg, slot, msg)

    def _another_master(self, leg: Leg, can_id: int,
                        msg: p.SyncFrame | p.CommandFrame | p.TorqueFrame) -> None:
        """A frame only a master sends, which this daemon did not (its own are not echoed):
        a fault in every state; boards that should be disabled (the daemon was DISARMED, or
        is faulted with zero torque) are disarmed again, since the other master may have
        armed them."""
        leg.counters.unexpected_frames += 1
        if isinstance(msg, p.CommandFrame):
            what = f"COMMAND {msg.command.name} (node {msg.node_id or 'all'})"
        elif isinstance(msg, p.SyncFrame):
            what = f"SYNC {msg.counter}"
        else:
            what = (f"TORQUE {'enabled' if msg.enable else 'disabled'} for slot {msg.leg_slot}"
                    f" ({', '.join(f'{t:g}' for t in msg.tau_nm)} N m)")
        before = self.state
        self.raise_fault(FaultReason.ANOTHER_MASTER,
                         f"leg {leg.cfg.name!r}: a {what} frame (id 0x{can_id:03x}) on"
                         f" {leg.cfg.channel} that this daemon did not send: another master"
                         " on the bus")
        zero = self.cfg.safety.fault_torque is FaultTorque.ZERO
        if (before is DaemonState.FAULT and zero) or (before is DaemonState.DISARMED and not zero):
            self._command_all(p.Command.DISARM)  # (raise_fault has just sent it otherwise)

    def _implausible(self, leg: Leg, slot: int, q_rad: float, dq_rad_s: float, now_ns: int,
                     jump: bool) -> str:
        """What is implausible in a received sample of joint ``slot``, or "": a position
        beyond the joint's range and its margin, a speed beyond its limit and margin, or
        (``jump``) a move since the joint's last accepted sample that its speed limit
        cannot explain (:class:`~tdarc_hil.model.config.SafetyConfig`)."""
        safety = self.cfg.safety
        joint = leg.cfg.joints[slot]
        where = (f"joint {joint.name!r} (board {joint.node_id} on {leg.cfg.channel}):"
                 " received")
        if not leg.q_lo[slot] <= q_rad <= leg.q_hi[slot]:  # NaN included
            return (f"{where} position {q_rad:.6f} rad outside [{joint.q_min_rad:g},"
                    f" {joint.q_max_rad:g}] rad by more than its margin"
                    f" {safety.position_margin_rad:g} rad")
        if not abs(dq_rad_s) <= leg.dq_lim[slot]:
            return (f"{where} velocity {dq_rad_s:.3f} rad/s beyond +-{joint.dq_max_rad_s:g}"
                    f" rad/s by more than its margin {safety.velocity_margin_rad_s:g} rad/s")
        if jump and leg.heard[slot]:
            dt_s = (now_ns - leg.stamp_ns[slot]) * 1e-9
            bound = leg.dq_lim[slot] * (dt_s + self._jitter_s) + self.jump_margin_rad
            moved = q_rad - leg.q[slot]
            if not abs(moved) <= bound:
                return (f"{where} position {q_rad:.6f} rad, {moved:+.6f} rad from its last"
                        f" sample {dt_s * 1e3:.1f} ms before: more than the {bound:.6f} rad"
                        f" its speed limit allows ({leg.dq_lim[slot]:g} rad/s x"
                        f" ({dt_s * 1e3:.1f} + {self._jitter_s * 1e3:g}) ms +"
                        f" {self.jump_margin_rad:g} rad)")
        return ""

    def _on_state(
        self, leg: Leg, slot: int, q_rad: float, dq_rad_s: float, echoed: int, bits: int,
        counter: int, now_ns: int,
    ) -> None:
        """A STATE frame of this leg's board ``slot`` that the hot path did not take: first
        contact, late, a duplicate, fault or disabled bits, or an implausible value."""
        leg.counters.state_frames += 1
        joint = leg.cfg.joints[slot]
        current = echoed == counter
        if current and leg.fresh[slot]:  # a second reply to this SYNC
            leg.counters.duplicate_frames += 1
            if q_rad != leg.q[slot] or dq_rad_s != leg.dq[slot]:
                self.raise_fault(
                    FaultReason.DUPLICATE_NODE,
                    f"joint {joint.name!r}: two boards answer as node {joint.node_id} on"
                    f" {leg.cfg.channel}: SYNC {counter} answered with {leg.q[slot]:.6f} rad,"
                    f" {leg.dq[slot]:.3f} rad/s and {q_rad:.6f} rad, {dq_rad_s:.3f} rad/s")
            return
        # a late frame is an older sample: its range and speed are checked, not its jump
        problem = self._implausible(leg, slot, q_rad, dq_rad_s, now_ns, current)
        if problem:
            # never taken: not heard, not fresh, not its status bits; in FAULT only refused
            self.raise_fault(FaultReason.IMPLAUSIBLE_FEEDBACK, problem)
            return
        if not leg.heard[slot]:
            leg.heard[slot] = True
            leg.stamp_ns[slot] = now_ns  # its age counts from the first frame heard
            leg.q[slot], leg.dq[slot] = q_rad, dq_rad_s  # what later jumps are measured from
        leg.status[slot] = bits
        if bits & _BAD_STATUS and self._board_should_run():
            watchdog = bool(bits & _WATCHDOG)
            self.raise_fault(
                FaultReason.BOARD_WATCHDOG if watchdog else FaultReason.BOARD_FAULT,
                f"board of joint {leg.names[slot]!r} reports"
                f" {'watchdog timeout' if watchdog else 'a fault'} in its state frame",
            )
        elif current and not bits & _ENABLED and self.state is DaemonState.RUNNING:
            # (a late reply may predate the ARM: only this SYNC's says what the board is now)
            self.raise_fault(
                FaultReason.BOARD_DISABLED,
                f"board of joint {joint.name!r} (node {joint.node_id} on {leg.cfg.channel})"
                f" reports itself disabled (status 0x{bits:02x}) while the daemon is RUNNING:"
                " disarmed by another master, or reset?")
        if not current:
            leg.counters.late_frames += 1
        else:
            leg.fresh[slot] = True
            leg.n_fresh += 1
            leg.q[slot] = q_rad
            leg.dq[slot] = dq_rad_s
            leg.stamp_ns[slot] = now_ns

    def _on_heartbeat(self, leg: Leg, slot: int, msg: p.HeartbeatFrame) -> None:
        leg.counters.heartbeats += 1
        leg.board_state[slot] = msg.state
        if not self._board_should_run():
            return
        if msg.state is p.BoardState.WATCHDOG_TIMEOUT:
            self.raise_fault(FaultReason.BOARD_WATCHDOG,
                             f"board of joint {leg.names[slot]!r} reports watchdog timeout")
        elif msg.state is p.BoardState.FAULT:
            self.raise_fault(FaultReason.BOARD_FAULT,
                             f"board of joint {leg.names[slot]!r} reports fault {msg.fault.name}")

    def _on_emcy(self, leg: Leg, slot: int, msg: p.EmcyFrame) -> None:
        leg.counters.emcy_frames += 1
        reason = (FaultReason.BOARD_WATCHDOG if msg.fault is p.FaultCode.WATCHDOG_TIMEOUT
                  else FaultReason.BOARD_FAULT)
        self.raise_fault(reason, f"board of joint {leg.names[slot]!r} sent EMCY"
                                 f" {msg.fault.name} (detail {msg.detail})")

    def _board_should_run(self) -> bool:
        return self.state in (DaemonState.ARMED, DaemonState.RUNNING)

    def _collect(self, counter: int, sync_ns: int) -> None:
        """Gather this cycle's state frames (see the module docstring, step 2); what they
        tell of the replies' timing is accounted after the torque (:meth:`_account_replies`)."""
        legs = self.legs
        for leg in legs:
            leg.fresh[:] = self._no_replies[len(leg.q)]
            leg.n_fresh = 0
        total = len(self.joint_names)
        lockstep = self.lockstep
        wall_deadline = time.monotonic() + self._lockstep_timeout_s if lockstep else 0.0
        deadline_ns = sync_ns + self.reply_deadline_ns
        while True:
            rx_ns = self._drain_all(counter)
            fresh = 0
            for leg in legs:
                fresh += leg.n_fresh
            if fresh >= total:
                break
            if lockstep:
                if time.monotonic() > wall_deadline:
                    break
                if self.lockstep_peer_done is not None and self.lockstep_peer_done(self.cycle):
                    self._drain_all(counter)  # what it sent is queued: take it, then stop
                    break
            elif self.clock.now_ns() >= deadline_ns:
                break
            # wait on the buses still owing replies only: a bus without a descriptor is waited
            # on in slices, one bus after the other, and one already complete would hold up
            # the rest (what else arrives on it is drained after any wake-up all the same)
            owing = [leg.bus for leg in legs if leg.n_fresh < len(leg.q)]
            if rx_ns is None and not self._wait_rx(deadline_ns, owing) and self._synchronous:
                break  # the peers have had their turn: nothing more is coming this cycle

    def _account_replies(self, sync_ns: int) -> None:
        """After the torque: this cycle's reply latency and missed replies (step 6)."""
        last_ns = _hot.newest_reply(self.legs)  # the missed replies counted
        if last_ns != _hot.MISSING:
            # SYNC sent -> the last reply received (cycles with a missing reply are counted
            # in missed_replies instead)
            self.reply_latency.add(last_ns - sync_ns)

    def _drain_all(self, counter: int) -> int | None:
        """Handle every frame already queued on every bus; return the receipt time if any.

        A STATE frame of a joint already heard, healthy, answering this SYNC for the first
        time (every joint's every cycle) is taken by :func:`~tdarc_hil.loop.hotpath.take_states`,
        a run of them in one call: what :meth:`_on_state` does with it; any other frame, in its
        place in the order, goes through :meth:`_frame`."""
        rx_ns = None
        take = _hot.take_states
        jitter_s, jump_rad = self._jitter_s, self.jump_margin_rad
        # while RUNNING a reply must say its board is enabled (else _on_state faults)
        need_bits = _ENABLED if self.state is DaemonState.RUNNING else 0
        for leg in self.legs:
            try:
                frames = leg.bus.drain()
            except InterfaceDownError as err:
                self._bus_fault(leg, FaultReason.INTERFACE_DOWN, err)
                continue
            except BusError as err:
                self._bus_fault(leg, FaultReason.BUS_ERROR, err)
                continue
            if not frames:
                continue
            rx_ns = self.clock.now_ns()
            node_slot, q, dq, stamp_ns = leg.node_slot, leg.q, leg.dq, leg.stamp_ns
            status, fresh, heard = leg.status, leg.fresh, leg.heard
            q_lo, q_hi, dq_lim = leg.q_lo, leg.q_hi, leg.dq_lim
            i, n = 0, len(frames)
            while True:
                # the common case of a run of frames in one call; then the one that is not
                j = take(frames, i, counter, node_slot, rx_ns, q, dq, stamp_ns, status, fresh,
                         heard, q_lo, q_hi, dq_lim, jitter_s, jump_rad, need_bits)
                if j != i:
                    leg.counters.state_frames += j - i  # _on_state's common case
                    leg.n_fresh += j - i
                if j >= n:
                    break
                self._frame(leg, frames[j], counter, rx_ns)
                i = j + 1
        return rx_ns

    def _frame(self, leg: Leg, frame: RxFrame, counter: int, rx_ns: int) -> None:
        """One frame :func:`~tdarc_hil.loop.hotpath.take_states` did not take: a STATE frame
        to decode (an error counted), of an unknown node, or for :meth:`_on_state`; any other
        frame for :meth:`_handle`."""
        can_id = frame[0]
        if not _STATE_FIRST <= can_id <= _STATE_LAST:
            self._handle(leg, frame)
            return
        try:
            node, q, dq, echoed, bits = p.parse_state_fields(can_id, frame[1])
        except DecodeError:
            leg.counters.decode_errors += 1
            return
        slot = leg.node_slot.get(node)
        if slot is None:
            leg.counters.unexpected_frames += 1
        else:
            self._on_state(leg, slot, q, dq, echoed, bits, counter, rx_ns)

    def _wait_rx(self, deadline_ns: int, buses: Sequence[CanBus]) -> bool:
        """Block until one of ``buses`` may have a frame or a short while passes; True if
        one may."""
        if self.lockstep:
            timeout_s = 0.0005
        else:
            timeout_s = max(0.0, (deadline_ns - self.clock.now_ns()) * 1e-9)
        try:
            return wait_any(buses, timeout_s)
        except BusError:
            return True  # the drain that follows meets the error on its leg and faults

    # -- the cycle ------------------------------------------------------------------------

    @property
    def _counter16(self) -> int:
        return self.cycle & p.COUNTER_MASK

    def step(self) -> None:
        """Run one cycle at the current deadline (sleeping until it in real time)."""
        if self.cycle == 0 and self.deadline_ns == 0:
            self.t_start_ns = self.deadline_ns = self.clock.now_ns()
            self._event(LoopStarted(self.t_start_ns, self.lockstep))
        wake = self.clock.sleep_until(self.deadline_ns)
        self.lateness.add(wake - self.deadline_ns)
        counter = self.cycle & p.COUNTER_MASK
        sync_data = _hot.sync_payload(counter)  # the same frame on every bus
        for leg in self.legs:
            self._send(leg, p.SYNC_ID, sync_data)
            if leg.bus.state is BusState.BUS_OFF:
                self._bus_fault(leg, FaultReason.BUS_ERROR,
                                BusError(f"{leg.cfg.channel} is bus-off"))
        self._collect(counter, wake)
        now = self.clock.now_ns()
        self._check_fresh(now)
        self._control(wake)
        enable = self.state is DaemonState.RUNNING or (
            self.state is DaemonState.FAULT
            and self.cfg.safety.fault_torque is FaultTorque.DAMPING
        )
        payload = _hot.torque_payload
        for leg in self.legs:
            # outside the enabled states the frame is zero whatever tau_cmd holds
            tau = leg.tau_cmd if enable else self._zero_tau[len(leg.names)]
            data = payload(tau, counter, enable)
            if data is None:  # what make_torque_frame refuses, naming it
                self._send(leg, *p.make_torque_frame(0, tau, counter, enable=enable))
            else:
                self._send(leg, _TORQUE_ID, data)
        done = self.clock.now_ns()
        self._account_replies(wake)
        self.compute.add(done - now)
        self.end_to_end.add(done - wake)
        self._emit(wake, done, done - now)
        if self.gc_policy is not None:
            self.gc_policy.safe_point()  # the torque is out: a bounded young collection
        if self.latency is not None:
            self.latency.end_cycle(self.cycle, self.deadline_ns, wake, self.clock.now_ns(),
                                   self.t_start_ns)
        if self.cycle >= self._next_mark:
            self._mark_loads()
        self._advance(self.clock.now_ns())
        self._evaluate_ahead()

    def _check_fresh(self, now_ns: int) -> None:
        if self.state is DaemonState.FAULT:
            return
        stale_ns = self.stale_ns
        first = _hot.first_stale(self.legs, now_ns, stale_ns)
        if first < 0:
            return  # none is stale (a joint never heard has the oldest stamp of all)
        for index, leg in enumerate(self.legs[first:], first):
            if now_ns - min(leg.stamp_ns) <= stale_ns:
                continue  # none is stale (a joint never heard has the oldest stamp of all)
            for i, (heard, stamp_ns) in enumerate(zip(leg.heard, leg.stamp_ns, strict=True)):
                if not heard:
                    continue
                age = now_ns - stamp_ns
                if age > self.stale_ns and self.state is not DaemonState.DISARMED:
                    node = leg.cfg.joints[i].node_id
                    self.raise_fault(
                        FaultReason.STALE_FEEDBACK,
                        f"joint {leg.names[i]!r} feedback stale: {age / 1e6:.1f} ms old,"
                        f" limit {self.stale_ns / 1e6:.1f} ms ({self._stale_hint(index, node)})",
                    )
                    return

    def _load_mark(self, leg: Leg) -> tuple[int, int | None, int]:
        """(cycle, frames its bus carried, frames the daemon received that were not replies)."""
        c = leg.counters
        return (self.cycle, leg.bus.link_frames(),
                c.late_frames + c.duplicate_frames + c.unexpected_frames + c.decode_errors)

    def _mark_loads(self) -> None:
        """After the torque, every :data:`_LOAD_MARK_CYCLES` cycles: each bus's traffic, the
        two newest marks kept (what :meth:`_stale_hint` compares with)."""
        self._next_mark = self.cycle + _LOAD_MARK_CYCLES
        for leg, marks in zip(self.legs, self._load_marks, strict=True):
            marks[0], marks[1] = marks[1], self._load_mark(leg)

    def _stale_hint(self, index: int, node: int) -> str:
        """A stale joint's likely cause: its bus flooded (what it carried, and what the daemon
        received that was not a reply, since the newest mark at least a staleness window
        old, against the bus's own traffic), else its board silent."""
        leg = self.legs[index]
        marks = self._load_marks[index]
        mark = marks[1] if self.cycle - marks[1][0] >= self.cfg.safety.stale_periods else marks[0]
        cycle0, link0, others0 = mark
        now_cycle, link, others = self._load_mark(leg)
        cycles = max(1, now_cycle - cycle0)
        n = len(leg.names)
        own = 2 + n + n * self.cfg.period_s / self.cfg.boards.heartbeat_period_s
        carried = None if link is None or link0 is None else link - link0
        foreign = others - others0
        if (carried is not None and carried > _FLOOD_FACTOR * own * cycles) or foreign > n * cycles:
            seen = ("" if carried is None else
                    f"{carried} frames on it in the last {cycles} cycles, {carried / cycles:.0f}"
                    f" a cycle where its own traffic is {own:.1f}; ")
            return (f"bus {leg.cfg.channel} flooded: {seen}{foreign} frames received that were"
                    f" not replies; board {node} may be answering unheard")
        return f"board {node} on {leg.cfg.channel} silent?"

    def _control(self, sample_ns: int) -> None:
        """This cycle's command of every leg, by state."""
        state = self.state
        if state is DaemonState.DISARMED:
            self._maybe_auto_arm()
        elif state is DaemonState.ARMED:
            self._check_armed()
        elif state is DaemonState.FAULT:
            self._safe_torque()
        elif not self.bypass_law:
            self._run_laws(sample_ns)

    def _maybe_auto_arm(self) -> None:
        if not self.auto_arm:
            return
        problem = self._not_ready()
        if not problem:
            self._arm()
        elif all(all(leg.heard) for leg in self.legs):
            # every board heard, one latched: --arm is for a clean start only
            self.auto_arm = False
            log.warning("--arm cancelled: %s; arm explicitly once it is cleared", problem)

    def _check_armed(self) -> None:
        if all(leg.n_fresh == len(leg.names) and all(s & _ENABLED for s in leg.status)
               for leg in self.legs):
            self._start_running(self.deadline_ns)
        elif (self.cycle - self._armed_at_cycle) * self.period_ns > self.arm_timeout_ns:
            waiting = [name for leg in self.legs
                       for name, bits in zip(leg.names, leg.status, strict=True)
                       if not bits & _ENABLED]
            self.raise_fault(
                FaultReason.ARM_TIMEOUT,
                f"boards did not report enabled within {self.cfg.safety.arm_timeout_s:g} s"
                f" of ARM (not enabled: {', '.join(waiting) or 'none; replies missing'})",
            )

    def _run_laws(self, sample_ns: int) -> None:
        """RUNNING: trajectory, then per leg estimation, law and safety (or hold)."""
        traj, ahead = self._trajectory, self._ahead
        assert traj is not None
        self._ahead = None
        if ahead is None or ahead.trajectory is not traj or ahead.deadline_ns != self.deadline_ns:
            ahead = self._evaluate(traj, self.deadline_ns)  # the cycle that starts RUNNING
        q_d, dq_d, ddq_d = ahead.q_d, ahead.dq_d, ahead.ddq_d
        if not ahead.finite:
            bad = first_non_finite(self.joint_names, **{"desired position": np.array(q_d),
                                                   "desired velocity": np.array(dq_d),
                                                   "desired acceleration": np.array(ddq_d)})
            self.raise_fault(FaultReason.NON_FINITE, f"trajectory: {bad or 'overflow'}")
            return
        # per leg, in order: hold (a reply missing), or estimation, law, saturation and
        # envelopes (:mod:`tdarc_hil.control.kernel`) into leg.tau_cmd (a new list each
        # sample), or the first failed check's fault
        failed = _hot.command_legs(self.legs, sample_ns, self.period_ns, q_d, dq_d, ddq_d)
        if failed != _hot.ALL_DONE:
            self._leg_fault(self.legs[failed >> 2], failed & 3, sample_ns)
            return
        self._desired = (q_d, dq_d)

    def _leg_fault(self, leg: Leg, check: int, sample_ns: int) -> None:
        """The fault of the check :func:`~tdarc_hil.loop.hotpath.command_legs` stopped at."""
        if check == _hot.NON_FINITE_FEEDBACK:
            bad = first_non_finite(leg.names, position=np.array(leg.q), velocity=np.array(leg.dq))
            self.raise_fault(FaultReason.NON_FINITE, f"leg {leg.cfg.name!r}: {bad}")
        elif check == _hot.CLOCK_STALLED:
            last_ns = leg.last_sample_ns
            dt_s = (self.period_ns if last_ns < 0 else sample_ns - last_ns) * 1e-9
            self.raise_fault(FaultReason.CLOCK,
                             f"leg {leg.cfg.name!r}: sample interval {dt_s!r} s: the clock"
                             " did not advance between two samples")
        else:
            self._law_fault(leg)

    def _evaluate(self, traj: SmoothStart, deadline_ns: int) -> _Ahead:
        """The desired state of the sample due at ``deadline_ns`` (module docstring)."""
        holds = traj.holds
        # Python floats, as the kernel takes them (bit for bit the arrays of ``desired``)
        q_d, dq_d, ddq_d = traj.desired_floats((deadline_ns - self._t_run_ns) * 1e-9)
        total = sum(q_d) + sum(dq_d) + sum(ddq_d)
        # tuple.__new__: the named tuple's own __new__ is Python code
        return _new_tuple(_Ahead, (deadline_ns, traj, q_d, dq_d, ddq_d, traj.holds - holds,
                                   math.isfinite(total)))

    def _evaluate_ahead(self) -> None:
        """After the torque: the next sample's desired state (module docstring, step 6)."""
        traj = self._trajectory
        if self.state is DaemonState.RUNNING and traj is not None and not self.bypass_law:
            self._ahead = self._evaluate(traj, self.deadline_ns)

    def _law_fault(self, leg: Leg) -> None:
        """The kernel gave no command: a non-finite entry, or finite ones so huge that they
        overflow."""
        raw = leg.kernel.raw_tau
        bad = (first_non_finite(leg.names, torque=np.array(raw))
               or f"torques {raw} beyond any sane range")
        self.raise_fault(FaultReason.NON_FINITE, f"leg {leg.cfg.name!r}: control law gave {bad}")

    def _safe_torque(self) -> None:
        damping = self.cfg.safety.fault_torque is FaultTorque.DAMPING
        d = self.cfg.safety.fault_damping_nms
        for leg in self.legs:
            if damping:
                dq = np.array(leg.dq)
                tau = dq * -d
                # no damping from a joint without fresh, finite feedback
                tau[~(np.array(leg.fresh) & np.isfinite(dq))] = 0.0
                np.clip(tau, -leg.limits.tau_max_nm, leg.limits.tau_max_nm, out=tau)
                leg.tau_cmd[:] = tau.tolist()
            else:
                leg.tau_cmd[:] = [0.0] * len(leg.tau_cmd)

    def _event(self, event: DaemonEvent) -> None:
        for sink in self.sinks:
            sink.on_event(event)

    def counter_snapshot(self, t_ns: int | None = None) -> CounterSnapshot:
        """The frame counters of every leg and the late cycles by cause, as of now, stamped
        with the current cycle and loop time ``t_ns`` (default: the cycle's nominal time)."""
        return CounterSnapshot(
            self.cycle, self.cycle * self.period_ns if t_ns is None else t_ns, self.state,
            # no nested generators: their cells make cycles that only a full collection frees
            tuple([_read_counters(leg.counters) for leg in self.legs]),
            () if self.latency is None else tuple(self.latency.by_cause))

    def _emit(self, wake_ns: int, done_ns: int, compute_ns: int) -> None:
        if not self._on_cycle:
            return
        legs = self.legs
        running = self.state is DaemonState.RUNNING
        q_d, dq_d = self._desired
        if self._legs_in_order and type(q_d) is list and type(dq_d) is list:
            # the whole block in one list and one copy (SAMPLE_ARRAYS order)
            self._pack_block(self._block_bytes, 0,
                             *_hot.sample_block(legs, q_d, dq_d, self._zeros, running))
        else:
            self._emit_arrays(running)
        t_ns = wake_ns - self.t_start_ns
        sample = CycleSample(  # positionally, in the fields' order: a third cheaper
            self.cycle, t_ns, self.state, self._q_all, self._qd_all, self._dq_all,
            self._dqd_all, self._tau_all, self._gains, wake_ns - self.deadline_ns, compute_ns,
            done_ns - wake_ns, self.overruns, self.skipped_periods, self._block)
        for on_cycle in self._on_cycle:
            on_cycle(sample)
        self._emitted += 1
        if self._emitted % self._counters_every == 0:
            self._event(self.counter_snapshot(t_ns))  # stamped as the sample just emitted

    def _emit_arrays(self, running: bool) -> None:
        """:meth:`_emit`'s arrays one by one: legs not in the scenario's order, or the cycle
        that starts RUNNING (which keeps the previous cycle's desired state)."""
        if self._legs_in_order:
            self._q_all[:] = [x for leg in self.legs for x in leg.q]
            self._dq_all[:] = [x for leg in self.legs for x in leg.dq]
            self._tau_all[:] = [x for leg in self.legs for x in leg.tau_cmd]
        else:
            for leg in self.legs:
                self._q_all[leg.sel] = leg.q
                self._dq_all[leg.sel] = leg.dq
                self._tau_all[leg.sel] = leg.tau_cmd
        self._gains[:] = [leg.kernel.gains for leg in self.legs]
        if running:
            self._qd_all[:], self._dqd_all[:] = self._desired
        else:
            self._qd_all[:] = self._q_all
            self._dqd_all.fill(0.0)

    def _advance(self, done_ns: int) -> None:
        self.cycle += 1
        nxt = self.deadline_ns + self.period_ns
        if done_ns > nxt and not self.lockstep:
            missed = (done_ns - self.deadline_ns) // self.period_ns
            self.overruns += 1
            self.skipped_periods += int(missed)
            nxt = self.deadline_ns + (missed + 1) * self.period_ns
            self.cycle += int(missed)  # the counter follows the schedule
            self._overruns_window.append(self.cycle)
            horizon = self.cycle - _OVERRUN_WINDOW_CYCLES
            self._overruns_window = [c for c in self._overruns_window if c > horizon]
            if len(self._overruns_window) > self.cfg.safety.max_overruns:
                self.raise_fault(
                    FaultReason.OVERRUNS,
                    f"{len(self._overruns_window)} overruns within {_OVERRUN_WINDOW_CYCLES}"
                    f" cycles, limit {self.cfg.safety.max_overruns}",
                )
        self.deadline_ns = nxt

    # -- shutdown ---------------------------------------------------------------------------

    def shutdown(self) -> None:
        """Leave the robot safe: zero, disabled torque frames, then DISARM, on every bus."""
        counter = self._counter16
        for leg in self.legs:
            leg.tau_cmd[:] = [0.0] * len(leg.tau_cmd)
            frame = p.make_torque_frame(0, leg.tau_cmd, counter, enable=False)
            self._send_final(leg, "zero torque frame", *frame)
            self._send_final(leg, "DISARM", *p.make_command_frame(p.Command.DISARM, 0))
        if self.state is not DaemonState.FAULT:
            self._set_state(DaemonState.DISARMED, "shutdown")
        if self.sinks:
            self._event(self.counter_snapshot())  # the final counts, torque frames included
        if self.gc_policy is not None:
            self.gc_policy.running(False)
        if self.latency is not None:
            self.latency.close()

    def _send_final(self, leg: Leg, what: str, can_id: int, data: bytes) -> None:
        """Send one of the shutdown's frames, offered to a full transmit queue again
        :data:`_FINAL_FRAME_TRIES` times, :data:`_FINAL_FRAME_GAP_S` apart: a cycle's frame may
        be dropped (the next cycle sends fresh values), these are the last the boards get."""
        started = time.monotonic()
        for _ in range(_FINAL_FRAME_TRIES + 1):
            try:
                if leg.bus.send(can_id, data):
                    return
            except BusError as err:
                log.warning("could not send the shutdown's %s on %s: %s", what, leg.cfg.channel,
                            err)
                return
            time.sleep(_FINAL_FRAME_GAP_S)
        log.error("could not send the shutdown's %s on %s: its transmit queue stayed full"
                  " through %d tries over %.0f ms; the boards' watchdog is what disables them"
                  " now", what, leg.cfg.channel, _FINAL_FRAME_TRIES + 1,
                  (time.monotonic() - started) * 1e3)


def _counters_dict(c: FrameCounters) -> dict[str, int]:
    # not dataclasses.asdict: it deep-copies, ten times the cost, in a status answer
    return {name: getattr(c, name) for name in COUNTER_FIELDS}
