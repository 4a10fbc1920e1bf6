"""A leg's control parameters: the law, its gains and safeguards, validated once, frozen.

:meth:`ControlParams.build` checks every value (dimensions, signs, positive definiteness) and
solves the Lyapunov equation ``A^T P + P A = -Q`` the sliding variable ``s = B^T P xi`` needs;
:mod:`tdarc_hil.control.laws` runs the laws on it. The meaning of each safeguard is written
there, beside the equations.
"""

from __future__ import annotations

import enum
import math
import warnings
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray

from tdarc_hil.base.errors import ParameterError

FloatArray = NDArray[np.float64]


class ControllerKind(enum.Enum):
    """Which control law a leg runs."""

    TDC = "tdc"
    ARTDC = "artdc"
    TDARC = "tdarc"
    #: TDC plus the robust term with a constant gain, ``c = c_fixed``: the baseline that tells
    #: what the adaptation of ARTDC (49) and TDARC (33) adds over a robust term of the right size
    FIXED = "tdc-robust-fixed"

    @property
    def adaptive(self) -> bool:
        """ARTDC and TDARC: the laws whose gain adapts."""
        return self in (ControllerKind.ARTDC, ControllerKind.TDARC)

    @property
    def robust(self) -> bool:
        """Every law with the robust term ``alpha Mbar c sig(s, eps)`` (all but TDC)."""
        return self is not ControllerKind.TDC


class AdaptiveUnits(enum.Enum):
    """The unit of ``e`` and ``de`` inside ``xi``, ``s`` and the adaptive laws."""

    RAD = "rad"
    DEG = "deg"

    @property
    def error_scale(self) -> float:
        """The factor applied to ``e`` (rad) and ``de`` (rad/s) before forming ``xi``."""
        return 1.0 if self is AdaptiveUnits.RAD else 180.0 / math.pi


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


def _non_negative_scalar(name: str, value: float) -> float:
    if not (isinstance(value, int | float) and math.isfinite(value) and value >= 0.0):
        raise ParameterError(f"{name} = {value!r} must be a finite number >= 0")
    return float(value)


def _positive_scalar(name: str, value: float) -> float:
    if not (isinstance(value, int | float) and math.isfinite(value) and value > 0.0):
        raise ParameterError(f"{name} = {value!r} must be a finite number > 0")
    return float(value)


def _diagonal_or_none(mat: FloatArray) -> FloatArray | None:
    """The diagonal of a diagonal matrix (a cheaper product in the loop), else None."""
    diag = np.diag(mat).copy()
    return diag if np.array_equal(mat, np.diag(diag)) else None


def solve_lyapunov(kp: FloatArray, kd: FloatArray, q_lyap: FloatArray) -> FloatArray:
    """Return ``P`` solving ``A^T P + P A = -Q`` (``Q`` = ``q_lyap``) for ``KP``, ``KD``."""
    n = kp.shape[0]
    A = np.block([[np.zeros((n, n)), np.eye(n)], [-kp, -kd]])
    # A^T P + P A = -Q as one linear system in vec(P) (column-major): 4 n^2 unknowns, solved
    # once per controller; numpy alone, so that a control PC needs no scipy
    m = A.shape[0]
    eye = np.eye(m)
    lhs = np.kron(eye, A.T) + np.kron(A.T, eye)
    try:
        vec = np.linalg.solve(lhs, -np.asarray(q_lyap, dtype=np.float64).reshape(-1, order="F"))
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
    q_lyap: FloatArray  # (2n, 2n) the Lyapunov equation's Q (config key controller.q)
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
    c_fixed: float  # tdc-robust-fixed's constant switching gain c (>= 0); unused by the others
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
        q_lyap: ArrayLike = 1.0,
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
        c_fixed: float = 1.0,
    ) -> ControlParams:
        """Validate the parameters and solve the Lyapunov equation.

        Scalars mean a multiple of the identity, vectors a diagonal matrix. ``adaptive_units``,
        ``deadzone``, ``leakage``, ``beta_max`` and ``c_max`` are the safeguards of the module
        docstring; ``c_fixed`` is the constant gain of ``tdc-robust-fixed``;
        their defaults give the paper's literal law. Raises
        :class:`~tdarc_hil.base.errors.ParameterError` naming the parameter and its bad value;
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
        q_m = _as_matrix("Q", q_lyap, 2 * n)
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
        _non_negative_scalar("c_fixed", c_fixed)
        if alpha_f <= 1.0 and kind.adaptive:
            warnings.warn(
                f"alpha = {alpha_f:g} <= 1: Theorem 1 needs alpha > 1 for the ultimate bound",
                UserWarning,
                stacklevel=2,
            )
        P = solve_lyapunov(kp_m, kd_m, q_m)
        btp = np.ascontiguousarray(P[n:, :])
        return cls(
            kind=kind, n=n, mbar=mbar_arr, kp=kp_m, kd=kd_m, q_lyap=q_m, eps=eps_f, alpha=alpha_f,
            gamma=gamma_a, beta_lower=lower_a, beta_init=init_a, adaptive_units=units,
            error_scale=units.error_scale, deadzone=float(deadzone), leakage=leak_a,
            beta_max=max_a, c_max=float(c_max), c_fixed=float(c_fixed), p=P, btp=btp,
            kp_diag=_diagonal_or_none(kp_m), kd_diag=_diagonal_or_none(kd_m),
        )
