"""The bus layer on python-can's in-process virtual interface, and the interface checks."""

from __future__ import annotations

import select
import threading
import time
import uuid
from collections.abc import Iterator
from pathlib import Path

import can
import pytest

from drivers import bus as b
from drivers import protocol as p
from drivers.bus import BusState, BusStats, CanFilter, PythonCanBus
from tdarc_hil.base.errors import BusError, ConfigError, EncodeError, InterfaceDownError


@pytest.fixture
def channel() -> str:
    # A fresh virtual channel per test: frames of one test never reach another.
    return f"test-{uuid.uuid4().hex[:8]}"


@pytest.fixture
def buses(channel: str) -> Iterator[tuple[b.CanBus, b.CanBus, b.CanBus]]:
    daemon = b.open_bus("virtual", channel, filters=b.daemon_filters([1, 2]))
    board1 = b.open_bus("virtual", channel, filters=b.board_filters())
    board2 = b.open_bus("virtual", channel, filters=b.board_filters())
    try:
        yield daemon, board1, board2
    finally:
        for bus in (daemon, board1, board2):
            bus.close()


def test_one_cycle_reaches_each_side_through_its_filters(
    buses: tuple[b.CanBus, b.CanBus, b.CanBus],
) -> None:
    daemon, board1, board2 = buses
    before = time.monotonic_ns()
    assert daemon.send(*p.make_sync_frame(41))
    for board in (board1, board2):
        frame = board.recv(timeout_s=1.0)
        assert frame is not None
        assert p.decode(frame.can_id, frame.data) == p.SyncFrame(41)
        assert before <= frame.stamp_ns <= time.monotonic_ns()
    assert board1.send(*p.make_state_frame(1, 0.5, -1.0, 41, p.StatusBits.ENABLED))
    assert board2.send(*p.make_state_frame(2, -0.5, 1.0, 41, p.StatusBits.ENABLED))
    assert board2.send(*p.make_state_frame(9, 0.0, 0.0, 41))  # not one of the daemon's boards
    assert board2.send(*p.make_heartbeat_frame(2, p.BoardState.ENABLED, 0))
    time.sleep(0.01)
    got = [p.decode(f.can_id, f.data) for f in daemon.drain()]
    assert [type(f).__name__ for f in got] == ["StateFrame", "StateFrame", "HeartbeatFrame"]
    assert [getattr(f, "node_id", None) for f in got] == [1, 2, 2]
    # boards see neither each other's STATE frames nor heartbeats (their filters)
    assert board1.recv(0.0) is None
    assert daemon.send(*p.make_torque_frame(0, (1.0, 2.0, 3.0), 41, enable=True))
    frame = board1.recv(timeout_s=1.0)
    assert frame is not None
    assert p.decode(frame.can_id, frame.data) == p.TorqueFrame(0, (1.0, 2.0, 3.0), 41, True)
    assert daemon.stats.tx_frames == 2
    assert daemon.stats.rx_frames == 3


def test_own_frames_are_not_echoed(channel: str) -> None:
    with b.open_bus("virtual", channel) as bus:
        assert bus.send(*p.make_sync_frame(1))
        assert bus.recv(0.05) is None


def test_full_receive_queue_is_counted_not_retried(channel: str) -> None:
    with (
        PythonCanBus("virtual", channel, rx_queue_size=2) as receiver,
        b.open_bus("virtual", channel) as sender,
    ):
        results = [sender.send(*p.make_sync_frame(i)) for i in range(4)]
        assert results == [True, True, False, False]
        assert sender.stats.tx_dropped == 2
        assert sender.stats.tx_frames == 2
        assert [f.data for f in receiver.drain()] == [b"\x00\x00", b"\x01\x00"]


def test_recv_waits_for_the_timeout_and_no_longer(channel: str) -> None:
    with b.open_bus("virtual", channel) as bus:
        start = time.monotonic()
        assert bus.recv(timeout_s=0.05) is None
        waited = time.monotonic() - start
        assert 0.04 <= waited < 1.0
        start = time.monotonic()
        assert bus.recv(timeout_s=0.0) is None
        assert time.monotonic() - start < 0.02


def test_error_frames_set_the_state_and_are_not_returned(channel: str) -> None:
    with (
        b.open_bus("virtual", channel) as bus,
        can.Bus(interface="virtual", channel=channel) as raw,
    ):
        raw.send(can.Message(arbitration_id=b.CAN_ERR_CRTL, is_error_frame=True,
                             data=bytes([0, b.CAN_ERR_CRTL_TX_PASSIVE, 0, 0, 0, 0, 0, 0])))
        raw.send(can.Message(arbitration_id=0x181, is_extended_id=False, is_remote_frame=True,
                             dlc=8))
        raw.send(can.Message(arbitration_id=0x181, is_extended_id=True, data=b"\x00"))
        raw.send(can.Message(arbitration_id=0x080, is_extended_id=False, data=b"\x05\x00"))
        frame = bus.recv(timeout_s=1.0)
        assert frame is not None
        assert (frame.can_id, frame.data) == (0x080, b"\x05\x00")
        assert bus.state is BusState.ERROR_PASSIVE
        assert (bus.stats.error_frames, bus.stats.rx_ignored) == (1, 2)
        raw.send(can.Message(arbitration_id=b.CAN_ERR_BUSOFF, is_error_frame=True,
                             data=bytes(8)))
        assert bus.recv(timeout_s=0.05) is None
        assert BusState(bus.state) is BusState.BUS_OFF  # re-read: the frame changed it
        assert bus.stats.bus_off == 1


def test_close_is_idempotent_and_a_closed_bus_refuses_use(channel: str) -> None:
    bus = b.open_bus("virtual", channel)
    with bus:
        pass
    assert bus.closed
    bus.close()
    with pytest.raises(BusError, match=rf"bus {channel} \(virtual\) is closed"):
        bus.send(*p.make_sync_frame(0))
    with pytest.raises(BusError, match="is closed"):
        bus.recv(0.0)


def test_a_virtual_bus_descriptor_is_readable_while_a_frame_is_queued(channel: str) -> None:
    with b.open_bus("virtual", channel) as rx, b.open_bus("virtual", channel) as tx:
        fd = rx.fileno()
        assert isinstance(fd, int)
        assert select.select([fd], [], [], 0.0)[0] == []
        # a select blocked on the descriptor wakes on a frame another thread sends
        sender = threading.Timer(0.1, lambda: tx.send(*p.make_sync_frame(5)))
        sender.start()
        assert select.select([fd], [], [], 30.0)[0] == [fd]
        sender.join()
        tx.send(*p.make_sync_frame(6))
        assert rx.recv(0.0) is not None
        assert select.select([fd], [], [], 0.0)[0] == [fd]  # one more is queued
        assert [f.data for f in rx.drain()] == [b"\x06\x00"]
        assert select.select([fd], [], [], 0.0)[0] == []
        assert rx.wait(0.0) is False
        tx.send(*p.make_sync_frame(7))
        assert rx.wait(0.0) is True
        frame = rx.recv(5.0)
        assert frame is not None and frame.data == b"\x07\x00"


def test_a_reader_woken_by_a_frame_finds_the_whole_reply_the_sender_sent_at_once(
    channel: str,
) -> None:
    # a board answers a SYNC with three frames sent back to back, as python-can's own
    # hand-off delivers them: the woken reader runs once the sender blocks, not in between
    with (
        b.open_bus("virtual", channel, filters=b.daemon_filters([1, 2, 3])) as daemon,
        b.open_bus("virtual", channel, filters=b.board_filters()) as board,
    ):
        stop = threading.Event()

        def answer() -> None:
            while not stop.is_set():
                sync = board.recv(0.05)
                if sync is not None:
                    counter = p.parse_sync(sync.can_id, sync.data).counter
                    for node in (1, 2, 3):
                        board.send(*p.make_state_frame(node, 0.0, 0.0, counter))

        thread = threading.Thread(target=answer)
        thread.start()
        try:
            sizes = []
            for k in range(300):
                daemon.send(*p.make_sync_frame(k))
                assert daemon.wait(10.0)
                sizes.append(len(daemon.drain()))
        finally:
            stop.set()
            thread.join()
        assert sizes == [3] * 300


def test_plain_python_can_virtual_buses_see_the_same_frames_as_from_python_can(
    channel: str,
) -> None:
    with (
        b.open_bus("virtual", channel) as ours,
        can.Bus(interface="virtual", channel=channel) as plain_tx,
        can.Bus(interface="virtual", channel=channel) as rx1,
        can.Bus(interface="virtual", channel=channel) as rx2,
    ):
        data = p.make_state_frame(2, 0.5, -1.0, 41, p.StatusBits.ENABLED)[1]
        assert ours.send(0x182, data)
        plain_tx.send(can.Message(arbitration_id=0x182, data=data, is_extended_id=False))
        for rx in (rx1, rx2):
            got_ours, got_plain = rx.recv(1.0), rx.recv(1.0)
            assert got_ours is not None and got_plain is not None
            assert got_ours.equals(got_plain, timestamp_delta=None)  # channel, is_rx, dlc...
            assert got_ours.data == data and got_ours.is_rx and got_ours.channel == channel
        # each receiver has its own payload, as python-can's deep copy gave it
        assert ours.send(0x182, data)
        m1, m2 = rx1.recv(1.0), rx2.recv(1.0)
        assert m1 is not None and m2 is not None
        m1.data[0] ^= 0xFF
        assert bytes(m2.data) == data
        # and frames from plain python-can reach ours, and wake it
        assert [f.can_id for f in ours.drain()] == [0x182]
        assert not ours.wait(0.0)
        plain_tx.send(can.Message(arbitration_id=0x080, data=b"\x01\x00", is_extended_id=False))
        assert ours.wait(1.0)
        frame = ours.recv(0.0)
        assert frame is not None and (frame.can_id, frame.data) == (0x080, b"\x01\x00")


def test_a_frame_put_after_close_neither_raises_nor_signals(channel: str) -> None:
    bus = b.open_bus("virtual", channel)
    queue = bus._bus.rx  # type: ignore[attr-defined]
    bus.close()
    # a sender that took the channel's list before the bus left it still puts the frame
    queue.put(can.Message(arbitration_id=0x080, data=b"\x00\x00", is_extended_id=False))
    assert queue.efd == -1 and not queue.signalled
    with b.open_bus("virtual", channel) as tx:
        assert tx.send(*p.make_sync_frame(1))  # no receiver left: nothing refused


@pytest.mark.parametrize(
    ("can_id", "data", "message"),
    [
        (0x800, b"", "can id 0x800 does not fit 11 bits"),
        (0x080, bytes(9), "frame 0x080 has 9 data bytes, at most 8"),
    ],
    ids=["id-too-big", "payload-too-long"],
)
def test_send_refuses_frames_outside_classic_can(
    channel: str, can_id: int, data: bytes, message: str
) -> None:
    with b.open_bus("virtual", channel) as bus, pytest.raises(EncodeError) as info:
        bus.send(can_id, data)
    assert str(info.value) == message


def test_open_bus_rejects_unknown_interface_and_backend() -> None:
    with pytest.raises(ConfigError, match="CAN interface 'pcan' not supported"):
        b.open_bus("pcan", "x")
    with pytest.raises(ConfigError, match="raw socket backend needs interface 'socketcan'"):
        b.open_bus("virtual", "x", backend="raw")
    with pytest.raises(ConfigError, match="bus backend 'fast' unknown"):
        b.open_bus("virtual", "x", backend="fast")


def test_missing_socketcan_interface_is_named() -> None:
    for backend in ("auto", "python-can"):
        with pytest.raises(BusError, match=r"^no such CAN interface vcan9; create") as info:
            b.open_bus("socketcan", "vcan9", backend=backend)
        assert not isinstance(info.value, InterfaceDownError)


# --------------------------------------------------------------------------------------
# Interface checks against a fake /sys/class/net
# --------------------------------------------------------------------------------------


def _fake_iface(root: Path, name: str, *, dev_type: int, flags: int, operstate: str) -> Path:
    d = root / name
    d.mkdir()
    (d / "type").write_text(f"{dev_type}\n")
    (d / "flags").write_text(f"0x{flags:x}\n")
    (d / "operstate").write_text(f"{operstate}\n")
    return root


def test_check_interface_accepts_an_up_vcan(tmp_path: Path) -> None:
    # vcan reports operstate "unknown" when up: it has no carrier to speak of.
    b.check_interface("vcan0", _fake_iface(tmp_path, "vcan0", dev_type=280, flags=0x81,
                                           operstate="unknown"))


@pytest.mark.parametrize(
    ("name", "dev_type", "flags", "operstate", "error", "message"),
    [
        ("vcan0", 280, 0x80, "down", InterfaceDownError,
         "vcan0 is down (administratively down); create and bring it up with"
         " `sudo ip link add dev vcan0 type vcan; sudo ip link set up vcan0`"),
        ("can1", 280, 0x1, "down", InterfaceDownError,
         "can1 is down (operstate down); bring it up with"
         " `sudo ip link set can1 up type can bitrate 1000000`"),
        ("eth0", 1, 0x1, "up", BusError, "eth0 is not a CAN interface (link type 1, CAN is 280)"),
    ],
    ids=["admin-down", "oper-down", "not-can"],
)
def test_check_interface_refuses(
    tmp_path: Path, name: str, dev_type: int, flags: int, operstate: str,
    error: type[Exception], message: str,
) -> None:
    root = _fake_iface(tmp_path, name, dev_type=dev_type, flags=flags, operstate=operstate)
    with pytest.raises(error) as info:
        b.check_interface(name, root)
    assert str(info.value) == message


# --------------------------------------------------------------------------------------
# Error-frame interpretation and filters
# --------------------------------------------------------------------------------------


def _err(ctrl: int = 0, tx: int = 0, rx: int = 0) -> bytes:
    return bytes([0, ctrl, 0, 0, 0, 0, tx, rx])


@pytest.mark.parametrize(
    ("err_class", "data", "before", "after"),
    [
        (b.CAN_ERR_CRTL, _err(b.CAN_ERR_CRTL_RX_WARNING), BusState.ERROR_ACTIVE,
         BusState.ERROR_WARNING),
        (b.CAN_ERR_CRTL, _err(b.CAN_ERR_CRTL_TX_PASSIVE), BusState.ERROR_WARNING,
         BusState.ERROR_PASSIVE),
        (b.CAN_ERR_CRTL, _err(b.CAN_ERR_CRTL_ACTIVE), BusState.ERROR_PASSIVE,
         BusState.ERROR_ACTIVE),
        (b.CAN_ERR_BUSOFF, _err(), BusState.ERROR_PASSIVE, BusState.BUS_OFF),
        (b.CAN_ERR_RESTARTED, _err(), BusState.BUS_OFF, BusState.ERROR_ACTIVE),
        (b.CAN_ERR_PROT | b.CAN_ERR_BUSERROR, _err(), BusState.ERROR_WARNING,
         BusState.ERROR_WARNING),
    ],
    ids=["warning", "passive", "back-to-active", "bus-off", "restarted", "bus-error-only"],
)
def test_error_frame_states(
    err_class: int, data: bytes, before: BusState, after: BusState
) -> None:
    stats = BusStats()
    assert b.interpret_error_frame(err_class, data, before, stats) is after
    assert stats.error_frames == 1
    assert stats.bus_off == (1 if after is BusState.BUS_OFF else 0)


def test_error_counters_are_recorded() -> None:
    stats = BusStats()
    b.interpret_error_frame(b.CAN_ERR_CNT | b.CAN_ERR_LOSTARB, _err(tx=97, rx=3),
                            BusState.ERROR_ACTIVE, stats)
    assert (stats.tx_error_counter, stats.rx_error_counter, stats.lost_arbitration) == (97, 3, 1)


def test_filters_for_each_side() -> None:
    assert b.daemon_filters([1, 3]) == [
        # the master's frames: only another master's arrive (own frames are not echoed)
        CanFilter(0x080), CanFilter(0x000), CanFilter(0x200, 0x7F0),
        CanFilter(0x181), CanFilter(0x701), CanFilter(0x081),
        CanFilter(0x183), CanFilter(0x703), CanFilter(0x083),
    ]
    assert b.board_filters() == [CanFilter(0x080), CanFilter(0x000), CanFilter(0x200)]
    assert b.board_filters([1])[-1] == CanFilter(0x201)
    with pytest.raises(ConfigError, match=r"node id 128 out of range \[1, 127\]"):
        b.daemon_filters([128])
    with pytest.raises(ConfigError, match="leg slot 16 out of range"):
        b.board_filters([16])
