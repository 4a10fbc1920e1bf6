"""Every command ends quietly when its standard output is closed (``... | head -0``): exit 141,
as a program that SIGPIPE ends, and nothing on stderr but what the command says anyway.

The reader's end of the pipe is closed before the command starts, so that every write to
stdout fails: no race with a reader that has not yet gone.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from tdarc_hil.cli.main import EXIT_CLOSED_PIPE

ROOT = Path(__file__).resolve().parents[1]

SWEEP = """\
[sweep]
name = "tiny"
kind = "paper"
[fixed]
L = 0.001
T = 0.2
[[axes]]
param = "controller"
values = ["tdc", "tdarc"]
"""


def _closed_stdout(*args: str, cwd: Path) -> subprocess.CompletedProcess[str]:
    r, w = os.pipe()
    os.close(r)
    try:
        return subprocess.run([sys.executable, "-m", "tdarc_hil", *args], stdout=w,
                              stderr=subprocess.PIPE, text=True, cwd=cwd, timeout=300,
                              check=False)
    finally:
        os.close(w)


@pytest.fixture(scope="module")
def recording(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from tests.helpers.robot import recorded_run

    path = tmp_path_factory.mktemp("pipe") / "run.mcap"
    recorded_run(path, seconds=0.5)
    return path


@pytest.mark.parametrize("command", ["demo", "report", "compare", "busload", "sweep",
                                     "paper run", "paper fig1", "export", "--help"])
def test_a_closed_stdout_ends_the_command_quietly(tmp_path: Path, recording: Path,
                                                  command: str) -> None:
    (tmp_path / "tiny.toml").write_text(SWEEP)
    args = {
        "demo": ["demo", "--seconds", "0.3", "--out", str(tmp_path / "d"), "-q"],
        "report": ["report", str(recording), "--no-plots"],
        "compare": ["compare", "--seconds", "0.3", "--jobs", "1", "--no-plots", "-q"],
        "busload": ["busload"],
        "sweep": ["sweep", str(tmp_path / "tiny.toml"), "--workers", "0", "--no-plots",
                  "--out", str(tmp_path / "sw")],
        "paper run": ["paper", "run", "--T", "0.5"],
        "paper fig1": ["paper", "fig1", "--out", str(tmp_path / "p")],
        "export": ["export", "layout", str(tmp_path / "x")],
        "--help": ["--help"],
    }[command]
    out = _closed_stdout(*args, cwd=tmp_path)
    assert "Traceback" not in out.stderr and "BrokenPipe" not in out.stderr, out.stderr
    assert "Exception ignored" not in out.stderr, out.stderr
    # --help: argparse itself ignores a failed write of its text and exits 0
    assert out.returncode == (0 if command == "--help" else EXIT_CLOSED_PIPE), out.stderr
