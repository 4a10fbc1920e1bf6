"""Scenario files: phases, desired trajectories, smooth start, faults and strict loading."""

from __future__ import annotations

import dataclasses
import json
import math
import struct
import tomllib
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from tdarc_hil.base.errors import ConfigError
from tdarc_hil.model import trajectory
from tdarc_hil.model.scenario import (
    Injection,
    InjectionKind,
    Mode,
    Scenario,
    SmoothStart,
    default_joints,
)
from tests.helpers.builds import needs_build

#: The shipped robot's joints (configs/ccub.toml), the order of every per-joint array.
JOINT_NAMES = default_joints().names

ROOT = Path(__file__).resolve().parents[1]
SCENARIOS = ROOT / "configs" / "scenarios"
CONFIG = tomllib.loads((ROOT / "configs" / "ccub.toml").read_text())
JOINTS = [j for leg in CONFIG["legs"] for j in leg["joints"]]
Q_MIN = np.array([j["q_min_rad"] for j in JOINTS])
Q_MAX = np.array([j["q_max_rad"] for j in JOINTS])

BASE = """\
[scenario]
name = "test"
duration_s = 10.0

[trajectory]
period_s = 2.0
home_rad = [0.2, -0.4, 0.2]
amplitude_rad = [0.3, -0.6, 0.3]

[[phases]]
name = "hung"
t0_s = 0.0
mode = "hung"
"""


def _write(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "scn.toml"
    path.write_text(text)
    return path


def _load(name: str) -> Scenario:
    return Scenario.load(SCENARIOS / f"{name}.toml", q_min_rad=Q_MIN, q_max_rad=Q_MAX)


# -- the shipped scenarios --------------------------------------------------------------


def test_joint_order_is_that_of_ccub_toml() -> None:
    assert tuple(j["name"] for j in JOINTS) == JOINT_NAMES


@pytest.mark.parametrize("name", ["s1-slow", "s1-fast", "s2"])
def test_shipped_scenarios_load_within_the_joint_limits(name: str) -> None:
    s = _load(name)
    assert s.name == name
    q, _, _ = s.sample(np.linspace(0.0, s.duration_s, 20001))
    assert np.all(q >= Q_MIN) and np.all(q <= Q_MAX)
    assert np.ptp(q[:, 1]) > np.radians(20)  # tens of degrees at the knee


def test_s1_is_hung_throughout_at_two_speeds() -> None:
    slow, fast = _load("s1-slow"), _load("s1-fast")
    for s in (slow, fast):
        assert [(p.mode, p.payload) for p in s.phases] == [(Mode.HUNG, False)]
        assert s.phase_at(s.duration_s - 0.001).mode is Mode.HUNG
    assert slow.period_s == 2.0 * fast.period_s == 4.0
    # the same squat, twice as fast
    assert slow.home_q_rad == pytest.approx(fast.home_q_rad)
    assert slow.amplitude_rad == pytest.approx(fast.amplitude_rad)


def test_s2_has_the_five_phases_of_the_paper() -> None:
    s = _load("s2")
    rows = [(p.name, p.t0_s, p.t1_s, p.mode, p.payload) for p in s.phases]
    assert rows == [
        ("hung", 0.0, 20.0, Mode.HUNG, False),
        ("ground", 20.0, 36.0, Mode.GROUND, False),
        ("payload", 36.0, 50.0, Mode.GROUND, True),
        ("payload-removed", 50.0, 67.0, Mode.GROUND, False),
        ("lifted", 67.0, 80.0, Mode.HUNG, False),
    ]
    assert s.duration_s == 80.0
    assert s.period_s == _load("s1-slow").period_s  # S2 follows the slower trajectory
    assert s.phase_at(19.999).name == "hung"
    assert s.phase_at(20.0).name == "ground"
    assert s.phase_at(49.999).payload and not s.phase_at(50.0).payload
    assert s.phase_at(-1.0).name == "hung"
    assert s.phase_at(1e6).name == "lifted"


def test_squat_is_plus_a_minus_two_a_plus_a_for_both_legs() -> None:
    s = _load("s1-slow")
    a = s.amplitude_rad
    assert a[1] == pytest.approx(-2 * a[0]) and a[2] == pytest.approx(a[0])
    assert a[:3] == pytest.approx(a[3:]) and s.home_q_rad[:3] == pytest.approx(s.home_q_rad[3:])


# -- the trajectory ---------------------------------------------------------------------


@pytest.mark.parametrize("name", ["s1-slow", "s1-fast"])
def test_derivatives_agree_with_finite_differences(name: str) -> None:
    s = _load(name)
    h = 1e-5
    for t in np.linspace(0.0, 3.0 * s.period_s, 37):  # through the ramp and beyond
        q, dq, ddq = s.desired(t)
        qp, dqp, _ = s.desired(t + h)
        qm, dqm, _ = s.desired(t - h)
        if t > h:  # central differences (the hold before 0 is not smooth to O(h^2))
            assert dq == pytest.approx((qp - qm) / (2 * h), abs=1e-7)
            assert ddq == pytest.approx((dqp - dqm) / (2 * h), abs=1e-6)
        assert q == pytest.approx(s.home_q_rad + (q - s.home_q_rad))


def test_trajectory_starts_at_home_at_rest() -> None:
    s = _load("s1-fast")
    q, dq, ddq = s.desired(0.0)
    assert q == pytest.approx(s.home_q_rad, abs=0.0)
    assert np.all(dq == 0.0) and np.all(ddq == 0.0)
    # just after 0 the acceleration grows smoothly (C2 start, jerk also starts at 0)
    _, _, ddq_1ms = s.desired(0.001)
    _, _, ddq_peak = s.sample(np.linspace(0, s.duration_s, 3001))
    assert np.abs(ddq_1ms).max() < 1e-4 * np.abs(ddq_peak).max()
    # before 0 the trajectory holds home
    q_neg, dq_neg, _ = s.desired(-1.0)
    assert q_neg == pytest.approx(s.home_q_rad) and np.all(dq_neg == 0.0)


def test_trajectory_is_periodic_after_the_ramp() -> None:
    s = _load("s1-slow")
    t = np.linspace(s.ramp_s, s.ramp_s + s.period_s, 50)
    for a, b in zip(s.sample(t), s.sample(t + s.period_s), strict=True):
        assert a == pytest.approx(b, abs=1e-12)
    q, _, _ = s.sample(t)
    assert q.min(axis=0) == pytest.approx(s.home_q_rad + np.minimum(s.amplitude_rad, 0), abs=1e-3)
    assert q.max(axis=0) == pytest.approx(s.home_q_rad + np.maximum(s.amplitude_rad, 0), abs=1e-3)


def test_sample_agrees_with_desired_and_out_is_reused() -> None:
    s = _load("s2")
    t = np.array([-0.5, 0.0, 0.3, 2.7, 4.0, 11.1])
    qs, dqs, ddqs = s.sample(t)
    out = (np.empty(6), np.empty(6), np.empty(6))
    for i, ti in enumerate(t):
        got = s.desired(float(ti), out)
        assert all(g is o for g, o in zip(got, out, strict=True))
        assert got[0] == pytest.approx(qs[i]) and got[1] == pytest.approx(dqs[i])
        assert got[2] == pytest.approx(ddqs[i])


# -- arming from the measured pose ------------------------------------------------------


def test_smooth_start_begins_at_the_measured_pose_at_rest_and_joins_the_trajectory() -> None:
    s = _load("s1-fast")
    q_meas = np.array([0.05, -0.1, 0.0, 0.3, -0.7, 0.35])
    t_arm = 3.3  # armed mid-trajectory: the trajectory is moving there
    blend = s.smooth_start(q_meas, t_arm, blend_s=1.5)
    q, dq, ddq = blend.desired(t_arm)
    assert q == pytest.approx(q_meas, abs=1e-15)
    assert np.all(dq == 0.0) and np.all(ddq == 0.0)
    assert np.abs(s.desired(t_arm)[1]).max() > 0.1  # a plain switch would step the velocity
    q_before, _, _ = blend.desired(t_arm - 1.0)
    assert q_before == pytest.approx(q_meas)
    # at and after the end of the blend: exactly the trajectory, q/dq/ddq continuous
    for t in (t_arm + 1.5 - 1e-9, t_arm + 1.5, t_arm + 4.0):
        got = [a.copy() for a in blend.desired(t)]
        want = s.desired(t)
        for g, w in zip(got, want, strict=True):
            assert g == pytest.approx(w, abs=1e-5)


def test_smooth_start_derivatives_agree_with_finite_differences() -> None:
    s = _load("s1-slow")
    q_meas = np.array([0.0, 0.0, 0.0, 0.5, -1.0, 0.5])
    h = 1e-5
    for t in np.linspace(0.01, 2.5, 23):
        _, dq, ddq = s.desired_from(t, q_meas, 0.0, 2.0)
        qp, dqp, _ = s.desired_from(t + h, q_meas, 0.0, 2.0)
        qm, dqm, _ = s.desired_from(t - h, q_meas, 0.0, 2.0)
        assert dq == pytest.approx((qp - qm) / (2 * h), abs=1e-7)
        assert ddq == pytest.approx((dqp - dqm) / (2 * h), abs=1e-6)


@pytest.mark.parametrize("name", ["s1-slow", "s1-fast", "s2"])
def test_the_daemons_float_trajectory_is_bit_for_bit_the_arrays(name: str) -> None:
    """``desired_floats`` (the 1 kHz path) gives exactly ``desired``'s values, through the
    blend, after it and where a limit holds a joint, and counts the holds alike."""
    s = _load(name)
    rng = np.random.default_rng(7)
    q_meas = s.home_q_rad + rng.uniform(-0.2, 0.2, 6)
    lo = s.home_q_rad - 0.05  # tight limits: the trajectory crosses them often
    hi = s.home_q_rad + np.abs(s.amplitude_rad) * 0.5
    arrays = s.smooth_start(q_meas, 0.7, q_min_rad=lo, q_max_rad=hi)
    floats = s.smooth_start(q_meas, 0.7, q_min_rad=lo, q_max_rad=hi)
    times = np.concatenate([[-1.0, 0.0, 0.7], rng.uniform(0.0, 12.0, 400)])
    for t in times.tolist():
        want = arrays.desired(t)
        got = floats.desired_floats(t)
        for g, w in zip(got, want, strict=True):
            assert np.array(g).tobytes() == w.tobytes(), t  # the same bits, -0.0 too
    assert floats.holds == arrays.holds > 0


def test_smooth_start_defaults_to_the_files_blend_time() -> None:
    s = _load("s2")
    blend = SmoothStart(s, np.zeros(6), 0.0)
    assert blend.blend_s == s.start_blend_s == 2.0
    with pytest.raises(ValueError, match="q_start_rad must be 6 finite angles"):
        SmoothStart(s, np.zeros(3), 0.0)
    with pytest.raises(ValueError, match="blend_s must be >= 0 s"):
        SmoothStart(s, np.zeros(6), 0.0, blend_s=-1.0)


# -- faults -----------------------------------------------------------------------------


FAULTS = """
[[faults]]
kind = "drop_state"
target = "r_knee"
t_start_s = 2.0
t_end_s = 3.0
fraction = 0.25

[[faults]]
kind = "delay_reply"
target = "left"
t_start_s = 4.0
delay_s = 0.0005

[[faults]]
kind = "fault_frame"
target = "l_ankle_pitch"
t_start_s = 5.0
t_end_s = 5.5
code = 3

[[faults]]
kind = "stop_answering"
t_start_s = 8.0
"""


def test_faults_parse_into_frozen_records(tmp_path: Path) -> None:
    s = Scenario.load(_write(tmp_path, BASE + FAULTS))
    assert s.injections == (
        Injection(InjectionKind.DROP_STATE, 2.0, 3.0, "r_knee", (1,), fraction=0.25),
        Injection(InjectionKind.DELAY_REPLY, 4.0, 10.0, "left", (3, 4, 5), delay_s=0.0005),
        Injection(InjectionKind.FAULT_FRAME, 5.0, 5.5, "l_ankle_pitch", (5,), code=3),
        Injection(InjectionKind.STOP_ANSWERING, 8.0, 10.0, "all", (0, 1, 2, 3, 4, 5)),
    )
    assert [f.kind for f in s.injections_at(5.2)] == [InjectionKind.DELAY_REPLY,
                                                      InjectionKind.FAULT_FRAME]
    assert s.injections[0].active(2.0) and not s.injections[0].active(3.0)
    with pytest.raises(dataclasses.FrozenInstanceError):
        s.injections[0].fraction = 0.5  # type: ignore[misc]


@pytest.mark.parametrize(
    "kind",
    ["corrupt", "duplicate", "reorder"],
)
def test_fraction_kinds(kind: str, tmp_path: Path) -> None:
    text = f'[[faults]]\nkind = "{kind}"\nt_start_s = 1.0\nfraction = 1.0\n'
    (fault,) = Scenario.load(_write(tmp_path, BASE + text)).injections
    assert (
        fault.kind is InjectionKind(kind) and fault.fraction == 1.0
        and fault.joints == tuple(range(6))
    )


def test_silence_board_takes_one_joint(tmp_path: Path) -> None:
    text = '[[faults]]\nkind = "silence_board"\ntarget = "r_hip_pitch"\nt_start_s = 1.0\n'
    (fault,) = Scenario.load(_write(tmp_path, BASE + text)).injections
    assert fault.joints == (0,)
    assert (fault.fraction, fault.delay_s, fault.code) == (None, None, None)


# -- strict loading ---------------------------------------------------------------------


@pytest.mark.parametrize(
    ("old", "new", "message"),
    [
        (
            "period_s = 2.0",
            "perid_s = 2.0",
            "trajectory.perid_s = 2.0: unknown key; did you mean period_s?",
        ),
        (
            "period_s = 2.0",
            "period_s = -1.0",
            "trajectory.period_s = -1.0: out of range [0.1, 600] s",
        ),
        ("period_s = 2.0", 'period_s = "2"', 'trajectory.period_s = "2": must be a number'),
        ("period_s = 2.0", "period_s = true", "trajectory.period_s = true: must be a number"),
        ("period_s = 2.0\n", "", "trajectory.period_s: missing; the squat period in seconds"),
        (
            "home_rad = [0.2, -0.4, 0.2]",
            "home_rad = [0.2, -0.4]",
            "trajectory.home_rad = [0.2, -0.4]: must be a list of 3 (hip, knee, ankle) or 6"
            " (one per joint) numbers",
        ),
        (
            "home_rad = [0.2, -0.4, 0.2]",
            "home_rad = [0.2, -4.0, 0.2]",
            "trajectory.home_rad[1] = -4.0: out of range [-3.14159, 3.14159] rad",
        ),
        (
            'mode = "hung"',
            'mode = "flying"',
            'phases[0].mode = "flying": must be one of hung, ground',
        ),
        ("t0_s = 0.0", "t0_s = 1.0", "phases[0].t0_s = 1.0: the first phase must start at 0"),
        ('name = "test"', "name = 3", "scenario.name = 3: must be a string"),
        (
            "duration_s = 10.0",
            "duration_s = 0",
            "scenario.duration_s = 0: out of range (0, 86400] s",
        ),
        (
            'mode = "hung"',
            'mode = "hung"\npayload = 1',
            "phases[0].payload = 1: must be true or false",
        ),
        (
            "[scenario]",
            "[extra]\nx = 1\n[scenario]",
            "extra = {...}: unknown key; known: faults, phases, scenario, trajectory",
        ),
    ],
    ids=[
        "unknown-key",
        "out-of-range",
        "string-for-number",
        "bool-for-number",
        "missing-key",
        "wrong-length",
        "angle-too-large",
        "unknown-mode",
        "first-phase-late",
        "wrong-type",
        "zero-duration",
        "int-for-bool",
        "unknown-table",
    ],
)
def test_bad_values_name_file_key_and_value(
    old: str, new: str, message: str, tmp_path: Path
) -> None:
    assert old in BASE
    path = _write(tmp_path, BASE.replace(old, new, 1))
    with pytest.raises(ConfigError) as info:
        Scenario.load(path)
    assert str(info.value) == f"{path}: {message}"


PHASE2 = '\n[[phases]]\nname = "{name}"\nt0_s = {t0}\nmode = "ground"\n'


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        (
            PHASE2.format(name="g", t0="0.0"),
            "phases[1].t0_s = 0.0: must be later than the previous phase's start 0 s",
        ),
        (PHASE2.format(name="hung", t0="5.0"), 'phases[1].name = "hung": duplicate phase name'),
        (PHASE2.format(name="g", t0="10.0"), "phases[1].t0_s = 10.0: out of range [0, 10) s"),
        (
            '[[faults]]\nkind = "drop_state"\nt_start_s = 1.0\nfraction = 1.5\n',
            "faults[0].fraction = 1.5: out of range (0, 1]",
        ),
        (
            '[[faults]]\nkind = "drop_state"\nt_start_s = 1.0\n',
            "faults[0].fraction: missing; for drop_state",
        ),
        (
            '[[faults]]\nkind = "stop_answering"\nt_start_s = 1.0\nfraction = 0.5\n',
            "faults[0].fraction = 0.5: not a parameter of stop_answering (it takes: none)",
        ),
        (
            '[[faults]]\nkind = "silence_board"\nt_start_s = 1.0\n',
            "faults[0].target: missing; silence_board needs the joint of one board",
        ),
        (
            '[[faults]]\nkind = "silence_board"\ntarget = "right"\nt_start_s = 1.0\n',
            'faults[0].target = "right": must be one of ' + ", ".join(JOINT_NAMES),
        ),
        (
            '[[faults]]\nkind = "corrupt"\ntarget = "r_elbow"\nt_start_s = 1.0\nfraction = 0.1\n',
            'faults[0].target = "r_elbow": must be one of all, right, left, '
            + ", ".join(JOINT_NAMES),
        ),
        (
            '[[faults]]\nkind = "fault_frame"\ntarget = "r_knee"\nt_start_s = 1.0\ncode = 256\n',
            "faults[0].code = 256: out of range [1, 255]",
        ),
        (
            '[[faults]]\nkind = "delay_reply"\nt_start_s = 3.0\nt_end_s = 2.0\ndelay_s = 0.001\n',
            "faults[0].t_end_s = 2.0: out of range (3, 10] s",
        ),
        (
            '[[faults]]\nkind = "jam"\nt_start_s = 1.0\n',
            'faults[0].kind = "jam": must be one of drop_state, delay_reply, corrupt, duplicate,'
            " reorder, silence_board, stop_answering, fault_frame",
        ),
        (
            '[[faults]]\nkind = "reorder"\nt_start_s = 1.0\nfraction = 0.1\nseed = 4\n',
            "faults[0].seed = 4: unknown key; known: fraction, kind, t_end_s, t_start_s, target",
        ),
    ],
    ids=[
        "phase-not-later",
        "duplicate-phase",
        "phase-after-end",
        "fraction-too-large",
        "missing-parameter",
        "parameter-of-another-kind",
        "silence-needs-joint",
        "silence-not-a-leg",
        "unknown-target",
        "code-too-large",
        "ends-before-start",
        "unknown-kind",
        "unknown-fault-key",
    ],
)
def test_bad_phases_and_faults(extra: str, message: str, tmp_path: Path) -> None:
    path = _write(tmp_path, BASE + extra)
    with pytest.raises(ConfigError) as info:
        Scenario.load(path)
    assert str(info.value) == f"{path}: {message}"


def test_trajectory_outside_the_joint_limits_is_refused(tmp_path: Path) -> None:
    path = _write(tmp_path, BASE.replace("[0.3, -0.6, 0.3]", "[0.3, -0.6, 0.6]"))
    with pytest.raises(ConfigError) as info:
        Scenario.load(path, q_min_rad=Q_MIN, q_max_rad=Q_MAX)
    assert str(info.value) == (
        f"{path}: trajectory.amplitude_rad = [0.3, -0.6, 0.6]: joint r_ankle_pitch reaches"
        " 0.800 rad, outside its limits [-0.7, 0.7] rad"
    )
    Scenario.load(path)  # without limits it is a valid file


def test_a_missing_table_is_named(tmp_path: Path) -> None:
    path = _write(tmp_path, BASE.split("[[phases]]", maxsplit=1)[0])
    with pytest.raises(ConfigError) as info:
        Scenario.load(path)
    assert (
        str(info.value) == f"{path}: phases: missing; the file needs at least one [[phases]] entry"
    )


def test_unreadable_and_invalid_files(tmp_path: Path) -> None:
    missing = tmp_path / "nope.toml"
    with pytest.raises(ConfigError, match=r"nope\.toml: no such scenario file"):
        Scenario.load(missing)
    bad = _write(tmp_path, "[scenario\n")
    with pytest.raises(ConfigError, match=r"scn\.toml: not valid TOML") as info:
        Scenario.load(bad)
    assert isinstance(info.value.__cause__, tomllib.TOMLDecodeError)
    assert isinstance(info.value, ValueError)  # ConfigError is also a ValueError


def test_six_values_give_each_leg_its_own_trajectory(tmp_path: Path) -> None:
    text = BASE.replace("[0.3, -0.6, 0.3]", "[0.3, -0.6, 0.3, 0.1, -0.2, 0.1]")
    s = Scenario.load(_write(tmp_path, text))
    assert s.amplitude_rad == pytest.approx([0.3, -0.6, 0.3, 0.1, -0.2, 0.1])
    assert s.ramp_s == s.period_s == 2.0  # the default ramp is one period
    with pytest.raises(ValueError, match="read-only"):
        s.home_q_rad[0] = 1.0


def test_a_long_run_repeats_the_phases_and_faults_of_the_scenario() -> None:
    from tdarc_hil.base.resources import config_path

    s2 = Scenario.load(config_path("scenarios/s2.toml"))
    assert s2.repeated(80.0) is s2 and s2.repeated(10.0) is s2
    long = s2.repeated(200.0)  # 2.5 repetitions: three are played
    assert long.duration_s == 240.0
    names = [ph.name for ph in long.phases]
    assert names == ["hung", "ground", "payload", "payload-removed", "lifted"] * 3
    assert [ph.t0_s for ph in long.phases[5:10]] == [80.0, 100.0, 116.0, 130.0, 147.0]
    assert long.phase_at(125.0).payload and long.phase_at(125.0).name == "payload"
    assert long.phase_at(239.0).name == "lifted"
    # the trajectory does not restart: it is the same periodic squat at any time
    for t in (85.0, 123.4, 201.0):
        for a, b in zip(long.desired(t), s2.desired(t), strict=True):
            np.testing.assert_array_equal(a, b)
    s1 = Scenario.load(config_path("scenarios/s1-slow.toml"))
    hour = s1.repeated(3600.0)
    assert hour.duration_s == 3600.0 and len(hour.phases) == 1  # one long "hung" phase
    assert hour.phases[0].t1_s == 3600.0
    with pytest.raises(ValueError, match=r"seconds = 0.0 must be finite and > 0"):
        s1.repeated(0.0)


@pytest.mark.parametrize("seconds", [None, 200.0], ids=["as-loaded", "repeated"])
def test_a_recorded_scenario_reads_back_equal(seconds: float | None) -> None:
    from tdarc_hil.base.resources import config_path

    sc = Scenario.load(config_path("scenarios/s2.toml"))
    if seconds is not None:
        sc = sc.repeated(seconds)  # its phases repeat their names: a run's, not a file's
    doc = json.loads(json.dumps(sc.to_document()))  # what a recording's metadata holds
    back = Scenario.from_record(doc, source="run.mcap")
    assert (back.name, back.description, back.duration_s) == (
        sc.name, sc.description, sc.duration_s)
    assert back.phases == sc.phases and back.injections == sc.injections
    np.testing.assert_array_equal(back.home_q_rad, sc.home_q_rad)
    np.testing.assert_array_equal(back.amplitude_rad, sc.amplitude_rad)
    for t in (0.3, 17.2, 79.9):
        for a, b in zip(back.desired(t), sc.desired(t), strict=True):
            np.testing.assert_array_equal(a, b)
    if seconds is None:
        assert Scenario.from_dict(doc).phases == sc.phases  # a file's document as well
    else:
        with pytest.raises(ConfigError, match=r"phases\[5\].name = \"hung\": duplicate"):
            Scenario.from_dict(doc)


def test_a_recorded_scenario_of_the_older_form_is_checked() -> None:
    old: dict[str, Any] = {
           "name": "s", "description": "", "duration_s": 10.0, "home_q_rad": [0.0] * 6,
           "amplitude_rad": [0.1] * 6, "period_s": 2.0, "ramp_s": 2.0, "start_blend_s": 1.0,
           "phases": [{"name": "hung", "t0_s": 0.0, "t1_s": 10.0, "mode": "hung",
                       "payload": False}],
           "faults": [{"kind": "silence_board", "t_start_s": 1.0, "t_end_s": 2.0,
                       "target": "l_knee", "joints": [4], "fraction": None,
                       "delay_s": None, "code": None}]}
    sc = Scenario.from_record(old, source="old.mcap")
    assert sc.injections[0].joints == (4,) and sc.phases[0].t1_s == 10.0
    old["faults"][0]["target"] = "l_kne"
    with pytest.raises(ConfigError) as info:
        Scenario.from_record(old, source="old.mcap")
    assert str(info.value) == (
        'old.mcap: faults[0].target = "l_kne": must be one of r_hip_pitch, r_knee,'
        " r_ankle_pitch, l_hip_pitch, l_knee, l_ankle_pitch; did you mean l_knee?")


# -- the compiled trajectory and its interpreted source ----------------------------------------

#: The interpreted functions, run beside the compiled ones (when those are what the module's
#: names are): the two must give the very same doubles.
TWIN = trajectory.IMPLEMENTATION == "compiled"


def _bits(values: list[float]) -> bytes:
    return struct.pack(f"<{len(values)}d", *values)


@needs_build("tdarc_hil.model.trajectory", trajectory.IMPLEMENTATION, trajectory.WHY)
@settings(max_examples=500, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(data=st.data())
def test_the_compiled_trajectory_is_its_interpreted_source_bit_for_bit(
        data: st.DataObject) -> None:
    """Compiled by scripts/build_compiled.py (CI builds it: there a missing build fails), the
    trajectory's arithmetic must give its source's doubles, for any times and parameters:
    before the start, in the ramp, held at either limit, in the blend and after it."""
    assert TWIN, trajectory.WHY
    angle = st.floats(-3.0, 3.0)
    n = data.draw(st.sampled_from([3, 6]))
    amp = [data.draw(angle) for _ in range(n)]
    home = [data.draw(angle) for _ in range(n)]
    # limits around the trajectory (crossed often), or none (+-inf)
    lo = [data.draw(st.one_of(st.just(-math.inf), st.floats(-3.5, 1.0))) for _ in range(n)]
    hi = [data.draw(st.one_of(st.just(math.inf), st.floats(-1.0, 3.5))) for _ in range(n)]
    q0 = [data.draw(angle) for _ in range(n)]
    omega = 2.0 * math.pi / data.draw(st.floats(0.1, 600.0))
    ramp = data.draw(st.floats(1e-3, 600.0))
    t_start = data.draw(st.floats(-5.0, 50.0))
    blend = data.draw(st.one_of(st.just(0.0), st.floats(1e-3, 60.0)))
    times = [data.draw(st.floats(-10.0, 200.0)) for _ in range(20)]
    times += [t_start, t_start + blend, t_start + 0.5 * blend, 0.0, ramp, -0.0]
    for t in times:
        args = (t, omega, ramp, amp, home, lo, hi, q0, t_start, blend)
        got, want = trajectory.desired(*args), trajectory.interpreted["desired"](*args)
        assert [_bits(x) for x in got[:3]] == [_bits(x) for x in want[:3]], args
        assert got[3] is want[3], args
        assert _bits(list(trajectory.shape(t, omega, ramp))) == _bits(
            list(trajectory.interpreted["shape"](t, omega, ramp)))


def test_the_trajectory_cases_reach_every_branch() -> None:
    """The hold at each limit, the blend and after it, through SmoothStart (the daemon's entry
    point) and its arithmetic: the branches the compiled build is held to above."""
    s = _load("s1-slow")
    home, amp = s.home_q_rad, s.amplitude_rad
    lo, hi = home + np.minimum(amp, 0.0) * 0.5, home + np.maximum(amp, 0.0) * 0.5
    start = s.smooth_start(home + 0.1, 1.0, 2.0, q_min_rad=lo, q_max_rad=hi)
    args = (s._omega, s.ramp_s, amp.tolist(), home.tolist(), lo.tolist(), hi.tolist(),
            (home + 0.1).tolist(), 1.0, 2.0)
    q_in, _, _, held_in = trajectory.desired(1.5, *args)  # in the blend
    assert not held_in and q_in != trajectory.desired(1.5, *args[:-1], 0.0)[0]
    times = np.linspace(3.0, 9.0, 61).tolist()
    after = [trajectory.desired(t, *args) for t in times]
    held = [r for r in after if r[3]]
    assert held and len(held) < len(after)
    for q, dq, ddq, _ in held:  # a held joint sits on its limit, still
        at = [i for i, x in enumerate(q) if x in (lo[i], hi[i])]
        assert at and all(dq[i] == ddq[i] == 0.0 for i in at)
    assert {x for r in held for i, x in enumerate(r[0]) if x == lo[i]}  # the lower limit
    assert {x for r in held for i, x in enumerate(r[0]) if x == hi[i]}  # and the upper
    t_held = times[after.index(held[0])]
    assert start.desired_floats(t_held) == held[0][:3] and start.holds == 1
    if TWIN:  # the compiled build on these very cases
        for t in [1.5, *times]:
            got, want = trajectory.desired(t, *args), trajectory.interpreted["desired"](t, *args)
            assert [_bits(x) for x in got[:3]] == [_bits(x) for x in want[:3]]
            assert got[3] is want[3]
