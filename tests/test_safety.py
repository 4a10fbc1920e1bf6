"""The safety layer: saturation, envelopes, and nothing non-finite ever passes."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from tdarc_hil.control.safety import JointLimits, first_non_finite, limit_torque

LIMITS = JointLimits(
    names=("hip", "knee", "ankle"),
    tau_max_nm=np.array([40.0, 40.0, 30.0]),
    q_min_rad=np.array([-0.7, -2.0, -0.7]),
    q_max_rad=np.array([1.9, 0.05, 0.7]),
    dq_max_rad_s=np.array([10.0, 10.0, 10.0]),
)

anything = st.floats(allow_nan=True, allow_infinity=True, allow_subnormal=True)
finite = st.floats(-1e300, 1e300, allow_subnormal=True)


def test_saturation_and_envelopes() -> None:
    out = np.zeros(3)
    q, dq = np.array([0.0, -1.0, 0.0]), np.zeros(3)
    np.testing.assert_array_equal(limit_torque(LIMITS, np.array([50.0, -50.0, 5.0]), q, dq, out),
                                  [40.0, -40.0, 5.0])
    # hip beyond its upper limit: pushing further up is removed, pushing back stays
    q = np.array([2.0, -1.0, -0.8])
    np.testing.assert_array_equal(limit_torque(LIMITS, np.array([5.0, 1.0, -3.0]), q, dq, out),
                                  [0.0, 1.0, 0.0])
    np.testing.assert_array_equal(limit_torque(LIMITS, np.array([-5.0, 1.0, 3.0]), q, dq, out),
                                  [-5.0, 1.0, 3.0])
    # knee too fast in the negative direction: only positive torque is allowed
    dq = np.array([0.0, -12.0, 0.0])
    q = np.zeros(3)
    np.testing.assert_array_equal(limit_torque(LIMITS, np.array([1.0, -2.0, 1.0]), q, dq, out),
                                  [1.0, 0.0, 1.0])


def test_first_non_finite_names_the_signal_and_joint() -> None:
    ok = np.zeros(3)
    assert first_non_finite(LIMITS.names, position=ok, torque=ok) is None
    assert first_non_finite(LIMITS.names, position=ok,
                            torque=np.array([0.0, 0.0, -np.inf])) == "torque of ankle = -inf"


@settings(max_examples=2000, deadline=None)
@given(arrays(np.float64, 3, elements=anything), arrays(np.float64, 3, elements=anything),
       arrays(np.float64, 3, elements=anything))
def test_fuzz_only_finite_in_limit_commands_pass(tau: np.ndarray, q: np.ndarray,
                                                 dq: np.ndarray) -> None:
    """The daemon's order: check every input and output for finiteness, then limit."""
    problem = first_non_finite(LIMITS.names, position=q, velocity=dq, torque=tau)
    if problem is not None:
        assert not (np.isfinite(q).all() and np.isfinite(dq).all() and np.isfinite(tau).all())
        return
    out = limit_torque(LIMITS, tau, q, dq, np.zeros(3))
    assert np.isfinite(out).all()
    assert (np.abs(out) <= LIMITS.tau_max_nm).all()


@settings(max_examples=2000, deadline=None)
@given(arrays(np.float64, 3, elements=finite), arrays(np.float64, 3, elements=finite),
       arrays(np.float64, 3, elements=finite))
def test_fuzz_no_torque_pushes_further_out_of_a_limit(tau: np.ndarray, q: np.ndarray,
                                                      dq: np.ndarray) -> None:
    out = limit_torque(LIMITS, tau, q, dq, np.zeros(3))
    above = (q >= LIMITS.q_max_rad) | (dq >= LIMITS.dq_max_rad_s)
    below = (q <= LIMITS.q_min_rad) | (dq <= -LIMITS.dq_max_rad_s)
    assert (out[above] <= 0.0).all()
    assert (out[below] >= 0.0).all()
    inside = ~(above | below)
    np.testing.assert_array_equal(out[inside],
                                  np.clip(tau, -LIMITS.tau_max_nm, LIMITS.tau_max_nm)[inside])
