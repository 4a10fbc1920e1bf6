"""Reliability in one process: bad values in every input of the control chain, a full disk
under the recording, and what an operator meets after a crash with latched boards.

The bus-level and process-level faults over real SocketCAN are in
``tests/vcan/test_reliability.py``; the figures and the commands that reproduce them are in
``docs/reliability.md``.
"""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import math
import os
import re
import subprocess
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays
from numpy.typing import NDArray

from drivers import protocol as p
from drivers.bus import board_filters, open_bus
from tdarc_hil.base.errors import ParameterError
from tdarc_hil.base.resources import config_path
from tdarc_hil.bench.responders import Responder
from tdarc_hil.control.kernel import LegKernel
from tdarc_hil.control.safety import JointLimits, first_non_finite
from tdarc_hil.loop.daemon import DaemonState, FaultReason
from tdarc_hil.loop.timing import SimulatedClock
from tdarc_hil.model.config import load_robot
from tdarc_hil.model.scenario import SmoothStart, default_joints
from tdarc_hil.service import runner
from tdarc_hil.service.inprocess import run_in_process
from tdarc_hil.telemetry.recording import read_run
from tdarc_hil.telemetry.sink import TelemetryOptions
from tests.helpers.peers import Rig, rig
from tests.helpers.robot import scenario, virtual_robot

#: The shipped robot's joints (configs/ccub.toml), the order of every per-joint array.
JOINT_NAMES = default_joints().names

FloatArray = NDArray[np.float64]

#: The torque codec's resolution (5 mN m): a framed setpoint may exceed a limit by half of it.
TAU_LSB_NM = 0.005

BAD_VALUES = {
    "nan": np.nan,
    "+inf": np.inf,
    "-inf": -np.inf,
    "+huge": 1e300,
    "-huge": -1e300,
    "subnormal": 5e-324,
}
NON_FINITE = ("nan", "+inf", "-inf")


# -- helpers ----------------------------------------------------------------------------------


def state(rg: Rig) -> DaemonState:
    """The daemon's state (a call, so that mypy's narrowing does not outlive a cycle)."""
    return rg.daemon.state


def torque_frames(frames: list[list[p.DecodedFrame]]) -> list[p.TorqueFrame]:
    return [f for leg in frames for f in leg if isinstance(f, p.TorqueFrame)]


def assert_framed_within_limits(rg: Rig, frames: list[list[p.DecodedFrame]]) -> None:
    """Every torque frame carries finite setpoints within each joint's limit."""
    for leg_cfg, leg_frames in zip(rg.cfg.legs, frames, strict=True):
        for t in (f for f in leg_frames if isinstance(f, p.TorqueFrame)):
            for joint, tau in zip(leg_cfg.joints, t.tau_nm, strict=True):
                assert np.isfinite(tau), (joint.name, t)
                assert abs(tau) <= joint.tau_max_nm + TAU_LSB_NM / 2, (joint.name, t)


def running_with_history(rg: Rig) -> None:
    """RUNNING, with the estimation history complete (the law itself runs from now on)."""
    rg.run_to_running()
    for k in range(5):
        rg.cycle(q_rad=0.001 * k)
    assert state(rg) is DaemonState.RUNNING
    assert all(leg.kernel.ready for leg in rg.daemon.legs)


Desired = Callable[[SmoothStart, float], tuple[list[float], list[float], list[float]]]


def patch_trajectory(rg: Rig, monkeypatch: pytest.MonkeyPatch, desired: Desired) -> None:
    """``desired`` as the trajectory from the next sample on. The daemon evaluates a sample's
    desired state a cycle ahead, once the previous torque is out: the sample already
    evaluated runs first, unpatched, and must change nothing."""
    monkeypatch.setattr(SmoothStart, "desired_floats", desired)
    assert_framed_within_limits(rg, rg.cycle(q_rad=0.005))
    assert state(rg) is DaemonState.RUNNING


@pytest.fixture
def r() -> Iterator[Rig]:
    yield from rig()


# -- non-finite, huge and subnormal values through the daemon ---------------------------------


@pytest.mark.filterwarnings("ignore:overflow:RuntimeWarning")
@pytest.mark.filterwarnings("ignore:invalid value:RuntimeWarning")
@pytest.mark.parametrize("value", list(BAD_VALUES), ids=list(BAD_VALUES))
@pytest.mark.parametrize("signal", ["q_d", "dq_d", "ddq_d"])
def test_a_bad_desired_trajectory_faults_or_is_limited_and_nothing_non_finite_is_framed(
    r: Rig, monkeypatch: pytest.MonkeyPatch, signal: str, value: str
) -> None:
    """The trajectory is the daemon's one input a state frame cannot bound (a frame cannot
    carry NaN): a non-finite value in it is a NON_FINITE fault naming the leg and joint, a
    huge finite one either overflows to the same fault or is saturated, a subnormal one is
    harmless; whatever happens, what is framed is finite and within the joint's limit."""
    running_with_history(r)
    knee = JOINT_NAMES.index("r_knee")
    which = ("q_d", "dq_d", "ddq_d").index(signal)
    original = SmoothStart.desired_floats
    inject = [True]

    def desired(self: SmoothStart, t_s: float) -> tuple[list[float], list[float], list[float]]:
        out = original(self, t_s)
        if inject[0]:
            out[which][knee] = BAD_VALUES[value]
        return out

    patch_trajectory(r, monkeypatch, desired)
    frames = r.cycle(q_rad=0.005)
    assert_framed_within_limits(r, frames)
    if value in NON_FINITE:
        assert state(r) is DaemonState.FAULT
        f = r.daemon.fault
        assert f is not None and f.reason is FaultReason.NON_FINITE
        # the trajectory is checked before the law: the bad input itself is named
        assert re.fullmatch(r"trajectory: desired (position|velocity|acceleration) of r_knee"
                            r" = (nan|-?inf)", f.message), f.message
    elif value == "subnormal":
        assert state(r) is DaemonState.RUNNING
    else:  # huge: saturated, or an overflow to inf that faults
        assert state(r) in (DaemonState.RUNNING, DaemonState.FAULT)
        if state(r) is DaemonState.FAULT:
            assert r.daemon.fault is not None
            assert r.daemon.fault.reason is FaultReason.NON_FINITE
    inject[0] = False
    for _ in range(20):  # and it stays that way: latched, or running on finite values
        assert_framed_within_limits(r, r.cycle(q_rad=0.005))
    if value in NON_FINITE:
        assert state(r) is DaemonState.FAULT


def test_a_non_finite_desired_value_is_named_as_such(
    r: Rig, monkeypatch: pytest.MonkeyPatch
) -> None:
    running_with_history(r)
    knee = JOINT_NAMES.index("r_knee")
    original = SmoothStart.desired_floats

    def desired(self: SmoothStart, t_s: float) -> tuple[list[float], list[float], list[float]]:
        out = original(self, t_s)
        out[0][knee] = math.nan
        return out

    patch_trajectory(r, monkeypatch, desired)
    r.cycle(q_rad=0.005)
    assert r.daemon.fault is not None
    assert "r_knee" in r.daemon.fault.message and "desired" in r.daemon.fault.message


class FrozenClock(SimulatedClock):
    """A lock-step clock that can be made to stand still: the next sample has dt = 0."""

    frozen = False

    def sleep_until(self, deadline_ns: int) -> int:
        if self.frozen:
            return self._now_ns
        return super().sleep_until(deadline_ns)


def test_a_clock_that_stands_still_is_a_fault_not_an_exception() -> None:
    """dt is the one input of the chain that comes from the clock: with CLOCK_MONOTONIC it is
    always > 0, but a clock that stands still (dt = 0) must fault, not raise out of the loop
    (the runner would then leave without its zero-torque and DISARM frames)."""
    clock = FrozenClock()
    for rg in rig(virtual_robot(), clock):
        running_with_history(rg)
        clock.frozen = True
        rg.cycle()
        assert state(rg) is DaemonState.FAULT


# -- the same chain, fuzzed, at the controller level ------------------------------------------

anything = st.floats(allow_nan=True, allow_infinity=True, allow_subnormal=True)
plausible = st.floats(-3.0, 3.0, allow_subnormal=True)
value = st.one_of(plausible, plausible, plausible, anything)  # mostly plausible, often not
vec = arrays(np.float64, 3, elements=value)
sample = st.tuples(vec, vec, vec, vec, vec, vec, st.one_of(st.just(0.001), anything))
Sample = tuple[FloatArray, FloatArray, FloatArray, FloatArray, FloatArray, FloatArray, float]

CFG = load_robot(config_path("ccub.toml"))
LEG = CFG.legs[0]
LIMITS = JointLimits(
    names=tuple(j.name for j in LEG.joints),
    tau_max_nm=np.array([j.tau_max_nm for j in LEG.joints]),
    q_min_rad=np.array([j.q_min_rad for j in LEG.joints]),
    q_max_rad=np.array([j.q_max_rad for j in LEG.joints]),
    dq_max_rad_s=np.array([j.dq_max_rad_s for j in LEG.joints]),
)


def _finite(*xs: FloatArray | float) -> bool:
    return all(bool(np.isfinite(x).all()) for x in xs)


@settings(max_examples=int(os.environ.get("TDARC_FUZZ_EXAMPLES", "300")) // 3, deadline=None,
          suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(sample, min_size=1, max_size=8))
def test_fuzz_the_chain_in_the_daemons_order(samples: list[Sample]) -> None:
    """Positions, velocities, the desired q/dq/ddq, tau_L and dt, any of them NaN, +-inf,
    huge or subnormal, through estimation, the law and the safety layer in the daemon's order
    (``Cycle.update``): a non-finite input where the law runs is always a fault; what is
    framed is always finite, within the limit, and never pushes further out of an envelope;
    a non-positive or NaN dt is the estimator's ParameterError (the daemon's dt is integer
    nanoseconds between strictly increasing wake-ups, always > 0)."""
    c = CFG.controller
    kernel = LegKernel(c.params(LEG.controller, 3), LIMITS,
                       velocity_cutoff_hz=CFG.safety.velocity_cutoff_hz,
                       accel_cutoff_hz=c.accel_cutoff_hz)
    with np.errstate(all="ignore"):
        for q, dq, q_d, dq_d, ddq_d, tau_l, dt in samples:
            kernel.tau_applied[:] = np.clip(np.nan_to_num(tau_l), -LIMITS.tau_max_nm,
                                            LIMITS.tau_max_nm).tolist()
            if first_non_finite(LIMITS.names, position=q, velocity=dq) is not None:
                kernel.reset()  # the daemon's fault: nothing framed, history and gains reset
                continue
            try:
                got = kernel.step(q.tolist(), dq.tolist(), q_d.tolist(), dq_d.tolist(),
                                  ddq_d.tolist(), dt)
            except ParameterError:
                assert not dt > 0.0
                kernel.reset()
                continue
            law_ran = kernel.ready
            if got is None:  # the daemon's NON_FINITE fault
                kernel.reset()
                continue
            # a finite torque from a law that saw a non-finite desired value would be a bug
            assert not (law_ran and not _finite(q_d, dq_d, ddq_d)), (q_d, dq_d, ddq_d, got)
            out = np.array(got)
            assert _finite(out) and (np.abs(out) <= LIMITS.tau_max_nm).all()
            above = (q >= LIMITS.q_max_rad) | (dq >= LIMITS.dq_max_rad_s)
            below = (q <= LIMITS.q_min_rad) | (dq <= -LIMITS.dq_max_rad_s)
            assert (out[above] <= 0.0).all() and (out[below] >= 0.0).all()
            assert kernel.tau_applied == got  # what is framed is tau_L of the next sample


# -- an exception out of the loop ---------------------------------------------------------------


@pytest.mark.slow
def test_an_exception_in_the_loop_still_sends_zero_torque_and_disarm_last(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    cfg = virtual_robot()
    cfg = dataclasses.replace(cfg, safety=dataclasses.replace(cfg.safety, stale_periods=1000))
    listeners = [open_bus("virtual", leg.channel, filters=board_filters()) for leg in cfg.legs]
    responder = Responder(cfg)
    calls = [0]
    original = LegKernel.step

    def step(self: LegKernel, *args: object, **kwargs: object) -> list[float] | None:
        calls[0] += 1
        if calls[0] > 50:
            raise RuntimeError("injected: a bug in the control path")
        return original(self, *args, **kwargs)  # type: ignore[arg-type]

    monkeypatch.setattr(LegKernel, "step", step)
    try:
        with pytest.raises(RuntimeError, match="injected"):
            runner.run(cfg, scenario(), runner.RunOptions(seconds=10.0, arm=True, lockstep=True))
        sent = [[p.decode(f.can_id, f.data) for f in bus.drain(1 << 20)] for bus in listeners]
    finally:
        responder.close()
        for bus in listeners:
            bus.close()
    for leg in sent:
        assert any(isinstance(f, p.TorqueFrame) and f.enable for f in leg)  # it was running
        last_torque, last = leg[-2], leg[-1]
        assert isinstance(last_torque, p.TorqueFrame)
        assert last_torque.tau_nm == (0.0, 0.0, 0.0) and not last_torque.enable
        assert isinstance(last, p.CommandFrame) and last.command is p.Command.DISARM


# -- after a crash: boards latched, daemon DISARMED ---------------------------------------------


def latched_after_a_crash(rg: Rig) -> None:
    """What a restarted daemon hears: boards in WATCHDOG_TIMEOUT (state bit and heartbeat)."""
    rg.boards.status = p.StatusBits.WATCHDOG
    for i, leg in enumerate(rg.cfg.legs):
        for j in leg.joints:
            rg.boards.send(i, p.make_heartbeat_frame(j.node_id, p.BoardState.WATCHDOG_TIMEOUT,
                                                     0, p.FaultCode.WATCHDOG_TIMEOUT))
    rg.cycle()


def sent_commands(frames: list[list[p.DecodedFrame]]) -> list[p.Command]:
    return [f.command for leg in frames for f in leg if isinstance(f, p.CommandFrame)]


def test_a_restart_with_latched_boards_stays_disarmed_even_with_auto_arm() -> None:
    for rg in rig(auto_arm=True):
        latched_after_a_crash(rg)
        for _ in range(50):
            frames = rg.cycle()
            assert state(rg) is DaemonState.DISARMED
            assert not any(t.enable or any(t.tau_nm) for t in torque_frames(frames))
            assert p.Command.ARM not in sent_commands(frames)
        status = rg.daemon.status()
        assert set(status["legs"]["right"]["boards"].values()) == {"WATCHDOG_TIMEOUT"}
        reply = rg.daemon.request("arm")
        assert not reply["ok"]
        assert reply["message"].startswith("board of joint 'r_hip_pitch' reports")
        assert reply["message"].endswith(f"{p.StatusBits.WATCHDOG!r}: clear it first")


def test_clear_while_disarmed_reaches_latched_boards_and_arming_stays_explicit(r: Rig) -> None:
    latched_after_a_crash(r)
    r.boards.drain()
    reply = r.daemon.request("clear")
    assert reply["ok"], reply
    assert p.Command.CLEAR_FAULT in sent_commands(r.boards.drain())
    r.boards.status = p.StatusBits(0)  # the boards obeyed
    for _ in range(20):
        r.cycle()
        assert state(r) is DaemonState.DISARMED  # cleared is not armed
    assert r.daemon.request("arm")["ok"]


def test_auto_arm_does_not_fire_long_after_start_when_latched_boards_are_cleared() -> None:
    for rg in rig(auto_arm=True):
        latched_after_a_crash(rg)
        for _ in range(200):
            rg.cycle()
        assert rg.daemon.request("clear")["ok"]
        rg.boards.status = p.StatusBits(0)  # the boards obeyed
        rg.cycle()
        rg.cycle()
        assert state(rg) is DaemonState.DISARMED


# -- a full disk under the recording -----------------------------------------------------------


@contextlib.contextmanager
def tiny_filesystem(path: Path, size: str) -> Iterator[Path]:
    """A tmpfs of ``size`` at ``path`` (root only), unmounted afterwards."""
    if os.geteuid() != 0:
        pytest.skip("mounting a tiny tmpfs needs root")
    path.mkdir()
    done = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(path)],
                          capture_output=True, text=True, check=False)
    if done.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {done.stderr.strip()}")
    try:
        yield path
    finally:
        subprocess.run(["umount", "-l", str(path)], check=False)


@pytest.mark.slow
def test_a_full_disk_stops_the_recording_with_a_clear_error_and_not_the_loop(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    cfg = load_robot(config_path("ccub.toml"))
    caplog.set_level(logging.ERROR)
    # 160 KiB hold the file's start and a few chunks (a block of 250 cycles is 35-45 KiB on
    # disk) but not the 3 s run (about 460 KiB): the disk fills part way, whatever the speed
    with tiny_filesystem(tmp_path / "full", "160k") as fs:
        path = fs / "run.mcap"
        run = run_in_process(cfg, scenario(), 3.0, telemetry=TelemetryOptions(
            publish=False, record_path=path, flush_s=0.05))
        size = path.stat().st_size
        rec = read_run(path)
    # the loop: every cycle, RUNNING to the end, no fault
    assert run.daemon.cycle == 3000
    assert run.daemon.fault is None and run.daemon.state is DaemonState.DISARMED
    assert [s for _, s, _ in run.daemon.state_changes] == [
        DaemonState.ARMED, DaemonState.RUNNING, DaemonState.DISARMED]
    # the recording: stopped with the reason, reported by the sink and logged
    sink = run.telemetry["sink"]
    assert sink["worker_alive"] is False
    assert "No space left on device" in str(sink["worker_error"])
    # one line naming what stopped, not a traceback (that stays in the worker's own log)
    assert str(sink["worker_error"]).startswith("recording or publishing stopped:")
    assert "\n" not in str(sink["worker_error"]).strip()
    assert "telemetry worker pid" in caplog.text and "No space left on device" in caplog.text
    # what reached the disk is readable: a prefix of the run, the damage named
    assert 0 < size <= 160 * 1024
    assert not rec.complete and rec.lost
    assert 0 < rec.recorder.n < 3000
    assert rec.cycles.tolist() == list(range(rec.recorder.n))
