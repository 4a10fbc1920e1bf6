"""The safety layer between the control law and the CAN frames: pure functions, no I/O.

Per joint, in this order:

1. every input (position, velocity) and every commanded torque must be finite; anything else
   is a fault (:func:`first_non_finite` names it) and nothing non-finite is ever framed;
2. the torque is saturated to ``+-tau_max_nm``;
3. envelopes: at or beyond a position limit, or beyond the velocity limit, the torque
   component that pushes further out is removed (the component pushing back in stays).

The result is always finite and within ``+-tau_max_nm``.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]


class JointLimitSpec(Protocol):
    """What :meth:`JointLimits.of` reads of a joint (a config's ``JointConfig``, say)."""

    @property
    def name(self) -> str: ...
    @property
    def tau_max_nm(self) -> float: ...
    @property
    def q_min_rad(self) -> float: ...
    @property
    def q_max_rad(self) -> float: ...
    @property
    def dq_max_rad_s(self) -> float: ...


@dataclass(frozen=True, slots=True)
class JointLimits:
    """The limits of ``n`` joints as arrays (built once from the robot config)."""

    names: tuple[str, ...]
    tau_max_nm: FloatArray
    q_min_rad: FloatArray
    q_max_rad: FloatArray
    dq_max_rad_s: FloatArray
    #: (q_min, q_max, dq_max) per joint as Python floats: the cheap in-range test
    inside: tuple[tuple[float, float, float], ...] = field(init=False, repr=False)

    @classmethod
    def of(cls, joints: Iterable[JointLimitSpec]) -> JointLimits:
        """The limits of ``joints`` (in their order), e.g. a leg's from the robot config."""
        js = tuple(joints)
        return cls(
            names=tuple(j.name for j in js),
            tau_max_nm=np.array([j.tau_max_nm for j in js]),
            q_min_rad=np.array([j.q_min_rad for j in js]),
            q_max_rad=np.array([j.q_max_rad for j in js]),
            dq_max_rad_s=np.array([j.dq_max_rad_s for j in js]),
        )

    def __post_init__(self) -> None:
        object.__setattr__(self, "inside", tuple(zip(
            self.q_min_rad.tolist(), self.q_max_rad.tolist(), self.dq_max_rad_s.tolist(),
            strict=True)))

    def well_inside(self, q_rad: FloatArray, dq_rad_s: FloatArray) -> bool:
        """True when every joint is strictly inside its position and velocity limits."""
        for q, dq, (lo, hi, dq_max) in zip(q_rad.tolist(), dq_rad_s.tolist(), self.inside,
                                           strict=True):
            if not (lo < q < hi and -dq_max < dq < dq_max):
                return False
        return True


def first_non_finite(names: tuple[str, ...], **arrays: FloatArray) -> str | None:
    """Describe the first non-finite entry among ``arrays`` (``"tau of r_knee = nan"``)."""
    for label, arr in arrays.items():
        if not np.all(np.isfinite(arr)):
            i = int(np.flatnonzero(~np.isfinite(arr))[0])
            return f"{label} of {names[i]} = {float(arr[i])!r}"
    return None


def limit_torque(
    limits: JointLimits, tau_nm: FloatArray, q_rad: FloatArray, dq_rad_s: FloatArray,
    out: FloatArray,
) -> FloatArray:
    """Saturate ``tau_nm`` and apply the position and velocity envelopes into ``out``.

    The inputs must be finite (check with :func:`first_non_finite` first).
    """
    np.minimum(tau_nm, limits.tau_max_nm, out=out)
    np.maximum(out, -limits.tau_max_nm, out=out)
    # The envelope costs next to nothing while every joint is well inside its limits.
    if limits.well_inside(q_rad, dq_rad_s):
        return out
    outward_pos = (q_rad >= limits.q_max_rad) | (dq_rad_s >= limits.dq_max_rad_s)
    outward_neg = (q_rad <= limits.q_min_rad) | (dq_rad_s <= -limits.dq_max_rad_s)
    np.minimum(out, 0.0, out=out, where=outward_pos)
    np.maximum(out, 0.0, out=out, where=outward_neg)
    return out
