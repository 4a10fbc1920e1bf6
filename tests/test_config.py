"""Robot config loading: the shipped file, and bad inputs with their exact messages."""

from __future__ import annotations

import dataclasses
import importlib
import json
import math
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

from tdarc_hil.base import compiled
from tdarc_hil.base.errors import ConfigError
from tdarc_hil.base.resources import config_path, resolve_named
from tdarc_hil.model.config import BusInterface, FaultTorque, load_robot
from tdarc_hil.model.params import AdaptiveUnits, ControllerKind
from tests.helpers.configs import variant

CCUB = config_path("ccub.toml")


def test_shipped_ccub_config_has_the_papers_parameters() -> None:
    cfg = load_robot(CCUB)
    assert cfg.name == "ccub" and cfg.period_s == 0.001
    assert [leg.name for leg in cfg.legs] == ["right", "left"]
    assert cfg.channels == ("can0", "can1")
    assert [j.name for j in cfg.legs[0].joints] == ["r_hip_pitch", "r_knee", "r_ankle_pitch"]
    c = cfg.controller
    assert (c.mbar, c.kp, c.kd, c.q_lyap, c.eps, c.alpha) == (0.037, 144.0, 24.0, 1.0, 5e-5, 4.0)
    assert c.gamma == (1.0, 1.0) and c.beta_lower == (0.0, 0.0) and c.beta_init == (0.0, 0.0)
    assert all(leg.controller is ControllerKind.TDARC for leg in cfg.legs)
    assert cfg.safety.fault_torque is FaultTorque.DAMPING
    assert cfg.boards.watchdog_s == 0.020
    params = c.params(ControllerKind.TDARC, 3)
    assert params.kp[0, 0] == 144.0 and params.mbar.tolist() == [0.037] * 3


def test_channel_and_interface_overrides() -> None:
    cfg = load_robot(CCUB).with_channels(["vcan0", "vcan1"]).with_interface(BusInterface.VIRTUAL)
    assert cfg.channels == ("vcan0", "vcan1")
    assert cfg.bus.interface is BusInterface.VIRTUAL
    assert cfg.with_controller(ControllerKind.TDC).legs[1].controller is ControllerKind.TDC
    with pytest.raises(ConfigError, match=r"--channel gives 1 channel\(s\) \(vcan0\) for 2 legs"):
        load_robot(CCUB).with_channels(["vcan0"])
    with pytest.raises(ConfigError, match="--channel names a channel twice: vcan0,vcan0"):
        load_robot(CCUB).with_channels(["vcan0", "vcan0"])


NAME = "must be a name: a letter, then up to 31 letters, digits, _ or -"

BAD_INPUTS = [
    ("unknown-key", "[robot]\n", "[robot]\nspeed = 3\n",
     "robot.speed = 3: unknown key; known: name, period_s"),
    ("unknown-key-typo", "kp = 144.0", "kp = 144.0\nkdd = 3",
     "controller.kdd = 3: unknown key; did you mean kd?"),
    ("wrong-type", 'name = "ccub"', "name = 3", f"robot.name = 3: {NAME}"),
    ("negative-gain", "kp = 144.0", "kp = -144.0",
     "controller.kp = -144.0: out of range (0, 1e+06] 1/s^2"),
    ("bool-is-no-number", "kd = 24.0", "kd = true", "controller.kd = true: must be a number"),
    ("bad-kind", 'kind = "tdarc"', 'kind = "pid"',
     'controller.kind = "pid": must be one of tdc, artdc, tdarc, tdc-robust-fixed'),
    ("kind-typo", 'kind = "tdarc"', 'kind = "tdark"',
     'controller.kind = "tdark": must be one of tdc, artdc, tdarc, tdc-robust-fixed;'
     ' did you mean tdarc?'),
    ("period-range", "period_s = 0.001", "period_s = 1.0",
     "robot.period_s = 1.0: out of range [0.0001, 0.1] s"),
    ("deadline-after-period", "reply_deadline_s = 0.0006", "reply_deadline_s = 0.002",
     "bus.reply_deadline_s = 0.002: must be < robot.period_s = 0.001 s"),
    ("deadline-tiny", "reply_deadline_s = 0.0006", "reply_deadline_s = 1e-12",
     "bus.reply_deadline_s = 1e-12: must be >= 5e-05 s"),
    ("duplicate-node", "node_id = 2", "node_id = 1",
     "legs[0].joints[1].node_id = 1: duplicates joint 'r_hip_pitch' on channel 'can0'"),
    ("node-range", "node_id = 3", "node_id = 200",
     "legs[0].joints[2].node_id = 200: out of range [1, 127]"),
    ("duplicate-channel", 'channel = "can1"', 'channel = "can0"',
     "legs[1].channel = \"can0\": is already the channel of leg 'right'"),
    ("channel-trailing-space", 'channel = "can0"', 'channel = "can0 "',
     'legs[0].channel = "can0 ": not a network interface name (1 to 15 letters, digits, _ . or'
     " -, e.g. can0)"),
    ("limits-inverted", "q_max_rad = 1.9", "q_max_rad = -0.8",
     "legs[0].joints[0].q_max_rad = -0.8: must be > q_min_rad = -0.7"),
    ("gamma-zero", "gamma = [1.0, 1.0]", "gamma = [1.0, 0.0]",
     "controller.gamma[1] = 0.0: out of range (0, 1000]"),
    ("gamma-length", "gamma = [1.0, 1.0]", "gamma = [1.0]",
     "controller.gamma = [1.0]: must be a list of 2 numbers"),
    ("fault-torque", 'fault_torque = "damping"', 'fault_torque = "brake"',
     'safety.fault_torque = "brake": must be one of zero, damping'),
    ("non-finite", "eps = 5e-5", "eps = nan", "controller.eps = nan: must be finite"),
    ("kp-beyond-the-sampling-rate", "kp = 144.0", "kp = 1e300",
     "controller.kp = 1e+300: out of range (0, 1e+06] 1/s^2"),
    ("max-overruns-never-faults", "max_overruns = 20", "max_overruns = 1000000000",
     "safety.max_overruns = 1000000000: out of range [1, 499]"),
    ("velocity-cutoff-above-nyquist", "velocity_cutoff_hz = 200.0", "velocity_cutoff_hz = 600.0",
     "safety.velocity_cutoff_hz = 600.0: out of range [0, 500) Hz"),
    ("position-margin-negative", "position_margin_rad = 0.1", "position_margin_rad = -0.1",
     "safety.position_margin_rad = -0.1: out of range [0, 1] rad"),
    ("velocity-margin-beyond-any-joint", "velocity_margin_rad_s = 5.0",
     "velocity_margin_rad_s = 100.0",
     "safety.velocity_margin_rad_s = 100.0: out of range [0, 20] rad/s"),
    ("jump-margin-beyond-a-turn", "jump_margin_rad = 0.02", "jump_margin_rad = 7.0",
     "safety.jump_margin_rad = 7.0: out of range [0, 1] rad"),
    ("joint-named-twice", 'name = "r_knee"', 'name = "l_knee"',
     "legs[1].joints[1].name = \"l_knee\": is used twice (also in leg 'right')"),
    ("duplicate-leg", 'name = "left"', 'name = "right"',
     'legs[1].name = "right": names a leg twice'),
    ("leg-name-with-slash", 'name = "left"', 'name = "le/ft"', f'legs[1].name = "le/ft": {NAME}'),
    ("robot-name-a-path", 'name = "ccub"', 'name = "../../x"', f'robot.name = "../../x": {NAME}'),
    ("robot-name-newline", 'name = "ccub"', 'name = "cc ub\\n"',
     f'robot.name = "cc ub\\n": {NAME}'),
    ("robot-name-too-long", 'name = "ccub"', 'name = "' + "c" * 120 + '"',
     f'robot.name = "{"c" * 56}...: {NAME}'),
    ("units", 'adaptive_units = "deg"', 'adaptive_units = "grad"',
     'controller.adaptive_units = "grad": must be one of rad, deg; did you mean rad?'),
    ("deadzone-negative", "deadzone = 0.035", "deadzone = -0.1",
     "controller.deadzone = -0.1: out of range [0, 100]"),
    ("leakage-inf", "leakage = [0.1, 0.1]", "leakage = [0.0, inf]",
     "controller.leakage[1] = inf: out of range [0, 1000]"),
    ("beta-max-negative", "beta_max = [2.1, 2.1]", "beta_max = [-1.0, inf]",
     "controller.beta_max[0] = -1.0: must be >= 0 (or inf)"),
]


@pytest.mark.parametrize(("old", "new", "message"), [b[1:] for b in BAD_INPUTS],
                         ids=[b[0] for b in BAD_INPUTS])
def test_bad_inputs_name_file_key_and_value(tmp_path: Path, old: str, new: str,
                                            message: str) -> None:
    path = variant(tmp_path, (old, new))
    with pytest.raises(ConfigError) as info:
        load_robot(path)
    assert str(info.value) == f"{path}: {message}"


def test_a_leg_of_one_joint_is_refused_at_load(tmp_path: Path) -> None:
    text = CCUB.read_text()
    knee = text.rindex("  [[legs.joints]]", 0, text.index('name = "l_knee"'))
    path = tmp_path / "robot.toml"
    path.write_text(text[:knee])  # the left leg keeps its hip only
    with pytest.raises(ConfigError) as info:
        load_robot(path)
    assert str(info.value) == (f"{path}: legs[1].joints = [{{...}}]: has 1 joint(s); a leg's"
                               " torque frame has 3 slots")


def test_missing_and_broken_files(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match=r"nope.toml: no such config file"):
        load_robot(tmp_path / "nope.toml")
    broken = tmp_path / "broken.toml"
    broken.write_text("[robot\n")
    with pytest.raises(ConfigError, match=r"broken.toml: not valid TOML"):
        load_robot(broken)
    missing = variant(tmp_path, ('name = "ccub"\n', ""))
    with pytest.raises(ConfigError, match=r"robot.toml: robot.name: missing$"):
        load_robot(missing)


def test_named_scenarios_resolve_in_the_shipped_folder(tmp_path: Path) -> None:
    f = tmp_path / "mine.toml"
    f.write_text("")
    assert resolve_named(str(f), "paper") == f
    assert resolve_named("fig1", "paper").name == "fig1.toml"
    with pytest.raises(ConfigError, match="paper 'fig9' is neither a file nor a shipped name;"
                                          " shipped: fig1, fig2"):
        resolve_named("fig9", "paper")


def test_the_wheel_ships_the_configs_the_dbc_and_the_model(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Built as a user installs it: the defaults are found outside a checkout."""
    done = subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q",
         "-w", str(tmp_path), str(config_path("ccub.toml").parents[1])],
        capture_output=True, text=True, check=False,
    )
    assert done.returncode == 0, done.stderr
    (wheel,) = tmp_path.glob("tdarc_hil-*.whl")
    names = set(zipfile.ZipFile(wheel).namelist())
    for needed in ("tdarc_hil/_configs/ccub.toml", "tdarc_hil/_configs/scenarios/s2.toml",
                   "tdarc_hil/_configs/paper/fig1.toml", "drivers/joint_board.dbc",
                   "sim_joints/model/ccub_lower_body.xml", "tdarc_hil/py.typed"):
        assert needed in names
    assert any(n.endswith(".dist-info/licenses/LICENSE") for n in names)
    (meta,) = (n for n in names if n.endswith(".dist-info/METADATA"))
    requires = [line.split(":", 1)[1].strip() for line in
                zipfile.ZipFile(wheel).read(meta).decode().splitlines()
                if line.startswith("Requires-Dist:")]
    plain = {r.split("<")[0].split(">")[0] for r in requires if "extra ==" not in r}
    assert plain == {"python-can", "numpy", "eclipse-zenoh", "mcap", "orjson"}  # a control PC
    for extra, dist in (("emulator", "mujoco"), ("plots", "matplotlib"), ("dbc", "cantools")):
        assert any(r.startswith(dist) and f"extra == '{extra}'" in r for r in requires)
    unpacked = tmp_path / "site"
    zipfile.ZipFile(wheel).extractall(unpacked)
    out = subprocess.run(
        [sys.executable, "-c", "import sys; sys.path.insert(0, sys.argv[1]);"
         " import tdarc_hil.base.resources as r; print(r.configs_dir())", str(unpacked)],
        capture_output=True, text=True, check=True, cwd=tmp_path,
    ).stdout.strip()
    assert out == str(unpacked / "tdarc_hil" / "_configs")
    # the compiled modules (the control kernel, ...): compiled in the wheel when this checkout
    # runs a compiled build of exactly each source (scripts/setup.sh made them), else none
    monkeypatch.delenv("TDARC_KERNEL", raising=False)
    shipped = json.loads(subprocess.run(
        [sys.executable, "-c", "import importlib, json, sys; sys.path.insert(0, sys.argv[1]);"
         " from tdarc_hil.base import compiled;"
         " print(json.dumps({m: [importlib.import_module(m).__file__, compiled.status[m]]"
         " for m in compiled.MODULES}))", str(unpacked)],
        capture_output=True, text=True, check=True, cwd=tmp_path,
    ).stdout)
    here = {m: compiled.load(m, str(importlib.import_module(m).__file__))[0] is not None
            for m in compiled.MODULES}
    for module, (path, why) in shipped.items():
        assert path == str(unpacked.joinpath(*module.split(".")).with_suffix(".py"))
        assert why.startswith("compiled" if all(here.values()) else "interpreted"), why
    if all(here.values()):
        assert not wheel.name.endswith("-none-any.whl"), wheel.name  # a platform wheel
    else:
        assert wheel.name.endswith("-py3-none-any.whl"), wheel.name


def test_adaptive_units_and_safeguards_load_and_the_literal_law_is_one_call_away(
    tmp_path: Path,
) -> None:
    changes = (('adaptive_units = "deg"', 'adaptive_units = "deg"'),
               ("deadzone = 0.035", "deadzone = 0.02"),
               ("leakage = [0.1, 0.1]", "leakage = [0.05, 0.1]"),
               ("beta_max = [2.1, 2.1]", "beta_max = [50.0, inf]"))
    path = variant(tmp_path, *changes)
    c = load_robot(path).controller
    assert c.adaptive_units is AdaptiveUnits.DEG
    assert (c.deadzone, c.leakage, c.beta_max) == (0.02, (0.05, 0.1), (50.0, math.inf))
    p = c.params(ControllerKind.TDARC, 3)
    assert p.error_scale == 180.0 / math.pi and p.deadzone == 0.02
    assert p.leakage.tolist() == [0.05, 0.1] and p.beta_max.tolist() == [50.0, math.inf]
    lit = load_robot(path).with_literal_law().controller.params(ControllerKind.TDARC, 3)
    assert lit.error_scale == 1.0 and lit.deadzone == 0.0
    assert lit.leakage.tolist() == [0.0, 0.0] and lit.beta_max.tolist() == [math.inf] * 2
    rad = load_robot(path).with_adaptive_units(AdaptiveUnits.RAD).controller
    assert rad.adaptive_units is AdaptiveUnits.RAD and rad.deadzone == 0.02
    # a bound below the initial gain is refused with both values
    variant(tmp_path, *changes, ("beta_init = [0.0, 0.0]", "beta_init = [60.0, 0.0]"))
    with pytest.raises(ConfigError) as info:
        load_robot(path)
    assert str(info.value) == (f"{path}: controller for leg 'right': beta_max [50.0, inf]"
                               " must be >= beta_init [60.0, 0.0]")


def test_each_legs_control_parameters_are_built_once_with_the_config() -> None:
    from tdarc_hil.loop.daemon import Daemon
    from tdarc_hil.loop.timing import SimulatedClock
    from tdarc_hil.model.scenario import Scenario
    from tdarc_hil.service.session import open_buses

    cfg = load_robot(config_path("ccub.toml")).with_interface(BusInterface.VIRTUAL)
    assert [p.kind for p in cfg.leg_params] == [leg.controller for leg in cfg.legs]
    tdc = cfg.with_controller(ControllerKind.TDC)  # a changed config builds its own
    assert [p.kind for p in tdc.leg_params] == [ControllerKind.TDC] * 2
    cfg = cfg.with_channels(["once0", "once1"])
    buses = open_buses(cfg)
    try:
        sc = Scenario.load(config_path("scenarios/s1-slow.toml"))
        daemon = Daemon(cfg, sc, buses, SimulatedClock())
        assert all(leg.kernel.params is p for leg, p in zip(daemon.legs, cfg.leg_params,
                                                            strict=True))
    finally:
        for bus in buses:
            bus.close()
    # any way of making a config checks them, dataclasses.replace included
    bad = dataclasses.replace(cfg.controller, beta_init=(60.0, 0.0), beta_max=(50.0, 60.0))
    with pytest.raises(ConfigError, match=r"controller for leg 'right': beta_max \[50.0, 60.0\]"):
        dataclasses.replace(cfg, controller=bad)
