"""Bad input to ``tdarc-hil run``: an exact message, exit status 2, and nothing half-started:
no frame on the bus, no summary file, no control socket left behind."""

from __future__ import annotations

import itertools
import os
from collections.abc import Iterator
from pathlib import Path

import pytest

from drivers.bus import CanBus, open_bus
from tdarc_hil.base.resources import config_path
from tdarc_hil.cli.main import main
from tests.helpers.configs import variant
from tests.helpers.peers import Served

_n = itertools.count()
CCUB = config_path("ccub.toml").read_text()


@pytest.fixture
def listener() -> Iterator[tuple[str, CanBus]]:
    """A board-side bus on a private virtual channel: it sees anything the daemon sends."""
    channel = f"clierr{next(_n)}"
    bus = open_bus("virtual", channel)
    yield channel, bus
    bus.close()


def modified(tmp_path: Path, old: str, new: str) -> str:
    return str(variant(tmp_path, (old, new)))


def renamed_knee_and_a_fault_on_it(t: Path) -> list[str]:
    """A robot whose right knee is ``r_knee_x`` run with a scenario that silences ``r_knee``."""
    scn = t / "scn.toml"
    scn.write_text(config_path("scenarios/s1-slow.toml").read_text()
                   + '\n[[faults]]\nkind = "silence_board"\ntarget = "r_knee"\nt_start_s = 1.0\n')
    return ["--config", modified(t, 'name = "r_knee"', 'name = "r_knee_x"'),
            "--scenario", str(scn)]


def fifo(t: Path) -> str:
    os.mkfifo(t / "robot.toml")
    return str(t / "robot.toml")


def symlink_loop(t: Path) -> str:
    (t / "a.toml").symlink_to(t / "b.toml")
    (t / "b.toml").symlink_to(t / "a.toml")
    return str(t / "a.toml")


def written(t: Path, data: bytes, name: str = "robot.toml") -> str:
    (t / name).write_bytes(data)
    return str(t / name)


PNG = b"\x89PNG\r\n\x1a\n\x00\x00\x00\rIHDR" + bytes(range(256))

# the file-kind table: every path the programs read is checked before it is read
FILE_KINDS = [
    ("config-fifo", lambda t: ["--config", fifo(t)],
     "{t}/robot.toml: is a FIFO, not a config file"),
    ("config-directory", lambda t: ["--config", str(t)], "{t}: is a directory, not a config file"),
    ("config-dev-zero", lambda t: ["--config", "/dev/zero"],
     "/dev/zero: is a character device, not a config file"),
    ("config-symlink-loop", lambda t: ["--config", symlink_loop(t)],
     "{t}/a.toml: a symlink loop, not a config file"),
    ("config-random-bytes", lambda t: ["--config", written(t, bytes(range(128, 256)) * 4)],
     "{t}/robot.toml: not UTF-8 text (byte 0, line 1): not a config file"),
    ("config-png", lambda t: ["--config", written(t, PNG)],
     "{t}/robot.toml: not UTF-8 text (byte 0, line 1): not a config file"),
    ("config-nul", lambda t: ["--config", written(t, CCUB.encode() + b"\x00")],
     "{t}/robot.toml: holds a NUL character: not a config file"),
    ("config-too-large", lambda t: ["--config", written(t, b"#" * (2 << 20))],
     "{t}/robot.toml: 2097152 bytes, larger than the 1048576 bytes a config file may have"),
    ("config-nested-too-deep", lambda t: ["--config", written(t, b"a = " + b"[" * 100_000)],
     "{t}/robot.toml: not valid TOML"),
    ("scenario-fifo", lambda t: ["--scenario", fifo(t)],
     "{t}/robot.toml: is a FIFO, not a scenario file"),
    ("scenario-directory", lambda t: ["--scenario", str(t) + "/"],
     "{t}: is a directory, not a scenario file"),
    ("scenario-symlink-loop", lambda t: ["--scenario", symlink_loop(t)],
     "{t}/a.toml: a symlink loop, not a scenario file"),
    ("scenario-png", lambda t: ["--scenario", written(t, PNG, "s.toml")],
     "{t}/s.toml: not UTF-8 text (byte 0, line 1): not a scenario file"),
    ("scenario-missing", lambda t: ["--scenario", str(t / "none.toml")],
     "{t}/none.toml: no such scenario file"),
    ("zenoh-config-fifo", lambda t: ["--telemetry", "--zenoh-config", fifo(t)],
     "--zenoh-config {t}/robot.toml: is a FIFO, not a Zenoh config file"),
]

CASES = [
    *FILE_KINDS,
    # the scenario's joint names resolve against the robot it is run on (the config's table)
    ("scenario-joint-not-the-robots", renamed_knee_and_a_fault_on_it,
     '{t}/scn.toml: faults[0].target = "r_knee": must be one of r_hip_pitch, r_knee_x,'
     " r_ankle_pitch, l_hip_pitch, l_knee, l_ankle_pitch; did you mean r_knee_x?"),
    ("robot-name-a-path", lambda t: ["--config", modified(t, 'name = "ccub"', 'name = "../../x"')],
     '{t}/robot.toml: robot.name = "../../x": must be a name'),
    ("spin-beyond-the-period", lambda t: ["--spin-us", "1000"],
     "--spin-us 1000 must be < the control period 1000 us"),
    ("missing-file", lambda t: ["--config", str(t / "nope.toml")],
     "{t}/nope.toml: no such config file"),
    ("unknown-key", lambda t: ["--config", modified(t, "[safety]\n", "[safety]\nbrakes = 1\n")],
     "{t}/robot.toml: safety.brakes = 1: unknown key; known: arm_timeout_s,"),
    ("wrong-type", lambda t: ["--config", modified(t, "alpha = 4.0", 'alpha = "four"')],
     "{t}/robot.toml: controller.alpha = \"four\": must be a number"),
    ("negative-gain", lambda t: ["--config", modified(t, "kd = 24.0", "kd = -24.0")],
     "{t}/robot.toml: controller.kd = -24.0: out of range (0, 2000] 1/s"),
    ("duplicate-node", lambda t: ["--config", modified(t, "node_id = 3", "node_id = 2")],
     "{t}/robot.toml: legs[0].joints[2].node_id = 2: duplicates joint 'r_knee' on channel"),
    ("unknown-scenario", lambda t: ["--scenario", "s9"],
     "scenario 's9' is neither a file nor a shipped name; shipped: s1-fast, s1-slow, s2"),
    ("one-channel-for-two-legs", lambda t: ["--channel", "vcan0"],
     "--channel gives 1 channel(s) (vcan0) for 2 legs (right, left)"),
    ("bus-over-its-load-budget",
     lambda t: ["--config", modified(t, "bitrate = 1_000_000", "bitrate = 500_000")],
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


# the CLI numbers: one line each, exit 2, before anything is opened
NUMBERS = [
    (["run", "--seconds", "inf"], "argument --seconds: 'inf' must be a finite number of seconds"),
    (["run", "--seconds", "nan"], "argument --seconds: 'nan' must be a finite number"),
    (["run", "--seconds", "0"], "argument --seconds: '0' must be a finite number of seconds in"),
    (["run", "--seconds", "-5"], "argument --seconds: '-5' must be a finite number"),
    (["run", "--cpus", "99"], "argument --cpus: '99': no CPU 99 here"),
    (["run", "--cpus", "x"], "argument --cpus: 'x': expected e.g. 1 or 0,1"),
    (["run", "--spin-us", "-5"], "argument --spin-us: '-5' must be an integer in [0, 100000]"),
    (["run", "--rt-priority", "100"], "argument --rt-priority: '100' must be an integer in"),
    (["run", "--telemetry-port", "0"], "argument --telemetry-port: '0' must be an integer in"),
    (["demo", "--seconds", "1e12"], "argument --seconds: '1e12' must be a finite number of"
                                    " seconds in (0, 3600]"),
    (["compare", "--jobs", "0"], "argument --jobs: '0' must be an integer in [1, 64]"),
    (["paper", "run", "--T", "1e12"], "argument --T: '1e12' must be a finite number of seconds"),
    (["paper", "run", "--L", "0"], "argument --L: '0' must be a finite number in (0, 1]"),
    (["ctl", "--timeout", "-1", "status"], "argument --timeout: '-1' must be a finite number"),
    (["ctl", "--timeout", "0", "status"], "argument --timeout: '0' must be a finite number"),
    (["watch", "--refresh", "0", "--once"], "argument --refresh: '0' must be a finite number in"),
    (["watch", "--timeout", "inf", "--once"], "argument --timeout: 'inf' must be a finite"),
    (["bench", "--seconds", "inf"], "argument --seconds: 'inf' must be a finite number"),
]


@pytest.mark.parametrize(("argv", "message"), NUMBERS, ids=[" ".join(n[0]) for n in NUMBERS])
def test_cli_numbers_are_checked_in_one_line(
    tmp_path: Path, listener: tuple[str, CanBus], capsys: pytest.CaptureFixture[str],
    argv: list[str], message: str,
) -> None:
    _channel, bus = listener
    with pytest.raises(SystemExit) as info:
        main(argv)
    assert info.value.code == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and message in err, err
    assert bus.drain() == []
