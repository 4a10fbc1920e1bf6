"""The live Foxglove server's tests: the recording to compare with, a real-time pace."""

from __future__ import annotations

import time
from collections import defaultdict
from collections.abc import Callable
from pathlib import Path
from typing import Any

from mcap.reader import make_reader


def recording(path: Path) -> tuple[dict[str, dict[str, Any]], dict[str, list[tuple[int, bytes]]]]:
    channels: dict[str, dict[str, Any]] = {}
    messages: dict[str, list[tuple[int, bytes]]] = defaultdict(list)
    with path.open("rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None
        for channel in summary.channels.values():
            schema = summary.schemas[channel.schema_id]
            channels[channel.topic] = {"encoding": channel.message_encoding,
                                       "schemaName": schema.name,
                                       "schemaEncoding": schema.encoding,
                                       "schema": schema.data.decode()}
        for _, channel, message in reader.iter_messages():
            messages[channel.topic].append((message.log_time, message.data))
    return channels, messages


def real_time_pace() -> Callable[[float, float], None]:
    """A progress callback that holds the lock-step run to real time (a live run's rate).

    Unpaced, the run goes several times faster than real time and this client's thread
    competes with it for the GIL: what it receives then depends on the host's speed, not on
    the server.
    """
    t0 = time.monotonic()

    def pace(t_s: float, _total_s: float) -> None:
        ahead = t0 + t_s - time.monotonic()
        if ahead > 0:
            time.sleep(ahead)

    return pace
