"""Test-session hooks.

``numpy_reference``: the numba kernels are the default step path; tests that compare bit for bit with
hand-built numpy reference components, or with FMU processes started on the numpy path, use this
fixture (``QUADFLEET_NUMBA=0`` for every component built meanwhile, FMUs included).

The FMUs keep a persistent copy of their bundled sources (``fmus/adapter.py``, ``runtime_folder``): in
the test session it is ``build/fmu-runtime`` of the checkout, not the user's cache folder.
"""

from __future__ import annotations

import os
import sys

import pytest

# test helpers (tests/helpers) and shared test modules import by name from this folder
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

from quadfleet.components import jit  # noqa: E402

# (for this process and the ones it starts)
os.environ.setdefault(
    "QUADFLEET_FMU_RUNTIME_DIR", os.path.join(os.path.dirname(os.path.dirname(__file__)), "build", "fmu-runtime")
)


@pytest.fixture(scope="module")
def numpy_reference():
    """Native components built while this is active take the numpy reference path (``QUADFLEET_NUMBA=0``)."""
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("QUADFLEET_NUMBA", "0")
        jit.reset()
        yield
    jit.reset()


@pytest.fixture
def numpy_path(monkeypatch):
    """:func:`numpy_reference` for one test: components built in it take the numpy reference path."""
    monkeypatch.setenv("QUADFLEET_NUMBA", "0")
    jit.reset()
    yield
    jit.reset()
