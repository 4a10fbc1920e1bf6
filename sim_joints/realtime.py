"""The real-time clock: the physics advances in fixed sub-steps on ``time.monotonic_ns``.

:class:`RealtimeDriver` drives an :class:`~sim_joints.core.EmulatorCore` on the host's clock
(see :mod:`sim_joints.emulator`): between sub-steps it answers frames as they arrive; a SYNC
samples the encoders at once and its STATE frames leave ``reply_latency_s`` (plus any injected
delay) later. Fallen more than :data:`MAX_CATCHUP_SUBSTEPS` behind, it counts an overrun and
drops the lost time rather than racing to catch up.
"""

from __future__ import annotations

import threading
import time
from typing import Final

from drivers import protocol as p
from sim_joints.core import EmulatorCore
from sim_joints.ports import FrameWait

__all__ = ["MAX_CATCHUP_SUBSTEPS", "MAX_FRAMES_PER_WAKE", "RealtimeDriver"]

#: Real time: sub-steps the emulator catches up at most before it drops the lost time.
MAX_CATCHUP_SUBSTEPS: Final = 20
#: Frames the real-time loop handles in a row before it looks at the physics clock again.
MAX_FRAMES_PER_WAKE: Final = 64


class RealtimeDriver:
    """Real time on one core, replies ``reply_latency_s`` after their SYNC."""

    def __init__(self, core: EmulatorCore, reply_latency_s: float) -> None:
        self.core = core
        self.reply_latency_s = reply_latency_s
        self.frames = FrameWait()
        self._wall0_ns = self._lag_ns = 0

    def run(self, stop: threading.Event, until_ns: float) -> None:
        """Serve the buses until ``stop`` is set or the simulated time reaches ``until_ns``."""
        core = self.core
        sub_ns = core.sub_ns
        latency_ns = self.reply_latency_s * 1e9
        ports = core.ports
        lock = core.lock
        next_frame = self.frames.next_frame
        self._wall0_ns = time.monotonic_ns() - core.t_ns
        self._lag_ns = 0
        next_ns = time.monotonic_ns() + sub_ns
        while not stop.is_set() and core.t_ns < until_ns:
            now = time.monotonic_ns()
            if now >= next_ns:
                behind = (now - next_ns) // sub_ns + 1
                with lock:
                    if behind > MAX_CATCHUP_SUBSTEPS:
                        core.stats.overruns += 1
                        core.stats.dropped_s += (behind - 1) * sub_ns * 1e-9
                        self._lag_ns += (behind - 1) * sub_ns
                        next_ns += (behind - 1) * sub_ns
                        behind = 1
                    for _ in range(behind):
                        core.begin_step(core.t_ns)
                        core.step(sub_ns)
                next_ns += behind * sub_ns
                now = time.monotonic_ns()
            if core.pending:
                with lock:
                    core.flush_due(now)
            wake = next_ns if not core.pending else min(next_ns, core.pending[0][0])
            got = next_frame(ports, max(wake - now, 0) * 1e-9)
            # what has arrived is answered before the physics steps again (up to a bound, so a
            # flood cannot stop the physics): on a host too slow for real time, stepping between
            # single frames would let them pile up and every reply come late
            handled = 0
            while got is not None:
                port, data, can_id, stamp_ns = got
                with lock:
                    frame = core.receive(port, can_id, data)
                    if frame is not None:
                        board_ns = stamp_ns - self._wall0_ns - self._lag_ns
                        if isinstance(frame, p.SyncFrame):
                            core.reply(port, frame.counter, board_ns, stamp_ns, latency_ns)
                        else:
                            core.deliver(port, frame, board_ns)
                handled += 1
                if handled == MAX_FRAMES_PER_WAKE:
                    break  # the rest after the physics has had its turn
                got = next_frame(ports, 0.0)
