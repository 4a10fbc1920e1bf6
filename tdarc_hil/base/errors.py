"""The project's exception tree.

Every error raised on purpose by tdarc-hil derives from :class:`TdarcError`; leaves
also inherit the matching built-in so that callers may catch either::

    TdarcError
    ├── ConfigError(TdarcError, ValueError)        bad file, key, type or value
    │   ├── ParameterError(ConfigError)             a controller gain or limit is invalid
    │   └── SweepError(ConfigError)                 a sweep cannot start (spec, folder, cluster)
    ├── ProtocolError(TdarcError, ValueError)       wire-format problems
    │   ├── EncodeError(ProtocolError)              a value does not fit its signal
    │   └── DecodeError(ProtocolError)              a frame is not one of ours or is malformed
    ├── BusError(TdarcError, OSError)               CAN interface problems
    │   └── InterfaceDownError(BusError)            "vcan0 is down"
    ├── MissingExtraError(TdarcError, ImportError)  an optional part is not installed
    ├── ListenOnlyError(TdarcError, PermissionError)  a send through a listen-only bus (a bug)
    ├── EmulatorError(TdarcError, RuntimeError)     the emulator's thread cannot start or stop
    ├── SimulationDivergedError(TdarcError, FloatingPointError)  MuJoCo became unstable
    ├── TelemetryError(TdarcError, RuntimeError)    the telemetry worker cannot start
    ├── RingError(TdarcError, ValueError)           a shared-memory ring cannot be made or used
    ├── RecordingError(TdarcError, OSError)         an MCAP file cannot be written or read
    ├── OutputError(TdarcError, OSError)            an output file cannot be written safely
    └── FoxgloveError(TdarcError, OSError)          the live Foxglove server cannot start

Every class of the tree is defined here, so that a module's errors can be caught without
importing the module (the command line catches :class:`TdarcError` alone: one line, exit 2).

A latched safety fault is not an exception: it is a state of the daemon
(:class:`tdarc_hil.loop.daemon.DaemonState`), with its :class:`tdarc_hil.loop.daemon.FaultReason`.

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


class SweepError(ConfigError):
    """A sweep cannot start: a bad spec, output folder or cluster."""


class MissingExtraError(TdarcError, ImportError):
    """An optional dependency is not installed; the message names the extra to install."""


class ListenOnlyError(TdarcError, PermissionError):
    """Something tried to send a frame through a listen-only bus (a bug, never the user's)."""


class EmulatorError(TdarcError, RuntimeError):
    """The emulator's thread could not be started or stopped."""


class SimulationDivergedError(TdarcError, FloatingPointError):
    """MuJoCo reported an unstable simulation (non-finite or huge accelerations)."""


class TelemetryError(TdarcError, RuntimeError):
    """The telemetry worker could not start (bad Zenoh config, port in use, unwritable file)."""


class RingError(TdarcError, ValueError):
    """A shared-memory ring could not be created, attached or does not match its dtype."""


class RecordingError(TdarcError, OSError):
    """An MCAP file could not be written or is not a tdarc-hil recording."""


class OutputError(TdarcError, OSError):
    """An output (report, plot, summary, exported file) cannot be written: a symbolic link
    in its place, an unwritable folder, a full disk."""


class FoxgloveError(TdarcError, OSError):
    """The live server could not start (port in use, say)."""
