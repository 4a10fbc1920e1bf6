"""``tdarc-hil run --record``: the daemon's own recording, and what a killed daemon leaves."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from mcap.reader import make_reader

from tdarc_hil.cli.main import main
from tdarc_hil.telemetry.recording import read_run


def test_run_records_every_cycle_in_real_time(tmp_path: Path) -> None:
    path = tmp_path / "run.mcap"
    summary = tmp_path / "summary.json"
    tag = f"rec{os.getpid()}"
    t_before = time.time_ns()
    code = main(["--log-level", "WARNING", "run", "--interface", "virtual", "--channel",
                 f"{tag}a,{tag}b", "--seconds", "1", "--no-control-socket", "--record",
                 str(path), "--summary", str(summary)])
    rec = read_run(path)
    # no boards answer; a loaded machine may fault on overruns (exit 3): then it is recorded
    assert code == 0 or (code == 3 and rec.faults[0]["reason"] == "OVERRUNS"), code
    assert rec.complete and rec.lost == ""
    done = json.loads(summary.read_text())
    # every cycle the loop ran (an overrun skips periods: they are not cycles that ran; a
    # machine shared with other test runs skips many, so only a tenth of them is asked for)
    assert rec.recorder.n == done["cycle"] - done["skipped_periods"] >= 100
    assert rec.counts["/tdarc/ccub/cycle"] == rec.recorder.n
    assert rec.meta["lockstep"] is False
    assert done["telemetry"]["cycles_dropped"] == 0  # the sink's status, in the summary
    # log times on the Unix clock: the first cycle's wake-up plus the loop's time since
    assert rec.epoch_ns is not None and t_before < rec.epoch_ns < time.time_ns()
    with path.open("rb") as f:
        times = [(m.log_time, m.publish_time) for _, ch, m in make_reader(f).iter_messages(
            topics=["/tdarc/ccub/cycle"])]
    t_ns = (rec.recorder.view("t_s") * 1e9).round().astype(int)
    assert [lt for lt, _ in times] == [rec.epoch_ns + t for t in t_ns.tolist()]
    assert all(lt == pt for lt, pt in times)


def _workers(pid: int) -> list[int]:
    """The telemetry workers among the children of ``pid``."""
    out = []
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            try:
                with open(f"/proc/{entry}/stat", "rb") as f:
                    fields = f.read().rpartition(b")")[2].split()
                with open(f"/proc/{entry}/cmdline", "rb") as f:
                    cmdline = f.read()
            except OSError:
                continue
            if int(fields[1]) == pid and b"tdarc_hil.telemetry.worker" in cmdline:
                out.append(int(entry))
    return out


@pytest.mark.slow
def test_a_killed_daemon_leaves_a_finished_file(tmp_path: Path) -> None:
    path = tmp_path / "run.mcap"
    tag = f"kill{os.getpid()}"
    proc = subprocess.Popen(
        [sys.executable, "-m", "tdarc_hil.cli.main", "--log-level", "WARNING", "run",
         "--interface", "virtual", "--channel", f"{tag}a,{tag}b", "--seconds", "60",
         "--no-control-socket", "--record", str(path)], stderr=subprocess.PIPE)
    try:
        deadline = time.monotonic() + 20
        while not (path.exists() and path.stat().st_size > 200_000):
            assert time.monotonic() < deadline, "the daemon did not start recording"
            time.sleep(0.1)
        (worker,) = _workers(proc.pid)
        proc.send_signal(signal.SIGKILL)
        proc.wait()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        assert proc.stderr is not None
        proc.stderr.close()
    deadline = time.monotonic() + 10
    while os.path.exists(f"/proc/{worker}"):  # orphaned, it drains, finishes and exits
        assert time.monotonic() < deadline, "the worker outlived its daemon"
        time.sleep(0.05)
    rec = read_run(path)
    assert rec.complete, rec.lost
    assert rec.recorder.n > 500 and rec.cycles[0] == 0
