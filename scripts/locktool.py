"""The development and test lock, ``requirements/dev.lock``: read it, name its versions, compare.

The lock is written by ``scripts/lock.sh`` (uv's ``pip compile``: every package that
``scripts/setup.sh`` installs for the tests and CI, pinned, with the hashes of every file).
This script is what the other places read it with:

- ``python scripts/locktool.py tested-with`` prints the README's "Tested with" line from the
  lock (``scripts/lock.sh`` writes it into README.md between its markers, so that the line and
  the lock are one source);
- ``python scripts/locktool.py diff`` compares what is installed in the running interpreter with
  the lock (``scripts/test.sh --latest`` prints it: what a fresh resolution would change).

It needs nothing beyond the standard library (it runs before anything is installed).
"""

from __future__ import annotations

import argparse
import importlib.metadata
import re
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
LOCK = ROOT / "requirements" / "dev.lock"
README = ROOT / "README.md"

#: The packages the README's line names, in its order: the runtime dependencies, then the
#: extras' main packages, then the tools.
TESTED_WITH = ("python-can", "numpy", "eclipse-zenoh", "mcap", "orjson", "mujoco", "matplotlib",
               "cantools", "canopen", "websockets", "dask", "scipy", "rosbags", "pytest",
               "hypothesis", "ruff", "mypy")

#: README.md's markers around the line.
BEGIN = "<!-- tested-with -->"
END = "<!-- /tested-with -->"

_PIN = re.compile(r"^([A-Za-z0-9][A-Za-z0-9._-]*)==([^\s;\\]+)\s*(?:;\s*([^\\]+?))?\s*\\?$")


def canonical(name: str) -> str:
    """A distribution's normalised name (PEP 503): ``Python_CAN`` -> ``python-can``."""
    return re.sub(r"[-_.]+", "-", name).lower()


def pins(text: str) -> dict[str, list[tuple[str, str]]]:
    """The lock's pins: name -> [(version, environment marker or "")]. A package pinned twice
    (one version per Python, say) has two entries."""
    found: dict[str, list[tuple[str, str]]] = {}
    for line in text.splitlines():
        match = _PIN.match(line.strip())
        if match:
            name, version, marker = match.groups()
            found.setdefault(canonical(name), []).append((version, (marker or "").strip()))
    return found


def read_lock(path: Path = LOCK) -> dict[str, list[tuple[str, str]]]:
    if not path.is_file():
        raise SystemExit(f"locktool: {path} is missing (scripts/lock.sh makes it)")
    found = pins(path.read_text(encoding="utf-8"))
    if not found:
        raise SystemExit(f"locktool: {path} holds no pinned package (name==version)")
    return found


def tested_with(locked: dict[str, list[tuple[str, str]]]) -> str:
    """The README's line: ``Tested with python-can 4.6.1, numpy 2.4.6, ...``."""
    parts = []
    for name in TESTED_WITH:
        if name not in locked:
            raise SystemExit(f"locktool: {name} is not in {LOCK.name}; the README names it")
        versions = sorted({version for version, _ in locked[name]})
        parts.append(f"{name} {' / '.join(versions)}")
    return ("Tested with (requirements/dev.lock, installed by scripts/setup.sh): "
            + ", ".join(parts) + ".")


def write_readme(line: str, path: Path = README) -> bool:
    """Put ``line`` between README.md's markers; True if the file changed."""
    text = path.read_text(encoding="utf-8")
    if BEGIN not in text or END not in text:
        raise SystemExit(f"locktool: {path} has no {BEGIN} ... {END} markers")
    head, rest = text.split(BEGIN, 1)
    _, tail = rest.split(END, 1)
    new = f"{head}{BEGIN}\n{line}\n{END}{tail}"
    if new != text:
        path.write_text(new, encoding="utf-8")
        return True
    return False


def readme_line(path: Path = README) -> str:
    """The line between README.md's markers as it is now."""
    text = path.read_text(encoding="utf-8")
    return text.split(BEGIN, 1)[1].split(END, 1)[0].strip()


def diff(locked: dict[str, list[tuple[str, str]]]) -> list[str]:
    """One line per installed package whose version is not the lock's, and per locked package
    missing here (markers aside: a package locked for another platform is not listed)."""
    installed = {canonical(d.metadata["Name"]): d.version
                 for d in importlib.metadata.distributions()}
    lines = []
    for name, entries in sorted(locked.items()):
        versions = {version for version, _ in entries}
        have = installed.get(name)
        if have is None:
            if any(not marker for _, marker in entries):
                lines.append(f"  {name}: locked {'/'.join(sorted(versions))}, not installed")
        elif have not in versions:
            lines.append(f"  {name}: locked {'/'.join(sorted(versions))}, installed {have}")
    for name in sorted(set(installed) - set(locked) - {"pip", "tdarc-hil"}):
        lines.append(f"  {name}: not in the lock, installed {installed[name]}")
    return lines


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n", 1)[0])
    parser.add_argument("what", choices=("tested-with", "write-readme", "diff"))
    args = parser.parse_args(argv)
    locked = read_lock()
    if args.what == "tested-with":
        sys.stdout.write(tested_with(locked) + "\n")
    elif args.what == "write-readme":
        changed = write_readme(tested_with(locked))
        sys.stdout.write(f"README.md: tested-with line {'updated' if changed else 'unchanged'}\n")
    else:
        lines = diff(locked)
        sys.stdout.write("\n".join(lines) + "\n" if lines else "  the same versions as the lock\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
