"""Fault injection on the board side: what the emulator does to the frames it sends.

:class:`Injector` holds the fault entries of a scenario (``[[faults]]``, parsed by
:mod:`tdarc_hil.model.scenario` into :class:`~tdarc_hil.model.scenario.Injection`) and those a
test adds through :meth:`Injector.add` (:func:`make_injection` builds one). It is pure apart
from its seeded random generator: the emulator tells it the scenario time (:meth:`update`) and
passes every outgoing frame through it. What each kind does, while its entry is active:

==================  ===================================================================
kind                effect (on the boards its ``target`` names)
==================  ===================================================================
``drop_state``      each STATE frame is dropped with probability ``fraction``
``delay_reply``     each STATE frame is sent ``delay_s`` later (lock-step: rounded up to
                    whole periods of simulated time)
``corrupt``         each STATE frame, with probability ``fraction``, is truncated to 0..7
                    bytes or gets reserved status bits set: it fails to decode
                    (:class:`~tdarc_hil.base.errors.DecodeError`) either way
``duplicate``       each STATE frame is, with probability ``fraction``, sent twice
``reorder``         each STATE frame is, with probability ``fraction``, swapped with its
                    neighbour among the replies to the same SYNC on the same bus
``silence_board``   the board sends nothing at all (STATE, HEARTBEAT, EMCY) but keeps
                    running: it still receives, applies torque and runs its watchdog
``stop_answering``  the same for every targeted board (default all): the emulator goes
                    quiet altogether
``fault_frame``     once, at ``t_start_s``: the board enters FAULT (zero torque) and sends
                    its EMCY frame with the entry's ``code`` (a :class:`FaultCode` value,
                    otherwise ``INTERNAL``; the code is also in the EMCY detail byte)
==================  ===================================================================

Only STATE frames are dropped, delayed, corrupted, duplicated or reordered; HEARTBEAT and
EMCY frames are touched only by silence and stop. Every injected event is counted in
:attr:`Injector.injected`, a :class:`collections.Counter` keyed by
``(InjectionKind, joint name)``: one per dropped, delayed, corrupted or reordered frame, per extra
copy, per frame withheld by a silence or a stop (whatever its type), per fault frame.
"""

from __future__ import annotations

import dataclasses
import math
import threading
from collections import Counter
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import Final

import numpy as np

from drivers import protocol as p
from tdarc_hil.base.errors import ConfigError
from tdarc_hil.model.config import JointTable
from tdarc_hil.model.scenario import Injection, InjectionKind, parse_injection

__all__ = ["FaultTrigger", "Injector", "Outgoing", "make_injection"]

#: The time horizon an injected fault is checked against (its start must lie before it).
_INJECT_HORIZON_S: Final = 1e12
_FAULT_CODES: Final = {int(c): c for c in p.FaultCode}
# STATE frame byte 7, bits 5-7: reserved, must be zero (the protocol rejects a frame with one)
_STATUS_RESERVED_SHIFT: Final = 5

#: An outgoing frame after injection: (delay in s, the frame).
Outgoing = tuple[float, p.Frame]


@dataclass(frozen=True, slots=True)
class FaultTrigger:
    """A ``fault_frame`` entry that fell due: board ``joint`` enters FAULT with ``fault``."""

    joint: int
    fault: p.FaultCode
    detail: int


def make_injection(
    kind: InjectionKind | str,
    target: str = "all",
    *,
    t_start_s: float = 0.0,
    t_end_s: float = math.inf,
    fraction: float | None = None,
    delay_s: float | None = None,
    code: int | None = None,
    joints: JointTable | None = None,
) -> Injection:
    """Build and check an :class:`~tdarc_hil.model.scenario.Injection` (the API tests use).

    ``target`` is resolved against ``joints`` (the robot's joint table; None: the shipped
    robot's). The arguments go through the scenario file's own ``[[faults]]`` reader
    (:func:`tdarc_hil.model.scenario.parse_injection`): the same rules (``target`` ``"all"``, a
    leg or a joint; ``fraction`` in (0, 1], ``delay_s`` in (0, 10], ``code`` in [1, 255]) and
    the same message format, e.g. ``inject: fault.fraction = 1.5: out of range (0, 1]``.

    Raises
    ------
    ConfigError
        An unknown kind or target, a missing or misplaced parameter, a value out of range.
    """
    row: dict[str, object] = {"kind": kind.value if isinstance(kind, InjectionKind) else kind,
                              "target": target, "t_start_s": t_start_s}
    if t_end_s != math.inf:
        row["t_end_s"] = t_end_s
    for key, value in (("fraction", fraction), ("delay_s", delay_s), ("code", code)):
        if value is not None:
            row[key] = value
    inj = parse_injection(row, source="inject", where="fault", duration_s=_INJECT_HORIZON_S,
                          joints=joints)
    if t_end_s == math.inf:
        inj = dataclasses.replace(inj, t_end_s=math.inf)
    return inj


@dataclass(slots=True)
class _Entry:
    inj: Injection
    fired: bool = False  # for fault_frame entries, which act once


class Injector:
    """Applies fault entries to outgoing frames, and counts every event it injects.

    Parameters
    ----------
    injections:
        The scenario's entries (more can be added with :meth:`add`).
    seed:
        Seed of the generator behind the ``fraction`` draws and the corruption patterns.
    joint_names:
        Names of the joints whose indices the entries hold (the counter's keys).

    :meth:`add` and :meth:`clear` may be called from another thread; the rest belongs to the
    thread that sends the frames.
    """

    def __init__(
        self,
        injections: Iterable[Injection] = (),
        *,
        seed: int | np.random.SeedSequence = 0,
        joint_names: Sequence[str],
    ) -> None:
        self._names = tuple(joint_names)
        self._rng = np.random.default_rng(seed)
        self._lock = threading.Lock()
        self._entries: list[_Entry] = []
        self._changed = True
        #: Events injected so far, keyed by (kind, joint name).
        self.injected: Counter[tuple[InjectionKind, str]] = Counter()
        # the active set, rebuilt by update()
        self._quiet: dict[int, InjectionKind] = {}
        self._fractions: tuple[tuple[InjectionKind, dict[int, float]], ...] = ()
        self._delay: dict[int, float] = {}
        #: Whether a fault now active drops, delays or alters STATE replies (else
        #: :meth:`state_frames` passes them through); an attribute, read every period.
        self.touches_state = False
        self._t_s = -math.inf
        for inj in injections:
            self.add(inj)

    # -- entries --------------------------------------------------------------------------

    def add(self, inj: Injection) -> None:
        """Add an entry; it acts from the next :meth:`update` on."""
        for j in inj.joints:
            if not 0 <= j < len(self._names):
                raise ConfigError(f"injection {inj.kind.value}: joint index {j} out of range")
        with self._lock:
            self._entries.append(_Entry(inj))
            self._changed = True

    def clear(self) -> None:
        """Remove every entry (the counts are kept)."""
        with self._lock:
            self._entries.clear()
            self._changed = True

    @property
    def injections(self) -> tuple[Injection, ...]:
        """The entries, scenario's and added ones."""
        with self._lock:
            return tuple(e.inj for e in self._entries)

    def total(self, kind: InjectionKind | None = None, joint: str | None = None) -> int:
        """Events injected, optionally of one kind and/or of one joint."""
        return sum(
            n
            for (k, j), n in list(self.injected.items())
            if (kind is None or k is kind) and (joint is None or j == joint)
        )

    # -- time -----------------------------------------------------------------------------

    def update(self, t_s: float) -> list[FaultTrigger]:
        """Bring the active set to scenario time ``t_s``; return the fault frames now due."""
        if not self._entries and not self._changed:
            return []
        triggers: list[FaultTrigger] = []
        quiet: dict[int, InjectionKind] = {}
        fractions: dict[InjectionKind, dict[int, float]] = {}
        delay: dict[int, float] = {}
        with self._lock:
            self._changed = False
            for entry in self._entries:
                inj = entry.inj
                if inj.kind is InjectionKind.FAULT_FRAME:
                    triggers += self._due(entry, t_s)
                    continue
                if not inj.active(t_s):
                    continue
                if inj.kind in (InjectionKind.SILENCE_BOARD, InjectionKind.STOP_ANSWERING):
                    for j in inj.joints:
                        # a stop outranks a silence when both hold
                        if quiet.get(j) is not InjectionKind.STOP_ANSWERING:
                            quiet[j] = inj.kind
                elif inj.kind is InjectionKind.DELAY_REPLY:
                    for j in inj.joints:
                        delay[j] = max(delay.get(j, 0.0), inj.delay_s or 0.0)
                else:
                    table = fractions.setdefault(inj.kind, {})
                    for j in inj.joints:
                        table[j] = max(table.get(j, 0.0), inj.fraction or 0.0)
        for trig in triggers:
            self.injected[InjectionKind.FAULT_FRAME, self._names[trig.joint]] += 1
        self._t_s = t_s
        self._quiet = quiet
        order = (InjectionKind.DROP_STATE, InjectionKind.CORRUPT, InjectionKind.DUPLICATE,
                 InjectionKind.REORDER)
        self._fractions = tuple((k, fractions[k]) for k in order if k in fractions)
        self._delay = delay
        self.touches_state = bool(quiet or fractions or delay)
        return triggers

    @staticmethod
    def _due(entry: _Entry, t_s: float) -> list[FaultTrigger]:
        inj = entry.inj
        if entry.fired or t_s < inj.t_start_s:
            return []
        entry.fired = True
        if t_s >= inj.t_end_s:  # the window passed while nobody was looking
            return []
        code = inj.code or 0
        fault_code = _FAULT_CODES.get(code, p.FaultCode.INTERNAL)
        return [FaultTrigger(j, fault_code, code) for j in inj.joints]

    # -- frames ---------------------------------------------------------------------------

    def quiet(self, joint: int) -> bool:
        """Whether board ``joint`` is silenced or stopped now."""
        return joint in self._quiet

    def other_frame(self, joint: int) -> bool:
        """Whether a HEARTBEAT or EMCY frame of board ``joint`` may go out (else counted)."""
        kind = self._quiet.get(joint)
        if kind is None:
            return True
        self.injected[kind, self._names[joint]] += 1
        return False

    def state_frames(self, batch: Sequence[tuple[int, p.Frame]]) -> list[Outgoing]:
        """Apply the active faults to the STATE replies of one bus to one SYNC.

        ``batch`` holds ``(joint index, frame)`` in sending order; the result holds
        ``(delay_s, frame)`` in the order to send them.
        """
        if not self.touches_state:
            return [(0.0, frame) for _, frame in batch]
        names = self._names
        count = self.injected
        rows: list[tuple[int, p.Frame]] = []
        for joint, frame in batch:
            kind = self._quiet.get(joint)
            if kind is not None:
                count[kind, names[joint]] += 1
            else:
                rows.append((joint, frame))
        for kind, table in self._fractions:
            rows = self._apply(kind, table, rows)
        delay = self._delay
        out: list[Outgoing] = []
        for joint, frame in rows:
            d = delay.get(joint, 0.0)
            if d:
                count[InjectionKind.DELAY_REPLY, names[joint]] += 1
            out.append((d, frame))
        return out

    def _hit(self, table: dict[int, float], joint: int) -> bool:
        return joint in table and self._rng.random() < table[joint]

    def _apply(
        self, kind: InjectionKind, table: dict[int, float], rows: list[tuple[int, p.Frame]]
    ) -> list[tuple[int, p.Frame]]:
        """One fraction kind over the frames of a batch, in order."""
        count = self.injected
        names = self._names
        out: list[tuple[int, p.Frame]] = []
        if kind is InjectionKind.REORDER:
            return self._reorder(table, rows)
        for joint, frame in rows:
            if not self._hit(table, joint):
                out.append((joint, frame))
                continue
            count[kind, names[joint]] += 1
            if kind is InjectionKind.CORRUPT:
                out.append((joint, self._corrupt(frame)))
            elif kind is InjectionKind.DUPLICATE:
                out += [(joint, frame), (joint, frame)]
            # DROP_STATE: nothing goes out
        return out

    def _reorder(
        self, table: dict[int, float], rows: list[tuple[int, p.Frame]]
    ) -> list[tuple[int, p.Frame]]:
        """Swap a hit frame with the next one (the last one with the previous)."""
        out = list(rows)
        i = 0
        while i < len(out) and len(out) > 1:
            joint = out[i][0]
            if self._hit(table, joint):
                k = i + 1 if i + 1 < len(out) else i - 1
                self.injected[InjectionKind.REORDER, self._names[joint]] += 1
                out[i], out[k] = out[k], out[i]
                i += 2  # the swapped pair is settled
            else:
                i += 1
        return out

    def _corrupt(self, frame: p.Frame) -> p.Frame:
        can_id, data = frame
        if self._rng.random() < 0.5:
            return can_id, data[: int(self._rng.integers(0, len(data)))]
        bits = int(self._rng.integers(1, 8)) << _STATUS_RESERVED_SHIFT
        return can_id, data[:7] + bytes([data[7] ^ bits])
