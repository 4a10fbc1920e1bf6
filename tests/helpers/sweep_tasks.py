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
