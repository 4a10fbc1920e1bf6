"""The project's exception tree.

Every error raised on purpose by tdarc-hil derives from :class:`TdarcError`; leaves
also inherit the matching built-in so that callers may catch either::

    TdarcError
    ├── ConfigError(TdarcError, ValueError)        bad file, key, type or value
    │   └── ParameterError(ConfigError)             a controller gain or limit is invalid
    ├── ProtocolError(TdarcError, ValueError)       wire-format problems
    │   ├── EncodeError(ProtocolError)              a value does not fit its signal
    │   └── DecodeError(ProtocolError)              a frame is not one of ours or is malformed
    └── BusError(TdarcError, OSError)               CAN interface problems
        └── InterfaceDownError(BusError)            "vcan0 is down"

Modules add leaves of their own (``RecordingError``, ``TelemetryError``, ``EmulatorError``...).
A latched safety fault is not an exception: it is a state of the daemon
(:class:`tdarc_hil.daemon.DaemonState`), with its :class:`tdarc_hil.daemon.FaultReason`.

Messages name the object, the value and the limit, and give a hint where one helps.
"""

from __future__ import annotations


class TdarcError(Exception):
    """Root of all errors raised deliberately by tdarc-hil."""


class ConfigError(TdarcError, ValueError):
    """A configuration file, key or value is invalid."""


class ParameterError(ConfigError):
    """A controller parameter (gain, bound, dimension) is invalid."""


class ProtocolError(TdarcError, ValueError):
    """A CAN frame could not be built or understood."""


class EncodeError(ProtocolError):
    """A physical value does not fit the signal it is to be sent in."""


class DecodeError(ProtocolError):
    """A received frame is malformed or not part of the joint-board protocol."""


class BusError(TdarcError, OSError):
    """A CAN bus could not be opened or used."""


class InterfaceDownError(BusError):
    """The CAN network interface is administratively or operationally down."""
