"""What a run is made of: the robot's configuration and the experiment scenarios, validated on
load.

* :mod:`tdarc_hil.model.config`: Configuration files: TOML, validated on load into frozen objects.
* :mod:`tdarc_hil.model.scenario`: Experiment scenarios: phases by time, the desired joint
  trajectories and injected faults.

Imports :mod:`tdarc_hil.base`, :mod:`tdarc_hil.control.laws`' parameter types and the wire
constants of :mod:`drivers.protocol` (node ids, slots per torque frame). The emulator
(:mod:`sim_joints`) and the daemon read the same objects.
"""
