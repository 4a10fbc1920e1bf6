"""The ``sim-joints`` command: exit codes, error text, clean stop on SIGTERM and SIGINT."""

from __future__ import annotations

import logging
import os
import re
import select
import signal
import subprocess
import sys
import time
import uuid

import pytest

from sim_joints.cli import main

STARTUP_TIMEOUT_S = 30.0


def test_missing_channel_is_a_clear_error(capsys: pytest.CaptureFixture[str]) -> None:
    code = main(["--interface", "socketcan", "--channel", "vcan97,vcan98", "--scenario", "s2"])
    assert code == 2
    err = capsys.readouterr().err
    assert err.startswith("sim-joints: error: no such CAN interface vcan97;")
    assert "ip link add dev vcan97 type vcan" in err
    assert "Traceback" not in err


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--scenario", "s9"], "sim-joints: error: scenario 's9' is neither a file nor a shipped"),
        (["--channel", "only-one"], "sim-joints: error: --channel gives 1 channel(s) (only-one)"),
        (["--config", "/nonexistent.toml"], "sim-joints: error: "),
    ],
    ids=["scenario", "channels", "config"],
)
def test_bad_input_exits_2(
    argv: list[str], message: str, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["--interface", "virtual", *argv]) == 2
    assert capsys.readouterr().err.startswith(message)


def test_runs_for_the_given_simulated_time(caplog: pytest.LogCaptureFixture) -> None:
    tag = uuid.uuid4().hex[:8]
    argv = ["--interface", "virtual", "--channel", f"c-{tag}-0,c-{tag}-1", "--seconds", "0.05"]
    with caplog.at_level(logging.INFO):
        assert main([*argv, "--scenario", "s1-fast"]) == 0
    # real time: it stops at the first sub-step past 0.05 s, later if the host stalled it
    stopped = re.search(r"emulator stopped at t = (\d+\.\d+) s", caplog.text)
    assert stopped is not None, caplog.text
    assert 0.050 <= float(stopped[1]) <= 0.060


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT], ids=["SIGTERM", "SIGINT"])
@pytest.mark.parametrize("lockstep", [True, False], ids=["lockstep", "realtime"])
def test_signal_stops_the_process_cleanly(sig: signal.Signals, lockstep: bool) -> None:
    tag = uuid.uuid4().hex[:8]
    cmd = [sys.executable, "-m", "sim_joints", "--interface", "virtual"]
    cmd += ["--channel", f"p-{tag}-0,p-{tag}-1", "--scenario", "s2"]
    if lockstep:
        cmd.append("--lockstep")
    proc = subprocess.Popen(cmd, stderr=subprocess.PIPE, bufsize=0)
    try:
        assert proc.stderr is not None
        fd = proc.stderr.fileno()
        head = b""  # read unbuffered: select() must see what readline() would hide
        deadline = time.monotonic() + STARTUP_TIMEOUT_S
        while b"emulating 6 boards" not in head:
            ready, _, _ = select.select([fd], [], [], max(deadline - time.monotonic(), 0))
            assert ready, f"sim-joints did not start: {head.decode()}"
            chunk = os.read(fd, 4096)
            assert chunk, f"sim-joints exited early ({proc.poll()}): {head.decode()}"
            head += chunk
        proc.send_signal(sig)
        _, tail = proc.communicate(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    rest = tail.decode()
    lines = [head.decode()]
    assert proc.returncode == 0, "".join(lines) + rest
    assert f"{sig.name}: stopping" in rest
    assert "emulator stopped at" in rest
    assert "Traceback" not in rest


def test_help_of_the_module_form() -> None:
    out = subprocess.run(
        [sys.executable, "-m", "sim_joints", "--help"], capture_output=True, text=True, check=True
    )
    assert "--lockstep" in out.stdout
