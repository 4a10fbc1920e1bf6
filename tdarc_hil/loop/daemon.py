"""The 1 kHz control loop of one robot: its state machine, its requests and its shutdown.

One :class:`Daemon` drives every leg of a robot, each on its own CAN bus, on absolute deadlines
of one clock (:mod:`tdarc_hil.loop.timing`): CLOCK_MONOTONIC in real time, simulated time in
lock-step. Its cycle, read -> update -> write, is :class:`~tdarc_hil.loop.cycle.Cycle`'s
(:mod:`tdarc_hil.loop.cycle`, whose docstring gives the steps and their timing); this module
adds what happens between cycles: the states, the faults, the requests of the control socket
and the CLI, and the final frames.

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

import logging
import time
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from drivers import protocol as p
from drivers.bus import CanBus
from tdarc_hil.base import compiled
from tdarc_hil.base.errors import BusError, ConfigError
from tdarc_hil.control import kernel as _kernel
from tdarc_hil.loop.cycle import (
    _BAD_STATUS,
    _ENABLED,
    COUNTER_FIELDS,
    COUNTERS_EVERY_CYCLES,
    LOCKSTEP_REPLY_TIMEOUT_S,
    Cycle,
    FrameCounters,
    Leg,
)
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
    OnCycle,
    StateChange,
)
from tdarc_hil.loop.latency import GcPolicy
from tdarc_hil.loop.timing import Clock
from tdarc_hil.model.config import FaultTorque, RobotConfig
from tdarc_hil.model.scenario import Scenario

__all__ = ["COUNTERS_EVERY_CYCLES", "COUNTER_FIELDS", "LOCKSTEP_REPLY_TIMEOUT_S", "SAMPLE_ARRAYS",
           "STATUS_TIMING_CYCLES", "CounterSnapshot", "CycleSample", "Daemon", "DaemonEvent",
           "DaemonSink", "DaemonState", "Fault", "FaultReason", "FrameCounters", "Leg",
           "LoopStarted", "OnCycle", "StateChange"]

log = logging.getLogger(__name__)

#: The newest cycles whose timing a control-socket answer reports (the summary reports all).
STATUS_TIMING_CYCLES = 1000
#: How often, and how far apart, the shutdown offers each of its final frames to a full
#: transmit queue again (about 100 ms on a running host; tries, not a deadline: a host that
#: stalls the daemon meanwhile does not use them up before the kernel has drained the queue)
_FINAL_FRAME_TRIES = 100
_FINAL_FRAME_GAP_S = 0.001


def _check_inputs(cfg: RobotConfig, scenario: Scenario, buses: Sequence[CanBus]) -> None:
    """One bus per leg, and a scenario read for this robot's joint table."""
    if len(buses) != len(cfg.legs):
        raise ConfigError(f"{len(buses)} buses for {len(cfg.legs)} legs")
    scenario.check_joints(cfg.joint_names, cfg.source)


class Daemon(Cycle):
    """The control loop of one robot (see the module docstring): the cycle's phases are
    :class:`~tdarc_hil.loop.cycle.Cycle`'s, the state machine is this class's."""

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
        self.state = DaemonState.DISARMED
        self.fault: Fault | None = None
        self.faults: list[Fault] = []
        self.state_changes: list[tuple[int, DaemonState, str]] = []
        super().__init__(cfg, buses, clock, sinks=sinks,
                         lockstep_reply_timeout_s=lockstep_reply_timeout_s,
                         bypass_law=bypass_law, lockstep_peer_done=lockstep_peer_done,
                         gc_policy=gc_policy, counters_every_cycles=counters_every_cycles)
        self.scenario = scenario
        self.auto_arm = auto_arm
        #: ``[safety] torque_scale`` / ``--torque-scale``: the laws' torques, after the limits,
        #: times this; the estimation is told the scaled torque, the one actually applied.
        self.torque_scale = cfg.safety.torque_scale
        self.arm_timeout_ns = round(cfg.safety.arm_timeout_s * 1e9)
        n = len(self.joint_names)
        self._q_lo, self._q_hi = np.full(n, -np.inf), np.full(n, np.inf)
        for leg in self.legs:
            self._q_lo[leg.sel] = leg.limits.q_min_rad
            self._q_hi[leg.sel] = leg.limits.q_max_rad
        self._holds_before = 0  # envelope holds of the trajectories before this one
        self._armed_at_cycle = 0
        log.info("control kernel: %s", _kernel.WHY)
        for stale in compiled.stale_builds(compiled.MODULES):  # never a silent 4x
            log.warning("STALE COMPILED BUILD: %s", stale)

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
        else:  # the other drives damp nothing: their safe state (quick stop, IDLE) at once
            self._command_links(p.Command.DISARM)

    def _clear(self) -> None:
        self._command_all(p.Command.CLEAR_FAULT)
        self._command_all(p.Command.DISARM)
        for leg in self.legs:
            # the last damping command must not outlive the fault
            leg.tau_cmd[:] = [0.0] * len(leg.tau_cmd)
        self.fault = None
        self._set_state(DaemonState.DISARMED, "fault cleared")


    def _supervise(self) -> None:
        """The update phase in DISARMED (an auto-arm's turn) and ARMED (waiting for every
        board to report itself enabled)."""
        if self.state is DaemonState.DISARMED:
            self._maybe_auto_arm()
        else:
            self._check_armed()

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

    # -- shutdown ---------------------------------------------------------------------------

    def shutdown(self) -> None:
        """Leave the robot safe: zero, disabled torque frames, then DISARM, on every bus."""
        counter = self._counter16
        now = self.clock.now_ns()
        for leg in self.legs:
            leg.tau_cmd[:] = [0.0] * len(leg.tau_cmd)
            if leg.link is not None:  # zero torque, then the drives' safe state
                safe = leg.link.disarm(now)  # (disarming first: the commands are zeros)
                for frame in [*leg.link.command(counter, leg.tau_cmd, now), *safe]:
                    self._send_final(leg, "safe-state frame", *frame)
                continue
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
