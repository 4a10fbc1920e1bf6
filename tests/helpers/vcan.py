"""The vcan end-to-end tests' child processes and what they leave: ``tdarc-hil run``,
``sim-joints`` and ``candump`` started on the two vcan buses and always reaped
(:class:`Procs`), the capture read back (:func:`stop_candump`), the daemon's state through its
control socket (:func:`wait_state`)."""

from __future__ import annotations

import contextlib
import os
import re
import signal
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import pytest

from tdarc_hil.base.errors import TdarcError
from tdarc_hil.service.ctlsocket import request

__all__ = [
    "CHANNELS",
    "DBC",
    "START_TIMEOUT_S",
    "VCAN0",
    "VCAN1",
    "Captured",
    "Proc",
    "Procs",
    "read_candump",
    "stop_candump",
    "wait_running",
    "wait_state",
]

VCAN0 = os.environ.get("TDARC_VCAN0") or "vcan0"
VCAN1 = os.environ.get("TDARC_VCAN1") or "vcan1"
CHANNELS = f"{VCAN0},{VCAN1}"
DBC = Path(__file__).resolve().parents[2] / "drivers" / "joint_board.dbc"
START_TIMEOUT_S = 60.0


@dataclass
class Proc:
    name: str
    popen: subprocess.Popen[str]
    log: Path

    def text(self) -> str:
        return self.log.read_text(errors="replace")

    def wait_for(self, pattern: str, timeout_s: float = START_TIMEOUT_S) -> None:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if re.search(pattern, self.text()):
                return
            if self.popen.poll() is not None:
                pytest.fail(f"{self.name} exited {self.popen.returncode}:\n{self.text()}")
            time.sleep(0.05)
        pytest.fail(f"{self.name}: no {pattern!r} within {timeout_s} s:\n{self.text()}")

    def wait(self, timeout_s: float = 120.0) -> int:
        try:
            return self.popen.wait(timeout_s)
        except subprocess.TimeoutExpired:
            self.popen.kill()
            self.popen.wait()
            pytest.fail(f"{self.name} did not exit within {timeout_s} s:\n{self.text()}")


class Procs:
    """Child processes of a test, all killed and reaped at its end."""

    def __init__(self, tmp_path: Path) -> None:
        self.tmp_path = tmp_path
        self.procs: list[Proc] = []

    def start(self, name: str, *args: str) -> Proc:
        log = self.tmp_path / f"{name}.log"
        f = log.open("w")
        popen = subprocess.Popen(args, stdout=f, stderr=subprocess.STDOUT, text=True,
                                 start_new_session=True)
        f.close()
        proc = Proc(name, popen, log)
        self.procs.append(proc)
        return proc

    def emulator(self, *extra: str) -> Proc:
        proc = self.start("sim-joints", sys.executable, "-m", "sim_joints", "--interface",
                          "socketcan", "--channel", CHANNELS, *extra)
        proc.wait_for(r"scenario \S+, socketcan on")
        return proc

    def daemon(self, *extra: str) -> Proc:
        return self.start("tdarc-hil", sys.executable, "-m", "tdarc_hil", "run", "--interface",
                          "socketcan", "--channel", CHANNELS, *extra)

    def candump(self) -> Proc:
        # a 16 MiB receive buffer: on a single-CPU guest candump is not scheduled while the
        # daemon and the emulator run back to back, and must not lose frames meanwhile;
        # -D: keep capturing through an interface that goes down and up
        proc = self.start("candump", "candump", "-L", "-D", "-r", str(16 << 20), VCAN0, VCAN1)
        time.sleep(0.3)  # candump binds its sockets at once; give it a moment
        return proc

    def close(self) -> None:
        for proc in self.procs:
            if proc.popen.poll() is None:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(proc.popen.pid, signal.SIGKILL)
            proc.popen.wait()


@dataclass(frozen=True)
class Captured:
    t_s: float
    channel: str
    can_id: int
    data: bytes


def read_candump(path: Path) -> list[Captured]:
    """``candump -L`` lines: ``(1700000000.123456) vcan0 123#DEADBEEF``."""
    out = []
    for line in path.read_text().splitlines():
        m = re.match(r"\((\d+\.\d+)\) (\S+) ([0-9A-Fa-f]+)#([0-9A-Fa-f]*)$", line.strip())
        if m:
            out.append(Captured(float(m[1]), m[2], int(m[3], 16), bytes.fromhex(m[4])))
    return out


def stop_candump(proc: Proc) -> list[Captured]:
    time.sleep(0.2)
    proc.popen.send_signal(signal.SIGINT)
    proc.wait(10)
    return read_candump(proc.log)


def wait_running(daemon: Proc, timeout_s: float = START_TIMEOUT_S) -> None:
    """Until the daemon has logged its change to RUNNING (every board enabled).

    Its log, not a status polled every 0.1 s: a guest that a loaded host stalls for a second
    can let the run reach RUNNING and fault (stale feedback) between two polls, and the test
    then waited for a state that had come and gone.
    """
    daemon.wait_for(r"state \w+ -> RUNNING", timeout_s)


def wait_state(sock: Path, state: str, timeout_s: float = START_TIMEOUT_S) -> dict[str, object]:
    deadline = time.monotonic() + timeout_s
    last: dict[str, object] = {}
    while time.monotonic() < deadline:
        with contextlib.suppress(TdarcError):
            last = request(sock, "status")
            if last.get("state") == state:
                return last
        time.sleep(0.1)
    pytest.fail(f"daemon not {state} within {timeout_s} s; last status {last}")
