"""The control core: the paper's laws, their estimation inputs, the fused per-leg kernel and the
safety limits.

* :mod:`tdarc_hil.control.estimation`: Time-delay-estimation inputs: velocity and delayed
  acceleration from sampled positions.
* :mod:`tdarc_hil.control.kernel`: The fused control kernel: one leg's estimation, control law and
  safety limits in one call.
* :mod:`tdarc_hil.control.laws`: The three control laws: conventional TDC, ARTDC and TDARC, for
  ``n`` joints at once.
* :mod:`tdarc_hil.control.safety`: The safety layer between the control law and the CAN frames:
  pure functions, no I/O.

Pure computation, no I/O and no clock: arrays or floats in, torques out.
"""
