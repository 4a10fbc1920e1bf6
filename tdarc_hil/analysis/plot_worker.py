"""``python -m tdarc_hil.analysis.plot_worker FD NICE``: one process of a
:class:`~tdarc_hil.analysis.plots.Plotter`.

It lowers its priority by ``NICE`` before anything else (its imports included), then serves
figures on the socket ``FD`` (:func:`tdarc_hil.analysis.plots.serve`) until the parent sends
None or goes away; then it ends at once, without the interpreter's teardown.
"""

from __future__ import annotations

import contextlib
import os
import sys


def main(argv: list[str]) -> int:
    fd, nice = int(argv[0]), int(argv[1])
    with contextlib.suppress(OSError):
        os.nice(nice)
    from multiprocessing.connection import Connection

    from tdarc_hil.analysis.plots import serve

    serve(Connection(fd))
    return 0


if __name__ == "__main__":
    code = main(sys.argv[1:])
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)  # no interpreter teardown (the parent waits for it): nothing is left to do
