"""A declared calibration of the emulator's plant against the paper's TDC row only.

``tdarc-hil calibrate SPEC`` draws ``budget`` sets of the plant's free physical parameters
(each within the range its spec line gives a reason for) and runs conventional TDC with the
paper's gains on every scenario of the spec (S1 slow and fast) through the sweep engine. The
fit is the set whose TDC RMS errors are closest to Table I's TDC row: the RMS over the
scenarios and the right leg's joints of ``log(ours / paper)``. Only that row is used. Then
ARTDC and TDARC run on the fitted plant with the shipped controller configuration: their rows
are **predictions**, printed beside Table I with their own log-residuals, never fitted. The RMS
torques are reported as residuals too; no parameter of this search can move them much (they are
gravity and inertia, the model's masses), which the report says where it is so.

Each phase is a sweep in its own folder under ``out/calibrate/<name>/`` (``fit``,
``predict``): an interrupted calibration goes on where it stopped.
"""

from __future__ import annotations

import json
import math
import re
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from tdarc_hil.analysis.paper_tables import PAPER_JOINTS, TABLE_I
from tdarc_hil.base.errors import ConfigError, SweepError
from tdarc_hil.base.inputs import Table
from tdarc_hil.model.config import read_toml
from tdarc_hil.studies import sweep as sw

_NAME_RE = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]*")
#: The laws whose rows are predicted on the fitted plant.
PREDICTED = ("artdc", "tdarc")


@dataclass(frozen=True)
class CalibrationSpec:
    source: str
    name: str
    description: str
    config: str
    scenarios: tuple[str, ...]
    seconds: float
    seed: int
    budget: int
    search_seed: int
    search: tuple[sw.Draw, ...]
    #: The config and scenario files as read at load: both phases run on these.
    files: dict[str, dict[str, Any]] = field(default_factory=dict)

    def run_count(self) -> int:
        return len(self.scenarios) * (self.budget + 1 + len(PREDICTED))  # fit, then 3 laws


def load_calibration_spec(path: str | Path) -> CalibrationSpec:
    """Read and check a calibration spec; SweepError naming the file, key and value."""
    source = str(path)
    try:
        top = Table(read_toml(path), source)
        c = top.table("calibrate")
        name = c.string("name")
        if not _NAME_RE.fullmatch(name):
            raise c.error("name", "must be a folder name (letters, digits, . _ -)")
        description = c.string("description", max_len=1000) if c.has("description") else ""
        config = c.string("config", "ccub.toml")
        scenarios = c.get("scenarios")
        if (not isinstance(scenarios, list) or not scenarios
                or not all(isinstance(s, str) and s in TABLE_I for s in scenarios)
                or len(set(scenarios)) != len(scenarios)):
            raise c.error("scenarios", f"must be a list of distinct scenarios of Table I"
                          f" ({', '.join(TABLE_I)})")
        seconds = c.number("seconds", gt=0.0, le=3600.0, unit="s")
        seed = c.integer("seed", 0, ge=0, le=2**32 - 1)
        budget = c.integer("budget", ge=1, le=1000)
        search_seed = c.integer("search_seed", 0, ge=0, le=2**32 - 1)
        c.done()
        search = sw.parse_draws(top, "search")
        top.done()
    except ConfigError as err:
        raise SweepError(str(err)) from err
    if not search:
        raise SweepError(f"{source}: search names no parameter")
    for d in search:
        if not d.param.startswith("plant."):
            raise SweepError(f"{source}: search.{d.param}: a calibration searches [plant]"
                             " parameters only (plant.KEY)")
    try:  # every candidate through the emulator kind's checks, before anything runs
        spec = CalibrationSpec(source, name, description, config, tuple(scenarios), seconds,
                               seed, budget, search_seed, search,
                               sw.read_files(source, config, scenarios))
        _fit_spec(spec)
    except ConfigError as err:
        raise SweepError(str(err)) from err
    return spec


def candidates(spec: CalibrationSpec) -> list[sw.Params]:
    return sw.draw_samples(spec.budget, spec.search_seed, spec.search)


def _row(spec: CalibrationSpec, scenario: str, controller: str) -> sw.Params:
    return {"config": spec.config, "scenario": scenario, "seconds": spec.seconds,
            "seed": spec.seed, "controller": controller}


def _fit_spec(spec: CalibrationSpec) -> sw.SweepSpec:
    rows = [{**_row(spec, scen, "tdc"), **cand} for cand in candidates(spec)
            for scen in spec.scenarios]
    return sw.spec_of_rows(spec.source, f"{spec.name}-fit", "emulator", rows,
                           metrics=("error", "torque", "divergence"), files=spec.files,
                           description=f"{spec.name}: TDC on candidate plants")


def _predict_spec(spec: CalibrationSpec, plant: sw.Params) -> sw.SweepSpec:
    rows = [{**_row(spec, scen, law), **plant} for law in ("tdc", *PREDICTED)
            for scen in spec.scenarios]
    return sw.spec_of_rows(spec.source, f"{spec.name}-predict", "emulator", rows,
                           metrics=("error", "torque", "divergence"), files=spec.files,
                           description=f"{spec.name}: the laws on the fitted plant")


def residual(spec: CalibrationSpec, law: str, by_scenario: Mapping[str, Mapping[str, Any]],
             metric: str = "rms_error_deg") -> float:
    """RMS over the scenarios and the right leg's joints of log(ours / paper's) for ``law``;
    inf where a run is missing or faulted."""
    logs = []
    for scen in spec.scenarios:
        m = by_scenario.get(scen)
        if m is None or m.get("diverged"):
            return math.inf
        for j, joint in enumerate(PAPER_JOINTS):
            ours = m.get(f"{joint}.{metric}")
            if not isinstance(ours, int | float) or not ours > 0:
                return math.inf
            logs.append(math.log(float(ours) / TABLE_I[scen][law][metric][j]))
    return float(np.sqrt(np.mean(np.square(logs))))


def _cand_key(params: Mapping[str, Any], spec: CalibrationSpec) -> str:
    return json.dumps({d.param: params.get(d.param) for d in spec.search}, sort_keys=True)




Runner = Callable[[Sequence[tuple[sw.SweepSpec, Path]]], Sequence[Sequence[Mapping[str, Any]]]]


def run_calibration(spec: CalibrationSpec, out: Path, runner: Runner) -> dict[str, Any]:
    """Fit on the TDC row, predict the others; the report's numbers."""
    (recs,) = runner([(_fit_spec(spec), out / "fit")])
    by_cand: dict[str, dict[str, Mapping[str, Any]]] = {}
    for rec in recs:
        if rec.get("status") == "ok":
            by_cand.setdefault(_cand_key(rec["params"], spec), {})[
                str(rec["params"]["scenario"])] = rec["metrics"]
    scored = sorted(((residual(spec, "tdc", by_cand.get(_cand_key(c, spec), {})), i, c)
                     for i, c in enumerate(candidates(spec))), key=lambda x: (x[0], x[1]))
    best_res, _, best = scored[0]
    if not math.isfinite(best_res):
        raise SweepError(f"{spec.source}: no candidate plant ran every scenario without a fault")
    (preds,) = runner([(_predict_spec(spec, best), out / "predict")])
    rows: dict[str, dict[str, Mapping[str, Any]]] = {}
    for rec in preds:
        if rec.get("status") == "ok":
            rows.setdefault(str(rec["params"]["controller"]), {})[
                str(rec["params"]["scenario"])] = rec["metrics"]
    return {
        "fitted": best, "fit_residual": best_res,
        "candidates": len(scored), "finite": sum(math.isfinite(s) for s, _, _ in scored),
        "rows": {law: {scen: {f"{j}.{m}": rows.get(law, {}).get(scen, {}).get(f"{j}.{m}")
                              for j in PAPER_JOINTS for m in ("rms_error_deg", "rms_tau_nm")}
                       for scen in spec.scenarios} for law in ("tdc", *PREDICTED)},
        "residuals": {law: {"rms_error_deg": residual(spec, law, rows.get(law, {})),
                            "rms_tau_nm": residual(spec, law, rows.get(law, {}), "rms_tau_nm")}
                      for law in ("tdc", *PREDICTED)},
    }


def report_markdown(spec: CalibrationSpec, result: Mapping[str, Any], command: str,
                    conditions: str) -> str:
    fitted = ", ".join(f"{k.removeprefix('plant.')} = {v:.4g}" if isinstance(v, float)
                       else f"{k.removeprefix('plant.')} = {v}"
                       for k, v in result["fitted"].items())
    lines = [f"# {spec.name}: the plant fitted to Table I's TDC row", "", spec.description, "",
             f"Command: `{command}`. {conditions}", "",
             f"{result['candidates']} candidate plants ({result['finite']} ran every scenario),"
             f" TDC with the paper's gains, {spec.seconds:g} s of {', '.join(spec.scenarios)},"
             f" seed {spec.seed}. Fitted: {fitted}; fit residual (RMS of log(ours / paper)"
             f" over the TDC row's RMS errors) {result['fit_residual']:.3f}. ARTDC and TDARC"
             " are predictions on that plant: they took no part in the fit.", "",
             "| law | scenario | RMS error hip / knee / ankle (deg): ours (paper) |"
             " RMS tau (N m): ours (paper) |", "|---|---|---|---|"]
    for law, per_scen in result["rows"].items():
        for scen, m in per_scen.items():
            err = " / ".join(f"{_f(m.get(f'{j}.rms_error_deg'), 4)}"
                             f" ({TABLE_I[scen][law]['rms_error_deg'][i]:.3f})"
                             for i, j in enumerate(PAPER_JOINTS))
            tau = " / ".join(f"{_f(m.get(f'{j}.rms_tau_nm'), 2)}"
                             f" ({TABLE_I[scen][law]['rms_tau_nm'][i]:.2f})"
                             for i, j in enumerate(PAPER_JOINTS))
            lines.append(f"| {law}{' (fitted)' if law == 'tdc' else ' (predicted)'} | {scen} |"
                         f" {err} | {tau} |")
    lines += ["", "| law | residual of the RMS errors | residual of the RMS torques |",
              "|---|---|---|"]
    for law, r in result["residuals"].items():
        lines.append(f"| {law} | {r['rms_error_deg']:.3f} | {r['rms_tau_nm']:.3f} |")
    return "\n".join(lines) + "\n"


def _f(v: object, digits: int) -> str:
    return f"{v:.{digits}f}" if isinstance(v, int | float) else "-"
