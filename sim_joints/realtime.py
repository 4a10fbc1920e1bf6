"""The real-time clock: the physics advances in fixed sub-steps on ``time.monotonic_ns``.

:class:`RealtimeDriver` drives an :class:`~sim_joints.core.EmulatorCore` on the host's clock
(see :mod:`sim_joints.emulator`): it sleeps until a frame arrives, a reply is due or
:data:`MAX_SLEEP_SUBSTEPS` sub-steps have passed, steps the physics through the sub-steps due
by then, and answers the frames: a SYNC samples the encoders at once and its STATE frames
leave ``reply_latency_s`` (plus any injected delay) later. The boards' timers run at each
sub-step's time; what they send (a heartbeat, a watchdog's EMCY) leaves when that sub-step is
stepped: on a silent bus at most ``MAX_SLEEP_SUBSTEPS`` sub-steps late. Drives of the other
protocols (CiA 402, ODrive) take their raw frames as they come; a CiA 402 SYNC is answered at
once with the drives' TPDOs, and their own timers (heartbeats, an ODrive axis's cyclic
estimates) run after every sub-step, so that with a bus of drives the loop wakes every
sub-step. In real time the emulated CiA 402 drives start as after power-on: the master sets
them up over the bus (``tdarc-hil run`` through canopen). Fallen more than
:data:`MAX_CATCHUP_SUBSTEPS` behind, it counts an overrun and drops the lost time rather than
racing to catch up.
"""

from __future__ import annotations

import threading
import time
from typing import Final

from drivers import protocol as p
from sim_joints.core import EmulatorCore
from sim_joints.ports import FrameWait, Port

__all__ = ["MAX_CATCHUP_SUBSTEPS", "MAX_FRAMES_PER_WAKE", "MAX_SLEEP_SUBSTEPS", "RealtimeDriver"]

#: Real time: sub-steps the emulator catches up at most before it drops the lost time.
MAX_CATCHUP_SUBSTEPS: Final = 20
#: Real time: sub-steps the loop may sleep through while no frame comes (2 ms of MuJoCo's
#: 0.5 ms step); it steps them on waking, before it handles a frame. A wake-up per sub-step
#: would cost a host where system calls are dear (User-Mode Linux: all its CPU time).
MAX_SLEEP_SUBSTEPS: Final = 4
#: Frames the real-time loop handles in a row before it looks at the physics clock again.
MAX_FRAMES_PER_WAKE: Final = 64


class RealtimeDriver:
    """Real time on one core, replies ``reply_latency_s`` after their SYNC."""

    def __init__(self, core: EmulatorCore, reply_latency_s: float) -> None:
        self.core = core
        self.reply_latency_s = reply_latency_s
        self.frames = FrameWait()
        self._wall0_ns = self._lag_ns = self._next_ns = 0
        #: the buses of drives, whose timers run after every sub-step
        self._drive_ports: list[Port] = [port for port in core.ports if port.drives]

    def run(self, stop: threading.Event, until_ns: float) -> None:
        """Serve the buses until ``stop`` is set or the simulated time reaches ``until_ns``."""
        core = self.core
        latency_ns = self.reply_latency_s * 1e9
        ports = core.ports
        lock = core.lock
        next_frame = self.frames.next_frame
        catch_up = self._catch_up
        # drives keep timers of their own (an ODrive axis's estimates every few ms): with a
        # bus of them the loop wakes every sub-step
        idle_ns = 0 if self._drive_ports else (MAX_SLEEP_SUBSTEPS - 1) * core.sub_ns
        self._wall0_ns = time.monotonic_ns() - core.t_ns
        self._lag_ns = 0
        self._next_ns = time.monotonic_ns() + core.sub_ns
        while not stop.is_set() and core.t_ns < until_ns:
            now = catch_up()
            if core.pending:
                with lock:
                    core.flush_due(now)
            wake: float = self._next_ns + idle_ns
            if core.pending:
                wake = min(wake, core.pending[0][0])
            got = next_frame(ports, max(wake - now, 0) * 1e-9)
            if got is None:
                continue
            catch_up()  # the physics at the frame's time first: a SYNC samples it
            # what has arrived is answered before the physics steps again (up to a bound, so a
            # flood cannot stop the physics): on a host too slow for real time, stepping between
            # single frames would let them pile up and every reply come late
            handled = 0
            while got is not None:
                port, data, can_id, stamp_ns = got
                with lock:
                    if port.drives:  # raw frames; a CiA 402 SYNC is answered at once
                        if core.receive_drive(port, can_id, data) and port.protocol == "cia402":
                            core.answer_drive_sync(port, core.t_ns)
                    elif (frame := core.receive(port, can_id, data)) is not None:
                        board_ns = stamp_ns - self._wall0_ns - self._lag_ns
                        if isinstance(frame, p.SyncFrame):
                            core.reply(port, frame.counter, board_ns, stamp_ns, latency_ns)
                        else:
                            core.deliver(port, frame, board_ns)
                handled += 1
                if handled == MAX_FRAMES_PER_WAKE:
                    break  # the rest after the physics has had its turn
                got = next_frame(ports, 0.0)

    def _catch_up(self) -> int:
        """Step the physics through every sub-step due by now; returns now (monotonic ns).

        More than :data:`MAX_CATCHUP_SUBSTEPS` behind, the lost time is dropped (an overrun)."""
        now = time.monotonic_ns()
        next_ns = self._next_ns
        if now < next_ns:
            return now
        core = self.core
        sub_ns = core.sub_ns
        behind = (now - next_ns) // sub_ns + 1
        with core.lock:
            if behind > MAX_CATCHUP_SUBSTEPS:
                core.stats.overruns += 1
                core.stats.dropped_s += (behind - 1) * sub_ns * 1e-9
                self._lag_ns += (behind - 1) * sub_ns
                next_ns += (behind - 1) * sub_ns
                behind = 1
            drive_ports = self._drive_ports
            for _ in range(behind):
                core.begin_step(core.t_ns)
                core.step(sub_ns)
                for port in drive_ports:
                    core.tick_drives(port, core.t_ns)
        self._next_ns = next_ns + behind * sub_ns
        return time.monotonic_ns()
