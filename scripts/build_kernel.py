"""Compile the control kernel (tdarc_hil/control/kernel.py) with mypyc, beside its source.

The compiled module is ``tdarc_hil.control._kernel_compiled``: mypyc's build of a byte-for-byte
copy of ``kernel.py``, with the SHA-256 of that source written beside it
(``_kernel_compiled.sha256``). ``kernel.py`` uses the compiled class only when that stamp is
its own hash, so an edit of the source falls back to the interpreted kernel until the next
build (see the module docstring of ``tdarc_hil/control/kernel.py``). The build runs in a
temporary copy of the packages, with ``-ffp-contract=off`` (no fused multiply-add: the compiled
kernel does the interpreted one's double operations, bit for bit).

Without a C compiler or the Python headers nothing is built and the interpreted kernel runs
(exit status 0, with a warning); a build that fails where both exist is an error (status 1).
``scripts/setup.sh`` runs this; it skips the build when the stamp is already the source's.

Usage: ``.venv/bin/python scripts/build_kernel.py [--force] [--clean]``.
"""

from __future__ import annotations

import argparse
import hashlib
import importlib
import os
import shutil
import subprocess
import sys
import sysconfig
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
PACKAGE = ROOT / "tdarc_hil" / "control"
SOURCE = PACKAGE / "kernel.py"
NAME = "_kernel_compiled"
STAMP = PACKAGE / f"{NAME}.sha256"
#: The packages the kernel imports (mypyc type-checks them, compiles only the kernel).
PACKAGES = ("tdarc_hil", "drivers")


def _say(message: str) -> None:
    sys.stdout.write(f"[build_kernel] {message}\n")
    sys.stdout.flush()


def built() -> list[Path]:
    """The compiled module's files beside the source (any Python version's)."""
    return sorted(PACKAGE.glob(f"{NAME}*.so")) + sorted(PACKAGE.glob(f"{NAME}*.pyd"))


def up_to_date() -> bool:
    """Whether this interpreter's compiled module is beside the source, stamped with its hash
    (what ``kernel.py`` checks before it uses the build)."""
    digest = hashlib.sha256(SOURCE.read_bytes()).hexdigest()
    stamp = STAMP.read_text().strip() if STAMP.is_file() else ""
    suffix = sysconfig.get_config_var("EXT_SUFFIX") or ".so"
    return stamp == digest and (PACKAGE / f"{NAME}{suffix}").is_file()


def _clean() -> None:
    for path in [*built(), STAMP]:
        path.unlink(missing_ok=True)


def _toolchain() -> str:
    """Why this interpreter cannot build extensions here, or "" if it can."""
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


def _build() -> int:
    digest = hashlib.sha256(SOURCE.read_bytes()).hexdigest()
    suffix = sysconfig.get_config_var("EXT_SUFFIX") or ".so"
    with tempfile.TemporaryDirectory(prefix="tdarc-kernel-") as tmp:
        work = Path(tmp)
        for name in PACKAGES:
            shutil.copytree(ROOT / name, work / name,
                            ignore=shutil.ignore_patterns("__pycache__", "*.so", "*.pyd"))
        target = work / "tdarc_hil" / "control" / f"{NAME}.py"
        shutil.copyfile(SOURCE, target)
        # the kernel's own checks were made by the project's mypy run: here only the types
        (work / "mypy.ini").write_text("[mypy]\nignore_missing_imports = True\n")
        env = dict(os.environ)
        env["CFLAGS"] = f"{env.get('CFLAGS', '')} -ffp-contract=off".strip()
        proc = subprocess.run(
            [sys.executable, "-m", "mypyc", str(target.relative_to(work))],
            cwd=work, env=env, capture_output=True, text=True, check=False)
        if proc.returncode != 0:
            _say(f"mypyc failed (exit {proc.returncode}):")
            sys.stderr.write((proc.stdout + proc.stderr)[-4000:] + "\n")
            return 1
        out = sorted((work / "tdarc_hil" / "control").glob(f"{NAME}*{suffix}"))
        if not out:
            _say(f"mypyc left no {NAME}*{suffix} in {target.parent}")
            return 1
        # mypyc's shared runtime library, if it wrote one, goes where the module imports it
        extra = [p for p in work.glob(f"*{suffix}") if p.is_file()]
        if extra:
            _say(f"unexpected top-level libraries from mypyc: {[p.name for p in extra]}")
            return 1
        _clean()
        for path in out:
            shutil.copy2(path, PACKAGE / path.name)
        STAMP.write_text(digest + "\n")
    _say(f"built {', '.join(p.name for p in out)} from kernel.py ({digest[:12]})")
    return 0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--force", action="store_true", help="rebuild even if up to date")
    ap.add_argument("--clean", action="store_true",
                    help="remove the compiled kernel (the interpreted one runs) and stop")
    args = ap.parse_args()
    if args.clean:
        _clean()
        _say("removed the compiled kernel: the interpreted one runs")
        return 0
    if not args.force and up_to_date():
        _say("compiled kernel up to date with kernel.py")
        return 0
    missing = _toolchain()
    if missing:
        _clean()  # a build of another source must not stay beside this one
        _say(f"WARNING: {missing}: the control kernel runs interpreted (about 4x slower)")
        return 0
    return _build()


if __name__ == "__main__":
    raise SystemExit(main())
