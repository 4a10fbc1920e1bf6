"""The fused kernel against the reference chain it replaces, per leg and sample.

The reference is what the daemon ran before :mod:`tdarc_hil.control.kernel`:
``JointController.update`` (estimation and ``control_step`` in numpy), the finiteness check,
``limit_torque`` and ``applied``. Both run the cCub's right leg with the config's TDARC parameters
on the same 20,000 samples of a slow sine; the figure is the CPU time of this thread per sample
(not wall time, which a shared machine inflates), over ``--repeat`` runs.

Usage: ``python benchmarks/kernel_speed.py [--repeat 5]``.
"""

from __future__ import annotations

import argparse
import math
import statistics
import time

import numpy as np

from tdarc_hil.base.resources import config_path
from tdarc_hil.control.estimation import DelayEstimator
from tdarc_hil.control.kernel import LegKernel
from tdarc_hil.control.laws import JointController
from tdarc_hil.control.safety import JointLimits, limit_torque
from tdarc_hil.model.config import load_robot

N = 20_000


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=5)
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

    def kernel() -> float:
        ker = LegKernel(params, limits, (0, 1, 2),
                        velocity_cutoff_hz=cfg.safety.velocity_cutoff_hz,
                        accel_cutoff_hz=c.accel_cutoff_hz)
        dq, out = np.zeros(3), np.zeros(3)
        t0 = time.thread_time()
        for k in range(N):
            tau = ker.step(qs[k].tolist(), dq.tolist(), q_d[k], zero6, zero6, 0.001)
            if tau is not None:
                out[:] = tau
        return (time.thread_time() - t0) / N * 1e6

    ref = [reference() for _ in range(args.repeat)]
    ker = [kernel() for _ in range(args.repeat)]
    print(f"per leg and sample, thread CPU, {args.repeat} runs of {N}:"
          f" reference {statistics.median(ref):.1f} us ({min(ref):.1f}-{max(ref):.1f}),"
          f" kernel {statistics.median(ker):.1f} us ({min(ker):.1f}-{max(ker):.1f}),"
          f" {statistics.median(ref) / statistics.median(ker):.1f}x")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
