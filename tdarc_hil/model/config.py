"""Configuration files: TOML, validated on load into frozen objects.

Every key is checked: an unknown key, a wrong type or an out-of-range value is a
:class:`~tdarc_hil.base.errors.ConfigError` naming the file, the key and the value, e.g.::

    configs/ccub.toml: controller.kp = -1.0: out of range (0, 1e+06] 1/s^2

The file is read through :mod:`tdarc_hil.base.inputs` (file checks, one message format, "did you
mean"); :func:`load_robot` reads a robot description such as ``configs/ccub.toml`` into a
:class:`RobotConfig`. Names become socket paths, Zenoh keys and MCAP topics, so they are
checked against a safe character set. The config's ``[[legs]]`` are the robot's joint table,
the one source of it: :attr:`RobotConfig.joint_table` (joint names leg after leg, in
torque-frame slot order, and each leg's joints), against which scenarios resolve their
targets and the emulator maps its model's joints.
"""

from __future__ import annotations

import dataclasses
import enum
import math
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from drivers import protocol as p
from drivers.cia402 import Cia402Config
from drivers.links import PROTOCOLS, make_link
from drivers.odrive import OdriveConfig
from tdarc_hil.base.errors import ConfigError, ParameterError
from tdarc_hil.base.inputs import CHANNEL_RE, Table
from tdarc_hil.base.inputs import read_toml as _read_toml
from tdarc_hil.model.params import AdaptiveUnits, ControllerKind, ControlParams


def read_toml(path: str | Path) -> dict[str, Any]:
    """Parse a robot config (or any TOML config) through the strict reader."""
    return _read_toml(path, what="config")


class BusInterface(enum.Enum):
    """How a bus is opened: real SocketCAN (can0, vcan0) or python-can's in-process bus."""

    SOCKETCAN = "socketcan"
    VIRTUAL = "virtual"


class FaultTorque(enum.Enum):
    """What the daemon commands once faulted."""

    ZERO = "zero"
    DAMPING = "damping"


@dataclass(frozen=True, slots=True)
class JointConfig:
    name: str
    node_id: int
    tau_max_nm: float
    q_min_rad: float
    q_max_rad: float
    dq_max_rad_s: float


@dataclass(frozen=True, slots=True)
class LegConfig:
    name: str
    channel: str
    controller: ControllerKind
    joints: tuple[JointConfig, ...]
    #: The leg's board protocol (:data:`drivers.links.PROTOCOLS`): the project's own
    #: ``"tdarc"``, ``"cia402"`` or ``"odrive"``.
    protocol: str = "tdarc"
    #: The protocol's own keys (``[legs.cia402]``, ``[legs.odrive]``); None for ``"tdarc"``.
    drive: Cia402Config | OdriveConfig | None = None

    @property
    def node_ids(self) -> tuple[int, ...]:
        return tuple(j.node_id for j in self.joints)


@dataclass(frozen=True, slots=True)
class JointTable:
    """A robot's joints: their names in the order of every per-joint array, and its legs.

    Built from the config's ``[[legs]]`` (:attr:`RobotConfig.joint_table`); ``legs`` maps
    each leg's name to the indices of its joints, in torque-frame slot order.
    """

    names: tuple[str, ...]
    legs: Mapping[str, tuple[int, ...]]

    @classmethod
    def of_legs(cls, legs: Sequence[tuple[str, Sequence[str]]]) -> JointTable:
        """The table of ``(leg name, its joint names)`` pairs, leg after leg."""
        names: list[str] = []
        table: dict[str, tuple[int, ...]] = {}
        for leg, joints in legs:
            table[leg] = tuple(range(len(names), len(names) + len(joints)))
            names += joints
        return cls(tuple(names), table)

    def __len__(self) -> int:
        return len(self.names)

    def index(self, name: str) -> int:
        """The index of joint ``name`` in every per-joint array."""
        return self.names.index(name)


@dataclass(frozen=True, slots=True)
class BusConfig:
    interface: BusInterface
    bitrate: int
    load_limit_percent: float
    reply_deadline_s: float


@dataclass(frozen=True, slots=True)
class ControllerConfig:
    """The control-law parameters shared by all legs (the paper uses one set for all)."""

    kind: ControllerKind
    mbar: float
    kp: float
    kd: float
    #: The Lyapunov equation's Q (times the identity): the config key ``controller.q``.
    q_lyap: float
    eps: float
    alpha: float
    gamma: tuple[float, float]
    beta_lower: tuple[float, float]
    beta_init: tuple[float, float]
    accel_cutoff_hz: float
    adaptive_units: AdaptiveUnits = AdaptiveUnits.RAD
    deadzone: float = 0.0
    leakage: tuple[float, float] = (0.0, 0.0)
    beta_max: tuple[float, float] = (math.inf, math.inf)
    c_max: float = math.inf
    #: tdc-robust-fixed's constant switching gain c (the config key ``controller.c_fixed``).
    c_fixed: float = 1.0

    def params(self, kind: ControllerKind, n: int) -> ControlParams:
        """Build the validated :class:`ControlParams` for one leg of ``n`` joints."""
        return ControlParams.build(
            kind, n, mbar=self.mbar, kp=self.kp, kd=self.kd, q_lyap=self.q_lyap, eps=self.eps,
            alpha=self.alpha, gamma=self.gamma, beta_lower=self.beta_lower,
            beta_init=self.beta_init, adaptive_units=self.adaptive_units,
            deadzone=self.deadzone, leakage=self.leakage, beta_max=self.beta_max,
            c_max=self.c_max, c_fixed=self.c_fixed,
        )

    def literal(self) -> ControllerConfig:
        """The paper's literal law: SI units, no dead zone, no leakage, no upper bound."""
        return dataclasses.replace(self, adaptive_units=AdaptiveUnits.RAD, deadzone=0.0,
                                   leakage=(0.0, 0.0), beta_max=(math.inf, math.inf),
                                   c_max=math.inf)


@dataclass(frozen=True, slots=True)
class SafetyConfig:
    stale_periods: int
    max_overruns: int
    arm_timeout_s: float
    fault_torque: FaultTorque
    fault_damping_nms: float
    velocity_cutoff_hz: float
    #: Every commanded torque of the laws times this, 0 < x <= 1 (commissioning: 0.1 first).
    torque_scale: float = 1.0
    #: A received position beyond a joint's ``[q_min_rad, q_max_rad]`` by more than this is
    #: implausible (a fault): the margin covers a joint that overshoots its limit a little.
    position_margin_rad: float = 0.1
    #: A received velocity beyond a joint's ``dq_max_rad_s`` by more than this is implausible.
    velocity_margin_rad_s: float = 5.0
    #: Between two accepted samples of a joint, ``dt`` apart on the loop's clock, its
    #: position may move by at most ``(dq_max_rad_s + velocity_margin_rad_s) * (dt +
    #: period_s) + jump_margin_rad`` (the extra period: receipt jitter); more is implausible.
    jump_margin_rad: float = 0.02


@dataclass(frozen=True, slots=True)
class BoardsConfig:
    watchdog_s: float
    heartbeat_period_s: float
    encoder_counts_per_rev: int


@dataclass(frozen=True, slots=True)
class DriveConfig:
    """The drive's part of ``[plant]``: what lies between a board's torque setpoint and the
    torque on the joint (:mod:`sim_joints.drive`). Declared here once: :class:`PlantConfig`
    and the emulator's :class:`sim_joints.drive.DriveParams` both derive from it.
    """

    torque_lag_s: float = 0.0
    transport_delay_periods: int = 0
    stribeck_nm: float = 0.0
    stribeck_velocity_rad_s: float = 0.02
    ripple_nm: float = 0.0
    ripple_cycles_per_rev: float = 200.0


@dataclass(frozen=True, slots=True)
class PlantConfig(DriveConfig):
    """The emulator's model of the joint hardware (``[plant]``; the daemon does not read it):
    the drive's keys (:class:`DriveConfig`) and these.

    The defaults here are an ideal plant; ``configs/ccub.toml`` gives the values of the cCub's
    hardware with their sources (``sim_joints/README.md``, ``docs/fidelity.md``).
    """

    encoder_noise_rad: float = 0.0
    payload_mass_kg: float = 3.3

    def ideal(self) -> PlantConfig:
        """No lag, delay, noise, Stribeck friction or ripple (the payload is kept)."""
        return PlantConfig(payload_mass_kg=self.payload_mass_kg)


#: A ROS 2 name: tokens of letters, digits and _ (not first a digit) between single slashes.
ROS_NAMESPACE_RE = re.compile(r"/?|/?[A-Za-z_][A-Za-z0-9_]*(/[A-Za-z_][A-Za-z0-9_]*)*")


@dataclass(frozen=True, slots=True)
class TelemetryConfig:
    """What the telemetry worker publishes beyond its own keys (``[telemetry]``, optional).

    ``ros2``: the run as ROS 2 topics over Zenoh, in rmw_zenoh's format (docs/telemetry.md),
    on domain ``ros2_domain_id`` in namespace ``ros2_namespace`` (empty: ``/<robot.name>``),
    the joint states every ``ros2_joint_states_every`` cycles, the gains every
    ``ros2_gains_every`` (both: 1 for every cycle).
    """

    ros2: bool = False
    ros2_domain_id: int = 0
    ros2_namespace: str = ""
    ros2_joint_states_every: int = 10
    ros2_gains_every: int = 20


@dataclass(frozen=True, slots=True)
class RobotConfig:
    """A validated robot description (``configs/ccub.toml``)."""

    source: str
    name: str
    period_s: float
    bus: BusConfig
    controller: ControllerConfig
    safety: SafetyConfig
    boards: BoardsConfig
    legs: tuple[LegConfig, ...]
    plant: PlantConfig = PlantConfig()
    telemetry: TelemetryConfig = TelemetryConfig()
    #: Each leg's validated control-law parameters, built once from ``controller`` (with the
    #: leg's law and joint count) whenever a config is made, ``dataclasses.replace`` included.
    leg_params: tuple[ControlParams, ...] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        params = []
        for leg in self.legs:
            try:
                params.append(self.controller.params(leg.controller, len(leg.joints)))
            except ParameterError as err:
                raise ConfigError(f"{self.source}: controller for leg {leg.name!r}: {err}"
                                  ) from err
        object.__setattr__(self, "leg_params", tuple(params))

    @property
    def joints(self) -> tuple[JointConfig, ...]:
        """All joints, leg after leg, in torque-frame slot order."""
        return tuple(j for leg in self.legs for j in leg.joints)

    @property
    def joint_names(self) -> tuple[str, ...]:
        """The joints' names, leg after leg (the order of every per-joint array)."""
        return tuple(j.name for j in self.joints)

    @property
    def joint_table(self) -> JointTable:
        """The robot's joint table: the one source of joint names and legs."""
        return JointTable.of_legs([(leg.name, [j.name for j in leg.joints])
                                   for leg in self.legs])

    @property
    def channels(self) -> tuple[str, ...]:
        return tuple(leg.channel for leg in self.legs)

    def with_channels(self, channels: Sequence[str]) -> RobotConfig:
        """The same robot on other CAN channels (``--channel vcan0,vcan1``), one per leg."""
        if len(channels) != len(self.legs):
            raise ConfigError(
                f"--channel gives {len(channels)} channel(s) ({','.join(channels)}) for"
                f" {len(self.legs)} legs ({', '.join(leg.name for leg in self.legs)})"
            )
        if len(set(channels)) != len(channels):
            raise ConfigError(f"--channel names a channel twice: {','.join(channels)}")
        legs = tuple(
            dataclasses.replace(leg, channel=ch)
            for leg, ch in zip(self.legs, channels, strict=True)
        )
        return _replace(self, legs=legs)

    def with_interface(self, interface: BusInterface) -> RobotConfig:
        return _replace(self, bus=dataclasses.replace(self.bus, interface=interface))

    def with_adaptive_units(self, units: AdaptiveUnits) -> RobotConfig:
        """The same robot with the adaptive laws in other error units (``--adaptive-units``)."""
        return _replace(self, controller=dataclasses.replace(self.controller,
                                                             adaptive_units=units))

    def with_literal_law(self) -> RobotConfig:
        """The same robot running the paper's literal law (``--literal``)."""
        return _replace(self, controller=self.controller.literal())

    def with_plant(self, plant: PlantConfig) -> RobotConfig:
        """The same robot on another emulated plant (``--ideal-plant``, studies)."""
        return _replace(self, plant=plant)

    def with_torque_scale(self, scale: float) -> RobotConfig:
        """Every commanded torque times ``scale`` (``--torque-scale``), 0 < scale <= 1."""
        if not (math.isfinite(scale) and 0.0 < scale <= 1.0):
            raise ConfigError(f"--torque-scale {scale:g} must be in (0, 1]: it only ever"
                              " lowers the commanded torques (0.1 for a first power-up)")
        return _replace(self, safety=dataclasses.replace(self.safety, torque_scale=scale))

    def with_controller(self, kind: ControllerKind) -> RobotConfig:
        """Every leg on one control law (``--controller``), other parameters unchanged."""
        legs = tuple(dataclasses.replace(leg, controller=kind) for leg in self.legs)
        return _replace(self, legs=legs)


def _replace(cfg: RobotConfig, **changes: Any) -> RobotConfig:
    return dataclasses.replace(cfg, **changes)


def _load_joint(sec: Table, protocol: str = "tdarc") -> JointConfig:
    name = sec.name("name")
    if protocol == "tdarc":
        node_id = sec.integer("node_id", ge=p.NODE_ID_MIN, le=p.NODE_ID_MAX)
    elif sec.has("node_id"):
        raise sec.error("node_id", f"a {protocol} leg's node ids are its [legs.{protocol}]"
                                   " node_ids (one per joint, in joint order)")
    else:
        node_id = -1  # the protocol table's, set by _load_legs
    # 160 N m: well above the cCub's 40 N m joints, below any torque a joint board encodes
    tau_max = sec.number("tau_max_nm", gt=0.0, le=160.0, unit="N m")
    # one turn at most: the boards report the angle in (-pi, pi]
    q_min = sec.number("q_min_rad", ge=-math.pi, le=math.pi, unit="rad")
    q_max = sec.number("q_max_rad", ge=-math.pi, le=math.pi, unit="rad")
    if q_max <= q_min:
        raise sec.error("q_max_rad", f"must be > q_min_rad = {q_min!r}")
    dq_max = sec.number("dq_max_rad_s", gt=0.0, le=40.0, unit="rad/s")
    sec.done()
    return JointConfig(name, node_id, tau_max, q_min, q_max, dq_max)


def _load_legs(top: Table, default_kind: ControllerKind, period_s: float
               ) -> tuple[LegConfig, ...]:
    """The ``[[legs]]``: the robot's legs, each with its own joints in torque-frame slot order."""
    legs: list[LegConfig] = []
    joint_names: dict[str, str] = {}
    channels: dict[str, str] = {}
    for leg_sec in top.tables("legs", max_count=p.MAX_LEG_SLOTS):
        leg_name = leg_sec.name("name")
        if leg_name in channels.values():
            raise leg_sec.error("name", "names a leg twice")
        channel = leg_sec.string("channel")
        if CHANNEL_RE.fullmatch(channel) is None:
            raise leg_sec.error("channel", "not a network interface name (1 to 15 letters,"
                                           " digits, _ . or -, e.g. can0)")
        if channel in channels:
            raise leg_sec.error("channel", f"is already the channel of leg {channels[channel]!r}")
        channels[channel] = leg_name
        kind = leg_sec.choice("controller", ControllerKind, default_kind)
        protocol = leg_sec.one_of("protocol", PROTOCOLS, "tdarc")
        joints: list[JointConfig] = []
        node_ids: dict[int, str] = {}
        for j_sec in leg_sec.tables("joints", max_count=p.JOINTS_PER_LEG):
            joint = _load_joint(j_sec, protocol)
            if joint.name in joint_names:
                raise j_sec.error("name",
                                  f"is used twice (also in leg {joint_names[joint.name]!r})")
            if protocol == "tdarc" and joint.node_id in node_ids:
                raise j_sec.error("node_id", f"duplicates joint {node_ids[joint.node_id]!r} on"
                                             f" channel {channel!r}")
            node_ids[joint.node_id] = joint.name
            joint_names[joint.name] = leg_name
            joints.append(joint)
        if len(joints) != p.JOINTS_PER_LEG:
            raise leg_sec.error("joints", f"has {len(joints)} joint(s); a leg's torque frame"
                                          f" has {p.JOINTS_PER_LEG} slots")
        drive = _load_drive(leg_sec, protocol, leg_name, joints, period_s)
        if drive is not None:
            joints = [dataclasses.replace(j, node_id=n)
                      for j, n in zip(joints, drive.node_ids, strict=True)]
        leg_sec.done()
        legs.append(LegConfig(leg_name, channel, kind, tuple(joints), protocol, drive))
    return tuple(legs)


def _load_drive(leg_sec: Table, protocol: str, leg_name: str, joints: Sequence[JointConfig],
                period_s: float) -> Cia402Config | OdriveConfig | None:
    """A drive leg's ``[legs.<protocol>]`` table, checked by building its link
    (:func:`drivers.links.make_link`); None for a ``tdarc`` leg (which has no such table)."""
    for other in PROTOCOLS[1:]:
        if other != protocol and leg_sec.has(other):
            raise leg_sec.error(other, f"is the table of protocol {other!r}; this leg's"
                                       f" protocol is {protocol!r}")
    if protocol == "tdarc":
        return None
    table = leg_sec.table(protocol, hint=f"the {protocol} keys: node_ids, gear_ratio, ...")
    link = make_link(protocol, table, node_ids=[0] * len(joints), leg=leg_name,
                     period_s=period_s)
    config: Cia402Config | OdriveConfig = link.config  # type: ignore[attr-defined]
    return config


#: The range of every ``[plant]`` key: the one place both the config reader and the
#: emulator's drive model (:class:`sim_joints.drive.DriveParams`) check them against.
PLANT_RANGES: dict[str, dict[str, Any]] = {
    "torque_lag_s": {"ge": 0.0, "le": 0.1, "unit": "s"},
    "encoder_noise_rad": {"ge": 0.0, "le": 0.01, "unit": "rad"},
    "stribeck_nm": {"ge": 0.0, "le": 50.0, "unit": "N m"},
    "stribeck_velocity_rad_s": {"gt": 0.0, "le": 10.0, "unit": "rad/s"},
    "ripple_nm": {"ge": 0.0, "le": 50.0, "unit": "N m"},
    "ripple_cycles_per_rev": {"gt": 0.0, "le": 1e5},
    "payload_mass_kg": {"gt": 0.0, "le": 50.0, "unit": "kg"},
}
#: ``transport_delay_periods``: whole periods, at most this many.
MAX_TRANSPORT_DELAY_PERIODS = 100


def read_plant(sec: Table, defaults: PlantConfig | None = None) -> dict[str, Any]:
    """The ``[plant]`` values of ``sec`` checked against :data:`PLANT_RANGES`.

    A key ``sec`` lacks takes its value from ``defaults`` (an ideal plant by default). Every
    key of ``sec`` must be a plant key (call :meth:`Table.done` after, as this does not).
    """
    base = PlantConfig() if defaults is None else defaults
    values: dict[str, Any] = {
        name: sec.number(name, getattr(base, name), **limits)
        for name, limits in PLANT_RANGES.items()
    }
    values["transport_delay_periods"] = sec.integer(
        "transport_delay_periods", base.transport_delay_periods, ge=0,
        le=MAX_TRANSPORT_DELAY_PERIODS)
    return values


def _load_plant(sec: Table) -> PlantConfig:
    """``[plant]``: every key optional, an absent one is ideal."""
    plant = PlantConfig(**read_plant(sec))
    sec.done()
    return plant


def load_robot(path: str | Path) -> RobotConfig:
    """Load and validate a robot config; raises ConfigError naming file, key, value and limit.

    The ranges, and why, are written beside each key in ``configs/ccub.toml``.
    """
    return robot_from_dict(read_toml(path), str(path))


def robot_from_dict(data: dict[str, Any], file: str) -> RobotConfig:
    """Validate an already parsed robot config (``file`` names it in error messages)."""
    top = Table(data, file)

    robot = top.table("robot")
    name = robot.name("name")
    period_s = robot.number("period_s", ge=1e-4, le=0.1, unit="s")
    robot.done()
    rate_hz = 1.0 / period_s
    nyquist_hz = 0.5 * rate_hz

    b = top.table("bus")
    bus = BusConfig(
        interface=b.choice("interface", BusInterface, "socketcan"),
        bitrate=b.integer("bitrate", 1_000_000, ge=10_000, le=1_000_000),
        load_limit_percent=b.number("load_limit_percent", 80.0, gt=0.0, le=100.0, unit="%"),
        # a classic CAN frame takes 0.05 ms at 1 Mbit/s: less cannot hold one reply
        reply_deadline_s=b.number("reply_deadline_s", ge=5e-5, unit="s"),
    )
    if bus.reply_deadline_s >= period_s:
        raise b.error("reply_deadline_s", f"must be < robot.period_s = {period_s!r} s")
    b.done()

    c = top.table("controller")
    controller = ControllerConfig(
        kind=c.choice("kind", ControllerKind, "tdarc"),
        mbar=c.number("mbar", gt=0.0, le=100.0, unit="kg m^2"),
        # a closed-loop bandwidth sqrt(kp) above the sampling rate cannot be realised
        kp=c.number("kp", gt=0.0, le=rate_hz**2, unit="1/s^2"),
        kd=c.number("kd", gt=0.0, le=2.0 * rate_hz, unit="1/s"),
        q_lyap=c.number("q", 1.0, gt=0.0, le=1e3),
        eps=c.number("eps", gt=0.0, le=1.0),
        alpha=c.number("alpha", gt=0.0, le=1e3),
        gamma=c.numbers("gamma", 2, gt=0.0, le=1e3),  # type: ignore[arg-type]
        beta_lower=c.numbers("beta_lower", 2, (0.0, 0.0), ge=0.0, le=1e3),  # type: ignore[arg-type]
        beta_init=c.numbers("beta_init", 2, (0.0, 0.0), ge=0.0, le=1e3),  # type: ignore[arg-type]
        accel_cutoff_hz=c.number("accel_cutoff_hz", 0.0, ge=0.0, lt=nyquist_hz, unit="Hz"),
        adaptive_units=c.choice("adaptive_units", AdaptiveUnits, "rad"),
        # in the units of ||s||; 100 is far above any tracking error worth adapting to
        deadzone=c.number("deadzone", 0.0, ge=0.0, le=100.0),
        # 1/s: a leakage faster than the sampling rate would only chatter
        leakage=c.numbers("leakage", 2, (0.0, 0.0), ge=0.0, le=rate_hz),  # type: ignore[arg-type]
        beta_max=c.numbers("beta_max", 2, (math.inf, math.inf), ge=0.0,  # type: ignore[arg-type]
                           allow_inf=True),
        # inf (no cap) or a number > 0
        c_max=math.inf if c.get("c_max", math.inf) == math.inf
        else c.number("c_max", gt=0.0, le=1e6),
        # tdc-robust-fixed only: c in the units of the adaptive laws' c (adaptive_units)
        c_fixed=c.number("c_fixed", 1.0, ge=0.0, le=1e3),
    )
    c.done()

    s = top.table("safety")
    safety = SafetyConfig(
        stale_periods=s.integer("stale_periods", 3, ge=1, le=1000),
        # counted within a window of 1000 cycles; an overrun skips at least one period, so at
        # most 500 fit in the window: a limit of 500 or more could never fault
        max_overruns=s.integer("max_overruns", 20, ge=1, le=499),
        arm_timeout_s=s.number("arm_timeout_s", 0.1, gt=0.0, le=60.0, unit="s"),
        fault_torque=s.choice("fault_torque", FaultTorque, "damping"),
        fault_damping_nms=s.number("fault_damping_nms", 0.5, ge=0.0, le=50.0, unit="N m s/rad"),
        velocity_cutoff_hz=s.number("velocity_cutoff_hz", 0.0, ge=0.0, lt=nyquist_hz,
                                    unit="Hz"),
        torque_scale=s.number("torque_scale", 1.0, gt=0.0, le=1.0),
        # the plausibility of received values: far below the wire's ranges (8.4 rad, 65 rad/s)
        position_margin_rad=s.number("position_margin_rad", 0.1, ge=0.0, le=1.0, unit="rad"),
        velocity_margin_rad_s=s.number("velocity_margin_rad_s", 5.0, ge=0.0, le=20.0,
                                       unit="rad/s"),
        jump_margin_rad=s.number("jump_margin_rad", 0.02, ge=0.0, le=1.0, unit="rad"),
    )
    s.done()

    bd = top.table("boards")
    boards = BoardsConfig(
        # at least two periods, or the boards time out between two torque frames
        watchdog_s=bd.number("watchdog_s", 0.020, ge=2.0 * period_s, le=1.0, unit="s"),
        heartbeat_period_s=bd.number("heartbeat_period_s", 0.100, ge=period_s, le=10.0,
                                     unit="s"),
        encoder_counts_per_rev=bd.integer("encoder_counts_per_rev", 1 << 19, ge=64, le=1 << 24),
    )
    bd.done()

    plant = _load_plant(top.table("plant", {}))
    telemetry = _load_telemetry(top.table("telemetry", {}), rate_hz)
    legs = _load_legs(top, controller.kind, period_s)
    top.done()

    return RobotConfig(file, name, period_s, bus, controller, safety, boards, legs, plant,
                       telemetry)


def _load_telemetry(t: Table, rate_hz: float) -> TelemetryConfig:
    # ROS 2's domain ids: 0..232 (what ROS_DOMAIN_ID takes on Linux)
    domain = t.integer("ros2_domain_id", 0, ge=0, le=232)
    ns = t.get("ros2_namespace", "")
    if not isinstance(ns, str) or ROS_NAMESPACE_RE.fullmatch(ns) is None or len(ns) > 200:
        raise t.error("ros2_namespace", "must be a ROS 2 namespace: tokens of letters, digits"
                                        " and _ (not first a digit) between single slashes,"
                                        " or empty for /<robot.name>")
    # decimations of the loop's rate: at most one message a second
    top = max(1, round(rate_hz))
    cfg = TelemetryConfig(
        ros2=t.boolean("ros2", False), ros2_domain_id=domain, ros2_namespace=ns,
        ros2_joint_states_every=t.integer("ros2_joint_states_every", 10, ge=1, le=top),
        ros2_gains_every=t.integer("ros2_gains_every", 20, ge=1, le=top))
    t.done()
    return cfg
