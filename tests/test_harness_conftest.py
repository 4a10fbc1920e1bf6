"""Tests of tests/conftest.py: the leak check and the vcan gating, run in a child pytest."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import textwrap
import xml.etree.ElementTree as ET
from pathlib import Path

import pytest

CONFTEST = Path(__file__).with_name("conftest.py")

SUITE = textwrap.dedent(
    """
    import subprocess, sys, threading, time
    import pytest

    def test_clean():
        pass

    def test_thread_leak():
        threading.Thread(target=time.sleep, args=(3,), name="leaky", daemon=True).start()

    def test_thread_that_finishes_within_the_grace_period():
        threading.Thread(target=time.sleep, args=(0.1,), daemon=True).start()

    def test_joined_thread():
        t = threading.Thread(target=time.sleep, args=(0.01,))
        t.start()
        t.join()

    CHILDREN = []

    def test_child_process_leak():
        CHILDREN.append(subprocess.Popen([sys.executable, "-c", "import time; time.sleep(3)"]))

    def test_waited_child():
        subprocess.run([sys.executable, "-c", "pass"], check=True)

    @pytest.mark.allow_leaks("keeps a thread on purpose")
    def test_allowed_leak():
        threading.Thread(target=time.sleep, args=(3,), daemon=True).start()

    @pytest.mark.vcan
    def test_needs_vcan():
        pass

    from drivers.bus import InProcessNetwork, open_bus

    def test_bus_leak():
        InProcessNetwork().open("leaky-leg")   # dropped, never closed
        open_bus("virtual", "leaky-virtual")

    def test_collected_bus_leak():
        import gc
        open_bus("virtual", "collected-virtual")   # dropped, never closed, collected at once
        gc.collect()

    def test_closed_buses():
        with open_bus("virtual", "tidy-virtual"):
            pass
        net = InProcessNetwork()
        net.open("tidy-leg").close()

    def test_after_a_bus_leak():
        # the leaked buses were closed by the check: nothing of them is left on the channel
        from drivers.bus import unclosed_buses
        assert unclosed_buses() == []
    """
)


def run_suite(tmp_path: Path, **env: str) -> dict[str, tuple[str, str]]:
    """Run SUITE under a copy of the conftest; {test name: (outcome, message)}."""
    shutil.copy(CONFTEST, tmp_path / "conftest.py")
    (tmp_path / "test_suite.py").write_text(SUITE)
    report = tmp_path / "report.xml"
    child_env = {k: v for k, v in os.environ.items() if not k.startswith("TDARC_")}
    # the child imports this checkout's project, whatever else is installed
    path = os.pathsep.join(filter(None, [str(CONFTEST.parents[1]), os.environ.get("PYTHONPATH")]))
    child_env.update(
        PYTHONPATH=path,
        TDARC_LEAK_GRACE_S="0.5", TDARC_VCAN0="no-such-can0", TDARC_VCAN1="no-such-can1", **env
    )
    subprocess.run(
        [sys.executable, "-m", "pytest", "-p", "no:cacheprovider", f"--junitxml={report}", "-q"],
        cwd=tmp_path,
        env=child_env,
        capture_output=True,
        timeout=120,
        check=False,
    )
    outcomes: dict[str, tuple[str, str]] = {}
    for case in ET.parse(report).getroot().iter("testcase"):
        results = [child for child in case if child.tag in ("skipped", "error", "failure")]
        outcome = results[0].tag if results else "passed"
        message = results[0].get("message", "") if results else ""
        outcomes[case.get("name", "")] = (outcome, message)
    return outcomes


@pytest.fixture(scope="module")
def outcomes(tmp_path_factory: pytest.TempPathFactory) -> dict[str, tuple[str, str]]:
    return run_suite(tmp_path_factory.mktemp("suite"))


@pytest.mark.parametrize(
    "name",
    [
        "test_clean",
        "test_thread_that_finishes_within_the_grace_period",
        "test_joined_thread",
        "test_waited_child",
        "test_allowed_leak",
        "test_closed_buses",
        "test_after_a_bus_leak",
    ],
)
def test_well_behaved_tests_pass(outcomes: dict[str, tuple[str, str]], name: str) -> None:
    assert outcomes[name] == ("passed", "")


def test_a_leaked_thread_fails_the_test_and_is_named(outcomes: dict[str, tuple[str, str]]) -> None:
    outcome, message = outcomes["test_thread_leak"]
    assert outcome == "error"
    assert "test leaked 1 thread(s), 0 child process(es) and 0 bus(es)" in message
    assert "thread 'leaky' (Thread, daemon=True)" in message


def test_a_leaked_child_process_fails_the_test_and_is_named(
    outcomes: dict[str, tuple[str, str]],
) -> None:
    outcome, message = outcomes["test_child_process_leak"]
    assert outcome == "error"
    assert "test leaked 0 thread(s), 1 child process(es) and 0 bus(es)" in message
    assert "import time; time.sleep(3)" in message


def test_a_bus_left_open_fails_the_test_and_is_named(
    outcomes: dict[str, tuple[str, str]],
) -> None:
    outcome, message = outcomes["test_bus_leak"]
    assert outcome == "error"
    assert "test leaked 0 thread(s), 0 child process(es) and 2 bus(es)" in message
    # each bus named: still open at the check, or collected before it (the registry is weak)
    for kind, interface, channel in (("InProcessBus", "inprocess", "leaky-leg"),
                                     ("PythonCanBus", "virtual", "leaky-virtual")):
        assert (f"bus {channel!r} ({kind}, interface {interface!r}) not closed" in message
                or f"{kind}({interface!r}, {channel!r}, ERROR_ACTIVE) collected without"
                   " close()" in message), message


def test_a_bus_collected_unclosed_fails_the_test_and_is_named(
    outcomes: dict[str, tuple[str, str]],
) -> None:
    # the registry holds buses weakly: gone before the check looks, the leak still counts
    outcome, message = outcomes["test_collected_bus_leak"]
    assert outcome == "error"
    assert "test leaked 0 thread(s), 0 child process(es) and 1 bus(es)" in message
    assert "PythonCanBus('virtual', 'collected-virtual', ERROR_ACTIVE) collected without close()" \
        in message


def test_a_vcan_test_without_interfaces_is_skipped_with_directions(
    outcomes: dict[str, tuple[str, str]],
) -> None:
    outcome, message = outcomes["test_needs_vcan"]
    assert outcome == "skipped"
    assert message == (
        "no-such-can0, no-such-can1 are not present: run the vcan tests through "
        "python -m harness.vcan, which boots User-Mode Linux"
    )


def test_under_the_harness_a_missing_interface_is_an_error(tmp_path: Path) -> None:
    outcome, message = run_suite(tmp_path, TDARC_VCAN_REQUIRED="1")["test_needs_vcan"]
    assert outcome == "error"
    assert "no-such-can0, no-such-can1 not present although TDARC_VCAN_REQUIRED=1" in message
