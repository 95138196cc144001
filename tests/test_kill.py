"""A run killed with SIGKILL leaves a log that ``quadfleet analyze`` still reads (docs/faults.md, "Hardening").

``python -m quadfleet.cli run --set duration=60 -q -o X`` runs in a subprocess; the log is written to
``X.<pid>.partial`` beside X and moved to X only when the run ends, so an earlier X survives the kill.
Once the partial file has grown past a few chunks the test waits a seeded random delay and sends
SIGKILL (no handler can run: the file ends wherever the last write stopped, without summary, footer or
``run`` metadata). ``quadfleet analyze X.<pid>.partial --json`` must then exit 0 with a warning about
the truncated log, say that it is a partial log, analyse the data up to the last complete chunk (found
independently here by walking the MCAP records), and report the metrics.
"""

from __future__ import annotations

import json
import os
import random
import signal
import struct
import subprocess
import sys
import time
from pathlib import Path

import pytest
from click.testing import CliRunner

from quadfleet.cli.main import main
from quadfleet.runlog import foxglove
from quadfleet.runlog.recorder import STAGE_ROWS

pytestmark = pytest.mark.skipif(not hasattr(signal, "SIGKILL"), reason="needs POSIX SIGKILL")

MAGIC = b"\x89MCAP0\r\n"
OP_CHUNK = 0x06
STEP = 0.001  # paper-sim1 communication step (s)


BASE_NS = foxglove.parse_start_time(foxglove.DEFAULT_START_TIME)  # the default log.start_time


def complete_chunks(path: Path) -> list[tuple[float, int]]:
    """(message_end_time s, end byte) of every chunk record wholly inside the file, in file order."""
    data = path.read_bytes()
    assert data[:8] == MAGIC
    pos, out = 8, []
    while pos + 9 <= len(data):
        op = data[pos]
        (length,) = struct.unpack_from("<Q", data, pos + 1)
        end = pos + 9 + length
        if end > len(data):
            break
        if op == OP_CHUNK:
            _, t_end = struct.unpack_from("<QQ", data, pos + 9)
            out.append(((t_end - BASE_NS) * 1e-9, end))  # simulation time
        pos = end
    return out


def chunks_written(path: Path) -> int:
    try:
        return len(complete_chunks(path))
    except (FileNotFoundError, AssertionError, struct.error):
        return 0


EARLIER = b"an earlier log at the destination\n"


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_sigkilled_run_is_analysed_up_to_the_last_complete_chunk(tmp_path, seed):
    rng = random.Random(seed)
    out = tmp_path / "killed.mcap"
    out.write_bytes(EARLIER)
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    cmd = [sys.executable, "-m", "quadfleet.cli", "run", "--overwrite", "--set", "duration=300", "-q", "-o", str(out)]
    proc = subprocess.Popen(cmd, cwd=tmp_path, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    partial = tmp_path / f"killed.mcap.{proc.pid}.partial"
    try:
        deadline = time.monotonic() + 60.0
        while chunks_written(partial) < 6:  # "a few chunks" (~0.75 s of simulated time)
            assert proc.poll() is None, proc.communicate()
            assert time.monotonic() < deadline, "the log did not grow"
            time.sleep(0.05)
        time.sleep(rng.uniform(0.0, 0.5))  # the random moment (a run passes tens of simulated s per wall s)
        assert proc.poll() is None, "the run ended before it could be killed"
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        proc.stdout.close()
        proc.stderr.close()
    assert proc.returncode == -signal.SIGKILL
    assert out.read_bytes() == EARLIER  # the destination is only replaced by a finished log

    chunks = complete_chunks(partial)
    assert len(chunks) >= 6
    t_chunk = chunks[-1][0]  # newest message time of the last complete chunk

    res = CliRunner().invoke(main, ["analyze", str(partial), "--json"], catch_exceptions=False)
    assert res.exit_code == 0, res.output
    assert "warning:" in res.stderr and "truncated" in res.stderr, res.stderr
    assert "partial log" in res.stderr and "killed.mcap" in res.stderr, res.stderr
    r = json.loads(res.stdout)
    assert r["status"] == "unfinished" and not r["log_complete"] and r["stopped_early"] and r["partial"]
    assert "killed" in r["reason"] or "never finished" in r["reason"]
    # everything up to the last complete chunk was read, nothing after it exists; the signal topics reach
    # the writer in blocks of STAGE_ROWS steps, so the chunk's newest message (a scene update) may be up to
    # one block newer than its newest plant sample
    assert t_chunk - (STAGE_ROWS + 10) * STEP <= r["last_sample_s"] <= t_chunk + 1e-9
    assert r["t_end_s"] == pytest.approx(r["last_sample_s"])
    # a plant sample at every step from 0 to the last one (log.every = 1): no gap
    assert r["sampling"]["plant_samples"] == round(r["last_sample_s"] / STEP) + 1
    # the metrics are there, computed over what was written
    assert r["initial_error_m"] > 1.0
    assert r["min_separation"] is not None and r["min_separation"]["value_m"] > 0.0
    assert r["min_obstacle_distance"] is not None
    assert r["peak_thrust_N"] is not None and r["peak_torque_Nm"] is not None
    assert r["window_complete"] == (r["last_sample_s"] >= 15.0)  # the 15 s window, unless the kill came later
