"""The project's own board protocol (:mod:`drivers.protocol`) behind the drive seam.

:class:`TdarcLink` is a :class:`drivers.drive.DriveLink` over the codec functions of
:mod:`drivers.protocol`, unchanged: one SYNC per cycle, one STATE per board echoing its
counter (already joint side: the boards sit on the joints), one TORQUE frame per leg.

Arm: COMMAND ARM to every board of the bus, ARMED once every STATE shows ENABLED. Disarm:
COMMAND DISARM (the boards hold zero torque), DISARMED once no STATE shows ENABLED. A STATE
with FAULT or WATCHDOG, an EMCY, or a HEARTBEAT in FAULT / WATCHDOG_TIMEOUT is a fault
naming the board and the fault code; the link then sends DISARM. Clear: CLEAR_FAULT, then
DISARMED once no board reports a latched fault.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Final

from drivers import protocol as p
from drivers.drive import DriveFault, DriveLink, Frame, JointSample, LinkState
from tdarc_hil.base.errors import ConfigError

__all__ = ["TdarcLink"]

_ENABLED: Final = int(p.StatusBits.ENABLED)
_LATCHED: Final = int(p.StatusBits.FAULT | p.StatusBits.WATCHDOG)
_LATCHED_STATES: Final = (p.BoardState.FAULT, p.BoardState.WATCHDOG_TIMEOUT)


class TdarcLink(DriveLink):
    """The three joint boards of one leg on its bus (``node_ids`` in joint order) whose
    TORQUE frame is slot ``leg_slot``."""

    protocol = "tdarc"
    synchronous = True

    def __init__(self, node_ids: Sequence[int], *, leg_slot: int = 0, leg: str = "leg",
                 arm_timeout_s: float = 0.1) -> None:
        super().__init__()
        if len(node_ids) != p.JOINTS_PER_LEG:
            raise ConfigError(f"{leg}: {len(node_ids)} node ids, the protocol's TORQUE frame"
                              f" carries {p.JOINTS_PER_LEG} joints")
        for node in node_ids:
            if not p.NODE_ID_MIN <= node <= p.NODE_ID_MAX:
                raise ConfigError(f"{leg}: node id {node} out of range"
                                  f" [{p.NODE_ID_MIN}, {p.NODE_ID_MAX}]")
        self.node_ids = tuple(node_ids)
        self.leg_slot = leg_slot
        self.leg = leg
        self.arm_timeout_ns = round(arm_timeout_s * 1e9)
        self._joint_of = {node: j for j, node in enumerate(self.node_ids)}
        self._ids = frozenset(self.receive_ids())
        self._state_joint = {p.STATE_BASE + node: j for j, node in enumerate(self.node_ids)}
        n = len(self.node_ids)
        self._samples: list[JointSample | None] = [None] * n
        self._status: list[int | None] = [None] * n
        self._counter = 0
        self._deadline_ns = 0
        self._outbox: list[Frame] = []

    @property
    def joints(self) -> int:
        return len(self.node_ids)

    def receive_ids(self) -> tuple[int, ...]:
        return tuple(base + node for node in self.node_ids
                     for base in (p.EMCY_BASE, p.STATE_BASE, p.HEARTBEAT_BASE))

    def _name(self, j: int) -> str:
        return f"{self.leg} joint {j} (board {self.node_ids[j]})"

    def _start(self, state: LinkState, command: p.Command, now_ns: int) -> list[Frame]:
        self.state = state
        self._deadline_ns = now_ns + self.arm_timeout_ns
        return [p.make_command_frame(command, 0)]

    def arm(self, now_ns: int) -> list[Frame]:
        if self.state is not LinkState.DISARMED:
            return []
        return self._start(LinkState.ARMING, p.Command.ARM, now_ns)

    def disarm(self, now_ns: int) -> list[Frame]:
        if self.state is LinkState.FAULT:
            return [p.make_command_frame(p.Command.DISARM, 0)]
        return self._start(LinkState.DISARMING, p.Command.DISARM, now_ns)

    def clear(self, now_ns: int) -> list[Frame]:
        if self.state is not LinkState.FAULT:
            return []
        return self._start(LinkState.CLEARING, p.Command.CLEAR_FAULT, now_ns)

    def poll(self, now_ns: int) -> list[Frame]:
        out, self._outbox = self._outbox, []
        state = self.state
        if state is LinkState.ARMING:
            waiting = [j for j, s in enumerate(self._status) if s is None or not s & _ENABLED]
            done = LinkState.ARMED
        elif state is LinkState.DISARMING:
            waiting = [j for j, s in enumerate(self._status) if s is None or s & _ENABLED]
            done = LinkState.DISARMED
        elif state is LinkState.CLEARING:
            waiting = [j for j, s in enumerate(self._status) if s is None or s & _LATCHED]
            done = LinkState.DISARMED
        else:
            return out
        if not waiting:
            self.state = done
        elif now_ns > self._deadline_ns:
            names = ", ".join(self._name(j) for j in waiting)
            self._fail(None, 0, f"{self.leg}: {state.name.lower()} timed out after"
                                f" {self.arm_timeout_ns / 1e9:g} s waiting for {names}")
        return out

    def _fail(self, j: int | None, code: int, message: str) -> None:
        self._fault(DriveFault(j, None if j is None else self.node_ids[j], code, message))
        self._outbox.append(p.make_command_frame(p.Command.DISARM, 0))

    def begin_cycle(self, counter: int, now_ns: int) -> list[Frame]:
        self._counter = counter
        return [p.make_sync_frame(counter)]

    def receive(self, can_id: int, data: bytes, stamp_ns: int) -> None:
        j = self._state_joint.get(can_id)
        if j is not None:  # the cycle's frame: the fields alone, the same checks
            _, q, dq, counter, status = p.parse_state_fields(can_id, data)
            self._samples[j] = JointSample(j, q, dq, stamp_ns, counter)
            self._status[j] = status
            if status & _LATCHED and self.state not in (LinkState.FAULT, LinkState.CLEARING):
                self._fail(j, 0, f"{self._name(j)}: status {p.StatusBits(status)!r}")
            return
        if can_id not in self._ids:
            return
        frame = p.decode(can_id, data)
        j = self._joint_of[getattr(frame, "node_id", -1)]
        quiet = self.state in (LinkState.FAULT, LinkState.CLEARING)
        if isinstance(frame, p.EmcyFrame):
            if not quiet:
                self._fail(j, int(frame.fault), f"{self._name(j)}: EMCY {frame.fault.name}"
                                                f" ({frame.state.name}, detail {frame.detail})")
        elif isinstance(frame, p.HeartbeatFrame) and frame.state in _LATCHED_STATES \
                and not quiet:
            self._fail(j, int(frame.fault), f"{self._name(j)}: heartbeat {frame.state.name}"
                                            f" ({frame.fault.name})")

    def complete(self, counter: int) -> bool:
        return all(s is not None and s.counter == counter for s in self._samples)

    def samples(self) -> list[JointSample | None]:
        return list(self._samples)

    def command(self, counter: int, tau_nm: Sequence[float], now_ns: int) -> list[Frame]:
        armed = self.state is LinkState.ARMED
        return [p.make_torque_frame(self.leg_slot, tau_nm if armed else (0.0, 0.0, 0.0),
                                    counter, enable=armed)]
