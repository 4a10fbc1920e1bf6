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
and lists updated in place. A leg of three joints (the TORQUE frame's) with diagonal KP and
KD, the robot's case, runs :meth:`LegKernel._step3`, the same operations in the same order
unrolled on local variables: bit for bit the general path (a test holds them equal), at about
a third of its cost compiled, half of it interpreted (``benchmarks/kernel_speed.py --general``).

Compiled build. The same source, compiled by mypyc (``scripts/build_compiled.py``, which
``scripts/setup.sh`` runs where a C compiler and the Python headers exist), runs a sample in
about a quarter of the interpreted time: every float of the hot path is typed, so the
compiled code keeps it unboxed. The module is one source either way: on import it looks for
the compiled copy of itself, :data:`COMPILED_MODULE`, and uses its :class:`LegKernel` only if
the SHA-256 recorded beside it at the build is this file's (:func:`tdarc_hil.base.compiled.load`,
the rule of every compiled module; a build of another version of the source is never run);
otherwise, or with ``TDARC_KERNEL=interpreted`` in the environment, the
interpreted class below runs. :data:`IMPLEMENTATION` says which; :data:`WHY` says why (the
daemon logs it, ``bench --json`` reports it). Both do the same IEEE double operations in the
same order (the build adds ``-ffp-contract=off``, so that no multiply-add is fused);
``tests/test_kernel.py`` holds them bit for bit equal over random states and every branch.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any, Final

from tdarc_hil.base import compiled
from tdarc_hil.base.errors import ParameterError
from tdarc_hil.control import laws
from tdarc_hil.control.estimation import lowpass_gain
from tdarc_hil.control.laws import Branch
from tdarc_hil.control.safety import JointLimits
from tdarc_hil.model.params import ControllerKind, ControlParams

#: The columns of :attr:`LegKernel.gains` (a leg's row of the daemon's per-cycle gains, the
#: recorder's and the telemetry's): ``at_upper`` is 0, or which gains sit on their upper bound
#: (bit 0: beta0_hat or ARTDC's c on beta_max, bit 1: beta1_hat on beta_max, bit 2: c capped
#: at c_max), so that a gain held by a bound is seen, never silent.
GAIN_NAMES = ("beta0_hat", "beta1_hat", "c", "s_norm", "xi_norm", "at_upper")

__all__ = ["API", "COMPILED_MODULE", "IMPLEMENTATION", "WHY", "LegKernel", "interpreted"]

# the laws as Final ints (a compiled build reads them without a dictionary lookup)
_TDC: Final = 0
_ARTDC: Final = 1
_TDARC: Final = 2
_FIXED: Final = 3
# the reference's constants, bound here once (a compiled build reads them as its own)
AT_LOWER: Final = laws.AT_LOWER
INSIDE: Final = laws.INSIDE
AT_UPPER: Final = laws.AT_UPPER
_NONE: Final = Branch.NONE
_INCREASE: Final = Branch.INCREASE
_DECREASE: Final = Branch.DECREASE
_HOLD: Final = Branch.HOLD
_KINDS = {ControllerKind.TDC: _TDC, ControllerKind.ARTDC: _ARTDC, ControllerKind.TDARC: _TDARC,
          ControllerKind.FIXED: _FIXED}


def _finite(x: float) -> bool:
    """``math.isfinite(x)``: ``x - x`` is 0 for a finite ``x``, NaN for NaN and +-inf (the
    same test as one float operation, which a compiled build does without a call)."""
    return x - x == 0.0


def _floats(values: Any) -> list[float]:
    """A numpy vector (or any sequence of numbers) as a list of Python floats."""
    return [float(x) for x in values]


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


def _limit(t: float, m: float, q: float, dq: float, lo: float, hi: float, dm: float) -> float:
    """One joint's torque ``t`` saturated to ``+-m``, without the component that pushes
    further out at or beyond a position limit ``lo``/``hi`` or the velocity limit ``dm``."""
    t = m if t > m else t
    t = -m if t < -m else t
    if not (lo < q < hi and -dm < dq < dm):
        if (q >= hi or dq >= dm) and t > 0.0:
            t = 0.0
        if (q <= lo or dq <= -dm) and t < 0.0:
            t = 0.0
    return t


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
        "_beta_init",
        "_btp",
        "_btp_sparse",
        "_c_fixed",
        "_c_max",
        "_dq_max",
        "_eps",
        "_fast3",
        "_ga",
        "_gains_dt",
        "_gamma0",
        "_gamma1",
        "_gv",
        "_hi",
        "_i0",
        "_i1",
        "_i2",
        "_index",
        "_kd",
        "_kd_full",
        "_kd_rows",
        "_kind",
        "_kp",
        "_kp_full",
        "_kp_rows",
        "_leak0",
        "_leak1",
        "_lo",
        "_lower0",
        "_lower1",
        "_mbar",
        "_n",
        "_p0",
        "_p1",
        "_p2",
        "_q_prev",
        "_s",
        "_scale",
        "_tau_max",
        "_torque_scale",
        "_upper0",
        "_upper1",
        "_v",
        "_velocity_cutoff_hz",
        "_w0",
        "_w1",
        "_w2",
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

    def __init__(self, params: ControlParams, limits: JointLimits,  # noqa: PLR0915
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
        self._velocity_cutoff_hz, self._accel_cutoff_hz = (float(velocity_cutoff_hz),
                                                           float(accel_cutoff_hz))
        self._gains_dt = math.nan
        self._gv = self._ga = 1.0
        self._kp_full, self._kd_full = params.kp_diag is None, params.kd_diag is None
        # KP, KD: their diagonals where diagonal (the cheap product), full rows otherwise
        self._kp: list[float] = [] if params.kp_diag is None else _floats(params.kp_diag)
        self._kd: list[float] = [] if params.kd_diag is None else _floats(params.kd_diag)
        self._kp_rows = [_floats(row) for row in params.kp] if self._kp_full else []
        self._kd_rows = [_floats(row) for row in params.kd] if self._kd_full else []
        self._mbar = _floats(params.mbar)
        self._btp = [_floats(row) for row in params.btp]
        self._btp_sparse = _sparse(self._btp)  # B^T P of diagonal gains: 2 of 2n per row
        #: a leg of three joints (the TORQUE frame's) with diagonal KP, KD and B^T P row r
        #: nonzero at columns r and r + 3 only: :meth:`_step3`, the same operations unrolled
        self._fast3 = (n == 3 and not self._kp_full and not self._kd_full and all(
            [j for j, _ in row] == [r, r + 3] for r, row in enumerate(self._btp_sparse)))
        # :meth:`_step3`'s constants as scalars: the joints' places, B^T P's two nonzero
        # entries of each row (column r of e, r + 3 of de)
        self._i0, self._i1, self._i2 = self._index if n == 3 else (0, 0, 0)
        p0 = w0 = p1 = w1 = p2 = w2 = 0.0
        if self._fast3:
            (_, p0), (_, w0) = self._btp_sparse[0]
            (_, p1), (_, w1) = self._btp_sparse[1]
            (_, p2), (_, w2) = self._btp_sparse[2]
        self._p0, self._w0, self._p1, self._w1, self._p2, self._w2 = p0, w0, p1, w1, p2, w2
        self._scale = float(params.error_scale)
        self._alpha = float(params.alpha)
        self._eps = float(params.eps)
        self._gamma0, self._gamma1 = _floats(params.gamma)
        self._lower0, self._lower1 = _floats(params.beta_lower)
        self._upper0, self._upper1 = _floats(params.beta_max)
        self._leak0, self._leak1 = _floats(params.leakage)
        self.deadzone = float(params.deadzone)
        self._c_max = float(params.c_max)
        self._c_fixed = float(params.c_fixed)
        self.c_at_max = False
        self._tau_max = _floats(limits.tau_max_nm)
        self._lo = _floats(limits.q_min_rad)
        self._hi = _floats(limits.q_max_rad)
        self._dq_max = _floats(limits.dq_max_rad_s)
        self._q_prev = [0.0] * n
        self._v = [0.0] * n
        self._a = [0.0] * n
        self._s = [0.0] * n
        self.tau_applied = [0.0] * n
        self.raw_tau = [0.0] * n
        self.samples = 0
        self._beta_init = _floats(params.beta_init)
        self.beta0, self.beta1 = self._beta_init
        self.c = self.s_norm = self.xi_norm = 0.0
        self.has_s_prev = False
        self.branch = _NONE
        self.at_bound = self._initial_bounds()

    def _initial_bounds(self) -> list[int]:
        if self._kind in (_TDC, _FIXED):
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
        as :data:`GAIN_NAMES` (the daemon's telemetry)."""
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
        self.beta0, self.beta1 = self._beta_init
        self.c = self.s_norm = self.xi_norm = 0.0
        self.has_s_prev = False
        self.branch = _NONE
        self.at_bound[:] = self._initial_bounds()
        self.c_at_max = False

    # -- one sample -------------------------------------------------------------------------

    def step(self, q: list[float], dq: list[float], q_d: list[float], dq_d: list[float],
             ddq_d: list[float], dt_s: float) -> list[float] | None:
        """The torque to command for this sample, saturated and enveloped; also kept as
        ``tau_L`` of the next sample.

        ``q`` and ``dq`` are the leg's measured positions and velocities (``dq`` only for the
        envelopes: the law's ``de`` uses the estimator's velocity, as the daemon's reference
        chain does); ``q_d``, ``dq_d``, ``ddq_d`` are robot-wide, read at the kernel's
        ``index``. Returns None, with nothing applied, when the law's torque is not finite
        (or so large that its sum overflows): :attr:`raw_tau` then holds it.
        """
        if self._fast3 and self.samples >= 2:
            return self._step3(q, dq, q_d, dq_d, ddq_d, dt_s)
        n = self._n
        raw = self.raw_tau
        if self._estimate(q, dt_s):
            self._law(q, q_d, dq_d, ddq_d, dt_s, raw)
        else:
            raw[:] = self.tau_applied
        total = 0.0
        for x in raw:
            total += x
        if not _finite(total):
            return None
        tau_max, lo, hi, dq_max = self._tau_max, self._lo, self._hi, self._dq_max
        out = [_limit(raw[i], tau_max[i], q[i], dq[i], lo[i], hi[i], dq_max[i])
               for i in range(n)]
        if self._torque_scale != 1.0:
            scale = self._torque_scale
            out = [t * scale for t in out]
        self.tau_applied[:] = out
        return out

    def _step3(self, q: list[float], dq: list[float], q_d: list[float],  # noqa: PLR0915
               dq_d: list[float], ddq_d: list[float], dt_s: float) -> list[float] | None:
        """:meth:`step` once the estimator has two samples, for the leg :attr:`_fast3`
        describes: :meth:`_estimate`, :meth:`_law` and the limits written out for three
        joints on local variables, operation for operation (so bit for bit) the general
        path, at about a third of its cost compiled (``tests/test_kernel.py`` holds the two
        equal)."""
        if not dt_s > 0.0:
            raise ParameterError(f"estimator sample interval dt_s = {dt_s!r} must be > 0")
        if dt_s != self._gains_dt:
            self._gains_dt = dt_s
            self._gv = lowpass_gain(dt_s, self._velocity_cutoff_hz)
            self._ga = lowpass_gain(dt_s, self._accel_cutoff_hz)
        gv = self._gv
        ga = self._ga if self.samples > 2 else 1.0
        q0, q1, q2 = q
        qp, v, a = self._q_prev, self._v, self._a
        # estimation
        vp0, vp1, vp2 = v
        a0, a1, a2 = a
        r0 = (q0 - qp[0]) / dt_s
        r1 = (q1 - qp[1]) / dt_s
        r2 = (q2 - qp[2]) / dt_s
        if gv < 1.0:
            r0 = vp0 + (r0 - vp0) * gv
            r1 = vp1 + (r1 - vp1) * gv
            r2 = vp2 + (r2 - vp2) * gv
        v0, v1, v2 = r0, r1, r2
        r0 = (v0 - vp0) / dt_s
        r1 = (v1 - vp1) / dt_s
        r2 = (v2 - vp2) / dt_s
        if ga < 1.0:
            r0 = a0 + (r0 - a0) * ga
            r1 = a1 + (r1 - a1) * ga
            r2 = a2 + (r2 - a2) * ga
        a0, a1, a2 = r0, r1, r2
        v[0], v[1], v[2] = v0, v1, v2
        a[0], a[1], a[2] = a0, a1, a2
        qp[0], qp[1], qp[2] = q0, q1, q2
        self.samples = 3
        # the law: u = KP e + KD de + ddq_d, the robust term, then Mbar (u - qdd_L) + tau_L
        i0, i1, i2 = self._i0, self._i1, self._i2
        e0, e1, e2 = q_d[i0] - q0, q_d[i1] - q1, q_d[i2] - q2
        d0, d1, d2 = dq_d[i0] - v0, dq_d[i1] - v1, dq_d[i2] - v2
        kp, kd = self._kp, self._kd
        u0 = kp[0] * e0 + kd[0] * d0 + ddq_d[i0]
        u1 = kp[1] * e1 + kd[1] * d1 + ddq_d[i1]
        u2 = kp[2] * e2 + kd[2] * d2 + ddq_d[i2]
        if self._kind != _TDC:
            sc = self._scale
            x0, x1, x2, x3, x4, x5 = e0 * sc, e1 * sc, e2 * sc, d0 * sc, d1 * sc, d2 * sc
            xx = 0.0 + x0 * x0 + x1 * x1 + x2 * x2 + x3 * x3 + x4 * x4 + x5 * x5
            if _finite(xx):
                s = [0.0 + self._p0 * x0 + self._w0 * x3, 0.0 + self._p1 * x1 + self._w1 * x4,
                     0.0 + self._p2 * x2 + self._w2 * x5]
            else:
                s = _product(self._btp, [x0, x1, x2, x3, x4, x5])
            s0, s1, s2 = s
            s_norm = math.sqrt(0.0 + s0 * s0 + s1 * s1 + s2 * s2)
            xi_norm = math.sqrt(xx)
            gain = self._adapt(s, s_norm, xi_norm, dt_s)
            u0 += s0 * gain
            u1 += s1 * gain
            u2 += s2 * gain
        mbar, tau_l = self._mbar, self.tau_applied
        u0 = (u0 - a0) * mbar[0] + tau_l[0]
        u1 = (u1 - a1) * mbar[1] + tau_l[1]
        u2 = (u2 - a2) * mbar[2] + tau_l[2]
        raw = self.raw_tau
        raw[0], raw[1], raw[2] = u0, u1, u2
        if not _finite(0.0 + u0 + u1 + u2):
            return None
        # saturation and envelopes, as :meth:`step`
        # one list at a time (a pair of lists to unpack is a tuple and two iterators compiled)
        m0, m1, m2 = self._tau_max
        lo0, lo1, lo2 = self._lo
        hi0, hi1, hi2 = self._hi
        dm0, dm1, dm2 = self._dq_max
        w0, w1, w2 = dq
        u0 = m0 if u0 > m0 else -m0 if u0 < -m0 else u0
        u1 = m1 if u1 > m1 else -m1 if u1 < -m1 else u1
        u2 = m2 if u2 > m2 else -m2 if u2 < -m2 else u2
        # inside every envelope (the common case) nothing more; else as _limit
        if not (lo0 < q0 < hi0 and -dm0 < w0 < dm0):
            u0 = _limit(u0, m0, q0, w0, lo0, hi0, dm0)
        if not (lo1 < q1 < hi1 and -dm1 < w1 < dm1):
            u1 = _limit(u1, m1, q1, w1, lo1, hi1, dm1)
        if not (lo2 < q2 < hi2 and -dm2 < w2 < dm2):
            u2 = _limit(u2, m2, q2, w2, lo2, hi2, dm2)
        out = [u0, u1, u2]
        if self._torque_scale != 1.0:
            scale = self._torque_scale
            out = [t * scale for t in out]
        self.tau_applied[:] = out
        return out

    def _estimate(self, q: list[float], dt_s: float) -> bool:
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

    def _pd(self, e: list[float], de: list[float], ddq_d: list[float], u: list[float]) -> None:
        """``u = KP e + KD de + ddq_d`` (the diagonals' products where KP and KD are)."""
        n, index = self._n, self._index
        if self._kp_full or self._kd_full:
            pe = _product(self._kp_rows, e) if self._kp_full else [
                k * x for k, x in zip(self._kp, e, strict=True)]
            pd = _product(self._kd_rows, de) if self._kd_full else [
                k * x for k, x in zip(self._kd, de, strict=True)]
            for i in range(n):
                u[i] = pe[i] + pd[i] + ddq_d[index[i]]
        else:
            kp, kd = self._kp, self._kd
            for i in range(n):
                u[i] = kp[i] * e[i] + kd[i] * de[i] + ddq_d[index[i]]

    def _law(self, q: list[float], q_d: list[float], dq_d: list[float], ddq_d: list[float],
             dt_s: float, u: list[float]) -> None:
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
        s = (_sparse_product(self._btp_sparse, xi) if _finite(xx)
             else _product(self._btp, xi))
        ss = 0.0
        for x in s:
            ss += x * x
        s_norm = math.sqrt(ss)
        xi_norm = math.sqrt(xx)
        gain = self._adapt(s, s_norm, xi_norm, dt_s)
        for i in range(n):
            u[i] = (u[i] + s[i] * gain - a[i]) * mbar[i] + tau_l[i]

    def _adapt(self, s: list[float], s_norm: float, xi_norm: float, dt_s: float) -> float:
        """The adaptive law of this sample, ``c`` capped at ``c_max``; the robust term's
        gain ``alpha c / sqrt(||s||^2 + eps)``."""
        self.s_norm, self.xi_norm = s_norm, xi_norm
        if self._kind == _FIXED:
            self.branch = _NONE
            self.c = self._c_fixed
            self.has_s_prev = True
        elif self.has_s_prev:
            if self._kind == _TDARC:
                self._adapt_tdarc(s, self._s, dt_s)
            else:
                self._adapt_artdc(self._s, dt_s)
        else:
            self.branch = _NONE
            self.c = (self.beta0 + self.beta1 * xi_norm if self._kind == _TDARC
                      else self.beta0)
            self.has_s_prev = True
        self.c_at_max = self.c > self._c_max and self._kind != _FIXED
        if self.c_at_max:
            self.c = self._c_max
        self._s = s
        return self._alpha * self.c / math.sqrt(s_norm * s_norm + self._eps)

    def _adapt_tdarc(self, s: list[float], s_prev: list[float], dt_s: float) -> None:
        """Eq. (33) as :func:`tdarc_hil.control.laws._adapt_tdarc`."""
        s_norm = self.s_norm
        lower0, lower1, upper0, upper1 = self._lower0, self._lower1, self._upper0, self._upper1
        b0, b1 = self.beta0, self.beta1
        if s_norm < self.deadzone:
            self.branch = _HOLD
        else:
            dot = 0.0
            for i in range(len(s)):
                dot += s[i] * s_prev[i]
            ds_positive = s_norm * s_norm - dot > 0.0
            rate0 = self._gamma0 * s_norm
            rate1 = self._gamma1 * self.xi_norm * s_norm
            leak0 = self._leak0 * (b0 - lower0)
            leak1 = self._leak1 * (b1 - lower1)
            if b0 <= lower0 or b1 <= lower1 or ds_positive:
                self.branch = _INCREASE
                n0 = b0 + dt_s * (rate0 - leak0)
                n1 = b1 + dt_s * (rate1 - leak1)
            else:
                self.branch = _DECREASE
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
            self.branch = _HOLD
        else:
            rate = self._gamma0 * s_norm
            leak = self._leak0 * (c - lower)
            pp = 0.0
            for x in s_prev:
                pp += x * x
            if c <= lower or s_norm - math.sqrt(pp) > 0.0:
                self.branch = _INCREASE
                c_new = c + dt_s * (rate - leak)
            else:
                self.branch = _DECREASE
                c_new = c - dt_s * (rate + leak)
            self.beta0 = min(upper, max(lower, c_new))
            self.at_bound[0] = _where(self.beta0, lower, upper)
        self.c = self.beta0


# -- the compiled build (module docstring) ---------------------------------------------------

#: The compiled copy of this source (``scripts/build_compiled.py``), beside it in the package.
COMPILED_MODULE: Final = compiled.compiled_name("tdarc_hil.control.kernel")
#: The names a compiled build replaces.
API: Final = ("LegKernel",)
#: The interpreted source's definitions of :data:`API`, whichever build the names are.
interpreted: Final = {name: globals()[name] for name in API}
#: ``"compiled"`` or ``"interpreted"``: which build :class:`LegKernel` is; and why, in one
#: line (:func:`tdarc_hil.base.compiled.adopt`; the daemon logs it, ``bench --json`` reports
#: it).
IMPLEMENTATION, WHY = compiled.adopt(globals(), API)
