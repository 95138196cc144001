"""The law tests once more on the numpy path, so that one test command covers both execution modes.

The execution mode is fixed per process when ``quadfleet.components.kernel`` is imported, so the files
run in a child pytest with ``QUADFLEET_NUMBA=0``: every law there is plain Python on numpy columns (the
path of an FMU in a host without numba). Skipped when this process already runs the numpy path.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from quadfleet.components import kernel

HERE = Path(__file__).resolve().parent
LAW_TESTS = (
    "test_quaternion.py",
    "test_plant.py",
    "test_leader.py",
    "test_sliding.py",
    "test_barrier.py",
    "test_formation.py",
    "test_neighbours.py",
)


@pytest.mark.skipif(not kernel.COMPILED, reason="this process runs the numpy path already")
def test_law_tests_pass_on_the_numpy_path():
    env = dict(os.environ, QUADFLEET_NUMBA="0")
    command = [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "-W", "error::RuntimeWarning"]
    command += ["-k", "not does_not_import_scipy"]  # a start-up check in a process of its own, not a law
    command += [str(HERE / name) for name in LAW_TESTS]
    done = subprocess.run(command, cwd=HERE.parent, env=env, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stdout[-6000:] + done.stderr[-2000:]
    assert " passed" in done.stdout and "skipped" not in done.stdout.splitlines()[-1]
