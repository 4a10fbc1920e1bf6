"""What the host did while the bench ran: CPU, steal, scheduling, real-time competitors.

Read from ``/proc`` and ``/sys``; :class:`HostSnapshot` is one moment, :func:`host_figures`
the difference of two, :func:`pool_host` the figures of several slices taken together.
"""

from __future__ import annotations

import os
import statistics
import time
from collections.abc import Collection, Sequence
from dataclasses import dataclass
from typing import Any

#: Iterations of the speed probe's pure-Python loop (about 0.5 ms on this VM).
PROBE_LOOPS = 10_000

_USER_HZ = os.sysconf("SC_CLK_TCK") if hasattr(os, "sysconf") else 100
_NS_PER_TICK = 1_000_000_000 // _USER_HZ


def read_text(path: str) -> str:
    """The text of ``path``, or "" where it cannot be read."""
    try:
        with open(path, encoding="ascii") as f:
            return f.read()
    except OSError:
        return ""


def _proc_stat_cpus() -> list[list[int]]:
    """``/proc/stat``'s ``cpu`` lines (all CPUs first, then each), their fields in ticks."""
    return [[int(x) for x in line.split()[1:]] for line in read_text("/proc/stat").splitlines()
            if line.startswith("cpu")]


def _thread_sched() -> dict[str, int]:
    """The calling thread's scheduler counters (``/proc/thread-self/sched``, ``schedstat``,
    and the CPU it last ran on from ``stat``); the keys the kernel does not give are left out."""
    out: dict[str, int] = {}
    for line in read_text("/proc/thread-self/sched").splitlines():
        key, _, value = line.partition(":")
        key = key.strip()
        if key in ("se.nr_migrations", "nr_voluntary_switches", "nr_involuntary_switches"):
            out[key.removeprefix("se.")] = int(value)
    stat = read_text("/proc/thread-self/schedstat").split()
    if len(stat) >= 2:
        out["run_ns"], out["wait_ns"] = int(stat[0]), int(stat[1])
    fields = read_text("/proc/thread-self/stat").rpartition(")")[2].split()
    if len(fields) > 36:
        out["cpu"] = int(fields[36])  # field 39, "processor"
    return out


_SCHED_FIFO, _SCHED_RR = 1, 2


def rt_tasks(min_priority: int, ignore: Collection[int] = ()
             ) -> dict[int, tuple[int, str, int, int, int]]:
    """Other processes' real-time tasks at ``min_priority`` or above: tid -> (pid, name,
    priority, CPU ticks so far, CPU it last ran on), from ``/proc/<pid>/task/<tid>/stat``;
    neither this process's nor those of the pids in ``ignore``.

    Under ``SCHED_FIFO`` such a task keeps a CPU until it blocks: on the loop's CPU, the
    loop waits on the run queue meanwhile (other benchmarks on a shared host do this).
    """
    out: dict[int, tuple[int, str, int, int, int]] = {}
    skip = {os.getpid(), *ignore}
    try:
        pids = [int(n) for n in os.listdir("/proc") if n.isdigit()]
    except OSError:
        return out
    for pid in pids:
        if pid in skip:
            continue
        try:
            tids = os.listdir(f"/proc/{pid}/task")
        except OSError:
            continue
        for tid in tids:
            try:
                with open(f"/proc/{pid}/task/{tid}/stat", "rb") as f:
                    raw = f.read()
            except OSError:
                continue
            close = raw.rfind(b")")
            fields = raw[close + 2:].split()  # fields[0] is field 3 (state)
            if len(fields) < 39:
                continue
            prio, policy = int(fields[37]), int(fields[38])  # fields 40 and 41
            if policy in (_SCHED_FIFO, _SCHED_RR) and prio >= min_priority:
                name = raw[raw.find(b"(") + 1:close].decode(errors="replace")
                out[int(tid)] = (pid, name, prio, int(fields[11]) + int(fields[12]),
                                 int(fields[36]))
    return out


def loop_priority() -> int:
    """The calling thread's real-time priority (0 under normal scheduling)."""
    if os.sched_getscheduler(0) in (os.SCHED_FIFO, os.SCHED_RR):
        return os.sched_getparam(0).sched_priority
    return 0


def speed_probe_us(loops: int = PROBE_LOOPS, repeat: int = 3) -> float:
    """The thread CPU time (us) of a fixed pure-Python loop, the least of ``repeat`` runs.

    Thread CPU time leaves out preemption: what it shows is how fast this host runs the
    interpreter just now (a slow phase of the VM makes every line of Python slower, the
    daemon's and the echo's alike, and shows here first).
    """
    best = 1 << 62
    for _ in range(repeat):
        t0 = time.thread_time_ns()
        x = 0
        for i in range(loops):
            x = (x + i * i) % 1_000_003
        best = min(best, time.thread_time_ns() - t0)
    return best / 1e3


@dataclass(frozen=True, slots=True)
class HostSnapshot:
    """What the host and the calling (loop) thread had done until one moment."""

    wall_ns: int
    thread_cpu_ns: int
    process_cpu_ns: int
    cpus: list[list[int]]  # /proc/stat's cpu lines, ticks
    sched: dict[str, int]
    loadavg_1min: float | None
    rt: dict[int, tuple[int, str, int, int, int]]  # rt_tasks(), empty without a priority
    peers: tuple[int, int] | None = None  # the responders' run and run-queue ns, summed

    @classmethod
    def take(cls, rt_priority: int = 0, peers: Sequence[str] = (),
             rt: dict[int, tuple[int, str, int, int, int]] | None = None) -> HostSnapshot:
        """Now; with ``rt_priority`` (the loop's), other processes' real-time tasks at or
        above it too (:func:`rt_tasks`, a scan of /proc: a few ms; ``rt``: that scan, taken
        before); with ``peers`` (the responders' ``schedstat`` files), their time on the CPU
        and on the run queue. Without the scan, a fraction of a millisecond."""
        load = read_text("/proc/loadavg").split()
        if rt is None:
            rt = rt_tasks(rt_priority) if rt_priority > 0 else {}
        peer: tuple[int, int] | None = None
        if peers:
            stats = [read_text(path).split() for path in peers]
            if all(len(s) >= 2 for s in stats):
                peer = (sum(int(s[0]) for s in stats), sum(int(s[1]) for s in stats))
        return cls(wall_ns=time.monotonic_ns(), thread_cpu_ns=time.thread_time_ns(),
                   process_cpu_ns=time.process_time_ns(), cpus=_proc_stat_cpus(),
                   sched=_thread_sched(), loadavg_1min=float(load[0]) if load else None,
                   rt=rt, peers=peer)


def _busy(fields: list[int]) -> int:
    """Busy ticks of a ``cpu`` line: user, nice, system, irq, softirq (not idle, iowait,
    steal; guest time is inside user already)."""
    return fields[0] + fields[1] + fields[2] + fields[5] + fields[6]


def host_figures(a: HostSnapshot, b: HostSnapshot, cycles: int,
                 probe_us: Sequence[float] = ()) -> dict[str, Any]:
    """What happened between ``a`` and ``b`` (``cycles`` of the loop ran), for a reader to
    judge a variant's or a slice's figures by.

    ``steal_ms``: time the hypervisor ran something else while one of our CPUs wanted to run
    (all CPUs; 10 ms ticks); ``busy_cpus``: CPUs' worth of busy time over the interval, all
    processes, and ``others_busy_cpus`` the same without this process (others' load);
    ``busy_by_cpu`` each CPU's busy fraction; the loop thread's CPU time per cycle, its
    context switches, migrations between CPUs and run-queue wait, and the CPU it ended on;
    ``probe_us`` the speed probe (:func:`speed_probe_us`) around the interval; with the loop
    under a real-time policy, ``rt_others`` the other processes' real-time tasks at its
    priority or above that used CPU meanwhile (:func:`rt_tasks`) and ``rt_others_cpu_ms``
    their CPU time in all; with responders (threads or processes), ``responders_cpu_ms`` and
    ``responders_run_queue_ms`` their time on the CPU and waiting on the run queue.
    """
    wall = max(b.wall_ns - a.wall_ns, 1)
    ticks = wall / _NS_PER_TICK
    out: dict[str, Any] = {"wall_s": round(wall / 1e9, 3)}
    if a.cpus and b.cpus and len(a.cpus) == len(b.cpus):
        total_a, total_b = a.cpus[0], b.cpus[0]
        steal = total_b[7] - total_a[7] if len(total_a) > 7 else 0
        busy = (_busy(total_b) - _busy(total_a)) / ticks
        mine = (b.process_cpu_ns - a.process_cpu_ns) / wall
        out |= {"steal_ms": steal * _NS_PER_TICK / 1e6, "busy_cpus": round(busy, 3),
                "others_busy_cpus": round(max(busy - mine, 0.0), 3),
                "busy_by_cpu": [round((_busy(y) - _busy(x)) / ticks, 3)
                                for x, y in zip(a.cpus[1:], b.cpus[1:], strict=True)]}
    out["loadavg_1min"] = b.loadavg_1min
    out["process_cpu_s"] = round((b.process_cpu_ns - a.process_cpu_ns) / 1e9, 4)
    out["thread_cpu_per_cycle_us"] = (round((b.thread_cpu_ns - a.thread_cpu_ns) / cycles / 1e3,
                                            2) if cycles else None)
    for key in ("voluntary_switches", "involuntary_switches", "nr_migrations"):
        if key in a.sched and key in b.sched:
            out[key.removeprefix("nr_")] = b.sched[key] - a.sched[key]
    if "wait_ns" in a.sched and "wait_ns" in b.sched:
        out["run_queue_ms"] = round((b.sched["wait_ns"] - a.sched["wait_ns"]) / 1e6, 3)
    if "cpu" in b.sched:
        out["cpu"] = b.sched["cpu"]
    if probe_us:
        out["probe_us"] = [round(v, 1) for v in probe_us]
    if a.peers is not None and b.peers is not None:
        out["responders_cpu_ms"] = round((b.peers[0] - a.peers[0]) / 1e6, 2)
        out["responders_run_queue_ms"] = round((b.peers[1] - a.peers[1]) / 1e6, 2)
    rt = _rt_competitors(a.rt, b.rt)
    if rt or a.rt or b.rt:
        out["rt_others_cpu_ms"] = round(sum(t["cpu_ms"] for t in rt), 1)
        out["rt_others"] = rt
    return out


def _rt_competitors(a: dict[int, tuple[int, str, int, int, int]],
                    b: dict[int, tuple[int, str, int, int, int]]) -> list[dict[str, Any]]:
    """Other processes' real-time tasks that used CPU between two :func:`rt_tasks` readings
    (10 ms ticks; a task that started in between counts from zero), most CPU first."""
    out = []
    for tid, (pid, name, prio, ticks, cpu) in b.items():
        grown = ticks - a[tid][3] if tid in a else ticks
        if grown > 0:
            out.append({"pid": pid, "tid": tid, "name": name, "priority": prio,
                        "cpu_ms": grown * _NS_PER_TICK / 1e6, "cpu": cpu})
    return sorted(out, key=lambda t: -t["cpu_ms"])


def pool_host(parts: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """Slices' :func:`host_figures` of one variant taken together: sums of the counts and
    times, wall-weighted means of the loads and of the CPU per cycle, the range of the load
    average and every probe, the CPUs the thread ended its slices on."""
    if len(parts) == 1:
        return dict(parts[0])
    wall = sum(part["wall_s"] for part in parts)
    out: dict[str, Any] = {"wall_s": round(wall, 3), "slices": len(parts)}
    for key in ("steal_ms", "process_cpu_s", "voluntary_switches", "involuntary_switches",
                "migrations", "run_queue_ms", "responders_cpu_ms", "responders_run_queue_ms"):
        if all(key in part for part in parts):
            out[key] = round(sum(part[key] for part in parts), 4)
    for key in ("busy_cpus", "others_busy_cpus", "thread_cpu_per_cycle_us"):
        if all(part.get(key) is not None for part in parts):
            out[key] = round(sum(part[key] * part["wall_s"] for part in parts) / wall, 3)
    if all("busy_by_cpu" in part for part in parts):
        out["busy_by_cpu"] = [round(sum(part["busy_by_cpu"][k] * part["wall_s"] for part in parts)
                                    / wall, 3) for k in range(len(parts[0]["busy_by_cpu"]))]
    loads = [part["loadavg_1min"] for part in parts if part.get("loadavg_1min") is not None]
    if loads:
        out["loadavg_1min"] = [min(loads), max(loads)]
    if all("cpu" in part for part in parts):
        out["cpus"] = sorted({part["cpu"] for part in parts})
    if any("rt_others" in part for part in parts):
        merged: dict[int, dict[str, Any]] = {}
        for part in parts:
            for t in part.get("rt_others", ()):
                m = merged.setdefault(t["tid"], {**t, "cpu_ms": 0.0})
                m["cpu_ms"] += t["cpu_ms"]
                m["cpu"] = t["cpu"]
        out["rt_others_cpu_ms"] = round(sum(part.get("rt_others_cpu_ms", 0.0)
                                            for part in parts), 1)
        out["rt_others"] = sorted(merged.values(), key=lambda t: -t["cpu_ms"])
    probes = [v for part in parts for v in part.get("probe_us", ())]
    if probes:
        out["probe_us"] = [min(probes), statistics.median(probes), max(probes)]
    return out


def cpufreq_khz() -> list[int] | None:
    """Each CPU's current frequency where the kernel exposes it (cpufreq), else None (a VM
    mostly does not)."""
    out = []
    for k in range(os.cpu_count() or 0):
        text = read_text(f"/sys/devices/system/cpu/cpu{k}/cpufreq/scaling_cur_freq").strip()
        if not text:
            return None
        out.append(int(text))
    return out
