"""The three control laws: conventional TDC, ARTDC and TDARC, for ``n`` joints at once.

All equations refer to Roy, Lee and Baldi, "A New Adaptive-Robust Design for Time Delay Control
under State-dependent Stability Condition".

Conventional TDC, eqs. (5)-(7)::

    tau = tau_L - Mbar qdd_L + Mbar (ddq_d + KD de + KP e),     e = q_d - q

TDARC, eqs. (13)-(17), (32), (33) adds an adaptive-robust term::

    tau += alpha Mbar c sig(s, eps),   sig(s, eps) = s / sqrt(||s||^2 + eps)
    s = B^T P xi,  xi = [e; de],  A^T P + P A = -Q,  A = [[0, I], [-KP, -KD]],  B = [0; I]
    c = beta0_hat + beta1_hat ||xi||
    d(beta_j_hat)/dt = +gamma_j ||xi||^j ||s||  if any beta_j_hat <= beta_lower_j or s^T ds > 0
                       -gamma_j ||xi||^j ||s||  otherwise

ARTDC, eq. (49), adapts a single gain ``c`` on the change of ``||s||``::

    dc/dt = +gamma_0 ||s||  if c <= beta_lower_0 or ||s|| - ||s_L|| > 0
            -gamma_0 ||s||  otherwise

``tdc-robust-fixed``, the baseline against which the adaptation is judged: TDC plus the same
robust term with a constant gain (no adaptive law, no bounds)::

    tau += alpha Mbar c_fixed sig(s, eps)

(``c_max`` does not apply to it: the fixed gain is its own bound.)

Safeguards and units (:meth:`ControlParams.build`; the defaults give exactly the law above):

- ``adaptive_units``: ``"rad"`` or ``"deg"``, the unit of ``e`` and ``de`` inside ``xi``, ``s``,
  ``sig`` and the adaptive laws (33), (49): both are multiplied by ``error_scale`` (1 or
  180/pi) before forming ``xi`` and ``s``. The time-delay estimation, ``Mbar``, the PD part and
  the torque stay in SI; ``alpha c sig(s, eps)`` is added to ``u`` in rad/s^2.
- ``deadzone`` ``phi`` (in the units of ``||s||``): while ``||s|| < phi`` the gains are held
  (branch ``HOLD``), so that measurement noise alone cannot drive them.
- ``leakage`` ``sigma_j`` (1/s): both branches add ``-sigma_j (beta_j_hat - beta_lower_j)`` to the
  rate, which bounds a gain by ``beta_lower_j + gamma_j sup(||xi||^j ||s||) / sigma_j``.
- ``beta_max``: the gains are projected onto ``[beta_lower_j, beta_max_j]``;
  :attr:`ControlState.at_bound` tells whether a gain sits on one of its bounds.
- ``c_max``: the switching gain used in the torque is ``min(c, c_max)``, so the robust term
  ``alpha Mbar c sig(s)`` never exceeds ``alpha Mbar c_max`` per joint whatever ``||xi||``
  does (``beta1_hat ||xi||`` is not bounded by ``beta_max`` alone);
  :attr:`ControlState.c_at_max` tells when it bites.

ARTDC uses the ``j = 0`` entries of ``leakage`` and ``beta_max`` for its single ``c``.

Discretisation (the controller runs once per sample with the measured period ``dt``):
``ds`` is the backward difference of ``s`` over ``dt``; the adaptive gains are integrated by
explicit Euler with the rate of the current sample and then used in this sample's torque; a
decreasing step that would cross a lower bound stops on it (the continuous law never goes below
it, eq. (33)), so ``beta_j_hat >= beta_lower_j`` holds at every sample.

The step function :func:`control_step` is pure apart from the state object it is handed:
no globals, no I/O, no logging. :class:`JointController` combines it with the time-delay
estimation of :mod:`tdarc_hil.control.estimation` into what the daemon runs per leg.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from tdarc_hil.base.errors import ParameterError
from tdarc_hil.control.estimation import DelayEstimator
from tdarc_hil.model.params import ControllerKind, ControlParams, FloatArray


class Branch(enum.IntEnum):
    """Which branch of the adaptive law (33) or (49) was taken in the last sample."""

    NONE = 0  # TDC, or no adaptation yet (first sample of s)
    INCREASE = 1
    DECREASE = 2
    HOLD = 3  # ||s|| inside the dead zone: gains held


#: :attr:`ControlState.at_bound` values: the gain sits on its lower bound, between, on its upper.
AT_LOWER, INSIDE, AT_UPPER = -1, 0, 1


@dataclass(slots=True)
class ControlState:
    """Mutable state of one controller: adaptive gains, ``s`` history and diagnostics."""

    beta: FloatArray  # (2,) TDARC: beta0_hat, beta1_hat; ARTDC: beta[0] is c
    s: FloatArray  # (n,) sliding variable of the last sample
    s_prev: FloatArray  # (n,)
    xi: FloatArray  # (2n,) work buffer [e; de]
    tau: FloatArray  # (n,) output torque of the last sample
    scratch: FloatArray  # (n,) work buffer
    at_bound: NDArray[np.int8]  # (2,) per gain AT_LOWER, INSIDE or AT_UPPER (ARTDC: [0] is c)
    has_s_prev: bool = False
    c: float = 0.0  # overall switching gain used in the last sample
    s_norm: float = 0.0
    xi_norm: float = 0.0
    branch: Branch = Branch.NONE
    c_at_max: bool = False  # c was capped at c_max in the last sample

    @classmethod
    def initial(cls, params: ControlParams) -> ControlState:
        n = params.n
        return cls(
            beta=params.beta_init.copy(), s=np.zeros(n), s_prev=np.zeros(n),
            xi=np.zeros(2 * n), tau=np.zeros(n), scratch=np.zeros(n),
            at_bound=_initial_bounds(params),
        )

    def reset(self, params: ControlParams) -> None:
        """Back to the initial gains and no ``s`` history (used on a fault)."""
        self.beta[:] = params.beta_init
        self.s.fill(0.0)
        self.s_prev.fill(0.0)
        self.tau.fill(0.0)
        self.has_s_prev = False
        self.c = 0.0
        self.s_norm = 0.0
        self.xi_norm = 0.0
        self.branch = Branch.NONE
        self.at_bound[:] = _initial_bounds(params)
        self.c_at_max = False

    @property
    def upper_bound_hit(self) -> bool:
        """True while a gain sits on its ``beta_max`` or ``c`` on ``c_max``."""
        return bool(self.at_bound[0] == AT_UPPER or self.at_bound[1] == AT_UPPER
                    or self.c_at_max)


def _where(value: float, lower: float, upper: float) -> int:
    return AT_UPPER if value >= upper else (AT_LOWER if value <= lower else INSIDE)


def _initial_bounds(params: ControlParams) -> NDArray[np.int8]:
    """Where the initial gains sit (TDC has none; ARTDC only ``c``)."""
    out = np.zeros(2, dtype=np.int8)
    if params.kind.adaptive:
        for j in range(1 if params.kind is ControllerKind.ARTDC else 2):
            out[j] = _where(params.beta_init[j], params.beta_lower[j], params.beta_max[j])
    return out


def _adapt_tdarc(params: ControlParams, st: ControlState, dt_s: float) -> None:
    """Eq. (33), explicit Euler over ``dt_s``, with the dead zone, leakage and projection."""
    beta, lower, upper = st.beta, params.beta_lower, params.beta_max
    if st.s_norm < params.deadzone:
        st.branch = Branch.HOLD
    else:
        # s^T ds > 0 with ds = (s - s_L) / dt, dt > 0
        ds_positive = st.s_norm * st.s_norm - float(np.dot(st.s, st.s_prev)) > 0.0
        rate0 = params.gamma[0] * st.s_norm
        rate1 = params.gamma[1] * st.xi_norm * st.s_norm
        leak0 = params.leakage[0] * (beta[0] - lower[0])
        leak1 = params.leakage[1] * (beta[1] - lower[1])
        if beta[0] <= lower[0] or beta[1] <= lower[1] or ds_positive:
            st.branch = Branch.INCREASE
            b0 = beta[0] + dt_s * (rate0 - leak0)
            b1 = beta[1] + dt_s * (rate1 - leak1)
        else:
            st.branch = Branch.DECREASE
            b0 = beta[0] - dt_s * (rate0 + leak0)
            b1 = beta[1] - dt_s * (rate1 + leak1)
        beta[0] = min(upper[0], max(lower[0], b0))
        beta[1] = min(upper[1], max(lower[1], b1))
        st.at_bound[0] = _where(beta[0], lower[0], upper[0])
        st.at_bound[1] = _where(beta[1], lower[1], upper[1])
    st.c = beta[0] + beta[1] * st.xi_norm


def _adapt_artdc(params: ControlParams, st: ControlState, dt_s: float) -> None:
    """Eq. (49), explicit Euler over ``dt_s``, with the dead zone, leakage and projection."""
    c, lower, upper = st.beta[0], params.beta_lower[0], params.beta_max[0]
    if st.s_norm < params.deadzone:
        st.branch = Branch.HOLD
    else:
        rate = params.gamma[0] * st.s_norm
        leak = params.leakage[0] * (c - lower)
        s_prev_norm = math.sqrt(float(np.dot(st.s_prev, st.s_prev)))
        if c <= lower or st.s_norm - s_prev_norm > 0.0:
            st.branch = Branch.INCREASE
            c_new = c + dt_s * (rate - leak)
        else:
            st.branch = Branch.DECREASE
            c_new = c - dt_s * (rate + leak)
        st.beta[0] = min(upper, max(lower, c_new))
        st.at_bound[0] = _where(st.beta[0], lower, upper)
    st.c = float(st.beta[0])


def control_step(
    params: ControlParams,
    st: ControlState,
    e: FloatArray,
    de: FloatArray,
    ddq_d: FloatArray,
    qdd_delayed: FloatArray,
    tau_delayed: FloatArray,
    dt_s: float,
) -> FloatArray:
    """One sample of the control law chosen by ``params.kind``; returns ``st.tau``.

    Parameters
    ----------
    e, de : (n,) arrays
        Tracking error ``q_d - q`` (rad) and its rate (rad/s); inside ``xi`` and ``s`` they are
        scaled by ``params.error_scale``.
    ddq_d : (n,) array
        Desired acceleration (rad/s^2).
    qdd_delayed : (n,) array
        ``qdd_L``, the estimated acceleration one period ago (rad/s^2).
    tau_delayed : (n,) array
        ``tau_L``, the torque actually applied in the previous period (N m).
    dt_s : float
        Measured period since the previous sample (s), > 0.

    The returned array is the state's own buffer: copy it to keep it past the next call.
    """
    n = params.n
    # Desired dynamics injection and TDE: tau = tau_L - Mbar qdd_L + Mbar u0.
    u, tmp = st.tau, st.scratch
    if params.kp_diag is not None:
        np.multiply(params.kp_diag, e, out=u)
    else:
        np.matmul(params.kp, e, out=u)
    if params.kd_diag is not None:
        np.multiply(params.kd_diag, de, out=tmp)
    else:
        np.matmul(params.kd, de, out=tmp)
    u += tmp
    u += ddq_d
    if params.kind is not ControllerKind.TDC:
        xi = st.xi
        np.multiply(e, params.error_scale, out=xi[:n])
        np.multiply(de, params.error_scale, out=xi[n:])
        st.s_prev[:] = st.s
        np.matmul(params.btp, xi, out=st.s)
        st.s_norm = math.sqrt(float(np.dot(st.s, st.s)))
        st.xi_norm = math.sqrt(float(np.dot(xi, xi)))
        if params.kind is ControllerKind.FIXED:
            st.branch = Branch.NONE
            st.c = params.c_fixed
            st.has_s_prev = True
        elif st.has_s_prev:
            if params.kind is ControllerKind.TDARC:
                _adapt_tdarc(params, st, dt_s)
            else:
                _adapt_artdc(params, st, dt_s)
        else:
            # First sample: no ds yet, so no adaptation; use the initial gains.
            st.branch = Branch.NONE
            st.c = (
                st.beta[0] + st.beta[1] * st.xi_norm
                if params.kind is ControllerKind.TDARC
                else float(st.beta[0])
            )
            st.has_s_prev = True
        # the cap bounds an adapted gain; a fixed one is its own bound
        st.c_at_max = st.c > params.c_max and params.kind is not ControllerKind.FIXED
        if st.c_at_max:
            st.c = params.c_max
        # Delta u = alpha c sig(s, eps)
        np.multiply(st.s, params.alpha * st.c / math.sqrt(st.s_norm * st.s_norm + params.eps),
                    out=tmp)
        u += tmp
    u -= qdd_delayed
    u *= params.mbar
    u += tau_delayed
    return u


class JointController:
    """A control law together with its time-delay estimation: what runs per leg.

    Each sample, :meth:`update` takes the measured positions (and the velocity used for the
    error, measured or estimated), the desired state and the measured period, and returns the
    torque to command. After the safety layer, :meth:`applied` must be told the torque that was
    actually sent, which becomes ``tau_L`` of the next sample.

    Before the estimator has the history for ``qdd_L`` (the first two samples after start or
    :meth:`reset`) the law is not evaluated: the command is the last applied torque (zero after
    a reset), so there is no torque kick from an empty history.
    """

    __slots__ = ("_de", "_e", "_tau_applied", "estimator", "params", "state")

    def __init__(self, params: ControlParams, estimator: DelayEstimator | None = None):
        self.params = params
        self.state = ControlState.initial(params)
        self.estimator = estimator if estimator is not None else DelayEstimator(params.n)
        if self.estimator.n != params.n:
            raise ParameterError(
                f"estimator has {self.estimator.n} joints, controller has {params.n}"
            )
        self._tau_applied = np.zeros(params.n)
        self._e = np.zeros(params.n)
        self._de = np.zeros(params.n)

    @property
    def ready(self) -> bool:
        """True once the control law is running (delay-estimation history exists)."""
        return self.estimator.ready

    @property
    def tau_applied(self) -> FloatArray:
        """``tau_L``: the torque applied in the previous period."""
        return self._tau_applied

    def reset(self) -> None:
        """Forget adaptive gains, ``s`` history, estimation history and ``tau_L``."""
        self.state.reset(self.params)
        self.estimator.reset()
        self._tau_applied.fill(0.0)

    def update(
        self,
        q_rad: FloatArray,
        dq_rad_s: FloatArray | None,
        q_d: FloatArray,
        dq_d: FloatArray,
        ddq_d: FloatArray,
        dt_s: float,
    ) -> FloatArray:
        """Return the commanded torque for this sample (the state's buffer; copy to keep).

        ``dq_rad_s`` is the velocity for the error ``de``; ``None`` uses the estimator's
        backward-difference velocity.
        """
        est = self.estimator
        est.update(q_rad, dt_s)
        if not est.ready:
            self.state.tau[:] = self._tau_applied
            return self.state.tau
        np.subtract(q_d, q_rad, out=self._e)
        np.subtract(dq_d, est.velocity if dq_rad_s is None else dq_rad_s, out=self._de)
        return control_step(
            self.params, self.state, self._e, self._de, ddq_d, est.accel_delayed,
            self._tau_applied, dt_s,
        )

    def applied(self, tau_nm: FloatArray) -> None:
        """Record the torque actually applied this period (after saturation)."""
        self._tau_applied[:] = tau_nm
