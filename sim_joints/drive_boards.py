"""The emulated drives of the CiA 402 and ODrive protocols, as the emulator plugs them in.

The project's own boards (:class:`sim_joints.boards.JointBoard`) take decoded frames; the
drives of the other protocols (:class:`sim_joints.cia402_drive.Cia402Drive`,
:class:`sim_joints.odrive_axis.OdriveAxis`) take raw frames, because their ids depend on the
drive's own configuration (a PDO's COB-ID is an object it holds). Both share the rest of the
board interface, :class:`RawDrive`: the joint state in after each physics step, the frames of a
period out (:meth:`RawDrive.tick`), the torque into the physics. :func:`drives_for` builds
one leg's drives from the same protocol config the master reads, :func:`deliver` hands one
received frame to the drives of a bus and gathers their replies, counting the frames that
are malformed for a drive, as the emulator counts its decode errors.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Protocol

from drivers.cia402 import Cia402Config
from drivers.drive import Frame
from drivers.odrive import OdriveConfig
from sim_joints.cia402_drive import Cia402Drive
from sim_joints.odrive_axis import OdriveAxis
from tdarc_hil.base.errors import ConfigError, DecodeError

__all__ = ["RawDrive", "deliver", "drives_for"]


class RawDrive(Protocol):
    """What the emulator asks of a drive that takes raw frames."""

    def set_joint_state(self, q_rad: float, dq_rad_s: float) -> None: ...
    def receive(self, can_id: int, data: bytes, now_ns: int) -> list[Frame]: ...
    def tick(self, now_ns: int) -> list[Frame]: ...
    def applied_torque(self, dq_rad_s: float | None = None) -> float: ...


def drives_for(config: Cia402Config | OdriveConfig, tau_max_nm: Sequence[float]
               ) -> list[RawDrive]:
    """The emulated drives of one leg, in joint order, with each joint's torque limit
    ``tau_max_nm`` (joint side, N m; the drive clips motor side)."""
    if len(tau_max_nm) != len(config.node_ids):
        raise ConfigError(f"{len(tau_max_nm)} torque limits for {len(config.node_ids)} drives")
    if isinstance(config, Cia402Config):
        return [Cia402Drive(node, axis, rated_torque_mnm=round(rated / config.rated_torque_lsb_nm),
                            encoder_counts_per_rev=counts,
                            tau_max_nm=tau / axis.gear_ratio)
                for node, axis, rated, counts, tau in zip(
                    config.node_ids, config.axes, config.rated_torque_nm,
                    config.encoder_counts_per_rev, tau_max_nm, strict=True)]
    return [OdriveAxis(node, axis, tau_max_nm=tau / axis.gear_ratio,
                       encoder_rate_ms=config.encoder_rate_ms,
                       heartbeat_rate_ms=config.heartbeat_rate_ms,
                       watchdog_timeout_s=config.watchdog_timeout_s)
            for node, axis, tau in zip(config.node_ids, config.axes, tau_max_nm, strict=True)]


def deliver(drives: Sequence[RawDrive], can_id: int, data: bytes, now_ns: int
            ) -> tuple[list[Frame], int]:
    """Hand one received frame to every drive of a bus: ``(replies, decode errors)``."""
    out: list[Frame] = []
    errors = 0
    for drive in drives:
        try:
            out += drive.receive(can_id, data, now_ns)
        except DecodeError:
            errors += 1
    return out, errors
