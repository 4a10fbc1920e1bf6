"""The recorder's cost: the telemetry worker's CPU time per cycle and the file size per minute.

Runs the demo's loop in lock-step (S1-slow by default) with recording on and publishing off,
``--repeat`` times, and prints what the worker reports at its end: the CPU time of its loop
(``cpu_s``: popping the rings, encoding, writing, compressing, idle wake-ups included) per
recorded cycle, and the MCAP file's bytes per simulated minute at 1 kHz. ``--publish`` adds
the Zenoh batches (JSON) on 127.0.0.1, whose cost is then included.

``--fields`` then says which fields carry the bytes: it takes the per-cycle messages of the
last file, and for each field of each message type writes them again with that field set to
0 (same grouping: blocks of 250 cycles per channel, 64 KiB chunks, zstd level 3); the bytes
the file loses are the field's compressed cost, per cycle, for all legs (the record headers:
all fields at 0).

Usage: ``python benchmarks/recorder_cost.py [--seconds 20] [--repeat 3] [--scenario s2]
[--publish] [--fields]``; ``--fields-of RUN.mcap`` does the latter for a file (either CDR
layout).

Targets of issue #14: <= 15 us of worker time per cycle, <= 6 MB per minute.
"""

from __future__ import annotations

import argparse
import io
import re
import statistics
import tempfile
from pathlib import Path
from typing import Any

import numpy as np
from mcap.reader import make_reader

from tdarc_hil.base.resources import config_path
from tdarc_hil.model.config import load_robot
from tdarc_hil.model.scenario import Scenario
from tdarc_hil.service.inprocess import run_in_process
from tdarc_hil.telemetry import schemas
from tdarc_hil.telemetry.contract import GAIN_FIELDS, JOINT_FIELDS, TIMING_FIELDS
from tdarc_hil.telemetry.mcapwrite import McapWriter
from tdarc_hil.telemetry.sink import TelemetryOptions

#: the names of the values of the array fields
_ARRAYS = {"gains": GAIN_FIELDS, "timing": TIMING_FIELDS, "joints": JOINT_FIELDS}


def _per_cycle(path: Path) -> dict[str, tuple[str, np.ndarray[Any, Any]]]:
    """Per CDR topic: its schema name and its payloads as a structured array."""
    types = {schemas.TIMING.name: schemas.TIMING, schemas.GAINS.name: schemas.GAINS}
    raw: dict[str, list[bytes]] = {}
    names: dict[str, str] = {}
    definitions: dict[str, bytes] = {}
    with path.open("rb") as f:
        for schema, channel, message in make_reader(f).iter_messages():
            if channel.message_encoding == "cdr" and schema is not None:
                raw.setdefault(channel.topic, []).append(message.data)
                names[channel.topic] = schema.name
                definitions[channel.topic] = schema.data
    out: dict[str, tuple[str, np.ndarray[Any, Any]]] = {}
    for topic, payloads in raw.items():
        mtype = types.get(names[topic]) or _state_type(topic, definitions[topic])
        out[topic] = (names[topic], schemas.decode(mtype, payloads).copy())
    return out


def _state_type(topic: str, definition: bytes) -> schemas.MessageType:
    """A leg's state message as the file defines it: the current layout or the first one."""
    leg = topic.rstrip("/").split("/")[-2]
    joints = re.findall(r"^tdarc/JointSample (\w+)$", definition.decode(), re.MULTILINE)
    for make in (schemas.leg_state_type, schemas.leg_state_type_v1):
        mtype = make(leg, joints)
        if mtype.schema_data == definition:
            return mtype
    raise SystemExit(f"{topic}: a state message of neither known layout")


def _size(msgs: dict[str, tuple[str, np.ndarray[Any, Any]]],
          times: dict[str, np.ndarray[Any, Any]]) -> int:
    """Bytes of an MCAP file of these messages at these log times, grouped as the recorder
    groups them."""
    f = io.BytesIO()
    w = McapWriter(f, library="recorder_cost", message_index=False)
    ids = {t: w.register_channel(t, "cdr", w.register_schema(name, "ros2msg", b""))
           for t, (name, _) in msgs.items()}
    n = min(len(a) for _, a in msgs.values())
    for start in range(0, n, 250):
        for topic, (_, arr) in msgs.items():
            block = arr[start:start + 250]
            w.add_block(ids[topic], times[topic][start:start + 250], block)
        if w.pending_bytes >= 64 * 1024:
            w.flush()
    w.finish()
    return len(f.getvalue())


def _leaves(dtype: np.dtype[Any], prefix: str = "") -> list[str]:
    out = []
    for name in dtype.names or ():
        sub = dtype[name]
        base = sub.base if sub.shape else sub
        if base.names:
            out += _leaves(base, f"{prefix}{name}.")
        elif name != "header":
            out.append(prefix + name)
            if len(sub.shape) == 1 and not prefix:  # gains and timing: each on its own
                out += [f"{name}[{k}]" for k in range(sub.shape[0])]
            elif len(sub.shape) == 2:  # the first CDR layout's joints: float32 (joint, field)
                out += [f"{name}[{k}]" for k in range(sub.shape[1])]
    return out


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
        for leaf in _leaves(msgs[topics[0]][1].dtype):
            trial = {t: (nm, a.copy()) for t, (nm, a) in msgs.items()}
            for t in topics:
                _zero(trial[t][1], leaf)
            label = leaf
            if leaf.endswith("]"):
                array, _, k = leaf[:-1].partition("[")
                label = f"  {_ARRAYS[array][int(k)]}"
            cost = (base - _size(trial, times)) / n
            print(f"  {kind:10s} {label:22s} {cost:5.1f} bytes per cycle"
                  f" ({len(topics)} channel{'s' if len(topics) > 1 else ''})")
    empty = {t: (nm, np.zeros_like(a)) for t, (nm, a) in msgs.items()}
    print(f"  every field 0 (record headers, log times): {_size(empty, times) / n:.1f} bytes"
          " per cycle")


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
    args = ap.parse_args()
    if args.fields_of is not None:
        field_costs(args.fields_of)
        return 0
    cfg = load_robot(config_path("ccub.toml"))
    sc = Scenario.load(config_path(f"scenarios/{args.scenario}.toml"))
    cpu, size = [], []
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "run.mcap"
        for _ in range(args.repeat):
            opts = TelemetryOptions(publish=args.publish, record_path=path,
                                    listen=("tcp/127.0.0.1:17463",))
            stats = run_in_process(cfg, sc, args.seconds, telemetry=opts).telemetry
            cpu.append(stats["cpu_s"] / stats["cycles_read"] * 1e6)
            size.append(path.stat().st_size / 1e6 / (args.seconds / 60.0))
        print(f"{args.scenario}, {args.seconds:g} s,"
              f" {'Zenoh and MCAP' if args.publish else 'MCAP'}:"
              f" worker CPU {statistics.median(cpu):.1f} us per cycle"
              f" ({min(cpu):.1f}-{max(cpu):.1f}), {statistics.median(size):.2f} MB per minute"
              f" ({min(size):.2f}-{max(size):.2f}) over {args.repeat} runs")
        if args.fields:
            field_costs(path)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
