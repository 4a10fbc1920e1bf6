"""Locate the project's shipped configuration files.

From a checkout (or an editable install) the configs are the top-level ``configs/`` folder;
from an installed wheel they are packaged as ``tdarc_hil/_configs``.
"""

from __future__ import annotations

import os
from pathlib import Path

from tdarc_hil.base.errors import ConfigError

_PACKAGE_DIR = Path(__file__).resolve().parents[1]


def configs_dir() -> Path:
    """Return the folder holding the default configs (``ccub.toml``, ``scenarios/``...)."""
    for candidate in (_PACKAGE_DIR / "_configs", _PACKAGE_DIR.parent / "configs"):
        if (candidate / "ccub.toml").is_file():
            return candidate
    raise ConfigError(
        f"default configs not found next to {_PACKAGE_DIR} (looked for _configs/ and ../configs/);"
        " is the package installed completely?"
    )


def config_path(relative: str) -> Path:
    """Return the path of a shipped config file, e.g. ``config_path("ccub.toml")``."""
    path = configs_dir() / relative
    if not path.is_file():
        raise ConfigError(f"shipped config {relative!r} not found in {configs_dir()}")
    return path


def resolve_named(name_or_path: str, folder: str, suffix: str = ".toml") -> Path:
    """Resolve a name (``s1-slow``) in a shipped folder, or an existing path as given."""
    as_path = Path(name_or_path)
    if os.path.lexists(as_path) or os.sep in name_or_path:
        return as_path  # a path, whatever it is: the strict reader names what is wrong with it
    shipped = configs_dir() / folder / f"{name_or_path.removesuffix(suffix)}{suffix}"
    if shipped.is_file():
        return shipped
    known = sorted(p.stem for p in (configs_dir() / folder).glob(f"*{suffix}"))
    raise ConfigError(
        f"{folder[:-1] if folder.endswith('s') else folder} {name_or_path!r} is neither a file"
        f" nor a shipped name; shipped: {', '.join(known) or 'none'}"
    )
