"""Tests of harness/vcan.py that run on the host: decision logic, status file, init script.

The real proof, a UML boot running the vcan smoke tests, is the vcan run of scripts/test.sh.
"""

from __future__ import annotations

import io
import re
import shutil
import subprocess
from collections.abc import Mapping, Sequence
from pathlib import Path

import pytest

from harness import vcan as h

UP = h.InterfaceState("vcan0", present=True, is_can=True, up=True)
UP1 = h.InterfaceState("vcan1", present=True, is_can=True, up=True)
DOWN1 = h.InterfaceState("vcan1", present=True, is_can=True, up=False)
ABSENT0 = h.InterfaceState("vcan0", present=False, is_can=False, up=False)
ABSENT1 = h.InterfaceState("vcan1", present=False, is_can=False, up=False)
ETH0 = h.InterfaceState("vcan0", present=True, is_can=False, up=True)


def facts(
    *,
    interfaces: tuple[h.InterfaceState, ...] = (ABSENT0, ABSENT1),
    root: bool = True,
    ip: bool = True,
    uml: bool = True,
    modules: bool = True,
    insmod: bool = True,
) -> h.HostFacts:
    return h.HostFacts(
        interfaces=interfaces,
        is_root=root,
        ip=Path("/usr/sbin/ip") if ip else None,
        uml_binary=Path("/usr/bin/linux.uml") if uml else None,
        uml_modules=Path("/usr/lib/uml/modules/6.1/kernel") if modules else None,
        insmod=Path("/usr/sbin/insmod") if insmod else None,
    )


class FakeCreate:
    """Stands in for create_native_interfaces: records calls, returns a canned answer."""

    def __init__(self, error: str | None = None) -> None:
        self.error = error
        self.calls: list[list[str]] = []

    def __call__(self, names: Sequence[str]) -> tuple[tuple[str, ...], str | None]:
        self.calls.append(list(names))
        return ((), self.error) if self.error else (tuple(names), None)


# --- decide ----------------------------------------------------------------------------------


def test_existing_up_interfaces_run_natively_without_creating_anything() -> None:
    create = FakeCreate()
    plan = h.decide(facts(interfaces=(UP, UP1), root=False, uml=False), "auto", create)
    assert plan == h.Plan(h.Mode.NATIVE, "vcan0, vcan1 exist and are up")
    assert create.calls == []


def test_root_creates_missing_interfaces_natively_and_remembers_them() -> None:
    create = FakeCreate()
    plan = h.decide(facts(interfaces=(UP, DOWN1)), "auto", create)
    assert plan.mode is h.Mode.NATIVE
    assert plan.created == ("vcan1",)
    assert create.calls == [["vcan1"]]


def test_kernel_without_vcan_falls_back_to_uml_and_says_why() -> None:
    create = FakeCreate("Error: Unknown device type.")
    plan = h.decide(facts(), "auto", create)
    assert plan.mode is h.Mode.UML
    assert plan.reason == "no native vcan (Error: Unknown device type.): booting User-Mode Linux"


def test_non_root_does_not_try_to_create_and_uses_uml() -> None:
    create = FakeCreate()
    plan = h.decide(facts(root=False), "auto", create)
    assert plan.mode is h.Mode.UML
    assert "not root" in plan.reason
    assert create.calls == []


def test_a_non_can_interface_of_that_name_is_never_used() -> None:
    create = FakeCreate()
    plan = h.decide(facts(interfaces=(ETH0, UP1)), "auto", create)
    assert plan.mode is h.Mode.UML
    assert "vcan0 exists but is not a CAN interface" in plan.reason
    assert create.calls == []


@pytest.mark.parametrize(
    ("host", "phrase"),
    [
        pytest.param(
            facts(uml=False), "no linux.uml (Debian package user-mode-linux)", id="no-uml"
        ),
        pytest.param(facts(modules=False), "no CAN modules under", id="no-modules"),
        pytest.param(facts(insmod=False), "no insmod (Debian package kmod)", id="no-insmod"),
    ],
)
def test_neither_native_nor_uml_skips_with_the_reason_and_the_fix(
    host: h.HostFacts, phrase: str
) -> None:
    plan = h.decide(host, "auto", FakeCreate("Error: Unknown device type."))
    assert plan.mode is h.Mode.SKIP
    assert phrase in plan.reason
    assert "Unknown device type" in plan.reason
    assert "scripts/setup.sh --vcan" in plan.reason


def test_forced_uml_skips_the_native_attempt() -> None:
    create = FakeCreate()
    plan = h.decide(facts(interfaces=(UP, UP1)), "uml", create)
    assert plan == h.Plan(h.Mode.UML, "UML requested: booting User-Mode Linux")
    assert create.calls == []


@pytest.mark.parametrize(
    ("requested", "host", "message"),
    [
        pytest.param(
            "uml",
            facts(uml=False),
            "UML requested but not possible: no linux.uml (Debian package user-mode-linux)",
            id="uml-without-uml",
        ),
        pytest.param(
            "native",
            facts(root=False),
            "native vcan requested but not possible: interfaces missing or down, "
            "and not root to create them",
            id="native-without-root",
        ),
        pytest.param("qemu", facts(), 'unknown mode "qemu"', id="unknown-mode"),
    ],
)
def test_a_forced_mode_that_cannot_run_is_an_error_not_a_skip(
    requested: str, host: h.HostFacts, message: str
) -> None:
    with pytest.raises(h.HarnessError, match="^" + re.escape(message)):
        h.decide(host, requested, FakeCreate("Error: Unknown device type."))


# --- native interface creation ----------------------------------------------------------------


class FakeIp:
    def __init__(self, fail_on: str | None = None) -> None:
        self.fail_on = fail_on
        self.argvs: list[list[str]] = []

    def __call__(self, argv: list[str]) -> str | None:
        self.argvs.append(argv[1:])
        if self.fail_on is not None and self.fail_on in " ".join(argv):
            return "Error: Unknown device type."
        return None


def test_native_creation_undoes_what_it_created_on_a_later_error(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    monkeypatch.setattr(h, "find_tool", lambda name: None)  # no modprobe
    monkeypatch.setattr(h, "read_interface", lambda name: ABSENT0)
    ip = FakeIp(fail_on="add dev vcan1")
    created, error = h.create_native_interfaces(["vcan0", "vcan1"], Path("ip"), ip)
    assert created == ()
    assert error == "ip link add dev vcan1 type vcan: Error: Unknown device type."
    assert ip.argvs == [
        ["link", "add", "dev", "vcan0", "type", "vcan"],
        ["link", "set", "up", "vcan0"],
        ["link", "add", "dev", "vcan1", "type", "vcan"],
        ["link", "delete", "dev", "vcan0"],
    ]


# --- host facts ------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("files", "expected"),
    [
        pytest.param({"type": "280\n", "flags": "0xc1\n"}, (True, True, True), id="can-up"),
        pytest.param({"type": "280\n", "flags": "0x80\n"}, (True, True, False), id="can-down"),
        pytest.param({"type": "1\n", "flags": "0x1003\n"}, (True, False, True), id="ethernet"),
        pytest.param({}, (False, False, False), id="absent"),
        pytest.param({"type": "garbage", "flags": "0x1"}, (False, False, False), id="unreadable"),
    ],
)
def test_interface_state_is_read_from_sysfs(
    tmp_path: Path, files: dict[str, str], expected: tuple[bool, bool, bool]
) -> None:
    if files:
        (tmp_path / "vcan0").mkdir()
        for name, text in files.items():
            (tmp_path / "vcan0" / name).write_text(text)
    state = h.read_interface("vcan0", tmp_path)
    assert (state.present, state.is_can, state.up) == expected


def test_uml_modules_need_every_can_module(tmp_path: Path) -> None:
    kernel = tmp_path / "6.1.176" / "kernel"
    for module in h.CAN_MODULES[:-1]:
        (kernel / module).parent.mkdir(parents=True, exist_ok=True)
        (kernel / module).touch()
    assert h.find_uml_modules(tmp_path) is None  # vcan.ko missing
    (kernel / h.CAN_MODULES[-1]).touch()
    assert h.find_uml_modules(tmp_path) == kernel
    assert h.find_uml_modules(tmp_path, release="6.1.176") == kernel
    assert h.find_uml_modules(tmp_path, release="6.2.0") is None


@pytest.mark.parametrize(
    ("env", "names"),
    [
        pytest.param({}, ("vcan0", "vcan1"), id="defaults"),
        pytest.param({"TDARC_VCAN0": "left", "TDARC_VCAN1": "right"}, ("left", "right"), id="env"),
        pytest.param({"TDARC_VCAN0": ""}, ("vcan0", "vcan1"), id="empty-means-default"),
    ],
)
def test_interface_names_come_from_the_environment(
    env: dict[str, str], names: tuple[str, str]
) -> None:
    assert h.interface_names(env) == names


# --- status file and outcome ------------------------------------------------------------------


@pytest.mark.parametrize(
    ("text", "expected"),
    [
        pytest.param("", h.GuestStatus(None, None, None), id="empty"),
        pytest.param(
            "phase=boot\nphase=modules\nphase=pytest\npytest_exit=1\nphase=done\n",
            h.GuestStatus(1, None, "done"),
            id="complete",
        ),
        pytest.param(
            "phase=boot\nphase=modules\nerror=insmod net/can/can.ko failed\n",
            h.GuestStatus(None, "insmod net/can/can.ko failed", "modules"),
            id="setup-error",
        ),
        pytest.param(
            "garbage\npytest_exit=x\npytest_exit=-1\npytest_exit=5\n\x00\x00",
            h.GuestStatus(5, None, None),
            id="malformed-lines-ignored",
        ),
    ],
)
def test_status_file_parsing(text: str, expected: h.GuestStatus) -> None:
    assert h.parse_status(text) == expected


@pytest.mark.parametrize(
    ("status", "timed_out", "console", "code", "verdict"),
    [
        pytest.param(
            h.GuestStatus(5, None, "done"),
            False,
            "",
            5,
            "pytest inside UML exited with status 5",
            id="pytest-status-passes-through",
        ),
        pytest.param(
            h.GuestStatus(None, None, "pytest"),
            True,
            "",
            h.EXIT_TIMEOUT,
            "UML killed after the 60 s timeout during phase 'pytest'",
            id="timeout",
        ),
        pytest.param(
            h.GuestStatus(None, "creating vcan1 failed", "interfaces"),
            False,
            "",
            h.EXIT_HARNESS_ERROR,
            "UML guest set-up failed: creating vcan1 failed",
            id="setup-error",
        ),
        pytest.param(
            h.GuestStatus(None, None, None),
            False,
            "userspace - ptrace set fp regs failed, errno = 14\nKernel panic - not syncing",
            h.EXIT_HARNESS_ERROR,
            "UML stopped before its init script ran without a pytest status (the host's XSAVE",
            id="xsave-crash-gets-a-hint",
        ),
    ],
)
def test_outcome(
    status: h.GuestStatus, timed_out: bool, console: str, code: int, verdict: str
) -> None:
    got_code, got_verdict = h.outcome(status, timed_out=timed_out, timeout_s=60, console=console)
    assert got_code == code
    assert got_verdict.startswith(verdict)


# --- guest set-up -----------------------------------------------------------------------------


def render(pytest_args: Sequence[str] = ("-m", "vcan"), env: Mapping[str, str] = {}) -> str:
    return h.render_init_script(
        status_file=Path("/var/tmp/w dir/status"),
        modules=Path("/usr/lib/uml/modules/6.1.176/kernel"),
        required_modules=h.CAN_MODULES,
        optional_modules=["lib/crc-ccitt.ko", h.IPV6_MODULE],
        insmod=Path("/usr/sbin/insmod"),
        ip=Path("/usr/sbin/ip"),
        interfaces=["vcan0", "vcan1"],
        env=dict(env),
        python=Path("/work/main/.venv/bin/python"),
        pytest_args=pytest_args,
        repo_root=Path("/work/main"),
    )


def test_init_script_loads_the_modules_in_dependency_order() -> None:
    script = render()
    positions = [script.index(f"/kernel/{module} ") for module in h.CAN_MODULES]
    assert positions == sorted(positions)
    assert script.index("phase modules") < positions[0]


def test_init_script_loads_ipv6_before_lo_comes_up_but_does_not_need_it() -> None:
    script = render()
    ipv6 = script.index("/kernel/net/ipv6/ipv6.ko || echo")
    assert script.index("/kernel/lib/crc-ccitt.ko && ") < ipv6 < script.index("link set lo up")


def test_module_load_order_follows_modules_dep(tmp_path: Path) -> None:
    kernel = tmp_path / "6.1" / "kernel"
    kernel.mkdir(parents=True)
    (tmp_path / "6.1" / "modules.dep").write_text(
        "kernel/drivers/net/can/vcan.ko: kernel/drivers/net/can/dev/can-dev.ko\n"
        "kernel/net/can/can-raw.ko: kernel/net/can/can.ko\n"
        "kernel/net/can/can.ko:\n"
        "kernel/a.ko: kernel/b.ko kernel/c.ko\n"
        "kernel/c.ko: kernel/b.ko\n"
    )
    assert h.load_order(kernel, ["net/can/can-raw.ko", "drivers/net/can/vcan.ko"]) == [
        "net/can/can.ko",
        "net/can/can-raw.ko",
        "drivers/net/can/dev/can-dev.ko",
        "drivers/net/can/vcan.ko",
    ]
    assert h.load_order(kernel, ["a.ko"]) == ["b.ko", "c.ko", "a.ko"]  # last listed loads first
    assert h.load_order(tmp_path, ["x.ko", "y.ko"]) == ["x.ko", "y.ko"]  # no modules.dep


def test_init_script_creates_both_interfaces_then_runs_pytest_then_powers_off() -> None:
    script = render(["tests/vcan", "-k", "down and not slow"])
    add0 = script.index("link add dev vcan0 type vcan")
    add1 = script.index("link add dev vcan1 type vcan")
    run = script.index("/work/main/.venv/bin/python -m pytest tests/vcan -k 'down and not slow'")
    status = script.index('echo "pytest_exit=$?" >> "$STATUS"')
    assert add0 < add1 < run < status
    assert script.rstrip().endswith("power_off")  # PID 1 must never simply exit
    assert "echo o > /proc/sysrq-trigger" in script
    assert "STATUS='/var/tmp/w dir/status'" in script


def test_init_script_keeps_writes_off_the_hosts_tmp_run_and_shm() -> None:
    script = render()
    for mount_point in ("/tmp", "/run", "/dev/shm"):
        assert f"tmpfs {mount_point} ||" in script


@pytest.mark.skipif(shutil.which("sh") is None, reason="no /bin/sh to check the syntax with")
def test_init_script_is_valid_sh_with_awkward_arguments(tmp_path: Path) -> None:
    script = tmp_path / "init.sh"
    script.write_text(render(["-k", 'it\'s "odd" $HOME `x`'], {"TDARC_X": "a b'c"}))
    done = subprocess.run(["sh", "-n", str(script)], capture_output=True, text=True, check=False)
    assert done.returncode == 0, done.stderr
    assert "export TDARC_X='a b'\"'\"'c'" in script.read_text()


def test_guest_env_marks_uml_names_the_interfaces_and_passes_ci_settings_through() -> None:
    host = {
        "CI": "true",
        "PYTEST_ADDOPTS": "-x",
        "HYPOTHESIS_PROFILE": "ci",
        "TDARC_SOMETHING": "1",
        "TDARC_IN_UML": "0",
        "HOME": "/root",
        "LD_PRELOAD": "/x.so",
        "SSH_AUTH_SOCK": "/run/agent",
    }
    env = h.guest_env(
        host,
        python=Path("/work/main/.venv/bin/python"),
        interfaces=["vcan0", "vcan1"],
        shared_dir=Path("/var/tmp/w/shared"),
    )
    assert env["TDARC_IN_UML"] == "1"
    assert env["TDARC_VCAN_REQUIRED"] == "1"
    assert (env["TDARC_VCAN0"], env["TDARC_VCAN1"]) == ("vcan0", "vcan1")
    assert env["PATH"].startswith("/work/main/.venv/bin:")
    assert env["VIRTUAL_ENV"] == "/work/main/.venv"
    assert env["HOME"] == "/run/home" and env["TMPDIR"] == "/run/tmp"  # guest-private tmpfs
    assert env["TDARC_UML_SHARED"] == "/var/tmp/w/shared"
    for passed in ("CI", "PYTEST_ADDOPTS", "HYPOTHESIS_PROFILE", "TDARC_SOMETHING"):
        assert env[passed] == host[passed]
    assert "LD_PRELOAD" not in env and "SSH_AUTH_SOCK" not in env


def test_uml_command_uses_the_host_filesystem_and_a_private_uml_dir() -> None:
    argv = h.uml_command(
        Path("/usr/bin/linux.uml"), mem="1G", workdir=Path("/var/tmp/w"), init=Path("/i.sh")
    )
    assert argv[0] == "/usr/bin/linux.uml"
    for arg in ("mem=1G", "rootfstype=hostfs", "rootflags=/", "rw", "init=/i.sh"):
        assert arg in argv
    assert "uml_dir=/var/tmp/w" in argv
    assert "con0=fd:0,fd:1" in argv


@pytest.mark.skipif(shutil.which("cc") is None, reason="no C compiler")
def test_xstate_shim_builds_and_exports_ptrace(tmp_path: Path) -> None:
    library, note = h.build_shim(tmp_path)
    assert library is not None, note
    symbols = subprocess.run(
        ["nm", "-D", "--defined-only", str(library)], capture_output=True, text=True, check=False
    )
    if symbols.returncode == 0:
        assert " T ptrace" in symbols.stdout


# --- command line -----------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("argv", "ours", "theirs"),
    [
        pytest.param([], [], [], id="empty"),
        pytest.param(["tests/vcan", "-q"], [], ["tests/vcan", "-q"], id="pytest-only"),
        pytest.param(
            ["--mode", "uml", "--keep", "-x", "--mem=2G"],
            ["--mode", "uml", "--keep"],
            ["-x", "--mem=2G"],
            id="options-stop-at-the-first-pytest-arg",
        ),
        pytest.param(
            ["--timeout=5", "--", "--verbose"], ["--timeout=5"], ["--verbose"], id="double-dash"
        ),
    ],
)
def test_split_args(argv: list[str], ours: list[str], theirs: list[str]) -> None:
    assert h.split_args(argv) == (ours, theirs)


def test_parse_args_defaults_come_from_the_environment() -> None:
    options = h.parse_args([], {"TDARC_UML_TIMEOUT": "30", "TDARC_UML_MEM": "2G"})
    assert options == h.Options(
        mode="auto",
        timeout_s=30.0,
        mem="2G",
        keep=False,
        verbose=False,
        pytest_args=h.DEFAULT_PYTEST_ARGS,
    )


def test_parse_args_rejects_a_bad_timeout() -> None:
    with pytest.raises(h.HarnessError, match='--timeout "soon" is not a number of seconds'):
        h.parse_args(["--timeout", "soon"], {})


def test_run_reports_a_skip_loudly_with_exit_77(capsys: pytest.CaptureFixture[str]) -> None:
    code = h.run(["tests/vcan"], {}, probe=lambda env: facts(root=False, uml=False))
    assert code == h.EXIT_SKIPPED == 77
    out = capsys.readouterr().out
    assert "vcan tests SKIPPED: no native vcan" in out
    assert "no linux.uml" in out


def test_run_turns_a_harness_error_into_exit_70(capsys: pytest.CaptureFixture[str]) -> None:
    code = h.run(["--mode", "uml"], {}, probe=lambda env: facts(uml=False))
    assert code == h.EXIT_HARNESS_ERROR == 70
    assert "error: UML requested but not possible" in capsys.readouterr().out


def test_console_pump_hides_boot_noise_and_stamps_phases() -> None:
    console = (
        b"Linux version 6.1\r\nSELinux: noise\r\n"
        b"@@tdarc-uml@@ boot\r\ncollecting ...\rcollected 6 items\r\n"
        b"@@tdarc-uml@@ pytest\r\n6 passed\r\n"
    )
    log, out = io.StringIO(), io.StringIO()
    pump = h.ConsolePump(io.BytesIO(console), log, out, verbose=False)
    pump.run()  # synchronously, in this thread
    assert (
        out.getvalue() == "@@tdarc-uml@@ boot\ncollected 6 items\n@@tdarc-uml@@ pytest\n6 passed\n"
    )
    assert log.getvalue().startswith("Linux version 6.1\nSELinux: noise\n")
    assert list(pump.phase_started) == ["boot", "pytest"]


def test_timings_name_each_stage() -> None:
    text = h.timings(
        100.0, {"boot": 100.2, "modules": 101.5, "pytest": 102.0, "done": 110.0}, 110.1
    )
    assert text == "UML ran 10.1 s: boot 1.5 s, set-up 0.5 s, pytest 8.0 s, power-off 0.1 s"


@pytest.mark.parametrize(
    ("size", "expected"),
    [("1G", 1 << 30), ("512M", 512 << 20), ("65536k", 65536 << 10), ("4096", 4096)],
)
def test_memory_sizes_as_uml_takes_them(size: str, expected: int) -> None:
    assert h.size_bytes(size) == expected


def test_a_bad_memory_size_is_a_harness_error() -> None:
    with pytest.raises(h.HarnessError, match='memory size "1 GB" is not like 1G'):
        h.size_bytes("1 GB")


def test_module_option_runs_another_module_with_the_arguments() -> None:
    opts = h.parse_args(["--module", "tdarc_hil", "--", "bench", "--seconds", "1"], {})
    assert opts.module == "tdarc_hil"
    assert opts.pytest_args == ("bench", "--seconds", "1")
    assert h.parse_args(["-k", "x"], {}).module == "pytest"


def _init_script(repo: Path, python: Path) -> str:
    return h.render_init_script(
        status_file=Path("/var/tmp/x/status"), modules=Path("/m"), required_modules=["can.ko"],
        optional_modules=[], insmod=Path("/sbin/insmod"), ip=Path("/sbin/ip"),
        interfaces=["vcan0"], env={}, python=python, pytest_args=["-q"], repo_root=repo,
    )


@pytest.mark.parametrize(("repo", "python"), [
    ("/tmp/ciclone", "/tmp/ciclone/.venv/bin/python"),  # a CI clone under /tmp
    ("/work/main", "/tmp/venv/bin/python"),  # only the interpreter there
])
def test_the_guest_keeps_the_hosts_tmp_when_the_project_lives_there(repo: str,
                                                                   python: str) -> None:
    assert "mount -t tmpfs -o mode=1777 tmpfs /tmp ||" in _init_script(
        Path("/srv/repo"), Path("/opt/v/bin/python"))
    under_tmp = _init_script(Path(repo), Path(python))
    assert "tmpfs /tmp" not in under_tmp and "/tmp is the host's" in under_tmp
