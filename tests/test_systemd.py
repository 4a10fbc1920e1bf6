"""The shipped systemd unit and CAN set-up: verified, scored, and its sandbox run by systemd.

``systemd-analyze`` is installed wherever systemd is (Debian's ``systemd`` package); the tests
that need it skip without it. The sandbox test runs the daemon under a real systemd
(:mod:`harness.systemd_sandbox`) and checks that the hardening leaves it what it needs:
SCHED_FIFO 80, mlockall, its telemetry worker on 127.0.0.1, and AF_CAN sockets (on a kernel
with CAN: inside User-Mode Linux, the vcan-marked test) while other address families,
non-loopback addresses and mounts are refused.
"""

from __future__ import annotations

import configparser
import json
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest

from harness import systemd_sandbox
from tdarc_hil.base.resources import config_path
from tdarc_hil.model.config import load_robot
from tdarc_hil.telemetry.sink import free_loopback_port
from tests.helpers.configs import variant

SYSTEMD = config_path("ccub.toml").parent / "systemd"
UNIT = SYSTEMD / "tdarc-hil.service"
#: The exposure score (0 best, 10 worst) the unit must not exceed; it measured 1.7 when set.
MAX_EXPOSURE = 2.0
TDARC_HIL = Path(sys.executable).with_name("tdarc-hil")

needs_analyze = pytest.mark.skipif(shutil.which("systemd-analyze") is None,
                                   reason="systemd-analyze not installed (Debian: systemd)")


def _unit_here(tmp_path: Path) -> Path:
    """The unit with ExecStart pointing at this install (verify checks that it exists)."""
    path = tmp_path / "tdarc-hil.service"
    path.write_text(UNIT.read_text().replace("/opt/tdarc-hil/.venv/bin/tdarc-hil",
                                             str(TDARC_HIL)))
    return path


def test_the_network_files_set_every_bus_of_the_config_to_its_bitrate() -> None:
    cfg = load_robot(config_path("ccub.toml"))
    for leg in cfg.legs:
        net = configparser.ConfigParser(strict=True)
        net.optionxform = str  # type: ignore[assignment,method-assign]
        net.read(SYSTEMD / f"80-tdarc-{leg.channel}.network")
        assert net["Match"]["Name"] == leg.channel
        rate = net["CAN"]["BitRate"]
        assert int(rate.removesuffix("M")) * 1_000_000 == cfg.bus.bitrate, rate
        assert net["CAN"]["BusErrorReporting"] == "yes"
        assert net["Link"]["ActivationPolicy"] == "up"
        assert f"sys-subsystem-net-devices-{leg.channel}.device" in UNIT.read_text()


@needs_analyze
def test_systemd_analyze_verify_finds_nothing_to_say(tmp_path: Path) -> None:
    done = subprocess.run(["systemd-analyze", "verify", "--man=no", str(_unit_here(tmp_path))],
                          capture_output=True, text=True, check=False)
    assert (done.returncode, done.stdout + done.stderr) == (0, "")


@needs_analyze
def test_the_security_exposure_stays_low(tmp_path: Path) -> None:
    done = subprocess.run(["systemd-analyze", "security", "--offline=true", "--no-pager",
                           str(_unit_here(tmp_path))],
                          capture_output=True, text=True, check=False)
    match = re.search(r"Overall exposure level for tdarc-hil.service: (\d+\.\d)", done.stdout)
    assert match, done.stdout + done.stderr
    score = float(match.group(1))
    print(f"systemd-analyze security --offline: {score}")  # noqa: T201 - the measured figure
    assert score <= MAX_EXPOSURE
    # the items the hardening is about
    for setting in ("SystemCallFilter=~@privileged", "ProtectProc=", "ProcSubset=",
                    "PrivateMounts=", "MemoryDenyWriteExecute=", "RemoveIPC="):
        assert re.search(rf"✓ {re.escape(setting)}", done.stdout), setting


def _daemon_under_systemd(tmp_path: Path, interface: str, channels: str,
                          results: tuple[str, ...] = ("success exited 0",)) -> tuple[
        dict[str, Any], dict[str, str], systemd_sandbox.UnitRun]:
    # the unit's RuntimeDirectory is the work folder's tdarc-hil/ (PrivateTmp= hides tmp_path):
    # the config goes there. Its overrun limit is the most the config allows: the sandbox is
    # what is checked, and a shared host that holds up the 1 kHz loop (FIFO 80 or not: a
    # busy VM's vCPU is not there to run it) faulted the run with OVERRUNS (exit 3) now and
    # then; the summary still reports every overrun, and the test prints them
    (tmp_path / "daemon" / "tdarc-hil").mkdir(parents=True)
    variant(tmp_path / "daemon" / "tdarc-hil", ("max_overruns = 20 ", "max_overruns = 499 "),
            name="ccub.toml")
    cmd = (f"{TDARC_HIL} run --config /run/tdarc-hil/ccub.toml --interface {interface}"
           f" --channel {channels} --seconds 2 --rt-priority 80 --mlockall"
           " --control-socket /run/tdarc-hil/ccub.sock --summary /run/tdarc-hil/summary.json"
           f" --telemetry --telemetry-port {free_loopback_port()}"
           " --record /run/tdarc-hil/run.mcap")
    run = systemd_sandbox.run_unit(cmd, tmp_path / "daemon")
    assert run.result in results, (f"{run.result}\n--- service log:\n{run.service_log}"
                                   f"\n--- manager log:\n{run.manager_log[-3000:]}")
    summary = json.loads((run.runtime_dir / "summary.json").read_text())
    print(f"\nsandboxed run: {summary['cycle']} cycles, {summary['overruns']} overruns,"  # noqa: T201 - the host's timing, reported
          f" {summary['skipped_periods']} skipped, fault {summary['fault']}")
    probe_cmd = f"{sys.executable} {Path(systemd_sandbox.__file__).with_name('sandbox_probe.py')}"
    probed = systemd_sandbox.run_unit(probe_cmd, tmp_path / "probe")
    assert probed.result == "success exited 0", (probed.result, probed.service_log)
    return summary, json.loads(probed.service_log), run


@pytest.mark.skipif(systemd_sandbox.available() is not None,
                    reason=f"no systemd sandbox here: {systemd_sandbox.available()}")
@pytest.mark.timeout(300)
def test_the_sandboxed_daemon_still_gets_real_time_and_loopback(tmp_path: Path) -> None:
    summary, probe, run = _daemon_under_systemd(tmp_path, "virtual", "sdbox0,sdbox1")
    rt = summary["realtime"]
    assert (rt["scheduler"], rt["priority"], rt["mlockall"]) == ("SCHED_FIFO", 80, True), rt
    tele = summary["telemetry"]
    assert tele["worker_error"] is None and tele["cycles_dropped"] == 0, tele
    assert (run.runtime_dir / "run.mcap").stat().st_size > 10_000
    assert probe["udp_loopback"] == "ok"
    assert probe["udp_other"] == "EPERM"  # IPAddressDeny=any, IPAddressAllow=localhost
    assert probe["af_packet"] == "EAFNOSUPPORT"  # RestrictAddressFamilies=
    assert probe["mount"] == "EPERM"  # SystemCallFilter=~@privileged... and no capability


@pytest.mark.vcan
@pytest.mark.timeout(300)
def test_the_sandboxed_daemon_opens_its_can_buses(tmp_path: Path) -> None:
    reason = systemd_sandbox.available()
    if reason is not None:
        pytest.skip(f"no systemd sandbox here: {reason}")
    channels = ",".join(os.environ.get(k) or d for k, d in (("TDARC_VCAN0", "vcan0"),
                                                             ("TDARC_VCAN1", "vcan1")))
    # inside UML the 1 kHz loop overruns (every system call costs about 10 us there): the run
    # may end in an OVERRUNS fault (exit 3), never in a bus fault
    summary, probe, _ = _daemon_under_systemd(tmp_path, "socketcan", channels,
                                              ("success exited 0", "exit-code exited 3"))
    assert probe["af_can"] == "ok"
    assert [leg["bus"]["state"] for leg in summary["legs"].values()] == ["ERROR_ACTIVE"] * 2
    assert summary["fault"] is None or summary["fault"]["reason"] == "OVERRUNS", summary["fault"]
    assert summary["realtime"]["scheduler"] == "SCHED_FIFO" and summary["realtime"]["mlockall"]
