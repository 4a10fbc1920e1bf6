"""Running tracking statistics per joint, cheap enough for the loop (a daemon sink, no history)."""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from tdarc_hil.loop.daemon import CycleSample, DaemonSink, DaemonState


class TrackingStats(DaemonSink):
    """RMS and maximum absolute tracking error and RMS torque over the RUNNING cycles.

    ``joint_names``: the robot's joints, in the order of the samples' arrays.
    """

    def __init__(self, joint_names: Sequence[str]):
        self.joint_names = tuple(joint_names)
        n_joints = len(self.joint_names)
        self.samples = 0
        self._sq = np.zeros(n_joints)
        self._max = np.zeros(n_joints)
        self._tau_sq = np.zeros(n_joints)
        self._e = np.zeros(n_joints)

    def on_cycle(self, s: CycleSample) -> None:
        if s.state is not DaemonState.RUNNING:
            return
        e = self._e
        np.subtract(s.q_d, s.q, out=e)
        np.abs(e, out=e)
        np.maximum(self._max, e, out=self._max)
        e *= e
        self._sq += e
        self._tau_sq += s.tau * s.tau
        self.samples += 1

    def as_dict(self) -> dict[str, dict[str, float]]:
        n = self.samples
        return {
            name: {
                "rms_error_deg": math.degrees(math.sqrt(self._sq[j] / n)) if n else math.nan,
                "max_abs_error_deg": math.degrees(float(self._max[j])) if n else math.nan,
                "rms_tau_nm": math.sqrt(self._tau_sq[j] / n) if n else math.nan,
            }
            for j, name in enumerate(self.joint_names)
        }
