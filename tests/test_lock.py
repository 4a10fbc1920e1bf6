"""The development and test lock (requirements/dev.lock) against pyproject.toml and the README.

``scripts/setup.sh`` installs the lock with ``--require-hashes --no-deps``: a range edited in
pyproject.toml without a new lock would install versions outside it, with no resolver to say
so. These tests say so, and hold the README's "Tested with" line to the lock.
"""

from __future__ import annotations

import importlib.metadata
import importlib.util
import re
import sys
import tomllib
from pathlib import Path
from types import ModuleType

import pytest
from packaging.markers import Marker
from packaging.requirements import Requirement

ROOT = Path(__file__).resolve().parent.parent


def _locktool() -> ModuleType:
    spec = importlib.util.spec_from_file_location("locktool", ROOT / "scripts" / "locktool.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


locktool = _locktool()
LOCKED = locktool.read_lock()


def _requirements(extras: tuple[str, ...]) -> list[Requirement]:
    """pyproject.toml's dependencies and those of ``extras``, the project's own extras expanded
    (``tdarc-hil[all]`` inside ``test``)."""
    project = tomllib.loads((ROOT / "pyproject.toml").read_text(encoding="utf-8"))["project"]
    optional = project["optional-dependencies"]
    found = [Requirement(r) for r in project["dependencies"]]
    todo, seen = list(extras), set()
    while todo:
        extra = todo.pop()
        if extra in seen:
            continue
        seen.add(extra)
        for text in optional[extra]:
            req = Requirement(text)
            if req.name == project["name"]:
                todo.extend(req.extras)
            else:
                found.append(req)
    return found


def _applies(marker: str, env: dict[str, str]) -> bool:
    return not marker or Marker(marker).evaluate(env)


@pytest.mark.parametrize("python", ["3.11", "3.12", "3.13"])
def test_lock_satisfies_every_range_that_setup_installs(python: str) -> None:
    env = {"python_version": python, "python_full_version": f"{python}.0",
           "sys_platform": "linux", "platform_system": "Linux",
           "platform_machine": "x86_64", "platform_python_implementation": "CPython",
           "implementation_name": "cpython", "os_name": "posix"}
    wrong = []
    for req in _requirements(("test", "sweep")):
        if req.marker is not None and not req.marker.evaluate(env):
            continue
        name = locktool.canonical(req.name)
        versions = [v for v, marker in LOCKED.get(name, []) if _applies(marker, env)]
        if len(versions) != 1:
            wrong.append(f"{req}: {len(versions)} pins for Python {python} in the lock")
        elif not req.specifier.contains(versions[0], prereleases=True):
            wrong.append(f"{req}: the lock has {versions[0]}")
    assert not wrong, "requirements/dev.lock is out of date (run scripts/lock.sh --keep): " + (
        "; ".join(wrong))


def test_every_pin_has_hashes() -> None:
    text = (ROOT / "requirements" / "dev.lock").read_text(encoding="utf-8")
    blocks = re.split(r"\n(?=[A-Za-z0-9])", text.split("\n", 2)[2])
    unhashed = [b.split()[0] for b in blocks if "==" in b and "--hash=sha256:" not in b]
    assert not unhashed
    assert len(blocks) == sum(len(v) for v in LOCKED.values())


def test_readme_names_the_locked_versions() -> None:
    assert locktool.readme_line() == locktool.tested_with(LOCKED)


def test_the_lock_is_what_this_venv_runs() -> None:
    """The suite runs in the environment the lock describes (scripts/setup.sh), not in one that
    happens to be close: a package of another version here is named."""
    wrong = []
    for name in locktool.TESTED_WITH:
        versions = {v for v, _ in LOCKED[name]}
        have = importlib.metadata.version(name)
        if have not in versions:
            wrong.append(f"{name} {have} (lock: {'/'.join(sorted(versions))})")
    if wrong and (ROOT / ".venv-latest").resolve() == Path(sys.prefix).resolve():
        pytest.skip("scripts/test.sh --latest: newer releases on purpose: " + ", ".join(wrong))
    assert not wrong
