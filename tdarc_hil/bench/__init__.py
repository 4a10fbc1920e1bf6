"""``tdarc-hil bench``: the real-time loop's timing, its cost, and its ratio to the bare exchange.

* :mod:`tdarc_hil.bench.suite`: the variants, their slices and ratios, and
  :func:`~tdarc_hil.bench.suite.bench`, all of them in one report.
* :mod:`tdarc_hil.bench.responders`: the board side (responders, the echo bus, the ctl flood).
* :mod:`tdarc_hil.bench.host`: what the host did meanwhile, from ``/proc`` and ``/sys``.

The scripts that measure one thing at a time (``cycle_cost.py``, ``soak.py``, ...) are in
``benchmarks/`` at the top of the repository.
"""
