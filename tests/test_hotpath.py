"""The daemon's per-cycle common case (tdarc_hil/loop/hotpath.py) against what it stands for.

:func:`take_states` against the protocol's STATE decoder and the daemon's rule for the common
case, frame by frame; :func:`torque_payload` against ``make_torque_frame`` byte for byte and
refusal for refusal; :func:`command_legs` against the per-leg checks and kernel calls it
makes, every answer reached. Where the module runs compiled, every test also runs its
interpreted source beside it: the two must give the very same bytes and doubles.
"""

from __future__ import annotations

import math
import os
import struct
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from drivers import protocol as p
from tdarc_hil.base.errors import DecodeError, EncodeError
from tdarc_hil.control.kernel import LegKernel
from tdarc_hil.control.safety import JointLimits
from tdarc_hil.loop import hotpath
from tdarc_hil.loop.daemon import FrameCounters
from tests.helpers.robot import shipped_robot

TWIN = hotpath.IMPLEMENTATION == "compiled"
#: Each function as the module runs it, and its interpreted source beside it when compiled.
TAKE = [hotpath.take_states] + ([hotpath.interpreted["take_states"]] if TWIN else [])
PAYLOAD = [hotpath.torque_payload] + ([hotpath.interpreted["torque_payload"]] if TWIN else [])
COMMAND = [hotpath.command_legs] + ([hotpath.interpreted["command_legs"]] if TWIN else [])
HYPOTHESIS = settings(max_examples=400, deadline=None,
                      suppress_health_check=[HealthCheck.too_slow])


def _bits(values: list[float]) -> bytes:
    return struct.pack(f"<{len(values)}d", *values)


@pytest.mark.skipif(not TWIN and not os.environ.get("CI"), reason=hotpath.WHY)
def test_the_module_runs_compiled_where_it_was_built() -> None:
    """CI builds every compiled module (scripts/setup.sh): there a missing build fails."""
    assert TWIN, hotpath.WHY
    assert hotpath.take_states is not hotpath.interpreted["take_states"]


def test_the_wire_constants_are_the_protocols() -> None:
    ours = (hotpath.STATE_BASE, hotpath.STATE_FIRST, hotpath.STATE_LAST,
            hotpath.STATUS_RESERVED, hotpath.STATUS_BAD, hotpath.POS_LSB, hotpath.VEL_LSB,
            hotpath.TAU_PER_NM, hotpath.TAU_RAW_MIN, hotpath.TAU_RAW_MAX, hotpath.COUNTER_MASK,
            hotpath.COUNTER8_MASK)
    theirs = (p.STATE_BASE, p.STATE_BASE + p.NODE_ID_MIN, p.STATE_BASE + p.NODE_ID_MAX,
              p._STATUS_RESERVED, int(p.StatusBits.FAULT | p.StatusBits.WATCHDOG),
              p.SCALES["Position"].lsb, p.SCALES["Velocity"].lsb, p.SCALES["Torque"].per_unit,
              p.SCALES["Torque"].raw_min, p.SCALES["Torque"].raw_max, p.COUNTER_MASK,
              p.COUNTER8_MASK)
    assert ours == theirs


# -- take_states --------------------------------------------------------------------------

NODES = {1: 0, 2: 1, 3: 2}  # a leg's boards: node id -> slot


@dataclass
class Buffers:
    """One leg's per-joint lists, as the daemon keeps them."""

    heard: list[bool]
    fresh: list[bool]
    q: list[float] = field(default_factory=lambda: [7.0, 7.0, 7.0])
    dq: list[float] = field(default_factory=lambda: [7.0, 7.0, 7.0])
    stamp_ns: list[int] = field(default_factory=lambda: [-1, -1, -1])
    status: list[int] = field(default_factory=lambda: [99, 99, 99])
    # the plausibility bounds: by default wider than anything the wire can carry
    q_lo: list[float] = field(default_factory=lambda: [-10.0] * 3)
    q_hi: list[float] = field(default_factory=lambda: [10.0] * 3)
    dq_lim: list[float] = field(default_factory=lambda: [100.0] * 3)
    jitter_s: float = 1.0
    jump_rad: float = 100.0
    need_bits: int = 0

    def copy(self) -> Buffers:
        return Buffers(list(self.heard), list(self.fresh), list(self.q), list(self.dq),
                       list(self.stamp_ns), list(self.status), self.q_lo, self.q_hi,
                       self.dq_lim, self.jitter_s, self.jump_rad, self.need_bits)

    def bounds(self) -> tuple[Any, ...]:
        """take_states' last arguments."""
        return (self.q_lo, self.q_hi, self.dq_lim, self.jitter_s, self.jump_rad,
                self.need_bits)

    def state(self) -> tuple[object, ...]:
        return (self.heard, self.fresh, _bits(self.q), _bits(self.dq), self.stamp_ns,
                self.status)


def common_case(frame: tuple[int, bytes, int], counter: int, b: Buffers, rx_ns: int) -> bool:
    """The daemon's common case of a received frame, by the protocol's decoder: a STATE frame
    that decodes, of a node of the leg already heard and not yet fresh, answering ``counter``
    with neither fault bit set and every bit of ``need_bits``, plausible (the daemon's
    ``_implausible``: position in range, speed within its limit, a move since the last
    sample that the limit explains)."""
    can_id, data, _ = frame
    if not p.STATE_BASE + p.NODE_ID_MIN <= can_id <= p.STATE_BASE + p.NODE_ID_MAX:
        return False
    try:
        node, q, dq, echoed, bits = p.parse_state_fields(can_id, data)
    except DecodeError:
        return False
    slot = NODES.get(node)
    if not (slot is not None and echoed == counter and not bits & hotpath.STATUS_BAD
            and bits & b.need_bits == b.need_bits and b.heard[slot] and not b.fresh[slot]):
        return False
    limit = b.dq_lim[slot]
    bound = limit * ((rx_ns - b.stamp_ns[slot]) * 1e-9 + b.jitter_s) + b.jump_rad
    return (b.q_lo[slot] <= q <= b.q_hi[slot] and abs(dq) <= limit
            and abs(q - b.q[slot]) <= bound)


@st.composite
def received(draw: st.DrawFn, counter: int) -> tuple[int, bytes, int]:
    """A frame as a bus hands it over: mostly STATE frames of the leg's nodes answering
    ``counter``, and every kind of exception to it."""
    kind = draw(st.sampled_from(["state"] * 6 + ["late", "node", "bits", "reserved", "short",
                                                   "heartbeat", "raw"]))
    node = draw(st.sampled_from([1, 2, 3]))
    q = draw(st.integers(-(1 << 23), (1 << 23) - 1)) * 1e-6
    dq = draw(st.integers(-(1 << 15), (1 << 15) - 1)) * 0.002
    bits = draw(st.sampled_from([0, 1, 8, 16, 0x19]))
    echoed = counter
    if kind == "late":
        echoed = draw(st.integers(0, p.COUNTER_MASK).filter(lambda c: c != counter))
    elif kind == "node":
        node = draw(st.sampled_from([4, 17, p.NODE_ID_MAX]))
    elif kind == "bits":
        bits |= draw(st.sampled_from([2, 4, 6]))
    if kind == "heartbeat":
        can_id, data = p.make_heartbeat_frame(node, p.BoardState.ENABLED, 0)
    elif kind == "raw":  # anything at all on any id
        can_id = draw(st.integers(0, 0x7FF))
        data = draw(st.binary(min_size=0, max_size=8))
    else:
        can_id, data = p.make_state_frame(node, q, dq, echoed, bits)
        if kind == "reserved":
            data = data[:7] + bytes([data[7] | draw(st.sampled_from([0x20, 0x40, 0x80]))])
        elif kind == "short":
            data = data[:draw(st.integers(0, 7))]
    return can_id, data, draw(st.integers(0, 1 << 62))


def _take_all(take: Callable[..., int], frames: list[tuple[int, bytes, int]], counter: int,
              b: Buffers, rx_ns: int) -> list[int]:
    """The daemon's drain over ``frames``: a call per run of common-case frames; a frame it
    stops at is skipped (the daemon's general path takes it; the general path is not run
    here, so the buffers say what the common case alone wrote). Returns where it stopped."""
    stops: list[int] = []
    i = 0
    while True:
        before = b.copy()
        j = take(frames, i, counter, NODES, rx_ns, b.q, b.dq, b.stamp_ns, b.status, b.fresh,
                 b.heard, *b.bounds())
        assert i <= j <= len(frames)
        # every frame taken was the common case, and wrote its decoded fields to its slot
        for frame in frames[i:j]:
            assert common_case(frame, counter, before, rx_ns)
            node, q, dq, _, bits = p.parse_state_fields(frame[0], frame[1])
            slot = NODES[node]
            before.fresh[slot] = True
            before.q[slot], before.dq[slot] = q, dq
            before.stamp_ns[slot], before.status[slot] = rx_ns, bits
        assert b.state() == before.state()
        if j == len(frames):
            return stops
        assert not common_case(frames[j], counter, b, rx_ns)  # the frame it stopped at is not
        stops.append(j)
        i = j + 1


@HYPOTHESIS
@given(data=st.data())
def test_take_states_takes_exactly_the_common_case_in_order(data: st.DataObject) -> None:
    counter = data.draw(st.integers(0, p.COUNTER_MASK))
    frames = data.draw(st.lists(received(counter), max_size=12))
    heard = data.draw(st.lists(st.booleans(), min_size=3, max_size=3))
    fresh = data.draw(st.lists(st.booleans(), min_size=3, max_size=3))
    rx_ns = data.draw(st.integers(0, 1 << 62))
    # the cCub knee's bounds with their margins, or none to speak of
    narrow = data.draw(st.booleans())
    q = data.draw(st.lists(st.integers(-(1 << 23), (1 << 23) - 1).map(lambda r: r * 1e-6),
                           min_size=3, max_size=3))
    stamps = data.draw(st.lists(st.integers(-1, 1 << 62), min_size=3, max_size=3))
    need_bits = data.draw(st.sampled_from([0, 1]))
    results = []
    for take in TAKE:
        b = Buffers(list(heard), list(fresh), list(q), stamp_ns=list(stamps),
                    need_bits=need_bits)
        if narrow:
            b.q_lo, b.q_hi, b.dq_lim = [-2.1] * 3, [0.15] * 3, [15.0] * 3
            b.jitter_s, b.jump_rad = 1e-3, 0.02
        results.append((_take_all(take, frames, counter, b, rx_ns), b.state()))
    assert all(r == results[0] for r in results)  # compiled and interpreted alike


def test_take_states_reaches_every_exception_to_the_common_case() -> None:
    """Each reason to stop, one frame each, between two frames of the common case."""
    counter = 513
    ok = p.make_state_frame(1, 0.25, -1.5, counter, p.StatusBits.ENABLED)
    state = p.make_state_frame(2, -0.125, 3.0, counter, p.StatusBits.ENABLED)
    cases = {
        "heartbeat": p.make_heartbeat_frame(2, p.BoardState.ENABLED, 0),
        "short": (state[0], state[1][:6]),
        "reserved bits": (state[0], state[1][:7] + b"\x21"),
        "fault bit": p.make_state_frame(2, 0.0, 0.0, counter, p.StatusBits.FAULT),
        "watchdog bit": p.make_state_frame(2, 0.0, 0.0, counter, p.StatusBits.WATCHDOG),
        "late": p.make_state_frame(2, 0.0, 0.0, counter - 1, 0),
        "unknown node": p.make_state_frame(9, 0.0, 0.0, counter, 0),
        "duplicate": ok,
        "not heard": p.make_state_frame(3, 0.0, 0.0, counter, 0),
    }
    bounded = {  # the knee's bounds with their margins; its last sample -0.125 rad at 41 ns
        "position below its range": p.make_state_frame(2, -2.2, 0.0, counter, 1),
        "position above its range": p.make_state_frame(2, 0.35, 0.0, counter, 1),
        "velocity beyond its limit": p.make_state_frame(2, -0.125, -15.002, counter, 1),
        "a jump its speed cannot explain": p.make_state_frame(2, -0.089, 0.0, counter, 1),
        "a jump down": p.make_state_frame(2, -0.161, 0.0, counter, 1),
        "disabled while running": p.make_state_frame(2, -0.125, 0.0, counter, 0),
    }
    for take in TAKE:
        for why, frame in [*cases.items(), *bounded.items()]:
            b = Buffers(heard=[True, True, False], fresh=[False, False, False])
            if why in bounded:
                b.q_lo, b.q_hi, b.dq_lim = [-2.1] * 3, [0.3] * 3, [15.0] * 3
                b.jitter_s, b.jump_rad, b.need_bits = 1e-3, 0.02, 1
                b.q[:2], b.stamp_ns[:2] = [0.25, -0.125], [41, 41]  # a move of 0.035 rad allowed
            stamp1 = b.stamp_ns[1]
            frames = [(*ok, 5), (*frame, 5), (*state, 5)]
            assert take(frames, 0, counter, NODES, 42, b.q, b.dq, b.stamp_ns, b.status,
                        b.fresh, b.heard, *b.bounds()) == 1, why
            assert b.fresh == [True, False, False] and b.stamp_ns == [42, stamp1, -1], why
            assert (b.q[0], b.dq[0], b.status[0]) == (0.25, -1.5, 1), why
            # from the next frame on it goes on: the second joint's frame is taken
            assert take(frames, 2, counter, NODES, 43, b.q, b.dq, b.stamp_ns, b.status,
                        b.fresh, b.heard, *b.bounds()) == 3, why
            assert (b.q[1], b.dq[1], b.stamp_ns[1]) == (-0.125, 3.0, 43), why


def test_take_states_decodes_the_extremes_of_position_and_velocity() -> None:
    counter = 0
    for q_raw, dq_raw in [((1 << 23) - 1, (1 << 15) - 1), (-(1 << 23), -(1 << 15)), (-1, -1),
                          (0x7FFF, 0), (0x8000, 1), (-0x8000, 0), (0xFFFF, 0), (0x10000, 0)]:
        frame = p.make_state_frame(1, q_raw * 1e-6, dq_raw * 0.002, counter, 0)
        _, q, dq, _, _ = p.parse_state_fields(*frame)
        for take in TAKE:
            b = Buffers(heard=[True] * 3, fresh=[False] * 3)
            assert take([(*frame, 0)], 0, counter, NODES, 0, b.q, b.dq, b.stamp_ns, b.status,
                        b.fresh, b.heard, *b.bounds()) == 1
            assert _bits([b.q[0], b.dq[0]]) == _bits([q, dq]), (q_raw, dq_raw)


# -- torque_payload -----------------------------------------------------------------------

#: Setpoints on the wire's rounding ties and edges, and beyond them.
EDGES = [0.0, -0.0, 0.0025, -0.0025, 0.0075, 0.0125, 163.835, 163.8375, -163.84, -163.8425,
         163.84, 1e300, -1e300, 5e-324, math.nan, math.inf, -math.inf]


def _reference(tau: list[Any], counter: int, enable: bool) -> bytes | None:
    try:
        return p.make_torque_frame(0, tau, counter, enable=enable)[1]
    except EncodeError:
        return None


@HYPOTHESIS
@given(tau=st.lists(st.one_of(st.sampled_from(EDGES), st.floats(-200.0, 200.0),
                              st.floats(allow_nan=True, allow_infinity=True),
                              st.integers(-40_000, 40_000).map(lambda k: k * 0.005 + 0.0025)),
                    min_size=2, max_size=4),
       counter=st.integers(-2, p.COUNTER_MASK + 2), enable=st.booleans())
def test_torque_payload_is_make_torque_frames_bytes_or_its_refusal(
        tau: list[float], counter: int, enable: bool) -> None:
    want = _reference(tau, counter, enable) if 0 <= counter <= p.COUNTER_MASK else None
    for payload in PAYLOAD:
        assert payload(tau, counter, enable) == want, payload


def test_torque_payload_leaves_every_other_setpoint_to_make_torque_frame() -> None:
    """Ints and numpy-free floats are numbers; anything else is refused here and there."""
    for payload in PAYLOAD:
        assert payload([0, 1, -2], 7, True) == _reference([0, 1, -2], 7, True)
        assert payload([0.0, 1.0, 163.84], 7, True) is None  # one count beyond the range
        assert payload([0.0, math.nan, 0.0], 7, False) is None
        assert payload([0.0, 0.0], 7, False) is None
        assert payload([0.0, 0.0, 0.0], 1 << 16, False) is None
        not_a_number: Any = "1"  # a setpoint of the wrong type, as a caller's bug would pass it
        assert payload([not_a_number, 0.0, 0.0], 7, False) is None
        assert _reference([not_a_number, 0.0, 0.0], 7, False) is None


# -- command_legs -------------------------------------------------------------------------

@dataclass
class FakeLeg:
    """The attributes of :class:`~tdarc_hil.loop.daemon.Leg` that command_legs uses."""

    kernel: LegKernel
    q: list[float] = field(default_factory=lambda: [0.2, -0.4, 0.2])
    dq: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0])
    n_fresh: int = 3
    last_sample_ns: int = -1
    tau_cmd: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0])
    counters: FrameCounters = field(default_factory=FrameCounters)

    def state(self) -> tuple[object, ...]:
        k = self.kernel
        return (self.n_fresh, self.last_sample_ns, _bits(self.tau_cmd),
                self.counters.held_cycles, _bits(list(k.gains)), _bits(k.raw_tau), k.samples)


def _legs() -> list[FakeLeg]:
    cfg = shipped_robot()
    return [FakeLeg(LegKernel(params, JointLimits.of(leg.joints), tuple(range(3 * i, 3 * i + 3)),
                              velocity_cutoff_hz=cfg.safety.velocity_cutoff_hz,
                              accel_cutoff_hz=cfg.controller.accel_cutoff_hz))
            for i, (leg, params) in enumerate(zip(cfg.legs, cfg.leg_params, strict=True))]


DESIRED = ([0.25, -0.5, 0.25, 0.2, -0.4, 0.2], [0.1, -0.2, 0.1, 0.0, 0.0, 0.0],
           [0.0, 0.0, 0.0, 1.0, -2.0, 1.0])


def test_command_legs_commands_holds_and_stops_at_each_failed_check() -> None:
    for command in COMMAND:
        legs = _legs()
        period_ns = 1_000_000
        t_ns = 10 * period_ns
        for _ in range(5):  # every leg commanded, its sample time kept
            t_ns += period_ns
            before = [leg.tau_cmd for leg in legs]
            assert command(legs, t_ns, period_ns, *DESIRED) == hotpath.ALL_DONE
            assert all(leg.last_sample_ns == t_ns for leg in legs)
            assert all(leg.tau_cmd is not b for leg, b in zip(legs, before, strict=True))
        assert any(x != 0.0 for leg in legs for x in leg.tau_cmd)  # the law ran
        # a reply missing: that leg holds (its command, its sample time), the other runs
        legs[0].n_fresh = 2
        held = legs[0].tau_cmd
        t_ns += period_ns
        assert command(legs, t_ns, period_ns, *DESIRED) == hotpath.ALL_DONE
        assert legs[0].tau_cmd is held and legs[0].counters.held_cycles == 1
        assert legs[0].last_sample_ns == t_ns - period_ns and legs[1].last_sample_ns == t_ns
        legs[0].n_fresh = 3
        # non-finite feedback of the second leg: the first is commanded, then the stop
        legs[1].dq[2] = math.inf
        t_ns += period_ns
        assert command(legs, t_ns, period_ns, *DESIRED) == 1 * 4 + hotpath.NON_FINITE_FEEDBACK
        assert legs[0].last_sample_ns == t_ns and legs[1].last_sample_ns == t_ns - period_ns
        legs[1].dq[2] = 0.0
        legs[0].q[0] = math.nan
        assert command(legs, t_ns, period_ns, *DESIRED) == hotpath.NON_FINITE_FEEDBACK
        legs[0].q[0] = 0.2
        # the clock did not advance since the first leg's last sample: nothing changed
        assert command(legs, t_ns, period_ns, *DESIRED) == hotpath.CLOCK_STALLED
        assert legs[0].last_sample_ns == t_ns
        # a first sample after a reset takes the period
        legs[0].last_sample_ns = -1
        t_ns += period_ns
        assert command(legs, t_ns, period_ns, *DESIRED) == hotpath.ALL_DONE
        # the law's output not finite: its sample time set, its command kept
        legs[1].kernel._mbar[0] = math.nan
        kept = legs[1].tau_cmd
        t_ns += period_ns
        assert command(legs, t_ns, period_ns, *DESIRED) == 1 * 4 + hotpath.LAW_NON_FINITE
        assert legs[1].tau_cmd is kept and legs[1].last_sample_ns == t_ns
        assert not math.isfinite(sum(legs[1].kernel.raw_tau))


@pytest.mark.skipif(not TWIN and not os.environ.get("CI"), reason=hotpath.WHY)
@HYPOTHESIS
@given(data=st.data())
def test_the_compiled_command_legs_is_its_interpreted_source_bit_for_bit(
        data: st.DataObject) -> None:
    assert TWIN, hotpath.WHY
    compiled_legs, source_legs = _legs(), _legs()
    angle = st.floats(-1.0, 1.0)
    t_ns = 0
    for _ in range(data.draw(st.integers(1, 12))):
        t_ns += data.draw(st.sampled_from([1_000_000, 999_000, 1_003_000, 0, -5]))
        q = [data.draw(st.one_of(angle, st.sampled_from([math.nan, math.inf])))
             if data.draw(st.integers(0, 20)) == 0 else data.draw(angle) for _ in range(6)]
        n_fresh = [data.draw(st.sampled_from([3, 3, 3, 2])) for _ in range(2)]
        desired = [[data.draw(angle) for _ in range(6)] for _ in range(3)]
        answers = []
        for command, legs in ((hotpath.command_legs, compiled_legs),
                              (hotpath.interpreted["command_legs"], source_legs)):
            for i, leg in enumerate(legs):
                leg.q[:] = q[3 * i:3 * i + 3]
                leg.n_fresh = n_fresh[i]
            answers.append(command(legs, t_ns, 1_000_000, *desired))
            for leg in legs:  # as the daemon's fault does
                if answers[-1] != hotpath.ALL_DONE:
                    leg.kernel.reset()
                    leg.last_sample_ns = -1
        assert answers[0] == answers[1]
        assert [leg.state() for leg in compiled_legs] == [leg.state() for leg in source_legs]


# -- first_stale, newest_reply, sample_block ------------------------------------------------

@dataclass
class StampedLeg:
    """The attributes of :class:`~tdarc_hil.loop.daemon.Leg` the bookkeeping reads."""

    stamp_ns: list[int]
    n_fresh: int
    q: list[float] = field(default_factory=list)
    dq: list[float] = field(default_factory=list)
    tau_cmd: list[float] = field(default_factory=list)
    kernel: Any = None
    counters: FrameCounters = field(default_factory=FrameCounters)


@dataclass
class Gains:
    gains: tuple[float, ...]


NEVER = -(1 << 62)  # the stamp of a joint never heard (the daemon's)
stamps = st.lists(st.one_of(st.just(NEVER), st.integers(0, 10**12)), min_size=1, max_size=4)


def _stamped(data: st.DataObject) -> list[StampedLeg]:
    legs = []
    for s in data.draw(st.lists(stamps, min_size=0, max_size=3)):
        legs.append(StampedLeg(s, data.draw(st.sampled_from([len(s), len(s), 0, len(s) - 1]))))
    return legs


@HYPOTHESIS
@given(data=st.data())
def test_first_stale_is_the_first_leg_whose_oldest_stamp_is_too_old(data: st.DataObject) -> None:
    legs = _stamped(data)
    now_ns = data.draw(st.integers(0, 10**12 + 10**7))
    stale_ns = data.draw(st.sampled_from([0, 3_000_000, 10**12]))
    want = next((i for i, leg in enumerate(legs) if now_ns - min(leg.stamp_ns) > stale_ns), -1)
    for first_stale in [hotpath.first_stale] + (
            [hotpath.interpreted["first_stale"]] if TWIN else []):
        assert first_stale(legs, now_ns, stale_ns) == want


@HYPOTHESIS
@given(data=st.data())
def test_newest_reply_counts_the_missed_and_finds_the_last_reply(data: st.DataObject) -> None:
    legs = _stamped(data)
    # the daemon's rule: every joint's reply counted as missed where it is; the latency
    # only of a cycle in which every joint replied, to the newest stamp
    missed = [len(leg.stamp_ns) - leg.n_fresh for leg in legs]
    complete = not any(missed)
    want = max([NEVER, *[s for leg in legs for s in leg.stamp_ns]]) if complete else None
    for newest_reply in [hotpath.newest_reply] + (
            [hotpath.interpreted["newest_reply"]] if TWIN else []):
        before = [leg.counters.missed_replies for leg in legs]
        got = newest_reply(legs)
        assert (None if got == hotpath.MISSING else got) == want
        assert [leg.counters.missed_replies - b for leg, b in zip(legs, before, strict=True)
                ] == missed


@HYPOTHESIS
@given(data=st.data(), running=st.booleans())
def test_sample_block_is_the_samples_arrays_in_order(data: st.DataObject, running: bool) -> None:
    floats = st.floats(allow_nan=True, allow_infinity=True)
    legs = []
    for _ in range(data.draw(st.integers(1, 3))):
        def three() -> list[float]:
            return data.draw(st.lists(floats, min_size=3, max_size=3))
        legs.append(StampedLeg([0, 0, 0], 3, three(), three(), three(),
                               Gains(tuple(data.draw(st.lists(floats, min_size=6,
                                                              max_size=6))))))
    n = 3 * len(legs)
    q_d, dq_d = (data.draw(st.lists(floats, min_size=n, max_size=n)) for _ in range(2))
    q = [x for leg in legs for x in leg.q]
    want = (q + (q_d if running else q) + [x for leg in legs for x in leg.dq]
            + (dq_d if running else [0.0] * n) + [x for leg in legs for x in leg.tau_cmd]
            + [x for leg in legs for x in leg.kernel.gains])
    for sample_block in [hotpath.sample_block] + (
            [hotpath.interpreted["sample_block"]] if TWIN else []):
        assert _bits(sample_block(legs, q_d, dq_d, [0.0] * n, running)) == _bits(want)


@pytest.mark.parametrize("sync_payload", [hotpath.sync_payload] + (
    [hotpath.interpreted["sync_payload"]] if TWIN else []))
def test_sync_payload_is_make_sync_frames_bytes_and_its_refusal(
        sync_payload: Callable[[int], bytes]) -> None:
    for counter in (0, 1, 255, 256, 0x1234, p.COUNTER_MASK):
        assert sync_payload(counter) == p.make_sync_frame(counter)[1]
    for counter in (-1, p.COUNTER_MASK + 1):
        with pytest.raises(EncodeError) as info:
            sync_payload(counter)
        assert str(info.value) == f"sync counter = {counter} out of range [0, 65535]"
