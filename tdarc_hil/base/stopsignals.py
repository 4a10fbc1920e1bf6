"""The signals that end a run, and the one way ``run`` and ``demo`` take them.

Every catchable signal whose default action ends the process, save the few listed below,
ends a run the orderly way: the loop notices it between two cycles, the robot is left safe
(zero, disabled torque, then DISARM, on every bus), the recording is finished and the
program exits with its documented code. The handler only notes the signal: nothing runs
inside it, so a signal never interrupts the shutdown's frames, and a second or third one
(three SIGTERMs within 10 ms) changes nothing but a count.

Once a run has stopped on a signal, more of them are ignored for the rest of the process
(it is on its way out); without one, the handlers that were there before come back.

Not in :data:`STOP_SIGNALS`:

- ``SIGPIPE`` stays ignored (Python's default): a write to a socket or pipe whose reader has
  gone fails with EPIPE where it is made (a control-socket client that left costs its
  connection, a closed standard output ends a command quietly: :mod:`tdarc_hil.cli.main`),
  and never stops the loop.
- ``SIGKILL`` and ``SIGSTOP`` cannot be caught; the boards' watchdog is what disables
  them then.
- ``SIGALRM``, ``SIGXCPU``, ``SIGXFSZ``, ``SIGVTALRM``, ``SIGPROF``: nothing in the program
  sets them up; they keep their default.
"""

from __future__ import annotations

import signal
import types
from collections.abc import Callable
from typing import Any

__all__ = ["STOP_SIGNALS", "StopSignals", "exit_code_for", "start_resource_tracker"]

#: Ends a run the orderly way (module docstring), in the order of their numbers.
STOP_SIGNALS: tuple[signal.Signals, ...] = (
    signal.SIGHUP, signal.SIGINT, signal.SIGQUIT, signal.SIGUSR1, signal.SIGUSR2,
    signal.SIGTERM)

_Handler = Callable[[int, types.FrameType | None], Any] | int | None


def exit_code_for(signum: int) -> int:
    """128 + the signal's number: what a shell shows for a program a signal ended."""
    return 128 + signum


class StopSignals:
    """A context manager: inside it each of :data:`STOP_SIGNALS` is noted, never acted on.

    ``signal`` is the first one received (None until then), ``received`` how many arrived
    in all. Only the main thread may enter it (a rule of :func:`signal.signal`); elsewhere
    it does nothing.
    """

    def __init__(self) -> None:
        self.signal: int | None = None
        self.received = 0
        self._old: dict[signal.Signals, _Handler] = {}

    @property
    def stopped(self) -> bool:
        return self.signal is not None

    @property
    def name(self) -> str:
        return "" if self.signal is None else signal.Signals(self.signal).name

    def _note(self, signum: int, frame: types.FrameType | None) -> None:
        self.received += 1
        if self.signal is None:
            self.signal = signum

    def __enter__(self) -> StopSignals:
        try:
            for s in STOP_SIGNALS:
                self._old[s] = signal.signal(s, self._note)
        except ValueError:  # not the main thread: the caller's own handlers stay
            self._restore()
        return self

    def __exit__(self, *exc: object) -> None:
        if self.signal is not None:
            # the process is on its way out: one more must not end it half-way (a
            # recording being finished, a summary being written), nor print a traceback
            for s in self._old:
                signal.signal(s, signal.SIG_IGN)
            self._old.clear()
        self._restore()

    def _restore(self) -> None:
        for s, old in self._old.items():
            signal.signal(s, old if old is not None else signal.SIG_DFL)
        self._old.clear()


def start_resource_tracker() -> None:
    """Start :mod:`multiprocessing`'s resource tracker (the shared-memory rings' janitor) with
    :data:`STOP_SIGNALS` ignored: it is in the process group, and ignores only SIGINT and
    SIGTERM itself, so a SIGHUP to the group would end it and its relaunch print
    tracebacks. A tracker already running is left as it is."""
    from multiprocessing import resource_tracker

    old: dict[signal.Signals, _Handler] = {}
    try:
        for s in STOP_SIGNALS:
            old[s] = signal.signal(s, signal.SIG_IGN)  # inherited across its exec
    except ValueError:  # not the main thread: started as it is
        pass
    try:
        resource_tracker.ensure_running()
    finally:
        for s, h in old.items():
            signal.signal(s, h if h is not None else signal.SIG_DFL)
