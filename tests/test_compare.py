"""``tdarc-hil compare``: the three laws on one scenario, side by side."""

from __future__ import annotations

import json
import math

import pytest

from tdarc_hil.cli import main
from tdarc_hil.commands.compare import improvement_pct, table, verdict
from tdarc_hil.scenario import JOINT_NAMES


@pytest.mark.slow
def test_compare_json_on_a_short_run(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["compare", "--scenario", "s1-slow", "--seconds", "1", "--json"]) == 0
    captured = capsys.readouterr()
    doc = json.loads(captured.out)
    assert list(doc) == ["scenario", "controllers"] and doc["scenario"] == "s1-slow"
    assert list(doc["controllers"]) == ["tdc", "artdc", "tdarc"]
    for law in doc["controllers"].values():
        assert list(law) == ["joints"] and list(law["joints"]) == list(JOINT_NAMES)
        for m in law["joints"].values():
            assert list(m) == ["rms_error_deg", "max_abs_error_deg", "rms_tau_nm"]
            assert all(math.isfinite(v) and v > 0 for v in m.values())
    assert "\r" not in captured.err  # no progress line outside a terminal


def _results(tdc: float, artdc: float, tdarc: float) -> dict[str, dict[str, object]]:
    def law(e: float) -> dict[str, object]:
        return {"joints": {n: {"rms_error_deg": e, "max_abs_error_deg": 2 * e, "rms_tau_nm": 1.0}
                           for n in JOINT_NAMES}, "gains_max": {"c": 1e-3}}
    return {"tdc": law(tdc), "artdc": law(artdc), "tdarc": law(tdarc)}


def test_improvements_are_relative_to_the_other_law() -> None:
    assert improvement_pct(0.031, 0.067) == pytest.approx(53.73, abs=0.01)
    assert improvement_pct(0.05, 0.04) == pytest.approx(-25.0)
    text = table(_results(0.067, 0.053, 0.031))
    assert "| r_hip_pitch | RMS error (deg) | 0.0670 | 0.0530 | 0.0310 | +53.7 % | +41.5 % |" \
        in text


def test_the_verdict_says_whether_the_papers_ordering_holds() -> None:
    assert verdict(_results(0.067, 0.053, 0.031)).startswith("TDARC < ARTDC < TDC")
    assert "does not hold" in verdict(_results(0.05, 0.05, 0.05))
    assert "practically identically" in verdict(_results(0.05003, 0.05002, 0.05001))


def test_compare_refuses_an_unknown_scenario(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["compare", "--scenario", "s9", "--seconds", "1"]) == 2
    assert "s1-slow, s1-fast, s2" in capsys.readouterr().err
