"""``run --torque-scale X``: every commanded torque times X, shown in status and telemetry."""

from __future__ import annotations

import math

import numpy as np
import pytest

from tdarc_hil.base.errors import ConfigError
from tdarc_hil.base.resources import config_path
from tdarc_hil.cli.main import main
from tdarc_hil.loop.daemon import DaemonState
from tdarc_hil.model.config import RobotConfig, load_robot
from tdarc_hil.model.scenario import Scenario
from tdarc_hil.service.inprocess import run_in_process
from tdarc_hil.telemetry.contract import run_meta


@pytest.fixture(scope="module")
def cfg() -> RobotConfig:
    return load_robot(config_path("ccub.toml"))


@pytest.mark.parametrize("bad", [0.0, -0.1, 1.01, math.nan, math.inf], ids=str)
def test_a_scale_outside_zero_to_one_is_refused(cfg: RobotConfig, bad: float) -> None:
    with pytest.raises(ConfigError, match=r"--torque-scale .* must be in \(0, 1\]"):
        cfg.with_torque_scale(bad)


def test_the_cli_refuses_a_bad_scale_before_opening_anything(
        capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["run", "--interface", "virtual", "--torque-scale", "2",
                 "--no-control-socket", "--seconds", "1"]) == 2
    assert capsys.readouterr().err == (
        "tdarc-hil: error: --torque-scale 2 must be in (0, 1]: it only ever lowers the"
        " commanded torques (0.1 for a first power-up)\n")


def test_scaled_torques_stay_within_the_scaled_limit_and_are_reported(cfg: RobotConfig) -> None:
    sc = Scenario.load(config_path("scenarios/s1-slow.toml"))
    full = run_in_process(cfg, sc, 0.6)
    scaled_cfg = cfg.with_torque_scale(0.1)
    scaled = run_in_process(scaled_cfg, sc, 0.6)
    running = scaled.recorder.view("state") == DaemonState.RUNNING
    tau = np.abs(scaled.recorder.view("tau")[running])
    tau_full = np.abs(full.recorder.view("tau")[full.recorder.view("state")
                                                == DaemonState.RUNNING])
    limits = np.array([j.tau_max_nm for j in cfg.joints])
    assert (tau <= 0.1 * limits + 1e-12).all()
    # the hung robot's gravity torques need far more than a tenth: the scaled command is
    # smaller than the full one, joint by joint
    assert (tau.max(axis=0) < 0.5 * tau_full.max(axis=0)).all()
    assert scaled.daemon.status()["torque_scale"] == 0.1
    assert full.daemon.status()["torque_scale"] == 1.0
    assert run_meta(scaled_cfg, sc, lockstep=True)["torque_scale"] == 0.1
