"""Robot configs for tests: a modified copy of the shipped ``configs/ccub.toml``.

:func:`variant` changes the text (each change must match, so that a test never runs the
shipped config by mistake); :func:`relaxed_config` is the vcan tests' config for a slow guest.
"""

from __future__ import annotations

import os
import re
from pathlib import Path

from tdarc_hil.base.resources import config_path

__all__ = ["CCUB", "IN_UML", "WATCHDOG_S", "relaxed_config", "variant"]

#: The shipped robot config.
CCUB = config_path("ccub.toml")

#: Inside User-Mode Linux (the vcan harness sets it).
IN_UML = bool(os.environ.get("TDARC_IN_UML"))
#: The boards' watchdog in the relaxed config: the robot's 20 ms natively; inside UML, where
#: the guest stalls for 10-20 ms at times (more on a loaded host), 250 ms.
WATCHDOG_S = 0.25 if IN_UML else 0.020


def variant(tmp_path: Path, *changes: tuple[str, str], name: str = "robot.toml",
            base: Path = CCUB) -> Path:
    """``base`` (``ccub.toml``) with each ``(old, new)`` replaced once, written to
    ``tmp_path / name``.

    Raises AssertionError naming an ``old`` that is not in the file.
    """
    text = base.read_text()
    for old, new in changes:
        assert old in text, f"{old!r} is not in {base}"
        text = text.replace(old, new, 1)
    path = tmp_path / name
    path.write_text(text)
    return path


def relaxed_config(tmp_path: Path, base: Path = CCUB) -> Path:
    """``base`` (ccub.toml, or a drive protocol's config) with limits for a slow guest: a
    scheduling hiccup of the guest must not look like a robot fault. Inside User-Mode Linux
    (one CPU, every system call 10-90 us, wake-ups in milliseconds) a SYNC-to-reply round trip
    rarely fits 1 ms, so the tests that need the robot RUNNING in real time run at 250 Hz
    there; natively they run at the robot's 1 kHz. The drives' own timers follow: an ODrive
    axis's estimates every period and its watchdog, the drives' heartbeats."""
    text = base.read_text()
    arm = re.search(r"arm_timeout_s = [0-9.]+ ", text)
    assert arm is not None, f"no arm_timeout_s in {base}"
    changes = [
        ("stale_periods = 3 ", f"stale_periods = {250 if IN_UML else 50} "),
        # the most the config allows: only more overruns than cycles without one would fault
        ("max_overruns = 20 ", "max_overruns = 499 "),
        (arm[0], "arm_timeout_s = 10.0 "),
    ]
    if IN_UML:
        changes += [
            ("period_s = 0.001 ", "period_s = 0.004 "),
            ("reply_deadline_s = 0.0006 ", "reply_deadline_s = 0.0035 "),
            # below the 125 Hz Nyquist frequency of 250 Hz sampling
            ("velocity_cutoff_hz = 200.0 ", "velocity_cutoff_hz = 100.0 "),
            ("watchdog_s = 0.020 ", f"watchdog_s = {WATCHDOG_S} "),
        ]
    if IN_UML and "[legs.odrive]" in text:
        changes += [("encoder_rate_ms = 1 ", "encoder_rate_ms = 4 ")] * 2
        changes += [("watchdog_timeout_s = 0.02 ", f"watchdog_timeout_s = {WATCHDOG_S} ")] * 2
        changes += [("heartbeat_rate_ms = 100 ", "heartbeat_rate_ms = 250 ")] * 2
    if IN_UML and "[legs.cia402]" in text:
        changes += [("heartbeat_ms = 100 ", "heartbeat_ms = 250 ")] * 2
    return variant(tmp_path, *changes, name=f"{base.stem}-relaxed.toml", base=base)
