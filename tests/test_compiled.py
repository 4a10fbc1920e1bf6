"""A compiled build is never run stale in silence: a stale build named with its rebuild
command (the suite's start refuses it, the daemon's start-up warns), a missing one said."""

from __future__ import annotations

import hashlib
import logging
import sys
import sysconfig
from collections.abc import Iterator
from pathlib import Path

import pytest

from tdarc_hil.base import compiled
from tests.helpers import builds
from tests.helpers.peers import rig


@pytest.fixture
def package(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Iterator[Path]:
    """A package ``stalepkg`` on the path with a module ``mod`` (no build yet)."""
    root = tmp_path / "stalepkg"
    root.mkdir()
    (root / "__init__.py").write_text("")
    (root / "mod.py").write_text("X = 1\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    yield root
    for name in [n for n in sys.modules if n.startswith("stalepkg")]:
        del sys.modules[name]


def _build(root: Path) -> None:
    """A build of ``mod`` as the build script leaves it: the extension and its stamp."""
    suffix = sysconfig.get_config_var("EXT_SUFFIX") or ".so"
    (root / f"_mod_compiled{suffix}").write_bytes(b"")
    digest = hashlib.sha256((root / "mod.py").read_bytes()).hexdigest()
    compiled.stamp_path(root / "mod.py").write_text(digest + "\n")


def test_a_build_beside_an_edited_source_is_stale_and_names_the_rebuild(package: Path) -> None:
    assert compiled.stale_builds(["stalepkg.mod"]) == []  # no build: interpreted, not stale
    _build(package)
    assert compiled.stale_builds(["stalepkg.mod"]) == []  # built from this source
    (package / "mod.py").write_text("X = 2\n")  # edited, not rebuilt
    (stale,) = compiled.stale_builds(["stalepkg.mod"])
    assert stale.startswith("stalepkg.mod: the compiled build _mod_compiled")
    assert "about 4x slower" in stale and f"`{compiled.REBUILD}`" in stale
    compiled.stamp_path(package / "mod.py").unlink()  # a build without its stamp is stale too
    assert compiled.stale_builds(["stalepkg.mod"]) != []


def test_the_shipped_builds_are_not_stale() -> None:
    """What the suite's start checks: the builds in this checkout are their sources'."""
    assert compiled.stale_builds() == []


def test_the_daemon_warns_at_start_up_of_a_stale_build(
        package: Path, monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture) -> None:
    _build(package)
    (package / "mod.py").write_text("X = 2\n")
    monkeypatch.setattr(compiled, "MODULES", (*compiled.MODULES, "stalepkg.mod"))
    with caplog.at_level(logging.WARNING, logger="tdarc_hil.loop.daemon"):
        for _ in rig():
            pass
    warnings = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
    assert any(m.startswith("STALE COMPILED BUILD: stalepkg.mod:") and compiled.REBUILD in m
               for m in warnings), warnings


@pytest.mark.parametrize(("value", "ci"), [("true", True), ("TRUE", True), ("false", False),
                                           ("", False), (None, False)],
                         ids=["true", "TRUE", "false", "empty", "unset"])
def test_ci_is_ci_true_only(value: str | None, ci: bool, monkeypatch: pytest.MonkeyPatch) -> None:
    if value is None:
        monkeypatch.delenv("CI", raising=False)
    else:
        monkeypatch.setenv("CI", value)
    assert builds.in_ci() is ci
    mark = builds.needs_build("a.mod", "interpreted", "interpreted: no compiled build")
    assert mark.args == (not ci,)
    assert mark.kwargs["reason"].startswith("no compiled build of a.mod to compare with its"
                                            " source (interpreted: no compiled build);")
    assert compiled.REBUILD in mark.kwargs["reason"]
    assert builds.needs_build("a.mod", "compiled", "compiled (mypyc): x").args == (False,)
