"""The report's plots: one leg's panels when the legs ran identically, both when they differ."""

from __future__ import annotations

import struct
from pathlib import Path

import numpy as np
import pytest

from tdarc_hil.analysis.plots import (
    Figure,
    Plotter,
    compare_figures,
    compare_layouts,
    draw,
    legs_mirror,
    plot_run,
    prepare,
    pyplot,
    run_figures,
    run_layouts,
)
from tdarc_hil.analysis.record import RunRecorder
from tdarc_hil.base.resources import config_path
from tdarc_hil.loop.daemon import CycleSample, DaemonState
from tdarc_hil.model.scenario import Scenario


def _recorder(left_offset: float) -> RunRecorder:
    rec = RunRecorder(100, n_joints=6)
    for k in range(100):
        leg = np.array([0.1, -0.2, 0.1]) * np.sin(k / 10)
        q = np.concatenate([leg, leg + left_offset])
        gains = np.tile([1e-3 * k, 2e-4 * k, 3e-3 * k, 0.0, 0.0, 0.0], (2, 1))  # GAIN_NAMES
        rec.on_cycle(CycleSample(cycle=k, t_ns=k * 1_000_000, state=DaemonState.RUNNING, q=q,
                        q_d=q + 1e-4, dq=q * 0, dq_d=q * 0, tau=2 * q, gains=gains,
                        lateness_ns=0, compute_ns=0, end_to_end_ns=0))
    return rec


def _png_width(path: Path) -> int:
    width: int = struct.unpack(">I", path.read_bytes()[16:20])[0]
    return width


def test_identical_legs_get_one_column_and_different_legs_two(tmp_path: Path) -> None:
    sc = Scenario.load(config_path("scenarios/s1-slow.toml"))
    same, differ = _recorder(0.0), _recorder(1e-3)
    assert legs_mirror(same) and not legs_mirror(differ)
    (tmp_path / "same").mkdir()
    (tmp_path / "differ").mkdir()
    one = plot_run(same, sc, tmp_path / "same", "t")
    two = plot_run(differ, sc, tmp_path / "differ", "t")
    for a, b in zip(one, two, strict=True):
        assert a.name == b.name
        assert _png_width(a) == 600 and _png_width(b) == 1150, a.name



def test_a_plotter_draws_the_same_pngs_as_this_process(tmp_path: Path) -> None:
    sc = Scenario.load(config_path("scenarios/s2.toml"))  # phase lines too
    rec = _recorder(1e-3)
    here, there = tmp_path / "here", tmp_path / "there"
    here.mkdir()
    there.mkdir()
    ours = plot_run(rec, sc, here, "t")
    with Plotter(2) as plotter:
        theirs = plot_run(rec, sc, there, "t", plotter=plotter)
    assert [p.parent for p in theirs] == [there] * 3
    assert [p.name for p in theirs] == [p.name for p in ours]
    for a, b in zip(ours, theirs, strict=True):
        assert a.read_bytes() == b.read_bytes(), a.name


@pytest.mark.parametrize("left_offset", [0.0, 1e-3])
def test_figures_prepared_ahead_are_the_pngs_drawn_here(
        tmp_path: Path, caplog: pytest.LogCaptureFixture, left_offset: float) -> None:
    """The demo's plots, prepared during the run for mirrored legs: filled in when the legs
    mirror, built afresh when they do not; the same bytes as drawn here either way, each
    drawn by one of the three processes."""
    sc = Scenario.load(config_path("scenarios/s2.toml"))
    rec = _recorder(left_offset)
    here, there = tmp_path / "here", tmp_path / "there"
    here.mkdir()
    there.mkdir()
    ours = plot_run(rec, sc, here, "t")
    with Plotter(3) as plotter:
        plotter.prepare(run_layouts(sc, there, "t"))
        theirs = plotter.draw(run_figures(rec, sc, there, "t"))
    assert "here" not in caplog.text  # no figure fell back to this process
    for a, b in zip(ours, theirs, strict=True):
        assert a.name == b.name and a.read_bytes() == b.read_bytes(), a.name


def _series(seed: int) -> dict[str, dict[str, np.ndarray]]:
    rng = np.random.default_rng(seed)
    t = np.arange(300) * 0.01
    return {law: {"t_s": t, "e_deg": rng.normal(0, 0.1, (300, 6)),
                  "tau_nm": rng.normal(0, 2, (300, 6)),
                  "gains": np.abs(rng.normal(0, 1, (300, 2, 3)))}
            for law in ("tdc", "artdc", "tdarc")}


def test_compare_figures_prepared_ahead_are_the_pngs_drawn_here(tmp_path: Path) -> None:
    sc = Scenario.load(config_path("scenarios/s2.toml"))
    figures = compare_figures(_series(1), sc, tmp_path, "title")
    for layout, figure in zip(compare_layouts(sc, tmp_path, "another title"), figures,
                              strict=True):
        ahead = tmp_path / f"ahead-{figure.path.name}"
        draw(Figure(figure.kind, ahead, figure.title, figure.phase_t0_s, figure.data),
             prepare(Figure(layout.kind, ahead, layout.title, layout.phase_t0_s,
                            layout.data)))
        assert draw(figure).read_bytes() == ahead.read_bytes(), figure.path.name


def test_a_figure_is_the_png_of_its_lines_plotted_with_their_data(tmp_path: Path) -> None:
    """Lines are created empty and filled in afterwards (so that a figure can be built
    ahead); that is the picture pyplot draws from plot(t, values), byte for byte."""
    sc = Scenario.load(config_path("scenarios/s2.toml"))
    figure = run_figures(_recorder(1e-3), sc, tmp_path, "t")[0]
    d = figure.data
    plt = pyplot()
    fig, axes = plt.subplots(3, 2, figsize=(11.5, 7), sharex=True, squeeze=False)
    for j, name in enumerate(d["names"]):
        ax = axes[j % 3, j // 3]
        ax.plot(d["t"], d["values"][:, j], lw=0.6, color=d["color"])
        ax.set_title(name, fontsize=9)
        ax.set_ylabel(d["ylabel"])
        ax.grid(True, alpha=0.3)
        for t0 in figure.phase_t0_s:
            ax.axvline(t0, color="0.6", lw=0.6, ls="--")
    for ax in axes[-1]:
        ax.set_xlabel("t (s)")
    fig.suptitle(figure.title)
    fig.tight_layout()
    fig.savefig(tmp_path / "direct.png", dpi=100)
    plt.close(fig)
    assert draw(figure).read_bytes() == (tmp_path / "direct.png").read_bytes()


def test_a_figure_whose_process_ended_is_drawn_here(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    sc = Scenario.load(config_path("scenarios/s1-slow.toml"))
    figures = run_figures(_recorder(1e-3), sc, tmp_path, "t")
    with Plotter(1) as plotter:
        proc = plotter._proc
        assert proc is not None
        proc.kill()
        proc.wait()
        paths = plotter.draw(figures)
    assert [p.name for p in paths] == ["tracking_error.png", "torque.png", "gains.png"]
    assert all(_png_width(p) == 1150 for p in paths)
    assert "drawing" in caplog.text and "here" in caplog.text


def test_a_plotter_without_processes_draws_here(tmp_path: Path) -> None:
    sc = Scenario.load(config_path("scenarios/s1-slow.toml"))
    with Plotter(0) as plotter:
        paths = plot_run(_recorder(0.0), sc, tmp_path, "t", plotter=plotter)
    assert [_png_width(p) for p in paths] == [600, 600, 600]
