"""``tdarc-hil monitor``: the boards' frames decoded live, listen-only."""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from tdarc_hil.base.errors import ConfigError
from tdarc_hil.cli.common import add_bus_arguments, load_robot_config

NAME = "monitor"
HELP = "listen to the boards' frames and show them decoded; sends nothing (--sync: SYNC only)"
EPILOG = """\
examples:
  tdarc-hil monitor                          listen on the config's buses (can0, can1)
  tdarc-hil monitor --sync                   also send SYNC, so that the boards answer STATE
  tdarc-hil monitor --channel vcan0,vcan1 --sync --once --seconds 2 --json
"""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", type=Path, default=None,
                        help="robot config (default: the shipped configs/ccub.toml)")
    add_bus_arguments(parser)
    parser.add_argument("--sync", action="store_true",
                        help="send SYNC frames at the config's period (nothing else), so that"
                             " the boards answer with STATE frames (default: send nothing)")
    parser.add_argument("--once", action="store_true",
                        help="listen for --seconds, print one view and exit (status 1 if a"
                             " configured board was not heard)")
    parser.add_argument("--seconds", type=float, default=None,
                        help="how long to listen (default: 1 with --once, else until Ctrl-C)")
    parser.add_argument("--refresh", type=float, default=0.5,
                        help="seconds between two views (default 0.5)")
    parser.add_argument("--json", action="store_true",
                        help="with --once: print the view as one JSON object")


def run(args: argparse.Namespace) -> int:
    from tdarc_hil.service.monitor import BusMonitor, open_monitor_buses, render

    seconds = args.seconds if args.seconds is not None else (1.0 if args.once else None)
    if seconds is not None and not (seconds > 0 and seconds < float("inf")):
        raise ConfigError(f"--seconds {args.seconds} must be a finite number > 0")
    if not args.refresh > 0:
        raise ConfigError(f"--refresh {args.refresh} must be > 0")
    if args.json and not args.once:
        raise ConfigError("--json needs --once (one view, one JSON object)")
    cfg = load_robot_config(args, interface=args.interface, channels=args.channel)
    buses = open_monitor_buses(cfg)
    try:
        mon = BusMonitor(cfg, buses, sync=args.sync)
        if args.once:
            assert seconds is not None
            mon.run(seconds)
            snap = mon.snapshot()
            print(json.dumps(snap, indent=1) if args.json else render(snap), end=""
                  if not args.json else "\n")
            if not mon.all_heard():
                missing = [b["joint"] for b in snap["boards"] if b["age_s"] is None]
                print(f"tdarc-hil monitor: not heard within {seconds:g} s:"
                      f" {', '.join(missing)}", file=sys.stderr)
                return 1
            return 0
        tty = sys.stdout.isatty()
        t0 = time.monotonic()
        try:
            while seconds is None or time.monotonic() - t0 < seconds:
                mon.run(args.refresh)
                text = render(mon.snapshot())
                sys.stdout.write("\x1b[H\x1b[2J" + text if tty else text + "\n")
                sys.stdout.flush()
        except KeyboardInterrupt:
            pass
        return 0
    finally:
        for bus in buses:
            bus.close()
