"""What a process may do inside the systemd sandbox; prints one JSON object (tests/test_systemd.py).

Each entry is ``"ok"`` or the errno name of the refusal: AF_CAN and AF_PACKET sockets, a UDP
datagram to loopback and to a documentation address (192.0.2.1, never routed), and a mount.
"""

from __future__ import annotations

import ctypes
import errno
import json
import socket
from collections.abc import Callable


def _attempt(action: Callable[[], object]) -> str:
    try:
        action()
    except OSError as err:
        return errno.errorcode.get(err.errno or 0, str(err.errno))
    return "ok"


def _udp(addr: str) -> None:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.sendto(b"x", (addr, 9))


def _mount() -> None:
    libc = ctypes.CDLL(None, use_errno=True)
    if libc.mount(b"none", b"/mnt", b"tmpfs", 0, None) != 0:
        raise OSError(ctypes.get_errno(), "mount")


def main() -> None:
    print(json.dumps({  # noqa: T201 - the probe's output is its result
        "af_can": _attempt(lambda: socket.socket(socket.AF_CAN, socket.SOCK_RAW,
                                                 socket.CAN_RAW).close()),
        "af_packet": _attempt(lambda: socket.socket(socket.AF_PACKET, socket.SOCK_RAW).close()),
        "udp_loopback": _attempt(lambda: _udp("127.0.0.1")),
        "udp_other": _attempt(lambda: _udp("192.0.2.1")),
        "mount": _attempt(_mount),
    }))


if __name__ == "__main__":
    main()
