"""The fused control kernel: one leg's estimation, control law and safety limits in one call.

:class:`LegKernel` computes, sample for sample, what the daemon's reference chain computes::

    JointController.update(q, None, q_d, dq_d, ddq_d, dt)   # estimation + control_step
    -> finiteness check -> limit_torque(limits, tau, q, dq) -> times torque_scale
    -> JointController.applied

(:mod:`tdarc_hil.control.estimation`, :func:`tdarc_hil.control.laws.control_step`,
:func:`tdarc_hil.control.safety.limit_torque`), but on plain Python floats in one pass per
joint: the reference spends most of its time in numpy's per-call overhead on 3-element arrays
(about 40 calls per leg and sample), not in the few dozen floating-point operations of a sample. The
reference stays the definition; ``tests/test_kernel.py`` holds the kernel to it (1e-12
relative) over random states, every branch of (33) and (49), the dead zone, leakage and
projection, saturation and the envelopes. Measured (``benchmarks/kernel_speed.py``): see the
README's benchmark table.

Nothing is allocated per call but the returned list of torques; the state is Python floats
and lists updated in place.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

from tdarc_hil.base.errors import ParameterError
from tdarc_hil.control.estimation import lowpass_gain
from tdarc_hil.control.laws import AT_LOWER, AT_UPPER, INSIDE, Branch
from tdarc_hil.control.safety import JointLimits
from tdarc_hil.model.params import ControllerKind, ControlParams

__all__ = ["LegKernel"]

_TDC, _ARTDC, _TDARC = 0, 1, 2
_KINDS = {ControllerKind.TDC: _TDC, ControllerKind.ARTDC: _ARTDC, ControllerKind.TDARC: _TDARC}


def _product(rows: list[list[float]], x: list[float]) -> list[float]:
    """``rows @ x``, each row summed in order."""
    out = []
    for row in rows:
        acc = 0.0
        for m, xi in zip(row, x, strict=True):
            acc += m * xi
        out.append(acc)
    return out


def _sparse(rows: list[list[float]]) -> list[list[tuple[int, float]]]:
    """Each row's nonzero entries ``(column, value)``, in column order."""
    return [[(j, m) for j, m in enumerate(row) if m != 0.0] for row in rows]


def _sparse_product(rows: list[list[tuple[int, float]]], x: list[float]) -> list[float]:
    """``_product`` over the nonzero entries only: the same sums when every ``x`` is finite
    (a term ``0 * x`` adds a signed zero, which leaves a sum begun at +0.0 unchanged)."""
    out = []
    for row in rows:
        acc = 0.0
        for j, m in row:
            acc += m * x[j]
        out.append(acc)
    return out


def _where(value: float, lower: float, upper: float) -> int:
    return AT_UPPER if value >= upper else (AT_LOWER if value <= lower else INSIDE)


class LegKernel:
    """Estimation, control law and safety limits of one leg, on floats.

    Parameters
    ----------
    params:
        The control law (:meth:`~tdarc_hil.model.params.ControlParams.build`).
    limits:
        The leg's joint limits (torque saturation and envelopes).
    index:
        Where the leg's joints sit in the robot-wide desired-state lists :meth:`step` gets.
    velocity_cutoff_hz, accel_cutoff_hz:
        The estimator's low-pass filters, as :class:`~tdarc_hil.control.estimation.DelayEstimator`.
    torque_scale:
        ``[safety] torque_scale`` (0 < X <= 1): the torque after the limits times X, which is
        also what the estimation is told was applied.
    """

    __slots__ = (
        "_a",
        "_accel_cutoff_hz",
        "_alpha",
        "_btp",
        "_btp_sparse",
        "_c_max",
        "_dq_max",
        "_eps",
        "_ga",
        "_gains_dt",
        "_gamma0",
        "_gamma1",
        "_gv",
        "_hi",
        "_index",
        "_kd",
        "_kd_full",
        "_kind",
        "_kp",
        "_kp_full",
        "_leak0",
        "_leak1",
        "_lo",
        "_lower0",
        "_lower1",
        "_mbar",
        "_n",
        "_q_prev",
        "_s",
        "_scale",
        "_tau_max",
        "_torque_scale",
        "_upper0",
        "_upper1",
        "_v",
        "_velocity_cutoff_hz",
        "at_bound",
        "beta0",
        "beta1",
        "branch",
        "c",
        "c_at_max",
        "deadzone",
        "has_s_prev",
        "params",
        "raw_tau",
        "s_norm",
        "samples",
        "tau_applied",
        "xi_norm",
    )

    def __init__(self, params: ControlParams, limits: JointLimits,
                 index: Sequence[int] | None = None, *, velocity_cutoff_hz: float = 0.0,
                 accel_cutoff_hz: float = 0.0, torque_scale: float = 1.0) -> None:
        n = params.n
        if len(limits.names) != n:
            raise ParameterError(f"limits for {len(limits.names)} joints, controller has {n}")
        for name, value in (("velocity_cutoff_hz", velocity_cutoff_hz),
                            ("accel_cutoff_hz", accel_cutoff_hz)):
            if not math.isfinite(value) or value < 0.0:
                raise ParameterError(f"{name} = {value!r} must be finite and >= 0 (0 = off)")
        if not (math.isfinite(torque_scale) and 0.0 < torque_scale <= 1.0):
            raise ParameterError(f"torque_scale = {torque_scale!r} must be in (0, 1]")
        self.params = params
        self._torque_scale = float(torque_scale)
        self._n = n
        self._index = tuple(range(n)) if index is None else tuple(index)
        if len(self._index) != n:
            raise ParameterError(f"index {self._index} has {len(self._index)} joints, not {n}")
        self._kind = _KINDS[params.kind]
        self._velocity_cutoff_hz = float(velocity_cutoff_hz)
        self._accel_cutoff_hz = float(accel_cutoff_hz)
        self._gains_dt = math.nan
        self._gv = self._ga = 1.0
        # KP, KD: their diagonals where diagonal (the cheap product), full rows otherwise
        self._kp_full, self._kd_full = params.kp_diag is None, params.kd_diag is None
        self._kp: list[Any] = (params.kp if params.kp_diag is None else params.kp_diag).tolist()
        self._kd: list[Any] = (params.kd if params.kd_diag is None else params.kd_diag).tolist()
        self._mbar = params.mbar.tolist()
        self._btp = params.btp.tolist()
        self._btp_sparse = _sparse(self._btp)  # B^T P of diagonal gains: 2 of 2n per row
        self._scale = params.error_scale
        self._alpha = params.alpha
        self._eps = params.eps
        self._gamma0, self._gamma1 = params.gamma.tolist()
        self._lower0, self._lower1 = params.beta_lower.tolist()
        self._upper0, self._upper1 = params.beta_max.tolist()
        self._leak0, self._leak1 = params.leakage.tolist()
        self.deadzone = params.deadzone
        self._c_max = params.c_max
        self.c_at_max = False
        self._tau_max = limits.tau_max_nm.tolist()
        self._lo = limits.q_min_rad.tolist()
        self._hi = limits.q_max_rad.tolist()
        self._dq_max = limits.dq_max_rad_s.tolist()
        self._q_prev = [0.0] * n
        self._v = [0.0] * n
        self._a = [0.0] * n
        self._s = [0.0] * n
        self.tau_applied = [0.0] * n
        self.raw_tau = [0.0] * n
        self.samples = 0
        self.beta0, self.beta1 = params.beta_init.tolist()
        self.c = self.s_norm = self.xi_norm = 0.0
        self.has_s_prev = False
        self.branch = Branch.NONE
        self.at_bound = self._initial_bounds()

    def _initial_bounds(self) -> list[int]:
        if self._kind == _TDC:
            return [INSIDE, INSIDE]
        b0 = _where(self.beta0, self._lower0, self._upper0)
        b1 = INSIDE if self._kind == _ARTDC else _where(self.beta1, self._lower1, self._upper1)
        return [b0, b1]

    @property
    def ready(self) -> bool:
        """True once the law runs (the estimator has three samples)."""
        return self.samples >= 3

    @property
    def velocity(self) -> list[float]:
        """The estimator's velocity (rad/s), as :attr:`DelayEstimator.velocity`."""
        return self._v

    @property
    def accel_delayed(self) -> list[float]:
        """The estimate of ``qdd_L`` (rad/s^2), as :attr:`DelayEstimator.accel_delayed`."""
        return self._a

    @property
    def gains(self) -> tuple[float, float, float, float, float, float]:
        """beta0_hat, beta1_hat, c, ||s||, ||xi|| of the last sample and ``at_upper`` (bit 0:
        beta0_hat or ARTDC's c on beta_max, bit 1: beta1_hat on beta_max, bit 2: c on c_max),
        as :data:`tdarc_hil.analysis.record.GAIN_NAMES` (the daemon's telemetry)."""
        bound = self.at_bound
        at_upper = ((bound[0] == AT_UPPER) + 2 * (bound[1] == AT_UPPER)
                    + 4 * self.c_at_max)
        return (self.beta0, self.beta1, self.c, self.s_norm, self.xi_norm, float(at_upper))

    def reset(self) -> None:
        """Back to the initial gains, no ``s`` and no estimation history, ``tau_L`` = 0."""
        n = self._n
        self.samples = 0
        self._v[:] = [0.0] * n
        self._a[:] = [0.0] * n
        self._s[:] = [0.0] * n
        self.tau_applied[:] = [0.0] * n
        self.beta0, self.beta1 = self.params.beta_init.tolist()
        self.c = self.s_norm = self.xi_norm = 0.0
        self.has_s_prev = False
        self.branch = Branch.NONE
        self.at_bound[:] = self._initial_bounds()
        self.c_at_max = False

    # -- one sample -------------------------------------------------------------------------

    def step(self, q: Sequence[float], dq: Sequence[float], q_d: Sequence[float],
             dq_d: Sequence[float], ddq_d: Sequence[float], dt_s: float) -> list[float] | None:
        """The torque to command for this sample, saturated and enveloped; also kept as
        ``tau_L`` of the next sample.

        ``q`` and ``dq`` are the leg's measured positions and velocities (``dq`` only for the
        envelopes: the law's ``de`` uses the estimator's velocity, as the daemon's reference
        chain does); ``q_d``, ``dq_d``, ``ddq_d`` are robot-wide, read at the kernel's
        ``index``. Returns None, with nothing applied, when the law's torque is not finite
        (or so large that its sum overflows): :attr:`raw_tau` then holds it.
        """
        n = self._n
        raw = self.raw_tau
        if self._estimate(q, dt_s):
            self._law(q, q_d, dq_d, ddq_d, dt_s, raw)
        else:
            raw[:] = self.tau_applied
        total = 0.0
        for x in raw:
            total += x
        if not math.isfinite(total):
            return None
        tau_max, lo, hi, dq_max = self._tau_max, self._lo, self._hi, self._dq_max
        out = [0.0] * n
        for i in range(n):
            t = raw[i]
            m = tau_max[i]
            t = m if t > m else t
            t = -m if t < -m else t
            qi, dqi, dm = q[i], dq[i], dq_max[i]
            if not (lo[i] < qi < hi[i] and -dm < dqi < dm):
                if (qi >= hi[i] or dqi >= dm) and t > 0.0:
                    t = 0.0
                if (qi <= lo[i] or dqi <= -dm) and t < 0.0:
                    t = 0.0
            out[i] = t
        if self._torque_scale != 1.0:
            scale = self._torque_scale
            out = [t * scale for t in out]
        self.tau_applied[:] = out
        return out

    def _estimate(self, q: Sequence[float], dt_s: float) -> bool:
        """:meth:`DelayEstimator.update`; True when the law may run (``qdd_L`` exists)."""
        samples = self.samples
        q_prev, v, a = self._q_prev, self._v, self._a
        n = self._n
        if samples == 0:
            q_prev[:] = q
            self.samples = 1
            return False
        if not dt_s > 0.0:
            raise ParameterError(f"estimator sample interval dt_s = {dt_s!r} must be > 0")
        if samples == 1:
            for i in range(n):
                v[i] = (q[i] - q_prev[i]) / dt_s
            q_prev[:] = q
            self.samples = 2
            return False
        if dt_s != self._gains_dt:  # the same period every sample, mostly
            self._gains_dt = dt_s
            self._gv = lowpass_gain(dt_s, self._velocity_cutoff_hz)
            self._ga = lowpass_gain(dt_s, self._accel_cutoff_hz)
        gv = self._gv
        ga = self._ga if samples > 2 else 1.0
        for i in range(n):
            raw_v = (q[i] - q_prev[i]) / dt_s
            v_prev = v[i]
            vi = raw_v if gv >= 1.0 else v_prev + (raw_v - v_prev) * gv
            v[i] = vi
            raw_a = (vi - v_prev) / dt_s
            a[i] = raw_a if ga >= 1.0 else a[i] + (raw_a - a[i]) * ga
        q_prev[:] = q
        self.samples = 3
        return True

    def _pd(self, e: list[float], de: list[float], ddq_d: Sequence[float],
            u: list[float]) -> None:
        """``u = KP e + KD de + ddq_d`` (the diagonals' products where KP and KD are)."""
        n, index = self._n, self._index
        if self._kp_full or self._kd_full:
            pe = _product(self._kp, e) if self._kp_full else [
                k * x for k, x in zip(self._kp, e, strict=True)]
            pd = _product(self._kd, de) if self._kd_full else [
                k * x for k, x in zip(self._kd, de, strict=True)]
            for i in range(n):
                u[i] = pe[i] + pd[i] + ddq_d[index[i]]
        else:
            kp, kd = self._kp, self._kd
            for i in range(n):
                u[i] = kp[i] * e[i] + kd[i] * de[i] + ddq_d[index[i]]

    def _law(self, q: Sequence[float], q_d: Sequence[float], dq_d: Sequence[float],
             ddq_d: Sequence[float], dt_s: float, u: list[float]) -> None:
        """:func:`control_step` for this sample into ``u``."""
        n, index, v = self._n, self._index, self._v
        e = [q_d[j] - qi for j, qi in zip(index, q, strict=True)]
        de = [dq_d[j] - vi for j, vi in zip(index, v, strict=True)]
        self._pd(e, de, ddq_d, u)
        a, mbar, tau_l = self._a, self._mbar, self.tau_applied
        if self._kind == _TDC:
            for i in range(n):
                u[i] = (u[i] - a[i]) * mbar[i] + tau_l[i]
            return
        scale = self._scale
        xi = [x * scale for x in e]
        xi += [x * scale for x in de]
        xx = 0.0
        for x in xi:
            xx += x * x
        s = (_sparse_product(self._btp_sparse, xi) if math.isfinite(xx)
             else _product(self._btp, xi))
        ss = 0.0
        for x in s:
            ss += x * x
        s_norm = math.sqrt(ss)
        xi_norm = math.sqrt(xx)
        self.s_norm, self.xi_norm = s_norm, xi_norm
        if self.has_s_prev:
            if self._kind == _TDARC:
                self._adapt_tdarc(s, self._s, dt_s)
            else:
                self._adapt_artdc(self._s, dt_s)
        else:
            self.branch = Branch.NONE
            self.c = (self.beta0 + self.beta1 * xi_norm if self._kind == _TDARC
                      else self.beta0)
            self.has_s_prev = True
        self.c_at_max = self.c > self._c_max
        if self.c_at_max:
            self.c = self._c_max
        self._s = s
        gain = self._alpha * self.c / math.sqrt(s_norm * s_norm + self._eps)
        for i in range(n):
            u[i] = (u[i] + s[i] * gain - a[i]) * mbar[i] + tau_l[i]

    def _adapt_tdarc(self, s: list[float], s_prev: list[float], dt_s: float) -> None:
        """Eq. (33) as :func:`tdarc_hil.control.laws._adapt_tdarc`."""
        s_norm = self.s_norm
        lower0, lower1, upper0, upper1 = self._lower0, self._lower1, self._upper0, self._upper1
        b0, b1 = self.beta0, self.beta1
        if s_norm < self.deadzone:
            self.branch = Branch.HOLD
        else:
            dot = 0.0
            for x, y in zip(s, s_prev, strict=True):
                dot += x * y
            ds_positive = s_norm * s_norm - dot > 0.0
            rate0 = self._gamma0 * s_norm
            rate1 = self._gamma1 * self.xi_norm * s_norm
            leak0 = self._leak0 * (b0 - lower0)
            leak1 = self._leak1 * (b1 - lower1)
            if b0 <= lower0 or b1 <= lower1 or ds_positive:
                self.branch = Branch.INCREASE
                n0 = b0 + dt_s * (rate0 - leak0)
                n1 = b1 + dt_s * (rate1 - leak1)
            else:
                self.branch = Branch.DECREASE
                n0 = b0 - dt_s * (rate0 + leak0)
                n1 = b1 - dt_s * (rate1 + leak1)
            b0 = min(upper0, max(lower0, n0))
            b1 = min(upper1, max(lower1, n1))
            self.beta0, self.beta1 = b0, b1
            self.at_bound[0] = _where(b0, lower0, upper0)
            self.at_bound[1] = _where(b1, lower1, upper1)
        self.c = b0 + b1 * self.xi_norm

    def _adapt_artdc(self, s_prev: list[float], dt_s: float) -> None:
        """Eq. (49) as :func:`tdarc_hil.control.laws._adapt_artdc`."""
        c, lower, upper = self.beta0, self._lower0, self._upper0
        s_norm = self.s_norm
        if s_norm < self.deadzone:
            self.branch = Branch.HOLD
        else:
            rate = self._gamma0 * s_norm
            leak = self._leak0 * (c - lower)
            pp = 0.0
            for x in s_prev:
                pp += x * x
            if c <= lower or s_norm - math.sqrt(pp) > 0.0:
                self.branch = Branch.INCREASE
                c_new = c + dt_s * (rate - leak)
            else:
                self.branch = Branch.DECREASE
                c_new = c - dt_s * (rate + leak)
            self.beta0 = min(upper, max(lower, c_new))
            self.at_bound[0] = _where(self.beta0, lower, upper)
        self.c = self.beta0
