"""The board side of the real-time bench: responders on a bus, the echo bus, the ctl flood.

:class:`Responder` answers SYNC with a STATE frame per joint (threads on python-can's virtual
bus, processes on SocketCAN); :class:`EchoBus` answers inside ``send``, without a transport;
:func:`_ctl_flood` is the client that floods the control socket.
"""

from __future__ import annotations

import collections
import contextlib
import multiprocessing
import os
import threading
import time
from typing import Any

from drivers import protocol as p
from drivers.bus import CanBus, CanFilter, RxFrame, open_bus
from tdarc_hil.base.errors import TdarcError
from tdarc_hil.model.config import BusInterface, RobotConfig
from tdarc_hil.service.rt import RealtimeReport, join_realtime

#: The control-socket flood: idle connections held open, and status requests per second.
FLOOD_IDLE = 1000
FLOOD_STATUS_HZ = 100.0


def _ctl_flood(path: str, stop: Any, ready: Any, counts: Any,  # noqa: PLR0912, PLR0915
               cpus: tuple[int, ...] = ()) -> None:
    """Hold FLOOD_IDLE idle connections to ``path`` and ask ``status`` FLOOD_STATUS_HZ a second.

    Connections the server closes (busy, expired) are opened again; ``counts`` gets the number
    of status replies that were answers (``ok``) and refusals (``busy``), and of status
    connections the kernel refused because the listen queue was full.

    The flood is a client, under normal scheduling: started by the loop's process, it would
    inherit the loop's real-time policy and CPUs, and at the loop's priority on the loop's CPU
    it would hold the CPU until it blocks, which no ``tdarc-hil ctl`` does. It takes
    ``cpus`` (default: every CPU online).
    """
    import resource
    import socket

    with contextlib.suppress(OSError):
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    with contextlib.suppress(OSError):
        os.sched_setaffinity(0, cpus or range(os.cpu_count() or 1))

    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    want = FLOOD_IDLE + 64
    if soft < want:
        resource.setrlimit(resource.RLIMIT_NOFILE, (min(want, hard), hard))
    idle: list[socket.socket] = []

    def connect() -> socket.socket | None:
        s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        s.setblocking(False)
        try:
            s.connect(path)
        except OSError:
            s.close()
            return None
        return s

    ready.set()
    period = 1.0 / FLOOD_STATUS_HZ
    next_status = time.monotonic()
    pending: list[socket.socket] = []
    next_check = 0.0
    while not stop.is_set():
        now = time.monotonic()
        # the status request first, retried like ctl until its slot ends: it competes for the
        # listen queue with the idle connections, which take every place left
        if now >= next_status:
            s = connect()
            if s is not None:
                next_status += period
                try:
                    s.send(b"status\n")
                    pending.append(s)
                except OSError:
                    s.close()
            elif now >= next_status + period:
                next_status += period
                counts[2] += 1  # the listen queue stayed full (EAGAIN) for a whole period
        while len(idle) < FLOOD_IDLE:
            s = connect()
            if s is None:
                break
            idle.append(s)
        for s in list(pending):
            try:
                data = s.recv(65536)
            except BlockingIOError:
                continue
            except OSError:
                data = b""
            counts[0 if b'"ok": true' in data else 1] += 1
            pending.remove(s)
            s.close()
        if now < next_check:
            time.sleep(0.002)
            continue
        next_check = now + 0.5
        # drop the idle ones the server closed (busy or expired), to open them again
        alive = []
        for s in idle:
            try:
                gone = s.recv(4096, socket.MSG_DONTWAIT | socket.MSG_PEEK) == b""
            except BlockingIOError:
                gone = False
            except OSError:
                gone = True
            if gone:
                s.close()
            else:
                alive.append(s)
        idle = alive
        time.sleep(0.002)
    for s in idle + pending:
        s.close()


def _respond(interface: str, channel: str, nodes: tuple[int, ...], stop: Any,
             ready: Any, rt: RealtimeReport | None = None,
             notes: list[str] | None = None) -> None:
    """Answer SYNC on one bus with a STATE frame per node, ENABLED once armed.

    It blocks in ``recv`` between frames (on the virtual bus a ``select`` on the bus's
    descriptor): a polling responder would hold the GIL of the daemon's process (on the
    virtual bus they share it) and distort what is measured. With ``rt`` (a thread of the
    loop's process), it first takes the loop's scheduling (:func:`join_realtime`), and what
    was refused goes to ``notes``.
    """
    if rt is not None:
        refused = join_realtime(rt)
        if notes is not None:
            notes.extend(refused)
    filters = [CanFilter(p.SYNC_ID), CanFilter(p.COMMAND_ID)]
    with open_bus(interface, channel, filters=filters) as bus:
        enabled = False
        ready.set()
        while not stop.is_set():
            frame = bus.recv(0.05)
            if frame is None:
                continue
            if frame.can_id == p.SYNC_ID:
                counter = p.parse_sync(frame.can_id, frame.data).counter
                status = p.StatusBits.ENABLED if enabled else p.StatusBits(0)
                for node in nodes:
                    bus.send(*p.make_state_frame(node, 0.1, 0.0, counter, status))
            elif frame.can_id == p.COMMAND_ID:
                cmd = p.parse_command(frame.can_id, frame.data).command
                enabled = cmd is p.Command.ARM or (enabled and cmd is not p.Command.DISARM)


class Responder:
    """The board side for a benchmark, one worker per bus: threads on the virtual bus (they
    share the daemon's process), processes on SocketCAN.

    With ``rt`` (the loop's :class:`RealtimeReport`), the threads take the loop's scheduling
    and CPUs: they hold the loop's interpreter lock while they answer, so under normal
    scheduling the host's load would stall the loop through them, and on another CPU every
    reply would wake the loop there only for it to wait for the lock. On one CPU at the
    loop's priority, a SYNC is answered by a switch on that CPU: the loop sends it and blocks,
    the responder answers and blocks, the loop reads the replies. Processes ignore ``rt``:
    they share no lock with the loop.
    """

    def __init__(self, cfg: RobotConfig, rt: RealtimeReport | None = None):
        interface = cfg.bus.interface.value
        self._workers: list[threading.Thread | multiprocessing.process.BaseProcess] = []
        ready: list[Any] = []
        #: what the threads could not take of ``rt``
        self.notes: list[str] = []
        self.threads = cfg.bus.interface is BusInterface.VIRTUAL
        self.rt = rt if self.threads else None
        if self.threads:
            self._stop: Any = threading.Event()
            for leg in cfg.legs:
                ready.append(threading.Event())
                self._workers.append(threading.Thread(
                    target=_respond, name=f"bench-responder-{leg.channel}",
                    args=(interface, leg.channel, leg.node_ids, self._stop, ready[-1], rt,
                          self.notes)))
        else:
            ctx = multiprocessing.get_context("spawn")
            self._stop = ctx.Event()
            for leg in cfg.legs:
                ready.append(ctx.Event())
                self._workers.append(ctx.Process(
                    target=_respond, name=f"bench-responder-{leg.channel}",
                    args=(interface, leg.channel, leg.node_ids, self._stop, ready[-1])))
        for worker in self._workers:
            worker.start()
        if not all(r.wait(30.0) for r in ready):
            self.close()
            raise TdarcError("the benchmark's board responders did not start within 30 s")

    def schedstat_paths(self) -> tuple[str, ...]:
        """Each worker's ``schedstat`` (its time on the CPU and on the run queue)."""
        paths = []
        for w in self._workers:
            if isinstance(w, threading.Thread):
                paths.append(f"/proc/self/task/{w.native_id}/schedstat")
            else:
                paths.append(f"/proc/{w.pid}/schedstat")
        return tuple(paths)

    def describe(self) -> str:
        """How the responders run, for the benchmark's report."""
        kind = "threads" if self.threads else "processes"
        if self.rt is None:
            return f"{len(self._workers)} {kind}, normal scheduling"
        cpus = ",".join(map(str, self.rt.affinity))
        sched = (f"{self.rt.scheduler} {self.rt.priority}" if self.rt.priority
                 else self.rt.scheduler)
        refused = "".join(f"; {n}" for n in dict.fromkeys(self.notes))
        return f"{len(self._workers)} {kind}, the loop's scheduling ({sched}, CPUs {cpus}){refused}"

    def close(self) -> None:
        self._stop.set()
        for worker in self._workers:
            worker.join(10.0)


class EchoBus(CanBus):
    """``--interface echo``: the boards answered inside ``send``, without any transport.

    Sending a SYNC queues one pre-encoded STATE frame per node (ENABLED once an ARM command
    was sent), ``recv`` hands them back. No thread, no copy, no system call: what remains is
    the daemon's own cost (estimation, law, safety, codec, bookkeeping) and the precision of
    its sleeps: the figures the loop would show over a bus that costs nothing.
    """

    def __init__(self, channel: str, nodes: tuple[int, ...]):
        super().__init__("echo", channel)
        self._nodes = nodes
        self._enabled = False
        self._queue: collections.deque[RxFrame] = collections.deque()

    def send(self, can_id: int, data: bytes) -> bool:
        self.stats.tx_frames += 1
        if can_id == p.SYNC_ID:
            counter = p.parse_sync(can_id, data).counter
            status = p.StatusBits.ENABLED if self._enabled else p.StatusBits(0)
            now = time.monotonic_ns()
            for node in self._nodes:
                self._queue.append(RxFrame(*p.make_state_frame(node, 0.1, 0.0, counter, status),
                                           now))
        elif can_id == p.COMMAND_ID:
            cmd = p.parse_command(can_id, data).command
            self._enabled = cmd is p.Command.ARM or (self._enabled and cmd is not p.Command.DISARM)
        return True

    synchronous = True  # every reply is queued inside send: nothing comes later

    def recv(self, timeout_s: float = 0.0) -> RxFrame | None:
        if self._queue:
            self.stats.rx_frames += 1
            return self._queue.popleft()
        return None

    def wait(self, timeout_s: float) -> bool:
        return bool(self._queue)

    def _close(self) -> None:
        self._queue.clear()
