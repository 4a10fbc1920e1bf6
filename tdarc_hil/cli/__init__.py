"""The ``tdarc-hil`` command line: the entry point, argument types and one module per sub-command.

* :mod:`tdarc_hil.cli.argtypes`: Checked argument types of the command line: every number finite
  and within a stated range.
* :mod:`tdarc_hil.cli.common`: Arguments and loading shared by the commands that run a robot (run,
  demo, compare).
* :mod:`tdarc_hil.cli.examples`: The examples shown at the end of each sub-command's ``--help``
  (unless the command module has its own ``EPILOG``).
* :mod:`tdarc_hil.cli.main`: The ``tdarc-hil`` command line: one sub-command per module of
  :mod:`tdarc_hil.cli.commands`.
* :mod:`tdarc_hil.cli.commands`: one module per sub-command (``NAME``, ``HELP``, ``add_arguments``,
  ``run``).

Only :mod:`tdarc_hil.cli.main` turns errors into exit codes.
"""
