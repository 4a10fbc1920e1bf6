"""The control socket: an exact grammar, a cap on connections, a bounded cost per poll, and no
error of accept, recv or send that ends the loop. Real UNIX sockets in tmp paths."""

from __future__ import annotations

import contextlib
import json
import os
import random
import resource
import socket
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from tdarc_hil.base.errors import ConfigError, TdarcError
from tdarc_hil.service import ctlsocket
from tdarc_hil.service.ctlsocket import MAX_CONNECTIONS, ControlServer, request


class Recorder:
    """A handler that records the commands it was given."""

    def __init__(self) -> None:
        self.calls: list[str] = []

    def __call__(self, command: str) -> dict[str, object]:
        self.calls.append(command)
        return {"ok": True, "state": "DISARMED", "did": command}


@pytest.fixture
def served(tmp_path: Path) -> Iterator[tuple[ControlServer, Recorder]]:
    rec = Recorder()
    server = ControlServer(tmp_path / "ctl.sock", rec)
    yield server, rec
    server.close()


def _exchange(server: ControlServer, payload: bytes, *, half_close: bool = True,
              polls: int = 50, now_ns: int | None = None) -> list[dict[str, object]]:
    """Send ``payload`` on one connection, poll the server, return the reply lines."""
    c = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    c.connect(str(server.path))
    c.sendall(payload)
    if half_close:
        c.shutdown(socket.SHUT_WR)
    c.settimeout(0.005)
    data = bytearray()
    for _ in range(polls):
        server.poll(time.monotonic_ns() if now_ns is None else now_ns)
        try:
            chunk = c.recv(65536)
        except TimeoutError:
            continue
        if not chunk:
            break
        data += chunk
    c.close()
    return [json.loads(line) for line in data.splitlines()]


# (id, bytes sent, the commands that must run, how many replies)
GRAMMAR = [
    ("exact", b"arm\n", ["arm"], 1),
    ("each-line-answered", b"arm\nclear\n", ["arm", "clear"], 2),
    ("status-disarm", b"status\ndisarm\n", ["status", "disarm"], 2),
    ("no-newline", b"arm", [], 1),
    ("crlf", b"arm\r\n", [], 1),
    ("leading-space", b" arm\n", [], 1),
    ("trailing-space", b"arm \n", [], 1),
    ("tab", b"arm\t\n", [], 1),
    ("upper-case", b"ARM\n", [], 1),
    ("file-separator", b"arm\x1c\n", [], 1),
    ("nel", "arm\u0085\n".encode(), [], 1),
    ("ideographic-space", "\u3000arm\n".encode(), [], 1),
    ("nul", b"arm\x00\n", [], 1),
    ("latin-1", b"arm\xa0\n", [], 1),
    ("junk-after", b"arm junk\n", [], 1),
    ("empty-line", b"\n", [], 1),
    ("padded-past-the-limit", b"arm" + b" " * 253 + b"zzzz\n", [], 1),
    ("long-line-no-newline", b"a" * 300, [], 1),
    ("bad-then-good", b"arn\narm\n", ["arm"], 2),
    ("prefix", b"armarm\n", [], 1),
    ("substring", b"ar\n", [], 1),
    ("utf16", "arm\n".encode("utf-16"), [], 2),  # a bad line, then a trailing NUL
]


@pytest.mark.parametrize(("payload", "runs", "replies"), [g[1:] for g in GRAMMAR],
                         ids=[g[0] for g in GRAMMAR])
def test_the_grammar_is_exact_and_every_line_is_answered(
    served: tuple[ControlServer, Recorder], payload: bytes, runs: list[str], replies: int,
) -> None:
    server, rec = served
    got = _exchange(server, payload)
    assert rec.calls == runs
    assert len(got) == replies
    bad = [r for r in got if r.get("did") is None]
    assert len(bad) == replies - len(runs)
    assert all(r["ok"] is False and isinstance(r["error"], str) for r in bad)


def test_more_lines_than_a_connection_may_send_are_refused(
    served: tuple[ControlServer, Recorder],
) -> None:
    server, rec = served
    n = ctlsocket.MAX_LINES_PER_CONNECTION
    got = _exchange(server, b"arm\n" * (n + 5), polls=200)
    assert rec.calls == ["arm"] * n
    assert len(got) == n + 1 and "more than" in str(got[-1]["error"])


def test_requests_per_poll_are_bounded(served: tuple[ControlServer, Recorder]) -> None:
    server, rec = served
    clients = []
    for _ in range(40):
        c = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        c.connect(str(server.path))
        c.sendall(b"status\n")
        clients.append(c)
    per_poll = []
    for _ in range(30):
        before = server.stats["answered"]
        server.poll(time.monotonic_ns())
        per_poll.append(server.stats["answered"] - before)
    assert max(per_poll) <= ctlsocket.REQUESTS_PER_POLL
    assert sum(per_poll) == 40  # ...and every request is answered in a later poll
    # status is built once per poll however many ask for it
    assert len(rec.calls) <= sum(1 for n in per_poll if n)
    for c in clients:
        c.close()


def test_idle_connections_cannot_crowd_out_a_request(
    served: tuple[ControlServer, Recorder],
) -> None:
    server, _ = served
    idle = []
    for _ in range(MAX_CONNECTIONS + 40):
        c = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        c.connect(str(server.path))
        idle.append(c)
        server.poll(time.monotonic_ns())
    for _ in range(20):
        server.poll(time.monotonic_ns())
    assert server.connections == MAX_CONNECTIONS  # the cap holds...
    assert server.stats["evicted_idle"] == 40  # ...by closing the oldest idle ones
    oldest = idle[0]
    oldest.settimeout(1.0)
    assert oldest.recv(4096) == b""
    # a client that asks something is served at once, idle connections or not
    assert _exchange(server, b"status\n")[0]["did"] == "status"
    for c in idle:
        c.close()


def test_beyond_the_cap_with_every_connection_busy_a_new_one_is_refused_politely(
    served: tuple[ControlServer, Recorder],
) -> None:
    server, _ = served
    half = []  # each holds half a line: not idle, not answerable
    for _ in range(MAX_CONNECTIONS):
        c = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        c.connect(str(server.path))
        c.sendall(b"sta")
        half.append(c)
        server.poll(time.monotonic_ns())
    for _ in range(20):
        server.poll(time.monotonic_ns())
    assert server.connections == MAX_CONNECTIONS
    late = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    late.connect(str(server.path))
    late.settimeout(1.0)
    for _ in range(5):
        server.poll(time.monotonic_ns())
    assert b"busy" in late.recv(4096) and server.stats["refused_busy"] == 1
    # they expire; then a real request is served again
    later = time.monotonic_ns() + round(ctlsocket.CONNECTION_LIFETIME_S * 1e9) + 1
    server.poll(later)
    assert server.connections == 0
    for c in [*half, late]:
        c.close()
    assert _exchange(server, b"status\n")[0]["did"] == "status"


def test_running_out_of_file_descriptors_costs_connections_not_the_loop(
    served: tuple[ControlServer, Recorder],
) -> None:
    server, _ = served
    clients = []
    for _ in range(30):  # queued, not yet accepted: they hold no descriptor of the server yet
        c = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        c.connect(str(server.path))
        clients.append(c)
    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    in_use = len(os.listdir("/proc/self/fd"))
    resource.setrlimit(resource.RLIMIT_NOFILE, (in_use + 5, hard))
    try:
        for _ in range(10):
            server.poll(time.monotonic_ns())  # accept hits EMFILE: counted, not raised
        assert server.stats["errors"] > 0
        assert 0 < server.connections < 30  # the rest wait in the queue
    finally:
        resource.setrlimit(resource.RLIMIT_NOFILE, (soft, hard))
    for c in clients:
        c.close()
    server.poll(time.monotonic_ns() + 10**10)
    for _ in range(10):
        server.poll(time.monotonic_ns() + 10**10)
    assert _exchange(server, b"status\n")[0]["did"] == "status"


def test_a_client_that_never_reads_does_not_block_the_server(
    served: tuple[ControlServer, Recorder],
) -> None:
    server, _ = served
    c = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    c.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1024)
    c.connect(str(server.path))
    c.sendall(b"status\n" * ctlsocket.MAX_LINES_PER_CONNECTION)
    t0 = time.perf_counter()
    for _ in range(20):
        server.poll(time.monotonic_ns())
    assert time.perf_counter() - t0 < 1.0
    c.close()


def test_ctl_retries_a_full_queue_and_fails_in_one_line(tmp_path: Path) -> None:
    path = tmp_path / "q.sock"
    listener = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    listener.bind(str(path))
    listener.listen(0)  # nobody accepts: the queue fills at once
    fillers = []
    try:
        for _ in range(4):
            f = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
            f.setblocking(False)
            try:
                f.connect(str(path))
            except BlockingIOError:
                f.close()
                break
            fillers.append(f)
        t0 = time.monotonic()
        with pytest.raises(TdarcError) as info:
            request(path, "status", timeout_s=0.3)
        assert 0.25 < time.monotonic() - t0 < 2.0
        assert "\n" not in str(info.value) and str(path) in str(info.value)
    finally:
        for f in fillers:
            f.close()
        listener.close()


@pytest.mark.parametrize("timeout", [0.0, -1.0, float("inf"), float("nan"), 1e9])
def test_ctl_timeouts_must_be_positive_and_bounded(tmp_path: Path, timeout: float) -> None:
    with pytest.raises(ConfigError, match=r"--timeout .* must be > 0 and <= 3600 s"):
        request(tmp_path / "x.sock", "status", timeout_s=timeout)


def test_a_socket_path_too_long_for_af_unix_is_named(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="longer than the 107 a UNIX socket may have"):
        ControlServer(tmp_path / ("x" * 120 + ".sock"))


def test_status_is_built_at_most_once_per_max_age_and_refreshed_by_a_command(
    served: tuple[ControlServer, Recorder],
) -> None:
    server, rec = served
    now = time.monotonic_ns()  # the server's clock stands still: well within the max age
    for _ in range(5):
        assert _exchange(server, b"status\n", now_ns=now)[0]["did"] == "status"
    assert rec.calls == ["status"]
    assert _exchange(server, b"arm\nstatus\n", now_ns=now)[1]["did"] == "status"
    assert rec.calls == ["status", "arm", "status"]  # a command makes the next one fresh
    later = now + round(ctlsocket.STATUS_MAX_AGE_S * 1e9)
    assert _exchange(server, b"status\n", now_ns=later)[0]["did"] == "status"
    assert rec.calls == ["status", "arm", "status", "status"]  # too old: built again


def test_the_timing_percentiles_are_numpys_over_the_window_or_its_newest_samples() -> None:
    from tdarc_hil.loop.timing import Window

    rng = np.random.default_rng(7)
    for n in (1, 2, 3, 10, 999, 10_000, 12_345, 25_001):
        w = Window()
        values = rng.integers(0, 10**7, n).tolist()
        for x in values:
            w.add(x)
        held = np.array(values[-10_000:])
        for last in (None, 1, 7, 1000, 10_000, 20_000):
            expect = held if last is None else held[-last:]
            got = w.percentiles(last)
            np.testing.assert_allclose([got.p50_us, got.p99_us, got.p999_us],
                                       np.percentile(expect, [50.0, 99.0, 99.9]) / 1e3,
                                       rtol=1e-12)
            assert got.max_us == expect.max() / 1e3 and got.count == expect.size


def _mutations(rng: random.Random) -> bytes:
    """A near miss of a valid request: edits of "arm\\n" and the other commands' lines."""
    base = bytearray(rng.choice([b"arm\n", b"status\n", b"disarm\n", b"clear\n",
                                 b"arm\narm\n"]))
    for _ in range(rng.randint(1, 3)):
        op = rng.randrange(4)
        pos = rng.randrange(len(base) + 1)
        if op == 0 and base:
            del base[min(pos, len(base) - 1)]
        elif op == 1:
            base[pos:pos] = rng.choice([b" ", b"\t", b"\r", b"\x00", b"\x1c", b"\x85",
                                        "\u3000".encode(), "\u0085".encode(), b"A", b"m",
                                        bytes([rng.randrange(256)])])
        elif op == 2 and base:
            base[min(pos, len(base) - 1)] = rng.randrange(256)
        else:
            base[pos:pos] = b" " * rng.randint(1, 300)
    return bytes(base)


def test_near_misses_of_arm_never_arm(served: tuple[ControlServer, Recorder]) -> None:
    server, rec = served
    rng = random.Random(13)
    tried = armed_exactly = 0
    for _ in range(400):
        payload = _mutations(rng)
        rec.calls.clear()
        _exchange(server, payload, polls=20)
        tried += 1
        # only complete lines that are exactly "arm" (64 bytes at most) may arm
        exact = [line for line in payload.split(b"\n")[:-1] if line == b"arm"]
        complete = payload.split(b"\n")[:-1]
        before_long = []
        for line in complete:
            if len(line) + 1 > ctlsocket.MAX_LINE_BYTES:
                break
            before_long.append(line)
        allowed = [line for line in before_long if line == b"arm"]
        assert rec.calls.count("arm") == len(allowed), payload
        assert rec.calls.count("arm") <= len(exact)
        armed_exactly += len(allowed)
    assert tried == 400 and armed_exactly > 0


def test_the_daemons_answer_reports_the_newest_cycles_its_summary_all() -> None:
    from tdarc_hil.loop.daemon import STATUS_TIMING_CYCLES
    from tests.helpers.peers import rig

    for r in rig():
        for _ in range(STATUS_TIMING_CYCLES + 50):
            r.cycle()
        n = r.daemon.lateness.count
        assert r.daemon.request("status")["lateness"]["count"] == STATUS_TIMING_CYCLES
        assert r.daemon.status()["lateness"]["count"] == n == STATUS_TIMING_CYCLES + 50


def test_a_request_not_read_yet_is_not_taken_for_an_idle_connection(
    served: tuple[ControlServer, Recorder],
) -> None:
    server, _ = served
    asking = []
    for _ in range(MAX_CONNECTIONS):  # all accepted, none read: no poll reaches epoll yet
        c = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        c.connect(str(server.path))
        c.sendall(b"status\n")
        asking.append(c)
    while server.connections < MAX_CONNECTIONS:
        server._accept(time.monotonic_ns())
    extra = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    extra.connect(str(server.path))
    server._accept(time.monotonic_ns())
    assert server.stats["evicted_idle"] == 0 and server.stats["refused_busy"] == 1
    for _ in range(20):
        server.poll(time.monotonic_ns())
    for c in asking:  # every request that was waiting is answered
        c.settimeout(1.0)
        assert json.loads(c.recv(65536))["did"] == "status"
        c.close()
    extra.close()


def test_with_no_time_left_before_the_deadline_the_handler_waits_but_not_forever(
    served: tuple[ControlServer, Recorder],
) -> None:
    server, rec = served
    c = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    c.connect(str(server.path))
    c.sendall(b"status\n")
    c.settimeout(0.001)
    polls = 0
    data = b""
    while not data and polls < 100:
        now = time.monotonic_ns()
        server.poll(now, deadline_ns=now)  # the loop's next deadline is now: no slack at all
        polls += 1
        with contextlib.suppress(TimeoutError):
            data = c.recv(65536)
    # accepted and read at once (a few microseconds each, one per poll regardless), the status
    # built only once it had waited HANDLER_MAX_DEFERRALS polls for time that never came
    assert json.loads(data)["did"] == "status"
    assert rec.calls == ["status"]
    assert server.stats["deferred"] == ctlsocket.HANDLER_MAX_DEFERRALS
    assert polls == ctlsocket.HANDLER_MAX_DEFERRALS + 1
    # with time left, it is answered in the poll that reads it
    later = time.monotonic_ns() + round(ctlsocket.STATUS_MAX_AGE_S * 1e9)
    got = _exchange(server, b"status\n", polls=1, now_ns=later)
    assert got and got[0]["did"] == "status" and rec.calls == ["status", "status"]
    c.close()


def test_the_loop_calls_the_handler_half_way_between_two_polls_of_the_sockets(
    served: tuple[ControlServer, Recorder],
) -> None:
    server, rec = served
    clients = []
    for command in (b"arm\n", b"status\n", b"disarm\n"):
        c = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        c.connect(str(server.path))
        c.sendall(command)
        c.setblocking(False)
        clients.append(c)
    calls_at: list[int] = []
    answered_at: dict[int, int] = {}
    for call in range(4 * ctlsocket.CYCLES_PER_POLL):
        before = len(rec.calls)
        server.on_cycle(time.monotonic_ns())
        if len(rec.calls) > before:
            calls_at.append(call)
        for i, c in enumerate(clients):
            with contextlib.suppress(BlockingIOError):
                if i not in answered_at and json.loads(c.recv(65536))["ok"] is True:
                    answered_at[i] = call
    # one call per handler phase, never in the cycle that accepts and reads; each answer
    # encoded and sent in the cycle after its call, in order
    assert rec.calls == ["arm", "status", "disarm"]
    assert all(c % ctlsocket.CYCLES_PER_POLL == ctlsocket.HANDLER_PHASE for c in calls_at)
    assert len(calls_at) == 3
    assert [answered_at[i] for i in range(3)] == [c + 1 for c in calls_at]
    for c in clients:
        c.close()


def test_a_loop_that_overruns_every_cycle_still_gets_its_answers(tmp_path: Path) -> None:
    """The cycle numbers jump by two (one period skipped each time): the socket's phases
    follow its calls, so the even and the odd ones are reached alike."""
    from tests.helpers.peers import rig

    for r in rig():
        server = ControlServer(tmp_path / f"ctl-{r.daemon.cfg.name}.sock", r.daemon.request)
        try:
            c = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
            c.connect(str(server.path))
            c.sendall(b"status\ndisarm\n")
            c.setblocking(False)
            data = b""
            for _ in range(4 * ctlsocket.CYCLES_PER_POLL):
                r.cycle()
                r.daemon.cycle += 1  # as an overrun advances the counter past a period
                server.on_cycle(time.monotonic_ns())
                with contextlib.suppress(BlockingIOError):
                    data += c.recv(65536)
            replies = [json.loads(line) for line in data.splitlines()]
            assert [x["ok"] for x in replies] == [True, True]
            assert replies[0]["state"] == r.daemon.state.name
            c.close()
        finally:
            server.close()
