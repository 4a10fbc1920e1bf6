"""tdarc-hil: a 1 kHz time-delayed adaptive-robust (TDARC) torque-control daemon.

The control laws live in :mod:`tdarc_hil.control.laws`, the academic example of the paper in
:mod:`tdarc_hil.studies.paper`, configuration in :mod:`tdarc_hil.model.config`; the CAN
protocol is in the sibling package :mod:`drivers` and the cCub joint emulator in
:mod:`sim_joints`.
"""

__version__ = "0.1.0"
