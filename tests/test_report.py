"""``tdarc-hil report``: the Table I/II metrics and plots from an MCAP recording."""

from __future__ import annotations

import copy
import json
from pathlib import Path

import numpy as np
import pytest

from tdarc_hil.analysis.record import metrics_table, phase_metrics, table_ii
from tdarc_hil.cli.main import main
from tdarc_hil.model.scenario import default_joints
from tdarc_hil.service.inprocess import InProcessRun
from tdarc_hil.telemetry.recording import read_run
from tests.helpers.robot import recorded_run

#: The shipped robot's joints (configs/ccub.toml), the order of every per-joint array.
JOINT_NAMES = default_joints().names


@pytest.fixture(scope="module")
def recorded(tmp_path_factory: pytest.TempPathFactory) -> tuple[InProcessRun, Path]:
    path = tmp_path_factory.mktemp("report") / "run.mcap"
    return recorded_run(path), path


def test_report_json_has_the_tables_columns_and_matches_the_loop(
        recorded: tuple[InProcessRun, Path], tmp_path: Path,
        capsys: pytest.CaptureFixture[str]) -> None:
    run, path = recorded
    assert main(["report", str(path), "--json", "--out", str(tmp_path)]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert list(doc) == ["phases"]
    (phase,) = doc["phases"]
    assert list(phase) == ["name", "t0", "t1", "joints"]
    assert phase["name"] == "hung" and phase["t0"] == 0.0
    assert list(phase["joints"]) == list(JOINT_NAMES)
    # the file holds q as the STATE frames, q_d in float32 and the torque as the TORQUE
    # frames carried it (5 mN m steps): the metrics of the loop with those so rounded
    framed = copy.deepcopy(run.recorder)
    framed.tau[:] = np.rint(framed.tau * 200) * 0.005
    framed.q_d[:] = framed.q_d.astype(np.float32)
    (expected,) = phase_metrics(framed, run.daemon.scenario)
    for name, m in phase["joints"].items():
        assert list(m) == ["rms_error_deg", "max_abs_error_deg", "rms_tau_nm"]
        assert m == pytest.approx(expected.joints[name].as_dict(), rel=1e-12)
        # and the torque's steps move its RMS by far less than the table's 4 digits
        unframed = phase_metrics(run.recorder, run.daemon.scenario)[0].joints[name]
        assert m["rms_tau_nm"] == pytest.approx(unframed.rms_tau_nm, rel=1e-4)
    for png in ("tracking_error.png", "torque.png", "gains.png"):
        assert (tmp_path / png).read_bytes()[:4] == b"\x89PNG"


def test_report_tables_are_the_loops_digit_for_digit(
        recorded: tuple[InProcessRun, Path]) -> None:
    # every digit the tables print, as the in-memory run prints them: the error from the
    # file's float32 q_d (from its e_urad, at the encoder's 1 urad, one cell of this run's
    # maximum error would differ in its last digit), the torque at the TORQUE frame's 5 mN m
    run, path = recorded
    rec = read_run(path)
    assert rec.scenario is not None
    names = tuple(rec.meta["joint_names"])
    ours = phase_metrics(rec.recorder, rec.scenario, joint_names=names)
    loops = phase_metrics(run.recorder, run.daemon.scenario, joint_names=names)
    assert metrics_table(ours, names) == metrics_table(loops, names)
    assert table_ii(ours, names, "s1-slow") == table_ii(loops, names, "s1-slow")


def test_report_text_names_the_run_and_prints_the_table(
        recorded: tuple[InProcessRun, Path], capsys: pytest.CaptureFixture[str]) -> None:
    _, path = recorded
    assert main(["report", str(path), "--no-plots"]) == 0
    out = capsys.readouterr().out
    assert "robot ccub, scenario s1-slow, right=tdarc, left=tdarc, lock-step" in out
    assert "1000 cycles" in out and "complete" in out
    assert "| hung (0-1.0 s) | r_knee |" in out


def test_report_of_a_truncated_file_warns_and_reports_what_is_there(
        recorded: tuple[InProcessRun, Path], tmp_path: Path,
        capsys: pytest.CaptureFixture[str]) -> None:
    _, path = recorded
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    assert main(["report", str(cut), "--json", "--no-plots"]) == 0
    captured = capsys.readouterr()
    assert "warning" in captured.err and "truncated" in captured.err
    assert json.loads(captured.out)["phases"][0]["t1"] < 1.0


def test_report_of_a_missing_file_is_a_usage_error(capsys: pytest.CaptureFixture[str],
                                                   tmp_path: Path) -> None:
    assert main(["report", str(tmp_path / "nope.mcap")]) == 2
    assert "no such recording file" in capsys.readouterr().err


def test_table_ii_layout_sets_ours_beside_the_papers_per_phase() -> None:
    from tdarc_hil.analysis.record import (
        JointMetrics,
        PhaseMetrics,
        paper_phase_spread,
        phase_spread,
        table_ii,
    )

    names = ("hung", "ground", "payload", "payload-removed", "lifted")
    t0 = (0.0, 20.0, 36.0, 50.0, 67.0)
    phases = [PhaseMetrics(n, t, t + 10.0, 100, {
        j: JointMetrics(0.01 * (i + 1), 0.1, 4.0) for j in JOINT_NAMES})
        for i, (n, t) in enumerate(zip(names, t0, strict=True))]
    text = table_ii(phases, JOINT_NAMES, "s2")
    assert "| metric | joint | Phase 1: hung (0-10 s) | Phase 2: ground (20-30 s) |" in text
    # RMS error of the knee in phase 3: ours 0.030, the paper's 0.034
    assert "| RMS error (deg) | r_knee | 0.010 (0.021) | 0.020 (0.032) | 0.030 (0.034) |" in text
    assert "| RMS tau (N m) | l_ankle_pitch | 4.000 (4.416) |" in text  # the left leg too
    assert "| RMS error (deg) | r_knee | 0.010 | 0.020 |" in table_ii(phases, JOINT_NAMES, "x")
    spread = phase_spread(phases, 0, 4)
    assert spread["r_hip_pitch"] == pytest.approx(200 * 0.04 / 0.06)
    assert paper_phase_spread(0, 4)["r_hip_pitch"] == pytest.approx(200 * 0.002 / 0.060)
