"""The adaptive laws' units and safeguards as the commands see them."""

from __future__ import annotations

import math

import pytest

from tdarc_hil.cli.common import load_robot_and_scenario
from tdarc_hil.cli.main import build_parser
from tdarc_hil.model.params import AdaptiveUnits, ControllerKind


@pytest.mark.parametrize("command", ["demo", "run", "compare"])
def test_adaptive_units_and_literal_flags_reach_the_control_law(command: str) -> None:
    parser = build_parser()
    cfg, _ = load_robot_and_scenario(parser.parse_args([command, "--adaptive-units", "deg"]))
    params = cfg.controller.params(ControllerKind.TDARC, 3)
    assert cfg.controller.adaptive_units is AdaptiveUnits.DEG
    assert params.error_scale == pytest.approx(180.0 / math.pi)
    lit, _ = load_robot_and_scenario(parser.parse_args([command, "--literal"]))
    p = lit.controller.params(ControllerKind.ARTDC, 3)
    assert (p.error_scale, p.deadzone) == (1.0, 0.0)
    assert p.leakage.tolist() == [0.0, 0.0] and p.beta_max.tolist() == [math.inf, math.inf]


def test_an_unknown_unit_is_refused_by_the_parser(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as info:
        build_parser().parse_args(["demo", "--adaptive-units", "grad"])
    assert info.value.code == 2
    assert "--adaptive-units: invalid choice: 'grad'" in capsys.readouterr().err


@pytest.mark.parametrize("command", ["demo", "run", "compare"])
def test_seconds_beyond_the_scenario_repeat_it(command: str) -> None:
    parser = build_parser()
    _, scen = load_robot_and_scenario(parser.parse_args([command, "--scenario", "s2",
                                                         "--seconds", "200"]))
    assert scen.duration_s == 240.0 and len(scen.phases) == 15
    assert scen.phase_at(185.0).name == "ground"  # phase 2 of the third repetition
    _, same = load_robot_and_scenario(parser.parse_args([command, "--scenario", "s2"]))
    assert same.duration_s == 80.0 and len(same.phases) == 5
