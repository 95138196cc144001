"""End to end through the CLI: short runs, bad input, divergence, determinism, signals."""

from __future__ import annotations

import hashlib
import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from click.testing import CliRunner
from mcap.reader import make_reader

from quadfleet.cli.main import main
from quadfleet.runlog import foxglove


def run_cli(*args: str) -> tuple[int, str, str]:
    res = CliRunner().invoke(main, list(args), catch_exceptions=False)
    return res.exit_code, res.stdout, res.stderr


def read_log(path: Path) -> tuple[dict, dict[str, int], list[dict]]:
    with open(path, "rb") as f:
        reader = make_reader(f)
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
        counts: dict[str, int] = {}
        events = []
        for _schema, channel, message in reader.iter_messages():
            counts[channel.topic] = counts.get(channel.topic, 0) + 1
            if channel.topic == "/events":
                events.append(json.loads(message.data))
        summary = reader.get_summary()
        schemas = {s.name for s in summary.schemas.values()}
    meta["_schemas"] = schemas
    base = int(meta.get("time_base", {}).get("start_time_ns", 0))
    events = [dict(zip(("t", "kind", "message"), foxglove.event_fields(e, base))) for e in events]
    return meta, counts, events


@pytest.mark.parametrize("method", ["aftntsc", "ccfc", "ftc"])
def test_short_run_writes_readable_log(tmp_path, method):
    out = tmp_path / "run.mcap"
    code, stdout, _ = run_cli("run", "--quiet", "--set", "duration=0.5", "--set", f"method={method}", "-o", str(out))
    assert code == 0, stdout
    assert "completed" in stdout and "real-time factor" in stdout
    meta, counts, events = read_log(out)
    assert meta["run"]["status"] == "completed"
    assert "method = " + json.dumps(method) in meta["scenario"]["toml"]
    assert meta["software"]["quadfleet"]
    # the metrics' signals at every communication step (500 steps; the plant also at t = 0), every output
    # every 10th
    assert counts["/signals/plant"] == 501
    assert counts["/signals/leader"] == 501
    assert counts["/signals/outer"] == 500
    assert counts["/signals/inner"] == 500
    assert counts["/detail/plant"] == 51 and counts["/detail/outer"] == 50 and counts["/detail/inner"] == 50
    assert not any(topic.startswith("/vehicles/") for topic in counts)  # only in a full log
    assert counts["/scene"] == 11 and counts["/tf"] == 11 and counts["/scene/static"] == 1
    assert {"foxglove.SceneUpdate", "foxglove.FrameTransforms", "foxglove.Log"} <= meta["_schemas"]
    assert meta["time_base"]["start_time"] == foxglove.DEFAULT_START_TIME
    assert [e["kind"] for e in events] == ["started", "finished"]


def test_two_second_paper_sim1(tmp_path):
    out = tmp_path / "sim1.mcap"
    code, stdout, _ = run_cli("run", "paper-sim1", "--quiet", "--set", "duration=2", "-o", str(out))
    assert code == 0, stdout
    meta, counts, _ = read_log(out)
    assert meta["run"]["status"] == "completed"
    assert float(meta["run"]["t_end"]) == pytest.approx(2.0)
    assert counts["/signals/plant"] == 2001


def test_same_scenario_same_bytes(tmp_path):
    digests = []
    for k in range(2):
        out = tmp_path / f"r{k}.mcap"
        code, _, _ = run_cli("run", "--quiet", "--set", "duration=0.3", "-o", str(out))
        assert code == 0
        digests.append(hashlib.sha256(out.read_bytes()).hexdigest())
    assert digests[0] == digests[1]


def test_the_scenario_file_is_not_overwritten_by_its_log(tmp_path):
    src = tmp_path / "mine.toml"
    src.write_text('extends = "paper-sim1"\nduration = 0.01\n')
    code, _, err = run_cli("run", str(src), "-o", str(src))
    assert code == 2 and "--output" in err and "scenario file itself" in err
    assert src.read_text() == 'extends = "paper-sim1"\nduration = 0.01\n'


def test_an_earlier_log_is_replaced_and_a_symlink_written_through(tmp_path):
    """The log goes to a new file beside the destination and is moved over it (an earlier file is
    replaced, never truncated: its other names keep it), with the same bytes as a log written where
    nothing was; a symlink is written through (its target replaced), not replaced."""
    fresh, old, keep = tmp_path / "fresh.mcap", tmp_path / "old.mcap", tmp_path / "keep.mcap"
    earlier = b"an earlier, longer log " * 10_000
    old.write_bytes(earlier)
    os.link(old, keep)  # a second name of the earlier file: truncating it in place would empty this too
    for out in (fresh, old):
        assert run_cli("run", "--quiet", "--overwrite", "--set", "duration=0.05", "-o", str(out))[0] == 0
    assert old.read_bytes() == fresh.read_bytes()
    assert keep.read_bytes() == earlier
    target, link = tmp_path / "target.mcap", tmp_path / "link.mcap"
    target.write_bytes(b"x")
    link.symlink_to(target)
    assert run_cli("run", "--quiet", "--overwrite", "--set", "duration=0.05", "-o", str(link))[0] == 0
    assert link.is_symlink() and target.read_bytes() == fresh.read_bytes()


@pytest.mark.parametrize(
    "args, needle",
    [
        (["--set", "fleet.mass=[1.0, 1.0, -1.0, 1.0, 1.0, 1.0]"], "fleet.mass"),
        (["--set", "timing.step=0"], "timing.step"),
        (["--set", "bogus.key=1"], "bogus.key"),
        (["--set", "outer.k1=fast"], "outer.k1"),
        (["--set", "outer.no_such_gain=1"], "outer.no_such_gain"),
        (["--set", "graph.pinned=[]"], "graph.pinned"),
        (["--set", "duration=0.0015"], "duration"),
    ],
)
def test_bad_input_exit_2_no_file(tmp_path, args, needle):
    out = tmp_path / "bad.mcap"
    code, _, stderr = run_cli("run", "--quiet", *args, "-o", str(out))
    assert code == 2
    assert needle in stderr and stderr.startswith("error: ")
    assert len(stderr.strip().splitlines()) == 1
    assert not out.exists()


def test_malformed_file_and_missing_folder(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("duration = = 1\n")
    code, _, stderr = run_cli("run", str(bad), "-o", str(tmp_path / "x.mcap"))
    assert code == 2 and "malformed TOML" in stderr
    code, _, stderr = run_cli("run", "--set", "duration=0.1", "-o", str(tmp_path / "nope" / "x.mcap"))
    assert code == 2 and "--output" in stderr and "does not exist" in stderr
    assert not (tmp_path / "x.mcap").exists()


def test_quaternion_drift_stops_with_finished_log(tmp_path):
    out = tmp_path / "drift.mcap"
    code, _, stderr = run_cli(
        "run", "--quiet", "--set", "duration=0.5", "--set", "safety.quaternion_drift_tolerance=1e-300", "-o", str(out)
    )
    assert code == 1
    assert "diverged" in stderr and "quaternion" in stderr
    meta, _, events = read_log(out)
    assert meta["run"]["status"] == "diverged" and "quaternion" in meta["run"]["reason"]
    assert events[-1]["kind"] == "diverged"


def test_divergence_inside_a_step_is_worded_the_same_by_run_and_analyze(tmp_path):
    # 20 ms steps make the paper's gains diverge within a fraction of a second: the plant's quaternion
    # check fails inside a step, naming that step's end, while the last completed time is one step earlier
    out = tmp_path / "div.mcap"
    code, stdout, stderr = run_cli(
        "run", "--quiet", "--set", "duration=2", "--set", "timing.step=0.02", "-o", str(out)
    )  # fmt: skip
    assert code == 1
    pattern = (
        r"diverged in the step from (\d+\.\d{3}) s \(failing at t = (\d+\.\d{3}) s\), \1 s of 2 s completed; "
        r"(\d+) steps"
    )
    m = re.match(pattern, stdout)
    assert m, stdout
    done, failing, steps = float(m.group(1)), float(m.group(2)), int(m.group(3))
    assert failing == pytest.approx(done + 0.02, abs=1e-9) and steps * 0.02 == pytest.approx(done)
    assert f"stopped: run diverged at t = {failing:.6f} s: plant: " in stderr
    meta, _, events = read_log(out)
    assert float(meta["run"]["t_end"]) == pytest.approx(done)
    assert float(meta["run"]["failed_at"]) == pytest.approx(failing)
    assert events[-1]["kind"] == "diverged" and events[-1]["t"] == pytest.approx(failing)
    # `analyze` words it the same way (with the scenario's duration)
    code, table, _ = run_cli("analyze", str(out))
    assert code == 0
    head = f"diverged in the step from {done:.3f} s (failing at t = {failing:.3f} s), {done:.3f} s of 2 s completed: "
    assert re.search(rf"^run +{re.escape(head)}run diverged at t = {failing:.6f} s: plant: ", table, re.M), table
    code, text, _ = run_cli("analyze", "--json", str(out))
    r = json.loads(text)
    assert r["t_end_s"] == pytest.approx(done) and r["failed_at_s"] == pytest.approx(failing)


def test_crash_into_obstacle_stops(tmp_path):
    out = tmp_path / "crash.mcap"
    pos = (
        "[[0.00414942916985869, 50.0, 10.0], [0.45, 5.2, 2.8], [1.0, 8.5, 8.5], "
        "[0.25, 4.5, 6.5], [0.85, 13.5, 10.5], [0.75, 1.5, -1.5]]"
    )
    code, stdout, stderr = run_cli(
        "run", "--quiet", "--set", "duration=0.2", "--set", f"fleet.initial_position={pos}", "-o", str(out)
    )
    assert code == 1 and "crashed into obstacle 1" in stderr
    meta, _, _ = read_log(out)
    assert meta["run"]["status"] == "diverged"
    # found in the last completed state: the summary names one time, the one of the reason
    t_end = float(meta["run"]["t_end"])
    assert float(meta["run"]["failed_at"]) == t_end
    assert stdout.startswith(f"diverged at t = {t_end:.3f} s of 0.2 s; ")
    assert f"stopped: run diverged at t = {t_end:.6f} s: follower " in stderr


@pytest.mark.parametrize("sig, code", [(signal.SIGINT, 130), (signal.SIGTERM, 143)])
def test_signal_leaves_finished_log(tmp_path, sig, code):
    out = tmp_path / "sig.mcap"
    env = dict(os.environ)
    proc = subprocess.Popen(
        [sys.executable, "-m", "quadfleet.cli", "run", "--quiet", "--set", "duration=60", "-o", str(out)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        env=env,
    )
    partial = tmp_path / f"sig.mcap.{proc.pid}.partial"  # where the log is until the run ends
    deadline = time.time() + 60
    while time.time() < deadline and (not partial.exists() or partial.stat().st_size < 200_000):
        time.sleep(0.1)
    proc.send_signal(sig)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == code, err
    assert not partial.exists()  # moved into place
    meta, counts, events = read_log(out)
    assert meta["run"]["status"] == "interrupted"
    assert events[-1]["kind"] == "interrupted"
    assert counts["/signals/plant"] > 10


def test_long_blocks_of_fine_steps_run_to_the_end(tmp_path):
    """100,000 steps of 0.2 ms: the compiled loop's stack grows with the steps of one call, and before the
    runner bounded a call's steps, such a run overflowed the main thread's stack (a segfault)."""
    out = tmp_path / "fine.mcap"
    p = subprocess.run(
        [sys.executable, "-m", "quadfleet.cli", "run", "-q", "--set", "timing.step=2e-4", "--set", "duration=20",
         "-o", str(out)],
        capture_output=True, text=True, timeout=600,
    )  # fmt: skip
    assert p.returncode == 0 and p.stdout.startswith("completed at t = 20.000 s"), (p.returncode, p.stderr[-2000:])
