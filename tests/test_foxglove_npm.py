"""``--foxglove`` with the stock npm client: ``@foxglove/ws-protocol``'s FoxgloveClient.

The client that Lichtblick and most Foxglove WebSocket tools build on offers the subprotocol
``foxglove.websocket.v1``, which foxglove-sdk's server refuses (HTTP 400). The live server
takes it; this test runs the pinned npm packages (``tests/js-ws/package-lock.json``,
installed with ``npm ci`` by ``scripts/setup.sh --js``) against a real run: the client
connects, subscribes to every channel, decodes every message as the Foxglove app does
(``@foxglove/rosmsg2-serialization`` for CDR), and each message must be the recording's, bytes
and decoded values. Skipped without Node or the packages, failed without them when
``CI=true``.
"""

from __future__ import annotations

import base64
import json
import math
import subprocess
import time
from collections import Counter
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from tdarc_hil.base.resources import config_path
from tdarc_hil.loop.daemon import DaemonState
from tdarc_hil.model.config import load_robot
from tdarc_hil.model.scenario import Scenario
from tdarc_hil.service.inprocess import run_in_process
from tdarc_hil.telemetry.sink import TelemetryOptions, TelemetrySink
from tests.helpers.live import real_time_pace, recording
from tests.helpers.node import node_for

JS = Path(__file__).parent / "js-ws"
SECONDS = 2.0


@pytest.fixture(scope="module")
def npm_client() -> Iterator[Path]:
    """``tests/js-ws`` installed from its lock (``npm ci``); the client script's path."""
    node_for(JS, "@foxglove/ws-protocol")
    yield JS / "live_client.mjs"


def _same(py: Any, js: Any, where: str) -> None:
    """A message as mcap-ros2-support decodes it equals the one the JS reader decoded."""
    if isinstance(js, dict):
        assert sorted(js) == sorted(py.__slots__), where
        for k, v in js.items():
            _same(getattr(py, k), v, f"{where}.{k}")
    elif isinstance(js, list) and isinstance(py, list):  # a sequence of nested messages
        assert len(py) == len(js), where
        for i, (p, j) in enumerate(zip(py, js, strict=True)):
            _same(p, j, f"{where}[{i}]")
    elif isinstance(js, str) and isinstance(py, int):  # int64: a decimal string, exact
        assert str(py) == js, where
    elif isinstance(py, float):
        assert py == js or (math.isnan(py) and js is None), where
    else:
        assert py == js, where


@pytest.mark.timeout(300)
def test_the_stock_npm_client_decodes_every_channel_as_recorded(
        tmp_path: Path, npm_client: Path) -> None:
    from mcap.records import Schema
    from mcap_ros2.decoder import DecoderFactory

    cfg = load_robot(config_path("ccub.toml"))
    sc = Scenario.load(config_path("scenarios/s1-slow.toml"))
    mcap, out = tmp_path / "run.mcap", tmp_path / "live.json"
    sink = TelemetrySink.start(cfg, sc, TelemetryOptions(publish=False, record_path=mcap,
                                                        foxglove_port=0), lockstep=True)
    proc = None
    try:
        url = sink.status()["foxglove"]
        proc = subprocess.Popen(["node", str(npm_client), url, str(out)], stdout=subprocess.PIPE,
                                stderr=subprocess.PIPE, text=True)
        assert proc.stdout is not None
        line = proc.stdout.readline()
        assert line.startswith("subscribed 4 protocol=foxglove.websocket.v1"), (
            line + proc.stderr.read() if proc.stderr else line)
        time.sleep(0.5)  # the subscriptions reach the server before the first cycle
        run_in_process(cfg, sc, SECONDS, telemetry=sink, progress=real_time_pace())
    finally:
        sink.close()  # the server closes the connection: the client writes what it got
        if proc is not None:
            proc.wait(60)
    assert proc.returncode == 0, proc.stderr.read() if proc.stderr else ""
    live = json.loads(out.read_text())
    rec_channels, rec_messages = recording(mcap)
    assert {ch["topic"]: {k: ch[k] for k in ("encoding", "schemaName", "schemaEncoding",
                                              "schema")}
            for ch in live["channels"]} == rec_channels
    assert live["serverInfo"]["name"] == "tdarc-hil ccub"
    factory = DecoderFactory()
    counts = Counter({topic: len(msgs) for topic, msgs in live["got"].items()})
    for k, (topic, msgs) in enumerate(live["got"].items(), start=1):
        recorded = dict(rec_messages[topic])
        ch = rec_channels[topic]
        decode = factory.decoder_for(ch["encoding"], Schema(
            id=k, name=ch["schemaName"], encoding=ch["schemaEncoding"],
            data=ch["schema"].encode()))
        for t, data_b64, decoded in msgs:
            data = base64.b64decode(data_b64)
            assert recorded.get(int(t)) == data, f"{topic} at {t}: not the recording's"
            if decode is not None:  # CDR
                _same(decode(data), decoded, topic)
            else:
                assert decoded == json.loads(data), topic
    cycles = round(SECONDS / cfg.period_s)
    assert len(rec_messages["/tdarc/ccub/cycle"]) == cycles
    # paced to real time, as a live run goes, this client keeps up (the server drops the
    # oldest messages of one more than a second behind)
    assert counts["/tdarc/ccub/cycle"] >= 0.9 * cycles, counts
    changes = [DaemonState(m[2]["state"]).name
               for m in live["got"]["/tdarc/ccub/state_changes"]]
    assert changes == ["ARMED", "RUNNING", "DISARMED"], changes
    assert counts["/tdarc/ccub/status"] >= 1, counts
