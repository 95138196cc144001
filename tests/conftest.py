"""Test-session hooks.

pythonfmu 0.7.0's FMI 2.0 binary frees memory twice in its exit-time destructors: a process that loaded
two or more FMI 2.0 FMUs sometimes aborts *after* everything has finished (exit code 134, "corrupted
double-linked list"; seen with valgrind, about 1 process exit in 8). The results are complete by then,
so a process that loaded an FMU ends with ``os._exit`` and its real status, skipping the faulty
destructors. The CLI does the same (``quadfleet.cli.main``).

``numpy_reference``: the numba kernels are the default step path of native components; tests that
compare native results bit for bit with FMUs (which always run the numpy reference path) or with
hand-built reference components use this fixture to build their native components on the numpy path.
"""

from __future__ import annotations

import os
import sys

import pytest

from quadfleet.components import jit

_status = {"code": 0}


def pytest_sessionfinish(session, exitstatus):
    _status["code"] = int(exitstatus)


def pytest_unconfigure(config):
    if "fmpy.fmi2" in sys.modules or "quadfleet.cosim.fmu_component" in sys.modules:
        config.get_terminal_writer().flush()
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(_status["code"])


@pytest.fixture(scope="module")
def numpy_reference():
    """Native components built while this is active take the numpy reference path (``QUADFLEET_NUMBA=0``)."""
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("QUADFLEET_NUMBA", "0")
        jit.reset()
        yield
    jit.reset()
