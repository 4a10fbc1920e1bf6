"""The compiled builds of the project's hot modules: which exist, and the one rule for using one.

A few modules of plain float code (:data:`MODULES`) are compiled by mypyc
(``scripts/build_compiled.py``, which ``scripts/setup.sh`` runs where a C compiler and the Python
headers exist). Each build is a byte-for-byte copy of its source compiled beside it as
``_<name>_compiled`` (:func:`compiled_name`), with the SHA-256 of the source it was built from
in ``_<name>_compiled.sha256`` (:func:`stamp_path`). The source stays the one definition: its
module body ends with :func:`adopt`, which puts the compiled copy's definitions of the
module's ``API`` in place of its own only when that stamp is the source's own hash (a build of
another version of the source never runs; :func:`load`); otherwise, or with
``TDARC_KERNEL=interpreted`` in the environment (for every module alike), the interpreted
source runs. Either way the module keeps its own definitions as ``interpreted`` and says which
build runs and why in ``IMPLEMENTATION`` and ``WHY``. The builds use ``-ffp-contract=off`` (no
fused multiply-add), so a compiled module does its source's IEEE double operations in the same
order: the tests hold each pair bit for bit equal.

This module imports nothing of the project (the build script reads :data:`MODULES` from it
without importing the package).
"""

from __future__ import annotations

import hashlib
import importlib
import importlib.util
import os
import shutil
import sysconfig
from collections.abc import Sequence
from pathlib import Path
from types import ModuleType
from typing import Any, Final

#: The modules with a compiled build, bottom layer first. A source's module body ends with
#: ``IMPLEMENTATION, WHY = adopt(globals(), API)`` (:func:`adopt`).
MODULES: Final = ("tdarc_hil.control.kernel", "tdarc_hil.model.trajectory",
                  "sim_joints.boardcore")

#: ``TDARC_KERNEL=interpreted`` in the environment: every module runs its interpreted source.
ENV: Final = "TDARC_KERNEL"
#: What rebuilds the compiled modules (run from the checkout; ``scripts/setup.sh`` runs it).
REBUILD: Final = "python scripts/build_compiled.py"

#: What each module loaded by :func:`load` runs, ``"compiled (mypyc): <path>"`` or
#: ``"interpreted: <why>"`` (``bench --json`` reports it, the daemon logs it).
status: dict[str, str] = {}


def compiled_name(module: str) -> str:
    """The compiled copy of ``module``: ``a.b.c`` -> ``a.b._c_compiled``."""
    package, _, name = module.rpartition(".")
    return f"{package}._{name}_compiled" if package else f"_{name}_compiled"


def stamp_path(source: Path) -> Path:
    """Beside the compiled copy of ``source``: the SHA-256 (hex) of the source it was built
    from."""
    return source.with_name(f"_{source.stem}_compiled.sha256")


def compiled_build(source: Path, stamp: Path, module: str) -> tuple[ModuleType | None, str]:
    """The compiled module ``module`` if it was built from exactly ``source`` (per ``stamp``),
    else None; and why, in one line."""
    if os.environ.get(ENV, "") == "interpreted":
        return None, f"interpreted: {ENV}=interpreted"
    try:
        spec = importlib.util.find_spec(module)
    except (ImportError, ValueError):
        spec = None
    if spec is None or spec.origin is None:
        return None, "interpreted: no compiled build (bash scripts/setup.sh builds one)"
    try:
        built_from = stamp.read_text().strip()
        digest = hashlib.sha256(source.read_bytes()).hexdigest()
    except OSError as err:
        return None, f"interpreted: compiled build {spec.origin} without its stamp ({err})"
    if built_from != digest:
        return None, (f"interpreted: the compiled build {spec.origin} was built from another"
                      f" {source.name} (bash scripts/setup.sh rebuilds it)")
    try:
        compiled = importlib.import_module(module)
    except ImportError as err:
        return None, f"interpreted: compiled build {spec.origin} does not load ({err})"
    return compiled, f"compiled (mypyc): {spec.origin}"


def load(module: str, source_file: str) -> tuple[ModuleType | None, str]:
    """The compiled copy of ``module`` (whose source is ``source_file``) if it may run, else
    None; and why (also kept in :data:`status`)."""
    source = Path(source_file)
    build, why = compiled_build(source, stamp_path(source), compiled_name(module))
    status[module] = why
    return build, why


def adopt(namespace: dict[str, Any], api: Sequence[str]) -> tuple[str, str]:
    """Put the compiled copy's definitions of ``api`` in place of the source's, in the
    module whose globals are ``namespace``, if its build may run (:func:`load`).

    Every compiled module calls it once, at its end: ``IMPLEMENTATION, WHY =
    compiled.adopt(globals(), API)``, after keeping its own definitions as ``interpreted``
    (the twin tests compare the two). Returns ``("compiled" | "interpreted", why)``. The
    compiled copy runs the same line when it is imported and is left as it is.
    """
    name = namespace["__name__"]
    leaf = name.rpartition(".")[2]
    if leaf.startswith("_") and leaf.endswith("_compiled"):  # the compiled copy itself
        return "compiled", "this is the compiled build"
    build, why = load(name, namespace["__file__"])
    if build is None:
        return "interpreted", why
    namespace.update({attr: getattr(build, attr) for attr in api})
    return "compiled", why


def stale_builds(modules: Sequence[str] = MODULES) -> list[str]:
    """The modules whose compiled build lies beside a source it was not built from (the source
    edited since, the build not rebuilt): one line each, naming the module and the rebuild
    command. Such a module runs interpreted, about 4x slower (:func:`compiled_build`); a
    module without any build is not stale (``scripts/setup.sh`` found no C compiler)."""
    found = []
    suffix = sysconfig.get_config_var("EXT_SUFFIX") or ".so"
    for module in modules:
        spec = importlib.util.find_spec(module)
        if spec is None or spec.origin is None:
            continue
        source = Path(spec.origin)
        build = source.with_name(compiled_name(module).rpartition(".")[2] + suffix)
        if not build.is_file():
            continue
        stamp = stamp_path(source)
        built_from = stamp.read_text().strip() if stamp.is_file() else "(no stamp)"
        if built_from != hashlib.sha256(source.read_bytes()).hexdigest():
            found.append(f"{module}: the compiled build {build.name} was built from another"
                         f" {source.name}: the interpreted source runs, about 4x slower;"
                         f" rebuild with `{REBUILD}`")
    return found


def toolchain() -> str:
    """Why this interpreter cannot build the compiled modules here, or "" if it can."""
    cc = (sysconfig.get_config_var("CC") or "cc").split()[0]
    if shutil.which(cc) is None:
        return f"no C compiler ({cc!r} not found)"
    header = Path(sysconfig.get_paths()["include"]) / "Python.h"
    if not header.is_file():
        return f"no Python headers ({header} missing)"
    for module, what in (("mypyc", "mypyc (it comes with mypy, a test dependency)"),
                         ("setuptools", "setuptools (mypyc builds with it)")):
        try:
            importlib.import_module(module)
        except ImportError:
            return f"{what} is not installed"
    return ""
