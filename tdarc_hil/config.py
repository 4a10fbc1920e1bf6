"""Configuration files: TOML, validated on load into frozen objects.

Every key is checked: an unknown key, a wrong type or an out-of-range value is a
:class:`~tdarc_hil.errors.ConfigError` naming the file, the key and the value, e.g.::

    configs/ccub.toml: controller.kp = -1.0 must be > 0

:class:`Section` is the small strict reader the loaders share; :func:`load_robot` reads a robot
description such as ``configs/ccub.toml`` into a :class:`RobotConfig`.
"""

from __future__ import annotations

import dataclasses
import enum
import math
import tomllib
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TypeVar

from tdarc_hil.control import AdaptiveUnits, ControllerKind, ControlParams
from tdarc_hil.errors import ConfigError, ParameterError

E = TypeVar("E", bound=enum.Enum)
_MISSING = object()


def read_toml(path: str | Path) -> dict[str, Any]:
    """Parse a TOML file; a missing file or a syntax error is a ConfigError naming it."""
    p = Path(path)
    try:
        with p.open("rb") as f:
            return tomllib.load(f)
    except FileNotFoundError as err:
        raise ConfigError(f"{p}: no such config file") from err
    except IsADirectoryError as err:
        raise ConfigError(f"{p}: is a directory, not a config file") from err
    except tomllib.TOMLDecodeError as err:
        raise ConfigError(f"{p}: not valid TOML: {err}") from err


class Section:
    """A strict view of one TOML table: every key must be read, and read with its type.

    Call :meth:`done` after reading to reject the keys nobody asked for.
    """

    def __init__(self, data: object, file: str | Path, prefix: str = ""):
        self.file = str(file)
        self.prefix = prefix
        if not isinstance(data, dict):
            raise ConfigError(f"{self.file}: {prefix or 'top level'} must be a table")
        self._data: dict[str, Any] = data
        self._seen: set[str] = set()

    def where(self, key: str) -> str:
        return f"{self.prefix}.{key}" if self.prefix else key

    def error(self, key: str, message: str) -> ConfigError:
        return ConfigError(f"{self.file}: {self.where(key)} {message}")

    def _get(self, key: str, default: object) -> object:
        self._seen.add(key)
        if key in self._data:
            return self._data[key]
        if default is _MISSING:
            raise ConfigError(f"{self.file}: missing key {self.where(key)}")
        return default

    def has(self, key: str) -> bool:
        return key in self._data

    def number(
        self,
        key: str,
        default: object = _MISSING,
        *,
        gt: float | None = None,
        ge: float | None = None,
        le: float | None = None,
        lt: float | None = None,
    ) -> float:
        value = self._get(key, default)
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise self.error(key, f"= {value!r} must be a number")
        v = float(value)
        if not math.isfinite(v):
            raise self.error(key, f"= {value!r} must be finite")
        for bound, text in ((gt, ">"), (ge, ">="), (le, "<="), (lt, "<")):
            if bound is None:
                continue
            if not {">": v > bound, ">=": v >= bound, "<=": v <= bound, "<": v < bound}[text]:
                raise self.error(key, f"= {value!r} must be {text} {bound:g}")
        return v

    def integer(
        self, key: str, default: object = _MISSING, *, ge: int | None = None, le: int | None = None
    ) -> int:
        value = self._get(key, default)
        if isinstance(value, bool) or not isinstance(value, int):
            raise self.error(key, f"= {value!r} must be an integer")
        if ge is not None and value < ge:
            raise self.error(key, f"= {value!r} must be >= {ge}")
        if le is not None and value > le:
            raise self.error(key, f"= {value!r} must be <= {le}")
        return value

    def string(self, key: str, default: object = _MISSING) -> str:
        value = self._get(key, default)
        if not isinstance(value, str) or not value:
            raise self.error(key, f"= {value!r} must be a non-empty string")
        return value

    def boolean(self, key: str, default: object = _MISSING) -> bool:
        value = self._get(key, default)
        if not isinstance(value, bool):
            raise self.error(key, f"= {value!r} must be true or false")
        return value

    def choice(self, key: str, enum_type: type[E], default: object = _MISSING) -> E:
        value = self._get(key, default)
        if isinstance(value, enum_type):
            return value
        try:
            return enum_type(value)
        except ValueError as err:
            known = ", ".join(repr(m.value) for m in enum_type)
            raise self.error(key, f"= {value!r} is not one of {known}") from err

    def numbers(self, key: str, count: int, default: object = _MISSING, *, ge: float,
                allow_inf: bool = False) -> tuple[float, ...]:
        value = self._get(key, default)
        if (
            not isinstance(value, list | tuple)
            or len(value) != count
            or not all(isinstance(x, int | float) and not isinstance(x, bool) for x in value)
        ):
            raise self.error(key, f"= {value!r} must be a list of {count} numbers")
        out = tuple(float(x) for x in value)
        if allow_inf and not all(x == math.inf or (math.isfinite(x) and x >= ge) for x in out):
            raise self.error(key, f"= {value!r} must be >= {ge:g} (or inf)")
        if not allow_inf and not all(math.isfinite(x) and x >= ge for x in out):
            raise self.error(key, f"= {value!r} must be finite and >= {ge:g}")
        return out

    def table(self, key: str, default: object = _MISSING) -> Section:
        value = self._get(key, {} if default is not _MISSING else _MISSING)
        return Section(value, self.file, self.where(key))

    def tables(self, key: str) -> Iterator[Section]:
        value = self._get(key, _MISSING)
        if not isinstance(value, list) or not value:
            raise self.error(key, "must be a non-empty array of tables ([[...]])")
        for i, item in enumerate(value):
            yield Section(item, self.file, f"{self.where(key)}[{i}]")

    def done(self) -> None:
        extra = sorted(set(self._data) - self._seen)
        if extra:
            raise ConfigError(
                f"{self.file}: unknown key {self.where(extra[0])}"
                + (f" (and {len(extra) - 1} more)" if len(extra) > 1 else "")
            )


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

    @property
    def node_ids(self) -> tuple[int, ...]:
        return tuple(j.node_id for j in self.joints)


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
    q: float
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

    def params(self, kind: ControllerKind, n: int) -> ControlParams:
        """Build the validated :class:`ControlParams` for one leg of ``n`` joints."""
        return ControlParams.build(
            kind, n, mbar=self.mbar, kp=self.kp, kd=self.kd, q=self.q, eps=self.eps,
            alpha=self.alpha, gamma=self.gamma, beta_lower=self.beta_lower,
            beta_init=self.beta_init, adaptive_units=self.adaptive_units,
            deadzone=self.deadzone, leakage=self.leakage, beta_max=self.beta_max,
        )

    def literal(self) -> ControllerConfig:
        """The paper's literal law: SI units, no dead zone, no leakage, no upper bound."""
        return dataclasses.replace(self, adaptive_units=AdaptiveUnits.RAD, deadzone=0.0,
                                   leakage=(0.0, 0.0), beta_max=(math.inf, math.inf))


@dataclass(frozen=True, slots=True)
class SafetyConfig:
    stale_periods: int
    max_overruns: int
    arm_timeout_s: float
    fault_torque: FaultTorque
    fault_damping_nms: float
    velocity_cutoff_hz: float


@dataclass(frozen=True, slots=True)
class BoardsConfig:
    watchdog_s: float
    heartbeat_period_s: float
    encoder_counts_per_rev: int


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

    @property
    def joints(self) -> tuple[JointConfig, ...]:
        """All joints, leg after leg, in torque-frame slot order."""
        return tuple(j for leg in self.legs for j in leg.joints)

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
            LegConfig(leg.name, ch, leg.controller, leg.joints)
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

    def with_controller(self, kind: ControllerKind) -> RobotConfig:
        """Every leg on one control law (``--controller``), other parameters unchanged."""
        legs = tuple(LegConfig(leg.name, leg.channel, kind, leg.joints) for leg in self.legs)
        return _replace(self, legs=legs)


def _replace(cfg: RobotConfig, **changes: Any) -> RobotConfig:
    return dataclasses.replace(cfg, **changes)


def _load_joint(sec: Section) -> JointConfig:
    name = sec.string("name")
    node_id = sec.integer("node_id", ge=1, le=127)
    tau_max = sec.number("tau_max_nm", gt=0.0, le=160.0)
    q_min = sec.number("q_min_rad", ge=-math.pi, le=math.pi)
    q_max = sec.number("q_max_rad", ge=-math.pi, le=math.pi)
    if q_max <= q_min:
        raise sec.error("q_max_rad", f"= {q_max!r} must be > q_min_rad = {q_min!r}")
    dq_max = sec.number("dq_max_rad_s", gt=0.0, le=40.0)
    sec.done()
    return JointConfig(name, node_id, tau_max, q_min, q_max, dq_max)


def load_robot(path: str | Path) -> RobotConfig:  # noqa: PLR0915 - one key after another
    """Load and validate a robot config; raises ConfigError naming file, key and value."""
    file = str(path)
    top = Section(read_toml(path), file)

    robot = top.table("robot")
    name = robot.string("name")
    period_s = robot.number("period_s", ge=1e-4, le=0.1)
    robot.done()

    b = top.table("bus")
    bus = BusConfig(
        interface=b.choice("interface", BusInterface, "socketcan"),
        bitrate=b.integer("bitrate", 1_000_000, ge=10_000, le=1_000_000),
        load_limit_percent=b.number("load_limit_percent", 80.0, gt=0.0, le=100.0),
        reply_deadline_s=b.number("reply_deadline_s", gt=0.0),
    )
    if bus.reply_deadline_s >= period_s:
        raise b.error(
            "reply_deadline_s",
            f"= {bus.reply_deadline_s!r} must be < robot.period_s = {period_s!r}",
        )
    b.done()

    c = top.table("controller")
    controller = ControllerConfig(
        kind=c.choice("kind", ControllerKind, "tdarc"),
        mbar=c.number("mbar", gt=0.0),
        kp=c.number("kp", gt=0.0),
        kd=c.number("kd", gt=0.0),
        q=c.number("q", 1.0, gt=0.0),
        eps=c.number("eps", gt=0.0),
        alpha=c.number("alpha", gt=0.0),
        gamma=c.numbers("gamma", 2, ge=0.0),  # type: ignore[arg-type]
        beta_lower=c.numbers("beta_lower", 2, (0.0, 0.0), ge=0.0),  # type: ignore[arg-type]
        beta_init=c.numbers("beta_init", 2, (0.0, 0.0), ge=0.0),  # type: ignore[arg-type]
        accel_cutoff_hz=c.number("accel_cutoff_hz", 0.0, ge=0.0),
        adaptive_units=c.choice("adaptive_units", AdaptiveUnits, "rad"),
        deadzone=c.number("deadzone", 0.0, ge=0.0),
        leakage=c.numbers("leakage", 2, (0.0, 0.0), ge=0.0),  # type: ignore[arg-type]
        beta_max=c.numbers("beta_max", 2, (math.inf, math.inf), ge=0.0,  # type: ignore[arg-type]
                           allow_inf=True),
    )
    if min(controller.gamma) <= 0.0:
        raise c.error("gamma", f"= {list(controller.gamma)!r} must be > 0")
    c.done()

    s = top.table("safety")
    safety = SafetyConfig(
        stale_periods=s.integer("stale_periods", 3, ge=1, le=1000),
        max_overruns=s.integer("max_overruns", 20, ge=1),
        arm_timeout_s=s.number("arm_timeout_s", 0.1, gt=0.0, le=60.0),
        fault_torque=s.choice("fault_torque", FaultTorque, "damping"),
        fault_damping_nms=s.number("fault_damping_nms", 0.5, ge=0.0, le=50.0),
        velocity_cutoff_hz=s.number("velocity_cutoff_hz", 0.0, ge=0.0),
    )
    s.done()

    bd = top.table("boards")
    boards = BoardsConfig(
        watchdog_s=bd.number("watchdog_s", 0.020, gt=0.0, le=1.0),
        heartbeat_period_s=bd.number("heartbeat_period_s", 0.100, gt=0.0, le=10.0),
        encoder_counts_per_rev=bd.integer("encoder_counts_per_rev", 1 << 19, ge=64, le=1 << 24),
    )
    bd.done()

    legs = []
    joint_names: dict[str, str] = {}
    channels: dict[str, str] = {}
    for leg_sec in top.tables("legs"):
        leg_name = leg_sec.string("name")
        channel = leg_sec.string("channel")
        if channel in channels:
            raise leg_sec.error(
                "channel", f"= {channel!r} is already the channel of leg {channels[channel]!r}"
            )
        channels[channel] = leg_name
        kind = leg_sec.choice("controller", ControllerKind, controller.kind)
        joints = []
        node_ids: dict[int, str] = {}
        for j_sec in leg_sec.tables("joints"):
            joint = _load_joint(j_sec)
            if joint.node_id in node_ids:
                raise j_sec.error(
                    "node_id",
                    f"= {joint.node_id} duplicates joint {node_ids[joint.node_id]!r} on"
                    f" channel {channel!r}",
                )
            if joint.name in joint_names:
                raise j_sec.error("name", f"= {joint.name!r} is used twice")
            node_ids[joint.node_id] = joint.name
            joint_names[joint.name] = leg_name
            joints.append(joint)
        if len(joints) > 3:
            raise leg_sec.error(
                "joints", f"has {len(joints)} joints; a leg's torque frame carries at most 3"
            )
        leg_sec.done()
        legs.append(LegConfig(leg_name, channel, kind, tuple(joints)))
    top.done()

    cfg = RobotConfig(file, name, period_s, bus, controller, safety, boards, tuple(legs))
    for leg in cfg.legs:
        try:
            controller.params(leg.controller, len(leg.joints))
        except ParameterError as err:
            raise ConfigError(f"{file}: controller for leg {leg.name!r}: {err}") from err
    return cfg
