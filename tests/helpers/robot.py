"""The virtual robot of the tests: the shipped cCub config on fresh, private virtual channels,
its scenarios, and the daemon against the joint emulator in lock-step.

Every call of :func:`virtual_robot` names new channels, so the frames of one test never reach
another (python-can's ``virtual`` channels are process-wide).
"""

from __future__ import annotations

import itertools
import os
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from tdarc_hil.base.resources import config_path
from tdarc_hil.loop.daemon import Daemon, DaemonState
from tdarc_hil.loop.timing import SimulatedClock
from tdarc_hil.model.config import BusInterface, RobotConfig, load_robot
from tdarc_hil.model.scenario import InjectionKind, Scenario
from tdarc_hil.service.session import open_buses

if TYPE_CHECKING:  # at run time imported where used: the emulator needs MuJoCo
    from sim_joints.emulator import Emulator
    from tdarc_hil.service.inprocess import InProcessRun

__all__ = [
    "EmulatedRobot",
    "emulated_robot",
    "recorded_run",
    "scenario",
    "shipped_robot",
    "virtual_robot",
]

_unique = itertools.count()


def shipped_robot() -> RobotConfig:
    """The shipped cCub config, as it is (its channels are the robot's: open no bus on them)."""
    return load_robot(config_path("ccub.toml"))


def virtual_robot(prefix: str = "test") -> RobotConfig:
    """The shipped cCub config on fresh, private python-can virtual channels."""
    tag = f"{prefix}{os.getpid()}-{next(_unique)}"
    cfg = shipped_robot().with_interface(BusInterface.VIRTUAL)
    return cfg.with_channels([f"{tag}-{leg.name}" for leg in cfg.legs])


def scenario(name: str = "s1-slow") -> Scenario:
    """A shipped scenario by name."""
    return Scenario.load(config_path(f"scenarios/{name}.toml"))


def beyond_the_knee_limit() -> Scenario:
    """s1-slow, but the right knee asked to reach 1.5 rad above its q_max (0.05 rad)."""
    sc = scenario()
    home = sc.home_q_rad.copy()
    amp = sc.amplitude_rad.copy()
    knee = sc.joints.names.index("r_knee")
    home[knee], amp[knee] = 0.0, 1.55
    return Scenario(name="beyond", description="", duration_s=sc.duration_s, home_q_rad=home,
                    amplitude_rad=amp, period_s=0.2, ramp_s=0.05, start_blend_s=0.0,
                    phases=sc.phases, injections=())


def recorded_run(path: Path, seconds: float = 1.0) -> InProcessRun:
    """The shipped robot in s1-slow for ``seconds``, in process, recorded to ``path`` (MCAP)."""
    from tdarc_hil.service.inprocess import run_in_process
    from tdarc_hil.telemetry.sink import TelemetryOptions

    return run_in_process(shipped_robot(), scenario(), seconds,
                          telemetry=TelemetryOptions(publish=False, record_path=path))


@dataclass
class EmulatedRobot:
    """The daemon and the emulator of one virtual robot, in lock-step."""

    cfg: RobotConfig
    daemon: Daemon
    emu: Emulator

    def run(self, cycles: int) -> None:
        """``cycles`` more cycles of the daemon."""
        end = self.daemon.cycle + cycles
        while self.daemon.cycle < end:
            self.daemon.step()

    def run_to_running(self, limit: int = 20) -> None:
        """Step until the daemon is RUNNING (armed at start), at most ``limit`` cycles."""
        for _ in range(limit):
            self.daemon.step()
        assert self.daemon.state is DaemonState.RUNNING, (self.daemon.state, self.daemon.fault)

    def injected(self, kind: InjectionKind) -> int:
        """Faults of ``kind`` the emulator injected so far, over every joint."""
        return sum(n for (k, _), n in self.emu.injected.items() if k is kind)

    def counter(self, name: str) -> int:
        """A frame counter of the daemon (:class:`FrameCounters`), summed over the legs."""
        return sum(int(getattr(leg.counters, name)) for leg in self.daemon.legs)


@contextmanager
def emulated_robot(cfg: RobotConfig | None = None, sc: Scenario | None = None, *,
                   seed: int = 0, **daemon_kwargs: Any) -> Iterator[EmulatedRobot]:
    """The daemon against the emulator on the virtual buses, in lock-step, armed at start.

    The emulator runs in its thread; the daemon learns from it when it has sent every reply
    of a period (``lockstep_peer_done``), so that a lost reply is known at once. On leaving,
    the daemon's buses are closed and the emulator stopped (its error, if any, raised).
    """
    from sim_joints.emulator import Emulator

    cfg = cfg or virtual_robot()
    sc = sc or scenario()
    with Emulator(cfg, sc, lockstep=True, seed=seed) as emu:
        buses = open_buses(cfg)
        try:
            daemon = Daemon(cfg, sc, buses, SimulatedClock(), auto_arm=True,
                            lockstep_peer_done=lambda k: emu.stats.lockstep_periods > k,
                            **daemon_kwargs)
            yield EmulatedRobot(cfg, daemon, emu)
        finally:
            for bus in buses:
                bus.close()
