"""Physics sanity of the cCub MuJoCo model behind the joint emulator (sim_joints.physics)."""

from __future__ import annotations

import ctypes
import time
import tomllib
from pathlib import Path

import mujoco
import numpy as np
import pytest

from sim_joints.physics import HANGER_HUNG_M, CcubPhysics, Mode
from tdarc_hil.base.errors import SimulationDivergedError
from tdarc_hil.model.scenario import default_joints

#: The shipped robot's joints (configs/ccub.toml), the order of every per-joint array.
JOINT_NAMES = default_joints().names

G = 9.81
CONFIG = Path(__file__).resolve().parents[1] / "configs" / "ccub.toml"
HOME = np.array([0.2, -0.4, 0.2, 0.2, -0.4, 0.2])


def _hold(p: CcubPhysics, q_d: np.ndarray, seconds: float) -> None:
    """Track a fixed pose with a stiff PD law for ``seconds``."""
    for _ in range(round(seconds / p.period_s)):
        p.step(400.0 * (q_d - p.q_rad) - 40.0 * p.dq_rad_s)


def _lossless(p: CcubPhysics) -> CcubPhysics:
    p.set_joint_losses(damping_nms=0.0, frictionloss_nm=0.0)
    return p


# -- the model's numbers ----------------------------------------------------------------


def test_total_mass_is_the_papers_18_3_kg() -> None:
    p = CcubPhysics()
    assert p.robot_mass_kg == pytest.approx(18.3, abs=1e-9)
    assert float(p.model.body_subtreemass[0]) == pytest.approx(18.3, abs=1e-9)  # detached
    assert p.payload_mass_kg == pytest.approx(3.3)


def test_sole_to_hip_axis_is_0_676_m_in_the_zero_pose() -> None:
    p = CcubPhysics()
    p.reset(np.zeros(6))
    m, d = p.model, p.data
    for side in ("r", "l"):
        hip_z = d.xanchor[m.joint(f"{side}_hip_pitch").id, 2]
        sole = m.geom(f"{side}_sole").id
        sole_bottom_z = d.geom_xpos[sole, 2] - m.geom_size[sole, 2]
        assert hip_z - sole_bottom_z == pytest.approx(0.676, abs=1e-9)
        assert hip_z == pytest.approx(p.pelvis_height_m)


def test_joint_order_and_limits_agree_with_ccub_toml() -> None:
    config = tomllib.loads(CONFIG.read_text())
    joints = [j for leg in config["legs"] for j in leg["joints"]]
    p = CcubPhysics()
    assert p.joint_names == tuple(j["name"] for j in joints) == JOINT_NAMES
    for j in joints:  # the model's hard stops lie outside the software limits
        lo, hi = p.model.jnt_range[p.model.joint(j["name"]).id]
        assert lo < j["q_min_rad"] < j["q_max_rad"] < hi, j["name"]


@pytest.mark.parametrize(
    ("q", "body", "check"),
    [
        # hip flexion (+) swings the thigh forward: the knee moves to +x (ahead)
        ((0.3, 0, 0), "r_shank", lambda pos, rot: pos[0] > 0.05),
        # knee flexion (-) swings the shank back: the ankle moves to -x (behind)
        ((0, -0.3, 0), "r_foot", lambda pos, rot: pos[0] < -0.05),
        # ankle dorsiflexion (+) lifts the toes: the foot's x axis points up
        ((0, 0, 0.3), "r_foot", lambda pos, rot: rot[2, 0] > 0.2),
        # the squat (+a, -2a, +a) keeps the ankle under the hip and the sole flat
        ((0.4, -0.8, 0.4), "r_foot", lambda pos, rot: abs(pos[0]) < 1e-12 and rot[2, 0] < 1e-12),
    ],
    ids=["hip-flexion-positive", "knee-flexion-negative", "dorsiflexion-positive", "flat-squat"],
)
def test_sign_convention_of_ccub_toml(
    q: tuple[float, float, float], body: str, check: object
) -> None:
    p = CcubPhysics()
    p.reset(np.array([*q, *q]))
    b = p.model.body(body).id
    assert callable(check)
    assert check(p.data.xpos[b], p.data.xmat[b].reshape(3, 3))


# -- equilibrium and energy -------------------------------------------------------------


def test_gravity_torques_at_the_zero_pose_are_those_of_the_foot_com() -> None:
    # only the foot's COM is off the axes (1 cm ahead): every joint holds m_foot g 0.01
    p = CcubPhysics()
    assert p.gravity_torques(np.zeros(6)) == pytest.approx(np.full(6, 0.7 * G * 0.01), rel=1e-3)


@pytest.mark.parametrize(
    "q0",
    [HOME, np.array([0.9, -1.2, 0.4, -0.3, -0.2, -0.5]), np.array([1.5, -0.3, 0.6, 0.5, -1.8, 0])],
    ids=["home", "asymmetric", "hip-raised"],
)
def test_static_torques_hold_the_hung_legs(q0: np.ndarray) -> None:
    p = _lossless(CcubPhysics())
    p.reset(q0)
    tau = p.static_torques()
    for _ in range(1000):
        p.step(tau)
    assert np.abs(p.q_rad - q0).max() < 1e-3
    # without them the legs fall: the check above can fail
    p.reset(q0)
    for _ in range(200):
        p.step(np.zeros(6))
    assert np.abs(p.q_rad - q0).max() > 0.05


def test_energy_of_the_free_floating_robot_is_conserved_to_integrator_error() -> None:
    # no gravity, no constraints (no hanger, limits or contact), no losses: the multi-body
    # dynamics alone conserve energy; semi-implicit Euler errs by O(h), about 0.3 % here
    p = _lossless(CcubPhysics())
    p.reset(np.array([0.5, -0.6, 0.3, -0.4, -0.3, -0.3]))
    p.model.opt.disableflags |= mujoco.mjtDisableBit.mjDSBL_CONSTRAINT
    p.model.opt.gravity[:] = 0.0
    p.data.qvel[1:7] = [3.0, -4.0, 5.0, -2.0, 6.0, 1.0]
    e0 = p.energy_j()
    energies = []
    for k in range(5000):
        p.step(np.zeros(6))
        if k % 50 == 0:
            energies.append(p.energy_j())
    assert np.abs(np.array(energies) - e0).max() < 0.01 * e0


def test_energy_of_the_hung_legs_does_not_grow_with_zero_torque() -> None:
    p = _lossless(CcubPhysics())
    q0 = np.array([0.3, -0.3, 0.1, -0.2, -0.2, -0.1])  # swings stay clear of the stops
    p.reset(np.zeros(6))
    e_rest = p.energy_j()
    p.reset(q0)
    e0 = p.energy_j()
    energies = []
    for k in range(5000):
        p.step(np.zeros(6))
        if k % 10 == 0:
            energies.append(p.energy_j())
    swing = np.array(energies) - e0
    assert swing.max() < 2e-3  # J; the hanger's give only ever takes energy out
    assert swing.min() > -0.5 * (e0 - e_rest)  # and the legs still swing after 5 s


# -- ground, payload, hanger ------------------------------------------------------------


def test_on_the_ground_the_legs_carry_the_body_and_the_payload() -> None:
    p = CcubPhysics()
    p.reset(HOME, mode=Mode.GROUND)
    _hold(p, HOME, 1.0)
    assert p.ground_force_n() == pytest.approx(18.3 * G, rel=0.02)
    p.set_payload(True)
    assert p.total_mass_kg == pytest.approx(21.6)
    _hold(p, HOME, 1.0)
    assert p.ground_force_n() == pytest.approx(21.6 * G, rel=0.02)
    p.set_payload(False)
    _hold(p, HOME, 1.0)
    assert p.ground_force_n() == pytest.approx(18.3 * G, rel=0.02)
    assert p.pelvis_height_m > p.hanger_height_m + 0.1  # the rope is slack


def test_hung_there_is_no_ground_contact() -> None:
    p = CcubPhysics()
    p.reset(HOME)
    _hold(p, HOME, 0.5)
    assert p.ground_force_n() == 0.0
    assert p.pelvis_height_m == pytest.approx(HANGER_HUNG_M, abs=1e-3)


def test_lowering_to_the_ground_and_lifting_off_while_stepping() -> None:
    p = CcubPhysics()
    p.reset(HOME)
    _hold(p, HOME, 0.2)
    weight = 18.3 * G

    p.set_mode(Mode.GROUND)
    lowering = p.crane_moving
    assert p.mode is Mode.GROUND and lowering
    touched_after_s = None
    for k in range(3000):
        p.step(400.0 * (HOME - p.q_rad) - 40.0 * p.dq_rad_s)
        if touched_after_s is None and k % 10 == 0 and p.ground_force_n() > 0.9 * weight:
            touched_after_s = (k + 1) * p.period_s
    assert touched_after_s is not None and touched_after_s < 1.5
    assert not p.crane_moving
    assert p.ground_force_n() == pytest.approx(weight, rel=0.02)

    p.set_mode(Mode.HUNG)
    _hold(p, HOME, 0.5)
    assert p.ground_force_n() == 0.0  # lifted off within half a second
    _hold(p, HOME, 1.0)
    assert not p.crane_moving
    assert p.pelvis_height_m == pytest.approx(HANGER_HUNG_M, abs=1e-3)


def test_squatting_on_the_ground_moves_the_pelvis_down_and_up() -> None:
    p = CcubPhysics()
    p.reset(HOME, mode=Mode.GROUND)
    low = HOME + np.array([0.3, -0.6, 0.3] * 2)
    _hold(p, HOME, 0.3)
    standing = p.pelvis_height_m
    for k in range(1, 1001):  # a smooth 1 s move to the squat bottom
        u = k / 1000
        b = u**3 * (10 - 15 * u + 6 * u * u)
        _hold(p, HOME + b * (low - HOME), p.period_s)
    _hold(p, low, 0.5)
    # the hip axes drop by 2 L (cos 0.2 - cos 0.5) = 0.062 m
    assert standing - p.pelvis_height_m == pytest.approx(
        0.6 * (np.cos(0.2) - np.cos(0.5)), abs=2e-3
    )
    assert p.ground_force_n() == pytest.approx(18.3 * G, rel=0.02)


# -- the stepping API -------------------------------------------------------------------


def test_step_advances_whole_control_periods() -> None:
    p = CcubPhysics()
    assert p.period_s == pytest.approx(0.001)
    p.step(np.zeros(6))
    assert p.time_s == pytest.approx(0.001)
    p.step(np.zeros(6), 0.0025)
    assert p.time_s == pytest.approx(0.0035)
    p.reset(HOME)
    assert p.time_s == 0.0
    assert p.q_rad == pytest.approx(HOME)
    assert p.dq_rad_s == pytest.approx(np.zeros(6))


@pytest.mark.parametrize(
    ("tau", "dt_s", "message"),
    [
        (np.zeros(6), 0.0007, "dt_s = 0.0007 s is not a positive whole number of MuJoCo steps"),
        (np.zeros(6), 0.0, "dt_s = 0.0 s is not a positive whole number of MuJoCo steps"),
        (np.array([0, 0, np.nan, 0, 0, 0]), None, "tau_nm must be 6 finite torques"),
        (np.zeros(5), None, r"tau_nm must be 6 finite torques \(r_hip_pitch, "),
    ],
    ids=["fraction-of-a-step", "zero", "nan-torque", "wrong-shape"],
)
def test_step_rejects_bad_input(tau: np.ndarray, dt_s: float | None, message: str) -> None:
    p = CcubPhysics()
    with pytest.raises(ValueError, match=message):
        p.step(tau, dt_s)
    assert p.time_s == 0.0
    assert np.all(p.data.ctrl == 0.0)


def test_divergence_is_an_error_not_a_silent_reset(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.chdir(tmp_path)  # MuJoCo writes its warning to ./MUJOCO_LOG.TXT
    p = CcubPhysics()
    p.reset(HOME)
    p.model.dof_armature[1:7] = 0.0  # make the legs light and drive them absurdly hard
    p.model.body_mass[1:] *= 1e-9
    p.model.body_inertia[1:] *= 1e-9
    with pytest.raises(SimulationDivergedError, match="unstable accelerations"):
        for _ in range(100):
            p.step(np.full(6, 100.0))


def test_reset_rejects_a_wrong_pose() -> None:
    with pytest.raises(ValueError, match="q0_rad must be 6 finite values"):
        CcubPhysics().reset(np.zeros(3))


def test_physics_is_at_least_5x_faster_than_real_time() -> None:
    # the emulator advances the physics one 1 ms period per SYNC in lock-step: on the ground
    # (8 contacts) each period must cost well under 200 us
    p = CcubPhysics()
    p.reset(HOME, mode=Mode.GROUND)
    tau = p.static_torques()
    n = 2000
    best = np.inf
    for _ in range(3):
        t0 = time.perf_counter()
        for _ in range(n):
            p.step(tau)
        best = min(best, (time.perf_counter() - t0) / n)
    assert p.data.ncon >= 2
    assert best < 200e-6, f"{best * 1e6:.0f} us per 1 ms control step"


def _trajectory(phys: CcubPhysics, steps: int) -> np.ndarray:
    tau = np.array([1.0, -2.0, 0.5, -1.0, 2.0, -0.5])
    out = []
    for _ in range(steps):
        phys.step(tau)
        out.append(np.concatenate([phys.q_rad, phys.dq_rad_s]))
    return np.array(out)


def test_mujocos_profiling_clock_is_native_and_changes_no_number() -> None:
    """MuJoCo reads a clock some 20 times a step for its profiling timers, a system call per
    reading inside User-Mode Linux: the emulator swaps that clock for a native function that
    reads none (a Python one would cost more than the step). The trajectory is the same."""
    mujoco.set_mjcb_time(None)
    phys = CcubPhysics()
    ours = mujoco.get_mjcb_time()
    assert isinstance(ours, ctypes.CFUNCTYPE(ctypes.c_double))  # native: no Python per step
    with_ours = _trajectory(phys, 400)
    reference = CcubPhysics()
    mine = lambda: 0.0  # noqa: E731
    mujoco.set_mjcb_time(None)  # MuJoCo's own clock for these steps
    try:
        with_mujocos = _trajectory(reference, 400)
        mujoco.set_mjcb_time(mine)
        CcubPhysics()
        assert mujoco.get_mjcb_time() is mine  # a clock someone set on purpose is kept
    finally:
        mujoco.set_mjcb_time(ours)
    np.testing.assert_array_equal(with_ours, with_mujocos)
