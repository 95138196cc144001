"""Test-session hooks.

The FMUs keep a persistent copy of their bundled sources (``fmus/adapter.py``, ``runtime_folder``): in
the test session it is ``build/fmu-runtime`` of the checkout, not the user's cache folder.
"""

from __future__ import annotations

import os
import sys

# test helpers (tests/helpers) and shared test modules import by name from this folder
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

# the FMUs' Python runtime copy for this test session (for this process and the ones it starts)
os.environ.setdefault(
    "QUADFLEET_FMU_RUNTIME_DIR", os.path.join(os.path.dirname(os.path.dirname(__file__)), "build", "fmu-runtime")
)
