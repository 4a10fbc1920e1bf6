"""The fair controller study: every law tuned with the same budget, judged on held-out seeds.

``tdarc-hil tune SPEC`` runs four phases on the sweep engine
(:func:`tdarc_hil.studies.sweep.run_sweep`, one Dask cluster for all of them), each into its own
sweep folders under ``out/tune/<name>/``, so that an interrupted study goes on where it stopped:

1. **train**: for each law of the spec, ``budget`` parameter sets drawn from its own search
   space (one generator per law, seeded from the spec), each run on every training seed. The
   same number of runs per law; a law with nothing to search runs once per seed.
2. The **winner** of each law is its candidate with the best criterion (mean over the training
   seeds of the criterion metric, averaged over the judged leg's joints, in the criterion's
   window) among those whose every training run meets every constraint (no fault; RMS torque,
   RMS torque change per period and largest torque change per joint). Chosen here, in the
   client, from the recorded results: nothing of the criterion is in a worker.
3. **heldout**: each winner on the held-out seeds (never used in training), a longer run, the
   transient (its first ``transient_s``) and steady (its last ``steady_s``) windows apart.
4. **robust** (optional): each winner under each plant variation of the spec, on the held-out
   seeds; **midrun** (optional): each winner in a scenario whose condition changes during the
   run (S2: ground contact, payload on and off), per phase.

Tables give the mean over seeds and its 95 % interval (Student's t); a law is called better
than another only where the paired differences' interval excludes zero (the seeds are the same
for every law, so each seed's difference is one sample). The spec format is in
``configs/studies/fair-s1-slow.toml``; every key is checked before anything runs.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import re
import zlib
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from tdarc_hil.base.errors import ConfigError, SweepError
from tdarc_hil.base.inputs import Table
from tdarc_hil.model.config import read_toml
from tdarc_hil.studies import sweep as sw

log = logging.getLogger(__name__)

#: The windows a criterion may name (:data:`tdarc_hil.studies.sweep.WINDOWS`) or the whole run.
CRITERION_WINDOWS = ("transient", "steady", "whole")
#: The per-joint metrics a criterion may name.
CRITERION_METRICS = ("rms_error_deg", "rms_tau_nm")
#: The most runs one study may ask for (a study is meant to fit a working day on two cores).
MAX_STUDY_RUNS = 20_000

_NAME_RE = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]*")
#: Student's t, the 97.5 % quantile, by degrees of freedom (1..30); beyond, the normal's 1.96.
_T975 = (12.706, 4.303, 3.182, 2.776, 2.571, 2.447, 2.365, 2.306, 2.262, 2.228, 2.201, 2.179,
         2.160, 2.145, 2.131, 2.120, 2.110, 2.101, 2.093, 2.086, 2.080, 2.074, 2.069, 2.064,
         2.060, 2.056, 2.052, 2.048, 2.045, 2.042)


@dataclass(frozen=True, slots=True)
class Law:
    """One law of the study: a name, its controller kind, what it fixes and what it searches."""

    name: str
    controller: str
    fixed: sw.Params
    search: tuple[sw.Draw, ...]


@dataclass(frozen=True, slots=True)
class Variation:
    """A plant or scenario change under which the winners run again."""

    name: str
    params: sw.Params


@dataclass(frozen=True, slots=True)
class Constraints:
    """What every training run of a candidate must hold (per joint, both windows)."""

    max_rms_tau_nm: float
    max_rms_dtau_nm: float
    max_abs_dtau_nm: float


@dataclass(frozen=True)
class TuneSpec:
    """A validated study spec (:func:`load_tune_spec`)."""

    source: str
    name: str
    description: str
    config: str
    scenario: str
    leg: str
    budget: int
    search_seed: int
    train_seeds: tuple[int, ...]
    train_seconds: float
    heldout_seeds: tuple[int, ...]
    heldout_seconds: float
    transient_s: float
    steady_s: float
    criterion_metric: str
    criterion_window: str
    constraints: Constraints
    laws: tuple[Law, ...]
    variations: tuple[Variation, ...] = ()
    robust_seconds: float = 60.0
    midrun_scenario: str = ""
    midrun_seconds: float = 0.0
    joints: tuple[str, ...] = ()
    #: The config and scenario files as read when the spec was loaded: every phase runs on
    #: these (:func:`tdarc_hil.studies.sweep.read_files`), whatever is edited meanwhile.
    files: dict[str, dict[str, Any]] = dataclasses.field(default_factory=dict)

    def run_count(self) -> int:
        """The runs of the whole study (before any is done)."""
        per_law_train = [(self.budget if law.search else 1) * len(self.train_seeds)
                         for law in self.laws]
        n = len(self.laws)
        seeds = len(self.heldout_seeds)
        return (sum(per_law_train) + n * seeds + n * len(self.variations) * seeds
                + (n * seeds if self.midrun_scenario else 0))


def _seeds(sec: Table, key: str) -> tuple[int, ...]:
    value = sec.get(key)
    if (not isinstance(value, list) or not value or len(value) > 100
            or not all(isinstance(v, int) and not isinstance(v, bool) and 0 <= v < 2**32
                       for v in value) or len(set(value)) != len(value)):
        raise sec.error(key, "must be a list of 1 to 100 distinct integers in [0, 2^32)")
    return tuple(value)


def _params(sec: Table, key: str, where: str) -> sw.Params:
    """A table of run parameters (``"plant.torque_lag_s" = 0.005``), each a scalar."""
    out: sw.Params = {}
    if not sec.has(key):
        return out
    table = sec.table(key)
    names = table.keys()
    for name in names:
        sw.param_name(f"{sec.file}: {where}.{name}", name)
        out[name] = sw.scalar(f"{sec.file}: {where}.{name}", table.get(name))
    table.done()
    return out


#: The run parameters a law or variation may not set: the study sets them.
_STUDY_SETS = ("controller", "seed", "seconds", "scenario", "config", "transient_s", "steady_s")


def load_tune_spec(path: str | Path) -> TuneSpec:
    """Read and check a study spec; SweepError naming the file, key and value. Every training
    run, every variation and the mid-run scenario go through the emulator kind's checks too,
    so that a bad parameter is refused before anything runs, not after an hour of it."""
    try:
        spec = _load(path)
        for law in spec.laws:
            train_spec(spec, law)
            first = candidates(spec, law)[0]
            for var in spec.variations:
                robust_spec(spec, law, first, var)
            if spec.midrun_scenario:
                midrun_spec(spec, law, first)
    except ConfigError as err:
        raise SweepError(str(err)) from err
    return spec


def _load(path: str | Path) -> TuneSpec:  # noqa: PLR0912, PLR0915 - one key after another
    source = str(path)
    top = Table(read_toml(path), source)
    t = top.table("tune")
    name = t.string("name")
    if not _NAME_RE.fullmatch(name):
        raise t.error("name", "must be a folder name (letters, digits, . _ -)")
    description = t.string("description", max_len=1000) if t.has("description") else ""
    config = t.string("config", "ccub.toml")
    scenario = t.string("scenario")
    leg = t.name("leg", "right")
    budget = t.integer("budget", ge=1, le=1000)
    search_seed = t.integer("search_seed", 0, ge=0, le=2**32 - 1)
    train_seeds = _seeds(t, "train_seeds")
    heldout_seeds = _seeds(t, "heldout_seeds")
    shared = sorted(set(train_seeds) & set(heldout_seeds))
    if shared:
        raise t.error("heldout_seeds", f"shares seeds {shared} with train_seeds: held-out"
                      " seeds must be unseen in training")
    if len(heldout_seeds) < 2:
        raise t.error("heldout_seeds", "needs at least 2 seeds for an interval")
    train_seconds = t.number("train_seconds", gt=0.0, le=3600.0, unit="s")
    heldout_seconds = t.number("heldout_seconds", gt=0.0, le=3600.0, unit="s")
    transient_s = t.number("transient_s", gt=0.0, le=3600.0, unit="s")
    steady_s = t.number("steady_s", gt=0.0, le=3600.0, unit="s")
    for key, seconds in (("train_seconds", train_seconds), ("heldout_seconds", heldout_seconds)):
        if seconds < steady_s:
            raise t.error(key, f"is shorter than steady_s = {steady_s:g} s")
    robust_seconds = t.number("robust_seconds", 60.0, gt=0.0, le=3600.0, unit="s")
    midrun_scenario = t.string("midrun_scenario") if t.has("midrun_scenario") else ""
    midrun_seconds = t.number("midrun_seconds", 0.0, ge=0.0, le=3600.0, unit="s")
    t.done()

    c = top.table("criterion")
    metric = c.one_of("metric", CRITERION_METRICS)
    window = c.one_of("window", CRITERION_WINDOWS)
    c.done()
    k = top.table("constraints")
    constraints = Constraints(
        max_rms_tau_nm=k.number("max_rms_tau_nm", gt=0.0, le=1000.0, unit="N m"),
        max_rms_dtau_nm=k.number("max_rms_dtau_nm", gt=0.0, le=1000.0, unit="N m"),
        max_abs_dtau_nm=k.number("max_abs_dtau_nm", gt=0.0, le=1000.0, unit="N m"),
    )
    k.done()

    laws: list[Law] = []
    for law_sec in top.tables("laws", max_count=16):
        law_name = law_sec.string("name")
        if not _NAME_RE.fullmatch(law_name):
            raise law_sec.error("name", "must be a folder name (letters, digits, . _ -)")
        if law_name in {law.name for law in laws}:
            raise law_sec.error("name", "names another law too")
        controller = law_sec.one_of("controller", sw.CONTROLLERS)
        fixed = _params(law_sec, "fixed", f"{law_sec.prefix}fixed")
        search = sw.parse_draws(law_sec, "search") if law_sec.has("search") else ()
        law_sec.done()
        for pname in (*fixed, *(d.param for d in search)):
            if pname in _STUDY_SETS:
                raise SweepError(f"{source}: law {law_name!r} sets {pname!r}, which the study"
                                 " sets itself")
        both = sorted(set(fixed) & {d.param for d in search})
        if both:
            raise SweepError(f"{source}: law {law_name!r} both fixes and searches {both}")
        laws.append(Law(law_name, controller, fixed, search))

    variations: list[Variation] = []
    if top.has("variations"):
        for var_sec in top.tables("variations", max_count=32):
            var_name = var_sec.string("name")
            if not _NAME_RE.fullmatch(var_name):
                raise var_sec.error("name", "must be a folder name (letters, digits, . _ -)")
            if var_name in {v.name for v in variations}:
                raise var_sec.error("name", "names another variation too")
            params = _params(var_sec, "params", f"{var_sec.prefix}params")
            var_sec.done()
            if not params:
                raise SweepError(f"{source}: variation {var_name!r} changes nothing")
            for pname in params:
                if pname in _STUDY_SETS:
                    raise SweepError(f"{source}: variation {var_name!r} sets {pname!r}, which"
                                     " the study sets itself")
            variations.append(Variation(var_name, params))
    top.done()
    if midrun_scenario and midrun_seconds <= 0.0:
        raise SweepError(f"{source}: tune.midrun_seconds must be > 0 with midrun_scenario")

    files = sw.read_files(source, config, [scenario] + (
        [midrun_scenario] if midrun_scenario and midrun_scenario != scenario else []))
    cfg, _, _ = sw.emulator_inputs({"config": config, "scenario": scenario}, {"files": files})
    legs = {lg.name: lg for lg in cfg.legs}
    if leg not in legs:
        raise SweepError(f"{source}: tune.leg = {leg!r} is not a leg of {config}"
                         f" ({', '.join(legs)})")
    spec = TuneSpec(source, name, description, config, scenario, leg, budget, search_seed,
                    train_seeds, train_seconds, heldout_seeds, heldout_seconds, transient_s,
                    steady_s, metric, window, constraints, tuple(laws), tuple(variations),
                    robust_seconds, midrun_scenario, midrun_seconds,
                    tuple(j.name for j in legs[leg].joints), files)
    count = spec.run_count()
    if count > MAX_STUDY_RUNS:
        raise SweepError(f"{source}: the study needs {count} runs, more than {MAX_STUDY_RUNS}")
    return spec


# --- the runs of each phase ------------------------------------------------------------------


def _base(spec: TuneSpec, law: Law, seed: int, seconds: float,
          scenario: str | None = None) -> sw.Params:
    return {"config": spec.config, "scenario": scenario or spec.scenario, "seconds": seconds,
            "seed": seed, "controller": law.controller, "transient_s": spec.transient_s,
            "steady_s": spec.steady_s, **law.fixed}


def candidates(spec: TuneSpec, law: Law) -> list[sw.Params]:
    """The law's parameter sets to try: ``budget`` draws of its search space (a generator of
    its own, seeded from the spec and the law's name), or the one empty set."""
    if not law.search:
        return [{}]
    seed = (spec.search_seed * 1_000_003 + zlib.crc32(law.name.encode())) % 2**32
    return sw.draw_samples(spec.budget, seed, law.search)


def _train_rows(spec: TuneSpec, law: Law) -> list[sw.Params]:
    return [{**_base(spec, law, seed, spec.train_seconds), **cand}
            for cand in candidates(spec, law) for seed in spec.train_seeds]


def _metrics() -> tuple[str, ...]:
    return ("error", "torque", "divergence", "windows")


def train_spec(spec: TuneSpec, law: Law) -> sw.SweepSpec:
    return sw.spec_of_rows(spec.source, f"{spec.name}-train-{law.name}", "emulator",
                           _train_rows(spec, law), metrics=_metrics(), files=spec.files,
                           description=f"{spec.name}: training runs of {law.name}")


def heldout_spec(spec: TuneSpec, law: Law, winner: sw.Params) -> sw.SweepSpec:
    rows = [{**_base(spec, law, seed, spec.heldout_seconds), **winner}
            for seed in spec.heldout_seeds]
    return sw.spec_of_rows(spec.source, f"{spec.name}-heldout-{law.name}", "emulator", rows,
                           metrics=_metrics(), files=spec.files,
                           description=f"{spec.name}: {law.name}'s winner, held-out seeds")


def robust_spec(spec: TuneSpec, law: Law, winner: sw.Params,
                var: Variation) -> sw.SweepSpec:
    transient = min(spec.transient_s, spec.robust_seconds)
    steady = min(spec.steady_s, spec.robust_seconds)
    rows = [{**_base(spec, law, seed, spec.robust_seconds), "transient_s": transient,
             "steady_s": steady, **winner, **var.params} for seed in spec.heldout_seeds]
    return sw.spec_of_rows(spec.source, f"{spec.name}-robust-{law.name}-{var.name}",
                           "emulator", rows, metrics=_metrics(), files=spec.files,
                           description=f"{spec.name}: {law.name}'s winner, {var.name}")


def midrun_spec(spec: TuneSpec, law: Law, winner: sw.Params) -> sw.SweepSpec:
    seconds = spec.midrun_seconds
    rows = [{**_base(spec, law, seed, seconds, spec.midrun_scenario),
             "transient_s": min(spec.transient_s, seconds),
             "steady_s": min(spec.steady_s, seconds), **winner}
            for seed in spec.heldout_seeds]
    return sw.spec_of_rows(spec.source, f"{spec.name}-midrun-{law.name}", "emulator", rows,
                           metrics=(*_metrics(), "phases"), files=spec.files,
                           description=f"{spec.name}: {law.name}'s winner, {spec.midrun_scenario}")


# --- choosing the winners --------------------------------------------------------------------


def _window_key(joint: str, window: str, metric: str) -> str:
    return f"{joint}.{metric}" if window == "whole" else f"{joint}.{window}.{metric}"


def violations(spec: TuneSpec, metrics: Mapping[str, Any]) -> list[str]:
    """Why one run breaks the spec's constraints (empty: it holds them), over every joint."""
    out: list[str] = []
    if metrics.get("diverged"):
        out.append(f"fault ({metrics.get('fault')})")
    k = spec.constraints
    for key, value in metrics.items():
        if value is None or not isinstance(value, int | float):
            continue
        if key.endswith(".rms_tau_nm") and value > k.max_rms_tau_nm:
            out.append(f"{key} = {value:.3g} > {k.max_rms_tau_nm:g} N m")
        elif key.endswith(".rms_dtau_nm") and value > k.max_rms_dtau_nm:
            out.append(f"{key} = {value:.3g} > {k.max_rms_dtau_nm:g} N m")
        elif key.endswith(".max_abs_dtau_nm") and value > k.max_abs_dtau_nm:
            out.append(f"{key} = {value:.3g} > {k.max_abs_dtau_nm:g} N m")
    return out


def leg_value(spec: TuneSpec, metrics: Mapping[str, Any], window: str, metric: str) -> float:
    """The judged leg's mean over its joints of ``metric`` in ``window`` (nan if missing)."""
    vals = [metrics.get(_window_key(j, window, metric)) for j in spec.joints]
    if any(v is None for v in vals):
        return math.nan
    return float(np.mean([float(v) for v in vals]))  # type: ignore[arg-type]


@dataclass(frozen=True, slots=True)
class Candidate:
    """One candidate of one law after training."""

    params: sw.Params
    score: float  # the criterion, mean over the training seeds (nan if a run is missing)
    feasible: bool
    why: tuple[str, ...]  # the constraints it broke (first few)


def _cand_key(params: Mapping[str, Any], law: Law) -> str:
    return json.dumps({d.param: params.get(d.param) for d in law.search}, sort_keys=True)


def rank(spec: TuneSpec, law: Law, records: Sequence[Mapping[str, Any]]) -> list[Candidate]:
    """The law's candidates, best first: feasible ones by score, then the others."""
    by_cand: dict[str, list[Mapping[str, Any]]] = {}
    for rec in records:
        by_cand.setdefault(_cand_key(rec["params"], law), []).append(rec)
    out: list[Candidate] = []
    for cand in candidates(spec, law):
        recs = by_cand.get(_cand_key(cand, law), [])
        why: list[str] = []
        scores = []
        for rec in recs:
            if rec.get("status") != "ok":
                why.append(f"seed {rec['params'].get('seed')}: {rec.get('error')}")
                continue
            why += violations(spec, rec["metrics"])
            scores.append(leg_value(spec, rec["metrics"], spec.criterion_window,
                                    spec.criterion_metric))
        complete = len(recs) == len(spec.train_seeds) and len(scores) == len(recs)
        score = float(np.mean(scores)) if complete and scores else math.nan
        feasible = complete and not why and math.isfinite(score)
        out.append(Candidate(dict(cand), score, feasible, tuple(why[:3])))
    out.sort(key=lambda c: (not c.feasible, c.score if math.isfinite(c.score) else math.inf))
    return out


# --- statistics ------------------------------------------------------------------------------


def interval(values: Sequence[float]) -> tuple[float, float, float]:
    """Mean and its 95 % interval (Student's t) of ``values``; (nan, nan, nan) if empty."""
    x = np.asarray([v for v in values if math.isfinite(v)], dtype=np.float64)
    if x.size == 0:
        return math.nan, math.nan, math.nan
    mean = float(np.mean(x))
    if x.size == 1:
        return mean, math.nan, math.nan
    df = x.size - 1
    t = _T975[df - 1] if df <= len(_T975) else 1.96
    half = t * float(np.std(x, ddof=1)) / math.sqrt(x.size)
    return mean, mean - half, mean + half


def paired(a: Mapping[int, float], b: Mapping[int, float]) -> tuple[float, float, float, int]:
    """Mean, 95 % interval and count of ``a - b`` over the seeds both have."""
    seeds = sorted(set(a) & set(b))
    d = [a[s] - b[s] for s in seeds if math.isfinite(a[s]) and math.isfinite(b[s])]
    mean, lo, hi = interval(d)
    return mean, lo, hi, len(d)


def verdict(lo: float, hi: float) -> str:
    """``lower`` or ``higher`` where a paired interval excludes zero, else ``not separated``."""
    if math.isfinite(hi) and hi < 0.0:
        return "lower"
    if math.isfinite(lo) and lo > 0.0:
        return "higher"
    return "not separated"


# --- the study -------------------------------------------------------------------------------


Runner = Callable[[Sequence[tuple[sw.SweepSpec, Path]]], Sequence[Sequence[Mapping[str, Any]]]]


@dataclass
class StudyResult:
    """Everything the report is made of (JSON-able through :meth:`as_dict`)."""

    spec: TuneSpec
    ranking: dict[str, list[Candidate]]
    winners: dict[str, sw.Params]
    heldout: dict[str, list[Mapping[str, Any]]]
    robust: dict[str, dict[str, list[Mapping[str, Any]]]]
    midrun: dict[str, list[Mapping[str, Any]]]
    wall_s: float = 0.0
    cpu_s: float = 0.0

    def as_dict(self) -> dict[str, Any]:
        return {
            "spec": {"name": self.spec.name, "source": self.spec.source,
                     "scenario": self.spec.scenario, "leg": self.spec.leg,
                     "budget": self.spec.budget, "train_seeds": list(self.spec.train_seeds),
                     "heldout_seeds": list(self.spec.heldout_seeds),
                     "criterion": {"metric": self.spec.criterion_metric,
                                   "window": self.spec.criterion_window},
                     "constraints": dataclasses.asdict(self.spec.constraints)},
            "ranking": {law: [dataclasses.asdict(c) for c in cands]
                        for law, cands in self.ranking.items()},
            "winners": self.winners,
            "tables": tables(self),
            "wall_s": self.wall_s,
            "cpu_s": self.cpu_s,
        }


def run_study(spec: TuneSpec, out: Path, runner: Runner,
              say: Callable[[str], None] = lambda _: None) -> StudyResult:
    """Run every phase of ``spec`` through ``runner`` and choose the winners.

    ``runner`` takes a phase's sweeps (spec and folder each; every law's, and in the robust
    phase every variation's, at once, so that a cluster's workers stay busy) and returns each
    sweep's records in its spec's order.
    """
    ranking: dict[str, list[Candidate]] = {}
    winners: dict[str, sw.Params] = {}
    trained = runner([(train_spec(spec, law), out / "train" / law.name) for law in spec.laws])
    for law, recs in zip(spec.laws, trained, strict=True):
        ranking[law.name] = rank(spec, law, recs)
        best = ranking[law.name][0]
        if best.feasible:
            winners[law.name] = best.params
            say(f"{law.name}: winner {_fmt_params(best.params)} (criterion {best.score:.4g},"
                f" {sum(c.feasible for c in ranking[law.name])} of"
                f" {len(ranking[law.name])} candidates feasible)")
        else:
            say(f"{law.name}: no feasible candidate of {len(ranking[law.name])}"
                f" (best broke {'; '.join(best.why) or 'a run failed'})")
    laws = [law for law in spec.laws if law.name in winners]
    later: list[tuple[str, str, Law, sw.SweepSpec, Path]] = []
    for law in laws:
        later.append(("heldout", "", law, heldout_spec(spec, law, winners[law.name]),
                      out / "heldout" / law.name))
    if spec.midrun_scenario:
        for law in laws:
            later.append(("midrun", "", law, midrun_spec(spec, law, winners[law.name]),
                          out / "midrun" / law.name))
    for var in spec.variations:
        for law in laws:
            later.append(("robust", var.name, law,
                          robust_spec(spec, law, winners[law.name], var),
                          out / "robust" / var.name / law.name))
    # the runs go out in this order, the longest first: the phase ends on short runs, so a
    # worker that finishes early waits for little
    seconds = {"heldout": spec.heldout_seconds, "midrun": spec.midrun_seconds,
               "robust": spec.robust_seconds}
    later.sort(key=lambda job: -seconds[job[0]])
    done = runner([(sweep, folder) for *_, sweep, folder in later])
    heldout: dict[str, list[Mapping[str, Any]]] = {}
    robust: dict[str, dict[str, list[Mapping[str, Any]]]] = {v.name: {} for v in spec.variations}
    midrun: dict[str, list[Mapping[str, Any]]] = {}
    for (phase, var_name, law, *_), recs in zip(later, done, strict=True):
        if phase == "heldout":
            heldout[law.name] = list(recs)
        elif phase == "robust":
            robust[var_name][law.name] = list(recs)
        else:
            midrun[law.name] = list(recs)
    return StudyResult(spec, ranking, winners, heldout, robust, midrun)


def _fmt_params(params: Mapping[str, Any]) -> str:
    if not params:
        return "(nothing to tune)"
    return ", ".join(f"{k.removeprefix('controller.')} = {v:.4g}" if isinstance(v, float)
                     else f"{k.removeprefix('controller.')} = {v}" for k, v in params.items())


#: One number of a run's metrics.
Metric = Callable[[Mapping[str, Any]], float]


def _by_seed(records: Sequence[Mapping[str, Any]], value: Metric) -> dict[int, float]:
    return {int(r["params"]["seed"]): (value(r["metrics"]) if r.get("status") == "ok"
                                       else math.nan) for r in records}


def tables(result: StudyResult) -> dict[str, Any]:  # noqa: PLR0912 - table after table
    """The study's numbers: per phase, law and quantity the mean and 95 % interval over the
    held-out seeds, and the paired differences of every law against the reference laws."""
    spec = result.spec
    out: dict[str, Any] = {"heldout": {}, "versus": {}, "robust": {}, "midrun": {}}

    def stats(records: Sequence[Mapping[str, Any]], key: Metric) -> list[float]:
        return list(interval(list(_by_seed(records, key).values())))

    def leg_error(window: str) -> Metric:
        return lambda m: leg_value(spec, m, window, "rms_error_deg")

    def key_of(name: str) -> Metric:
        return lambda m: _num(m.get(name))

    def phase_error(phase: str) -> Metric:
        return lambda m: float(np.mean([_num(m.get(f"{j}.{phase}.rms_error_deg"))
                                        for j in spec.joints]))

    for law, recs in result.heldout.items():
        row: dict[str, Any] = {}
        for w in ("transient", "steady"):
            row[w] = {"leg_rms_error_deg": stats(recs, leg_error(w))}
            for j in spec.joints:
                for metric in ("rms_error_deg", "rms_tau_nm", "rms_dtau_nm"):
                    row[w][f"{j}.{metric}"] = stats(recs, key_of(f"{j}.{w}.{metric}"))
            for g in ("mean_c", "upper_share", "lower_share"):
                row[w][g] = stats(recs, key_of(f"{spec.leg}.{w}.{g}"))
        out["heldout"][law] = row
    refs = [r for r in ("tdc-robust-fixed", "tdc-bandwidth", "tdc") if r in result.heldout]
    for ref in refs:
        for law, recs in result.heldout.items():
            if law == ref:
                continue
            for w in ("transient", "steady"):
                mean, lo, hi, n = paired(_by_seed(recs, leg_error(w)),
                                         _by_seed(result.heldout[ref], leg_error(w)))
                out["versus"].setdefault(ref, {}).setdefault(law, {})[w] = {
                    "diff_deg": [mean, lo, hi], "seeds": n, "verdict": verdict(lo, hi)}
    for var, per_law in result.robust.items():
        out["robust"][var] = {}
        for law, recs in per_law.items():
            entry: dict[str, Any] = {
                "steady": stats(recs, leg_error("steady")),
                "whole": stats(recs, leg_error("whole")),
                "faults": sum(bool(r.get("metrics", {}).get("diverged")) for r in recs)}
            ref = "tdc-robust-fixed"
            if ref in per_law and law != ref:
                mean, lo, hi, n = paired(_by_seed(recs, leg_error("whole")),
                                         _by_seed(per_law[ref], leg_error("whole")))
                entry["vs_fixed"] = {"diff_deg": [mean, lo, hi], "seeds": n,
                                     "verdict": verdict(lo, hi)}
            out["robust"][var][law] = entry
    for law, recs in result.midrun.items():
        phases = _phases(recs)
        out["midrun"][law] = {p: stats(recs, phase_error(p)) for p in phases}
    return out


def _phases(recs: Sequence[Mapping[str, Any]]) -> list[str]:
    """The scenario phases the records have metrics of, in the scenario's order."""
    out: list[str] = []
    for rec in recs[:1]:
        for k in rec.get("metrics", {}):
            parts = k.split(".")
            if len(parts) == 3 and parts[2] == "rms_error_deg" and parts[1] not in sw.WINDOWS:
                out.append(parts[1])
    return list(dict.fromkeys(out))


def _num(v: object) -> float:
    return float(v) if isinstance(v, int | float) and not isinstance(v, bool) else math.nan


# --- the report ------------------------------------------------------------------------------


def _ci(stat: Sequence[float], digits: int = 4) -> str:
    mean, lo, hi = stat
    if not math.isfinite(mean):
        return "-"
    if not (math.isfinite(lo) and math.isfinite(hi)):
        return f"{mean:.{digits}f}"
    return f"{mean:.{digits}f} ({lo:.{digits}f}-{hi:.{digits}f})"


def report_markdown(result: StudyResult, command: str, conditions: str) -> str:
    """The study's report: winners, the fair table, the differences, robustness, mid-run."""
    spec, tab = result.spec, tables(result)
    lines = [f"# {spec.name}: each law at its tuned best", "",
             spec.description, "",
             f"Command: `{command}`. {conditions}", "",
             f"Scenario {spec.scenario}, leg {spec.leg} ({', '.join(spec.joints)}). Tuning:"
             f" {spec.budget} candidates per law with free parameters, each on training seeds"
             f" {list(spec.train_seeds)} for {spec.train_seconds:g} s; criterion: the leg's mean"
             f" {spec.criterion_metric} in the {spec.criterion_window} window; constraints on"
             f" every joint and window: RMS torque <= {spec.constraints.max_rms_tau_nm:g} N m,"
             f" RMS torque change per period <= {spec.constraints.max_rms_dtau_nm:g} N m,"
             f" largest change <= {spec.constraints.max_abs_dtau_nm:g} N m, no fault."
             f" Held-out seeds {list(spec.heldout_seeds)}, {spec.heldout_seconds:g} s: the"
             f" transient window is the first {spec.transient_s:g} s, the steady one the last"
             f" {spec.steady_s:g} s. Figures: mean over the held-out seeds (95 % interval).", "",
             "## Winners", "", "| law | controller | winner | training criterion |"
             " feasible candidates |", "|---|---|---|---|---|"]
    for law in spec.laws:
        cands = result.ranking.get(law.name, [])
        best = cands[0] if cands else None
        win = result.winners.get(law.name)
        lines.append(f"| {law.name} | {law.controller} | "
                     f"{_fmt_params(win) if win is not None else 'none feasible'} | "
                     f"{best.score:.4f} |" if best and math.isfinite(best.score) else
                     f"| {law.name} | {law.controller} | none | - |")
        lines[-1] += f" {sum(c.feasible for c in cands)} of {len(cands)} |"
    for w in ("transient", "steady"):
        lines += ["", f"## Held-out, {w} window", "",
                  "| law | leg RMS error (deg) | "
                  + " | ".join(f"{j} RMS error" for j in spec.joints)
                  + " | RMS torque (N m) " + " / ".join(spec.joints)
                  + " | RMS torque change (N m) | mean c | c on upper bound | c on lower bound |",
                  "|---|---|" + "---|" * len(spec.joints) + "---|---|---|---|---|"]
        for law, row in tab["heldout"].items():
            r = row[w]
            lines.append(
                f"| {law} | {_ci(r['leg_rms_error_deg'])} | "
                + " | ".join(_ci(r[f"{j}.rms_error_deg"]) for j in spec.joints) + " | "
                + " / ".join(f"{r[f'{j}.rms_tau_nm'][0]:.2f}" for j in spec.joints) + " | "
                + " / ".join(f"{r[f'{j}.rms_dtau_nm'][0]:.2f}" for j in spec.joints) + " | "
                + f"{_ci(r['mean_c'], 3)} | {_ci(r['upper_share'], 3)} | "
                + f"{_ci(r['lower_share'], 3)} |")
    for ref, per_law in tab["versus"].items():
        lines += ["", f"## Each law against {ref} (paired over the held-out seeds)", "",
                  f"The law's leg RMS error minus {ref}'s, seed by seed: negative (verdict"
                  " lower) where the law tracks better.", "",
                  "| law | window | leg RMS error difference (deg) | verdict |",
                  "|---|---|---|---|"]
        for law, ws in per_law.items():
            for w, d in ws.items():
                lines.append(f"| {law} | {w} | {_ci(d['diff_deg'], 5)} | {d['verdict']} |")
    if tab["robust"]:
        lines += ["", "## Robustness: the winners under plant and scenario changes", "",
                  f"{spec.robust_seconds:g} s runs on the held-out seeds; leg RMS error (deg) over"
                  " the whole run, and the law's minus tdc-robust-fixed's, seed by seed"
                  " (negative, verdict lower: the law tracks better).", "",
                  "| variation | law | RMS error (deg) | vs tdc-robust-fixed | verdict | faults |",
                  "|---|---|---|---|---|---|"]
        for var, per_law in tab["robust"].items():
            for law, e in per_law.items():
                vs = e.get("vs_fixed")
                lines.append(f"| {var} | {law} | {_ci(e['whole'])} | "
                             f"{_ci(vs['diff_deg'], 5) if vs else '-'} | "
                             f"{vs['verdict'] if vs else '-'} | {e['faults']} |")
    if tab["midrun"]:
        phases = list(next(iter(tab["midrun"].values())))
        lines += ["", f"## A condition that changes mid-run: {spec.midrun_scenario}", "",
                  "Leg RMS error (deg) per phase, the winners tuned on "
                  f"{spec.scenario}.", "", "| law | " + " | ".join(phases) + " |",
                  "|---|" + "---|" * len(phases)]
        for law, per_phase in tab["midrun"].items():
            lines.append(f"| {law} | " + " | ".join(_ci(per_phase[p]) for p in phases) + " |")
    return "\n".join(lines) + "\n"
