"""The compiled time loop (cosim/compiled_loop.py, jit_kernels.run_block) writes the master's log.

Every message of a run through the compiled loop (topic, log time, sequence, payload bytes, in file
order) equals the master path's, and the runs end the same way; only the ``step_loop`` entry of the
final metadata differs. Runs that the loop does not cover take the master and say why.
"""

from __future__ import annotations

import pytest
from mcap.records import Channel, Message, Metadata
from mcap.stream_reader import StreamReader

from quadfleet.cosim import staging
from quadfleet.cosim.runner import run_scenario
from quadfleet.errors import ScenarioError
from quadfleet.runlog import foxglove
from quadfleet.scenarios.loader import load_scenario

pytest.importorskip("numba")


def _messages(path) -> tuple[list[tuple], dict[str, dict[str, str]]]:
    """Every message (topic, log time, sequence, payload) in the order of its record in the file, and
    the metadata records."""
    topics: dict[int, str] = {}
    msgs, meta = [], {}
    with open(path, "rb") as f:
        for rec in StreamReader(f, skip_magic=False, emit_chunks=False, validate_crcs=True).records:
            if isinstance(rec, Channel):
                topics[rec.id] = rec.topic
            elif isinstance(rec, Message):
                msgs.append((topics[rec.channel_id], rec.log_time, rec.sequence, bytes(rec.data)))
            elif isinstance(rec, Metadata):
                meta[rec.name] = dict(rec.metadata)
    return msgs, meta


def _both(tmp_path, monkeypatch, overrides: list[str], scenario: str = "paper-sim1", progress: bool = True):
    """(master result, compiled result, master log, compiled log, progress calls of each).

    ``progress``: with a progress callback (100 calls per run, which also end the compiled loop's
    blocks); without one the blocks run through up to ``SCENE_ROWS`` scene updates.
    """
    out = []
    for mode in ("master", "compiled"):
        monkeypatch.setenv("QUADFLEET_STEP_LOOP", mode)
        calls: list[tuple[int, int]] = []
        sc = load_scenario(scenario, overrides)
        res = run_scenario(sc, tmp_path / f"{mode}.mcap", handle_signals=False,
                           progress=(lambda k, n, calls=calls: calls.append((k, n))) if progress else None)  # fmt: skip
        out.append((res, _messages(tmp_path / f"{mode}.mcap"), calls))
    return out


def _assert_same(runs) -> None:
    (res_m, (msgs_m, meta_m), calls_m), (res_c, (msgs_c, meta_c), calls_c) = runs
    assert (res_c.status, res_c.reason, res_c.steps, res_c.t_end, res_c.failed_at) == (
        res_m.status, res_m.reason, res_m.steps, res_m.t_end, res_m.failed_at,
    )  # fmt: skip
    assert len(msgs_c) == len(msgs_m)
    assert msgs_c == msgs_m
    assert calls_c == calls_m
    assert meta_m["run"].pop("step_loop") == "master: QUADFLEET_STEP_LOOP=master"
    assert meta_c["run"].pop("step_loop") == "compiled"
    assert meta_c == meta_m


@pytest.mark.parametrize("progress", [True, False])
def test_paper_sim1_log_is_the_masters_bit_for_bit(tmp_path, monkeypatch, progress):
    """2.2 s: the repulsion band of followers 1 and 6, two full staging tables, 44 scene updates."""
    runs = _both(tmp_path, monkeypatch, ["duration=2.2"], progress=progress)
    _assert_same(runs)
    topics = {m[0] for m in runs[1][1][0]}
    assert {"/signals/outer", "/signals/plant", "/detail/inner", "/scene", "/tf"} <= topics


def test_a_full_log_is_the_masters_bit_for_bit(tmp_path, monkeypatch):
    """``log.content = "full"``: every output in ``/signals``, one follower's internals per ``/vehicles`` topic."""
    runs = _both(tmp_path, monkeypatch, ["duration=1.2", "log.content=full"], progress=False)
    _assert_same(runs)
    topics = {m[0] for m in runs[1][1][0]}
    assert {"/signals/outer", "/vehicles/3/inner"} <= topics and not any(t.startswith("/detail/") for t in topics)


@pytest.mark.parametrize("scenario", ["paper-sim1-ftc", "paper-sim1-ccfc"])
def test_the_baselines_logs_are_the_masters_bit_for_bit(tmp_path, monkeypatch, scenario):
    _assert_same(_both(tmp_path, monkeypatch, ["duration=1.2"], scenario, progress=False))


def test_other_order_and_log_cadences(tmp_path, monkeypatch):
    """Gauss-Seidel in another order, signals every 3rd and vehicles every 7th step, scenes at 30 Hz."""
    overrides = ["duration=0.8", 'timing.order=["leader", "plant", "inner", "outer"]', "log.every=3",
                 "log.vehicle_every=7", "log.scene_rate=30"]  # fmt: skip
    _assert_same(_both(tmp_path, monkeypatch, overrides))


def test_a_full_table_and_a_scene_update_in_the_same_step(tmp_path, monkeypatch):
    """Scenes every 31 steps: after step 1023 the signal tables (1024 rows with the initial one) fill
    and the scene updates; the tables are written first, as on the master path."""
    runs = _both(tmp_path, monkeypatch, ["duration=1.1", "log.scene_rate=32.25"], progress=False)
    _assert_same(runs)
    msgs = runs[1][1][0]
    at = foxglove.parse_start_time(foxglove.DEFAULT_START_TIME) + 1_023_000_000  # log times on the time base
    k = next(i for i, m in enumerate(msgs) if m[0] == "/scene" and m[1] == at)
    assert any(m[0] == "/signals/plant" and m[1] == at for m in msgs[:k])  # the block came first


def test_a_collision_stops_both_at_the_same_step(tmp_path, monkeypatch):
    runs = _both(tmp_path, monkeypatch, ["duration=0.5", "safety.vehicle_radius=1.1435"], progress=False)
    _assert_same(runs)
    assert runs[1][0].status == "diverged" and "followers 1 and 6 collided" in runs[1][0].reason


def test_a_plant_health_failure_stops_both_at_the_same_time(tmp_path, monkeypatch):
    runs = _both(tmp_path, monkeypatch, ["duration=0.5", "safety.quaternion_drift_tolerance=1e-15"])
    _assert_same(runs)
    res = runs[1][0]
    assert res.status == "diverged" and "quaternion norm" in res.reason and res.failed_at is not None


def test_clocks_after_a_plant_failure_are_the_masters(tmp_path, monkeypatch):
    """Component times and the master's last steps as the master leaves them, with the plant mid-order."""
    from quadfleet.cosim.master import Master

    seen = []
    monkeypatch.setattr(Master, "terminate", lambda self: seen.append(
        (self.k, dict(self.last_step), {n: c.time for n, c in self.components.items()})))  # fmt: skip
    overrides = [
        "duration=1",
        "disturbance.torque_amplitude=[190, 190, 190]",
        'timing.order=["outer", "plant", "leader", "inner"]',
    ]
    runs = _both(tmp_path, monkeypatch, overrides, "paper-sim1-ccfc")
    assert runs[1][0].status == "diverged" and runs[1][0].steps > 100  # the plant fails mid-run
    assert seen[0] == seen[1]
    # the scene updates the failing block passed are written before the failure, as the master writes them
    _assert_same(runs)
    assert sum(m[0] == "/scene" for m in runs[1][1][0]) > 2


def test_a_plant_failure_after_scene_updates_in_the_same_block(tmp_path, monkeypatch):
    """No obstacles and no contact distance: no safety test ends a block, so the failing block has
    passed several scene updates, which must be written before the failure as the master writes them."""
    overrides = [
        "duration=1",
        "disturbance.torque_amplitude=[190, 190, 190]",
        "obstacles=[]",
        "safety.vehicle_radius=0",
    ]
    runs = _both(tmp_path, monkeypatch, overrides, "paper-sim1-ccfc", progress=False)
    _assert_same(runs)
    assert runs[1][0].status == "diverged" and runs[1][0].steps > 400
    assert sum(m[0] == "/scene" for m in runs[1][1][0]) > 8


def test_a_forced_compiled_loop_on_an_uncovered_run_writes_nothing(tmp_path, monkeypatch):
    out = tmp_path / "keep.mcap"
    out.write_bytes(b"x")
    monkeypatch.setenv("QUADFLEET_STEP_LOOP", "compiled")
    sc = load_scenario("paper-sim1", ["duration=0.01", 'timing.scheme="jacobi"'])
    with pytest.raises(ScenarioError, match="scheme jacobi"):
        run_scenario(sc, out, handle_signals=False)
    assert out.read_bytes() == b"x"  # refused before the log was opened: an earlier file is left alone
    fresh = tmp_path / "fresh.mcap"
    with pytest.raises(ScenarioError, match="scheme jacobi"):
        run_scenario(sc, fresh, handle_signals=False)
    assert not fresh.exists()


def test_uncovered_runs_take_the_master_and_say_why(tmp_path, monkeypatch):
    monkeypatch.setenv("QUADFLEET_STEP_LOOP", "auto")
    sc = load_scenario("paper-sim1", ["duration=0.01", 'timing.scheme="jacobi"'])
    run_scenario(sc, tmp_path / "j.mcap", handle_signals=False)
    assert _messages(tmp_path / "j.mcap")[1]["run"]["step_loop"] == "master: scheme jacobi"
    monkeypatch.setenv("QUADFLEET_STEP_LOOP", "compiled")
    with pytest.raises(ScenarioError, match="cannot take the compiled loop: scheme jacobi"):
        run_scenario(sc, tmp_path / "j2.mcap", handle_signals=False)
    monkeypatch.setenv("QUADFLEET_NUMBA", "0")
    sc = load_scenario("paper-sim1", ["duration=0.01"])
    with pytest.raises(ScenarioError, match="numpy step path"):
        run_scenario(sc, tmp_path / "n.mcap", handle_signals=False)


def test_a_bad_setting_names_the_variable(tmp_path, monkeypatch):
    monkeypatch.setenv("QUADFLEET_STEP_LOOP", "fast")
    sc = load_scenario("paper-sim1", ["duration=0.01"])
    with pytest.raises(ScenarioError, match="QUADFLEET_STEP_LOOP"):
        run_scenario(sc, tmp_path / "x.mcap", handle_signals=False)


@pytest.mark.parametrize(
    "overrides", [["method=ftc"], ["method=ccfc"], ['timing.scheme="jacobi"', "log.vehicle_every=3"]]
)
def test_the_compiled_staging_of_the_master_path_writes_the_python_bytes(tmp_path, monkeypatch, overrides):
    """Master-path runs stage each step in one kernel call (cosim/staging.py): the bytes of the Python staging."""
    monkeypatch.setenv("QUADFLEET_STEP_LOOP", "master")
    sc = load_scenario("paper-sim1", ["duration=1.1", *overrides])
    run_scenario(sc, tmp_path / "kernel.mcap", handle_signals=False)
    monkeypatch.setattr(staging, "compiled_staging", lambda *args: None)
    run_scenario(sc, tmp_path / "python.mcap", handle_signals=False)
    assert (tmp_path / "kernel.mcap").read_bytes() == (tmp_path / "python.mcap").read_bytes()


def test_multi_rate_runs_stage_in_python(tmp_path, monkeypatch):
    from quadfleet.cosim.builder import build_system
    from quadfleet.cosim.master import Master
    from quadfleet.runlog.recorder import RunLog

    sc = load_scenario("paper-sim1", ["duration=0.01", "timing.rates.outer=2"])
    system = build_system(sc)
    log = RunLog(tmp_path / "x.mcap", "", {})
    assert staging.compiled_staging(log, system, Master(system), 1, 10) is None
    log.finish("completed", "", 0.0)


def test_the_log_writer_thread_changes_no_byte(tmp_path, monkeypatch):
    """The compiled loop's log written on the writer thread (default) and synchronously: the same file."""
    monkeypatch.setenv("QUADFLEET_STEP_LOOP", "compiled")
    sc = load_scenario("paper-sim1", ["duration=2.5"])
    import sys

    from quadfleet.runlog import recorder as mcap_log

    seen = []
    scene = mcap_log.RunLog.log_scene
    monkeypatch.setattr(
        mcap_log.RunLog, "log_scene", lambda self, *a: (seen.append(sys.getswitchinterval()), scene(self, *a))
    )
    before = sys.getswitchinterval()
    run_scenario(sc, tmp_path / "thread.mcap", handle_signals=False, background_log=True)
    assert sys.getswitchinterval() == before  # the writer thread's short switch interval is undone
    short = min(before, mcap_log.WRITER_SWITCH_INTERVAL)
    assert len(seen) > 2 and seen[0] == before  # the first scene comes before the thread starts
    assert all(abs(x - short) < 1e-9 for x in seen[1:])
    run_scenario(sc, tmp_path / "sync.mcap", handle_signals=False, background_log=False)
    assert (tmp_path / "thread.mcap").read_bytes() == (tmp_path / "sync.mcap").read_bytes()


def test_overlapping_writer_threads_restore_the_switch_interval_once():
    """Runs in two threads of one process: the first to start lowers the interval, the last to stop
    restores it, whatever the order (each saving its own start value would leave it lowered)."""
    import sys

    from quadfleet.runlog.recorder import WRITER_SWITCH_INTERVAL, _SwitchInterval

    before = sys.getswitchinterval()
    shared = _SwitchInterval()
    shared.acquire()  # run A starts
    shared.acquire()  # run B starts
    shared.release()  # A ends first
    assert abs(sys.getswitchinterval() - min(before, WRITER_SWITCH_INTERVAL)) < 1e-9
    shared.release()  # B ends
    assert sys.getswitchinterval() == before


def test_a_failure_on_the_writer_thread_reaches_the_run(tmp_path, monkeypatch):
    """A write that fails on the thread (here: the second block of staged messages) stops the run with it."""
    import sys

    from quadfleet.runlog import recorder as mcap_log

    monkeypatch.setenv("QUADFLEET_STEP_LOOP", "compiled")
    calls = {"n": 0}
    original = mcap_log.write_block

    def failing(*args):
        calls["n"] += 1
        if calls["n"] > 20:
            raise OSError(28, "No space left on device")
        original(*args)

    monkeypatch.setattr(mcap_log, "write_block", failing)
    sc = load_scenario("paper-sim1", ["duration=5"])
    before = sys.getswitchinterval()
    with pytest.raises(OSError, match="No space left"):
        run_scenario(sc, tmp_path / "full.mcap", handle_signals=False, background_log=True)
    assert calls["n"] > 20  # the failing write happened on the thread and reached the runner once
    assert sys.getswitchinterval() == before
