"""The drive between the boards and the joints: lag, delay, ripple, Stribeck friction."""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from sim_joints import boardcore
from sim_joints.drive import DriveParams, Drives
from sim_joints.physics import CcubPhysics
from tdarc_hil.base.errors import ConfigError
from tdarc_hil.base.resources import config_path
from tdarc_hil.model.config import PLANT_RANGES, DriveConfig, PlantConfig, load_robot
from tests.helpers.builds import needs_build

Q0 = np.array([0.2, -0.4, 0.2, 0.2, -0.4, 0.2])


def _hold_torques(phys: CcubPhysics) -> np.ndarray:
    return phys.gravity_torques(Q0)


def test_an_ideal_drive_reproduces_the_rigid_model_exactly() -> None:
    bare, driven = CcubPhysics(), CcubPhysics()
    driven.set_drives(Drives(DriveParams(), seed=3))
    for phys in (bare, driven):
        phys.reset(Q0)
    for k in range(400):
        tau = 2.0 * np.sin(0.01 * k + np.arange(6))
        bare.step(tau)
        driven.step(tau)
    np.testing.assert_array_equal(bare.q_rad, driven.q_rad)
    np.testing.assert_array_equal(bare.dq_rad_s, driven.dq_rad_s)


def test_the_torque_lag_is_first_order_with_its_time_constant() -> None:
    d = Drives(DriveParams(torque_lag_s=0.002), n=1)
    out = np.zeros(1)
    h = 0.0005
    for _ in range(4):  # 2 ms = one time constant
        d.substep(np.array([1.0]), np.zeros(1), h, out)
    assert out[0] == pytest.approx(1.0 - math.exp(-1.0), rel=1e-12)
    for _ in range(36):  # 20 ms = 10 time constants
        d.substep(np.array([1.0]), np.zeros(1), h, out)
    assert out[0] == pytest.approx(1.0, abs=1e-4)


def test_the_transport_delay_is_whole_periods() -> None:
    d = Drives(DriveParams(transport_delay_periods=2), n=1)
    seen = [float(d.delayed(np.array([float(k + 1)]))[0]) for k in range(5)]
    assert seen == [0.0, 0.0, 1.0, 2.0, 3.0]
    d.reset()
    # real time: two sub-steps per period, so four sub-steps of delay
    seen = [float(d.delayed(np.array([float(k + 1)]), 2)[0]) for k in range(6)]
    assert seen == [0.0, 0.0, 0.0, 0.0, 1.0, 2.0]


def test_the_ripple_is_periodic_in_position_with_its_amplitude() -> None:
    d = Drives(DriveParams(ripple_nm=0.2, ripple_cycles_per_rev=200.0), n=6, seed=1)
    q = np.linspace(0.0, 2 * math.pi / 200.0, 400)
    out = np.zeros(6)
    values = []
    for qk in q:
        d.substep(np.zeros(6), np.full(6, qk), 5e-4, out)
        values.append(out.copy())
    arr = np.array(values)
    assert np.max(np.abs(arr)) == pytest.approx(0.2, rel=1e-3)
    np.testing.assert_allclose(arr[0], arr[-1], atol=1e-9)  # one ripple period
    assert len({round(float(v), 6) for v in arr[0]}) == 6  # a phase per joint from the seed
    same = Drives(DriveParams(ripple_nm=0.2), n=6, seed=1)
    other = Drives(DriveParams(ripple_nm=0.2), n=6, seed=2)
    a, b, c = np.zeros(6), np.zeros(6), np.zeros(6)
    for drv, o in ((d, a), (same, b), (other, c)):
        drv.substep(np.zeros(6), Q0, 5e-4, o)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)


def test_stribeck_friction_holds_a_joint_that_coulomb_friction_lets_go() -> None:
    """2.5 N m above the holding torque: more than the 2 N m Coulomb level, less than the
    3 N m breakaway: only the Stribeck drive keeps the hip at rest."""
    moved = {}
    for stribeck in (0.0, 1.0):
        phys = CcubPhysics()
        phys.set_drives(Drives(DriveParams(stribeck_nm=stribeck)) if stribeck else None)
        phys.reset(Q0)
        tau = _hold_torques(phys)
        tau[0] += 2.5
        for _ in range(500):
            phys.step(tau)
        moved[stribeck] = abs(phys.q_rad[0] - Q0[0])
    assert moved[0.0] > 0.03  # it swings away
    assert moved[1.0] < 0.2 * moved[0.0]  # it creeps (MuJoCo's dry friction is soft)


@pytest.mark.parametrize("coulomb", [2.0, 0.3, 7.5, 1e-3])
def test_moving_joints_skip_the_exponential_and_get_the_same_friction(coulomb: float) -> None:
    """Where every joint moves fast enough that the Stribeck term is lost in the Coulomb
    level's last bit, friction_limits says so (None) instead of computing it: that must be
    the array formula's result to the bit, on both sides of the threshold."""
    d = Drives(DriveParams(stribeck_nm=1.0, stribeck_velocity_rad_s=0.02), n=1)
    levels = [coulomb]
    beyond = d.coulomb_beyond(levels)
    edge = math.sqrt(beyond) * 0.02  # the speed at the threshold
    rng = np.random.default_rng(7)
    speeds = np.concatenate([edge * (1.0 + rng.uniform(-0.2, 0.2, 4000)),
                             rng.uniform(-2.0, 2.0, 4000), [0.0, -0.0, 1e300, -1e300]])
    skipped = 0
    for speed in speeds.tolist():
        v = math.copysign(speed, rng.uniform(-1, 1))
        with np.errstate(over="ignore"):  # (1e300 / 0.02)^2
            want = coulomb + np.exp(-np.square(np.array([v]) / 0.02)) * 1.0
        got = d.friction_limits(levels, [v], beyond)
        skipped += got is None
        assert (levels if got is None else got) == want.tolist(), v
    assert 3000 < skipped < len(speeds)  # both paths taken
    assert d.friction_limits(levels, [math.nan], beyond) != levels  # NaN: computed (NaN)
    assert d.coulomb_beyond([0.0]) == d.coulomb_beyond([2.0, -1.0]) == math.inf


def test_plant_defaults_and_the_ideal_plant() -> None:
    plant = load_robot(config_path("ccub.toml")).plant
    assert plant.encoder_noise_rad > 0.0 and plant.torque_lag_s > 0.0
    ideal = plant.ideal()
    assert ideal == PlantConfig(payload_mass_kg=plant.payload_mass_kg)
    assert dataclasses.replace(plant, payload_mass_kg=5.0).ideal().payload_mass_kg == 5.0


@pytest.mark.parametrize(
    ("field", "value", "message"),
    [("torque_lag_s", -1.0, "plant.torque_lag_s = -1.0: out of range [0, 0.1] s"),
     ("ripple_cycles_per_rev", 0.0,
      "plant.ripple_cycles_per_rev = 0.0: out of range (0, 100000]"),
     ("transport_delay_periods", 101,
      "plant.transport_delay_periods = 101: out of range [0, 100]"),
     ("stribeck_nm", math.nan, "plant.stribeck_nm = nan: must be finite")],
)
def test_bad_drive_parameters_are_named(field: str, value: object, message: str) -> None:
    # the ranges of the robot config's [plant], checked by its reader: one place for both
    with pytest.raises(ConfigError) as info:
        DriveParams(**{field: value})  # type: ignore[arg-type]
    assert str(info.value) == f"DriveParams: {message}"


def test_the_payload_mass_is_a_parameter() -> None:
    phys = CcubPhysics()
    phys.set_payload_mass(5.0)
    phys.set_payload(True)
    assert phys.total_mass_kg == pytest.approx(phys.robot_mass_kg + 5.0)
    phys.reset(np.zeros(6), mode=phys.mode.GROUND)
    for _ in range(300):
        phys.step(phys.static_torques())
    assert phys.ground_force_n() == pytest.approx((phys.robot_mass_kg + 5.0) * 9.81, rel=0.02)


# -- the compiled drive arithmetic and its interpreted source --------------------------------

TWIN = boardcore.IMPLEMENTATION == "compiled"


def _substeps(drive_core: type, params: tuple[float, float, float, float, float, float],
              steps: list[tuple[list[float], list[float], list[float], float]],
              coulomb: list[float], beyond: float) -> list[bytes]:
    """The motor torques and friction limits a build writes into MuJoCo-like arrays."""
    lag_s, ripple, cycles, v, peak, phase0 = params
    core = drive_core(6, lag_s, ripple, cycles, [phase0 + i for i in range(6)], v, peak,
                      np.zeros(6), np.exp)
    ctrl, friction = np.zeros(6), np.full(6, -1.0)
    at_coulomb = False
    out: list[bytes] = []
    for cmd, q, dq, h_s in steps:
        with np.errstate(over="ignore"):
            at_coulomb = core.substep(cmd, h_s, np.array(q), np.array(dq), ctrl, friction,
                                      coulomb, beyond, at_coulomb)
        out += [ctrl.tobytes(), friction.tobytes(), bytes([at_coulomb]),
                np.array(core.lag).tobytes()]
    return out


@needs_build("sim_joints.boardcore", boardcore.IMPLEMENTATION, boardcore.WHY)
@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(data=st.data())
def test_the_compiled_drive_is_its_interpreted_source_bit_for_bit(data: st.DataObject) -> None:
    """Compiled by scripts/build_compiled.py, the drive's sub-steps must write its source's
    doubles: with and without lag, ripple and Stribeck friction, for joints at rest, slow
    (the exponential) and fast (the Coulomb level alone), and a changing sub-step."""
    assert TWIN, boardcore.WHY
    params = (data.draw(st.sampled_from([0.0, 1e-3, 0.02])),
              data.draw(st.sampled_from([0.0, 0.05, 0.3])),
              data.draw(st.floats(1.0, 400.0)), data.draw(st.floats(1e-3, 0.5)),
              data.draw(st.sampled_from([0.0, 0.5, 1.0])), data.draw(st.floats(-7.0, 7.0)))
    six = st.lists(st.floats(-60.0, 60.0), min_size=6, max_size=6)
    speeds = st.lists(st.one_of(st.floats(-0.05, 0.05), st.floats(-30.0, 30.0)),
                      min_size=6, max_size=6)
    steps = data.draw(st.lists(
        st.tuples(six, six, speeds, st.sampled_from([5e-4, 5e-4, 1e-4])), min_size=1,
        max_size=12))
    coulomb = data.draw(st.lists(st.floats(0.1, 3.0), min_size=6, max_size=6))
    beyond = data.draw(st.sampled_from([math.inf, 37.0,
                                        Drives(DriveParams(stribeck_nm=1.0)).coulomb_beyond(
                                            coulomb)]))
    interpreted: Any = boardcore.interpreted["DriveCore"]
    assert interpreted is not boardcore.DriveCore
    assert _substeps(boardcore.DriveCore, params, steps, coulomb, beyond) == _substeps(
        interpreted, params, steps, coulomb, beyond)


def test_the_drive_parameters_are_the_plant_configs_drive_keys_declared_once() -> None:
    drive = [f.name for f in dataclasses.fields(DriveParams)]
    plant = [f.name for f in dataclasses.fields(PlantConfig)]
    # DriveParams adds no field of its own: its fields are DriveConfig's, which the plant has
    assert drive == [f.name for f in dataclasses.fields(DriveConfig)]
    # a new [plant] key is either the drive's (then in DriveConfig) or one of these
    assert sorted(set(plant) - set(drive)) == ["encoder_noise_rad", "payload_mass_kg"]
    # ... and the config reader checks every key, with the same ranges for both
    assert set(PLANT_RANGES) | {"transport_delay_periods"} == set(plant)
    # a plant far from the defaults reaches the drive whole
    plant_cfg = PlantConfig(torque_lag_s=0.003, transport_delay_periods=2, stribeck_nm=0.5,
                            stribeck_velocity_rad_s=0.1, ripple_nm=0.04,
                            ripple_cycles_per_rev=120.0, encoder_noise_rad=1e-4,
                            payload_mass_kg=2.0)
    params = DriveParams.of(plant_cfg)
    assert {n: getattr(params, n) for n in drive} == {n: getattr(plant_cfg, n) for n in drive}
    assert params != DriveParams()
