"""``tdarc-hil export``: the shipped unit, layout and configs, as a wheel install needs them."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from tdarc_hil.base.resources import configs_dir
from tdarc_hil.cli.main import main


def test_export_unit_points_execstart_at_this_install_and_verifies(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["export", "unit", str(tmp_path)]) == 0
    written = capsys.readouterr().out.split()
    assert sorted(Path(p).name for p in written) == [
        "80-tdarc-can0.network", "80-tdarc-can1.network", "tdarc-hil.service"]
    unit = (tmp_path / "tdarc-hil.service").read_text()
    exe = Path(sys.executable).with_name("tdarc-hil")
    assert f"ExecStart={exe} run" in unit and "/opt/tdarc-hil/.venv" not in unit
    if shutil.which("systemd-analyze"):
        done = subprocess.run(["systemd-analyze", "verify", "--man=no",
                               str(tmp_path / "tdarc-hil.service")],
                              capture_output=True, text=True, check=False)
        assert (done.returncode, done.stdout + done.stderr) == (0, "")


def test_export_refuses_to_overwrite_and_writes_nothing(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    (tmp_path / "tdarc.json").write_text("mine")
    assert main(["export", "layout", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert err == (f"tdarc-hil: error: export layout: 1 file(s) exist, first"
                   f" {tmp_path / 'tdarc.json'}: nothing written (--force overwrites)\n")
    assert (tmp_path / "tdarc.json").read_text() == "mine"
    assert main(["export", "layout", str(tmp_path), "--force"]) == 0
    assert (tmp_path / "tdarc.json").read_bytes() == \
        (configs_dir() / "foxglove" / "tdarc.json").read_bytes()


def test_export_configs_copies_the_whole_shipped_tree(tmp_path: Path) -> None:
    assert main(["export", "configs", str(tmp_path / "etc")]) == 0
    src = configs_dir()
    shipped = sorted(p.relative_to(src) for p in src.rglob("*") if p.is_file())
    assert sorted(p.relative_to(tmp_path / "etc") for p in (tmp_path / "etc").rglob("*")
                  if p.is_file()) == shipped
    assert Path("ccub.toml") in shipped and Path("systemd/80-tdarc-can0.network") in shipped
    assert main(["busload", "--config", str(tmp_path / "etc" / "ccub.toml")]) == 0
