"""`quadfleet analyze` through click's CliRunner on synthetic logs with closed-form answers."""

from __future__ import annotations

import json
import math
import struct

import numpy as np
import pytest
from click.testing import CliRunner
from helpers.synthetic import Topic, demo_formation_log, fixed_time_time_to_go, write_log
from mcap.writer import Writer

from quadfleet.analysis.report import end_summary, round_significant
from quadfleet.cli.main import main

REQUIRED_KEYS = {
    "convergence_time_s",
    "attitude_convergence_time_s",
    "min_separation",
    "min_obstacle_distance",
    "steady_residual_m",
    "diverged",
}


@pytest.fixture(scope="module")
def demo(tmp_path_factory):
    path = tmp_path_factory.mktemp("demo") / "demo.mcap"
    expected = demo_formation_log(path)
    return path, expected


def _run(*args):
    result = CliRunner().invoke(main, list(map(str, args)))
    return result


def _brute_force_separation(t, p):
    best = (math.inf, None, None)
    for i in range(p.shape[1]):
        for j in range(i + 1, p.shape[1]):
            d = np.linalg.norm(p[:, i] - p[:, j], axis=1)
            k = int(np.argmin(d))
            if d[k] < best[0]:
                best = (float(d[k]), [i + 1, j + 1], float(t[k]))
    return best


def test_json_report_has_the_known_answers(demo):
    path, exp = demo
    res = _run("analyze", "--json", path)
    assert res.exit_code == 0, res.output
    r = json.loads(res.stdout)
    assert REQUIRED_KEYS <= set(r)
    assert r["convergence_time_s"] == pytest.approx(exp["convergence_time_s"], abs=1e-3)
    assert r["attitude_convergence_time_s"] == pytest.approx(exp["attitude_convergence_time_s"], abs=1e-4)
    assert r["combined_convergence_time_s"] == max(r["convergence_time_s"], r["attitude_convergence_time_s"])
    value, pair, time = _brute_force_separation(exp["t"], exp["positions"])
    assert r["min_separation"]["value_m"] == pytest.approx(value, rel=1e-12)
    assert r["min_separation"]["pair"] == pair and r["min_separation"]["time_s"] == pytest.approx(time)
    ob = r["min_obstacle_distance"]
    assert ob["value_m"] == pytest.approx(exp["obstacle"]["value_m"], abs=1e-9)
    assert (ob["follower"], ob["obstacle"]) == (1, 1) and ob["time_s"] == pytest.approx(exp["obstacle"]["time_s"])
    assert [o["obstacle"] for o in r["obstacle_minima"]] == [1, 2]
    assert r["steady_residual_m"] < 1e-9  # the closed-form errors are exactly 0 after T(x0)
    assert r["steady_residual_interval_s"] == pytest.approx([10.0, 15.0])
    assert r["peak_thrust_N"] == pytest.approx(exp["peak_thrust_N"])
    assert r["peak_torque_Nm"] == pytest.approx(exp["peak_torque_Nm"])
    assert r["peak_thrust_N_after_convergence"]["value"] < 11.0
    assert r["diverged"] is False and r["stopped_early"] is False and r["status"] == "completed"
    assert r["followers"] == 3 and r["method"] == "aftntsc" and res.stderr == ""


def test_threshold_and_window_options(demo):
    path, _ = demo
    r = json.loads(_run("analyze", "--json", "--threshold", "0.5", path).stdout)
    assert r["convergence_time_s"] == pytest.approx(fixed_time_time_to_go(9.0) - fixed_time_time_to_go(0.5), abs=1e-3)
    r = json.loads(_run("analyze", "--json", "--window", "0.5", path).stdout)  # too short to settle
    assert r["convergence_time_s"] is None and "above the threshold" in r["convergence_reason"]
    assert r["combined_convergence_time_s"] is None
    # not settled in a window shorter than the residual span: no residual (it would be the transient)
    assert r["steady_residual_m"] is None and r["steady_residual_interval_s"] is None
    # ... with a span that fits in it: the largest error over its last 0.2 s
    r = json.loads(_run("analyze", "--json", "--window", "0.5", "--residual-span", "0.2", path).stdout)
    assert r["convergence_time_s"] is None and r["steady_residual_interval_s"] == pytest.approx([0.3, 0.5])
    assert r["steady_residual_m"] > 0.1
    assert _run("analyze", "--threshold", "-1", path).exit_code == 2


def test_table_output(demo):
    path, exp = demo
    res = _run("analyze", path)
    assert res.exit_code == 0
    out = res.stdout
    assert "formation convergence T_c(0.1 m)" in out and f"{exp['convergence_time_s']:.3f} s" in out
    assert "min inter-quadrotor separation" in out and "obstacle 1" in out and "peak thrust" in out


def test_truncated_log_still_reports_with_a_warning(tmp_path):
    path = tmp_path / "long.mcap"
    demo_formation_log(path, duration=40.0, rate=1000.0)
    data = path.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) // 2])
    res = _run("analyze", "--json", cut)
    assert res.exit_code == 0, res.output
    assert "warning:" in res.stderr and "truncated" in res.stderr
    r = json.loads(res.stdout)
    assert r["status"] == "unfinished" and r["stopped_early"] and not r["log_complete"]
    assert 5.0 < r["last_sample_s"] < 35.0
    assert r["convergence_time_s"] is not None  # the data before the cut are analysed
    table = _run("analyze", cut)
    assert table.exit_code == 0 and "unfinished" in table.stdout


def _first_chunk_end(data: bytes) -> int:
    """Byte offset where the first Chunk record (opcode 0x06) of an MCAP file ends (top-level records:
    opcode u8, content length u64 little-endian, after the 8-byte magic)."""
    pos = 8
    while data[pos] != 0x06:
        pos += 9 + struct.unpack_from("<Q", data, pos + 1)[0]
    return pos + 9 + struct.unpack_from("<Q", data, pos + 1)[0]


def test_log_cut_before_its_first_chunk_says_so(tmp_path):
    # as `head -c N run.mcap` with N inside the first chunk: the channels are declared (they precede the
    # chunks) but no message of any topic can be read; the error must not claim the topic is absent
    path = tmp_path / "long.mcap"
    demo_formation_log(path, duration=40.0, rate=1000.0)
    data = path.read_bytes()
    end = _first_chunk_end(data)
    assert end < len(data) // 2  # several chunks: the cut is really before the first one is complete
    cut = tmp_path / "tr.mcap"
    cut.write_bytes(data[: end - 1000])
    res = _run("analyze", cut)
    assert res.exit_code == 2
    err = res.stderr
    assert err.startswith("error: ") and len(err.strip().splitlines()) == 1
    assert "the log was cut or damaged (incomplete: " in err and "truncated?" in err
    assert "before any '/signals/plant' message could be read" in err
    assert "signal topics in the log" not in err and "analysing what was read" not in err
    # a complete log that declares the topic but has no messages of it says that instead
    empty = tmp_path / "empty.mcap"
    with open(empty, "wb") as f:
        w = Writer(f)
        w.start()
        w.register_channel("/signals/plant", "json", 0)
        ch = w.register_channel("/events", "json", 0)  # a message, so that the chunk is written
        w.add_message(ch, log_time=0, data=b'{"t":0.0,"kind":"started","message":""}', publish_time=0)
        w.finish()
    res = _run("analyze", empty)
    assert res.exit_code == 2 and "the topic '/signals/plant' is in the log but has no messages" in res.stderr


def test_run_end_wording_names_both_times_only_when_they_differ():
    # a divergence found inside the step from 0.24 s (the plant's check names the step's end, 0.26 s)
    assert end_summary("diverged", 0.24, 0.26) == (
        "diverged in the step from 0.240 s (failing at t = 0.260 s), 0.240 s completed"
    )
    assert end_summary("diverged", 0.24, 0.26, 2.0) == (
        "diverged in the step from 0.240 s (failing at t = 0.260 s), 0.240 s of 2 s completed"
    )
    # a crash found in the last completed state, a component error at the start of its step: one time
    assert end_summary("diverged", 0.26, 0.26) == "diverged at t = 0.260 s"
    assert end_summary("component_error", 0.0, 0.0, 75.0) == "component_error at t = 0.000 s of 75 s"
    assert end_summary("completed", 2.0, None, 2.0) == "completed at t = 2.000 s of 2 s"
    assert end_summary("unfinished", None) == "unfinished (end time unknown)"


def test_rates_are_rounded_to_nine_significant_digits():
    assert round_significant(999.9999999999991) == 1000.0  # 1 / median diff of 1 ms log times
    assert round_significant(1.0 / 0.003) == 333.333333
    assert round_significant(49.99999999999996) == 50.0
    assert round_significant(math.inf) is None and round_significant(None) is None


def test_not_mcap_is_exit_code_2(tmp_path):
    bad = tmp_path / "run.mcap"
    bad.write_text("hello")
    res = _run("analyze", bad)
    assert res.exit_code == 2
    assert "error:" in res.stderr and "not an MCAP file" in res.stderr
    assert _run("analyze", tmp_path / "absent.mcap").exit_code == 2


def test_mcap_without_the_signal_topics_is_exit_code_2(tmp_path):
    path = tmp_path / "other.mcap"
    with open(path, "wb") as f:
        w = Writer(f)
        w.start()
        ch = w.register_channel("/events", "json", 0)
        w.add_message(ch, log_time=0, data=b'{"t":0.0,"kind":"started","message":""}', publish_time=0)
        w.finish()
    res = _run("analyze", "--json", path)
    assert res.exit_code == 2 and "/signals/plant" in res.stderr


def test_diverged_run(tmp_path):
    t = np.round(np.arange(0.0, 3.0001, 0.01), 9)
    p = np.zeros((len(t), 2, 3))
    p[:, 1, 0] = 5.0
    p[250:, 0] = np.nan
    lead = np.zeros((len(t), 3))
    sc = {
        "name": "div",
        "method": "ftc",
        "duration": 10.0,
        "timing": {"step": 0.01},
        "formation": {"offsets": [[0.0, 0.0, 0.0], [5.0, 0.0, 0.0]]},
    }
    path = tmp_path / "div.mcap"
    write_log(
        path,
        sc,
        {"plant": Topic(t, {"position": p}), "leader": Topic(t, {"leader_position": lead})},
        events=[(2.5, "diverged", "state not finite")],
        status="diverged",
        reason="run diverged at t = 2.500000 s: state not finite",
    )
    res = _run("analyze", "--json", path)
    assert res.exit_code == 0
    r = json.loads(res.stdout)
    assert r["diverged"] and r["stopped_early"] and r["status"] == "diverged"
    assert r["failed_at_s"] == 2.5  # no failed_at metadata (an older log): the time of the message
    assert r["convergence_time_s"] is None and "not finite" in r["convergence_reason"]
    assert r["attitude_convergence_time_s"] is None and r["peak_thrust_N"] is None
    assert r["min_separation"]["value_m"] == pytest.approx(5.0) and r["min_obstacle_distance"] is None
    assert "diverged" in _run("analyze", path).stdout


def test_real_short_run(tmp_path):
    pytest.importorskip("quadfleet.components.leader")
    from quadfleet.cosim.runner import run_scenario
    from quadfleet.scenarios.loader import load_scenario

    path = tmp_path / "short.mcap"
    run_scenario(load_scenario(None, ["duration=1.0"]), path, handle_signals=False)
    res = _run("analyze", "--json", path)
    assert res.exit_code == 0, res.output
    r = json.loads(res.stdout)
    assert REQUIRED_KEYS <= set(r) and r["followers"] == 6 and r["status"] == "completed"
    assert r["sampling"]["plant_samples"] == 1001 and r["min_separation"]["value_m"] > 0
    assert r["sampling"]["plant_rate_hz"] == 1000.0  # not 999.9999999999991 (1 / median of the 1 ms steps)
    assert r["failed_at_s"] is None
    assert not r["window_complete"]
    # 1 s of log against the 2π s hold time: no convergence time can come out, and a note says why
    assert r["convergence_time_s"] is None
    assert any("not longer than the hold time 6.28 s" in n for n in r["notes"])
    # at δ = 10 m the error settles within the 1 s, but the window is too short for the hold time
    r = json.loads(_run("analyze", "--json", "--threshold", "10", path).stdout)
    assert r["convergence_time_s"] is None and "not shown to converge" in r["convergence_reason"]
    bare = json.loads(_run("analyze", "--json", "--threshold", "10", "--hold", "0", path).stdout)
    assert 0.0 <= bare["convergence_time_s"] < 1.0


def test_the_default_hold_is_one_period_of_the_slowest_disturbance():
    from quadfleet.analysis.report import disturbance_hold
    from quadfleet.scenarios.loader import load_scenario

    sc = load_scenario("paper-sim1")
    assert disturbance_hold(sc) == pytest.approx(2.0 * math.pi)  # d_F = sin t; d_Gamma = sin(pi t) has 2 s
    sc["disturbance"]["force_amplitude"] = [0.0, 0.0, 0.0]
    assert disturbance_hold(sc) == pytest.approx(2.0)
    sc["disturbance"]["enabled"] = False
    assert disturbance_hold(sc) == 0.0 and disturbance_hold(None) == 0.0


def test_ftc_attitude_dips_below_the_threshold_but_does_not_converge(tmp_path):
    """FTC's attitude error oscillates with d_Gamma = sin(pi t) across 0.01 (peak ~0.029 every second);
    the 15 s window ends in one of its dips. Only a hold time tells that dip from convergence."""
    from quadfleet.cosim.runner import run_scenario
    from quadfleet.scenarios.loader import load_scenario

    path = tmp_path / "ftc.mcap"
    run_scenario(load_scenario("paper-sim1-ftc", ["duration=15"]), path, handle_signals=False)
    held = json.loads(_run("analyze", "--json", path).stdout)
    bare = json.loads(_run("analyze", "--json", "--hold", "0", path).stdout)
    assert held["hold_s"] == pytest.approx(2.0 * math.pi) and bare["hold_s"] == 0.0
    assert 14.0 < bare["attitude_convergence_time_s"] < 15.0  # the last crossing of 0.01, inside the last second
    assert (
        held["attitude_convergence_time_s"] is None and "not shown to converge" in held["attitude_convergence_reason"]
    )
    assert held["steady_attitude_residual"] > 0.02  # the oscillation's peak over the last 5 s
    # the formation error converges for good: the same T_c either way
    assert 5.0 < held["convergence_time_s"] == bare["convergence_time_s"] < 8.0
    assert _run("analyze", "--hold", "-1", path).exit_code == 2
