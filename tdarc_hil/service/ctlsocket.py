"""Local control of a running daemon over a UNIX stream socket (mode 0660, no network).

Grammar (exact; nothing is stripped, folded or cut into validity)::

    request  = command LF            ; one command per line, LF = the byte 0x0A
    command  = "status" / "arm" / "disarm" / "clear"      ; lower-case ASCII, nothing else
    reply    = JSON-object LF        ; one reply line per request line, in order

A client may send several lines on one connection; each is answered in turn. A line that is
not exactly a command (other bytes, spaces, CR, Unicode, upper case) is answered
``{"ok": false, "error": ...}`` and does nothing. A line longer than :data:`MAX_LINE_BYTES`,
a line not ended by LF when the client closes, or more than :data:`MAX_LINES_PER_CONNECTION`
lines are answered with an error and the connection is closed. A connection lives at most
:data:`CONNECTION_LIFETIME_S`.

The daemon's side, :class:`ControlServer`, never blocks and its cost per call of
:meth:`ControlServer.poll` is bounded whatever the clients do:

- readiness of the listening socket and of every connection from one ``epoll_wait`` (no
  system call for an idle client, no ``accept`` attempt when nobody connects);
- at most :data:`ACCEPTS_PER_POLL` connections accepted, :data:`REQUESTS_PER_POLL` lines
  answered and :data:`HANDLER_CALLS_PER_POLL` call of the handler (a command, or a ``status``
  not cached: each builds a full status answer, the one costly thing a poll does) per poll; the
  rest wait for the next one, served in the order they arrived;
- ``status`` built at most once per :data:`STATUS_MAX_AGE_S` (a status answer is at most that
  old; any other command refreshes it), its bytes sent as they are to every asker meanwhile;
- given the loop's next deadline (``poll(now, deadline_ns)``), nothing is started that could
  run past it less :data:`DEADLINE_MARGIN_NS`: an accept, a read or a cached answer needs
  :data:`UNIT_NS` left, a handler call the CPU time of the slowest of the recent ones
  (between :data:`HANDLER_MIN_NS` and :data:`HANDLER_MAX_NS`); a request deferred so for
  :data:`HANDLER_MAX_DEFERRALS` polls in a row is served regardless, so that a loop with
  little slack still answers;
- at most :data:`MAX_CONNECTIONS` open at once: beyond, the oldest connection that has sent
  nothing yet is closed to make room (idle connections cannot crowd out a client that asks
  something), and only when every one holds a request is the new connection answered "busy"
  and closed.

No error of accept, recv or send ends the loop: it costs that one connection.

The client side is :func:`request`; it retries a full listen queue (EAGAIN) until its timeout.
"""

from __future__ import annotations

import collections
import contextlib
import errno
import json
import logging
import math
import os
import select
import socket
import stat
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from tdarc_hil.base.errors import ConfigError, TdarcError

log = logging.getLogger(__name__)

COMMANDS = ("status", "arm", "disarm", "clear")
_COMMAND_LINES = {c.encode("ascii"): c for c in COMMANDS}

#: The longest request line accepted, LF included (the longest command is 7 bytes).
MAX_LINE_BYTES = 64
#: Lines answered on one connection before it is closed.
MAX_LINES_PER_CONNECTION = 16
#: Connections open at once; beyond, a new one is answered "busy" and closed.
MAX_CONNECTIONS = 64
#: New connections taken from the listen queue per poll.
ACCEPTS_PER_POLL = 4
#: Request lines answered per poll (each costs a reply of about 2 kB).
REQUESTS_PER_POLL = 8
#: The longest a connection stays open (idle or not).
CONNECTION_LIFETIME_S = 2.0
#: The listen queue: connections waiting beyond it are refused by the kernel (EAGAIN).
LISTEN_BACKLOG = 128
#: How long one ``status`` answer is reused (its timing percentiles sort 4 x 1,000 samples).
STATUS_MAX_AGE_S = 0.1
#: Handler calls per poll (a command, or a status not cached: a full status answer each).
HANDLER_CALLS_PER_POLL = 1
#: ``on_cycle``: cycles between two polls of the sockets, and the phase (the calls' count
#: modulo CYCLES_PER_POLL) of the cycle that makes the handler calls they left waiting.
CYCLES_PER_POLL = 10
HANDLER_PHASE = CYCLES_PER_POLL // 2
#: With a deadline: what a poll leaves free before it (the loop's own way back to sleep).
DEADLINE_MARGIN_NS = 50_000
#: With a deadline: the time left an accept, a read or a cached answer needs to be started
#: (each costs 2-30 us on the development VM, most when its caches are cold).
UNIT_NS = 50_000
#: With a deadline: the time left a handler call needs, at least and at most (between them,
#: the CPU time of the slowest of the last :data:`HANDLER_COSTS_KEPT` calls).
HANDLER_MIN_NS = 100_000
HANDLER_MAX_NS = 600_000
HANDLER_COSTS_KEPT = 8
#: Polls in a row a handler call may be deferred for lack of time before it is made anyway.
HANDLER_MAX_DEFERRALS = 10
#: The longest wait ``request`` accepts (a typo such as 1e9 would hang a script for years).
MAX_CLIENT_TIMEOUT_S = 3600.0

Handler = Callable[[str], dict[str, Any]]


def default_socket_path(robot: str, *, create: bool = False) -> Path:
    """``/run/tdarc-hil/<robot>.sock`` under systemd, else in ``$XDG_RUNTIME_DIR`` or, without
    one, in the private folder ``$TMPDIR/tdarc-hil-<uid>`` (``/tmp`` without ``TMPDIR``, as
    ssh-agent; :func:`private_folder`: made 0700
    with ``create``, refused when another user could have put or replaced what is in it)."""
    runtime = os.environ.get("RUNTIME_DIRECTORY")  # set by systemd's RuntimeDirectory=
    if runtime:
        return Path(runtime.split(":")[0]) / f"{robot}.sock"
    xdg = os.environ.get("XDG_RUNTIME_DIR")
    base = Path(xdg) if xdg else private_folder(
        Path(tempfile.gettempdir()) / f"tdarc-hil-{os.getuid()}", create=create)
    return base / "tdarc-hil" / f"{robot}.sock"


def private_folder(path: Path, *, create: bool) -> Path:
    """``path`` as a folder only this user can change, as ssh-agent and tmux want theirs:
    made 0700 if missing (with ``create``); refused, in one line naming the fix, when it is
    a symbolic link or not a folder, is owned by another user, or is group- or
    world-writable (anyone else could move the socket aside and answer in its place)."""
    if create:
        try:
            os.mkdir(path, 0o700)
        except FileExistsError:
            pass
        except OSError as err:
            raise ConfigError(f"control socket folder {path}: cannot create it:"
                              f" {err.strerror}") from err
    try:
        st = os.lstat(path)
    except FileNotFoundError:
        return path  # nothing to trust yet: the client's request finds no socket
    except OSError as err:
        raise ConfigError(f"control socket folder {path}: cannot check it: {err.strerror}"
                          ) from err
    fix = (f"remove it (rm -r {path}) or set XDG_RUNTIME_DIR to a private folder,"
           " or pass --control-socket")
    if not stat.S_ISDIR(st.st_mode):
        kind = "a symbolic link" if stat.S_ISLNK(st.st_mode) else "not a folder"
        raise ConfigError(f"control socket folder {path} is {kind}: refused; {fix}")
    if st.st_uid != os.getuid():
        raise ConfigError(f"control socket folder {path} is owned by uid {st.st_uid}, not by"
                          f" this user (uid {os.getuid()}): refused; {fix}")
    if st.st_mode & 0o022:
        raise ConfigError(f"control socket folder {path} has mode {stat.S_IMODE(st.st_mode):04o}:"
                          f" others may write in it: refused; chmod 700 {path}, or {fix}")
    return path


def _encode(reply: dict[str, Any]) -> bytes:
    return json.dumps(reply).encode() + b"\n"


class _Conn:
    __slots__ = ("buf", "eof", "expires_ns", "fresh", "lines", "queued", "sock")

    def __init__(self, sock: socket.socket, expires_ns: int):
        self.sock = sock
        self.buf = bytearray()
        self.expires_ns = expires_ns
        self.lines = 0
        self.eof = False  # the client has closed its end
        self.queued = False  # in the server's queue of complete lines waiting
        self.fresh = True  # accepted after the poll's readiness was read: peek before evicting


class ControlServer:
    """The daemon's end: a non-blocking listening socket served from the control loop."""

    def __init__(self, path: str | Path, handler: Handler | None = None):
        self.path = Path(path)
        #: Answers one command; None until the daemon behind it exists ("starting").
        self.handler = handler
        #: What happened, for the status and the tests: accepted, refused_busy, answered,
        #: bad_lines, errors (accept/recv/send failures, each costing one connection).
        self.stats: dict[str, int] = dict.fromkeys(
            ("accepted", "refused_busy", "evicted_idle", "answered", "bad_lines", "errors",
             "expired", "deferred", "handler_calls"), 0)
        #: Open connections by descriptor, oldest first (a dict keeps insertion order, and all
        #: live as long: the first one is the next to expire).
        self._conns: dict[int, _Conn] = {}
        self._ready: collections.deque[_Conn] = collections.deque()  # complete lines waiting
        self._status_cache: bytes | None = None
        self._status_until_ns = 0
        self._now_ns = 0
        self._until_ns: int | None = None  # this poll's end (deadline less the margin)
        self._handler_calls = HANDLER_CALLS_PER_POLL  # left in this poll
        self._handler_costs: collections.deque[int] = collections.deque(
            [HANDLER_MIN_NS], maxlen=HANDLER_COSTS_KEPT)
        self._deferrals = 0  # polls in a row that deferred a handler call for lack of time
        self._readable: set[int] = set()  # descriptors epoll found readable in this poll
        #: on_cycle's handler phase: the handler's answer is kept, not encoded, until the
        #: next cycle (``_staged``: the connection, its line, the command and the answer)
        self._split = False
        self._staged: tuple[_Conn, bytes, str, dict[str, Any]] | None = None
        self._calls = 0  # of on_cycle: its phase
        sock_path = str(self.path)
        if len(os.fsencode(sock_path)) > 107:
            raise ConfigError(f"control socket {self.path}: path of {len(sock_path)} characters,"
                              " longer than the 107 a UNIX socket may have")
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True, mode=0o750)
        except OSError as err:
            raise ConfigError(f"control socket {self.path}: cannot create its folder:"
                              f" {err.strerror}") from err
        if self.path.exists() or self.path.is_symlink():
            if not stat.S_ISSOCK(self.path.lstat().st_mode):
                raise ConfigError(f"control socket {self.path} exists and is not a socket")
            if _is_live(self.path):
                raise ConfigError(
                    f"control socket {self.path} is in use: is another daemon running?"
                )
            self.path.unlink()
        sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM | socket.SOCK_CLOEXEC)
        old = os.umask(0o117)  # the socket is created 0660: owner and group only
        try:
            sock.bind(sock_path)
        except OSError as err:
            sock.close()
            raise ConfigError(f"control socket {self.path}: cannot bind: {err.strerror}") from err
        finally:
            os.umask(old)
        os.chmod(self.path, 0o660)
        sock.listen(LISTEN_BACKLOG)
        sock.setblocking(False)
        self._sock: socket.socket | None = sock
        self._listen_fd = sock.fileno()
        self._epoll = select.epoll()
        self._epoll.register(self._listen_fd, select.EPOLLIN)

    @property
    def connections(self) -> int:
        """Connections open now."""
        return len(self._conns)

    def on_cycle(self, now_ns: int, deadline_ns: int | None = None) -> None:
        """The loop's call, once per cycle once its torque frames are sent.

        The sockets are polled every :data:`CYCLES_PER_POLL` calls without calling the
        handler; what needs it waits for the call half-way between two polls, which makes
        that call (at most :data:`HANDLER_CALLS_PER_POLL`) and nothing else; the call after
        it encodes and sends its answer: the costly status answer never shares a cycle with
        the accepts, and its two halves (building the dict, encoding it) not with each other.
        Every other call costs a method call. The calls are counted, not the cycles' numbers:
        an overrun skips numbers, and a loop that overruns every cycle still reaches every
        phase.
        """
        phase = self._calls % CYCLES_PER_POLL
        self._calls += 1
        if self._staged is not None and phase != HANDLER_PHASE:
            # the cycle after a handler call: its answer encoded and sent, then the others
            self._begin(now_ns, deadline_ns, 0)
            self._serve_ready(REQUESTS_PER_POLL)
            self._staged = None  # not taken: its connection closed meanwhile
        if phase == 0:
            self.poll(now_ns, deadline_ns, handler_calls=0)
        elif phase == HANDLER_PHASE and self._ready and self._sock is not None:
            self._begin(now_ns, deadline_ns, HANDLER_CALLS_PER_POLL)
            self._split = True
            try:
                self._serve_ready(REQUESTS_PER_POLL)
            finally:
                self._split = False

    def poll(self, now_ns: int, deadline_ns: int | None = None, *,
             handler_calls: int = HANDLER_CALLS_PER_POLL) -> None:
        """Accept and answer what has arrived, within the per-poll bounds; never blocks.

        ``deadline_ns`` (``time.monotonic_ns`` time): the loop's next deadline; nothing is
        started that could run past it (module docstring). Without it only the counts bound
        the poll (lock-step runs, tests). ``handler_calls``: how many this poll may make.
        """
        if self._sock is None:
            return
        self._begin(now_ns, deadline_ns, handler_calls)
        self._expire(now_ns)
        events = self._wait_events()
        if events is None:
            return
        self._readable = {fd for fd, _ in events}
        if self._listen_fd in self._readable:
            for old in self._conns.values():  # the readiness just read covers each of them
                old.fresh = False
            if self._accept(now_ns):
                events = self._wait_events()  # the new connections' first requests, if any
                if events is None:
                    return
        if not self._conns:
            return
        budget = self._serve_ready(REQUESTS_PER_POLL)
        first = True
        for fd, _ in events:
            if budget <= 0 or not (first or self._time_left(UNIT_NS)):
                break
            conn = self._conns.get(fd)
            if conn is None or conn.queued:
                continue
            first = False
            self._receive(conn)
            if conn.sock.fileno() >= 0:
                budget = self._answer_lines(conn, budget)

    def _begin(self, now_ns: int, deadline_ns: int | None, handler_calls: int) -> None:
        self._now_ns = now_ns
        self._until_ns = None if deadline_ns is None else deadline_ns - DEADLINE_MARGIN_NS
        self._handler_calls = handler_calls
        if now_ns >= self._status_until_ns:
            self._status_cache = None

    def _wait_events(self) -> list[tuple[int, int]] | None:
        try:
            return self._epoll.poll(0, MAX_CONNECTIONS + 1)
        except OSError:
            self.stats["errors"] += 1
            return None

    def _time_left(self, cost_ns: int) -> bool:
        """Whether work of ``cost_ns`` would end before this poll's end. The first accept,
        the first read and the first queued line of a poll are started regardless (a few
        microseconds each): a loop with no slack at all still gets to its control socket."""
        return self._until_ns is None or time.monotonic_ns() + cost_ns <= self._until_ns

    # -- connections ----------------------------------------------------------------------

    def _accept(self, now_ns: int) -> int:
        """Take up to ACCEPTS_PER_POLL connections from the listen queue; how many were."""
        assert self._sock is not None
        taken = 0
        for i in range(ACCEPTS_PER_POLL):
            if i and not self._time_left(UNIT_NS):
                break
            try:
                sock, _ = self._sock.accept()
            except (BlockingIOError, InterruptedError):
                break
            except OSError as err:  # EMFILE, ENFILE, ENOBUFS...: try again next poll
                self.stats["errors"] += 1
                if err.errno not in (errno.EMFILE, errno.ENFILE, errno.ENOBUFS, errno.ENOMEM,
                                     errno.ECONNABORTED, errno.EPROTO):
                    log.warning("control socket accept: %s", err)
                break
            if len(self._conns) >= MAX_CONNECTIONS and not self._evict_idle():
                self.stats["refused_busy"] += 1
                with contextlib.suppress(OSError):
                    sock.setblocking(False)
                    sock.send(_encode({"ok": False, "error": f"busy: {MAX_CONNECTIONS}"
                                       " control connections open; try again"}))
                sock.close()
                continue
            try:
                sock.setblocking(False)
                self._epoll.register(sock.fileno(), select.EPOLLIN)
            except OSError:
                self.stats["errors"] += 1
                sock.close()
                continue
            conn = _Conn(sock, now_ns + round(CONNECTION_LIFETIME_S * 1e9))
            self._conns[sock.fileno()] = conn
            self.stats["accepted"] += 1
            taken += 1
        return taken

    def _evict_idle(self) -> bool:
        """Close the oldest open connection that has sent nothing; False if there is none.

        "Sent nothing": nothing received, and not readable when this poll read the readiness
        of every connection; one accepted since (``fresh``) is peeked instead, so that a
        request waiting unread in its socket is not mistaken for idleness. At most
        ACCEPTS_PER_POLL peeks per poll, not one per open connection.
        """
        readable = self._readable
        for fd, conn in self._conns.items():  # oldest first; at most MAX_CONNECTIONS
            if conn.buf or conn.eof or fd in readable:
                continue
            if conn.fresh:
                try:
                    waiting = conn.sock.recv(1, socket.MSG_PEEK | socket.MSG_DONTWAIT) != b""
                except BlockingIOError:
                    waiting = False
                except OSError:
                    waiting = False  # broken: as good as idle
                if waiting:
                    continue
            self.stats["evicted_idle"] += 1
            self._close(conn)
            return True
        return False

    def _expire(self, now_ns: int) -> None:
        conns = self._conns
        while conns:
            fd, conn = next(iter(conns.items()))
            if conn.expires_ns > now_ns:
                return
            self.stats["expired"] += 1
            self._close(conn)
            conns.pop(fd, None)  # even were it closed already

    def _close(self, conn: _Conn) -> None:
        fd = conn.sock.fileno()
        if fd >= 0:
            self._conns.pop(fd, None)
            conn.sock.close()  # the last reference to the socket: epoll forgets it by itself

    # -- requests -------------------------------------------------------------------------

    def _receive(self, conn: _Conn) -> None:
        try:
            chunk = conn.sock.recv(MAX_LINE_BYTES * MAX_LINES_PER_CONNECTION)
        except (BlockingIOError, InterruptedError):
            return
        except OSError:
            self.stats["errors"] += 1
            self._close(conn)
            return
        if not chunk:  # the client closed its end: answer what it sent, then close
            conn.eof = True
            with contextlib.suppress(OSError, ValueError):
                self._epoll.unregister(conn.sock.fileno())
            return
        conn.buf += chunk

    def _serve_ready(self, budget: int) -> int:
        """Answer lines already received by earlier polls (in the order they arrived)."""
        for i in range(len(self._ready)):  # each once: a deferred one goes back at the end
            if budget <= 0 or (i and not self._time_left(UNIT_NS)) or (
                    self._split and self._staged is not None):
                break
            conn = self._ready.popleft()
            conn.queued = False
            if conn.sock.fileno() >= 0:
                budget = self._answer_lines(conn, budget)
        return budget

    def _queue(self, conn: _Conn) -> None:
        if not conn.queued:
            conn.queued = True
            self._ready.append(conn)

    def _answer_lines(self, conn: _Conn, budget: int) -> int:
        buf = conn.buf
        while budget > 0 and conn.sock.fileno() >= 0:
            end = buf.find(b"\n")
            if end < 0:
                if len(buf) >= MAX_LINE_BYTES:
                    self.stats["bad_lines"] += 1
                    self._reply(conn, {"ok": False, "error": "request line longer than"
                                       f" {MAX_LINE_BYTES} bytes"})
                    self._close(conn)
                elif conn.eof:
                    if buf:
                        self.stats["bad_lines"] += 1
                        self._reply(conn, {"ok": False, "error": "request line not ended by"
                                           " \\n; nothing done"})
                    self._close(conn)
                return budget
            if end + 1 > MAX_LINE_BYTES:
                del buf[: end + 1]
                self.stats["bad_lines"] += 1
                self._reply(conn, {"ok": False, "error": f"request line longer than"
                                   f" {MAX_LINE_BYTES} bytes"})
                self._close(conn)
                return budget - 1
            reply = self._execute(bytes(buf[:end]), conn)
            if reply is None:  # it needs the handler, spent for this poll: the next one
                if self._staged is not None and self._staged[0] is conn:
                    conn.queued = True  # its answer is ready: the first one served next
                    self._ready.appendleft(conn)
                else:
                    self._queue(conn)
                return budget
            del buf[: end + 1]
            budget -= 1
            conn.lines += 1
            self._reply(conn, reply)
            if conn.lines >= MAX_LINES_PER_CONNECTION:
                if buf:
                    self._reply(conn, {"ok": False, "error": "more than"
                                       f" {MAX_LINES_PER_CONNECTION} lines on one connection"})
                self._close(conn)
                return budget
        if conn.sock.fileno() >= 0 and buf.find(b"\n") >= 0:
            self._queue(conn)  # more complete lines than this poll's budget
        return budget

    def _execute(self, line: bytes, conn: _Conn | None = None) -> dict[str, Any] | bytes | None:
        """The reply to one line; None if it needs a handler call this poll cannot make, or
        (on_cycle's handler phase) made it and keeps the answer for the next cycle."""
        staged = self._staged
        if staged is not None and staged[0] is conn and staged[1] == line:
            self._staged = None
            return self._encoded(staged[2], staged[3])
        command = _COMMAND_LINES.get(line)
        if command is None:
            self.stats["bad_lines"] += 1
            shown = line[:32].decode("ascii", "backslashreplace")
            return {"ok": False, "error": f"unknown command {shown!r}"
                    f"{'...' if len(line) > 32 else ''}; exactly one of {', '.join(COMMANDS)}"
                    " per line, lower-case ASCII, ended by \\n"}
        if self.handler is None:
            return {"ok": False, "error": "the daemon is starting"}
        if command == "status" and self._status_cache is not None:
            return self._status_cache
        if not self._may_call_handler():
            return None
        return self._call_handler(self.handler, command, line, conn)

    def _call_handler(self, handler: Handler, command: str, line: bytes,
                      conn: _Conn | None) -> dict[str, Any] | bytes | None:
        cpu0 = time.thread_time_ns()
        try:
            answer = handler(command)
        except Exception:  # a bug in a handler must not stop the loop; it is logged in full
            log.exception("control command %r failed", command)
            return {"ok": False, "error": f"internal error handling {command!r} (see the log)"}
        finally:
            self._handler_costs.append(max(HANDLER_MIN_NS, time.thread_time_ns() - cpu0))
        if not self._split or conn is None:
            return self._encoded(command, answer)
        self._staged = (conn, line, command, answer)
        self._status_cache = None  # until this one is encoded
        return None

    def _encoded(self, command: str, answer: dict[str, Any]) -> bytes | dict[str, Any]:
        try:
            reply = _encode(answer)
        except (TypeError, ValueError):  # a handler's answer JSON cannot hold: logged in full
            log.exception("control command %r: answer not encodable", command)
            return {"ok": False, "error": f"internal error handling {command!r} (see the log)"}
        self._status_cache = reply if command == "status" else None
        self._status_until_ns = self._now_ns + round(STATUS_MAX_AGE_S * 1e9)
        return reply

    def _may_call_handler(self) -> bool:
        """Whether this poll may call the handler now (and if so, it counts the call)."""
        if self._handler_calls <= 0 or self._sock is None:
            return False
        cost_ns = min(HANDLER_MAX_NS, max(self._handler_costs))
        if (self._until_ns is not None and time.monotonic_ns() + cost_ns > self._until_ns
                and self._deferrals < HANDLER_MAX_DEFERRALS):
            self._deferrals += 1
            self.stats["deferred"] += 1
            self._handler_calls = 0  # the same answer for every other line of this poll
            return False
        self._handler_calls -= 1
        self._deferrals = 0
        self.stats["handler_calls"] += 1
        return True

    def _reply(self, conn: _Conn, reply: dict[str, Any] | bytes) -> None:
        data = reply if isinstance(reply, bytes) else _encode(reply)
        try:
            sent = conn.sock.send(data)
        except OSError:  # EAGAIN (a client that does not read), EPIPE, ECONNRESET...
            sent = -1
        if sent != len(data):
            self.stats["errors"] += 1
            self._close(conn)
            return
        self.stats["answered"] += 1

    def close(self) -> None:
        for conn in list(self._conns.values()):
            self._close(conn)
        self._ready.clear()
        self._staged = None
        if self._sock is not None:
            self._sock.close()
            self._sock = None
            self._epoll.close()
            with contextlib.suppress(FileNotFoundError):
                self.path.unlink()

    def __enter__(self) -> ControlServer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _is_live(path: Path) -> bool:
    probe = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    try:
        probe.connect(str(path))
    except OSError:
        return False
    finally:
        probe.close()
    return True


def check_timeout(timeout_s: float, flag: str = "--timeout") -> float:
    """A client timeout: finite, > 0 and at most :data:`MAX_CLIENT_TIMEOUT_S`."""
    if not (math.isfinite(timeout_s) and 0.0 < timeout_s <= MAX_CLIENT_TIMEOUT_S):
        raise ConfigError(f"{flag} {timeout_s!r} must be > 0 and <= {MAX_CLIENT_TIMEOUT_S:g} s")
    return timeout_s


def request(path: str | Path, command: str, timeout_s: float = 2.0) -> dict[str, Any]:
    """Send one command to a daemon and return its JSON reply.

    A full listen queue (EAGAIN) is retried until ``timeout_s``; every failure is one
    :class:`~tdarc_hil.base.errors.TdarcError` line.
    """
    if command not in COMMANDS:
        raise ConfigError(f"unknown control command {command!r}; one of {', '.join(COMMANDS)}")
    check_timeout(timeout_s)
    deadline = time.monotonic() + timeout_s
    sock = _connect(path, deadline, timeout_s)
    return _receive_reply(sock, path, command, timeout_s, deadline)


def _connect(path: str | Path, deadline: float, timeout_s: float) -> socket.socket:
    """Connect, retrying a full listen queue (EAGAIN) with a growing pause until ``deadline``."""
    pause_s = 0.001
    while True:
        sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM | socket.SOCK_CLOEXEC)
        try:
            sock.settimeout(max(1e-3, deadline - time.monotonic()))
            sock.connect(str(path))
            return sock
        except (BlockingIOError, InterruptedError) as err:  # the daemon's queue is full
            sock.close()
            if time.monotonic() + pause_s > deadline:
                raise TdarcError(f"daemon on {path} busy: its control queue stayed full for"
                                 f" {timeout_s:g} s") from err
            time.sleep(pause_s)
            pause_s = min(0.05, pause_s * 2)
        except (FileNotFoundError, ConnectionRefusedError) as err:
            sock.close()
            raise TdarcError(
                f"no daemon listening on {path} ({err.strerror}); is tdarc-hil run started,"
                " and is this its --control-socket?"
            ) from err
        except PermissionError as err:
            sock.close()
            raise TdarcError(
                f"not allowed to use {path}: the socket is 0660, join the daemon's group"
            ) from err
        except TimeoutError as err:
            sock.close()
            raise TdarcError(f"daemon on {path} did not accept within {timeout_s:g} s") from err
        except OSError as err:
            sock.close()
            raise TdarcError(f"cannot connect to {path}: {err.strerror or err}") from err


def _receive_reply(sock: socket.socket, path: str | Path, command: str, timeout_s: float,
                   deadline: float) -> dict[str, Any]:
    data = bytearray()
    try:
        sock.sendall(command.encode() + b"\n")
        while not data.endswith(b"\n"):
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                raise TimeoutError
            sock.settimeout(remaining)
            chunk = sock.recv(65536)
            if not chunk:
                break
            data += chunk
    except TimeoutError as err:
        raise TdarcError(f"daemon on {path} did not answer {command!r} in {timeout_s:g} s"
                         ) from err
    except OSError as err:
        raise TdarcError(f"daemon on {path}: connection lost ({err.strerror or err})") from err
    finally:
        sock.close()
    try:
        reply: dict[str, Any] = json.loads(data)
    except ValueError as err:
        raise TdarcError(f"daemon on {path} answered {bytes(data)[:80]!r}, not JSON") from err
    if not isinstance(reply, dict):
        raise TdarcError(f"daemon on {path} answered {bytes(data)[:80]!r}, not a JSON object")
    return reply
