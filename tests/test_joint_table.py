"""The robot's joint table comes from its config: scenarios, the daemon and the emulator use it."""

from __future__ import annotations

from pathlib import Path

import pytest

from sim_joints.emulator import Emulator
from tdarc_hil.base.errors import ConfigError
from tdarc_hil.base.resources import config_path
from tdarc_hil.loop.daemon import Daemon
from tdarc_hil.loop.timing import SimulatedClock
from tdarc_hil.model.config import BusInterface, RobotConfig, load_robot
from tdarc_hil.model.scenario import Scenario
from tdarc_hil.service.session import open_buses

CCUB = config_path("ccub.toml")
S1 = config_path("scenarios/s1-slow.toml")


def _renamed(tmp_path: Path) -> RobotConfig:
    """The cCub with its right knee called ``r_knee_x`` (a robot of other names)."""
    path = tmp_path / "renamed.toml"
    path.write_text(CCUB.read_text().replace('name = "r_knee"', 'name = "r_knee_x"', 1))
    return load_robot(path).with_interface(BusInterface.VIRTUAL)


def test_the_joint_table_is_the_configs(tmp_path: Path) -> None:
    cfg = load_robot(CCUB)
    table = cfg.joint_table
    assert table.names == tuple(j.name for leg in cfg.legs for j in leg.joints)
    assert dict(table.legs) == {"right": (0, 1, 2), "left": (3, 4, 5)}
    assert _renamed(tmp_path).joint_names[1] == "r_knee_x"


def test_a_scenario_resolves_its_targets_against_the_robot_it_is_for(tmp_path: Path) -> None:
    cfg = _renamed(tmp_path)
    text = (S1.read_text()
            + '\n[[faults]]\nkind = "silence_board"\ntarget = "r_knee_x"\nt_start_s = 1.0\n')
    path = tmp_path / "s.toml"
    path.write_text(text)
    (inj,) = Scenario.load(path, joints=cfg.joint_table).injections
    assert inj.joints == (1,)
    with pytest.raises(ConfigError, match=r'faults\[0\].target = "r_knee_x": must be one of'
                                          r" r_hip_pitch, r_knee, "):
        Scenario.load(path)  # the shipped robot has no such joint


def test_the_daemon_refuses_a_scenario_read_for_other_joints(tmp_path: Path) -> None:
    cfg = _renamed(tmp_path).with_channels(["jt0", "jt1"])
    sc = Scenario.load(S1)  # read for the shipped robot's joints
    buses = open_buses(cfg)
    try:
        with pytest.raises(ConfigError) as info:
            Daemon(cfg, sc, buses, SimulatedClock())
    finally:
        for bus in buses:
            bus.close()
    assert str(info.value) == (
        f"scenario 's1-slow' was read for the joints r_hip_pitch, r_knee, r_ankle_pitch,"
        f" l_hip_pitch, l_knee, l_ankle_pitch; {cfg.source} has r_hip_pitch, r_knee_x,"
        " r_ankle_pitch, l_hip_pitch, l_knee, l_ankle_pitch (read it with the robot's joint"
        " table)")


def test_the_emulator_maps_the_config_onto_its_models_joints(tmp_path: Path) -> None:
    cfg = _renamed(tmp_path).with_channels(["jt2", "jt3"])
    buses = open_buses(cfg)
    try:
        with pytest.raises(ConfigError) as info:
            Emulator(cfg, None, buses, lockstep=True)
    finally:
        for bus in buses:
            bus.close()
    assert str(info.value) == (
        f"{cfg.source}: the emulator's model drives the joints r_hip_pitch, r_knee,"
        " r_ankle_pitch, l_hip_pitch, l_knee, l_ankle_pitch, in that order; the config has"
        " r_hip_pitch, r_knee_x, r_ankle_pitch, l_hip_pitch, l_knee, l_ankle_pitch")
