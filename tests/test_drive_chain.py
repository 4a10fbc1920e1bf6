"""The daemon on CiA 402 drives and ODrive axes: the full chain in one process, in lock-step
(and once in real time).

The robot configs ``configs/ccub-cia402.toml`` and ``configs/ccub-odrive.toml`` put every leg
on its drives' protocol; the daemon's cycle runs them through their links
(:mod:`drivers.drive`), the emulator plays the drives (:mod:`sim_joints.drive_boards`). What a
user sees: the demo's run tracks as on the project's own boards, the drives are armed and
disarmed to their safe state, a drive's fault is the daemon's with the drive's own words.
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from drivers import cia402, odrive
from drivers import protocol as p
from drivers.bus import InProcessNetwork
from drivers.drive import LinkState
from sim_joints.cia402_drive import Cia402Drive
from sim_joints.emulator import Emulator
from sim_joints.odrive_axis import OdriveAxis
from sim_joints.testing import inject
from tdarc_hil.analysis.record import phase_metrics
from tdarc_hil.base.errors import ConfigError
from tdarc_hil.base.resources import config_path
from tdarc_hil.loop.daemon import Daemon, DaemonState, FaultReason
from tdarc_hil.loop.timing import SimulatedClock
from tdarc_hil.model.config import BusInterface, RobotConfig, load_robot, read_toml, robot_from_dict
from tdarc_hil.model.scenario import Scenario
from tdarc_hil.service.inprocess import run_in_process
from tdarc_hil.service.session import leg_filters

PROTOCOLS = ("cia402", "odrive")
#: Cycles an arm, a disarm or a clear may take: an ODrive axis reports its state in its
#: heartbeat, every 100 ms (a CiA 402 drive's statusword comes in the cycle's SYNC)
ARM_CYCLES = 250


def state(d: Daemon) -> DaemonState:
    """The daemon's state now (a call: no narrowing carried past the steps that change it)."""
    return d.state


def robot(protocol: str) -> RobotConfig:
    return load_robot(config_path(f"ccub-{protocol}.toml"))


def s1_slow() -> Scenario:
    return Scenario.load(config_path("scenarios/s1-slow.toml"))


@pytest.mark.slow
@pytest.mark.parametrize("protocol", PROTOCOLS)
def test_s1_slow_tracks_as_on_the_projects_own_boards(protocol: str) -> None:
    cfg = robot(protocol)
    assert {leg.protocol for leg in cfg.legs} == {protocol}
    run = run_in_process(cfg, s1_slow(), 3.0)
    d = run.daemon
    assert d.fault is None
    assert [s for _, s, _ in d.state_changes] == [DaemonState.ARMED, DaemonState.RUNNING,
                                                 DaemonState.DISARMED]
    for leg in d.legs:
        assert leg.link is not None and leg.link.protocol == protocol
        c = leg.counters
        # every joint's sample of every cycle (an ODrive bus's first period comes with the
        # master's first commands: one cycle without estimates)
        assert c.state_frames >= 3 * 3000 - 3, c
        assert c.decode_errors == 0
    (hung,) = phase_metrics(run.recorder, s1_slow())
    for name, m in hung.joints.items():
        # the project's own boards: 0.033-0.044 deg RMS over these first seconds, 0.025-0.032
        # over the 30 s run (docs/commissioning.md, "Other drives")
        assert m.rms_error_deg < 0.1, (name, m)
        assert 0.5 < m.rms_tau_nm < 20.0, (name, m)  # the drives really hold the legs up


class Chain:
    """The daemon and the emulator of one drive config on an in-process network, stepped by
    hand (what ``run_in_process`` does, with the emulator's drives in reach)."""

    def __init__(self, cfg: RobotConfig) -> None:
        tag = f"chain{id(self)}"
        self.cfg = cfg = cfg.with_interface(BusInterface.VIRTUAL).with_channels(
            [f"{tag}-{leg.name}" for leg in cfg.legs])
        net = InProcessNetwork()
        self.buses = [net.open(leg.channel, filters=leg_filters(leg)) for leg in cfg.legs]
        self.emulator = Emulator(cfg, s1_slow(), net.factory, lockstep=True, seed=0)
        self.emulator.__enter__()
        self.daemon = Daemon(cfg, s1_slow(), self.buses, SimulatedClock())

    def run(self, cycles: int) -> None:
        for _ in range(cycles):
            self.daemon.step()

    def drives(self, leg: int = 0) -> list[Any]:
        return list(self.emulator.core.ports[leg].drives)

    def close(self) -> None:
        self.emulator.__exit__(None, None, None)
        for bus in self.buses:
            bus.close()


@pytest.fixture(params=PROTOCOLS)
def chain(request: pytest.FixtureRequest) -> Iterator[Chain]:
    c = Chain(robot(request.param))
    yield c
    c.close()


def _drives_enabled(chain: Chain) -> list[bool]:
    out = []
    for drive in chain.drives(0) + chain.drives(1):
        if isinstance(drive, Cia402Drive):
            out.append(drive.state is cia402.DriveState.OPERATION_ENABLED)
        else:
            assert isinstance(drive, OdriveAxis)
            out.append(drive.state is odrive.AxisState.CLOSED_LOOP_CONTROL)
    return out


def test_arm_runs_and_disarm_leaves_every_drive_safe(chain: Chain) -> None:
    d = chain.daemon
    chain.run(20)
    assert state(d) is DaemonState.DISARMED and d.fault is None
    assert _drives_enabled(chain) == [False] * 6
    assert d.request("arm")["ok"]
    chain.run(ARM_CYCLES)
    assert state(d) is DaemonState.RUNNING
    assert _drives_enabled(chain) == [True] * 6
    assert all(leg.link is not None and leg.link.state is LinkState.ARMED for leg in d.legs)
    chain.run(500)
    assert any(abs(tau) > 0.5 for tau in chain.emulator.core.tau)  # holding the legs up
    assert d.request("disarm")["ok"]
    chain.run(ARM_CYCLES)
    assert state(d) is DaemonState.DISARMED
    assert _drives_enabled(chain) == [False] * 6
    for drive in chain.drives(0) + chain.drives(1):
        assert drive.motor_torque() == 0.0
        if isinstance(drive, Cia402Drive):  # quick stop, then disable voltage
            assert drive.state is cia402.DriveState.SWITCH_ON_DISABLED
        else:
            assert drive.state is odrive.AxisState.IDLE
    assert all(leg.link is not None and leg.link.state is LinkState.DISARMED for leg in d.legs)
    # and it arms again
    assert d.request("arm")["ok"]
    chain.run(ARM_CYCLES)
    assert state(d) is DaemonState.RUNNING
    # one period of the emulator per cycle, arming and disarming included (an ODrive bus's
    # first comes with the master's first commands, in its second cycle)
    first = 1 if chain.cfg.legs[0].protocol == "odrive" else 0
    assert chain.emulator.core.stats.lockstep_periods == d.cycle - first


#: What the daemon's fault says of an over-current of the right knee, per protocol.
_OVER_CURRENT = {"cia402": "right joint 1 (CiA 402 node 2): EMCY 0x2310 continuous over-current",
                 "odrive": "right joint 1 (ODrive node 2): axis error 0x00001000"
                           " (CURRENT_LIMIT_VIOLATION)"}


def test_a_drive_fault_is_the_daemons_with_the_drives_message(chain: Chain) -> None:
    d = chain.daemon
    protocol = chain.cfg.legs[0].protocol
    chain.run(20)
    assert d.request("arm")["ok"]
    chain.run(ARM_CYCLES + 100)
    assert state(d) is DaemonState.RUNNING
    inject(chain.emulator, "fault_frame", "r_knee", code=int(p.FaultCode.OVER_CURRENT))
    chain.run(ARM_CYCLES)  # (an ODrive axis's error comes in its heartbeat)
    assert state(d) is DaemonState.FAULT
    assert d.fault is not None and d.fault.reason is FaultReason.BOARD_FAULT
    assert _OVER_CURRENT[protocol] in d.fault.message
    chain.run(30)
    # every drive in its safe state: the faulted one in FAULT (CiA 402) or IDLE with its
    # error (ODrive), the others quick-stopped to switch on disabled, or IDLE
    assert _drives_enabled(chain) == [False] * 6
    assert all(drive.motor_torque() == 0.0 for drive in chain.drives(0) + chain.drives(1))
    knee = chain.drives(0)[1]
    if isinstance(knee, Cia402Drive):
        assert knee.state is cia402.DriveState.FAULT
        assert {drive.state for drive in chain.drives(0) if drive is not knee} == {
            cia402.DriveState.SWITCH_ON_DISABLED}
    else:
        assert knee.state is odrive.AxisState.IDLE and knee.error
    # arm is refused until clear; clear resets the drive and the daemon arms again
    assert not d.request("arm")["ok"]
    chain.emulator.injector.clear()
    assert d.request("clear")["ok"]
    chain.run(ARM_CYCLES)
    assert state(d) is DaemonState.DISARMED
    assert d.request("arm")["ok"], d.status()
    chain.run(ARM_CYCLES)
    assert state(d) is DaemonState.RUNNING
    assert _drives_enabled(chain) == [True] * 6


def test_an_implausible_drive_sample_is_refused_as_a_boards(chain: Chain) -> None:
    # the plausibility bounds of [safety] hold for a drive's samples: a knee position far
    # beyond its range, reported by the drive, faults the daemon naming joint and bound
    d = chain.daemon
    chain.run(20)
    knee = chain.drives(0)[1]
    knee.set_joint_state(-3.0, 0.0)
    original = knee.set_joint_state
    knee.set_joint_state = lambda q, dq: original(-3.0, dq)  # every later sample too
    chain.run(5)
    assert state(d) is DaemonState.FAULT
    assert d.fault is not None and d.fault.reason is FaultReason.IMPLAUSIBLE_FEEDBACK
    assert "joint 'r_knee'" in d.fault.message
    assert "outside [-2, 0.05] rad by more than its margin 0.1 rad" in d.fault.message


# --------------------------------------------------------------------------------------
# config errors of a drive leg
# --------------------------------------------------------------------------------------


def _with(protocol: str, change: Any) -> dict[str, Any]:
    doc = read_toml(config_path(f"ccub-{protocol}.toml"))
    change(doc["legs"][0])
    return doc


def _load(doc: dict[str, Any]) -> RobotConfig:
    return robot_from_dict(doc, "robot.toml")


@pytest.mark.parametrize(("protocol", "change", "message"), [
    pytest.param("cia402", lambda leg: leg.update(protocol="canopen"),
                 'robot.toml: legs[0].protocol = "canopen": must be one of tdarc, cia402,'
                 ' odrive', id="unknown"),
    pytest.param("cia402", lambda leg: leg.pop("cia402"),
                 "legs[0].cia402", id="table-missing"),
    pytest.param("cia402", lambda leg: leg["cia402"].update(node_ids=[1, 2, 200]),
                 "legs[0].cia402.node_ids", id="node-id-range"),
    pytest.param("cia402", lambda leg: leg["cia402"].update(rated_torque_nm=[0.128, 0.0, 0.1]),
                 "legs[0].cia402.rated_torque_nm", id="rated-torque"),
    pytest.param("cia402", lambda leg: leg["cia402"].update(gear_ratio=[100.0, -1.0, 100.0]),
                 "legs[0].cia402.gear_ratio", id="gear-ratio"),
    pytest.param("cia402", lambda leg: leg["cia402"].update(mapping="fat"),
                 'legs[0].cia402.mapping = "fat": must be one of lean, full', id="mapping"),
    pytest.param("cia402", lambda leg: leg["cia402"].update(heartbeat="x"),
                 "legs[0].cia402", id="unknown-key"),
    pytest.param("cia402", lambda leg: leg["joints"][0].update(node_id=1),
                 "legs[0].joints[0].node_id = 1: a cia402 leg's node ids are its"
                 " [legs.cia402] node_ids", id="joint-node-id"),
    pytest.param("odrive", lambda leg: leg.update(cia402={"node_ids": [1, 2, 3]}),
                 "legs[0].cia402", id="other-protocols-table"),
    pytest.param("odrive", lambda leg: leg["odrive"].update(node_ids=[1, 2, 64]),
                 "legs[0].odrive.node_ids", id="odrive-node-range"),
    pytest.param("odrive", lambda leg: leg["odrive"].update(watchdog_timeout_s=0.002),
                 "legs[0].odrive.watchdog_timeout_s = 0.002", id="watchdog"),
    pytest.param("odrive", lambda leg: leg["odrive"].update(encoder_rate_ms=5),
                 "legs[0].odrive.encoder_rate_ms = 5", id="encoder-rate"),
])
def test_a_bad_protocol_key_names_key_value_and_limit(protocol: str, change: Any,
                                                      message: str) -> None:
    with pytest.raises(ConfigError) as err:
        _load(_with(protocol, change))
    assert message in str(err.value)


def test_the_error_texts_of_protocol_keys() -> None:
    # exact where a user reads them first
    cases = [
        (_with("cia402", lambda leg: leg["cia402"].update(node_ids=[1, 2, 200])),
         "node id 200 out of range [1, 127]"),
        (_with("odrive", lambda leg: leg["odrive"].update(watchdog_timeout_s=0.002)),
         "below three control periods (0.003 s)"),
        (_with("cia402", lambda leg: leg["cia402"].update(rated_torque_nm=[0.128, 0.0, 0.1])),
         "(0, 1000]"),
    ]
    for doc, text in cases:
        with pytest.raises(ConfigError) as err:
            _load(doc)
        assert text in str(err.value), str(err.value)


def test_a_drive_config_over_the_bus_load_limit_is_refused_before_any_bus() -> None:
    from tdarc_hil.service.runner import check_startup

    doc = _with("cia402", lambda leg: leg["cia402"].update(mapping="full"))
    with pytest.raises(ConfigError) as err:
        check_startup(_load(doc))
    assert "bus can0 (cia402): 103.2 % > limit 80 % (1032 bits worst case" in str(err.value)
    check_startup(robot("cia402"))  # the lean mapping fits
    check_startup(robot("odrive"))


def test_the_drive_configs_are_ccub_but_for_the_legs_protocol() -> None:
    base = load_robot(config_path("ccub.toml"))
    for protocol in PROTOCOLS:
        cfg = robot(protocol)
        assert cfg.joint_names == base.joint_names
        for leg, own in zip(cfg.legs, base.legs, strict=True):
            assert leg.node_ids == own.node_ids == (1, 2, 3)
            assert [(j.tau_max_nm, j.q_min_rad, j.q_max_rad) for j in leg.joints] == [
                (j.tau_max_nm, j.q_min_rad, j.q_max_rad) for j in own.joints]
        # (an ODrive axis says it is armed in its heartbeat: a longer arm timeout)
        safety = dataclasses.replace(cfg.safety, arm_timeout_s=base.safety.arm_timeout_s)
        assert (cfg.controller, safety, cfg.plant) == (base.controller, base.safety,
                                                       base.plant)
    cia = robot("cia402").legs[0].drive
    assert isinstance(cia, cia402.Cia402Config)
    # one LSB of target torque at the joint, N m: 100 x 128 mN m / 1000
    assert math.isclose(cia.torque_lsb_nm(0), 0.0128)
    assert Path(config_path("ccub-odrive.toml")).is_file()


# --------------------------------------------------------------------------------------
# the set-up of real CiA 402 drives before the loop (canopen), against the emulated ones
# --------------------------------------------------------------------------------------


def test_the_run_sets_up_each_cia402_drive_by_canopen_before_the_loop() -> None:
    from sim_joints.drive_boards import drives_for
    from tdarc_hil.service.drive_setup import set_up_drives
    from tests.helpers.drivebus import DrivePump

    cfg = robot("cia402")
    cfg = cfg.with_interface(BusInterface.VIRTUAL).with_channels(
        [f"setup{id(cfg)}-{leg.name}" for leg in cfg.legs])
    drives = []
    pumps = []
    try:
        for leg in cfg.legs:
            assert isinstance(leg.drive, cia402.Cia402Config)
            here = drives_for(leg.drive, [j.tau_max_nm for j in leg.joints])
            drives += here
            pumps.append(DrivePump(leg.channel, here))
        set_up_drives(cfg)
    finally:
        for pump in pumps:
            pump.close()
    for drive in drives:
        assert isinstance(drive, Cia402Drive)
        assert drive.nmt is cia402.NmtState.OPERATIONAL
        assert drive.state is cia402.DriveState.SWITCH_ON_DISABLED  # arming is the link's
        assert drive.value(cia402.MODES_OF_OPERATION) == cia402.MODE_CST
        assert (drive.value(cia402.INTERPOLATION_PERIOD, 1),
                drive.value(cia402.INTERPOLATION_PERIOD, 2) & 0xFF) == (1, 0xFD)  # 1 x 10^-3 s
        assert drive.value(cia402.PRODUCER_HEARTBEAT) == 100
        assert drive.value(0x1600, 0) == 1 and drive.value(0x1600, 1) == 0x60710010


@pytest.mark.slow
@pytest.mark.parametrize("protocol", PROTOCOLS)
def test_a_real_time_run_sets_up_arms_tracks_and_disarms_the_emulated_drives(
        protocol: str, tmp_path: Path) -> None:
    """``tdarc-hil run``'s real-time path against the real-time emulator on python-can's
    virtual bus, as against a robot: the CiA 402 drives start as after power-on and the run
    sets them up by canopen over the bus before its loop; then armed, RUNNING on the wall
    clock, the legs held up and tracked, disarmed to each drive's safe state at the end."""
    from tdarc_hil.service import runner
    from tests.helpers.configs import relaxed_config

    cfg = load_robot(relaxed_config(tmp_path, config_path(f"ccub-{protocol}.toml")))
    cfg = cfg.with_interface(BusInterface.VIRTUAL).with_channels(
        [f"rt{protocol}{id(tmp_path)}-{leg.name}" for leg in cfg.legs])
    summary_path = tmp_path / "summary.json"
    with Emulator(cfg, s1_slow(), lockstep=False) as emu:
        drives: list[Any] = [drive for port in emu.core.ports for drive in port.drives]
        if protocol == "cia402":  # nothing set up yet: the run's canopen set-up does it
            assert cia402.NmtState.OPERATIONAL not in {d.nmt for d in drives}
        rc = runner.run(cfg, s1_slow(), runner.RunOptions(
            seconds=1.5, arm=True, summary_path=summary_path))
        time.sleep(0.3)  # the disarm's last state changes reach the drives
        stats = emu.stats
    s = json.loads(summary_path.read_text())
    assert rc == 0 and s["faults"] == [], s["faults"]
    assert [c["state"] for c in s["state_changes"]] == ["ARMED", "RUNNING", "DISARMED"]
    running = s["tracking"]["running_cycles"]
    assert running > 1000, running  # of 1500 periods; the arming takes the rest
    for joint, m in s["tracking"]["joints"].items():
        assert m["rms_tau_nm"] > 0.5, (joint, m)  # the drives hold the legs up
        if protocol == "cia402":
            # lock-step: under 0.1 deg. On the wall clock, one process, idle host: 0.035-0.052
            # deg over 3 s (measured); with other work on both cores the loop holds commands
            # and goes unstable (ankles 8-12 deg RMS), every protocol: not a test's load
            assert m["rms_error_deg"] < 0.5, (joint, m)
        # ODrive's estimates come on the axis's own timer, not on a SYNC: 0.08-0.19 deg over
        # 3 s on an idle host, but once 0.80 deg at the right ankle (15.6 N m RMS, the loop
        # near its limit) on a CI-equivalent run: its real-time tracking is a finding
        # (docs/commissioning.md), not a bound here
    assert stats.rx_decode_errors == 0, stats  # (an overrun at start-up is the host's)
    for drive in drives:
        assert drive.motor_torque() == 0.0
        if isinstance(drive, Cia402Drive):
            assert drive.nmt is cia402.NmtState.OPERATIONAL  # set up over the bus
            assert drive.value(cia402.MODES_OF_OPERATION) == cia402.MODE_CST
            # the shutdown's quick stop (its last frame; the disarm request would go on to
            # SWITCH_ON_DISABLED)
            assert drive.state is cia402.DriveState.QUICK_STOP_ACTIVE
        else:
            assert isinstance(drive, OdriveAxis)
            assert drive.state is odrive.AxisState.IDLE
