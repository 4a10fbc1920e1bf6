"""Decoder fuzz: any frame the bus can deliver gives a decoded frame or a DecodeError.

The default run uses 2000 examples per test; ``TDARC_FUZZ_EXAMPLES=100000`` raises it.
"""

from __future__ import annotations

import contextlib
import os

from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from drivers import protocol as p
from tdarc_hil.base.errors import DecodeError

EXAMPLES = int(os.environ.get("TDARC_FUZZ_EXAMPLES", "2000"))
FUZZ = settings(
    max_examples=EXAMPLES, deadline=None, suppress_health_check=[HealthCheck.too_slow]
)

DECODED = (
    p.CommandFrame, p.SyncFrame, p.EmcyFrame, p.StateFrame, p.TorqueFrame, p.HeartbeatFrame
)
OUR_IDS = sorted(
    {p.COMMAND_ID, p.SYNC_ID}
    | {base + n for base in (p.EMCY_BASE, p.STATE_BASE, p.HEARTBEAT_BASE)
       for n in range(p.NODE_ID_MIN, p.NODE_ID_MAX + 1)}
    | {p.TORQUE_BASE + s for s in range(p.MAX_LEG_SLOTS)}
)

any_id = st.one_of(
    st.integers(0, 0x7FF), st.integers(0, 0x1FFFFFFF), st.sampled_from(OUR_IDS)
)
payload = st.one_of(st.binary(min_size=0, max_size=8), st.binary(min_size=9, max_size=64))


flags = st.tuples(st.booleans(), st.booleans(), st.booleans(), st.booleans())


@FUZZ
@given(any_id, payload, flags)
def test_decoder_fuzz_any_frame(
    can_id: int, data: bytes, kind: tuple[bool, bool, bool, bool]
) -> None:
    rtr, err, ext, fd = kind
    try:
        frame = p.decode(can_id, data, is_rtr=rtr, is_error=err, is_extended=ext, is_fd=fd)
    except DecodeError as error:
        assert str(error)
        return
    # Only a classic data frame with one of our ids and a well-formed payload decodes,
    # and it re-encodes to the same bytes.
    assert isinstance(frame, DECODED)
    assert not (rtr or err or ext or fd)
    assert can_id in OUR_IDS
    assert len(data) <= 8


@FUZZ
@given(st.sampled_from(OUR_IDS), st.binary(min_size=0, max_size=9))
def test_decoder_fuzz_our_ids(can_id: int, data: bytes) -> None:
    # Our ids with arbitrary payloads reach the parsers, where the bugs would be.
    try:
        frame = p.decode(can_id, data)
    except DecodeError:
        return
    assert isinstance(frame, DECODED)
    # A payload that decodes is canonical: building the frame from its values gives it back.
    if isinstance(frame, p.StateFrame):
        rebuilt = p.make_state_frame(
            frame.node_id, frame.q_rad, frame.dq_rad_s, frame.counter, frame.status)
    elif isinstance(frame, p.TorqueFrame):
        rebuilt = p.make_torque_frame(
            frame.leg_slot, frame.tau_nm, frame.counter8, enable=frame.enable)
    elif isinstance(frame, p.HeartbeatFrame):
        rebuilt = p.make_heartbeat_frame(frame.node_id, frame.state, frame.seq, frame.fault)
    elif isinstance(frame, p.EmcyFrame):
        rebuilt = p.make_emcy_frame(frame.node_id, frame.fault, frame.state, frame.detail)
    elif isinstance(frame, p.CommandFrame):
        rebuilt = p.make_command_frame(frame.command, frame.node_id)
    else:
        rebuilt = p.make_sync_frame(frame.counter)
    assert rebuilt == (can_id, data)


@FUZZ
@given(st.one_of(st.integers(), st.none(), st.floats(), st.text(max_size=3)), payload)
def test_decoder_fuzz_odd_ids(can_id: object, data: bytes) -> None:
    # Negative, huge or non-integer ids (a caller's bug) are still only DecodeError.
    with contextlib.suppress(DecodeError):
        p.decode(can_id, data)  # type: ignore[arg-type]
