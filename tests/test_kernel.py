"""The fused kernel against the reference chain: estimation, control_step, limit_torque.

The contract: for any parameters the reference accepts and any sequence of samples, the
kernel's torque, raw law output, gains, branch, bound flags and estimator state equal the
reference's to 1e-12 relative (of the value, or of 1 near zero). Hypothesis draws the
parameters (every law, rad/deg units, dead zone, leakage, projection, diagonal and full KP/KD,
filters) and the samples (near and beyond the limits, large errors that saturate); the cases
below force each branch of (33) and (49), the projection, saturation and each envelope, and
assert that they happened.
"""

from __future__ import annotations

import hashlib
import importlib
import math
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from tdarc_hil.base import compiled
from tdarc_hil.base.errors import ParameterError
from tdarc_hil.control import kernel
from tdarc_hil.control.estimation import DelayEstimator
from tdarc_hil.control.kernel import LegKernel
from tdarc_hil.control.laws import AT_UPPER, Branch, JointController
from tdarc_hil.control.safety import JointLimits, limit_torque
from tdarc_hil.model.params import ControllerKind, ControlParams
from tests.helpers.builds import needs_build

TOL = 1e-12
#: The interpreted kernel, run beside the compiled one (when that is what LegKernel is) by
#: every test below: the two must give the very same doubles, state included.
TWIN = None if kernel.IMPLEMENTATION == "interpreted" else kernel.interpreted["LegKernel"]


@dataclass
class Sample:
    q: list[float]
    dq: list[float]
    q_d: list[float]
    dq_d: list[float]
    ddq_d: list[float]
    dt_s: float


class Reference:
    """The daemon's chain before the kernel: JointController, finiteness, limit_torque."""

    def __init__(self, params: ControlParams, limits: JointLimits, vc: float, ac: float,
                 scale: float = 1.0):
        self.ctrl = JointController(params, DelayEstimator(params.n, vc, ac))
        self.limits = limits
        self.scale = scale
        self.out = np.zeros(params.n)

    def step(self, s: Sample) -> tuple[list[float], list[float] | None]:
        q = np.array(s.q)
        raw = self.ctrl.update(q, None, np.array(s.q_d), np.array(s.dq_d),
                               np.array(s.ddq_d), s.dt_s)
        raw_l = raw.tolist()
        if not math.isfinite(float(raw.sum())):
            return raw_l, None
        limit_torque(self.limits, raw, q, np.array(s.dq), self.out)
        if self.scale != 1.0:
            self.out *= self.scale
        self.ctrl.applied(self.out)
        return raw_l, self.out.tolist()


def close(a: float, b: float) -> bool:
    if math.isnan(a) or math.isnan(b):
        return math.isnan(a) and math.isnan(b)
    if math.isinf(a) or math.isinf(b):
        return a == b
    return abs(a - b) <= TOL * max(abs(a), abs(b), 1.0)


def assert_same(ref: Reference, ker: LegKernel, k: int, raw: list[float],
                out: list[float] | None, got: list[float] | None) -> None:
    where = f"sample {k}"
    assert (out is None) == (got is None), where
    assert all(close(a, b) for a, b in zip(raw, ker.raw_tau, strict=True)), (where, raw,
                                                                              ker.raw_tau)
    if out is not None and got is not None:
        assert all(close(a, b) for a, b in zip(out, got, strict=True)), (where, out, got)
    st_ = ref.ctrl.state
    est = ref.ctrl.estimator
    assert ker.samples == est.samples, where
    assert all(close(a, b) for a, b in zip(est.velocity.tolist(), ker.velocity, strict=True))
    assert all(close(a, b) for a, b in zip(est.accel_delayed.tolist(), ker.accel_delayed,
                                           strict=True))
    at_upper = ((st_.at_bound[0] == AT_UPPER) + 2 * (st_.at_bound[1] == AT_UPPER)
                + 4 * st_.c_at_max)
    ref_gains = (float(st_.beta[0]), float(st_.beta[1]), st_.c, st_.s_norm, st_.xi_norm,
                 float(at_upper))
    assert all(close(a, b) for a, b in zip(ref_gains, ker.gains, strict=True)), (
        where, ref_gains, ker.gains)
    assert ker.branch is st_.branch, where
    assert ker.at_bound == st_.at_bound.tolist(), where
    assert ker.c_at_max == st_.c_at_max, where
    assert all(close(a, b) for a, b in zip(ref.ctrl.tau_applied.tolist(), ker.tau_applied,
                                           strict=True))


def _bits(values: object) -> bytes:
    return np.array(values, dtype=np.float64).tobytes()


def _twin_bits(values: object) -> bytes:
    """The bits of each double, every NaN as one: IEEE 754 leaves the sign and payload of a
    NaN an operation returns open, and which of two NaN operands propagates depends on the
    order in which the C compiler puts the operands of ``a + b`` (a NaN torque is refused all
    the same, and ``repr`` prints any NaN as ``nan``)."""
    a = np.array(values, dtype=np.float64)
    a[np.isnan(a)] = np.nan
    return a.tobytes()


def state_of(k: LegKernel) -> tuple[object, ...]:
    """Everything a kernel computes and keeps, floats as their bits (:func:`_twin_bits`)."""
    return (_twin_bits(k.raw_tau), _twin_bits(k.gains), _twin_bits(k.velocity),
            _twin_bits(k.accel_delayed), _twin_bits(k.tau_applied), k.branch, list(k.at_bound),
            k.samples, k.c_at_max, k.has_s_prev)


def assert_twins(ker: LegKernel, twin: LegKernel | None, got: list[float] | None,
                 want: list[float] | None, where: str) -> None:
    """The compiled kernel and its interpreted twin agree bit for bit (None: not compiled)."""
    if twin is None:
        return
    assert type(ker) is not type(twin)
    assert (got is None) == (want is None), where
    if got is not None and want is not None:
        assert _twin_bits(got) == _twin_bits(want), (where, got, want)
    assert state_of(ker) == state_of(twin), where


def run_both(params: ControlParams, limits: JointLimits, samples: list[Sample],
             vc: float = 0.0, ac: float = 0.0,
             scale: float = 1.0) -> tuple[Reference, LegKernel, set[Branch]]:
    """The kernel against the reference, and (compiled) against its interpreted twin."""
    ref = Reference(params, limits, vc, ac, scale)
    ker, twin = (None if cls is None else cls(params, limits, velocity_cutoff_hz=vc,
                                              accel_cutoff_hz=ac, torque_scale=scale)
                 for cls in (LegKernel, TWIN))
    assert ker is not None
    branches: set[Branch] = set()
    for k, s in enumerate(samples):
        raw, out = ref.step(s)
        got = ker.step(s.q, s.dq, s.q_d, s.dq_d, s.ddq_d, s.dt_s)
        assert_same(ref, ker, k, raw, out, got)
        want = None if twin is None else twin.step(s.q, s.dq, s.q_d, s.dq_d, s.ddq_d, s.dt_s)
        assert_twins(ker, twin, got, want, f"sample {k}")
        branches.add(ker.branch)
        if out is None:  # the daemon faults and resets both
            ref.ctrl.reset()
            ker.reset()
            assert_same(ref, ker, k, ref.ctrl.state.tau.tolist(), [], [])
            if twin is not None:
                twin.reset()
                assert_twins(ker, twin, None, None, f"reset after sample {k}")
    return ref, ker, branches


# -- strategies -----------------------------------------------------------------------------

finite = st.floats(-1e3, 1e3, allow_nan=False, allow_infinity=False)
small = st.floats(-2.0, 2.0, allow_nan=False, allow_infinity=False)


@st.composite
def spd(draw: st.DrawFn, n: int, lo: float, hi: float,
        diagonal: bool = False) -> list[list[float]] | list[float]:
    """A diagonal (vector) or a full symmetric positive definite matrix."""
    diag = [draw(st.floats(lo, hi)) for _ in range(n)]
    if n == 1 or diagonal or draw(st.booleans()):
        return diag
    m = np.diag(diag)
    for i in range(n):
        for j in range(i + 1, n):
            off = draw(st.floats(-0.3, 0.3)) * min(diag[i], diag[j]) / n
            m[i, j] = m[j, i] = off
    return m.tolist()  # diagonally dominant: positive definite


@st.composite
def law(draw: st.DrawFn, n: int | None = None,
        diagonal: bool = False) -> tuple[ControlParams, JointLimits, float, float, float]:
    n = draw(st.integers(1, 3)) if n is None else n
    kind = draw(st.sampled_from(list(ControllerKind)))
    lower = [draw(st.floats(0.0, 0.5)), draw(st.floats(0.0, 0.5))]
    init = [lo + draw(st.floats(0.0, 1.0)) for lo in lower]
    beta_max = [math.inf if draw(st.booleans()) else b + draw(st.floats(0.0, 0.5))
                for b in init]
    params = ControlParams.build(
        kind, n,
        mbar=[draw(st.floats(0.005, 2.0)) for _ in range(n)],
        kp=draw(spd(n, 1.0, 400.0, diagonal)), kd=draw(spd(n, 1.0, 60.0, diagonal)),
        q_lyap=draw(st.floats(0.2, 5.0)), eps=draw(st.floats(1e-6, 1.0)),
        alpha=draw(st.floats(1.01, 10.0)),
        gamma=[draw(st.floats(0.01, 50.0)), draw(st.floats(0.01, 50.0))],
        beta_lower=lower, beta_init=init,
        adaptive_units=draw(st.sampled_from(["rad", "deg"])),
        deadzone=draw(st.sampled_from([0.0, 1e-3, 0.05, 1.0])),
        leakage=[draw(st.sampled_from([0.0, 0.1, 5.0])) for _ in range(2)],
        beta_max=beta_max,
        c_max=draw(st.sampled_from([math.inf, 0.05, 0.5, 3.0])),
    )
    q_min = [draw(st.floats(-2.0, -0.1)) for _ in range(n)]
    limits = JointLimits(
        names=tuple(f"j{i}" for i in range(n)),
        tau_max_nm=np.array([draw(st.floats(0.5, 50.0)) for _ in range(n)]),
        q_min_rad=np.array(q_min),
        q_max_rad=np.array([lo + draw(st.floats(0.2, 3.0)) for lo in q_min]),
        dq_max_rad_s=np.array([draw(st.floats(0.5, 20.0)) for _ in range(n)]),
    )
    vc = draw(st.sampled_from([0.0, 30.0, 300.0]))
    ac = draw(st.sampled_from([0.0, 50.0]))
    scale = draw(st.sampled_from([1.0, 0.25, 1e-3]))
    return params, limits, vc, ac, scale


@st.composite
def samples(draw: st.DrawFn, n: int) -> list[Sample]:
    count = draw(st.integers(1, 12))
    out = []
    q = [draw(small) for _ in range(n)]
    for _ in range(count):
        q = [x + draw(st.floats(-0.05, 0.05)) if draw(st.booleans()) else draw(small)
             for x in q]
        out.append(Sample(
            q=q, dq=[draw(st.floats(-25.0, 25.0)) for _ in range(n)],
            q_d=[draw(small) for _ in range(n)], dq_d=[draw(st.floats(-5.0, 5.0))
                                                      for _ in range(n)],
            ddq_d=[draw(finite) for _ in range(n)],
            dt_s=draw(st.sampled_from([0.001, 0.0005, 0.0013, 0.004]))))
    return out


@settings(max_examples=400, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(data=st.data())
def test_the_kernel_equals_the_reference_chain(data: st.DataObject) -> None:
    params, limits, vc, ac, scale = data.draw(law())
    run_both(params, limits, data.draw(samples(params.n)), vc, ac, scale)


BUILDS = [LegKernel] if TWIN is None else [LegKernel, TWIN]


@pytest.mark.parametrize("build", BUILDS, ids=[kernel.IMPLEMENTATION, "interpreted"][
    :len(BUILDS)])
@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(data=st.data())
def test_the_unrolled_leg_of_three_joints_is_the_general_path_bit_for_bit(
        build: type[LegKernel], data: st.DataObject) -> None:
    """A leg of three joints with diagonal gains (the robot's) runs an unrolled copy of the
    kernel's loops; it must give the very same doubles, state included, sample for sample."""
    params, limits, vc, ac, scale = data.draw(law(n=3, diagonal=True))
    fast, general = (build(params, limits, velocity_cutoff_hz=vc, accel_cutoff_hz=ac,
                           torque_scale=scale) for _ in range(2))
    general._fast3 = False
    assert fast._fast3
    for s in data.draw(samples(3)):
        got, want = (k.step(s.q, s.dq, s.q_d, s.dq_d, s.ddq_d, s.dt_s)
                     for k in (fast, general))
        assert (got is None) == (want is None)
        if got is not None and want is not None:
            assert _bits(got) == _bits(want)
        for k in (fast, general):
            if got is None:
                k.reset()
        assert _bits(fast.raw_tau) == _bits(general.raw_tau)
        assert _bits(fast.gains) == _bits(general.gains)
        assert _bits(fast.velocity + fast.accel_delayed + fast.tau_applied) == _bits(
            general.velocity + general.accel_delayed + general.tau_applied)
        assert (fast.branch, fast.at_bound, fast.samples) == (
            general.branch, general.at_bound, general.samples)


# -- every branch, forced ---------------------------------------------------------------------

LIMITS3 = JointLimits(names=("hip", "knee", "ankle"), tau_max_nm=np.array([40.0, 40.0, 30.0]),
                      q_min_rad=np.array([-1.0, -2.0, -0.8]),
                      q_max_rad=np.array([1.5, 0.1, 0.8]),
                      dq_max_rad_s=np.array([10.0, 10.0, 10.0]))


def paper(kind: str, **kw: object) -> ControlParams:
    base: dict[str, object] = {"mbar": 0.037, "kp": 144.0, "kd": 24.0, "eps": 5e-5,
                               "alpha": 4.0}
    base.update(kw)
    return ControlParams.build(kind, 3, **base)  # type: ignore[arg-type]


def track(n_samples: int, amp: float, *, q0: float = 0.1, freq: float = 3.0,
          dq: float = 0.0, ddq: float = 0.0) -> list[Sample]:
    """q lags a sine by a growing, then shrinking error: s rises, then falls."""
    out = []
    for k in range(n_samples):
        t = k * 0.001
        q_d = [q0 + amp * math.sin(freq * t + j) for j in range(3)]
        lag = amp * 0.2 * math.sin(math.pi * k / n_samples)
        out.append(Sample(q=[x - lag for x in q_d], dq=[dq] * 3, q_d=q_d,
                          dq_d=[amp * freq * math.cos(freq * t + j) for j in range(3)],
                          ddq_d=[ddq] * 3, dt_s=0.001))
    return out


@pytest.mark.parametrize("units", ["rad", "deg"])
def test_tdarc_takes_both_branches_of_33_and_the_lower_bound_rule(units: str) -> None:
    params = paper("tdarc", adaptive_units=units, gamma=(50.0, 50.0))
    _, ker, branches = run_both(params, LIMITS3, track(400, 0.3))
    assert {Branch.INCREASE, Branch.DECREASE} <= branches
    assert ker.beta0 > 0.0 and ker.beta1 > 0.0


def test_artdc_takes_both_branches_of_49() -> None:
    _, ker, branches = run_both(paper("artdc", gamma=(50.0, 50.0)), LIMITS3, track(400, 0.3))
    assert {Branch.INCREASE, Branch.DECREASE} <= branches
    assert ker.beta0 == ker.c > 0.0


@pytest.mark.parametrize("kind", ["tdarc", "artdc"])
def test_dead_zone_holds_and_leakage_and_projection_bound_the_gains(kind: str) -> None:
    held = paper(kind, deadzone=1e9)
    _, ker, branches = run_both(held, LIMITS3, track(50, 0.3))
    assert branches == {Branch.NONE, Branch.HOLD} and ker.beta0 == 0.0
    capped = paper(kind, gamma=(1e4, 1e4), beta_max=(0.05, 0.02), leakage=(2.0, 2.0),
                   beta_lower=(0.01, 0.0), beta_init=(0.01, 0.0))
    _, ker, _ = run_both(capped, LIMITS3, track(300, 0.5))
    assert ker.at_bound[0] == AT_UPPER and ker.beta0 == 0.05
    # the cap on c bites where beta1_hat ||xi|| would take c past it
    cut = paper(kind, gamma=(1e4, 1e4), beta_init=(0.5, 5.0), c_max=0.6)
    _, ker, _ = run_both(cut, LIMITS3, track(100, 0.5))
    assert ker.c_at_max and ker.c == 0.6 and int(ker.gains[5]) & 4


def test_tdc_saturation_and_every_envelope() -> None:
    params = paper("tdc")
    # a large error saturates; q beyond each limit and dq beyond the velocity limit
    # remove the outward torque of that joint only
    cases = [
        Sample([0.0, -0.5, 0.0], [0.0] * 3, [9.0, -9.5, 0.0], [0.0] * 3, [0.0] * 3, 0.001),
        Sample([1.6, -0.5, 0.0], [0.0] * 3, [9.0, -0.5, 0.0], [0.0] * 3, [0.0] * 3, 0.001),
        Sample([0.0, -2.1, 0.0], [0.0] * 3, [0.0, -9.0, 0.0], [0.0] * 3, [0.0] * 3, 0.001),
        Sample([0.0, -0.5, 0.0], [0.0, 0.0, 11.0], [0.0, -0.5, 5.0], [0.0] * 3, [0.0] * 3,
               0.001),
        Sample([0.0, -0.5, 0.0], [0.0, 0.0, -11.0], [0.0, -0.5, -5.0], [0.0] * 3, [0.0] * 3,
               0.001),
    ]
    outs = []
    for case in cases:
        # held still at the case's pose first (no velocity estimate, no error), then the case
        still = Sample(case.q, [0.0] * 3, case.q, [0.0] * 3, [0.0] * 3, 0.001)
        _, ker, _ = run_both(params, LIMITS3, [still] * 3 + [case])
        outs.append(list(ker.tau_applied))  # what the case's step returned (scale 1)
    assert outs[0][0] == 40.0 and outs[0][1] == -40.0  # saturated both ways
    assert outs[1][0] == 0.0  # beyond q_max, pushing out: removed
    assert outs[2][1] == 0.0  # beyond q_min, pushing out
    assert outs[3][2] == 0.0 and outs[4][2] == 0.0  # beyond +-dq_max, pushing on


@pytest.mark.filterwarnings("ignore:overflow encountered:RuntimeWarning")  # the reference's
def test_a_non_finite_law_output_is_refused_and_nothing_is_applied() -> None:
    params = paper("tdarc", mbar=1.0)  # two finite torques of 1.7e308 overflow their sum
    seq = [Sample([0.0, -0.5, 0.0], [0.0] * 3, [0.0, -0.5, 0.0], [0.0] * 3, [0.0] * 3, 0.001)
           ] * 3 + [Sample([0.0, -0.5, 0.0], [0.0] * 3, [0.0, -0.5, 0.0], [0.0] * 3,
                           [1.7e308, 1.7e308, 0.0], 0.001)]
    ref = Reference(params, LIMITS3, 0.0, 0.0)
    ker = LegKernel(params, LIMITS3)
    for k, s in enumerate(seq):
        raw, out = ref.step(s)
        got = ker.step(s.q, s.dq, s.q_d, s.dq_d, s.ddq_d, s.dt_s)
        assert_same(ref, ker, k, raw, out, got)
    assert got is None and out is None and ker.tau_applied == [0.0] * 3


# -- the compiled build and its interpreted source ----------------------------------------------

anything = st.one_of(small, small, finite, st.floats(allow_nan=True, allow_infinity=True,
                                                     allow_subnormal=True))


@st.composite
def wild_samples(draw: st.DrawFn, n: int) -> list[Sample]:
    """Samples with any double anywhere (NaN, +-inf, huge, subnormal), and any dt."""
    def vec() -> list[float]:
        return [draw(anything) for _ in range(n)]
    dt = st.one_of(st.sampled_from([0.001, 0.0005, 0.004]), st.floats(allow_nan=True))
    return [Sample(vec(), vec(), vec(), vec(), vec(), draw(dt))
            for _ in range(draw(st.integers(1, 10)))]


@needs_build("tdarc_hil.control.kernel", kernel.IMPLEMENTATION, kernel.WHY)
@settings(max_examples=600, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(data=st.data())
def test_the_compiled_kernel_is_its_interpreted_source_bit_for_bit(data: st.DataObject) -> None:
    """Compiled by scripts/build_compiled.py (CI builds it: there a missing build fails), the
    kernel must compute what its source interpreted computes: the same doubles, the same
    state and branch, the same refusals, for any parameters, state and input."""
    assert TWIN is not None, kernel.WHY
    params, limits, vc, ac, scale = data.draw(law())
    ker, twin = (cls(params, limits, velocity_cutoff_hz=vc, accel_cutoff_hz=ac,
                     torque_scale=scale) for cls in (LegKernel, TWIN))
    for k, s in enumerate(data.draw(wild_samples(params.n))):
        results: list[tuple[str, object]] = []
        for x in (ker, twin):
            try:
                results.append(("ok", x.step(s.q, s.dq, s.q_d, s.dq_d, s.ddq_d, s.dt_s)))
            except ParameterError as err:
                results.append(("refused", str(err)))
        (how, got), (how_twin, want) = results
        assert (how, how == "refused" and got) == (how_twin, how_twin == "refused" and want)
        if how == "ok":
            assert isinstance(got, list | None) and isinstance(want, list | None)
            assert_twins(ker, twin, got, want, f"sample {k}")
        if how == "refused" or got is None:
            ker.reset()
            twin.reset()
        assert state_of(ker) == state_of(twin), f"sample {k}"


def test_a_compiled_build_of_another_source_is_not_used(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """A compiled module runs only if the stamp beside it is its source's SHA-256."""
    monkeypatch.delenv("TDARC_KERNEL", raising=False)
    source = tmp_path / "kernel.py"
    source.write_text("# another version of the kernel\n")
    stamp = compiled.stamp_path(source)
    assert stamp.name == "_kernel_compiled.sha256"
    stamp.write_text("0" * 64 + "\n")
    build, why = compiled.compiled_build(source, stamp, "tdarc_hil.control.laws")
    assert build is None and "was built from another kernel.py" in why
    stamp.write_text(hashlib.sha256(source.read_bytes()).hexdigest() + "\n")
    build, why = compiled.compiled_build(source, stamp, "tdarc_hil.control.laws")
    assert build is not None and why.startswith("compiled")
    stamp.unlink()
    build, why = compiled.compiled_build(source, stamp, "tdarc_hil.control.laws")
    assert build is None and "without its stamp" in why
    build, why = compiled.compiled_build(source, stamp, "tdarc_hil.control._no_such")
    assert build is None and why.startswith("interpreted: no compiled build")


def test_every_compiled_module_is_named_and_reported_alike() -> None:
    assert compiled.compiled_name("tdarc_hil.control.kernel") == kernel.COMPILED_MODULE == (
        "tdarc_hil.control._kernel_compiled")
    assert "tdarc_hil.control.kernel" in compiled.MODULES
    for module in compiled.MODULES:
        importlib.import_module(module)
        assert compiled.status[module].startswith(("compiled (mypyc): ", "interpreted: "))
    assert compiled.status["tdarc_hil.control.kernel"] == kernel.WHY
    assert kernel.WHY.startswith(kernel.IMPLEMENTATION)


def test_the_environment_can_ask_for_every_interpreted_module(
        monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("TDARC_KERNEL", "interpreted")
    for module in compiled.MODULES:
        source = Path(importlib.import_module(module).__file__ or "")
        assert compiled.load(module, str(source)) == (
            None, "interpreted: TDARC_KERNEL=interpreted")
    # and in a fresh interpreter, every module is its source
    out = subprocess.run(
        [sys.executable, "-c", "import importlib, sys; from tdarc_hil.base import compiled;"
         " [importlib.import_module(m) for m in compiled.MODULES];"
         " print(sorted(set(compiled.status.values())))"],
        capture_output=True, text=True, check=True).stdout.strip()
    assert out == "['interpreted: TDARC_KERNEL=interpreted']"
