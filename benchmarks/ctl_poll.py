"""Cost of the control socket per cycle with N requests pending, against a real daemon's status.

For each N, N clients connect and send ``status`` before the server is served; the loop's
call is then made once per cycle (``ControlServer.on_cycle`` with the next deadline
:data:`SLACK_NS` ahead: a 1 ms period less the cycle's own work, as ``tdarc-hil run``
makes it) until every client has its answer or its "busy" refusal. Reported per N: the first
socket poll's duration (the first cycle that did something), the slowest cycle (wall time,
and CPU time of the calling thread, which leaves out the time the process was descheduled),
the median of the cycles that did something, the number of cycles to drain (up to 9 of them
before the first socket poll: the server's phase runs on from the N before), and how many
clients were answered and refused. The handler is a real
:class:`~tdarc_hil.loop.daemon.Daemon`'s ``request`` (two legs on virtual buses, no boards:
DISARMED), so that ``status`` costs what it costs.

Usage: ``python benchmarks/ctl_poll.py [--repeat 11] [--json]`` (medians over the repeats).
"""

from __future__ import annotations

import argparse
import json
import socket
import statistics
import tempfile
import time
from pathlib import Path

from tdarc_hil.base.resources import config_path
from tdarc_hil.loop.daemon import Daemon
from tdarc_hil.loop.timing import SimulatedClock
from tdarc_hil.model.config import BusInterface, load_robot
from tdarc_hil.model.scenario import Scenario
from tdarc_hil.service.ctlsocket import ControlServer
from tdarc_hil.service.session import open_buses

PENDING = (1, 10, 100, 1000)
#: The next deadline as the loop passes it: a 1 ms period less the cycle's own work.
SLACK_NS = 850_000
#: A cycle that took longer did something (one that has nothing to do costs about 1 us).
BUSY_US = 5.0


def measure(server: ControlServer, n: int) -> dict[str, float]:
    clients = []
    for _ in range(n):
        c = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        c.setblocking(False)
        try:
            c.connect(str(server.path))
            c.send(b"status\n")
        except OSError:  # the listen queue is full: the kernel refuses it (EAGAIN)
            c.close()
            continue
        clients.append(c)
    waiting = set(clients)
    answered = refused = 0
    polls: list[float] = []
    cpu: list[float] = []
    cycle = 0
    while waiting and cycle < 100_000:
        now = time.monotonic_ns()
        t0, c0 = time.perf_counter_ns(), time.thread_time_ns()
        server.on_cycle(now, now + SLACK_NS)
        cpu_us = (time.thread_time_ns() - c0) / 1e3
        wall_us = (time.perf_counter_ns() - t0) / 1e3
        cpu.append(cpu_us)
        polls.append(wall_us)
        cycle += 1
        for c in list(waiting):
            try:
                data = c.recv(65536)
            except BlockingIOError:
                continue
            if b'"ok": true' in data or b'"state"' in data:
                answered += 1
            else:
                refused += 1
            waiting.discard(c)
    for c in clients:
        c.close()
    for _ in range(50):  # let the server close what is left before the next N
        server.poll(time.monotonic_ns() + 10**10)
    busy = [p for p in polls if p > BUSY_US] or [0.0]
    first = next((i for i, p in enumerate(polls) if p > BUSY_US), 0)
    return {"pending": n, "queued": len(clients), "first_poll_us": polls[first],
            "max_poll_us": max(polls), "median_poll_us": statistics.median(busy),
            "max_poll_cpu_us": max(cpu), "first_poll_cpu_us": cpu[first],
            "polls": cycle, "answered": answered, "refused": refused}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=11)
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    cfg = load_robot(config_path("ccub.toml")).with_interface(BusInterface.VIRTUAL)
    cfg = cfg.with_channels(["ctlpoll-right", "ctlpoll-left"])
    scenario = Scenario.load(config_path("scenarios/s1-slow.toml"))
    buses = open_buses(cfg)
    rows = []
    try:
        daemon = Daemon(cfg, scenario, buses, SimulatedClock(), lockstep_reply_timeout_s=0.001)
        for _ in range(20):
            daemon.step()
        with tempfile.TemporaryDirectory() as tmp, \
                ControlServer(Path(tmp) / "ctl.sock", daemon.request) as server:
            for n in PENDING:
                runs = [measure(server, n) for _ in range(args.repeat)]
                rows.append({
                    **runs[-1],
                    "first_poll_us": statistics.median(r["first_poll_us"] for r in runs),
                    "max_poll_us": statistics.median(r["max_poll_us"] for r in runs),
                    "worst_poll_us": max(r["max_poll_us"] for r in runs),
                    "median_poll_us": statistics.median(r["median_poll_us"] for r in runs),
                    "max_poll_cpu_us": statistics.median(r["max_poll_cpu_us"] for r in runs),
                    "worst_poll_cpu_us": max(r["max_poll_cpu_us"] for r in runs),
                })
    finally:
        for bus in buses:
            bus.close()
    if args.json:
        print(json.dumps(rows, indent=1))
        return
    print(f"medians over {args.repeat} repeats (worst of all repeats in brackets)")
    print("| pending | queued | first socket poll (us) | slowest cycle (us) |"
          " median busy cycle (us) | slowest cycle, CPU time (us) | cycles to drain |"
          " answered | refused |")
    print("|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['pending']} | {r['queued']} | {r['first_poll_us']:.0f} |"
              f" {r['max_poll_us']:.0f} ({r['worst_poll_us']:.0f}) | {r['median_poll_us']:.0f} |"
              f" {r['max_poll_cpu_us']:.0f} ({r['worst_poll_cpu_us']:.0f}) |"
              f" {r['polls']} | {r['answered']} | {r['refused']} |")


if __name__ == "__main__":
    main()
