"""Checked argument types of the command line: every number finite and within a stated range.

Each is an ``argparse`` ``type=``: a bad value ends the program before anything starts, in one
line (``tdarc-hil run: error: argument --seconds: 'inf' must be a finite number of seconds in
(0, 1e+07]``), exit status 2.
"""

from __future__ import annotations

import argparse
import math
import os
from collections.abc import Callable

#: ``run --seconds``: about 115 days; longer runs are "until SIGTERM" (no --seconds).
MAX_RUN_S = 1e7
#: The in-process runs (demo, compare, bench) keep every cycle in memory: one hour at 1 kHz.
MAX_INPROCESS_S = 3600.0
#: Client waits (ctl, watch): one hour.
MAX_WAIT_S = 3600.0


def _number(text: str) -> float:
    try:
        return float(text)
    except ValueError as err:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from err


def seconds(max_s: float, *, what: str = "seconds") -> Callable[[str], float]:
    """A duration: finite, > 0 and <= ``max_s``."""

    def parse(text: str) -> float:
        v = _number(text)
        if not (math.isfinite(v) and 0.0 < v <= max_s):
            raise argparse.ArgumentTypeError(
                f"{text!r} must be a finite number of {what} in (0, {max_s:g}]")
        return v

    parse.__name__ = "seconds"  # argparse names the type in its messages
    return parse


def bounded(lo: float, hi: float, *, lo_open: bool = True) -> Callable[[str], float]:
    """A finite number in ``(lo, hi]`` (or ``[lo, hi]`` with ``lo_open=False``)."""

    def parse(text: str) -> float:
        v = _number(text)
        if not (math.isfinite(v) and (v > lo if lo_open else v >= lo) and v <= hi):
            interval = f"{'(' if lo_open else '['}{lo:g}, {hi:g}]"
            raise argparse.ArgumentTypeError(f"{text!r} must be a finite number in {interval}")
        return v

    parse.__name__ = "number"
    return parse


def integer(lo: int, hi: int) -> Callable[[str], int]:
    """An integer in ``[lo, hi]``."""

    def parse(text: str) -> int:
        try:
            v = int(text)
        except ValueError as err:
            raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from err
        if not lo <= v <= hi:
            raise argparse.ArgumentTypeError(f"{text!r} must be an integer in [{lo}, {hi}]")
        return v

    parse.__name__ = "integer"
    return parse


def cpus(text: str) -> tuple[int, ...]:
    """A CPU list (``1`` or ``0,1``) of CPUs this process may run on."""
    try:
        out = tuple(int(c) for c in text.split(",") if c.strip())
    except ValueError as err:
        raise argparse.ArgumentTypeError(f"{text!r}: expected e.g. 1 or 0,1") from err
    if not out:
        raise argparse.ArgumentTypeError(f"{text!r} names no CPU")
    allowed = sorted(os.sched_getaffinity(0))
    missing = [c for c in out if c not in allowed]
    if missing:
        raise argparse.ArgumentTypeError(
            f"{text!r}: no CPU {missing[0]} here (this process may use CPUs"
            f" {','.join(map(str, allowed))})")
    return out


def spin_us(text: str) -> int:
    """Microseconds of busy-wait before each deadline: >= 0 (the config bounds it by the period)."""
    return integer(0, 100_000)(text)


def check_spin(spin: int, period_s: float) -> None:
    """``--spin-us`` must be shorter than the control period."""
    from tdarc_hil.base.errors import ConfigError

    if spin * 1e-6 >= period_s:
        raise ConfigError(f"--spin-us {spin} must be < the control period {period_s * 1e6:g} us")
