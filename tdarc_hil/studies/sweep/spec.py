"""A sweep spec: its types, the TOML reader, the random draws and the runs' keys.

:func:`read_spec` reads and validates a spec file; expanding it into runs needs its run kind
(:func:`tdarc_hil.studies.sweep.kinds.expand`, :func:`tdarc_hil.studies.sweep.load_spec`).
"""

from __future__ import annotations

import hashlib
import json
import math
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from tdarc_hil.base.errors import SweepError
from tdarc_hil.base.inputs import Table, did_you_mean, fmt_value
from tdarc_hil.model.config import read_toml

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
    """One plot of the sweep's results (see :mod:`tdarc_hil.studies.sweep.plots`)."""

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
    """A validated sweep spec (:func:`~tdarc_hil.studies.sweep.load_spec`) and its expanded
    runs."""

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


def read_spec(path: str | Path) -> SweepSpec:  # noqa: PLR0912 - one key after another
    """Read and validate a sweep spec, not yet expanded into runs (expanding checks its
    parameters against its run kind: :func:`tdarc_hil.studies.sweep.kinds.expand`); SweepError
    or ConfigError naming file, key and value."""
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
    return SweepSpec(source, name, kind, description, metrics, fixed, axes, samples, rseed,
                     draws, plots, function)


def canonical(obj: object) -> str:
    """A stable text of ``obj`` to hash (config files may hold inf, as TOML allows)."""
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), default=str)


def run_key(kind: str, params: Mapping[str, Scalar], context: Mapping[str, Any],
            function: str = "") -> str:
    """The run's identity: a digest of its kind, parameters and worker context."""
    h = hashlib.sha256(canonical({"kind": kind, "function": function, "params": params,
                                   "context": context}).encode())
    return h.hexdigest()[:20]


def short_params(params: Mapping[str, Scalar]) -> str:
    """``k=v, ...``: a run's parameters in a message."""
    return ", ".join(f"{k}={v}" for k, v in params.items())
