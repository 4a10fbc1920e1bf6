"""The desired trajectory's per-sample arithmetic, on Python floats (the daemon's 1 kHz path).

Plain functions of floats and lists of floats, no state: :class:`~tdarc_hil.model.scenario.
SmoothStart` (:meth:`~tdarc_hil.model.scenario.SmoothStart.desired_floats`, the entry point,
which tests may patch) and :class:`~tdarc_hil.model.scenario.Scenario` hold the parameters and
call these. The law is the module docstring's of :mod:`tdarc_hil.model.scenario`::

    q_d(t) = home + amplitude * r(t) * (1 - cos(w t)) / 2,    w = 2 pi / period_s

with the C2 ramp ``r(t) = smootherstep(t / ramp_s)``; positions beyond a limit held at it (zero
velocity and acceleration there); then the blend from the measured pose ``q0`` at arming,
``q = q0 + b(u) (q_traj - q0)``, ``u = (t - t_start) / blend_s``.

Compiled build. The same source, compiled by mypyc (``scripts/build_compiled.py``, which
``scripts/setup.sh`` runs), evaluates a sample in a fraction of the interpreted time: every
float is typed, so the compiled code keeps them unboxed. On import this source looks for its
compiled copy and uses its functions only if it was built from exactly this file
(:func:`tdarc_hil.base.compiled.load`; ``TDARC_KERNEL=interpreted`` keeps the source);
:data:`IMPLEMENTATION` says which. Both do the same IEEE double operations in the same order
(``-ffp-contract=off``: no fused multiply-add; ``math.cos`` and ``math.sin`` are the C
library's either way), so ``tests/test_scenario.py`` holds them bit for bit equal over random
times and every branch.
"""

from __future__ import annotations

import math
from typing import Final

from tdarc_hil.base import compiled

__all__ = ["IMPLEMENTATION", "desired", "shape", "smootherstep"]

Floats = list[float]


def smootherstep(u: float) -> tuple[float, float, float]:
    """The C2 ramp ``6u^5 - 15u^4 + 10u^3`` on [0, 1] and its first two derivatives in u."""
    if u <= 0.0:
        return 0.0, 0.0, 0.0
    if u >= 1.0:
        return 1.0, 0.0, 0.0
    v = 1.0 - u
    return (
        u * u * u * (10.0 + u * (6.0 * u - 15.0)),
        30.0 * u * u * v * v,
        60.0 * u * v * (v - u),
    )


def shape(t_s: float, omega: float, ramp_s: float) -> tuple[float, float, float]:
    """The scalar ``g = r(t) (1 - cos wt) / 2`` and its first two time derivatives (0 before
    the start)."""
    if t_s <= 0.0:
        return 0.0, 0.0, 0.0
    w = omega
    c = math.cos(w * t_s)
    s = 0.5 * (1.0 - c)
    s1 = 0.5 * w * math.sin(w * t_s)
    s2 = 0.5 * w * w * c
    r, r1, r2 = smootherstep(t_s / ramp_s)
    r1 /= ramp_s
    r2 /= ramp_s * ramp_s
    return r * s, r1 * s + r * s1, r2 * s + 2.0 * r1 * s1 + r * s2


def desired(t_s: float, omega: float, ramp_s: float, amp: Floats, home: Floats, lo: Floats,
            hi: Floats, q0: Floats, t_start_s: float,
            blend_s: float) -> tuple[Floats, Floats, Floats, bool]:
    """``(q, dq, ddq)`` at ``t_s`` as three new lists, and whether a position was held at a
    limit: the trajectory (``amp``, ``home``), held within ``lo`` .. ``hi`` (``np.clip``,
    with zero velocity and acceleration where it clips), blended from the pose ``q0`` held at
    ``t_start_s`` over ``blend_s`` (0: no blend). All lists have one value per joint."""
    g0, g1, g2 = shape(t_s, omega, ramp_s)
    n = len(amp)
    q = [0.0] * n
    dq = [0.0] * n
    ddq = [0.0] * n
    held = False
    for i in range(n):
        a = amp[i]
        x = a * g0 + home[i]
        low = lo[i]
        high = hi[i]
        if x < low or x > high:
            held = True
            x = low if low > x else x  # max(x, low)
            q[i] = high if high < x else x  # min(., high)
        else:
            q[i] = x
            dq[i] = a * g1
            ddq[i] = a * g2
    u = (t_s - t_start_s) / blend_s if blend_s > 0.0 else 1.0
    if u >= 1.0:
        return q, dq, ddq, held
    b, b1, b2 = smootherstep(u)
    b1 /= blend_s
    b2 /= blend_s * blend_s
    k1 = 2.0 * b1
    for i in range(n):
        start = q0[i]
        e = q[i] - start
        ddq[i] = ddq[i] * b + k1 * dq[i] + b2 * e
        dq[i] = dq[i] * b + b1 * e
        q[i] = e * b + start
    return q, dq, ddq, held


#: The names a compiled build replaces.
API: Final = ("smootherstep", "shape", "desired")
#: The interpreted source's definitions of :data:`API`, whichever build the names are.
interpreted: Final = {name: globals()[name] for name in API}
#: ``"compiled"`` or ``"interpreted"``: which build the module's names are; and why, in one
#: line (:func:`tdarc_hil.base.compiled.adopt`).
IMPLEMENTATION, WHY = compiled.adopt(globals(), API)
