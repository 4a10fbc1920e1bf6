"""Every terminating signal ends ``run`` and ``demo`` the orderly way, in real processes.

``run``: :mod:`tests.helpers.signalled_run` (the daemon over python-can's virtual bus against
the emulator, the daemon's frames captured); the signal comes once the boards are enabled,
and the last frames on every bus must be a zero, disabled TORQUE frame and DISARM, the exit
code 0, the recording complete. ``demo``: the signal to the whole process group (as Ctrl-C
in a terminal, or systemd's stop), the recording complete and no traceback from any process.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from drivers import protocol as p
from tdarc_hil.base.stopsignals import STOP_SIGNALS
from tdarc_hil.telemetry.recording import read_run

ROOT = Path(__file__).resolve().parents[1]

CASES = [[s] for s in STOP_SIGNALS] + [[signal.SIGTERM] * 3, [signal.SIGPIPE, signal.SIGTERM]]
IDS = [s.name for s in STOP_SIGNALS] + ["3xSIGTERM", "SIGPIPE-then-SIGTERM"]


def _last_frames(path: Path) -> dict[str, list[p.DecodedFrame]]:
    data = json.loads(path.read_text())
    return {ch: [p.decode(i, bytes.fromhex(h)) for i, h in frames] for ch, frames in data.items()}


@pytest.mark.parametrize("signals", CASES, ids=IDS)
def test_run_ends_the_orderly_way(tmp_path: Path, signals: list[signal.Signals]) -> None:
    frames, summary, record = tmp_path / "frames.json", tmp_path / "s.json", tmp_path / "r.mcap"
    proc = subprocess.Popen(
        [sys.executable, "-m", "tests.helpers.signalled_run", str(frames), "--summary",
         str(summary), "--record", str(record)],
        cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert proc.stdout is not None
        assert proc.stdout.readline() == "running\n"  # the boards are enabled now
        for s in signals:  # back to back: well within 10 ms
            proc.send_signal(s)
        _, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 0, err
    assert "Traceback" not in err, err
    assert f"{signals[-1].name}: disarmed and stopping" in err, err  # SIGPIPE did not stop it
    for channel, last in _last_frames(frames).items():
        assert last[-1] == p.CommandFrame(p.Command.DISARM, 0), (channel, last[-3:])
        torque = last[-2]
        assert isinstance(torque, p.TorqueFrame), (channel, last[-3:])
        assert not torque.enable and torque.tau_nm == (0.0, 0.0, 0.0), torque
    status = json.loads(summary.read_text())
    assert status["state"] == "DISARMED"
    assert status["state_changes"][-1]["why"] == "shutdown"
    run = read_run(record)
    assert run.complete and not run.problems, run.problems
    assert run.state_changes[-1]["state"] == "DISARMED"


def _wait_recording(path: Path, proc: subprocess.Popen[str]) -> None:
    """Until the recording holds its first flushes (the run is under way)."""
    while not (path.exists() and path.stat().st_size > 20_000):
        assert proc.poll() is None, proc.communicate()
        time.sleep(0.05)


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM, signal.SIGHUP],
                         ids=["SIGINT", "SIGTERM", "SIGHUP"])
def test_demo_ends_the_orderly_way(tmp_path: Path, sig: signal.Signals) -> None:
    out = tmp_path / "demo"
    proc = subprocess.Popen(
        [sys.executable, "-m", "tdarc_hil", "demo", "--seconds", "120", "--out", str(out),
         "-q"], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        start_new_session=True)
    try:
        _wait_recording(out / "run.mcap", proc)
        os.killpg(proc.pid, sig)  # every process of the demo: its workers too
        _, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    assert proc.returncode == 128 + sig, err
    assert "Traceback" not in err and "BrokenPipeError" not in err, err
    lines = [line for line in err.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith(f"tdarc-hil demo: stopped by {sig.name}"), err
    assert "the robot was left safe (zero torque, DISARM)" in lines[0]
    run = read_run(out / "run.mcap")
    assert run.complete and not run.problems, run.problems
    assert run.state_changes[-1]["state"] == "DISARMED"
    assert run.state_changes[-1]["why"] == "shutdown"
    assert not (out / "report.md").exists()
