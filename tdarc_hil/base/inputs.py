"""The one strict reader every input file goes through, and its one message format.

Every file the programs read (robot config, scenario, paper figure, Zenoh config, recording) is
first checked by :func:`check_file`: it must be a regular file (not a FIFO, a device, a socket
or a directory), reachable (no symlink loop), readable and no larger than a stated cap. The
file is opened non-blocking, so that nothing, not even a FIFO swapped in after the check, can
make a program hang in ``open()``. Text must be UTF-8.

TOML documents are then read through :class:`Table`, a strict view of one table: every key is
read with its type and range, and :meth:`Table.done` rejects the keys nobody asked for, with
a "did you mean" when one is close. Every problem is a :class:`~tdarc_hil.base.errors.ConfigError`
of one line in one format::

    <file>: <key> = <value>: <problem, with the limit>[; <hint>]
    configs/ccub.toml: controller.kp = -1.0: must be > 0
    ccub.toml: legs[0].joints[1].name = "r_kne": not a joint of leg 'right' (...); did you
    mean r_knee?

and a problem with the file itself reads ``<file>: <problem>``.
"""

from __future__ import annotations

import difflib
import enum
import errno
import math
import os
import re
import stat
import tomllib
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any, TypeVar

from tdarc_hil.base.errors import ConfigError

E = TypeVar("E", bound=enum.Enum)
MISSING: Any = object()

#: The largest text input (config, scenario, figure, Zenoh config) read: real ones are a few kB.
MAX_TEXT_BYTES = 1 << 20

#: Names that become socket paths, Zenoh key chunks and MCAP topics (robot, leg, joint, phase):
#: a letter, then letters, digits, ``_`` or ``-``; at most 32 characters.
NAME_RE = re.compile(r"[A-Za-z][A-Za-z0-9_-]{0,31}")
#: A Linux network interface name (IFNAMSIZ - 1 = 15 bytes): no space, ``/`` or ``:``.
CHANNEL_RE = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]{0,14}")

_KINDS = (
    (stat.S_ISDIR, "a directory"),
    (stat.S_ISFIFO, "a FIFO"),
    (stat.S_ISCHR, "a character device"),
    (stat.S_ISBLK, "a block device"),
    (stat.S_ISSOCK, "a socket"),
)


def fmt_value(value: object) -> str:
    """A value as TOML would write it (close enough for messages), cut to 60 characters."""
    if isinstance(value, bool):
        text = "true" if value else "false"
    elif isinstance(value, str):
        text = '"' + value.encode("unicode_escape").decode("ascii").replace('"', '\\"') + '"'
    elif isinstance(value, dict):
        text = "{...}"
    elif isinstance(value, list | tuple):
        text = "[" + ", ".join(fmt_value(v) for v in value) + "]"
    else:
        text = repr(value)
    return text if len(text) <= 60 else text[:57] + "..."


def value_error(file: str, key: str, value: object, problem: str, hint: str = "") -> ConfigError:
    """The one message format: ``<file>: <key> = <value>: <problem>[; <hint>]``."""
    return ConfigError(f"{file}: {key} = {fmt_value(value)}: {problem}" + (f"; {hint}" if hint
                                                                           else ""))


def did_you_mean(word: str, known: Sequence[str], *, list_known: bool = True) -> str:
    """``"did you mean x?"`` for the closest of ``known``, else the list of ``known``."""
    close = difflib.get_close_matches(word, list(known), n=1, cutoff=0.6)
    if close:
        return f"did you mean {close[0]}?"
    return f"known: {', '.join(sorted(known))}" if known and list_known else ""


def _kind_of(mode: int) -> str | None:
    for test, text in _KINDS:
        if test(mode):
            return text
    return None


def check_file(path: str | Path, *, what: str, max_bytes: int = MAX_TEXT_BYTES) -> int:
    """Check that ``path`` is a readable regular file of at most ``max_bytes``; its size.

    Raises ConfigError ``<path>: <problem>`` naming what it was meant to be (``what``).
    """
    p = str(path)
    try:
        st = os.stat(p)
    except OSError as err:
        raise _os_error(p, what, err) from err
    kind = _kind_of(st.st_mode)
    if kind is not None or not stat.S_ISREG(st.st_mode):
        raise ConfigError(f"{p}: is {kind or 'not a regular file'}, not a {what} file")
    if st.st_size > max_bytes:
        raise ConfigError(f"{p}: {st.st_size} bytes, larger than the {max_bytes} bytes a {what}"
                          " file may have")
    if not os.access(p, os.R_OK):
        raise ConfigError(f"{p}: permission denied: cannot read the {what} file")
    return st.st_size


def _os_error(p: str, what: str, err: OSError) -> ConfigError:
    if err.errno == errno.ENOENT:
        return ConfigError(f"{p}: no such {what} file")
    if err.errno == errno.ELOOP:
        return ConfigError(f"{p}: a symlink loop, not a {what} file")
    if err.errno == errno.EACCES:
        return ConfigError(f"{p}: permission denied: cannot read the {what} file")
    if err.errno == errno.ENAMETOOLONG:
        return ConfigError(f"{p[:80]}...: path too long for a {what} file")
    return ConfigError(f"{p}: cannot read the {what} file: {err.strerror or err}")


def read_bytes(path: str | Path, *, what: str, max_bytes: int = MAX_TEXT_BYTES) -> bytes:
    """The content of a checked regular file (see :func:`check_file`), never blocking."""
    p = str(path)
    check_file(p, what=what, max_bytes=max_bytes)
    try:
        fd = os.open(p, os.O_RDONLY | os.O_NONBLOCK | os.O_CLOEXEC | os.O_NOCTTY)
    except OSError as err:
        raise _os_error(p, what, err) from err
    try:
        st = os.fstat(fd)  # the file opened may not be the file checked: check it again
        if not stat.S_ISREG(st.st_mode):
            raise ConfigError(f"{p}: is {_kind_of(st.st_mode) or 'not a regular file'}, not a"
                              f" {what} file")
        chunks = []
        total = 0
        while True:
            chunk = os.read(fd, 65536)
            if not chunk:
                break
            total += len(chunk)
            if total > max_bytes:
                raise ConfigError(f"{p}: larger than the {max_bytes} bytes a {what} file may"
                                  " have")
            chunks.append(chunk)
    except OSError as err:
        raise _os_error(p, what, err) from err
    finally:
        os.close(fd)
    return b"".join(chunks)


def read_text(path: str | Path, *, what: str, max_bytes: int = MAX_TEXT_BYTES) -> str:
    """A checked file's content as UTF-8 text; anything else is a one-line ConfigError."""
    data = read_bytes(path, what=what, max_bytes=max_bytes)
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as err:
        line = data[: err.start].count(b"\n") + 1
        raise ConfigError(f"{path}: not UTF-8 text (byte {err.start}, line {line}): not a"
                          f" {what} file") from err
    if "\x00" in text:
        raise ConfigError(f"{path}: holds a NUL character: not a {what} file")
    return text


def read_toml(path: str | Path, *, what: str = "config") -> dict[str, Any]:
    """Parse a checked UTF-8 TOML file; every problem is a ConfigError naming it."""
    text = read_text(path, what=what)
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as err:
        raise ConfigError(f"{path}: not valid TOML: {err}") from err
    except RecursionError as err:  # arrays nested thousands deep
        raise ConfigError(f"{path}: not valid TOML: nested too deep") from err


class Table:
    """A strict view of one TOML table: every key must be read, and read with its type.

    ``file`` and ``prefix`` name it in messages (``configs/ccub.toml``, ``legs[0]``). Call
    :meth:`done` after reading to reject the keys nobody asked for.
    """

    def __init__(self, data: object, file: str | Path, prefix: str = ""):
        self.file = str(file)
        self.prefix = prefix
        if not isinstance(data, dict):
            raise value_error(self.file, prefix or "top level", data, "must be a table")
        self._data: dict[str, Any] = data
        self._seen: set[str] = set()

    def where(self, key: str) -> str:
        return f"{self.prefix}.{key}" if self.prefix else key

    def error(self, key: str, problem: str, hint: str = "") -> ConfigError:
        """A ConfigError for ``key`` (with its value when the table holds one)."""
        if key in self._data:
            return value_error(self.file, self.where(key), self._data[key], problem, hint)
        return ConfigError(f"{self.file}: {self.where(key)}: {problem}"
                           + (f"; {hint}" if hint else ""))

    def get(self, key: str, default: object = MISSING) -> Any:
        """The raw value of ``key`` (marked as read); a missing required key is an error."""
        self._seen.add(key)
        if key in self._data:
            return self._data[key]
        if default is MISSING:
            raise ConfigError(f"{self.file}: {self.where(key)}: missing")
        return default

    def has(self, key: str) -> bool:
        return key in self._data

    def number(
        self,
        key: str,
        default: object = MISSING,
        *,
        gt: float | None = None,
        ge: float | None = None,
        le: float | None = None,
        lt: float | None = None,
        unit: str = "",
    ) -> float:
        """A finite float (ints accepted, bools not) within the given bounds."""
        value = self.get(key, default)
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise self.error(key, "must be a number")
        try:
            v = float(value)
        except OverflowError as err:
            raise self.error(key, "must be finite") from err
        if not math.isfinite(v):
            raise self.error(key, "must be finite")
        u = f" {unit}" if unit else ""
        for bound, text in ((gt, ">"), (ge, ">="), (le, "<="), (lt, "<")):
            if bound is None:
                continue
            ok = {">": v > bound, ">=": v >= bound, "<=": v <= bound, "<": v < bound}[text]
            if not ok:
                raise self.error(key, f"must be {text} {bound:g}{u}")
        return v

    def integer(
        self, key: str, default: object = MISSING, *, ge: int | None = None, le: int | None = None
    ) -> int:
        value = self.get(key, default)
        if isinstance(value, bool) or not isinstance(value, int):
            raise self.error(key, "must be an integer")
        if ge is not None and value < ge:
            raise self.error(key, f"must be >= {ge}")
        if le is not None and value > le:
            raise self.error(key, f"must be <= {le}")
        return value

    def string(self, key: str, default: object = MISSING, *, max_len: int = 200) -> str:
        value = self.get(key, default)
        if not isinstance(value, str) or not value.strip():
            raise self.error(key, "must be a non-empty string")
        if len(value) > max_len:
            raise self.error(key, f"{len(value)} characters, more than {max_len}")
        return value

    def name(self, key: str, default: object = MISSING) -> str:
        """A name from the safe set :data:`NAME_RE` (it becomes paths, keys and topics)."""
        value = self.get(key, default)
        if not isinstance(value, str) or NAME_RE.fullmatch(value) is None:
            raise self.error(key, "must be a name: a letter, then up to 31 letters, digits,"
                                  " _ or -")
        return value

    def boolean(self, key: str, default: object = MISSING) -> bool:
        value = self.get(key, default)
        if not isinstance(value, bool):
            raise self.error(key, "must be true or false")
        return value

    def choice(self, key: str, enum_type: type[E], default: object = MISSING) -> E:
        value = self.get(key, default)
        if isinstance(value, enum_type):
            return value
        known = [str(m.value) for m in enum_type]
        if isinstance(value, str) and value in known:
            return enum_type(value)
        hint = did_you_mean(value, known, list_known=False) if isinstance(value, str) else ""
        raise self.error(key, f"must be one of {', '.join(known)}", hint)

    def numbers(
        self, key: str, count: int, default: object = MISSING, *, ge: float,
        le: float | None = None, allow_inf: bool = False,
    ) -> tuple[float, ...]:
        """``count`` finite numbers in ``[ge, le]`` (with ``allow_inf``, +inf too: no bound)."""
        value = self.get(key, default)
        if (
            not isinstance(value, list | tuple)
            or len(value) != count
            or not all(isinstance(x, int | float) and not isinstance(x, bool) for x in value)
        ):
            raise self.error(key, f"must be a list of {count} numbers")
        try:
            out = tuple(float(x) for x in value)
        except OverflowError as err:
            raise self.error(key, "must be finite") from err
        top = math.inf if le is None else le
        if allow_inf:
            if not all(x == math.inf or (math.isfinite(x) and ge <= x <= top) for x in out):
                raise self.error(key, f"each must be >= {ge:g} (or inf)")
        elif not all(math.isfinite(x) and ge <= x <= top for x in out):
            limit = f"in [{ge:g}, {le:g}]" if le is not None else f">= {ge:g}"
            raise self.error(key, f"each must be finite and {limit}")
        return out

    def table(self, key: str, default: object = MISSING) -> Table:
        """A sub-table; with any ``default`` a missing one is an empty table."""
        value = self.get(key, {} if default is not MISSING else MISSING)
        return Table(value, self.file, self.where(key))

    def tables(self, key: str, *, min_count: int = 1, max_count: int = 64) -> Iterator[Table]:
        value = self.get(key, [] if min_count == 0 else MISSING)
        if not isinstance(value, list) or len(value) < min_count:
            raise self.error(key, "must be a non-empty array of tables ([[...]])")
        if len(value) > max_count:
            raise self.error(key, f"{len(value)} entries, more than {max_count}")
        for i, item in enumerate(value):
            yield Table(item, self.file, f"{self.where(key)}[{i}]")

    def done(self) -> None:
        """Reject the keys nobody read, with a "did you mean" where one is close."""
        extra = sorted(set(self._data) - self._seen)
        if extra:
            more = f" (and {len(extra) - 1} more)" if len(extra) > 1 else ""
            raise self.error(extra[0], f"unknown key{more}",
                             did_you_mean(extra[0], sorted(self._seen)))
