"""What lies between a board's torque setpoint and the torque on the joint: the drive.

The boards (:mod:`sim_joints.boards`) decide the setpoint they apply; :class:`Drives` turns the
setpoints of the six joints into the torque the physics sees, with the non-idealities of a
real joint drive. Each is a key of ``[plant]`` in the robot config
(:class:`tdarc_hil.model.config.PlantConfig`, where the defaults and their sources are given):

transport delay
    ``transport_delay_periods`` whole control periods between the setpoint a board holds and
    the one its motor produces (a slower link or a board that buffers a frame). The chain
    already has one period: the torque computed from the state of SYNC ``k`` acts from
    SYNC ``k + 1``.
board torque loop
    a first-order lag of time constant ``torque_lag_s`` (the closed inner torque loop of the
    board), integrated exactly per MuJoCo sub-step: ``y += (1 - exp(-h / T)) (u - y)``.
torque ripple
    ``ripple_nm sin(ripple_cycles_per_rev q + phi_j)``, a position-periodic torque error
    (harmonic-drive and cogging ripple that the torque loop leaves), the phase ``phi_j`` of
    each joint drawn from the seed.
Stribeck friction
    the dry friction of the joint rises from its Coulomb level (the model's
    ``frictionloss``) to ``frictionloss + stribeck_nm`` at rest:
    ``F(v) = F_c + stribeck_nm exp(-(v / stribeck_velocity_rad_s)^2)``. It is MuJoCo's
    friction constraint whose limit follows the velocity each sub-step, so sticking stays
    implicit and stable.

Everything is deterministic given the seed. Pure state and arithmetic, no I/O: the physics
calls the sub-step of :attr:`Drives.core` (:class:`sim_joints.boardcore.DriveCore`, the one
definition of the arithmetic, compiled where a build exists) inside its stepping loop.
"""

from __future__ import annotations

import dataclasses
import math
import sys
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from sim_joints.boardcore import DriveCore
from tdarc_hil.base.inputs import Table
from tdarc_hil.model.config import DriveConfig, PlantConfig, read_plant

FloatArray = NDArray[np.float64]

__all__ = ["DriveParams", "Drives"]


@dataclass(frozen=True, slots=True)
class DriveParams(DriveConfig):
    """The drive non-idealities, range-checked; the defaults are an ideal drive (the rigid,
    exact model). The fields are the robot config's (:class:`~tdarc_hil.model.config.DriveConfig`,
    the drive's part of :class:`~tdarc_hil.model.config.PlantConfig`), declared there once."""

    def __post_init__(self) -> None:
        """The ranges of the robot config's ``[plant]`` keys
        (:data:`tdarc_hil.model.config.PLANT_RANGES`), checked by the config's own reader:
        a ConfigError ``DriveParams: plant.<key> = <value>: <limit>``."""
        values = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        read_plant(Table(values, "DriveParams", "plant"))

    @classmethod
    def of(cls, plant: PlantConfig) -> DriveParams:
        """The drive part of a robot config's ``[plant]``."""
        return cls(**{f.name: getattr(plant, f.name) for f in dataclasses.fields(cls)})

    @property
    def ideal(self) -> bool:
        """True when the drive passes the setpoints through unchanged."""
        return (self.torque_lag_s == 0.0 and self.transport_delay_periods == 0
                and self.ripple_nm == 0.0 and self.stribeck_nm == 0.0)


class Drives:
    """The drives of ``n`` joints: delay line, torque lag, ripple and Stribeck friction.

    Parameters
    ----------
    params
        The non-idealities.
    n
        Number of joints.
    seed
        Seeds the ripple phases.
    """

    __slots__ = ("_delay", "_phase", "core", "n", "params")

    def __init__(self, params: DriveParams, n: int = 6, *, seed: int = 0) -> None:
        self.params = params
        self.n = n
        rng = np.random.default_rng(np.random.SeedSequence([seed, 0x44525645]))
        self._phase = rng.uniform(0.0, 2.0 * math.pi, n)
        self._delay: deque[FloatArray] = deque()
        #: The lag's state and the per-sub-step arithmetic, on Python floats.
        self.core = DriveCore(n, params.torque_lag_s, params.ripple_nm,
                              params.ripple_cycles_per_rev, self._phase.tolist(),
                              params.stribeck_velocity_rad_s, params.stribeck_nm, np.zeros(n),
                              np.exp)

    def reset(self) -> None:
        """Forget the delay line and the lag's state (the next setpoint starts them)."""
        self._delay.clear()
        self.core.reset()

    def delayed(self, tau_nm: FloatArray, steps_per_period: int = 1) -> FloatArray:
        """The setpoints the motors see now, given those the boards apply now.

        Called once per physics step; ``steps_per_period`` steps make one control period
        (1 in lock-step, the sub-steps per period in real time). Before the line is full the
        motors see zero torque (nothing had been sent yet).
        """
        length = self.params.transport_delay_periods * steps_per_period
        if length == 0:
            return tau_nm
        self._delay.append(tau_nm.copy())
        if len(self._delay) <= length:
            return np.zeros(self.n)
        return self._delay.popleft()

    def substep(self, tau_nm: FloatArray, q_rad: FloatArray, h_s: float,
                out: FloatArray) -> None:
        """The motor torque over one MuJoCo sub-step of ``h_s`` into ``out`` (n,)."""
        out[:] = self.motor(tau_nm.tolist(), q_rad.tolist(), h_s)

    def motor(self, tau_nm: list[float], q_rad: list[float], h_s: float) -> list[float]:
        """:meth:`substep` on Python floats (the physics' stepping loop): the motor torques.

        Element by element the operations of the array form (``lag += k (tau - lag)``,
        ``+ ripple_nm sin(cycles q + phi)``), without numpy's cost per call on six values
        (:meth:`sim_joints.boardcore.DriveCore.motor`).
        """
        return self.core.motor(tau_nm, q_rad, h_s)

    def frictionloss(self, coulomb_nm: FloatArray, dq_rad_s: FloatArray,
                     out: FloatArray) -> None:
        """The dry-friction limit of each joint at velocity ``dq_rad_s`` into ``out`` (the
        physics' stepping loop: ``out`` is the model's friction limits, written in place)."""
        coulomb = coulomb_nm.tolist()
        limits = self.friction_limits(coulomb, dq_rad_s.tolist(), self.coulomb_beyond(coulomb))
        out[:] = coulomb if limits is None else limits

    def coulomb_beyond(self, coulomb_nm: Sequence[float]) -> float:
        """The ``(dq / v)^2`` beyond which the Stribeck term is below an eighth of the last
        bit of every joint's Coulomb level, so that ``coulomb + stribeck exp(-(dq / v)^2)`` is
        that level exactly (IEEE addition rounds to nearest: ``c + t == c`` for
        ``0 <= t < ulp(c) / 2``; the factor four to that leaves room for the last bits of
        ``exp`` and of the product). Infinite (never) when a level is not a positive normal
        double. About 0.12 rad/s for the cCub's 2 N m, 1 N m and 0.02 rad/s."""
        peak = self.params.stribeck_nm
        low = min(coulomb_nm, default=0.0)
        if not (low >= sys.float_info.min and peak > 0.0):
            return math.inf
        return math.log(8.0 * peak / math.ulp(low))

    def friction_limits(self, coulomb_nm: list[float], dq_rad_s: list[float],
                        beyond: float = math.inf) -> list[float] | None:
        """:meth:`frictionloss` on Python floats: ``coulomb + stribeck exp(-(dq / v)^2)``;
        None when that is ``coulomb_nm`` exactly, every joint's ``(dq / v)^2`` being beyond
        ``beyond`` (:meth:`coulomb_beyond`): moving joints cost no exponential.

        The exponential is numpy's (one call on the six values): it is not the C library's
        to the last bit. The rest are the array form's IEEE operations: ``(dq / -v) (dq / v)``
        is ``-(dq / v)^2`` exactly, as a sign changes no rounding.
        """
        return self.core.friction_limits(coulomb_nm, dq_rad_s, beyond)
