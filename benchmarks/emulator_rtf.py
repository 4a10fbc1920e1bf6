"""Real-time factor of the joint emulator in lock-step, alone (no daemon, no control law).

Three figures, each the simulated time divided by the wall time it took:

``core``
    Physics and boards without any bus: per period, the boards take a TORQUE frame and a
    SYNC (pure :class:`~sim_joints.boards.JointBoard` calls), the physics steps, the STATE
    frames are built. The ceiling of everything else.
``step``
    :func:`sim_joints.testing.step_lockstep` on python-can virtual buses: the same plus the
    sends of the six STATE frames (nobody reads them but a discarding peer).
``inprocess``
    The emulator as the service of :class:`~drivers.bus.InProcessBus` es, as ``tdarc-hil demo``
    runs it (S1-slow, the config's plant: drives and encoder noise on), driven by a minimal
    master in the same thread that plays the daemon's frames per period: SYNC on both buses,
    the six STATE frames read, one TORQUE frame per leg from a PD law along the scenario's squat.
    Printed with it: the thread CPU time per period of the whole loop (master included) and
    of the emulator's own turns (its service, timed by ``time.thread_time`` around each
    turn), each as the median and range of ``--repeat`` runs, with the load average.
``bus``
    The emulator's own loop in a background thread, driven through python-can virtual
    buses by a minimal master in this thread that plays the daemon's frames per period:
    SYNC on both buses, wait for the six STATE frames, one TORQUE frame per leg. This
    includes the master's own Python cost and the thread hand-offs, so it is a lower bound
    of the emulator's own speed.

Usage: ``python benchmarks/emulator_rtf.py [--seconds 5] [--repeat 3] [--only inprocess]``.
"""

from __future__ import annotations

import argparse
import os
import statistics
import time
import uuid

from drivers import protocol as p
from drivers.bus import InProcessNetwork, daemon_filters, open_bus
from sim_joints import testing
from sim_joints.boards import JointBoard
from sim_joints.emulator import Emulator
from sim_joints.physics import CcubPhysics
from tdarc_hil.base.resources import config_path, resolve_named
from tdarc_hil.model.config import BusInterface, RobotConfig, load_robot
from tdarc_hil.model.scenario import Scenario


def _core(robot_seconds: float) -> float:
    robot = load_robot(config_path("ccub.toml"))
    phys = CcubPhysics()
    phys.reset([0.2, -0.4, 0.2] * 2)
    boards = [
        JointBoard(j.node_id, 0, k, j.tau_max_nm, 0.02, 0.1, 0.5, 1 << 19)
        for leg in robot.legs
        for k, j in enumerate(leg.joints)
    ]
    now = 0
    for b in boards:
        b.receive(p.CommandFrame(p.Command.ARM, 0), now)
    n = round(robot_seconds / robot.period_s)
    tau = [0.0] * 6
    t0 = time.perf_counter()
    for k in range(n):
        torque = p.TorqueFrame(0, (1.0, -1.0, 0.5), k & 0xFF, True)
        for j, b in enumerate(boards):
            b.receive(torque, now)
            b.tick(now)
            tau[j] = b.applied_torque()
        phys.step(tau)
        now += 1_000_000
        q, dq = phys.q_rad.tolist(), phys.dq_rad_s.tolist()
        for j, b in enumerate(boards):
            b.set_joint_state(q[j], dq[j])
            b.sync(k & 0xFFFF, now)
    return robot_seconds / (time.perf_counter() - t0)


def _robot_on_fresh_channels() -> RobotConfig:
    tag = uuid.uuid4().hex[:6]
    robot = load_robot(config_path("ccub.toml"))
    robot = robot.with_channels([f"rtf-{tag}-0", f"rtf-{tag}-1"])
    return robot.with_interface(BusInterface.VIRTUAL)


def _step(seconds: float) -> float:
    robot = _robot_on_fresh_channels()
    scen = Scenario.load(resolve_named("s1-slow", "scenarios"))
    emu = Emulator(robot, scen, lockstep=True)
    n = round(seconds / robot.period_s)
    t0 = time.perf_counter()
    for k in range(n):
        testing.step_lockstep(emu, k & 0xFFFF)
    rtf = seconds / (time.perf_counter() - t0)
    emu.close()
    return rtf


def _inprocess_once(seconds: float) -> tuple[float, float, float]:
    """(wall s, thread CPU us per period, emulator turns us per period) of one run."""
    robot = load_robot(config_path("ccub.toml"))
    scen = Scenario.load(resolve_named("s1-slow", "scenarios"))
    net = InProcessNetwork()
    legs = robot.legs
    masters = [net.open(leg.channel, filters=daemon_filters(leg.node_ids)) for leg in legs]
    n = round(seconds / robot.period_s)
    q_d = [scen.desired(k * robot.period_s)[0].tolist() for k in range(n)]
    # per bus: node id -> (index in its leg's TORQUE frame, column of q_d)
    slots = [{j.node_id: (i, 3 * li + i) for i, j in enumerate(leg.joints)}
             for li, leg in enumerate(legs)]
    syncs = [p.make_sync_frame(k)[1] for k in range(min(n, 0x10000))]
    sync_id = p.SYNC_ID
    state_lo, state_hi = p.STATE_BASE, p.STATE_BASE + 0x80
    served = [0.0]
    with Emulator(robot, scen, net.factory, lockstep=True) as emu:
        serve = emu._serve  # the service start() registered, timed here in thread CPU

        def timed_serve() -> None:
            c0 = time.thread_time()
            serve()
            served[0] += time.thread_time() - c0

        for port in emu.core.ports:
            port.bus.set_service(timed_serve)  # type: ignore[attr-defined]
        for m in masters:
            m.send(*p.make_command_frame(p.Command.ARM))
        cpu0, t0 = time.thread_time(), time.perf_counter()
        for k in range(n):
            i = k & 0xFFFF
            for m in masters:
                m.send(sync_id, syncs[i])
            for slot_of, m in zip(slots, masters, strict=True):
                # a PD law along the scenario's squat: the joints move as in a run
                tau = [0.0, 0.0, 0.0]
                got = 0
                while got < 3:
                    rx = m.recv(1.0)
                    if rx is None:
                        raise TimeoutError(f"no STATE reply to SYNC {i}")
                    if state_lo < rx.can_id < state_hi:
                        node, q, dq, _, _ = p.parse_state_fields(rx.can_id, rx.data)
                        j, col = slot_of[node]
                        tau[j] = 80.0 * (q_d[k][col] - q) - 4.0 * dq
                        got += 1
                m.send(*p.make_torque_frame(0, tau, i, enable=True))
        wall, cpu = time.perf_counter() - t0, time.thread_time() - cpu0
    for m in masters:
        m.close()
    return wall, cpu / n * 1e6, served[0] / n * 1e6


def _inprocess(seconds: float, repeat: int) -> float:
    runs = [_inprocess_once(seconds) for _ in range(repeat)]
    cpu = [r[1] for r in runs]
    emu = [r[2] for r in runs]
    print(f"      in-process, load {os.getloadavg()[0]:.2f}: thread CPU per period"
          f" {statistics.median(cpu):.1f} us ({min(cpu):.1f}-{max(cpu):.1f}), the emulator's"
          f" turns {statistics.median(emu):.1f} us ({min(emu):.1f}-{max(emu):.1f}),"
          f" {repeat} runs of {seconds:g} s")
    return seconds / statistics.median(r[0] for r in runs)


def _bus(seconds: float) -> float:
    robot = _robot_on_fresh_channels()
    scen = Scenario.load(resolve_named("s1-slow", "scenarios"))
    masters = [open_bus("virtual", ch, filters=daemon_filters([1, 2, 3])) for ch in robot.channels]
    n = round(seconds / robot.period_s)
    try:
        with Emulator(robot, scen, lockstep=True) as emu:
            for m in masters:
                m.send(*p.make_command_frame(p.Command.ARM))
            t0 = time.perf_counter()
            for k in range(n):
                c = k & 0xFFFF
                for m in masters:
                    m.send(*p.make_sync_frame(c))
                for m in masters:
                    got = 0
                    while got < 3:
                        rx = m.recv(1.0)
                        if rx is None:
                            raise TimeoutError(f"no STATE reply to SYNC {c}")
                        if p.STATE_BASE < rx.can_id < p.STATE_BASE + 0x80:
                            got += 1
                for m in masters:
                    m.send(*p.make_torque_frame(0, (0.5, -0.5, 0.2), c, enable=True))
            elapsed = time.perf_counter() - t0
    finally:
        for m in masters:
            m.close()
    print(
        f"      the emulator thread's CPU time: {emu.stats.cpu_s / n * 1e6:.1f} us per period"
        f" ({seconds / emu.stats.cpu_s:.1f}x real time on its own)"
    )
    return seconds / elapsed


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=5.0, help="simulated seconds per run")
    parser.add_argument("--repeat", type=int, default=3, help="runs of the in-process figure")
    parser.add_argument("--only", choices=("core", "step", "inprocess", "bus"), action="append",
                        help="run only this figure (repeatable)")
    args = parser.parse_args()
    figures = {"core": _core, "step": _step,
               "inprocess": lambda s: _inprocess(s, max(1, args.repeat)), "bus": _bus}
    for name, fn in figures.items():
        if args.only and name not in args.only:
            continue
        rtf = fn(args.seconds)
        print(f"{name:9s} {rtf:6.1f}x real time  ({1e6 / (rtf * 1000):6.1f} us per 1 ms period)")


if __name__ == "__main__":
    main()
