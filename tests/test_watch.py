"""``tdarc-hil watch``: the live view, as a separate subscriber of a running daemon."""

from __future__ import annotations

import threading
import time
from typing import Any

import pytest

from tdarc_hil.base.resources import config_path
from tdarc_hil.cli.commands.watch import View
from tdarc_hil.cli.main import main
from tdarc_hil.model.config import load_robot
from tdarc_hil.model.scenario import Scenario
from tdarc_hil.service.inprocess import run_in_process
from tdarc_hil.telemetry.sink import TelemetryOptions, TelemetrySink, free_loopback_port


def test_watch_once_shows_a_running_daemon(capsys: pytest.CaptureFixture[str]) -> None:
    cfg = load_robot(config_path("ccub.toml"))
    sc = Scenario.load(config_path("scenarios/s1-slow.toml"))
    port = free_loopback_port()
    sink = TelemetrySink.start(cfg, sc, TelemetryOptions.for_port(port), lockstep=True)
    errors: list[BaseException] = []

    t0 = time.monotonic()

    def real_time(t_s: float, _total_s: float) -> None:
        """Holds the lock-step run to real time, as the live daemon that watch is for runs:
        unpaced, a fast host ends the 4 s run before watch has its first sample."""
        ahead = t0 + t_s - time.monotonic()
        if ahead > 0:
            time.sleep(ahead)

    def daemon() -> None:
        try:
            run_in_process(cfg, sc, 4.0, telemetry=sink, progress=real_time)
        except BaseException as err:  # reported by the test
            errors.append(err)

    thread = threading.Thread(target=daemon)
    thread.start()
    try:
        code = main(["watch", "--once", "--connect", f"tcp/127.0.0.1:{port}",
                     "--timeout", "15"])
    finally:
        thread.join()
    assert not errors
    out = capsys.readouterr().out
    assert code == 0, out
    assert "robot ccub  state RUNNING" in out
    assert "leg right (tdarc" in out and "leg left (tdarc" in out
    for name in ("r_hip_pitch", "r_knee", "l_ankle_pitch"):
        assert name in out
    assert "beta0_hat" in out and "lateness p50" in out and "state_frames" in out


def test_watch_without_a_daemon_says_so(capsys: pytest.CaptureFixture[str]) -> None:
    port = free_loopback_port()
    assert main(["watch", "--once", "--connect", f"tcp/127.0.0.1:{port}"]) == 2
    err = capsys.readouterr().err
    assert "is the daemon running with --telemetry" in err
    assert err.count("\n") == 1 and ".rs:" not in err  # one line, no Rust source path


def _state(leg: str, joints: list[str], e: float) -> dict[str, Any]:
    return {"schema": "tdarc.state/1", "robot": "r", "leg": leg, "joints": joints,
            "fields": ["cycle", "t_ns", "q_rad", "dq_rad_s", "q_d_rad", "dq_d_rad_s",
                       "e_rad", "tau_nm"],
            "samples": [[7, 7_000_000, [0.1] * 3, [0.0] * 3, [0.1 + e] * 3, [0.0] * 3,
                         [e] * 3, [1.5] * 3]]}


def test_view_renders_what_it_heard_and_ignores_other_robots() -> None:
    import json

    view = View("r")
    view.feed("tdarc/r/status", json.dumps({
        "schema": "tdarc.status/1", "state": "FAULT", "cycle": 7, "t_ns": 7_000_000,
        "fault": {"reason": "STALE_FEEDBACK", "message": "joint 'k' stale", "cycle": 5},
        "legs": {"right": {"controller": "tdarc", "channel": "can0",
                           "counters": {"state_frames": 21, "missed_replies": 2}}}}).encode())
    view.feed("tdarc/r/right/state", json.dumps(_state("right", ["a", "b", "c"],
                                                       0.001)).encode())
    view.feed("tdarc/other/right/state", json.dumps(_state("right", ["x", "y", "z"],
                                                           9.0)).encode())
    view.feed("tdarc/r/right/gains", json.dumps({
        "schema": "tdarc.gains/1", "fields": ["cycle", "t_ns", "beta0_hat", "beta1_hat", "c",
                                              "s_norm", "xi_norm"],
        "samples": [[7, 7_000_000, 0.25, 0.5, 0.75, 1.0, 2.0]]}).encode())
    assert not view.complete()  # no loop statistics yet
    text = view.render()
    assert "state FAULT" in text and "FAULT STALE_FEEDBACK: joint 'k' stale" in text
    assert "leg right (tdarc, can0): beta0_hat 0.25  beta1_hat 0.5  c 0.75" in text
    rows = {line.split()[0]: line.split()[1:] for line in text.splitlines()
            if line.startswith("  ") and line.split()}
    assert rows["a"] == ["5.730", "5.787", "0.0573", "0.0573", "1.500"]
    assert "state_frames 21, missed_replies 2" in text
    assert "x" not in text.split("\n", 3)[-1].split()  # the other robot is not shown


def test_the_view_shows_the_age_of_its_data_and_marks_it_stale() -> None:
    view = View("ccub")
    assert view.render(now=100.0).startswith("last sample: none yet\n")
    view.feed("tdarc/ccub/loop", b'{"schema": "tdarc.loop/1", "cycle": 5}')
    assert view.last_rx is not None
    fresh = view.render(now=view.last_rx + 0.3)
    assert fresh.startswith("last sample 0.3 s ago\n")
    stale = view.render(now=view.last_rx + 12.0)
    assert stale.startswith("STALE: last sample 12.0 s ago (daemon stopped, or telemetry"
                            " lost?); the values below are that old\n")


def test_watch_into_a_pipe_writes_no_escape_codes(capsys: pytest.CaptureFixture[str]) -> None:
    port = free_loopback_port()
    cfg = load_robot(config_path("ccub.toml"))
    sc = Scenario.load(config_path("scenarios/s1-slow.toml"))
    with TelemetrySink.start(cfg, sc, TelemetryOptions.for_port(port), lockstep=True):
        assert main(["watch", "--connect", f"tcp/127.0.0.1:{port}", "--seconds", "0.6",
                     "--refresh", "0.2"]) == 0
    out = capsys.readouterr().out
    assert "\x1b" not in out and "\r" not in out
    assert out.count("tdarc-hil watch: robot") >= 2  # one plain view per refresh
