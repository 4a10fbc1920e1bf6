"""Linux network interfaces as the SocketCAN backends see them: checks and counters in sysfs."""

from __future__ import annotations

import socket
from pathlib import Path
from typing import Final

from tdarc_hil.base.errors import BusError, InterfaceDownError

ARPHRD_CAN: Final = 280
IFF_UP: Final = 0x1
#: Where Linux describes network interfaces; tests may point it elsewhere.
SYSFS_NET: Final = Path("/sys/class/net")


def up_hint(channel: str) -> str:
    """The command that creates or brings up ``channel``."""
    if channel.startswith("vcan"):
        return (
            f"create and bring it up with `sudo ip link add dev {channel} type vcan;"
            f" sudo ip link set up {channel}`"
        )
    return f"bring it up with `sudo ip link set {channel} up type can bitrate 1000000`"


def down_error(channel: str, detail: str) -> InterfaceDownError:
    """``channel`` is down (``detail``), with the command that brings it up."""
    return InterfaceDownError(f"{channel} is down ({detail}); {up_hint(channel)}")


def check_interface(channel: str, sysfs: Path = SYSFS_NET) -> None:
    """Check that ``channel`` is an existing CAN network interface that is up.

    Raises
    ------
    BusError
        No such interface, or not a CAN interface.
    InterfaceDownError
        The interface exists but is administratively or operationally down.
    """
    base = sysfs / channel
    if not channel or "/" in channel or not base.is_dir():
        no_can = "" if _kernel_has_can() else " (and this kernel has no SocketCAN support)"
        raise BusError(f"no such CAN interface {channel}; {up_hint(channel)}{no_can}")
    try:
        dev_type = int((base / "type").read_text())
        flags = int((base / "flags").read_text(), 16)
        operstate = (base / "operstate").read_text().strip()
    except (OSError, ValueError) as err:
        raise BusError(f"cannot read the state of {channel} under {base}: {err}") from err
    if dev_type != ARPHRD_CAN:
        raise BusError(f"{channel} is not a CAN interface (link type {dev_type}, CAN is 280)")
    if not flags & IFF_UP:
        raise down_error(channel, "administratively down")
    if operstate in ("down", "lowerlayerdown", "notpresent"):
        raise down_error(channel, f"operstate {operstate}")


def _kernel_has_can() -> bool:
    try:
        socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW).close()
    except OSError:
        return False
    return True


def sysfs_link_frames(channel: str) -> int | None:
    """The frames interface ``channel`` has received (``statistics/rx_packets``: on vcan
    every frame sent on it, on a CAN controller every frame of other nodes), or None."""
    try:
        return int((SYSFS_NET / channel / "statistics" / "rx_packets").read_text())
    except (OSError, ValueError):
        return None
