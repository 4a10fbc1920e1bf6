"""The paper's measured tables, to print ours beside them.

Roy, Lee and Baldi, Section V-B: Table I (scenario S1, the three laws, slower and fast
trajectory) and Table II (scenario S2, TDARC, five phases). Values as printed: RMS error and
maximum absolute error (the paper's "MAE") in degrees, RMS torque in N m, for the right leg's
hip, knee and ankle pitch joints (q1, q2, q3).
"""

from __future__ import annotations

from typing import Final

#: The metrics of both tables, in their order, with the labels used in our tables.
METRICS: Final = (("rms_error_deg", "RMS error (deg)"),
                  ("max_abs_error_deg", "max abs error (deg)"),
                  ("rms_tau_nm", "RMS tau (N m)"))

#: Table I: ``TABLE_I[scenario][law][metric]`` = (hip, knee, ankle).
TABLE_I: Final[dict[str, dict[str, dict[str, tuple[float, float, float]]]]] = {
    "s1-slow": {
        "tdc": {"rms_error_deg": (0.067, 0.062, 0.075),
                "max_abs_error_deg": (0.172, 0.196, 0.217),
                "rms_tau_nm": (5.351, 3.697, 4.325)},
        "artdc": {"rms_error_deg": (0.053, 0.035, 0.043),
                  "max_abs_error_deg": (0.156, 0.144, 0.133),
                  "rms_tau_nm": (5.488, 4.014, 4.437)},
        "tdarc": {"rms_error_deg": (0.031, 0.023, 0.022),
                  "max_abs_error_deg": (0.123, 0.113, 0.102),
                  "rms_tau_nm": (5.281, 3.955, 4.348)},
    },
    "s1-fast": {
        "tdc": {"rms_error_deg": (0.167, 0.119, 0.126),
                "max_abs_error_deg": (0.295, 0.246, 0.261),
                "rms_tau_nm": (7.291, 5.316, 5.778)},
        "artdc": {"rms_error_deg": (0.080, 0.051, 0.056),
                  "max_abs_error_deg": (0.234, 0.190, 0.228),
                  "rms_tau_nm": (7.773, 5.365, 5.781)},
        "tdarc": {"rms_error_deg": (0.063, 0.039, 0.047),
                  "max_abs_error_deg": (0.153, 0.136, 0.173),
                  "rms_tau_nm": (7.634, 5.103, 5.578)},
    },
}

#: Table II: ``TABLE_II[metric]`` = one (hip, knee, ankle) triple per phase 1-5.
TABLE_II: Final[dict[str, tuple[tuple[float, float, float], ...]]] = {
    "rms_error_deg": ((0.029, 0.021, 0.027), (0.043, 0.032, 0.035), (0.037, 0.034, 0.029),
                      (0.042, 0.033, 0.032), (0.031, 0.021, 0.026)),
    "max_abs_error_deg": ((0.117, 0.116, 0.141), (0.139, 0.129, 0.134), (0.108, 0.124, 0.122),
                (0.141, 0.134, 0.106), (0.122, 0.085, 0.115)),
    "rms_tau_nm": ((5.178, 3.988, 4.416), (4.503, 4.605, 4.041), (5.211, 4.284, 5.032),
                   (4.574, 4.474, 4.229), (5.266, 4.003, 4.200)),
}

#: The right leg's joints, the ones the paper tabulates (q1, q2, q3).
PAPER_JOINTS: Final = ("r_hip_pitch", "r_knee", "r_ankle_pitch")
