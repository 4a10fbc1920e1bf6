"""``tdarc-hil ctl``: arm, disarm, clear or query a running daemon over its UNIX socket."""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

from tdarc_hil.cli import argtypes
from tdarc_hil.service.ctlsocket import COMMANDS, default_socket_path, request

NAME = "ctl"
HELP = "control a running daemon: status, arm, disarm, clear"
EPILOG = """\
examples:
  tdarc-hil ctl status                               the daemon of robot ccub, in words
  tdarc-hil ctl arm --control-socket /run/tdarc-hil/ccub.sock
  tdarc-hil ctl status --json | jq .legs             the daemon's reply as it is
exit status: 0 when the daemon accepted the command, 1 when it refused (the reason is shown)
"""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("command", choices=COMMANDS,
                        help="status (read only), arm, disarm or clear (a latched fault)")
    parser.add_argument("--control-socket", type=Path, default=None, dest="socket",
                        metavar="PATH",
                        help="the daemon's control socket, as given to run --control-socket"
                             " (default: $RUNTIME_DIRECTORY/<robot>.sock, or the runtime"
                             " folder of --robot)")
    # the name of earlier releases, kept working
    parser.add_argument("--socket", type=Path, dest="socket", help=argparse.SUPPRESS)
    parser.add_argument("--robot", default="ccub",
                        help="robot name, for the default socket path (default ccub)")
    parser.add_argument("--timeout", type=argtypes.seconds(argtypes.MAX_WAIT_S),
                        default=2.0, help="seconds to wait for the reply (default 2)")
    parser.add_argument("--json", action="store_true",
                        help="print the daemon's reply as JSON (default: in words)")


def _pct(d: dict[str, Any] | None, key: str) -> str:
    v = (d or {}).get(key)
    return "-" if v is None else f"{v:.0f}"


def describe(reply: dict[str, Any]) -> str:
    """The daemon's reply in words (pure: the tests check it)."""
    lines = [f"{reply.get('robot', '?')}: {reply.get('state', '?')} (cycle"
             f" {reply.get('cycle', '?')})"
             + (f", TORQUE SCALE {reply['torque_scale']:g}"
                if reply.get("torque_scale", 1.0) != 1.0 else "")]
    if not reply.get("ok", False):
        lines.append(f"refused: {reply.get('message', 'no reason given')}")
    elif reply.get("message"):
        lines.append(reply["message"])
    fault = reply.get("fault")
    if fault:
        lines.append(f"fault: {fault.get('reason')}: {fault.get('message')}"
                     f" (cycle {fault.get('cycle')}); `tdarc-hil ctl clear` once it is fixed")
    for name, leg in (reply.get("legs") or {}).items():
        boards = ", ".join(f"{j} {s}" for j, s in (leg.get("boards") or {}).items())
        c = leg.get("counters") or {}
        bus = leg.get("bus") or {}
        lines.append(f"leg {name} ({leg.get('channel')}, {leg.get('controller')}): {boards}")
        lines.append(f"  state frames {c.get('state_frames', '-')}, missed replies"
                     f" {c.get('missed_replies', '-')}, bus {bus.get('state', '-')}, error"
                     f" frames {bus.get('error_frames', '-')}, tx dropped"
                     f" {bus.get('tx_dropped', '-')}")
    lat = reply.get("lateness")
    lines.append(f"loop: lateness p99 {_pct(lat, 'p99_us')} us, max {_pct(lat, 'max_us')} us;"
                 f" compute p99 {_pct(reply.get('compute'), 'p99_us')} us; overruns"
                 f" {reply.get('overruns', '-')}")
    tele = reply.get("telemetry")
    if tele:
        where = [w for w in (", ".join(tele.get("listen") or []) if tele.get("publish")
                             else "", tele.get("record_path") or "", tele.get("foxglove") or "")
                 if w]
        lines.append(f"telemetry: worker {'alive' if tele.get('worker_alive') else 'DEAD'}"
                     f"{' (' + tele['worker_error'] + ')' if tele.get('worker_error') else ''}"
                     f", {'; '.join(where) or 'nothing'}, {tele.get('cycles_dropped', 0)}"
                     " cycles dropped")
    return "\n".join(lines) + "\n"


def run(args: argparse.Namespace) -> int:
    reply = request(args.socket or default_socket_path(args.robot), args.command, args.timeout)
    print(json.dumps(reply, indent=1) if args.json else describe(reply), end="\n"
          if args.json else "")
    return 0 if reply.get("ok", False) else 1
