"""Parameter sweeps: stability maps and Monte Carlo studies, one pure run per parameter set.

A sweep spec (TOML; the shipped ones are in ``configs/sweeps/``) names a run kind, the
parameters held fixed, the axes of a grid, optional seeded random draws, the metrics to keep
and the plots to draw::

    [sweep]
    name = "fig1-map"            # also the default output folder, out/sweeps/<name>
    kind = "paper"               # "paper": system (12); "emulator": daemon + emulator in
                                 # lock-step; "function": your own module:function
    metrics = ["error", "torque", "gains", "divergence"]   # the default: all four groups

    [fixed]                      # parameters of every run (unnamed ones take their defaults)
    L = 0.001

    [[axes]]                     # the grid is the product of the axes, the first one slowest
    param = "controller"
    values = ["tdc", "tdarc"]    # a list ...

    [[axes]]
    params = ["kp", "kd"]        # several parameters set to the same value (KP = KD)
    start = 0.5                  # ... or num points from start to stop, "linear" or "log"
    stop = 200.0
    num = 40
    scale = "log"

    [[axes]]
    param = "seed"
    range = [0, 5]               # ... or the integers 0, 1, 2, 3, 4

    [random]                     # Monte Carlo: `samples` seeded draws, crossed with the grid
    samples = 20                 # (every grid point sees the same draws: common random numbers)
    seed = 1
    [random.params]
    "plant.payload_mass_kg" = { uniform = [1.0, 6.0] }  # or loguniform, normal, integers, choice

    [[plots]]
    kind = "map"                 # a stability map: x, y, one panel per value of `panels`
    x = "kp"
    y = "b"
    panels = "controller"

Each run is a pure function of its parameters (:func:`execute`): the same parameters give the
same metrics on any worker, so a parameter set that occurs twice (a repeated integer or
choice draw) is one run. A run's *key* is a digest of its kind and parameters (and, for the
emulator, of the robot config and scenario it reads), so a rerun knows what is done whatever
the order, and a spec that grows reuses the runs it shares with the old one.

Results go to the output folder as they finish (:class:`ResultStore`): ``results.jsonl`` (one
JSON object per run, the record of truth, appended and flushed per run), ``results.csv`` (the
same, one flat row per run; rewritten from the JSON lines when a sweep resumes) and, at the end,
``sweep.json`` (the spec, counts and timing). A run that raises is recorded as failed with its
error and not tried again unless asked (``retry_failed``).

Engines: :func:`run_sweep` runs in this process (``workers=0``) or on Dask distributed
(:mod:`tdarc_hil.studies.sweep.dask_engine`): a ``LocalCluster`` by default, or an existing
scheduler.

The modules, each importing only those above it (no circle): :mod:`~tdarc_hil.studies.sweep.spec`
(the spec's types, the TOML reader, draws, run keys), :mod:`~tdarc_hil.studies.sweep.kinds` (the
run kinds: their parameters, expanding a spec into runs, :func:`execute`),
:mod:`~tdarc_hil.studies.sweep.store` (the output folder), :mod:`~tdarc_hil.studies.sweep.plots`,
:mod:`~tdarc_hil.studies.sweep.dask_engine` and :mod:`~tdarc_hil.studies.sweep.engine`
(:func:`run_sweep`, :func:`run_sweeps`). This package is their public face.

Errors: :class:`SweepError` (a :class:`~tdarc_hil.base.errors.ConfigError`) for a bad spec, a bad
output folder or an unreachable cluster; a run's own failure is a record, not an exception.
"""

from __future__ import annotations

from tdarc_hil.studies.sweep.engine import (
    OnResult,
    Progress,
    SweepReport,
    run_sweep,
    run_sweeps,
)
from tdarc_hil.studies.sweep.kinds import (
    CONTROLLERS,
    EMULATOR_PARAMS,
    PAPER_PARAMS,
    WINDOWS,
    ParamSpec,
    emulator_inputs,
    execute,
    expand,
    failed_record,
    load_spec,
    read_files,
    spec_of_rows,
    window_columns,
    window_metrics,
)
from tdarc_hil.studies.sweep.spec import (
    DEFAULT_METRIC_GROUPS,
    KINDS,
    MAX_RUNS,
    METRIC_GROUPS,
    RESULTS_CSV,
    RESULTS_JSONL,
    SWEEP_JSON,
    Axis,
    Draw,
    Params,
    PlotSpec,
    Record,
    Run,
    Scalar,
    SweepSpec,
    draw_samples,
    param_name,
    parse_draws,
    read_spec,
    run_key,
    scalar,
)
from tdarc_hil.studies.sweep.store import (
    ResultStore,
)

__all__ = [
    "CONTROLLERS",
    "DEFAULT_METRIC_GROUPS",
    "EMULATOR_PARAMS",
    "KINDS",
    "MAX_RUNS",
    "METRIC_GROUPS",
    "PAPER_PARAMS",
    "RESULTS_CSV",
    "RESULTS_JSONL",
    "SWEEP_JSON",
    "WINDOWS",
    "Axis",
    "Draw",
    "OnResult",
    "ParamSpec",
    "Params",
    "PlotSpec",
    "Progress",
    "Record",
    "ResultStore",
    "Run",
    "Scalar",
    "SweepReport",
    "SweepSpec",
    "draw_samples",
    "emulator_inputs",
    "execute",
    "expand",
    "failed_record",
    "load_spec",
    "param_name",
    "parse_draws",
    "read_files",
    "read_spec",
    "run_key",
    "run_sweep",
    "run_sweeps",
    "scalar",
    "spec_of_rows",
    "window_columns",
    "window_metrics",
]
