"""The three control laws: conventional TDC, ARTDC and TDARC, for ``n`` joints at once.

All equations refer to Roy, Lee and Baldi, "A New Adaptive-Robust Design for Time Delay Control
under State-dependent Stability Condition".

Conventional TDC, eqs. (5)-(7)::

    tau = tau_L - Mbar qdd_L + Mbar (qdd_d + KD de + KP e),     e = q_d - q

TDARC, eqs. (13)-(17), (32), (33) adds an adaptive-robust term::

    tau += alpha Mbar c sig(s, eps),   sig(s, eps) = s / sqrt(||s||^2 + eps)
    s = B^T P xi,  xi = [e; de],  A^T P + P A = -Q,  A = [[0, I], [-KP, -KD]],  B = [0; I]
    c = beta0_hat + beta1_hat ||xi||
    d(beta_j_hat)/dt = +gamma_j ||xi||^j ||s||  if any beta_j_hat <= beta_lower_j or s^T ds > 0
                       -gamma_j ||xi||^j ||s||  otherwise

ARTDC, eq. (49), adapts a single gain ``c`` on the change of ``||s||``::

    dc/dt = +gamma_0 ||s||  if c <= beta_lower_0 or ||s|| - ||s_L|| > 0
            -gamma_0 ||s||  otherwise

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
estimation of :mod:`tdarc_hil.estimation` into what the daemon runs per leg.
"""

from __future__ import annotations

import enum
import math
import warnings
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray

from tdarc_hil.errors import ParameterError
from tdarc_hil.estimation import DelayEstimator

FloatArray = NDArray[np.float64]


class ControllerKind(enum.Enum):
    """Which control law a leg runs."""

    TDC = "tdc"
    ARTDC = "artdc"
    TDARC = "tdarc"


class Branch(enum.IntEnum):
    """Which branch of the adaptive law (33) or (49) was taken in the last sample."""

    NONE = 0  # TDC, or no adaptation yet (first sample of s)
    INCREASE = 1
    DECREASE = 2
    HOLD = 3  # ||s|| inside the dead zone: gains held


class AdaptiveUnits(enum.Enum):
    """The unit of ``e`` and ``de`` inside ``xi``, ``s`` and the adaptive laws."""

    RAD = "rad"
    DEG = "deg"

    @property
    def error_scale(self) -> float:
        """The factor applied to ``e`` (rad) and ``de`` (rad/s) before forming ``xi``."""
        return 1.0 if self is AdaptiveUnits.RAD else 180.0 / math.pi


#: :attr:`ControlState.at_bound` values: the gain sits on its lower bound, between, on its upper.
AT_LOWER, INSIDE, AT_UPPER = -1, 0, 1


def _as_matrix(name: str, value: ArrayLike, size: int) -> FloatArray:
    """Accept a scalar (times I), a vector (diagonal) or a full matrix of ``size``."""
    arr = np.asarray(value, dtype=np.float64)
    if arr.ndim == 0:
        mat = float(arr) * np.eye(size)
    elif arr.ndim == 1:
        if arr.shape != (size,):
            raise ParameterError(f"{name} has {arr.shape[0]} diagonal entries, expected {size}")
        mat = np.diag(arr)
    elif arr.ndim == 2:
        if arr.shape != (size, size):
            raise ParameterError(
                f"{name} has shape {arr.shape[0]}x{arr.shape[1]}, expected {size}x{size}"
            )
        mat = arr.copy()
    else:
        raise ParameterError(f"{name} must be a scalar, a vector or a matrix, got {arr.ndim}-D")
    if not np.all(np.isfinite(mat)):
        raise ParameterError(f"{name} has non-finite entries: {mat.tolist()}")
    return mat


def _require_positive_definite(name: str, mat: FloatArray) -> None:
    if not np.allclose(mat, mat.T, rtol=1e-12, atol=1e-12):
        raise ParameterError(f"{name} must be symmetric positive definite, got {mat.tolist()}")
    eig_min = float(np.linalg.eigvalsh(mat).min())
    if eig_min <= 0.0:
        raise ParameterError(
            f"{name} must be positive definite: smallest eigenvalue {eig_min:.6g} <= 0"
            f" (value {mat.tolist()})"
        )


def _pair(name: str, value: ArrayLike, *, allow_inf: bool = False) -> FloatArray:
    """Values for j = 0, 1 (a scalar means both); finite, or with ``allow_inf`` also +inf."""
    arr = np.asarray(value, dtype=np.float64)
    if arr.ndim == 0:
        arr = np.full(2, float(arr))
    if arr.shape != (2,):
        raise ParameterError(f"{name} needs 2 values (for j = 0, 1), got {arr.tolist()}")
    if allow_inf:
        if np.any(np.isnan(arr)) or np.any(arr == -math.inf):
            raise ParameterError(f"{name} must be numbers or inf, got {arr.tolist()}")
    elif not np.all(np.isfinite(arr)):
        raise ParameterError(f"{name} has non-finite values: {arr.tolist()}")
    return arr


def _safeguards(
    adaptive_units: AdaptiveUnits | str, deadzone: float, leakage: ArrayLike,
    beta_max: ArrayLike, beta_init: FloatArray, c_max: float,
) -> tuple[AdaptiveUnits, FloatArray, FloatArray]:
    """Validate the units and safeguards of the adaptive laws."""
    if not (isinstance(c_max, int | float) and not math.isnan(c_max) and c_max > 0.0):
        raise ParameterError(f"c_max = {c_max!r} must be a number > 0 (or inf)")
    try:
        units = AdaptiveUnits(adaptive_units)
    except ValueError as err:
        raise ParameterError(
            f"adaptive_units {adaptive_units!r} is not one of 'rad', 'deg'"
        ) from err
    if not (isinstance(deadzone, int | float) and math.isfinite(deadzone) and deadzone >= 0.0):
        raise ParameterError(f"deadzone = {deadzone!r} must be a finite number >= 0")
    leak_a = _pair("leakage", leakage)
    if np.any(leak_a < 0.0):
        raise ParameterError(f"leakage must be >= 0 (1/s), got {leak_a.tolist()}")
    max_a = _pair("beta_max", beta_max, allow_inf=True)
    if np.any(max_a < beta_init):
        raise ParameterError(
            f"beta_max {max_a.tolist()} must be >= beta_init {beta_init.tolist()}"
        )
    return units, leak_a, max_a


def _positive_scalar(name: str, value: float) -> float:
    if not (isinstance(value, int | float) and math.isfinite(value) and value > 0.0):
        raise ParameterError(f"{name} = {value!r} must be a finite number > 0")
    return float(value)


def _diagonal_or_none(mat: FloatArray) -> FloatArray | None:
    """The diagonal of a diagonal matrix (a cheaper product in the loop), else None."""
    diag = np.diag(mat).copy()
    return diag if np.array_equal(mat, np.diag(diag)) else None


def solve_lyapunov(kp: FloatArray, kd: FloatArray, q: FloatArray) -> FloatArray:
    """Return ``P`` solving ``A^T P + P A = -Q`` for the error dynamics of ``KP``, ``KD``."""
    n = kp.shape[0]
    A = np.block([[np.zeros((n, n)), np.eye(n)], [-kp, -kd]])
    # A^T P + P A = -Q as one linear system in vec(P) (column-major): 4 n^2 unknowns, solved
    # once per controller; numpy alone, so that a control PC needs no scipy
    m = A.shape[0]
    eye = np.eye(m)
    lhs = np.kron(eye, A.T) + np.kron(A.T, eye)
    try:
        vec = np.linalg.solve(lhs, -np.asarray(q, dtype=np.float64).reshape(-1, order="F"))
    except np.linalg.LinAlgError as err:
        raise ParameterError(f"A^T P + P A = -Q has no unique solution for KP, KD ({err})"
                             ) from err
    P = vec.reshape((m, m), order="F")
    P = 0.5 * (P + P.T)
    return np.asarray(P, dtype=np.float64)


@dataclass(frozen=True, slots=True)
class ControlParams:
    """Validated parameters of one controller over ``n`` joints (build with :meth:`build`)."""

    kind: ControllerKind
    n: int
    mbar: FloatArray  # (n,) diagonal of Mbar, kg m^2
    kp: FloatArray  # (n, n)
    kd: FloatArray  # (n, n)
    q: FloatArray  # (2n, 2n)
    eps: float
    alpha: float
    gamma: FloatArray  # (2,) gamma_0, gamma_1
    beta_lower: FloatArray  # (2,)
    beta_init: FloatArray  # (2,) beta0_hat(0), beta1_hat(0); ARTDC: c(0) = beta_init[0]
    adaptive_units: AdaptiveUnits
    error_scale: float  # e, de (SI) times this inside xi and s: 1 (rad) or 180/pi (deg)
    deadzone: float  # phi >= 0, units of ||s||: no adaptation while ||s|| < phi
    leakage: FloatArray  # (2,) sigma_j >= 0, 1/s
    beta_max: FloatArray  # (2,) upper bounds of the gains (inf: none)
    c_max: float  # upper bound of the switching gain c used in the torque (inf: none)
    p: FloatArray = field(repr=False)  # (2n, 2n) Lyapunov solution
    btp: FloatArray = field(repr=False)  # (n, 2n) B^T P
    kp_diag: FloatArray | None = field(default=None, repr=False)  # KP's diagonal if diagonal
    kd_diag: FloatArray | None = field(default=None, repr=False)

    @classmethod
    def build(
        cls,
        kind: ControllerKind | str,
        n: int,
        *,
        mbar: ArrayLike,
        kp: ArrayLike,
        kd: ArrayLike,
        q: ArrayLike = 1.0,
        eps: float = 5e-5,
        alpha: float = 4.0,
        gamma: ArrayLike = (1.0, 1.0),
        beta_lower: ArrayLike = (0.0, 0.0),
        beta_init: ArrayLike = (0.0, 0.0),
        adaptive_units: AdaptiveUnits | str = "rad",
        deadzone: float = 0.0,
        leakage: ArrayLike = (0.0, 0.0),
        beta_max: ArrayLike = (math.inf, math.inf),
        c_max: float = math.inf,
    ) -> ControlParams:
        """Validate the parameters and solve the Lyapunov equation.

        Scalars mean a multiple of the identity, vectors a diagonal matrix. ``adaptive_units``,
        ``deadzone``, ``leakage``, ``beta_max`` and ``c_max`` are the safeguards of the module
        docstring;
        their defaults give the paper's literal law. Raises
        :class:`~tdarc_hil.errors.ParameterError` naming the parameter and its bad value;
        warns (``UserWarning``) when ``alpha <= 1``, which Theorem 1 excludes.
        """
        try:
            kind = ControllerKind(kind)
        except ValueError as err:
            known = ", ".join(k.value for k in ControllerKind)
            raise ParameterError(f"controller kind {kind!r} is not one of {known}") from err
        if not (isinstance(n, int) and n >= 1):
            raise ParameterError(f"number of joints n = {n!r} must be an integer >= 1")
        mbar_arr = np.asarray(mbar, dtype=np.float64)
        if mbar_arr.ndim == 2:
            if mbar_arr.shape != (n, n) or np.count_nonzero(mbar_arr - np.diag(np.diag(mbar_arr))):
                raise ParameterError(
                    f"Mbar must be a diagonal {n}x{n} matrix, got {mbar_arr.tolist()}"
                )
            mbar_arr = np.diag(mbar_arr).copy()
        elif mbar_arr.ndim == 0:
            mbar_arr = np.full(n, float(mbar_arr))
        if mbar_arr.shape != (n,):
            raise ParameterError(f"Mbar has {mbar_arr.size} diagonal entries, expected {n}")
        if not np.all(np.isfinite(mbar_arr)) or np.any(mbar_arr <= 0.0):
            raise ParameterError(f"Mbar diagonal must be finite and > 0, got {mbar_arr.tolist()}")
        kp_m = _as_matrix("KP", kp, n)
        kd_m = _as_matrix("KD", kd, n)
        q_m = _as_matrix("Q", q, 2 * n)
        for name, mat in (("KP", kp_m), ("KD", kd_m), ("Q", q_m)):
            _require_positive_definite(name, mat)
        eps_f = _positive_scalar("eps", eps)
        alpha_f = _positive_scalar("alpha", alpha)
        gamma_a = _pair("gamma", gamma)
        if np.any(gamma_a <= 0.0):
            raise ParameterError(f"gamma must be > 0, got {gamma_a.tolist()}")
        lower_a = _pair("beta_lower", beta_lower)
        if np.any(lower_a < 0.0):
            raise ParameterError(f"beta_lower must be >= 0, got {lower_a.tolist()}")
        init_a = _pair("beta_init", beta_init)
        if np.any(init_a < lower_a):
            raise ParameterError(
                f"beta_init {init_a.tolist()} must be >= beta_lower {lower_a.tolist()}"
            )
        units, leak_a, max_a = _safeguards(adaptive_units, deadzone, leakage, beta_max, init_a,
                                           c_max)
        if alpha_f <= 1.0 and kind is not ControllerKind.TDC:
            warnings.warn(
                f"alpha = {alpha_f:g} <= 1: Theorem 1 needs alpha > 1 for the ultimate bound",
                UserWarning,
                stacklevel=2,
            )
        P = solve_lyapunov(kp_m, kd_m, q_m)
        btp = np.ascontiguousarray(P[n:, :])
        return cls(
            kind=kind, n=n, mbar=mbar_arr, kp=kp_m, kd=kd_m, q=q_m, eps=eps_f, alpha=alpha_f,
            gamma=gamma_a, beta_lower=lower_a, beta_init=init_a, adaptive_units=units,
            error_scale=units.error_scale, deadzone=float(deadzone), leakage=leak_a,
            beta_max=max_a, c_max=float(c_max), p=P, btp=btp,
            kp_diag=_diagonal_or_none(kp_m), kd_diag=_diagonal_or_none(kd_m),
        )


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
    if params.kind is not ControllerKind.TDC:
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
    qdd_d: FloatArray,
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
    qdd_d : (n,) array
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
    u += qdd_d
    if params.kind is not ControllerKind.TDC:
        xi = st.xi
        np.multiply(e, params.error_scale, out=xi[:n])
        np.multiply(de, params.error_scale, out=xi[n:])
        st.s_prev[:] = st.s
        np.matmul(params.btp, xi, out=st.s)
        st.s_norm = math.sqrt(float(np.dot(st.s, st.s)))
        st.xi_norm = math.sqrt(float(np.dot(xi, xi)))
        if st.has_s_prev:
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
        st.c_at_max = st.c > params.c_max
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
