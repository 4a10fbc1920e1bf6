"""Telemetry: the shared-memory ring, the worker process, Zenoh delivery, safe defaults.

Real Zenoh sessions on 127.0.0.1 with scouting off and free ports; real worker processes.
"""

from __future__ import annotations

import json
import math
import os
import signal
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import zenoh

from tdarc_hil.base.errors import RingError, TelemetryError
from tdarc_hil.loop.daemon import CycleSample, DaemonState
from tdarc_hil.model.config import RobotConfig
from tdarc_hil.model.scenario import Scenario
from tdarc_hil.service.inprocess import run_in_process
from tdarc_hil.telemetry.contract import SCHEMA_GAINS, SCHEMA_LOOP, SCHEMA_STATE, SCHEMA_STATUS
from tdarc_hil.telemetry.recording import read_run
from tdarc_hil.telemetry.shm import ShmRing
from tdarc_hil.telemetry.sink import (
    TelemetryOptions,
    TelemetrySink,
    free_loopback_port,
    zenoh_config,
)
from tests.helpers.robot import scenario, shipped_robot

LEGS = ("right", "left")


@pytest.fixture(scope="module")
def robot() -> tuple[RobotConfig, Scenario]:
    return shipped_robot(), scenario()


class Collector:
    """A user's subscriber: everything on tdarc/**, by key, decoded."""

    def __init__(self, port: int, *, delay_s: float = 0.0, host: str = "127.0.0.1"):
        self.delay_s = delay_s
        self.closing = threading.Event()
        self.by_key: dict[str, list[dict[str, Any]]] = {}
        self.raw_by_key: dict[str, list[bytes]] = {}
        self.lock = threading.Lock()
        self.session = zenoh.open(zenoh_config(mode="client",
                                               connect=[f"tcp/{host}:{port}"]))
        self.sub = self.session.declare_subscriber("tdarc/**", self._on)

    def _on(self, sample: Any) -> None:
        raw = sample.payload.to_bytes()
        msg = json.loads(raw)
        with self.lock:
            self.by_key.setdefault(str(sample.key_expr), []).append(msg)
            self.raw_by_key.setdefault(str(sample.key_expr), []).append(raw)
        if self.delay_s:
            self.closing.wait(self.delay_s)  # slow, until the test is done with it

    def get(self, key: str) -> list[dict[str, Any]]:
        with self.lock:
            return list(self.by_key.get(key, []))

    def raw(self, key: str) -> list[bytes]:
        """The payloads as they arrived."""
        with self.lock:
            return list(self.raw_by_key.get(key, []))

    def wait_for(self, key: str, timeout_s: float = 10.0) -> None:
        deadline = time.monotonic() + timeout_s
        while not self.get(key):
            assert time.monotonic() < deadline, f"nothing on {key} within {timeout_s} s"
            time.sleep(0.02)

    def close(self) -> None:
        self.closing.set()
        self.sub.undeclare()  # type: ignore[no-untyped-call]
        self.session.close()  # type: ignore[no-untyped-call]


@pytest.fixture
def port() -> int:
    return free_loopback_port()


def _samples(col: Collector, key: str) -> list[list[Any]]:
    return [row for msg in col.get(key) for row in msg["samples"]]


# -- the ring ---------------------------------------------------------------------------------

RING_DTYPE = np.dtype([("seq", "<u8"), ("x", "<f8")])


def test_ring_keeps_order_across_the_wrap_and_drops_when_full() -> None:
    with ShmRing(RING_DTYPE, 8) as prod:
        cons = ShmRing(RING_DTYPE, name=prod.name)
        try:
            got: list[float] = []
            for i in range(20):
                assert prod.push((0, float(i)))
                if i % 3 == 2:
                    got += cons.pop(100)["x"].tolist()
            got += cons.pop(100)["x"].tolist()
            assert got == [float(i) for i in range(20)]
            for i in range(10):  # nobody reads: 8 fit, 2 are refused and counted
                prod.push((0, float(i)))
            assert (prod.pending(), prod.dropped) == (8, 2)
            assert cons.pop(3)["seq"].tolist() == [20, 21, 22]
        finally:
            cons.close()


def test_ring_refuses_a_bad_capacity_and_a_mismatched_segment() -> None:
    with pytest.raises(RingError, match="power of two"):
        ShmRing(RING_DTYPE, 12)
    wrong = r"not a ring of 24-byte records \(record size 16\)"
    with ShmRing(RING_DTYPE, 8) as prod, pytest.raises(RingError, match=wrong):
        ShmRing(np.dtype([("seq", "<u8"), ("x", "<f8"), ("y", "<f8")]), name=prod.name)
    with pytest.raises(RingError, match="does not exist"):
        ShmRing(RING_DTYPE, name="tdarc-no-such-ring")


def test_options_are_checked() -> None:
    with pytest.raises(TelemetryError, match="batch_cycles = 0"):
        TelemetryOptions(batch_cycles=0)
    with pytest.raises(TelemetryError, match="flush_s = 2"):
        TelemetryOptions(flush_s=2)
    with pytest.raises(TelemetryError, match="ring_cycles = 1000"):
        TelemetryOptions(ring_cycles=1000)


# -- the worker over Zenoh ----------------------------------------------------------------------

@pytest.fixture
def started(robot: tuple[RobotConfig, Scenario], port: int,
            tmp_path: Path) -> Iterator[tuple[TelemetrySink, Collector]]:
    """A started sink (publishing on ``port``, recording) and a subscriber that hears it."""
    cfg, sc = robot
    sink = TelemetrySink.start(cfg, sc, TelemetryOptions.for_port(
        port, record_path=tmp_path / "run.mcap"), lockstep=True)
    col = None
    try:
        col = Collector(port)
        col.wait_for("tdarc/ccub/status")  # connected: the worker publishes status at 2 Hz
        yield sink, col
    finally:
        if col is not None:
            col.close()
        sink.close()


def test_every_control_sample_reaches_a_subscriber_in_order(
        robot: tuple[RobotConfig, Scenario],
        started: tuple[TelemetrySink, Collector]) -> None:
    cfg, sc = robot
    sink, col = started
    run = run_in_process(cfg, sc, 1.5, telemetry=sink)
    n = run.daemon.cycle
    assert n == 1500 and run.telemetry["ring_dropped"] == 0
    deadline = time.monotonic() + 5.0
    while (len(_samples(col, "tdarc/ccub/left/gains")) < n and time.monotonic() < deadline):
        time.sleep(0.05)
    for leg in LEGS:
        for kind, schema in (("state", SCHEMA_STATE), ("gains", SCHEMA_GAINS)):
            key = f"tdarc/ccub/{leg}/{kind}"
            msgs = col.get(key)
            assert {m["schema"] for m in msgs} == {schema}
            cycles = [row[0] for row in _samples(col, key)]
            assert cycles == list(range(n)), f"{key}: {len(cycles)} samples of {n}"
            assert max(len(m["samples"]) for m in msgs) == 20  # batched
    state = col.get("tdarc/ccub/right/state")[-1]
    assert state["fields"] == ["cycle", "t_ns", "q_rad", "dq_rad_s", "q_d_rad", "dq_d_rad_s",
                               "e_rad", "tau_nm"]
    assert state["joints"] == ["r_hip_pitch", "r_knee", "r_ankle_pitch"]
    row = state["samples"][-1]
    np.testing.assert_allclose(row[6], np.subtract(row[4], row[2]))  # e = q_d - q
    # the recorder and the subscriber saw the same torques
    np.testing.assert_array_equal(row[7], run.recorder.view("tau")[row[0], :3])
    loop = col.get("tdarc/ccub/loop")[-1]
    assert loop["schema"] == SCHEMA_LOOP and loop["telemetry"]["ring_dropped"] == 0
    status = col.get("tdarc/ccub/status")[-1]
    assert status["schema"] == SCHEMA_STATUS and status["state"] == "DISARMED"
    assert [c["state"] for c in status["state_changes"]] == ["ARMED", "RUNNING", "DISARMED"]
    assert status["legs"]["right"]["counters"]["state_frames"] == 3 * n


def test_every_state_change_has_a_status_of_its_own_cycle_when_the_worker_is_behind(
        robot: tuple[RobotConfig, Scenario],
        started: tuple[TelemetrySink, Collector]) -> None:
    """The worker reads, at one wake-up, every event and up to 4096 cycles the loop wrote
    since the last one; behind (still starting, or stopped), a status built after them said
    the state of the last cycle read, thousands of cycles after the changes, and no status
    of cycles 0 and 1 ever arrived. Each state change is now published as of its cycle."""
    cfg, sc = robot
    sink, col = started
    pid = sink.pid
    assert pid is not None
    os.kill(pid, signal.SIGSTOP)  # behind: the loop's first 2000 cycles wait in the ring
    stopped = [True]

    def resume(done_s: float, total_s: float) -> None:
        if stopped[0] and done_s >= 2.0:
            os.kill(pid, signal.SIGCONT)
            stopped[0] = False

    try:
        run = run_in_process(cfg, sc, 3.0, telemetry=sink, progress=resume)
    finally:
        if stopped[0]:
            os.kill(pid, signal.SIGCONT)
    assert run.daemon.cycle == 3000
    deadline = time.monotonic() + 5.0
    while (not any(m["state"] == "DISARMED" and m["cycle"] == 3000
                   for m in col.get("tdarc/ccub/status")) and time.monotonic() < deadline):
        time.sleep(0.05)
    at = [(m["cycle"], m["state"]) for m in col.get("tdarc/ccub/status")
          if m["cycle"] is not None]
    assert at[:2] == [(0, "ARMED"), (1, "RUNNING")], at
    assert (3000, "DISARMED") in at, at
    first = next(m for m in col.get("tdarc/ccub/status") if m["cycle"] == 0)
    assert [c["cycle"] for c in first["state_changes"]] == [0]


def test_values_that_are_not_finite_reach_a_subscriber_as_null(
        started: tuple[TelemetrySink, Collector]) -> None:
    sink, col = started
    nan, inf = math.nan, math.inf
    for k in range(3):
        gains = np.zeros((2, 6))
        gains[0, 2] = inf
        sink.on_cycle(CycleSample(
            cycle=k, t_ns=k * 1_000_000, state=DaemonState.RUNNING, q=np.full(6, 0.5),
            q_d=np.full(6, 0.5), dq=np.zeros(6), dq_d=np.zeros(6),
            tau=np.array([nan, -inf, 1.5, 0.0, 0.0, 0.0]), gains=gains,
            lateness_ns=0, compute_ns=0, end_to_end_ns=0))
    deadline = time.monotonic() + 10.0
    while (len(_samples(col, "tdarc/ccub/right/gains")) < 3 and time.monotonic() < deadline):
        time.sleep(0.05)
    # a strict JSON parser reads them (no NaN or Infinity token in the payload)
    raw = col.raw("tdarc/ccub/right/state")[-1]
    assert b"NaN" not in raw and b"Infinity" not in raw
    rows = _samples(col, "tdarc/ccub/right/state")
    assert [row[0] for row in rows] == [0, 1, 2]
    assert rows[0][7] == [None, None, 1.5]  # tau of the right leg's three joints
    assert _samples(col, "tdarc/ccub/right/gains")[0][2:] == [0.0, 0.0, None, 0.0, 0.0, 0.0]


def test_a_slow_subscriber_does_not_stall_the_loop_or_the_worker(
        robot: tuple[RobotConfig, Scenario], port: int) -> None:
    cfg, sc = robot
    sink = TelemetrySink.start(cfg, sc, TelemetryOptions.for_port(port), lockstep=True)
    col = Collector(port, delay_s=0.05)  # 50 ms per message: 20 messages/s at best
    try:
        col.wait_for("tdarc/ccub/status")
        t0 = time.monotonic()
        run = run_in_process(cfg, sc, 1.5, telemetry=sink)
        wall = time.monotonic() - t0
    finally:
        col.close()
    assert run.daemon.cycle == 1500
    assert run.telemetry["cycles_read"] == 1500 and run.telemetry["ring_dropped"] == 0
    assert run.telemetry["zenoh_puts"] > 300  # published at full rate, whatever was taken
    assert wall < 15.0


def test_a_stalled_worker_costs_samples_not_cycles(
        robot: tuple[RobotConfig, Scenario], tmp_path: Path) -> None:
    cfg, sc = robot
    path = tmp_path / "run.mcap"
    sink = TelemetrySink.start(cfg, sc, TelemetryOptions(publish=False, record_path=path,
                                                         ring_cycles=256), lockstep=True)
    pid = sink.pid
    assert pid is not None
    os.kill(pid, signal.SIGSTOP)  # the worker stops reading: the 256-cycle ring fills up
    stopped = [True]

    def resume_near_the_end(done_s: float, total_s: float) -> None:
        if stopped[0] and done_s >= 0.99 * total_s:
            os.kill(pid, signal.SIGCONT)
            stopped[0] = False

    try:
        run = run_in_process(cfg, sc, 1.0, telemetry=sink, progress=resume_near_the_end)
    finally:
        if stopped[0]:
            os.kill(pid, signal.SIGCONT)
    assert run.daemon.cycle == 1000
    assert sink.written + sink.dropped == 1000 and sink.dropped >= 700
    rec = read_run(path)
    assert rec.recorder.n == sink.written
    assert rec.cycles.tolist()[:256] == list(range(256))
    assert f"{sink.dropped} cycles were dropped by the telemetry ring" in rec.lost


def test_a_killed_worker_is_reported_and_the_loop_carries_on(
        robot: tuple[RobotConfig, Scenario], tmp_path: Path,
        caplog: pytest.LogCaptureFixture) -> None:
    cfg, sc = robot
    path = tmp_path / "run.mcap"
    sink = TelemetrySink.start(cfg, sc, TelemetryOptions(publish=False, record_path=path,
                                                         flush_s=0.2), lockstep=True)
    pid = sink.pid
    assert pid is not None
    killed = [False]

    def kill_at_40_percent(done_s: float, total_s: float) -> None:
        if not killed[0] and done_s >= 0.4 * total_s:
            os.kill(pid, signal.SIGKILL)
            killed[0] = True

    run = run_in_process(cfg, sc, 3.0, telemetry=sink, progress=kill_at_40_percent)
    assert run.daemon.cycle == 3000 and run.daemon.fault is None
    st = run.telemetry["sink"]
    assert st["worker_alive"] is False and st["cycles_written"] < 3000
    assert "telemetry worker pid" in caplog.text and "died" in caplog.text
    t0 = time.monotonic()
    rec = read_run(path)
    assert time.monotonic() - t0 < 5.0
    assert not rec.complete and "truncated" in rec.lost
    assert 0 < rec.recorder.n < 3000
    assert rec.cycles.tolist() == list(range(rec.recorder.n))  # a prefix, nothing in between


def test_a_bad_zenoh_config_fails_at_start(robot: tuple[RobotConfig, Scenario],
                                           tmp_path: Path) -> None:
    cfg, sc = robot
    bad = tmp_path / "zenoh.json5"
    bad.write_text("{ mode: 'nonsense' }")
    with pytest.raises(TelemetryError, match="telemetry worker failed to start"):
        TelemetrySink.start(cfg, sc, TelemetryOptions(zenoh_config=bad), lockstep=True)



def test_a_lockstep_run_starts_before_its_worker_and_records_every_cycle(
        robot: tuple[RobotConfig, Scenario], tmp_path: Path) -> None:
    """A lock-step run does not wait for its worker (``start(wait=False)``, as
    ``run_in_process`` starts it): the first cycles wait in the ring, and a ring that fills
    before the worker is ready makes the loop wait for it instead of dropping cycles."""
    cfg, sc = robot
    path = tmp_path / "run.mcap"
    sink = TelemetrySink.start(cfg, sc, TelemetryOptions(publish=False, record_path=path,
                                                         ring_cycles=1024),
                               lockstep=True, wait=False)
    pid = sink.pid
    assert pid is not None
    os.kill(pid, signal.SIGSTOP)  # still starting: it cannot read the 1024-cycle ring

    def resume_once_the_loop_waits() -> None:
        seen, since, give_up = -1, time.monotonic(), time.monotonic() + 60.0
        # the ring full and nothing written for a while: the loop waits (or drops)
        while (seen < 1024 or time.monotonic() - since < 0.3) and time.monotonic() < give_up:
            if sink.written != seen:
                seen, since = sink.written, time.monotonic()
            time.sleep(0.01)
        os.kill(pid, signal.SIGCONT)

    resumer = threading.Thread(target=resume_once_the_loop_waits)
    resumer.start()
    try:
        run = run_in_process(cfg, sc, 2.0, telemetry=sink)
    finally:
        resumer.join()
    assert run.daemon.cycle == 2000
    assert sink.dropped == 0 and sink.written == 2000
    rec = read_run(path)
    assert rec.complete and rec.lost == ""
    assert rec.cycles.tolist() == list(range(2000))
    assert np.array_equal(rec.recorder.view("t_s"), run.recorder.view("t_s"))


@pytest.mark.parametrize("seconds", [0.01, 120.0])
def test_a_lockstep_run_whose_worker_fails_to_start_stops_with_its_error(
        robot: tuple[RobotConfig, Scenario], tmp_path: Path, seconds: float) -> None:
    """A run shorter than the worker's start-up raises its error at the end; a long one
    as soon as the worker has failed, before the run's end."""
    cfg, sc = robot
    bad = tmp_path / "zenoh.json5"
    bad.write_text("{ mode: 'nonsense' }")
    ended: list[int] = []
    with pytest.raises(TelemetryError, match="telemetry worker failed to start"):
        run_in_process(cfg, sc, seconds, telemetry=TelemetryOptions(zenoh_config=bad),
                       on_end=lambda rec: ended.append(rec.n))
    assert ended == ([] if seconds > 100 else [10])


# -- safe defaults ------------------------------------------------------------------------------

def _sockets(pid: int) -> dict[str, list[tuple[str, str]]]:
    """The worker's sockets by /proc/net table: (local address, state) in kernel hex."""
    inodes = set()
    for fd in os.listdir(f"/proc/{pid}/fd"):
        try:
            target = os.readlink(f"/proc/{pid}/fd/{fd}")
        except OSError:
            continue
        if target.startswith("socket:["):
            inodes.add(target[8:-1])
    out: dict[str, list[tuple[str, str]]] = {}
    for table in ("tcp", "tcp6", "udp", "udp6"):
        with open(f"/proc/{pid}/net/{table}") as f:
            rows = [line.split() for line in f.readlines()[1:]]
        out[table] = [(r[1], r[3]) for r in rows if r[9] in inodes]
    return out


def test_default_config_listens_on_loopback_only_without_scouting(
        robot: tuple[RobotConfig, Scenario], port: int) -> None:
    cfg, sc = robot
    with TelemetrySink.start(cfg, sc, TelemetryOptions.for_port(port), lockstep=True) as sink:
        assert sink.pid is not None
        socks = _sockets(sink.pid)
        listening = [addr for addr, st in socks["tcp"] + socks["tcp6"] if st == "0A"]
        assert listening == [f"0100007F:{port:04X}"]  # 127.0.0.1:port, nothing else
        assert socks["udp"] == [] and socks["udp6"] == []  # no multicast scouting
        # bound to 127.0.0.1 exactly: another loopback address is refused
        with pytest.raises(zenoh.ZError):
            zenoh.open(zenoh_config(mode="client", connect=[f"tcp/127.0.0.2:{port}"]))
        col = Collector(port)
        try:
            col.wait_for("tdarc/ccub/status")
        finally:
            col.close()


def test_forged_publications_on_the_daemons_keys_never_reach_a_subscriber(
        robot: tuple[RobotConfig, Scenario], port: int) -> None:
    cfg, sc = robot
    with TelemetrySink.start(cfg, sc, TelemetryOptions.for_port(port), lockstep=True):
        col = Collector(port)
        forger = zenoh.open(zenoh_config(mode="client", connect=[f"tcp/127.0.0.1:{port}"]))
        try:
            col.wait_for("tdarc/ccub/status")  # the daemon's own publications get through
            forged = json.dumps({"schema": SCHEMA_STATUS, "state": "RUNNING", "forged": True})
            for _ in range(50):
                forger.put("tdarc/ccub/status", forged)
                forger.put("tdarc/ccub/right/state", forged)
                forger.put("tdarc/ccub/new/key", forged)
                forger.put("tdarc/elsewhere/status", forged)  # not the daemon's: passes
                time.sleep(0.002)
            col.wait_for("tdarc/elsewhere/status")  # the forger's session does work...
            ours = [k for k in col.by_key if k.startswith("tdarc/ccub/")]
            # ...but nothing it put on the daemon's keys was routed to the subscriber
            assert not any(m.get("forged") for k in ours for m in col.get(k))
            assert "tdarc/ccub/new/key" not in col.by_key
        finally:
            forger.close()  # type: ignore[no-untyped-call]
            col.close()


def test_nothing_received_over_zenoh_changes_a_torque(
        robot: tuple[RobotConfig, Scenario], port: int) -> None:
    cfg, sc = robot
    baseline = run_in_process(cfg, sc, 1.0).recorder.view("tau").copy()
    sink = TelemetrySink.start(cfg, sc, TelemetryOptions.for_port(port), lockstep=True)
    session = zenoh.open(zenoh_config(mode="client", connect=[f"tcp/127.0.0.1:{port}"]))
    stop = threading.Event()
    keys = ["tdarc/ccub/right/state", "tdarc/ccub/status", "tdarc/ccub/right/cmd",
            "tdarc/ccub/arm", "tdarc/**"]

    def spam() -> None:
        payload = json.dumps({"schema": SCHEMA_STATE, "tau_nm": [40.0] * 3, "command": "arm"})
        while not stop.is_set():
            for key in keys[:-1]:
                session.put(key, payload)
            time.sleep(0.001)

    spammer = threading.Thread(target=spam)
    spammer.start()
    try:
        attacked = run_in_process(cfg, sc, 1.0, telemetry=sink)
    finally:
        stop.set()
        spammer.join()
        session.close()  # type: ignore[no-untyped-call]
    np.testing.assert_array_equal(attacked.recorder.view("tau"), baseline)
    assert attacked.daemon.cycle == 1000
