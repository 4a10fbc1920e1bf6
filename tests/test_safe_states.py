"""Safe states: DISARMED means zero torque (also right after a clear), and a desired position
beyond a joint's limit is held at the limit rather than let go limp."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from drivers import protocol as p
from tdarc_hil.loop.daemon import CycleSample, DaemonState, FaultReason, OnCycle
from tdarc_hil.loop.timing import SimulatedClock
from tdarc_hil.model.config import FaultTorque
from tdarc_hil.model.scenario import default_joints
from tests.helpers.peers import rig
from tests.helpers.robot import beyond_the_knee_limit, virtual_robot

#: The shipped robot's joints (configs/ccub.toml), the order of every per-joint array.
JOINT_NAMES = default_joints().names


def _torques(frames: list[list[p.DecodedFrame]]) -> list[p.TorqueFrame]:
    return [f for leg in frames for f in leg if isinstance(f, p.TorqueFrame)]


@pytest.mark.parametrize("mode", [FaultTorque.DAMPING, FaultTorque.ZERO], ids=lambda m: m.value)
def test_disarmed_is_zero_and_disabled_after_clear_in_both_fault_modes(mode: FaultTorque) -> None:
    cfg = virtual_robot()
    cfg = dataclasses.replace(cfg, safety=dataclasses.replace(cfg.safety, fault_torque=mode))
    for r in rig(cfg):
        r.run_to_running()
        for _ in range(20):
            r.cycle(q_rad=0.01, dq_rad_s=1.0)  # the joints move: damping has work to do
        r.daemon.raise_fault(FaultReason.BUS_ERROR, "scripted")
        in_fault = [t for _ in range(20) for t in _torques(r.cycle(dq_rad_s=1.0))]
        if mode is FaultTorque.DAMPING:  # the fault mode itself is in force...
            assert all(t.enable for t in in_fault)
            assert all(x < -0.1 for t in in_fault for x in t.tau_nm)
        else:
            assert all(not t.enable and t.tau_nm == (0.0, 0.0, 0.0) for t in in_fault)
        assert r.daemon.request("clear")["ok"]
        assert r.daemon.state is DaemonState.DISARMED
        after = [t for _ in range(50) for t in _torques(r.cycle(dq_rad_s=1.0))]
        assert len(after) == 100
        # ...and once cleared, every frame is zero and disabled, whatever the joints do
        assert all(not t.enable and t.tau_nm == (0.0, 0.0, 0.0) for t in after), after[:2]


def test_disarm_while_running_sends_zero_from_the_next_frame() -> None:
    for r in rig():
        r.run_to_running()
        for _ in range(10):
            r.cycle(q_rad=0.05, dq_rad_s=0.5)
        assert r.daemon.request("disarm")["ok"]
        after = [t for _ in range(10) for t in _torques(r.cycle(q_rad=0.05, dq_rad_s=0.5))]
        assert all(not t.enable and t.tau_nm == (0.0, 0.0, 0.0) for t in after)


def test_a_desired_position_beyond_the_limit_is_held_at_the_limit() -> None:
    samples: list[tuple[float, float, float]] = []
    knee = JOINT_NAMES.index("r_knee")

    def sink(s: CycleSample) -> None:
        if s.state is DaemonState.RUNNING:
            samples.append((float(s.q_d[knee]), float(s.dq_d[knee]), float(s.tau[knee])))

    cfg = virtual_robot()
    q_max = cfg.legs[0].joints[1].q_max_rad
    for r in rig(cfg, SimulatedClock(), sinks=[OnCycle(sink)]):
        r.daemon.scenario = beyond_the_knee_limit()
        r.run_to_running()
        for _ in range(200):  # the knee sits exactly at its limit, as a held joint would
            r.cycle(q_rad=q_max * 0.5)
        assert r.daemon.envelope_holds > 50
        assert r.daemon.status()["envelope_holds"] == r.daemon.envelope_holds
    held = [s for s in samples if s[0] == q_max]
    assert len(held) > 50
    assert max(s[0] for s in samples) == q_max  # never commanded beyond the limit
    assert all(s[1] == 0.0 for s in held)  # held at rest there
    assert np.isfinite([s[2] for s in samples]).all()
