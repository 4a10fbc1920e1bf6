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
    configs/ccub.toml: controller.kp = -1.0: out of range (0, 1e+06] 1/s^2
    s1.toml: faults[0].kind = "drop_stat": must be one of drop_state, ...; did you mean
    drop_state?
    s1.toml: trajectory.home_rad[1] = -4.0: out of range [-3.14159, 3.14159] rad
    s1.toml: phases: missing; the file needs at least one [[phases]] entry

A range with both ends reads ``out of range [lo, hi]`` (a round bracket for an open end), one
with a single end ``must be > lo``; a problem with the file itself reads ``<file>: <problem>``.
"""

from __future__ import annotations

import difflib
import enum
import errno
import json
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


def range_text(
    gt: float | None = None,
    ge: float | None = None,
    le: float | None = None,
    lt: float | None = None,
    unit: str = "",
) -> str:
    """The limit in words: ``out of range (0, 1] s`` or, with one end, ``must be >= 0 s``."""
    u = f" {unit}" if unit else ""
    lo, lo_open = (gt, True) if gt is not None else (ge, False)
    hi, hi_open = (lt, True) if lt is not None else (le, False)
    if lo is not None and hi is not None:
        return (f"out of range {'(' if lo_open else '['}{lo:g}, {hi:g}{')' if hi_open else ']'}"
                f"{u}")
    if lo is not None:
        return f"must be {'>' if lo_open else '>='} {lo:g}{u}"
    if hi is not None:
        return f"must be {'<' if hi_open else '<='} {hi:g}{u}"
    return ""


def in_range(
    x: float,
    gt: float | None = None,
    ge: float | None = None,
    le: float | None = None,
    lt: float | None = None,
) -> bool:
    """Whether ``x`` lies within the given ends (None: no end on that side)."""
    return ((gt is None or x > gt) and (ge is None or x >= ge)
            and (le is None or x <= le) and (lt is None or x < lt))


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


#: The deepest nesting a JSON record of a file may have (the project's are 4 deep).
MAX_JSON_DEPTH = 32


def read_json(data: str | bytes, *, where: str, max_bytes: int = MAX_TEXT_BYTES) -> Any:
    """Parse one JSON document from a file's record (an MCAP metadata record, a message):
    every problem is one ConfigError naming ``where``: not UTF-8, not JSON, larger than
    ``max_bytes``, nested deeper than :data:`MAX_JSON_DEPTH`."""
    if len(data) > max_bytes:
        raise ConfigError(f"{where}: {len(data)} bytes, more than {max_bytes}")
    if isinstance(data, bytes):
        try:
            data = data.decode()
        except UnicodeDecodeError as err:
            raise ConfigError(f"{where}: not UTF-8 (byte {err.start}): not JSON") from err
    try:
        value = json.loads(data)
    except json.JSONDecodeError as err:
        raise ConfigError(f"{where}: not JSON: {err.msg} at character {err.pos}") from err
    except RecursionError as err:
        raise ConfigError(f"{where}: not JSON: nested too deep") from err
    depth, stack = 0, [(value, 1)]
    while stack:
        item, level = stack.pop()
        depth = max(depth, level)
        if depth > MAX_JSON_DEPTH:
            raise ConfigError(f"{where}: nested more than {MAX_JSON_DEPTH} deep")
        if isinstance(item, dict):
            stack.extend((v, level + 1) for v in item.values())
        elif isinstance(item, list):
            stack.extend((v, level + 1) for v in item)
    return value


def _number_problem(
    value: object,
    gt: float | None,
    ge: float | None,
    le: float | None,
    lt: float | None,
    unit: str,
) -> str:
    """What is wrong with ``value`` as a number within the ends ("" if nothing)."""
    if isinstance(value, bool) or not isinstance(value, int | float):
        return "must be a number"
    try:
        x = float(value)
    except OverflowError:  # an integer beyond any float
        x = math.inf
    two_ends = (gt is not None or ge is not None) and (le is not None or lt is not None)
    if math.isnan(x) or (math.isinf(x) and not two_ends):
        return "must be finite"
    if not in_range(x, gt, ge, le, lt):
        return range_text(gt, ge, le, lt, unit)
    return ""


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

    def get(self, key: str, default: object = MISSING, *, hint: str = "") -> Any:
        """The raw value of ``key`` (marked as read); a missing required key is an error.

        ``hint`` says, when the key is missing, what it should hold.
        """
        self._seen.add(key)
        if key in self._data:
            return self._data[key]
        if default is MISSING:
            raise self._missing(key, hint)
        return default

    def _missing(self, key: str, hint: str) -> ConfigError:
        """A missing key; a misspelling of it, if the table holds one, is named instead."""
        typo = difflib.get_close_matches(key, [k for k in self._data if k not in self._seen],
                                         n=1, cutoff=0.85)
        if typo:
            return self.error(typo[0], "unknown key", f"did you mean {key}?")
        return self.error(key, "missing", hint)

    def need(self, key: str, hint: str) -> None:
        """Fail unless ``key`` is present, saying what it should hold (``hint``)."""
        if key not in self._data:
            raise self._missing(key, hint)

    def keys(self) -> list[str]:
        return list(self._data)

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
        hint: str = "",
    ) -> float:
        """A finite float (ints accepted, bools not) within the given ends."""
        value = self.get(key, default, hint=hint)
        problem = _number_problem(value, gt, ge, le, lt, unit)
        if problem:
            raise self.error(key, problem)
        return float(value)

    def integer(
        self, key: str, default: object = MISSING, *, ge: int | None = None,
        le: int | None = None, hint: str = "",
    ) -> int:
        value = self.get(key, default, hint=hint)
        if isinstance(value, bool) or not isinstance(value, int):
            raise self.error(key, "must be an integer")
        if not in_range(value, ge=ge, le=le):
            raise self.error(key, range_text(ge=ge, le=le))
        return value

    def string(self, key: str, default: object = MISSING, *, max_len: int = 200,
               hint: str = "") -> str:
        value = self.get(key, default, hint=hint)
        if not isinstance(value, str):
            raise self.error(key, "must be a string")
        if not value.strip():
            raise self.error(key, "must not be empty")
        if len(value) > max_len:
            raise self.error(key, f"{len(value)} characters, more than {max_len}")
        return value

    def one_of(self, key: str, choices: Sequence[str], default: object = MISSING, *,
               hint: str = "") -> str:
        """A string among ``choices`` (with a "did you mean" for a near miss)."""
        value = self.get(key, default, hint=hint)
        if isinstance(value, str) and value in choices:
            return value
        near = did_you_mean(value, choices, list_known=False) if isinstance(value, str) else ""
        raise self.error(key, f"must be one of {', '.join(choices)}", near)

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
        return enum_type(self.one_of(key, [str(m.value) for m in enum_type], default))

    def numbers(
        self, key: str, count: int | tuple[int, ...], default: object = MISSING, *,
        gt: float | None = None, ge: float | None = None, le: float | None = None,
        lt: float | None = None, unit: str = "", allow_inf: bool = False, what: str = "",
        hint: str = "",
    ) -> tuple[float, ...]:
        """A list of ``count`` numbers (or of one of the counts given), each within the ends.

        With ``allow_inf`` an element may also be +inf (no bound). A bad element is named
        with its index: ``trajectory.home_rad[1] = -4.0: out of range [-3.14159, 3.14159] rad``.
        ``what`` describes the list in the message for a wrong length.
        """
        value = self.get(key, default, hint=hint)
        counts = (count,) if isinstance(count, int) else count
        if not isinstance(value, list | tuple) or len(value) not in counts:
            raise self.error(key, f"must be a list of {what or f'{count} numbers'}")
        for i, x in enumerate(value):
            if allow_inf and not isinstance(x, bool) and x == math.inf:
                continue
            problem = _number_problem(x, gt, ge, le, lt, unit)
            if problem:
                if allow_inf and problem != "must be a number":
                    problem += " (or inf)"
                raise value_error(self.file, f"{self.where(key)}[{i}]", x, problem)
        return tuple(float(x) for x in value)

    def table(self, key: str, default: object = MISSING, *, hint: str = "") -> Table:
        """A sub-table; with any ``default`` a missing one is an empty table."""
        value = self.get(key, {} if default is not MISSING else MISSING, hint=hint)
        if not isinstance(value, dict):
            raise self.error(key, f"must be a table [{self.where(key)}]")
        return Table(value, self.file, self.where(key))

    def tables(self, key: str, *, min_count: int = 1, max_count: int = 64,
               hint: str = "") -> Iterator[Table]:
        value = self.get(key, [] if min_count == 0 else MISSING, hint=hint)
        if not isinstance(value, list) or not all(isinstance(v, dict) for v in value):
            raise self.error(key, f"must be an array of tables [[{key}]]")
        if len(value) < min_count:
            raise self.error(key, f"needs at least {'one' if min_count == 1 else min_count}"
                                  f" [[{key}]] entry")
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
