"""The daemon's process interfaces on real sockets: systemd notify and the control socket."""

from __future__ import annotations

import contextlib
import os
import socket
import stat
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from drivers.bus import InProcessNetwork, daemon_filters
from sim_joints.emulator import Emulator
from tdarc_hil.base.errors import ConfigError, TdarcError
from tdarc_hil.cli.main import main
from tdarc_hil.service import runner
from tdarc_hil.service.ctlsocket import CONNECTION_LIFETIME_S, ControlServer, request
from tdarc_hil.service.sdnotify import Notifier
from tests.helpers.peers import Served
from tests.helpers.robot import scenario, virtual_robot


@pytest.fixture
def notify_socket(tmp_path: Path) -> Iterator[socket.socket]:
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind(str(tmp_path / "notify"))
    sock.settimeout(2.0)
    yield sock
    sock.close()


def test_notifier_sends_ready_watchdog_status_stopping(
    notify_socket: socket.socket, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("NOTIFY_SOCKET", notify_socket.getsockname())
    monkeypatch.setenv("WATCHDOG_USEC", "1000000")
    with Notifier() as n:
        assert n.enabled and n.watchdog_usec == 1_000_000
        n.ready("DISARMED, boards heard")
        n.watchdog()
        n.status("RUNNING cycle 1000")
        n.stopping()
    got = [notify_socket.recv(4096).decode() for _ in range(4)]
    assert got == ["READY=1\nSTATUS=DISARMED, boards heard", "WATCHDOG=1",
                   "STATUS=RUNNING cycle 1000", "STOPPING=1"]


def test_notifier_supports_the_abstract_namespace() -> None:
    name = f"tdarc-test-{os.getpid()}"
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind("\0" + name)
    sock.settimeout(2.0)
    try:
        with Notifier("@" + name) as n:
            assert n.ready()
        assert sock.recv(100) == b"READY=1"
    finally:
        sock.close()


def test_notifier_is_a_no_op_outside_systemd(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("NOTIFY_SOCKET", raising=False)
    n = Notifier()
    assert not n.enabled and not n.ready() and not n.watchdog()


def test_control_socket_round_trip_and_mode(tmp_path: Path,
                                            capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "run" / "ccub.sock"
    served = Served(path)
    try:
        assert stat.S_IMODE(path.stat().st_mode) == 0o660
        assert request(path, "status") == {"ok": True, "state": "DISARMED"}
        assert main(["ctl", "arm", "--control-socket", str(path), "--json"]) == 1  # refused
        assert '"ok": false' in capsys.readouterr().out
        assert main(["ctl", "clear", "--socket", str(path)]) == 0  # the earlier name works
        assert capsys.readouterr().out.startswith("?: DISARMED (cycle ?)\n")  # in words
        assert served.calls == ["status", "arm", "clear"]
    finally:
        served.close()
    assert not path.exists()


def test_unknown_request_is_answered_with_an_error(tmp_path: Path) -> None:
    path = tmp_path / "c.sock"
    served = Served(path)
    try:
        with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:
            s.connect(str(path))
            s.sendall(b"reboot\n")
            s.settimeout(2.0)
            assert b"unknown command 'reboot'" in s.recv(1000)
        assert served.calls == []
    finally:
        served.close()


def test_a_second_daemon_cannot_take_a_live_socket(tmp_path: Path) -> None:
    path = tmp_path / "c.sock"
    served = Served(path)
    try:
        with pytest.raises(ConfigError, match="is in use: is another daemon running"):
            ControlServer(path, served.handle)
    finally:
        served.close()


def test_ctl_without_a_daemon_says_so(tmp_path: Path) -> None:
    with pytest.raises(TdarcError, match="no daemon listening on"):
        request(tmp_path / "none.sock", "status")


def test_the_daemon_tells_systemd_ready_watchdog_status_and_stopping(
    notify_socket: socket.socket, monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    monkeypatch.setenv("NOTIFY_SOCKET", notify_socket.getsockname())
    monkeypatch.setenv("WATCHDOG_USEC", "20000")  # a ping every 10 cycles of 1 ms
    got: list[str] = []
    stop = threading.Event()

    def read() -> None:
        notify_socket.settimeout(0.05)
        while not stop.is_set():
            with contextlib.suppress(TimeoutError):
                got.append(notify_socket.recv(4096).decode())

    reader = threading.Thread(target=read)
    reader.start()
    cfg, sc = virtual_robot(), scenario()
    try:
        with Emulator(cfg, sc, lockstep=True):
            rc = runner.run(cfg, sc, runner.RunOptions(seconds=2.0, arm=True, lockstep=True,
                                                       control_socket=tmp_path / "c.sock"))
    finally:
        time.sleep(0.2)
        stop.set()
        reader.join()
    assert rc == 0
    assert got[0].startswith("READY=1\nSTATUS=")
    assert got[-1] == "STOPPING=1"
    assert 190 <= got.count("WATCHDOG=1") <= 200  # 2000 cycles / 10, from the loop itself
    statuses = [m for m in got if m.startswith("STATUS=")]
    assert any(m.startswith("STATUS=RUNNING cycle ") and "lateness max" in m
               and "late cycles" in m for m in statuses)


def test_a_lock_step_run_keeps_a_slow_ctl_client_for_its_lifetime_in_wall_time(
    tmp_path: Path,
) -> None:
    # A lock-step run's clock is simulated: on the in-process bus it runs several times faster
    # than the wall clock. The control socket's clients live on the wall clock: a connection
    # that waits 60 % of its lifetime before it sends its request is still answered.
    cfg, sc = virtual_robot(), scenario()
    path = tmp_path / "c.sock"
    answers: list[bytes] = []
    net = InProcessNetwork()
    buses = [net.open(leg.channel, filters=daemon_filters(leg.node_ids)) for leg in cfg.legs]

    def client() -> None:
        deadline = time.monotonic() + 10.0
        while not path.exists() and time.monotonic() < deadline:
            time.sleep(0.01)
        with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as sock:
            sock.connect(str(path))
            time.sleep(CONNECTION_LIFETIME_S * 0.6)
            sock.sendall(b"status\n")
            sock.settimeout(5.0)
            with contextlib.suppress(OSError):
                answers.append(sock.recv(65536))

    thread = threading.Thread(target=client)
    thread.start()
    t0 = time.monotonic()
    try:
        with Emulator(cfg, sc, net.factory, lockstep=True):
            rc = runner.run(cfg, sc, runner.RunOptions(seconds=30.0, arm=True, lockstep=True,
                                                       control_socket=path), buses=buses)
    finally:
        thread.join()
        for bus in buses:
            bus.close()
    wall_s = time.monotonic() - t0
    assert rc == 0
    assert answers and answers[0].startswith(b"{"), (answers, f"30 s run in {wall_s:.1f} s")
