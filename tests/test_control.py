"""The control laws: Lyapunov solution, adaptive-law branches, nominal error dynamics."""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from numpy.typing import NDArray

from tdarc_hil.base.errors import ParameterError
from tdarc_hil.control.laws import Branch, ControlState, JointController, control_step
from tdarc_hil.model.params import ControllerKind, ControlParams

F = NDArray[np.float64]
N = 3


def ccub_params(kind: str = "tdarc", **overrides: object) -> ControlParams:
    kw: dict[str, object] = {
        "mbar": 0.037, "kp": 144.0, "kd": 24.0, "q_lyap": 1.0, "eps": 5e-5, "alpha": 4.0,
        "gamma": (1.0, 1.0), "beta_lower": (0.0, 0.0), "beta_init": (0.0, 0.0),
    }
    kw.update(overrides)
    return ControlParams.build(kind, N, **kw)  # type: ignore[arg-type]


def step(p: ControlParams, s: ControlState, e: F, de: F, dt: float = 1e-3) -> F:
    zeros = np.zeros(p.n)
    return control_step(p, s, e, de, zeros, zeros, zeros, dt).copy()


def branch(s: ControlState) -> Branch:
    """The branch taken in the last sample (a call, so that type narrowing does not stick)."""
    return s.branch


@pytest.mark.parametrize(
    ("kp", "kd", "q"),
    [(144.0, 24.0, 1.0), ([100.0, 144.0, 400.0], [20.0, 24.0, 40.0], 2.0), (4.0, 4.0, 1.0)],
    ids=["ccub", "diagonal-gains", "paper-sim"],
)
def test_lyapunov_equation_holds_for_p(kp: object, kd: object, q: float) -> None:
    p = ControlParams.build("tdarc", N, mbar=0.037, kp=kp, kd=kd, q_lyap=q)  # type: ignore[arg-type]
    A = np.block([[np.zeros((N, N)), np.eye(N)], [-p.kp, -p.kd]])
    residual = A.T @ p.p + p.p @ A + p.q_lyap
    assert np.max(np.abs(residual)) < 1e-9 * np.max(np.abs(p.p))
    assert np.all(np.linalg.eigvalsh(p.p) > 0.0)
    np.testing.assert_allclose(p.btp, p.p[N:, :])


def test_tdarc_increases_gains_while_s_grows_and_decreases_them_while_it_shrinks() -> None:
    p = ccub_params(beta_init=(0.5, 0.5))
    s = ControlState.initial(p)
    e = np.array([0.01, -0.02, 0.005])
    step(p, s, e, np.zeros(N))  # first sample: no ds, no adaptation
    assert branch(s) is Branch.NONE
    np.testing.assert_array_equal(s.beta, [0.5, 0.5])
    step(p, s, 2 * e, np.zeros(N))  # s grows: s^T ds > 0
    assert branch(s) is Branch.INCREASE
    assert s.beta[0] > 0.5 and s.beta[1] > 0.5
    grown = s.beta.copy()
    step(p, s, 1.5 * e, np.zeros(N))  # s shrinks, gains above their bounds
    assert branch(s) is Branch.DECREASE
    assert s.beta[0] < grown[0] and s.beta[1] < grown[1]


def test_tdarc_rates_follow_eq_33() -> None:
    p = ccub_params(gamma=(2.0, 3.0), beta_init=(0.5, 0.5))
    s = ControlState.initial(p)
    dt = 1e-3
    e1, e2 = np.array([0.01, 0.0, 0.0]), np.array([0.02, 0.01, 0.0])
    step(p, s, e1, np.zeros(N), dt)
    step(p, s, e2, np.zeros(N), dt)
    xi = np.concatenate([e2, np.zeros(N)])
    s_vec = p.btp @ xi
    s_norm, xi_norm = np.linalg.norm(s_vec), np.linalg.norm(xi)
    assert s.beta[0] == pytest.approx(0.5 + dt * 2.0 * s_norm, rel=1e-12)
    assert s.beta[1] == pytest.approx(0.5 + dt * 3.0 * xi_norm * s_norm, rel=1e-12)
    assert s.c == pytest.approx(s.beta[0] + s.beta[1] * xi_norm, rel=1e-12)


def test_tdarc_increases_when_any_gain_is_at_its_lower_bound_even_if_s_shrinks() -> None:
    p = ccub_params(beta_lower=(0.1, 0.0), beta_init=(0.1, 1.0))
    s = ControlState.initial(p)
    e = np.array([0.02, 0.01, 0.0])
    step(p, s, e, np.zeros(N))
    step(p, s, 0.5 * e, np.zeros(N))  # s shrinks, but beta0 == its lower bound
    assert branch(s) is Branch.INCREASE
    assert s.beta[0] > 0.1 and s.beta[1] > 1.0


def test_artdc_branches_follow_eq_49() -> None:
    p = ccub_params("artdc", beta_init=(0.5, 0.0), gamma=(2.0, 1.0))
    s = ControlState.initial(p)
    e = np.array([0.01, -0.02, 0.005])
    step(p, s, e, np.zeros(N))
    step(p, s, 2 * e, np.zeros(N))  # ||s|| - ||s_L|| > 0
    assert branch(s) is Branch.INCREASE
    s_norm = np.linalg.norm(p.btp @ np.concatenate([2 * e, np.zeros(N)]))
    assert s.c == pytest.approx(0.5 + 1e-3 * 2.0 * s_norm, rel=1e-12)
    c_high = s.c
    step(p, s, 1.5 * e, np.zeros(N))  # ||s|| - ||s_L|| <= 0, c above its bound
    assert branch(s) is Branch.DECREASE
    assert s.c < c_high
    # At the lower bound the gain increases whatever ||s|| does.
    p0 = ccub_params("artdc", beta_lower=(0.2, 0.0), beta_init=(0.2, 0.0))
    s0 = ControlState.initial(p0)
    step(p0, s0, e, np.zeros(N))
    step(p0, s0, 0.5 * e, np.zeros(N))
    assert branch(s0) is Branch.INCREASE
    assert s0.c > 0.2


def test_tdarc_equals_tdc_when_the_adaptive_robust_term_is_zero() -> None:
    tdc, tdarc = ccub_params("tdc"), ccub_params("tdarc")
    st_tdc, st_tdarc = ControlState.initial(tdc), ControlState.initial(tdarc)
    rng = np.random.default_rng(1)
    e, de = rng.normal(0, 0.01, N), rng.normal(0, 0.1, N)
    ddq_d, qdd_l, tau_l = rng.normal(0, 1, N), rng.normal(0, 1, N), rng.normal(0, 3, N)
    a = control_step(tdc, st_tdc, e, de, ddq_d, qdd_l, tau_l, 1e-3).copy()
    b = control_step(tdarc, st_tdarc, e, de, ddq_d, qdd_l, tau_l, 1e-3).copy()
    assert st_tdarc.c == 0.0  # beta_hat(0) = 0: no robust term in the first sample
    np.testing.assert_array_equal(a, b)
    # Later samples differ from TDC by exactly alpha Mbar c sig(s, eps).
    e2 = 2 * e
    a = control_step(tdc, st_tdc, e2, de, ddq_d, qdd_l, tau_l, 1e-3).copy()
    b = control_step(tdarc, st_tdarc, e2, de, ddq_d, qdd_l, tau_l, 1e-3).copy()
    s_vec = st_tdarc.s
    assert st_tdarc.c > 0.0
    expected = tdarc.alpha * tdarc.mbar * st_tdarc.c * s_vec / math.sqrt(
        float(s_vec @ s_vec) + tdarc.eps
    )
    np.testing.assert_allclose(b - a, expected, rtol=1e-9, atol=1e-15)


def test_tdc_torque_is_eq_5_to_7() -> None:
    p = ccub_params("tdc")
    s = ControlState.initial(p)
    e, de = np.array([0.01, 0.02, -0.03]), np.array([0.1, -0.2, 0.0])
    ddq_d, qdd_l, tau_l = np.array([1.0, 2.0, 3.0]), np.array([0.5, 0.5, -1.0]), np.ones(N)
    tau = control_step(p, s, e, de, ddq_d, qdd_l, tau_l, 1e-3)
    expected = tau_l - 0.037 * qdd_l + 0.037 * (ddq_d + 24.0 * de + 144.0 * e)
    np.testing.assert_allclose(tau, expected, rtol=1e-12)


@settings(max_examples=200, deadline=None)
@given(
    st.lists(
        st.tuples(
            st.floats(-1.0, 1.0), st.floats(-1.0, 1.0), st.floats(-10.0, 10.0),
            st.floats(1e-4, 0.05),
        ),
        min_size=2,
        max_size=60,
    ),
    st.sampled_from(["tdarc", "artdc"]),
)
def test_gains_never_drop_below_their_lower_bounds(
    samples: list[tuple[float, float, float, float]], kind: str
) -> None:
    lower = (0.05, 0.02)
    p = ccub_params(kind, beta_lower=lower, beta_init=lower, gamma=(50.0, 50.0))
    s = ControlState.initial(p)
    for e0, e1, de0, dt in samples:
        step(p, s, np.array([e0, e1, 0.0]), np.array([de0, 0.0, 0.0]), dt)
        assert s.beta[0] >= lower[0]
        if kind == "tdarc":
            assert s.beta[1] >= lower[1]
            assert s.c >= lower[0]


def test_closed_loop_with_perfect_estimation_follows_the_nominal_error_dynamics() -> None:
    """Plant Mbar qdd + H = tau with slowly varying H: TDE is then nearly exact, and the
    tracking error must obey e'' + KD e' + KP e = 0 (eq. (8) with sigma -> 0)."""
    kp, kd, mbar, L = 144.0, 24.0, 0.037, 1e-4
    p = ControlParams.build("tdc", 1, mbar=mbar, kp=kp, kd=kd)
    ctrl = JointController(p)
    q, dq = np.array([0.05]), np.array([0.0])  # start off the (constant) desired pose
    zero = np.zeros(1)
    # Let the estimator fill its history at rest, holding the gravity torque 0.3 N m.
    h_const = 0.3
    ctrl.applied(np.array([h_const]))
    t_end, t = 1.0, 0.0
    errors = []
    while t < t_end:
        tau = ctrl.update(q, dq, zero, zero, zero, L).copy()
        ctrl.applied(tau)
        qdd = (tau - h_const) / mbar
        # exact integration of a constant acceleration over L
        q = q + dq * L + 0.5 * qdd * L * L
        dq = dq + qdd * L
        t += L
        errors.append((t, -q[0]))
    # Nominal response from the state at the time the law started (third sample).
    t0, e0 = errors[1]
    _, e1 = errors[2]
    de0 = (e1 - e0) / L
    wn, zeta = math.sqrt(kp), kd / (2 * math.sqrt(kp))  # zeta = 1: critically damped
    assert zeta == pytest.approx(1.0)
    worst = 0.0
    for t, e in errors[2:]:
        tau_ = t - t0
        nominal = (e0 + (de0 + wn * e0) * tau_) * math.exp(-wn * tau_)
        worst = max(worst, abs(e - nominal))
    assert worst < 0.02 * 0.05  # within 2 % of the initial error over the whole response


def test_first_samples_hold_the_applied_torque_without_a_kick() -> None:
    p = ccub_params("tdarc")
    ctrl = JointController(p)
    q = np.array([0.1, -0.2, 0.1])
    zero = np.zeros(N)
    outs = [ctrl.update(q, zero, q, zero, zero, 1e-3).copy() for _ in range(3)]
    np.testing.assert_array_equal(outs[0], zero)
    np.testing.assert_array_equal(outs[1], zero)
    assert ctrl.ready is True
    # A robot at rest on its desired pose: the law starts from zero, no step.
    np.testing.assert_allclose(outs[2], zero, atol=1e-12)
    # After a reset the history is gone again and tau_L is zero.
    ctrl.applied(np.array([1.0, 2.0, 3.0]))
    ctrl.reset()
    assert ctrl.estimator.samples == 0
    np.testing.assert_array_equal(ctrl.update(q, zero, q, zero, zero, 1e-3), zero)
    np.testing.assert_array_equal(ctrl.state.beta, p.beta_init)


@pytest.mark.parametrize(
    ("overrides", "message"),
    [
        ({"kp": -1.0}, "KP must be positive definite: smallest eigenvalue -1 <= 0"),
        ({"kd": [24.0, 0.0, 24.0]}, "KD must be positive definite: smallest eigenvalue 0 <= 0"),
        ({"q_lyap": [[1.0, 2.0], [0.0, 1.0]]}, "Q has shape 2x2, expected 6x6"),
        ({"eps": 0.0}, "eps = 0.0 must be a finite number > 0"),
        ({"alpha": -4.0}, "alpha = -4.0 must be a finite number > 0"),
        ({"gamma": (1.0, 0.0)}, "gamma must be > 0, got [1.0, 0.0]"),
        ({"mbar": [0.037, -0.01, 0.037]}, "Mbar diagonal must be finite and > 0"),
        ({"mbar": [[0.037, 0.001, 0], [0, 0.037, 0], [0, 0, 0.037]]}, "Mbar must be a diagonal"),
        ({"mbar": [0.037, 0.037]}, "Mbar has 2 diagonal entries, expected 3"),
        ({"beta_init": (0.0, 0.0), "beta_lower": (0.1, 0.0)}, "beta_init [0.0, 0.0] must be >="),
    ],
    ids=lambda v: str(v) if isinstance(v, str) else "",
)
def test_invalid_parameters_are_named(overrides: dict[str, object], message: str) -> None:
    with pytest.raises(ParameterError) as info:
        ccub_params("tdarc", **overrides)
    assert message in str(info.value)


def test_unknown_kind_is_named() -> None:
    with pytest.raises(ParameterError, match="controller kind 'pid' is not one of tdc, artdc"):
        ControlParams.build("pid", 1, mbar=1.0, kp=1.0, kd=1.0)


def test_alpha_at_most_one_warns_that_theorem_1_needs_more() -> None:
    with pytest.warns(UserWarning, match="alpha = 1 <= 1: Theorem 1 needs alpha > 1"):
        ccub_params("tdarc", alpha=1.0)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        ccub_params("tdc", alpha=1.0)  # TDC has no robust term: nothing to warn about
        ccub_params("tdarc", alpha=4.0)


def test_kind_enum_values_are_the_config_names() -> None:
    assert [k.value for k in ControllerKind] == ["tdc", "artdc", "tdarc", "tdc-robust-fixed"]


def test_fixed_robust_term_is_tdc_plus_a_constant_gain() -> None:
    """tdc-robust-fixed: TDC plus alpha Mbar c_fixed sig(s, eps) from the first sample on,
    with c never moving, whatever ||s|| does."""
    tdc = ccub_params("tdc")
    fixed = ccub_params("tdc-robust-fixed", c_fixed=1.5, c_max=1.0)  # no cap on a fixed c
    st_tdc, st_fixed = ControlState.initial(tdc), ControlState.initial(fixed)
    rng = np.random.default_rng(2)
    for k in range(50):
        e, de = rng.normal(0, 0.01 * (k + 1), N), rng.normal(0, 0.1, N)
        ddq_d, qdd_l, tau_l = rng.normal(0, 1, N), rng.normal(0, 1, N), rng.normal(0, 3, N)
        a = control_step(tdc, st_tdc, e, de, ddq_d, qdd_l, tau_l, 1e-3).copy()
        b = control_step(fixed, st_fixed, e, de, ddq_d, qdd_l, tau_l, 1e-3).copy()
        s_vec = st_fixed.s
        expected = fixed.alpha * fixed.mbar * 1.5 * s_vec / math.sqrt(
            float(s_vec @ s_vec) + fixed.eps)
        np.testing.assert_allclose(b - a, expected, rtol=1e-9, atol=1e-12)
        assert st_fixed.c == 1.5 and not st_fixed.c_at_max
        assert st_fixed.branch is Branch.NONE
    np.testing.assert_array_equal(st_fixed.beta, fixed.beta_init)  # no gain is adapted


def test_fixed_gain_must_be_a_finite_non_negative_number() -> None:
    with pytest.raises(ParameterError, match=r"c_fixed = -1\.0 must be a finite number >= 0"):
        ccub_params("tdc-robust-fixed", c_fixed=-1.0)
    with pytest.raises(ParameterError, match="c_fixed = nan"):
        ccub_params("tdc-robust-fixed", c_fixed=math.nan)


@pytest.mark.parametrize("kind", ["tdarc", "artdc"])
def test_a_large_decreasing_step_stops_on_the_lower_bound(kind: str) -> None:
    lower = (0.05, 0.02)
    p = ccub_params(kind, beta_lower=lower, beta_init=(0.0501, 0.0201), gamma=(50.0, 50.0))
    s = ControlState.initial(p)
    e = np.array([0.5, 0.5, 0.5])
    step(p, s, e, np.zeros(N))
    step(p, s, 0.9 * e, np.zeros(N), dt=0.05)  # shrinking s, a step far past the bound
    assert branch(s) is Branch.DECREASE
    assert s.beta[0] == lower[0]
    if kind == "tdarc":
        assert s.beta[1] == lower[1]


# -- units and safeguards --------------------------------------------------------------------


def _random_samples(seed: int, count: int) -> list[tuple[F, F, F, F, F]]:
    rng = np.random.default_rng(seed)
    return [(rng.normal(0, 0.003, N), rng.normal(0, 0.05, N), rng.normal(0, 1, N),
             rng.normal(0, 1, N), rng.normal(0, 2, N)) for _ in range(count)]


@pytest.mark.parametrize("kind", ["tdarc", "artdc"])
def test_default_safeguards_are_the_literal_law_bit_for_bit(kind: str) -> None:
    """rad, no dead zone, no leakage, beta_max = inf: the same floats as the bare law."""
    bare = ccub_params(kind, gamma=(30.0, 30.0))
    spelled = ccub_params(kind, gamma=(30.0, 30.0), adaptive_units="rad", deadzone=0.0,
                          leakage=(0.0, 0.0), beta_max=(math.inf, math.inf))
    assert bare.error_scale == 1.0
    a, b = ControlState.initial(bare), ControlState.initial(spelled)
    beta_seen = []
    for e, de, ddq_d, qdd_l, tau_l in _random_samples(3, 300):
        ta = control_step(bare, a, e, de, ddq_d, qdd_l, tau_l, 1e-3).copy()
        tb = control_step(spelled, b, e, de, ddq_d, qdd_l, tau_l, 1e-3)
        np.testing.assert_array_equal(ta, tb)
        assert a.branch is not Branch.HOLD
        beta_seen.append(a.beta[0])
    np.testing.assert_array_equal(a.beta, b.beta)
    assert max(beta_seen) > 0.0  # the law did adapt


@pytest.mark.parametrize("kind", ["tdarc", "artdc"])
def test_degree_units_scale_xi_and_s_only(kind: str) -> None:
    """In degrees ||s|| is 180/pi times larger, the PD part and TDE are unchanged."""
    rad, deg = ccub_params(kind, beta_init=(0.5, 0.5)), ccub_params(
        kind, beta_init=(0.5, 0.5), adaptive_units="deg")
    tdc = ccub_params("tdc")
    assert deg.error_scale == pytest.approx(180.0 / math.pi)
    sr, sd, st_tdc = ControlState.initial(rad), ControlState.initial(deg), ControlState.initial(tdc)
    e, de = np.array([0.002, -0.001, 0.0005]), np.array([0.01, 0.0, -0.02])
    ddq_d, qdd_l, tau_l = np.ones(N), 0.5 * np.ones(N), np.full(N, 2.0)
    control_step(rad, sr, e, de, ddq_d, qdd_l, tau_l, 1e-3)
    tau_deg = control_step(deg, sd, e, de, ddq_d, qdd_l, tau_l, 1e-3).copy()
    tau_tdc = control_step(tdc, st_tdc, e, de, ddq_d, qdd_l, tau_l, 1e-3).copy()
    np.testing.assert_allclose(sd.s, sr.s * 180.0 / math.pi, rtol=1e-12)
    assert sd.s_norm == pytest.approx(sr.s_norm * 180.0 / math.pi, rel=1e-12)
    # the robust term alpha Mbar c sig(s) is all that separates the law from TDC
    c = sd.c
    expected = deg.alpha * deg.mbar * c * sd.s / math.sqrt(sd.s_norm ** 2 + deg.eps)
    np.testing.assert_allclose(tau_deg - tau_tdc, expected, rtol=1e-9, atol=1e-15)


@pytest.mark.parametrize("kind", ["tdarc", "artdc"])
def test_inside_the_dead_zone_the_gains_are_held(kind: str) -> None:
    p = ccub_params(kind, beta_init=(0.5, 0.5), deadzone=1e-3)
    s = ControlState.initial(p)
    small = np.array([1e-5, 0.0, 0.0])  # ||s|| ~ 1e-5: inside
    step(p, s, small, np.zeros(N))
    step(p, s, 3 * small, np.zeros(N))  # growing, but inside the dead zone
    assert s.s_norm < 1e-3
    assert branch(s) is Branch.HOLD
    np.testing.assert_array_equal(s.beta, [0.5, 0.5])
    big = np.array([1.0, 0.0, 0.0])  # ||s|| = 3.5e-3, above phi: the law adapts again
    step(p, s, big, np.zeros(N))
    assert s.s_norm > 1e-3
    assert branch(s) is Branch.INCREASE
    assert s.beta[0] > 0.5


@pytest.mark.parametrize("kind", ["tdarc", "artdc"])
def test_leakage_bounds_a_gain_that_noise_keeps_pushing_up(kind: str) -> None:
    """Alternating e keeps s^T ds > 0 (eq. (33)) or ||s|| growing (eq. (49)) every other
    sample: without leakage the gain ratchets up without end, with it it levels off below
    beta_lower + gamma sup(||xi||^j ||s||) / sigma."""
    gamma, sigma = 50.0, 2.0
    plain = ccub_params(kind, gamma=(gamma, gamma))
    leaky = ccub_params(kind, gamma=(gamma, gamma), leakage=(sigma, sigma))
    sp, sl = ControlState.initial(plain), ControlState.initial(leaky)
    rng = np.random.default_rng(5)
    sup_s, sup_xi_s = 0.0, 0.0
    dt = 1e-3
    for _ in range(20_000):  # 20 s
        e = rng.normal(0.0, 0.01, N)
        step(plain, sp, e, np.zeros(N), dt)
        step(leaky, sl, e, np.zeros(N), dt)
        sup_s = max(sup_s, sl.s_norm)
        sup_xi_s = max(sup_xi_s, sl.s_norm * sl.xi_norm)
    assert sl.beta[0] <= gamma * sup_s / sigma
    if kind == "tdarc":
        assert sl.beta[1] <= gamma * sup_xi_s / sigma
    # the plain law keeps climbing far above it
    assert sp.beta[0] > 3 * sl.beta[0]


@settings(max_examples=100, deadline=None)
@given(
    st.lists(st.tuples(st.floats(-1.0, 1.0), st.floats(-10.0, 10.0), st.floats(1e-4, 0.05)),
             min_size=2, max_size=60),
    st.sampled_from(["tdarc", "artdc"]),
)
def test_projection_keeps_the_gains_inside_their_bounds_and_says_so(
    samples: list[tuple[float, float, float]], kind: str
) -> None:
    lower, upper = (0.05, 0.02), (0.3, 0.1)
    p = ccub_params(kind, beta_lower=lower, beta_init=lower, beta_max=upper,
                    gamma=(500.0, 500.0))
    s = ControlState.initial(p)
    for e0, de0, dt in samples:
        step(p, s, np.array([e0, 0.0, 0.0]), np.array([de0, 0.0, 0.0]), dt)
        js = (0, 1) if kind == "tdarc" else (0,)
        for j in js:
            assert lower[j] <= s.beta[j] <= upper[j]
            expected = 1 if s.beta[j] == upper[j] else (-1 if s.beta[j] == lower[j] else 0)
            assert s.at_bound[j] == expected
        assert s.upper_bound_hit == any(s.at_bound[j] == 1 for j in js)


def test_a_gain_driven_to_its_upper_bound_is_reported_until_it_leaves_it() -> None:
    p = ccub_params("tdarc", beta_max=(0.2, 1.0), gamma=(1e4, 1.0))
    s = ControlState.initial(p)
    assert s.at_bound.tolist() == [-1, -1]  # the initial gains sit on beta_lower = 0
    e = np.array([0.05, 0.0, 0.0])
    for k in range(1, 30):
        step(p, s, k * e, np.zeros(N))
    assert s.beta[0] == 0.2 and s.at_bound[0] == 1 and s.upper_bound_hit
    s.reset(p)
    assert s.at_bound.tolist() == [-1, -1] and not s.upper_bound_hit


@pytest.mark.parametrize(
    ("overrides", "message"),
    [
        ({"adaptive_units": "grad"}, "adaptive_units 'grad' is not one of 'rad', 'deg'"),
        ({"deadzone": -1e-3}, "deadzone = -0.001 must be a finite number >= 0"),
        ({"deadzone": math.inf}, "deadzone = inf must be a finite number >= 0"),
        ({"leakage": (0.1, -0.1)}, "leakage must be >= 0 (1/s), got [0.1, -0.1]"),
        ({"leakage": (0.1, math.inf)}, "leakage has non-finite values"),
        ({"beta_max": (1.0, math.nan)}, "beta_max must be numbers or inf"),
        ({"beta_max": (0.5, 1.0), "beta_init": (1.0, 0.0)},
         "beta_max [0.5, 1.0] must be >= beta_init [1.0, 0.0]"),
    ],
    ids=["units", "deadzone-negative", "deadzone-inf", "leakage-negative", "leakage-inf",
         "beta-max-nan", "beta-max-below-init"],
)
def test_invalid_safeguards_are_named(overrides: dict[str, object], message: str) -> None:
    with pytest.raises(ParameterError) as info:
        ccub_params("tdarc", **overrides)
    assert message in str(info.value)


@pytest.mark.parametrize("n", [1, 3, 6], ids=lambda n: f"{n} joints")
def test_the_lyapunov_solution_is_scipys(n: int) -> None:
    """control.py solves A^T P + P A = -Q with numpy alone; scipy's solver agrees."""
    import scipy.linalg

    from tdarc_hil.model.params import solve_lyapunov

    rng = np.random.default_rng(n)
    kp = np.diag(rng.uniform(1.0, 400.0, n))
    kd = np.diag(rng.uniform(1.0, 40.0, n))
    half = rng.normal(size=(2 * n, 2 * n))
    q = half @ half.T + np.eye(2 * n)  # symmetric positive definite, not diagonal
    A = np.block([[np.zeros((n, n)), np.eye(n)], [-kp, -kd]])
    expected = scipy.linalg.solve_continuous_lyapunov(A.T, -q)
    np.testing.assert_allclose(solve_lyapunov(kp, kd, q), expected, rtol=1e-9, atol=1e-12)


def _capped(s: ControlState) -> bool:
    """Whether c was capped in the last sample (a call, so that narrowing does not stick)."""
    return s.c_at_max


def test_c_max_caps_the_switching_gain_in_the_torque_and_says_so() -> None:
    """beta1_hat ||xi|| grows with the error: c_max bounds the robust term whatever it does."""
    capped = ccub_params("tdarc", beta_init=(0.5, 3.0), c_max=1.0)
    free = ccub_params("tdarc", beta_init=(0.5, 3.0))
    tdc = ccub_params("tdc")
    e, de = np.array([0.3, -0.2, 0.1]), np.array([1.0, 0.5, -0.5])
    states = [ControlState.initial(p) for p in (capped, free, tdc)]
    taus = [step(p, st_, e, de) for p, st_ in zip((capped, free, tdc), states, strict=True)]
    st_capped, st_free, _ = states
    assert st_free.c > 1.0 and not st_free.c_at_max
    assert st_capped.c == 1.0 and st_capped.c_at_max and st_capped.upper_bound_hit
    s_vec = st_capped.s
    expected = capped.alpha * capped.mbar * 1.0 * s_vec / math.sqrt(
        float(s_vec @ s_vec) + capped.eps)
    np.testing.assert_allclose(taus[0] - taus[2], expected, rtol=1e-9, atol=1e-15)
    # the gains themselves are not touched by the cap
    np.testing.assert_array_equal(st_capped.beta, [0.5, 3.0])
    step(capped, st_capped, 1e-4 * e, 1e-4 * de)
    assert not _capped(st_capped) and st_capped.c < 1.0


def test_c_max_must_be_positive() -> None:
    with pytest.raises(ParameterError, match=r"c_max = 0\.0 must be a number > 0 \(or inf\)"):
        ccub_params("artdc", c_max=0.0)
