"""The report's plots: one leg's panels when the legs ran identically, both when they differ."""

from __future__ import annotations

import struct
from pathlib import Path

import numpy as np
import pytest

from tdarc_hil.analysis.plots import Plotter, legs_mirror, plot_run, run_figures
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


def test_a_figure_whose_process_ended_is_drawn_here(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    sc = Scenario.load(config_path("scenarios/s1-slow.toml"))
    figures = run_figures(_recorder(1e-3), sc, tmp_path, "t")
    with Plotter(1) as plotter:
        proc = plotter._workers[0][0]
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
