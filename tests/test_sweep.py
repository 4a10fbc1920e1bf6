"""Sweeps (tdarc_hil.studies.sweep): specs, the in-process and the Dask engines, results on disk.

The Dask tests run on a real LocalCluster of two worker processes (one for the module): the
same results as a serial run, a worker killed mid-sweep with every result still there, an
interrupted sweep that resumes.
"""

from __future__ import annotations

import csv
import json
import os
import signal
import socket
import textwrap
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from tdarc_hil.base.errors import SweepError
from tdarc_hil.base.resources import configs_dir
from tdarc_hil.cli.main import main
from tdarc_hil.studies import sweep

distributed = pytest.importorskip("distributed", reason="the [sweep] extra is not installed")

PAPER_SPEC = """\
[sweep]
name = "small-map"
kind = "paper"

[fixed]
T = {T}
L = 0.001

[[axes]]
param = "controller"
values = ["tdc", "tdarc"]

[[axes]]
param = "b"
values = [1.0, 300.0]

[[axes]]
params = ["kp", "kd"]
start = 1.0
stop = 25.0
num = 3
scale = "log"

[[plots]]
kind = "map"
x = "kp"
y = "b"
panels = "controller"
"""


def write(tmp_path: Path, text: str, name: str = "spec.toml") -> Path:
    path = tmp_path / name
    path.write_text(textwrap.dedent(text))
    return path


def metrics_by_key(records: list[dict[str, Any]]) -> dict[str, Any]:
    return {r["key"]: (r["status"], r["params"], r["metrics"]) for r in records}


def read_jsonl(out: Path) -> list[dict[str, Any]]:
    return [json.loads(line) for line in (out / "results.jsonl").read_text().splitlines()]


@pytest.fixture(scope="module")
def cluster() -> Iterator[str]:
    """A LocalCluster of two single-threaded worker processes as the engine makes it, but a
    run is retried only once after its worker died (the engine's default: three times)."""
    import dask

    from tdarc_hil.studies.sweep.dask_engine import LOCAL_SCHEDULER_CONFIG

    with dask.config.set(LOCAL_SCHEDULER_CONFIG | {"distributed.scheduler.allowed-failures": 1}):
        lc = distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                                      host="127.0.0.1", dashboard_address="127.0.0.1:0")
    try:
        yield str(lc.scheduler_address)
    finally:
        lc.close()


@pytest.fixture(scope="module")
def serial_records(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    tmp = tmp_path_factory.mktemp("serial")
    spec = sweep.load_spec(write(tmp, PAPER_SPEC.format(T=2.0)))
    sweep.run_sweep(spec, tmp / "out", workers=0, plots=False)
    return metrics_by_key(read_jsonl(tmp / "out"))


# --- specs -----------------------------------------------------------------------------------


def test_a_spec_expands_to_the_grid_with_tied_parameters_and_defaults(tmp_path: Path) -> None:
    spec = sweep.load_spec(write(tmp_path, PAPER_SPEC.format(T=2.0)))
    assert len(spec.runs) == 2 * 2 * 3
    first, last = spec.runs[0].params, spec.runs[-1].params
    assert (first["controller"], first["b"], first["kp"]) == ("tdc", 1.0, 1.0)
    assert (last["controller"], last["b"], last["kp"]) == ("tdarc", 300.0, 25.0)
    assert all(r.params["kp"] == r.params["kd"] for r in spec.runs)
    assert sorted({r.params["kp"] for r in spec.runs}) == [1.0, 5.0, 25.0]
    # defaults of the kind are filled in, so a record says everything its run depended on
    assert first["gamma"] == 20.0 and first["eps"] == 0.1 and first["T"] == 2.0
    assert len({r.key for r in spec.runs}) == len(spec.runs)
    # the key is the parameters' digest: the same in another load, whatever the file's order
    assert [r.key for r in sweep.load_spec(write(tmp_path, PAPER_SPEC.format(T=2.0),
                                                 "again.toml")).runs] == [
        r.key for r in spec.runs]


def test_random_draws_are_seeded_and_shared_by_every_grid_point(tmp_path: Path) -> None:
    text = """\
        [sweep]
        name = "mc"
        kind = "paper"
        [[axes]]
        param = "controller"
        values = ["tdc", "tdarc"]
        [[axes]]
        param = "substeps"
        range = [1, 3]
        [random]
        samples = 5
        seed = 7
        [random.params]
        b = { uniform = [0.0, 300.0] }
        kp = { loguniform = [1.0, 100.0] }
        """
    a = sweep.load_spec(write(tmp_path, text))
    b = sweep.load_spec(write(tmp_path, text.replace("seed = 7", "seed = 8"), "b.toml"))
    assert len(a.runs) == 2 * 2 * 5
    assert {r.params["substeps"] for r in a.runs} == {1, 2}
    draws = [(float(r.params["b"]), float(r.params["kp"])) for r in a.runs]
    per_point = [draws[i:i + 5] for i in range(0, len(draws), 5)]
    assert all(p == per_point[0] for p in per_point)  # common random numbers
    assert len(set(per_point[0])) == 5
    assert all(0.0 <= x <= 300.0 and 1.0 <= k <= 100.0 for x, k in per_point[0])
    assert [(r.params["b"], r.params["kp"]) for r in a.runs] == [
        (r.params["b"], r.params["kp"]) for r in sweep.load_spec(
            write(tmp_path, text, "a2.toml")).runs]
    assert [r.params["b"] for r in b.runs] != [r.params["b"] for r in a.runs]


@pytest.mark.parametrize(("change", "message"), [
    (("kind = \"paper\"", "kind = \"pendulum\""),
     'sweep.kind = "pendulum": must be one of paper, emulator, function'),
    (("L = 0.001", "L = 0.001\ngama = 3.0"),
     "paper runs have no parameter 'gama'; did you mean gamma?"),
    (("values = [1.0, 300.0]", "values = [1.0, -3.0]"), "b = -3.0: must be >= 0"),
    (("values = [1.0, 300.0]", "values = [1.0, 1.0]"), "axes[1] repeats a value: [1.0, 1.0]"),
    (("start = 1.0", "start = 0.0"), 'axes[2].scale = "log": needs start and stop > 0'),
    (("L = 0.001", "L = 0.001\nkp = 2.0"), "axes[2] sets 'kp', which fixed sets too"),
    (("values = [\"tdc\", \"tdarc\"]", "values = [\"tdc\", \"pid\"]"),
     'controller = "pid": must be one of tdc, artdc, tdarc'),
    (("num = 3", "num = 3\nstep = 2"), "axes[2].step = 2: unknown key"),
], ids=["kind", "unknown-param", "out-of-range", "repeated-value", "log-from-zero",
        "set-twice", "bad-choice", "unknown-key"])
def test_a_bad_spec_is_refused_in_one_line_naming_the_key(
    tmp_path: Path, change: tuple[str, str], message: str,
) -> None:
    text = PAPER_SPEC.format(T=2.0).replace(*change)
    with pytest.raises(SweepError) as info:
        sweep.load_spec(write(tmp_path, text))
    assert message in str(info.value)
    assert "\n" not in str(info.value)
    assert not (tmp_path / "out").exists()


def test_the_shipped_specs_load() -> None:
    specs = {p.stem: sweep.load_spec(p) for p in sorted((configs_dir() / "sweeps").glob(
        "*.toml"))}
    assert {"fig1-map", "fig1-map-L", "fig2-map"} <= set(specs)
    fig1 = specs["fig1-map"]
    assert len(fig1.runs) == 2 * 40 * 40
    assert {r.params["controller"] for r in fig1.runs} == {"tdc", "tdarc"}
    assert {r.params["L"] for r in fig1.runs} == {0.001}
    assert {r.params["controller"] for r in specs["fig2-map"].runs} == {"artdc", "tdarc"}


# --- engines ---------------------------------------------------------------------------------


def test_two_dask_workers_give_the_serial_results(
    tmp_path: Path, cluster: str, serial_records: dict[str, Any],
) -> None:
    spec = sweep.load_spec(write(tmp_path, PAPER_SPEC.format(T=2.0)))
    report = sweep.run_sweep(spec, tmp_path / "out", scheduler=cluster, plots=True)
    assert (report.ran, report.ok, report.failed, report.workers) == (12, 12, 0, 2)
    records = read_jsonl(tmp_path / "out")
    assert metrics_by_key(records) == serial_records  # bit for bit, on other processes
    assert len({r["worker"] for r in records}) == 2  # both workers did some
    # the Fig. 1 pattern at small size: TDC at KP = KD = 1 and b = 300 diverges
    by = {(r["params"]["controller"], r["params"]["kp"], r["params"]["b"]): r["metrics"]
          for r in records}
    assert by[("tdc", 1.0, 300.0)]["diverged"] is True
    assert by[("tdc", 1.0, 300.0)]["t_diverged_s"] < 2.0
    assert by[("tdc", 25.0, 300.0)]["diverged"] is False
    with (tmp_path / "out" / "results.csv").open() as f:
        rows = list(csv.DictReader(f))
    assert [int(r["index"]) for r in rows] == list(range(12))  # in the spec's order
    assert {r["key"] for r in rows} == set(serial_records)
    assert (tmp_path / "out" / "map-b-vs-kp.png").stat().st_size > 10_000
    summary = (tmp_path / "out" / "summary.md").read_text()
    n_tdc = sum(not m["diverged"] for (c, _, _), m in by.items() if c == "tdc")
    assert f"| TDC | 6 | {n_tdc} | {6 - n_tdc} | 0 |" in summary
    meta = json.loads((tmp_path / "out" / "sweep.json").read_text())
    assert meta["status"] == "done" and meta["counts"]["ok"] == 12


def test_several_sweeps_on_one_engine_each_get_their_own_results(
    tmp_path: Path, cluster: str, serial_records: dict[str, Any],
) -> None:
    from tdarc_hil.studies.sweep.dask_engine import DaskEngine

    whole = sweep.load_spec(write(tmp_path, PAPER_SPEC.format(T=2.0)))
    # the same runs again with one axis fewer: a second sweep whose run keys are those of a
    # part of the first, so that the two streams share keys on the cluster
    part = sweep.load_spec(write(tmp_path, PAPER_SPEC.format(T=2.0).replace(
        'values = ["tdc", "tdarc"]', 'values = ["tdarc"]').replace(
        'name = "small-map"', 'name = "part"'), name="part.toml"))
    with DaskEngine(scheduler=cluster) as engine:
        before = engine.worker_cpu_s()
        reports = sweep.run_sweeps([(whole, tmp_path / "a"), (part, tmp_path / "b")],
                                   engine=engine, plots=False)
        after = engine.worker_cpu_s()
    assert len(before) == 2 and set(after) == set(before)
    assert sum(after.values()) > sum(before.values())  # the workers did the runs
    assert [(r.ran, r.failed) for r in reports] == [(12, 0), (6, 0)]
    assert metrics_by_key(read_jsonl(tmp_path / "a")) == serial_records
    b = metrics_by_key(read_jsonl(tmp_path / "b"))
    assert b == {k: v for k, v in serial_records.items() if k in b} and len(b) == 6
    with pytest.raises(SweepError, match="same folder"):
        sweep.run_sweeps([(whole, tmp_path / "c"), (part, tmp_path / "c")], workers=0)
    assert not (tmp_path / "c").exists()


@pytest.mark.allow_leaks("the nanny of the module's cluster starts a new worker; the"
                        " cluster fixture stops it")
def test_a_worker_killed_mid_sweep_loses_no_result(
    tmp_path: Path, cluster: str, serial_records: dict[str, Any],
) -> None:
    from tdarc_hil.studies.sweep.dask_engine import DaskEngine

    spec = sweep.load_spec(write(tmp_path, PAPER_SPEC.format(T=2.0)))
    with DaskEngine(scheduler=cluster) as engine:
        victim = next(iter(engine.worker_pids().values()))
        killed: list[int] = []
        store = sweep.ResultStore(tmp_path / "out", spec)
        store.open()
        try:
            for record in engine.map(spec, spec.runs):
                store.add(record)
                if not killed:  # after the first result: both workers are busy with runs
                    os.kill(victim, signal.SIGKILL)
                    killed.append(victim)
        finally:
            store.close()
        assert killed
        assert victim not in engine.worker_pids().values()  # the nanny started a new one
    records = read_jsonl(tmp_path / "out")
    assert len(records) == len(spec.runs)
    assert metrics_by_key(records) == serial_records


def test_an_interrupted_sweep_resumes_where_it_stopped(
    tmp_path: Path, cluster: str, serial_records: dict[str, Any],
) -> None:
    spec = sweep.load_spec(write(tmp_path, PAPER_SPEC.format(T=2.0)))
    out = tmp_path / "out"

    def stop_after_four(record: dict[str, Any], prog: sweep.Progress) -> None:
        if prog.done == 4:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        sweep.run_sweep(spec, out, scheduler=cluster, on_result=stop_after_four)
    first = read_jsonl(out)
    assert 4 <= len(first) < len(spec.runs)
    assert json.loads((out / "sweep.json").read_text())["status"] == "interrupted"
    with (out / "results.jsonl").open("a") as f:
        f.write('{"key": "torn line of a sweep killed while writ')  # and a torn last line
    report = sweep.run_sweep(spec, out, scheduler=cluster)
    assert report.skipped == len(first)
    assert report.ran == len(spec.runs) - len(first)
    records = [json.loads(line) for line in (out / "results.jsonl").read_text().splitlines()
               if line.endswith("}")]
    assert metrics_by_key(records) == serial_records
    again = sweep.run_sweep(spec, out, scheduler=cluster)  # nothing left: nothing runs
    assert (again.ran, again.skipped) == (0, len(spec.runs))


def test_a_failed_run_is_recorded_with_its_error_and_retried_only_when_asked(
    tmp_path: Path,
) -> None:
    spec = sweep.load_spec(write(tmp_path, """\
        [sweep]
        name = "squares"
        kind = "function"
        function = "tests.helpers.sweep_tasks:square"
        metrics = ["y"]
        [[axes]]
        param = "x"
        range = [0, 5]
        """))
    out = tmp_path / "out"
    report = sweep.run_sweep(spec, out, workers=0)
    assert (report.ran, report.ok, report.failed) == (5, 4, 1)
    by_x = {r["params"]["x"]: r for r in read_jsonl(out)}
    assert by_x[3]["status"] == "failed"
    assert by_x[3]["error"] == "ValueError: x = 3 is unlucky"
    assert "sweep_tasks.py" in by_x[3]["traceback"]
    assert by_x[4]["metrics"] == {"y": 16.0}
    assert sweep.run_sweep(spec, out, workers=0).ran == 0
    assert sweep.run_sweep(spec, out, workers=0, retry_failed=True).ran == 1


def test_an_output_folder_of_another_sweep_is_refused(tmp_path: Path) -> None:
    spec = sweep.load_spec(write(tmp_path, PAPER_SPEC.format(T=0.2)))
    sweep.run_sweep(spec, tmp_path / "out", workers=0, plots=False)
    other = sweep.load_spec(write(tmp_path, PAPER_SPEC.format(T=0.2).replace(
        "small-map", "other"), "other.toml"))
    with pytest.raises(SweepError, match="holds the results of sweep 'small-map', not"
                                               " 'other': give another --out"):
        sweep.run_sweep(other, tmp_path / "out", workers=0)


def test_emulator_runs_report_per_joint_metrics_and_gains(tmp_path: Path) -> None:
    spec = sweep.load_spec(write(tmp_path, """\
        [sweep]
        name = "emu"
        kind = "emulator"
        [fixed]
        seconds = 0.4
        [[axes]]
        param = "controller"
        values = ["tdc", "tdarc"]
        [[axes]]
        param = "controller.kp"
        values = [144.0, 36.0]
        """))
    assert spec.runs[0].params["scenario"] == "s1-slow"
    report = sweep.run_sweep(spec, tmp_path / "out", workers=0)
    assert (report.ran, report.ok) == (4, 4)
    records = read_jsonl(tmp_path / "out")
    soft = {r["params"]["controller"]: r["metrics"] for r in records
            if r["params"]["controller.kp"] == 36.0}
    by = {r["params"]["controller"]: r["metrics"] for r in records
          if r["params"]["controller.kp"] == 144.0}
    # the override reaches the daemon: a quarter of the stiffness tracks worse
    assert soft["tdc"]["r_knee.rms_error_deg"] > by["tdc"]["r_knee.rms_error_deg"]
    for law in ("tdc", "tdarc"):
        m = by[law]
        assert m["diverged"] is False and m["fault"] is None and m["cycles"] == 400
        assert 0.0 < m["r_knee.rms_error_deg"] < 1.0
        assert m["r_knee.max_abs_error_deg"] >= m["r_knee.rms_error_deg"]
        assert m["l_ankle_pitch.rms_tau_nm"] > 0.0
    assert by["tdc"]["right.max_c"] is None
    assert by["tdarc"]["right.max_c"] is not None and by["tdarc"]["right.max_c"] >= 0.0


def test_an_emulator_override_that_the_config_refuses_is_named(tmp_path: Path) -> None:
    path = write(tmp_path, """\
        [sweep]
        name = "emu"
        kind = "emulator"
        [[axes]]
        param = "controller.kp"
        values = [100.0, -1.0]
        """)
    with pytest.raises(SweepError, match=r"controller.kp = -1.0: out of range \(0, 1e\+06\]"):
        sweep.load_spec(path)


# --- the command -----------------------------------------------------------------------------


def test_the_command_runs_resumes_and_prints_json(
    tmp_path: Path, capsys: pytest.CaptureFixture[str],
) -> None:
    path = write(tmp_path, PAPER_SPEC.format(T=0.5))
    out = tmp_path / "out"
    assert main(["sweep", str(path), "--workers", "0", "--out", str(out), "--json"]) == 0
    first = json.loads(capsys.readouterr().out)
    assert (first["ran"], first["skipped"], first["engine"]) == (12, 0, "serial")
    assert "summary.md" in first["files"]
    assert main(["sweep", str(path), "--workers", "0", "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "12 runs, 12 done before, 0 run now" in text
    assert "| TDC | 6 |" in text


def _worker_settings() -> dict[str, object]:
    import dask

    return {key: dask.config.get(key) for key in (
        "distributed.worker.profile.enabled", "distributed.admin.tick.interval",
        "distributed.worker.memory.monitor-interval")}


def test_the_local_cluster_runs_without_dask_profiler_or_work_stealing(tmp_path: Path) -> None:
    """The engine's own cluster: its worker processes sample no stacks and tick once a
    second, its scheduler steals no work, and a sweep still runs on it."""
    from tdarc_hil.studies.sweep.dask_engine import DaskEngine

    spec = sweep.load_spec(write(tmp_path, PAPER_SPEC.format(T=0.5)))
    with DaskEngine(workers=1) as engine:
        settings = list(engine.client.run(_worker_settings).values())
        extensions = engine.client.run_on_scheduler(
            lambda dask_scheduler: sorted(dask_scheduler.extensions))
        report = sweep.run_sweep(spec, tmp_path / "out", engine=engine, plots=False)
    assert settings == [{"distributed.worker.profile.enabled": False,
                         "distributed.admin.tick.interval": "1s",
                         "distributed.worker.memory.monitor-interval": "1s"}]
    assert "stealing" not in extensions
    assert (report.ran, report.failed) == (12, 0)


def test_an_unreachable_scheduler_is_named_and_nothing_is_begun(
    tmp_path: Path, capsys: pytest.CaptureFixture[str],
) -> None:
    with socket.socket() as s:  # a port that nothing listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    path = write(tmp_path, PAPER_SPEC.format(T=0.5))
    out = tmp_path / "out"
    rc = main(["sweep", str(path), "--scheduler", f"tcp://127.0.0.1:{port}", "--out", str(out)])
    assert rc == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith(f"tdarc-hil: error: --scheduler tcp://127.0.0.1:{port}: cannot reach"
                          " the Dask scheduler (Connection refused)")
    assert err.endswith("is `dask scheduler` running there?")
    assert not out.exists()


def test_the_command_refuses_workers_zero_with_a_scheduler(
    tmp_path: Path, capsys: pytest.CaptureFixture[str],
) -> None:
    path = write(tmp_path, PAPER_SPEC.format(T=0.5))
    rc = main(["sweep", str(path), "--workers", "0", "--scheduler", "tcp://127.0.0.1:1"])
    assert rc == 2
    assert capsys.readouterr().err.strip() == (
        "tdarc-hil: error: --workers 0 runs in this process: it cannot go with --scheduler")


def test_a_monte_carlo_distribution_plot_counts_every_run(tmp_path: Path) -> None:
    spec = sweep.load_spec(write(tmp_path, """\
        [sweep]
        name = "mc"
        kind = "function"
        function = "tests.helpers.sweep_tasks:square"
        metrics = ["y"]
        [[axes]]
        param = "delay_s"
        values = [0.0, 0.001]
        [random]
        samples = 12
        seed = 3
        [random.params]
        x = { integers = [0, 5] }
        [[plots]]
        kind = "distribution"
        metric = "y"
        by = "delay_s"
        """))
    report = sweep.run_sweep(spec, tmp_path / "out", workers=0)
    # repeated draws of x are one run each: the runs are the distinct values drawn
    xs = sorted({r.params["x"] for r in spec.runs})
    assert report.ran == len(spec.runs) == 2 * len(xs)
    failed = sum(x == 3 for x in xs)
    ys = sorted(float(int(x) ** 2) for x in xs if x != 3)
    summary = (tmp_path / "out" / "summary.md").read_text()
    median = ys[len(ys) // 2] if len(ys) % 2 else (ys[len(ys) // 2 - 1] + ys[len(ys) // 2]) / 2
    assert f"| 0.0 | {len(xs)} | 0 | {failed} | {median:.4g} |" in summary
    assert (tmp_path / "out" / "dist-y.png").stat().st_size > 5_000


def test_a_paper_run_too_large_for_memory_is_refused_before_it_starts(tmp_path: Path) -> None:
    ten_minutes = PAPER_SPEC.format(T=600.0)
    assert sweep.load_spec(write(tmp_path, ten_minutes)).runs  # 6e5 samples: within limits
    with pytest.raises(SweepError, match=r"T / L = 600000000 samples, more than 10000000"
                                         r" \(31\.29 GiB kept in memory\): raise L or lower T"):
        sweep.load_spec(write(tmp_path, ten_minutes.replace("L = 0.001", "L = 1e-6")))


def test_a_huge_range_or_substeps_is_refused_before_anything_is_built(tmp_path: Path) -> None:
    spec = PAPER_SPEC.format(T=0.2) + '\n[[axes]]\nparam = "substeps"\nrange = [1, 1000000001]\n'
    with pytest.raises(SweepError, match="holds 1000000000 values, more than the 1000000 runs"):
        sweep.load_spec(write(tmp_path, spec))
    big = PAPER_SPEC.format(T=0.2).replace("L = 0.001", "L = 0.001\nsubsteps = 1000000000")
    with pytest.raises(SweepError, match=r"substeps = 1000000000: out of range \[1, 10000\]"):
        sweep.load_spec(write(tmp_path, big))


def test_out_into_a_folder_that_holds_no_sweep_is_refused(tmp_path: Path) -> None:
    out = tmp_path / "mine"
    out.mkdir()
    (out / "results.csv").write_text("my own data\n")
    spec = sweep.load_spec(write(tmp_path, PAPER_SPEC.format(T=0.2)))
    with pytest.raises(SweepError, match="holds files but no sweep"):
        sweep.run_sweep(spec, out, workers=0)
    assert (out / "results.csv").read_text() == "my own data\n"
