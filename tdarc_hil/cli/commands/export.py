"""``tdarc-hil export unit|layout|configs DEST``: the shipped files, out of an installed wheel.

- ``unit``: ``tdarc-hil.service`` with ``ExecStart`` pointing at this installation's
  ``tdarc-hil``, and the systemd-networkd files ``80-tdarc-can0.network``,
  ``80-tdarc-can1.network`` (1 Mbit/s; they belong in /etc/systemd/network/);
- ``layout``: the Foxglove layout ``tdarc.json`` (Foxglove: Layouts, Import from file);
- ``configs``: the robot config, the scenarios, the paper's figures and the above, as a tree.

Existing files are not overwritten unless ``--force`` is given; nothing is written when one
would be refused. A symbolic link in DEST where a file goes (dangling or not) is refused, with
or without ``--force``: never written through. Every file is written to a temporary name and
renamed (:mod:`tdarc_hil.base.outputs`); a failure half-way (a full disk) removes the files
this run created, so that a rerun starts from the same DEST.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import sys
from pathlib import Path

from tdarc_hil.base.errors import ConfigError, OutputError
from tdarc_hil.base.outputs import no_symlink, write_bytes

NAME = "export"
HELP = "write the shipped systemd unit, Foxglove layout or configs to a folder"
EPILOG = """\
examples:
  tdarc-hil export unit /etc/systemd/system      the unit (ExecStart = this tdarc-hil) and
                                                 the can0/can1 .network files
  tdarc-hil export layout ~/foxglove             configs/foxglove/tdarc.json
  tdarc-hil export configs /etc/tdarc-hil        ccub.toml, scenarios/, paper/, systemd/...
"""
WHAT = ("unit", "layout", "configs")
#: ExecStart's executable in the shipped unit, replaced by this installation's.
SHIPPED_EXECUTABLE = "/opt/tdarc-hil/.venv/bin/tdarc-hil"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("what", choices=WHAT,
                        help="unit (systemd service and networkd files), layout (Foxglove) or"
                             " configs (the whole shipped configs/ tree)")
    parser.add_argument("dest", type=Path, metavar="DEST",
                        help="folder to write into (created if missing)")
    parser.add_argument("--force", action="store_true",
                        help="overwrite files that exist (default: refuse, write nothing)")


def _executable() -> str:
    """This installation's ``tdarc-hil`` (beside the interpreter), else the shipped path."""
    candidate = Path(sys.executable).with_name("tdarc-hil")
    return str(candidate) if candidate.exists() else SHIPPED_EXECUTABLE


def _plan(what: str, dest: Path) -> list[tuple[Path, Path | str]]:
    """(target, source file or text) of everything to write."""
    from tdarc_hil.base.resources import configs_dir

    src = configs_dir()
    if what == "layout":
        return [(dest / "tdarc.json", src / "foxglove" / "tdarc.json")]
    if what == "configs":
        return [(dest / p.relative_to(src), p) for p in sorted(src.rglob("*")) if p.is_file()]
    unit = (src / "systemd" / "tdarc-hil.service").read_text()
    plan: list[tuple[Path, Path | str]] = [
        (dest / "tdarc-hil.service", unit.replace(SHIPPED_EXECUTABLE, _executable()))]
    plan += [(dest / p.name, p) for p in sorted((src / "systemd").glob("*.network"))]
    return plan


def run(args: argparse.Namespace) -> int:
    plan = _plan(args.what, args.dest)
    for target, _ in plan:  # a link where a file goes: refused whatever --force says
        no_symlink(target, what=f"export {args.what}:")
    if not args.force:
        exists = [str(target) for target, _ in plan if os.path.lexists(target)]
        if exists:
            raise ConfigError(f"export {args.what}: {len(exists)} file(s) exist, first"
                              f" {exists[0]}: nothing written (--force overwrites)")
    created: list[Path] = []  # files and folders this run made, removed if it fails
    try:
        for target, source in plan:
            _make_folders(target.parent, created)
            data = source.encode() if isinstance(source, str) else source.read_bytes()
            new = not os.path.lexists(target)
            write_bytes(target, data, what=f"export {args.what}:", overwrite=args.force)
            if new:
                created.append(target)
    except (OSError, OutputError) as err:
        for made in reversed(created):
            with contextlib.suppress(OSError):
                made.rmdir() if made.is_dir() and not made.is_symlink() else made.unlink()
        if isinstance(err, OutputError):
            raise OutputError(f"{err}; the {len(created)} file(s) and folder(s) it had"
                              " created were removed") from err
        raise ConfigError(f"export {args.what} {args.dest}: {err.strerror}"
                          f" ({err.filename})") from err
    for target, _ in plan:
        print(target)
    if args.what == "unit":
        print("next: move the .network files to /etc/systemd/network/, create the user tdarc,"
              " put the config at /etc/tdarc-hil/ccub.toml (docs/commissioning.md)",
              file=sys.stderr)
    return 0


def _make_folders(folder: Path, created: list[Path]) -> None:
    """``folder`` and its missing parents, each noted in ``created`` (outermost first)."""
    missing = []
    while not os.path.lexists(folder):
        missing.append(folder)
        folder = folder.parent
    for f in reversed(missing):
        f.mkdir()
        created.append(f)
