"""Bus and process faults over real SocketCAN, as the daemon sees them: ENOBUFS bursts, error
frames and bus-off, a flood of unrelated ids, SIGSTOP past the boards' watchdog, and a restart
after a crash with the boards latched.

``tdarc-hil run`` and ``sim-joints`` run as separate processes on vcan0/vcan1, inside User-Mode
Linux where the kernel has no CAN (``python -m harness.vcan -- tests/vcan/test_reliability.py
-s``).
Nothing here asserts wall-clock timing: states, fault reasons and counters only, with generous
timeouts; the figures are printed (``-s``) and collected in ``docs/reliability.md``.
"""

from __future__ import annotations

import contextlib
import json
import os
import re
import signal
import socket
import struct
import subprocess
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from drivers.bus import (
    CAN_ERR_BUSOFF,
    CAN_ERR_CRTL,
    CAN_ERR_CRTL_RX_PASSIVE,
    CAN_ERR_FLAG,
    CAN_ERR_RESTARTED,
)
from tdarc_hil.service.ctlsocket import request
from tests.helpers.configs import IN_UML, WATCHDOG_S, relaxed_config
from tests.helpers.vcan import VCAN0, Proc, Procs, wait_running, wait_state

pytestmark = [pytest.mark.vcan, pytest.mark.slow, pytest.mark.timeout(900)]

# struct can_frame: | can_id u32 (host order, with flags) | len u8 | 3 pad | data[8] |
_CAN_FRAME = struct.Struct("=IB3x8s")


def need_root(what: str) -> None:
    if os.geteuid() != 0:
        pytest.skip(f"{what} needs root (it does inside User-Mode Linux)")


def config(tmp_path: Path, *, stale_s: float | None = None,
           watchdog_s: float | None = None) -> Path:
    """The relaxed config of the e2e tests, with the staleness limit and the boards' watchdog
    set in seconds where a test needs them apart."""
    path = relaxed_config(tmp_path)
    text = path.read_text()
    period_s = float(re.search(r"period_s = ([0-9.]+)", text)[1])  # type: ignore[index]
    if stale_s is not None:
        text = re.sub(r"stale_periods = \d+", f"stale_periods = {round(stale_s / period_s)}",
                      text)
    if watchdog_s is not None:
        text = re.sub(r"watchdog_s = [0-9.]+", f"watchdog_s = {watchdog_s}", text)
    path.write_text(text)
    return path


def period_of(cfg: Path) -> float:
    return float(re.search(r"period_s = ([0-9.]+)", cfg.read_text())[1])  # type: ignore[index]


def until(sock: Path, state: str, timeout_s: float) -> dict[str, Any]:
    """The daemon's status once it is in ``state`` (the test fails after ``timeout_s``)."""
    st: dict[str, Any] = wait_state(sock, state, timeout_s)
    return st


def status(sock: Path) -> dict[str, Any]:
    return request(sock, "status")


def counters(st: dict[str, Any], leg: str) -> dict[str, int]:
    return dict(st["legs"][leg]["counters"])


def send_raw(channel: str, can_id: int, data: bytes = b"") -> None:
    """One frame from a raw socket of the test's own (error frames too: CAN_ERR_FLAG set)."""
    with socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW) as s:
        s.bind((channel,))
        s.send(_CAN_FRAME.pack(can_id, len(data), data.ljust(8, b"\0")))


def link_packets(channel: str) -> int:
    """Frames the interface carried so far (vcan loops every frame back: rx == tx)."""
    return int(Path(f"/sys/class/net/{channel}/statistics/tx_packets").read_text())


def stop(daemon: Proc, summary: Path) -> dict[str, Any]:
    daemon.popen.send_signal(signal.SIGTERM)
    assert daemon.wait(60) == 0, daemon.text()
    result: dict[str, Any] = json.loads(summary.read_text())
    return result


def assert_schedule_followed_the_clock(s: dict[str, Any]) -> None:
    """Every period is a cycle that ran or one the schedule skipped; no burst, no drift."""
    if s["lateness"]["count"] < 10_000:  # the lateness window holds the last 10,000 cycles
        assert s["cycle"] == s["lateness"]["count"] + s["skipped_periods"], s


def start(procs: Procs, cfg: Path, tmp_path: Path, *extra: str) -> tuple[Proc, Path, Path]:
    procs.emulator("--config", str(cfg))
    sock, summary = tmp_path / "ctl.sock", tmp_path / "summary.json"
    daemon = procs.daemon("--config", str(cfg), "--arm", "--control-socket", str(sock),
                          "--summary", str(summary), *extra)
    wait_running(daemon)
    return daemon, sock, summary


# -- (a) ENOBUFS bursts ------------------------------------------------------------------------


@contextlib.contextmanager
def tx_queue_refusing(channel: str) -> Iterator[None]:
    """Every send on ``channel`` fails with ENOBUFS, as on a CAN controller whose queue is full.

    vcan has no queue of its own (``noqueue``: ``txqueuelen 1`` changes nothing, a flood never
    fills it); a pfifo qdisc of limit 0 drops every frame, and the kernel returns ENOBUFS.
    """
    subprocess.run(["tc", "qdisc", "replace", "dev", channel, "root", "pfifo", "limit", "0"],
                   check=True)
    try:
        yield
    finally:
        subprocess.run(["tc", "qdisc", "del", "dev", channel, "root"], check=True)


def test_enobufs_bursts_are_counted_short_ones_ride_through_long_ones_fault_for_good(
    procs: Procs, tmp_path: Path
) -> None:
    need_root("tc qdisc")
    # the staleness limit (0.95 s) and the boards' watchdog (1 s, the config's maximum) far
    # from the short burst: its two `tc` calls alone take a few hundred ms inside UML
    stale_s = 0.95
    cfg = config(tmp_path, stale_s=stale_s, watchdog_s=1.0)
    for attempt in (1, 2):
        daemon, sock, summary = start(procs, cfg, tmp_path)
        before = status(sock)
        with tx_queue_refusing(VCAN0):
            time.sleep(0.05)
        time.sleep(0.5)
        after = status(sock)
        right, left = counters(after, "right"), counters(after, "left")
        refused = right["tx_failed"] - counters(before, "right")["tx_failed"]
        print(f"\nshort ENOBUFS burst on {VCAN0}: {refused} sends refused,"
              f" {right['missed_replies'] - counters(before, 'right')['missed_replies']}"
              " replies missed, state", after["state"])
        if after["state"] == "RUNNING" and after["fault"] is None:
            break
        # what the emulator says of its own stalls (its dropped time) goes with the failure:
        # a single-CPU guest that the host stalls can starve the emulator, which faults the
        # run, burst or not (until MuJoCo's profiling clock was stopped, a system call per
        # reading here, it dropped 10 s of every 15 s: docs/reliability.md). Only then, and
        # once, the run is made again; a fault with the emulator on time fails
        emulator = next(proc for proc in reversed(procs.procs) if proc.name == "sim-joints")
        emulator.popen.send_signal(signal.SIGTERM)
        emulator.wait(30)
        stopped = re.findall(r".*emulator stopped.*", emulator.text())
        dropped = [float(x) for x in re.findall(r"\(([0-9.]+) s dropped\)", emulator.text())]
        if attempt == 1 and dropped and dropped[-1] >= stale_s:
            print(f"the emulator was starved ({stopped}): the run is made again")
            daemon.popen.send_signal(signal.SIGTERM)
            daemon.wait(60)
            continue
        pytest.fail(f"the short burst ({refused} sends refused) left the run {after['state']}:"
                    f" {after['fault']}; the daemon's worst late cycle"
                    f" {after['late_cycles']['worst']}; {stopped}")
    assert refused > 0
    assert after["legs"]["right"]["bus"]["tx_dropped"] >= refused  # the bus counts them too
    assert left["tx_failed"] == counters(before, "left")["tx_failed"]  # the other bus is fine
    assert right["held_cycles"] > counters(before, "right")["held_cycles"]

    with tx_queue_refusing(VCAN0):  # longer than the staleness limit and the watchdog
        faulted = until(sock, "FAULT", 30)
    fault = faulted["fault"]
    assert isinstance(fault, dict) and fault["reason"] == "STALE_FEEDBACK", faulted
    assert re.match(r"joint 'r_\w+' feedback stale: .* on " + VCAN0 + r" silent\?\)$",
                    fault["message"]), fault
    time.sleep(1.0)  # the queue accepts frames again: still faulted, nothing re-enabled
    assert status(sock)["state"] == "FAULT"
    s = stop(daemon, summary)
    assert [c["state"] for c in s["state_changes"]][-1] == "FAULT"
    assert s["faults"][0]["reason"] == "STALE_FEEDBACK" and len(s["faults"]) == 1
    assert_schedule_followed_the_clock(s)
    print(f"after the long burst: {s['legs']['right']['counters']}")


# -- (b) error frames and bus-off --------------------------------------------------------------


def test_error_frames_are_counted_and_bus_off_faults_naming_the_bus_for_good(
    procs: Procs, tmp_path: Path
) -> None:
    """vcan delivers error frames (CAN_ERR_FLAG) sent from a raw socket to every socket with
    CAN_RAW_ERR_FILTER, as a real controller's driver would: error-passive is counted and
    survived, bus-off is a BUS_ERROR fault, and the controller's restart does not undo it."""
    cfg = config(tmp_path)
    daemon, sock, summary = start(procs, cfg, tmp_path)
    passive = bytes([0, CAN_ERR_CRTL_RX_PASSIVE, 0, 0, 0, 0, 0, 0])
    send_raw(VCAN0, CAN_ERR_FLAG | CAN_ERR_CRTL, passive)
    time.sleep(0.5)
    st = status(sock)
    assert st["state"] == "RUNNING", st
    assert st["legs"]["right"]["bus"]["state"] == "ERROR_PASSIVE"
    assert st["legs"]["right"]["bus"]["error_frames"] == 1
    assert st["legs"]["left"]["bus"]["state"] == "ERROR_ACTIVE"

    send_raw(VCAN0, CAN_ERR_FLAG | CAN_ERR_BUSOFF, bytes(8))
    st = until(sock, "FAULT", 10)
    fault = st["fault"]
    assert isinstance(fault, dict) and fault["reason"] == "BUS_ERROR", st
    assert fault["message"] == f"leg 'right': {VCAN0} is bus-off"
    send_raw(VCAN0, CAN_ERR_FLAG | CAN_ERR_RESTARTED, bytes(8))
    time.sleep(1.0)
    st = status(sock)
    assert st["legs"]["right"]["bus"]["state"] == "ERROR_ACTIVE"  # the controller restarted
    assert st["state"] == "FAULT"  # ... the daemon stays faulted until an explicit clear
    s = stop(daemon, summary)
    assert [f["reason"] for f in s["faults"]] == ["BUS_ERROR"]
    assert f"bus {VCAN0}: {VCAN0} is bus-off" in daemon.text()
    assert_schedule_followed_the_clock(s)


# -- (d) a flood of unrelated ids ----------------------------------------------------------------


#: cangen's gap between bursts (ms) and the frames of a burst, per generator unit: natively
#: about 8,000 frames/s in all; inside UML a tenth of it (see the test).
GAP_MS, BURST = ("10", 1) if IN_UML else ("1", 1)


def test_a_flood_of_unrelated_ids_is_filtered_by_the_kernel_and_changes_nothing(
    procs: Procs, tmp_path: Path
) -> None:
    cfg = config(tmp_path)
    daemon, sock, summary = start(procs, cfg, tmp_path)
    quiet = status(sock)
    time.sleep(3.0)  # the same time without a flood, for comparison
    before, frames0 = status(sock), link_packets(VCAN0)
    # about what a 1 Mbit/s bus can carry (7,400-9,000 8-byte frames/s; vcan itself has no
    # limit, and a busy-looping cangen -g 0 would measure the single guest CPU instead). Inside
    # UML every frame costs the guest's one CPU tens of microseconds in the kernel for each
    # socket on the bus, so there the flood is a tenth of that (about 800 frames/s) of
    floods = [
        # a fixed 11-bit id no board uses (0x7A0: a heartbeat of node 160), 8 data bytes
        procs.start("cangen-7a0", "cangen", VCAN0, "-g", GAP_MS, "-c", str(4 * BURST), "-I",
                    "7A0", "-L", "8", "-D", "r"),
        # random 29-bit ids, random lengths and payloads
        procs.start("cangen-eff", "cangen", VCAN0, "-g", GAP_MS, "-c", str(2 * BURST), "-e",
                    "-I", "r", "-L", "r", "-D", "r"),
        # remote frames (RTR) with random 11-bit ids, the protocol's among them
        procs.start("cangen-rtr", "cangen", VCAN0, "-g", GAP_MS, "-c", str(2 * BURST), "-R",
                    "-I", "r"),
    ]
    time.sleep(3.0)
    for flood in floods:
        os.killpg(flood.popen.pid, signal.SIGKILL)
        flood.popen.wait()
    flooded = link_packets(VCAN0) - frames0
    time.sleep(0.5)
    after = status(sock)
    c0, c1 = counters(before, "right"), counters(after, "right")
    delta = {k: c1[k] - c0[k] for k in c1}
    baseline = {k: c0[k] - v for k, v in counters(quiet, "right").items()}
    print(f"\nno flood, 3 s: right-leg counters {baseline}; cycles"
          f" {before['cycle'] - quiet['cycle']}, overruns {before['overruns'] - quiet['overruns']}")
    print(f"flood on {VCAN0}: {flooded} frames on the bus in 3 s; daemon's right-leg counters"
          f" meanwhile {delta}; cycles {after['cycle'] - before['cycle']},"
          f" overruns {after['overruns'] - before['overruns']}")
    assert flooded > (1_500 if IN_UML else 3_000)  # it was a flood
    # nothing of it reached the daemon: kernel filters (RTR and EFF excluded by the masks)
    assert delta["unexpected_frames"] == 0 and delta["decode_errors"] == 0
    assert delta["state_frames"] > 0  # the boards' frames still did
    s = stop(daemon, summary)
    assert_schedule_followed_the_clock(s)
    if IN_UML:
        # the single-CPU guest stalls the emulator for a second at times, flood or not
        # (seen in the quiet window too): that is stale feedback, safely latched. The same
        # stall of the emulator's process alone can outlast the boards' watchdog while the
        # daemon's loop goes on (once, at host load 1: the daemon's worst delay 64 ms against
        # the 250 ms watchdog, 308 overruns in the quiet 3 s): the board's watchdog latching
        # is then the board's safe reaction to its own stall. Neither is a flood frame
        # reaching the daemon, which the counters above rule out; natively (below) the run
        # must go on untouched.
        allowed = {"STALE_FEEDBACK", "BOARD_WATCHDOG"}
        # a stall that leaves the hung legs on a held torque for tens of milliseconds lets a
        # joint truly run past its speed limit (16.2 rad/s against 10 + 5 once, load 4) or
        # its range (the knee at 0.181 rad against 0.05 + 0.1 once, load 3): every STATE
        # frame here is the emulator's own (no flood frame reached the daemon, asserted
        # above), so the daemon faulting on such a sample is the check working
        allowed.add("IMPLAUSIBLE_FEEDBACK")
        assert {f["reason"] for f in s["faults"]} <= allowed, (s["faults"], s["late_cycles"])
    else:
        assert after["state"] == "RUNNING" and after["fault"] is None, after
        assert s["faults"] == []


# -- processes: SIGSTOP past the watchdog, restart after a crash ----------------------------------


def test_sigstop_past_the_watchdog_latches_the_boards_and_faults_for_good_until_cleared(
    procs: Procs, tmp_path: Path
) -> None:
    cfg = config(tmp_path)
    period_s = period_of(cfg)
    daemon, sock, summary = start(procs, cfg, tmp_path)
    stopped_s = 6 * WATCHDOG_S  # past the boards' watchdog and the staleness limit alike
    os.killpg(daemon.popen.pid, signal.SIGSTOP)
    time.sleep(stopped_s)
    os.killpg(daemon.popen.pid, signal.SIGCONT)
    st = until(sock, "FAULT", 20)
    fault = st["fault"]
    assert isinstance(fault, dict) and fault["reason"] in ("BOARD_WATCHDOG", "STALE_FEEDBACK")
    assert st["skipped_periods"] >= 0.9 * stopped_s / period_s  # no burst of missed cycles
    time.sleep(1.0)
    st = status(sock)
    assert st["state"] == "FAULT"  # nothing brings it back by itself
    boards = {**st["legs"]["right"]["boards"], **st["legs"]["left"]["boards"]}
    assert set(boards.values()) == {"WATCHDOG_TIMEOUT"}, boards
    print(f"\nSIGSTOP {stopped_s:.2f} s: {fault['reason']}: {fault['message']};"
          f" {st['skipped_periods']} periods skipped")
    # the operator's way back: clear (CLEAR_FAULT to the boards), then arm
    assert request(sock, "clear")["ok"]
    wait_state(sock, "DISARMED", 10)
    reply = request(sock, "arm")
    deadline = time.monotonic() + 10
    while not reply["ok"] and time.monotonic() < deadline:  # until a fresh heartbeat says so
        time.sleep(0.2)
        reply = request(sock, "arm")
    assert reply["ok"], reply
    wait_state(sock, "RUNNING", 20)
    s = stop(daemon, summary)
    assert [c["state"] for c in s["state_changes"]] == [
        "ARMED", "RUNNING", "FAULT", "DISARMED", "ARMED", "RUNNING", "DISARMED"]


def test_a_restart_after_a_crash_comes_up_disarmed_and_arms_only_when_cleared_and_asked(
    procs: Procs, tmp_path: Path
) -> None:
    cfg = config(tmp_path)
    first, sock, _ = start(procs, cfg, tmp_path)
    os.killpg(first.popen.pid, signal.SIGKILL)
    first.popen.wait()
    time.sleep(5 * WATCHDOG_S + 0.3)  # every board latches its watchdog timeout
    summary = tmp_path / "summary-2.json"
    second = procs.daemon("--config", str(cfg), "--arm", "--control-socket", str(sock),
                          "--summary", str(summary))  # the same socket path: a stale file
    second.wait_for("every board heard")
    deadline = time.monotonic() + 10
    st = status(sock)
    while time.monotonic() < deadline and "UNHEARD" in json.dumps(st["legs"]):
        time.sleep(0.1)  # until a heartbeat of every board has come in
        st = status(sock)
    for _ in range(10):  # two seconds of --arm with latched boards
        st = status(sock)
        assert st["state"] == "DISARMED" and st["fault"] is None, st
        time.sleep(0.2)
    boards = {**st["legs"]["right"]["boards"], **st["legs"]["left"]["boards"]}
    assert set(boards.values()) == {"WATCHDOG_TIMEOUT"}, boards
    arm = request(sock, "arm")
    assert not arm["ok"] and str(arm["message"]).endswith("clear it first"), arm
    clear = request(sock, "clear")  # CLEAR_FAULT to the boards, the daemon DISARMED
    assert clear["ok"], clear
    deadline = time.monotonic() + 10
    while time.monotonic() < deadline:  # until a fresh heartbeat of every board says so
        st = status(sock)
        boards = {**st["legs"]["right"]["boards"], **st["legs"]["left"]["boards"]}
        if "WATCHDOG_TIMEOUT" not in boards.values():
            break
        time.sleep(0.1)
    assert "WATCHDOG_TIMEOUT" not in boards.values(), boards
    for _ in range(5):  # cleared is not armed: --arm gave up on the latched boards
        st = status(sock)
        assert st["state"] == "DISARMED", st
        time.sleep(0.2)
    print(f"\nrestart with latched boards and --arm: arm -> {arm['message']!r};"
          f" clear -> {clear.get('message')!r}; boards then {sorted(set(boards.values()))};"
          f" the daemon {st['state']} until an explicit arm")
    assert request(sock, "arm")["ok"]
    wait_state(sock, "RUNNING", 20)
    second.popen.send_signal(signal.SIGTERM)
    assert second.wait(60) == 0, second.text()
    s = json.loads(summary.read_text())
    assert s["faults"] == []
