"""The ``sim-joints`` command: the cCub joint emulator as a process.

::

    sim-joints --config configs/ccub.toml --scenario s2 [--interface socketcan|virtual]
               [--channel vcan0,vcan1] [--lockstep] [--seed N] [--noise-rad X]
               [--reply-latency-s X] [--seconds N]

The scenario is a shipped name (``s1-slow``, ``s1-fast``, ``s2``) or a path; the config
defaults to the shipped ``ccub.toml``. SIGTERM and SIGINT stop it cleanly (exit 0). Only
this module turns errors into exit codes: a missing or down channel, a bad config or
scenario, a bus failure while running print ``sim-joints: error: ...`` and exit 2. Logs go
to stderr; nothing is logged per cycle.
"""

from __future__ import annotations

import argparse
import logging
import os
import signal
import sys
from collections.abc import Sequence
from types import FrameType

from tdarc_hil.base.errors import TdarcError

#: Exit code for bad input and for a bus that cannot be used.
EXIT_ERROR = 2

log = logging.getLogger("sim_joints")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="sim-joints",
        description="Emulate the cCub's joint boards and physics behind the CAN bus.",
    )
    parser.add_argument(
        "--config", default=None, help="robot config (default: the shipped ccub.toml)"
    )
    parser.add_argument(
        "--scenario", default="s1-slow", help="scenario name or path (default: s1-slow)"
    )
    parser.add_argument(
        "--interface",
        choices=["socketcan", "virtual"],
        default=None,
        help="CAN interface (default: the config's [bus] interface)",
    )
    parser.add_argument(
        "--channel",
        default=None,
        help="comma-separated channels, one per leg (default: the config's), e.g. vcan0,vcan1",
    )
    parser.add_argument(
        "--lockstep",
        action="store_true",
        help="advance the physics one period per SYNC of every bus (deterministic)",
    )
    parser.add_argument("--seed", type=int, default=0, help="seed of noise and fault draws")
    parser.add_argument(
        "--noise-rad", type=float, default=None,
        help="encoder noise standard deviation, rad (default: plant.encoder_noise_rad)"
    )
    parser.add_argument(
        "--reply-latency-s",
        type=float,
        default=0.0,
        help="real time: delay from SYNC to the STATE replies, s",
    )
    parser.add_argument(
        "--seconds", type=float, default=None, help="stop after this much simulated time, s"
    )
    parser.add_argument(
        "--log-level",
        default="INFO",
        choices=["DEBUG", "INFO", "WARNING", "ERROR"],
        help="stderr log level (default INFO)",
    )
    return parser


def _run(args: argparse.Namespace) -> int:
    # imported here so that --help does not load MuJoCo
    from sim_joints.emulator import Emulator
    from tdarc_hil.base.resources import config_path, resolve_named
    from tdarc_hil.model.config import BusInterface, load_robot
    from tdarc_hil.model.scenario import Scenario

    robot = load_robot(args.config if args.config is not None else config_path("ccub.toml"))
    if args.interface is not None:
        robot = robot.with_interface(BusInterface(args.interface))
    if args.channel is not None:
        robot = robot.with_channels([c.strip() for c in args.channel.split(",")])
    scenario = Scenario.load(
        resolve_named(args.scenario, "scenarios"),
        q_min_rad=[j.q_min_rad for j in robot.joints],
        q_max_rad=[j.q_max_rad for j in robot.joints],
    )
    if args.seconds is not None and 0 < args.seconds < float("inf"):
        scenario = scenario.repeated(args.seconds)  # a long run repeats the scenario
    emu = Emulator(
        robot,
        scenario,
        lockstep=args.lockstep,
        seed=args.seed,
        reply_latency_s=args.reply_latency_s,
        noise_rad=args.noise_rad,
    )

    def on_signal(signum: int, frame: FrameType | None) -> None:
        log.info("%s: stopping", signal.Signals(signum).name)
        emu.request_stop()

    previous = {sig: signal.signal(sig, on_signal) for sig in (signal.SIGTERM, signal.SIGINT)}
    try:
        log.info(
            "scenario %s, %s on %s, seed %d",
            scenario.name,
            robot.bus.interface.value,
            ",".join(robot.channels),
            args.seed,
        )
        if args.seconds is None:
            emu.serve_forever()
        else:
            emu.run(duration_s=args.seconds)
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
        emu.close()
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``sim-joints`` and ``python -m sim_joints``; returns the exit code."""
    # it renders nothing: without this MuJoCo's import loads GLFW for no use (about 0.1 s);
    # a MUJOCO_GL given is kept
    os.environ.setdefault("MUJOCO_GL", "disable")
    args = build_parser().parse_args(argv)
    logging.basicConfig(
        level=args.log_level, stream=sys.stderr, format="%(levelname)s %(name)s: %(message)s"
    )
    try:
        return _run(args)
    except TdarcError as err:
        print(f"sim-joints: error: {err}", file=sys.stderr)
        return EXIT_ERROR
    except KeyboardInterrupt:  # a second Ctrl-C during shutdown
        return 130


if __name__ == "__main__":
    sys.exit(main())
