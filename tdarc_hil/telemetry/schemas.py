"""The per-cycle messages of the loop: one definition for the recording and for live viewers.

Every cycle the loop produces, per leg, a *state* message (per joint: measured and desired
position and velocity, tracking error, commanded torque) and a *gains* message (the adaptive
gains and the norms of s and xi), and once a *timing* message (state machine, lateness,
compute, end-to-end, overruns). They are ROS 2 messages: the schema is a ``.msg`` definition
(MCAP schema encoding ``ros2msg``), the payload plain little-endian CDR (message encoding
``cdr``), which Foxglove and the ROS 2 tooling decode natively. Every message is fixed-size, so
a block of cycles is encoded by numpy in one pass: :func:`leg_state_type` and friends give a
packed :class:`numpy.dtype` whose bytes *are* the CDR payload (the 4-byte encapsulation header
``00 01 00 00``, then the fields; CDR aligns each field to its size counted from after the
header, which the field order here satisfies without padding).

What the bus carries is recorded as the bus carries it: the measured position ``q_urad``
(int32, the protocol's 1 urad LSB: the int24 of the STATE frame), the measured velocity
``dq_2mrad_s`` (int16, 2 mrad/s) and the commanded torque ``tau_5mnm`` (int16, 5 mN m: the
TORQUE frame's value), with the scales as constants in the schema (``RAD_PER_Q_URAD``, ...):
exact, and a third of the bytes of float32 (whose low mantissa bits zstd cannot compress).
What the daemon computes is ``float32`` (7 significant digits): the desired position and
velocity and the tracking error ``e_rad``, computed in double precision before it is rounded,
so it keeps 7 significant digits of itself, not of q. Integers (cycle, loop time, timing) are
``int64``. In Foxglove a protocol unit is turned into SI by the path
(``tau_5mnm.@div(200)`` is N m, ``q_urad.@div(1000000)`` rad, ``e_rad.@degrees`` degrees).

Recordings of the first CDR writer (every joint value float32: ``q_rad``, ``dq_rad_s``, ...,
``tau_nm``) are read through :func:`leg_state_type_v1`.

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
from tdarc_hil.telemetry.contract import GAIN_FIELDS, JOINT_FIELDS, STATE_NAMES, TIMING_FIELDS

__all__ = [
    "CDR_HEADER",
    "DQ_UNITS_PER_RAD_S",
    "GAINS",
    "JOINT_DTYPE",
    "MESSAGE_ENCODING",
    "Q_URAD_PER_RAD",
    "SCHEMA_ENCODING",
    "TAU_UNITS_PER_NM",
    "TIMING",
    "MessageType",
    "decode",
    "encode_gains",
    "encode_leg_state",
    "encode_timing",
    "leg_state_type",
    "leg_state_type_v1",
    "to_units",
]

SCHEMA_ENCODING: Final = "ros2msg"
MESSAGE_ENCODING: Final = "cdr"
#: CDR encapsulation: representation CDR_LE (0x0001, big-endian on the wire), options 0.
CDR_HEADER: Final = b"\x00\x01\x00\x00"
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

_JOINT_DEFINITION = f"""# tdarc-hil: one joint at one control cycle. q, dq and tau are in the CAN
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

#: The joint sample's layout: no padding (CDR aligns each field to its size).
JOINT_DTYPE: Final = np.dtype([("q_urad", "<i4"), ("q_d_rad", "<f4"), ("dq_d_rad_s", "<f4"),
                               ("e_rad", "<f4"), ("dq_2mrad_s", "<i2"), ("tau_5mnm", "<i2")])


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


def leg_state_type(leg: str, joints: Sequence[str]) -> MessageType:
    """The state message of a leg with ``joints`` (one nested JointSample per joint)."""
    return _leg_state_type(leg, joints, "tdarc/JointSample", _JOINT_DEFINITION,
                           JOINT_DTYPE, ())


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
    camel = "".join(part.capitalize() for part in leg.split("_"))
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
        "float32 beta0_hat    # adaptive gain beta0_hat",
        "float32 beta1_hat    # adaptive gain beta1_hat",
        "float32 c            # switching gain c",
        "float32 s_norm       # ||s||, the sliding variable",
        "float32 xi_norm      # ||xi||",
        "float32 at_upper     # gains on an upper bound: bit 0 beta0_hat (ARTDC: c) on beta_max,"
        " bit 1 beta1_hat on beta_max, bit 2 c on c_max; 0 none",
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
        "int64 lateness_ns    # wake-up minus deadline",
        "int64 compute_ns     # replies in to torque frames out",
        "int64 end_to_end_ns  # SYNC sent to torque frames sent",
        "int64 overruns       # overruns so far",
        "int64 skipped_periods  # periods skipped so far",
        "uint8 state          # the daemon's state (the constants above)",
        "",
    ]),
    np.dtype([("header", "<u4"), ("cycle", "<i8"), ("t_ns", "<i8"),
              ("timing", "<i8", (len(TIMING_FIELDS),)), ("state", "u1")]),
)


def _blank(mtype: MessageType, recs: NDArray[Any]) -> NDArray[Any]:
    out = np.empty(recs.shape[0], dtype=mtype.dtype)
    out["header"] = _HEADER_U32
    out["cycle"] = recs["cycle"]
    out["t_ns"] = recs["t_ns"]
    return out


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


def encode_leg_state(mtype: MessageType, recs: NDArray[Any],
                     idx: Sequence[int] | slice) -> tuple[NDArray[Any], int]:
    """State payloads of one leg for a block of ring records (``cycle_dtype``), one per row,
    and the number of values that the protocol units could not hold (:func:`to_units`).

    ``idx`` selects the leg's joints in the records' joint order.
    """
    out = _blank(mtype, recs)
    j = out["joints"]
    q, q_d = recs["q"][:, idx], recs["q_d"][:, idx]
    j["q_urad"], bad_q = to_units(q, Q_URAD_PER_RAD, "<i4")
    j["dq_2mrad_s"], bad_dq = to_units(recs["dq"][:, idx], DQ_UNITS_PER_RAD_S, "<i2")
    j["tau_5mnm"], bad_tau = to_units(recs["tau"][:, idx], TAU_UNITS_PER_NM, "<i2")
    j["q_d_rad"] = q_d
    j["dq_d_rad_s"] = recs["dq_d"][:, idx]
    j["e_rad"] = q_d - q
    return out, bad_q + bad_dq + bad_tau


def encode_gains(recs: NDArray[Any], leg: int) -> NDArray[Any]:
    """Gains payloads of leg number ``leg`` for a block of ring records."""
    out = _blank(GAINS, recs)
    out["gains"] = recs["gains"][:, leg, :]
    return out


def encode_timing(recs: NDArray[Any]) -> NDArray[Any]:
    """Timing payloads for a block of ring records."""
    out = _blank(TIMING, recs)
    t = out["timing"]
    for k, name in enumerate(TIMING_FIELDS):
        t[:, k] = recs[name]
    out["state"] = recs["state"]
    return out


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
