"""The session shell: what it opens, and the order it closes in on every way out."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest

from drivers import protocol as p
from drivers.bus import CanBus
from tdarc_hil.base.errors import TdarcError
from tdarc_hil.loop.daemon import DaemonState
from tdarc_hil.loop.timing import SimulatedClock
from tdarc_hil.model.config import RobotConfig
from tdarc_hil.service.ctlsocket import ControlServer
from tdarc_hil.service.session import Session, open_buses
from tdarc_hil.telemetry.recording import read_run
from tdarc_hil.telemetry.sink import TelemetryOptions, TelemetrySink
from tests.helpers.peers import ScriptedBoards
from tests.helpers.robot import scenario, virtual_robot


def logged_buses(log: list[str], fail_on_leg: int | None = None
                 ) -> Callable[[RobotConfig], list[CanBus]]:
    """:func:`open_buses`, each bus's close written into ``log``; optionally the opening of
    one leg's bus fails (after the others opened)."""

    def open_logged(cfg: RobotConfig) -> list[CanBus]:
        buses = open_buses(cfg)
        for i, bus in enumerate(buses):
            close = bus.close

            def logged(close: Callable[[], None] = close, i: int = i) -> None:
                log.append(f"bus {i} closed")
                close()

            bus.close = logged  # type: ignore[method-assign]
        if fail_on_leg is not None:
            for bus in buses:
                bus.close()
            raise TdarcError(f"leg {fail_on_leg}: no such interface")
        return buses

    return open_logged


def started_sink(cfg: RobotConfig, path: Path, log: list[str]) -> TelemetrySink:
    sink = TelemetrySink.start(cfg, scenario(), TelemetryOptions(publish=False, record_path=path),
                               lockstep=True)
    close = sink.close

    def logged(timeout_s: float = 30.0) -> dict[str, Any]:
        log.append("telemetry closed")
        return close(timeout_s)

    sink.close = logged  # type: ignore[method-assign]
    return sink


def test_an_exception_in_the_run_leaves_the_robot_safe_then_closes_all_telemetry_last(
        tmp_path: Path) -> None:
    cfg = virtual_robot()
    boards = ScriptedBoards.open(cfg)
    log: list[str] = []
    sink = started_sink(cfg, tmp_path / "run.mcap", log)
    sock = tmp_path / "ctl.sock"
    session = Session(cfg, scenario(), SimulatedClock(), open_buses=logged_buses(log),
                      telemetry=sink, control=sock, lockstep_reply_timeout_s=0.002)
    try:
        with pytest.raises(RuntimeError, match="boom"), session:
            for k in range(3):
                boards.reply(k)
                session.daemon.step()
            assert session.daemon.request("arm")["ok"]
            for k in range(3, 6):
                boards.reply(k)
                session.daemon.step()
            assert session.daemon.state is DaemonState.ARMED
            raise RuntimeError("boom")
        # the last frames on every bus: zero, disabled torque, then DISARM
        for frames in boards.drain():
            torque, disarm = frames[-2:]
            assert isinstance(torque, p.TorqueFrame)
            assert torque.tau_nm == (0.0, 0.0, 0.0) and not torque.enable
            assert isinstance(disarm, p.CommandFrame) and disarm.command is p.Command.DISARM
    finally:
        boards.close()
    # buses closed once the frames were out, the control socket gone, telemetry last
    assert log == ["bus 0 closed", "bus 1 closed", "telemetry closed"]
    assert not sock.exists() and all(bus.closed for bus in session.buses)
    assert not sink.status()["worker_alive"]
    run = read_run(tmp_path / "run.mcap")  # drained: the shutdown is in the file, complete
    assert run.complete and run.lost == ""
    assert [c["state"] for c in run.state_changes] == ["ARMED", "DISARMED"]
    assert run.state_changes[-1]["why"] == "shutdown"
    assert session.telemetry_stats["cycles_read"] == 6


def test_a_start_up_that_fails_half_way_closes_what_it_had_opened(tmp_path: Path) -> None:
    cfg = virtual_robot()
    log: list[str] = []
    sock = tmp_path / "ctl.sock"
    # the control socket is in use: after the buses opened, before any telemetry starts
    with ControlServer(sock):
        sink = started_sink(cfg, tmp_path / "run.mcap", log)
        session = Session(cfg, scenario(), SimulatedClock(), open_buses=logged_buses(log),
                          telemetry=sink, control=sock)
        with pytest.raises(TdarcError, match="is in use: is another daemon running"), session:
            pytest.fail("entered a session whose control socket is taken")
    assert log == ["bus 0 closed", "bus 1 closed", "telemetry closed"]
    assert not sink.status()["worker_alive"]
    # a bus that does not open: the handed-over telemetry is closed all the same
    log.clear()
    sink = started_sink(cfg, tmp_path / "run2.mcap", log)
    session = Session(cfg, scenario(), SimulatedClock(), telemetry=sink,
                      open_buses=logged_buses(log, fail_on_leg=1))
    with pytest.raises(TdarcError, match="leg 1: no such interface"), session:
        pytest.fail("entered a session without its buses")
    assert log == ["bus 0 closed", "bus 1 closed", "telemetry closed"]
    with pytest.raises(RuntimeError, match="enter it first"):
        _ = session.daemon


def test_the_callers_buses_and_control_server_are_used_not_closed(tmp_path: Path) -> None:
    cfg = virtual_robot()
    buses = open_buses(cfg)
    try:
        with ControlServer(tmp_path / "ctl.sock") as server:
            with Session(cfg, scenario(), SimulatedClock(), buses=buses, control=server,
                         lockstep_reply_timeout_s=0.002) as s:
                s.daemon.step()
                assert server.handler is not None
                assert server.handler("status")["state"] == "DISARMED"
            assert not any(bus.closed for bus in buses)
            assert (tmp_path / "ctl.sock").exists()
    finally:
        for bus in buses:
            bus.close()
