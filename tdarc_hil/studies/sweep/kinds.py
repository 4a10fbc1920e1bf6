"""The run kinds of a sweep: their parameters, preparing a spec's runs (client side) and
running one (worker side).

``paper`` runs system (12) (:mod:`tdarc_hil.studies.paper`), ``emulator`` the daemon and the
emulator in lock-step, ``function`` a ``module:function`` of the user's. :func:`expand` fills a
spec's runs, :func:`execute` runs one on whichever worker.
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import importlib
import itertools
import logging
import math
import os
import socket
import time
import traceback
import warnings
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from tdarc_hil import __version__
from tdarc_hil.base.errors import ConfigError, SweepError
from tdarc_hil.base.inputs import Table, did_you_mean
from tdarc_hil.model.config import read_toml, robot_from_dict
from tdarc_hil.model.params import ControllerKind
from tdarc_hil.studies.sweep.spec import (
    DEFAULT_METRIC_GROUPS,
    MAX_RUNS,
    METRIC_GROUPS,
    Axis,
    Params,
    Record,
    Run,
    Scalar,
    SweepSpec,
    canonical,
    draw_samples,
    read_spec,
    run_key,
    short_params,
)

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
                    f"{spec.source}: run {short_params(p)}: T / L = {samples} samples, more than"
                    f" {MAX_PAPER_SAMPLES} ({samples * 56 / 2**30:.2f} GiB kept in memory):"
                    " raise L or lower T")
            if samples * substeps > MAX_PAPER_RK4_STEPS:
                raise SweepError(
                    f"{spec.source}: run {short_params(p)}: {samples} samples x {substeps} substeps"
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
                raise SweepError(f"{spec.source}: run {short_params(p)}: {err}") from err
            p["controller"] = sorted({leg.controller.value for leg in cfg.legs})[0] if (
                p.get("controller") is None) else p["controller"]
            p["seconds"] = seconds
            return p

        # The context is filled while the runs are expanded (the files the runs name).
        return {"files": files}, fill

    def key_context(self, params: Params, context: Mapping[str, Any]) -> dict[str, Any]:
        files = context["files"]
        return {what: hashlib.sha256(canonical(files[str(params[what])]["data"]).encode())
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


# --- a spec's runs ----------------------------------------------------------------------------


def load_spec(path: str | Path) -> SweepSpec:
    """Read, validate and expand a sweep spec; SweepError naming file, key and value."""
    try:
        return expand(read_spec(path))
    except SweepError:
        raise
    except ConfigError as err:
        raise SweepError(str(err)) from err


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
    return expand(spec, [dict(row) for row in rows])


def expand(spec: SweepSpec, rows: Sequence[Params] | None = None) -> SweepSpec:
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
