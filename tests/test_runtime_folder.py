"""The control socket's fallback folder ($TMPDIR/tdarc-hil-<uid> without XDG_RUNTIME_DIR) is
private: made 0700, refused in one line naming the fix when another user could change it
(as ssh-agent and tmux refuse theirs). Real processes, real folders; root here chowns."""

from __future__ import annotations

import os
import stat
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _cli(tmp: Path, *args: str) -> subprocess.CompletedProcess[str]:
    env = {k: v for k, v in os.environ.items()
           if k not in ("XDG_RUNTIME_DIR", "RUNTIME_DIRECTORY")}
    env["TMPDIR"] = str(tmp)
    return subprocess.run([sys.executable, "-m", "tdarc_hil", *args], cwd=ROOT, env=env,
                          text=True, capture_output=True, timeout=120, check=False)


def test_run_makes_the_folder_0700(tmp_path: Path) -> None:
    out = _cli(tmp_path, "run", "--interface", "virtual", "--lockstep", "--seconds", "0.05")
    assert out.returncode == 0, out.stderr
    folder = tmp_path / f"tdarc-hil-{os.getuid()}"
    assert stat.S_IMODE(folder.stat().st_mode) == 0o700
    assert folder.stat().st_uid == os.getuid()


@pytest.mark.parametrize("kind", ["other-owner", "world-writable", "group-writable",
                                  "symlink", "a-file"])
@pytest.mark.parametrize("command", ["run", "ctl"])
def test_a_folder_others_could_change_is_refused(tmp_path: Path, kind: str,
                                                 command: str) -> None:
    folder = tmp_path / f"tdarc-hil-{os.getuid()}"
    if kind == "symlink":
        (tmp_path / "theirs").mkdir(mode=0o700)
        folder.symlink_to(tmp_path / "theirs")
    elif kind == "a-file":
        folder.write_text("")
    else:
        folder.mkdir(mode=0o700)
        if kind == "other-owner":
            if os.getuid() != 0:
                pytest.skip("only root can give a folder to another user")
            os.chown(folder, 12345, 12345)
        else:
            os.chmod(folder, 0o777 if kind == "world-writable" else 0o770)
    args = (["run", "--interface", "virtual", "--lockstep", "--seconds", "0.05"]
            if command == "run" else ["ctl", "status"])
    out = _cli(tmp_path, *args)
    assert out.returncode == 2, out.stderr
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in out.stderr, out.stderr
    assert lines[0].startswith(f"tdarc-hil: error: control socket folder {folder}"), lines
    assert "refused" in lines[0] and ("rm -r" in lines[0] or "chmod 700" in lines[0]), lines
    assert not (folder / "tdarc-hil").exists() or (kind == "symlink" and not (
        tmp_path / "theirs" / "tdarc-hil").exists())
