"""The Monte Carlo study: statistics on known numbers, outcomes, executors (local processes and a Dask
LocalCluster give identical tables), failed and unsettled runs counted, worker deaths, interrupts, plots.

The studies are short (1 s runs, window 1 s and δ = 10 m so that the runs do settle, at 0.3–0.7 s).
"""

from __future__ import annotations

import csv
import io
import json
import math
import textwrap
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from quadfleet.analysis import montecarlo as mc
from quadfleet.analysis.metrics import population_statistics
from quadfleet.analysis.report import analyze_log
from quadfleet.analysis.runseries import load_run
from quadfleet.cli.main import main
from quadfleet.runlog.reader import read_log

#: 1 s studies: no hold time (the default, one 2π s period of the disturbance, is longer than the window)
SHORT = ("--runs", "3", "--methods", "aftntsc,ccfc", "--set", "duration=1", "--window", "1", "--threshold", "10",
         "--hold", "0")  # fmt: skip
TABLE_FILES = ("table1.md", "table1.csv", "runs.csv", "samples.json")


def cli(*args: str, env: dict | None = None):
    return CliRunner().invoke(main, ["montecarlo", *map(str, args)], env=env, catch_exceptions=False)


def without_execution(path: Path) -> dict:
    d = json.loads(path.read_text())
    del d["execution"]
    return d


@pytest.fixture(scope="module")
def local_study(tmp_path_factory):
    out = tmp_path_factory.mktemp("mc") / "local2"
    res = cli(*SHORT, "--workers", "2", "-q", "--json", "-o", out)
    assert res.exit_code == 0, res.output
    return out, res


# --- statistics and outcomes on known numbers -----------------------------------------------------------


def test_population_statistics_on_known_numbers():
    s = population_statistics([4.6, 4.7, 4.8, None, math.nan])
    assert (s.n, s.failures) == (3, 2)
    assert s.mean == pytest.approx(4.7, abs=1e-12)
    assert s.variance == pytest.approx(0.02 / 3, abs=1e-12)  # divide by n = 3, not n - 1
    assert (s.min, s.max) == (4.6, 4.8)
    # identical values: the rounded mean of three 3.3 is 3.2999999999999994 and the plain two-pass
    # variance around it 1.972e-31; the statistics must be exactly 3.3 and 0
    same = population_statistics([3.3, 3.3, 3.3])
    assert same.mean == 3.3 and same.variance == 0.0


def test_table1_of_identical_convergence_times_has_zero_variance():
    # every run settles at 3.3 s (a study without randomness): Table 1 says variance 0, not 1.972e-31
    recs = [_rec(k, tc=3.3) for k in (1, 2, 3)]
    (row,) = mc.table_rows({"aftntsc": mc.method_summary(recs, (0.1,))})
    assert (row["n"], row["mean_s"], row["variance_s2"], row["min_s"], row["max_s"]) == (3, 3.3, 0.0, 3.3, 3.3)


def _rec(run, status="completed", tc=None, **kw):
    return {"index": run - 1, "method": "aftntsc", "run": run, "status": status, "convergence_time_s": tc, **kw}


def test_classify_and_method_summary_on_known_records():
    recs = [_rec(1, tc=1.0), _rec(2, tc=2.0), _rec(3, tc=3.0), _rec(4, tc=6.0)]
    recs += [_rec(5, convergence_reason="still above"), _rec(6, status="diverged", reason="NaN", tc=0.5)]
    recs += [_rec(7, tc=1.0, analysis_error="broken log")]
    assert [mc.classify(r) for r in recs] == ["settled"] * 4 + ["not_settled", "failed", "failed"]
    s = mc.method_summary(recs, (0.1,))
    st = s["convergence_time_s"]
    assert (st["n"], st["failures"]) == (4, 3)
    assert st["mean"] == 3.0 and st["variance"] == 3.5  # ((-2)² + (-1)² + 0² + 3²) / 4
    assert (st["min"], st["max"]) == (1.0, 6.0)
    assert (s["settled"], s["not_settled"], s["failed_runs"], s["runs"]) == (4, 1, 2, 7)
    (row,) = mc.table_rows({"aftntsc": s})
    assert row == {
        "method": "aftntsc",
        "runs": 7,
        "n": 4,
        "mean_s": 3.0,
        "variance_s2": 3.5,
        "min_s": 1.0,
        "max_s": 6.0,
        "failures": 3,
        "not_settled": 1,
        "failed_runs": 2,
    }
    assert mc.failure_reason(recs[5]) == "diverged: NaN"
    assert mc.failure_reason(recs[4]) == "still above"


@pytest.mark.parametrize(
    "spec, address",
    [
        ("local", None),
        ("dask://127.0.0.1:8786", "tcp://127.0.0.1:8786"),
        ("dask://scheduler-1:9", "tcp://scheduler-1:9"),
    ],
)
def test_executor_addresses(spec, address):
    assert mc.dask_address(spec) == address


@pytest.mark.parametrize("spec", ["dask://host", "tcp://h:1", "dask://h:0", "dask://h:70000", "threads"])
def test_bad_executor_is_an_input_error(spec, tmp_path):
    with pytest.raises(mc.ExecutorError):
        mc.dask_address(spec)
    res = cli("--runs", "1", "--methods", "ccfc", "--executor", spec, "-o", tmp_path / "x")
    assert res.exit_code == 2 and "--executor" in res.stderr
    assert not (tmp_path / "x").exists()


@pytest.mark.parametrize(
    "args, text",
    [
        (("--methods", "aftntsc,pid"), "unknown method"),
        (("--methods", "ftc,ftc"), "twice"),
        (("--set", "method=ftc"), "--methods"),
        (("--set", "outer.no_such_gain=1"), "no_such_gain"),
        (("--set", "duration=0.0005"), "duration"),
    ],
)
def test_bad_input_exits_2_and_writes_nothing(args, text, tmp_path):
    res = cli("--runs", "1", *args, "-o", tmp_path / "x")
    assert res.exit_code == 2, res.output
    assert text in res.stderr
    assert not (tmp_path / "x").exists()


# --- executors ----------------------------------------------------------------------------------------


def test_local_study_outputs(local_study):
    out, res = local_study
    summary = json.loads((out / "summary.json").read_text())
    assert json.loads(res.stdout) == summary  # --json prints the summary
    assert [r["method"] for r in summary["table"]] == ["aftntsc", "ccfc"]
    for row in summary["table"]:
        assert (row["runs"], row["n"], row["failures"]) == (3, 3, 0)
        assert 0.2 < row["min_s"] <= row["mean_s"] <= row["max_s"] < 1.0
    assert sorted(p.name for p in (out / "runs").iterdir()) == [
        f"{m}-{r:03d}.mcap" for m in ("aftntsc", "ccfc") for r in (1, 2, 3)
    ]
    # Table 1 is the population statistics of the per-run T_c, and those are what `analyze` reports
    for m, row in zip(("aftntsc", "ccfc"), summary["table"]):
        recs = [r for r in summary["runs"] if r["method"] == m]
        reports = [analyze_log(out / r["log"], threshold=10, window=1, hold=0) for r in recs]
        tc = [rep["convergence_time_s"] for rep in reports]
        assert [r["convergence_time_s"] for r in recs] == tc
        for r, rep in zip(recs, reports):  # each run's peak command, as analyze reports it, in the record
            assert (r["peak_thrust_N"], r["peak_torque_Nm"]) == (rep["peak_thrust_N"]["value"],
                                                                  rep["peak_torque_Nm"]["value"])  # fmt: skip
        st = population_statistics(tc)
        assert (row["mean_s"], row["variance_s2"], row["min_s"], row["max_s"]) == (st.mean, st.variance, st.min, st.max)
    csv_lines = (out / "table1.csv").read_text().splitlines()
    assert csv_lines[0] == ",".join(mc.TABLE_COLUMNS) and len(csv_lines) == 3
    runs = list(csv.DictReader(io.StringIO((out / "runs.csv").read_text())))
    assert [float(r["peak_thrust_N"]) for r in runs] == [r["peak_thrust_N"] for r in summary["runs"]]
    md = (out / "table1.md").read_text()
    assert "| aftntsc | 3 | 3 |" in md and "population variance" in md


def test_each_method_starts_from_the_saved_draws(local_study):
    out, _ = local_study
    samples = json.loads((out / "samples.json").read_text())
    for r in (1, 3):
        draw = samples["draws"][r - 1]
        for m in ("aftntsc", "ccfc"):
            sc = load_run(out / "runs" / f"{m}-{r:03d}.mcap").scenario
            assert sc["method"] == m
            assert np.array_equal(sc["fleet"]["initial_position"], draw["initial_position"])
            assert np.array_equal(sc["fleet"]["initial_quaternion"], draw["initial_quaternion"])
            assert sc["seed"] == samples["run_seeds"][r - 1]  # the run's random faults: the same for every method
    assert len(set(samples["run_seeds"])) == 3 and samples["run_seeds"][0] == mc.run_seed(samples["seed"], 0, 0)


def test_the_scenario_seed_still_changes_the_runs_seeds(tmp_path):
    """``--seed`` fixes the initial states; ``--set seed=...`` (a sweep over it) must still change the
    runs' fault realisations."""

    def seeds(scenario_seed: int) -> list[int]:
        settings = mc.StudySettings(methods=("ftc",), runs=2, seed=5, overrides=(f"seed={scenario_seed}",))
        return [t.scenario["seed"] for t in mc.prepare_study(settings, tmp_path / f"s{scenario_seed}").tasks]

    one, two = seeds(1), seeds(2)
    assert len(set(one + two)) == 4 and seeds(1) == one


def test_every_run_draws_its_own_link_failures(tmp_path):
    """With a link-failure model the runs of a study see different outage histories (their scenario
    seeds differ), and run r of every method the same one."""
    args = ("--runs", "2", "--methods", "aftntsc,ftc", "--set", "duration=2", "--window", "2", "--hold", "0",
            "--set", "faults.links.failure_rate=2", "-q", "-o", tmp_path / "f")  # fmt: skip
    assert cli(*args).exit_code == 0

    def outages(name: str) -> np.ndarray:
        run = read_log(tmp_path / "f" / "runs" / name, {"/signals/links": ["link_active"]})
        return run.series["/signals/links"]["link_active"]

    a1, a2, f1 = outages("aftntsc-001.mcap"), outages("aftntsc-002.mcap"), outages("ftc-001.mcap")
    assert not np.array_equal(a1, a2) and np.array_equal(a1, f1) and not a1.all()


def test_one_worker_gives_identical_tables(local_study, tmp_path):
    out, _ = local_study
    res = cli(*SHORT, "--workers", "1", "-q", "-o", tmp_path / "w1")
    assert res.exit_code == 0, res.output
    for name in TABLE_FILES:
        assert (tmp_path / "w1" / name).read_text() == (out / name).read_text(), name
    assert without_execution(tmp_path / "w1" / "summary.json") == without_execution(out / "summary.json")
    assert "| aftntsc | 3 | 3 |" in res.stdout  # without --json the table is printed


def test_dask_local_cluster_gives_identical_tables(local_study, tmp_path):
    distributed = pytest.importorskip("distributed")
    out, _ = local_study
    with distributed.LocalCluster(
        n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1", dashboard_address=None
    ) as cluster:
        address = cluster.scheduler_address.replace("tcp://", "dask://")
        res = cli(*SHORT, "--executor", address, "-q", "-o", tmp_path / "dask")
    assert res.exit_code == 0, res.output
    for name in TABLE_FILES:
        assert (tmp_path / "dask" / name).read_text() == (out / name).read_text(), name
    assert without_execution(tmp_path / "dask" / "summary.json") == without_execution(out / "summary.json")
    ex = json.loads((tmp_path / "dask" / "summary.json").read_text())["execution"]
    assert ex["executor"] == address and ex["workers"] == 2


# --- failures -------------------------------------------------------------------------------------------


def test_diverging_runs_are_counted_with_their_reason(tmp_path):
    tmp = tmp_path / "tmp"
    tmp.mkdir()
    args = ("--runs", "2", "--methods", "aftntsc", "--set", "duration=0.05", "--no-logs", "-q")
    res = cli(
        *args, "--set", "safety.quaternion_drift_tolerance=1e-300", "-o", tmp_path / "d", env={"TMPDIR": str(tmp)}
    )
    assert res.exit_code == 0, res.output
    s = json.loads((tmp_path / "d" / "summary.json").read_text())
    (row,) = s["table"]
    assert (row["runs"], row["n"], row["failures"], row["failed_runs"], row["not_settled"]) == (2, 0, 2, 2, 0)
    assert row["mean_s"] is None and row["variance_s2"] is None
    assert [f["run"] for f in s["failures"]] == [1, 2]
    assert all(f["outcome"] == "failed" and "quaternion" in f["reason"] for f in s["failures"])
    assert all(r["status"] == "diverged" and r["log"] is None for r in s["runs"])
    assert res.stderr.count("run failed: aftntsc run") == 2
    assert not (tmp_path / "d" / "runs").exists() and list(tmp.iterdir()) == []  # temporary logs deleted
    assert "## Runs not in the mean" in (tmp_path / "d" / "table1.md").read_text()


def test_runs_that_never_settle_are_reported_separately(tmp_path):
    args = ("--runs", "2", "--methods", "ccfc", "--set", "duration=0.2", "--window", "0.2", "--hold", "0", "--no-logs",
            "-q")  # fmt: skip
    res = cli(*args, "--threshold", "0.001", "--extra-thresholds", "50", "-o", tmp_path / "u")
    assert res.exit_code == 0, res.output
    s = json.loads((tmp_path / "u" / "summary.json").read_text())
    (row,) = s["table"]
    assert (row["n"], row["failures"], row["not_settled"], row["failed_runs"]) == (0, 2, 2, 0)
    assert all("above the threshold" in f["reason"] for f in s["failures"])
    # at δ = 50 m (above every initial error) the same runs settle at their first sample
    assert s["methods"]["ccfc"]["convergence_time_by_threshold_s"]["50"]["mean"] == 0.0
    assert res.stderr.count("not settled: ccfc run") == 2


def _task(tmp_path: Path, index: int, duration: float = 0.05) -> mc.RunTask:
    study = mc.prepare_study(
        mc.StudySettings(methods=("ccfc",), runs=1, overrides=(f"duration={duration}",), keep_logs=False), tmp_path
    )
    t = study.tasks[0]
    return mc.RunTask(index, t.method, index + 1, t.scenario, None, None, 50.0, 1.0, 0.01, (50.0,))


def test_a_run_that_raises_is_a_failed_record(tmp_path):
    task = _task(tmp_path, 0)
    broken = {**task.scenario, "fleet": {k: v for k, v in task.scenario["fleet"].items() if k != "inertia"}}
    rec = mc.execute_run(mc.RunTask(0, "ccfc", 1, broken, None, None, 50.0, 1.0, 0.01, (50.0,)))
    assert rec["status"] == "error" and "KeyError" in rec["reason"] and mc.classify(rec) == "failed"
    ok = mc.execute_run(task)
    assert ok["status"] == "completed" and mc.classify(ok) == "settled"


HELPER = """
import os
from quadfleet.analysis.montecarlo import execute_run

def crash_second(task):
    if task.index == 1:
        os._exit(3)  # the worker process dies (as if killed or out of memory)
    return execute_run(task)

def interrupt_second(task):
    if task.index == 1:
        raise KeyboardInterrupt
    return execute_run(task)
"""


@pytest.fixture
def helper(tmp_path, monkeypatch):
    (tmp_path / "mc_test_helper.py").write_text(textwrap.dedent(HELPER))
    monkeypatch.syspath_prepend(str(tmp_path))  # spawned workers inherit sys.path
    import mc_test_helper

    return mc_test_helper


def test_a_worker_that_dies_takes_only_its_own_run(tmp_path, helper):
    tasks = [_task(tmp_path, k) for k in range(3)]
    records, ex = mc.run_tasks(tasks, "local", 2, fn=helper.crash_second)
    assert [r["index"] for r in records] == [0, 1, 2]
    assert [mc.classify(r) for r in records] == ["settled", "failed", "settled"]
    assert "worker process died" in records[1]["reason"]
    assert not ex.interrupted


def test_an_interrupt_keeps_the_finished_runs(tmp_path, helper):
    tasks = [_task(tmp_path, k) for k in range(3)]
    records, ex = mc.run_tasks(tasks, "local", 1, fn=helper.interrupt_second)
    assert ex.interrupted
    assert mc.classify(records[0]) == "settled"
    assert [r["status"] for r in records[1:]] == ["not_run", "not_run"]


# --- plots ----------------------------------------------------------------------------------------------


def test_plot_montecarlo_writes_the_figures(local_study, tmp_path):
    out, _ = local_study
    res = CliRunner().invoke(main, ["plot", "--montecarlo", str(out), "-o", str(tmp_path / "fig")])
    assert res.exit_code == 0, res.output
    names = sorted(p.name for p in (tmp_path / "fig").iterdir())
    keys = ("x", "y", "z", "q1", "q2", "q3", "eta")
    expected = [f"mc_{m}_fig{10 + k}_{c}_error.png" for m in ("aftntsc", "ccfc") for k, c in enumerate(keys)]
    assert names == sorted(expected + ["mc_convergence_times.png", "mc_global_errors.png"])
    for p in (tmp_path / "fig").iterdir():
        assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and p.stat().st_size > 10_000
    assert sorted(res.stdout.split()) == sorted(str(tmp_path / "fig" / n) for n in names)


def test_plot_montecarlo_without_logs_or_summary(tmp_path):
    res = cli("--runs", "1", "--methods", "ccfc", "--set", "duration=0.05", "--no-logs", "-q", "-o", tmp_path / "n")
    assert res.exit_code == 0, res.output
    res = CliRunner().invoke(main, ["plot", "--montecarlo", str(tmp_path / "n")])
    assert res.exit_code == 0, res.output
    assert [p.name for p in (tmp_path / "n" / "figures").iterdir()] == ["mc_convergence_times.png"]
    assert "no run logs" in res.stderr
    res = CliRunner().invoke(main, ["plot", "--montecarlo", str(tmp_path)])
    assert res.exit_code == 2 and "summary.json" in res.stderr
    res = CliRunner().invoke(main, ["plot"])
    assert res.exit_code == 2


# --- robustness sweep -----------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "spec, text",
    [
        ("faults.links.failure_rate", "KEY=V1"),
        ("=0,1", "KEY=V1"),
        ("faults.links.failure_rate=", "KEY=V1"),
        ("faults.links.failure_rate=0,,1", "empty value"),
        ("faults.links.failure_rate=0,0", "twice"),
        ("method=ccfc,ftc", "--methods"),
    ],
)
def test_bad_sweep_spec(spec, text):
    with pytest.raises(mc.ScenarioError, match=text):
        mc.parse_sweep(spec)


def test_parse_sweep():
    assert mc.parse_sweep(" faults.links.failure_rate = 0, 0.1 ,1") == ("faults.links.failure_rate", ("0", "0.1", "1"))


def test_bad_sweep_value_exits_2_and_writes_nothing(tmp_path):
    res = cli(
        "--runs", "1", "--methods", "ccfc", "--sweep", "faults.links.failure_rate=0,-1", "-q", "-o", tmp_path / "s"
    )
    assert res.exit_code == 2 and "failure_rate" in res.stderr
    assert not (tmp_path / "s").exists()


def test_tiny_sweep(tmp_path):
    """2 levels x 2 runs x 1 method, 1 s: level files as a plain study's, the sweep table from them."""
    out = tmp_path / "sweep"
    key = "faults.links.failure_rate"
    args = ("--runs", "2", "--methods", "ccfc", "--set", "duration=1", "--window", "1", "--threshold", "10",
            "--hold", "0")  # fmt: skip
    res = cli(*args, "--sweep", f"{key}=0,4", "--workers", "2", "-q", "--json", "-o", out)
    assert res.exit_code == 0, res.output
    summary = json.loads(res.stdout)
    assert summary == json.loads((out / "sweep.json").read_text())
    assert summary["sweep"]["key"] == key and summary["sweep"]["values"] == ["0", "4"]
    assert [r["value"] for r in summary["rows"]] == ["0", "4"]
    for k, (value, row) in enumerate(zip(("0", "4"), summary["rows"])):
        level = json.loads((out / f"level-{k + 1:02d}" / "summary.json").read_text())
        assert level["study"]["overrides"][-1] == f"{key}={value}"
        assert row["method"] == "ccfc" and row["runs"] == 2
        (table,) = level["table"]
        assert {c: row[c] for c in table} == table  # the level's Table 1 row, unchanged
        seps = [r["min_separation"]["value_m"] for r in level["runs"]]
        obs = [r["min_obstacle_distance"]["value_m"] for r in level["runs"]]
        assert row["min_separation_m"] == min(seps) and row["min_obstacle_distance_m"] == min(obs)
        assert [r["index"] for r in level["runs"]] == [0, 1]
        for name in TABLE_FILES:
            assert (out / f"level-{k + 1:02d}" / name).is_file()
    # the same initial states at every level; the links model only at the faulty level
    s1, s2 = (json.loads((out / f"level-0{k}" / "samples.json").read_text()) for k in (1, 2))
    assert s1 == s2
    from quadfleet.runlog.reader import read_log

    topics = [set(read_log(out / f"level-0{k}" / "runs" / "ccfc-001.mcap", {}).topics) for k in (1, 2)]
    assert "/signals/links" not in topics[0] and "/signals/links" in topics[1]
    # failure_rate 0 is the fault-free study: identical measurements to a plain study
    plain = cli(*args, "--workers", "1", "-q", "--json", "-o", tmp_path / "plain")
    assert plain.exit_code == 0
    assert json.loads(plain.stdout)["table"] == json.loads((out / "level-01" / "summary.json").read_text())["table"]
    csv_lines = (out / "sweep.csv").read_text().splitlines()
    assert csv_lines[0].split(",") == list(mc.SWEEP_COLUMNS) and len(csv_lines) == 3
    assert "| 4 | ccfc | 2 |" in (out / "sweep.md").read_text()
    png = out / "figures" / "sweep.png"
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 10_000


def test_an_earlier_study_is_replaced_only_with_overwrite(tmp_path):
    """A second study into the same folder: refused (exit 2, every file as it was) unless --overwrite,
    which removes the earlier study's files first, so none of its run logs stays beside the new ones;
    files that are not a study's stay."""
    out = tmp_path / "study"
    one = ("--runs", "1", "--set", "duration=0.2", "--window", "0.2", "--hold", "0", "-q", "-o", out)
    assert cli("--methods", "aftntsc,ccfc", *one).exit_code == 0
    (out / "notes.txt").write_text("mine")
    before = {p: p.read_bytes() for p in out.rglob("*") if p.is_file()}
    res = cli("--methods", "ftc", *one)
    assert res.exit_code == 2 and "holds an earlier study; pass --overwrite" in res.output, res.output
    assert {p: p.read_bytes() for p in out.rglob("*") if p.is_file()} == before
    assert cli("--methods", "ftc", "--overwrite", *one).exit_code == 0
    assert sorted(p.name for p in (out / "runs").iterdir()) == ["ftc-001.mcap"]
    assert (out / "notes.txt").read_text() == "mine"
    assert json.loads((out / "summary.json").read_text())["study"]["methods"] == ["ftc"]


def test_a_sweep_with_overwrite_removes_the_earlier_sweeps_extra_levels(tmp_path):
    out = tmp_path / "sweep"
    one = ("--methods", "ccfc", "--runs", "1", "--set", "duration=0.2", "--window", "0.2", "--hold", "0", "-q")
    assert cli(*one, "--sweep", "faults.links.failure_rate=0,0.1", "-o", out).exit_code == 0
    (out / "level-02" / "mine.txt").write_text("mine")
    res = cli(*one, "--sweep", "faults.links.failure_rate=0", "-o", out)
    assert res.exit_code == 2 and "holds an earlier study" in res.output, res.output
    assert cli(*one, "--sweep", "faults.links.failure_rate=0", "--overwrite", "-o", out).exit_code == 0
    assert sorted(p.name for p in (out / "level-02").rglob("*")) == ["mine.txt"]
    assert json.loads((out / "sweep.json").read_text())["sweep"]["values"] == ["0"]
