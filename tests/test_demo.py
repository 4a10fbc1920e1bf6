"""End to end over the virtual bus: the daemon against the emulator, and the demo command."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from tdarc_hil.analysis.record import phase_metrics
from tdarc_hil.base.resources import config_path
from tdarc_hil.cli.main import main
from tdarc_hil.loop.daemon import DaemonState
from tdarc_hil.model.config import load_robot
from tdarc_hil.model.scenario import Scenario, default_joints
from tdarc_hil.service.inprocess import run_in_process

#: The shipped robot's joints (configs/ccub.toml), the order of every per-joint array.
JOINT_NAMES = default_joints().names


@pytest.mark.slow
def test_s1_slow_tracks_to_the_papers_order_with_every_frame_present() -> None:
    cfg = load_robot(config_path("ccub.toml"))
    sc = Scenario.load(config_path("scenarios/s1-slow.toml"))
    run = run_in_process(cfg, sc, 6.0)
    d = run.daemon
    assert d.fault is None
    assert [s for _, s, _ in d.state_changes] == [DaemonState.ARMED, DaemonState.RUNNING,
                                                 DaemonState.DISARMED]
    for leg in d.legs:
        c = leg.counters
        assert c.state_frames == 3 * 6000  # every cycle, every joint
        assert (c.missed_replies, c.late_frames, c.decode_errors, c.held_cycles) == (0, 0, 0, 0)
    (hung,) = phase_metrics(run.recorder, sc)
    for name in JOINT_NAMES:
        m = hung.joints[name]
        assert m.rms_error_deg < 0.1, (name, m)  # the paper: 0.02-0.07 deg
        assert m.max_abs_error_deg < 0.5, (name, m)
        assert 0.5 < m.rms_tau_nm < 20.0, (name, m)  # it is really holding the legs up


def test_on_end_gets_every_cycle_of_the_run_once() -> None:
    cfg = load_robot(config_path("ccub.toml"))
    sc = Scenario.load(config_path("scenarios/s1-slow.toml"))
    seen: list[tuple[int, float]] = []
    run = run_in_process(cfg, sc, 0.3, on_end=lambda rec: seen.append(
        (rec.n, float(rec.view("t_s")[-1]))))
    assert seen == [(run.daemon.cycle, run.recorder.view("t_s")[-1])]
    assert run.daemon.cycle == 300


@pytest.mark.slow
def test_demo_writes_report_and_plots(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["demo", "--seconds", "2", "--out", str(tmp_path)]) == 0
    report = json.loads((tmp_path / "report.json").read_text())
    assert report["scenario"] == "s1-slow" and report["fault"] is None
    (phase,) = report["phases"]
    assert set(phase["joints"]) == set(JOINT_NAMES)
    for name in ("tracking_error.png", "torque.png", "gains.png"):
        assert (tmp_path / name).read_bytes()[:4] == b"\x89PNG"
    assert "| hung (0-2.0 s) | r_knee |" in capsys.readouterr().out


def test_a_demo_whose_telemetry_fails_to_start_says_so_and_writes_no_report(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bad = tmp_path / "zenoh.json5"
    bad.write_text("{ mode: 'nonsense' }")
    out = tmp_path / "out"
    assert main(["demo", "--seconds", "2", "--out", str(out), "--zenoh-config", str(bad)]) == 2
    err = capsys.readouterr().err
    assert "tdarc-hil: error: telemetry worker failed to start" in err
    assert not (out / "report.json").exists() and not (out / "report.md").exists()


def test_the_demo_answers_ctl_on_its_control_socket(tmp_path: Path) -> None:
    import threading
    import time

    from tdarc_hil.service.ctlsocket import ControlServer, request

    sock = tmp_path / "demo.sock"
    cfg = load_robot(config_path("ccub.toml"))
    sc = Scenario.load(config_path("scenarios/s1-slow.toml"))
    seen: list[str] = []
    with ControlServer(sock) as server:
        result: list[object] = []
        runner = threading.Thread(target=lambda: result.append(
            run_in_process(cfg, sc, 8.0, control=server)))
        runner.start()
        try:
            deadline = time.monotonic() + 60.0
            while time.monotonic() < deadline:
                state = request(sock, "status", 5.0).get("state")
                if state == "RUNNING":
                    break
                time.sleep(0.05)
            seen.append(str(state))
            assert request(sock, "disarm", 5.0)["ok"]
            seen.append(str(request(sock, "status", 5.0)["state"]))
            seen.append(str(request(sock, "arm", 5.0)["state"]))
        finally:
            runner.join()
    assert seen == ["RUNNING", "DISARMED", "ARMED"]
    run = result[0]
    assert [c[1] for c in run.daemon.state_changes][:4] == [  # type: ignore[attr-defined]
        DaemonState.ARMED, DaemonState.RUNNING, DaemonState.DISARMED, DaemonState.ARMED]
