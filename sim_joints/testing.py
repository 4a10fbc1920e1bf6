"""Driving and poking the emulator from tests and benchmarks.

Not used by the emulator itself nor by the daemon's runs: these drive an
:class:`~sim_joints.emulator.Emulator` without its loop (one lock-step period at a time),
wait for a condition on its state, and inject faults at run time (the scenario file's
``[[faults]]`` are the way for a run).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence

from sim_joints.emulator import Emulator
from sim_joints.injection import make_injection
from sim_joints.lockstep import LockstepDriver
from tdarc_hil.base.errors import EmulatorError
from tdarc_hil.model.scenario import Injection, InjectionKind

__all__ = ["clear_injections", "inject", "process_frames", "step_lockstep", "wait"]


def _lockstep_driver(emu: Emulator, what: str) -> LockstepDriver:
    if emu.running:
        raise EmulatorError(f"{what}() while the emulator loop runs")
    driver = emu.driver
    if not isinstance(driver, LockstepDriver):
        raise EmulatorError(f"{what}() on a real-time emulator (lockstep=False)")
    return driver


def step_lockstep(emu: Emulator, counters: Sequence[int] | int) -> None:
    """Simulate one lock-step period as if SYNC ``counters`` (one per bus) had arrived.

    The emulator's loop must not be running; the replies go out on the buses as usual.
    """
    _lockstep_driver(emu, "step_lockstep").step(counters)


def process_frames(emu: Emulator) -> int:
    """Lock-step without the loop: handle the TORQUE/COMMAND frames already received.

    Reads every bus until it is empty (a SYNC read here is counted and ignored; use
    :func:`step_lockstep`). Returns the number of frames read.
    """
    return _lockstep_driver(emu, "process_frames").drain()


def wait(emu: Emulator, predicate: Callable[[Emulator], bool], timeout_s: float) -> bool:
    """Poll ``predicate(emu)`` (under the state lock) until true or ``timeout_s``.

    Re-raises the background thread's error if it failed meanwhile.
    """
    deadline = time.monotonic() + timeout_s
    while True:
        emu.serve_pending()  # in-process: what has been sent is answered now
        with emu.core.lock:
            if predicate(emu):
                return True
        emu.check()
        if emu.served:
            return False  # in-process, nothing changes until the caller sends more
        if time.monotonic() >= deadline:
            return False
        time.sleep(0.001)


def inject(
    emu: Emulator,
    kind: InjectionKind | str,
    target: str = "all",
    *,
    duration_s: float | None = None,
    fraction: float | None = None,
    delay_s: float | None = None,
    code: int | None = None,
) -> Injection:
    """Inject a fault from now (simulated time) for ``duration_s`` (None: for good).

    ``target`` is ``"all"``, a leg or a joint name of the emulated robot; the parameters are
    those of the scenario file (:func:`sim_joints.injection.make_injection`). Returns the
    entry added.
    """
    t0 = emu.time_s
    inj = make_injection(
        kind,
        target,
        t_start_s=t0,
        t_end_s=math.inf if duration_s is None else t0 + duration_s,
        fraction=fraction,
        delay_s=delay_s,
        code=code,
        joints=emu.robot.joint_table,
    )
    emu.injector.add(inj)
    return inj


def clear_injections(emu: Emulator) -> None:
    """Remove every injection (the scenario's too); the counts are kept."""
    emu.injector.clear()
