"""Node for the tests that run a JavaScript client the project did not write (``tests/js``,
``tests/js-ws``: each installed from its package-lock.json by ``scripts/setup.sh --js``)."""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import pytest


def node_for(folder: Path, package: str) -> str:
    """The ``node`` executable, once ``folder``'s ``node_modules`` holds ``package``.

    Skipped, saying why, where either is missing; failed instead in CI (``CI=true``), where
    the clients must run.
    """
    node = shutil.which("node")
    where = f"tests/{folder.name}"
    why = None
    if node is None:
        why = "no node on PATH (scripts/setup.sh --js installs Debian's nodejs)"
    elif not (folder / "node_modules" / package).is_dir():
        why = f"{where}/node_modules lacks {package} (scripts/setup.sh --js runs npm ci there)"
    if why is None:
        assert node is not None
        return node
    if os.environ.get("CI") in ("true", "1"):
        pytest.fail(f"{why}, and CI=true: the JavaScript clients must run in CI")
    pytest.skip(why)
