"""The daemon's cycle on the echo bus, back to back: its compute and CPU time without sleeps.

``tdarc-hil bench --interface echo`` times the real-time loop, whose figures on a shared VM
depend on what the host does while the loop sleeps (caches, frequency, other guests). This
runs the same :class:`~tdarc_hil.loop.daemon.Daemon` on the same
:class:`~tdarc_hil.bench.responders.EchoBus` with a clock that does not sleep, so every cycle
starts warm: ``compute`` (replies in -> torque frames out, the bench's figure), end-to-end
and the CPU time of the thread per cycle (``time.thread_time``), for TDARC and for the bare
exchange (``bypass_law``), ``--repeat`` times each, alternating. What it gives is the code's
cost, the floor under the bench's figures. It says which build of the control kernel ran
(``TDARC_KERNEL=interpreted`` in the environment measures the interpreted one).

A second figure, ``lockstep``, is the daemon's share of the in-process lock-step loop (the
demo's loop: :func:`~tdarc_hil.service.inprocess.run_in_process` on S1-slow, the emulator
served in the same thread): the thread CPU per cycle from the first cycle to the last (the
set-up left out) and, of it, what the emulator's service took
(:meth:`~sim_joints.lockstep.LockstepDriver.serve_queued`, timed around each call); the
rest is the daemon's side: its cycle, its buses, the recorder. ``--lockstep-seconds 0``
leaves it out. ``--config`` names the robot config of the lock-step figure (a drive
protocol's, ``configs/ccub-cia402.toml``, ``configs/ccub-odrive.toml``: its legs through
their links); the echo figure is the project's own protocol's (the echo bus plays its boards
only), ``--cycles 0`` leaves it out.

Usage: ``python benchmarks/cycle_cost.py [--cycles 10000] [--repeat 3] [--lockstep-seconds 10]
[--config configs/ccub.toml]``.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import statistics
import time

from tdarc_hil.base.resources import config_path
from tdarc_hil.bench.responders import EchoBus
from tdarc_hil.control import kernel
from tdarc_hil.loop.daemon import Daemon, DaemonState
from tdarc_hil.loop.timing import MonotonicClock
from tdarc_hil.model.config import load_robot
from tdarc_hil.model.scenario import Scenario


class _NoSleep(MonotonicClock):
    """CLOCK_MONOTONIC whose sleeps return at once: the next cycle starts now."""

    def sleep_until(self, deadline_ns: int) -> int:
        return time.monotonic_ns()


def _run(bypass: bool, cycles: int) -> tuple[float, float, float]:
    """compute p50, end-to-end p50 (us) and thread CPU per cycle (us) of one run."""
    cfg = load_robot(config_path("ccub.toml"))
    cfg = dataclasses.replace(cfg, safety=dataclasses.replace(
        cfg.safety, max_overruns=1 << 30, stale_periods=1000))
    scenario = Scenario.load(config_path("scenarios/s1-slow.toml"))
    buses = [EchoBus(leg.channel, leg.node_ids) for leg in cfg.legs]
    try:
        daemon = Daemon(cfg, scenario, buses, _NoSleep(), auto_arm=True, bypass_law=bypass)
        while daemon.state is not DaemonState.RUNNING:
            daemon.step()
        for _ in range(2000):  # the estimator and the adaptive gains settled
            daemon.step()
        daemon.compute.reset()
        daemon.end_to_end.reset()
        cpu0 = time.thread_time()
        for _ in range(cycles):
            daemon.step()
        cpu_us = (time.thread_time() - cpu0) / cycles * 1e6
        return (daemon.compute.percentiles().p50_us, daemon.end_to_end.percentiles().p50_us,
                cpu_us)
    finally:
        for bus in buses:
            bus.close()


def _lockstep(seconds: float, config: str) -> tuple[float, float]:
    """Thread CPU per cycle (us) of the in-process lock-step loop, and the emulator's part."""
    from sim_joints.lockstep import LockstepDriver
    from tdarc_hil.service.inprocess import run_in_process

    cfg = load_robot(config)
    scenario = Scenario.load(config_path("scenarios/s1-slow.toml"))
    serve = LockstepDriver.serve_queued
    emulator_ns = [0]
    marks: list[float] = []  # thread CPU at the first cycle and after the last

    def timed(driver: LockstepDriver) -> None:
        t0 = time.thread_time_ns()
        serve(driver)
        emulator_ns[0] += time.thread_time_ns() - t0

    def first_cycle(done_s: float, total_s: float) -> None:
        if not marks:  # called at cycle 0, then every 1/200 of the run
            marks.append(time.thread_time())
            emulator_ns[0] = 0

    LockstepDriver.serve_queued = timed  # type: ignore[method-assign]
    try:
        run = run_in_process(cfg, scenario, seconds, progress=first_cycle,
                             on_end=lambda _rec: marks.append(time.thread_time()))
    finally:
        LockstepDriver.serve_queued = serve  # type: ignore[method-assign]
    cycles = run.daemon.cycle
    return (marks[1] - marks[0]) / cycles * 1e6, emulator_ns[0] / cycles / 1e3


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cycles", type=int, default=10_000)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--lockstep-seconds", type=float, default=10.0)
    ap.add_argument("--config", default=str(config_path("ccub.toml")),
                    help="robot config of the lock-step figure (default configs/ccub.toml)")
    args = ap.parse_args()
    runs: dict[str, list[tuple[float, float, float]]] = {"tdarc": [], "bare": []}
    load = [os.getloadavg()[0]]
    for _ in range(args.repeat if args.cycles > 0 else 0):
        for name, rows in runs.items():
            rows.append(_run(name == "bare", args.cycles))
            load.append(os.getloadavg()[0])
    for name, rows in runs.items() if args.cycles > 0 else ():
        cols = list(zip(*rows, strict=True))
        print(f"{name:5s} " + ", ".join(
            f"{what} median {statistics.median(c):.1f} ({min(c):.1f}-{max(c):.1f})"
            for what, c in zip(("compute p50 us", "end-to-end p50 us", "CPU us/cycle"), cols,
                               strict=True)))
    if args.lockstep_seconds > 0:
        steps = [_lockstep(args.lockstep_seconds, args.config) for _ in range(args.repeat)]
        load.append(os.getloadavg()[0])
        total, emulator = ([row[i] for row in steps] for i in (0, 1))
        daemon = [a - b for a, b in zip(total, emulator, strict=True)]
        print(f"lockstep ({args.lockstep_seconds:g} s of S1-slow in process,"
              f" {load_robot(args.config).legs[0].protocol}) thread CPU per"
              f" cycle median {statistics.median(total):.1f} us"
              f" ({min(total):.1f}-{max(total):.1f}): emulator {statistics.median(emulator):.1f},"
              f" daemon side"
              f" {statistics.median(daemon):.1f} ({min(daemon):.1f}-{max(daemon):.1f})")
    if runs["tdarc"]:
        t = statistics.median(r[1] for r in runs["tdarc"])
        b = statistics.median(r[1] for r in runs["bare"])
        print(f"end-to-end p50 TDARC / bare {t / b:.2f}; {args.repeat} runs of {args.cycles}"
              " cycles each")
    print(f"host load average {min(load):.1f}-{max(load):.1f} on"
          f" {os.cpu_count()} CPUs; control kernel {kernel.WHY}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
