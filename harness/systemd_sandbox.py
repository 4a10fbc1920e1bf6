"""Run the shipped systemd unit's sandbox under a real systemd, without a system manager here.

The development and CI machines run no systemd (PID 1 is something else), but
``/lib/systemd/systemd`` is installed with ``systemd-analyze``. As root, :func:`run_unit` starts
it as PID 1 of a fresh PID and mount namespace (``unshare --pid --fork --mount``) over a
private tmpfs ``/run``, with one unit: the shipped ``tdarc-hil.service`` whose [Service]
sandbox is kept line for line, and whose drop-in changes only what a test cannot have:

- ``Type=exec`` and ``WatchdogSec=0`` (no boards answer here, so the daemon would never send
  READY=1, after which its watchdog pings begin);
- ``User=nobody``/``Group=nogroup`` (no ``tdarc`` user on a test machine);
- ``ExecStart=`` the test's command (the project's own interpreter);
- ``RuntimeDirectoryPreserve=yes`` so that the test can read what the daemon wrote;
- ``StandardOutput``/``StandardError`` to a file (there is no journald);
- ``BindReadOnlyPaths=`` the checkout and the interpreter's prefix where they lie in a home
  directory (pyenv's Python in /root, say; with ``ProtectHome=tmpfs``), which
  ``ProtectHome=yes`` hides, or under /tmp (a CI clone), which ``PrivateTmp=yes`` hides;
- ``SuccessAction=``/``FailureAction=exit-force``: the manager exits once the unit has run.

The [Unit] section's ``BindsTo=``/``After=`` of the CAN devices are dropped from the copy:
device units need udev, which does not run in the namespace.
"""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
import textwrap
from dataclasses import dataclass
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
UNIT = REPO / "configs" / "systemd" / "tdarc-hil.service"
SYSTEMD = Path("/lib/systemd/systemd")


def available() -> str | None:
    """Why the sandbox cannot be run here, or None if it can."""
    if os.geteuid() != 0:
        return "needs root (to start systemd in its own namespaces)"
    if not SYSTEMD.exists():
        return f"{SYSTEMD} not installed"
    for tool in ("unshare", "systemd-analyze"):
        if shutil.which(tool) is None:
            return f"{tool} not installed"
    probe = subprocess.run(["unshare", "--pid", "--fork", "--mount", "true"],
                           capture_output=True, text=True, check=False)
    if probe.returncode != 0:
        return f"cannot create PID and mount namespaces: {probe.stderr.strip()}"
    return None


@dataclass(frozen=True)
class UnitRun:
    manager_log: str
    service_log: str
    runtime_dir: Path
    result: str


def test_copy(unit_text: str) -> str:
    """The shipped unit without the [Unit] dependencies on the CAN device units."""
    return "\n".join(line for line in unit_text.splitlines()
                     if not re.match(r"(BindsTo|After)=.*\.device", line)) + "\n"


def run_unit(exec_start: str, work: Path, timeout_s: float = 120.0) -> UnitRun:
    """Run the shipped unit's sandbox with ``exec_start`` under systemd; what it left behind."""
    work.mkdir(parents=True, exist_ok=True)
    units = work / "units"
    units.mkdir(exist_ok=True)
    (units / "tdarc-hil.service").write_text(test_copy(UNIT.read_text()))
    dropin = units / "tdarc-hil.service.d"
    dropin.mkdir(exist_ok=True)
    # the checkout or the interpreter in a home directory (pyenv's, say) or under /tmp (a CI
    # clone), which ProtectHome= and PrivateTmp= hide: visible read-only
    hidden = sorted({str(p) for p in (REPO, Path(sys.base_prefix).resolve())
                     if str(p).startswith(("/root/", "/home/", "/tmp/", "/var/tmp/"))})
    in_home = any(p.startswith(("/root/", "/home/")) for p in hidden)
    (dropin / "test.conf").write_text(textwrap.dedent(f"""\
        [Unit]
        DefaultDependencies=no
        SuccessAction=exit-force
        FailureAction=exit-force
        [Service]
        Type=exec
        WatchdogSec=0
        User=nobody
        Group=nogroup
        ExecStart=
        ExecStart={exec_start}
        Restart=no
        RuntimeDirectoryPreserve=yes
        StandardOutput=append:/run/tdarc-check/service.log
        StandardError=append:/run/tdarc-check/service.log
        ExecStopPost=+/bin/sh -c 'echo "$SERVICE_RESULT $EXIT_CODE $EXIT_STATUS" \\
            > /run/tdarc-check/result'
        """) + ("ProtectHome=tmpfs\n" if in_home else "")
        + (f"BindReadOnlyPaths={' '.join(hidden)}\n" if hidden else ""))
    (units / "tdarc-check.target").write_text(
        "[Unit]\nDescription=tdarc-hil sandbox check\nWants=tdarc-hil.service\n")
    boot = work / "boot.sh"
    for sub in ("tdarc-hil", "tdarc-check"):
        (work / sub).mkdir(exist_ok=True)
    boot.write_text(textwrap.dedent(f"""\
        #!/bin/sh
        set -e
        # relative paths from here on: the work folder may lie under /run (in UML, say),
        # which the tmpfs hides from absolute paths but not from the working directory
        cd {work}
        : > manager.log
        mount -t tmpfs -o mode=0755 tmpfs /run
        mkdir -p /run/systemd/system /run/tdarc-check /run/tdarc-hil
        cp -r units/. /run/systemd/system/
        # what the unit leaves in /run survives the namespace in the work folder
        mount --bind tdarc-hil /run/tdarc-hil
        mount --bind tdarc-check /run/tdarc-check
        # the manager logs to /dev/console: into a file here
        mount --bind manager.log /dev/console
        exec /lib/systemd/systemd --system --unit=tdarc-check.target \\
            --log-target=console --log-level=info --show-status=no
        """))
    boot.chmod(0o755)
    env = {**os.environ, "container": "tdarc-check"}
    proc = subprocess.Popen(["unshare", "--pid", "--fork", "--mount", "--mount-proc",
                             "--propagation", "private", str(boot)],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            start_new_session=True, env=env)
    try:
        out, _ = proc.communicate(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, 9)
        out, _ = proc.communicate()
        out += f"\n(killed after {timeout_s:g} s)"
    log = work / "tdarc-check" / "service.log"
    result = work / "tdarc-check" / "result"
    manager = work / "manager.log"
    out += manager.read_text(errors="replace") if manager.exists() else ""
    return UnitRun(out, log.read_text() if log.exists() else "", work / "tdarc-hil",
                   result.read_text().strip() if result.exists() else "(no result)")
