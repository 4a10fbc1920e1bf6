"""The ``tdarc-hil`` command line: one sub-command per module of :mod:`tdarc_hil.commands`.

Each command module exposes ``NAME``, ``HELP``, ``add_arguments(parser)`` and
``run(args) -> int``. Only this module turns errors into exit codes: a
:class:`~tdarc_hil.errors.TdarcError` prints ``tdarc-hil: error: ...`` and exits 2.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys
from collections.abc import Sequence
from types import ModuleType
from typing import NoReturn

from tdarc_hil import __version__
from tdarc_hil.errors import TdarcError

#: Sub-command modules under ``tdarc_hil.commands``, in the order ``--help`` lists them.
COMMANDS = ("demo", "run", "monitor", "ctl", "compare", "report", "watch", "paper", "sweep",
            "busload", "bench", "export")

#: Exit code for bad input (config, arguments) and for refusing to start.
EXIT_USAGE = 2


def _load_commands() -> list[ModuleType]:
    modules = []
    for name in COMMANDS:
        try:
            modules.append(importlib.import_module(f"tdarc_hil.commands.{name}"))
        except ModuleNotFoundError as err:
            if err.name != f"tdarc_hil.commands.{name}":
                raise
    return modules


class _Parser(argparse.ArgumentParser):
    """Bad arguments in one line (``tdarc-hil run: error: ...``), exit 2, as any bad input."""

    def error(self, message: str) -> NoReturn:
        self.exit(EXIT_USAGE, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(
        prog="tdarc-hil",
        description="1 kHz TDARC torque-control daemon over SocketCAN, and its tools.",
    )
    parser.add_argument("--version", action="version", version=f"%(prog)s {__version__}")
    parser.add_argument(
        "--log-level", default="INFO", choices=["DEBUG", "INFO", "WARNING", "ERROR"],
        help="stderr log level (default INFO)",
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for module in _load_commands():
        cmd = sub.add_parser(module.NAME, help=module.HELP, description=module.HELP,
                             epilog=getattr(module, "EPILOG", None),
                             formatter_class=argparse.RawDescriptionHelpFormatter)
        module.add_arguments(cmd)
        cmd.set_defaults(_run=module.run)
    return parser


def setup_logging(level: str) -> None:
    """Log to stderr in a journald-friendly form: no timestamps, a level tag, the logger."""
    logging.basicConfig(
        level=level, stream=sys.stderr, format="%(levelname)s %(name)s: %(message)s"
    )


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    setup_logging(args.log_level)
    try:
        return int(args._run(args))
    except TdarcError as err:
        print(f"tdarc-hil: error: {err}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
