"""Every output written safely: never through a symlink it did not create, complete or not at
all, a full disk in one line with nothing left behind, output paths checked at start-up.

A full disk is a file-size limit (RLIMIT_FSIZE, SIGXFSZ ignored so that a write fails with
EFBIG) set in the child process only: the same path through the code as ENOSPC.
"""

from __future__ import annotations

import resource
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from tdarc_hil.base.errors import OutputError
from tdarc_hil.base.outputs import atomic_output, check_output, write_text
from tdarc_hil.cli.main import main

ROOT = Path(__file__).resolve().parents[1]


def _cli(*args: str, fsize: int | None = None,
         cwd: Path = ROOT) -> subprocess.CompletedProcess[str]:
    def limit() -> None:
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
        if fsize is not None:
            resource.setrlimit(resource.RLIMIT_FSIZE, (fsize, fsize))

    return subprocess.run([sys.executable, "-m", "tdarc_hil", *args], cwd=cwd, text=True,
                          capture_output=True, timeout=300, preexec_fn=limit, check=False)


def _one_line(stderr: str) -> str:
    assert "Traceback" not in stderr, stderr
    lines = [line for line in stderr.splitlines() if line.strip()]
    assert len(lines) == 1, stderr
    return lines[0]


def _leftovers(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.rglob(".*.tmp"))


# -- the helper --------------------------------------------------------------------------

def test_a_symlink_in_place_of_an_output_is_refused_not_followed(tmp_path: Path) -> None:
    outside = tmp_path / "outside.txt"
    link = tmp_path / "report.md"
    link.symlink_to(outside)  # dangling: writing through it would create outside.txt
    with pytest.raises(OutputError, match=r"report\.md is a symbolic link: not written"):
        write_text(link, "x", what="report")
    assert not outside.exists() and link.is_symlink()
    outside.write_text("theirs")
    with pytest.raises(OutputError, match="symbolic link"):
        write_text(link, "x", what="report")
    assert outside.read_text() == "theirs"


def test_a_failed_write_leaves_the_old_file_and_no_temporary(tmp_path: Path) -> None:
    target = tmp_path / "summary.json"
    target.write_text("old")
    with pytest.raises(ValueError, match="half-way"), atomic_output(target) as f:
        f.write(b"new, partial")
        raise ValueError("half-way")
    assert target.read_text() == "old"
    assert _leftovers(tmp_path) == []


@pytest.mark.parametrize("where", ["missing-folder", "a-file-as-folder", "a-directory"])
def test_check_output_refuses_what_cannot_be_written(tmp_path: Path, where: str) -> None:
    (tmp_path / "file").write_text("")
    (tmp_path / "dir").mkdir()
    path = {"missing-folder": tmp_path / "nope" / "s.json",
            "a-file-as-folder": tmp_path / "file" / "s.json",
            "a-directory": tmp_path / "dir"}[where]
    with pytest.raises(OutputError, match="--summary"):
        check_output(path, what="--summary")


# -- export ------------------------------------------------------------------------------

@pytest.mark.parametrize("force", [False, True], ids=["plain", "force"])
def test_export_never_writes_through_a_symlink_in_dest(tmp_path: Path, force: bool,
                                                        capsys: pytest.CaptureFixture[str]
                                                        ) -> None:
    dest, outside = tmp_path / "dest", tmp_path / "outside.json"
    dest.mkdir()
    (dest / "tdarc.json").symlink_to(outside)
    if force:
        outside.write_text("theirs")
    assert main(["export", "layout", str(dest), *(["--force"] if force else [])]) == 2
    err = capsys.readouterr().err
    assert "tdarc.json is a symbolic link: not written through it" in err, err
    assert (outside.read_text() == "theirs") if force else not outside.exists()


def test_export_on_a_full_disk_is_one_line_and_leaves_nothing(tmp_path: Path) -> None:
    dest = tmp_path / "etc"
    out = _cli("export", "configs", str(dest), fsize=4096)
    line = _one_line(out.stderr)
    assert out.returncode == 2
    assert "cannot write it: File too large" in line and "were removed" in line, line
    assert not dest.exists() or list(dest.rglob("*")) == [], list(dest.rglob("*"))
    again = _cli("export", "configs", str(dest))  # a rerun is not refused
    assert again.returncode == 0, again.stderr


# -- start-up checks and full disks of the commands -----------------------------------------

def test_run_summary_to_an_unwritable_path_is_refused_before_the_run(tmp_path: Path) -> None:
    out = _cli("run", "--interface", "virtual", "--lockstep", "--seconds", "1",
               "--no-control-socket", "--summary", str(tmp_path / "no" / "s.json"))
    line = _one_line(out.stderr)
    assert out.returncode == 2
    assert line == (f"tdarc-hil: error: --summary {tmp_path / 'no' / 's.json'}: the folder"
                    f" {tmp_path / 'no'} does not exist")


def test_a_record_path_through_a_symlink_is_refused_at_start(tmp_path: Path) -> None:
    (tmp_path / "r.mcap").symlink_to(tmp_path / "elsewhere.mcap")
    out = _cli("run", "--interface", "virtual", "--lockstep", "--seconds", "1",
               "--no-control-socket", "--record", str(tmp_path / "r.mcap"))
    line = _one_line(out.stderr)
    assert out.returncode == 2 and "r.mcap is a symbolic link" in line, line
    assert not (tmp_path / "elsewhere.mcap").exists()


def test_demo_on_a_full_disk_gives_no_traceback_and_no_partial_file(tmp_path: Path) -> None:
    out_dir = tmp_path / "demo"
    # not recorded: the telemetry ring in /dev/shm is beyond this limit too
    out = _cli("demo", "--seconds", "3", "--out", str(out_dir), "--no-record", "-q",
               fsize=100_000)
    assert out.returncode == 2, out.stderr
    assert "Traceback" not in out.stderr, out.stderr
    assert out.stderr.splitlines()[-1].startswith("tdarc-hil: error: "), out.stderr
    assert "File too large" in out.stderr.splitlines()[-1]
    assert _leftovers(out_dir) == []
    assert not (out_dir / "report.md").exists()
    for png in out_dir.glob("*.png"):  # those written are whole
        assert png.read_bytes().endswith(b"IEND\xaeB`\x82"), png
