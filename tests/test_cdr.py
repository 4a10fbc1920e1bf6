"""The variable-size ROS 2 messages (state changes, faults, status): golden bytes, round trips,
an independent decoder, and fuzzed payloads that raise only ValueError."""

from __future__ import annotations

from typing import Any

import pytest
from hypothesis import given
from hypothesis import strategies as st
from mcap.records import Schema
from mcap_ros2.decoder import DecoderFactory

from tdarc_hil.telemetry import schemas
from tdarc_hil.telemetry.contract import COUNTER_FIELDS, STATE_NAMES

# StateChange(cycle=5, t_ns=7, state=ARMED, why="ok")
GOLDEN_STATE_CHANGE = bytes.fromhex(
    "00010000"            # CDR_LE encapsulation
    "0500000000000000"    # cycle int64 5
    "0700000000000000"    # t_ns int64 7
    "01"                  # state uint8 ARMED
    "000000"              # padding: the string's length is 4-aligned
    "03000000" "6f6b00"   # why: length 3 with its NUL, "ok", NUL
)


def _viewer(name: str, definition: str) -> Any:
    """mcap-ros2-support's decoder for one type, from its schema text alone."""
    schema = Schema(id=1, name=name, encoding="ros2msg", data=definition.encode())
    return DecoderFactory().decoder_for("cdr", schema)


def test_a_state_change_is_the_golden_bytes_and_reads_back() -> None:
    data = schemas.encode_state_change(5, 7, "ARMED", "ok")
    assert data == GOLDEN_STATE_CHANGE
    assert schemas.decode_state_change(data, "x") == {"cycle": 5, "t_ns": 7, "state": "ARMED",
                                                      "why": "ok"}


@given(cycle=st.integers(0, 2**63 - 1), state=st.sampled_from(STATE_NAMES),
       why=st.text(max_size=200))
def test_state_changes_round_trip_and_a_viewer_decodes_them(cycle: int, state: str,
                                                            why: str) -> None:
    why = why.replace("\x00", "")  # a ROS 2 string ends at its NUL
    data = schemas.encode_state_change(cycle, cycle // 2, state, why)
    assert schemas.decode_state_change(data, "x") == {"cycle": cycle, "t_ns": cycle // 2,
                                                      "state": state, "why": why}
    msg = _viewer(*schemas.STATE_CHANGE_TYPE)(data)
    assert (msg.cycle, msg.state, msg.why) == (cycle, STATE_NAMES.index(state), why)


@given(reason=st.text(max_size=40), message=st.text(max_size=300))
def test_faults_round_trip_and_a_viewer_decodes_them(reason: str, message: str) -> None:
    reason, message = reason.replace("\x00", ""), message.replace("\x00", "")
    data = schemas.encode_fault(3, 4, reason, message)
    assert schemas.decode_fault(data, "x") == {"cycle": 3, "t_ns": 4, "reason": reason,
                                               "message": message}
    msg = _viewer(*schemas.FAULT_TYPE)(data)
    assert (msg.reason, msg.message) == (reason, message)


@given(legs=st.dictionaries(st.sampled_from(["right", "left", "tail"]),
                            st.lists(st.integers(0, 2**40), min_size=len(COUNTER_FIELDS),
                                     max_size=len(COUNTER_FIELDS))),
       late=st.dictionaries(st.sampled_from(["scheduler", "gc", "steal"]),
                            st.integers(0, 10**6)))
def test_status_round_trips_and_a_viewer_decodes_it(legs: dict[str, list[int]],
                                                    late: dict[str, int]) -> None:
    body = {"state": "RUNNING", "ring_dropped": 1, "events_dropped": 2,
            "legs": {leg: {"counters": dict(zip(COUNTER_FIELDS, v, strict=True))}
                     for leg, v in legs.items()},
            "late_cycles_by_cause": late}
    data = schemas.encode_status(10, 20, body)
    assert schemas.decode_status(data, "x") == {"cycle": 10, "t_ns": 20, **body}
    msg = _viewer(*schemas.STATUS_TYPE)(data)
    assert [leg.leg for leg in msg.legs] == list(legs)
    assert [[getattr(leg, f) for f in COUNTER_FIELDS] for leg in msg.legs] == list(legs.values())
    assert dict(zip(msg.late_causes, msg.late_cycles, strict=True)) == late


@pytest.mark.parametrize(("data", "error"), [
    (b"", "not little-endian CDR (header none"),
    (b"\x01\x00\x00\x00" + GOLDEN_STATE_CHANGE[4:], "not little-endian CDR (header 01000000"),
    (GOLDEN_STATE_CHANGE[:-2], "ends at byte 29, a field needs 31 (truncated?)"),
    (GOLDEN_STATE_CHANGE[:-1] + b"!", "a string without its terminating NUL"),
    (GOLDEN_STATE_CHANGE[:20] + b"\x07" + GOLDEN_STATE_CHANGE[21:], "state 7, expected 0 to 3"),
    (GOLDEN_STATE_CHANGE[:-3] + b"\xff\xfe\x00", "a string that is not UTF-8"),
    (GOLDEN_STATE_CHANGE + bytes(8), "8 bytes after the last field"),
], ids=["empty", "big-endian", "truncated", "no-nul", "state", "not-utf8", "trailing"])
def test_a_malformed_state_change_says_what_is_wrong(data: bytes, error: str) -> None:
    with pytest.raises(ValueError, match=r"^where: ") as err:
        schemas.decode_state_change(data, "where")
    assert error in str(err.value)


@given(st.binary(max_size=200))
def test_any_bytes_decode_or_raise_value_error(data: bytes) -> None:
    for decode in (schemas.decode_state_change, schemas.decode_fault, schemas.decode_status):
        try:
            decode(schemas.CDR_HEADER + data, "fuzz")
        except ValueError as err:
            assert str(err).startswith("fuzz: ")
