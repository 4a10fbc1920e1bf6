"""One CLI shape: help and a default on every flag, examples on every command, common options
anywhere, one name for the control socket, ``ctl`` in words."""

from __future__ import annotations

import argparse
import logging
from collections.abc import Iterator
from pathlib import Path

import pytest

from tdarc_hil.cli import main as cli
from tdarc_hil.cli.commands.ctl import describe


def _commands(parser: argparse.ArgumentParser, path: str = "") -> Iterator[
        tuple[str, argparse.ArgumentParser]]:
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                yield f"{path} {name}".strip(), sub
                yield from _commands(sub, f"{path} {name}")


COMMANDS = list(_commands(cli.build_parser()))


@pytest.mark.parametrize(("name", "parser"), COMMANDS, ids=[n for n, _ in COMMANDS])
def test_every_flag_has_help_and_says_its_default(name: str,
                                                  parser: argparse.ArgumentParser) -> None:
    formatter = parser._get_formatter()
    for action in parser._actions:
        if not action.option_strings or action.help == argparse.SUPPRESS or \
                isinstance(action, argparse._HelpAction):
            continue
        text = formatter._expand_help(action) if action.help else ""
        assert text, f"{name} {action.option_strings[0]}: no help"
        if action.nargs != 0:  # takes a value: which one is used without the flag
            assert "default" in text, f"{name} {action.option_strings[0]}: {text!r}"


@pytest.mark.parametrize(("name", "parser"), COMMANDS, ids=[n for n, _ in COMMANDS])
def test_every_command_shows_examples(name: str, parser: argparse.ArgumentParser) -> None:
    if any(isinstance(a, argparse._SubParsersAction) for a in parser._actions):
        return  # `paper`: its sub-commands carry them
    assert parser.epilog and "examples:" in parser.epilog, name
    assert f"tdarc-hil {name.split(maxsplit=1)[0]}" in parser.epilog


@pytest.mark.parametrize("argv", [[name] for name in cli.COMMANDS]
                         + [["--log-level", "DEBUG", "-q", "demo"], ["-q", "paper", "fig1"]])
def test_a_command_named_gets_the_same_parser_as_with_every_command(argv: list[str]) -> None:
    """``tdarc-hil demo ...`` builds only demo's parser (the others' imports cost every
    start): its options, defaults and help are those of the full command line."""
    full = dict(_commands(cli.build_parser()))
    alone = dict(_commands(cli.build_parser(argv)))
    name = next(w for w in argv if w in cli.COMMANDS)
    assert {n.split()[0] for n in alone} == {name}
    for n, parser in alone.items():
        assert parser.format_help() == full[n].format_help(), n
    # no command named (a typo, --help alone): every command, as before
    assert set(dict(_commands(cli.build_parser(["--log-level", "INFO", "demoo"])))) \
        == set(full)


def test_log_level_and_quiet_work_before_and_after_the_command(
        capsys: pytest.CaptureFixture[str]) -> None:
    parser = cli.build_parser()
    assert parser.parse_args(["busload"]).log_level == "INFO"
    assert parser.parse_args(["--log-level", "DEBUG", "busload"]).log_level == "DEBUG"
    assert parser.parse_args(["busload", "--log-level", "ERROR"]).log_level == "ERROR"
    assert parser.parse_args(["busload", "-q"]).quiet
    assert not parser.parse_args(["busload"]).quiet
    root = logging.getLogger()
    old = root.level
    try:
        assert cli.main(["busload", "--quiet"]) == 0
        assert root.level == logging.WARNING
    finally:
        root.setLevel(old)
    capsys.readouterr()


def test_the_control_socket_has_one_name_in_run_demo_and_ctl() -> None:
    for name, parser in COMMANDS:
        flags = {s for a in parser._actions for s in a.option_strings
                 if a.help != argparse.SUPPRESS}
        assert "--socket" not in flags, name
        if name in ("run", "ctl"):
            assert "--control-socket" in flags, name


def test_ctl_says_in_words_what_the_daemon_answered() -> None:
    reply = {
        "robot": "ccub", "state": "FAULT", "cycle": 1234, "torque_scale": 0.1, "ok": False,
        "message": "faulted (stale): clear first",
        "fault": {"reason": "STALE_FEEDBACK", "message": "joint 'r_knee' feedback stale",
                  "cycle": 1200},
        "overruns": 2, "lateness": {"p99_us": 12.3, "max_us": 80.0},
        "compute": {"p99_us": 60.1},
        "legs": {"right": {"channel": "can0", "controller": "tdarc",
                           "boards": {"r_hip_pitch": "ENABLED", "r_knee": "FAULT"},
                           "counters": {"state_frames": 3600, "missed_replies": 4},
                           "bus": {"state": "ERROR_ACTIVE", "error_frames": 0,
                                   "tx_dropped": 0}}},
    }
    assert describe(reply) == (
        "ccub: FAULT (cycle 1234), TORQUE SCALE 0.1\n"
        "refused: faulted (stale): clear first\n"
        "fault: STALE_FEEDBACK: joint 'r_knee' feedback stale (cycle 1200);"
        " `tdarc-hil ctl clear` once it is fixed\n"
        "leg right (can0, tdarc): r_hip_pitch ENABLED, r_knee FAULT\n"
        "  state frames 3600, missed replies 4, bus ERROR_ACTIVE, error frames 0,"
        " tx dropped 0\n"
        "loop: lateness p99 12 us, max 80 us; compute p99 60 us; overruns 2\n")


def test_no_progress_bar_outside_a_terminal(tmp_path: Path,
                                            capsys: pytest.CaptureFixture[str]) -> None:
    assert cli.main(["demo", "--seconds", "0.2", "--no-record", "--out", str(tmp_path)]) == 0
    err = capsys.readouterr().err
    assert "\r" not in err and "\x1b" not in err and "#" not in err
