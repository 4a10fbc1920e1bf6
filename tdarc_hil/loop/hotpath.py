"""The daemon's per-cycle common case, as plain functions over its per-leg buffers.

Three steps of every cycle of :class:`~tdarc_hil.loop.daemon.Daemon` that run whatever the
cycle does, each for the case that happens every cycle, in a form a compiler can keep in
native integers and doubles:

- :func:`take_states`: the drain's STATE frames, parsed and checked into the leg's flat
  lists (position, velocity, receipt stamp, status bits, fresh), as long as each frame is the
  common case (a joint already heard, healthy, enabled while RUNNING, answering this SYNC for
  the first time, with a plausible position, velocity and move since its last sample); it
  stops at the first frame that is not and says where, and the daemon takes that one frame
  through its general path (decode errors, late and duplicate frames, first contact, a board's
  fault bits, any other frame) before it calls again from the next one. The frames are taken
  in their order either way, so what the daemon does with a run of frames is what its general
  path does frame by frame.
- :func:`command_legs`: RUNNING's per-leg checks and control kernel calls (a leg with a
  missing reply holds its command, the feedback must be finite, the sample interval must be
  positive, the kernel's command must be finite), every leg in order; at the first check
  that fails it stops and says which leg and which check, and the daemon latches the fault
  with its message, as it would have in the middle of that loop.
- :func:`torque_payload`: the TORQUE frame's bytes for three finite setpoints within the
  wire's range; anything else goes to :func:`drivers.protocol.make_torque_frame`, which
  raises its error naming the slot.

None of them decides anything the daemon's own code does not: each is the daemon's common
case written once, and hands every other case back (``tests/test_hotpath.py`` holds each to
:mod:`drivers.protocol` and to the daemon's behaviour, and reaches every branch).

Compiled build. Like the control kernel, this source is compiled by mypyc
(``scripts/build_compiled.py``; :data:`tdarc_hil.base.compiled.MODULES`) and its build is used
only when built from exactly this file (:func:`tdarc_hil.base.compiled.load`;
``TDARC_KERNEL=interpreted`` keeps the source); :data:`IMPLEMENTATION` says which. Both do the
same integer and double operations in the same order, and ``tests/test_hotpath.py`` holds the
two bit for bit equal.
"""

from __future__ import annotations

import struct
from collections.abc import Sequence
from typing import Any, Final

from drivers import protocol as _protocol
from tdarc_hil.base import compiled

__all__ = ["IMPLEMENTATION", "WHY", "command_legs", "first_stale", "newest_reply", "sample_block",
           "sync_payload", "take_states", "torque_payload"]

# The wire's constants (drivers.protocol's, written out: a compiled build keeps them native;
# tests/test_hotpath.py holds them to the protocol module's)
#: STATE frame ids: STATE_BASE + node id, node ids 1..127.
STATE_BASE: Final = 0x180
STATE_FIRST: Final = 0x181
STATE_LAST: Final = 0x1FF
#: STATE byte 7: reserved bits (a decode error) and the bits that latch a fault.
STATUS_RESERVED: Final = 0xE0
STATUS_BAD: Final = 0x06  # FAULT | WATCHDOG
#: The scalings of position (rad per count), velocity (rad/s per count), torque (counts per N m).
POS_LSB: Final = 1e-6
VEL_LSB: Final = 0.002
TAU_PER_NM: Final = 200.0
TAU_RAW_MIN: Final = -(1 << 15)
TAU_RAW_MAX: Final = (1 << 15) - 1
COUNTER_MASK: Final = 0xFFFF
COUNTER8_MASK: Final = 0xFF
# TORQUE: | 0-1 tau0 i16 | 2-3 tau1 i16 | 4-5 tau2 i16 | 6 counter low byte u8 | 7 flags u8 |
_TORQUE_PACK: Final = struct.Struct("<hhhBB").pack
# SYNC: | 0-1 cycle counter u16 |
_SYNC_PACK: Final = struct.Struct("<H").pack

#: :func:`command_legs`'s answers: every leg done (commanded or holding), or the check that
#: failed, in the low two bits of ``leg index * 4 + check``.
ALL_DONE: Final = -1
NON_FINITE_FEEDBACK: Final = 1
CLOCK_STALLED: Final = 2
LAW_NON_FINITE: Final = 3


def sync_payload(counter: int) -> bytes:
    """The data of the SYNC frame of ``counter`` (:func:`drivers.protocol.make_sync_frame`,
    which this calls for a counter outside 0..65535, to raise its error)."""
    if counter < 0 or counter > COUNTER_MASK:
        return _protocol.make_sync_frame(counter)[1]
    return _SYNC_PACK(counter)


def take_states(frames: Sequence[tuple[int, bytes, int]], start: int, counter: int,
                node_slot: dict[int, int], rx_ns: int, q: list[float], dq: list[float],
                stamp_ns: list[int], status: list[int], fresh: list[bool],
                heard: list[bool], q_lo: list[float], q_hi: list[float], dq_lim: list[float],
                jitter_s: float, jump_rad: float, need_bits: int) -> int:
    """Take ``frames[start:]``, in order, while each is a STATE frame of a joint of this leg
    (``node_slot``) already heard, healthy, with every bit of ``need_bits`` set, answering
    SYNC ``counter`` for the first time, and plausible: its position within ``[q_lo, q_hi]``,
    its speed within ``dq_lim``, its move since the joint's last sample (at ``stamp_ns``)
    within ``dq_lim * (dt + jitter_s) + jump_rad``; its position and velocity (the
    protocol's scalings), ``rx_ns``, its status bits and fresh written to the joint's slot.
    Returns the index of the first frame that is not such a frame (``len(frames)`` if all
    were): every frame before it was taken."""
    n = len(frames)
    i = start
    while i < n:
        frame = frames[i]
        can_id = frame[0]
        if can_id < STATE_FIRST or can_id > STATE_LAST:
            return i
        data = frame[1]
        if len(data) != 8:
            return i
        bits = data[7]
        if (bits & (STATUS_RESERVED | STATUS_BAD) or bits & need_bits != need_bits
                or data[5] + (data[6] << 8) != counter):
            return i
        slot = node_slot.get(can_id - STATE_BASE, -1)
        if slot < 0 or not heard[slot] or fresh[slot]:
            return i
        hi = data[2]
        if hi >= 128:
            hi -= 256
        v = data[3] + (data[4] << 8)
        if v >= 32768:
            v -= 65536
        q_rad = (data[0] + (data[1] << 8) + (hi << 16)) * POS_LSB
        dq_rad_s = v * VEL_LSB
        limit = dq_lim[slot]
        moved = q_rad - q[slot]
        bound = limit * ((rx_ns - stamp_ns[slot]) * 1e-9 + jitter_s) + jump_rad
        if not (q_lo[slot] <= q_rad <= q_hi[slot] and -limit <= dq_rad_s <= limit
                and -bound <= moved <= bound):
            return i
        status[slot] = bits
        fresh[slot] = True
        q[slot] = q_rad
        dq[slot] = dq_rad_s
        stamp_ns[slot] = rx_ns
        i += 1
    return n


def command_legs(legs: Sequence[Any], sample_ns: int, period_ns: int, q_d: list[float],
                 dq_d: list[float], ddq_d: list[float]) -> int:
    """RUNNING's commands of the daemon's ``legs`` (:class:`~tdarc_hil.loop.daemon.Leg`),
    in order, for the sample at ``sample_ns`` on the desired state ``q_d``, ``dq_d``,
    ``ddq_d`` (robot-wide): a leg whose joints have not all replied holds its command
    (``counters.held_cycles``); otherwise its feedback must be finite and its interval since
    its previous sample positive, and its kernel's command, finite, becomes its ``tau_cmd``.
    Returns :data:`ALL_DONE`, or at the first check that fails ``leg index * 4 +``
    :data:`NON_FINITE_FEEDBACK`, :data:`CLOCK_STALLED` (the leg's previous sample time left
    as it was) or :data:`LAW_NON_FINITE` (its sample time already set, as the daemon sets
    it before the kernel runs)."""
    index = 0
    for leg in legs:
        q: list[float] = leg.q
        dq: list[float] = leg.dq
        if leg.n_fresh < len(q):
            leg.counters.held_cycles += 1
            index += 1
            continue
        # a sum is finite only if every term is (sum()'s order: from 0, term by term)
        total_q = 0.0
        for x in q:
            total_q += x
        total_dq = 0.0
        for x in dq:
            total_dq += x
        total = total_q + total_dq
        if total - total != 0.0:  # NaN or an infinity
            return index * 4 + NON_FINITE_FEEDBACK
        last_ns: int = leg.last_sample_ns
        dt_s = (period_ns if last_ns < 0 else sample_ns - last_ns) * 1e-9
        if not dt_s > 0.0:
            return index * 4 + CLOCK_STALLED
        leg.last_sample_ns = sample_ns
        tau = leg.kernel.step(q, dq, q_d, dq_d, ddq_d, dt_s)
        if tau is None:
            return index * 4 + LAW_NON_FINITE
        leg.tau_cmd = tau
        index += 1
    return ALL_DONE


def torque_payload(tau_nm: Sequence[float], counter: int, enable: bool) -> bytes | None:
    """The data of a TORQUE frame (:func:`drivers.protocol.make_torque_frame`) for three
    setpoints, each rounded to the wire's unit and within its range, and a 16-bit SYNC
    counter; None for anything else (which ``make_torque_frame`` refuses, naming it)."""
    if len(tau_nm) != 3 or counter < 0 or counter > COUNTER_MASK:
        return None
    try:
        x0 = tau_nm[0] * TAU_PER_NM
        x1 = tau_nm[1] * TAU_PER_NM
        x2 = tau_nm[2] * TAU_PER_NM
    except TypeError:  # not a number
        return None
    if not (x0 - x0 == 0.0 and x1 - x1 == 0.0 and x2 - x2 == 0.0):
        return None  # NaN or an infinity: round() would raise
    r0, r1, r2 = round(x0), round(x1), round(x2)
    if not (TAU_RAW_MIN <= r0 <= TAU_RAW_MAX and TAU_RAW_MIN <= r1 <= TAU_RAW_MAX
            and TAU_RAW_MIN <= r2 <= TAU_RAW_MAX):
        return None
    return _TORQUE_PACK(r0, r1, r2, counter & COUNTER8_MASK, 1 if enable else 0)


def first_stale(legs: Sequence[Any], now_ns: int, stale_ns: int) -> int:
    """The index of the first of ``legs`` with a joint whose stamp (``stamp_ns``) is more
    than ``stale_ns`` old at ``now_ns`` (a joint never heard has the oldest stamp of all),
    -1 if none has."""
    for index, leg in enumerate(legs):
        stamps: list[int] = leg.stamp_ns
        for stamp in stamps:
            if now_ns - stamp > stale_ns:
                return index
    return -1


#: :func:`newest_reply`'s answer when a reply is missing.
MISSING: Final = -(1 << 63)


def newest_reply(legs: Sequence[Any]) -> int:
    """After the torque: each leg's joints that did not reply this cycle added to its
    ``counters.missed_replies``; the receipt stamp of the newest reply of all if every joint
    replied, else :data:`MISSING`."""
    newest = -(1 << 62)
    complete = True
    for leg in legs:
        stamps: list[int] = leg.stamp_ns
        missed = len(stamps) - leg.n_fresh
        if missed:
            leg.counters.missed_replies += missed
            complete = False
        elif complete:
            for stamp in stamps:
                newest = max(newest, stamp)
    return newest if complete else MISSING


def sample_block(legs: Sequence[Any], q_d: list[float], dq_d: list[float],
                 zeros: list[float], running: bool) -> list[float]:
    """A cycle's sample as one list, in :data:`tdarc_hil.loop.daemon.SAMPLE_ARRAYS` order,
    for legs whose joints, one leg after the other, are the scenario's: every leg's ``q``,
    the desired positions (``q_d`` while ``running``, else ``q`` again), every ``dq``, the
    desired velocities (``dq_d``, else ``zeros``), every ``tau_cmd``, every kernel's
    ``gains``."""
    block: list[float] = []
    for leg in legs:
        block.extend(leg.q)
    n = len(block)
    if running:
        block.extend(q_d)
    else:
        for i in range(n):
            block.append(block[i])
    for leg in legs:
        block.extend(leg.dq)
    block.extend(dq_d if running else zeros)
    for leg in legs:
        block.extend(leg.tau_cmd)
    for leg in legs:
        block.extend(leg.kernel.gains)
    return block


#: The names a compiled build replaces.
API: Final = ("take_states", "command_legs", "torque_payload", "first_stale", "newest_reply",
              "sample_block", "sync_payload")
#: The interpreted source's definitions of :data:`API`, whichever build the names are.
interpreted: Final = {name: globals()[name] for name in API}
#: ``"compiled"`` or ``"interpreted"``: which build the module's names are; and why, in one
#: line (:func:`tdarc_hil.base.compiled.adopt`).
IMPLEMENTATION, WHY = compiled.adopt(globals(), API)
