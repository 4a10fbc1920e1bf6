"""Speed of the academic example (12): simulated controller steps per second, per law.

Each run is the paper's 10 s at L = 1 ms (10,000 controller samples, RK4 in 0.5 ms steps in
between), best of ``--repeat``; the real-time factor is simulated time over wall time.

Usage: ``python benchmarks/paper_speed.py [--repeat 5] [--json]``.
"""

from __future__ import annotations

import argparse
import json
import time

from tdarc_hil.studies.paper import simulate

RUNS = {"tdc": (25.0, 25.0), "artdc": (200.0, 200.0), "tdarc": (4.0, 4.0)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=5)
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    out = {}
    for law, (kp, kd) in RUNS.items():
        best = float("inf")
        for _ in range(args.repeat):
            t0 = time.perf_counter()
            r = simulate(law, kp=kp, kd=kd, L=0.001, b=1.0, T=10.0)
            best = min(best, time.perf_counter() - t0)
        out[law] = {"wall_s": best, "steps_per_s": r.steps / best,
                    "realtime_factor": r.T / best, "bounded": r.bounded}
    if args.json:
        print(json.dumps(out, indent=1))
        return
    for law, m in out.items():
        print(f"{law:6} 10 s at L = 1 ms in {m['wall_s']:.3f} s: {m['steps_per_s']:,.0f}"
              f" steps/s, {m['realtime_factor']:.0f}x real time")


if __name__ == "__main__":
    main()
