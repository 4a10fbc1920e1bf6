"""``tdarc-hil busload [--config CONFIG] [--json]``: worst-case CAN bus load per bus.

Prints one row per bus: frames and worst-case stuffed bits per control cycle, the wire
time and the load in percent at the configured bitrate and period (a bus of CiA 402 or
ODrive drives from its leg's mapping and rates, :func:`drivers.busload.config_drive_loads`),
against the config's
``[bus] load_limit_percent``. Exit status 0 when every bus is within the limit, 1 when one
is over (the daemon refuses to start on such a config). See :mod:`drivers.busload` for
what is counted.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

NAME = "busload"
HELP = "worst-case CAN bus load per bus of a robot config (bits per cycle, percent)"
EPILOG = """\
examples:
  tdarc-hil busload                              the shipped cCub config
  tdarc-hil busload --config /etc/tdarc-hil/ccub.toml --json
"""

#: Exit status when a bus is over the limit.
EXIT_OVER_LIMIT = 1


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--config", default="ccub", metavar="CONFIG",
        help="robot config file, or the name of a shipped one (default ccub, the shipped"
             " configs/ccub.toml)",
    )
    parser.add_argument(
        "--json", action="store_true",
        help='print {"limit_percent", "buses": [{"channel", "protocol", "bitrate",'
        ' "frames_per_cycle", "bits_per_cycle", "load_percent"}]} instead of a table (default:'
        ' the table)',
    )


def _config_path(name: str) -> Path:
    from tdarc_hil.base.resources import config_path

    path = Path(name)
    if path.is_file():
        return path
    return config_path(f"{name.removesuffix('.toml')}.toml")


def run(args: argparse.Namespace) -> int:
    from drivers.busload import BusLoad, DriveBusLoad, config_bus_loads, config_drive_loads
    from tdarc_hil.model.config import load_robot

    config = load_robot(_config_path(args.config))
    limit = config.bus.load_limit_percent
    loads = config_bus_loads(config)
    drives = config_drive_loads(config)
    buses: list[tuple[str, BusLoad | DriveBusLoad]] = [
        *(("tdarc", x) for x in loads), *((x.protocol, x) for x in drives)]
    over = any(load.load_percent > limit for _, load in buses)
    if args.json:
        print(json.dumps({
            "limit_percent": limit,
            "buses": [
                {
                    "channel": load.channel,
                    "protocol": protocol,
                    "bitrate": load.bitrate,
                    "frames_per_cycle": round(load.frames_per_cycle, 6),
                    "bits_per_cycle": round(load.bits_per_cycle, 6),
                    "load_percent": round(load.load_percent, 6),
                }
                for protocol, load in buses
            ],
        }))
        return EXIT_OVER_LIMIT if over else 0
    print(f"{config.name}: period {config.period_s * 1e3:g} ms, limit {limit:g} %,"
          " worst-case bit stuffing")
    header = ("bus", "bitrate", "boards", "frames/cycle", "bits/cycle", "wire time", "load", "")
    rows = [
        (
            load.channel if isinstance(load, BusLoad) else f"{load.channel} ({protocol})",
            f"{load.bitrate / 1000:g} kbit/s",
            str(load.boards) if isinstance(load, BusLoad) else "-",
            f"{load.frames_per_cycle:.2f}",
            f"{load.bits_per_cycle:.1f}",
            f"{load.wire_time_s * 1e6:.0f} us",
            f"{load.load_percent:.1f} %",
            "OVER LIMIT" if load.load_percent > limit else "ok",
        )
        for protocol, load in buses
    ]
    widths = [max(len(r[i]) for r in (header, *rows)) for i in range(len(header))]
    for row in (header, *rows):
        print("  ".join(cell.ljust(w) for cell, w in zip(row, widths, strict=True)).rstrip())
    if loads:
        print("per cycle: 1 SYNC + 1 STATE per board + 1 TORQUE per leg, heartbeats amortised"
              f" at {config.boards.heartbeat_period_s * 1e3:g} ms; COMMAND and EMCY not"
              " counted")
    for load in drives[:1]:
        print(f"{load.protocol} per cycle: " + ", ".join(
            f"{t.per_cycle:g} x {t.name} ({t.data_bytes} B)" for t in load.traffic))
    return EXIT_OVER_LIMIT if over else 0
