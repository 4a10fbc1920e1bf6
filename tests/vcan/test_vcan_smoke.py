"""Smoke tests of real SocketCAN: proof that the vcan tests really run on vcan interfaces.

They need the interfaces named by ``$TDARC_VCAN0``/``$TDARC_VCAN1`` (default ``vcan0``/``vcan1``);
run them with ``python -m harness.vcan tests/vcan``, which creates the interfaces here or
boots User-Mode Linux where this kernel has no CAN support.
"""

from __future__ import annotations

import errno
import os
import select
import socket
import struct
import subprocess
import sys
import textwrap
from collections.abc import Iterator

import pytest

pytestmark = pytest.mark.vcan

VCAN0 = os.environ.get("TDARC_VCAN0") or "vcan0"
VCAN1 = os.environ.get("TDARC_VCAN1") or "vcan1"

# struct can_frame: u32 can_id (with the EFF/RTR/ERR flags), u8 len, 3 pad bytes, 8 data bytes.
CAN_FRAME = struct.Struct("=IB3x8s")
RECV_TIMEOUT_S = 2.0


def make_frame(can_id: int, data: bytes) -> bytes:
    return CAN_FRAME.pack(can_id, len(data), data.ljust(8, b"\0"))


def split_frame(frame: bytes) -> tuple[int, bytes]:
    can_id, length, data = CAN_FRAME.unpack(frame)
    return can_id, data[:length]


def open_raw(interface: str) -> socket.socket:
    sock = socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW)
    sock.bind((interface,))
    sock.settimeout(RECV_TIMEOUT_S)
    return sock


@pytest.fixture
def pair() -> Iterator[tuple[socket.socket, socket.socket]]:
    with open_raw(VCAN0) as sender, open_raw(VCAN0) as receiver:
        yield sender, receiver


def ip_link(*args: str) -> None:
    done = subprocess.run(["ip", "link", *args], capture_output=True, text=True, check=False)
    if done.returncode != 0:
        if "Operation not permitted" in done.stderr:
            pytest.skip(f"ip link {' '.join(args)} needs root: {done.stderr.strip()}")
        pytest.fail(f"ip link {' '.join(args)} failed: {done.stderr.strip()}")


@pytest.mark.parametrize(
    ("can_id", "data"),
    [
        pytest.param(0x123, bytes([1, 2, 3, 4, 5, 6, 7, 8]), id="standard-8-bytes"),
        pytest.param(0x7FF, b"", id="standard-highest-id-empty"),
        pytest.param(0x1ABCDE0 | socket.CAN_EFF_FLAG, b"\xde\xad", id="extended-2-bytes"),
    ],
)
def test_frame_reaches_another_socket(
    pair: tuple[socket.socket, socket.socket], can_id: int, data: bytes
) -> None:
    sender, receiver = pair
    sender.send(make_frame(can_id, data))
    assert split_frame(receiver.recv(CAN_FRAME.size)) == (can_id, data)


def test_sender_does_not_hear_itself(pair: tuple[socket.socket, socket.socket]) -> None:
    sender, receiver = pair
    sender.send(make_frame(0x42, b"\x01"))
    assert split_frame(receiver.recv(CAN_FRAME.size)) == (0x42, b"\x01")
    readable, _, _ = select.select([sender], [], [], 0.2)
    assert readable == [], "CAN_RAW_RECV_OWN_MSGS is off by default: no echo to the sender"


def test_send_on_a_downed_interface_fails_with_enetdown() -> None:
    with open_raw(VCAN1) as sock, open_raw(VCAN1) as listener:
        ip_link("set", VCAN1, "down")
        try:
            with pytest.raises(OSError) as caught:
                sock.send(make_frame(0x100, b"\x00"))
            assert caught.value.errno == errno.ENETDOWN, os.strerror(caught.value.errno or 0)
        finally:
            ip_link("set", VCAN1, "up")
        # Every socket bound to the interface was told: its next recv reports ENETDOWN once,
        # even after the link is back up.  Then the bus carries frames again.
        sock.send(make_frame(0x101, b"\x01"))
        with pytest.raises(OSError) as pending:
            listener.recv(CAN_FRAME.size)
        assert pending.value.errno == errno.ENETDOWN
        assert split_frame(listener.recv(CAN_FRAME.size)) == (0x101, b"\x01")


ECHO_CHILD = textwrap.dedent(
    """
    import socket, struct, sys
    FRAME = struct.Struct("=IB3x8s")
    sock = socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW)
    sock.setsockopt(socket.SOL_CAN_RAW, socket.CAN_RAW_FILTER, struct.pack("=II", 0x200, 0x7FF))
    sock.bind((sys.argv[1],))
    sock.settimeout(20)
    print("ready", flush=True)
    for _ in range(int(sys.argv[2])):
        can_id, length, data = FRAME.unpack(sock.recv(FRAME.size))
        reply = bytes(reversed(data[:length]))
        sock.send(FRAME.pack(0x201, length, reply.ljust(8, b"\\0")))
    """
)


def test_two_processes_exchange_frames() -> None:
    rounds = 20
    with open_raw(VCAN0) as sock:
        sock.setsockopt(socket.SOL_CAN_RAW, socket.CAN_RAW_FILTER, struct.pack("=II", 0x201, 0x7FF))
        child = subprocess.Popen(
            [sys.executable, "-c", ECHO_CHILD, VCAN0, str(rounds)],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        try:
            assert child.stdout is not None
            assert child.stdout.readline().strip() == "ready"
            for n in range(rounds):
                payload = bytes([n, n + 1, n + 2])
                sock.send(make_frame(0x200, payload))
                assert split_frame(sock.recv(CAN_FRAME.size)) == (0x201, payload[::-1])
            _, stderr = child.communicate(timeout=20)
            assert child.returncode == 0, stderr
        finally:
            if child.poll() is None:
                child.kill()
                child.communicate()
