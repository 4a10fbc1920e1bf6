"""The twin tests' condition: a module's compiled build exists (else skipped, saying why)."""

from __future__ import annotations

import os

import pytest

from tdarc_hil.base import compiled


def in_ci() -> bool:
    """``CI=true`` in the environment (GitHub Actions, GitLab CI and others set it)."""
    return os.environ.get("CI", "").lower() == "true"


def needs_build(module: str, implementation: str, why: str) -> pytest.MarkDecorator:
    """Skip a test of ``module``'s compiled build against its source where the module runs
    interpreted (``implementation`` and ``why``: the module's ``IMPLEMENTATION``, ``WHY``),
    with a reason that says so and how to build it; in CI the test runs, and fails."""
    return pytest.mark.skipif(
        implementation != "compiled" and not in_ci(),
        reason=f"no compiled build of {module} to compare with its source ({why});"
               f" `{compiled.REBUILD}` builds it (in CI, CI=true, this fails)")
