"""The one way every output file is written: checked at start-up, never through a symlink,
complete or not at all.

Every file the programs write (reports, plots, summaries, exported files, sidecars) goes
through :func:`atomic_output` (or :func:`write_bytes` / :func:`write_text` over it):

- the data goes to a temporary name beside the target (``.<name>.<random>.tmp``), created with
  ``O_CREAT | O_EXCL | O_NOFOLLOW``: never an existing file, never through a symbolic link;
- the target itself must not be a symbolic link (one left there, dangling or not, is refused,
  not followed) nor a directory;
- the temporary file is flushed and renamed over the target only once everything is written:
  a reader sees the old file or the new one, never half of one;
- any failure (a full disk: ENOSPC, EDQUOT, EFBIG over a file-size limit; an I/O error)
  removes the temporary file and raises one :class:`~tdarc_hil.base.errors.OutputError` of
  one line naming the output, the path and the cause.

:func:`check_output` is the start-up check of an output path (``--summary``, ``--out``,
``--record``): its folder exists (or can be made), and a file can be created in it, so that
a run is refused before it starts rather than failing at its end.
"""

from __future__ import annotations

import contextlib
import errno
import os
import secrets
import stat
from collections.abc import Iterator
from pathlib import Path
from typing import IO

from tdarc_hil.base.errors import OutputError

__all__ = ["atomic_output", "check_output", "check_output_dir", "no_symlink", "write_bytes",
           "write_text"]

#: errno values that mean "no room": the hint says so.
_FULL = {errno.ENOSPC, errno.EDQUOT, errno.EFBIG}


def _cause(err: OSError) -> str:
    text = err.strerror or type(err).__name__
    if err.errno in _FULL:
        text += " (the disk or the file-size limit is full: nothing was left behind)"
    return text


def no_symlink(path: Path, *, what: str) -> None:
    """Refuse ``path`` when it is a symbolic link (dangling or not) or a directory."""
    try:
        st = path.lstat()
    except FileNotFoundError:
        return
    except OSError as err:
        raise OutputError(f"{what} {path}: cannot check it: {_cause(err)}") from err
    if stat.S_ISLNK(st.st_mode):
        raise OutputError(f"{what} {path} is a symbolic link: not written through it"
                          " (remove the link or choose another path)")
    if stat.S_ISDIR(st.st_mode):
        raise OutputError(f"{what} {path} is a directory: a file is written there")


def _create_temp(path: Path) -> tuple[int, Path]:
    flags = os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW | os.O_CLOEXEC
    for _ in range(8):
        tmp = path.with_name(f".{path.name}.{secrets.token_hex(4)}.tmp")
        try:
            return os.open(tmp, flags, 0o666), tmp
        except FileExistsError:
            continue
    raise FileExistsError(errno.EEXIST, "no free temporary name", str(path))


@contextlib.contextmanager
def atomic_output(path: str | Path, *, what: str = "output",
                  overwrite: bool = True) -> Iterator[IO[bytes]]:
    """A binary file object whose content replaces ``path`` when the block ends without error.

    ``overwrite=False`` refuses a ``path`` that exists. On any error the temporary file is
    removed and the target left as it was; an :class:`OSError` becomes one OutputError.
    """
    path = Path(path)
    no_symlink(path, what=what)
    if not overwrite and os.path.lexists(path):
        raise OutputError(f"{what} {path} exists: not overwritten")
    try:
        fd, tmp = _create_temp(path)
    except OSError as err:
        raise OutputError(f"{what} {path}: cannot create it: {_cause(err)}") from err
    done = False
    try:
        with os.fdopen(fd, "wb") as f:
            try:
                yield f
                f.flush()
            except OutputError:
                raise
            except OSError as err:
                raise OutputError(f"{what} {path}: cannot write it: {_cause(err)}") from err
        no_symlink(path, what=what)  # one made meanwhile is not replaced either
        if not overwrite and os.path.lexists(path):
            raise OutputError(f"{what} {path} exists: not overwritten")
        try:
            os.replace(tmp, path)
        except OSError as err:
            raise OutputError(f"{what} {path}: cannot put it in place: {_cause(err)}") from err
        done = True
    except OSError as err:
        if isinstance(err, OutputError):
            raise
        # close() flushes what was buffered: a full disk may show only there
        raise OutputError(f"{what} {path}: cannot write it: {_cause(err)}") from err
    finally:
        if not done:
            with contextlib.suppress(OSError):
                os.unlink(tmp)


def write_bytes(path: str | Path, data: bytes, *, what: str = "output",
                overwrite: bool = True) -> Path:
    """Write ``data`` to ``path`` through :func:`atomic_output`; the path."""
    with atomic_output(path, what=what, overwrite=overwrite) as f:
        f.write(data)
    return Path(path)


def write_text(path: str | Path, text: str, *, what: str = "output",
               overwrite: bool = True) -> Path:
    """Write UTF-8 ``text`` to ``path`` through :func:`atomic_output`; the path."""
    return write_bytes(path, text.encode(), what=what, overwrite=overwrite)


def check_output_dir(folder: str | Path, *, what: str) -> Path:
    """Make ``folder`` (and its parents) if missing and prove a file can be created in it."""
    folder = Path(folder)
    if folder.is_symlink() and not folder.is_dir():
        raise OutputError(f"{what} {folder} is a dangling symbolic link: not followed"
                          " (remove the link or choose another folder)")
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise OutputError(f"{what} {folder}: cannot create the folder: {_cause(err)}") from err
    try:
        fd, probe = _create_temp(folder / "probe")
    except OSError as err:
        raise OutputError(f"{what} {folder}: cannot write in the folder: {_cause(err)}"
                          ) from err
    os.close(fd)
    with contextlib.suppress(OSError):
        os.unlink(probe)
    return folder


def check_output(path: str | Path, *, what: str) -> Path:
    """The start-up check of an output file: not a symlink or directory, its folder there
    (it is not created: a typo in it should not become a tree) and writable."""
    path = Path(path)
    no_symlink(path, what=what)
    parent = path.parent
    if not parent.is_dir():
        raise OutputError(f"{what} {path}: the folder {parent} does not exist"
                          if not os.path.lexists(parent) else
                          f"{what} {path}: {parent} is not a folder")
    try:
        fd, probe = _create_temp(path)
    except OSError as err:
        raise OutputError(f"{what} {path}: cannot write in {parent}: {_cause(err)}") from err
    os.close(fd)
    with contextlib.suppress(OSError):
        os.unlink(probe)
    return path
