"""CiA 402 drives and ODrive axes over real SocketCAN: ``tdarc-hil run`` and ``sim-joints`` (in
lock-step, and on the wall clock) as separate processes on the two vcan buses, with the protocol's
configs (``configs/ccub-cia402.toml``, ``configs/ccub-odrive.toml``), the traffic captured by
``candump`` and read by each protocol's own decoder (CiA 402: ``drivers.cia402.describe_frame``;
ODrive: its DBC through cantools).

Run with ``python -m harness.vcan -- -m vcan -k drives``.
"""

from __future__ import annotations

import json
import signal
from pathlib import Path
from typing import Any

import cantools
import pytest

from drivers import cia402, odrive
from tdarc_hil.base.resources import config_path
from tests.helpers.configs import relaxed_config
from tests.helpers.vcan import VCAN0, VCAN1, Procs, stop_candump, wait_running

pytestmark = [pytest.mark.vcan, pytest.mark.slow, pytest.mark.timeout(900)]

ODRIVE_DBC = Path(__file__).resolve().parents[2] / "drivers" / "odrive.dbc"


def _run(procs: Procs, tmp_path: Path, protocol: str, seconds: float) -> tuple[
        dict[str, Any], list[Any]]:
    config = str(config_path(f"ccub-{protocol}.toml"))
    dump = procs.candump()
    procs.emulator("--lockstep", "--config", config)
    summary_path = tmp_path / "summary.json"
    daemon = procs.daemon("--config", config, "--lockstep", "--arm", "--seconds", str(seconds),
                          "--summary", str(summary_path))
    assert daemon.wait(600) == 0, daemon.text()
    frames = stop_candump(dump)
    summary = json.loads(summary_path.read_text())
    assert summary["faults"] == [], summary["faults"]
    assert [c["state"] for c in summary["state_changes"]] == ["ARMED", "RUNNING", "DISARMED"]
    for joint, m in summary["tracking"]["joints"].items():
        assert m["rms_error_deg"] < 0.1, (joint, m)
    return summary, frames


def test_cia402_drives_lockstep_over_vcan(procs: Procs, tmp_path: Path) -> None:
    seconds = 3.0
    cycles = round(seconds * 1000)
    summary, frames = _run(procs, tmp_path, "cia402", seconds)
    for channel, leg in ((VCAN0, "right"), (VCAN1, "left")):
        on_bus = [f for f in frames if f.channel == channel]
        ids = [f.can_id for f in on_bus]
        assert ids.count(cia402.SYNC_ID) == cycles
        for node in (1, 2, 3):
            assert ids.count(cia402.TPDO1_BASE + node) == cycles  # one answer per SYNC
            assert ids.count(cia402.RPDO1_BASE + node) >= cycles  # a torque per cycle
        texts = [cia402.describe_frame(f.can_id, f.data) for f in on_bus]
        assert not [t for t in texts if t.startswith(("malformed", "not a CiA 402"))]
        # the arming on the wire: each drive walked to OPERATION_ENABLED by SDO; the
        # shutdown's quick stop at the end (the loop ends there, the drive holds zero torque
        # in QUICK STOP ACTIVE)
        for node in (1, 2, 3):
            writes = [t for t in texts if t.startswith(f"SDO request node {node}: write"
                                                       " 0x6040.0 controlword")]
            assert [w.rsplit("= ", 1)[1] for w in writes] == ["0x0006", "0x0007", "0x000f",
                                                              "0x0002"], writes
        counters = summary["legs"][leg]["counters"]
        assert counters["decode_errors"] == 0
        assert counters["state_frames"] >= 3 * (cycles - 2)


def test_odrive_axes_lockstep_over_vcan(procs: Procs, tmp_path: Path) -> None:
    seconds = 3.0
    cycles = round(seconds * 1000)
    summary, frames = _run(procs, tmp_path, "odrive", seconds)
    db: Any = cantools.database.load_file(str(ODRIVE_DBC))
    for channel, leg in ((VCAN0, "right"), (VCAN1, "left")):
        on_bus = [f for f in frames if f.channel == channel]
        ids = [f.can_id for f in on_bus]
        for node in (1, 2, 3):
            torque = odrive.message_id(node, odrive.Cmd.SET_INPUT_TORQUE)
            assert ids.count(torque) >= cycles  # every cycle, zeros while not armed
            estimates = odrive.message_id(node, odrive.Cmd.GET_ENCODER_ESTIMATES)
            assert ids.count(estimates) >= cycles - 2
            set_state = odrive.message_id(node, odrive.Cmd.SET_AXIS_STATE)
            states = [int(db.decode_message(f.can_id, f.data, decode_choices=False)
                          ["Axis_Requested_State"])
                      for f in on_bus if f.can_id == set_state]
            # arm: closed loop; the end: IDLE (the disarm, then the shutdown's)
            assert states[0] == odrive.AxisState.CLOSED_LOOP_CONTROL, states
            assert states[-1] == odrive.AxisState.IDLE, states
        # every frame on the wire is one of the DBC's, decoded as the codec decodes it
        for f in on_bus:
            decoded = db.decode_message(f.can_id, f.data, decode_choices=False)
            if f.can_id & 0x1F == odrive.Cmd.GET_ENCODER_ESTIMATES:
                ours = odrive.parse_encoder_estimates(f.can_id, f.data)
                assert decoded["Pos_Estimate"] == pytest.approx(ours.pos_turns, rel=1e-6)
        counters = summary["legs"][leg]["counters"]
        assert counters["decode_errors"] == 0


def test_cia402_drives_set_up_and_armed_in_real_time_over_vcan(procs: Procs,
                                                               tmp_path: Path) -> None:
    """``tdarc-hil run`` and ``sim-joints`` on the wall clock, as on a robot: the CiA 402
    drives start as after power-on and the run sets them up by canopen over the bus before its
    loop (on the wire: every drive to pre-operational, its objects written, started, before
    the first SYNC), then arms them over the bus: each drive's statusword read by SDO (the
    set-up's TPDO2 went to canopen's connection), then the controlwords of ARM_STEPS; every
    SYNC answered.

    The run is stopped once RUNNING. Inside UML the loop runs one period in three or four at
    250 Hz (docs/reliability.md), where the legs' closed loop is not stable (a CiA 402 run
    faulted IMPLAUSIBLE_FEEDBACK after a second, once in three runs; ODrive axes, whose
    estimates come on their own timer, in both of two): the tracking in real time is judged
    natively, in one process (``tests/test_drive_chain.py``)."""
    cfg = relaxed_config(tmp_path, config_path("ccub-cia402.toml"))
    dump = procs.candump()
    procs.emulator("--config", str(cfg))
    summary_path = tmp_path / "summary.json"
    daemon = procs.daemon("--config", str(cfg), "--arm", "--summary", str(summary_path))
    wait_running(daemon)  # armed over the bus: every drive in OPERATION ENABLED
    daemon.popen.send_signal(signal.SIGTERM)
    assert daemon.wait(120) == 0, daemon.text()
    frames = stop_candump(dump)
    s = json.loads(summary_path.read_text())
    print(f"\nCiA 402 in real time over vcan: {s['cycle']} cycles, {s['overruns']} overruns,"
          f" {s['skipped_periods']} skipped, faults {s['faults']}")
    assert [c["state"] for c in s["state_changes"]][:2] == ["ARMED", "RUNNING"]
    for channel in (VCAN0, VCAN1):
        on_bus = [f for f in frames if f.channel == channel]
        texts = [cia402.describe_frame(f.can_id, f.data) for f in on_bus]
        first_sync = texts.index("SYNC")
        setup, loop = texts[:first_sync], texts[first_sync:]
        for node in (1, 2, 3):
            assert f"NMT pre-operational node {node}" in setup, setup
            assert f"NMT start node {node}" in setup, setup
            assert any(t.startswith(f"SDO request node {node}: write 0x6060.0") for t in
                       setup), setup
            steps = [t.split(": ", 1)[1] for t in loop
                     if t.startswith(f"SDO request node {node}: ")]
            assert steps[:4] == ["read 0x6041.0 statusword",
                                 "write 0x6040.0 controlword = 0x0006",
                                 "write 0x6040.0 controlword = 0x0007",
                                 "write 0x6040.0 controlword = 0x000f"], steps
        syncs = texts.count("SYNC")
        for node in (1, 2, 3):  # every SYNC answered (the last ones may be cut off)
            answers = sum(f.can_id == cia402.TPDO1_BASE + node for f in on_bus)
            assert syncs - 3 <= answers <= syncs, (node, answers, syncs)
