"""Bad input to ``tdarc-hil run``: an exact message, exit status 2, and nothing half-started:
no frame on the bus, no summary file, no control socket left behind."""

from __future__ import annotations

import itertools
from collections.abc import Iterator
from pathlib import Path

import pytest

from drivers.bus import CanBus, open_bus
from tdarc_hil.cli import main
from tdarc_hil.resources import config_path
from tests.scripted import Served

_n = itertools.count()
CCUB = config_path("ccub.toml").read_text()


@pytest.fixture
def listener() -> Iterator[tuple[str, CanBus]]:
    """A board-side bus on a private virtual channel: it sees anything the daemon sends."""
    channel = f"clierr{next(_n)}"
    bus = open_bus("virtual", channel)
    yield channel, bus
    bus.close()


def variant(tmp_path: Path, old: str, new: str) -> str:
    assert old in CCUB, old
    path = tmp_path / "robot.toml"
    path.write_text(CCUB.replace(old, new, 1))
    return str(path)


CASES = [
    ("missing-file", lambda t: ["--config", str(t / "nope.toml")],
     "{t}/nope.toml: no such config file"),
    ("unknown-key", lambda t: ["--config", variant(t, "[safety]\n", "[safety]\nbrakes = 1\n")],
     "{t}/robot.toml: safety.brakes = 1: unknown key; known: arm_timeout_s,"),
    ("wrong-type", lambda t: ["--config", variant(t, "alpha = 4.0", 'alpha = "four"')],
     "{t}/robot.toml: controller.alpha = \"four\": must be a number"),
    ("negative-gain", lambda t: ["--config", variant(t, "kd = 24.0", "kd = -24.0")],
     "{t}/robot.toml: controller.kd = -24.0: must be > 0 1/s"),
    ("duplicate-node", lambda t: ["--config", variant(t, "node_id = 3", "node_id = 2")],
     "{t}/robot.toml: legs[0].joints[2].node_id = 2: duplicates joint 'r_knee' on channel"),
    ("unknown-scenario", lambda t: ["--scenario", "s9"],
     "scenario 's9' is neither a file nor a shipped name; shipped: s1-fast, s1-slow, s2"),
    ("one-channel-for-two-legs", lambda t: ["--channel", "vcan0"],
     "--channel gives 1 channel(s) (vcan0) for 2 legs (right, left)"),
    ("non-positive-seconds", lambda t: ["--seconds", "0"], "--seconds 0.0 must be > 0"),
    ("bus-over-its-load-budget",
     lambda t: ["--config", variant(t, "bitrate = 1_000_000", "bitrate = 500_000")],
     "CAN bus load over the limit: bus {ch}: 123.6 % > limit 80 % (618 bits = 1236 us of"
     " 1000 us per cycle at 500000 bit/s, 3 boards, 1 torque frame(s)); bus {ch}-l:"),
]


@pytest.mark.parametrize(("make_args", "message"), [c[1:] for c in CASES],
                         ids=[c[0] for c in CASES])
def test_bad_input_is_named_and_nothing_starts(
    tmp_path: Path, listener: tuple[str, CanBus], capsys: pytest.CaptureFixture[str],
    make_args: object, message: str,
) -> None:
    channel, bus = listener
    summary = tmp_path / "summary.json"
    sock = tmp_path / "ctl.sock"
    args = ["run", "--interface", "virtual", "--channel", f"{channel},{channel}-l",
            "--summary", str(summary), "--control-socket", str(sock), "--seconds", "1",
            *make_args(tmp_path)]  # type: ignore[operator]
    assert main(args) == 2
    err = capsys.readouterr().err
    assert f"tdarc-hil: error: {message.format(t=tmp_path, ch=channel)}" in err
    assert bus.drain() == []  # no SYNC, no torque frame
    assert not summary.exists()
    assert not sock.exists()


def test_a_channel_that_does_not_exist_is_named(tmp_path: Path,
                                                capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["run", "--interface", "socketcan", "--channel", "vcan97,vcan98",
                 "--summary", str(tmp_path / "s.json"), "--no-control-socket"]) == 2
    assert "tdarc-hil: error: no such CAN interface vcan97" in capsys.readouterr().err
    assert not (tmp_path / "s.json").exists()


def test_a_control_socket_in_use_stops_start_up_with_every_bus_closed(
    tmp_path: Path, listener: tuple[str, CanBus], capsys: pytest.CaptureFixture[str],
) -> None:
    channel, bus = listener
    sock = tmp_path / "ctl.sock"
    other = Served(sock)  # another daemon's socket, alive
    try:
        rc = main(["run", "--interface", "virtual", "--channel", f"{channel},{channel}-l",
                   "--control-socket", str(sock), "--seconds", "1"])
    finally:
        other.close()
    assert rc == 2
    assert f"control socket {sock} is in use: is another daemon running?" in \
        capsys.readouterr().err
    assert bus.drain() == []
