"""Whether two recordings hold the same run: the same messages, channel by channel.

Two lock-step runs of one config, scenario and seed must record the same samples, events
and snapshots whatever the code's speed; their files differ in what is not the run: the
wall-clock epoch of the start (metadata ``tdarc.time``, ``started_unix_ns`` in ``tdarc.run``,
the start time and the file name in the ``rosbag2`` record, every message's log and publish
time offset by it), the in-process buses' names (which hold the process id, in the metadata
and in a fault's message), and the order in which the recorder interleaves its channels. This
compares, per channel (topic, schema), every message's time since the epoch, its sequence
number and its bytes, in order, and the metadata with the run's own values (epoch, channels'
names) left out; it prints what differs first and exits 1 if anything does.

Usage: ``python scripts/same_recording.py A.mcap B.mcap``.
"""

from __future__ import annotations

import argparse
import json
import re
import sys
from collections import defaultdict
from pathlib import Path
from typing import Any

from mcap.reader import make_reader

#: Metadata values that are the run's, not its content: removed before comparing (the
#: ``rosbag2`` record's start time and the file's name are among them).
_WALL_KEYS = ("started_unix_ns", "epoch_ns", "starting_time", "relative_file_paths", "path")
#: Metadata values that hold JSON: the project's records (``json``) and the ``rosbag2``
#: record's (YAML that rosbag2 reads; the recorder writes it as JSON).
_JSON_VALUES = ("json", "serialized_metadata")
_INPROC = re.compile(r"inproc\d+-\d+-")
_INPROC_BYTES = re.compile(rb"inproc\d+-\d+-")


def _scrub(value: Any) -> Any:
    if isinstance(value, dict):
        return {k: _scrub(v) for k, v in value.items() if k not in _WALL_KEYS}
    if isinstance(value, list):
        return [_scrub(v) for v in value]
    if isinstance(value, str):
        return _INPROC.sub("inproc-", value)
    return value


def read(path: Path) -> tuple[dict[tuple[str, str], list[tuple[int, int, int, bytes]]],
                              list[tuple[str, Any]]]:
    """The messages of ``path`` per (topic, schema): (log time and publish time since the
    epoch, sequence, data) in file order; and its metadata, scrubbed."""
    with path.open("rb") as f:
        reader = make_reader(f)
        metadata = [(m.name, _scrub({k: json.loads(v) if k in _JSON_VALUES else v
                                     for k, v in m.metadata.items()}))
                    for m in reader.iter_metadata()]
        f.seek(0)
        epoch = next((int(json.loads(m.metadata["json"])["epoch_ns"])
                      for m in make_reader(f).iter_metadata() if m.name == "tdarc.time"), 0)
        f.seek(0)
        channels: dict[tuple[str, str], list[tuple[int, int, int, bytes]]] = defaultdict(list)
        for schema, channel, message in make_reader(f).iter_messages(log_time_order=False):
            key = (channel.topic, schema.name if schema is not None else "")
            channels[key].append((message.log_time - epoch, message.publish_time - epoch,
                                  message.sequence,
                                  _INPROC_BYTES.sub(b"inproc-", bytes(message.data))))
    return dict(channels), metadata


def _say(line: str) -> None:
    sys.stdout.write(line + "\n")


def main() -> int:
    ap = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    ap.add_argument("a", type=Path)
    ap.add_argument("b", type=Path)
    args = ap.parse_args()
    (ca, ma), (cb, mb) = read(args.a), read(args.b)
    same = True
    if ma != mb:
        same = False
        _say(f"metadata differ: {ma!r:.300} against {mb!r:.300}")
    for key in sorted(set(ca) | set(cb)):
        xs, ys = ca.get(key, []), cb.get(key, [])
        if xs == ys:
            _say(f"{key[0]} ({key[1]}): {len(xs)} messages, the same")
            continue
        same = False
        first = next((i for i, (x, y) in enumerate(zip(xs, ys, strict=False)) if x != y),
                     min(len(xs), len(ys)))
        _say(f"{key[0]} ({key[1]}): {len(xs)} against {len(ys)} messages, first difference"
             f" at message {first}")
    _say("the same run" if same else "different runs")
    return 0 if same else 1


if __name__ == "__main__":
    sys.exit(main())
