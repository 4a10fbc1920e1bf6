"""Fixtures of the end-to-end SocketCAN tests."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest

from tests.helpers.vcan import Procs


@pytest.fixture
def procs(tmp_path: Path) -> Iterator[Procs]:
    """The test's child processes (daemon, emulator, candump...), all killed and reaped."""
    ps = Procs(tmp_path)
    try:
        yield ps
    finally:
        ps.close()
