"""Plots and the summary table of a sweep's results (:mod:`tdarc_hil.studies.sweep`).

``map``
    A stability map over two parameters, one panel per value of a third (the control law):
    bounded cells coloured by the log of an error metric, diverged cells red, failed cells
    grey, the boundary of the bounded region drawn in black. Runs that share a cell (seeds,
    random draws) are pooled: the cell shows the fraction bounded and the median metric.
``distribution``
    A metric's distribution per group (the control law), as box plots with every run drawn
    over them; diverged runs are counted in the label, not drawn.

:func:`draw_plots` writes ``<plot name>.png`` per plot and ``summary.md`` (one table per
plot) and returns the file names.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from tdarc_hil.studies.sweep.spec import PlotSpec, Record, Scalar, SweepSpec

DIVERGED_COLOUR = "#e07070"
FAILED_COLOUR = "#b0b0b0"


def _ordered_values(spec: SweepSpec, param: str, records: Sequence[Record]) -> list[Scalar]:
    """The values of a parameter in the spec's order (axis order), else sorted."""
    for ax in spec.axes:
        if param in ax.params:
            return list(ax.values)
    vals = {r["params"].get(param) for r in records}
    vals.discard(None)
    try:
        return sorted(vals)
    except TypeError:
        return sorted(vals, key=str)


def _default_metric(spec: SweepSpec) -> str:
    for col in spec.metric_columns:
        if "rms_error" in col:
            return col
    return ""


def _is_log(spec: SweepSpec, param: str) -> bool:
    return any(param in ax.params and ax.scale == "log" for ax in spec.axes)


def _edges(values: Sequence[float], log: bool) -> np.ndarray:
    v = np.asarray(values, dtype=float)
    if v.size == 1:
        return np.array([v[0] * 0.9, v[0] * 1.1]) if log else np.array([v[0] - 0.5, v[0] + 0.5])
    w = np.log(v) if log else v
    mid = (w[1:] + w[:-1]) / 2
    e = np.concatenate([[w[0] - (mid[0] - w[0])], mid, [w[-1] + (w[-1] - mid[-1])]])
    return np.exp(e) if log else e


def _label(v: Scalar) -> str:
    return str(v).upper() if isinstance(v, str) and v in ("tdc", "artdc", "tdarc") else str(v)


def map_cells(spec: SweepSpec, plot: PlotSpec, records: Sequence[Record]) -> dict[str, Any]:
    """The map's cells per panel: fraction bounded, median metric, counts."""
    metric = plot.metric or _default_metric(spec)
    xs = [float(v) for v in _ordered_values(spec, plot.x, records)]
    ys = [float(v) for v in _ordered_values(spec, plot.y, records)]
    panels: list[Scalar] = (_ordered_values(spec, plot.panels, records) if plot.panels
                            else [""])
    xi = {x: i for i, x in enumerate(xs)}
    yi = {y: i for i, y in enumerate(ys)}
    shape = (len(panels), len(ys), len(xs))
    n_ok = np.zeros(shape, dtype=int)
    n_bounded = np.zeros(shape, dtype=int)
    n_failed = np.zeros(shape, dtype=int)
    values: dict[tuple[int, int, int], list[float]] = {}
    pi = {p: i for i, p in enumerate(panels)}
    for r in records:
        p = r["params"]
        try:
            cell = (pi[p.get(plot.panels, "")] if plot.panels else 0,
                    yi[float(p[plot.y])], xi[float(p[plot.x])])
        except (KeyError, TypeError, ValueError):
            continue
        if r.get("status") != "ok":
            n_failed[cell] += 1
            continue
        m = r.get("metrics", {})
        n_ok[cell] += 1
        if not m.get("diverged", False):
            n_bounded[cell] += 1
            v = m.get(metric)
            if isinstance(v, int | float) and math.isfinite(v) and v > 0:
                values.setdefault(cell, []).append(float(v))
    median = np.full(shape, np.nan)
    for cell, vs in values.items():
        median[cell] = float(np.median(vs))
    with np.errstate(invalid="ignore", divide="ignore"):
        frac = np.where(n_ok > 0, n_bounded / np.maximum(n_ok, 1), np.nan)
    return {"metric": metric, "xs": xs, "ys": ys, "panels": panels, "n_ok": n_ok,
            "n_bounded": n_bounded, "n_failed": n_failed, "frac": frac, "median": median}


def plot_map(spec: SweepSpec, plot: PlotSpec, records: Sequence[Record], png: Path) -> str:
    """Draw a stability map; returns its Markdown summary table."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.colors import ListedColormap, LogNorm

    c = map_cells(spec, plot, records)
    panels, xs, ys, metric = c["panels"], c["xs"], c["ys"], c["metric"]
    xlog, ylog = _is_log(spec, plot.x), _is_log(spec, plot.y)
    xe, ye = _edges(xs, xlog), _edges(ys, ylog)
    finite = c["median"][np.isfinite(c["median"])]
    norm = LogNorm(vmin=float(finite.min()), vmax=float(finite.max())) if (
        finite.size and finite.max() > finite.min()) else None
    n = len(panels)
    fig, axes = plt.subplots(1, n, figsize=(4.6 * n + 1.2, 4.4), squeeze=False,
                             sharey=True, constrained_layout=True)
    mesh = None
    for k, ax in enumerate(axes[0]):
        frac = c["frac"][k]
        diverged = np.where(np.isfinite(frac) & (frac < 0.5), 1.0, np.nan)
        failed = np.where((c["n_failed"][k] > 0) & (c["n_ok"][k] == 0), 1.0, np.nan)
        ax.pcolormesh(xe, ye, failed, cmap=ListedColormap([FAILED_COLOUR]), shading="flat")
        ax.pcolormesh(xe, ye, diverged, cmap=ListedColormap([DIVERGED_COLOUR]), shading="flat")
        shown = np.where(np.isfinite(frac) & (frac >= 0.5), c["median"][k], np.nan)
        if norm is not None:
            mesh = ax.pcolormesh(xe, ye, shown, cmap="viridis", norm=norm, shading="flat")
        if np.isfinite(frac).any() and np.nanmin(frac) < 0.5 <= np.nanmax(frac) and (
                len(xs) > 1 and len(ys) > 1):
            ax.contour(xs, ys, np.nan_to_num(frac, nan=0.0), levels=[0.5], colors="k",
                       linewidths=1.2)
        for mx, my, label, panel in plot.marks:
            if panel and panel != str(panels[k]):
                continue
            ax.plot([mx], [my], marker="o", ms=5, mfc="white", mec="k")
            ax.annotate(label, (mx, my), xytext=(4, 4), textcoords="offset points",
                        fontsize=8)
        bounded = int(c["n_bounded"][k].sum())
        total = int(c["n_ok"][k].sum())
        head = f"{_label(panels[k])}: " if plot.panels else ""
        ax.set_title(f"{head}{bounded}/{total} runs bounded", fontsize=10)
        ax.set_xscale("log" if xlog else "linear")
        ax.set_yscale("log" if ylog else "linear")
        ax.set_xlabel(" = ".join(_axis_names(spec, plot.x)))
        if k == 0:
            ax.set_ylabel(" = ".join(_axis_names(spec, plot.y)))
    if mesh is not None:
        fig.colorbar(mesh, ax=axes[0].tolist(), label=f"{metric} (bounded runs)")
    fig.suptitle(plot.title or f"{spec.name}: red = diverged, black line = stability"
                 " boundary", fontsize=11)
    fig.savefig(png, dpi=110)
    plt.close(fig)

    lines = [f"### {plot.title or plot.name}", "",
             f"| {plot.panels or 'runs'} | runs | bounded | diverged | failed |"
             f" median {metric} (bounded) |", "|---|---|---|---|---|---|"]
    for k, p in enumerate(panels):
        ok = int(c["n_ok"][k].sum())
        b = int(c["n_bounded"][k].sum())
        vals = c["median"][k][np.isfinite(c["median"][k])]
        med = f"{float(np.median(vals)):.4g}" if vals.size else "-"
        lines.append(f"| {_label(p) or 'all'} | {ok + int(c['n_failed'][k].sum())} | {b} |"
                     f" {ok - b} | {int(c['n_failed'][k].sum())} | {med} |")
    lines += ["", boundary_table(c, plot)]
    return "\n".join(lines) + "\n"


def boundary_table(c: dict[str, Any], plot: PlotSpec, rows: int = 5) -> str:
    """Where the bounded region starts and ends along x, at a few values of y, per panel."""
    ys, xs, panels = c["ys"], c["xs"], c["panels"]
    picks = sorted({round(i * (len(ys) - 1) / (rows - 1)) for i in range(rows)})
    head = f"| {plot.y} | " + " | ".join(
        f"{_label(p) + ': ' if plot.panels else ''}bounded {plot.x}" for p in panels) + " |"
    out = [head, "|---|" + "---|" * len(panels)]
    for j in picks:
        cells = []
        for k in range(len(panels)):
            ok = np.isfinite(c["frac"][k][j]) & (c["frac"][k][j] >= 0.5)
            if not ok.any():
                cells.append("none")
                continue
            idx = np.flatnonzero(ok)
            gaps = "" if idx[-1] - idx[0] + 1 == idx.size else " (with gaps)"
            cells.append(f"{xs[idx[0]]:.4g} to {xs[idx[-1]]:.4g}{gaps}")
        out.append(f"| {ys[j]:.4g} | " + " | ".join(cells) + " |")
    return "\n".join(out) + "\n"


def _axis_names(spec: SweepSpec, param: str) -> tuple[str, ...]:
    for ax in spec.axes:
        if param in ax.params:
            return ax.params
    return (param,)


def plot_distribution(spec: SweepSpec, plot: PlotSpec, records: Sequence[Record],
                      png: Path) -> str:
    """Box plots of a metric per group (and panel); returns its Markdown summary table."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    groups = _ordered_values(spec, plot.by, records) if plot.by else [""]
    panels = _ordered_values(spec, plot.panels, records) if plot.panels else [""]
    fig, axes = plt.subplots(1, len(panels), figsize=(2.2 + 1.3 * len(groups) * len(panels)
                                                      + 1.0, 4.0),
                             squeeze=False, sharey=True, constrained_layout=True)
    lines = [f"### {plot.title or plot.name}", "",
             f"| {plot.panels + ' | ' if plot.panels else ''}{plot.by or 'runs'} | runs |"
             f" diverged | failed | median | p10 | p90 | max |",
             "|---|" + "---|" * (8 if plot.panels else 7)]
    rng = np.random.default_rng(0)  # jitter of the drawn points only
    for k, ax in enumerate(axes[0]):
        data, labels = [], []
        for g in groups:
            sel = [r for r in records
                   if (not plot.by or r["params"].get(plot.by) == g)
                   and (not plot.panels or r["params"].get(plot.panels) == panels[k])]
            failed = sum(r.get("status") != "ok" for r in sel)
            ok = [r for r in sel if r.get("status") == "ok"]
            div = sum(bool(r["metrics"].get("diverged", False)) for r in ok)
            vals = np.array([float(r["metrics"][plot.metric]) for r in ok
                             if not r["metrics"].get("diverged", False)
                             and isinstance(r["metrics"].get(plot.metric), int | float)])
            data.append(vals)
            labels.append(f"{_label(g)}\nn={len(sel)}" + (f", {div} div." if div else ""))
            pfx = f"| {_label(panels[k])} " if plot.panels else ""
            if vals.size:
                q10, q50, q90 = np.percentile(vals, [10, 50, 90])
                lines.append(f"{pfx}| {_label(g) or 'all'} | {len(sel)} | {div} | {failed} |"
                             f" {q50:.4g} | {q10:.4g} | {q90:.4g} | {vals.max():.4g} |")
            else:
                lines.append(f"{pfx}| {_label(g) or 'all'} | {len(sel)} | {div} | {failed} |"
                             " - | - | - | - |")
        pos = np.arange(1, len(groups) + 1)
        shown = [d if d.size else np.array([np.nan]) for d in data]
        ax.boxplot(shown, positions=pos, widths=0.55, showfliers=False)
        for i, d in enumerate(data):
            if d.size:
                ax.plot(pos[i] + rng.uniform(-0.15, 0.15, d.size), d, ".", ms=3, alpha=0.5,
                        color="tab:blue")
        ax.set_xticks(pos, labels, fontsize=8)
        if plot.panels:
            ax.set_title(f"{plot.panels} = {panels[k]}", fontsize=9)
        if k == 0:
            ax.set_ylabel(plot.metric)
        ax.grid(True, axis="y", alpha=0.3)
    fig.suptitle(plot.title or f"{spec.name}: {plot.metric}", fontsize=11)
    fig.savefig(png, dpi=110)
    plt.close(fig)
    return "\n".join(lines) + "\n"


def draw_plots(spec: SweepSpec, records: Sequence[Record], out: Path) -> list[str]:
    """Every plot of the spec from its records, and ``summary.md``; the file names."""
    files, tables = [], [f"## {spec.name}" + (f": {spec.description}" if spec.description
                                              else ""), ""]
    for plot in spec.plots:
        png = out / f"{plot.name}.png"
        if plot.kind == "map":
            tables.append(plot_map(spec, plot, records, png))
        else:
            tables.append(plot_distribution(spec, plot, records, png))
        files.append(png.name)
    (out / "summary.md").write_text("\n".join(tables))
    files.append("summary.md")
    return files
