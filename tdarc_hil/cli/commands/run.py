"""``tdarc-hil run``: the daemon (systemd ``Type=notify``), over SocketCAN or a virtual bus."""

from __future__ import annotations

import argparse
from pathlib import Path

from tdarc_hil.base.errors import ConfigError
from tdarc_hil.cli import argtypes
from tdarc_hil.cli.common import (
    add_bus_arguments,
    add_robot_arguments,
    add_telemetry_arguments,
    load_robot_and_scenario,
    telemetry_options,
)
from tdarc_hil.service import runner
from tdarc_hil.service.ctlsocket import default_socket_path

NAME = "run"
HELP = "run the 1 kHz control daemon"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_robot_arguments(parser, scenario_default="s1-slow")
    add_bus_arguments(parser)
    parser.add_argument("--torque-scale", type=float, default=None, metavar="X",
                        help="multiply every commanded torque by X, 0 < X <= 1 (0.1 for the"
                             " first armed run; default: the config's [safety] torque_scale,"
                             " 1)")
    parser.add_argument("--arm", action="store_true",
                        help="arm automatically once every board is heard and healthy")
    parser.add_argument("--lockstep", action="store_true",
                        help="run cycles back to back on simulated time (emulator in lock-step)")
    parser.add_argument("--seconds", type=argtypes.seconds(argtypes.MAX_RUN_S), default=None,
                        help="stop after this much (loop) time; default: until SIGTERM")
    parser.add_argument("--control-socket", type=Path, default=None,
                        help="UNIX socket for `tdarc-hil ctl` (default: in the runtime dir)")
    parser.add_argument("--no-control-socket", action="store_true",
                        help="do not listen for `tdarc-hil ctl`")
    parser.add_argument("--summary", type=Path, default=None,
                        help="write a JSON summary (state, faults, counters, timing) at exit"
                             " (default: none)")
    parser.add_argument("--rt-priority", type=argtypes.integer(0, 99), default=0,
                        help="SCHED_FIFO priority 1-99 (0: normal scheduling)")
    parser.add_argument("--mlockall", action="store_true", default=True,
                        help="lock the process in memory, heap and stack pre-faulted (the"
                             " default where permitted: CAP_IPC_LOCK or LimitMEMLOCK)")
    parser.add_argument("--no-mlockall", dest="mlockall", action="store_false",
                        help="do not lock memory")
    parser.add_argument("--cpus", type=argtypes.cpus, default=(), help="CPU affinity, e.g. 1")
    parser.add_argument("--spin-us", type=argtypes.spin_us, default=0,
                        help="busy-wait this long before each deadline (lower lateness)")
    add_telemetry_arguments(parser)


def run(args: argparse.Namespace) -> int:
    cfg, scenario = load_robot_and_scenario(args, interface=args.interface,
                                            channels=args.channel)
    if args.torque_scale is not None:
        cfg = cfg.with_torque_scale(args.torque_scale)
    if args.seconds is not None and not args.seconds > 0:
        raise ConfigError(f"--seconds {args.seconds} must be > 0")
    if not 0 <= args.rt_priority <= 99:
        raise ConfigError(f"--rt-priority {args.rt_priority} must be in 0..99")
    argtypes.check_spin(args.spin_us, cfg.period_s)
    sock = None if args.no_control_socket else (
        args.control_socket or default_socket_path(cfg.name, create=True))
    opts = runner.RunOptions(
        seconds=args.seconds, arm=args.arm, lockstep=args.lockstep, control_socket=sock,
        summary_path=args.summary, rt_priority=args.rt_priority, lock_memory=args.mlockall,
        cpus=args.cpus, spin_us=args.spin_us, telemetry=telemetry_options(args, cfg),
    )
    return runner.run(cfg, scenario, opts)
