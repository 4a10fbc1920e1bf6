"""Studies over many runs: the paper's academic example and parameter sweeps (stability maps, Monte
Carlo).

* :mod:`tdarc_hil.studies.paper`: The academic example of Sections II-B and V-A: system (12) under
  TDC, ARTDC and TDARC.
* :mod:`tdarc_hil.studies.sweep`: Parameter sweeps: stability maps and Monte Carlo studies, one
  pure run per parameter set (a package: ``spec``, ``kinds``, ``store``, ``plots``,
  ``dask_engine`` for the optional ``[sweep]`` extra, ``engine``).
"""
