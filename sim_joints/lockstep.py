"""The lock-step clock: the physics advances one control period per SYNC of every bus.

:class:`LockstepDriver` drives an :class:`~sim_joints.core.EmulatorCore` on simulated time
(see :mod:`sim_joints.emulator` for the order of one period): from its own loop
(:meth:`LockstepDriver.run`, in a thread), as the service of in-process buses
(:meth:`LockstepDriver.serve_queued`, run whenever the other side waits), or one period at a
time without a loop (:meth:`LockstepDriver.step`, :meth:`LockstepDriver.drain`; for tests and
benchmarks, through :mod:`sim_joints.testing`).
"""

from __future__ import annotations

import threading
from collections.abc import Callable, Sequence
from typing import Final

from drivers import protocol as p
from sim_joints.core import EmulatorCore
from sim_joints.ports import FrameWait, Port

__all__ = ["IDLE_WAIT_S", "LockstepDriver"]

#: Longest single wait for a frame, s: how quickly the loop notices its stop event.
IDLE_WAIT_S: Final = 0.05

_SYNC_ID: Final = p.SYNC_ID
_TORQUE_LO: Final = p.TORQUE_BASE
_TORQUE_HI: Final = p.TORQUE_BASE + p.MAX_LEG_SLOTS


class LockstepDriver:
    """Lock-step on one core: a SYNC holds its bus until every bus has sent one."""

    def __init__(self, core: EmulatorCore) -> None:
        self.core = core
        self.frames = FrameWait()
        self.waiting = list(core.ports)  # the buses whose SYNC has not come yet

    def run(self, stop: threading.Event, until_ns: float) -> None:
        """Serve the buses until ``stop`` is set or the simulated time reaches ``until_ns``."""
        core = self.core
        self.waiting = list(core.ports)
        lock = core.lock
        while not stop.is_set() and core.t_ns < until_ns:
            got = self.frames.next_frame(self.waiting, IDLE_WAIT_S)
            if got is None:
                continue
            with lock:
                self.take(*got)

    def serve_queued(self) -> None:
        """Take every frame queued on the in-process buses, as the loop would take them
        (lock held): bus by bus, each up to its SYNC, until a pass finds nothing. The order
        within a bus is what matters (a frame acts on that bus's boards only), and
        :meth:`~drivers.bus.InProcessBus.take` hands a frame over without a receipt stamp or
        a frame object."""
        core = self.core
        took = True
        while took:
            took = False
            for port in tuple(self.waiting):
                pop = port.bus.take  # type: ignore[attr-defined]
                if port.drives:
                    took |= self._serve_drives(port, pop)
                    continue
                while (frame := pop()) is not None:
                    took = True
                    can_id, data = frame
                    if can_id == _SYNC_ID:
                        counter = core.receive_sync(can_id, data)
                        if counter is not None:
                            self._synced(port, counter)
                        break
                    if _TORQUE_LO <= can_id < _TORQUE_HI:
                        core.receive_torque(port, can_id, data, core.t_ns)
                    else:
                        self.take(port, data, can_id, 0)

    def _serve_drives(self, port: Port, pop: Callable[[], tuple[int, bytes] | None]) -> bool:
        """The queued frames of a bus of drives (:meth:`serve_queued`): on a CiA 402 bus up
        to its SYNC, which holds the bus as the project's own does. An ODrive bus has no
        SYNC: every frame the master sent since the last period (its cycle's torque
        commands, sent every cycle, and what an arm or a disarm added), taken when the master
        waits for the estimates, opens the next one: one period per cycle, whatever the
        cycle sent. Whether a frame was taken."""
        core = self.core
        took = False
        while (frame := pop()) is not None:
            took = True
            if core.receive_drive(port, frame[0], frame[1]) and port.protocol == "cia402":
                self._synced(port, 0)
                return True
        if took and port.protocol == "odrive":
            self._synced(port, 0)
        return took

    def take(self, port: Port, data: bytes, can_id: int, _stamp_ns: int) -> None:
        """One frame in lock-step: a SYNC holds its bus until every bus has sent one."""
        core = self.core
        if port.drives:  # (an ODrive bus: on its last axis's torque command of a cycle)
            if core.receive_drive(port, can_id, data):
                self._synced(port, 0)
            return
        frame = core.receive(port, can_id, data)
        if frame is None:
            return
        if isinstance(frame, p.SyncFrame):
            self._synced(port, frame.counter)
        else:
            core.deliver(port, frame, core.t_ns)

    def _synced(self, port: Port, counter: int) -> None:
        """``port`` sent SYNC ``counter``: it waits for the others; the last one runs the
        period."""
        port.sync = counter
        waiting = self.waiting
        waiting.remove(port)
        if not waiting:
            self.period()
            self.waiting = list(self.core.ports)

    def period(self) -> None:
        """Every bus has sent its SYNC: simulate one period, then answer them all."""
        core = self.core
        core.begin_step(core.t_ns)
        core.step(core.period_ns)
        now = core.t_ns
        core.flush_due(now)
        ports = core.ports
        first = ports[0].sync
        for port in ports:
            if port.sync != first:
                core.stats.sync_mismatches += 1
                break
        for port in ports:
            assert port.sync is not None
            if port.drives:
                core.reply_drives(port, now)
            else:
                core.reply(port, port.sync, now, now, 0.0)
            port.sync = None
        core.stats.lockstep_periods += 1  # after every reply of the period has been sent

    def step(self, counters: Sequence[int] | int) -> None:
        """Simulate one period as if SYNC ``counters`` (one per bus) had arrived."""
        core = self.core
        values = [counters] * len(core.ports) if isinstance(counters, int) else counters
        with core.lock:
            for port, counter in zip(core.ports, values, strict=True):
                port.sync = counter & p.COUNTER_MASK
                core.stats.syncs += 1
            self.period()

    def drain(self) -> int:
        """Handle the TORQUE/COMMAND frames already received; the number of frames read.

        Reads every bus until it is empty (a SYNC read here is counted and ignored).
        """
        core = self.core
        n = 0
        with core.lock:
            for port in core.ports:
                for rx in port.bus.drain():
                    n += 1
                    frame = core.receive(port, rx.can_id, rx.data)
                    if frame is not None and not isinstance(frame, p.SyncFrame):
                        core.deliver(port, frame, core.t_ns)
        return n
