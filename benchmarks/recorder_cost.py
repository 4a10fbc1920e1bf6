"""The recorder's cost: the telemetry worker's CPU time per cycle and the file size per minute.

Runs the demo's loop in lock-step (S1-slow by default) with recording on and publishing off,
``--repeat`` times, and prints what the worker reports at its end: the CPU time of its loop
(``cpu_s``: popping the rings, encoding, writing, compressing, idle wake-ups included) per
recorded cycle, and the MCAP file's bytes per simulated minute at 1 kHz. ``--publish`` adds
the Zenoh batches (JSON) on 127.0.0.1, whose cost is then included.

``--fields`` then says which fields carry the bytes: it takes the per-cycle messages of the
last file, and for each field of each message type writes them again with that field set to
0 (the recorder's grouping: blocks of ``BLOCK_CYCLES`` cycles per channel, 64 KiB chunks,
zstd level 3, no sequence numbers); the bytes the file loses are the field's compressed
cost, per cycle, for all legs and joints (the record headers: all fields at 0).

``--realtime`` runs the daemon's loop in real time instead (on the host's clock, armed, with
the emulator in real time in a thread of the same process under the loop's scheduling, over
python-can's virtual bus, ``--rt-priority`` for SCHED_FIFO), so that the timing fields
(lateness, compute, end-to-end: 0 in lock-step) and the joints carry what a real-time run
records; its overrun, stale-feedback and board-watchdog limits are lifted, as in the soak,
so that a stall of this shared host does not fault the run and leave a disarmed robot in the
rest of the file. Its figures depend on the host's load: say it with them. The size is per
recorded cycle (a real-time run also records its arming).

Usage: ``python benchmarks/recorder_cost.py [--seconds 20] [--repeat 3] [--scenario s2]
[--publish] [--fields] [--realtime [--rt-priority 80]] [--keep RUN.mcap]``; ``--fields-of
RUN.mcap`` does the field costs for a file (any CDR layout: one message a cycle, or state,
gains and timing per channel); ``--reencode RUN.mcap`` writes the cycles of a recording of
one message a cycle (either layout) again with today's writer: the same run, before and now;
``--index-cost RUN.mcap`` times the writer alone on its cycle messages, with and without
message indexes.

Targets of issue #14: <= 15 us of worker time per cycle, <= 6 MB per minute.
"""

from __future__ import annotations

import argparse
import dataclasses
import io
import json
import re
import shutil
import statistics
import tempfile
from pathlib import Path
from typing import Any

import numpy as np
from mcap.reader import make_reader

from tdarc_hil.base.resources import config_path
from tdarc_hil.model.config import RobotConfig, load_robot
from tdarc_hil.model.scenario import Scenario
from tdarc_hil.service.inprocess import run_in_process
from tdarc_hil.telemetry import schemas
from tdarc_hil.telemetry.contract import GAIN_FIELDS, JOINT_FIELDS, META_RUN, TIMING_FIELDS
from tdarc_hil.telemetry.mcapwrite import McapWriter
from tdarc_hil.telemetry.recording import BLOCK_CYCLES, CHUNK_BYTES
from tdarc_hil.telemetry.sink import TelemetryOptions

#: the names of the values of the array fields
_ARRAYS = {"gains": GAIN_FIELDS, "timing": TIMING_FIELDS, "joints": JOINT_FIELDS}


def _per_cycle(path: Path) -> dict[str, tuple[str, np.ndarray[Any, Any]]]:
    """Per CDR topic: its schema name and its payloads as a structured array."""
    types = {t.schema_data: t for t in (schemas.TIMING, schemas.GAINS)}
    raw: dict[str, list[bytes]] = {}
    names: dict[str, str] = {}
    definitions: dict[str, bytes] = {}
    with path.open("rb") as f:
        reader = make_reader(f)
        for record in reader.iter_metadata():
            if record.name == META_RUN:
                meta = json.loads(record.metadata["json"])
                legs = [(str(leg["name"]), list(leg["joints"])) for leg in meta["legs"]]
                for make in (schemas.cycle_type, schemas.cycle_type_v3):
                    cycle = make(legs)
                    types[cycle.schema_data] = cycle
        for schema, channel, message in reader.iter_messages():
            if channel.message_encoding == "cdr" and schema is not None:
                raw.setdefault(channel.topic, []).append(message.data)
                names[channel.topic] = schema.name
                definitions[channel.topic] = schema.data
    out: dict[str, tuple[str, np.ndarray[Any, Any]]] = {}
    for topic, payloads in raw.items():
        mtype = types.get(definitions[topic]) or _state_type(topic, definitions[topic])
        if names[topic] == cycle.name:  # told apart by a field, as the reader does
            in_ns = b"\nint64 lateness_ns " in definitions[topic]
            mtype = (schemas.cycle_type_v3 if in_ns else schemas.cycle_type)(legs)
        out[topic] = (names[topic], _copy(schemas.decode(mtype, payloads)))
    return out


def _copy(arr: np.ndarray[Any, Any]) -> np.ndarray[Any, Any]:
    """A writable copy, byte for byte (numpy's own copy of a structured array leaves the
    padding between fields, CDR's, undefined)."""
    return np.frombuffer(bytearray(arr.tobytes()), dtype=arr.dtype)


def _state_type(topic: str, definition: bytes) -> schemas.MessageType:
    """A leg's state message as the file defines it: the current layout or the first one."""
    leg = topic.rstrip("/").split("/")[-2]
    joints = re.findall(r"^tdarc/JointSample (\w+)$", definition.decode(), re.MULTILINE)
    for make in (schemas.leg_state_type_v2, schemas.leg_state_type_v1):
        mtype = make(leg, joints)
        if mtype.schema_data == definition:
            return mtype
    raise SystemExit(f"{topic}: a state message of neither known layout")


def _size(msgs: dict[str, tuple[str, np.ndarray[Any, Any]]],
          times: dict[str, np.ndarray[Any, Any]]) -> int:
    """Bytes of an MCAP file of these messages at these log times, grouped as the recorder
    groups them."""
    f = io.BytesIO()
    w = McapWriter(f, library="recorder_cost", message_index=False, sequence=False)
    ids = {t: w.register_channel(t, "cdr", w.register_schema(name, "ros2msg", b""))
           for t, (name, _) in msgs.items()}
    n = min(len(a) for _, a in msgs.values())
    for start in range(0, n, BLOCK_CYCLES):
        for topic, (_, arr) in msgs.items():
            block = arr[start:start + BLOCK_CYCLES]
            w.add_block(ids[topic], times[topic][start:start + BLOCK_CYCLES], block)
        if w.pending_bytes >= CHUNK_BYTES:
            w.flush()
    w.finish()
    return len(f.getvalue())


def _leaves(dtype: np.dtype[Any], prefix: str = "") -> list[str]:
    """Every field of ``dtype`` (dotted paths; ``name[k]`` for the k-th value of an array
    of gains or timing, or of the first CDR layout's joints), the CDR header left out."""
    out = []
    for name in dtype.names or ():
        sub = dtype[name]
        base = sub.base if sub.shape else sub
        if base.names:
            out += _leaves(base, f"{prefix}{name}.")
        elif name != "header":
            if len(sub.shape) == 1 and name in _ARRAYS:  # gains and timing: each on its own
                out += [f"{prefix}{name}[{k}]" for k in range(sub.shape[0])]
            elif len(sub.shape) == 2:  # the first CDR layout's joints: float32 (joint, field)
                out += [f"{prefix}{name}[{k}]" for k in range(sub.shape[1])]
            else:
                out.append(prefix + name)
    return out


def _label(leaf: str, legs: set[str]) -> str:
    """The field a leaf is, whatever its leg (and joint: joints are arrays in every layout)."""
    parts = leaf.split(".")
    if parts[0] in legs:
        parts = parts[1:]
    last = parts[-1]
    if last.endswith("]"):
        array, _, k = last[:-1].partition("[")
        parts[-1] = _ARRAYS[array][int(k)]
    return ".".join(parts)


def _zero(arr: np.ndarray[Any, Any], leaf: str) -> None:
    head, _, rest = leaf.partition(".")
    if rest:
        _zero(arr[head], rest)
    elif head.endswith("]"):
        name, _, k = head[:-1].partition("[")
        arr[name][..., int(k)] = 0
    else:
        arr[head] = 0


def field_costs(path: Path) -> None:
    msgs = _per_cycle(path)
    n = min(len(a) for _, a in msgs.values())
    times = {t: (a["t_ns"] + 1_700_000_000 * 10**9).astype(np.uint64)
             for t, (_, a) in msgs.items()}
    base = _size(msgs, times)
    print(f"per-cycle messages alone: {base / n:.1f} bytes per cycle")
    by_type: dict[str, list[str]] = {}
    for topic, (name, _) in msgs.items():
        by_type.setdefault(name.split("/")[-1].replace("RightLeg", "Leg").replace(
            "LeftLeg", "Leg"), []).append(topic)
    for kind, topics in by_type.items():
        dtype = msgs[topics[0]][1].dtype
        legs = {n for n in dtype.names or () if dtype[n].names}
        groups: dict[str, list[str]] = {}
        for leaf in _leaves(dtype):
            groups.setdefault(_label(leaf, legs), []).append(leaf)
        gains = [leaf for leaf in _leaves(dtype) if "gains" in leaf]
        if gains:
            groups["gains, all"] = gains
        for label, leaves in groups.items():
            trial = {t: (nm, _copy(a)) for t, (nm, a) in msgs.items()}
            for t in topics:
                for leaf in leaves:
                    _zero(trial[t][1], leaf)
            cost = (base - _size(trial, times)) / n
            where = f"{len(topics)} channel{'s' if len(topics) > 1 else ''}"
            if label == "gains, all":
                where += f", {len(leaves)} values"
            elif len(leaves) > 1:
                where += f", {len(leaves)} legs"
            print(f"  {kind:10s} {label:22s} {cost:5.1f} bytes per cycle ({where})")
    empty = {t: (nm, np.zeros_like(a)) for t, (nm, a) in msgs.items()}
    print(f"  every field 0 (record headers, log times): {_size(empty, times) / n:.1f} bytes"
          " per cycle")


def realtime_run(cfg: RobotConfig, sc: Scenario, seconds: float, path: Path,
                 rt_priority: int) -> dict[str, Any]:
    """The daemon in real time (its loop on the host's clock) with the emulator in real time
    in a thread of the same process under the loop's scheduling (as the bench's responders),
    on python-can's virtual bus, recording to ``path``: the timing fields are what a
    real-time loop measures on this host. Returns the worker's statistics, with the loop's
    ``overruns``."""
    import os
    import threading

    from sim_joints.emulator import Emulator
    from tdarc_hil.loop.timing import MonotonicClock
    from tdarc_hil.model.config import BusInterface
    from tdarc_hil.service.rt import join_realtime, setup_realtime
    from tdarc_hil.service.session import Session
    from tdarc_hil.telemetry.sink import TelemetrySink

    tag = f"reccost{os.getpid()}"
    # as the soak: a host that stalls the loop (or the emulator's thread) past the overrun
    # or the stale-feedback limit, or a board's watchdog (20 ms: this shared VM stalls that
    # long at times), would fault the run and record a disarmed robot from there on
    cfg = dataclasses.replace(
        cfg, safety=dataclasses.replace(cfg.safety, max_overruns=1 << 30, stale_periods=1 << 20),
        boards=dataclasses.replace(cfg.boards, watchdog_s=1.0))
    cfg = cfg.with_interface(BusInterface.VIRTUAL).with_channels(
        [f"{tag}-{leg.name}" for leg in cfg.legs])
    # the worker first: it must not inherit the loop's scheduling
    sink = TelemetrySink.start(cfg, sc, TelemetryOptions(publish=False, record_path=path),
                               lockstep=False)
    rt = setup_realtime(priority=rt_priority, lock_memory=False)
    emu = Emulator(cfg, sc, lockstep=False)
    stop = threading.Event()
    failed: list[BaseException] = []

    def serve() -> None:
        join_realtime(rt)
        try:
            emu.run(stop)
        except BaseException as err:  # re-raised by the loop's thread
            failed.append(err)

    thread = threading.Thread(target=serve, name="emulator", daemon=True)
    thread.start()
    try:
        with Session(cfg, sc, MonotonicClock(), telemetry=sink, auto_arm=True) as session:
            daemon = session.daemon
            cycles = round(seconds / cfg.period_s)
            while daemon.cycle < cycles and not failed:
                daemon.step()
            session.shutdown()
    finally:
        stop.set()
        thread.join(5.0)
        emu.close()
    if failed:
        raise failed[0]
    return {**session.telemetry_stats, "overruns": daemon.overruns}


def reencode(path: Path) -> None:
    """Write the per-cycle messages of a one-message-a-cycle recording (any of its layouts)
    again through today's writer, and print both sizes: the same run, before and now."""
    from drivers.protocol import SCALES
    from tdarc_hil.telemetry.contract import cycle_dtype
    from tdarc_hil.telemetry.recording import McapRunWriter, read_run

    run = read_run(path)
    meta = run.meta
    (_, msgs), = [v for t, v in _per_cycle(path).items() if t.endswith("/cycle")]
    names = list(meta["joint_names"])
    recs = np.zeros(len(msgs), dtype=cycle_dtype(len(names), len(meta["legs"])))
    recs["seq"] = np.arange(len(msgs))
    for f in ("cycle", "t_ns", "overruns", "skipped_periods", "state"):
        recs[f] = msgs[f]
    for ns in ("lateness_ns", "compute_ns", "end_to_end_ns"):
        us = ns.replace("_ns", "_us")
        recs[ns] = msgs[ns] if ns in (msgs.dtype.names or ()) else msgs[us].astype(np.int64) * 1000
    for li, leg in enumerate(meta["legs"]):
        idx = [names.index(j) for j in leg["joints"]]
        j = msgs[leg["name"]]["joints"]
        recs["q"][:, idx] = j["q_urad"] * SCALES["Position"].lsb
        recs["q_d"][:, idx] = j["q_d_rad"]
        recs["dq"][:, idx] = j["dq_2mrad_s"] * SCALES["Velocity"].lsb
        recs["dq_d"][:, idx] = j["dq_d_2mrad_s"] * SCALES["Velocity"].lsb
        recs["tau"][:, idx] = j["tau_5mnm"] * SCALES["Torque"].lsb
        recs["gains"][:, li] = msgs[leg["name"]]["gains"]
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "now.mcap"
        w = McapRunWriter(out, meta)
        w.set_epoch(run.epoch_ns or 0)
        w.write_cycles(recs)
        w.close()
        now = out.stat().st_size
    per_min = 60.0 / float(meta["period_s"]) / 1e6 / len(msgs)
    print(f"{path}: {len(msgs)} cycles, {path.stat().st_size * per_min:.2f} MB per minute as"
          f" recorded, {now * per_min:.2f} written again now (its events and status left out)")


def index_cost(path: Path, repeat: int) -> None:
    """The writer alone on a recording's cycle messages, with and without message indexes:
    CPU (``process_time``) per message and bytes per minute, ``repeat`` times each, in turn."""
    import time

    from tdarc_hil.telemetry.recording import LOCKSTEP_ZSTD

    times, data = [], []
    with path.open("rb") as f:
        for _, ch, m in make_reader(f).iter_messages():
            if ch.topic.endswith("/cycle"):
                times.append(m.log_time)
                data.append(m.data)
    payloads = np.frombuffer(b"".join(data), dtype=np.uint8).reshape(len(data), -1)
    log_times = np.array(times, dtype=np.uint64)
    per_min = 60_000 / len(times) / 1e6  # 1 kHz
    cost: dict[bool, list[float]] = {False: [], True: []}
    for _ in range(repeat):
        for index in (False, True):
            out = io.BytesIO()
            w = McapWriter(out, library="recorder_cost", profile="ros2", sequence=False,
                           zstd_params=LOCKSTEP_ZSTD, message_index=index)
            cid = w.register_channel("/cycle", "cdr", w.register_schema("c", "ros2msg", b""))
            start = time.process_time()
            for i in range(0, len(times), BLOCK_CYCLES):
                w.add_block(cid, log_times[i:i + BLOCK_CYCLES], payloads[i:i + BLOCK_CYCLES])
                w.flush()
            w.finish()
            cost[index].append((time.process_time() - start) / len(times) * 1e6)
            size = out.tell() * per_min
            print(f"  message indexes {'on ' if index else 'off'}:"
                  f" {cost[index][-1]:.2f} us a message, {size:.3f} MB a minute")
    for index in (False, True):
        print(f"message indexes {'on' if index else 'off'}: {statistics.median(cost[index]):.2f}"
              f" us a message ({min(cost[index]):.2f}-{max(cost[index]):.2f})")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--scenario", default="s1-slow")
    ap.add_argument("--publish", action="store_true")
    ap.add_argument("--fields", action="store_true",
                    help="then the compressed bytes per cycle of each field")
    ap.add_argument("--fields-of", type=Path, metavar="MCAP",
                    help="only the bytes per cycle of each field, of this recording")
    ap.add_argument("--reencode", type=Path, metavar="MCAP",
                    help="only: this recording's cycles written again by today's writer")
    ap.add_argument("--realtime", action="store_true",
                    help="the daemon and the emulator in real time (virtual bus, one process)"
                         " instead of lock-step: the timing fields as a real-time loop has them")
    ap.add_argument("--index-cost", type=Path, metavar="MCAP",
                    help="only: the writer's CPU and size on this recording's cycle messages,"
                         " with and without message indexes (--repeat times)")
    ap.add_argument("--keep", type=Path, metavar="MCAP",
                    help="copy the last run's recording here")
    ap.add_argument("--rt-priority", type=int, default=0,
                    help="with --realtime: SCHED_FIFO priority of the loop (0: none)")
    args = ap.parse_args()
    if args.fields_of is not None:
        field_costs(args.fields_of)
        return 0
    if args.reencode is not None:
        reencode(args.reencode)
        return 0
    if args.index_cost is not None:
        index_cost(args.index_cost, args.repeat)
        return 0
    cfg = load_robot(config_path("ccub.toml"))
    sc = Scenario.load(config_path(f"scenarios/{args.scenario}.toml"))
    cpu, size = [], []
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "run.mcap"
        for _ in range(args.repeat):
            if args.realtime:
                stats = realtime_run(cfg, sc, args.seconds, path, args.rt_priority)
                print(f"  real-time run: {stats['overruns']} overruns,"
                      f" {stats['cycles_read']} cycles recorded")
            else:
                opts = TelemetryOptions(publish=args.publish, record_path=path,
                                        listen=("tcp/127.0.0.1:17463",))
                stats = run_in_process(cfg, sc, args.seconds, telemetry=opts).telemetry
            cpu.append(stats["cpu_s"] / stats["cycles_read"] * 1e6)
            # per recorded cycle: a real-time run records its arming too, and a few cycles
            # more or fewer than --seconds
            size.append(path.stat().st_size / stats["cycles_read"] * (60.0 / cfg.period_s)
                        / 1e6)
        print(f"{args.scenario}, {args.seconds:g} s,"
              f" {'Zenoh and MCAP' if args.publish else 'MCAP'}:"
              f" worker CPU {statistics.median(cpu):.1f} us per cycle"
              f" ({min(cpu):.1f}-{max(cpu):.1f}), {statistics.median(size):.2f} MB per minute"
              f" ({min(size):.2f}-{max(size):.2f}) over {args.repeat} runs")
        if args.keep is not None:
            shutil.copyfile(path, args.keep)
        if args.fields:
            field_costs(path)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
