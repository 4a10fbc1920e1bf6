"""The desired trajectory's cost per sample: ``SmoothStart.desired_floats``, the daemon's path.

Thread CPU (``time.thread_time_ns``) per call over loops of ``--calls`` samples 1 ms apart on
S1-slow, after the start blend and inside it, the median and spread of ``--repeat`` loops. It
says which build of :mod:`tdarc_hil.model.trajectory` ran (``TDARC_KERNEL=interpreted`` in the
environment measures the interpreted one).

Usage: ``python benchmarks/trajectory_speed.py [--calls 20000] [--repeat 7]``.
"""

from __future__ import annotations

import argparse
import os
import statistics
import time

import numpy as np

from tdarc_hil.base.resources import config_path
from tdarc_hil.model import trajectory
from tdarc_hil.model.config import load_robot
from tdarc_hil.model.scenario import Scenario


def _loops(t0_s: float, step_s: float, calls: int, repeat: int) -> list[float]:
    cfg = load_robot(config_path("ccub.toml"))
    scenario = Scenario.load(config_path("scenarios/s1-slow.toml"), joints=cfg.joint_table)
    n = len(cfg.joint_table)
    start = scenario.smooth_start(scenario.home_q_rad + 0.01, 0.0, q_min_rad=np.full(n, -3.0),
                                  q_max_rad=np.full(n, 3.0))
    desired = start.desired_floats
    out = []
    for _ in range(repeat):
        cpu0 = time.thread_time_ns()
        for k in range(calls):
            desired(t0_s + k * step_s)
        out.append((time.thread_time_ns() - cpu0) / calls / 1e3)
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    ap.add_argument("--calls", type=int, default=20_000)
    ap.add_argument("--repeat", type=int, default=7)
    args = ap.parse_args()
    load = os.getloadavg()[0]
    for what, t0, step in (("after the blend", 5.0, 1e-3), ("in the blend", 0.5, 1e-5)):
        us = _loops(t0, step, args.calls, args.repeat)
        print(f"desired_floats {what}: {statistics.median(us):.2f} us per sample"
              f" ({min(us):.2f}-{max(us):.2f}) thread CPU")
    print(f"trajectory {trajectory.IMPLEMENTATION} ({trajectory.WHY}); load average"
          f" {load:.1f}-{os.getloadavg()[0]:.1f} on {os.cpu_count()} CPUs")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
