"""``python -m tdarc_hil.analysis.plot_worker NICE FD [FD ...]``: the processes of a
:class:`~tdarc_hil.analysis.plots.Plotter`.

It lowers its priority by ``NICE`` before anything else (its imports included), imports
matplotlib, then forks one process for each ``FD`` after the first (each keeps its own
socket), and every process serves figures on its socket
(:func:`tdarc_hil.analysis.plots.serve`) until the parent sends None or goes away; then it
ends at once, without the interpreter's teardown, the first once the others have ended.

The terminating signals of :data:`~tdarc_hil.base.stopsignals.STOP_SIGNALS` are ignored
(a Ctrl-C or a SIGTERM to the process group is the parent's to act on: it stops its run and
closes these), and a parent that went away mid-answer ends a process quietly.
"""

from __future__ import annotations

import contextlib
import os
import signal
import sys


def main(argv: list[str]) -> int:
    from tdarc_hil.base.stopsignals import STOP_SIGNALS

    for s in STOP_SIGNALS:
        signal.signal(s, signal.SIG_IGN)
    nice, fds = int(argv[0]), [int(a) for a in argv[1:]]
    with contextlib.suppress(OSError):
        os.nice(nice)
    from multiprocessing.connection import Connection

    from tdarc_hil.analysis.plots import pyplot, serve
    from tdarc_hil.base.errors import MissingExtraError

    with contextlib.suppress(MissingExtraError):  # each process says so on its socket
        pyplot()  # imported once, before the fork: the others share it
    children = []
    for i, fd in enumerate(fds[1:], start=1):
        pid = os.fork()
        if pid == 0:  # one socket's process: never returns into this loop
            code = 1
            try:
                for other in (fds[0], *fds[i + 1:]):  # those before it are closed here
                    os.close(other)
                serve(Connection(fd))
                code = 0
            finally:
                sys.stdout.flush()
                sys.stderr.flush()
                os._exit(code)
        children.append(pid)
        os.close(fd)
    serve(Connection(fds[0]))
    for pid in children:
        with contextlib.suppress(ChildProcessError):
            os.waitpid(pid, 0)
    return 0


if __name__ == "__main__":
    code = main(sys.argv[1:])
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)  # no interpreter teardown (the parent waits for it): nothing is left to do
