"""A run in memory and what the paper measures of it: Tables I and II, Figs. 5-7 and 9-10.

* :mod:`tdarc_hil.analysis.paper_tables`: The paper's measured tables, to print ours beside them.
* :mod:`tdarc_hil.analysis.plot_worker`: One process of a plotter: draws figures sent to it.
* :mod:`tdarc_hil.analysis.plots`: PNG plots of a run in the manner of the paper's Figs. 5-7 and
  9-10.
* :mod:`tdarc_hil.analysis.record`: In-memory record of a run and the metrics of the paper's Tables
  I and II.
"""
