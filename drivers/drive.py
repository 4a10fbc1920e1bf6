"""The board-protocol seam: what the daemon's cycle asks of the drives of one leg.

One :class:`DriveLink` per leg speaks one board protocol on that leg's bus: the project's own
(:class:`drivers.tdarc_link.TdarcLink`), CiA 402 cyclic synchronous torque
(:class:`drivers.cia402.Cia402Link`) or ODrive CANSimple (:class:`drivers.odrive.OdriveLink`).
A link does no I/O and reads no clock: the cycle hands it the frames it received with their
``stamp_ns`` and the time, and sends the frames it returns, in the order returned. Every
quantity that crosses the seam is joint side and SI (rad, rad/s, N m): the link converts
through the gear ratio and the drive's units.

A cycle, in the ros2_control manner of three phases::

    out = link.begin_cycle(counter, now_ns)      # SYNC, if the protocol has one
    ... send out; receive; link.receive(can_id, data, stamp_ns) for every frame ...
    link.complete(counter)                        # every joint answered this cycle?
    samples = link.samples()                      # JointSample per joint (or None)
    faults = link.take_faults()                   # DriveFault since the last call
    out = link.command(counter, tau_nm, now_ns)  # torque commands, zero unless ARMED

Arming, disarming and clearing are small state machines driven by received frames and
time (:meth:`DriveLink.poll`, called once per cycle after every frame received so far has
been given to :meth:`DriveLink.receive`: a stalled master must not judge its drives by
frames still queued), never blocking: :meth:`DriveLink.arm` starts one, each
:meth:`DriveLink.poll` returns the frames due now, and :attr:`DriveLink.state` says where it
is. A step that waits longer than its timeout is a :class:`DriveFault`, and the link falls
back to its safe state.

States (:class:`LinkState`)::

    DISARMED ──arm()──▶ ARMING ──every drive enabled──▶ ARMED
        ▲                 │ timeout / fault               │ disarm()
        │                 ▼                               ▼
        └──done── DISARMING ◀──────────── fault ──── (zero torque, then the protocol's
                     │                                safe state: quick stop / IDLE)
    FAULT ◀──a drive fault, or a timeout; clear() ─▶ DISARMED once the drives report no fault

Frames are ``(can_id, data)`` tuples of 11-bit ids, as :mod:`drivers.protocol` builds them.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from collections.abc import Sequence
from dataclasses import dataclass
from enum import IntEnum
from typing import ClassVar, Final, TypeAlias

from tdarc_hil.base.errors import ConfigError
from tdarc_hil.base.inputs import Table

__all__ = [
    "DriveFault",
    "DriveLink",
    "Frame",
    "GearedAxis",
    "JointSample",
    "LinkState",
    "load_axes",
    "load_node_ids",
    "stale_joints",
]

Frame: TypeAlias = tuple[int, bytes]

_TWO_PI: Final = 2.0 * math.pi


class LinkState(IntEnum):
    """Where a leg's drives are, as the link sees them."""

    DISARMED = 0  #: zero torque, the drives in their safe state
    ARMING = 1  #: the start-up/arming sequence is running
    ARMED = 2  #: every drive applies the cycle's torque commands
    DISARMING = 3  #: zero torque sent, waiting for the drives' safe state
    FAULT = 4  #: a drive reported a fault or a step timed out: zero torque until clear()
    CLEARING = 5  #: clear() is running


@dataclass(frozen=True, slots=True)
class JointSample:
    """The state of one joint as its drive reported it, joint side.

    ``counter`` is the cycle counter of the SYNC the sample answers (protocols with a SYNC),
    or None where the drive sends on its own timer (ODrive): such a sample is judged by its
    age, ``stamp_ns`` (when the frame was received, monotonic ns).
    """

    joint: int
    q_rad: float
    dq_rad_s: float
    stamp_ns: int
    counter: int | None = None


@dataclass(frozen=True, slots=True)
class DriveFault:
    """A fault of one drive (``joint``), or of the leg's link when ``joint`` is None.

    ``code`` is the protocol's own code (EMCY error code, ODrive error bits, the project's
    FaultCode); ``message`` names the drive, the code decoded and what to check.
    """

    joint: int | None
    node_id: int | None
    code: int
    message: str


@dataclass(frozen=True, slots=True)
class GearedAxis:
    """Motor side to joint side of one joint: ``q_joint = sign * q_motor / gear_ratio``.

    ``gear_ratio`` is motor turns per joint turn (> 0; 1 for a direct drive), ``sign`` +1 or
    -1 where the motor turns against the joint's positive sense. The joint's torque is the
    motor's times the ratio (an ideal gear: efficiency is the controller's business).
    """

    gear_ratio: float = 1.0
    sign: int = 1

    def __post_init__(self) -> None:
        if not (math.isfinite(self.gear_ratio) and self.gear_ratio > 0.0):
            raise ConfigError(f"gear_ratio = {self.gear_ratio!r}: must be a finite number > 0")
        if self.sign not in (1, -1):
            raise ConfigError(f"sign = {self.sign!r}: must be 1 or -1")

    def joint_rad(self, motor_turns: float) -> float:
        """Joint angle, rad, of the motor at ``motor_turns`` turns."""
        return self.sign * motor_turns * _TWO_PI / self.gear_ratio

    def motor_turns(self, joint_rad: float) -> float:
        """Motor turns of the joint at ``joint_rad``."""
        return self.sign * joint_rad * self.gear_ratio / _TWO_PI

    def motor_nm(self, joint_nm: float) -> float:
        """Motor torque, N m, for the joint torque ``joint_nm``."""
        return self.sign * joint_nm / self.gear_ratio

    def joint_nm(self, motor_nm: float) -> float:
        """Joint torque, N m, of the motor torque ``motor_nm``."""
        return self.sign * motor_nm * self.gear_ratio


class DriveLink(ABC):
    """The drives of one leg on one bus, as the daemon's cycle uses them (module docstring).

    Subclasses set :attr:`protocol` and :attr:`synchronous`, call ``super().__init__()`` and
    implement the abstract methods; :attr:`state` is theirs to move.
    """

    #: The robot config's name of the protocol (``protocol = "cia402"``).
    protocol: ClassVar[str]
    #: Whether samples answer a SYNC (fresh = this cycle's counter) or come on the drive's
    #: own timer (fresh = younger than the cycle's staleness limit).
    synchronous: ClassVar[bool]

    def __init__(self) -> None:
        #: Where the leg's drives are.
        self.state = LinkState.DISARMED
        self._pending: list[DriveFault] = []

    @property
    @abstractmethod
    def joints(self) -> int:
        """Joints (drives) of the leg, in the robot config's order."""

    @abstractmethod
    def receive_ids(self) -> tuple[int, ...]:
        """Every 11-bit id the link reads (the bus's receive filters)."""

    @abstractmethod
    def arm(self, now_ns: int) -> list[Frame]:
        """Start the arming sequence (DISARMED -> ARMING); frames due now."""

    @abstractmethod
    def disarm(self, now_ns: int) -> list[Frame]:
        """Zero torque now, then the protocol's safe state; frames due now."""

    @abstractmethod
    def clear(self, now_ns: int) -> list[Frame]:
        """Reset the drives' faults (FAULT -> CLEARING -> DISARMED); frames due now."""

    @abstractmethod
    def poll(self, now_ns: int) -> list[Frame]:
        """Advance the sequence running (arm, disarm, clear) to ``now_ns``; frames due now."""

    @abstractmethod
    def begin_cycle(self, counter: int, now_ns: int) -> list[Frame]:
        """The frames that open cycle ``counter`` (a SYNC, or none)."""

    @abstractmethod
    def receive(self, can_id: int, data: bytes, stamp_ns: int) -> None:
        """Take one received frame: a sample, a state change, a fault (queued).

        A frame of the link's ids that is malformed raises
        :class:`~tdarc_hil.base.errors.DecodeError`; a frame of another id is ignored.
        """

    @abstractmethod
    def complete(self, counter: int) -> bool:
        """Whether every joint's sample of cycle ``counter`` is in (True at once where the
        protocol has no SYNC: there is nothing to wait for)."""

    @abstractmethod
    def samples(self) -> list[JointSample | None]:
        """The latest sample of each joint (None before the first)."""

    @abstractmethod
    def command(self, counter: int, tau_nm: Sequence[float], now_ns: int) -> list[Frame]:
        """The torque commands of cycle ``counter``, joint side N m, one per joint; zeros
        unless ARMED. A value that does not fit the wire is an EncodeError."""

    def take_faults(self) -> list[DriveFault]:
        """The faults reported since the last call, oldest first."""
        out, self._pending = self._pending, []
        return out

    def _fault(self, fault: DriveFault) -> None:
        """Queue ``fault`` and latch FAULT."""
        self._pending.append(fault)
        self.state = LinkState.FAULT


def stale_joints(link: DriveLink, counter: int, now_ns: int, max_age_ns: int) -> list[int]:
    """The joints whose sample is not fresh for cycle ``counter`` at ``now_ns``.

    Synchronous links: a sample is fresh when it answers this cycle's SYNC. The others: when
    it is at most ``max_age_ns`` old (ODrive estimates come on the drive's timer).
    """
    stale = []
    for joint, sample in enumerate(link.samples()):
        if sample is None:
            stale.append(joint)
        elif link.synchronous:
            if sample.counter != counter:
                stale.append(joint)
        elif now_ns - sample.stamp_ns > max_age_ns:
            stale.append(joint)
    return stale


def load_node_ids(table: Table, joints: int, low: int, high: int) -> tuple[int, ...]:
    """``node_ids``: one distinct id in ``[low, high]`` per joint, in the leg's joint order."""
    ids = table.get("node_ids", hint=f"a list of {joints} node ids {low}..{high}")
    if (not isinstance(ids, list) or len(ids) != joints
            or any(isinstance(i, bool) or not isinstance(i, int) for i in ids)):
        raise table.error("node_ids", f"must be a list of {joints} integers (one per joint)")
    for i in ids:
        if not low <= i <= high:
            raise table.error("node_ids", f"node id {i} out of range [{low}, {high}]")
    if len(set(ids)) != len(ids):
        raise table.error("node_ids", "node ids must differ (one per drive)")
    return tuple(ids)


def load_axes(table: Table, joints: int) -> tuple[GearedAxis, ...]:
    """``gear_ratio`` (motor turns per joint turn, > 0, one per joint) and ``sign`` (1 or -1
    per joint, default all 1)."""
    ratios = table.numbers("gear_ratio", joints, gt=0.0,
                           what=f"{joints} gear ratios (motor turns per joint turn)")
    signs = table.get("sign", [1] * joints)
    if (not isinstance(signs, list) or len(signs) != joints
            or any(isinstance(s, bool) or s not in (1, -1) for s in signs)):
        raise table.error("sign", f"must be a list of {joints} values, each 1 or -1")
    return tuple(GearedAxis(r, int(s)) for r, s in zip(ratios, signs, strict=True))
