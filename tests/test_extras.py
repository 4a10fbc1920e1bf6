"""The install's optional parts: a control PC without mujoco, matplotlib or cantools.

Each test runs ``tdarc-hil`` in a fresh interpreter in which the optional modules cannot be
imported (``sys.modules[name] = None``, what Python does for a module that is not installed).
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from tdarc_hil.base.resources import config_path
from tdarc_hil.model.config import load_robot
from tdarc_hil.model.scenario import Scenario
from tdarc_hil.service.inprocess import run_in_process
from tdarc_hil.telemetry.sink import TelemetryOptions

REPO = Path(__file__).resolve().parents[1]
OPTIONAL = ("mujoco", "matplotlib", "cantools")


def _without(blocked: tuple[str, ...], *argv: str, cwd: Path) -> subprocess.CompletedProcess[str]:
    code = ("import sys\n"
            f"for name in {blocked!r}: sys.modules[name] = None\n"
            "from tdarc_hil.cli.main import main\n"
            "sys.exit(main(sys.argv[1:]))\n")
    return subprocess.run([sys.executable, "-c", code, *argv], capture_output=True, text=True,
                          cwd=cwd, timeout=120, check=False)


@pytest.mark.parametrize(("argv", "extra"), [
    (("demo", "--seconds", "0.1"), "emulator"),
    (("compare", "--seconds", "0.1"), "emulator"),
], ids=["demo", "compare"])
def test_a_command_that_needs_the_emulator_names_the_extra_and_starts_nothing(
        argv: tuple[str, ...], extra: str, tmp_path: Path) -> None:
    done = _without(OPTIONAL, *argv, "--out" if argv[0] == "demo" else "--seed",
                    str(tmp_path / "out") if argv[0] == "demo" else "0", cwd=tmp_path)
    assert done.returncode == 2
    assert done.stderr == ("tdarc-hil: error: the cCub emulator needs mujoco, which is not"
                           f" installed: pip install 'tdarc-hil[{extra}]'\n")
    assert not (tmp_path / "out").exists()


def test_the_control_pc_commands_work_without_any_extra(tmp_path: Path) -> None:
    done = _without(OPTIONAL, "busload", cwd=tmp_path)
    assert done.returncode == 0, done.stderr
    assert "61.8 %" in done.stdout
    probe = subprocess.run(
        [sys.executable, "-c",
         "import sys\n"
         f"for name in {OPTIONAL!r}: sys.modules[name] = None\n"
         "import tdarc_hil.service.runner, tdarc_hil.telemetry.worker\n"
         "import tdarc_hil.telemetry.recording, tdarc_hil.cli.commands.monitor\n"
         "import tdarc_hil.cli.commands.ctl, tdarc_hil.cli.commands.watch\n"
         "print('ok')"],
        capture_output=True, text=True, cwd=tmp_path, timeout=60, check=False)
    assert probe.stdout == "ok\n", probe.stderr


def test_report_without_matplotlib_prints_the_table_and_says_how_to_get_the_plots(
        tmp_path: Path) -> None:
    cfg = load_robot(config_path("ccub.toml"))
    sc = Scenario.load(config_path("scenarios/s1-slow.toml"))
    mcap = tmp_path / "run.mcap"
    run_in_process(cfg, sc, 0.3, telemetry=TelemetryOptions(publish=False, record_path=mcap))
    done = _without(("matplotlib",), "report", str(mcap), cwd=tmp_path)
    assert done.returncode == 0, done.stderr
    assert "| hung (0-0.3 s) | r_hip_pitch |" in done.stdout
    assert done.stderr == ("tdarc-hil report: no plots: plotting needs matplotlib, which is not"
                           " installed: pip install 'tdarc-hil[plots]'\n")
    assert not list(tmp_path.glob("**/*.png"))
