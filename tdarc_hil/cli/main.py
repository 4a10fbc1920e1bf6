"""The ``tdarc-hil`` command line: one sub-command per module of :mod:`tdarc_hil.cli.commands`.

Each command module exposes ``NAME``, ``HELP``, ``add_arguments(parser)`` and
``run(args) -> int``. Only this module turns errors into exit codes: a
:class:`~tdarc_hil.base.errors.TdarcError` prints ``tdarc-hil: error: ...`` and exits 2.

A command whose standard output is closed under it (``tdarc-hil report x.mcap | head -1``)
ends quietly, as a program that SIGPIPE ends would in a shell: exit 141, no traceback, for
every command, here and nowhere else (:data:`EXIT_CLOSED_PIPE`). SIGPIPE itself stays
ignored (Python's default): a write to a socket whose peer left is that write's error.
"""

from __future__ import annotations

import argparse
import gc
import importlib
import logging
import os
import select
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
#: Exit code when standard output was closed by its reader: 128 + SIGPIPE, what a shell
#: shows for a program that the signal ended (``yes | head -1``).
EXIT_CLOSED_PIPE = 141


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


def stdout_closed() -> bool:
    """Whether the reader of standard output has gone (a pipe or socket closed at its other
    end): poll reports POLLERR on a pipe's write end once nobody can read it."""
    try:
        fd = sys.stdout.fileno()
    except (AttributeError, ValueError, OSError):
        return False
    poller = select.poll()
    poller.register(fd, 0)  # POLLERR and POLLHUP are reported whatever is asked for
    return any(events & (select.POLLERR | select.POLLHUP) for _, events in poller.poll(0))


def _silence_stdout() -> None:
    """Point standard output at /dev/null, so that what is still buffered (flushed at the
    interpreter's exit) goes nowhere instead of raising again."""
    devnull = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(devnull, sys.stdout.fileno())
    finally:
        os.close(devnull)


def main(argv: Sequence[str] | None = None) -> int:
    # no command renders MuJoCo: without this its import loads GLFW for a renderer nobody
    # uses (about 0.1 s of every emulator command's start); a MUJOCO_GL given is kept
    os.environ.setdefault("MUJOCO_GL", "disable")
    program = argv is None  # the program itself (not a caller's main([...])): it exits next
    if argv is None:
        argv = sys.argv[1:]
    ended: SystemExit | None = None  # --help, --version, a usage error: argparse's exits
    try:
        try:
            code = _main(argv, program)
        except SystemExit as done:
            if not program:
                raise
            ended, code = done, 0
        if program:
            sys.stdout.flush()  # a closed pipe shows here, not in the interpreter's exit
    except BrokenPipeError:
        if not (program and stdout_closed()):
            raise
        _silence_stdout()
        return EXIT_CLOSED_PIPE
    if ended is not None:
        raise ended
    return code


def _main(argv: Sequence[str], program: bool) -> int:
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
