"""Test-session hooks.

The FMUs keep a persistent copy of their bundled sources (``fmus/adapter.py``, ``runtime_folder``): in
the test session it is ``build/fmu-runtime`` of the checkout, not the user's cache folder.
"""

from __future__ import annotations

import os
import sys

# numba's LLVM optimisation level for the suite and the processes it starts: level 1 compiles in about
# half the time of the default 3, and the short runs of the tests do not need the last bit of speed (the
# compiled cache is kept per level, so this never mixes with a user's runs)
os.environ.setdefault("NUMBA_OPT", "1")

# test helpers (tests/helpers) and shared test modules import by name from this folder
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

# the FMUs' Python runtime copy for this test session (for this process and the ones it starts)
os.environ.setdefault(
    "QUADFLEET_FMU_RUNTIME_DIR", os.path.join(os.path.dirname(os.path.dirname(__file__)), "build", "fmu-runtime")
)
