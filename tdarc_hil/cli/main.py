"""The ``tdarc-hil`` command line: one sub-command per module of :mod:`tdarc_hil.cli.commands`.

Each command module exposes ``NAME``, ``HELP``, ``add_arguments(parser)`` and
``run(args) -> int``. Only this module turns errors into exit codes: a
:class:`~tdarc_hil.base.errors.TdarcError` prints ``tdarc-hil: error: ...`` and exits 2.
"""

from __future__ import annotations

import argparse
import gc
import importlib
import logging
import os
import sys
from collections.abc import Sequence
from types import ModuleType
from typing import NoReturn

from tdarc_hil import __version__
from tdarc_hil.base.errors import TdarcError

#: Sub-command modules under ``tdarc_hil.cli.commands``, in the order ``--help`` lists them.
COMMANDS = ("demo", "run", "monitor", "ctl", "compare", "report", "watch", "paper", "sweep",
            "tune", "calibrate", "busload", "bench", "export")

#: Exit code for bad input (config, arguments) and for refusing to start.
EXIT_USAGE = 2


def _load_commands(names: Sequence[str] = COMMANDS) -> list[ModuleType]:
    modules = []
    for name in names:
        try:
            modules.append(importlib.import_module(f"tdarc_hil.cli.commands.{name}"))
        except ModuleNotFoundError as err:
            if err.name != f"tdarc_hil.cli.commands.{name}":
                raise
    return modules


class _Parser(argparse.ArgumentParser):
    """Bad arguments in one line (``tdarc-hil run: error: ...``), exit 2, as any bad input."""

    def error(self, message: str) -> NoReturn:
        self.exit(EXIT_USAGE, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


class _Help(argparse.RawDescriptionHelpFormatter):
    """Epilogs as written; every option's help ends with its default unless it says it."""

    def _get_help_string(self, action: argparse.Action) -> str | None:
        text = action.help or ""
        if ("default" not in text and action.default is not None
                and action.default is not False and action.default != argparse.SUPPRESS
                and action.option_strings and action.nargs != 0):
            text += " (default %(default)s)"
        return text


def _common(parser: argparse.ArgumentParser, *, top: bool) -> None:
    """--log-level and --quiet: before the sub-command or after it, the same."""
    default = (lambda value: value) if top else (lambda value: argparse.SUPPRESS)
    parser.add_argument(
        "--log-level", default=default("INFO"), choices=["DEBUG", "INFO", "WARNING", "ERROR"],
        help="stderr log level (default INFO)",
    )
    if "--quiet" in parser._option_string_actions:  # the command's own, with the same meaning
        return
    parser.add_argument(
        "-q", "--quiet", action="store_true", default=default(False),
        help="no progress display and only warnings and errors on stderr (default: progress"
             " on a terminal, INFO)",
    )


def _command_named(argv: Sequence[str]) -> str | None:
    """The sub-command ``argv`` names, if its first word after the top-level options is
    one; None otherwise (no command, ``--help``, a typo: the parser then has them all)."""
    words = iter(argv)
    for word in words:
        if word == "--log-level":
            next(words, None)
        elif not word.startswith("-"):
            return word if word in COMMANDS else None
    return None


def build_parser(argv: Sequence[str] | None = None) -> argparse.ArgumentParser:
    """The command line's parser: every sub-command, or with ``argv`` naming one only that
    one (its module alone imported: the others' imports cost every command's start)."""
    parser = _Parser(
        prog="tdarc-hil",
        description="1 kHz TDARC torque-control daemon over SocketCAN, and its tools.",
    )
    parser.add_argument("--version", action="version", version=f"%(prog)s {__version__}")
    _common(parser, top=True)
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    from tdarc_hil.cli.examples import EXAMPLES

    named = None if argv is None else _command_named(argv)
    for module in _load_commands(COMMANDS if named is None else (named,)):
        cmd = sub.add_parser(module.NAME, help=module.HELP, description=module.HELP,
                             epilog=getattr(module, "EPILOG", None) or EXAMPLES.get(module.NAME),
                             formatter_class=_Help)
        module.add_arguments(cmd)
        _common(cmd, top=False)
        for action in cmd._actions:  # nested commands (paper fig1|fig2|run) look the same
            if isinstance(action, argparse._SubParsersAction):
                for name, nested in action.choices.items():
                    nested.formatter_class = _Help
                    nested.epilog = nested.epilog or EXAMPLES.get(f"{module.NAME} {name}")
                    _common(nested, top=False)
        cmd.set_defaults(_run=module.run)
    return parser


def setup_logging(level: str) -> None:
    """Log to stderr in a journald-friendly form: no timestamps, a level tag, the logger.

    On a terminal each line first clears the current one, so that a log line never lands
    behind a progress bar (which redraws itself below it); elsewhere the lines are plain.
    """
    clear = "\r\x1b[K" if sys.stderr.isatty() else ""
    logging.basicConfig(
        level=level, stream=sys.stderr, format=clear + "%(levelname)s %(name)s: %(message)s"
    )


def main(argv: Sequence[str] | None = None) -> int:
    # no command renders MuJoCo: without this its import loads GLFW for a renderer nobody
    # uses (about 0.1 s of every emulator command's start); a MUJOCO_GL given is kept
    os.environ.setdefault("MUJOCO_GL", "disable")
    program = argv is None  # the program itself (not a caller's main([...])): it exits next
    if argv is None:
        argv = sys.argv[1:]
    parser = build_parser(argv)
    args = parser.parse_args(argv)
    setup_logging("WARNING" if args.quiet and args.log_level in ("DEBUG", "INFO")
                  else args.log_level)
    try:
        return int(args._run(args))
    except TdarcError as err:
        print(f"tdarc-hil: error: {err}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        return 130
    finally:
        if program:
            # the command has closed what it opened; the interpreter's exit would otherwise
            # run a last garbage collection over every object the command made (numpy,
            # MuJoCo, the run's data: about 0.1 s of a demo's end) for nothing
            gc.freeze()


if __name__ == "__main__":
    sys.exit(main())
