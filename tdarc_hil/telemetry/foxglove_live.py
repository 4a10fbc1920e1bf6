"""The run, live, over the Foxglove WebSocket protocol: the recording's channels, as they happen.

:class:`FoxgloveLive` runs in the telemetry worker (``run --foxglove [PORT]``, ``demo
--foxglove``), beside the MCAP writer, and takes the same calls (:meth:`write_cycles`,
:meth:`write_state_change`, :meth:`write_fault`, :meth:`write_status`). Its channels are
:func:`tdarc_hil.telemetry.recording.channel_definitions`, its payloads the recording's bytes
(ROS 2 CDR on every channel) and its log times the recording's Unix times, so the shipped
layout ``configs/foxglove/tdarc.json`` shows a live run exactly as it shows a file. It binds
127.0.0.1 only (port 8765 by default); from another machine, tunnel it:
``ssh -L 8765:127.0.0.1:8765 robot``.

The server is this module's, on the ``websockets`` library (the ``foxglove`` extra), and speaks
the protocol's part that a data source needs: ``serverInfo`` and ``advertise`` on connection,
``subscribe`` and ``unsubscribe`` from the client, binary ``messageData`` (opcode 1, uint32
subscription id, uint64 log time, the payload) to it. It accepts both names of the protocol,
``foxglove.sdk.v1`` (the Foxglove app, foxglove-sdk's clients) and ``foxglove.websocket.v1``
(``@foxglove/ws-protocol``'s ``FoxgloveClient``, the tools built on it, Lichtblick before it
took both): the two are one protocol under two names, and foxglove-sdk's own server (0.30)
accepts only the first and answers the second with HTTP 400.

Nothing is encoded for a channel no client subscribes to; a client that cannot keep up loses
its oldest messages (:data:`BACKLOG` per client), never the loop's time: the worker hands a
block of messages to the server's thread and goes on.
"""

from __future__ import annotations

import asyncio
import collections
import json
import logging
import struct
import threading
import time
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
#: The protocol's names the server accepts, in its order of preference.
SUBPROTOCOLS = ("foxglove.sdk.v1", "foxglove.websocket.v1")
#: Messages waiting per client; past it the oldest go (a client 1 s behind at 1 kHz).
BACKLOG = 1024
#: messageData: opcode 1, subscription id (uint32), log time (uint64, ns), then the payload
MESSAGE_DATA = struct.Struct("<BIQ")
OP_MESSAGE_DATA = 1
#: At close, how long the clients' waiting messages may take to go out.
CLOSE_DRAIN_S = 2.0


class _Client:
    """One connection: its subscriptions and the messages waiting to go out."""

    def __init__(self, ws: Any) -> None:
        self.ws = ws
        self.subs: dict[int, int] = {}  # channel id -> subscription id
        self.queue: collections.deque[bytes] = collections.deque(maxlen=BACKLOG)
        self.ready = asyncio.Event()
        self.dropped = 0


class FoxgloveLive:
    """A Foxglove WebSocket server with the run's channels (see the module docstring)."""

    def __init__(self, meta: dict[str, Any], port: int = DEFAULT_PORT) -> None:
        ws_server = require("websockets.asyncio.server",
                            "the live Foxglove server (--foxglove)")
        self.meta = meta
        self.robot = str(meta["robot"])
        self.defs = channel_definitions(meta)
        self.epoch_ns = 0
        self.messages = 0
        self._ids = {d.topic: k for k, d in enumerate(self.defs, start=1)}
        self._advertise = json.dumps({"op": "advertise", "channels": [
            {"id": self._ids[d.topic], "topic": d.topic, "encoding": d.message_encoding,
             "schemaName": d.schema_name, "schemaEncoding": d.schema_encoding,
             "schema": d.schema_data.decode()} for d in self.defs]})
        self._server_info = json.dumps({
            "op": "serverInfo", "name": f"tdarc-hil {self.robot}", "capabilities": [],
            "supportedEncodings": [], "metadata": {}, "sessionId": str(time.time_ns())})
        self._clients: set[_Client] = set()
        #: channel ids some client subscribes to (replaced whole by the server's thread)
        self._wanted: frozenset[int] = frozenset()
        self._loop = asyncio.new_event_loop()
        self._thread = threading.Thread(target=self._loop.run_forever,
                                        name="foxglove-server", daemon=True)
        self._thread.start()
        try:
            async def start() -> Any:
                return await ws_server.serve(self._serve, HOST, port,
                                             subprotocols=list(SUBPROTOCOLS),
                                             compression=None, max_size=1 << 20)

            self._server = asyncio.run_coroutine_threadsafe(start(), self._loop).result(10.0)
        except Exception as err:
            self._stop_loop()
            raise FoxgloveError(f"--foxglove {port}: cannot serve on {HOST}:{port}: {err}"
                                " (port in use? pick another with --foxglove PORT)") from err
        self.port = int(next(iter(self._server.sockets)).getsockname()[1])
        self._changes = self._ids[topic_state_changes(self.robot)]
        self._faults = self._ids[topic_faults(self.robot)]
        self._status = self._ids[topic_status(self.robot)]
        log.info("Foxglove live server on ws://%s:%d (%d channels; %s)", HOST, self.port,
                 len(self._ids), ", ".join(SUBPROTOCOLS))

    # -- the server's thread ----------------------------------------------------------------

    async def _serve(self, ws: Any) -> None:
        client = _Client(ws)
        await ws.send(self._server_info)
        await ws.send(self._advertise)
        self._clients.add(client)
        sender = asyncio.ensure_future(self._send_loop(client))
        try:
            async for msg in ws:
                if isinstance(msg, str):
                    self._on_request(client, msg)
        except Exception as err:  # the client went away or broke the protocol
            log.info("Foxglove client %s: %s", ws.remote_address, err)
        finally:
            self._clients.discard(client)
            self._update_wanted()
            sender.cancel()
        if client.dropped:
            log.info("Foxglove client %s lost %d messages (behind by more than %d)",
                     ws.remote_address, client.dropped, BACKLOG)

    def _on_request(self, client: _Client, text: str) -> None:
        try:
            doc = json.loads(text)
            op = doc.get("op")
            if op == "subscribe":
                for sub in doc["subscriptions"]:
                    if int(sub["channelId"]) in self._ids.values():
                        client.subs[int(sub["channelId"])] = int(sub["id"])
            elif op == "unsubscribe":
                gone = {int(s) for s in doc["subscriptionIds"]}
                client.subs = {c: s for c, s in client.subs.items() if s not in gone}
            else:  # a capability this server does not advertise
                return
        except (ValueError, KeyError, TypeError) as err:
            log.info("Foxglove client %s: a request not understood (%s): %.200s",
                     client.ws.remote_address, err, text)
            return
        self._update_wanted()

    def _update_wanted(self) -> None:
        self._wanted = frozenset(c for client in self._clients for c in client.subs)

    async def _send_loop(self, client: _Client) -> None:
        while True:
            await client.ready.wait()
            client.ready.clear()
            while client.queue:
                await client.ws.send(client.queue.popleft())

    def _fan_out(self, items: list[tuple[int, int, bytes]]) -> None:
        for client in self._clients:
            subs = client.subs
            queue = client.queue
            before = len(queue)
            n = 0
            for channel, t_ns, data in items:
                sub = subs.get(channel)
                if sub is not None:
                    queue.append(MESSAGE_DATA.pack(OP_MESSAGE_DATA, sub, t_ns) + data)
                    n += 1
            if n:
                client.dropped += max(0, before + n - BACKLOG)
                client.ready.set()

    # -- the worker's side ------------------------------------------------------------------

    def _hand_over(self, items: list[tuple[int, int, bytes]]) -> None:
        if items:
            self._loop.call_soon_threadsafe(self._fan_out, items)
            self.messages += len(items)

    def set_epoch(self, epoch_ns: int) -> None:
        """Log times from now on: ``epoch_ns + t_ns``, as in the recording."""
        self.epoch_ns = int(epoch_ns)

    def write_cycles(self, recs: NDArray[Any]) -> None:
        """The per-cycle channels of a block of ring records, to subscribed clients."""
        wanted = self._wanted
        if not recs.size or not any(self._ids[d.topic] in wanted
                                    for d in self.defs if d.mtype is not None):
            return
        times = (recs["t_ns"].clip(min=0) + self.epoch_ns).tolist()
        items: list[tuple[int, int, bytes]] = []
        for d, payloads in encode_cycles(self.defs, self.meta, recs):
            channel = self._ids[d.topic]
            if channel not in wanted:
                continue
            raw = payloads.tobytes()
            size = payloads.dtype.itemsize
            items += [(channel, t, raw[k * size:(k + 1) * size]) for k, t in enumerate(times)]
        self._hand_over(items)

    def _log(self, channel: int, t_ns: int, data: bytes) -> None:
        if channel in self._wanted:
            self._hand_over([(channel, self.epoch_ns + max(0, t_ns), data)])

    def write_state_change(self, cycle: int, t_ns: int, state: str, why: str) -> None:
        self._log(self._changes, t_ns, state_change_payload(cycle, t_ns, state, why))

    def write_fault(self, cycle: int, t_ns: int, reason: str, message: str) -> None:
        self._log(self._faults, t_ns, fault_payload(cycle, t_ns, reason, message))

    def write_status(self, cycle: int, t_ns: int, body: dict[str, Any]) -> None:
        self._log(self._status, t_ns, status_payload(cycle, t_ns, body))

    def close(self) -> None:
        """Stop the server (clients are disconnected); safe twice."""
        server, self._server = getattr(self, "_server", None), None
        if server is not None:
            async def shut() -> None:
                # what the worker handed over last (the run's end) goes out first
                deadline = time.monotonic() + CLOSE_DRAIN_S
                while (any(c.queue for c in self._clients)
                       and time.monotonic() < deadline):
                    await asyncio.sleep(0.01)
                server.close()
                await server.wait_closed()

            try:
                asyncio.run_coroutine_threadsafe(shut(), self._loop).result(5.0)
            except Exception:  # a client that does not close in time: the loop stops anyway
                log.exception("Foxglove server did not close cleanly")
        self._stop_loop()

    def _stop_loop(self) -> None:
        if self._loop.is_running():
            self._loop.call_soon_threadsafe(self._loop.stop)
            self._thread.join(5.0)
        if not self._loop.is_running() and not self._loop.is_closed():
            self._loop.close()
