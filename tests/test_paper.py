"""The academic example (12): the qualitative claims of Figs. 1 and 2, and the CLI."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest

from tdarc_hil.base.errors import ConfigError, ParameterError
from tdarc_hil.base.resources import config_path
from tdarc_hil.cli.main import main
from tdarc_hil.studies import paper


@pytest.fixture(scope="module")
def fig1() -> dict[str, tuple[paper.PaperScenario, paper.RunResult]]:
    spec = paper.load_figure(config_path("paper/fig1.toml"))
    return {sc.label: (sc, r) for sc, r in paper.run_figure(spec)}


@pytest.fixture(scope="module")
def fig2() -> dict[str, tuple[paper.PaperScenario, paper.RunResult]]:
    spec = paper.load_figure(config_path("paper/fig2.toml"))
    return {sc.label: (sc, r) for sc, r in paper.run_figure(spec)}


def test_fig1_tdc_at_1ms_is_bounded_only_for_large_enough_gains(
    fig1: dict[str, tuple[paper.PaperScenario, paper.RunResult]],
) -> None:
    runs = [fig1[k] for k in ("(i)", "(ii)", "(iii)")]
    assert all(sc.controller == "tdc" and sc.L == 0.001 for sc, _ in runs)
    assert len({sc.b for sc, _ in runs}) == 1
    (sc1, r1), (sc2, r2), (sc3, r3) = runs
    assert sc1.kp < sc2.kp < sc3.kp
    assert not r1.bounded and not r2.bounded
    assert r3.bounded
    assert r3.max_abs_error < 0.2  # and it actually tracks


def test_fig1_instability_reappears_for_larger_delay_or_larger_b(
    fig1: dict[str, tuple[paper.PaperScenario, paper.RunResult]],
) -> None:
    sc3, _ = fig1["(iii)"]
    sc4, r4 = fig1["(iv)"]
    sc5, r5 = fig1["(v)"]
    assert (sc4.kp, sc4.kd, sc4.b) == (sc3.kp, sc3.kd, sc3.b) and sc4.L > sc3.L
    assert (sc5.kp, sc5.kd, sc5.L) == (sc3.kp, sc3.kd, sc3.L) and sc5.b > sc3.b
    assert not r4.bounded
    assert not r5.bounded


def test_fig2_artdc_fails_with_high_gains_where_tdarc_succeeds_with_low_gains(
    fig2: dict[str, tuple[paper.PaperScenario, paper.RunResult]],
) -> None:
    sa, ra = fig2["(a)"]
    sb, rb = fig2["(b)"]
    assert (sa.controller, sa.kp, sa.kd) == ("artdc", 200.0, 200.0)
    assert (sb.controller, sb.kp, sb.kd) == ("tdarc", 4.0, 4.0)
    assert sa.L == sb.L and sa.b == sb.b
    assert not ra.bounded
    assert rb.bounded
    assert abs(rb.e[rb.t > 8.0]).max() < 0.05  # settled close to the trajectory


def test_fig2_tdarc_is_robust_to_large_delay_and_large_b(
    fig1: dict[str, tuple[paper.PaperScenario, paper.RunResult]],
    fig2: dict[str, tuple[paper.PaperScenario, paper.RunResult]],
) -> None:
    sc_l, r_l = fig2["(c) large L"]
    sc_b, r_b = fig2["(d) large b"]
    assert r_l.bounded and r_b.bounded
    # larger than the delay at which TDC's scenario (iv) diverged, with far lower gains
    assert sc_l.L > fig1["(iv)"][0].L and sc_l.kp < fig1["(iv)"][0].kp
    # the b at which TDC with similar gains, scenarios (i)-(ii), diverged
    assert sc_b.b == fig1["(ii)"][0].b and sc_b.kp > fig1["(ii)"][0].kp
    assert sc_b.kp < fig1["(iii)"][0].kp


def test_divergence_stops_the_run_and_reports_where() -> None:
    r = paper.simulate("tdc", kp=1.0, kd=1.0, L=0.001, b=300.0, T=10.0)
    assert not r.bounded
    assert r.steps < 10_000
    assert abs(r.q[-1]) > paper.DIVERGENCE_LIMIT or not math.isfinite(r.q[-1])


def test_run_json_has_the_documented_fields(capsys: pytest.CaptureFixture[str]) -> None:
    rc = main(["paper", "run", "--controller", "tdarc", "--kp", "4", "--kd", "4",
               "--L", "0.001", "--b", "1", "--T", "2", "--json"])
    assert rc == 0
    out = json.loads(capsys.readouterr().out)
    assert set(out) == {"controller", "kp", "kd", "L", "b", "T", "bounded", "rms_error",
                        "max_abs_error", "steps"}
    assert out["controller"] == "tdarc" and out["bounded"] is True
    assert out["steps"] == 2000
    assert 0.0 < out["rms_error"] <= out["max_abs_error"]


@pytest.mark.parametrize(("fig", "rows"), [
    ("fig1", ["| (i) | TDC | 1 | 1 | 0.001 | 300 | diverged at t =",
              "| (iii) | TDC | 25 | 25 | 0.001 | 300 | bounded |"]),
    ("fig2", ["| (a) | ARTDC | 200 | 200 | 0.005 | 1 | diverged at t =",
              "| (b) | TDARC | 4 | 4 | 0.005 | 1 | bounded |"]),
])
def test_figure_command_writes_plot_and_table(tmp_path: Path, fig: str, rows: list[str],
                                              capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["paper", fig, "--out", str(tmp_path)]) == 0
    png = tmp_path / f"{fig}.png"
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    table = (tmp_path / f"{fig}.md").read_text()
    for row in rows:
        assert row in table
    assert rows[0][:8] in capsys.readouterr().out


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"L": 0.0}, "L = 0.0 must be a finite number > 0"),
        ({"T": -1.0}, "T = -1.0 must be a finite number > 0"),
        ({"b": float("nan")}, "b = nan must be a finite number >= 0"),
        ({"kp": -4.0}, "KP must be positive definite"),
    ],
)
def test_bad_run_parameters_are_named(kwargs: dict[str, float], message: str) -> None:
    args: dict[str, float] = {"kp": 4.0, "kd": 4.0}
    args.update(kwargs)
    with pytest.raises(ParameterError, match=message):
        paper.simulate("tdarc", **args)  # type: ignore[arg-type]


def test_bad_figure_file_is_named(tmp_path: Path) -> None:
    bad = tmp_path / "fig.toml"
    bad.write_text('title = "x"\nT = 1.0\n[[scenarios]]\nlabel = "a"\ncontroller = "tdc"\n'
                   'kp = 1.0\nkd = 1.0\nL = 0.001\nb = 1.0\nstiffness = 3\n')
    with pytest.raises(ConfigError, match=r"fig.toml: scenarios\[0\].stiffness = 3: unknown key;"):
        paper.load_figure(bad)


def test_cli_reports_errors_with_exit_code_2(tmp_path: Path,
                                             capsys: pytest.CaptureFixture[str]) -> None:
    rc = main(["paper", "fig1", "--scenarios", str(tmp_path / "missing.toml")])
    assert rc == 2
    assert "missing.toml: no such figure file" in capsys.readouterr().err
