"""Suite-wide pytest set-up: vcan gating and the leak check.

vcan
    A test marked ``vcan`` needs the SocketCAN interfaces named by ``$TDARC_VCAN0`` and
    ``$TDARC_VCAN1`` (default ``vcan0``, ``vcan1``).  Where they are missing the test is skipped
    with a reason that says how to run it (through ``python -m harness.vcan``, which boots
    User-Mode Linux when this kernel has no CAN).  Under the harness (``TDARC_VCAN_REQUIRED=1``)
    a missing interface is an error instead, so that a broken set-up cannot pass as skips.

Leaks
    An autouse fixture fails a test that leaves behind a Python thread or a child process it
    started, or a CAN bus it opened (any :class:`drivers.bus.CanBus`: raw SocketCAN,
    python-can, in-process, echo) and did not close, after a grace period of
    :data:`LEAK_GRACE_S` (2 s) for things that are shutting down.  The buses are named
    (type, interface, channel) and then closed, so that the next test starts clean.
    Threads that libraries start once and keep for good are allowed (:data:`THREAD_ALLOWLIST`),
    as are multiprocessing's own helper processes.  A test that means to leave something
    running marks itself ``@pytest.mark.allow_leaks("why")``.

The bus registry holds its buses weakly: a bus dropped without ``close()`` may be collected
before the check looks, and then counts as leaked all the same, named by
:func:`drivers.bus.collected_unclosed`.

Compiled builds
    A compiled module's build beside a source it was not built from (the source edited, the
    build not rebuilt: :func:`tdarc_hil.base.compiled.stale_builds`) fails the session at its
    start with the rebuild command, where a C compiler exists: the suite would otherwise run
    the interpreted source, about 4x slower, and the twin tests would test nothing. Where a
    module has no build at all its twin test is skipped, saying so
    (``tests/helpers/builds.py``), except in CI (``CI=true``), where that fails.

This file imports nothing from the project but :func:`drivers.bus.unclosed_buses`,
:func:`drivers.bus.collected_unclosed` and :mod:`tdarc_hil.base.compiled`, and those only where
they can be imported, so that it works while the project's modules are being written.
"""

from __future__ import annotations

import multiprocessing
import os
import re
import sys
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from multiprocessing import forkserver, resource_tracker
from pathlib import Path
from typing import Any

import pytest

REPO_ROOT = Path(__file__).resolve().parents[1]
if str(REPO_ROOT) not in sys.path:
    # "import harness.vcan" and the project's packages work however pytest was started.
    sys.path.insert(0, str(REPO_ROOT))

# How long a test's threads and children may take to finish after it; TDARC_LEAK_GRACE_S overrides.
LEAK_GRACE_S = float(os.environ.get("TDARC_LEAK_GRACE_S") or 2.0)
LEAK_POLL_S = 0.02


def _bus_registry() -> tuple[Callable[[], Sequence[Any]], Callable[[], Sequence[str]]]:
    """drivers.bus.unclosed_buses and collected_unclosed, or registries that are always empty
    without the project."""
    try:
        from drivers.bus import unclosed_buses
    except ImportError:
        return list, list
    try:
        from drivers.bus import collected_unclosed
    except ImportError:
        return unclosed_buses, list
    return unclosed_buses, collected_unclosed


_unclosed_buses, _collected_buses = _bus_registry()

# Threads started by libraries for the life of the process, matched against Thread.name.
# Threads that a foreign runtime (zenoh's Rust tokio workers, for one) creates are visible to
# Python only as threading._DummyThread objects, which are always allowed: they are not Python's
# to join.
THREAD_ALLOWLIST = (
    re.compile(r"QueueFeederThread"),  # multiprocessing.Queue's feeder: lives as long as the queue
    re.compile(r"pytest_timeout.*"),  # pytest-timeout's watchdog with timeout_method=thread
    re.compile(r"uml-console"),  # harness/vcan.py's console reader, in the harness's tests
    re.compile(r"Dask-Offload_\d+"),  # Dask distributed's process-wide offload executor
)


def pytest_sessionstart(session: pytest.Session) -> None:
    """Stop at once if a compiled build is stale and could be rebuilt here (module docstring)."""
    try:
        from tdarc_hil.base import compiled
    except ImportError:
        return
    stale = compiled.stale_builds()
    if stale and not compiled.toolchain():
        pytest.exit("stale compiled builds (rebuild them, then run the tests again):\n  "
                    + "\n  ".join(stale), returncode=pytest.ExitCode.USAGE_ERROR)


def pytest_configure(config: pytest.Config) -> None:
    config.addinivalue_line(
        "markers",
        "allow_leaks(reason): the test may leave threads, child processes or open buses behind",
    )


def _vcan_names() -> tuple[str, str]:
    return (
        os.environ.get("TDARC_VCAN0") or "vcan0",
        os.environ.get("TDARC_VCAN1") or "vcan1",
    )


def pytest_runtest_setup(item: pytest.Item) -> None:
    if item.get_closest_marker("vcan") is None:
        return
    missing = [name for name in _vcan_names() if not Path("/sys/class/net", name).exists()]
    if not missing:
        return
    which = ", ".join(missing)
    if os.environ.get("TDARC_VCAN_REQUIRED") == "1":
        pytest.fail(
            f"{which} not present although TDARC_VCAN_REQUIRED=1: the vcan harness should "
            "have created them (see its console output)",
            pytrace=False,
        )
    verb = "is" if len(missing) == 1 else "are"
    pytest.skip(
        f"{which} {verb} not present: run the vcan tests through "
        "python -m harness.vcan, which boots User-Mode Linux"
    )


def _child_pids() -> set[int]:
    """Live and zombie children of this process, read from /proc (no psutil)."""
    me = os.getpid()
    children = set()
    for entry in os.scandir("/proc"):
        if not entry.name.isdigit():
            continue
        try:
            with open(f"/proc/{entry.name}/stat", "rb") as stat:
                fields = stat.read().rpartition(b")")[2].split()
        except OSError:
            continue  # gone meanwhile
        if len(fields) > 1 and int(fields[1]) == me:
            children.add(int(entry.name))
    return children


def _helper_pids() -> set[int]:
    """multiprocessing's long-lived helpers: the resource tracker and the fork server."""
    pids = set()
    for holder, attr in (
        (getattr(resource_tracker, "_resource_tracker", None), "_pid"),
        (getattr(forkserver, "_forkserver", None), "_forkserver_pid"),
    ):
        pid = getattr(holder, attr, None)
        if isinstance(pid, int):
            pids.add(pid)
    return pids


def _allowed(thread: threading.Thread) -> bool:
    if isinstance(thread, threading._DummyThread):
        return True
    return any(pattern.fullmatch(thread.name) for pattern in THREAD_ALLOWLIST)


def _describe_pid(pid: int) -> str:
    try:
        with open(f"/proc/{pid}/cmdline", "rb") as cmdline:
            argv = cmdline.read().replace(b"\0", b" ").decode(errors="replace").strip()
        with open(f"/proc/{pid}/stat", "rb") as stat:
            state = stat.read().rpartition(b")")[2].split()[0].decode()
    except OSError:
        return f"pid {pid} (gone)"
    return f"pid {pid} [{'zombie: not waited for' if state == 'Z' else state}] {argv[:120]}"


def _leaks(
    threads_before: set[threading.Thread], children_before: set[int], buses_before: set[Any],
    collected_before: int,
) -> tuple[list[threading.Thread], list[int], list[Any], list[str]]:
    multiprocessing.active_children()  # joins (reaps) multiprocessing children that finished
    threads = [
        t
        for t in threading.enumerate()
        if t not in threads_before and t.is_alive() and not _allowed(t)
    ]
    children = sorted(_child_pids() - children_before - _helper_pids())
    buses = [b for b in _unclosed_buses() if b not in buses_before]
    return threads, children, buses, list(_collected_buses()[collected_before:])


def _describe_bus(bus: Any) -> str:
    return f"bus {bus.channel!r} ({type(bus).__name__}, interface {bus.interface!r}) not closed"


@pytest.fixture(autouse=True)
def _no_leaked_threads_or_processes(request: pytest.FixtureRequest) -> Iterator[None]:
    threads_before = set(threading.enumerate())
    children_before = _child_pids()
    buses_before = set(_unclosed_buses())
    collected_before = len(_collected_buses())
    yield
    if request.node.get_closest_marker("allow_leaks") is not None:
        return
    deadline = time.monotonic() + LEAK_GRACE_S
    threads, children, buses, collected = _leaks(threads_before, children_before,
                                                 buses_before, collected_before)
    while (threads or children or buses) and time.monotonic() < deadline:
        time.sleep(LEAK_POLL_S)
        threads, children, buses, collected = _leaks(threads_before, children_before,
                                                     buses_before, collected_before)
    if not (threads or children or buses or collected):
        return
    lines = [f"thread {t.name!r} ({type(t).__name__}, daemon={t.daemon})" for t in threads]
    lines += [_describe_pid(pid) for pid in children]
    lines += [_describe_bus(bus) for bus in buses]
    lines += [f"{name} collected without close()" for name in collected]
    for bus in buses:  # the next test starts without them
        bus.close()
    pytest.fail(
        f"test leaked {len(threads)} thread(s), {len(children)} child process(es) and"
        f" {len(buses) + len(collected)} bus(es), still there {LEAK_GRACE_S:.0f} s after it ended"
        " (stop/join/close what you start, or mark the test allow_leaks):\n  "
        + "\n  ".join(lines),
        pytrace=False,
    )
