"""Functions for the ``function`` kind of sweep in the tests; imported by the Dask workers."""

from __future__ import annotations

import os
import time


def square(x: int, delay_s: float = 0.0) -> dict[str, float]:
    """x squared; fails for x = 3 (a run that raises is recorded, not lost)."""
    if delay_s:
        time.sleep(delay_s)
    if x == 3:
        raise ValueError(f"x = {x} is unlucky")
    return {"y": float(x * x), "pid": float(os.getpid())}


def crash(x: int) -> dict[str, float]:
    """Kills its worker process for x = 1, every time (as a crash in a native library would)."""
    if x == 1:
        os._exit(3)
    return {"y": float(x)}
