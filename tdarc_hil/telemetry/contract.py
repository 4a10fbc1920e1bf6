"""The telemetry contract: every name, field list and layout shared by the loop's side, the
worker, the recorder, the readers (``report``, ``watch``) and the live server, defined once.

=========================  ==================================================================
Zenoh keys                 :func:`state_key`, :func:`gains_key`, :func:`loop_key`,
                           :func:`status_key`, :func:`robot_keys`; :data:`DEFAULT_PORT`
Payload schema ids         :data:`SCHEMA_STATE`, ... (``tdarc.<kind>/<version>``)
MCAP / Foxglove topics     :func:`topic_cycle`, :func:`topic_state_changes`,
                           :func:`topic_faults`, :func:`topic_status`; those of older
                           recordings: :func:`topic_state`, :func:`topic_gains`,
                           :func:`topic_timing`
MCAP metadata records      :data:`META_RUN`, :data:`META_TIME`, :data:`META_END`
Field lists                :data:`JOINT_FIELDS`, :data:`GAIN_FIELDS`, :data:`TIMING_FIELDS`,
                           :data:`COUNTER_FIELDS`, :data:`STATE_NAMES`
The per-cycle ring record  :func:`cycle_dtype` (:data:`CYCLE_INT_FIELDS` then
                           :data:`CYCLE_ARRAY_FIELDS`)
The event ring record      :data:`EVENT_DTYPE`, :class:`EventKind`, :func:`event_json`,
                           :func:`counters_record` / :func:`parse_counters`
The worker pipe            :func:`frame` / :func:`read_frame` (the spec, length-prefixed, on
                           stdin), :class:`PipeKind`, :func:`pipe_line` /
                           :func:`parse_pipe_line` (one JSON line per message on stdout)
The run's description      :func:`run_meta`, :func:`scenario_to_dict`,
                           :func:`scenario_from_dict`
=========================  ==================================================================

Zenoh key expressions and payloads (``docs/telemetry.md``)::

    tdarc/<robot>/<leg>/state    tdarc.state/1   q, dq, q_d, dq_d, e, tau per joint, batched
    tdarc/<robot>/<leg>/gains    tdarc.gains/1   beta0_hat, beta1_hat, c, ||s||, ||xi||, at_upper
    tdarc/<robot>/loop           tdarc.loop/1    lateness/compute p50/p99/max, overruns, drops
    tdarc/<robot>/status         tdarc.status/1  state machine, faults, frame counters

The CDR message of the per-cycle MCAP channel (one per cycle: the timing and every leg's
state and gains) is built from these field lists by :mod:`tdarc_hil.telemetry.schemas`.
"""

from __future__ import annotations

import dataclasses
import enum
import json
import math
import struct
import time
from collections.abc import Sequence
from typing import IO, TYPE_CHECKING, Any, Final

import numpy as np

from tdarc_hil.control.kernel import GAIN_NAMES
from tdarc_hil.loop.daemon import COUNTER_FIELDS, SAMPLE_ARRAYS, DaemonState
from tdarc_hil.loop.latency import CAUSES

if TYPE_CHECKING:
    from tdarc_hil.model.config import JointTable, RobotConfig
    from tdarc_hil.model.scenario import Scenario

__all__ = [
    "CAUSES",
    "COUNTER_FIELDS",
    "CYCLE_ARRAY_FIELDS",
    "CYCLE_INT_FIELDS",
    "DEFAULT_PORT",
    "EVENT_DTYPE",
    "EVENT_PAYLOAD_BYTES",
    "GAIN_FIELDS",
    "JOINT_FIELDS",
    "META_END",
    "META_RUN",
    "META_TIME",
    "SCHEMA_GAINS",
    "SCHEMA_LOOP",
    "SCHEMA_STATE",
    "SCHEMA_STATUS",
    "STATE_NAMES",
    "TIMING_FIELDS",
    "Counters",
    "EventKind",
    "PipeKind",
    "counters_record",
    "cycle_dtype",
    "event_json",
    "frame",
    "gains_key",
    "loop_key",
    "parse_counters",
    "parse_pipe_line",
    "pipe_line",
    "read_frame",
    "robot_keys",
    "run_meta",
    "scenario_from_dict",
    "scenario_to_dict",
    "schema_family",
    "state_key",
    "status_key",
    "topic_cycle",
    "topic_faults",
    "topic_gains",
    "topic_state",
    "topic_state_changes",
    "topic_status",
    "topic_timing",
]

# -- Zenoh ----------------------------------------------------------------------------------

#: The TCP port the worker listens on by default (on 127.0.0.1 only).
DEFAULT_PORT: Final = 7460
#: Payload schema identifiers; the number after the slash is the payload version.
SCHEMA_STATE: Final = "tdarc.state/1"
SCHEMA_GAINS: Final = "tdarc.gains/1"
SCHEMA_LOOP: Final = "tdarc.loop/1"
SCHEMA_STATUS: Final = "tdarc.status/1"


def schema_family(schema: str) -> str:
    """A payload's ``schema`` without its version (``tdarc.state/1`` -> ``tdarc.state``): what
    a reader matches, so that it reads a later version it can still understand."""
    return schema.split("/", 1)[0]


def state_key(robot: str, leg: str) -> str:
    return f"tdarc/{robot}/{leg}/state"


def gains_key(robot: str, leg: str) -> str:
    return f"tdarc/{robot}/{leg}/gains"


def loop_key(robot: str) -> str:
    return f"tdarc/{robot}/loop"


def status_key(robot: str) -> str:
    return f"tdarc/{robot}/status"


def robot_keys(robot: str) -> str:
    """Every key of one robot (``*``: of any robot), as subscribers and the ACL name them."""
    return f"tdarc/{robot}/**"


# -- MCAP and Foxglove ----------------------------------------------------------------------
# The recording's channels are the recorder's choice, not the Zenoh keys': one per-cycle
# channel (the timing and every leg), where Zenoh publishes per leg. The per-leg state, gains
# and timing topics are those of the recordings made before (read by ``report``).

def topic_cycle(robot: str) -> str:
    return f"/tdarc/{robot}/cycle"


def topic_state(robot: str, leg: str) -> str:
    return f"/tdarc/{robot}/{leg}/state"


def topic_gains(robot: str, leg: str) -> str:
    return f"/tdarc/{robot}/{leg}/gains"


def topic_timing(robot: str) -> str:
    return f"/tdarc/{robot}/timing"


def topic_state_changes(robot: str) -> str:
    return f"/tdarc/{robot}/state_changes"


def topic_faults(robot: str) -> str:
    return f"/tdarc/{robot}/faults"


def topic_status(robot: str) -> str:
    return f"/tdarc/{robot}/status"


#: Metadata record of the run (key ``json``: :func:`run_meta`), written first.
META_RUN: Final = "tdarc.run"
#: Metadata record of the time base (``{"epoch_ns"}``, log_time = epoch_ns + t_ns).
META_TIME: Final = "tdarc.time"
#: Metadata record of a clean stop (messages per channel, drops).
META_END: Final = "tdarc.end"

# -- field lists ------------------------------------------------------------------------------

#: Per-joint fields of a state sample (Zenoh, after ``cycle`` and ``t_ns``; CDR JointSample).
#: ``e_rad`` = q_d - q.
JOINT_FIELDS: Final = ("q_rad", "dq_rad_s", "q_d_rad", "dq_d_rad_s", "e_rad", "tau_nm")
#: Per-leg gains, in the order the control kernel gives them.
GAIN_FIELDS: Final = GAIN_NAMES
#: Fields of a timing message after ``cycle`` and ``t_ns``, before the state.
TIMING_FIELDS: Final = ("lateness_ns", "compute_ns", "end_to_end_ns", "overruns",
                        "skipped_periods")
#: The daemon's states by value (the timing message's constants, the counters' state).
STATE_NAMES: Final = tuple(s.name for s in sorted(DaemonState, key=int))

# -- the per-cycle ring record ------------------------------------------------------------

#: The leading int64 fields of a cycle record (written in one assignment).
CYCLE_INT_FIELDS: Final = ("seq", "cycle", "t_ns", *TIMING_FIELDS, "state")
#: The float arrays of a cycle record after the integers: five per joint, the gains per leg,
#: laid out as the daemon's sample block (one copy writes them all).
CYCLE_ARRAY_FIELDS: Final = SAMPLE_ARRAYS


def cycle_dtype(n_joints: int, n_legs: int) -> np.dtype[Any]:
    """The per-cycle ring record: :data:`CYCLE_INT_FIELDS` (int64), then the float arrays of
    one cycle (joints in the scenario's order, gains per leg in :data:`GAIN_FIELDS` order)."""
    return np.dtype([
        ("seq", "<u8"), *((name, "<i8") for name in CYCLE_INT_FIELDS[1:]),
        *((name, "<f8", (n_joints,)) for name in CYCLE_ARRAY_FIELDS[:-1]),
        ("gains", "<f8", (n_legs, len(GAIN_FIELDS))),
    ])


# -- the event ring record ------------------------------------------------------------------

#: Bytes of payload one event slot carries (longer JSON payloads are cut, and say so).
EVENT_PAYLOAD_BYTES: Final = 984

EVENT_DTYPE: Final = np.dtype([
    ("seq", "<u8"), ("kind", "<i8"), ("cycle", "<i8"), ("t_ns", "<i8"), ("length", "<i8"),
    ("data", "u1", (EVENT_PAYLOAD_BYTES,)),
])


class EventKind(enum.IntEnum):
    """What an event record carries (its ``kind``)."""

    STATE_CHANGE = 1  #: JSON ``{"state", "why"}``
    FAULT = 2  #: JSON ``{"reason", "message"}``
    COUNTERS = 3  #: binary int64, :func:`counters_record`


def event_json(payload: dict[str, Any]) -> bytes:
    """A JSON event payload that fits a slot: ``why`` and ``message`` cut if need be, and
    ``"truncated": true`` then."""
    data = json.dumps(payload, allow_nan=False).encode()
    if len(data) <= EVENT_PAYLOAD_BYTES:
        return data
    payload = {**payload, "truncated": True}
    for key in ("why", "message"):
        if key in payload:
            payload[key] = str(payload[key])[: EVENT_PAYLOAD_BYTES // 2]
    return json.dumps(payload).encode()[:EVENT_PAYLOAD_BYTES]


@dataclasses.dataclass(frozen=True, slots=True)
class Counters:
    """A frame-counter snapshot as the worker reads it back (:func:`parse_counters`)."""

    state: str
    ring_dropped: int
    events_dropped: int
    #: per leg name: COUNTER_FIELDS -> count
    legs: dict[str, dict[str, int]]
    #: CAUSES -> late cycles (empty in lock-step)
    late_cycles_by_cause: dict[str, int]


def counters_record(state: int, ring_dropped: int, events_dropped: int,
                    legs: Sequence[Sequence[int]], late_by_cause: Sequence[int]) -> bytes:
    """A counters event's payload, binary (JSON would cost the loop 20 us): int64 [state,
    ring drops, event drops, leg 0's counters in :data:`COUNTER_FIELDS` order, leg 1's, ...,
    late cycles by cause in :data:`CAUSES` order (real time only)]."""
    vals = [state, ring_dropped, events_dropped]
    for leg in legs:
        vals += leg
    vals += late_by_cause
    return np.array(vals, dtype="<i8").tobytes()


def parse_counters(data: bytes, leg_names: Sequence[str]) -> Counters:
    """Read :func:`counters_record` back, for legs ``leg_names`` in the run's order."""
    vals = np.frombuffer(data, dtype="<i8").tolist()
    k = len(COUNTER_FIELDS)
    state = STATE_NAMES[vals[0]] if 0 <= vals[0] < len(STATE_NAMES) else str(vals[0])
    legs = {name: dict(zip(COUNTER_FIELDS, vals[3 + i * k: 3 + (i + 1) * k], strict=True))
            for i, name in enumerate(leg_names) if len(vals) >= 3 + (i + 1) * k}
    late = vals[3 + len(leg_names) * k:]
    by_cause = dict(zip(CAUSES, late, strict=True)) if len(late) == len(CAUSES) else {}
    return Counters(state, vals[1], vals[2], legs, by_cause)


# -- the worker pipe --------------------------------------------------------------------------

_LEN: Final = struct.Struct("<Q")  # the byte count of a frame, before it


def frame(data: bytes) -> bytes:
    """``data`` length-prefixed (uint64 little-endian), as the worker's spec on its stdin."""
    return _LEN.pack(len(data)) + data


def read_frame(stream: IO[bytes]) -> bytes | None:
    """One :func:`frame` from ``stream``; None at end of file or on a short read."""
    head = stream.read(_LEN.size)
    if len(head) != _LEN.size:
        return None
    (n,) = _LEN.unpack(head)
    data = stream.read(n)
    return data if len(data) == n else None


class PipeKind(enum.IntEnum):
    """What a line from the worker on its stdout says."""

    READY = 1  #: body: pid, notes, listen, record, foxglove URL
    ERROR = 2  #: body: one line, or a traceback
    DONE = 3  #: body: the worker's final statistics


def pipe_line(kind: PipeKind, body: Any) -> bytes:
    """One message from the worker: a JSON line ``{"kind": <PipeKind name>, "body": ...}``."""
    return json.dumps({"kind": kind.name, "body": body}, default=str).encode() + b"\n"


def parse_pipe_line(line: bytes) -> tuple[PipeKind, Any]:
    """Read :func:`pipe_line` back; ValueError if it is not one."""
    try:
        msg = json.loads(line)
        return PipeKind[msg["kind"]], msg.get("body")
    except (KeyError, TypeError) as err:
        raise ValueError(f"not a worker message: {line[:200]!r}") from err


# -- the run's description ------------------------------------------------------------------

def run_meta(cfg: RobotConfig, scenario: Scenario, *, lockstep: bool) -> dict[str, Any]:
    """The run's description (:data:`META_RUN`), read by the worker, the live server and
    ``report``."""
    from tdarc_hil import __version__

    c = cfg.controller
    return {
        "robot": cfg.name,
        "period_s": cfg.period_s,
        "lockstep": lockstep,
        "joint_names": list(cfg.joint_names),
        "legs": [{"name": leg.name, "channel": leg.channel, "controller": leg.controller.value,
                  "joints": [j.name for j in leg.joints]} for leg in cfg.legs],
        "controller": {"mbar": c.mbar, "kp": c.kp, "kd": c.kd, "q": c.q_lyap, "eps": c.eps,
                       "alpha": c.alpha, "gamma": list(c.gamma),
                       "beta_lower": list(c.beta_lower), "beta_init": list(c.beta_init),
                       "accel_cutoff_hz": c.accel_cutoff_hz,
                       "adaptive_units": c.adaptive_units.value, "deadzone": c.deadzone,
                       "leakage": list(c.leakage),
                       # JSON has no inf: null is "no upper bound"
                       "beta_max": [b if math.isfinite(b) else None for b in c.beta_max],
                       "c_max": c.c_max if math.isfinite(c.c_max) else None},
        "plant": dataclasses.asdict(cfg.plant),
        "scenario": scenario_to_dict(scenario),
        "counter_fields": list(COUNTER_FIELDS),
        "torque_scale": cfg.safety.torque_scale,
        "started_unix_ns": time.time_ns(),
        "tdarc_hil_version": __version__,
    }


def scenario_to_dict(sc: Scenario) -> dict[str, Any]:
    """The run's scenario as a scenario file's document
    (:meth:`~tdarc_hil.model.scenario.Scenario.to_document`), JSON-able."""
    return sc.to_document()


def scenario_from_dict(d: dict[str, Any], *, source: str = "<recording>",
                       joints: JointTable | None = None) -> Scenario:
    """A recorded scenario, validated by the scenario file's reader
    (:meth:`~tdarc_hil.model.scenario.Scenario.from_record`; the form of older recordings too).

    ``joints``: the recorded robot's joint table (the metadata's ``legs``), against which the
    scenario's targets resolve; None: the shipped robot's.

    Raises
    ------
    ConfigError
        A key is missing, mistyped or out of range (``source`` names the recording).
    """
    from tdarc_hil.model.scenario import Scenario

    return Scenario.from_record(d, source=source, joints=joints)
