"""Compile the project's hot modules with mypyc, each beside its source.

The modules are :data:`tdarc_hil.base.compiled.MODULES`: the control kernel
(``tdarc_hil/control/kernel.py``), the trajectory's per-sample arithmetic
(``tdarc_hil/model/trajectory.py``) and the emulator's board state machine
(``sim_joints/boardcore.py``), among others. Each one's build is mypyc's compilation of a
byte-for-byte copy of the source, ``_<name>_compiled`` beside it, with the SHA-256 of that
source written beside it (``_<name>_compiled.sha256``). A source uses its compiled copy only
when that stamp is its own hash (:func:`tdarc_hil.base.compiled.load`), so an edit of the
source falls back to the interpreted module until the next build. Each module is built on its
own, in a temporary copy of the packages, with ``-ffp-contract=off`` (no fused multiply-add:
the compiled module does the interpreted one's double operations, bit for bit); a module
already built from its source is skipped.

Without a C compiler or the Python headers nothing is built and the interpreted modules run
(exit status 0, with a warning); a build that fails where both exist is an error (status 1).
``scripts/setup.sh`` runs this.

Usage: ``.venv/bin/python scripts/build_compiled.py [--force] [--clean]``.
"""

from __future__ import annotations

import argparse
import hashlib
import importlib
import importlib.util
import os
import shutil
import subprocess
import sys
import sysconfig
import tempfile
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
#: The packages a module may import (mypyc type-checks them, compiles only the module).
PACKAGES = ("tdarc_hil", "drivers", "sim_joints")


def _registry() -> Any:
    """:mod:`tdarc_hil.base.compiled` (its :data:`MODULES` and naming rules), loaded from its
    file without importing the package."""
    path = ROOT / "tdarc_hil" / "base" / "compiled.py"
    spec = importlib.util.spec_from_file_location("_tdarc_compiled_registry", path)
    assert spec is not None and spec.loader is not None
    registry = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(registry)
    return registry


_REGISTRY = _registry()


class Target:
    """One module to compile: ``tdarc_hil.control.kernel`` and where its files are (a plain
    class: ``hatch_build.py`` runs this file without registering it as a module)."""

    def __init__(self, module: str) -> None:
        self.module = module

    @property
    def source(self) -> Path:
        return ROOT.joinpath(*self.module.split(".")).with_suffix(".py")

    @property
    def name(self) -> str:
        """The compiled module's own name, ``_kernel_compiled``."""
        return str(_REGISTRY.compiled_name(self.module)).rpartition(".")[2]

    @property
    def stamp(self) -> Path:
        return Path(_REGISTRY.stamp_path(self.source))

    def built(self) -> list[Path]:
        """The compiled module's files beside the source (any Python version's)."""
        folder = self.source.parent
        return sorted(folder.glob(f"{self.name}*.so")) + sorted(folder.glob(f"{self.name}*.pyd"))

    def up_to_date(self) -> bool:
        """Whether this interpreter's compiled module is beside the source, stamped with its
        hash (what :func:`tdarc_hil.base.compiled.load` checks before it uses the build)."""
        digest = hashlib.sha256(self.source.read_bytes()).hexdigest()
        stamp = self.stamp.read_text().strip() if self.stamp.is_file() else ""
        suffix = sysconfig.get_config_var("EXT_SUFFIX") or ".so"
        return stamp == digest and (self.source.parent / f"{self.name}{suffix}").is_file()

    def clean(self) -> None:
        for path in [*self.built(), self.stamp]:
            path.unlink(missing_ok=True)


TARGETS = tuple(Target(m) for m in _REGISTRY.MODULES)


def _say(message: str) -> None:
    sys.stdout.write(f"[build_compiled] {message}\n")
    sys.stdout.flush()


def built() -> list[Path]:
    """Every compiled module's files (and stamps) beside the sources: what a wheel ships."""
    return [path for t in TARGETS for path in (*t.built(), t.stamp) if path.is_file()]


def up_to_date() -> bool:
    """Whether every module's compiled build is beside its source, built from it."""
    return all(t.up_to_date() for t in TARGETS)


def _build(target: Target) -> int:
    digest = hashlib.sha256(target.source.read_bytes()).hexdigest()
    suffix = sysconfig.get_config_var("EXT_SUFFIX") or ".so"
    package = target.source.parent.relative_to(ROOT)
    with tempfile.TemporaryDirectory(prefix="tdarc-compiled-") as tmp:
        work = Path(tmp)
        for name in PACKAGES:
            shutil.copytree(ROOT / name, work / name,
                            ignore=shutil.ignore_patterns("__pycache__", "*.so", "*.pyd"))
        copy = work / package / f"{target.name}.py"
        shutil.copyfile(target.source, copy)
        # the module's own checks were made by the project's mypy run: here only the types
        (work / "mypy.ini").write_text("[mypy]\nignore_missing_imports = True\n")
        env = dict(os.environ)
        env["CFLAGS"] = f"{env.get('CFLAGS', '')} -ffp-contract=off".strip()
        proc = subprocess.run(
            [sys.executable, "-m", "mypyc", str(copy.relative_to(work))],
            cwd=work, env=env, capture_output=True, text=True, check=False)
        if proc.returncode != 0:
            _say(f"mypyc failed on {target.source.name} (exit {proc.returncode}):")
            sys.stderr.write((proc.stdout + proc.stderr)[-4000:] + "\n")
            return 1
        out = sorted((work / package).glob(f"{target.name}*{suffix}"))
        if not out:
            _say(f"mypyc left no {target.name}*{suffix} in {copy.parent}")
            return 1
        # mypyc's shared runtime library, if it wrote one, goes where the module imports it
        extra = [p for p in work.glob(f"*{suffix}") if p.is_file()]
        if extra:
            _say(f"unexpected top-level libraries from mypyc: {[p.name for p in extra]}")
            return 1
        target.clean()
        for path in out:
            shutil.copy2(path, target.source.parent / path.name)
        target.stamp.write_text(digest + "\n")
    _say(f"built {', '.join(p.name for p in out)} from {target.source.name} ({digest[:12]})")
    return 0


def main() -> int:
    ap = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    ap.add_argument("--force", action="store_true", help="rebuild even if up to date")
    ap.add_argument("--clean", action="store_true",
                    help="remove the compiled modules (the interpreted ones run) and stop")
    args = ap.parse_args()
    if args.clean:
        for target in TARGETS:
            target.clean()
        _say("removed the compiled modules: the interpreted ones run")
        return 0
    todo = [t for t in TARGETS if args.force or not t.up_to_date()]
    for target in TARGETS:
        if target not in todo:
            _say(f"compiled {target.module} up to date with {target.source.name}")
    if not todo:
        return 0
    missing = _REGISTRY.toolchain()
    if missing:
        for target in todo:
            target.clean()  # a build of another source must not stay beside this one
        _say(f"WARNING: {missing}: {', '.join(t.module for t in todo)} run interpreted"
             " (the control kernel about 4x slower)")
        return 0
    for target in todo:
        status = _build(target)
        if status:
            return status
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
