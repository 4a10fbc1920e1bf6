"""``--foxglove``: the run served live over the Foxglove WebSocket protocol, as recorded.

A real WebSocket client (the ``websockets`` library, speaking the protocol as Foxglove does)
connects to the telemetry worker's server on 127.0.0.1, subscribes to every advertised
channel and collects what arrives while an in-process run records the same run to MCAP; the
live channels, schemas, payloads and log times must be the recording's, byte for byte.
"""

from __future__ import annotations

import json
import struct
import threading
import time
from collections import defaultdict
from pathlib import Path
from typing import Any

import pytest

from tdarc_hil.base.resources import config_path
from tdarc_hil.model.config import load_robot
from tdarc_hil.model.scenario import Scenario
from tdarc_hil.service.inprocess import run_in_process
from tdarc_hil.telemetry import schemas
from tdarc_hil.telemetry.sink import TelemetryOptions, TelemetrySink
from tests.helpers.live import real_time_pace, recording

websockets_sync = pytest.importorskip("websockets.sync.client")

SECONDS = 1.0


class Client(threading.Thread):
    """Subscribes to every advertised channel; keeps (log_time, payload) per topic."""

    def __init__(self, url: str, subprotocol: str) -> None:
        super().__init__(name="foxglove-client", daemon=True)
        self.ws = websockets_sync.connect(url, subprotocols=[subprotocol], legacy=True)
        assert self.ws.subprotocol == subprotocol
        self.server_info: dict[str, Any] = {}
        self.channels: dict[int, dict[str, Any]] = {}
        self.got: dict[str, list[tuple[int, bytes]]] = defaultdict(list)
        self.subscribed = threading.Event()
        self.stop = threading.Event()

    def run(self) -> None:
        sub_of: dict[int, str] = {}
        while not self.stop.is_set():
            try:
                msg = self.ws.recv(timeout=0.2)
            except TimeoutError:
                continue
            except Exception:  # the server went away: the run is over
                return
            if isinstance(msg, str):
                doc = json.loads(msg)
                if doc["op"] == "serverInfo":
                    self.server_info = doc
                elif doc["op"] == "advertise":
                    subs = []
                    for ch in doc["channels"]:
                        self.channels[ch["id"]] = ch
                        sub_of[ch["id"]] = ch["topic"]
                        subs.append({"id": ch["id"], "channelId": ch["id"]})
                    self.ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))
                    self.subscribed.set()
                continue
            opcode, sub_id, log_time = struct.unpack_from("<BIQ", msg)
            if opcode == 1:
                self.got[sub_of[sub_id]].append((log_time, bytes(msg[13:])))

    def close(self) -> None:
        self.stop.set()
        self.join(5.0)
        self.ws.close()


@pytest.mark.timeout(180)
@pytest.mark.parametrize("subprotocol", ["foxglove.sdk.v1", "foxglove.websocket.v1"])
def test_a_websocket_client_gets_the_recordings_channels_and_messages(
        tmp_path: Path, subprotocol: str) -> None:
    cfg = load_robot(config_path("ccub.toml"))
    sc = Scenario.load(config_path("scenarios/s1-slow.toml"))
    mcap = tmp_path / "run.mcap"
    t_before = time.time_ns()
    sink = TelemetrySink.start(cfg, sc, TelemetryOptions(publish=False, record_path=mcap,
                                                        foxglove_port=0), lockstep=True)
    url = sink.status()["foxglove"]
    assert url.startswith("ws://127.0.0.1:")
    client = Client(url, subprotocol)
    client.start()
    try:
        assert client.subscribed.wait(10.0), "no advertise from the server"
        time.sleep(0.5)  # the subscriptions reach the server before the first cycle
        run_in_process(cfg, sc, SECONDS, telemetry=sink, progress=real_time_pace())
    finally:
        client.close()
    rec_channels, rec_messages = recording(mcap)
    live = {ch["topic"]: {k: ch[k] for k in ("encoding", "schemaName", "schemaEncoding",
                                              "schema")}
            for ch in client.channels.values()}
    assert live == rec_channels  # every topic, encoding and schema text: the recording's
    assert client.server_info["name"] == "tdarc-hil ccub"
    cycles = round(SECONDS / cfg.period_s)
    got, recorded = client.got["/tdarc/ccub/cycle"], rec_messages["/tdarc/ccub/cycle"]
    assert len(recorded) == cycles
    # paced to real time, as a live run goes, this client keeps up; the server would drop
    # the oldest messages of one that fell behind (its per-client backlog), so
    # a loaded host may still cost a few
    assert len(got) >= 0.9 * cycles, len(got)
    assert set(got) <= set(recorded)  # same log time, same bytes
    changes = client.got["/tdarc/ccub/state_changes"]
    assert changes and set(changes) <= set(rec_messages["/tdarc/ccub/state_changes"])
    last = schemas.decode_state_change(changes[-1][1], "the last state change")
    assert last["state"] in ("RUNNING", "DISARMED")
    # lock-step: the start's Unix time plus simulated time
    t0 = min(t for t, _ in rec_messages["/tdarc/ccub/cycle"])
    assert t_before <= t0 <= time.time_ns()
