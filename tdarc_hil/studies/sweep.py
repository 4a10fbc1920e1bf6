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
(:mod:`tdarc_hil.studies.sweep_dask`): a ``LocalCluster`` by default, or an existing scheduler.

Errors: :class:`SweepError` (a :class:`~tdarc_hil.base.errors.ConfigError`) for a bad spec, a bad
output folder or an unreachable cluster; a run's own failure is a record, not an exception.
"""

from __future__ import annotations

import contextlib
import csv
import dataclasses
import hashlib
import importlib
import itertools
import json
import logging
import math
import os
import re
import socket
import time
import traceback
import warnings
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TextIO

import numpy as np

from tdarc_hil import __version__
from tdarc_hil.base.errors import ConfigError, SweepError
from tdarc_hil.base.inputs import Table, did_you_mean, fmt_value
from tdarc_hil.model.config import read_toml
from tdarc_hil.model.params import ControllerKind

log = logging.getLogger(__name__)

Scalar = bool | int | float | str
Params = dict[str, Scalar]
Record = dict[str, Any]

#: Metric groups a spec may keep; :data:`DEFAULT_METRIC_GROUPS` when it names none.
METRIC_GROUPS = ("error", "torque", "gains", "divergence", "windows", "phases")
#: The groups a spec gets when it names none (``windows`` is asked for: the fair study's).
DEFAULT_METRIC_GROUPS = ("error", "torque", "gains", "divergence")
#: Largest number of runs one spec may expand to.
MAX_RUNS = 1_000_000
#: Kinds of run.
KINDS = ("paper", "emulator", "function")

RESULTS_JSONL = "results.jsonl"
RESULTS_CSV = "results.csv"
SWEEP_JSON = "sweep.json"

_NAME_RE = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]*")
_PARAM_RE = re.compile(r"[A-Za-z_][A-Za-z0-9_]*(\.[A-Za-z0-9_]+)*")


# --- parameters of the run kinds -------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class ParamSpec:
    """One parameter of a run kind: its type, range and default (``None``: none)."""

    type: type
    default: Scalar | None = None
    gt: float | None = None
    ge: float | None = None
    le: float | None = None
    choices: tuple[str, ...] = ()
    doc: str = ""

    def check(self, where: str, name: str, value: object) -> Scalar:
        """The value converted to the parameter's type; SweepError naming it otherwise.

        Read by the strict reader of every input (:class:`~tdarc_hil.base.inputs.Table`),
        so the message is theirs: ``<where>: <name> = <value>: <problem with the limit>``.
        """
        sec = Table({name: value}, where)
        try:
            if self.type is float:
                return sec.number(name, gt=self.gt, ge=self.ge, le=self.le)
            if self.type is int:
                lo = (math.floor(self.gt) + 1 if self.gt is not None
                      else None if self.ge is None else math.ceil(self.ge))
                return sec.integer(name, ge=lo,
                                   le=None if self.le is None else math.floor(self.le))
            if self.type is str:
                return sec.one_of(name, self.choices) if self.choices else sec.string(name)
            return sec.boolean(name)
        except SweepError:
            raise
        except ConfigError as err:
            raise SweepError(str(err)) from err


#: The control laws a run may name (``controller``), the config's names.
CONTROLLERS = tuple(k.value for k in ControllerKind)

#: The academic example's parameters (:func:`tdarc_hil.studies.paper.simulate`), defaults as in
#: ``tdarc-hil paper run`` and Section V-A.
PAPER_PARAMS: dict[str, ParamSpec] = {
    "controller": ParamSpec(str, "tdarc", choices=CONTROLLERS, doc="control law"),
    "kp": ParamSpec(float, 4.0, gt=0.0, doc="KP"),
    "kd": ParamSpec(float, 4.0, gt=0.0, doc="KD"),
    "L": ParamSpec(float, 0.001, gt=0.0, le=1.0, doc="sampling period = delay L, s"),
    "b": ParamSpec(float, 1.0, ge=0.0, doc="coefficient b of system (12)"),
    "T": ParamSpec(float, 10.0, gt=0.0, le=600.0, doc="simulated time, s"),
    "gamma": ParamSpec(float, 20.0, gt=0.0, doc="gamma0 = gamma1"),
    "eps": ParamSpec(float, 0.1, gt=0.0, doc="eps of sig(s, eps)"),
    "alpha": ParamSpec(float, 1.0, gt=0.0, doc="alpha"),
    "beta_init": ParamSpec(float, 0.01, ge=0.0, doc="beta0_hat(0) = beta1_hat(0) = c(0)"),
    "beta_lower": ParamSpec(float, 1e-4, ge=0.0, doc="lower bounds of the gains"),
    "substeps": ParamSpec(int, None, ge=1, le=10_000,
                          doc="RK4 steps per sample (default: <= 0.5 ms)"),
}

#: The emulator run's own parameters; besides these, ``TABLE.KEY`` overrides a key of the
#: robot config (``controller.kp``, ``plant.encoder_noise_rad``...) and ``scenario.TABLE.KEY``
#: one of the scenario (array items by index: ``scenario.phases.0.payload``).
EMULATOR_PARAMS: dict[str, ParamSpec] = {
    "controller": ParamSpec(str, None, choices=CONTROLLERS,
                            doc="control law of every leg (default: the config's)"),
    "config": ParamSpec(str, "ccub.toml", doc="robot config: a path, or a shipped file name"),
    "scenario": ParamSpec(str, "s1-slow", doc="scenario: a shipped name or a path"),
    "seconds": ParamSpec(float, None, gt=0.0, le=3600.0,
                         doc="simulated seconds (default: the scenario's duration; at most an"
                             " hour: a run keeps every cycle in memory)"),
    "seed": ParamSpec(int, 0, ge=0, doc="seed of the emulator (encoder noise, fault draws)"),
    "bandwidth_rad_s": ParamSpec(float, None, gt=0.0, le=500.0,
                                 doc="natural frequency wn of the error dynamics: KP = wn^2,"
                                     " KD = 2 zeta wn (default: the config's KP, KD)"),
    "damping": ParamSpec(float, None, gt=0.0, le=10.0,
                         doc="damping ratio zeta with bandwidth_rad_s (default 1)"),
    "transient_s": ParamSpec(float, None, gt=0.0, le=86_400.0,
                             doc="metrics group windows: the first window, from the start"
                                 " (default 30)"),
    "steady_s": ParamSpec(float, None, gt=0.0, le=86_400.0,
                          doc="metrics group windows: the last window, up to the end"
                              " (default 60)"),
}


# --- the spec --------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class Axis:
    """One axis of the grid: the parameters it sets and its values."""

    params: tuple[str, ...]
    values: tuple[Scalar, ...]
    scale: str = "linear"


@dataclass(frozen=True, slots=True)
class Draw:
    """One randomly drawn parameter: distribution name and its arguments."""

    param: str
    distribution: str
    args: tuple[Scalar, ...]


@dataclass(frozen=True, slots=True)
class PlotSpec:
    """One plot of the sweep's results (see :mod:`tdarc_hil.studies.sweep_plots`)."""

    kind: str  # "map" or "distribution"
    name: str
    title: str
    x: str = ""
    y: str = ""
    panels: str = ""
    metric: str = ""
    by: str = ""
    marks: tuple[tuple[float, float, str, str], ...] = ()  # x, y, label, panel ("" = all)


@dataclass(frozen=True, slots=True)
class Run:
    """One run: its position in the spec, its parameters and key."""

    index: int
    key: str
    params: Params


@dataclass(frozen=True)
class SweepSpec:
    """A validated sweep spec (:func:`load_spec`) and its expanded runs."""

    source: str
    name: str
    kind: str
    description: str
    metrics: tuple[str, ...]
    fixed: Params
    axes: tuple[Axis, ...]
    samples: int
    random_seed: int
    draws: tuple[Draw, ...]
    plots: tuple[PlotSpec, ...]
    function: str = ""
    #: Per run kind: what the workers need besides the parameters (parsed config files).
    context: dict[str, Any] = field(default_factory=dict)
    runs: tuple[Run, ...] = ()
    #: The parameter names in column order: axes, draws, then the fixed and default ones.
    param_names: tuple[str, ...] = ()
    #: The metric columns of results.csv.
    metric_columns: tuple[str, ...] = ()

    def as_dict(self) -> dict[str, Any]:
        """The spec as JSON (for sweep.json)."""
        return {
            "source": self.source, "name": self.name, "kind": self.kind,
            "description": self.description, "metrics": list(self.metrics),
            "function": self.function or None, "fixed": self.fixed,
            "axes": [{"params": list(a.params), "values": list(a.values), "scale": a.scale}
                     for a in self.axes],
            "random": {"samples": self.samples, "seed": self.random_seed,
                       "params": {d.param: {d.distribution: list(d.args)} for d in self.draws}},
            "runs": len(self.runs),
        }


def scalar(where: str, value: object) -> Scalar:
    if isinstance(value, bool | int | str):
        return value
    if isinstance(value, float):
        if not math.isfinite(value):
            raise SweepError(f"{where} = {fmt_value(value)}: must be finite")
        return value
    raise SweepError(f"{where} = {fmt_value(value)}: must be a number, a string or a boolean")


def param_name(where: str, name: object) -> str:
    if not isinstance(name, str) or not _PARAM_RE.fullmatch(name):
        raise SweepError(f"{where} = {fmt_value(name)}: not a parameter name (letters,"
                         " digits, _, dotted for config keys)")
    return name


def _opt_string(sec: Table, key: str) -> str:
    """An optional string key: "" when absent."""
    return sec.string(key) if sec.get(key, None) is not None else ""


def _keys(sec: Table, key: str) -> list[str]:
    """The keys of the sub-table ``key`` (empty if absent)."""
    return sec.table(key, {}).keys()


def _axis(sec: Table) -> Axis:  # noqa: PLR0912 - one form after another
    if sec.has("param") == sec.has("params"):
        raise SweepError(f"{sec.file}: {sec.prefix} needs exactly one of param or params")
    if sec.has("param"):
        names: tuple[str, ...] = (param_name(sec.where("param"), sec.string("param")),)
    else:
        raw = sec.get("params", None)
        if not isinstance(raw, list) or not raw:
            raise sec.error("params", "must be a non-empty list of parameter names")
        names = tuple(param_name(sec.where("params"), n) for n in raw)
        if len(set(names)) != len(names):
            raise sec.error("params", "names a parameter twice")
    forms = [k for k in ("values", "start", "range") if sec.has(k)]
    if len(forms) != 1:
        raise SweepError(f"{sec.file}: {sec.prefix} needs exactly one of values, start/stop/num"
                         f" or range (has {', '.join(forms) or 'none'})")
    scale = "linear"
    if forms[0] == "values":
        raw_values = sec.get("values", None)
        if not isinstance(raw_values, list) or not raw_values:
            raise sec.error("values", "must be a non-empty list")
        values = tuple(scalar(f"{sec.file}: {sec.where('values')}[{i}]", v)
                       for i, v in enumerate(raw_values))
    elif forms[0] == "start":
        start = sec.number("start")
        stop = sec.number("stop")
        num = sec.integer("num", ge=1, le=100_000)
        scale = sec.string("scale", "linear")
        if scale == "linear":
            grid = np.linspace(start, stop, num)
        elif scale == "log":
            if not (start > 0 and stop > 0):
                raise sec.error("scale", f"needs start and stop > 0 (start = {start:g},"
                                f" stop = {stop:g})")
            grid = np.geomspace(start, stop, num)
        else:
            raise sec.error("scale", "must be one of linear, log")
        # 12 significant digits: the same values (and keys) whatever numpy's last bits do
        values = tuple(float(f"{v:.12g}") for v in grid)
    else:
        rng = sec.get("range", None)
        if (not isinstance(rng, list) or len(rng) != 2
                or not all(isinstance(v, int) and not isinstance(v, bool) for v in rng)
                or rng[1] <= rng[0]):
            raise sec.error("range", "must be [first, stop] integers with stop >"
                            " first (stop excluded)")
        if rng[1] - rng[0] > MAX_RUNS:  # counted before anything is built
            raise sec.error("range", f"holds {rng[1] - rng[0]} values, more than the"
                            f" {MAX_RUNS} runs a sweep may have")
        values = tuple(range(rng[0], rng[1]))
    if len(set(values)) != len(values):
        raise SweepError(f"{sec.file}: {sec.prefix} repeats a value: {list(values)!r}")
    sec.done()
    return Axis(names, values, scale)


_DISTRIBUTIONS = ("uniform", "loguniform", "normal", "integers", "choice")


def _draws(sec: Table) -> tuple[int, int, tuple[Draw, ...]]:
    samples = sec.integer("samples", ge=1, le=MAX_RUNS)
    seed = sec.integer("seed", ge=0)
    draws = parse_draws(sec, "params")
    if not draws:
        raise SweepError(f"{sec.file}: random.params names no parameter")
    sec.done()
    return samples, seed, draws


def parse_draws(sec: Table, key: str) -> tuple[Draw, ...]:
    """The distributions of the table ``key`` of ``sec`` (``name = { uniform = [lo, hi] }``
    and so on, :data:`_DISTRIBUTIONS`), each checked; in parameter-name order."""
    names = sorted(_keys(sec, key))
    params = sec.table(key)
    draws = []
    for name in names:
        param_name(f"{sec.file}: {params.where(name)}", name)
        spec = params.get(name, None)
        where = f"{sec.file}: {params.where(name)}"
        if not isinstance(spec, dict) or len(spec) != 1:
            raise SweepError(f"{where} = {fmt_value(spec)}: must be one distribution, e.g."
                             " { uniform = [0.0, 1.0] }")
        (dist, args), = spec.items()
        if dist not in _DISTRIBUTIONS:
            raise SweepError(f"{where}: distribution {dist!r} is not one of"
                             f" {', '.join(_DISTRIBUTIONS)}")
        if not isinstance(args, list) or not args:
            raise SweepError(f"{where}.{dist} = {fmt_value(args)}: must be a list")
        vals = tuple(scalar(f"{where}.{dist}", a) for a in args)
        if dist != "choice":
            if len(vals) != 2 or not all(isinstance(v, int | float) and not isinstance(v, bool)
                                         for v in vals):
                raise SweepError(f"{where}.{dist} = {fmt_value(args)}: must be two numbers")
            lo, hi = float(vals[0]), float(vals[1])
            if dist == "normal" and not hi > 0:
                raise SweepError(f"{where}.normal = {fmt_value(args)}: the standard deviation"
                                 " must be > 0")
            if dist != "normal" and not hi > lo:
                raise SweepError(f"{where}.{dist} = {fmt_value(args)}: high must be > low")
            if dist == "loguniform" and not lo > 0:
                raise SweepError(f"{where}.loguniform = {fmt_value(args)}: low must be > 0")
            if dist == "integers" and not all(isinstance(v, int) for v in vals):
                raise SweepError(f"{where}.integers = {fmt_value(args)}: must be two integers"
                                 " (high included)")
        draws.append(Draw(name, dist, vals))
    params.done()
    return tuple(draws)


def draw_samples(samples: int, seed: int, draws: Sequence[Draw]) -> list[Params]:
    """The random parameter sets: sample by sample, parameters in name order, one generator."""
    rng = np.random.default_rng(seed)
    out: list[Params] = []
    for _ in range(samples):
        row: Params = {}
        for d in draws:
            a = d.args
            if d.distribution == "uniform":
                row[d.param] = float(rng.uniform(float(a[0]), float(a[1])))
            elif d.distribution == "loguniform":
                row[d.param] = float(math.exp(rng.uniform(math.log(float(a[0])),
                                                          math.log(float(a[1])))))
            elif d.distribution == "normal":
                row[d.param] = float(rng.normal(float(a[0]), float(a[1])))
            elif d.distribution == "integers":
                row[d.param] = int(rng.integers(int(a[0]), int(a[1]), endpoint=True))
            else:
                row[d.param] = a[int(rng.integers(0, len(a)))]
        out.append(row)
    return out


def _plot(sec: Table, index: int) -> PlotSpec:
    kind = sec.string("kind")
    if kind == "map":
        x, y = sec.string("x"), sec.string("y")
        panels = _opt_string(sec, "panels")
        metric = _opt_string(sec, "metric")
        marks = []
        raw_marks = sec.get("marks", [])
        if not isinstance(raw_marks, list):
            raise sec.error("marks", "must be a list of { x, y, label }")
        for i, m in enumerate(raw_marks):
            ms = Table(m, sec.file, f"{sec.where('marks')}[{i}]")
            marks.append((ms.number("x"), ms.number("y"), ms.string("label"),
                          str(scalar(ms.where("panel"), ms.get("panel", "")))))
            ms.done()
        p = PlotSpec("map", sec.string("name", f"map-{y}-vs-{x}"),
                     _opt_string(sec, "title"), x=x, y=y, panels=panels, metric=metric,
                     marks=tuple(marks))
    elif kind == "distribution":
        metric = sec.string("metric")
        p = PlotSpec("distribution", sec.string("name", f"dist-{metric}"),
                     _opt_string(sec, "title"), metric=metric, by=_opt_string(sec, "by"),
                     panels=_opt_string(sec, "panels"))
    else:
        raise sec.error("kind", "must be one of map, distribution")
    if not _NAME_RE.fullmatch(p.name):
        raise sec.error("name", "must be a file name (letters, digits, . _ -)")
    sec.done()
    return p


def load_spec(path: str | Path) -> SweepSpec:
    """Read, validate and expand a sweep spec; SweepError naming file, key and value."""
    try:
        return _load_spec(path)
    except SweepError:
        raise
    except ConfigError as err:
        raise SweepError(str(err)) from err


def _load_spec(path: str | Path) -> SweepSpec:  # noqa: PLR0912 - one key after another
    source = str(path)
    data = read_toml(path)
    top = Table(data, source)
    sw = top.table("sweep")
    name = sw.string("name")
    if not _NAME_RE.fullmatch(name):
        raise sw.error("name", "must be a folder name (letters, digits, . _ -)")
    kind = sw.string("kind")
    if kind not in KINDS:
        raise sw.error("kind", f"must be one of {', '.join(KINDS)}",
                       did_you_mean(kind, KINDS, list_known=False))
    description = _opt_string(sw, "description")
    function = _opt_string(sw, "function") if kind == "function" else ""
    if kind == "function" and not re.fullmatch(r"[\w.]+:\w+", function):
        raise sw.error("function", "must be 'package.module:function'")
    raw_metrics = sw.get("metrics", list(DEFAULT_METRIC_GROUPS) if kind != "function"
                         else None)
    if not isinstance(raw_metrics, list) or not raw_metrics or not all(
            isinstance(m, str) for m in raw_metrics):
        raise sw.error("metrics", "must be a non-empty list of names"
                       + (" (the values the function returns)" if kind == "function" else ""))
    if kind != "function":
        for m in raw_metrics:
            if m not in METRIC_GROUPS:
                raise sw.error("metrics", f"{m!r} is not one of"
                               f" {', '.join(METRIC_GROUPS)}")
    metrics = tuple(raw_metrics)
    sw.done()

    fixed_keys = _keys(top, "fixed")
    fixed_sec = top.table("fixed", {})
    fixed: Params = {}
    for key in fixed_keys:
        param_name(f"{source}: fixed.{key}", key)
        fixed[key] = scalar(f"{source}: fixed.{key}", fixed_sec.get(key, None))
    fixed_sec.done()

    axes = tuple(_axis(s) for s in top.tables("axes")) if top.has("axes") else ()
    samples, rseed, draws = (_draws(top.table("random")) if top.has("random")
                             else (1, 0, ()))
    plots = (tuple(_plot(s, i) for i, s in enumerate(top.tables("plots")))
             if top.has("plots") else ())
    top.done()

    owners: dict[str, str] = dict.fromkeys(fixed, "fixed")
    for i, ax in enumerate(axes):
        for p in ax.params:
            if p in owners:
                raise SweepError(f"{source}: axes[{i}] sets {p!r}, which {owners[p]} sets too")
            owners[p] = f"axes[{i}]"
    for d in draws:
        if d.param in owners:
            raise SweepError(f"{source}: random.params.{d.param} is set by {owners[d.param]}"
                             " too")
        owners[d.param] = "random"
    count = math.prod(len(a.values) for a in axes) * samples
    if count > MAX_RUNS:
        raise SweepError(f"{source}: the spec expands to {count} runs, more than {MAX_RUNS}")
    spec = SweepSpec(source, name, kind, description, metrics, fixed, axes, samples, rseed,
                     draws, plots, function)
    return _expand(spec)


def spec_of_rows(source: str, name: str, kind: str, rows: Sequence[Params], *,
                 metrics: Sequence[str] = DEFAULT_METRIC_GROUPS,
                 description: str = "",
                 files: Mapping[str, dict[str, Any]] | None = None) -> SweepSpec:
    """A sweep of the given runs (each a parameter set) instead of a grid: what a study that
    chooses its runs itself (``tdarc-hil tune``) hands the engine. ``source`` stands for the
    spec file (relative config paths, error messages). Validated and keyed as a grid's runs,
    so such a sweep resumes in its folder like any other. ``files``: the emulator's config and
    scenario files as already read (:func:`read_files`), so that every sweep of a study runs
    on the files as they were when it began, whatever is edited meanwhile."""
    names = list(dict.fromkeys(k for row in rows for k in row))
    axes = tuple(Axis((n,), tuple(dict.fromkeys(row[n] for row in rows if n in row)))
                 for n in names)
    for m in metrics:
        if m not in METRIC_GROUPS:
            raise SweepError(f"{source}: metrics {m!r} is not one of {', '.join(METRIC_GROUPS)}")
    if len(rows) > MAX_RUNS:
        raise SweepError(f"{source}: {len(rows)} runs, more than {MAX_RUNS}")
    spec = SweepSpec(source, name, kind, description, tuple(metrics), {}, axes, 1, 0, (), (),
                     context={"files": dict(files)} if files is not None else {})
    return _expand(spec, [dict(row) for row in rows])


def _expand(spec: SweepSpec, rows: Sequence[Params] | None = None) -> SweepSpec:
    """Fill in the runs, their keys, the context the workers need and the CSV columns (of the
    grid, or of the given ``rows``)."""
    grid_rows = list(rows) if rows is not None else [
        dict(zip(itertools.chain.from_iterable(a.params for a in spec.axes),
                 itertools.chain.from_iterable((v,) * len(a.params)
                                               for a, v in zip(spec.axes, combo, strict=True)),
                 strict=True))
        for combo in itertools.product(*(a.values for a in spec.axes))]
    draws = draw_samples(spec.samples, spec.random_seed, spec.draws) if spec.draws else [{}]
    kind = _KIND_IMPLS[spec.kind]
    context, fill = kind.prepare(spec)
    runs: list[Run] = []
    seen: dict[str, int] = {}
    for row in grid_rows:
        for sample in draws:
            params = fill({**spec.fixed, **row, **sample})
            key = run_key(spec.kind, params, kind.key_context(params, context),
                          spec.function)
            if key in seen:
                continue  # the same parameters twice (a repeated draw): one run
            seen[key] = len(runs)
            runs.append(Run(len(runs), key, params))
    if not runs:
        raise SweepError(f"{spec.source}: the spec expands to no run")
    varied = [p for a in spec.axes for p in a.params] + [d.param for d in spec.draws]
    rest = sorted({k for r in runs for k in r.params} - set(varied))
    names = tuple(varied + rest)
    columns = kind.columns(spec, context, runs)
    return dataclasses.replace(spec, context=context, runs=tuple(runs), param_names=names,
                               metric_columns=tuple(columns))


def _canonical(obj: object) -> str:
    """A stable text of ``obj`` to hash (config files may hold inf, as TOML allows)."""
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), default=str)


def run_key(kind: str, params: Mapping[str, Scalar], context: Mapping[str, Any],
            function: str = "") -> str:
    """The run's identity: a digest of its kind, parameters and worker context."""
    h = hashlib.sha256(_canonical({"kind": kind, "function": function, "params": params,
                                   "context": context}).encode())
    return h.hexdigest()[:20]


# --- the run kinds: preparing (client side) and executing (worker side) -----------------------


class _Kind:
    """What a run kind does on the client (prepare, columns) and on a worker (run)."""

    def prepare(self, spec: SweepSpec) -> tuple[dict[str, Any], Callable[[Params], Params]]:
        raise NotImplementedError

    def columns(self, spec: SweepSpec, context: Mapping[str, Any],
                runs: Sequence[Run]) -> list[str]:
        raise NotImplementedError

    def key_context(self, params: Params, context: Mapping[str, Any]) -> dict[str, Any]:
        """What besides the parameters decides a run's result (part of its key)."""
        return {}

    def run(self, params: Params, context: Mapping[str, Any], groups: Sequence[str],
            function: str) -> dict[str, Scalar | None]:
        raise NotImplementedError


def _check_params(spec: SweepSpec, table: Mapping[str, ParamSpec],
                  allow_dotted: bool) -> Callable[[Params], Params]:
    where = spec.source
    for name in [*spec.fixed, *(p for a in spec.axes for p in a.params),
                 *(d.param for d in spec.draws)]:
        if name in table or (allow_dotted and "." in name):
            continue
        known = ", ".join(table) + (", or TABLE.KEY of the robot config, scenario.TABLE.KEY"
                                    " of the scenario" if allow_dotted else "")
        close = did_you_mean(name, list(table), list_known=False)
        raise SweepError(f"{where}: {spec.kind} runs have no parameter {name!r}"
                         + (f"; {close}" if close else f" (known: {known})"))

    def fill(params: Params) -> Params:
        out: Params = {}
        for name, ps in table.items():
            if name in params:
                out[name] = ps.check(where, name, params[name])
            elif ps.default is not None:
                out[name] = ps.default
        for name, value in params.items():
            if name not in table:
                out[name] = value
        return out

    return fill


#: A paper run's limits, checked from its parameters before it runs: the samples it keeps in
#: memory (7 float64 per sample: 10 M samples are 560 MB) and its RK4 steps (its time).
MAX_PAPER_SAMPLES = 10_000_000
MAX_PAPER_RK4_STEPS = 1_000_000_000


class _PaperKind(_Kind):
    def prepare(self, spec: SweepSpec) -> tuple[dict[str, Any], Callable[[Params], Params]]:
        from tdarc_hil.studies.paper import MAX_STEP_S

        check = _check_params(spec, PAPER_PARAMS, allow_dotted=False)

        def fill(params: Params) -> Params:
            p = check(params)
            L, T = float(p["L"]), float(p["T"])
            samples = round(T / L)
            sub = p.get("substeps")
            substeps = int(sub) if sub is not None else max(1, math.ceil(L / MAX_STEP_S - 1e-9))
            if samples > MAX_PAPER_SAMPLES:
                raise SweepError(
                    f"{spec.source}: run {_short(p)}: T / L = {samples} samples, more than"
                    f" {MAX_PAPER_SAMPLES} ({samples * 56 / 2**30:.2f} GiB kept in memory):"
                    " raise L or lower T")
            if samples * substeps > MAX_PAPER_RK4_STEPS:
                raise SweepError(
                    f"{spec.source}: run {_short(p)}: {samples} samples x {substeps} substeps"
                    f" = {samples * substeps} RK4 steps, more than {MAX_PAPER_RK4_STEPS}:"
                    " lower substeps or T")
            return p

        return {}, fill

    def columns(self, spec: SweepSpec, context: Mapping[str, Any],
                runs: Sequence[Run]) -> list[str]:
        cols: list[str] = []
        if "divergence" in spec.metrics:
            cols += ["diverged", "t_diverged_s", "steps"]
        if "error" in spec.metrics:
            cols += ["rms_error_rad", "max_abs_error_rad"]
        if "torque" in spec.metrics:
            cols += ["rms_tau"]
        if "gains" in spec.metrics:
            cols += ["max_c", "max_beta0_hat", "max_beta1_hat"]
        return cols

    def run(self, params: Params, context: Mapping[str, Any], groups: Sequence[str],
            function: str) -> dict[str, Scalar | None]:
        from tdarc_hil.studies import paper

        a = paper.AdaptiveSettings(
            gamma=(float(params["gamma"]),) * 2, eps=float(params["eps"]),
            alpha=float(params["alpha"]), beta_init=(float(params["beta_init"]),) * 2,
            beta_lower=(float(params["beta_lower"]),) * 2)
        substeps = params.get("substeps")
        r = paper.simulate(str(params["controller"]), kp=float(params["kp"]),
                           kd=float(params["kd"]), L=float(params["L"]), b=float(params["b"]),
                           T=float(params["T"]),
                           substeps=None if substeps is None else int(substeps), adaptive=a)
        out: dict[str, Scalar | None] = {}
        if "divergence" in groups:
            out["diverged"] = not r.bounded
            out["t_diverged_s"] = float(r.t[-1]) if not r.bounded and r.t.size else None
            out["steps"] = r.steps
        if "error" in groups:
            out["rms_error_rad"] = _finite_or_none(r.rms_error)
            out["max_abs_error_rad"] = _finite_or_none(r.max_abs_error)
        if "torque" in groups:
            tau = r.tau[np.isfinite(r.tau)]
            with np.errstate(over="ignore"):
                out["rms_tau"] = (_finite_or_none(float(np.sqrt(np.mean(tau**2))))
                                  if tau.size else None)
        if "gains" in groups:
            kind = r.controller
            c = r.c[np.isfinite(r.c)]
            out["max_c"] = float(c.max()) if kind != "tdc" and c.size else None
            beta = r.beta[np.all(np.isfinite(r.beta), axis=1)]
            tdarc = kind == "tdarc" and beta.size > 0
            out["max_beta0_hat"] = float(beta[:, 0].max()) if tdarc else None
            out["max_beta1_hat"] = float(beta[:, 1].max()) if tdarc else None
        return out


def _finite_or_none(v: float) -> float | None:
    return float(v) if math.isfinite(v) else None


def _set_path(data: dict[str, Any], path: Sequence[str], value: Scalar, where: str) -> None:
    """Set ``data[a][b]...`` (list items by index) to ``value``; the key must exist."""
    node: Any = data
    for i, part in enumerate(path):
        last = i == len(path) - 1
        if isinstance(node, list):
            if not part.isdigit() or int(part) >= len(node):
                raise SweepError(f"{where}: {'.'.join(path[:i + 1])}: no item {part!r}"
                                 f" (the array has {len(node)})")
            if last:
                node[int(part)] = value
            else:
                node = node[int(part)]
        elif isinstance(node, dict):
            if last:
                node[part] = value  # a new key is checked by the strict loader
            else:
                if part not in node:
                    node[part] = {}
                node = node[part]
        else:
            raise SweepError(f"{where}: {'.'.join(path[:i])} is a value, not a table")


def _read_file(source: str, name: str, folder: str | None) -> dict[str, Any]:
    """One file of an emulator sweep, its path and content: the robot config (``folder``
    None: a path relative to the spec's folder or as given, or a shipped name) or a scenario
    (a shipped name in ``folder`` or a path)."""
    from tdarc_hil.base.resources import config_path, resolve_named

    if folder is None:
        p = Path(name)
        if not p.is_file() and (Path(source).parent / p).is_file():
            p = Path(source).parent / p
        path = p if p.is_file() else config_path(name)
    else:
        path = resolve_named(name, folder)
    return {"path": str(path), "data": read_toml(path)}


def read_files(source: str, config: str, scenarios: Sequence[str]) -> dict[str, dict[str, Any]]:
    """The robot config and the scenarios as an emulator sweep reads them: name -> path and
    content (a study reads them once, :func:`spec_of_rows`)."""
    return {config: _read_file(source, config, None),
            **{name: _read_file(source, name, "scenarios") for name in scenarios}}


def emulator_inputs(params: Mapping[str, Scalar], context: Mapping[str, Any],
                     where: str = "emulator run") -> tuple[Any, Any, float]:
    """The robot config, scenario and simulated seconds of one emulator run."""
    import copy

    from tdarc_hil.model.config import robot_from_dict
    from tdarc_hil.model.params import ControllerKind
    from tdarc_hil.model.scenario import Scenario

    files = context["files"]
    robot = copy.deepcopy(files[str(params["config"])]["data"])
    scen = copy.deepcopy(files[str(params["scenario"])]["data"])
    for name, value in params.items():
        if "." not in name:
            continue
        parts = name.split(".")
        if parts[0] == "scenario":
            _set_path(scen, parts[1:], value, where)
        else:
            _set_path(robot, parts, value, where)
    if params.get("bandwidth_rad_s") is not None:
        # the natural frequency and damping of the nominal error dynamics (the paper's
        # "Selection of Various Design Parameters"): KP = wn^2, KD = 2 zeta wn
        wn, zeta = float(params["bandwidth_rad_s"]), float(params.get("damping") or 1.0)
        ctl = robot.setdefault("controller", {})
        ctl["kp"], ctl["kd"] = wn * wn, 2.0 * zeta * wn
    cfg = robot_from_dict(robot, files[str(params["config"])]["path"])
    if params.get("controller") is not None:
        cfg = cfg.with_controller(ControllerKind(str(params["controller"])))
    scenario = Scenario.from_dict(scen, source=files[str(params["scenario"])]["path"],
                                  joints=cfg.joint_table,
                                  q_min_rad=[j.q_min_rad for j in cfg.joints],
                                  q_max_rad=[j.q_max_rad for j in cfg.joints])
    seconds = float(params["seconds"]) if "seconds" in params else scenario.duration_s
    return cfg, scenario, seconds


class _EmulatorKind(_Kind):
    def prepare(self, spec: SweepSpec) -> tuple[dict[str, Any], Callable[[Params], Params]]:
        check = _check_params(spec, EMULATOR_PARAMS, allow_dotted=True)
        files: dict[str, dict[str, Any]] = dict(spec.context.get("files", {}))

        def load(name: str, folder: str | None) -> None:
            if name in files:
                return
            try:
                files[name] = _read_file(spec.source, name, folder)
            except ConfigError as err:
                raise SweepError(f"{spec.source}: {err}") from err

        def fill(params: Params) -> Params:
            p = check(params)
            load(str(p["config"]), None)
            load(str(p["scenario"]), "scenarios")
            ctx = {"files": files}
            try:
                cfg, _, seconds = emulator_inputs(p, ctx, spec.source)
            except ConfigError as err:
                raise SweepError(f"{spec.source}: run {_short(p)}: {err}") from err
            p["controller"] = sorted({leg.controller.value for leg in cfg.legs})[0] if (
                p.get("controller") is None) else p["controller"]
            p["seconds"] = seconds
            return p

        # The context is filled while the runs are expanded (the files the runs name).
        return {"files": files}, fill

    def key_context(self, params: Params, context: Mapping[str, Any]) -> dict[str, Any]:
        files = context["files"]
        return {what: hashlib.sha256(_canonical(files[str(params[what])]["data"]).encode())
                .hexdigest()[:20] for what in ("config", "scenario")}

    def columns(self, spec: SweepSpec, context: Mapping[str, Any],
                runs: Sequence[Run]) -> list[str]:
        cfg, _, _ = emulator_inputs(runs[0].params, context, spec.source)
        cols: list[str] = []
        if "divergence" in spec.metrics:
            cols += ["diverged", "t_diverged_s", "fault", "cycles"]
        for j in cfg.joints:
            if "error" in spec.metrics:
                cols += [f"{j.name}.rms_error_deg", f"{j.name}.max_abs_error_deg"]
            if "torque" in spec.metrics:
                cols += [f"{j.name}.rms_tau_nm"]
        if "gains" in spec.metrics:
            for leg in cfg.legs:
                cols += [f"{leg.name}.max_c", f"{leg.name}.max_beta0_hat",
                         f"{leg.name}.max_beta1_hat"]
        if "windows" in spec.metrics:
            cols += window_columns(cfg)
        if "phases" in spec.metrics:
            _, scenario, _ = emulator_inputs(runs[0].params, context, spec.source)
            cols += [f"{j.name}.{ph.name}.{m}" for ph in scenario.phases for j in cfg.joints
                     for m in ("rms_error_deg", "rms_tau_nm")]
        return cols

    def run(self, params: Params, context: Mapping[str, Any], groups: Sequence[str],
            function: str) -> dict[str, Scalar | None]:
        from tdarc_hil.analysis.record import joint_metrics
        from tdarc_hil.control.kernel import GAIN_NAMES
        from tdarc_hil.loop.daemon import DaemonState
        from tdarc_hil.service.inprocess import run_in_process

        cfg, scenario, seconds = emulator_inputs(params, context)
        result = run_in_process(cfg, scenario, seconds, seed=int(params["seed"]))
        rec, d = result.recorder, result.daemon
        out: dict[str, Scalar | None] = {}
        if "divergence" in groups:
            first = d.faults[0] if d.faults else None
            out["diverged"] = first is not None
            out["t_diverged_s"] = None if first is None else first.t_ns * 1e-9
            out["fault"] = None if first is None else f"{first.reason.name}: {first.message}"
            out["cycles"] = d.cycle
        sel = rec.view("state") == DaemonState.RUNNING
        e = rec.view("q_d")[sel] - rec.view("q")[sel]
        tau = rec.view("tau")[sel]
        for col, j in enumerate(cfg.joints):
            m = joint_metrics(e[:, col], tau[:, col])
            if "error" in groups:
                out[f"{j.name}.rms_error_deg"] = _finite_or_none(m.rms_error_deg)
                out[f"{j.name}.max_abs_error_deg"] = _finite_or_none(m.max_abs_error_deg)
            if "torque" in groups:
                out[f"{j.name}.rms_tau_nm"] = _finite_or_none(m.rms_tau_nm)
        if "gains" in groups:
            gains = rec.view("gains")[sel]
            for i, leg in enumerate(cfg.legs):
                kind = leg.controller.value
                for gname in ("c", "beta0_hat", "beta1_hat"):
                    applies = kind == "tdarc" or (kind == "artdc" and gname == "c")
                    g = gains[:, i, GAIN_NAMES.index(gname)] if gains.size else gains
                    out[f"{leg.name}.max_{gname}"] = (
                        _finite_or_none(float(np.max(g))) if applies and g.size else None)
        if "windows" in groups:
            out.update(window_metrics(rec, cfg, float(params.get("transient_s") or 30.0),
                                      float(params.get("steady_s") or 60.0)))
        if "phases" in groups:
            from tdarc_hil.analysis.record import phase_metrics

            names = tuple(j.name for j in cfg.joints)
            for ph in phase_metrics(rec, scenario, joint_names=names):
                for name in names:
                    m = ph.joints[name]
                    out[f"{name}.{ph.name}.rms_error_deg"] = _finite_or_none(m.rms_error_deg)
                    out[f"{name}.{ph.name}.rms_tau_nm"] = _finite_or_none(m.rms_tau_nm)
        return out


#: The windows of the metrics group ``windows``: the first ``transient_s`` of running and the
#: last ``steady_s`` of the run.
WINDOWS = ("transient", "steady")


def window_columns(cfg: Any) -> list[str]:
    """The metric columns of the group ``windows`` for the robot ``cfg``."""
    cols: list[str] = []
    for w in WINDOWS:
        for j in cfg.joints:
            cols += [f"{j.name}.{w}.rms_error_deg", f"{j.name}.{w}.rms_tau_nm",
                     f"{j.name}.{w}.rms_dtau_nm"]
        for leg in cfg.legs:
            cols += [f"{leg.name}.{w}.mean_c", f"{leg.name}.{w}.upper_share",
                     f"{leg.name}.{w}.lower_share"]
    cols += [f"{j.name}.max_abs_dtau_nm" for j in cfg.joints]
    return cols


def window_metrics(rec: Any, cfg: Any, transient_s: float,
                   steady_s: float) -> dict[str, Scalar | None]:
    """Per window (:data:`WINDOWS`) of the RUNNING cycles: per joint the RMS error (deg), the
    RMS torque and the RMS change of the torque from one period to the next (N m: the
    chatter a robust term can cause); per leg the mean switching gain c and the share of
    cycles on which a gain sat on an upper bound (beta_max or c_max) or on a lower bound
    (beta0_hat, or ARTDC's c, at beta_lower); and per joint the largest torque change of the
    whole run. A window the run does not reach is empty (None)."""
    from tdarc_hil.control.kernel import GAIN_NAMES
    from tdarc_hil.loop.daemon import DaemonState

    out: dict[str, Scalar | None] = {}
    running = rec.view("state") == DaemonState.RUNNING
    t = rec.view("t_s").astype(np.float64)
    tau_all = rec.view("tau")
    dtau_all = np.diff(tau_all, axis=0, prepend=tau_all[:1]) if len(tau_all) else tau_all
    # a torque change counts where this cycle and the one before both ran the law
    ran_before = np.concatenate([[False], running[:-1]]) if running.size else running
    t0 = float(t[np.argmax(running)]) if running.any() else math.nan
    t_end = float(t[running][-1]) if running.any() else math.nan
    spans = {"transient": (t0, t0 + transient_s), "steady": (t_end - steady_s, t_end)}
    e_all = rec.view("q_d") - rec.view("q")
    gains = rec.view("gains")
    col = {name: GAIN_NAMES.index(name) for name in ("beta0_hat", "c", "at_upper")}
    for w in WINDOWS:
        lo, hi = spans[w]
        sel = running & (t >= lo) & (t <= hi) if running.any() else running
        both = sel & ran_before
        for i, j in enumerate(cfg.joints):
            e, tau, dtau = e_all[sel, i], tau_all[sel, i], dtau_all[both, i]
            out[f"{j.name}.{w}.rms_error_deg"] = (
                _finite_or_none(float(np.degrees(np.sqrt(np.mean(e * e))))) if e.size else None)
            out[f"{j.name}.{w}.rms_tau_nm"] = (
                _finite_or_none(float(np.sqrt(np.mean(tau * tau)))) if tau.size else None)
            out[f"{j.name}.{w}.rms_dtau_nm"] = (
                _finite_or_none(float(np.sqrt(np.mean(dtau * dtau)))) if dtau.size else None)
        for k, leg in enumerate(cfg.legs):
            g = gains[sel, k, :] if gains.size else gains
            robust = leg.controller.robust
            lower = cfg.controller.beta_lower[0]
            have = robust and g.size > 0
            out[f"{leg.name}.{w}.mean_c"] = (
                _finite_or_none(float(np.mean(g[:, col["c"]]))) if have else None)
            out[f"{leg.name}.{w}.upper_share"] = (
                float(np.mean(g[:, col["at_upper"]] != 0.0)) if have else None)
            out[f"{leg.name}.{w}.lower_share"] = (
                float(np.mean(g[:, col["beta0_hat"]] <= lower))
                if have and leg.controller.adaptive else None)
    for i, j in enumerate(cfg.joints):
        d = dtau_all[running & ran_before, i]
        out[f"{j.name}.max_abs_dtau_nm"] = _finite_or_none(float(np.max(np.abs(d)))) if (
            d.size) else None
    return out


class _FunctionKind(_Kind):
    def prepare(self, spec: SweepSpec) -> tuple[dict[str, Any], Callable[[Params], Params]]:
        return {}, dict

    def columns(self, spec: SweepSpec, context: Mapping[str, Any],
                runs: Sequence[Run]) -> list[str]:
        return list(spec.metrics)

    def run(self, params: Params, context: Mapping[str, Any], groups: Sequence[str],
            function: str) -> dict[str, Scalar | None]:
        module, _, attr = function.partition(":")
        fn = getattr(importlib.import_module(module), attr)
        result = fn(**params)
        if not isinstance(result, Mapping):
            raise TypeError(f"{function} returned {type(result).__name__}, not a mapping of"
                            " metrics")
        out: dict[str, Scalar | None] = {}
        for name in groups:
            v = result.get(name)
            out[name] = None if v is None or (isinstance(v, float) and not math.isfinite(v)) \
                else v if isinstance(v, bool | int | float | str) else float(v)
        return out


_KIND_IMPLS: dict[str, _Kind] = {
    "paper": _PaperKind(), "emulator": _EmulatorKind(), "function": _FunctionKind()}


def _short(params: Mapping[str, Scalar]) -> str:
    return ", ".join(f"{k}={v}" for k, v in params.items())


def execute(kind: str, key: str, params: Params, context: Mapping[str, Any],
            groups: Sequence[str], function: str = "") -> Record:
    """One run, on whichever worker: the record of its metrics, or of its failure.

    Pure in its parameters; never raises for a failure of the run itself (that is recorded
    with the exception and the last lines of its traceback).
    """
    t0 = time.perf_counter()
    record: Record = {"key": key, "status": "ok", "error": None, "params": params}
    try:
        with warnings.catch_warnings(), np.errstate(all="ignore"), _quiet_run_logs():
            # a diverging run overflows on its way out: expected, and recorded as diverged
            warnings.simplefilter("ignore", RuntimeWarning)
            metrics = _KIND_IMPLS[kind].run(params, context, groups, function)
        # JSON has no inf or NaN: a value that is not finite is recorded as missing
        record["metrics"] = {k: None if isinstance(v, float) and not math.isfinite(v) else v
                             for k, v in metrics.items()}
    except Exception as err:
        record["status"] = "failed"
        record["error"] = f"{type(err).__name__}: {err}"
        record["traceback"] = "".join(traceback.format_exception(err)[-4:])
        record["metrics"] = {}
    record["wall_s"] = time.perf_counter() - t0
    record["worker"] = f"{socket.gethostname()}:{os.getpid()}"
    record["version"] = __version__
    return record


#: Loggers whose INFO lines (state changes, the emulator's start) every run repeats.
_RUN_LOGGERS = ("tdarc_hil.loop.daemon", "sim_joints", "tdarc_hil.service.inprocess")


@contextlib.contextmanager
def _quiet_run_logs() -> Iterator[None]:
    """Only warnings from inside a run: a sweep of thousands would print each run's story."""
    loggers = [logging.getLogger(name) for name in _RUN_LOGGERS]
    levels = [lg.level for lg in loggers]
    for lg in loggers:
        if lg.getEffectiveLevel() < logging.WARNING:
            lg.setLevel(logging.WARNING)
    try:
        yield
    finally:
        for lg, level in zip(loggers, levels, strict=True):
            lg.setLevel(level)


def failed_record(run: Run, error: str) -> Record:
    """The record of a run that did not come back from its worker (e.g. it killed them all)."""
    return {"key": run.key, "status": "failed", "error": error, "params": run.params,
            "metrics": {}, "wall_s": None, "worker": None, "version": __version__}


# --- streaming results to the output folder ---------------------------------------------------


def _csv_value(v: object) -> object:
    if v is None:
        return ""
    if isinstance(v, float):
        return repr(v)
    return v


class ResultStore:
    """The results of a sweep in its output folder; appends one run at a time.

    ``results.jsonl`` is the record of truth: opening a store reads it (a torn last line,
    from a sweep killed while writing, is skipped), then rewrites ``results.csv`` from the
    records of this spec so that both agree before new runs are appended to both.
    """

    def __init__(self, out: Path, spec: SweepSpec):
        self.out = out
        self.spec = spec
        self._check_owner()
        self.records: dict[str, Record] = {}
        self.torn = 0
        self._read()
        wanted = {r.key for r in spec.runs}
        self.records = {k: r for k, r in self.records.items() if k in wanted}
        self.columns = ["index", "key", "status", *spec.param_names, *spec.metric_columns,
                        "wall_s", "worker", "error"]
        self._index = {r.key: r.index for r in spec.runs}
        self._opened = False
        self._closed = False

    def open(self) -> None:
        """Create the folder if need be and open both files for appending."""
        out = self.out
        try:
            out.mkdir(parents=True, exist_ok=True)
        except OSError as err:
            raise SweepError(f"--out {out}: cannot create the folder: {err.strerror}") from err
        try:
            self._jsonl: TextIO = (out / RESULTS_JSONL).open("a", encoding="utf-8")
            if self._jsonl.tell() > 0 and not _ends_with_newline(out / RESULTS_JSONL):
                self._jsonl.write("\n")  # a torn last line stays alone on its line
            self._csv_file: TextIO = (out / RESULTS_CSV).open("w", encoding="utf-8",
                                                               newline="")
        except OSError as err:
            raise SweepError(f"--out {out}: cannot write the results: {err.strerror}") from err
        self._write_csv(self._csv_file)
        self._csv = csv.writer(self._csv_file)
        self._opened = True

    def _write_csv(self, f: TextIO) -> None:
        """The header and every record of this spec, in the spec's order."""
        w = csv.writer(f)
        w.writerow(self.columns)
        for run in self.spec.runs:
            if run.key in self.records:
                w.writerow(self._row(self.records[run.key]))
        f.flush()

    def _check_owner(self) -> None:
        meta = self.out / SWEEP_JSON
        if not meta.is_file():
            if self.out.is_dir() and any(self.out.iterdir()):
                raise SweepError(f"--out {self.out} holds files but no sweep ({SWEEP_JSON}):"
                                 " give an empty or a new folder")
            return
        try:
            name = json.loads(meta.read_text()).get("spec", {}).get("name")
        except (OSError, ValueError, AttributeError):
            return
        if name is not None and name != self.spec.name:
            raise SweepError(f"--out {self.out} holds the results of sweep {name!r}, not"
                             f" {self.spec.name!r}: give another --out")

    def _read(self) -> None:
        path = self.out / RESULTS_JSONL
        if not path.is_file():
            return
        with path.open(encoding="utf-8") as f:
            for raw in f:
                line = raw.strip()
                if not line:
                    continue
                try:
                    rec = json.loads(line)
                except ValueError:
                    self.torn += 1
                    continue
                if isinstance(rec, dict) and isinstance(rec.get("key"), str):
                    self.records[rec["key"]] = rec  # a later record of a run wins
        if self.torn:
            log.warning("%s: skipped %d unreadable line(s) (a sweep stopped while writing);"
                        " those runs are done again", path, self.torn)

    def pending(self, retry_failed: bool = False) -> list[Run]:
        """The runs still to do: not recorded, or recorded as failed with ``retry_failed``."""
        out = []
        for run in self.spec.runs:
            rec = self.records.get(run.key)
            if rec is None or (retry_failed and rec.get("status") != "ok"):
                out.append(run)
        return out

    def _row(self, rec: Record) -> list[object]:
        flat: dict[str, object] = {"index": self._index.get(rec["key"], ""), "key": rec["key"],
                                   "status": rec.get("status"), "wall_s": rec.get("wall_s"),
                                   "worker": rec.get("worker"), "error": rec.get("error")}
        flat.update(rec.get("params", {}))
        flat.update(rec.get("metrics", {}))
        return [_csv_value(flat.get(c)) for c in self.columns]

    def add(self, rec: Record) -> None:
        """Append one finished run to both files, flushed, so that a crash keeps it."""
        self.records[rec["key"]] = rec
        self._jsonl.write(json.dumps(rec, allow_nan=False, default=_json_default) + "\n")
        self._jsonl.flush()
        self._csv.writerow(self._row(rec))
        self._csv_file.flush()

    def ordered(self) -> list[Record]:
        """The records of this spec in the spec's order, each with its ``index``."""
        return [{**self.records[r.key], "index": r.index}
                for r in self.spec.runs if r.key in self.records]

    def close(self) -> None:
        if self._closed or not self._opened:
            return
        self._closed = True
        for f in (self._jsonl, self._csv_file):
            try:
                f.flush()
                os.fsync(f.fileno())
            finally:
                f.close()
        # the rows were appended as runs finished; leave them in the spec's order
        path = self.out / RESULTS_CSV
        tmp = path.with_suffix(".csv.tmp")
        with tmp.open("w", encoding="utf-8", newline="") as f:
            self._write_csv(f)
            os.fsync(f.fileno())
        tmp.replace(path)

    def __enter__(self) -> ResultStore:
        self.open()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _ends_with_newline(path: Path) -> bool:
    with path.open("rb") as f:
        f.seek(-1, os.SEEK_END)
        return f.read(1) == b"\n"


def _json_default(obj: object) -> object:
    if isinstance(obj, np.generic):
        return obj.item()
    raise TypeError(f"{type(obj).__name__} is not JSON serialisable")


# --- running a sweep --------------------------------------------------------------------------


@dataclass
class Progress:
    """Where a running sweep stands (passed to the progress callback after every run)."""

    total: int
    skipped: int
    done: int = 0
    failed: int = 0
    started: float = field(default_factory=time.perf_counter)

    @property
    def elapsed_s(self) -> float:
        return time.perf_counter() - self.started

    @property
    def rate(self) -> float:
        """Runs per second so far."""
        e = self.elapsed_s
        return self.done / e if e > 0 else 0.0


OnResult = Callable[[Record, Progress], None]


@dataclass
class SweepReport:
    """What a call of :func:`run_sweep` did."""

    name: str
    out: Path
    runs: int
    skipped: int
    ran: int
    ok: int
    failed: int
    wall_s: float
    engine: str
    workers: int
    startup_s: float
    files: list[str]
    interrupted: bool = False

    def as_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["out"] = str(self.out)
        d["runs_per_s"] = self.ran / (self.wall_s - self.startup_s) if (
            self.ran and self.wall_s > self.startup_s) else None
        return d


def _serial(runs: Iterable[Run], spec: SweepSpec) -> Iterator[Record]:
    for run in runs:
        yield execute(spec.kind, run.key, run.params, spec.context, spec.metrics,
                      spec.function)


def run_sweep(
    spec: SweepSpec,
    out: Path,
    *,
    workers: int | None = None,
    scheduler: str | None = None,
    retry_failed: bool = False,
    on_result: OnResult | None = None,
    plots: bool = True,
    allowed_failures: int = 3,
    engine: Any = None,
) -> SweepReport:
    """Run what is not yet done of ``spec``, streaming every result to ``out``.

    ``workers=0`` (and no ``scheduler``) runs in this process, without Dask; otherwise a
    :class:`~tdarc_hil.studies.sweep_dask.DaskEngine`: a LocalCluster of ``workers`` processes
    (default: one per core), or the cluster of ``scheduler``. ``allowed_failures``: how
    often a run may lose its worker before it is recorded as failed. ``engine``: an open
    :class:`~tdarc_hil.studies.sweep_dask.DaskEngine` to use (and leave open) instead of
    starting one, for a study of several sweeps on one cluster. A KeyboardInterrupt
    (or an exception of ``on_result``) stops the sweep: what finished is kept, and a rerun
    goes on from there.
    """
    return run_sweeps([(spec, out)], workers=workers, scheduler=scheduler,
                      retry_failed=retry_failed, on_result=on_result, plots=plots,
                      allowed_failures=allowed_failures, engine=engine)[0]


def run_sweeps(
    jobs: Sequence[tuple[SweepSpec, Path]],
    *,
    workers: int | None = None,
    scheduler: str | None = None,
    retry_failed: bool = False,
    on_result: OnResult | None = None,
    plots: bool = True,
    allowed_failures: int = 3,
    engine: Any = None,
) -> list[SweepReport]:
    """:func:`run_sweep` for several sweeps at once, each into its own folder, their runs one
    stream of work on one engine (a study's small sweeps would otherwise leave workers idle
    at the end of each). Returns one report per job, in order; ``on_result`` is called with
    the progress of the run's own sweep. The folders must differ."""
    folders = [Path(out).resolve() for _, out in jobs]
    if len(set(folders)) != len(folders):
        raise SweepError("two sweeps of one call write into the same folder")
    t0 = time.perf_counter()
    stores = [ResultStore(out, spec) for spec, out in jobs]  # reads; creates nothing yet
    todos = [store.pending(retry_failed) for store in stores]
    progs = [Progress(total=len(spec.runs), skipped=len(spec.runs) - len(todo))
             for (spec, _), todo in zip(jobs, todos, strict=True)]
    any_todo = any(todos)
    interrupted = False
    reports: list[SweepReport] = []
    with contextlib.ExitStack() as stack:
        engine, engine_name, n_workers = _engine_for(
            stack, any_todo, engine, workers, scheduler, allowed_failures)
        startup = time.perf_counter() - t0 if engine_name not in ("none", "serial") else 0.0
        metas = []
        for (spec, out), store in zip(jobs, stores, strict=True):
            store.open()
            stack.callback(store.close)
            meta_start = {"spec": spec.as_dict(), "started": _now(), "status": "running",
                          "version": __version__}
            _write_json(out / SWEEP_JSON, meta_start)
            metas.append(meta_start)
        for prog in progs:
            prog.started = time.perf_counter()
        try:
            if engine is not None and any_todo:
                results = engine.map_jobs([(spec, todo) for (spec, _), todo
                                           in zip(jobs, todos, strict=True)])
                try:
                    _consume(results, stores, progs, on_result)
                finally:
                    results.close()  # cancels what is left, while the client lives
            elif any_todo:
                _consume(((j, rec) for j, ((spec, _), todo) in enumerate(zip(jobs, todos,
                                                                              strict=True))
                          for rec in _serial(todo, spec)), stores, progs, on_result)
        except KeyboardInterrupt:
            interrupted = True
        wall = time.perf_counter() - t0
        for (spec, out), store, prog, meta_start in zip(jobs, stores, progs, metas,
                                                        strict=True):
            files = [RESULTS_JSONL, RESULTS_CSV, SWEEP_JSON]
            report = SweepReport(spec.name, out, len(spec.runs), prog.skipped, prog.done,
                                 prog.done - prog.failed, prog.failed, wall, engine_name,
                                 n_workers, startup, files, interrupted)
            meta = {**meta_start, "finished": _now(),
                    "status": "interrupted" if interrupted else "done",
                    "counts": _counts(store), "last_call": report.as_dict()}
            _write_json(out / SWEEP_JSON, meta)
            reports.append(report)
    if interrupted:
        raise KeyboardInterrupt
    if plots:
        for (spec, out), store, report in zip(jobs, stores, reports, strict=True):
            if spec.plots:
                from tdarc_hil.studies.sweep_plots import draw_plots

                report.files += draw_plots(spec, store.ordered(), out)
    return reports


def _engine_for(stack: contextlib.ExitStack[Any], any_todo: bool, engine: Any,
                workers: int | None, scheduler: str | None,
                allowed_failures: int) -> tuple[Any, str, int]:
    """The engine to run on (None: in this process), its name and its worker count."""
    if not any_todo:
        return engine, "none", 0
    if engine is not None:
        return engine, engine.description, engine.n_workers
    if workers == 0 and scheduler is None:
        return None, "serial", 1
    from tdarc_hil.studies.sweep_dask import DaskEngine

    # the cluster first: one that cannot be reached leaves no half-begun sweep
    engine = stack.enter_context(DaskEngine(workers=workers, scheduler=scheduler,
                                            allowed_failures=allowed_failures))
    return engine, engine.description, engine.n_workers


def _consume(records: Iterator[tuple[int, Record]], stores: Sequence[ResultStore],
             progs: Sequence[Progress], on_result: OnResult | None) -> None:
    for j, rec in records:
        stores[j].add(rec)
        prog = progs[j]
        prog.done += 1
        if rec.get("status") != "ok":
            prog.failed += 1
            log.warning("run %s (%s) failed: %s", rec["key"], _short(rec["params"]),
                        rec.get("error"))
        if on_result is not None:
            on_result(rec, prog)


def _counts(store: ResultStore) -> dict[str, int]:
    recs = list(store.records.values())
    out = {"runs": len(store.spec.runs), "recorded": len(recs),
           "ok": sum(r.get("status") == "ok" for r in recs),
           "failed": sum(r.get("status") != "ok" for r in recs)}
    div = [r for r in recs if r.get("metrics", {}).get("diverged") is not None]
    if div:
        out["diverged"] = sum(bool(r["metrics"]["diverged"]) for r in div)
    return out


def _now() -> str:
    return time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())


def _write_json(path: Path, obj: object) -> None:
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(obj, indent=1, allow_nan=False, default=_json_default) + "\n")
    tmp.replace(path)


def default_workers() -> int:
    """One worker per core this process may run on."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not Linux
        return max(1, os.cpu_count() or 1)
