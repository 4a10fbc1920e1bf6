"""Sub-commands of ``tdarc-hil``; see :mod:`tdarc_hil.cli` for the module contract."""
