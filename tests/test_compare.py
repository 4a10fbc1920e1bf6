"""``tdarc-hil compare``: the three laws on one scenario, side by side."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest

from tdarc_hil.cli.commands.compare import improvement_pct, minimum_line, table, verdict
from tdarc_hil.cli.main import main
from tdarc_hil.model.scenario import default_joints

#: The shipped robot's joints (configs/ccub.toml), the order of every per-joint array.
JOINT_NAMES = default_joints().names


@pytest.mark.slow
def test_compare_json_on_a_short_run(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    out = tmp_path / "plots"
    assert main(["compare", "--scenario", "s1-slow", "--seconds", "1", "--json",
                 "--adaptive-units", "deg", "--out", str(out)]) == 0
    captured = capsys.readouterr()
    doc = json.loads(captured.out)
    assert list(doc) == ["scenario", "controllers", "improvements", "runs", "windows", "paper"]
    assert doc["scenario"] == "s1-slow"
    assert list(doc["controllers"]) == ["tdc", "artdc", "tdarc"]
    for law in doc["controllers"].values():
        assert list(law) == ["joints"] and list(law["joints"]) == list(JOINT_NAMES)
        for m in law["joints"].values():
            assert list(m) == ["rms_error_deg", "max_abs_error_deg", "rms_tau_nm"]
            assert all(math.isfinite(v) and v > 0 for v in m.values())
    assert "\r" not in captured.err  # no progress line outside a terminal
    imp = doc["improvements"]
    hip = {k: doc["controllers"][k]["joints"]["r_hip_pitch"]["rms_error_deg"]
           for k in ("tdc", "artdc", "tdarc")}
    assert imp["vs_tdc"]["joints"]["r_hip_pitch"]["rms_error_deg"] == pytest.approx(
        100 * (hip["tdc"] - hip["tdarc"]) / hip["tdc"])
    assert imp["vs_artdc"]["min"]["rms_error_deg"] == min(
        j["rms_error_deg"] for j in imp["vs_artdc"]["joints"].values())
    assert doc["runs"]["tdarc"]["fault"] is None and doc["runs"]["tdarc"]["cycles"] >= 1000
    # the first and the last third apart, with the gain's mean and its time on a bound
    windows = doc["windows"]
    assert windows["tdc"]["right.steady.mean_c"] is None
    assert windows["tdarc"]["right.steady.mean_c"] >= 0.0
    assert 0.0 <= windows["tdarc"]["right.steady.upper_share"] <= 1.0
    assert windows["tdarc"]["r_knee.transient.rms_error_deg"] > 0.0
    # the paper's Table I beside ours, with its own improvements (53.7 % at the hip)
    paper = doc["paper"]
    assert paper["controllers"]["tdarc"]["joints"]["r_knee"]["rms_error_deg"] == 0.023
    assert paper["improvements"]["vs_tdc"]["min"]["rms_error_deg"] == pytest.approx(53.73,
                                                                                    abs=0.01)
    for png in ("compare_tracking_error.png", "compare_torque.png", "compare_gains.png"):
        assert (out / png).read_bytes()[:4] == b"\x89PNG"


def test_compare_has_no_controller_option(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit):
        main(["compare", "--controller", "tdc"])
    assert "unrecognized arguments: --controller" in capsys.readouterr().err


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
    # beside the paper's Table I for its scenarios
    text = table(_results(0.05, 0.04, 0.03), "s1-fast")
    assert ("| r_knee | RMS error (deg) | 0.0500 | 0.0400 | 0.0300 | +40.0 % | +25.0 % |"
            " 0.119 | 0.051 | 0.039 | +67.2 % | +23.5 % |") in text
    line = minimum_line(_results(0.067, 0.053, 0.031), "s1-slow")
    assert "RMS error (deg) vs TDC +53.7 % (paper +53.7 %)" in line
    assert "RMS error (deg) vs ARTDC +41.5 % (paper +34.3 %)" in line


def test_the_verdict_says_whether_the_papers_ordering_holds() -> None:
    assert verdict(_results(0.067, 0.053, 0.031)).startswith("TDARC < ARTDC < TDC")
    assert "does not hold" in verdict(_results(0.05, 0.05, 0.05))
    assert "practically identically" in verdict(_results(0.05003, 0.05002, 0.05001))


def test_compare_refuses_an_unknown_scenario(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["compare", "--scenario", "s9", "--seconds", "1"]) == 2
    assert "s1-slow, s1-fast, s2" in capsys.readouterr().err


@pytest.mark.slow
def test_compare_runs_the_baselines_beside_the_three_laws(
        capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["compare", "--seconds", "2", "--json", "--no-plots", "--jobs", "2",
                 "--baseline", "tdc-robust-fixed:c=1.5", "--baseline", "tdc:bandwidth=36"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert list(doc["baselines"]) == ["tdc-robust-fixed(c=1.5)", "tdc(bandwidth=36)"]
    tdc = doc["controllers"]["tdc"]["joints"]
    for label, base in doc["baselines"].items():
        assert base["fault"] is None and base["cycles"] == 2000
        # a robust term of that size, or a stiffer TDC, tracks better than the paper's TDC
        for name in ("r_hip_pitch", "r_knee", "r_ankle_pitch"):
            assert base["joints"][name]["rms_error_deg"] < tdc[name]["rms_error_deg"], label


@pytest.mark.parametrize(("arg", "message"), [
    ("pid", "'pid': the law must be one of tdc-robust-fixed, tdc"),
    ("tdc-robust-fixed:c=-1", "'tdc-robust-fixed:c=-1': c = -1 is not in [0, 1000]"),
    ("tdc-robust-fixed:gain=1", "tdc-robust-fixed takes c=VALUE, eps=VALUE"),
    ("tdc", "'tdc': tdc as a baseline needs bandwidth=W"),
])
def test_a_bad_baseline_is_refused(arg: str, message: str,
                                   capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as info:
        main(["compare", "--baseline", arg])
    assert info.value.code == 2
    assert message in capsys.readouterr().err
