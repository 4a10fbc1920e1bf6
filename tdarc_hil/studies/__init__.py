"""Studies over many runs: the paper's academic example and parameter sweeps (stability maps, Monte
Carlo).

* :mod:`tdarc_hil.studies.paper`: The academic example of Sections II-B and V-A: system (12) under
  TDC, ARTDC and TDARC.
* :mod:`tdarc_hil.studies.sweep`: Parameter sweeps: stability maps and Monte Carlo studies, one
  pure run per parameter set.
* :mod:`tdarc_hil.studies.sweep_dask`: The Dask distributed engine of
  :mod:`tdarc_hil.studies.sweep` (the optional ``[sweep]`` extra).
* :mod:`tdarc_hil.studies.sweep_plots`: Plots and the summary table of a sweep's results
  (:mod:`tdarc_hil.studies.sweep`).
"""
