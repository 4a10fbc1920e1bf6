"""Local control of a running daemon over a UNIX stream socket (mode 0660, no network).

The protocol is one request line per connection (``status``, ``arm``, ``disarm``, ``clear``)
answered by one JSON object line, then the daemon closes the connection. The daemon's side,
:class:`ControlServer`, never blocks: the loop calls :meth:`ControlServer.poll` once in a
while and it serves whatever has arrived. The client side is :func:`request`.
"""

from __future__ import annotations

import contextlib
import json
import os
import socket
import stat
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from tdarc_hil.errors import ConfigError, TdarcError

COMMANDS = ("status", "arm", "disarm", "clear")
_MAX_REQUEST = 256
_CLIENT_TIMEOUT_NS = 1_000_000_000

Handler = Callable[[str], dict[str, Any]]


def default_socket_path(robot: str) -> Path:
    """``/run/tdarc-hil/<robot>.sock`` under systemd, else in ``$XDG_RUNTIME_DIR`` or /tmp."""
    runtime = os.environ.get("RUNTIME_DIRECTORY")  # set by systemd's RuntimeDirectory=
    if runtime:
        return Path(runtime.split(":")[0]) / f"{robot}.sock"
    base = os.environ.get("XDG_RUNTIME_DIR") or f"/tmp/tdarc-hil-{os.getuid()}"
    return Path(base) / "tdarc-hil" / f"{robot}.sock"


class ControlServer:
    """The daemon's end: a non-blocking listening socket served from the control loop."""

    def __init__(self, path: str | Path, handler: Handler | None = None):
        self.path = Path(path)
        #: Answers one command; None until the daemon behind it exists ("starting").
        self.handler = handler
        self._pending: list[tuple[socket.socket, bytearray, int]] = []
        self.path.parent.mkdir(parents=True, exist_ok=True, mode=0o750)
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
            sock.bind(str(self.path))
        finally:
            os.umask(old)
        os.chmod(self.path, 0o660)
        sock.listen(4)
        sock.setblocking(False)
        self._sock: socket.socket | None = sock

    def poll(self, now_ns: int) -> None:
        """Accept and answer whatever requests have arrived; never blocks."""
        sock = self._sock
        if sock is None:
            return
        while True:
            try:
                conn, _ = sock.accept()
            except (BlockingIOError, InterruptedError):
                break
            conn.setblocking(False)
            self._pending.append((conn, bytearray(), now_ns))
        if not self._pending:
            return
        still: list[tuple[socket.socket, bytearray, int]] = []
        for conn, received, t0 in self._pending:
            try:
                chunk = conn.recv(_MAX_REQUEST)
            except (BlockingIOError, InterruptedError):
                chunk = None
            except OSError:
                conn.close()
                continue
            if chunk is not None:
                received.extend(chunk)
            if b"\n" in received or (chunk == b"" and received) or len(received) >= _MAX_REQUEST:
                self._answer(conn, bytes(received).split(b"\n", 1)[0])
            elif chunk == b"" or now_ns - t0 > _CLIENT_TIMEOUT_NS:
                conn.close()
            else:
                still.append((conn, received, t0))
        self._pending = still

    def _answer(self, conn: socket.socket, raw: bytes) -> None:
        command = raw.decode("utf-8", "replace").strip()
        if command in COMMANDS and self.handler is not None:
            reply = self.handler(command)
        elif command in COMMANDS:
            reply = {"ok": False, "error": "the daemon is starting"}
        else:
            reply = {"ok": False, "error": f"unknown command {command!r}; one of "
                     + ", ".join(COMMANDS)}
        with contextlib.suppress(OSError):
            conn.send(json.dumps(reply).encode() + b"\n")
        conn.close()

    def close(self) -> None:
        for conn, _, _ in self._pending:
            conn.close()
        self._pending = []
        if self._sock is not None:
            self._sock.close()
            self._sock = None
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


def request(path: str | Path, command: str, timeout_s: float = 2.0) -> dict[str, Any]:
    """Send one command to a daemon and return its JSON reply."""
    if command not in COMMANDS:
        raise ConfigError(f"unknown control command {command!r}; one of {', '.join(COMMANDS)}")
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM | socket.SOCK_CLOEXEC)
    sock.settimeout(timeout_s)
    deadline = time.monotonic() + timeout_s
    try:
        try:
            sock.connect(str(path))
        except (FileNotFoundError, ConnectionRefusedError) as err:
            raise TdarcError(
                f"no daemon listening on {path} ({err.strerror}); is tdarc-hil run started,"
                " and is this its --control-socket?"
            ) from err
        except PermissionError as err:
            raise TdarcError(
                f"not allowed to use {path}: the socket is 0660, join the daemon's group"
            ) from err
        sock.sendall(command.encode() + b"\n")
        data = bytearray()
        while not data.endswith(b"\n"):
            if time.monotonic() > deadline:
                raise TdarcError(f"daemon on {path} did not answer {command!r} in {timeout_s} s")
            chunk = sock.recv(65536)
            if not chunk:
                break
            data += chunk
    except TimeoutError as err:
        raise TdarcError(f"daemon on {path} did not answer {command!r} in {timeout_s} s") from err
    finally:
        sock.close()
    try:
        reply: dict[str, Any] = json.loads(data)
    except ValueError as err:
        raise TdarcError(f"daemon on {path} answered {bytes(data)[:80]!r}, not JSON") from err
    return reply
