"""The Python API (``quadfleet.run``, ``load``, ``montecarlo``) through its public names only, and the end of
``quadfleet run`` (the summary, --json, no silent replacement of a log)."""

from __future__ import annotations

import json

import numpy as np
import pytest
from click.testing import CliRunner

import quadfleet
from quadfleet.cli.main import main


@pytest.fixture(scope="module")
def short(tmp_path_factory):
    out = tmp_path_factory.mktemp("api") / "short.mcap"
    return quadfleet.run("paper-sim1", {"duration": 0.3, "log.vehicle_every": 5}, output=out)


def test_run_returns_the_logs_arrays_and_metrics(short):
    res = short
    assert res.status == "completed" and res.exit_code == 0 and res.n == 6 and res.steps == 300
    assert res.log_path.is_file() and res.wall_time > 0
    assert res.t.shape == (301,) and res.t[0] == 0.0 and res.t[-1] == pytest.approx(0.3)
    assert res.positions.shape == (301, 6, 3) and res.leader_positions.shape == (301, 3)
    np.testing.assert_allclose(
        res.formation_errors,
        res.positions - res.leader_positions[:, None] - np.array(res.scenario["formation"]["offsets"]),
    )
    assert res.controls.thrust.shape == (300, 6) and res.controls.torque.shape == (300, 6, 3)
    assert res.controls.attitude_error.shape == (300, 6, 4)
    assert res.plant.names == ["position", "velocity", "quaternion", "angular_velocity"]
    assert res.plant.velocity.shape == (61, 6, 3) and res.plant.t[1] == pytest.approx(0.005)  # every 5th step
    assert {"n_gain", "rho", "thrust_vector"} <= set(res.outer.names) and "s_gain" in res.inner
    assert res.metrics["min_separation"]["pair"] == [2, 3]
    assert res.metrics["log"] == str(res.log_path)
    with pytest.raises(AttributeError, match="no field 'nope'"):
        _ = res.plant.nope


def test_load_gives_the_same_result_and_analyze_the_same_metrics(short):
    again = quadfleet.load(short.log_path)
    np.testing.assert_array_equal(again.positions, short.positions)
    np.testing.assert_array_equal(again.outer.n_gain, short.outer.n_gain)
    assert again.metrics == short.metrics and again.wall_time is None and again.steps == 300
    res = CliRunner().invoke(main, ["analyze", str(short.log_path), "--json"])
    assert json.loads(res.stdout) == short.metrics
    assert quadfleet.load(short.log_path, threshold=5.0).metrics["threshold_m"] == 5.0


def test_summary_names_the_key_metrics(short):
    text = short.summary()
    assert text.startswith("completed at t = 0.300 s of 0.3 s; 300 steps in ")
    assert "T_c(0.1 m)" in text and "min separation 1.6" in text and "peak thrust" in text
    assert f"log: {short.log_path}" in text


def test_a_scenario_dict_and_no_silent_replacement(tmp_path):
    out = tmp_path / "d.mcap"
    res = quadfleet.run({"extends": "paper-sim1", "duration": 0.05, "method": "ftc"}, output=out)
    assert res.method == "ftc" and res.status == "completed"
    with pytest.raises(quadfleet.OutputExistsError, match="overwrite"):
        quadfleet.run({"extends": "paper-sim1", "duration": 0.05}, output=out)
    assert quadfleet.load(out).method == "ftc"  # untouched
    assert quadfleet.run("paper-sim1", ["duration=0.05"], output=out, overwrite=True).method == "aftntsc"
    sc = quadfleet.scenario("paper-sim1", {"outer.k1": 0.2})
    assert sc["controllers"]["aftntsc"]["outer"]["k1"] == 0.2


def test_to_pandas(short):
    pd = pytest.importorskip("pandas")
    df = short.to_pandas()
    assert isinstance(df, pd.DataFrame) and df.index.name == "t" and len(df) == 301
    assert df["position[2].z"].to_numpy().tolist() == short.positions[:, 1, 2].tolist()
    assert "velocity[6].x" in short.plant.to_pandas().columns


def test_cli_run_prints_the_metrics_and_refuses_to_replace_a_log(tmp_path):
    out = tmp_path / "cli.mcap"
    res = CliRunner().invoke(main, ["run", "-q", "--set", "duration=0.05", "-o", str(out)])
    assert res.exit_code == 0, res.output
    lines = res.stdout.splitlines()
    assert lines[0].startswith("completed at t = 0.050 s of 0.05 s; 50 steps in ") and lines[0].endswith(str(out))
    assert any(line.startswith("T_c(0.1 m)") for line in lines) and any("min separation" in x for x in lines)
    before = out.read_bytes()
    res = CliRunner().invoke(main, ["run", "-q", "--set", "duration=0.1", "-o", str(out)])
    assert res.exit_code == 2 and "--overwrite" in res.stderr and out.read_bytes() == before
    res = CliRunner().invoke(main, ["run", "-q", "--json", "--overwrite", "--set", "duration=0.1", "-o", str(out)])
    assert res.exit_code == 0, res.output
    r = json.loads(res.stdout)
    assert r["t_end_s"] == pytest.approx(0.1) and r["steps"] == 100 and r["log"] == str(out)


def test_default_log_names_do_not_collide(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    src = tmp_path / "mine.toml"
    src.write_text('extends = "paper-sim1"\nduration = 0.02\n')
    for args, name in (
        ([str(src)], "mine.mcap"),
        (["--set", "method=ftc", "--set", "duration=0.02"], "paper-sim1-ftc.mcap"),
    ):
        res = CliRunner().invoke(main, ["run", "-q", *args])
        assert res.exit_code == 0, res.output
        assert (tmp_path / name).is_file()


def test_montecarlo_returns_table_1(tmp_path):
    study = quadfleet.montecarlo(runs=2, methods=("aftntsc",), output=tmp_path / "mc", duration=0.2, workers=1)
    (row,) = study.table
    assert row["method"] == "aftntsc" and row["runs"] == 2
    assert len(study.runs) == 2 and (tmp_path / "mc" / "table1.md").is_file()
    assert quadfleet.load_study(tmp_path / "mc").table == study.table
    assert "aftntsc" in study.table_markdown()
