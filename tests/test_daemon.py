"""The daemon's state machine and fault triggers, driven by scripted board frames."""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Iterator

import numpy as np
import pytest

from drivers import protocol as p
from tdarc_hil.loop.daemon import (
    COUNTER_FIELDS,
    CounterSnapshot,
    CycleSample,
    DaemonEvent,
    DaemonSink,
    DaemonState,
    FaultReason,
    LoopStarted,
    OnCycle,
    StateChange,
)
from tdarc_hil.loop.timing import SimulatedClock
from tdarc_hil.model.config import FaultTorque
from tests.helpers.peers import Rig, rig
from tests.helpers.robot import beyond_the_knee_limit, virtual_robot


@pytest.fixture
def r() -> Iterator[Rig]:
    yield from rig()


def state(rg: Rig) -> DaemonState:
    """The daemon's state (a call, so that mypy's narrowing does not outlive a cycle)."""
    return rg.daemon.state


def sent_commands(frames: list[list[p.DecodedFrame]]) -> list[p.Command]:
    return [f.command for leg in frames for f in leg if isinstance(f, p.CommandFrame)]


def torque_frames(frames: list[list[p.DecodedFrame]]) -> list[p.TorqueFrame]:
    return [f for leg in frames for f in leg if isinstance(f, p.TorqueFrame)]


def test_starts_disarmed_sending_sync_and_zero_disabled_torque(r: Rig) -> None:
    frames = r.cycle()
    assert state(r) is DaemonState.DISARMED
    for leg in frames:
        assert isinstance(leg[0], p.SyncFrame) and leg[0].counter == 0
        assert isinstance(leg[-1], p.TorqueFrame)
        assert leg[-1].tau_nm == (0.0, 0.0, 0.0) and not leg[-1].enable


def test_arm_is_refused_until_every_board_is_heard(r: Rig) -> None:
    r.cycle(skip=["l_knee"])
    reply = r.daemon.request("arm")
    assert not reply["ok"]
    assert reply["message"] == "joint 'l_knee' (node 2 on test" + \
        r.cfg.legs[1].channel.removeprefix("test") + ") not heard yet"
    assert state(r) is DaemonState.DISARMED


def test_arm_refused_while_a_board_reports_a_watchdog_timeout(r: Rig) -> None:
    r.cycle(status=p.StatusBits.WATCHDOG)
    reply = r.daemon.request("arm")
    assert not reply["ok"] and "clear it first" in reply["message"]


def test_arm_then_running_once_every_board_reports_enabled(r: Rig) -> None:
    r.cycle()
    assert r.daemon.request("arm")["ok"]
    frames = r.boards.drain()
    assert sent_commands(frames) == [p.Command.ARM, p.Command.ARM]
    assert state(r) is DaemonState.ARMED
    r.cycle()  # boards not yet enabled
    assert state(r) is DaemonState.ARMED
    r.boards.status = p.StatusBits.ENABLED
    r.cycle()
    assert state(r) is DaemonState.RUNNING
    frames = r.cycle()
    assert all(t.enable for t in torque_frames(frames))


def test_auto_arm_arms_once_and_not_again_after_a_clear() -> None:
    for rg in rig(auto_arm=True):
        rg.cycle()
        assert state(rg) is DaemonState.ARMED
        rg.daemon.raise_fault(FaultReason.BUS_ERROR, "test")
        rg.daemon.request("clear")
        rg.cycle()
        rg.cycle()
        assert state(rg) is DaemonState.DISARMED


def test_arm_timeout_when_boards_never_enable(r: Rig) -> None:
    r.cycle()
    r.daemon.request("arm")
    for _ in range(105):
        r.cycle()
    assert state(r) is DaemonState.FAULT
    assert r.daemon.fault is not None and r.daemon.fault.reason is FaultReason.ARM_TIMEOUT
    assert r.daemon.fault.message == (
        "boards did not report enabled within 0.1 s of ARM (not enabled: r_hip_pitch, r_knee,"
        " r_ankle_pitch, l_hip_pitch, l_knee, l_ankle_pitch)")


def test_stale_feedback_faults_within_the_configured_periods_naming_the_joint(r: Rig) -> None:
    r.run_to_running()
    stale = r.cfg.safety.stale_periods
    faulted_after = None
    for k in range(1, 10):
        r.cycle(skip=["r_knee"])
        if state(r) is DaemonState.FAULT:
            faulted_after = k
            break
    assert faulted_after == stale + 1  # older than `stale` periods
    f = r.daemon.fault
    assert f is not None and f.reason is FaultReason.STALE_FEEDBACK
    assert f.message.startswith("joint 'r_knee' feedback stale: 4.0 ms old, limit 3.0 ms"
                                " (board 2 on")


def test_isolated_losses_below_the_threshold_do_not_trip(r: Rig) -> None:
    r.run_to_running()
    for k in range(60):
        r.cycle(skip=["l_ankle_pitch"] if k % 3 == 0 else [])
    assert state(r) is DaemonState.RUNNING
    leg = r.daemon.legs[1]
    assert leg.counters.missed_replies == 20
    assert leg.counters.held_cycles == 20


@pytest.mark.parametrize(
    ("frame", "reason", "text"),
    [
        (p.make_emcy_frame(2, p.FaultCode.OVER_CURRENT), FaultReason.BOARD_FAULT,
         "board of joint 'r_knee' sent EMCY OVER_CURRENT"),
        (p.make_heartbeat_frame(3, p.BoardState.WATCHDOG_TIMEOUT, 0,
                                p.FaultCode.WATCHDOG_TIMEOUT),
         FaultReason.BOARD_WATCHDOG, "board of joint 'r_ankle_pitch' reports watchdog timeout"),
        (p.make_heartbeat_frame(1, p.BoardState.FAULT, 0, p.FaultCode.ENCODER),
         FaultReason.BOARD_FAULT, "board of joint 'r_hip_pitch' reports fault ENCODER"),
    ],
    ids=["emcy", "heartbeat-watchdog", "heartbeat-fault"],
)
def test_board_faults_latch_the_daemon(r: Rig, frame: tuple[int, bytes], reason: FaultReason,
                                       text: str) -> None:
    r.run_to_running()
    r.boards.send(0, frame)
    frames = r.cycle()
    assert state(r) is DaemonState.FAULT
    assert r.daemon.fault is not None and r.daemon.fault.reason is reason
    assert text in r.daemon.fault.message
    # damping is the configured fault torque: boards stay enabled, torque opposes motion
    assert r.cfg.safety.fault_torque is FaultTorque.DAMPING
    assert all(t.tau_nm == (0.0, 0.0, 0.0) for t in torque_frames(frames))


def test_fault_resets_gains_and_history_and_needs_an_explicit_clear(r: Rig) -> None:
    r.run_to_running()
    for k in range(50):  # a 2 mrad jitter: ||s|| well outside the adaptive laws' dead zone
        r.cycle(q_rad=0.01 + 0.002 * (k % 2))
    kernel = r.daemon.legs[0].kernel
    assert kernel.samples == 3 and kernel.beta0 > 0.0
    r.daemon.raise_fault(FaultReason.BUS_ERROR, "scripted")
    assert kernel.samples == 0 and kernel.beta0 == 0.0
    assert not r.daemon.request("arm")["ok"]
    for _ in range(20):
        r.cycle()
    assert state(r) is DaemonState.FAULT
    r.boards.drain()
    assert r.daemon.request("clear")["ok"]
    assert sent_commands(r.boards.drain()) == [p.Command.CLEAR_FAULT, p.Command.DISARM] * 2
    assert state(r) is DaemonState.DISARMED


def test_rearming_after_a_clear_is_bumpless(r: Rig) -> None:
    r.boards.status = p.StatusBits(0)  # every joint at 0.04 rad: within every range
    r.cycle(q_rad=0.04)
    r.daemon.request("arm")
    r.boards.status = p.StatusBits.ENABLED
    r.cycle(q_rad=0.04)
    assert state(r) is DaemonState.RUNNING
    first = [torque_frames(r.cycle(q_rad=0.04)) for _ in range(5)]
    # robot at rest at its measured pose: the trajectory starts there, no step in torque
    assert all(abs(x) < 0.05 for ts in first for t in ts for x in t.tau_nm)


def test_non_finite_torque_is_a_fault_and_is_never_framed(r: Rig) -> None:
    r.run_to_running()
    for _ in range(3):
        r.cycle()  # the estimation history is complete: the law runs
    assert r.daemon.legs[0].kernel.ready

    # the knee's law turns non-finite (Mbar's entry, which every path of the kernel reads)
    r.daemon.legs[0].kernel._mbar[1] = math.nan
    frames = r.cycle()
    assert state(r) is DaemonState.FAULT
    assert r.daemon.fault is not None and r.daemon.fault.reason is FaultReason.NON_FINITE
    assert "control law gave torque of r_knee = nan" in r.daemon.fault.message
    for t in torque_frames(frames):
        assert all(np.isfinite(t.tau_nm))


def test_a_sample_interval_that_is_not_positive_is_a_clock_fault_naming_the_leg(r: Rig) -> None:
    r.run_to_running()
    for _ in range(3):
        r.cycle()  # the law runs
    right, left = r.daemon.legs
    assert right.kernel.ready and left.kernel.ready
    # the left leg's previous sample as if taken a millisecond after this cycle's deadline
    left.last_sample_ns = r.daemon.deadline_ns + 1_000_000
    frames = r.cycle()
    assert state(r) is DaemonState.FAULT
    f = r.daemon.fault
    assert f is not None and f.reason is FaultReason.CLOCK
    assert f.message == ("leg 'left': sample interval -0.001 s: the clock did not advance"
                         " between two samples")
    # the fault's safe torque: the config's damping, of joints at rest
    assert r.cfg.safety.fault_torque is FaultTorque.DAMPING
    assert [t.tau_nm for t in torque_frames(frames)] == [(0.0, 0.0, 0.0)] * 2


def test_interface_errors_fault_with_the_bus_named(r: Rig) -> None:
    r.run_to_running()
    r.daemon.legs[1].bus.close()  # any use is now a BusError
    r.cycle()
    assert state(r) is DaemonState.FAULT
    f = r.daemon.fault
    assert f is not None and f.reason is FaultReason.BUS_ERROR
    assert "leg 'left'" in f.message


def test_late_duplicate_and_corrupt_frames_are_counted(r: Rig) -> None:
    r.run_to_running()
    counter = r.daemon.cycle
    r.boards.send(0, p.make_state_frame(1, 0.0, 0.0, (counter - 5) & 0xFFFF, 0))  # late
    r.boards.send(0, p.make_state_frame(2, 0.0, 0.0, counter, p.StatusBits.ENABLED))  # dup
    r.boards.send(0, (p.STATE_BASE + 3, b"\x00\x01"))  # too short
    r.cycle()
    c = r.daemon.legs[0].counters
    assert (c.late_frames, c.duplicate_frames, c.decode_errors) == (1, 1, 1)
    assert state(r) is DaemonState.RUNNING


def test_shutdown_leaves_zero_disabled_torque_then_disarm_last(r: Rig) -> None:
    r.run_to_running()
    r.cycle(q_rad=0.05)
    r.daemon.shutdown()
    for leg in r.boards.drain():
        assert isinstance(leg[-2], p.TorqueFrame)
        assert leg[-2].tau_nm == (0.0, 0.0, 0.0) and not leg[-2].enable
        assert isinstance(leg[-1], p.CommandFrame) and leg[-1].command is p.Command.DISARM


def _refusing(bus: object, refusals: int | None) -> list[int]:
    """Make ``bus.send`` refuse (a full transmit queue: False) ``refusals`` times (None:
    always); returns the ids it refused."""
    send = bus.send  # type: ignore[attr-defined]
    refused: list[int] = []

    def full_then_send(can_id: int, data: bytes) -> bool:
        if refusals is None or len(refused) < refusals:
            refused.append(can_id)
            return False
        return bool(send(can_id, data))

    bus.send = full_then_send  # type: ignore[attr-defined]
    return refused


def _assert_ends_zero_then_disarm(r: Rig) -> None:
    """Every bus's last two frames: zero, disabled torque, then DISARM (nothing lost, in
    order)."""
    for leg in r.boards.drain():
        assert isinstance(leg[-2], p.TorqueFrame)
        assert leg[-2].tau_nm == (0.0, 0.0, 0.0) and not leg[-2].enable
        assert isinstance(leg[-1], p.CommandFrame) and leg[-1].command is p.Command.DISARM


def test_shutdown_offers_its_frames_again_to_a_full_transmit_queue(r: Rig) -> None:
    r.run_to_running()
    r.cycle(q_rad=0.05)
    refused = _refusing(r.daemon.legs[0].bus, 5)
    r.daemon.shutdown()
    assert len(refused) == 5
    _assert_ends_zero_then_disarm(r)


def test_a_host_that_stalls_the_shutdown_does_not_cost_it_its_final_frames(
    r: Rig, monkeypatch: pytest.MonkeyPatch
) -> None:
    # a loaded host (a guest in User-Mode Linux, say) that holds the daemon up for 0.2 s
    # between two looks at the queue: the kernel drains it meanwhile, so the next try sends;
    # a deadline of 100 ms gave up on the zero torque frame after one stall and sent DISARM
    # after a still enabled torque
    r.run_to_running()
    r.cycle(q_rad=0.05)
    refused = _refusing(r.daemon.legs[0].bus, 3)
    clock = iter(range(10**6))
    with monkeypatch.context() as m:
        m.setattr(time, "monotonic", lambda: 0.2 * next(clock))
        r.daemon.shutdown()
    assert len(refused) == 3
    _assert_ends_zero_then_disarm(r)


def test_shutdown_says_which_final_frame_a_full_queue_kept_and_goes_on(
    r: Rig, caplog: pytest.LogCaptureFixture
) -> None:
    r.run_to_running()
    r.cycle(q_rad=0.05)
    stuck = r.daemon.legs[0]
    _refusing(stuck.bus, None)
    r.daemon.shutdown()  # returns: the queue stays full
    errors = [rec.getMessage() for rec in caplog.records if rec.levelname == "ERROR"]
    assert any("zero torque frame" in m and stuck.cfg.channel in m for m in errors), errors
    assert any("DISARM" in m and stuck.cfg.channel in m for m in errors), errors
    assert state(r) is DaemonState.DISARMED
    other = r.boards.drain()[1]  # the other leg's bus still got both, in order
    assert isinstance(other[-2], p.TorqueFrame) and not other[-2].enable
    assert isinstance(other[-1], p.CommandFrame) and other[-1].command is p.Command.DISARM


class WorkClock(SimulatedClock):
    """A real-time (not lock-step) clock under test control: sleeping jumps to the deadline,
    and each cycle's work takes ``work_ns``, added when the cycle reports its sample."""

    simulated = False

    def __init__(self) -> None:
        super().__init__()
        self.work_ns = 100_000

    def work(self, _sample: object) -> None:
        self._now_ns += self.work_ns


def test_overruns_are_counted_and_missed_periods_skipped() -> None:
    clock = WorkClock()
    for rg in rig(virtual_robot(), clock, sinks=[OnCycle(clock.work)]):
        for _ in range(5):
            rg.cycle()
        assert rg.daemon.overruns == 0
        clock.work_ns = 3_500_000  # a cycle of 3.5 ms: the next three deadlines are missed
        rg.boards.reply(rg.daemon.cycle)
        start, deadline = rg.daemon.cycle, rg.daemon.deadline_ns
        rg.daemon.step()
        assert rg.daemon.overruns == 1
        assert rg.daemon.skipped_periods == 3
        assert rg.daemon.cycle == start + 4  # the counter follows the schedule
        assert rg.daemon.deadline_ns == deadline + 4 * rg.daemon.period_ns  # no burst


def test_overruns_beyond_the_threshold_fault() -> None:
    clock = WorkClock()
    for rg in rig(virtual_robot(), clock, sinks=[OnCycle(clock.work)]):
        rg.run_to_running()
        clock.work_ns = 1_500_000
        limit = rg.cfg.safety.max_overruns
        for _ in range(limit):
            rg.boards.reply(rg.daemon.cycle)
            rg.daemon.step()
        assert state(rg) is DaemonState.RUNNING and rg.daemon.overruns == limit
        rg.boards.reply(rg.daemon.cycle)
        rg.daemon.step()
        assert state(rg) is DaemonState.FAULT
        assert rg.daemon.fault is not None
        assert rg.daemon.fault.reason is FaultReason.OVERRUNS
        assert rg.daemon.fault.message == f"{limit + 1} overruns within 1000 cycles, limit {limit}"


def test_a_joint_heard_only_through_late_frames_goes_stale_from_when_it_was_first_heard(
    r: Rig,
) -> None:
    for _ in range(5):  # every reply answers the previous SYNC: heard, never fresh
        r.boards.reply(r.daemon.cycle - 1)
        r.daemon.step()
    assert state(r) is DaemonState.DISARMED  # nothing to be stale for while disarmed
    assert r.daemon.legs[0].counters.late_frames == 3 * 5
    assert r.daemon.request("arm")["ok"]
    r.boards.reply(r.daemon.cycle - 1)
    r.daemon.step()
    f = r.daemon.fault
    assert f is not None and f.reason is FaultReason.STALE_FEEDBACK
    assert "feedback stale: 5.0 ms old, limit 3.0 ms" in f.message


def test_clear_while_disarmed_clears_boards_latched_after_a_restart(r: Rig) -> None:
    # a daemon restarted after a crash: its boards still report their watchdog timeout
    r.cycle(status=p.StatusBits.WATCHDOG)
    assert not r.daemon.request("arm")["ok"]
    reply = r.daemon.request("clear")
    assert reply["ok"] and reply["message"] == "no daemon fault; CLEAR_FAULT sent to the boards"
    assert sent_commands(r.boards.drain()) == [p.Command.CLEAR_FAULT] * 2
    r.cycle(status=p.StatusBits(0))  # the boards are cleared: disabled and healthy
    assert r.daemon.request("arm")["ok"]


def test_clear_is_refused_while_armed_or_running(r: Rig) -> None:
    r.run_to_running()
    reply = r.daemon.request("clear")
    assert not reply["ok"] and reply["message"] == "RUNNING: disarm first"
    assert sent_commands(r.boards.drain()) == []


def test_the_first_fault_stays_the_reported_one_when_the_disarm_send_fails_too() -> None:
    cfg = virtual_robot()
    cfg = dataclasses.replace(cfg, safety=dataclasses.replace(cfg.safety,
                                                              fault_torque=FaultTorque.ZERO))
    for rg in rig(cfg):
        rg.run_to_running()
        rg.daemon.legs[0].bus.close()  # the DISARM that a zero-torque fault sends will fail
        rg.daemon.raise_fault(FaultReason.OVERRUNS, "first")
        assert rg.daemon.fault is not None and rg.daemon.fault.reason is FaultReason.OVERRUNS
        assert [f.reason for f in rg.daemon.faults] == [FaultReason.OVERRUNS]


class Probe(DaemonSink):
    """Keeps what the daemon pushes: the cycles' numbers and the events, in order."""

    def __init__(self) -> None:
        self.cycles: list[int] = []
        self.log: list[object] = []

    def on_cycle(self, sample: CycleSample) -> None:
        self.cycles.append(sample.cycle)
        self.log.append(sample.cycle)

    def on_event(self, event: DaemonEvent) -> None:
        self.log.append(event)


def test_the_daemon_pushes_its_events_and_counters_to_every_sink_as_they_happen() -> None:
    probes = [Probe(), Probe()]
    for rg in rig(sinks=probes, counters_every_cycles=3):
        rg.run_to_running()
        rg.boards.send(0, (p.STATE_BASE + 3, b"\x00\x01"))  # a decode error, counted
        for _ in range(8):
            rg.cycle(skip=["r_knee"])
        rg.daemon.shutdown()
        fault = rg.daemon.fault
        assert fault is not None and fault.reason is FaultReason.STALE_FEEDBACK
    a, b = probes
    assert fault is not None
    assert a.log == b.log  # the same, in the order given
    log = a.log
    assert isinstance(log[0], LoopStarted) and log[0].lockstep
    changes = [e for e in log if isinstance(e, StateChange)]
    assert [c.state for c in changes] == [DaemonState.ARMED, DaemonState.RUNNING,
                                          DaemonState.FAULT]
    assert [c.t_ns for c in changes] == [c.cycle * 1_000_000 for c in changes]
    assert changes[0].why.startswith("arm") and changes[2].why.startswith("STALE_FEEDBACK")
    # the fault right after the state change it caused, before that cycle's sample
    i = log.index(changes[2])
    assert log[i + 1] is fault and log[i + 2] == fault.cycle
    snaps = [e for e in log if isinstance(e, CounterSnapshot)]
    # every third sample, stamped as it; then the final counts at shutdown
    assert [s.cycle for s in snaps[:-1]] == a.cycles[2::3]
    assert all(log[log.index(s) - 1] == s.cycle for s in snaps[:-1])
    final = snaps[-1]
    assert log[-1] is final and final.state is DaemonState.FAULT
    legs = [dict(zip(COUNTER_FIELDS, leg, strict=True)) for leg in final.legs]
    assert legs[0]["decode_errors"] == 1 and legs[1]["decode_errors"] == 0
    assert legs[0]["state_frames"] == rg.daemon.legs[0].counters.state_frames > 0
    assert final.late_by_cause == ()  # lock-step: never late


class LateClock(WorkClock):
    """Real time whose wake-ups come ``late_ns`` after each deadline, a different lateness
    every cycle (as a loaded host's)."""

    def __init__(self) -> None:
        super().__init__()
        self.late_ns = 0

    def sleep_until(self, deadline_ns: int) -> int:
        self._now_ns = max(self._now_ns, deadline_ns + self.late_ns)
        return self._now_ns


def test_the_trajectory_follows_the_nominal_schedule_and_dt_the_measured_wake_ups() -> None:
    """The desired state of a sample is evaluated ahead, at its deadline: a late wake-up gets
    the point of the path it was due for; the estimator's dt is the interval sampled."""
    clock = LateClock()
    got: list[tuple[int, list[float]]] = []

    def sink(s: CycleSample) -> None:
        if s.state is DaemonState.RUNNING:
            got.append((s.cycle, s.q_d.tolist()))

    for rg in rig(virtual_robot(), clock, sinks=[OnCycle(sink)]):
        rg.run_to_running()
        d = rg.daemon
        start = d.cycle - 1  # the cycle that started RUNNING: the trajectory's time 0
        traj = d._trajectory
        assert traj is not None
        wakes = []
        for k in range(40):
            clock.late_ns = (k * 37_000) % 300_000
            rg.cycle(q_rad=0.001 * k)
            wakes.append(d.legs[0].last_sample_ns)
        assert state(rg) is DaemonState.RUNNING
        period_s = d.period_ns * 1e-9
        for cycle, q_d in got[1:]:
            assert q_d == traj.desired_floats((cycle - start) * d.period_ns * 1e-9)[0]
        # the wake-ups (the estimator's samples) are the deadlines plus each lateness
        assert np.diff(wakes).tolist() != [d.period_ns] * (len(wakes) - 1)
        dt = d.legs[0].kernel._gains_dt
        assert dt == (wakes[-1] - wakes[-2]) * 1e-9 and dt != period_s


def test_envelope_holds_count_the_samples_run_not_the_one_evaluated_ahead() -> None:
    """The sample evaluated ahead of a disarm never runs: it is not counted as held."""
    held = 0

    def sink(s: CycleSample) -> None:
        nonlocal held
        if s.state is DaemonState.RUNNING and s.q_d.tolist() != s.q.tolist():
            held += s.q_d.tolist()[1] == q_max

    cfg = virtual_robot()
    q_max = cfg.legs[0].joints[1].q_max_rad
    for rg in rig(cfg, SimulatedClock(), sinks=[OnCycle(sink)]):
        rg.daemon.scenario = beyond_the_knee_limit()  # the knee asked beyond its limit
        rg.run_to_running()
        for _ in range(120):
            rg.cycle(q_rad=q_max * 0.5)
            assert rg.daemon.envelope_holds == held
        assert held > 20
        rg.daemon.request("disarm")
        assert rg.daemon.envelope_holds == held
        rg.cycle()
        assert rg.daemon.envelope_holds == held == rg.daemon.status()["envelope_holds"]
