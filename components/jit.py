"""Optional numba acceleration of the step path: the switch and the lazy loader (numba is never imported here).

The AFTNTSC outer and inner loops and the plant each do one ``do_step`` in one call of a numba-compiled
kernel (:mod:`quadfleet.components.jit_kernels`) instead of ~60-100 small numpy calls: 7-13x less time
per component at N = 6 (docs/performance.md). The numpy implementation stays the reference and the
fallback; the kernels evaluate the same equations in the same order, but not bit for bit (numpy's small
matrix products go through BLAS and its ``power`` / ``arctan`` through CPU-dispatched SIMD loops, the
kernels use plain sums and libm), so the two paths agree to rounding on one step and within the golden
tolerance of ``tests/test_golden.py`` over a run.

``QUADFLEET_NUMBA``: unset or ``auto`` the kernels if numba is installed (it is a dependency of
quadfleet, so normally yes), else the numpy path; ``0`` the numpy reference path; ``1`` the kernels,
ImportError without numba. Read once per process, on the first component initialisation. The step
path a run used is recorded in its log (``software`` metadata, key ``native_step_path``:
:func:`describe`; FMUs always run numpy). Start-up cost of the kernels: ~7 s to compile on first
use after a change of ``jit_kernels.py`` (cached on disk next to it, ``cache=True``), ~0.4 s to
import numba and load the cache afterwards.

Exported FMUs pin the numpy path (:func:`use_numpy_path`, called by the FMU adapter on its bundled
copy): an FMU is extracted to a new folder per instantiation, where a kernel cache would never be
found again, so every load would compile for seconds.
"""

from __future__ import annotations

import os
from types import ModuleType

_ON = ("1", "on", "true", "yes")
_AUTO = ("auto", "")
_OFF = ("0", "off", "false", "no")
_loaded: dict[str, ModuleType | None] = {}


def kernels() -> ModuleType | None:
    """The compiled-kernel module, or None for the numpy path (see the module docstring)."""
    if "module" not in _loaded:
        flag = os.environ.get("QUADFLEET_NUMBA", "").strip().lower()
        module = None
        if flag not in _ON + _AUTO + _OFF:
            from quadfleet.errors import ScenarioError

            raise ScenarioError("QUADFLEET_NUMBA", flag, "expected auto (or unset), 1 or 0")
        if flag in _ON or flag in _AUTO:
            try:
                from quadfleet.components import jit_kernels as module
            except ImportError:
                if flag in _ON:
                    raise
                module = None
        _loaded["module"] = module
    return _loaded["module"]


def use_numpy_path() -> None:
    """Pin the numpy reference path for this copy of the package, whatever ``QUADFLEET_NUMBA`` says."""
    _loaded["module"] = None


def describe() -> str:
    """Which step path the components of this process use: ``"numba <version> kernels"`` or ``"numpy"``."""
    module = kernels()
    if module is None:
        return "numpy"
    import numba

    return f"numba {numba.__version__} kernels"


def reset() -> None:
    """Forget the decision (tests switch ``QUADFLEET_NUMBA`` between runs); components decide at init."""
    _loaded.clear()
