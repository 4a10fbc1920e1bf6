"""The per-cycle message of the loop: one definition for the recording and for live viewers.

Every cycle the loop produces one *cycle* message (:func:`cycle_type`): the loop's timing and
state (lateness, compute, end-to-end, overruns, skipped periods), and per leg its joints (per
joint: measured and desired position and velocity, tracking error, commanded torque) and its
adaptation (the adaptive gains and the norms of s and xi). One message, at one log time, holds
what one cycle did: a cycle is one sample of the whole loop (the legs are read, controlled and
commanded in the same period), and every field is still a plottable value per cycle. It is a
ROS 2 message: the schema is a ``.msg`` definition (MCAP schema encoding ``ros2msg``), the
payload plain little-endian CDR (message encoding ``cdr``), which Foxglove and the ROS 2 tooling
decode natively. The message is fixed-size, so a block of cycles is encoded by numpy in one
pass: :func:`cycle_type` gives a :class:`numpy.dtype` whose bytes *are* the CDR payload (the
4-byte encapsulation header ``00 01 00 00``, then the fields; CDR aligns each field to its
size counted from after the header, which the field order satisfies but for the 2 bytes of
padding CDR puts inside each joint, written out in :data:`JOINT_DTYPE`).

Resolutions, each for a physical reason (none below what the daemon measures or commands):

- what the bus carries, as the bus carries it: the measured position ``q_urad`` (int32, the
  protocol's 1 urad LSB: the int24 of the STATE frame), the measured velocity ``dq_2mrad_s``
  (int16, 2 mrad/s) and the commanded torque ``tau_5mnm`` (int16, 5 mN m: the TORQUE frame's
  value), with the scales as constants in the schema (``RAD_PER_URAD``, ...): exact;
- the desired velocity ``dq_d_2mrad_s`` at the velocity frame's 2 mrad/s, and the tracking
  error ``e_urad`` (= q_d - q, computed in double precision and rounded) at the encoder's
  1 urad: the resolution of the quantities they are compared with;
- the desired position ``q_d_rad`` float32 (7 significant digits: within 0.06 urad below
  2 rad): the one computed value the analysis needs finer than the encoder, for
  ``report``'s tracking errors (``q_d - q``; their tables print 1e-4 degree, 1.7
  urad, and a maximum taken over errors rounded to 1 urad moved that digit in 5 cells of a
  50 s S2 run's tables, where float32 q_d gives the loop's digit for digit:
  ``tests/test_report.py``);
- the adaptation (``beta0_hat``, ``beta1_hat``, ``c``, ``s_norm``, ``xi_norm``) float32 rounded
  to 8 significant bits (:func:`round_significand`; a relative error of at most 2**-9 =
  0.2 %; float32 because ROS 2 messages have no narrower float, and float32's exponent
  because these values span decades): the resolution of their effect on the commanded
  torque as the TORQUE frame carries it. The gains enter the torque through the robust
  term ``Mbar alpha c`` (``c = beta0_hat + beta1_hat ||xi||``), at most 0.31 N m at the
  shipped gains (0.037 * 4 * c_max 2.1); 0.2 % of it is 0.6 mN m, an eighth of the torque
  frame's 5 mN m step (7 bits would still be within half a step; 8 keep a margin and leave
  each value's significand in one byte). ``s_norm`` and ``xi_norm`` drive the adaptation
  and enter ``c``: relative quantities over several decades, at the same relative
  resolution. Nothing is recomputed from them: ``report``'s tables do not use them, its
  gain figures plot them (0.2 % is below a plot's line). Recordings before kept 11 bits
  (IEEE half's precision, which no physical bound asked for). ``at_upper`` (bits, 0-7) is
  exact.
- the loop's durations (``lateness_us``, ``compute_us``, ``end_to_end_us``) int32 in us,
  rounded half to even from the loop's ns: what they measure moves by microseconds from one
  cycle to the next for reasons no nanosecond records (the host's scheduler: a bare
  absolute-deadline sleep on the development VM wakes 45 us late at p50, 187 us at p99; the
  interpreter's own steps, a microsecond or more each), and a percentile of the recorded
  values is within 0.5 us of the loop's (``tdarc-hil bench`` computes its figures from the
  loop's ns, not from a file). int32 holds +-35 minutes; a longer duration (a stopped
  process) is recorded as the limit and counted as unrepresentable. In lock-step all three
  are 0.

The cycle number, the loop time ``t_ns`` (the wake-up's, exact: the MCAP log time is the
run's time base plus it) and the counters (``overruns``, ``skipped_periods``: counts since
the start, no bound) are ``int64``. In Foxglove a protocol unit is turned into SI by the path
(``tau_5mnm.@div(200)`` is N m, ``q_urad.@div(1000000)`` rad, ``e_urad.@div(1000)`` mrad).

Recordings of the earlier layouts are read through :func:`cycle_type_v3` (one message a
cycle, the timing int64 in ns), :func:`leg_state_type_v2` (state, gains
and timing on three channels; joints in protocol units, the computed values float32) and
:func:`leg_state_type_v1` (the first CDR writer: every joint value float32), with
:data:`GAINS` and :data:`TIMING`.

The field lists are :mod:`tdarc_hil.telemetry.contract`'s. Used by
:mod:`tdarc_hil.telemetry.recording` (MCAP) and :mod:`tdarc_hil.telemetry.foxglove_live`.
"""

from __future__ import annotations

import re
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Final

import numpy as np
from numpy.typing import NDArray

from drivers.protocol import SCALES
from tdarc_hil.base.errors import ConfigError
from tdarc_hil.telemetry.cdr import CDR_HEADER, CdrReader, CdrWriter
from tdarc_hil.telemetry.contract import (
    COUNTER_FIELDS,
    GAIN_FIELDS,
    JOINT_FIELDS,
    STATE_NAMES,
    TIMING_FIELDS,
)

__all__ = [
    "CDR_HEADER",
    "DQ_UNITS_PER_RAD_S",
    "FAULT_DEFINITION",
    "FAULT_TYPE",
    "GAINS",
    "GAIN_SIGNIFICANT_BITS",
    "JOINT_DTYPE",
    "JOINT_DTYPE_V2",
    "MESSAGE_ENCODING",
    "Q_URAD_PER_RAD",
    "SCHEMA_ENCODING",
    "STATE_CHANGE_DEFINITION",
    "STATE_CHANGE_TYPE",
    "STATUS_DEFINITION",
    "STATUS_TYPE",
    "TAU_UNITS_PER_NM",
    "TIMING",
    "TIMING_US",
    "MessageType",
    "cycle_type",
    "cycle_type_v3",
    "decode",
    "decode_fault",
    "decode_state_change",
    "decode_status",
    "encode_cycle",
    "encode_fault",
    "encode_state_change",
    "encode_status",
    "leg_state_type_v1",
    "leg_state_type_v2",
    "round_significand",
    "to_units",
]

SCHEMA_ENCODING: Final = "ros2msg"
MESSAGE_ENCODING: Final = "cdr"
_HEADER_U32: Final = int.from_bytes(CDR_HEADER, "little")
_SEPARATOR: Final = "=" * 80
_FIELD_NAME: Final = re.compile(r"[a-z](?:[a-z0-9]|_(?!_))*(?<!_)")

_HEAD = """int64 cycle          # loop cycle number (skips the periods an overrun skipped)
int64 t_ns           # loop time since the first cycle, ns (= the MCAP log time)"""

#: The joint sample of the first CDR recordings (every value float32), for the reader.
_JOINT_DEFINITION_V1 = """# tdarc-hil: one joint at one control cycle
float32 q_rad        # measured position
float32 dq_rad_s     # measured velocity
float32 q_d_rad      # desired position
float32 dq_d_rad_s   # desired velocity
float32 e_rad        # tracking error q_d - q (computed in double precision)
float32 tau_nm       # commanded torque, after the safety limits"""

#: Protocol units per SI unit of the joint values recorded as integers (the protocol's one
#: table, :data:`drivers.protocol.SCALES`: 1 urad, 2 mrad/s, 5 mN m; exact reciprocals).
Q_URAD_PER_RAD: Final = float(round(1 / SCALES["Position"].lsb))
DQ_UNITS_PER_RAD_S: Final = float(round(1 / SCALES["Velocity"].lsb))
TAU_UNITS_PER_NM: Final = float(round(1 / SCALES["Torque"].lsb))

#: The joint sample of the int-unit CDR recordings (state, gains, timing on three channels).
_JOINT_DEFINITION_V2 = f"""# tdarc-hil: one joint at one control cycle. q, dq and tau are in the CAN
# protocol's units, as the STATE and TORQUE frames carry them: SI = field * the constant.
float64 RAD_PER_Q_URAD={1 / Q_URAD_PER_RAD:.6f}
float64 RAD_S_PER_DQ_2MRAD_S={1 / DQ_UNITS_PER_RAD_S:.3f}
float64 NM_PER_TAU_5MNM={1 / TAU_UNITS_PER_NM:.3f}
int32 q_urad         # measured position, urad (the STATE frame's int24)
float32 q_d_rad      # desired position
float32 dq_d_rad_s   # desired velocity
float32 e_rad        # tracking error q_d - q (computed in double precision)
int16 dq_2mrad_s     # measured velocity, 2 mrad/s (the STATE frame's int16)
int16 tau_5mnm       # commanded torque after the safety limits, 5 mN m (the TORQUE frame's)"""

#: The joint sample of :data:`_JOINT_DEFINITION_V2`: no padding.
JOINT_DTYPE_V2: Final = np.dtype([("q_urad", "<i4"), ("q_d_rad", "<f4"), ("dq_d_rad_s", "<f4"),
                                  ("e_rad", "<f4"), ("dq_2mrad_s", "<i2"), ("tau_5mnm", "<i2")])

_JOINT_DEFINITION = f"""# tdarc-hil: one joint at one control cycle. Positions and the error in
# urad, velocities in 2 mrad/s, the torque in 5 mN m: the CAN protocol's units (q, dq and
# tau as the STATE and TORQUE frames carry them). SI = field * the constant.
float64 RAD_PER_URAD={1 / Q_URAD_PER_RAD:.6f}
float64 RAD_S_PER_2MRAD_S={1 / DQ_UNITS_PER_RAD_S:.3f}
float64 NM_PER_5MNM={1 / TAU_UNITS_PER_NM:.3f}
int32 q_urad         # measured position, urad (the STATE frame's int24)
float32 q_d_rad      # desired position, rad (float32: report's tracking errors are q_d - q)
int16 dq_d_2mrad_s   # desired velocity, 2 mrad/s
int32 e_urad         # tracking error q_d - q, urad (computed in double precision, rounded)
int16 dq_2mrad_s     # measured velocity, 2 mrad/s (the STATE frame's int16)
int16 tau_5mnm       # commanded torque after the safety limits, 5 mN m (the TORQUE frame's)"""

#: The joint sample's layout, 20 bytes: CDR puts 2 bytes of padding before ``e_urad`` (its
#: 4-byte alignment). The field order is the one zstd compresses best of the 720 (a fixed
#: record lets it match the bytes that did not change since the last cycle: 9 bytes a cycle
#: fewer than q, q_d, e, dq, dq_d, tau, 20 fewer than the worst; S1-slow and S2 alike).
JOINT_DTYPE: Final = np.dtype({
    "names": ["q_urad", "q_d_rad", "dq_d_2mrad_s", "e_urad", "dq_2mrad_s", "tau_5mnm"],
    "formats": ["<i4", "<f4", "<i2", "<i4", "<i2", "<i2"],
    "offsets": [0, 4, 8, 12, 16, 18], "itemsize": 20})

_GAIN_LINES = (
    "float32 beta0_hat    # adaptive gain beta0_hat",
    "float32 beta1_hat    # adaptive gain beta1_hat",
    "float32 c            # switching gain c",
    "float32 s_norm       # ||s||, the sliding variable",
    "float32 xi_norm      # ||xi||",
    "float32 at_upper     # gains on an upper bound: bit 0 beta0_hat (ARTDC: c) on beta_max,"
    " bit 1 beta1_hat on beta_max, bit 2 c on c_max; 0 none",
)

_GAINS_DEFINITION = "\n".join([
    "# tdarc-hil: one leg's adaptation at one control cycle. beta0_hat ... xi_norm are float32",
    "# rounded to 8 significant bits (0.2 %: their share of the torque within an eighth of the",
    "# TORQUE frame's 5 mN m step; tdarc_hil.telemetry.schemas)",
    *_GAIN_LINES,
])

#: The gains' definition in the recordings with the timing in ns (11 significant bits).
_GAINS_DEFINITION_V3 = "\n".join([
    "# tdarc-hil: one leg's adaptation at one control cycle. beta0_hat ... xi_norm are float32",
    "# rounded to 11 significant bits (IEEE half's precision, 0.05 %; tdarc_hil.telemetry.schemas)",
    *_GAIN_LINES,
])

#: Significant bits the adaptation keeps (the float32 significand has 24): see the module
#: docstring (the gains' share of the torque within an eighth of the TORQUE frame's step).
GAIN_SIGNIFICANT_BITS: Final = 8


@dataclass(frozen=True)
class MessageType:
    """A fixed-size ROS 2 message: its name, its ``.msg`` definition, its CDR layout."""

    name: str  #: ROS 2 type name, ``tdarc/msg/...``
    definition: str  #: the ``ros2msg`` schema text (with its nested types)
    dtype: np.dtype[Any]  #: packed layout of one CDR payload, header included

    @property
    def size(self) -> int:
        """Bytes of one payload."""
        return int(self.dtype.itemsize)

    @property
    def schema_data(self) -> bytes:
        return self.definition.encode()


def _check_field(name: str, what: str) -> None:
    if not _FIELD_NAME.fullmatch(name):
        raise ConfigError(f"{what} {name!r} cannot name a ROS 2 message field: use lower-case"
                          " letters, digits and single underscores, starting with a letter")


def _camel(name: str) -> str:
    return "".join(part.capitalize() for part in name.split("_"))


_TIMING_LINES = (
    "int64 lateness_ns    # wake-up minus deadline",
    "int64 compute_ns     # replies in to torque frames out",
    "int64 end_to_end_ns  # SYNC sent to torque frames sent",
    "int64 overruns       # overruns so far",
    "int64 skipped_periods  # periods skipped so far",
)
#: The cycle message's loop timing: the counters (int64), then the durations in us (int32).
_CYCLE_TIMING_LINES = (
    "int64 overruns       # overruns so far",
    "int64 skipped_periods  # periods skipped so far",
    "int32 lateness_us    # wake-up minus deadline, us (rounded from the loop's ns)",
    "int32 compute_us     # replies in to torque frames out, us",
    "int32 end_to_end_us  # SYNC sent to torque frames sent, us",
)
#: The ring record's durations (ns) as the cycle message's fields (us).
TIMING_US: Final = {"lateness_ns": "lateness_us", "compute_ns": "compute_us",
                    "end_to_end_ns": "end_to_end_us"}
_COUNTERS: Final = ("overruns", "skipped_periods")
_STATE_LINE = "uint8 state          # the daemon's state (the constants above)"
#: The cycle message's own fields, which no leg may be named as.
_CYCLE_FIELDS: Final = ("cycle", "t_ns", *_COUNTERS, *TIMING_US.values(), "state")
_CYCLE_FIELDS_V3: Final = ("cycle", "t_ns", *TIMING_FIELDS, "state")


def cycle_type(legs: Sequence[tuple[str, Sequence[str]]]) -> MessageType:
    """The cycle message of a robot with ``legs`` (``(leg, joints)`` in order): the loop's
    timing (the counters int64, the durations int32 in us), then per leg its joints (one
    nested JointSample each) and its gains, then the daemon's state.

    Raises
    ------
    ConfigError
        A leg or joint name cannot name a ROS 2 message field, or a leg is named as one of
        the cycle's own fields.
    """
    return _cycle_type(legs, _CYCLE_TIMING_LINES, [
        *((name, "<i8") for name in _COUNTERS),
        *((name, "<i4") for name in TIMING_US.values())], _CYCLE_FIELDS, _GAINS_DEFINITION)


def cycle_type_v3(legs: Sequence[tuple[str, Sequence[str]]]) -> MessageType:
    """The cycle message of the recordings made before the timing was in us (every timing
    field int64, the durations in ns; the gains to 11 significant bits), for the reader."""
    return _cycle_type(legs, _TIMING_LINES, [(name, "<i8") for name in TIMING_FIELDS],
                       _CYCLE_FIELDS_V3, _GAINS_DEFINITION_V3)


def _cycle_type(legs: Sequence[tuple[str, Sequence[str]]], timing_lines: Sequence[str],
                timing_dtype: list[tuple[str, str]], own: Sequence[str],
                gains_definition: str) -> MessageType:
    for leg, joints in legs:
        _check_field(leg, "leg name")
        if leg in own:
            raise ConfigError(f"leg name {leg!r} is a field of the cycle message: name the leg"
                              f" otherwise than {', '.join(own)}")
        for joint in joints:
            _check_field(joint, "joint name")
    sections = []
    for leg, joints in legs:
        camel = _camel(leg)
        sections += [
            _SEPARATOR, f"MSG: tdarc/{camel}Leg",
            f"tdarc/{camel}LegJoints joints", "tdarc/Gains gains",
            _SEPARATOR, f"MSG: tdarc/{camel}LegJoints",
            *(f"tdarc/JointSample {j}" for j in joints),
        ]
    definition = "\n".join([
        "# tdarc-hil: the robot at one control cycle: the loop's timing and state, and per leg",
        "# its joints and its adaptation",
        *(f"uint8 {name}={value}" for value, name in enumerate(STATE_NAMES)),
        _HEAD,
        *timing_lines,
        *(f"tdarc/{_camel(leg)}Leg {leg}" for leg, _ in legs),
        _STATE_LINE,
        *sections,
        _SEPARATOR, "MSG: tdarc/Gains", gains_definition,
        _SEPARATOR, "MSG: tdarc/JointSample", _JOINT_DEFINITION,
        "",
    ])
    dtype = np.dtype([
        ("header", "<u4"), ("cycle", "<i8"), ("t_ns", "<i8"), *timing_dtype,
        *((leg, [("joints", JOINT_DTYPE, (len(joints),)),
                 ("gains", "<f4", (len(GAIN_FIELDS),))]) for leg, joints in legs),
        ("state", "u1"),
    ])
    return MessageType("tdarc/msg/Cycle", definition, dtype)


def leg_state_type_v2(leg: str, joints: Sequence[str]) -> MessageType:
    """The state message of the int-unit CDR recordings (a channel per leg beside
    :data:`GAINS` and :data:`TIMING`), for the reader."""
    return _leg_state_type(leg, joints, "tdarc/JointSample", _JOINT_DEFINITION_V2,
                           JOINT_DTYPE_V2, ())


def leg_state_type_v1(leg: str, joints: Sequence[str]) -> MessageType:
    """The state message of the first CDR recordings (every joint value float32, in
    :data:`~tdarc_hil.telemetry.contract.JOINT_FIELDS` order), for the reader."""
    return _leg_state_type(leg, joints, "tdarc/JointSample", _JOINT_DEFINITION_V1,
                           np.dtype("<f4"), (len(JOINT_FIELDS),))


def _leg_state_type(leg: str, joints: Sequence[str], joint_type: str, joint_definition: str,
                    joint_dtype: np.dtype[Any], joint_shape: tuple[int, ...]) -> MessageType:
    _check_field(leg, "leg name")
    for joint in joints:
        _check_field(joint, "joint name")
    camel = _camel(leg)
    joints_type = f"tdarc/{camel}LegJoints"
    definition = "\n".join([
        f"# tdarc-hil: the {leg} leg's joints at one control cycle",
        _HEAD,
        f"{joints_type} joints",
        _SEPARATOR,
        f"MSG: {joints_type}",
        *(f"{joint_type} {j}" for j in joints),
        _SEPARATOR,
        f"MSG: {joint_type}",
        joint_definition,
        "",
    ])
    dtype = np.dtype([("header", "<u4"), ("cycle", "<i8"), ("t_ns", "<i8"),
                      ("joints", joint_dtype, (len(joints), *joint_shape))])
    return MessageType(f"tdarc/msg/{camel}LegState", definition, dtype)


GAINS: Final = MessageType(
    "tdarc/msg/Gains",
    "\n".join([
        "# tdarc-hil: one leg's adaptive gains at one control cycle",
        _HEAD,
        *_GAIN_LINES,
        "",
    ]),
    np.dtype([("header", "<u4"), ("cycle", "<i8"), ("t_ns", "<i8"),
              ("gains", "<f4", (len(GAIN_FIELDS),))]),
)

TIMING: Final = MessageType(
    "tdarc/msg/Timing",
    "\n".join([
        "# tdarc-hil: the loop's timing and state at one control cycle",
        *(f"uint8 {name}={value}" for value, name in enumerate(STATE_NAMES)),
        _HEAD,
        *_TIMING_LINES,
        _STATE_LINE,
        "",
    ]),
    np.dtype([("header", "<u4"), ("cycle", "<i8"), ("t_ns", "<i8"),
              ("timing", "<i8", (len(TIMING_FIELDS),)), ("state", "u1")]),
)


def to_units(values: NDArray[np.float64], per_unit: float, dtype: str
             ) -> tuple[NDArray[Any], int]:
    """``values`` in a protocol unit (``values * per_unit`` rounded half to even, as the
    protocol's encoder does) as integers of ``dtype``, and how many could not be: a
    non-finite value, or one beyond the type's range, becomes the nearest limit (0 for NaN).
    The daemon's values always fit (its q and dq are decoded from frames, its torque is
    finite and within the torque frame's range or it faults); the count tells otherwise."""
    raw = np.rint(values * per_unit)
    info = np.iinfo(dtype)
    with np.errstate(invalid="ignore"):
        ok = (raw >= info.min) & (raw <= info.max)  # False for NaN
    bad = int(raw.size - np.count_nonzero(ok))
    if bad:
        raw = np.clip(np.nan_to_num(raw, nan=0.0), info.min, info.max)
    return raw.astype(dtype), bad


def round_significand(values: NDArray[Any], bits: int) -> NDArray[np.float32]:
    """``values`` as float32 rounded to ``bits`` significant bits (of float32's 24), to nearest,
    ties to even; zeros, infinities and NaN stay as they are, a value that rounds beyond
    float32's range becomes infinite (as float32 rounding does)."""
    out = np.asarray(values, dtype=np.float32).copy()
    drop = 24 - bits
    if drop <= 0:
        return out
    u = out.view(np.uint32)
    finite = np.isfinite(out)
    lsb = (u >> np.uint32(drop)) & np.uint32(1)
    rounded = ((u + np.uint32((1 << (drop - 1)) - 1) + lsb) >> np.uint32(drop)) << np.uint32(drop)
    u[finite] = rounded[finite]
    return out


def encode_cycle(mtype: MessageType, recs: NDArray[Any],
                 legs: Sequence[Sequence[int]]) -> tuple[NDArray[Any], int]:
    """Cycle payloads (:func:`cycle_type`) for a block of ring records (``cycle_dtype``), one
    per row, and the number of values that the recorded units could not hold
    (:func:`to_units`: joint values, and durations beyond int32's us).

    ``legs`` gives, per leg of ``mtype`` in order, its joints' indexes in the records' joint
    order.
    """
    out = np.zeros(recs.shape[0], dtype=mtype.dtype)  # CDR's padding bytes: zero
    out["header"] = _HEADER_U32
    for name in ("cycle", "t_ns", *_COUNTERS, "state"):
        out[name] = recs[name]
    bad = 0
    for ns, us in TIMING_US.items():
        # ns / 1000 is exact to the half (a tie is x.5 exactly): rounded half to even
        out[us], n = to_units(recs[ns] / 1000.0, 1.0, "<i4")
        bad += n
    names = mtype.dtype.names or ()
    first_leg = names.index("state") - len(legs)
    q_all, q_d_all, tau_all = recs["q"], recs["q_d"], recs["tau"]
    dq_all, dq_d_all = recs["dq"], recs["dq_d"]
    gains = round_significand(recs["gains"], GAIN_SIGNIFICANT_BITS)  # at_upper (0-7): exact
    for li, idx in enumerate(legs):
        leg = out[names[first_leg + li]]
        j = leg["joints"]
        q, q_d = q_all[:, idx], q_d_all[:, idx]
        j["q_urad"], n_q = to_units(q, Q_URAD_PER_RAD, "<i4")
        j["q_d_rad"] = q_d
        j["e_urad"], n_e = to_units(q_d - q, Q_URAD_PER_RAD, "<i4")
        j["dq_2mrad_s"], n_dq = to_units(dq_all[:, idx], DQ_UNITS_PER_RAD_S, "<i2")
        j["dq_d_2mrad_s"], n_dq_d = to_units(dq_d_all[:, idx], DQ_UNITS_PER_RAD_S, "<i2")
        j["tau_5mnm"], n_tau = to_units(tau_all[:, idx], TAU_UNITS_PER_NM, "<i2")
        leg["gains"] = gains[:, li, :]
        bad += n_q + n_e + n_dq + n_dq_d + n_tau
    return out, bad


def decode(mtype: MessageType, payloads: Sequence[bytes]) -> NDArray[Any]:
    """Payloads of one type back into a structured array (a damaged one raises ValueError)."""
    size = mtype.size
    bad = [len(p) for p in payloads if len(p) != size]
    if bad:
        raise ValueError(f"{mtype.name}: a payload of {bad[0]} bytes, expected {size}")
    out = np.frombuffer(b"".join(payloads), dtype=mtype.dtype)
    if out.size and not (out["header"] == _HEADER_U32).all():
        raise ValueError(f"{mtype.name}: a payload is not little-endian CDR")
    return out


# -- the rare messages: state changes, faults, status (variable size, field by field) ------

_STATE_CONSTANTS = tuple(f"uint8 {name}={value}" for value, name in enumerate(STATE_NAMES))

#: ``/tdarc/<robot>/state_changes``: one message a change of the daemon's state.
STATE_CHANGE_DEFINITION: Final = "\n".join([
    "# tdarc-hil: a change of the daemon's state",
    *_STATE_CONSTANTS,
    _HEAD,
    "uint8 state          # the daemon's new state (the constants above)",
    "string why           # why it changed",
    "",
])

#: ``/tdarc/<robot>/faults``: one message a fault.
FAULT_DEFINITION: Final = "\n".join([
    "# tdarc-hil: a fault of the daemon (it disarms the robot)",
    _HEAD,
    "string reason        # the fault's kind: STALE_FEEDBACK, BOARD_FAULT, OVERRUNS, ...",
    "string message       # what happened: the object, the value, the limit, a hint",
    "",
])

#: ``/tdarc/<robot>/status``: the frame counters, 10 times a second.
STATUS_DEFINITION: Final = "\n".join([
    "# tdarc-hil: the daemon's state and frame counters, and the telemetry ring's drops",
    *_STATE_CONSTANTS,
    _HEAD,
    "uint8 state          # the daemon's state (the constants above)",
    "int64 ring_dropped   # cycles the telemetry ring refused (its worker behind)",
    "int64 events_dropped  # events the telemetry ring refused",
    "tdarc/LegCounters[] legs  # per leg, its frame counters",
    "string[] late_causes  # likely causes of late cycles (real time only; empty in lock-step)",
    "int64[] late_cycles  # cycles late by 1 ms or more, per cause in late_causes",
    _SEPARATOR,
    "MSG: tdarc/LegCounters",
    "string leg           # the leg's name",
    *(f"int64 {name}" for name in COUNTER_FIELDS),
    "",
])

#: The ROS 2 types of the rare channels (schema name, definition).
STATE_CHANGE_TYPE: Final = ("tdarc/msg/StateChange", STATE_CHANGE_DEFINITION)
FAULT_TYPE: Final = ("tdarc/msg/Fault", FAULT_DEFINITION)
STATUS_TYPE: Final = ("tdarc/msg/Status", STATUS_DEFINITION)


def _state_value(state: str) -> int:
    try:
        return STATE_NAMES.index(state)
    except ValueError:
        raise ValueError(f"daemon state {state!r} is none of {', '.join(STATE_NAMES)}") from None


def _state_name(value: int, what: str) -> str:
    if not 0 <= value < len(STATE_NAMES):
        raise ValueError(f"{what}: state {value}, expected 0 to {len(STATE_NAMES) - 1}")
    return STATE_NAMES[value]


def _head(w: CdrWriter, cycle: int, t_ns: int) -> None:
    w.int64(cycle)
    w.int64(t_ns)


def encode_state_change(cycle: int, t_ns: int, state: str, why: str) -> bytes:
    """A :data:`STATE_CHANGE_DEFINITION` payload."""
    w = CdrWriter()
    _head(w, cycle, t_ns)
    w.uint8(_state_value(state))
    w.string(why)
    return w.payload()


def decode_state_change(data: bytes, what: str) -> dict[str, Any]:
    """``{"cycle", "t_ns", "state", "why"}`` of a state-change payload (ValueError if bad)."""
    r = CdrReader(data, what)
    out = {"cycle": r.int64(), "t_ns": r.int64(), "state": _state_name(r.uint8(), what),
           "why": r.string()}
    r.end()
    return out


def encode_fault(cycle: int, t_ns: int, reason: str, message: str) -> bytes:
    """A :data:`FAULT_DEFINITION` payload."""
    w = CdrWriter()
    _head(w, cycle, t_ns)
    w.string(reason)
    w.string(message)
    return w.payload()


def decode_fault(data: bytes, what: str) -> dict[str, Any]:
    """``{"cycle", "t_ns", "reason", "message"}`` of a fault payload (ValueError if bad)."""
    r = CdrReader(data, what)
    out = {"cycle": r.int64(), "t_ns": r.int64(), "reason": r.string(), "message": r.string()}
    r.end()
    return out


def encode_status(cycle: int, t_ns: int, body: dict[str, Any]) -> bytes:
    """A :data:`STATUS_DEFINITION` payload from the worker's status ``body`` (``state``,
    ``legs`` ``{leg: {"counters": {COUNTER_FIELDS...}}}``, ``ring_dropped``,
    ``events_dropped``, ``late_cycles_by_cause``); a counter it lacks is 0."""
    w = CdrWriter()
    _head(w, cycle, t_ns)
    w.uint8(_state_value(str(body["state"])))
    w.int64(int(body.get("ring_dropped", 0)))
    w.int64(int(body.get("events_dropped", 0)))
    legs: dict[str, Any] = body.get("legs", {})
    w.count(len(legs))
    for leg, item in legs.items():
        w.string(leg)
        counters = item.get("counters", {})
        for name in COUNTER_FIELDS:
            w.int64(int(counters.get(name, 0)))
    late: dict[str, int] = body.get("late_cycles_by_cause") or {}
    w.count(len(late))
    for cause in late:
        w.string(cause)
    w.count(len(late))
    for n in late.values():
        w.int64(int(n))
    return w.payload()


def decode_status(data: bytes, what: str) -> dict[str, Any]:
    """A status payload as the worker's body was (``cycle``, ``t_ns``, ``state``, ``legs``,
    ``ring_dropped``, ``events_dropped``, ``late_cycles_by_cause``); ValueError if bad."""
    r = CdrReader(data, what)
    out: dict[str, Any] = {"cycle": r.int64(), "t_ns": r.int64(),
                           "state": _state_name(r.uint8(), what), "ring_dropped": r.int64(),
                           "events_dropped": r.int64()}
    legs: dict[str, Any] = {}
    for _ in range(r.count()):
        leg = r.string()
        legs[leg] = {"counters": {name: r.int64() for name in COUNTER_FIELDS}}
    out["legs"] = legs
    causes = [r.string() for _ in range(r.count())]
    counts = [r.int64() for _ in range(r.count())]
    if len(causes) != len(counts):
        raise ValueError(f"{what}: {len(causes)} late causes, {len(counts)} counts")
    out["late_cycles_by_cause"] = dict(zip(causes, counts, strict=True))
    r.end()
    return out
