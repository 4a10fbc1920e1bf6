"""The fair study (tdarc_hil.studies.tune, ``tdarc-hil tune``): its spec, the equal budget,
the winners under the constraints, the intervals, and a whole small study on the emulator."""

from __future__ import annotations

import json
import math
import textwrap
from pathlib import Path
from typing import Any

import pytest

from tdarc_hil.base.errors import SweepError
from tdarc_hil.base.resources import configs_dir
from tdarc_hil.cli.main import main
from tdarc_hil.studies import sweep, tune

SMALL = """\
[tune]
name = "small"
description = "three laws, very short runs"
scenario = "s1-slow"
budget = 3
train_seeds = [1000]
train_seconds = 1.0
heldout_seeds = [0, 1]
heldout_seconds = 1.0
transient_s = 0.5
steady_s = 0.5
robust_seconds = 0.6

[criterion]
metric = "rms_error_deg"
window = "steady"

[constraints]
max_rms_tau_nm = 40.0
max_rms_dtau_nm = {max_rms_dtau}
max_abs_dtau_nm = 40.0

[[laws]]
name = "tdc"
controller = "tdc"

[[laws]]
name = "fixed"
controller = "tdc-robust-fixed"
[laws.search]
"controller.c_fixed" = {{ loguniform = [0.1, 10.0] }}

[[laws]]
name = "tdarc"
controller = "tdarc"
[laws.search]
"controller.gamma.0" = {{ loguniform = [0.1, 10.0] }}
"controller.c_max" = {{ loguniform = [0.5, 5.0] }}

[[variations]]
name = "noise-0"
params = {{ "plant.encoder_noise_rad" = 0.0 }}
"""


def write(tmp_path: Path, text: str, name: str = "study.toml") -> Path:
    path = tmp_path / name
    path.write_text(textwrap.dedent(text))
    return path


def small(tmp_path: Path, max_rms_dtau: float = 40.0) -> Path:
    return write(tmp_path, SMALL.format(max_rms_dtau=max_rms_dtau))


def test_every_law_with_free_parameters_gets_the_same_budget(tmp_path: Path) -> None:
    spec = tune.load_tune_spec(small(tmp_path))
    counts = {law.name: len(tune.train_spec(spec, law).runs) for law in spec.laws}
    assert counts == {"tdc": 1, "fixed": 3, "tdarc": 3}  # budget 3 x one training seed
    fixed = spec.laws[1]
    draws = tune.candidates(spec, fixed)
    assert draws == tune.candidates(spec, fixed)  # the same candidates on every call
    assert all(0.1 <= float(d["controller.c_fixed"]) <= 10.0 for d in draws)
    assert spec.run_count() == 1 + 3 + 3 + 3 * 2 + 3 * 2


def test_the_shipped_studies_load(tmp_path: Path) -> None:
    for name in ("fair-s1-slow", "fair-s1-fast"):
        spec = tune.load_tune_spec(configs_dir() / "studies" / f"{name}.toml")
        assert {law.name for law in spec.laws} >= {"tdc", "tdc-bandwidth", "tdc-robust-fixed",
                                                    "artdc", "tdarc"}
        assert not set(spec.train_seeds) & set(spec.heldout_seeds)
        assert len(spec.heldout_seeds) >= 5


@pytest.mark.parametrize(("old", "new", "message"), [
    ("heldout_seeds = [0, 1]", "heldout_seeds = [0, 1000]",
     "tune.heldout_seeds = [0, 1000]: shares seeds [1000] with train_seeds: held-out seeds"),
    ("heldout_seeds = [0, 1]", "heldout_seeds = [0]", "needs at least 2 seeds"),
    ('name = "fixed"\ncontroller = "tdc-robust-fixed"',
     'name = "fixed"\ncontroller = "tdc-robust-fixed"\n[laws.fixed]\nseed = 3',
     "law 'fixed' sets 'seed', which the study sets itself"),
    ('window = "steady"', 'window = "late"', 'criterion.window = "late": must be one of'),
    ("budget = 3", "budget = 0", "tune.budget = 0: out of range [1, 1000]"),
    ('"controller.c_fixed" = {{ loguniform = [0.1, 10.0] }}',
     '"controller.c_fixed" = {{ loguniform = [-1.0, 10.0] }}',
     "loguniform = [-1.0, 10.0]: low must be > 0"),
    ('params = {{ "plant.encoder_noise_rad" = 0.0 }}',
     'params = {{ "plant.encoder_noise_rad" = -1.0 }}', "plant.encoder_noise_rad = -1.0"),
    ("steady_s = 0.5", "steady_s = 5.0",
     "tune.train_seconds = 1.0: is shorter than steady_s = 5 s"),
])
def test_a_bad_study_spec_is_refused_before_anything_runs(tmp_path: Path, old: str, new: str,
                                                         message: str) -> None:
    assert old in SMALL
    path = write(tmp_path, SMALL.replace(old, new).format(max_rms_dtau=40.0))
    with pytest.raises(SweepError, match=r"study\.toml") as info:
        tune.load_tune_spec(path)
    assert message in str(info.value)
    assert not (tmp_path / "out").exists()


def _record(seed: int, c_fixed: float, error: float, dtau: float = 0.5) -> dict[str, Any]:
    metrics: dict[str, Any] = {"diverged": False, "fault": None}
    for j in ("r_hip_pitch", "r_knee", "r_ankle_pitch"):
        for w in ("transient", "steady"):
            metrics[f"{j}.{w}.rms_error_deg"] = error
            metrics[f"{j}.{w}.rms_tau_nm"] = 2.0
            metrics[f"{j}.{w}.rms_dtau_nm"] = dtau
        metrics[f"{j}.max_abs_dtau_nm"] = 2 * dtau
    return {"status": "ok", "params": {"seed": seed, "controller.c_fixed": c_fixed},
            "metrics": metrics}


def test_the_winner_is_the_best_candidate_that_holds_every_constraint(tmp_path: Path) -> None:
    spec = tune.load_tune_spec(small(tmp_path, max_rms_dtau=1.0))
    law = spec.laws[1]
    c = [float(d["controller.c_fixed"]) for d in tune.candidates(spec, law)]
    # the best error, but it chatters beyond the limit; the second best holds every limit
    records = [_record(1000, c[0], 0.001, dtau=1.5), _record(1000, c[1], 0.010),
               _record(1000, c[2], 0.020)]
    ranking = tune.rank(spec, law, records)
    assert ranking[0].params == {"controller.c_fixed": c[1]} and ranking[0].feasible
    assert ranking[0].score == pytest.approx(0.010)
    out = next(r for r in ranking if r.params["controller.c_fixed"] == c[0])
    assert not out.feasible
    assert "r_hip_pitch.transient.rms_dtau_nm = 1.5 > 1 N m" in out.why
    # a candidate whose training run is missing is not a winner
    assert not tune.rank(spec, law, records[:1])[0].feasible


def test_intervals_and_paired_verdicts() -> None:
    mean, lo, hi = tune.interval([1.0, 2.0, 3.0, 4.0, 5.0])
    half = 2.776 * math.sqrt(2.5) / math.sqrt(5)  # Student's t, 4 degrees of freedom
    assert (mean, lo, hi) == pytest.approx((3.0, 3.0 - half, 3.0 + half), rel=1e-4)
    assert math.isnan(tune.interval([2.0])[1])
    a = {0: 1.0, 1: 1.1, 2: 0.9, 3: 1.0, 4: 1.05}
    b = {s: v + 0.5 for s, v in a.items()}
    assert tune.verdict(*tune.paired(a, b)[1:3]) == "lower"
    assert tune.verdict(*tune.paired(b, a)[1:3]) == "higher"
    noisy = {0: 1.0, 1: 2.0, 2: 0.0, 3: 1.5, 4: 0.5}
    assert tune.verdict(*tune.paired(noisy, a)[1:3]) == "not separated"


def test_a_small_study_tunes_judges_and_resumes(tmp_path: Path,
                                                capsys: pytest.CaptureFixture[str]) -> None:
    path, out = small(tmp_path), tmp_path / "out"
    assert main(["tune", str(path), "--workers", "0", "--out", str(out)]) == 0
    report = (out / "report.md").read_text()
    assert capsys.readouterr().out == report
    for law in ("tdc", "fixed", "tdarc"):
        assert f"| {law} |" in report
    data = json.loads((out / "report.json").read_text())
    assert set(data["winners"]) == {"tdc", "fixed", "tdarc"}
    assert data["winners"]["tdc"] == {}
    assert set(data["winners"]["fixed"]) == {"controller.c_fixed"}
    held = data["tables"]["heldout"]["fixed"]["steady"]
    mean, lo, hi = held["leg_rms_error_deg"]
    assert lo <= mean <= hi and 0.0 < mean < 1.0
    # the fixed gain is the winner's, every cycle of every held-out run
    c_fixed = data["winners"]["fixed"]["controller.c_fixed"]
    assert held["mean_c"][0] == pytest.approx(c_fixed)
    assert data["tables"]["heldout"]["tdc"]["steady"]["mean_c"][0] != data["tables"][
        "heldout"]["tdc"]["steady"]["mean_c"][0]  # nan: TDC has no gain
    assert set(data["tables"]["robust"]["noise-0"]) == {"tdc", "fixed", "tdarc"}
    assert "vs_fixed" not in data["tables"]["robust"]["noise-0"]["fixed"]
    lines = {p: p.read_text().count("\n") for p in out.rglob("results.jsonl")}
    assert len(lines) == 3 + 3 + 3  # train, heldout and robust sweeps of each law
    # the report names what the runs cost: in this process, at least their simulated time
    # cannot have been free
    assert data["cpu_s"] > 0.1 and "min of CPU time in 1 process" in report
    # run again: every run is found done, the same report
    assert main(["tune", str(path), "--workers", "0", "--out", str(out), "--quiet"]) == 0
    assert {p: p.read_text().count("\n") for p in out.rglob("results.jsonl")} == lines
    again = json.loads((out / "report.json").read_text())
    assert again["winners"] == data["winners"]
    assert again["cpu_s"] < data["cpu_s"]  # nothing was run again


def test_window_metrics_of_an_emulator_run(tmp_path: Path) -> None:
    spec = sweep.spec_of_rows(str(tmp_path / "x.toml"), "w", "emulator", [
        {"controller": "tdc-robust-fixed", "controller.c_fixed": 0.7, "seconds": 0.6,
         "transient_s": 0.2, "steady_s": 0.2},
        {"controller": "tdc", "seconds": 0.6, "transient_s": 0.2, "steady_s": 0.2,
         "bandwidth_rad_s": 24.0}], metrics=("windows", "error"))
    sweep.run_sweep(spec, tmp_path / "out", workers=0, plots=False)
    fixed, tdc = (r["metrics"] for r in sweep.ResultStore(tmp_path / "out", spec).ordered())
    assert fixed["right.steady.mean_c"] == pytest.approx(0.7)
    assert fixed["right.steady.upper_share"] == 0.0
    assert tdc["right.steady.mean_c"] is None
    for m in (fixed, tdc):
        assert m["r_knee.steady.rms_dtau_nm"] > 0.0
        assert m["r_knee.max_abs_dtau_nm"] >= m["r_knee.steady.rms_dtau_nm"]
    assert set(sweep.window_columns(_cfg())) <= set(fixed)


def _cfg() -> Any:
    from tdarc_hil.model.config import load_robot

    return load_robot(configs_dir() / "ccub.toml")


CALIBRATION = """\
[calibrate]
name = "cal"
scenarios = ["s1-slow"]
seconds = 0.5
budget = 3
search_seed = 3

[search]
"plant.torque_lag_s" = { uniform = [0.0005, 0.005] }
"plant.encoder_noise_rad" = { loguniform = [3e-6, 1e-4] }
"""


def test_a_calibration_fits_the_tdc_row_and_predicts_the_others(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from tdarc_hil.studies import calibrate

    path, out = write(tmp_path, CALIBRATION, "cal.toml"), tmp_path / "cal"
    assert main(["calibrate", str(path), "--workers", "0", "--out", str(out), "--json",
                 "--quiet"]) == 0
    data = json.loads(capsys.readouterr().out)
    fitted = data["fitted"]
    assert 0.0005 <= fitted["plant.torque_lag_s"] <= 0.005
    assert 3e-6 <= fitted["plant.encoder_noise_rad"] <= 1e-4
    # the fit is the best of the candidates on the TDC row: no candidate's residual is lower
    spec = calibrate.load_calibration_spec(path)
    fit = sweep.ResultStore(out / "fit", calibrate._fit_spec(spec)).ordered()
    residuals = [calibrate.residual(spec, "tdc", {"s1-slow": r["metrics"]}) for r in fit]
    assert data["fit_residual"] == pytest.approx(min(residuals))
    assert data["residuals"]["tdc"]["rms_error_deg"] == pytest.approx(data["fit_residual"])
    # ARTDC and TDARC ran on the fitted plant, after the fit: predictions
    assert set(data["rows"]) == {"tdc", "artdc", "tdarc"}
    assert all(v is not None for v in data["rows"]["tdarc"]["s1-slow"].values())
    report = (out / "report.md").read_text()
    assert "| tdarc (predicted) | s1-slow |" in report and "| tdc (fitted) | s1-slow |" in report


def test_a_calibration_searches_the_plant_only(tmp_path: Path) -> None:
    from tdarc_hil.studies import calibrate

    path = write(tmp_path, CALIBRATION + '"controller.kp" = { uniform = [100.0, 200.0] }\n',
                 "cal.toml")
    with pytest.raises(SweepError, match=r"search\.controller\.kp: a calibration searches"
                                         r" \[plant\] parameters only"):
        calibrate.load_calibration_spec(path)


def test_a_bad_mid_run_scenario_is_refused_at_load(tmp_path: Path) -> None:
    text = SMALL.format(max_rms_dtau=40.0).replace(
        "robust_seconds = 0.6", 'robust_seconds = 0.6\nmidrun_scenario = "s9"\nmidrun_seconds = 1')
    path = write(tmp_path, text)
    with pytest.raises(SweepError, match="s9"):
        tune.load_tune_spec(path)


def test_a_study_runs_on_the_files_as_they_were_when_it_began(tmp_path: Path) -> None:
    """Every phase uses the config read at load: an edit meanwhile (a new key, a changed
    gain) neither stops a later phase nor mixes two configs in one study."""
    config = tmp_path / "robot.toml"
    config.write_text((configs_dir() / "ccub.toml").read_text())
    path = write(tmp_path, SMALL.format(max_rms_dtau=40.0).replace(
        'scenario = "s1-slow"', 'scenario = "s1-slow"\nconfig = "robot.toml"'))
    spec = tune.load_tune_spec(path)
    law = spec.laws[1]
    before = [r.key for r in tune.train_spec(spec, law).runs]
    config.write_text("[robot]\nname = 'edited'\nunknown_key = 1\n")
    assert [r.key for r in tune.train_spec(spec, law).runs] == before
    held = tune.heldout_spec(spec, law, tune.candidates(spec, law)[0])
    assert len(held.runs) == len(spec.heldout_seeds)
