"""The fused kernel against the reference chain it replaces, per leg and sample.

The reference is what the daemon ran before :mod:`tdarc_hil.control.kernel`:
``JointController.update`` (estimation and ``control_step`` in numpy), the finiteness check,
``limit_torque`` and ``applied``. All run the cCub's right leg with the config's TDARC
parameters on the same 20,000 samples of a slow sine: the reference on numpy arrays, the kernel
on lists of floats (as the daemon calls it), interpreted and, when built
(``scripts/build_kernel.py``), compiled. The figure is the CPU time of this thread per sample
(not wall time, which a shared machine inflates), over ``--repeat`` runs.

Usage: ``python benchmarks/kernel_speed.py [--repeat 5] [--general]`` (``--general`` also times
the kernel's general path, its unrolled ``_step3`` left out).
"""

from __future__ import annotations

import argparse
import math
import statistics
import time

import numpy as np

from tdarc_hil.base.resources import config_path
from tdarc_hil.control import kernel as fused
from tdarc_hil.control.estimation import DelayEstimator
from tdarc_hil.control.laws import JointController
from tdarc_hil.control.safety import JointLimits, limit_torque
from tdarc_hil.model.config import load_robot

N = 20_000


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--general", action="store_true",
                    help="also time the kernel's general path (not the unrolled _step3)")
    args = ap.parse_args()
    cfg = load_robot(config_path("ccub.toml"))
    leg, c = cfg.legs[0], cfg.controller
    params = cfg.leg_params[0]
    limits = JointLimits.of(leg.joints)
    qs = [np.array([0.2 + 0.1 * math.sin(k * 0.003 + j) for j in range(3)]) for k in range(N)]
    q_d = [(q + 1e-4).tolist() + [0.0] * 3 for q in qs]
    zero6 = [0.0] * 6

    def reference() -> float:
        ctrl = JointController(params, DelayEstimator(3, cfg.safety.velocity_cutoff_hz,
                                                      c.accel_cutoff_hz))
        out, dq, z = np.zeros(3), np.zeros(3), np.zeros(3)
        qd = np.zeros(6)
        t0 = time.thread_time()
        for k in range(N):
            qd[:] = q_d[k]
            tau = ctrl.update(qs[k], None, qd[:3], z, z, 0.001)
            if math.isfinite(float(tau.sum())):
                limit_torque(limits, tau, qs[k], dq, out)
                ctrl.applied(out)
        return (time.thread_time() - t0) / N * 1e6

    q_lists = [q.tolist() for q in qs]
    dq_list = [0.0] * 3

    def kernel(build: type[fused.LegKernel], unrolled: bool = True) -> float:
        ker = build(params, limits, (0, 1, 2),
                    velocity_cutoff_hz=cfg.safety.velocity_cutoff_hz,
                    accel_cutoff_hz=c.accel_cutoff_hz)
        ker._fast3 = ker._fast3 and unrolled
        step = ker.step
        t0 = time.thread_time()
        for k in range(N):
            step(q_lists[k], dq_list, q_d[k], zero6, zero6, 0.001)
        return (time.thread_time() - t0) / N * 1e6

    def figure(xs: list[float]) -> str:
        return f"{statistics.median(xs):.2f} us ({min(xs):.2f}-{max(xs):.2f})"

    ref = [reference() for _ in range(args.repeat)]
    line = [f"reference {figure(ref)}"]
    builds = {"interpreted": fused.interpreted["LegKernel"]}
    if fused.IMPLEMENTATION == "compiled":
        builds["compiled"] = fused.LegKernel
    for name, build in builds.items():
        ker = [kernel(build) for _ in range(args.repeat)]
        line.append(f"kernel {name} {figure(ker)},"
                    f" {statistics.median(ref) / statistics.median(ker):.1f}x")
        if args.general:
            gen = [kernel(build, unrolled=False) for _ in range(args.repeat)]
            line.append(f"its general path {figure(gen)}")
    print(f"per leg and sample, thread CPU, {args.repeat} runs of {N}: " + "; ".join(line)
          + f" (the daemon runs: {fused.WHY})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
