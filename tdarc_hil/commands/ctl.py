"""``tdarc-hil ctl``: arm, disarm, clear or query a running daemon over its UNIX socket."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from tdarc_hil.commands import argtypes
from tdarc_hil.ctlsocket import COMMANDS, default_socket_path, request

NAME = "ctl"
HELP = "control a running daemon: status, arm, disarm, clear"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("command", choices=COMMANDS)
    parser.add_argument("--socket", type=Path, default=None,
                        help="the daemon's control socket (default: for --robot)")
    parser.add_argument("--robot", default="ccub", help="robot name (default ccub)")
    parser.add_argument("--timeout", type=argtypes.seconds(argtypes.MAX_WAIT_S),
                        default=2.0, help="seconds to wait")


def run(args: argparse.Namespace) -> int:
    reply = request(args.socket or default_socket_path(args.robot), args.command, args.timeout)
    print(json.dumps(reply, indent=1))
    return 0 if reply.get("ok", False) else 1
