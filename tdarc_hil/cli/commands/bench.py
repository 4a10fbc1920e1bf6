"""``tdarc-hil bench``: measure the real-time loop on this machine (see
:mod:`tdarc_hil.bench`)."""

from __future__ import annotations

import argparse
import importlib
import json
import os
from typing import Any

from tdarc_hil.base.errors import ConfigError
from tdarc_hil.bench.suite import MIN_SLICE_S, SLICES, SinkFactory, bench
from tdarc_hil.cli import argtypes
from tdarc_hil.cli.common import add_robot_arguments, load_robot_and_scenario

NAME = "bench"
HELP = "measure the loop: lateness, compute, latencies, and the ratio to the bare exchange"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_robot_arguments(parser, scenario_default="s1-slow")
    parser.add_argument("--seconds", type=argtypes.seconds(argtypes.MAX_INPROCESS_S), default=10.0,
                        help="measured seconds per variant (default 10; tdarc's and bare's"
                             " in --slices slices)")
    parser.add_argument("--interface", choices=["virtual", "socketcan", "echo"], default="virtual",
                        help="virtual (python-can, in-process responders), socketcan (responder"
                             " processes), or echo (no transport: the daemon's own cost)")
    parser.add_argument("--channel", default=None,
                        help="channels, one per leg (default: private virtual ones, or the"
                             " config's for socketcan)")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.add_argument("--rt-priority", type=argtypes.integer(0, 99), default=0,
                        help="SCHED_FIFO priority of the loop (0: normal scheduling)")
    parser.add_argument("--mlockall", action="store_true",
                        help="lock memory, heap and stack pre-faulted (as `run` does by default)")
    parser.add_argument("--cpus", type=argtypes.cpus, default=(),
                        help="CPU affinity of the loop, e.g. 1 or 0,1 (default: not pinned)")
    parser.add_argument("--spin-us", type=argtypes.spin_us, default=0,
                        help="busy-wait this many microseconds before each deadline (default"
                             " 0: sleep only)")
    parser.add_argument("--no-telemetry", action="store_true",
                        help="skip the variant with telemetry and recording on")
    parser.add_argument("--slices", type=argtypes.integer(1, 1000), default=SLICES,
                        help="run tdarc and bare, whose ratios are reported, in this many"
                             " alternating slices of --seconds/N each (tdarc bare, bare tdarc,"
                             " ...; each with its own warm-up), their samples pooled per"
                             " variant and the ratio's spread over the slices reported, so that"
                             " a slow phase of a shared host falls on both alike; 1: one after"
                             f" the other (default {SLICES}; a slice at least {MIN_SLICE_S:g} s)")
    parser.add_argument("--sleep-reference", action="store_true",
                        help="after each pair of slices, a slice of the loop's clock alone"
                             " (the same sleeps to the same deadlines, nothing else): the"
                             " late wake-ups the host gives any loop, against the overruns"
                             " of tdarc whose longest phase was its wake-up")


def _telemetry_factory() -> SinkFactory | None:
    """The telemetry and recording sink, where that part is installed."""
    try:
        module = importlib.import_module("tdarc_hil.telemetry.sink")
    except ImportError:
        return None
    factory: SinkFactory | None = getattr(module, "bench_sink_factory", None)
    return factory


def run(args: argparse.Namespace) -> int:
    if not args.seconds > 0:
        raise ConfigError(f"--seconds {args.seconds} must be > 0")
    if args.seconds / args.slices < MIN_SLICE_S:
        raise ConfigError(f"--seconds {args.seconds:g} in --slices {args.slices} is"
                          f" {args.seconds / args.slices:g} s a slice, below the least of"
                          f" {MIN_SLICE_S:g} s")
    channels = args.channel
    if channels is None and args.interface in ("virtual", "echo"):
        channels = f"bench{os.getpid()}-right,bench{os.getpid()}-left"
    interface = "virtual" if args.interface == "echo" else args.interface
    cfg, scenario = load_robot_and_scenario(args, interface=interface, channels=channels)
    argtypes.check_spin(args.spin_us, cfg.period_s)
    factory = None if args.no_telemetry else _telemetry_factory()
    result = bench(cfg, scenario, args.seconds, rt_priority=args.rt_priority,
                   lock_memory=args.mlockall, cpus=args.cpus, spin_us=args.spin_us,
                   telemetry=factory, echo=args.interface == "echo", slices=args.slices,
                   sleep_reference=args.sleep_reference)
    if args.json:
        print(json.dumps(result, indent=1))
    else:
        _print_text(result, args.seconds)
    return 0


def _print_text(result: dict[str, Any], seconds: float) -> None:
    """The report in lines: the variants' table, their late cycles, host figures and
    overruns, the ratios with their spread over the slices."""
    m = result["machine"]
    print(f"tdarc-hil bench: {seconds:g} s per variant over {m['interface']}"
          f" ({','.join(m['channels'])}), {m['scheduler']} {m['priority']},"
          f" timer slack {m['timer_slack_ns']} ns")
    print(f"{'variant':18} {'lateness p50/p99/p99.9/max (us)':34} {'compute p50/p99':16}"
          f" {'reply p50/p99':14} {'end-to-end p50/p99':19} overruns missed")
    for name, v in result["variants"].items():
        la, co, re_, e2 = v["lateness"], v["compute"], v["reply_latency"], v["end_to_end"]
        print(f"{name:18} {la['p50_us']:6.1f} {la['p99_us']:7.1f} {la['p999_us']:7.1f}"
              f" {la['max_us']:8.1f}     {co['p50_us']:6.1f} {co['p99_us']:7.1f}"
              f"  {re_['p50_us']:6.1f} {re_['p99_us']:6.1f}  {e2['p50_us']:7.1f}"
              f" {e2['p99_us']:8.1f}   {v['overruns']:8} {v['missed_replies']}")
    for name, v in result["variants"].items():
        late = v["late_cycles"]
        causes = ", ".join(f"{c} {n}" for c, n in late["by_cause"].items() if n)
        print(f"{name}: {late['count']} cycles late by >= 1 ms{f' ({causes})' if causes else ''};"
              f" gc runs while RUNNING by generation {v['gc_while_running_by_generation']}")
    for name, v in result["variants"].items():
        print(f"{name}: {_host_line(v['host'])}")
        over = v["overrun_cycles"]
        if over["count"]:
            phases = ", ".join(f"{k} {n}" for k, n in over["by_phase"].items() if n)
            causes = ", ".join(f"{k} {n}" for k, n in over["by_cause"].items() if n)
            st = over["steal_buckets"]
            print(f"  overruns by phase: {phases}; by cause: {causes}; {st['overruns_in_them']}"
                  f" in the {st['with_steal']} of {st['buckets']} {st['cycles_each']}-cycle"
                  " buckets with steal time")
    for k, val in result["ratios"].items():
        print(f"{k}: {'n/a' if val is None else f'{val:.2f}'}")
    if "sleep_reference" in result:
        s = result["sleep_reference"]
        la = s["lateness"]
        print(f"sleep reference: lateness p50/p99/p99.9/max {la['p50_us']:.1f} {la['p99_us']:.1f}"
              f" {la['p999_us']:.1f} {la['max_us']:.1f} us; {s['wakes_that_would_overrun_tdarc']}"
              f" wake-ups >= {s['threshold_us']:.0f} us late against tdarc's"
              f" {s['tdarc_overruns_in_the_wake']} overruns in the wake-up")
    sl = result["slices"]
    if sl["count"] > 1:
        for key in ("end_to_end_p50_tdarc_over_bare", "compute_p50_tdarc_over_bare"):
            s = sl[key]
            if s["median"] is not None:
                print(f"{key} over {sl['count']} slice pairs of {sl['seconds_each']:g} s:"
                      f" median {s['median']:.2f}, {s['min']:.2f}-{s['max']:.2f}")


def _host_line(h: dict[str, object]) -> str:
    """A variant's host figures in one line (the keys the kernel gave)."""
    names = (("steal_ms", "steal {} ms"), ("others_busy_cpus", "others' load {} CPUs"),
             ("loadavg_1min", "load {}"), ("thread_cpu_per_cycle_us", "thread CPU {} us/cycle"),
             ("involuntary_switches", "{} involuntary switches"),
             ("migrations", "{} migrations"),
             ("rt_others_cpu_ms", "others' real-time tasks {} ms of CPU"),
             ("responders_cpu_ms", "responders {} ms of CPU"),
             ("responders_run_queue_ms", "{} ms on the run queue"), ("probe_us", "probe {} us"))
    return "; ".join(fmt.format(h[k]) for k, fmt in names if k in h)
