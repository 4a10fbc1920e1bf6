"""Faults injected on the emulator: every injected event is accounted for on the daemon side.

The daemon and the emulator run in one process over the virtual bus, in lock-step; the daemon
learns from the emulator when it has sent every reply of a period, so that an injected loss is
known at once and the counts are exact.
"""

from __future__ import annotations

from contextlib import AbstractContextManager

import pytest

from sim_joints import testing
from tdarc_hil.loop.daemon import DaemonState, FaultReason
from tdarc_hil.model.scenario import InjectionKind
from tests.helpers.robot import EmulatedRobot, emulated_robot, virtual_robot


def rig(seed: int = 1) -> AbstractContextManager[EmulatedRobot]:
    return emulated_robot(virtual_robot("faults"), seed=seed)


@pytest.mark.slow
@pytest.mark.parametrize("fraction", [0.001, 0.01, 0.1], ids=["0.1%", "1%", "10%"])
def test_dropped_state_frames_are_all_counted_and_isolated_ones_do_not_trip(
    fraction: float,
) -> None:
    with rig() as r:
        r.run_to_running()
        testing.inject(r.emu, InjectionKind.DROP_STATE, fraction=fraction, duration_s=1.5)
        r.run(1500)
        dropped = r.injected(InjectionKind.DROP_STATE)
        assert dropped > 0
        assert r.counter("missed_replies") == dropped
        if fraction < 0.1:
            # isolated losses, far below stale_periods = 3 consecutive ones
            assert r.daemon.state is DaemonState.RUNNING, r.daemon.fault
        held = r.counter("held_cycles")
        assert 0 < held <= dropped  # a leg with a missing reply holds its command that cycle


@pytest.mark.slow
def test_corrupt_duplicate_and_reordered_frames_are_accounted_for() -> None:
    with rig() as r:
        r.run_to_running()
        testing.inject(r.emu, InjectionKind.CORRUPT, fraction=0.01, duration_s=1.0)
        testing.inject(r.emu, InjectionKind.DUPLICATE, fraction=0.02, duration_s=1.0)
        testing.inject(r.emu, InjectionKind.REORDER, fraction=0.05, duration_s=1.0)
        r.run(1200)
        assert r.counter("decode_errors") == r.injected(InjectionKind.CORRUPT) > 0
        assert r.counter("duplicate_frames") == r.injected(InjectionKind.DUPLICATE) > 0
        assert r.injected(InjectionKind.REORDER) > 0
        # a corrupt frame is a lost reply; a reordered or duplicated one is not
        assert r.counter("missed_replies") == r.injected(InjectionKind.CORRUPT)
        assert r.daemon.state is DaemonState.RUNNING, r.daemon.fault


@pytest.mark.slow
def test_delayed_replies_arrive_late_and_are_not_used() -> None:
    with rig() as r:
        r.run_to_running()
        testing.inject(r.emu, InjectionKind.DELAY_REPLY, "r_knee", delay_s=0.001, duration_s=0.002)
        r.run(20)
        delayed = r.injected(InjectionKind.DELAY_REPLY)
        assert delayed >= 1
        assert r.counter("late_frames") == delayed
        assert r.counter("missed_replies") == delayed
        assert r.daemon.state is DaemonState.RUNNING


@pytest.mark.slow
def test_a_silent_board_trips_within_the_stale_periods_naming_its_joint() -> None:
    with rig() as r:
        r.run_to_running()
        testing.inject(r.emu, InjectionKind.SILENCE_BOARD, "l_ankle_pitch")
        start = r.daemon.cycle
        r.run(10)
        f = r.daemon.fault
        assert f is not None and f.reason is FaultReason.STALE_FEEDBACK
        assert f.message.startswith("joint 'l_ankle_pitch' feedback stale")
        assert f.cycle - start <= r.daemon.cfg.safety.stale_periods + 1


@pytest.mark.slow
def test_a_board_fault_frame_trips_naming_its_joint_and_boards_stay_safe() -> None:
    with rig() as r:
        r.run_to_running()
        testing.inject(r.emu, InjectionKind.FAULT_FRAME, "r_hip_pitch", code=0x10)
        r.run(3)
        f = r.daemon.fault
        assert f is not None and f.reason is FaultReason.BOARD_FAULT
        assert "board of joint 'r_hip_pitch' sent EMCY OVER_CURRENT" in f.message
        r.run(5)
        assert r.daemon.state is DaemonState.FAULT  # latched


@pytest.mark.slow
def test_an_emulator_that_stops_answering_trips_stale() -> None:
    with rig() as r:
        r.run_to_running()
        testing.inject(r.emu, InjectionKind.STOP_ANSWERING)
        r.run(6)
        f = r.daemon.fault
        assert f is not None and f.reason is FaultReason.STALE_FEEDBACK
