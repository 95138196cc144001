"""Optional numba acceleration of the step path: the switch and the lazy loader (numba is never imported here).

The outer and inner loops of AFTNTSC, CCFC and FTC and the plant each do one ``do_step`` in one call of
a numba-compiled kernel (:mod:`quadfleet.components.jit_kernels`) instead of ~60-100 small numpy calls:
6-13x less time per component at N = 6 (docs/performance.md); with the kernels on, the runner can also
run whole blocks of steps in one call (``jit_kernels.run_block``, ``cosim/compiled_loop.py``).
The numpy implementation stays the reference and the
fallback; the kernels evaluate the same equations in the same order, but not bit for bit (numpy's small
matrix products go through BLAS and its ``power`` / ``arctan`` through CPU-dispatched SIMD loops, the
kernels use plain sums and libm), so the two paths agree to rounding on one step and within the golden
tolerance of ``tests/test_golden.py`` over a run.

``QUADFLEET_NUMBA``: unset or ``auto`` the kernels if numba is installed (it is a dependency of
quadfleet, so normally yes), else the numpy path; ``0`` the numpy reference path; ``1`` the kernels,
ImportError without numba; anything else a ScenarioError. Read at every component initialisation
(the import of the kernels is done once per process). The step path a run used is recorded in its log
(``software`` metadata, key ``native_step_path``: :func:`describe`). Start-up cost of the kernels: ~7 s
to compile on first use after a change of ``jit_kernels.py`` (cached on disk next to it,
``cache=True``), ~0.4 s to import numba and load the cache afterwards.

Exported FMUs carry this module and the kernels in their bundled package. The FMU adapter decides for
its copy (docs/performance.md, "FMUs"): extracted by quadfleet into its persistent extraction cache,
the FMU loads the bundled ``jit_kernels.py`` by path (:func:`use_kernel_file`), so its numba cache
survives from run to run and the FMU computes exactly what the native components compute; extracted
by another tool into a fresh folder, where a kernel cache would never be found again, it pins the numpy
path (:func:`use_numpy_path`).
"""

from __future__ import annotations

import os
from types import ModuleType

from quadfleet.errors import ScenarioError

_ON = ("1", "on", "true", "yes")
_AUTO = ("auto", "")
_OFF = ("0", "off", "false", "no")
_loaded: dict[str, ModuleType | None] = {}
#: how this copy of the package imports its kernels (None: the package's own ``jit_kernels``); "numpy": pinned
_source: dict[str, object] = {}


def setting() -> str:
    """The ``QUADFLEET_NUMBA`` setting (lower case); a ScenarioError naming it for anything unknown."""
    flag = os.environ.get("QUADFLEET_NUMBA", "").strip().lower()
    if flag not in _ON + _AUTO + _OFF:
        raise ScenarioError("QUADFLEET_NUMBA", flag, "expected auto (or unset), 1 or 0")
    return flag


def _import_kernels() -> ModuleType:
    path = _source.get("file")
    if path is None:
        from quadfleet.components import jit_kernels

        return jit_kernels
    import importlib.util
    import sys

    name = str(_source["name"])
    if name in sys.modules:
        return sys.modules[name]
    spec = importlib.util.spec_from_file_location(name, str(path))
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module  # numba's cache locates a function by its module
    try:
        spec.loader.exec_module(module)
    except BaseException:
        del sys.modules[name]
        raise
    return module


class KernelsUnavailable(ScenarioError, ImportError):
    """``QUADFLEET_NUMBA=1`` but the kernels cannot be loaded (numba missing, or no place for its cache).

    A ScenarioError (one ``error:`` line and exit 2 at the CLI) and an ImportError (what it is)."""


def kernels() -> ModuleType | None:
    """The compiled-kernel module, or None for the numpy path (see the module docstring).

    With ``auto`` a failure to load the kernels (numba not installed; numba unable to place its cache,
    e.g. read-only site-packages and home folder) selects the numpy path, saying so once on stderr
    unless numba is simply absent; with ``1`` it is :class:`KernelsUnavailable` with the reason.
    """
    flag = setting()
    if flag in _OFF or _source.get("pinned"):
        return None
    if "module" not in _loaded:
        try:
            _loaded["module"] = _import_kernels()
            _loaded["reason"] = None
        except Exception as exc:  # noqa: BLE001 - ImportError, numba's RuntimeError "cannot cache function ..."
            _loaded["module"] = None
            _loaded["reason"] = f"{type(exc).__name__}: {exc}"
            if flag in _AUTO and not isinstance(exc, ImportError):
                import sys

                sys.stderr.write(f"quadfleet: the numba kernels cannot be used ({_loaded['reason']}); numpy path\n")
    module = _loaded["module"]
    if module is None and flag in _ON:
        reason = _loaded.get("reason") or "not importable"
        raise KernelsUnavailable("QUADFLEET_NUMBA", flag, f"the numba kernels cannot be loaded ({reason})")
    return module


def use_numpy_path() -> None:
    """Pin the numpy reference path for this copy of the package, whatever ``QUADFLEET_NUMBA`` says."""
    _source["pinned"] = True


def use_kernel_file(path: str, module_name: str) -> None:
    """Import the kernels of this copy from ``path`` under ``module_name`` (the FMU adapter's bundled copy)."""
    _source.clear()
    _source.update(file=path, name=module_name)
    _loaded.clear()


def describe() -> str:
    """Which step path the components of this process use: ``"numba <version> kernels"`` or ``"numpy"``."""
    module = kernels()
    if module is None:
        return "numpy"
    import numba

    return f"numba {numba.__version__} kernels"


def reset() -> None:
    """Forget the imported kernels and any pin (tests fake a missing numba); components decide at init."""
    _loaded.clear()
    _source.clear()
