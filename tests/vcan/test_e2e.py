"""End to end over real SocketCAN: ``tdarc-hil run`` and ``sim-joints`` as separate processes on
two vcan buses, one per leg, with the traffic captured by ``candump`` and read through the DBC.

Run with ``python -m harness.vcan`` (User-Mode Linux where the kernel has no CAN). Timing
inside UML is coarse (one CPU, millisecond wake-ups), so the real-time tests use a config with
relaxed overrun and staleness limits and report, rather than assert, the loop's timing.
"""

from __future__ import annotations

import json
import math
import os
import re
import signal
import subprocess
import time
from pathlib import Path
from typing import Any

import cantools
import pytest

from drivers import protocol as p
from tdarc_hil.service.ctlsocket import request
from tdarc_hil.telemetry.recording import read_run
from tests.helpers.configs import IN_UML, WATCHDOG_S, relaxed_config, variant
from tests.helpers.vcan import (
    DBC,
    VCAN0,
    VCAN1,
    Proc,
    Procs,
    stop_candump,
    wait_running,
    wait_state,
)

pytestmark = [pytest.mark.vcan, pytest.mark.slow, pytest.mark.timeout(900)]


def test_lockstep_s1_slow_tracks_with_every_cycles_frames_on_the_wire(
    procs: Procs, tmp_path: Path
) -> None:
    seconds = 10.0
    cycles = round(seconds * 1000)
    dump = procs.candump()
    procs.emulator("--lockstep")
    summary_path = tmp_path / "summary.json"
    mcap = tmp_path / "run.mcap"
    daemon = procs.daemon("--lockstep", "--arm", "--seconds", str(seconds), "--summary",
                          str(summary_path), "--control-socket", str(tmp_path / "ctl.sock"),
                          "--record", str(mcap))
    assert daemon.wait(600) == 0, daemon.text()
    frames = stop_candump(dump)
    summary = json.loads(summary_path.read_text())
    recorded = read_run(mcap)
    assert recorded.complete, recorded.lost

    assert summary["faults"] == []
    assert [c["state"] for c in summary["state_changes"]] == ["ARMED", "RUNNING", "DISARMED"]
    tracking = summary["tracking"]
    assert tracking["running_cycles"] >= cycles - 5
    for joint, m in tracking["joints"].items():
        assert m["rms_error_deg"] < 0.1, (joint, m)
        assert m["max_abs_error_deg"] < 0.5, (joint, m)

    db: Any = cantools.database.load_file(str(DBC))
    for channel in (VCAN0, VCAN1):
        on_bus = [f for f in frames if f.channel == channel]
        ids = [f.can_id for f in on_bus]
        assert ids.count(p.SYNC_ID) == cycles
        assert ids.count(p.TORQUE_BASE) == cycles + 1  # + the shutdown frame
        for node in (1, 2, 3):
            assert ids.count(p.STATE_BASE + node) == cycles
        counters = summary["legs"]["right" if channel == VCAN0 else "left"]["counters"]
        assert counters["state_frames"] == 3 * cycles
        assert counters["missed_replies"] == 0 and counters["decode_errors"] == 0
        # every frame on the wire is one of the contract's, and the DBC reads it as the codec
        for f in on_bus:
            decoded = db.decode_message(f.can_id, f.data, decode_choices=False)
            ours = p.decode(f.can_id, f.data)
            if isinstance(ours, p.TorqueFrame):
                for i, tau in enumerate(ours.tau_nm):
                    assert abs(float(decoded[f"Torque{i}"]) - tau) < 0.0051, (decoded, ours)
            elif isinstance(ours, p.SyncFrame):
                assert decoded["Counter"] == ours.counter
        # every cycle's SYNC counter, in order, then that cycle's torque frame
        syncs = [p.parse_sync(f.can_id, f.data).counter for f in on_bus if f.can_id == p.SYNC_ID]
        assert syncs == [k & 0xFFFF for k in range(cycles)]
        # the wire, read through the DBC, is what the daemon recorded, cycle by cycle
        leg = 0 if channel == VCAN0 else 1
        cols = slice(3 * leg, 3 * leg + 3)
        rec_cycles = recorded.cycles.tolist()
        assert rec_cycles == list(range(cycles))
        tau_rec = recorded.recorder.view("tau")[:, cols]
        q_rec = recorded.recorder.view("q")[:, cols]
        torque = [db.decode_message(f.can_id, f.data, decode_choices=False)
                  for f in on_bus if f.can_id == p.TORQUE_BASE][:cycles]
        # within half a quantum of the wire's scale, plus the recording's float32 rounding
        def f32(x: float) -> float:
            return abs(x) * 2.0**-24 + 1e-12

        for k, msg in enumerate(torque):
            assert msg["Counter8"] == k & 0xFF
            for i in range(3):
                tau = float(tau_rec[k, i])
                assert abs(float(msg[f"Torque{i}"]) - tau) <= 0.0025 + f32(tau), (k, i)
        for node in (1, 2, 3):
            states = [db.decode_message(f.can_id, f.data, decode_choices=False)
                      for f in on_bus if f.can_id == p.STATE_BASE + node]
            for k, msg in enumerate(states):
                assert msg["Counter"] == k & 0xFFFF
                q = float(q_rec[k, node - 1])
                assert abs(float(msg["Position"]) - q) <= 5e-7 + f32(q), (k, node)


def test_real_time_keeps_its_schedule_and_reports_overruns(procs: Procs, tmp_path: Path) -> None:
    """At the robot's 1 kHz everywhere: the schedule is asserted, the timing reported."""
    cfg = variant(tmp_path, ("max_overruns = 20 ", "max_overruns = 499 "), name="ccub-1khz.toml")
    procs.emulator("--config", str(cfg))
    summary_path = tmp_path / "summary.json"
    daemon = procs.daemon("--config", str(cfg), "--arm", "--seconds", "3", "--summary",
                          str(summary_path), "--control-socket", str(tmp_path / "ctl.sock"))
    # inside UML the 1 kHz round trip does not fit: stale feedback faults the run (exit 3)
    assert daemon.wait(120) in ((0, 3) if IN_UML else (0,)), daemon.text()
    s = json.loads(summary_path.read_text())
    print(f"\nreal-time loop over vcan ({'UML' if os.environ.get('TDARC_IN_UML') else 'native'}):"
          f" {s['cycle']} cycles, {s['overruns']} overruns, {s['skipped_periods']} skipped,"
          f" lateness {s['lateness']}, reply latency {s['reply_latency']}")
    print(f"frames: {s['legs']['right']['counters']}")
    # the schedule: cycle numbers follow the wall clock, overruns skip periods, no burst;
    # the last cycle may skip periods too, as many as the run's longest stall (a busy host
    # stalls a UML guest for tens of milliseconds)
    worst = (s["late_cycles"] or {}).get("worst") or {"delay_ms": 0.0}
    assert 3000 <= s["cycle"] <= 3050 + math.ceil(worst["delay_ms"]), worst
    assert s["cycle"] == s["lateness"]["count"] + s["skipped_periods"]
    if not IN_UML:  # natively the round trip fits the period and the robot runs
        assert s["faults"] == [] and "RUNNING" in [c["state"] for c in s["state_changes"]]


def start_running(procs: Procs, tmp_path: Path) -> tuple[Proc, Proc, Path]:
    """candump, the emulator and an armed daemon in real time: (candump, daemon, socket)."""
    cfg = relaxed_config(tmp_path)
    dump = procs.candump()
    procs.emulator("--config", str(cfg))
    sock = tmp_path / "ctl.sock"
    daemon = procs.daemon("--config", str(cfg), "--arm", "--control-socket", str(sock))
    wait_running(daemon)
    return dump, daemon, sock


def test_sigterm_leaves_zero_disabled_torque_and_disarm_last(procs: Procs,
                                                             tmp_path: Path) -> None:
    dump, daemon, _ = start_running(procs, tmp_path)
    time.sleep(1.0)
    daemon.popen.send_signal(signal.SIGTERM)
    assert daemon.wait(30) == 0, daemon.text()
    frames = stop_candump(dump)
    for channel in (VCAN0, VCAN1):
        sent = [p.decode(f.can_id, f.data) for f in frames
                if f.channel == channel and f.can_id in (p.TORQUE_BASE, p.COMMAND_ID)]
        torques = [f for f in sent if isinstance(f, p.TorqueFrame)]
        # the daemon's log says why where these fail (a final frame refused, a fault)
        why = f"{channel}: last frames {sent[-3:]}; daemon log:\n{daemon.text()}"
        assert any(t.enable and any(t.tau_nm) for t in torques), why  # it was really running
        assert isinstance(sent[-2], p.TorqueFrame), why
        assert sent[-2].tau_nm == (0.0, 0.0, 0.0) and not sent[-2].enable, why
        assert isinstance(sent[-1], p.CommandFrame), why
        assert sent[-1].command is p.Command.DISARM, why


def test_sigkill_boards_latch_their_watchdog_and_stop_applying_torque(
    procs: Procs, tmp_path: Path
) -> None:
    dump, daemon, sock = start_running(procs, tmp_path)
    time.sleep(0.3)
    status = request(sock, "status")
    assert status["state"] == "RUNNING", status  # still running, no fault so far
    os.killpg(daemon.popen.pid, signal.SIGKILL)
    daemon.popen.wait()
    time.sleep(5 * WATCHDOG_S + 0.2)  # several watchdog times and heartbeat periods
    frames = stop_candump(dump)
    # a host too busy to run the guest stalls the emulator, which then drops the lost time
    # (counted, and logged when it stops): its boards' clock falls behind the wall clock by it
    emulator = next(proc for proc in procs.procs if proc.name == "sim-joints")
    emulator.popen.send_signal(signal.SIGTERM)
    assert emulator.wait(30) == 0, emulator.text()
    overruns = re.search(r"(\d+) overruns \(([0-9.]+) s dropped\)", emulator.text())
    assert overruns, emulator.text()
    dropped_s = float(overruns[2])
    print(f"\nthe emulator dropped {dropped_s * 1e3:.1f} ms at {overruns[1]} overruns")
    watchdog_s = WATCHDOG_S
    for channel in (VCAN0, VCAN1):
        on_bus = [f for f in frames if f.channel == channel]
        last_torque = max(f.t_s for f in on_bus if f.can_id == p.TORQUE_BASE)
        for node in (1, 2, 3):
            emcy = [f for f in on_bus if f.can_id == p.EMCY_BASE + node and f.t_s > last_torque]
            assert emcy, f"board {node} on {channel} sent no EMCY"
            e = p.parse_emcy(emcy[0].can_id, emcy[0].data)
            assert e.fault is p.FaultCode.WATCHDOG_TIMEOUT
            latency = emcy[0].t_s - last_torque
            print(f"\n{channel} board {node}: watchdog EMCY {latency * 1e3:.1f} ms after the"
                  " last torque frame")
            # the watchdog time plus the board's polling and the guest's scheduling, plus the
            # time the emulator dropped (its clock is behind by that much; 0 on a quiet host)
            assert watchdog_s <= latency + 0.002 and latency < watchdog_s + 0.1 + dropped_s
            beats = [p.parse_heartbeat(f.can_id, f.data) for f in on_bus
                     if f.can_id == p.HEARTBEAT_BASE + node and f.t_s > emcy[0].t_s]
            assert beats and all(b.state is p.BoardState.WATCHDOG_TIMEOUT for b in beats)


def test_interface_down_faults_and_does_not_rearm_when_it_comes_back(
    procs: Procs, tmp_path: Path
) -> None:
    if os.geteuid() != 0:
        pytest.skip("ip link set ... down needs root")
    cfg = relaxed_config(tmp_path)
    procs.emulator("--config", str(cfg))
    sock = tmp_path / "ctl.sock"
    summary_path = tmp_path / "summary.json"
    daemon = procs.daemon("--config", str(cfg), "--arm", "--seconds", "8", "--control-socket",
                          str(sock), "--summary", str(summary_path))
    wait_state(sock, "RUNNING")
    subprocess.run(["ip", "link", "set", VCAN0, "down"], check=True)
    try:
        status = wait_state(sock, "FAULT", 10)
    finally:
        subprocess.run(["ip", "link", "set", VCAN0, "up"], check=True)
    fault = status["fault"]
    assert isinstance(fault, dict)
    assert fault["reason"] == "INTERFACE_DOWN"
    assert f"{VCAN0} is down" in fault["message"]
    time.sleep(1.0)
    assert request(sock, "status")["state"] == "FAULT"  # the link is back: still faulted
    assert daemon.wait(60) == 3  # the run ended with a latched safety fault
    summary = json.loads(summary_path.read_text())
    assert [c["state"] for c in summary["state_changes"]][-1] == "FAULT"
    assert "is down" in daemon.text()
