"""Rogue frames on a running robot's bus: what the daemon does, and how far the true joints go.

The daemon against the joint emulator in lock-step on python-can's virtual buses (S1-slow,
the shipped cCub config), armed at start; after ``--settle`` cycles of RUNNING a third node on
the right leg's bus plays one case, and the run goes on for ``--cycles`` more. Per case: the
daemon's first fault (reason, the cycles from the first rogue frame to it, its message) and
the worst excursion of any *true* (emulated) joint beyond its configured range over the run,
with the joint, and the true knee's worst distance from its desired position while RUNNING
after the case began (what a wrong reading does to the tracking). Cases (node 2 is the
right knee, range [-2.0, 0.05] rad):

- ``int24-min`` / ``int24-max``: a STATE frame of the knee at the wire's extreme
  position (-8.388608 / 8.388607 rad), ahead of the real board's reply, in each of 50
  cycles;
- ``knee-1.05``: one STATE frame of the knee at 1.05 rad, ahead of the real reply;
- ``dup-running``: a second board with the knee's node id answering every SYNC from then on
  with the true knee angle + 0.3 rad, ahead of the real reply;
- ``dup-from-start``: the same second board, there from the first cycle;
- ``foreign-disarm``: a COMMAND DISARM from another master, then an ARM 140 cycles later;
- ``foreign-torque``: TORQUE frames of another master (+5 N m on the knee), 50 cycles.

Usage: ``python benchmarks/rogue_frames.py [--cases int24-min,...] [--cycles 2000]``. It
imports only what the daemon had before its bus checks, so that it measures either tree.
"""

from __future__ import annotations

import argparse
import itertools
import logging
import os

import numpy as np

from drivers import protocol as p
from drivers.bus import open_bus
from sim_joints.emulator import Emulator
from tdarc_hil.base.resources import config_path
from tdarc_hil.loop.daemon import Daemon, DaemonState
from tdarc_hil.loop.timing import SimulatedClock
from tdarc_hil.model.config import BusInterface, load_robot
from tdarc_hil.model.scenario import Scenario
from tdarc_hil.service.session import open_buses

CASES = ("int24-min", "int24-max", "knee-1.05", "dup-running", "dup-from-start",
         "foreign-disarm", "foreign-torque")
_KNEE_NODE = 2
_ENABLED = int(p.StatusBits.ENABLED)
_unique = itertools.count()


def _state(node: int, q_rad: float, counter: int) -> tuple[int, bytes]:
    raw = max(-(1 << 23), min((1 << 23) - 1, round(q_rad * 1e6)))
    return p.make_state_frame(node, raw * 1e-6, 0.0, counter, _ENABLED)


def rogue_frames(case: str, n: int, counter: int, q_knee: float) -> list[tuple[int, bytes]]:
    """What the rogue node sends before the SYNC of the case's cycle ``n`` (from 0), the
    true knee at ``q_knee``."""
    if n < 0:
        return []
    if case in ("int24-min", "int24-max"):
        q = -8.388608 if case == "int24-min" else 8.388607
        return [_state(_KNEE_NODE, q, counter)] if n < 50 else []
    if case == "knee-1.05":
        return [_state(_KNEE_NODE, 1.05, counter)] if n == 0 else []
    if case.startswith("dup-"):
        return [_state(_KNEE_NODE, q_knee + 0.3, counter)]
    if case == "foreign-disarm":
        cmd = p.Command.DISARM if n == 0 else p.Command.ARM
        return [p.make_command_frame(cmd, 0)] if n in (0, 140) else []
    assert case == "foreign-torque"
    return ([p.make_torque_frame(0, (0.0, 5.0, 0.0), counter & 0xFF, enable=True)]
            if n < 50 else [])


def run_case(case: str, settle: int, cycles: int) -> dict[str, object]:
    """One case on a fresh robot; what the daemon did and the true joints' worst excursion."""
    tag = f"rogue{os.getpid()}-{next(_unique)}"
    cfg = load_robot(config_path("ccub.toml")).with_interface(BusInterface.VIRTUAL)
    cfg = cfg.with_channels([f"{tag}-{leg.name}" for leg in cfg.legs])
    sc = Scenario.load(config_path("scenarios/s1-slow.toml"))
    lo = np.array([j.q_min_rad for j in cfg.joints])
    hi = np.array([j.q_max_rad for j in cfg.joints])
    knee = cfg.joint_names.index("r_knee")
    worst, worst_joint = 0.0, "-"
    off_track = 0.0  # the true knee's worst distance from its desired position while RUNNING
    first_rogue: int | None = None
    with Emulator(cfg, sc, lockstep=True, seed=0) as emu:
        buses = open_buses(cfg)
        rogue = open_bus("virtual", cfg.legs[0].channel)
        try:
            daemon = Daemon(cfg, sc, buses, SimulatedClock(), auto_arm=True,
                            lockstep_peer_done=lambda k: emu.stats.lockstep_periods > k)
            start = 0
            if case != "dup-from-start":
                while daemon.state is not DaemonState.RUNNING and daemon.cycle < 50:
                    daemon.step()
                start = daemon.cycle + settle
            for _ in range(start + cycles):
                k = daemon.cycle
                counter = k & p.COUNTER_MASK
                frames = rogue_frames(case, k - start, counter,
                                      float(emu.snapshot().q_rad[knee]))
                for frame in frames:
                    rogue.send(*frame)
                    if first_rogue is None:
                        first_rogue = k
                daemon.step()
                q_true = emu.snapshot().q_rad
                beyond = np.maximum(q_true - hi, lo - q_true)
                i = int(np.argmax(beyond))
                if beyond[i] > worst:
                    worst, worst_joint = float(beyond[i]), cfg.joint_names[i]
                if daemon.state is DaemonState.RUNNING and k > start:
                    q_d = daemon._desired[0]
                    off_track = max(off_track, abs(float(q_true[knee]) - float(q_d[knee])))
            fault = daemon.faults[0] if daemon.faults else None
            return {
                "case": case,
                "fault": fault.reason.name if fault else "none",
                "cycles_after": (None if fault is None or first_rogue is None
                                 else fault.cycle - first_rogue),
                "message": fault.message if fault else "",
                "state": daemon.state.name,
                "worst_rad": worst,
                "worst_joint": worst_joint,
                "off_track_rad": off_track,
                "duplicates": sum(leg.counters.duplicate_frames for leg in daemon.legs),
            }
        finally:
            rogue.close()
            for bus in buses:
                bus.close()


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cases", default=",".join(CASES))
    ap.add_argument("--settle", type=int, default=200, help="cycles of RUNNING before a case")
    ap.add_argument("--cycles", type=int, default=2000, help="cycles from the case's start")
    args = ap.parse_args()
    logging.basicConfig(level=logging.CRITICAL)  # the faults are in the table
    print("| case | fault | cycles after the first rogue frame | worst true excursion beyond"
          " a limit (rad, joint) | true knee's worst distance from its desired position while"
          " RUNNING (rad) | state at the end | duplicates counted | message |")
    print("|---|---|---|---|---|---|---|---|")
    for case in args.cases.split(","):
        if case not in CASES:
            ap.error(f"unknown case {case!r}; one of {', '.join(CASES)}")
        r = run_case(case, args.settle, args.cycles)
        worst = "none" if r["worst_rad"] == 0.0 else f"{r['worst_rad']:.3f} ({r['worst_joint']})"
        print(f"| {case} | {r['fault']} | {r['cycles_after']} | {worst} |"
              f" {r['off_track_rad']:.3f} | {r['state']} |"
              f" {r['duplicates']} | {r['message']} |", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
