"""CiA 402 cyclic synchronous torque: the codec, the set-up against the ``canopen`` library
(its RemoteNode as the master of the emulated drive, its LocalNode as the drive of the
master's set-up), and the link's arming, safe states and faults against emulated drives."""

from __future__ import annotations

import itertools
from collections.abc import Iterator
from typing import Any

import canopen
import pytest
from canopen.profiles.p402 import State402
from hypothesis import given
from hypothesis import strategies as st

from drivers import cia402 as c
from drivers.cia402 import Controlword, DriveState
from drivers.drive import GearedAxis, LinkState, stale_joints
from sim_joints.cia402_drive import TRANSITIONS, Cia402Drive
from tdarc_hil.base.errors import ConfigError, DecodeError, EncodeError
from tdarc_hil.base.inputs import Table
from tests.helpers.drivebus import DrivePump, Wire, candump

MS = 1_000_000
NODES = (1, 2, 3)
RATED_MNM = 500  # 0.5 N m motor rated torque
COUNTS = 4096
RATIO = 100.0


def _config(**changes: Any) -> c.Cia402Config:
    values: dict[str, Any] = {
        "node_ids": NODES, "axes": (GearedAxis(RATIO),) * 3,
        "rated_torque_nm": (RATED_MNM / 1000,) * 3, "encoder_counts_per_rev": (COUNTS,) * 3,
        "heartbeat_ms": 10}
    values.update(changes)
    return c.Cia402Config(**values)


def _drive(node: int) -> Cia402Drive:
    return Cia402Drive(node, GearedAxis(RATIO), rated_torque_mnm=RATED_MNM,
                       encoder_counts_per_rev=COUNTS, tau_max_nm=0.5)


# --------------------------------------------------------------------------------------
# the state table against canopen's own (canopen.profiles.p402)
# --------------------------------------------------------------------------------------


def test_statusword_table_agrees_with_canopens_p402() -> None:
    ours = {state.name.replace("_", " "): masks for state, masks in c.STATE_MASKS.items()}
    assert ours == State402.SW_MASK


def test_every_statusword_decodes_as_canopen_reads_it() -> None:
    for word in range(0x80):
        theirs = [name for name, (mask, value) in State402.SW_MASK.items()
                  if word & mask == value]
        if theirs:
            assert c.drive_state(word).name.replace("_", " ") == theirs[0]
        else:
            with pytest.raises(DecodeError, match=f"statusword 0x{word:04x} shows no CiA 402"):
                c.drive_state(word)


def test_arm_and_disarm_steps_are_canopens_transitions() -> None:
    # canopen's TRANSITIONTABLE: (from, to) -> controlword
    table = State402.TRANSITIONTABLE
    path = [DriveState.SWITCH_ON_DISABLED, DriveState.READY_TO_SWITCH_ON,
            DriveState.SWITCHED_ON, DriveState.OPERATION_ENABLED]
    for here, there in itertools.pairwise(path):
        assert c.ARM_STEPS[here] == table[(here.name.replace("_", " "),
                                           there.name.replace("_", " "))]
    assert c.DISARM_STEPS[DriveState.QUICK_STOP_ACTIVE] == table[
        ("QUICK STOP ACTIVE", "SWITCH ON DISABLED")]
    assert table[("OPERATION ENABLED", "QUICK STOP ACTIVE")] == Controlword.QUICK_STOP


def test_emulated_drive_follows_canopens_controlwords() -> None:
    # every transition of canopen's table between states our drive has, fed to its table
    for (here, there), word in State402.TRANSITIONTABLE.items():
        if here in ("START", "NOT READY TO SWITCH ON", "FAULT REACTION ACTIVE") or \
                here == "FAULT":
            continue
        got = [new for state, mask, value, new in TRANSITIONS
               if state.name.replace("_", " ") == here and word & mask == value]
        assert got and got[0].name.replace("_", " ") == there, (here, there, hex(word))


# --------------------------------------------------------------------------------------
# golden bytes and bad input
# --------------------------------------------------------------------------------------

GOLDEN = [
    # NMT start (0x01), every node
    ("nmt-start-all", c.make_nmt(c.NmtCommand.START), 0x000, "01 00"),
    # SYNC has no data (no counter: 0x1019 = 0)
    ("sync", c.make_sync(), 0x080, ""),
    # expedited 2-byte download (0x2B) of 0x6040.0 = 0x0006 (shutdown) to node 3
    ("sdo-shutdown-3", c.make_sdo_download(3, 0x6040, 0, 0x06, 2), 0x603,
     "2b 40 60 00 06 00 00 00"),
    # expedited 1-byte download (0x2F) of 0x6060.0 = 10 (CST) to node 127
    ("sdo-mode-127", c.make_sdo_download(127, 0x6060, 0, 10, 1), 0x67F,
     "2f 60 60 00 0a 00 00 00"),
    # 1-byte download of 0x60C2.2 = -3 (two's complement)
    ("sdo-period-index", c.make_sdo_download(1, 0x60C2, 2, -3, 1), 0x601,
     "2f c2 60 02 fd 00 00 00"),
    # EMCY of node 2: 0x3220 DC link under-voltage, error register 0x05
    ("emcy", c.make_emcy(2, 0x3220, 0x05), 0x082, "20 32 05 00 00 00 00 00"),
]


@pytest.mark.parametrize(("frame", "can_id", "hex_bytes"), [g[1:] for g in GOLDEN],
                         ids=[g[0] for g in GOLDEN])
def test_golden_bytes(frame: tuple[int, bytes], can_id: int, hex_bytes: str) -> None:
    assert frame == (can_id, bytes.fromhex(hex_bytes))


@pytest.mark.parametrize(("call", "message"), [
    (lambda: c.make_sdo_download(0, 0x6040, 0, 6, 2),
     "CANopen node id = 0 out of range [1, 127]"),
    (lambda: c.make_sdo_download(128, 0x6040, 0, 6, 2),
     "CANopen node id = 128 out of range [1, 127]"),
    (lambda: c.make_sdo_download(1, 0x6040, 0, 6, 5),
     "expedited SDO size = 5 out of range [1, 4] bytes"),
], ids=["node-0", "node-128", "size-5"])
def test_encode_errors(call: Any, message: str) -> None:
    with pytest.raises(EncodeError) as err:
        call()
    assert str(err.value) == message


@pytest.mark.parametrize(("can_id", "data", "message"), [
    (0x181, bytes(6), "TPDO1 frame 0x181 of drive 1 has 6 data bytes, expected 8"),
    (0x282, bytes(4), "TPDO2 frame 0x282 of drive 2 has 4 data bytes, expected 2"),
    (0x282, bytes([0x01, 0x00]),
     "drive 2: statusword 0x0001 shows no CiA 402 state (bits 0-3, 5, 6 match no row of the"
     " state table)"),
    (0x083, bytes(4), "EMCY frame 0x083 has 4 data bytes, expected 8"),
    (0x703, bytes([0x05, 0x00]), "heartbeat frame 0x703 of drive 3 has 2 data bytes, expected 1"),
    (0x703, bytes([0x33]), "heartbeat frame 0x703 of drive 3: unknown NMT state 0x33"),
    (0x581, bytes(3), "SDO response frame 0x581 has 3 data bytes, expected 8"),
], ids=["tpdo1-dlc6", "tpdo2-dlc4", "statusword-unknown", "emcy-dlc4", "heartbeat-dlc2",
        "heartbeat-state", "sdo-dlc3"])
def test_link_rejects_malformed_frames(can_id: int, data: bytes, message: str) -> None:
    link = c.Cia402Link(_config())
    with pytest.raises(DecodeError) as err:
        link.receive(can_id, data, 0)
    assert str(err.value) == message


def test_emcy_codes_are_named_or_classed() -> None:
    assert c.describe_emcy(0x8250) == "0x8250 RPDO timeout"
    assert c.describe_emcy(0x4281) == "0x4281 temperature error (class 0x4xxx)"


def test_torque_out_of_the_int16_range_names_the_joint_and_the_limit() -> None:
    link = c.Cia402Link(_config(), leg="right")
    link.state = LinkState.ARMED
    # one LSB = 0.1 % of 0.5 N m = 0.5 mN m motor side, 50 mN m at the joint (100:1)
    with pytest.raises(EncodeError) as err:
        link.command(0, (0.0, 2000.0, 0.0), 0)
    assert str(err.value) == ("right joint 1 (CiA 402 node 2): torque = 2000.0 N m out of range"
                              " [-1638.4, 1638.35] N m (int16 target torque in per mille of"
                              " the rated torque)")
    with pytest.raises(EncodeError, match=r"torque = nan N m is not a finite number"):
        link.command(0, (float("nan"), 0.0, 0.0), 0)


# --------------------------------------------------------------------------------------
# canopen as the counterpart
# --------------------------------------------------------------------------------------


_CHANNELS = iter(range(1 << 30))


@pytest.fixture
def channel() -> str:
    return f"cia402-{next(_CHANNELS)}"


@pytest.fixture
def network(channel: str) -> Iterator[canopen.Network]:
    """canopen's network, the master's side, on ``channel``."""
    net = canopen.Network()
    net.connect(interface="virtual", channel=channel)
    yield net
    net.disconnect()


def test_master_setup_against_canopens_local_node(network: canopen.Network,
                                                  channel: str) -> None:
    # canopen's LocalNode plays the drive: its own SDO server and NMT slave answer the set-up
    drive_net = canopen.Network()
    drive_net.connect(interface="virtual", channel=channel)
    try:
        local = canopen.LocalNode(3, str(c.EDS_PATH))
        drive_net.add_node(local)
        od: Any = local.sdo  # canopen types an entry as a variable, an array or a record
        od[c.RATED_TORQUE].raw = RATED_MNM
        remote = network.add_node(3, str(c.EDS_PATH))
        c.configure(remote, _config(node_ids=(3, 4, 5)), 0, 0.001)
        assert od[c.MODES_OF_OPERATION].raw == c.MODE_CST
        assert (od[0x60C2][1].raw, od[0x60C2][2].raw) == (1, -3)
        assert od[c.PRODUCER_HEARTBEAT].raw == 10
        assert od[0x1600][0].raw == 1 and od[0x1600][1].raw == 0x60710010
        assert [od[0x1A00][i].raw for i in range(3)] == [2, 0x60640020, 0x606C0020]
        assert [od[0x1A01][i].raw for i in range(2)] == [1, 0x60410010]
        assert (od[0x1800][2].raw, od[0x1801][2].raw) == (1, 255)
        assert od[0x1800][1].raw == 0x183  # enabled again after the mapping
        assert local.nmt.state == "OPERATIONAL"
    finally:
        drive_net.disconnect()


def test_setup_refuses_a_drive_whose_rated_torque_differs(network: canopen.Network,
                                                          channel: str) -> None:
    pump = DrivePump(channel, [_drive(1)])
    try:
        remote = network.add_node(1, str(c.EDS_PATH))
        with pytest.raises(ConfigError) as err:
            c.configure(remote, _config(rated_torque_nm=(0.8, 0.5, 0.5)), 0, 0.001)
        assert str(err.value) == ("drive 1: motor rated torque 0x6076 = 500 = 0.5 N m, config"
                                  " rated_torque_nm[0] = 0.8 N m; set the config to the drive's"
                                  " motor data")
    finally:
        pump.close()


def test_canopen_master_sets_up_and_reads_the_emulated_drive(network: canopen.Network,
                                                             channel: str) -> None:
    drive = _drive(2)
    drive.set_joint_state(0.01, -0.5)  # joint rad, rad/s
    pump = DrivePump(channel, [drive])
    try:
        remote = network.add_node(2, str(c.EDS_PATH))
        c.configure(remote, _config(node_ids=(2, 3, 4)), 0, 0.001)
        assert drive.nmt is c.NmtState.OPERATIONAL
        assert drive.value(c.MODES_DISPLAY) == c.MODE_CST
        # canopen reads objects back over SDO ...
        sdo: Any = remote.sdo
        assert sdo[c.STATUSWORD].raw == 0x0240  # SWITCH_ON_DISABLED, remote
        assert sdo[c.RATED_TORQUE].raw == RATED_MNM
        # ... and the TPDO1 that answers canopen's SYNC
        network.sync.transmit()
        assert remote.tpdo[1].wait_for_reception(timeout=1.0) is not None
        # 0.01 rad * 100 / 2 pi * 4096 = 651.9 increments; -0.5 rad/s * 100 -> -477.5 rpm
        assert remote.tpdo[1]["Position actual value"].raw == 652
        assert remote.tpdo[1]["Velocity actual value"].raw == -477
        # an object the EDS does not have is an abort canopen understands
        with pytest.raises(canopen.SdoAbortedError) as err:
            remote.sdo.download(0x2000, 0, b"\x01")
        assert err.value.code == 0x06020000
        # the set-up's order on the bus, as canopen carried it out
        text = candump(pump.log, c.describe_frame)
        steps = [line.split("; ")[1] for line in text.splitlines()
                 if "NMT" in line or "SDO request node 2: write" in line]
        assert steps[:6] == [
            "NMT pre-operational node 2",
            "SDO request node 2: write 0x6060.0 modes of operation = 0x0a",
            "SDO request node 2: write 0x60c2.1 interpolation period = 0x01",
            "SDO request node 2: write 0x60c2.2 interpolation period = 0xfd",
            "SDO request node 2: write 0x1017.0 producer heartbeat = 0x000a",
            "SDO request node 2: write 0x1400.1 RPDO1 comm = 0x80000202",  # RPDO1 off
        ]
        start = steps.index("NMT start node 2")
        assert steps[start - 1] == "SDO request node 2: write 0x1801.1 TPDO2 comm = 0x00000282"
    finally:
        pump.close()


# --------------------------------------------------------------------------------------
# the link against emulated drives, in lock-step on python-can's virtual bus
# --------------------------------------------------------------------------------------


class Bench:
    """Three emulated drives and a link on one virtual bus; a ``step`` is one cycle: SYNC,
    TPDOs, the link's samples, RPDOs."""

    def __init__(self, wire: Wire, config: c.Cia402Config) -> None:
        self.wire = wire
        self.link = c.Cia402Link(config, leg="right")
        self.drives = [_drive(n) for n in config.node_ids]
        self.now_ns = 0
        self.counter = 0
        for drive in self.drives:  # booted, heartbeat 10 ms, NMT start (what configure does)
            drive.tick(0)
            drive.values[(c.PRODUCER_HEARTBEAT, 0)] = 10
            drive.values[(c.MODES_OF_OPERATION, 0)] = c.MODE_CST
        self._master(c.make_nmt(c.NmtCommand.START),)
        self._drives_turn()

    def _master(self, *frames: tuple[int, bytes]) -> None:
        self.wire.send(self.wire.master, list(frames), self.now_ns)

    def _drives_turn(self) -> None:
        wire, now = self.wire, self.now_ns
        for msg in wire.received(wire.drives):
            for drive in self.drives:
                wire.send(wire.drives, drive.receive(msg.arbitration_id, bytes(msg.data), now),
                          now)
        for drive in self.drives:
            wire.send(wire.drives, drive.tick(now), now)

    def _masters_turn(self) -> None:
        for msg in self.wire.received(self.wire.master):
            self.link.receive(msg.arbitration_id, bytes(msg.data), self.now_ns)

    def step(self, tau_nm: tuple[float, ...] = (0.0, 0.0, 0.0), *, master: bool = True) -> None:
        link = self.link
        if master:  # what came in since the last cycle first, then the time
            self._masters_turn()
            self._master(*link.poll(self.now_ns), *link.begin_cycle(self.counter, self.now_ns))
        self._drives_turn()
        if master:
            self._masters_turn()
            self._master(*link.command(self.counter, tau_nm, self.now_ns))
        self._drives_turn()
        self.counter = (self.counter + 1) & 0xFFFF
        self.now_ns += MS

    def run(self, n: int, tau_nm: tuple[float, ...] = (0.0, 0.0, 0.0), **kw: Any) -> None:
        for _ in range(n):
            self.step(tau_nm, **kw)

    def arm(self) -> None:
        self._master(*self.link.arm(self.now_ns))
        self.run(10)


@pytest.fixture
def bench() -> Iterator[Bench]:
    with Wire() as wire:
        yield Bench(wire, _config())


def test_arm_walks_every_drive_to_operation_enabled(bench: Bench) -> None:
    bench.arm()
    assert bench.link.state is LinkState.ARMED
    assert [d.state for d in bench.drives] == [DriveState.OPERATION_ENABLED] * 3
    assert bench.link.drive_states() == [DriveState.OPERATION_ENABLED] * 3
    bench.run(2, (10.0, -5.0, 0.025))
    # 10 N m joint = 0.1 N m motor = 200 permille of 0.5 N m; one LSB is 50 mN m at the joint
    assert [d.value(c.TARGET_TORQUE) for d in bench.drives] == [200, -100, 0]
    assert [d.applied_torque() for d in bench.drives] == pytest.approx([10.0, -5.0, 0.0])


def test_samples_answer_this_cycles_sync_joint_side(bench: Bench) -> None:
    for drive, q in zip(bench.drives, (0.3, -0.2, 0.0), strict=True):
        drive.set_joint_state(q, 4 * q)
    bench.step()
    counter = bench.counter - 1
    assert bench.link.complete(counter)
    samples = bench.link.samples()
    # position: 4096 increments per motor turn through 100:1 = 15 urad at the joint
    assert [s.q_rad for s in samples if s] == pytest.approx([0.3, -0.2, 0.0], abs=2e-5)
    # velocity: 1 rpm per LSB through 100:1 = 1.05 mrad/s at the joint
    assert [s.dq_rad_s for s in samples if s] == pytest.approx([1.2, -0.8, 0.0], abs=1.1e-3)
    assert all(s is not None and s.counter == counter for s in samples)
    assert stale_joints(bench.link, counter, bench.now_ns, 0) == []
    assert stale_joints(bench.link, counter + 1, bench.now_ns, 0) == [0, 1, 2]


def test_disarm_zeroes_the_torque_and_quick_stops_to_switch_on_disabled(bench: Bench) -> None:
    bench.arm()
    bench.run(2, (10.0, 10.0, 10.0))
    bench.wire.send(bench.wire.master, bench.link.disarm(bench.now_ns), bench.now_ns)
    bench.step((10.0, 10.0, 10.0))
    # the first cycle after disarm: zero torque, and the drives quick-stopped
    assert [d.value(c.TARGET_TORQUE) for d in bench.drives] == [0, 0, 0]
    assert all(d.state in (DriveState.QUICK_STOP_ACTIVE, DriveState.SWITCH_ON_DISABLED)
               for d in bench.drives)
    assert [d.applied_torque() for d in bench.drives] == [0.0, 0.0, 0.0]
    bench.run(5)
    assert bench.link.state is LinkState.DISARMED
    assert [d.state for d in bench.drives] == [DriveState.SWITCH_ON_DISABLED] * 3
    requests = [bytes(d) for _, side, i, d in bench.wire.log if i == 0x601 and side == "M"]
    # the statusword read first (armed before any TPDO2 was heard), then the controlwords
    assert requests[0][:4] == bytes([c.SDO_UPLOAD_REQUEST, 0x41, 0x60, 0])
    assert [r[4] for r in requests[1:]] == [0x06, 0x07, 0x0F, 0x02, 0x00]


def test_a_drive_whose_state_is_unknown_is_asked_for_its_statusword(bench: Bench) -> None:
    """A real run's link starts listening after the set-up: the TPDO2 of the NMT start went
    to the set-up's connection, and TPDO2 comes again on a change only. Arming reads the
    statusword by SDO first, then walks each drive from what it said."""
    bench.link = c.Cia402Link(_config(), leg="right")
    bench.wire.received(bench.wire.master)  # what the drives said so far: not heard
    assert bench.link.drive_states() == [None] * 3
    bench.arm()
    assert bench.link.state is LinkState.ARMED
    text = candump(bench.wire.log, c.describe_frame)
    for node in (1, 2, 3):
        read = text.index(f"SDO request node {node}: read 0x6041.0")
        assert read < text.index(f"SDO request node {node}: write 0x6040.0 controlword = 0x0006")


def test_a_drive_fault_is_decoded_and_quick_stops_the_others(bench: Bench) -> None:
    bench.arm()
    bench.wire.send(bench.wire.drives, bench.drives[1].inject_fault(0x3220), bench.now_ns)
    bench.run(5, (10.0, 10.0, 10.0))
    assert bench.link.state is LinkState.FAULT
    faults = bench.link.take_faults()
    assert faults[0].message == ("right joint 1 (CiA 402 node 2): EMCY 0x3220 DC link"
                                 " under-voltage, error register 0x01")
    assert faults[0].code == 0x3220
    assert [d.state for d in bench.drives] == [DriveState.SWITCH_ON_DISABLED, DriveState.FAULT,
                                               DriveState.SWITCH_ON_DISABLED]
    assert [d.applied_torque() for d in bench.drives] == [0.0, 0.0, 0.0]
    # clear: fault reset, then the leg arms again
    bench.wire.send(bench.wire.master, bench.link.clear(bench.now_ns), bench.now_ns)
    bench.run(5)
    states = [bench.link.state]
    bench.arm()
    states.append(bench.link.state)
    assert states == [LinkState.DISARMED, LinkState.ARMED]


def test_the_drive_faults_when_the_master_stops(bench: Bench) -> None:
    bench.arm()
    bench.run(25, master=False)  # no RPDO for 25 ms > the drive's 20 ms
    assert all(d.state is DriveState.FAULT for d in bench.drives)
    bench.run(2)
    assert bench.link.state is LinkState.FAULT
    assert "EMCY 0x8250 RPDO timeout" in bench.link.take_faults()[0].message


def test_a_silent_drive_is_lost_by_its_heartbeat(bench: Bench) -> None:
    bench.arm()
    bench.drives.pop()  # node 3 goes silent
    bench.run(35)
    faults = bench.link.take_faults()
    assert bench.link.state is LinkState.FAULT
    assert faults[0].message.startswith("right joint 2 (CiA 402 node 3): heartbeat")
    assert "limit 30 ms" in faults[0].message


def test_arming_times_out_naming_the_drive_and_its_state(bench: Bench) -> None:
    bench.drives[0].values[(c.MODES_OF_OPERATION, 0)] = 0
    bench.drives[2].state = DriveState.NOT_READY_TO_SWITCH_ON  # never leaves it
    bench.wire.send(bench.wire.master, bench.link.arm(bench.now_ns), bench.now_ns)
    bench.run(1010)
    faults = bench.link.take_faults()
    assert faults[0].message == ("right: arming (OPERATION_ENABLED) timed out after 1 s: right"
                                 " joint 2 (CiA 402 node 3) in NOT_READY_TO_SWITCH_ON")


def test_setup_and_arming_transcript(bench: Bench) -> None:
    bench.arm()
    text = candump(bench.wire.log, c.describe_frame)
    assert "SDO request node 1: write 0x6040.0 controlword = 0x0006" in text
    assert "TPDO2 node 3: statusword 0x0237 OPERATION_ENABLED" in text


# --------------------------------------------------------------------------------------
# config
# --------------------------------------------------------------------------------------


def _load(**keys: Any) -> c.Cia402Config:
    table = {"node_ids": [1, 2, 3], "gear_ratio": [100, 100, 100],
             "rated_torque_nm": [0.5, 0.5, 0.5], "encoder_counts_per_rev": [4096] * 3, **keys}
    return c.load_config(Table(table, "leg.toml", "legs[0].cia402"), 3)


def test_config_reads_the_keys() -> None:
    cfg = _load(mapping="full", velocity_lsb_rpm=0.001)
    assert cfg.mapping is c.Mapping402.FULL
    assert cfg.torque_lsb_nm(0) == pytest.approx(0.05)


@pytest.mark.parametrize(("keys", "message"), [
    ({"node_ids": [0, 1, 2]},
     "leg.toml: legs[0].cia402.node_ids = [0, 1, 2]: node id 0 out of range [1, 127]"),
    ({"node_ids": [1, 2, 128]},
     "leg.toml: legs[0].cia402.node_ids = [1, 2, 128]: node id 128 out of range [1, 127]"),
    ({"rated_torque_nm": [0.5, -1, 0.5]},
     "leg.toml: legs[0].cia402.rated_torque_nm[1] = -1: out of range (0, 1000] N m"),
    ({"encoder_counts_per_rev": [4096, 0, 4096]},
     "leg.toml: legs[0].cia402.encoder_counts_per_rev = [4096, 0, 4096]: 0 increments per"
     " turn out of range [1, 1073741824]"),
    ({"mapping": "fat"},
     "leg.toml: legs[0].cia402.mapping = \"fat\": must be one of lean, full"),
    ({"sign": [1, 0, 1]},
     "leg.toml: legs[0].cia402.sign = [1, 0, 1]: must be a list of 3 values, each 1 or -1"),
], ids=["id-0", "id-128", "rated-neg", "counts-0", "mapping", "sign"])
def test_config_errors_name_key_value_and_limit(keys: dict[str, Any], message: str) -> None:
    with pytest.raises(ConfigError) as err:
        _load(**keys)
    assert str(err.value) == message


@pytest.mark.parametrize(("period_s", "record"), [
    (0.001, (1, -3)), (0.0005, (5, -4)), (0.002, (2, -3)), (0.000125, (125, -6)),
], ids=["1ms", "500us", "2ms", "125us"])
def test_interpolation_period_record(period_s: float, record: tuple[int, int]) -> None:
    assert c.period_record(period_s) == record


def test_a_period_without_a_0x60c2_form_is_refused() -> None:
    with pytest.raises(ConfigError, match=r"control period 0.3 s has no 0x60C2 interpolation"):
        c.period_record(0.3)


@given(st.integers(0, 0x7FF), st.binary(max_size=8))
def test_describe_frame_never_raises(can_id: int, data: bytes) -> None:
    assert isinstance(c.describe_frame(can_id, data), str)
