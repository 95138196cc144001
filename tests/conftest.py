"""Test-session hooks.

pythonfmu's (and pythonfmu3's) binaries free memory twice in their exit-time destructors: a process that
loaded an FMU sometimes aborts *after* everything has finished (exit code 134, "corrupted double-linked
list"; about 1 process exit in 8 with two FMI 2.0 FMUs, a few in 100 with one; docs/deviations.md). The
results are complete by then,
so a process that loaded an FMU ends with ``os._exit`` and its real status, skipping the faulty
destructors. The CLI does the same (``quadfleet.cli.main``).

``numpy_reference``: the numba kernels are the default step path; tests that compare bit for bit with
hand-built numpy reference components, or with FMUs unpacked outside quadfleet's extraction cache (which
run the numpy path), use this fixture (``QUADFLEET_NUMBA=0`` for every component built meanwhile, FMUs
included).
"""

from __future__ import annotations

import os
import sys

# test helpers (tests/helpers) and shared test modules import by name from this folder
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

_status = {"code": 0}


def pytest_sessionfinish(session, exitstatus):
    _status["code"] = int(exitstatus)


def pytest_unconfigure(config):
    if "fmpy.fmi2" in sys.modules or "quadfleet.cosim.fmu_component" in sys.modules:
        config.get_terminal_writer().flush()
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(_status["code"])
