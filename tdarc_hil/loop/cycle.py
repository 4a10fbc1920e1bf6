"""The daemon's cycle, in three phases: read, update, write.

As a ros2_control hardware interface separates ``read()`` and ``write()`` around the
controller's ``update()``, :meth:`Cycle.step` runs a cycle ``k`` at deadline ``t_k`` as:

1. **read** (:meth:`Cycle.read`): wake at ``t_k`` (lateness = wake - deadline), send SYNC(k) on
   every bus; collect the state frames answering SYNC(k) until every joint has replied or
   the reply deadline ``t_k + reply_deadline_s`` passes (lock-step: until all replied, or a
   wall-clock timeout); heartbeats and EMCY frames are handled as they come, every received
   frame in one place (:meth:`Cycle._take`); then check freshness: a joint whose last valid
   state is older than ``stale_periods`` periods (stamped on the loop's clock at receipt) is
   a fault;
2. **update** (:meth:`Cycle.update`): per leg whose three joints answered this cycle:
   estimation, the control law with the measured ``dt`` since that leg's previous sample
   (wake-up to wake-up), and the safety layer (:mod:`tdarc_hil.control.kernel`); a leg with a
   missing reply holds its previous command for this cycle. Outside RUNNING the state
   machine has its turn instead (:meth:`Cycle._supervise`: auto-arm, waiting for the boards
   to report enabled) or, in FAULT, the safe torque;
3. **write** (:meth:`Cycle.write`): one TORQUE frame per leg: the command, enabled, in RUNNING
   and (with ``fault_torque = "damping"``) in FAULT; in every other state, and in FAULT with
   ``"zero"``, the frame carries zero torque, disabled, whatever a command buffer holds
   (DISARMED means zero);
4. only then what this cycle's torque did not need (:meth:`Cycle._finish`): the timing
   statistics (the replies' latency and the missed replies among them), the cycle's sample
   to the sinks, the garbage collector's safe point, the late-cycle attribution; the next
   deadline is ``t_k + period`` (a cycle that ends past it is an overrun and the schedule
   skips the missed periods instead of bursting); and, while RUNNING, the desired trajectory
   of the next sample, evaluated ahead at that next deadline.

From SYNC out to the torque frames out is the critical path; step 4 runs while the boards
apply the torque. The trajectory therefore follows the nominal schedule: sample ``k`` of a
run armed at deadline ``t_a`` gets the desired state at ``t_k - t_a``, a multiple of the
period, not at its wake-up time (a late wake-up still tracks the point of the path it was due
for, and the estimator's ``dt``, which must be the interval actually sampled, stays the
measured one). In lock-step the wake-up is the deadline, so the two are the same. A sample
whose desired state is not finite faults in its own cycle, as if evaluated there.

The wire format is :mod:`drivers.protocol`'s, used as it is: a STATE frame is parsed by
:func:`~drivers.protocol.parse_state_fields`, the SYNC and TORQUE frames are built by
:func:`~drivers.protocol.make_sync_frame` and :func:`~drivers.protocol.make_torque_frame`.

A leg of other drives (``protocol = "cia402"`` or ``"odrive"`` in the robot config) goes
through its :class:`~drivers.drive.DriveLink` instead, in the same three phases: read gives
the link every frame received since the last cycle, then sends what its sequence (arm, disarm,
clear) has due and the frames that open the cycle (a CiA 402 SYNC; ODrive has none), waits with
the other legs until the link has every joint's answer (:meth:`Cycle._drive_done`), and takes
the link's samples through the same plausibility check as a STATE frame
(:meth:`Cycle._implausible`) and its faults as the daemon's; write sends the link's torque
commands. The link's state stands in for the boards' status bits (ENABLED once ARMED, FAULT
once faulted), so the state machine arms and waits alike for both kinds of leg.

:class:`Cycle` is the base of :class:`~tdarc_hil.loop.daemon.Daemon`, which keeps the state
machine (arm, run, fault, clear), the requests of the control socket and the shutdown; the
cycle calls it through :meth:`Cycle.raise_fault` and :meth:`Cycle._supervise`.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import operator
import struct
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray

from drivers import protocol as p
from drivers.bus import BusState, CanBus, RxFrame, wait_any
from drivers.drive import DriveLink, Frame, LinkState, stale_joints
from drivers.links import link_of
from tdarc_hil.base.errors import BusError, DecodeError, EncodeError, InterfaceDownError
from tdarc_hil.control.kernel import LegKernel
from tdarc_hil.control.safety import JointLimits, first_non_finite
from tdarc_hil.loop.events import (
    SAMPLE_ARRAYS,
    CounterSnapshot,
    CycleSample,
    DaemonEvent,
    DaemonSink,
    DaemonState,
    Fault,
    FaultReason,
    LoopStarted,
)
from tdarc_hil.loop.latency import Attribution, GcPolicy
from tdarc_hil.loop.timing import Clock, Window
from tdarc_hil.model.config import FaultTorque, LegConfig, RobotConfig
from tdarc_hil.model.params import ControlParams
from tdarc_hil.model.scenario import SmoothStart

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
_new_tuple = tuple.__new__
_parse_state = p.parse_state_fields
_make_torque = p.make_torque_frame
#: The ids of STATE frames (any node).
_STATE_FIRST = p.STATE_BASE + p.NODE_ID_MIN
_STATE_LAST = p.STATE_BASE + p.NODE_ID_MAX
#: Overruns tolerated within one second of cycles before the loop faults.
_OVERRUN_WINDOW_CYCLES = 1000
#: Cycles between two :class:`CounterSnapshot` events (10 Hz at 1 kHz).
COUNTERS_EVERY_CYCLES = 100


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
    # the plausibility bounds of a received sample (:meth:`Cycle._on_state`), per joint:
    # the position range with its margin, the speed limit with its margin
    q_lo: list[float] = field(default_factory=list)
    q_hi: list[float] = field(default_factory=list)
    dq_lim: list[float] = field(default_factory=list)
    last_sample_ns: int = -1
    counters: FrameCounters = field(default_factory=FrameCounters)
    #: The leg's drives behind the board-protocol seam (:mod:`drivers.drive`); None on the
    #: project's own protocol, whose frames the cycle handles itself (the fast path).
    link: DriveLink | None = None

    @property
    def names(self) -> tuple[str, ...]:
        return self.limits.names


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


class Cycle:
    """One robot's cycle over its legs' buses (see the module docstring); the state machine
    is the subclass's (:class:`~tdarc_hil.loop.daemon.Daemon`)."""

    #: The state machine's state (the subclass sets it).
    state: DaemonState
    fault: Fault | None

    def __init__(self, cfg: RobotConfig, buses: Sequence[CanBus], clock: Clock, *,
                 sinks: Sequence[DaemonSink], lockstep_reply_timeout_s: float,
                 bypass_law: bool, lockstep_peer_done: Callable[[int], bool] | None,
                 gc_policy: GcPolicy | None, counters_every_cycles: int) -> None:
        #: The robot's joints, leg after leg: the order of every per-joint array.
        self.joint_names = cfg.joint_names
        self.cfg = cfg
        self.clock = clock
        self.lockstep = clock.simulated
        #: Where every cycle and event goes (:class:`DaemonSink`), in this order.
        self.sinks = tuple(sinks)
        self._on_cycle = tuple(sink.on_cycle for sink in self.sinks)
        # snapshots every so many samples emitted (CounterSnapshot)
        self._counters_every, self._emitted = max(1, counters_every_cycles), 0
        #: Benchmarks only: RUNNING commands zero torque without estimation, law or safety,
        #: so that the bare frame exchange can be timed on the same loop.
        self.bypass_law = bypass_law
        #: In-process lock-step only: tells whether the emulator has sent every reply to SYNC
        #: number ``cycle``, so that a reply it did not send (an injected loss) is known to be
        #: missing at once, without waiting for the wall-clock timeout.
        self.lockstep_peer_done = lockstep_peer_done
        self.period_ns = round(cfg.period_s * 1e9)
        self.reply_deadline_ns = round(cfg.bus.reply_deadline_s * 1e9)
        self.stale_ns = cfg.safety.stale_periods * self.period_ns
        #: the jump check's margin, and the receipt jitter it allows for: one period (s)
        self.jump_margin_rad, self._jitter_s = cfg.safety.jump_margin_rad, self.period_ns * 1e-9
        self._lockstep_timeout_s = lockstep_reply_timeout_s
        # the control parameters were built (and checked) once, with the config
        self.legs = [self._make_leg(leg, params, bus)
                     for leg, params, bus in zip(cfg.legs, cfg.leg_params, buses, strict=True)]
        #: the legs whose drives speak another protocol, through their link
        self._drive_legs = [leg for leg in self.legs if leg.link is not None]
        self._make_sample_arrays(len(self.joint_names))
        self._zero_tau: dict[int, list[float]] = {len(leg.names): [0.0] * len(leg.names)
                                                  for leg in self.legs}
        self._no_replies = {len(leg.names): [False] * len(leg.names) for leg in self.legs}
        # what _emit records as q_d, dq_d while RUNNING: the trajectory's, from the first cycle
        # the law ran (the cycle that starts RUNNING keeps the previous cycle's record)
        self._desired: tuple[list[float] | FloatArray, list[float] | FloatArray] = (
            self._qd_all, self._dqd_all)
        #: nothing arrives on these buses while the loop does not wait (in-process lock-step)
        self._synchronous = all(b.synchronous for b in buses)
        self.cycle = self.t_start_ns = self.deadline_ns = 0
        self.overruns = self.skipped_periods = 0
        self._overruns_window: list[int] = []
        self._t_run_ns = 0
        self._trajectory: SmoothStart | None = None
        #: the next sample's desired state, evaluated after the previous cycle's torque went
        #: out (module docstring, step 4): for which deadline, of which trajectory
        self._ahead: _Ahead | None = None
        #: Timing windows (ns): wake-up lateness; SYNC sent -> last reply received; replies
        #: collected -> torque frames sent (the cycle's compute); SYNC sent -> torque sent.
        self.lateness = Window()
        self.reply_latency = Window()
        self.compute = Window()
        self.end_to_end = Window()
        self._bus_error_reported: set[str] = set()
        self.latency, self.gc_policy = self._discipline(gc_policy)
        #: per leg: (cycle, frames the link carried, frames not replies) at the last two marks
        self._load_marks = [[self._load_mark(leg)] * 2 for leg in self.legs]
        self._next_mark = 0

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
            link=None if leg.drive is None else link_of(leg.drive, leg=leg.name),
        )

    # -- the state machine's side (the subclass's) ----------------------------------------

    def raise_fault(self, reason: FaultReason, message: str) -> None:
        """Latch a fault (:meth:`tdarc_hil.loop.daemon.Daemon.raise_fault`)."""
        raise NotImplementedError

    def _supervise(self) -> None:
        """The update phase's turn of the state machine in DISARMED and ARMED."""
        raise NotImplementedError

    def _command_all(self, command: p.Command) -> None:
        """``command`` to every leg: a COMMAND frame to the project's boards, the link's
        sequence (:meth:`_command_links`) to the other drives."""
        for leg in self.legs:
            if leg.link is None:
                self._send(leg, *p.make_command_frame(command, 0))
        self._command_links(command)

    def _command_links(self, command: p.Command) -> None:
        """ARM, DISARM or CLEAR_FAULT to the drive legs' links: arm, disarm or clear; a
        DISARM to a link that is clearing its drives' faults is left out (the clear ends
        disarmed)."""
        if not self._drive_legs:
            return
        now = self.clock.now_ns()
        for leg in self._drive_legs:
            link = leg.link
            assert link is not None
            if command is p.Command.ARM:
                frames = link.arm(now)
            elif command is p.Command.CLEAR_FAULT:
                frames = link.clear(now)
            elif link.state is LinkState.CLEARING:
                frames = []
            else:
                frames = link.disarm(now)
            for frame in frames:
                self._send(leg, *frame)

    def _board_should_run(self) -> bool:
        return self.state in (DaemonState.ARMED, DaemonState.RUNNING)

    # -- the cycle ------------------------------------------------------------------------

    @property
    def _counter16(self) -> int:
        return self.cycle & p.COUNTER_MASK

    def step(self) -> None:
        """Run one cycle at the current deadline (sleeping until it in real time): read,
        update, write, then what the torque did not need."""
        if self.cycle == 0 and self.deadline_ns == 0:
            self.t_start_ns = self.deadline_ns = self.clock.now_ns()
            self._event(LoopStarted(self.t_start_ns, self.lockstep))
        wake = self.clock.sleep_until(self.deadline_ns)
        self.lateness.add(wake - self.deadline_ns)
        counter = self.cycle & p.COUNTER_MASK
        now = self.read(counter, wake)
        self.update(wake)
        self.write(counter)
        self._finish(wake, now)

    def read(self, counter: int, wake_ns: int) -> int:
        """SYNC out on every bus, this cycle's replies in, their freshness checked; returns
        when the replies were in (the loop's clock)."""
        sync_id, sync_data = p.make_sync_frame(counter)  # the same frame on every bus
        for leg in self.legs:
            if leg.link is None:
                self._send(leg, sync_id, sync_data)
            else:
                self._open_drive_cycle(leg, counter, wake_ns)
            if leg.bus.state is BusState.BUS_OFF:
                self._bus_fault(leg, FaultReason.BUS_ERROR,
                                BusError(f"{leg.cfg.channel} is bus-off"))
        self._collect(counter, wake_ns)
        now = self.clock.now_ns()
        for leg in self._drive_legs:
            self._close_drive_read(leg, counter, now)
        self._check_fresh(now)
        return now

    def update(self, sample_ns: int) -> None:
        """This cycle's command of every leg, by state: RUNNING's control laws, FAULT's safe
        torque, or the state machine's turn (:meth:`_supervise`)."""
        state = self.state
        if state is DaemonState.RUNNING:
            if not self.bypass_law:
                self._run_laws(sample_ns)
        elif state is DaemonState.FAULT:
            self._safe_torque()
        else:
            self._supervise()

    def write(self, counter: int) -> None:
        """One TORQUE frame per leg: the command, enabled, in RUNNING and in FAULT with
        damping; zero and disabled otherwise, whatever a command buffer holds."""
        enable = self.state is DaemonState.RUNNING or (
            self.state is DaemonState.FAULT
            and self.cfg.safety.fault_torque is FaultTorque.DAMPING
        )
        make = _make_torque
        for leg in self.legs:
            # outside the enabled states the frame is zero whatever tau_cmd holds
            tau = leg.tau_cmd if enable else self._zero_tau[len(leg.names)]
            if leg.link is not None:
                self._write_drives(leg, counter, tau)
                continue
            # every leg has its own bus: its TORQUE frame is slot 0's
            self._send(leg, *make(0, tau, counter, enable=enable))

    def _finish(self, wake_ns: int, replies_ns: int) -> None:
        """After the torque (module docstring, step 4)."""
        done = self.clock.now_ns()
        self._account_replies(wake_ns)
        self.compute.add(done - replies_ns)
        self.end_to_end.add(done - wake_ns)
        self._emit(wake_ns, done, done - replies_ns)
        if self.gc_policy is not None:
            self.gc_policy.safe_point()  # the torque is out: a bounded young collection
        if self.latency is not None:
            self.latency.end_cycle(self.cycle, self.deadline_ns, wake_ns, self.clock.now_ns(),
                                   self.t_start_ns)
        if self.cycle >= self._next_mark:
            self._mark_loads()
        self._advance(self.clock.now_ns())
        self._evaluate_ahead()

    # -- read: the frames -------------------------------------------------------------------

    def _collect(self, counter: int, sync_ns: int) -> None:
        """Gather this cycle's state frames (module docstring, step 1); what they tell of the
        replies' timing is accounted after the torque (:meth:`_account_replies`)."""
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

    def _drain_all(self, counter: int) -> int | None:
        """Handle every frame already queued on every bus, in its order (:meth:`_take`);
        return the receipt time if any."""
        rx_ns = None
        # while RUNNING a reply must say its board is enabled
        need_bits = _ENABLED if self.state is DaemonState.RUNNING else 0
        take = self._take
        for leg in self.legs:
            try:
                frames = leg.bus.drain()
            except InterfaceDownError as err:
                self._bus_fault(leg, FaultReason.INTERFACE_DOWN, err)
                continue
            except BusError as err:
                self._bus_fault(leg, FaultReason.BUS_ERROR, err)
                continue
            if leg.link is not None:
                if frames:
                    rx_ns = self.clock.now_ns()
                    self._feed(leg, frames, rx_ns)
                leg.n_fresh = len(leg.q) if self._drive_done(leg, counter) else 0
                continue
            if not frames:
                continue
            rx_ns = self.clock.now_ns()
            take(leg, frames, counter, rx_ns, need_bits)
        return rx_ns

    def _take(self, leg: Leg, frames: Sequence[RxFrame], counter: int, rx_ns: int,
              need_bits: int) -> None:
        """The frames received on ``leg``'s bus, in order, whatever each is: a STATE frame
        decoded (an error counted), of an unknown node, or one of this leg's joints for
        :meth:`_on_state`; any other frame for :meth:`_handle`. (One call per batch: the
        leg's lists are looked up once, not once a frame; they are never replaced.)"""
        counters, node_slot, heard, fresh = leg.counters, leg.node_slot, leg.heard, leg.fresh
        q_now, dq_now, stamps, status = leg.q, leg.dq, leg.stamp_ns, leg.status
        q_lo, q_hi, dq_lim = leg.q_lo, leg.q_hi, leg.dq_lim
        jitter_s, margin_rad = self._jitter_s, self.jump_margin_rad
        for frame in frames:
            can_id = frame[0]
            if not _STATE_FIRST <= can_id <= _STATE_LAST:
                self._handle(leg, frame)
                continue
            try:
                node, q_rad, dq_rad_s, echoed, bits = _parse_state(can_id, frame[1])
            except DecodeError:
                counters.decode_errors += 1
                continue
            slot = node_slot.get(node)
            if slot is None:
                counters.unexpected_frames += 1
                continue
            counters.state_frames += 1
            if (echoed == counter and not bits & _BAD_STATUS and bits & need_bits == need_bits
                    and heard[slot] and not fresh[slot]):
                # the common case (every joint's every cycle): a joint already heard, healthy,
                # answering this SYNC for the first time; taken if its sample is plausible
                limit = dq_lim[slot]
                bound = limit * ((rx_ns - stamps[slot]) * 1e-9 + jitter_s) + margin_rad
                moved = q_rad - q_now[slot]
                if (q_lo[slot] <= q_rad <= q_hi[slot] and -limit <= dq_rad_s <= limit
                        and -bound <= moved <= bound):
                    status[slot] = bits
                    fresh[slot] = True
                    leg.n_fresh += 1
                    q_now[slot] = q_rad
                    dq_now[slot] = dq_rad_s
                    stamps[slot] = rx_ns
                    continue
            self._on_state(leg, slot, q_rad, dq_rad_s, echoed, bits, counter, rx_ns)

    def _on_state(
        self, leg: Leg, slot: int, q_rad: float, dq_rad_s: float, echoed: int, bits: int,
        counter: int, now_ns: int,
    ) -> None:
        """A STATE frame of this leg's board ``slot`` that is not the common case: first
        contact, late, a duplicate, fault or disabled bits, or an implausible value."""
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

    def _handle(self, leg: Leg, frame: RxFrame) -> None:
        """A frame that is not a STATE frame."""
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

    # -- read, update, write: the legs of other drives (drivers.drive) ---------------------

    def _open_drive_cycle(self, leg: Leg, counter: int, now_ns: int) -> None:
        """A drive leg's start of cycle ``counter``: every frame received since the last
        cycle to its link first (a stalled loop must not judge its drives by frames still
        queued), then the sequence's frames due (:meth:`DriveLink.poll`) and the cycle's
        opening frames (a SYNC)."""
        link = leg.link
        assert link is not None
        try:
            frames = leg.bus.drain()
        except InterfaceDownError as err:
            self._bus_fault(leg, FaultReason.INTERFACE_DOWN, err)
            frames = []
        except BusError as err:
            self._bus_fault(leg, FaultReason.BUS_ERROR, err)
            frames = []
        if frames:
            self._feed(leg, frames, self.clock.now_ns())
        for frame in link.poll(now_ns) + link.begin_cycle(counter, now_ns):
            self._send(leg, *frame)

    def _feed(self, leg: Leg, frames: Sequence[RxFrame], rx_ns: int) -> None:
        """Received frames to the leg's link, stamped ``rx_ns`` (the loop's clock, as the
        project's own STATE frames are); a malformed one is counted as a decode error."""
        receive = leg.link.receive  # type: ignore[union-attr]
        for frame in frames:
            try:
                receive(frame[0], frame[1], rx_ns)
            except DecodeError:
                leg.counters.decode_errors += 1

    def _drive_done(self, leg: Leg, counter: int) -> bool:
        """Whether the drive leg has what cycle ``counter`` waits for: every joint's answer to
        its SYNC; with no SYNC (ODrive), nothing in real time, and in lock-step an estimate
        of every joint received in this cycle (the axes' timers run while the loop waits)."""
        link = leg.link
        assert link is not None
        if link.synchronous or not self.lockstep:
            return link.complete(counter)
        deadline = self.deadline_ns
        return all(s is not None and s.stamp_ns >= deadline for s in link.samples())

    def _close_drive_read(self, leg: Leg, counter: int, now_ns: int) -> None:
        """A drive leg's samples after the wait: the fresh ones (this SYNC's; without SYNC,
        younger than a period in lock-step, two in real time) checked for plausibility as
        every STATE frame is (:meth:`_implausible`) and taken; the link's faults into the
        daemon's; the link's state as the joints' status bits (what arming waits for)."""
        link = leg.link
        assert link is not None
        n = len(leg.q)
        leg.fresh[:] = self._no_replies[n]
        leg.n_fresh = 0
        max_age_ns = 0 if self.lockstep else 2 * self.period_ns
        stale = stale_joints(link, counter, now_ns, max_age_ns)
        for slot, sample in enumerate(link.samples()):
            if sample is None or slot in stale:
                continue
            if not (leg.heard[slot] and sample.stamp_ns == leg.stamp_ns[slot]):  # a new one
                q_rad, dq_rad_s = sample.q_rad, sample.dq_rad_s
                problem = self._implausible(leg, slot, q_rad, dq_rad_s, sample.stamp_ns, True)
                if problem:
                    self.raise_fault(FaultReason.IMPLAUSIBLE_FEEDBACK, problem)
                    continue
                leg.heard[slot] = True
                leg.counters.state_frames += 1
                leg.q[slot], leg.dq[slot] = q_rad, dq_rad_s
                leg.stamp_ns[slot] = sample.stamp_ns
            leg.fresh[slot] = True
            leg.n_fresh += 1
        for fault in link.take_faults():
            self.raise_fault(FaultReason.ARM_TIMEOUT if fault.joint is None
                             else FaultReason.BOARD_FAULT, fault.message)
        state = link.state
        bits, board = ((_ENABLED, p.BoardState.ENABLED) if state is LinkState.ARMED else
                       (int(p.StatusBits.FAULT), p.BoardState.FAULT)
                       if state is LinkState.FAULT else (0, p.BoardState.DISABLED))
        leg.status[:] = [bits] * n
        leg.board_state[:] = [board] * n

    def _write_drives(self, leg: Leg, counter: int, tau_nm: Sequence[float]) -> None:
        """A drive leg's torque commands (zero unless its link is ARMED); one that does not
        fit the wire faults the daemon and sends zero instead."""
        link = leg.link
        assert link is not None
        now = self.clock.now_ns()
        frames: list[Frame]
        try:
            frames = link.command(counter, tau_nm, now)
        except EncodeError as err:
            self.raise_fault(FaultReason.NON_FINITE, f"leg {leg.cfg.name!r}: {err}")
            frames = link.command(counter, self._zero_tau[len(leg.names)], now)
        for frame in frames:
            self._send(leg, *frame)

    # -- read: freshness ----------------------------------------------------------------

    def _check_fresh(self, now_ns: int) -> None:
        if self.state is DaemonState.FAULT:
            return
        stale_ns = self.stale_ns
        for index, leg in enumerate(self.legs):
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

    # -- update ---------------------------------------------------------------------------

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
        period_ns = self.period_ns
        for leg in self.legs:
            q, dq = leg.q, leg.dq
            if leg.n_fresh < len(q):
                leg.counters.held_cycles += 1
                continue
            if not math.isfinite(sum(q) + sum(dq)):
                bad = first_non_finite(leg.names, position=np.array(q), velocity=np.array(dq))
                self.raise_fault(FaultReason.NON_FINITE, f"leg {leg.cfg.name!r}: {bad}")
                return
            last_ns = leg.last_sample_ns
            dt_s = (period_ns if last_ns < 0 else sample_ns - last_ns) * 1e-9
            if not dt_s > 0.0:
                self.raise_fault(FaultReason.CLOCK,
                                 f"leg {leg.cfg.name!r}: sample interval {dt_s!r} s: the clock"
                                 " did not advance between two samples")
                return
            leg.last_sample_ns = sample_ns
            tau = leg.kernel.step(q, dq, q_d, dq_d, ddq_d, dt_s)
            if tau is None:
                self._law_fault(leg)
                return
            leg.tau_cmd = tau
        self._desired = (q_d, dq_d)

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
        """After the torque: the next sample's desired state (module docstring, step 4)."""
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

    # -- write --------------------------------------------------------------------------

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

    # -- after the torque -----------------------------------------------------------------

    def _account_replies(self, sync_ns: int) -> None:
        """This cycle's missed replies and, if every joint replied, the reply latency: SYNC
        sent -> the last reply received (cycles with a missing reply are counted in
        ``missed_replies`` instead)."""
        newest, complete = -(1 << 62), True
        for leg in self.legs:
            missed = len(leg.stamp_ns) - leg.n_fresh
            if missed:
                leg.counters.missed_replies += missed
                complete = False
            elif complete:
                newest = max(newest, *leg.stamp_ns)
        if complete:
            self.reply_latency.add(newest - sync_ns)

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
        running = self.state is DaemonState.RUNNING
        q_d, dq_d = self._desired
        if self._legs_in_order and type(q_d) is list and type(dq_d) is list:
            # the whole block in one list and one copy (SAMPLE_ARRAYS order)
            self._pack_block(self._block_bytes, 0, *self._sample_block(q_d, dq_d, running))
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

    def _sample_block(self, q_d: list[float], dq_d: list[float], running: bool) -> list[float]:
        """The cycle's sample as one list, in :data:`SAMPLE_ARRAYS` order, for legs whose
        joints, one leg after the other, are the scenario's: every leg's ``q``, the desired
        positions (``q_d`` while ``running``, else ``q`` again), every ``dq``, the desired
        velocities (``dq_d``, else zeros), every ``tau_cmd``, every kernel's ``gains``."""
        legs = self.legs
        q = [x for leg in legs for x in leg.q]
        block = q + (q_d if running else q)
        for leg in legs:
            block += leg.dq
        block += dq_d if running else self._zeros
        for leg in legs:
            block += leg.tau_cmd
        for leg in legs:
            block += leg.kernel.gains
        return block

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
