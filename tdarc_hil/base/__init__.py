"""The shared base of every package of the project: errors, the strict input reader, the safe
output writer, the stop signals, optional parts, shipped files.

* :mod:`tdarc_hil.base.compiled`: The compiled builds of the hot modules and the one rule for
  using one.
* :mod:`tdarc_hil.base.errors`: The project's exception tree.
* :mod:`tdarc_hil.base.extras`: The optional parts of the install and the one-line error when one
  is missing.
* :mod:`tdarc_hil.base.inputs`: The one strict reader every input file goes through, and its one
  message format.
* :mod:`tdarc_hil.base.outputs`: The one way every output file is written: checked at start-up,
  never through a symlink, complete or not at all.
* :mod:`tdarc_hil.base.resources`: Locate the project's shipped configuration files.
* :mod:`tdarc_hil.base.stopsignals`: The signals that end a run, and the one way ``run`` and
  ``demo`` take them.

Imports nothing of the project; :mod:`drivers`, :mod:`sim_joints` and every layer of
:mod:`tdarc_hil` build on it.
"""
