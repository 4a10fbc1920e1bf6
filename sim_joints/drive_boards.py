"""The emulated drives of the CiA 402 and ODrive protocols, as the emulator plugs them in.

The project's own boards (:class:`sim_joints.boards.JointBoard`) take decoded frames; the
drives of the other protocols (:class:`sim_joints.cia402_drive.Cia402Drive`,
:class:`sim_joints.odrive_axis.OdriveAxis`) take raw frames, because their ids depend on the
drive's own configuration (a PDO's COB-ID is an object it holds). Both share the rest of the
board interface, :class:`RawDrive`: the joint state in after each physics step, the frames of a
period out (:meth:`RawDrive.tick`), the torque into the physics. :func:`drives_for` builds
one leg's drives from the same protocol config the master reads, :func:`deliver` hands one
received frame to the drives of a bus and gathers their replies, counting the frames that
are malformed for a drive, as the emulator counts its decode errors; :func:`drive_filters`
is what the drives of a bus receive, :func:`inject` a board fault as the drive's own, and
:func:`commission` the set-up of a CiA 402 drive as lock-step runs do it.

Lock-step runs set up an emulated CiA 402 drive with :func:`commission`: the objects that
:func:`drivers.cia402.configure` writes (mode 10, 0x60C2, 0x1017, the PDO mapping), as
expedited SDO downloads handed to the drive's own SDO server, then NMT start. It is not
canopen's set-up over the bus (that one blocks, for tenths of a second per state change,
which a lock-step run in one thread cannot serve): ``tests/test_cia402.py`` holds canopen's
set-up against the same emulated drive and against canopen's own LocalNode.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Final, Protocol

from drivers import cia402 as c
from drivers import odrive as o
from drivers import protocol as p
from drivers.bus import CanFilter
from drivers.cia402 import Cia402Config
from drivers.drive import Frame
from drivers.odrive import OdriveConfig
from sim_joints.cia402_drive import Cia402Drive
from sim_joints.odrive_axis import OdriveAxis
from tdarc_hil.base.errors import ConfigError, DecodeError

__all__ = ["RawDrive", "commission", "deliver", "drive_filters", "drives_for", "inject"]


class RawDrive(Protocol):
    """What the emulator asks of a drive that takes raw frames."""

    def set_joint_state(self, q_rad: float, dq_rad_s: float) -> None: ...
    def receive(self, can_id: int, data: bytes, now_ns: int) -> list[Frame]: ...
    def tick(self, now_ns: int) -> list[Frame]: ...
    def applied_torque(self, dq_rad_s: float | None = None) -> float: ...


def drives_for(config: Cia402Config | OdriveConfig, tau_max_nm: Sequence[float],
               watchdog_s: float = 0.02) -> list[RawDrive]:
    """The emulated drives of one leg, in joint order, with each joint's torque limit
    ``tau_max_nm`` (joint side, N m; the drive clips motor side). ``watchdog_s`` is a CiA 402
    drive's RPDO timeout (the config's ``[boards] watchdog_s``, the role the project's own
    boards give it); an ODrive axis has its own, ``watchdog_timeout_s``."""
    if len(tau_max_nm) != len(config.node_ids):
        raise ConfigError(f"{len(tau_max_nm)} torque limits for {len(config.node_ids)} drives")
    if isinstance(config, Cia402Config):
        return [Cia402Drive(node, axis, rated_torque_mnm=round(rated / config.rated_torque_lsb_nm),
                            encoder_counts_per_rev=counts,
                            tau_max_nm=tau / axis.gear_ratio, rpdo_timeout_s=watchdog_s)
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


def drive_filters(config: Cia402Config | OdriveConfig) -> list[CanFilter]:
    """What the emulated drives of one bus receive: a CiA 402 drive NMT, SYNC, its RPDO1 and
    its SDO requests; an ODrive axis every command id of its node."""
    if isinstance(config, Cia402Config):
        return [CanFilter(c.NMT_ID), CanFilter(c.SYNC_ID),
                *(CanFilter(base + n) for n in config.node_ids
                  for base in (c.RPDO1_BASE, c.SDO_RX_BASE))]
    return [CanFilter(n << o.CMD_BITS, 0x7FF & ~((1 << o.CMD_BITS) - 1))
            for n in config.node_ids]


def commission(drive: Cia402Drive, config: Cia402Config, period_s: float, now_ns: int
               ) -> list[Frame]:
    """Set up one emulated drive as :func:`drivers.cia402.configure` does (module
    docstring): boot, the objects written through its SDO server, NMT start. Returns what the
    drive sends meanwhile that the master sees (its heartbeats and the statusword TPDO of
    the start); the SDO answers are checked here (an abort is a ConfigError)."""
    out = drive.tick(now_ns)  # boot-up
    node = drive.node_id
    value, index = c.period_record(period_s)
    writes: list[tuple[int, int, int, int]] = [
        (c.MODES_OF_OPERATION, 0, c.MODE_CST, 1),
        (c.INTERPOLATION_PERIOD, 1, value, 1), (c.INTERPOLATION_PERIOD, 2, index & 0xFF, 1),
        (c.PRODUCER_HEARTBEAT, 0, config.heartbeat_ms, 2)]
    for comm, mapping, layout in zip((0x1400, 0x1800, 0x1801), (0x1600, 0x1A00, 0x1A01),
                                     config.layouts, strict=True):
        cob = drive.value(comm, 1) & 0x7FF
        writes += [(comm, 1, cob | 1 << 31, 4), (comm, 2, layout.transmission, 1),
                   (mapping, 0, 0, 1)]
        writes += [(mapping, i, obj << 16 | bits, 4)
                   for i, (obj, bits) in enumerate(layout.objects, start=1)]
        writes += [(mapping, 0, len(layout.objects), 1), (comm, 1, cob, 4)]
    for obj, sub, raw, size in writes:
        for can_id, data in drive.receive(*c.make_sdo_download(node, obj, sub, raw, size),
                                          now_ns):
            reply = c.parse_sdo_response(can_id, data)
            if reply.command == c.SDO_ABORT:
                raise ConfigError(f"drive {node}: the set-up's write of 0x{obj:04x}.{sub} ="
                                  f" {raw} aborted: {c.describe_abort(reply.abort_code)}")
    return out + drive.receive(*c.make_nmt(c.NmtCommand.START, node), now_ns)


#: The project's board faults as each drive reports its own (scenario injections).
_EMCY_OF: Final = {p.FaultCode.OVER_CURRENT: 0x2310, p.FaultCode.OVER_TEMPERATURE: 0x4310,
                   p.FaultCode.UNDER_VOLTAGE: 0x3220, p.FaultCode.OVER_VOLTAGE: 0x3210,
                   p.FaultCode.ENCODER: 0x7305, p.FaultCode.POSITION_LIMIT: 0x8611,
                   p.FaultCode.COMMUNICATION: 0x8130, p.FaultCode.WATCHDOG_TIMEOUT: 0x8250}
_ODRIVE_OF: Final = {
    p.FaultCode.OVER_CURRENT: o.OdriveError.CURRENT_LIMIT_VIOLATION,
    p.FaultCode.OVER_TEMPERATURE: o.OdriveError.MOTOR_OVER_TEMP,
    p.FaultCode.UNDER_VOLTAGE: o.OdriveError.DC_BUS_UNDER_VOLTAGE,
    p.FaultCode.OVER_VOLTAGE: o.OdriveError.DC_BUS_OVER_VOLTAGE,
    p.FaultCode.POSITION_LIMIT: o.OdriveError.POSITION_LIMIT_VIOLATION,
    p.FaultCode.VELOCITY_LIMIT: o.OdriveError.VELOCITY_LIMIT_VIOLATION,
    p.FaultCode.WATCHDOG_TIMEOUT: o.OdriveError.WATCHDOG_TIMER_EXPIRED}


def inject(drive: RawDrive, fault: p.FaultCode) -> list[Frame]:
    """A board fault as the drive's own: a CiA 402 drive's EMCY code (device specific 0xFF00
    for one without a CiA 301 match), an ODrive axis's error bit (SYSTEM_LEVEL likewise).
    Returns the frames the drive sends (the EMCY, the statusword)."""
    if isinstance(drive, Cia402Drive):
        return drive.inject_fault(_EMCY_OF.get(fault, 0xFF00))
    if isinstance(drive, OdriveAxis):
        drive.inject_fault(_ODRIVE_OF.get(fault, o.OdriveError.SYSTEM_LEVEL))
        return []
    raise TypeError(f"not an emulated drive: {drive!r}")
