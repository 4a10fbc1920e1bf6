"""Plain little-endian CDR for the variable-size ROS 2 messages: integers, strings, sequences.

The per-cycle message is fixed-size and encoded by numpy (:mod:`tdarc_hil.telemetry.schemas`);
the rare ones (state changes, faults, status) carry strings and sequences, written and read
here field by field. The layout is ROS 2's (XCDR1, representation CDR_LE): the 4-byte
encapsulation header ``00 01 00 00``, then each primitive aligned to its size (at most 8)
counted from after the header; a string is a uint32 length counting its terminating NUL, the
UTF-8 bytes, the NUL; a sequence a uint32 count, then its elements.
"""

from __future__ import annotations

import struct
from typing import Final

__all__ = ["CDR_HEADER", "CdrReader", "CdrWriter"]

#: CDR encapsulation: representation CDR_LE (0x0001, big-endian on the wire), options 0.
CDR_HEADER: Final = b"\x00\x01\x00\x00"

_INTS: Final = {"int64": struct.Struct("<q"), "uint32": struct.Struct("<I"),
                "uint8": struct.Struct("<B")}
#: The longest string a reader accepts (the event payloads are at most a few KiB).
MAX_STRING_BYTES: Final = 1 << 16
#: The longest sequence a reader accepts.
MAX_SEQUENCE: Final = 1 << 12


class CdrWriter:
    """One CDR payload, field by field; :meth:`payload` gives the bytes."""

    def __init__(self) -> None:
        self._buf = bytearray(CDR_HEADER)

    def _align(self, size: int) -> None:
        self._buf += bytes(-(len(self._buf) - len(CDR_HEADER)) % size)

    def _int(self, kind: str, value: int) -> None:
        s = _INTS[kind]
        self._align(s.size)
        self._buf += s.pack(value)

    def int64(self, value: int) -> None:
        self._int("int64", value)

    def uint8(self, value: int) -> None:
        self._int("uint8", value)

    def count(self, n: int) -> None:
        """A sequence's length (its elements follow)."""
        self._int("uint32", n)

    def string(self, value: str) -> None:
        data = value.encode("utf-8", "replace") + b"\x00"
        self._int("uint32", len(data))
        self._buf += data

    def payload(self) -> bytes:
        return bytes(self._buf)


class CdrReader:
    """Reads a CDR payload back field by field; anything malformed raises ValueError."""

    def __init__(self, data: bytes, what: str) -> None:
        if data[:len(CDR_HEADER)] != CDR_HEADER:
            raise ValueError(f"{what}: not little-endian CDR (header {data[:4].hex() or 'none'},"
                             f" expected {CDR_HEADER.hex()})")
        self._data = data
        self._pos = len(CDR_HEADER)
        self._what = what

    def _take(self, size: int, align: int) -> bytes:
        self._pos += -(self._pos - len(CDR_HEADER)) % align
        end = self._pos + size
        if end > len(self._data):
            raise ValueError(f"{self._what}: ends at byte {len(self._data)}, a field needs"
                             f" {end} (truncated?)")
        out = self._data[self._pos:end]
        self._pos = end
        return out

    def _int(self, kind: str) -> int:
        s = _INTS[kind]
        value: int = s.unpack(self._take(s.size, s.size))[0]
        return value

    def int64(self) -> int:
        return self._int("int64")

    def uint8(self) -> int:
        return self._int("uint8")

    def count(self) -> int:
        n = self._int("uint32")
        if n > MAX_SEQUENCE:
            raise ValueError(f"{self._what}: a sequence of {n} elements, more than the"
                             f" {MAX_SEQUENCE} read")
        return n

    def string(self) -> str:
        n = self._int("uint32")
        if not 1 <= n <= MAX_STRING_BYTES:
            raise ValueError(f"{self._what}: a string of {n} bytes with its NUL, expected"
                             f" 1 to {MAX_STRING_BYTES}")
        raw = self._take(n, 1)
        if raw[-1:] != b"\x00":
            raise ValueError(f"{self._what}: a string without its terminating NUL")
        try:
            return raw[:-1].decode("utf-8")
        except UnicodeDecodeError as err:
            raise ValueError(f"{self._what}: a string that is not UTF-8 ({err.reason} at"
                             f" byte {err.start})") from err

    def end(self) -> None:
        """The payload is read: at most the 3 bytes of padding a writer may add remain."""
        if len(self._data) - self._pos > 3:
            raise ValueError(f"{self._what}: {len(self._data) - self._pos} bytes after the"
                             " last field")
