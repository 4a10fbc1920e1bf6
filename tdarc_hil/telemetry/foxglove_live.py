"""The run, live, over the Foxglove WebSocket protocol: the recording's channels, as they happen.

:class:`FoxgloveLive` runs in the telemetry worker (``run --foxglove [PORT]``, ``demo
--foxglove``), beside the MCAP writer, and takes the same calls (:meth:`write_cycles`,
:meth:`write_state_change`, :meth:`write_fault`, :meth:`write_status`). Its channels are
:func:`tdarc_hil.telemetry.recording.channel_definitions`, its payloads the recording's bytes
(ROS 2 CDR on every channel) and its log times the recording's Unix times, so the shipped
layout ``configs/foxglove/tdarc.json`` shows a live run exactly as it shows a file. The server
is foxglove-sdk's (the ``foxglove`` extra), bound to 127.0.0.1 only (port 8765 by default);
from another machine, tunnel it: ``ssh -L 8765:127.0.0.1:8765 robot``.

Nothing is encoded for a channel no client subscribes to; a client that cannot keep up loses
its oldest messages (foxglove-sdk's per-client backlog), never the loop's time.
"""

from __future__ import annotations

import logging
from typing import Any

from numpy.typing import NDArray

from tdarc_hil.base.errors import FoxgloveError
from tdarc_hil.base.extras import require
from tdarc_hil.telemetry.contract import topic_faults, topic_state_changes, topic_status
from tdarc_hil.telemetry.recording import (
    channel_definitions,
    encode_cycles,
    fault_payload,
    state_change_payload,
    status_payload,
)

log = logging.getLogger(__name__)

#: The port of ``--foxglove`` without a value (Foxglove's default).
DEFAULT_PORT = 8765
#: The only address the server binds.
HOST = "127.0.0.1"


class FoxgloveLive:
    """A Foxglove WebSocket server with the run's channels (see the module docstring)."""

    def __init__(self, meta: dict[str, Any], port: int = DEFAULT_PORT) -> None:
        fg = require("foxglove", "the live Foxglove server (--foxglove)")
        self.meta = meta
        self.robot = str(meta["robot"])
        self.defs = channel_definitions(meta)
        self.epoch_ns = 0
        self.messages = 0
        self._ctx = fg.Context()
        try:
            self._server = fg.start_server(name=f"tdarc-hil {self.robot}", host=HOST,
                                           port=port, context=self._ctx)
        except Exception as err:  # foxglove-sdk raises its own RuntimeError
            raise FoxgloveError(f"--foxglove {port}: cannot serve on {HOST}:{port}: {err}"
                                " (port in use? pick another with --foxglove PORT)") from err
        self.port = int(self._server.port)
        self._channels = {
            d.topic: fg.Channel(d.topic, message_encoding=d.message_encoding, context=self._ctx,
                                schema=fg.Schema(name=d.schema_name, encoding=d.schema_encoding,
                                                 data=d.schema_data))
            for d in self.defs}
        self._changes = self._channels[topic_state_changes(self.robot)]
        self._faults = self._channels[topic_faults(self.robot)]
        self._status = self._channels[topic_status(self.robot)]
        log.info("Foxglove live server on ws://%s:%d (%d channels)", HOST, self.port,
                 len(self._channels))

    def set_epoch(self, epoch_ns: int) -> None:
        """Log times from now on: ``epoch_ns + t_ns``, as in the recording."""
        self.epoch_ns = int(epoch_ns)

    def write_cycles(self, recs: NDArray[Any]) -> None:
        """The per-cycle channels of a block of ring records, to subscribed clients."""
        if not recs.size:
            return
        wanted = [d for d in self.defs if d.mtype is not None
                  and self._channels[d.topic].has_sinks()]
        if not wanted:
            return
        times = (recs["t_ns"].clip(min=0) + self.epoch_ns).tolist()
        for d, payloads in encode_cycles(self.defs, self.meta, recs):
            if d not in wanted:
                continue
            channel = self._channels[d.topic]
            raw = payloads.tobytes()
            size = payloads.dtype.itemsize
            for k, t in enumerate(times):
                channel.log(raw[k * size:(k + 1) * size], log_time=t)
            self.messages += len(times)

    def _log(self, channel: Any, t_ns: int, data: bytes) -> None:
        channel.log(data, log_time=self.epoch_ns + max(0, t_ns))
        self.messages += 1

    def write_state_change(self, cycle: int, t_ns: int, state: str, why: str) -> None:
        self._log(self._changes, t_ns, state_change_payload(cycle, t_ns, state, why))

    def write_fault(self, cycle: int, t_ns: int, reason: str, message: str) -> None:
        self._log(self._faults, t_ns, fault_payload(cycle, t_ns, reason, message))

    def write_status(self, cycle: int, t_ns: int, body: dict[str, Any]) -> None:
        self._log(self._status, t_ns, status_payload(cycle, t_ns, body))

    def close(self) -> None:
        """Stop the server (clients are disconnected); safe twice."""
        server, self._server = self._server, None
        if server is not None:
            for channel in self._channels.values():
                channel.close()
            server.stop()
