"""Time-delay-estimation inputs: velocity and delayed acceleration from sampled positions.

Conventional TDC, ARTDC and TDARC all need ``qdd_L``, the acceleration one period ago. On a
robot only encoder positions are measured, so it is estimated by backward differences over the
*measured* sample intervals::

    v_k = (q_k - q_{k-1}) / dt_k            velocity at t_k - dt_k / 2
    a_k = (v_k - v_{k-1}) / dt_k            acceleration near t_{k-1}, i.e. qdd_L

each optionally smoothed by a first-order low-pass filter whose cut-off is a parameter (0 turns
it off). The estimate is valid from the third sample on; :attr:`DelayEstimator.ready` says so,
and the caller must not apply the control law before that (see
:class:`tdarc_hil.control.laws.JointController`).
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from tdarc_hil.base.errors import ParameterError

FloatArray = NDArray[np.float64]


def lowpass_gain(dt_s: float, cutoff_hz: float) -> float:
    """Return the smoothing gain of a first-order low-pass filter for one step of ``dt_s``.

    The filter is ``y += g * (x - y)`` with ``g = dt / (dt + 1 / (2 pi fc))``; a cut-off of 0
    means no filtering (``g = 1``).
    """
    if cutoff_hz <= 0.0:
        return 1.0
    return dt_s / (dt_s + 1.0 / (2.0 * math.pi * cutoff_hz))


class DelayEstimator:
    """Velocity and delayed acceleration of ``n`` joints from their sampled positions.

    Parameters
    ----------
    n : int
        Number of joints.
    velocity_cutoff_hz, accel_cutoff_hz : float
        Cut-off frequencies of the low-pass filters on the velocity and acceleration
        estimates; 0 disables a filter.
    """

    __slots__ = (
        "_a",
        "_accel_cutoff_hz",
        "_q_prev",
        "_scratch",
        "_v",
        "_v_prev",
        "_velocity_cutoff_hz",
        "n",
        "samples",
    )

    def __init__(self, n: int, velocity_cutoff_hz: float = 0.0, accel_cutoff_hz: float = 0.0):
        for name, value in (
            ("velocity_cutoff_hz", velocity_cutoff_hz),
            ("accel_cutoff_hz", accel_cutoff_hz),
        ):
            if not math.isfinite(value) or value < 0.0:
                raise ParameterError(f"{name} = {value!r} must be finite and >= 0 (0 = off)")
        self.n = n
        self._velocity_cutoff_hz = velocity_cutoff_hz
        self._accel_cutoff_hz = accel_cutoff_hz
        self._q_prev = np.zeros(n)
        self._v = np.zeros(n)
        self._v_prev = np.zeros(n)
        self._a = np.zeros(n)
        self._scratch = np.zeros(n)
        self.samples = 0

    @property
    def ready(self) -> bool:
        """True once an acceleration estimate exists (three or more samples)."""
        return self.samples >= 3

    @property
    def velocity(self) -> FloatArray:
        """Latest velocity estimate in rad/s (zero before the second sample)."""
        return self._v

    @property
    def accel_delayed(self) -> FloatArray:
        """Latest estimate of ``qdd_L`` in rad/s^2 (zero before :attr:`ready`)."""
        return self._a

    def reset(self) -> None:
        """Forget all history: the next sample is treated as the first."""
        self.samples = 0
        self._v.fill(0.0)
        self._v_prev.fill(0.0)
        self._a.fill(0.0)

    def update(self, q_rad: FloatArray, dt_s: float) -> bool:
        """Take one position sample taken ``dt_s`` after the previous one; return :attr:`ready`.

        ``dt_s`` is ignored for the very first sample.
        """
        if self.samples == 0:
            self._q_prev[:] = q_rad
            self.samples = 1
            return False
        if not dt_s > 0.0:
            raise ParameterError(f"estimator sample interval dt_s = {dt_s!r} must be > 0")
        raw = self._scratch
        np.subtract(q_rad, self._q_prev, out=raw)
        raw /= dt_s
        self._q_prev[:] = q_rad
        self._v_prev[:] = self._v
        if self.samples == 1:
            self._v[:] = raw
            self.samples = 2
            return False
        _smooth(self._v, raw, lowpass_gain(dt_s, self._velocity_cutoff_hz))
        np.subtract(self._v, self._v_prev, out=raw)
        raw /= dt_s
        if self.samples == 2:
            self._a[:] = raw
            self.samples = 3
            return True
        _smooth(self._a, raw, lowpass_gain(dt_s, self._accel_cutoff_hz))
        return True


def _smooth(y: FloatArray, x: FloatArray, g: float) -> None:
    """``y += g (x - y)`` in place; ``x`` is overwritten."""
    if g >= 1.0:
        y[:] = x
        return
    x -= y
    x *= g
    y += x
