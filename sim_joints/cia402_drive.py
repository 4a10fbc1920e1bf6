"""A CiA 402 drive in cyclic synchronous torque, as a pure state machine like the joint board.

:class:`Cia402Drive` plays one drive of :mod:`drivers.cia402`: raw frames and integer-ns time
in, frames out, no I/O and no clock. Its object dictionary is ``drivers/cia402.eds`` (read by
canopen's EDS importer, the one the master's set-up uses), its values held here; the SDO
server (expedited transfers: every object of the EDS fits 4 bytes), NMT, the SYNC -> TPDO path,
RPDO -> target torque, EMCY and the heartbeat are written out below. It is driven the way
:class:`sim_joints.boards.JointBoard` is: :meth:`Cia402Drive.set_joint_state` after each
physics step, :meth:`Cia402Drive.receive` per frame, :meth:`Cia402Drive.tick` each period,
:meth:`Cia402Drive.applied_torque` into the physics.

NMT: boot-up (heartbeat 0x00 on the first tick) -> PRE-OPERATIONAL; SDO in PRE-OPERATIONAL
and OPERATIONAL, PDOs in OPERATIONAL only. The device state machine (statusword 0x6041)::

    SWITCH_ON_DISABLED ─0x06─▶ READY_TO_SWITCH_ON ─0x07─▶ SWITCHED_ON ─0x0F─▶ OPERATION_ENABLED
        ▲   ▲ ◀──────────0x00 (disable voltage) from any of these─────────┘   │ 0x02
        │   └──────0x00──── QUICK_STOP_ACTIVE (zero torque) ◀──────────────────┘
        └──0x80 (fault reset)── FAULT ◀── an injected fault, or no RPDO for rpdo_timeout_s
                                         while enabled (EMCY 0x8250 RPDO timeout)

The motor applies the target torque 0x6071 (per mille of 0x6076) in OPERATION_ENABLED with
mode 10 (0x6061), clipped at ``tau_max_nm`` (motor side); zero in every other state.
"""

from __future__ import annotations

import math
import struct
from typing import Any, Final

from drivers import cia402 as c
from drivers.drive import Frame, GearedAxis
from tdarc_hil.base.errors import ConfigError, DecodeError
from tdarc_hil.base.extras import require

__all__ = ["Cia402Drive"]

S: Final = c.DriveState
W: Final = c.Controlword

#: The transitions of the device state machine: (state, controlword mask, value) -> state,
#: tried in order (CiA 402-2 figure 8's transitions 2-12 and 16; 15, fault reset, is
#: bit 7).
TRANSITIONS: Final[tuple[tuple[c.DriveState, int, int, c.DriveState], ...]] = (
    (S.SWITCH_ON_DISABLED, 0x87, 0x06, S.READY_TO_SWITCH_ON),  # 2 shutdown
    (S.READY_TO_SWITCH_ON, 0x82, 0x00, S.SWITCH_ON_DISABLED),  # 7 disable voltage
    (S.READY_TO_SWITCH_ON, 0x86, 0x02, S.SWITCH_ON_DISABLED),  # 7 quick stop
    (S.READY_TO_SWITCH_ON, 0x8F, 0x07, S.SWITCHED_ON),  # 3 switch on
    (S.SWITCHED_ON, 0x82, 0x00, S.SWITCH_ON_DISABLED),  # 10 disable voltage
    (S.SWITCHED_ON, 0x86, 0x02, S.SWITCH_ON_DISABLED),  # 10 quick stop
    (S.SWITCHED_ON, 0x87, 0x06, S.READY_TO_SWITCH_ON),  # 6 shutdown
    (S.SWITCHED_ON, 0x8F, 0x0F, S.OPERATION_ENABLED),  # 4 enable operation
    (S.OPERATION_ENABLED, 0x82, 0x00, S.SWITCH_ON_DISABLED),  # 9 disable voltage
    (S.OPERATION_ENABLED, 0x86, 0x02, S.QUICK_STOP_ACTIVE),  # 11 quick stop
    (S.OPERATION_ENABLED, 0x87, 0x06, S.READY_TO_SWITCH_ON),  # 8 shutdown
    (S.OPERATION_ENABLED, 0x8F, 0x07, S.SWITCHED_ON),  # 5 disable operation
    (S.QUICK_STOP_ACTIVE, 0x82, 0x00, S.SWITCH_ON_DISABLED),  # 12 disable voltage
    (S.QUICK_STOP_ACTIVE, 0x8F, 0x0F, S.OPERATION_ENABLED),  # 16 (quick stop option 5..8)
)

_UPLOAD_CS: Final = {1: 0x4F, 2: 0x4B, 3: 0x47, 4: 0x43}
_DOWNLOAD_SIZE: Final = {0x2F: 1, 0x2B: 2, 0x27: 3, 0x23: 4}
_SDO: Final = struct.Struct("<BHB4s")
_NMT_STATES: Final = {c.NmtCommand.START: c.NmtState.OPERATIONAL,
                      c.NmtCommand.STOP: c.NmtState.STOPPED,
                      c.NmtCommand.PRE_OPERATIONAL: c.NmtState.PRE_OPERATIONAL}
_TWO_PI: Final = 2.0 * math.pi


class Cia402Drive:
    """One emulated CiA 402 drive with node id ``node_id`` on one joint through ``axis``.

    ``rated_torque_mnm`` is its 0x6076 (mN m), ``encoder_counts_per_rev`` the increments per
    motor turn of 0x6064, the velocity actual 0x606C is in rpm.
    """

    def __init__(self, node_id: int, axis: GearedAxis, *, rated_torque_mnm: int,
                 encoder_counts_per_rev: int, tau_max_nm: float,
                 rpdo_timeout_s: float = 0.02) -> None:
        canopen = require("canopen", "the emulated CiA 402 drive")
        if not c.NODE_ID_MIN <= node_id <= c.NODE_ID_MAX:
            raise ConfigError(f"node_id = {node_id!r} out of range"
                              f" [{c.NODE_ID_MIN}, {c.NODE_ID_MAX}]")
        if rated_torque_mnm < 1 or encoder_counts_per_rev < 1 or not tau_max_nm > 0.0:
            raise ConfigError(f"rated_torque_mnm = {rated_torque_mnm!r}, encoder_counts_per_rev"
                              f" = {encoder_counts_per_rev!r} must be >= 1, tau_max_nm ="
                              f" {tau_max_nm!r} > 0")
        self.node_id = node_id
        self.axis = axis
        self.tau_max_nm = float(tau_max_nm)
        self.counts_per_rev = encoder_counts_per_rev
        self.rpdo_timeout_ns = round(rpdo_timeout_s * 1e9)
        self.od: Any = canopen.import_od(str(c.EDS_PATH), node_id)
        self.values: dict[tuple[int, int], int] = {}
        for index in self.od:
            entry = self.od[index]
            for var in ([entry] if not hasattr(entry, "subindices") else
                        [entry[s] for s in entry.subindices]):
                self.values[(index, var.subindex)] = int(var.default or 0)
        self.values[(c.RATED_TORQUE, 0)] = rated_torque_mnm
        self.nmt = c.NmtState.BOOT_UP
        self.state = S.SWITCH_ON_DISABLED
        self.emcy_code = 0
        self.q_rad = 0.0
        self.dq_rad_s = 0.0
        self._booted = False
        self._hb_next_ns = 0
        self._rpdo_ns = 0
        self._sent_statusword: int | None = None

    # -- object dictionary -------------------------------------------------------------

    def _var(self, index: int, sub: int) -> Any:
        """The OD variable, or the SDO abort code why there is none."""
        if index not in self.od:
            return 0x06020000
        entry = self.od[index]
        if not hasattr(entry, "subindices"):
            return entry if sub == 0 else 0x06090011
        return entry[sub] if sub in entry.subindices else 0x06090011

    def value(self, index: int, sub: int = 0) -> int:
        """The value the drive holds at ``index.sub``."""
        if index == c.STATUSWORD:
            return self.statusword()
        if index == c.MODES_DISPLAY:
            return self.values[(c.MODES_OF_OPERATION, 0)]
        return self.values[(index, sub)]

    def statusword(self) -> int:
        """Statusword 0x6041: the state's bits, voltage enabled (bit 4) where powered,
        remote (bit 9)."""
        word = c.STATUSWORD_OF[self.state] | 0x0200
        if self.state in (S.READY_TO_SWITCH_ON, S.SWITCHED_ON, S.OPERATION_ENABLED,
                          S.QUICK_STOP_ACTIVE):
            word |= 0x0010
        return word

    # -- inputs ------------------------------------------------------------------------

    def set_joint_state(self, q_rad: float, dq_rad_s: float) -> None:
        self.q_rad = float(q_rad)
        self.dq_rad_s = float(dq_rad_s)

    def receive(self, can_id: int, data: bytes, now_ns: int) -> list[Frame]:  # noqa: PLR0911
        """Handle one frame; frames for other nodes are ignored. A malformed frame addressed
        to this drive raises DecodeError."""
        node = self.node_id
        if can_id == c.NMT_ID:
            return self._nmt(data)
        if self.nmt is c.NmtState.BOOT_UP:
            return []
        if can_id == c.SDO_RX_BASE + node:
            return self._sdo(data, now_ns)
        if self.nmt is not c.NmtState.OPERATIONAL:
            return []
        if can_id == self.values[(0x1005, 0)] & 0x7FF:
            return self._sync()
        if can_id == self.values[(0x1400, 1)] & 0x7FF and not self.values[(0x1400, 1)] >> 31:
            self._rpdo(can_id, data, now_ns)
            return self._status_change()
        return []

    def _nmt(self, data: bytes) -> list[Frame]:
        if len(data) != 2:
            raise DecodeError(f"NMT frame has {len(data)} data bytes, expected 2")
        command, target = data
        if target not in (0, self.node_id):
            return []
        if command in (c.NmtCommand.RESET_NODE, c.NmtCommand.RESET_COMMUNICATION):
            self.nmt, self._booted = c.NmtState.BOOT_UP, False
            self.state = S.SWITCH_ON_DISABLED
            return []
        new = _NMT_STATES.get(c.NmtCommand(command)) if command in set(c.NmtCommand) else None
        if new is None:
            raise DecodeError(f"NMT frame: unknown command 0x{command:02x}")
        before, self.nmt = self.nmt, new
        if new is c.NmtState.OPERATIONAL and before is not new:
            self._sent_statusword = None
            return self._status_change()  # an event-driven TPDO goes out on start
        return []

    def _abort(self, index: int, sub: int, code: int) -> list[Frame]:
        return [(c.SDO_TX_BASE + self.node_id,
                 _SDO.pack(c.SDO_ABORT, index, sub, code.to_bytes(4, "little")))]

    def _sdo(self, data: bytes, now_ns: int) -> list[Frame]:  # noqa: PLR0911 - abort after abort
        if len(data) != 8:
            raise DecodeError(f"SDO request to drive {self.node_id} has {len(data)} data bytes,"
                              " expected 8")
        cs, index, sub, payload = _SDO.unpack(data)
        var = self._var(index, sub)
        if isinstance(var, int):
            return self._abort(index, sub, var)
        size = len(var) // 8
        if cs == c.SDO_UPLOAD_REQUEST:
            raw = self.value(index, sub) & ((1 << (8 * size)) - 1)
            return [(c.SDO_TX_BASE + self.node_id,
                     _SDO.pack(_UPLOAD_CS[size], index, sub,
                               raw.to_bytes(size, "little").ljust(4, b"\0")))]
        given = _DOWNLOAD_SIZE.get(cs)
        if given is None:
            if cs & 0xE0 == 0x20 and cs & 0x02 == 0:  # segmented download: not served
                return self._abort(index, sub, 0x06010000)
            return self._abort(index, sub, 0x05040001)
        if not var.writable:
            return self._abort(index, sub, 0x06010002)
        if given != size:
            return self._abort(index, sub, 0x06070010)
        value = var.decode_raw(payload[:size])
        if index == c.CONTROLWORD:
            self.values[(index, 0)] = value
            self._controlword(value, now_ns)
            out = [(c.SDO_TX_BASE + self.node_id, _SDO.pack(c.SDO_DOWNLOAD_OK, index, sub,
                                                           bytes(4)))]
            return out + self._status_change()
        if index == c.MODES_OF_OPERATION and value != c.MODE_CST:
            return self._abort(index, sub, 0x06090030)
        self.values[(index, sub)] = int(value)
        return [(c.SDO_TX_BASE + self.node_id, _SDO.pack(c.SDO_DOWNLOAD_OK, index, sub,
                                                        bytes(4)))]

    def _controlword(self, word: int, now_ns: int) -> None:
        if self.state is S.FAULT:
            if word & 0x80:
                self.state = S.SWITCH_ON_DISABLED
                self.emcy_code = 0
            return
        for state, mask, value, new in TRANSITIONS:
            if self.state is state and word & mask == value:
                if new is S.OPERATION_ENABLED:
                    self._rpdo_ns = now_ns
                self.state = new
                return

    def _rpdo(self, can_id: int, data: bytes, now_ns: int) -> None:
        entries = self._mapping(0x1600)
        size = sum(bits for _, _, bits in entries) // 8
        if len(data) != size:
            raise DecodeError(f"RPDO1 frame 0x{can_id:03x} to drive {self.node_id} has"
                              f" {len(data)} data bytes, expected {size}")
        offset = 0
        for index, sub, bits in entries:
            var = self._var(index, sub)
            value = var.decode_raw(data[offset:offset + bits // 8])
            offset += bits // 8
            if index == c.CONTROLWORD:
                self.values[(index, 0)] = value
                self._controlword(value, now_ns)
            else:
                self.values[(index, sub)] = value
        self._rpdo_ns = now_ns

    def _mapping(self, base: int) -> list[tuple[int, int, int]]:
        count = self.values[(base, 0)]
        out = []
        for i in range(1, count + 1):
            entry = self.values[(base, i)]
            out.append((entry >> 16, (entry >> 8) & 0xFF, entry & 0xFF))
        return out

    def _tpdo(self, number: int) -> Frame | None:
        cob = self.values[(0x1800 + number, 1)]
        if cob >> 31:
            return None
        data = b"".join(
            self._var(index, sub).encode_raw(self._pdo_value(index, sub))
            for index, sub, _bits in self._mapping(0x1A00 + number))
        return cob & 0x7FF, data

    def _pdo_value(self, index: int, sub: int) -> int:
        if index == c.POSITION_ACTUAL:
            counts = round(self.axis.motor_turns(self.q_rad) * self.counts_per_rev)
            return max(-(1 << 31), min((1 << 31) - 1, counts))
        if index == c.VELOCITY_ACTUAL:
            return round(self.axis.motor_turns(self.dq_rad_s) * 60.0)
        if index == c.TORQUE_ACTUAL:
            return round(self.motor_torque() / self.values[(c.RATED_TORQUE, 0)] * 1e6)
        return self.value(index, sub)

    def _sync(self) -> list[Frame]:
        out = []
        for number in (0, 1):
            if 1 <= self.values[(0x1800 + number, 2)] <= 240:
                frame = self._tpdo(number)
                if frame is not None:
                    out.append(frame)
        return out

    def _status_change(self) -> list[Frame]:
        """The event-driven TPDOs (transmission type 254/255) whose statusword changed."""
        word = self.statusword()
        if self.nmt is not c.NmtState.OPERATIONAL or word == self._sent_statusword:
            return []
        self._sent_statusword = word
        out = []
        for number in (0, 1):
            if self.values[(0x1800 + number, 2)] >= 254:
                frame = self._tpdo(number)
                if frame is not None:
                    out.append(frame)
        return out

    def tick(self, now_ns: int) -> list[Frame]:
        """Advance the timers to ``now_ns``: boot-up, heartbeat, the RPDO timeout."""
        out: list[Frame] = []
        if not self._booted:
            self._booted = True
            out.append((c.HEARTBEAT_BASE + self.node_id, bytes((c.NmtState.BOOT_UP,))))
            self.nmt = c.NmtState.PRE_OPERATIONAL
            self._hb_next_ns = now_ns
        period_ms = self.values[(c.PRODUCER_HEARTBEAT, 0)]
        if period_ms and now_ns >= self._hb_next_ns:
            out.append((c.HEARTBEAT_BASE + self.node_id, bytes((self.nmt,))))
            self._hb_next_ns = now_ns + period_ms * 1_000_000
        if self.state is S.OPERATION_ENABLED and now_ns - self._rpdo_ns > self.rpdo_timeout_ns:
            out += self.inject_fault(0x8250)
        return out

    def inject_fault(self, code: int) -> list[Frame]:
        """Enter FAULT with EMCY ``code`` (zero torque); the EMCY and the statusword TPDO."""
        if self.state is S.FAULT:
            return []
        self.state = S.FAULT
        self.emcy_code = code
        return [c.make_emcy(self.node_id, code), *self._status_change()]

    # -- outputs -----------------------------------------------------------------------

    def motor_torque(self) -> float:
        """The torque the motor applies now, motor side N m."""
        if self.state is not S.OPERATION_ENABLED or \
                self.values[(c.MODES_OF_OPERATION, 0)] != c.MODE_CST:
            return 0.0
        tau = self.values[(c.TARGET_TORQUE, 0)] * self.values[(c.RATED_TORQUE, 0)] * 1e-6
        return max(-self.tau_max_nm, min(self.tau_max_nm, tau))

    def applied_torque(self, dq_rad_s: float | None = None) -> float:
        """The torque on the joint now, joint side N m."""
        return self.axis.joint_nm(self.motor_torque())
