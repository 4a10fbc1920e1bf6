"""scripts/same_recording.py: two lock-step runs of one seed are the same run, another seed not."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

from tdarc_hil.service.inprocess import run_in_process
from tdarc_hil.telemetry.sink import TelemetryOptions
from tests.helpers.robot import scenario, shipped_robot

SCRIPT = Path(__file__).resolve().parents[1] / "scripts" / "same_recording.py"


def _record(path: Path, seed: int) -> Path:
    run_in_process(shipped_robot(), scenario(), 0.3, seed=seed,
                   telemetry=TelemetryOptions(publish=False, record_path=path))
    return path


def _compare(a: Path, b: Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, str(SCRIPT), str(a), str(b)],
                          capture_output=True, text=True, check=False)


def test_reruns_are_the_same_run_and_another_seed_is_not(tmp_path: Path) -> None:
    """Two runs differ in their wall-clock epoch and their in-process buses' names (the
    process id), never in what they recorded; the emulator's seed changes the samples."""
    a, b = _record(tmp_path / "a.mcap", 0), _record(tmp_path / "b.mcap", 0)
    assert a.read_bytes() != b.read_bytes()  # the epoch differs
    same = _compare(a, b)
    assert same.returncode == 0, same.stdout + same.stderr
    assert same.stdout.splitlines()[-1] == "the same run"
    other = _compare(a, _record(tmp_path / "c.mcap", 1))
    assert other.returncode == 1
    assert "/tdarc/ccub/cycle (tdarc/msg/Cycle): 300 against 300 messages, first difference" \
        in other.stdout, other.stdout
