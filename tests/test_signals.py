"""SIGINT and SIGTERM at any moment: exit 130 / 143, one line, nothing half-written, no temporary files.

The commands run in subprocesses (``python -m quadfleet.cli``). A signal is sent at 0.1 s, and not before
the process catches SIGTERM (read from ``/proc/<pid>/status``): the command installs its handlers as its
first action, but on a loaded machine the interpreter's own start-up may take longer than 0.1 s, and
that start-up is Python's. Earlier code caught the signals only from the start of the step loop, so
there these tests see click's "Aborted!" (exit 1), a traceback, or an earlier log replaced.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
import tracemalloc
from pathlib import Path

import pytest
from click.testing import CliRunner

from quadfleet.analysis.montecarlo import StudySettings, prepare_study
from quadfleet.analysis.montecarlo import executors as mc_executors
from quadfleet.analysis.sampling import draw_initial_states
from quadfleet.cli.main import main
from quadfleet.components import kernel
from quadfleet.cosim.master import Master
from quadfleet.cosim.runner import run_scenario
from quadfleet.errors import Interrupted
from quadfleet.scenarios.loader import load_scenario

pytestmark = pytest.mark.skipif(not Path("/proc/self/status").exists(), reason="reads /proc/<pid>/status")

EARLIER = b"an earlier file at the destination\n"


def catches_sigterm(pid: int) -> bool:
    try:
        text = Path(f"/proc/{pid}/status").read_text()
    except OSError:
        return False
    mask = int(text.split("SigCgt:")[1].split()[0], 16)
    return bool(mask & (1 << (signal.SIGTERM - 1)))


def _default_sigint() -> None:
    signal.signal(signal.SIGINT, signal.SIG_DFL)  # a test runner may start us with SIGINT ignored


def start(args, cwd: Path, env: dict | None = None) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", "quadfleet.cli", *map(str, args)],
        cwd=cwd,
        env={**os.environ, **(env or {})},
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        preexec_fn=_default_sigint,
    )


def signal_early(proc: subprocess.Popen, sig: int, at: float = 0.1) -> None:
    """Send ``sig`` ``at`` s after the start, once the process catches SIGTERM (at most 60 s of waiting)."""
    t0 = time.monotonic()
    while not catches_sigterm(proc.pid) and proc.poll() is None and time.monotonic() - t0 < 60:
        time.sleep(0.002)
    rest = at - (time.monotonic() - t0)
    if rest > 0:
        time.sleep(rest)
    proc.send_signal(sig)


def finish(proc: subprocess.Popen) -> tuple[int, str, str]:
    out, err = proc.communicate(timeout=240)
    return proc.returncode, out, err


@pytest.mark.parametrize("sig, code", [(signal.SIGINT, 130), (signal.SIGTERM, 143)])
def test_run_stopped_at_once_keeps_the_earlier_log(tmp_path, sig, code):
    out = tmp_path / "x.mcap"
    out.write_bytes(EARLIER)
    proc = start(["run", "-q", "--set", "duration=30", "-o", out], tmp_path)
    signal_early(proc, sig)
    rc, _, err = finish(proc)
    assert rc == code and err.strip() == f"interrupted by {signal.Signals(sig).name}", err
    assert out.read_bytes() == EARLIER  # the run had not started: nothing of it is written
    assert sorted(p.name for p in tmp_path.iterdir()) == ["x.mcap"]


COMMANDS = [["scenario", "show", "paper-sim1"], ["scenario", "grid", "-n", "300", "-o", "g.toml"]]


@pytest.mark.parametrize("sig, code", [(signal.SIGINT, 130), (signal.SIGTERM, 143)])
@pytest.mark.parametrize("command", COMMANDS)
def test_other_commands_stopped_at_once(tmp_path, command, sig, code):
    proc = start(command, tmp_path)
    signal_early(proc, sig)
    rc, _, err = finish(proc)
    assert rc == code and err.strip() == f"interrupted by {signal.Signals(sig).name}", err
    assert list(tmp_path.iterdir()) == []


DROPPED = """
import os, signal, sys, weakref
from quadfleet.cli import entry
entry.install_signal_handlers()
class Thing: pass
thing = Thing()
ref = weakref.ref(thing, lambda _: os.kill(os.getpid(), signal.{sig}))
del thing  # the handler's Interrupted is raised inside the callback, where Python drops it
sys.argv = ["quadfleet", *sys.argv[1:]]
entry.entry()
"""


@pytest.mark.parametrize("sig, code", [(signal.SIGINT, 130), (signal.SIGTERM, 143)])
@pytest.mark.parametrize("command", [["scenario", "grid", "-n", "20", "-o", "g.toml"], ["run", "-q", "-o", "x.mcap"]])
def test_a_signal_whose_exception_python_dropped_still_stops_the_command(tmp_path, command, sig, code):
    """A signal that lands in a weakref callback (or an import lock's clean-up) loses its exception; the
    command must still write nothing and exit 128 + signum with its one line."""
    script = DROPPED.format(sig=signal.Signals(sig).name)
    proc = subprocess.run([sys.executable, "-c", script, *command], cwd=tmp_path, capture_output=True,
                          text=True, timeout=240, preexec_fn=_default_sigint)  # fmt: skip
    assert proc.returncode == code and proc.stderr.strip() == f"interrupted by {signal.Signals(sig).name}", proc.stderr
    assert list(tmp_path.iterdir()) == []


def test_a_study_stopped_while_preparing_writes_nothing(tmp_path):
    args = ["montecarlo", "--runs", "5", "--methods", "ccfc", "--set", "duration=0.2", "-q", "-o", "mc"]
    proc = start(args, tmp_path)
    signal_early(proc, signal.SIGINT)
    rc, _, err = finish(proc)
    assert rc == 130 and "Traceback" not in err and "Aborted" not in err, err
    assert not (tmp_path / "mc").exists()


@pytest.mark.parametrize("sig, code", [(signal.SIGINT, 130), (signal.SIGTERM, 143)])
def test_stopping_a_no_logs_study_removes_its_temporary_logs(tmp_path, sig, code):
    tmp = tmp_path / "tmp"
    tmp.mkdir()
    args = ["montecarlo", "--runs", "2", "--no-logs", "--methods", "aftntsc", "--set", "duration=30", "--workers", "2",
            "-q", "-o", tmp_path / "mc"]  # fmt: skip
    proc = start(args, tmp_path, env={"TMPDIR": str(tmp)})
    deadline = time.monotonic() + 240
    while time.monotonic() < deadline and proc.poll() is None:  # until a run's log is being written
        if any(p.stat().st_size > 100_000 for p in tmp.rglob("*.partial")):
            break
        time.sleep(0.05)
    assert proc.poll() is None, proc.communicate()
    proc.send_signal(sig)
    rc, _, err = finish(proc)
    assert rc == code, err
    assert list(tmp.rglob("*")) == []
    summary = json.loads((tmp_path / "mc" / "summary.json").read_text())
    assert summary["execution"]["interrupted"] and summary["execution"]["interrupted_by"] == signal.Signals(sig).name


def test_a_large_study_prepares_lazily(tmp_path):
    """100,000 runs: prepared without making 100,000 scenarios (memory for the runs in flight only), and
    any task made on demand is the one the eager preparation would have made."""
    tracemalloc.start()
    study = prepare_study(StudySettings(methods=("ccfc",), runs=100_000, keep_logs=False), tmp_path / "mc")
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    assert len(study.tasks) == 100_000 and peak < 50 * 2**20
    draws = draw_initial_states(study.draws.nominal_position, 3, study.seed)
    late = study.tasks[99_999]
    assert late.index == 99_999 and late.run == 100_000
    assert study.tasks[2].scenario["fleet"]["initial_position"] == draws.initial_position[2].tolist()
    assert not (tmp_path / "mc").exists()


def test_runs_in_flight_are_bounded():
    """The executor takes tasks as runs finish: never more than its limit submitted at once."""
    import concurrent.futures as cf

    live, most = set(), [0]
    pool = cf.ThreadPoolExecutor(max_workers=3)

    def submit(task):
        live.add(task.index)
        most[0] = max(most[0], len(live))

        def work():
            time.sleep(0.001)
            live.discard(task.index)
            return {"index": task.index}

        return pool.submit(work)

    class Task:
        def __init__(self, k):
            self.index = k

    got = []
    mc_executors._drive(submit, (Task(k) for k in range(200)), 4, lambda t, r: got.append(r["index"]), None)
    assert sorted(got) == list(range(200)) and most[0] <= 4


def test_an_unreachable_executor_writes_nothing(tmp_path, monkeypatch):
    monkeypatch.setattr(mc_executors, "DASK_CONNECT_TIMEOUT", 1)
    out = tmp_path / "mc"
    out.mkdir()
    (out / "samples.json").write_text('{"an": "earlier study"}')
    args = ["montecarlo", "--runs", "2", "--methods", "ccfc", "--set", "duration=0.05", "-q", "--overwrite",
            "--executor", "dask://127.0.0.1:1", "-o", str(out)]  # fmt: skip
    res = CliRunner().invoke(main, args, catch_exceptions=False)
    assert res.exit_code == 2 and "Dask" in res.stderr and len(res.stderr.strip().splitlines()) == 1, res.output
    assert [p.name for p in out.iterdir()] == ["samples.json"]
    assert (out / "samples.json").read_text() == '{"an": "earlier study"}'
    res = CliRunner().invoke(main, [*args[:-1], str(tmp_path / "new")], catch_exceptions=False)
    assert res.exit_code == 2 and not (tmp_path / "new").exists()


@pytest.mark.skipif(not kernel.COMPILED, reason="the compiled loop's first call is what compiles")
def test_a_signal_while_the_loop_compiles_stops_the_run_at_once(tmp_path, monkeypatch):
    """The first call of the compiled loop may compile it for minutes, in Python code that sees the
    signal: the run stops there, before its first step, so nothing is written and an earlier file stays
    (before, it stopped only after the compile and the first block of steps, and replaced the file). The
    compile is stood in for by Python work after the signal."""
    original = Master.advance

    def compiling_advance(self, *args):
        os.kill(os.getpid(), signal.SIGTERM)
        for _ in range(1000):  # Python bytecode, where the handler runs, as in numba's compiler
            time.sleep(0.001)
        return original(self, *args)

    monkeypatch.setattr(Master, "advance", compiling_advance)
    out = tmp_path / "x.mcap"
    out.write_bytes(EARLIER)
    with pytest.raises(Interrupted):
        run_scenario(load_scenario(None, ["duration=1"]), out)
    assert out.read_bytes() == EARLIER
    assert sorted(p.name for p in tmp_path.iterdir()) == ["x.mcap"]
