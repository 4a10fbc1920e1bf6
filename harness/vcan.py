"""Run the vcan-marked tests on real SocketCAN: natively, or inside User-Mode Linux.

Many kernels, this project's CI machines among them, have no CAN support at all
(``ip link add dev vcan0 type vcan`` answers ``Unknown device type``).  Debian's
``user-mode-linux`` package runs a Linux kernel that has the CAN modules as an ordinary,
unprivileged process, with the host's whole filesystem as its root, so the project's venv works
inside it unchanged.  This harness decides where the vcan tests run:

1. natively, when the interfaces (``$TDARC_VCAN0``/``$TDARC_VCAN1``, default ``vcan0``/``vcan1``)
   exist and are up, or can be created here (root and a kernel with vcan); interfaces the harness
   created are deleted again afterwards;
2. otherwise inside UML: it writes an init script to a private work directory, boots
   ``linux.uml`` with the host filesystem as root, loads the CAN modules, creates the interfaces,
   runs pytest with this interpreter and brings back pytest's exit status (through a status file,
   never UML's own exit code) and its output;
3. otherwise it reports the vcan tests as SKIPPED, loudly, with the reason, and exits with
   :data:`EXIT_SKIPPED` (77, the automake convention), which ``scripts/test.sh`` turns into a
   failure when ``CI=true``.

Usage (from the repository root)::

    python -m harness.vcan [harness options] [--] [pytest args...]
    python harness/vcan.py --mode uml -- tests/vcan -q

Without pytest arguments it runs ``-m vcan``.  Harness options (they must come first):

``--mode auto|native|uml``  where to run (default ``auto``, or ``$TDARC_VCAN_MODE``)
``--timeout SECONDS``       kill UML after this long (default 1200, or ``$TDARC_UML_TIMEOUT``)
``--mem SIZE``              UML memory (default ``1G``, or ``$TDARC_UML_MEM``)
``--keep``                  keep the UML work directory (it is always kept after a failure)
``--verbose``               also print the kernel's boot messages

Inside UML the tests see, besides a minimal ``PATH`` headed by the venv's ``bin``:
``TDARC_IN_UML=1``, ``TDARC_VCAN_MODE=uml``, ``TDARC_VCAN_REQUIRED=1`` (the conftest then fails,
rather than skips, a vcan test whose interface is missing), ``TDARC_VCAN0``, ``TDARC_VCAN1``,
``TDARC_UML_SHARED`` (a directory on the host's disk for artefacts that must outlive the run),
``HOME`` and ``TMPDIR`` on a guest-private tmpfs, ``VIRTUAL_ENV``, ``PYTHONPATH`` (the
repository), ``PYTHONUNBUFFERED=1`` and ``MPLBACKEND=Agg``; ``CI``, ``PYTEST_ADDOPTS``,
``HYPOTHESIS_*`` and other ``TDARC_*`` variables are passed through from the host.

The guest mounts private tmpfs file systems on ``/tmp``, ``/run`` and ``/dev/shm``; everything
else it writes goes to the host's real files (pytest's cache, ``__pycache__``).  The guest is
uniprocessor and its timers are coarse (``time.sleep(0.001)`` overshoots by about 0.2 ms at the
median and by milliseconds at the tail), so tests must not assert hard real-time figures there.
Every guest system call costs about 7-10 us (0.1-0.2 us on the host): compute runs at native
speed, I/O and clock reads do not.  Root in the guest may use SCHED_FIFO, but a busy-waiting
real-time process starves every other guest process: there is only one CPU.

Debian's UML 6.1 cannot restore FPU state on hosts whose XSAVE area is larger than the one it
was built for (CPUs with AMX): every guest process dies with ``ptrace set fp regs failed,
errno = 14``.  The harness builds ``scripts/uml/xstate_shim.c`` with the host's C compiler and
preloads it into ``linux.uml``; see that file.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import enum
import os
import re
import shlex
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from pathlib import Path
from typing import IO, TextIO

REPO_ROOT = Path(__file__).resolve().parents[1]
SHIM_SOURCE = REPO_ROOT / "scripts" / "uml" / "xstate_shim.c"

EXIT_HARNESS_ERROR = 70  # sysexits EX_SOFTWARE: the harness could not run the tests
EXIT_SKIPPED = 77  # automake's "skipped": neither native vcan nor UML is available
EXIT_TIMEOUT = 124  # as timeout(1)

DEFAULT_INTERFACES = ("vcan0", "vcan1")
DEFAULT_PYTEST_ARGS = ("-m", "vcan")
DEFAULT_TIMEOUT_S = 1200.0
DEFAULT_MEM = "1G"

UML_MODULES_ROOT = Path("/usr/lib/uml/modules")
# The modules the guest loads, in dependency order, relative to .../modules/<release>/kernel.
CAN_MODULES = (
    "net/can/can.ko",
    "net/can/can-raw.ko",
    "drivers/net/can/dev/can-dev.ko",
    "drivers/net/can/vcan.ko",
)
# Loaded when present, before lo comes up: without it the guest has no ::1, and libraries that
# listen on [::] by default (zenoh's peers) fail with EAFNOSUPPORT.
IPV6_MODULE = "net/ipv6/ipv6.ko"
SYSTEM_PATH = "/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin"
ARPHRD_CAN = 280  # /sys/class/net/<name>/type of a CAN interface
IFF_UP = 0x1

MARKER = "@@tdarc-uml@@"  # prefix of the guest init script's own console lines
PASS_THROUGH_PREFIXES = ("TDARC_", "HYPOTHESIS_", "PYTEST_")
PASS_THROUGH_NAMES = ("CI", "PYTHONHASHSEED", "PYTHONFAULTHANDLER", "PYTHONDEVMODE")
# Console lines that tell why a UML boot died; each maps to a hint for the user.
KNOWN_UML_FAILURES = (
    (
        "ptrace set fp regs failed",
        "the host's XSAVE area is larger than UML 6.1 supports; the harness preloads "
        "scripts/uml/xstate_shim.c to fix that, which needs a C compiler (cc) on the host",
    ),
    ("Kernel panic", "the guest kernel panicked; see the console log"),
    ("Out of memory", "the guest ran out of memory; raise --mem"),
)


class HarnessError(Exception):
    """The harness could not run the tests where it was asked to."""


class Mode(enum.Enum):
    """Where the vcan tests run."""

    NATIVE = "native"
    UML = "uml"
    SKIP = "skip"


@dataclasses.dataclass(frozen=True, slots=True)
class InterfaceState:
    """One network interface as sysfs shows it."""

    name: str
    present: bool
    is_can: bool
    up: bool


@dataclasses.dataclass(frozen=True, slots=True)
class HostFacts:
    """What the decision needs to know about this machine."""

    interfaces: tuple[InterfaceState, ...]
    is_root: bool
    ip: Path | None
    uml_binary: Path | None
    uml_modules: Path | None  # .../modules/<release>/kernel holding every CAN_MODULES file
    insmod: Path | None

    def interfaces_ready(self) -> bool:
        return all(i.present and i.is_can and i.up for i in self.interfaces)

    def uml_missing(self) -> list[str]:
        """What UML mode lacks, as phrases for a message; empty when UML can run."""
        missing = []
        if self.uml_binary is None:
            missing.append("no linux.uml (Debian package user-mode-linux)")
        if self.uml_modules is None:
            missing.append(f"no CAN modules under {UML_MODULES_ROOT}/<release>/kernel")
        if self.insmod is None:
            missing.append("no insmod (Debian package kmod)")
        if self.ip is None:
            missing.append("no ip (Debian package iproute2)")
        return missing


@dataclasses.dataclass(frozen=True, slots=True)
class Plan:
    """The decision: where to run, why, and which native interfaces the harness created."""

    mode: Mode
    reason: str
    created: tuple[str, ...] = ()


@dataclasses.dataclass(frozen=True, slots=True)
class GuestStatus:
    """The guest's status file, parsed: ``key=value`` lines the init script appends."""

    pytest_exit: int | None
    error: str | None
    phase: str | None


@dataclasses.dataclass(frozen=True, slots=True)
class Options:
    """Harness options and the pytest arguments that follow them."""

    mode: str
    timeout_s: float
    mem: str
    keep: bool
    verbose: bool
    pytest_args: tuple[str, ...]
    #: The module run as ``python -m MODULE`` with the arguments: pytest, or e.g. ``tdarc_hil``
    #: to run a benchmark (``--module tdarc_hil -- bench --interface socketcan``).
    module: str = "pytest"


# ---------------------------------------------------------------------------------------------
# Facts about the host


def interface_names(env: Mapping[str, str]) -> tuple[str, str]:
    """The two vcan interface names the tests use: ``$TDARC_VCAN0``, ``$TDARC_VCAN1``."""
    return (
        env.get("TDARC_VCAN0") or DEFAULT_INTERFACES[0],
        env.get("TDARC_VCAN1") or DEFAULT_INTERFACES[1],
    )


def read_interface(name: str, sysfs_net: Path = Path("/sys/class/net")) -> InterfaceState:
    """Read ``name``'s type and flags from sysfs; a missing interface is not present."""
    base = sysfs_net / name
    try:
        if_type = int((base / "type").read_text().strip())
        flags = int((base / "flags").read_text().strip(), 16)
    except (OSError, ValueError):
        return InterfaceState(name, present=False, is_can=False, up=False)
    return InterfaceState(name, present=True, is_can=if_type == ARPHRD_CAN, up=bool(flags & IFF_UP))


def find_tool(name: str) -> Path | None:
    """Find a system tool on ``PATH`` or in the sbin directories a non-root ``PATH`` lacks."""
    found = shutil.which(name) or shutil.which(name, path=SYSTEM_PATH)
    return Path(found) if found else None


def find_uml_modules(root: Path = UML_MODULES_ROOT, release: str | None = None) -> Path | None:
    """The ``kernel`` directory of the UML modules holding all of :data:`CAN_MODULES`."""
    candidates = [root / release] if release else sorted(root.glob("*"), reverse=True)
    for candidate in candidates:
        kernel = candidate / "kernel"
        if all((kernel / module).is_file() for module in CAN_MODULES):
            return kernel
    return None


def load_order(kernel_dir: Path, wanted: Sequence[str]) -> list[str]:
    """``wanted`` with their dependencies, dependencies first, from ``modules.dep``.

    Paths are relative to ``kernel_dir`` (``.../modules/<release>/kernel``).  Without a
    readable ``modules.dep`` the list is returned as given (CAN_MODULES is already in order).
    """
    try:
        text = (kernel_dir.parent / "modules.dep").read_text()
    except OSError:
        return list(wanted)
    deps: dict[str, list[str]] = {}
    for line in text.splitlines():
        module, sep, rest = line.partition(":")
        if sep:
            deps[module.strip()] = rest.split()
    order: list[str] = []

    def visit(module: str, depth: int) -> None:
        if module in order or depth > len(deps):  # depth: a cycle would be a broken file
            return
        for dependency in reversed(deps.get(module, [])):  # modprobe loads the last one first
            visit(dependency, depth + 1)
        order.append(module)

    for module in wanted:
        visit(f"kernel/{module}", 0)
    return [m.removeprefix("kernel/") for m in order]


def uml_release(binary: Path) -> str | None:
    """The kernel release of a UML binary (``linux.uml --version``), or None if it won't say."""
    try:
        done = subprocess.run(
            [str(binary), "--version"],
            capture_output=True,
            text=True,
            timeout=20,
            stdin=subprocess.DEVNULL,
            check=False,
        )
    except (OSError, subprocess.TimeoutExpired):
        return None
    release = done.stdout.strip()
    return release if done.returncode == 0 and re.fullmatch(r"[\w.+~-]+", release) else None


def probe_host(env: Mapping[str, str]) -> HostFacts:
    """Gather :class:`HostFacts` for this machine."""
    uml_binary = find_tool("linux.uml")
    modules = None
    if uml_binary is not None:
        modules = find_uml_modules(release=uml_release(uml_binary)) or find_uml_modules()
    return HostFacts(
        interfaces=tuple(read_interface(name) for name in interface_names(env)),
        is_root=os.geteuid() == 0,
        ip=find_tool("ip"),
        uml_binary=uml_binary,
        uml_modules=modules,
        insmod=find_tool("insmod"),
    )


# ---------------------------------------------------------------------------------------------
# The decision


def decide(
    facts: HostFacts,
    requested: str,
    create_native: Callable[[Sequence[str]], tuple[tuple[str, ...], str | None]],
) -> Plan:
    """Decide where the vcan tests run.

    ``create_native(names)`` tries to create and bring up the missing interfaces; it returns
    the names it created and None, or an error text (having removed what it created).  It is
    called only when the interfaces are not ready, this process is root and ``ip`` exists.
    Raises :class:`HarnessError` when ``requested`` is ``native`` or ``uml`` and that is not
    possible here.
    """
    if requested not in ("auto", "native", "uml"):
        raise HarnessError(f'unknown mode "{requested}": expected auto, native or uml')
    names = [i.name for i in facts.interfaces]
    native_error = None
    if requested != "uml":
        if facts.interfaces_ready():
            return Plan(Mode.NATIVE, f"{', '.join(names)} exist and are up")
        bad = [i for i in facts.interfaces if i.present and not i.is_can]
        if bad:
            native_error = f"{bad[0].name} exists but is not a CAN interface"
        elif not facts.is_root:
            native_error = "interfaces missing or down, and not root to create them"
        elif facts.ip is None:
            native_error = "interfaces missing or down, and no ip tool to create them"
        else:
            missing = [i.name for i in facts.interfaces if not (i.present and i.up)]
            created, native_error = create_native(missing)
            if native_error is None:
                return Plan(Mode.NATIVE, f"created {', '.join(missing)} here", created)
        if requested == "native":
            raise HarnessError(f"native vcan requested but not possible: {native_error}")
    uml_missing = facts.uml_missing()
    if not uml_missing:
        why = "UML requested" if requested == "uml" else f"no native vcan ({native_error})"
        return Plan(Mode.UML, f"{why}: booting User-Mode Linux")
    if requested == "uml":
        raise HarnessError(f"UML requested but not possible: {'; '.join(uml_missing)}")
    return Plan(
        Mode.SKIP,
        f"no native vcan ({native_error}) and no User-Mode Linux ({'; '.join(uml_missing)}); "
        "run scripts/setup.sh --vcan as root to install user-mode-linux, kmod and can-utils",
    )


def create_native_interfaces(
    names: Sequence[str], ip: Path, run: Callable[[list[str]], str | None] | None = None
) -> tuple[tuple[str, ...], str | None]:
    """Create and bring up vcan interfaces with ``ip``; undo everything on the first error.

    ``run(argv)`` returns None on success or the error text (injectable for tests).
    """
    runner = run or _run_quiet
    modprobe = find_tool("modprobe")
    if modprobe is not None:
        runner([str(modprobe), "-q", "vcan"])  # best effort: "ip link add" says what went wrong
    created: list[str] = []
    for name in names:
        if not read_interface(name).present:
            error = runner([str(ip), "link", "add", "dev", name, "type", "vcan"])
            if error is not None:
                delete_native_interfaces(created, ip, runner)
                return (), f"ip link add dev {name} type vcan: {error}"
            created.append(name)
        error = runner([str(ip), "link", "set", "up", name])
        if error is not None:
            delete_native_interfaces(created, ip, runner)
            return (), f"ip link set up {name}: {error}"
    return tuple(created), None


def delete_native_interfaces(
    names: Iterable[str], ip: Path, run: Callable[[list[str]], str | None] | None = None
) -> None:
    runner = run or _run_quiet
    for name in names:
        runner([str(ip), "link", "delete", "dev", name])


def _run_quiet(argv: list[str]) -> str | None:
    try:
        done = subprocess.run(
            argv, capture_output=True, text=True, timeout=30, stdin=subprocess.DEVNULL, check=False
        )
    except (OSError, subprocess.TimeoutExpired) as err:
        return str(err)
    if done.returncode == 0:
        return None
    return (done.stderr or done.stdout).strip() or f"exit status {done.returncode}"


# ---------------------------------------------------------------------------------------------
# The guest


#: The guest's home and scratch folders, on its private tmpfs /run.
GUEST_HOME = "/run/home"
GUEST_TMP = "/run/tmp"

def guest_env(
    host_env: Mapping[str, str],
    *,
    python: Path,
    interfaces: Sequence[str],
    shared_dir: Path,
) -> dict[str, str]:
    """The environment the tests get inside UML (the guest starts with none of the host's)."""
    env = {
        key: value
        for key, value in host_env.items()
        if key in PASS_THROUGH_NAMES or key.startswith(PASS_THROUGH_PREFIXES)
    }
    venv = python.parent.parent
    env.update(
        PATH=f"{python.parent}:{SYSTEM_PATH}",
        HOME=GUEST_HOME,
        TMPDIR=GUEST_TMP,
        LANG="C.UTF-8",
        TERM="dumb",
        VIRTUAL_ENV=str(venv),
        PYTHONPATH=str(REPO_ROOT),
        PYTHONUNBUFFERED="1",
        MPLBACKEND="Agg",
        TDARC_IN_UML="1",
        TDARC_VCAN_MODE="uml",
        TDARC_VCAN_REQUIRED="1",
        TDARC_VCAN0=interfaces[0],
        TDARC_VCAN1=interfaces[1],
        TDARC_UML_SHARED=str(shared_dir),
    )
    return env


def render_init_script(
    *,
    status_file: Path,
    modules: Path,
    required_modules: Sequence[str],
    optional_modules: Sequence[str],
    insmod: Path,
    ip: Path,
    interfaces: Sequence[str],
    env: Mapping[str, str],
    python: Path,
    pytest_args: Sequence[str],
    module: str = "pytest",
    repo_root: Path = REPO_ROOT,
) -> str:
    """The guest's /sbin/init: set up, run pytest, record its status, power off.

    It must never exit: PID 1 exiting panics the kernel.  Every failure is recorded in the
    status file as ``error=...`` before the guest powers off.
    """
    q = shlex.quote
    ins, ipt = q(str(insmod)), q(str(ip))
    loads = "\n".join(
        f'{ins} {q(str(modules / m))} || fail "insmod {m} failed"' for m in required_modules
    )
    optional = " && ".join(f"{ins} {q(str(modules / m))}" for m in optional_modules) or "false"
    links = "\n".join(
        f"{ipt} link add dev {q(n)} type vcan && {ipt} link set up {q(n)}"
        f' || fail "creating {n} failed"'
        for n in interfaces
    )
    exports = "\n".join(f"export {k}={q(v)}" for k, v in sorted(env.items()))
    argv = " ".join(q(a) for a in [str(python), "-m", module, *pytest_args])
    # A private /tmp keeps the guest's scratch files off the host, unless the project itself
    # (a CI clone, its venv) lives under /tmp: the guest must see it there.
    host_tmp = Path("/tmp")
    needs_host_tmp = any(
        path == host_tmp or host_tmp in path.parents for path in (repo_root, python)
    )
    tmp_mount = (
        "true  # /tmp is the host's: the project lives there"
        if needs_host_tmp
        else 'mount -t tmpfs -o mode=1777 tmpfs /tmp || fail "mount /tmp failed"'
    )
    return f"""#!/bin/sh
# PID 1 of a User-Mode Linux guest, written by harness/vcan.py. Never exits.
STATUS={q(str(status_file))}
PATH={q(SYSTEM_PATH)}
export PATH
power_off() {{
    sync
    echo o > /proc/sysrq-trigger
    while :; do sleep 60; done
}}
phase() {{ echo "phase=$1" >> "$STATUS"; echo "{MARKER} $1"; }}
fail() {{ echo "error=$1" >> "$STATUS"; echo "{MARKER} error: $1"; power_off; }}

phase boot
mount -t proc proc /proc || fail "mount /proc failed"
mount -t sysfs sysfs /sys || fail "mount /sys failed"
mkdir -p /dev/shm /dev/pts
mount -t tmpfs -o mode=1777 tmpfs /dev/shm || fail "mount /dev/shm failed"
mount -t devpts devpts /dev/pts || true
{tmp_mount}
mount -t tmpfs -o mode=755 tmpfs /run || fail "mount /run failed"
mkdir -p {GUEST_HOME} {GUEST_TMP} && chmod 1777 {GUEST_TMP}
echo tdarc-uml > /proc/sys/kernel/hostname || true
{optional} || echo "{MARKER} note: no IPv6 module: the guest has no ::1"
{ipt} link set lo up || fail "ip link set lo up failed"

phase modules
{loads}

phase interfaces
{links}

{exports}
cd {q(str(REPO_ROOT))} || fail "cd to the repository failed"
phase pytest
{argv} < /dev/null
echo "pytest_exit=$?" >> "$STATUS"
phase done
power_off
"""


def parse_status(text: str) -> GuestStatus:
    """Parse the status file; unknown or malformed lines are ignored, the last value wins."""
    pytest_exit = None
    error = None
    phase = None
    for line in text.splitlines():
        key, sep, value = line.strip().partition("=")
        if not sep:
            continue
        if key == "pytest_exit" and re.fullmatch(r"\d{1,3}", value):
            pytest_exit = int(value)
        elif key == "error":
            error = value
        elif key == "phase":
            phase = value
    return GuestStatus(pytest_exit=pytest_exit, error=error, phase=phase)


def outcome(
    status: GuestStatus, *, timed_out: bool, timeout_s: float, console: str
) -> tuple[int, str]:
    """Turn what the guest left behind into the harness's exit code and a one-line verdict."""
    if status.pytest_exit is not None:
        return status.pytest_exit, f"pytest inside UML exited with status {status.pytest_exit}"
    where = f"during phase '{status.phase}'" if status.phase else "before its init script ran"
    if timed_out:
        return EXIT_TIMEOUT, f"UML killed after the {timeout_s:.0f} s timeout {where}"
    if status.error is not None:
        return EXIT_HARNESS_ERROR, f"UML guest set-up failed: {status.error}"
    hints = [hint for needle, hint in KNOWN_UML_FAILURES if needle in console]
    detail = f" ({'; '.join(hints)})" if hints else ""
    return EXIT_HARNESS_ERROR, f"UML stopped {where} without a pytest status{detail}"


def build_shim(workdir: Path, source: Path = SHIM_SOURCE) -> tuple[Path | None, str]:
    """Compile the XSAVE shim into ``workdir``; returns the library (or None) and a note."""
    compiler = find_tool("cc") or find_tool("gcc")
    if compiler is None:
        return None, "no C compiler: booting UML without scripts/uml/xstate_shim.c"
    library = workdir / "xstate_shim.so"
    argv = [str(compiler), "-O2", "-shared", "-fPIC", "-o", str(library), str(source), "-ldl"]
    error = _run_quiet(argv)
    if error is not None:
        return None, f"building scripts/uml/xstate_shim.c failed: {error}"
    return library, f"preloading {library.name}"


def uml_command(binary: Path, *, mem: str, workdir: Path, init: Path) -> list[str]:
    """The ``linux.uml`` command line: host filesystem as root, console on stdin/stdout."""
    return [
        str(binary),
        f"mem={mem}",
        "root=/dev/root",
        "rootfstype=hostfs",
        "rootflags=/",
        "rw",
        "quiet",
        f"umid=tdarc-{os.getpid()}",
        f"uml_dir={workdir}",
        f"init={init}",
        "con=null",
        "con0=fd:0,fd:1",
    ]


# ---------------------------------------------------------------------------------------------
# Running


def say(message: str, stream: TextIO | None = None) -> None:
    """The harness's own lines, marked so that they stand out of pytest's output."""
    out = stream or sys.stdout
    out.write(f"[vcan-harness] {message}\n")
    out.flush()


def run_native(plan: Plan, options: Options, facts: HostFacts, env: Mapping[str, str]) -> int:
    names = [i.name for i in facts.interfaces]
    child_env = dict(env)
    child_env.update(
        TDARC_VCAN0=names[0],
        TDARC_VCAN1=names[1],
        TDARC_IN_UML="0",
        TDARC_VCAN_MODE="native",
        TDARC_VCAN_REQUIRED="1",
    )
    try:
        done = subprocess.run(
            [sys.executable, "-m", options.module, *options.pytest_args],
            cwd=REPO_ROOT,
            env=child_env,
            check=False,
        )
    finally:
        if plan.created and facts.ip is not None:
            delete_native_interfaces(plan.created, facts.ip)
    return done.returncode


class ConsolePump(threading.Thread):
    """Copy the guest console to the log file, and to ``out`` once the init script speaks.

    Records when each of the init script's phases began (monotonic seconds), for the timings.
    """

    def __init__(self, source: IO[bytes], log: IO[str], out: TextIO, verbose: bool) -> None:
        super().__init__(name="uml-console", daemon=True)
        self._source = source
        self._log = log
        self._out = out
        self._showing = verbose
        self.phase_started: dict[str, float] = {}

    def run(self) -> None:
        for raw in iter(self._source.readline, b""):
            # A tty ends lines with \r\n; pytest redraws "collecting ..." with bare \r.
            text = raw.decode("utf-8", errors="replace").rstrip("\r\n").rsplit("\r", 1)[-1]
            line = text + "\n"
            self._log.write(line)
            self._log.flush()
            if line.startswith(MARKER):
                self._showing = True
                self.phase_started.setdefault(line[len(MARKER) :].strip(), time.monotonic())
            if self._showing:
                self._out.write(line)
                self._out.flush()


def run_uml(options: Options, facts: HostFacts, env: Mapping[str, str]) -> int:
    assert facts.uml_binary and facts.uml_modules and facts.insmod and facts.ip  # by decide()
    base = Path(env.get("TDARC_UML_WORKDIR_BASE") or "/var/tmp")
    if not base.is_dir():
        base = Path.home()
    # Not under /tmp: the guest mounts its own tmpfs there and would no longer see the files.
    workdir = Path(tempfile.mkdtemp(prefix="tdarc-uml-", dir=base))
    shared = workdir / "shared"
    shared.mkdir()
    status_file = workdir / "status"
    status_file.touch()
    console_log = workdir / "console.log"
    python = Path(sys.executable)
    interfaces = [i.name for i in facts.interfaces]
    init = workdir / "init.sh"
    optional_modules = []
    if (facts.uml_modules / IPV6_MODULE).is_file():
        optional_modules = load_order(facts.uml_modules, [IPV6_MODULE])
    init.write_text(
        render_init_script(
            status_file=status_file,
            modules=facts.uml_modules,
            required_modules=load_order(facts.uml_modules, CAN_MODULES),
            optional_modules=optional_modules,
            insmod=facts.insmod,
            ip=facts.ip,
            interfaces=interfaces,
            env=guest_env(env, python=python, interfaces=interfaces, shared_dir=shared),
            python=python,
            pytest_args=options.pytest_args,
            module=options.module,
        )
    )
    init.chmod(0o755)
    shim, shim_note = build_shim(workdir)
    uml_env = {k: v for k, v in os.environ.items() if k != "LD_PRELOAD"}
    if shim is not None:
        uml_env["LD_PRELOAD"] = str(shim)
    # UML backs the guest's memory with a deleted file in $TMPDIR: tmpfs is much faster, if it
    # has room for all of it (a container's /dev/shm may have 64 MiB).
    uml_env["TMPDIR"] = str(workdir)
    with contextlib.suppress(OSError, HarnessError):
        shm = os.statvfs("/dev/shm")
        if os.access("/dev/shm", os.W_OK) and shm.f_bavail * shm.f_frsize > 2 * size_bytes(
            options.mem
        ):
            uml_env["TMPDIR"] = "/dev/shm"
    argv = uml_command(facts.uml_binary, mem=options.mem, workdir=workdir, init=init)
    say(f"booting UML ({facts.uml_binary}, mem={options.mem}, {shim_note}); work dir {workdir}")
    started = time.monotonic()
    timed_out = False
    with console_log.open("w") as log:
        proc = subprocess.Popen(
            argv,
            stdin=subprocess.DEVNULL,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            env=uml_env,
            start_new_session=True,  # UML's helper processes share its process group
        )
        assert proc.stdout is not None
        pump = ConsolePump(proc.stdout, log, sys.stdout, options.verbose)
        pump.start()
        # UML is in a session of its own, out of reach of a signal to ours: pass SIGTERM on.
        previous = signal.signal(signal.SIGTERM, _terminated)
        try:
            proc.wait(timeout=options.timeout_s)
        except subprocess.TimeoutExpired:
            timed_out = True
        finally:
            signal.signal(signal.SIGTERM, previous)
            _kill_group(proc)  # also any helper process that outlived the kernel
            pump.join(timeout=10)
            proc.stdout.close()
    console = console_log.read_text(errors="replace")
    code, verdict = outcome(
        parse_status(status_file.read_text()),
        timed_out=timed_out,
        timeout_s=options.timeout_s,
        console=console,
    )
    say(f"{verdict}; {timings(started, pump.phase_started, time.monotonic())}")
    failed = code != 0
    if code in (EXIT_HARNESS_ERROR, EXIT_TIMEOUT) and not options.verbose:
        tail = console.splitlines()[-40:]
        say("last console lines:\n    " + "\n    ".join(tail))
    if failed or options.keep:
        say(f"UML work dir kept: {workdir} (console.log, status, init.sh)")
    else:
        shutil.rmtree(workdir, ignore_errors=True)
    return code


def timings(started: float, phase_started: Mapping[str, float], ended: float) -> str:
    """``UML ran 12.3 s: boot 1.1 s, set-up 0.4 s, pytest 10.8 s`` from the phase stamps."""
    parts = []
    marks = [("boot", "boot"), ("set-up", "modules"), ("pytest", "pytest"), ("power-off", "done")]
    previous_label, previous_at = "boot", started
    for label, phase in marks[1:]:
        at = phase_started.get(phase)
        if at is None:
            continue
        parts.append(f"{previous_label} {at - previous_at:.1f} s")
        previous_label, previous_at = label, at
    parts.append(f"{previous_label} {ended - previous_at:.1f} s")
    return f"UML ran {ended - started:.1f} s: " + ", ".join(parts)


def size_bytes(size: str) -> int:
    """``1G``, ``512M``, ``65536K`` or plain bytes, as UML's ``mem=`` takes them."""
    match = re.fullmatch(r"(\d+)([KMG]?)", size.strip().upper())
    if match is None:
        raise HarnessError(f'memory size "{size}" is not like 1G, 512M or 65536K')
    scale: int = 1024 ** " KMG".index(match[2] or " ")
    return int(match[1]) * scale


def _terminated(signum: int, frame: object) -> None:
    raise SystemExit(128 + signum)


def _kill_group(proc: subprocess.Popen[bytes]) -> None:
    with contextlib.suppress(ProcessLookupError):
        os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()


_VALUE_OPTIONS = ("--mode", "--timeout", "--mem", "--module")
_FLAG_OPTIONS = ("--keep", "--verbose", "-h", "--help")


def split_args(argv: Sequence[str]) -> tuple[list[str], list[str]]:
    """Split ``argv`` into the leading harness options and pytest's arguments."""
    args = list(argv)
    i = 0
    while i < len(args):
        if args[i] == "--":
            return args[:i], args[i + 1 :]
        name, eq, _ = args[i].partition("=")
        if name in _VALUE_OPTIONS:
            i += 1 if eq else 2
        elif args[i] in _FLAG_OPTIONS:
            i += 1
        else:
            break
    return args[:i], args[i:]


def parse_args(argv: Sequence[str], env: Mapping[str, str]) -> Options:
    """Leading harness options, then pytest's arguments (after an optional ``--``)."""
    ours, theirs = split_args(argv)
    parser = argparse.ArgumentParser(
        prog="python -m harness.vcan",
        usage="%(prog)s [options] [--] [pytest args...]",
        description="Run the vcan-marked tests natively or inside User-Mode Linux.",
        exit_on_error=False,
    )
    parser.add_argument("--mode", default=env.get("TDARC_VCAN_MODE") or "auto")
    parser.add_argument("--timeout", default=env.get("TDARC_UML_TIMEOUT") or DEFAULT_TIMEOUT_S)
    parser.add_argument("--mem", default=env.get("TDARC_UML_MEM") or DEFAULT_MEM)
    parser.add_argument("--keep", action="store_true")
    parser.add_argument("--verbose", action="store_true")
    parser.add_argument("--module", default="pytest",
                        help="run python -m MODULE with the arguments instead of pytest")
    try:
        parsed = parser.parse_args(ours)
    except argparse.ArgumentError as err:
        raise HarnessError(str(err)) from err
    try:
        timeout_s = float(parsed.timeout)
    except ValueError as err:
        raise HarnessError(f'--timeout "{parsed.timeout}" is not a number of seconds') from err
    return Options(
        mode=str(parsed.mode),
        timeout_s=timeout_s,
        mem=str(parsed.mem),
        keep=bool(parsed.keep),
        verbose=bool(parsed.verbose),
        pytest_args=tuple(theirs) or DEFAULT_PYTEST_ARGS,
        module=str(parsed.module),
    )


def run(
    argv: Sequence[str],
    env: Mapping[str, str],
    probe: Callable[[Mapping[str, str]], HostFacts] = probe_host,
) -> int:
    """The harness: decide, run, and return the exit status (pytest's, or one of EXIT_*)."""
    try:
        options = parse_args(argv, env)
        facts = probe(env)
        plan = decide(
            facts,
            options.mode,
            lambda names: (
                create_native_interfaces(names, facts.ip)
                if facts.ip is not None
                else ((), "no ip tool")
            ),
        )
    except HarnessError as err:
        say(f"error: {err}")
        return EXIT_HARNESS_ERROR
    if plan.mode is Mode.SKIP:
        banner = "=" * 78
        say(f"{banner}\nvcan tests SKIPPED: {plan.reason}\n{banner}")
        return EXIT_SKIPPED
    say(f"running the vcan tests {plan.mode.value}: {plan.reason}")
    if plan.mode is Mode.NATIVE:
        return run_native(plan, options, facts, env)
    return run_uml(options, facts, env)


def main() -> int:
    return run(sys.argv[1:], os.environ)


if __name__ == "__main__":
    sys.exit(main())
