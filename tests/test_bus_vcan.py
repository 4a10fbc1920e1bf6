"""The bus layer on real SocketCAN (vcan): run with ``pytest -m vcan`` where vcan exists.

Interface names come from ``TDARC_VCAN0`` / ``TDARC_VCAN1`` (default vcan0 / vcan1). The
tests that take an interface down need root (``ip link set ... down``); inside User-Mode
Linux they run as root.
"""

from __future__ import annotations

import os
import shutil
import socket
import struct
import subprocess
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from drivers import bus as b
from drivers import protocol as p
from drivers.bus import BusState
from tdarc_hil.base.errors import BusError, InterfaceDownError

VCAN0 = os.environ.get("TDARC_VCAN0") or "vcan0"
VCAN1 = os.environ.get("TDARC_VCAN1") or "vcan1"

# tests/conftest.py skips these where the interfaces are missing (and fails them under the
# harness, TDARC_VCAN_REQUIRED=1); `python -m harness.vcan` boots User-Mode Linux.
pytestmark = pytest.mark.vcan
BACKENDS = ["raw", "python-can"]
needs_root = pytest.mark.skipif(os.geteuid() != 0, reason="needs root for ip link")


def _ip(*args: str) -> None:
    subprocess.run(["ip", "link", *args], check=True, timeout=10)


@pytest.fixture(params=BACKENDS)
def pair(request: pytest.FixtureRequest) -> Iterator[tuple[b.CanBus, b.CanBus]]:
    backend = str(request.param)
    daemon = b.open_bus("socketcan", VCAN0, filters=b.daemon_filters([1, 2, 3]),
                        backend=backend)
    board = b.open_bus("socketcan", VCAN0, filters=b.board_filters(), backend=backend)
    try:
        yield daemon, board
    finally:
        daemon.close()
        board.close()


def test_auto_backend_is_raw_for_socketcan() -> None:
    with b.open_bus("socketcan", VCAN0) as bus:
        assert isinstance(bus, b.RawSocketBus)


def test_cycle_over_vcan(pair: tuple[b.CanBus, b.CanBus]) -> None:
    daemon, board = pair
    before = time.monotonic_ns()
    assert daemon.send(*p.make_sync_frame(7))
    got = board.recv(timeout_s=1.0)
    assert got is not None
    assert p.decode(got.can_id, got.data) == p.SyncFrame(7)
    assert before <= got.stamp_ns <= time.monotonic_ns()
    for node in (1, 2, 3, 9):  # 9 is not one of the daemon's boards
        assert board.send(*p.make_state_frame(node, 0.1 * node, -0.2, 7, p.StatusBits.ENABLED))
    frames: list[p.DecodedFrame] = []
    while len(frames) < 3:
        frame = daemon.recv(timeout_s=1.0)
        assert frame is not None
        frames.append(p.decode(frame.can_id, frame.data))
    assert [getattr(f, "node_id", None) for f in frames] == [1, 2, 3]
    assert daemon.recv(timeout_s=0.05) is None  # node 9 filtered by the kernel
    assert daemon.send(*p.make_torque_frame(0, (1.0, -2.0, 3.0), 7, enable=True))
    got = board.recv(timeout_s=1.0)
    assert got is not None
    assert p.decode(got.can_id, got.data) == p.TorqueFrame(0, (1.0, -2.0, 3.0), 7, True)
    # no echo of one's own frames
    assert board.recv(timeout_s=0.05) is None


def test_raw_and_python_can_see_the_same_frames() -> None:
    with (
        b.open_bus("socketcan", VCAN0, backend="raw") as raw,
        b.open_bus("socketcan", VCAN0, backend="python-can") as pycan,
    ):
        sent = (p.make_sync_frame(1), p.make_heartbeat_frame(2, p.BoardState.FAULT, 5))
        for can_id, data in sent:
            assert raw.send(can_id, data)
            got = pycan.recv(timeout_s=1.0)
            assert got is not None
            assert (got.can_id, got.data) == (can_id, data)
            assert pycan.send(can_id, data)
            got = raw.recv(timeout_s=1.0)
            assert got is not None
            assert (got.can_id, got.data) == (can_id, data)


def test_separate_buses_do_not_mix() -> None:
    with b.open_bus("socketcan", VCAN0) as bus0, b.open_bus("socketcan", VCAN1) as bus1, \
            b.open_bus("socketcan", VCAN1) as other1:
        assert bus0.send(*p.make_sync_frame(3))
        assert bus1.recv(timeout_s=0.05) is None
        assert other1.recv(timeout_s=0.05) is None
        assert other1.send(*p.make_sync_frame(4))
        got = bus1.recv(timeout_s=1.0)
        assert got is not None
        assert got.data == b"\x04\x00"


def test_extended_and_rtr_frames_are_dropped_and_counted() -> None:
    frame = struct.Struct("=IB3x8s")
    with (
        socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW) as sock,
        b.open_bus("socketcan", VCAN0) as bus,
    ):
        sock.bind((VCAN0,))
        sock.send(frame.pack(0x181 | b.CAN_EFF_FLAG, 1, b"\x01"))
        sock.send(frame.pack(0x181 | b.CAN_RTR_FLAG, 8, b""))
        sock.send(frame.pack(0x080, 2, b"\x09\x00"))
        got = bus.recv(timeout_s=1.0)
        assert got is not None
        assert (got.can_id, got.data) == (0x080, b"\x09\x00")
        assert bus.stats.rx_ignored == 2


@pytest.mark.parametrize("backend", BACKENDS)
def test_drain_takes_the_queued_data_frames_in_order_and_counts_the_rest(backend: str) -> None:
    frame = struct.Struct("=IB3x8s")
    with (
        socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW) as sock,
        b.open_bus("socketcan", VCAN0, backend=backend) as bus,
    ):
        sock.bind((VCAN0,))
        sent = [(0x080, bytes([k, 0])) for k in range(5)]
        for k, (can_id, data) in enumerate(sent):
            sock.send(frame.pack(can_id, len(data), data.ljust(8, b"\0")))
            if k == 2:  # one the bus drops between them
                sock.send(frame.pack(0x181 | b.CAN_EFF_FLAG, 1, b"\x01"))
        deadline = time.monotonic() + 2.0
        got: list[b.RxFrame] = []
        while len(got) < len(sent) and time.monotonic() < deadline:
            assert bus.wait(0.5) or got
            got += bus.drain()
        after = time.monotonic_ns()
        assert [(f.can_id, f.data) for f in got] == sent
        assert all(0 < f.stamp_ns <= after for f in got)
        assert bus.stats.rx_frames == len(sent) and bus.stats.rx_ignored == 1
        assert bus.drain() == []
        for k in range(3):
            sock.send(frame.pack(0x080, 1, bytes([k]).ljust(8, b"\0")))
        assert bus.wait(1.0)
        time.sleep(0.05)  # all three queued
        assert [f.data for f in bus.drain(max_frames=2)] == [b"\x00", b"\x01"]
        assert [f.data for f in bus.drain()] == [b"\x02"]


def test_error_frames_become_bus_state() -> None:
    # vcan has no controller; a raw socket may still inject an error frame, as a
    # controller driver would. Skip where the kernel refuses that.
    frame = struct.Struct("=IB3x8s")
    with (
        socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW) as sock,
        b.open_bus("socketcan", VCAN0, filters=b.daemon_filters([1])) as bus,
    ):
        sock.bind((VCAN0,))
        try:
            sock.send(frame.pack(b.CAN_ERR_FLAG | b.CAN_ERR_BUSOFF, 8, bytes(8)))
        except OSError as err:
            pytest.skip(f"kernel refuses injected error frames: {err}")
        assert bus.recv(timeout_s=0.1) is None
        assert bus.state is BusState.BUS_OFF
        assert bus.stats.bus_off == 1


def test_missing_interface() -> None:
    with pytest.raises(BusError, match=r"^no such CAN interface vcan97"):
        b.open_bus("socketcan", "vcan97")


@needs_root
@pytest.mark.parametrize("backend", BACKENDS)
def test_interface_down_at_open_and_while_open(backend: str) -> None:
    bus = b.open_bus("socketcan", VCAN1, backend=backend)
    try:
        _ip("set", VCAN1, "down")
        with pytest.raises(InterfaceDownError, match=rf"^{VCAN1} is down"):
            bus.send(*p.make_sync_frame(1))
        with pytest.raises(InterfaceDownError, match=rf"^{VCAN1} is down \(administratively"):
            b.open_bus("socketcan", VCAN1, backend=backend)
    finally:
        _ip("set", VCAN1, "up")
        bus.close()
    with b.open_bus("socketcan", VCAN1, backend=backend) as again:
        assert again.send(*p.make_sync_frame(2))


@needs_root
def test_raw_recv_reports_the_interface_going_down() -> None:
    with b.open_bus("socketcan", VCAN1, backend="raw") as bus:
        try:
            _ip("set", VCAN1, "down")
            with pytest.raises(InterfaceDownError, match=rf"^{VCAN1} is down"):
                bus.recv(timeout_s=0.5)
        finally:
            _ip("set", VCAN1, "up")


def _tbf_available() -> bool:
    if os.geteuid() != 0 or shutil.which("tc") is None:
        return False
    if Path("/sys/module/sch_tbf").exists():
        return True
    module = Path(f"/usr/lib/uml/modules/{os.uname().release}/kernel/net/sched/sch_tbf.ko")
    tool = shutil.which("insmod") if module.exists() else None
    loaded = tool is not None and subprocess.run([tool, str(module)], check=False).returncode == 0
    return loaded or subprocess.run(["modprobe", "sch_tbf"], check=False).returncode == 0


@pytest.mark.parametrize("backend", BACKENDS)
def test_full_transmit_queue_is_counted_not_blocking(backend: str) -> None:
    # A slow token-bucket qdisc with a tiny queue makes the kernel refuse frames with
    # ENOBUFS, as a real CAN controller's full pfifo does: send must return False at once,
    # count the drop, and carry on.
    if not _tbf_available():
        pytest.skip("needs root, tc and the sch_tbf qdisc")
    subprocess.run(["tc", "qdisc", "add", "dev", VCAN1, "root", "tbf", "rate", "8kbit",
                    "burst", "64", "limit", "64"], check=True, timeout=10)
    try:
        with b.open_bus("socketcan", VCAN1, backend=backend) as bus:
            start = time.monotonic()
            results = [bus.send(*p.make_sync_frame(i)) for i in range(200)]
            elapsed = time.monotonic() - start
            assert results.count(False) == bus.stats.tx_dropped > 100
            assert bus.stats.tx_frames == results.count(True)
            assert elapsed < 1.0
    finally:
        subprocess.run(["tc", "qdisc", "del", "dev", VCAN1, "root"], check=False, timeout=10)
