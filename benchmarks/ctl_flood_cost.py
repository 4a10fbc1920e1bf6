"""What the control-socket flood costs the loop, part by part, cycle by cycle.

The loop of ``tdarc-hil bench``'s ``tdarc+ctl-flood`` variant (the daemon on echo buses, real
time, RUNNING; its socket served by ``ControlServer.on_cycle`` every cycle with the next
deadline) against the bench's own flood (1000 idle connections, 100 ``status`` a second, from
another process), with every part of the server timed: each call's wall time
(``perf_counter_ns``) and CPU time of the loop's thread (``thread_time_ns``). Reported: per
part, how many calls and their p50 / p99 / max; the socket's share of each cycle as a
histogram; and the wake-up lateness of the cycle that follows a socket poll, a handler call
or neither (what a part's cost does to the next cycle).

The timers themselves cost a few microseconds per call (two clock reads each, one of them a
system call), so the parts' figures are upper bounds of the uninstrumented ones, which
``tdarc-hil bench`` reports as ``variants["tdarc+ctl-flood"]["control_cost"]``.

Usage: ``python benchmarks/ctl_flood_cost.py [--seconds 10] [--rt-priority 80] [--no-flood]``
"""

from __future__ import annotations

import argparse
import dataclasses
import multiprocessing
import os
import tempfile
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from tdarc_hil.base.resources import config_path
from tdarc_hil.bench import responders, suite
from tdarc_hil.loop.daemon import Daemon, DaemonState
from tdarc_hil.loop.latency import GcPolicy
from tdarc_hil.loop.timing import MonotonicClock
from tdarc_hil.model.config import load_robot
from tdarc_hil.model.scenario import Scenario
from tdarc_hil.service.ctlsocket import ControlServer
from tdarc_hil.service.rt import setup_realtime

#: The server's parts that are timed (methods of ControlServer), and the handler.
PARTS = ("_accept", "_evict_idle", "_close", "_expire", "_wait_events", "_receive",
         "_execute", "_reply")
EDGES_US = (0, 5, 20, 50, 100, 200, 400, 800, 1600)


def _timed(calls: list[tuple[int, int]], f: Callable[..., Any]) -> Callable[..., Any]:
    pc, tt = time.perf_counter_ns, time.thread_time_ns

    def timed(*args: Any, **kwargs: Any) -> Any:
        t0, c0 = pc(), tt()
        try:
            return f(*args, **kwargs)
        finally:
            calls.append((pc() - t0, tt() - c0))

    return timed


def _row(name: str, calls: list[tuple[int, int]]) -> str:
    if not calls:
        return f"| {name} | 0 | | | |"
    a = np.array(calls, dtype=np.float64) / 1e3
    w, c = a[:, 0], a[:, 1]
    return (f"| {name} | {len(calls)} | {np.percentile(w, 50):.1f} / {np.percentile(c, 50):.1f} |"
            f" {np.percentile(w, 99):.1f} / {np.percentile(c, 99):.1f} |"
            f" {w.max():.1f} / {c.max():.1f} |")


def _lateness(name: str, v: np.ndarray) -> str:
    if v.size == 0:
        return f"| {name} | 0 | | | |"
    us = v / 1e3
    return (f"| {name} | {v.size} | {np.percentile(us, 50):.1f} | {np.percentile(us, 99):.1f} |"
            f" {us.max():.1f} |")


def main() -> None:  # noqa: PLR0915 - one measurement, read top to bottom
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=10.0)
    parser.add_argument("--rt-priority", type=int, default=80)
    parser.add_argument("--no-flood", action="store_true", help="the socket served, no client")
    args = parser.parse_args()
    setup_realtime(priority=args.rt_priority, lock_memory=False, cpus=())
    cfg = load_robot(config_path("ccub.toml"))
    cfg = dataclasses.replace(cfg, safety=dataclasses.replace(
        cfg.safety, max_overruns=1 << 30, stale_periods=1000))
    scenario = Scenario.load(config_path("scenarios/s1-slow.toml"))
    ctx = multiprocessing.get_context("spawn")
    calls: dict[str, list[tuple[int, int]]] = {name: [] for name in (*PARTS, "handler")}
    with tempfile.TemporaryDirectory(prefix="tdarc-ctlcost-") as tmp:
        path = os.path.join(tmp, "ctl.sock")
        server = ControlServer(path)
        for name in PARTS:
            setattr(server, name, _timed(calls[name], getattr(server, name)))
        stop, ready = ctx.Event(), ctx.Event()
        counts = ctx.Array("q", 3)
        flood = ctx.Process(target=responders._ctl_flood, args=(path, stop, ready, counts))
        if not args.no_flood:
            flood.start()
            ready.wait(30.0)
        buses = [responders.EchoBus(leg.channel, leg.node_ids) for leg in cfg.legs]
        daemon = Daemon(cfg, scenario, buses, MonotonicClock(0), auto_arm=True,
                        gc_policy=GcPolicy())
        server.handler = _timed(calls["handler"], daemon.request)
        warm_end = time.monotonic() + suite.WARMUP_S
        while time.monotonic() < warm_end or daemon.state is not DaemonState.RUNNING:
            daemon.step()
            server.on_cycle(daemon.clock.now_ns(), daemon.deadline_ns)
        for c in calls.values():
            c.clear()
        n = round(args.seconds / cfg.period_s)
        lateness = np.zeros(n, dtype=np.int64)
        share = np.zeros(n, dtype=np.int64)  # the socket's wall time in cycle i
        kind = np.zeros(n, dtype=np.int8)  # 1: a socket poll ran in cycle i, 2: a handler call
        past: list[tuple[int, int, int, int]] = []  # (cycle kind, wall, CPU, slack at start)
        overruns0 = daemon.overruns
        for i in range(n):
            daemon.step()
            lateness[i] = daemon.lateness.values_ns(1)[0]
            handler0, polls0 = len(calls["handler"]), len(calls["_wait_events"])
            t0, c0 = time.monotonic_ns(), time.thread_time_ns()
            server.on_cycle(t0, daemon.deadline_ns)
            t1, c1 = time.monotonic_ns(), time.thread_time_ns()
            share[i] = t1 - t0
            if len(calls["handler"]) > handler0:
                kind[i] = 2
            elif len(calls["_wait_events"]) > polls0:
                kind[i] = 1
            if t1 > daemon.deadline_ns:
                past.append((int(kind[i]), t1 - t0, c1 - c0, daemon.deadline_ns - t0))
        overruns = daemon.overruns - overruns0
        daemon.shutdown()
        stop.set()
        if not args.no_flood:
            flood.join(10.0)
        stats = dict(server.stats)
        server.close()
    print(f"{n} cycles, flood {'off' if args.no_flood else 'on'}: overruns {overruns}, socket"
          f" past the next deadline in {len(past)} cycles; server {stats};"
          f" flood status answered {counts[0]}, refused {counts[1]}, queue full {counts[2]}")
    print("\n| part | calls | p50 wall / CPU (us) | p99 wall / CPU (us) | max wall / CPU (us) |")
    print("|---|---|---|---|---|")
    for name in (*PARTS, "handler"):
        print(_row(name.lstrip("_"), calls[name]))
    hist, _ = np.histogram(share / 1e3, [*EDGES_US, 1e9])
    print("\nthe socket's share of a cycle (us):",
          ", ".join(f"[{lo}, {hi}): {h}" for lo, hi, h in
                    zip(EDGES_US, [*EDGES_US[1:], "inf"], hist.tolist(), strict=True)))
    print(f"max {share.max() / 1e3:.1f} us, total {share.sum() / 1e6:.1f} ms"
          f" ({share.sum() / n / 1e3:.1f} us per cycle on average)")
    names = {0: "idle", 1: "socket poll", 2: "handler call"}
    for k, wall, cpu, slack in past:
        print(f"past the deadline: a {names[k]} cycle, {wall / 1e3:.0f} us wall,"
              f" {cpu / 1e3:.0f} us CPU, {slack / 1e3:.0f} us left when it started")
    after = np.roll(kind, 1)
    after[0] = 0
    print("\n| the cycle after | cycles | lateness p50 (us) | p99 (us) | max (us) |")
    print("|---|---|---|---|---|")
    print(_lateness("a socket poll", lateness[after == 1]))
    print(_lateness("a handler call", lateness[after == 2]))
    print(_lateness("neither", lateness[after == 0]))
    print(_lateness("all", lateness))


if __name__ == "__main__":
    main()
