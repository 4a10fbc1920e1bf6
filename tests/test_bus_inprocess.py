"""The in-process bus against python-can's virtual interface, and waiting on several buses."""

from __future__ import annotations

import threading
import time
import uuid
from collections.abc import Callable, Iterator, Sequence

import pytest

from drivers import bus as b
from drivers import protocol as p
from drivers.bus import CanBus, CanFilter, InProcessNetwork, wait_any
from tdarc_hil.base.errors import BusError, EncodeError

Opener = Callable[[str, Sequence[CanFilter] | None], CanBus]


@pytest.fixture(params=["inprocess", "virtual"])
def opener(request: pytest.FixtureRequest) -> Iterator[Opener]:
    """Opens buses on one channel of either transport; closes them at the end."""
    net = InProcessNetwork()
    opened: list[CanBus] = []

    def open_(channel: str, filters: Sequence[CanFilter] | None = None) -> CanBus:
        bus = (net.open(channel, filters=filters) if request.param == "inprocess"
               else b.open_bus("virtual", channel, filters=filters))
        opened.append(bus)
        return bus

    yield open_
    for bus in opened:
        bus.close()


def _conversation(open_: Opener) -> list[list[tuple[int, bytes]]]:
    """SYNC, three boards' replies (one not the daemon's), heartbeats, TORQUE, COMMAND."""
    channel = f"conv-{uuid.uuid4().hex[:8]}"
    daemon = open_(channel, b.daemon_filters([1, 2, 3]))
    boards = [open_(channel, b.board_filters()) for _ in range(3)]
    sniffer = open_(channel, None)
    for k in range(5):
        daemon.send(*p.make_sync_frame(k))
        for node, board in enumerate(boards, start=1):
            board.send(*p.make_state_frame(node, 0.1 * node, -0.2 * k, k, p.StatusBits.ENABLED))
        boards[2].send(*p.make_state_frame(9, 0.0, 0.0, k))  # filtered out by the daemon
        boards[0].send(*p.make_heartbeat_frame(1, p.BoardState.ENABLED, k))
        daemon.send(*p.make_torque_frame(0, (1.0, -k, 0.5), k, enable=True))
    daemon.send(*p.make_command_frame(p.Command.DISARM, 0))
    time.sleep(0.01)  # python-can's queues are filled by the senders' calls; nothing to wait for
    return [[(f.can_id, f.data) for f in bus.drain()] for bus in (daemon, *boards, sniffer)]


def test_both_transports_deliver_the_same_frames_in_the_same_order() -> None:
    net = InProcessNetwork()
    opened: list[CanBus] = []

    def track(bus: CanBus) -> CanBus:
        opened.append(bus)
        return bus

    try:
        inproc = _conversation(lambda ch, filters: track(net.open(ch, filters=filters)))
        assert net.channels != ()
        virtual = _conversation(lambda ch, filters: track(b.open_bus("virtual", ch,
                                                                     filters=filters)))
        assert virtual == inproc
    finally:
        for bus in opened:
            bus.close()
    daemon, board1, _, _, sniffer = inproc
    assert len(daemon) == 5 * 4  # 3 STATE + 1 HEARTBEAT per cycle, not node 9's
    assert len(board1) == 5 * 2 + 1  # SYNC and TORQUE per cycle, the COMMAND
    assert len(sniffer) == 5 * 7 + 1  # everything but its own (it sent nothing)
    assert net.channels == ()  # nothing left open on the network


def test_own_frames_are_not_echoed_and_payloads_are_not_shared(opener: Opener) -> None:
    rx, tx = opener("echo", None), opener("echo", None)
    payload = bytearray(b"\x01\x02")
    assert tx.send(p.SYNC_ID, payload)  # type: ignore[arg-type]
    payload[0] = 0xFF  # the sender reuses its buffer
    assert tx.recv(0.0) is None
    frame = rx.recv(0.1)
    assert frame is not None and frame.data == b"\x01\x02"
    assert (tx.stats.tx_frames, rx.stats.rx_frames) == (1, 1)


def test_bad_frames_and_closed_buses_are_refused(opener: Opener) -> None:
    bus = opener("bad", None)
    with pytest.raises(EncodeError, match="does not fit 11 bits"):
        bus.send(0x800, b"")
    with pytest.raises(EncodeError, match="9 data bytes, at most 8"):
        bus.send(0x080, bytes(9))
    bus.close()
    bus.close()
    for use in (lambda: bus.send(0x080, b"\x00\x00"), lambda: bus.recv(0.0), bus.drain):
        with pytest.raises(BusError, match=r"bus bad \(.*\) is closed"):
            use()


def test_a_full_in_process_queue_loses_the_frame_for_that_bus_only() -> None:
    net = InProcessNetwork()
    small = net.open("q", rx_queue_size=2)
    large = net.open("q")
    sender = net.open("q")
    assert [sender.send(*p.make_sync_frame(i)) for i in range(3)] == [True, True, False]
    assert (sender.stats.tx_frames, sender.stats.tx_dropped) == (2, 1)
    assert [f.data for f in small.drain()] == [b"\x00\x00", b"\x01\x00"]
    assert len(large.drain()) == 3
    for bus in (small, large, sender):
        bus.close()


def test_a_wait_gives_the_other_side_its_turn_and_returns_at_once() -> None:
    net = InProcessNetwork()
    daemon = net.open("leg", filters=b.daemon_filters([1]))
    board = net.open("leg", filters=b.board_filters())
    turns: list[int] = []

    def answer() -> None:  # a board that answers every SYNC it has been sent
        for rx in board.drain():
            sync = p.decode(rx.can_id, rx.data)
            assert isinstance(sync, p.SyncFrame)
            turns.append(sync.counter)
            board.send(*p.make_state_frame(1, 0.0, 0.0, sync.counter, p.StatusBits(0)))
            # a service that waits on its own channel does not run itself again
            assert not board.wait(0.0)

    board.set_service(answer)
    assert daemon.recv(0.0) is None and turns == []  # polling is not a turn
    daemon.send(*p.make_sync_frame(7))
    start = time.monotonic()
    assert wait_any([daemon], 1.0)
    frame = daemon.recv(0.0)
    assert frame is not None and p.decode(frame.can_id, frame.data) == p.StateFrame(
        1, 0.0, 0.0, 7, p.StatusBits(0))
    # nothing sent: the board has nothing to answer and nothing else can ever arrive
    assert not wait_any([daemon], 1.0)
    assert daemon.recv(1.0) is None
    assert time.monotonic() - start < 0.5
    assert turns == [7]
    board.set_service(None)
    daemon.send(*p.make_sync_frame(8))
    assert not daemon.wait(1.0) and turns == [7]
    board.close()
    daemon.close()


def test_wait_any_over_virtual_buses_wakes_on_a_frame_from_another_thread_without_polling(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    from drivers.bus.virtual import SignalledVirtualBus

    reads = [0]
    take_all = SignalledVirtualBus.take_all

    def counted(self: SignalledVirtualBus, max_items: int) -> object:
        reads[0] += 1
        return take_all(self, max_items)

    monkeypatch.setattr(SignalledVirtualBus, "take_all", counted)
    tag = uuid.uuid4().hex[:8]
    a, b2 = (b.open_bus("virtual", f"{tag}-{i}") for i in range(2))
    peer = b.open_bus("virtual", f"{tag}-1")
    try:
        assert isinstance(a.fileno(), int) and isinstance(b2.fileno(), int)
        start = time.monotonic()
        assert not wait_any([a, b2], 0.05)
        assert 0.04 <= time.monotonic() - start < 1.0
        # the frame comes from another thread while the wait blocks on both buses at once:
        # woken by the enqueue, with no read of either queue in the meantime
        timer = threading.Timer(0.1, lambda: peer.send(*p.make_sync_frame(3)))
        timer.start()
        start = time.monotonic()
        assert wait_any([a, b2], 30.0)
        assert time.monotonic() - start < 10.0
        timer.join()
        assert reads == [0]
        peer.send(*p.make_sync_frame(4))
        assert wait_any([a, b2], 0.0)
        assert [f.data for f in b2.drain()] == [b"\x03\x00", b"\x04\x00"]
        assert b2.stats.rx_frames == 2
        assert not wait_any([a, b2], 0.0)  # drained: no longer readable
    finally:
        for bus in (a, b2, peer):
            bus.close()


def test_without_a_descriptor_a_virtual_bus_is_waited_on_by_reading_and_keeps_the_frame(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    # a python-can whose virtual bus cannot be given a descriptor: python-can's own bus
    import drivers.bus.virtual

    monkeypatch.setattr(drivers.bus.virtual, "open_signalled", lambda *args: None)
    tag = uuid.uuid4().hex[:8]
    a, b2 = (b.open_bus("virtual", f"{tag}-{i}") for i in range(2))
    peer = b.open_bus("virtual", f"{tag}-1")
    try:
        assert a.fileno() is None
        start = time.monotonic()
        assert not wait_any([a, b2], 0.05)
        assert 0.04 <= time.monotonic() - start < 1.0
        timer = threading.Timer(0.05, lambda: peer.send(*p.make_sync_frame(3)))
        timer.start()
        assert wait_any([a, b2], 30.0)
        timer.join()
        peer.send(*p.make_sync_frame(4))
        time.sleep(0.01)
        # the frame the wait took is handed out first, then the rest in order
        assert [f.data for f in b2.drain()] == [b"\x03\x00", b"\x04\x00"]
        assert b2.stats.rx_frames == 2
    finally:
        for bus in (a, b2, peer):
            bus.close()
