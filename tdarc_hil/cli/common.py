"""Arguments and loading shared by the commands that run a robot (run, demo, compare)."""

from __future__ import annotations

import argparse
import math
from pathlib import Path
from typing import Any

from tdarc_hil.base.errors import TelemetryError
from tdarc_hil.base.resources import config_path, resolve_named
from tdarc_hil.cli import argtypes
from tdarc_hil.model.config import BusInterface, RobotConfig, load_robot
from tdarc_hil.model.params import AdaptiveUnits, ControllerKind
from tdarc_hil.model.scenario import Scenario
from tdarc_hil.service.runner import parse_channels
from tdarc_hil.telemetry.contract import DEFAULT_PORT
from tdarc_hil.telemetry.ros2 import Ros2Options
from tdarc_hil.telemetry.sink import TelemetryOptions


def add_robot_arguments(parser: argparse.ArgumentParser, *, scenario_default: str,
                        controller: bool = True) -> None:
    """The robot and scenario options; ``controller=False`` leaves out ``--controller``
    (``compare`` runs every law)."""
    parser.add_argument("--config", type=Path, default=None,
                        help="robot config (default: the shipped configs/ccub.toml)")
    parser.add_argument("--scenario", default=scenario_default,
                        help="scenario name in configs/scenarios (s1-slow, s1-fast, s2) or a"
                             f" path (default {scenario_default})")
    if controller:
        parser.add_argument("--controller", choices=[k.value for k in ControllerKind],
                            default=None,
                            help="control law of every leg (default: from config)")
    parser.add_argument("--adaptive-units", choices=[u.value for u in AdaptiveUnits],
                        default=None,
                        help="unit of e and de inside s, xi and the adaptive laws of TDARC and"
                             " ARTDC (default: from config, controller.adaptive_units)")
    parser.add_argument("--literal", action="store_true",
                        help="the paper's literal law: SI units, no dead zone, no leakage, no"
                             " upper gain bound (overrides the config's safeguards)")
    parser.add_argument("--ideal-plant", action="store_true",
                        help="emulate ideal drives: no torque lag, delay, encoder noise,"
                             " Stribeck friction or ripple (the config's [plant] ignored)")



def add_bus_arguments(parser: argparse.ArgumentParser) -> None:
    """``--interface`` and ``--channel``: the buses of the robot's config, overridden."""
    parser.add_argument("--interface", choices=["socketcan", "virtual"], default=None,
                        help="bus interface (default: the config's)")
    parser.add_argument("--channel", default=None,
                        help="CAN channels, one per leg, e.g. vcan0,vcan1 (default: the"
                             " config's)")

def load_robot_config(
    args: argparse.Namespace,
    *,
    interface: str | None = None,
    channels: str | None = None,
) -> RobotConfig:
    """The validated robot config of ``--config`` with the CLI's bus overrides."""
    cfg = load_robot(args.config or config_path("ccub.toml"))
    if interface is not None:
        cfg = cfg.with_interface(BusInterface(interface))
    chans = parse_channels(channels)
    if chans is not None:
        cfg = cfg.with_channels(chans)
    return cfg


def load_robot_and_scenario(
    args: argparse.Namespace,
    *,
    interface: str | None = None,
    channels: str | None = None,
) -> tuple[RobotConfig, Scenario]:
    """The validated robot config (with CLI overrides) and scenario; nothing opened yet."""
    cfg = load_robot_config(args, interface=interface, channels=channels)
    if getattr(args, "controller", None) is not None:
        cfg = cfg.with_controller(ControllerKind(args.controller))
    if args.literal:
        cfg = cfg.with_literal_law()
    if args.ideal_plant:
        cfg = cfg.with_plant(cfg.plant.ideal())
    if args.adaptive_units is not None:
        cfg = cfg.with_adaptive_units(AdaptiveUnits(args.adaptive_units))
    # the scenario's joints resolved against this robot's, within its limits
    scenario = Scenario.load(resolve_named(args.scenario, "scenarios"),
                             joints=cfg.joint_table,
                             q_min_rad=[j.q_min_rad for j in cfg.joints],
                             q_max_rad=[j.q_max_rad for j in cfg.joints],
                             dq_max_rad_s=[j.dq_max_rad_s for j in cfg.joints])
    seconds = getattr(args, "seconds", None)
    if seconds is not None and math.isfinite(seconds) and seconds > scenario.duration_s:
        # a long run plays the scenario over and over (its phases and faults repeat)
        scenario = scenario.repeated(seconds)
    return cfg, scenario


def add_telemetry_arguments(parser: Any, *, record: bool = True) -> None:
    """The telemetry flags of ``run`` and ``demo`` (an ``argparse.ArgumentParser``)."""
    group = parser.add_argument_group("telemetry and recording")
    group.add_argument("--telemetry", action="store_true",
                       help="publish over Zenoh (tdarc/<robot>/...; see docs/telemetry.md)")
    group.add_argument("--telemetry-port", type=argtypes.integer(1, 65535),
                       default=DEFAULT_PORT, metavar="PORT",
                       help=f"listen on tcp/127.0.0.1:PORT only (default {DEFAULT_PORT})")
    group.add_argument("--zenoh-config", type=Path, default=None, metavar="PATH",
                       help="a Zenoh config file used as it is instead of the loopback-only"
                            " defaults (implies --telemetry)")
    if record:
        group.add_argument("--record", type=Path, default=None, metavar="RUN.mcap",
                           help="record the whole run to this MCAP file (default: none)")
    group.add_argument("--foxglove", type=argtypes.integer(1, 65535), nargs="?", const=8765,
                       default=None, metavar="PORT",
                       help="serve the run live to Foxglove on ws://127.0.0.1:PORT (8765"
                            " without a PORT; the recording's channels, so the shipped layout"
                            " works live; needs tdarc-hil[foxglove]; default: off)")
    group.add_argument("--ros2", action="store_true",
                       help="also publish the run as ROS 2 topics over Zenoh for rmw_zenoh"
                            " (/<ns>/joint_states ...; the config's [telemetry] domain id and"
                            " namespace; implies --telemetry; default: the config's ros2)")


def ros2_options(cfg: RobotConfig) -> Ros2Options:
    """The ROS 2 topics' options from the config's ``[telemetry]``."""
    t = cfg.telemetry
    namespace = t.ros2_namespace or cfg.name.replace("-", "_")  # ROS 2 names have no -
    return Ros2Options(domain_id=t.ros2_domain_id, namespace=namespace,
                       joint_states_every=t.ros2_joint_states_every,
                       gains_every=t.ros2_gains_every)


def telemetry_options(args: Any, cfg: RobotConfig, *,
                      record: Path | None = None) -> TelemetryOptions | None:
    """The options ``run``/``demo`` build from :func:`add_telemetry_arguments`' flags and the
    config's ``[telemetry]``, or None."""
    if not 0 < args.telemetry_port < 65536:
        raise TelemetryError(f"--telemetry-port {args.telemetry_port} must be in 1..65535")
    path = getattr(args, "record", None) if record is None else record
    if path is not None:  # refused now, not by the worker once the run has started
        from tdarc_hil.base.outputs import check_output

        check_output(path, what="--record")
    ros2 = ros2_options(cfg) if (getattr(args, "ros2", False) or cfg.telemetry.ros2) else None
    opts = TelemetryOptions.for_port(
        args.telemetry_port,
        publish=bool(args.telemetry or args.zenoh_config is not None or ros2 is not None),
        zenoh_config=args.zenoh_config, record_path=path,
        foxglove_port=getattr(args, "foxglove", None), ros2=ros2)
    return opts if opts.enabled else None
