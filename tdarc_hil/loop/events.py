"""What the daemon says: its states and faults, every cycle's sample, its events, its sinks.

The vocabulary shared by the cycle (:mod:`tdarc_hil.loop.cycle`), the state machine
(:mod:`tdarc_hil.loop.daemon`, which re-exports every name here) and the sinks that receive
what the loop did (telemetry, the recorder, the tracking statistics).
"""

from __future__ import annotations

import enum
from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]


class DaemonState(enum.IntEnum):
    DISARMED = 0
    ARMED = 1
    RUNNING = 2
    FAULT = 3


class FaultReason(enum.IntEnum):
    NONE = 0
    STALE_FEEDBACK = 1
    BOARD_FAULT = 2
    BOARD_WATCHDOG = 3
    BUS_ERROR = 4
    INTERFACE_DOWN = 5
    OVERRUNS = 6
    NON_FINITE = 7
    ARM_TIMEOUT = 8
    CLOCK = 9
    IMPLAUSIBLE_FEEDBACK = 10  # a received position, velocity or jump beyond its bound
    DUPLICATE_NODE = 11  # two STATE frames of one node for one SYNC, with different values
    ANOTHER_MASTER = 12  # a SYNC, COMMAND or TORQUE frame that this daemon did not send
    BOARD_DISABLED = 13  # a board reports itself disabled while the daemon is RUNNING


@dataclass(frozen=True, slots=True)
class Fault:
    reason: FaultReason
    message: str
    cycle: int
    t_ns: int




@dataclass(slots=True)
class CycleSample:
    """What one cycle did, handed to every sink's :meth:`DaemonSink.on_cycle`.

    The arrays are the daemon's own buffers, overwritten by the next cycle: a sink copies
    what it keeps.
    """

    cycle: int
    t_ns: int
    state: DaemonState
    q: FloatArray  # (n,) all joints, scenario order
    q_d: FloatArray
    dq: FloatArray
    dq_d: FloatArray
    tau: FloatArray
    gains: FloatArray  # (legs, 6): beta0_hat, beta1_hat, c, ||s||, ||xi||, at_upper
    lateness_ns: int  # wake-up - deadline
    compute_ns: int  # replies in -> torque frames out: estimation, law, safety, codec
    end_to_end_ns: int  # SYNC sent -> torque frames sent
    overruns: int = 0  # overruns so far
    skipped_periods: int = 0  # periods skipped so far
    #: The arrays above as views of this one, in :data:`SAMPLE_ARRAYS` order (q, q_d, dq,
    #: dq_d, tau, then the gains row by row), for a sink that copies them in one go; None
    #: when they are not (a sample built by hand)
    block: FloatArray | None = None




#: The arrays of a :class:`CycleSample`, in the order of its ``block``.
SAMPLE_ARRAYS = ("q", "q_d", "dq", "dq_d", "tau", "gains")


@dataclass(frozen=True, slots=True)
class LoopStarted:
    """The first cycle's deadline on the loop's clock: loop time 0 (``t_ns`` counts from it)."""

    t_start_ns: int
    lockstep: bool


@dataclass(frozen=True, slots=True)
class StateChange:
    """The state machine moved to ``state`` at ``cycle`` (loop time ``t_ns``), and why."""

    cycle: int
    t_ns: int
    state: DaemonState
    why: str


@dataclass(frozen=True, slots=True)
class CounterSnapshot:
    """Every :data:`COUNTERS_EVERY_CYCLES` emitted cycles and at shutdown: the frame counters
    of every leg (:data:`COUNTER_FIELDS` order) and the late cycles by likely cause
    (:data:`tdarc_hil.loop.latency.CAUSES` order; empty in lock-step)."""

    cycle: int
    t_ns: int
    state: DaemonState
    legs: tuple[tuple[int, ...], ...]
    late_by_cause: tuple[int, ...]


#: What the daemon tells its sinks besides the cycles (a :class:`Fault` as it is latched).
DaemonEvent = LoopStarted | StateChange | Fault | CounterSnapshot


class DaemonSink(Protocol):
    """What the daemon pushes to: every cycle's sample, and its events as they happen.

    The telemetry sink, the in-memory recorder, the tracking statistics and the tests' probes
    implement it; the daemon calls them in the order given, from the loop (so a sink must be
    cheap: microseconds). Nothing else of the daemon is read by a sink.
    """

    def on_cycle(self, sample: CycleSample) -> None:
        """One cycle, after its torque frames are out."""
        raise NotImplementedError

    def on_event(self, event: DaemonEvent) -> None:
        """A rare event (start, state change, fault, counter snapshot); ignored by default."""
        return None


class OnCycle(DaemonSink):
    """A function of each cycle's sample as a sink (progress reports, tests)."""

    def __init__(self, fn: Callable[[CycleSample], object]) -> None:
        self._fn = fn

    def on_cycle(self, sample: CycleSample) -> None:
        self._fn(sample)

