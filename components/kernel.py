"""One source for every law, run compiled by numba or vectorised by numpy.

Every equation block of the components is one Python function written with the few primitives below.
The same function runs in one of two modes, chosen once per process when this module is imported:

* **compiled** (numba installed, ``QUADFLEET_NUMBA`` unset, ``auto`` or ``1``): :func:`law` is
  ``numba.njit``. A law is called once per element: ``for j in rows(0, n)`` iterates over the
  followers, ``j`` is an ``int`` and every value is a float; the component steps and the master's time
  loop are compiled too, so a run is one machine-code loop (docs/architecture.md, "The step loop").
* **numpy** (``QUADFLEET_NUMBA=0``, or numba missing): :func:`law` is the identity. ``rows(lo, hi)``
  yields the single index ``slice(lo, hi)``, so the same body runs once with every "float" a column of
  all elements: a numpy expression over the fleet. This is the path of an FMU in a host without numba.

Rules a law follows so that both readings hold:

* element values are read and written with ``a[j, c]`` / ``a[j]`` (``j`` from :func:`rows`), vectors are
  tuples of element values (``quadfleet.components.vec``), math is ``np.sqrt``, ``np.arctan``, ... (numpy
  ufuncs compile to the same libm calls as ``math``);
* a choice between two element values is :func:`select`, never ``if`` (both values are computed; a
  value that is inf or NaN where it is not selected is harmless: numba runs with numpy's error model and
  the numpy path under ``np.errstate(all="ignore")``);
* a sum into rows named by an index array is :func:`scatter_add` (numpy's ``+=`` on repeated indices
  would count each index once);
* control flow may depend on scalars that are the same in both modes (parameters, counts);
* random numbers come from a ``np.random.Generator`` in the kernel data's ``state``, drawn into whole
  arrays by :func:`fill_normal` / :func:`fill_uniform` (numba's generator methods give numpy's streams).

``QUADFLEET_NUMBA``: unset or ``auto`` compiled when numba imports, else numpy (and a one-line notice
when numba is installed but unusable); ``1`` compiled or an error; ``0`` numpy. Anything else is a
:class:`ScenarioError` naming the variable.

numba's on-disk cache keys a compiled function by its own source file only, so a function compiled
against an older version of a function it calls in another file would be reused. The functions of
this folder are therefore cached in a folder named after a hash of every source file here
(``$XDG_CACHE_HOME/quadfleet/numba/<hash>``, under ``NUMBA_CACHE_DIR`` if that is set): any change of any
law compiles everything anew. The first run after an install or a change compiles for about two minutes.
"""

from __future__ import annotations

import hashlib
import os
import sys
from pathlib import Path
from typing import NamedTuple

import numpy as np

from quadfleet.errors import ScenarioError

_ON = ("1", "on", "true", "yes")
_AUTO = ("auto", "")
_OFF = ("0", "off", "false", "no")
#: cache folders of older sources kept next to the current one (other installs on the machine)
KEEP_CACHES = 4


def setting() -> str:
    """The ``QUADFLEET_NUMBA`` setting (lower case); a ScenarioError naming it for anything unknown."""
    flag = os.environ.get("QUADFLEET_NUMBA", "").strip().lower()
    if flag not in _ON + _AUTO + _OFF:
        raise ScenarioError("QUADFLEET_NUMBA", flag, "expected auto (or unset), 1 or 0")
    return flag


class KernelsUnavailable(ScenarioError, ImportError):
    """``QUADFLEET_NUMBA=1`` but numba cannot be used: one ``error:`` line at the CLI (exit 2)."""


#: modules of laws outside this folder (the master's time loop), by package and file name
COMPILED_ELSEWHERE = (("quadfleet.cosim", "steploop.py"),)


def compiled_sources() -> list[Path]:
    """Every source file whose functions are compiled: this folder's and :data:`COMPILED_ELSEWHERE`."""
    import importlib.util

    here = Path(__file__).resolve().parent
    files = sorted(here.glob("*.py"))
    for package, name in COMPILED_ELSEWHERE:
        try:
            spec = importlib.util.find_spec(package)
        except ImportError:  # a bundled copy of the components (an FMU) has no master
            continue
        for location in (spec.submodule_search_locations or []) if spec else []:
            if (Path(location) / name).is_file():
                files.append((Path(location) / name).resolve())
    return files


def source_digest() -> str:
    """A hash of every compiled source file: the key of the compiled cache."""
    h = hashlib.sha256()
    for path in compiled_sources():
        h.update(path.name.encode())
        h.update(path.read_bytes())
    return h.hexdigest()[:16]


def _cache_root() -> Path:
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "quadfleet" / "numba"


def _prune(root: Path, keep: Path) -> None:
    """Remove all but the newest :data:`KEEP_CACHES` cache folders besides ``keep`` (best effort)."""
    import shutil

    try:
        others = sorted((p for p in root.iterdir() if p.is_dir() and p != keep), key=lambda p: p.stat().st_mtime)
    except OSError:
        return
    for old in others[: max(0, len(others) - KEEP_CACHES)]:
        shutil.rmtree(old, ignore_errors=True)


def _cache_folder(opt_level: int) -> str | None:
    """The cache folder for this source and LLVM optimisation level (created), or None when no writable
    place exists. The level is part of the name because numba's index does not record it: code compiled
    at ``NUMBA_OPT=1`` (the test suite) must not be loaded by a run at the default level, or back."""
    root = Path(os.environ["NUMBA_CACHE_DIR"]) if os.environ.get("NUMBA_CACHE_DIR") else _cache_root()
    folder = root / f"{source_digest()}-O{opt_level}"
    try:
        folder.mkdir(parents=True, exist_ok=True)
        os.utime(folder)
    except OSError:
        return None
    if not os.environ.get("NUMBA_CACHE_DIR"):
        _prune(root, folder)
    return str(folder)


def _install_locator(numba, folder: str) -> bool:
    """Make numba cache the functions of the compiled sources (and only those) under ``folder``.

    A locator class in front of numba's own: other code in the process caches where it would without
    quadfleet. False when this numba has no such hook (the functions are then compiled in every process).
    """
    from numba.core import caching

    covered = {str(path) for path in compiled_sources()}

    class PackageLocator(caching._SourceFileBackedLocatorMixin, caching._CacheLocator):
        def __init__(self, py_func, py_file):
            self._py_file = py_file
            self._lineno = py_func.__code__.co_firstlineno
            self._cache_path = os.path.join(folder, self.get_suitable_cache_subpath(py_file))

        def get_cache_path(self):
            return self._cache_path

        @classmethod
        def from_function(cls, py_func, py_file):
            if str(Path(py_file).resolve()) not in covered:
                return None
            return super().from_function(py_func, py_file)

    classes = getattr(caching.CacheImpl, "_locator_classes", None)
    if not isinstance(classes, list):
        return False
    classes.insert(0, PackageLocator)
    return True


def _load_numba():
    """numba, configured for this package's cache, or None (and why) when the numpy mode must run."""
    flag = setting()
    if flag in _OFF:
        return None, "QUADFLEET_NUMBA=0"
    try:
        import numba
    except ImportError as exc:
        if flag in _ON:
            raise KernelsUnavailable("QUADFLEET_NUMBA", flag, f"numba cannot be imported ({exc})") from None
        return None, "numba is not installed"
    if numba.config.DISABLE_JIT:
        return None, "NUMBA_DISABLE_JIT is set"
    return numba, ""


class Views(NamedTuple):
    """A table of 1-D float64 arrays that a law indexes at run time (``copy_views``, ``copy_from_view``).

    Compiled code reads array ``i`` from its address and length, so that a table of hundreds of arrays
    is two integer columns, not a tuple numba would type (and LLVM optimise) element by element; the
    numpy reading takes ``arrays[i]``. ``arrays`` is empty in a table only compiled code reads (see
    :func:`views`); its owner then keeps the arrays alive.
    """

    address: np.ndarray  # int64 (n,) address of the first element of array i
    size: np.ndarray  # int64 (n,) its number of elements
    arrays: tuple  # the arrays themselves


def views(arrays: list[np.ndarray], python: bool = True) -> Views:
    """The :class:`Views` table of C-contiguous 1-D float64 arrays (one placeholder if there are none).

    ``python``: Python code may read the table (the numpy readings need ``arrays``). Without it the
    table holds the addresses only, and the caller keeps the arrays alive: a tuple of hundreds of arrays
    in the arguments of compiled code costs its compile time even where nothing reads it.
    """
    arrays = list(arrays) or [np.zeros(1)]
    for a in arrays:
        if a.dtype != np.float64 or a.ndim != 1 or not a.flags.c_contiguous:
            raise ValueError(f"a view table holds contiguous 1-D float64 arrays, not {a.dtype} {a.shape}")
    address = np.array([a.__array_interface__["data"][0] for a in arrays], dtype=np.int64)
    size = np.array([a.shape[0] for a in arrays], dtype=np.int64)
    return Views(address, size, tuple(arrays) if python else ())


def _copy_views_numpy(dst: Views, i: int, src: Views, j: int) -> None:
    """Array ``j`` of ``src`` into array ``i`` of ``dst`` (the numpy reading of ``copy_views``)."""
    dst.arrays[i][...] = src.arrays[j]


def _copy_from_view_numpy(dst: np.ndarray, d0: int, src: Views, j: int, s0: int, n: int) -> None:
    """``dst[d0:d0 + n] = src.arrays[j][s0:s0 + n]`` (the numpy reading of ``copy_from_view``)."""
    dst[d0 : d0 + n] = src.arrays[j][s0 : s0 + n]


#: the numpy readings of the primitives a Python twin (:func:`python_twin`) uses instead of the
#: compiled ones' element loops
_PYTHON_PRIMITIVES = {
    "copy_views": _copy_views_numpy,
    "copy_from_view": _copy_from_view_numpy,
}

_numba, WHY_NUMPY = _load_numba()
#: True when the laws run compiled by numba, False on the numpy path
COMPILED = _numba is not None

if COMPILED:
    _folder = _cache_folder(int(_numba.config.OPT))
    _CACHE = _folder is not None and _install_locator(_numba, _folder)
    if not _CACHE:
        sys.stderr.write("quadfleet: no writable cache folder for the compiled laws; they compile in every process\n")

    def _compile(fn, **options):
        """``numba.njit`` with the package's options, cached on disk where the function has a source file."""
        try:
            dispatcher = _numba.njit(cache=_CACHE, nogil=True, error_model="numpy", **options)(fn)
        except RuntimeError:  # no cache locator (a function defined outside a file, e.g. in a notebook)
            dispatcher = _numba.njit(cache=False, nogil=True, error_model="numpy", **options)(fn)
        dispatcher.__doc__ = fn.__doc__
        return dispatcher

    def law(fn=None, *, allocates: bool = False):
        """A law (or a component step): compiled by numba, cached on disk, GIL released.

        Compiled without numba's reference counting unless ``allocates`` (the law creates arrays): the
        kernels only read and write arrays their callers own, and counting every array a structure holds
        at every call would cost more than the laws themselves.
        """
        if fn is None:
            return lambda f: law(f, allocates=allocates)
        return _compile(fn, _nrt=allocates)

    def inline_law(fn):
        """A tiny law inlined where it is called (a call would copy its tuple arguments)."""
        return _compile(fn, inline="always", _nrt=False)

    rows = range

    @inline_law
    def select(condition, a, b):
        """``a`` where ``condition`` holds, else ``b`` (element-wise on the numpy path)."""
        return a if condition else b

    @inline_law
    def scatter_add(out, i, value):
        """``out[i] += value`` for every element (an index array may repeat an index on the numpy path)."""
        out[i] += value

    @inline_law
    def scatter_add2(out, i, c, value):
        """``out[i, c] += value`` for every element (repeated indices add up)."""
        out[i, c] += value

    @inline_law
    def any_of(flag):
        """True if the element condition holds for some element."""
        return bool(flag)

    @inline_law
    def row_update(out, j, x, a, y):
        """``out[j, :] = x[j, :] + a * y[j, :]`` (one block operation on the numpy path)."""
        for c in range(out.shape[1]):
            out[j, c] = x[j, c] + a * y[j, c]

    @inline_law
    def row_copy(out, j, x):
        """``out[j, :] = x[j, :]``."""
        for c in range(out.shape[1]):
            out[j, c] = x[j, c]

    @inline_law
    def row_sum(x, j):
        """The sum of row ``j`` (inf or NaN when any entry is)."""
        total = 0.0
        for c in range(x.shape[1]):
            total += x[j, c]
        return total

    @inline_law
    def rk4_combine(out, j, x, h6, k):
        """``out[j] = x[j] + h6 (k1 + 2 k2 + 2 k3 + k4)[j]``: the classical RK4 update from four stage rates."""
        for c in range(out.shape[1]):
            rates = h6 * k[0, j, c] + (2.0 * h6) * k[1, j, c] + (2.0 * h6) * k[2, j, c] + h6 * k[3, j, c]
            out[j, c] = x[j, c] + rates

    @inline_law
    def copy_array(dst, src):
        """``dst[...] = src`` for C-contiguous arrays of one size (a slice copy would need numba's runtime)."""
        a = dst.reshape(dst.size)
        b = src.reshape(src.size)
        for i in range(a.size):
            a[i] = b[i]

    from numba.core import types as _types
    from numba.core.extending import intrinsic as _intrinsic

    @_intrinsic
    def _float_pointer(typingctx, address):
        """The integer ``address`` as a ``double *``."""
        sig = _types.CPointer(_types.float64)(_types.int64)

        def codegen(context, builder, signature, args):
            return builder.inttoptr(args[0], context.get_value_type(signature.return_type))

        return sig, codegen

    @inline_law
    def copy_views(dst, i, src, j):
        """Array ``j`` of the :class:`Views` table ``src`` into array ``i`` of ``dst`` (of one size)."""
        d = _float_pointer(dst.address[i])
        s = _float_pointer(src.address[j])
        for c in range(dst.size[i]):
            d[c] = s[c]

    @inline_law
    def copy_from_view(dst, d0, src, j, s0, n):
        """``dst[d0:d0 + n] = src.arrays[j][s0:s0 + n]`` (``src`` a :class:`Views` table)."""
        s = _float_pointer(src.address[j])
        for c in range(n):
            dst[d0 + c] = s[s0 + c]

    @inline_law
    def fill_normal(rng, out):
        """``out[...] = rng.standard_normal(out.shape)`` without allocating: the same draws, in C order."""
        flat = out.reshape(out.size)
        for i in range(flat.size):
            flat[i] = rng.standard_normal()

    @inline_law
    def fill_uniform(rng, out):
        """``out[...] = rng.random(out.shape)`` (uniform on [0, 1)) without allocating, in C order."""
        flat = out.reshape(out.size)
        for i in range(flat.size):
            flat[i] = rng.random()

    def step_path() -> str:
        """Which path this process runs: ``"numba <version>"`` or ``"numpy"``."""
        return f"numba {_numba.__version__}"

    def entry_point(dispatcher, args: tuple):
        """The compiled entry point of ``dispatcher`` for these arguments, called without numba's typing
        of every argument (the caller keeps the argument types), or the dispatcher itself."""
        try:
            sig = tuple(dispatcher.typeof_pyval(a) for a in args)
            return dispatcher.overloads[sig].entry_point
        except (AttributeError, KeyError, TypeError):
            return dispatcher

else:

    def law(fn=None, *, allocates: bool = False):
        """A law (or a component step): plain Python on numpy columns."""
        if fn is None:
            return lambda f: f
        return fn

    inline_law = law

    def rows(lo: int, hi: int | None = None) -> tuple[slice]:
        """The element index of the numpy path: one slice over every element."""
        return (slice(0, lo) if hi is None else slice(lo, hi),)

    select = np.where

    def scatter_add(out: np.ndarray, i: np.ndarray, value) -> None:
        """``out[i] += value``; repeated indices add up."""
        np.add.at(out, i, value)

    def scatter_add2(out: np.ndarray, i: np.ndarray, c: int, value) -> None:
        """``out[i, c] += value``; repeated indices add up."""
        np.add.at(out[:, c], i, value)

    def any_of(flag) -> bool:
        """True if the element condition holds for some element."""
        return bool(np.any(flag))

    def row_update(out: np.ndarray, j, x: np.ndarray, a, y: np.ndarray) -> None:
        """``out[j, :] = x[j, :] + a * y[j, :]``."""
        out[j] = x[j] + a * y[j]

    def row_copy(out: np.ndarray, j, x: np.ndarray) -> None:
        """``out[j, :] = x[j, :]``."""
        out[j] = x[j]

    def row_sum(x: np.ndarray, j) -> np.ndarray:
        """The sum of rows ``j`` (inf or NaN when any entry is)."""
        return x[j].sum(axis=1)

    def rk4_combine(out: np.ndarray, j, x: np.ndarray, h6: float, k: np.ndarray) -> None:
        """``out[j] = x[j] + h6 (k1 + 2 k2 + 2 k3 + k4)[j]``: the classical RK4 update from four stage rates."""
        out[j] = x[j] + (h6 * k[0, j] + (2.0 * h6) * k[1, j] + (2.0 * h6) * k[2, j] + h6 * k[3, j])

    def copy_array(dst: np.ndarray, src: np.ndarray) -> None:
        """``dst[...] = src``."""
        dst[...] = src

    copy_views = _copy_views_numpy
    copy_from_view = _copy_from_view_numpy

    def fill_normal(rng: np.random.Generator, out: np.ndarray) -> None:
        """``out[...] = rng.standard_normal(out.shape)`` (``out`` C-contiguous float64)."""
        rng.standard_normal(out=out)

    def fill_uniform(rng: np.random.Generator, out: np.ndarray) -> None:
        """``out[...] = rng.random(out.shape)`` (uniform on [0, 1); ``out`` C-contiguous float64)."""
        rng.random(out=out)

    def step_path() -> str:
        """Which path this process runs: ``"numba <version>"`` or ``"numpy"``."""
        return "numpy"

    def entry_point(dispatcher, args: tuple):
        """The function itself (there is no compiled entry point on the numpy path)."""
        return dispatcher


def python_twin(module):
    """The functions of a module of laws as plain Python calling each other (a namespace).

    For a compiled loop that must also run over Python objects (components without kernel data): the
    module's source is executed once more and every compiled function replaced by its Python original,
    whose globals are this namespace, so the functions call one another as Python. On the numpy path the
    module itself already is Python.
    """
    import types

    if not COMPILED:
        return module
    source = Path(module.__file__).read_text()
    ns: dict = {"__name__": f"{module.__name__}_python", "__file__": module.__file__}
    exec(compile(source, module.__file__, "exec"), ns)  # noqa: S102 - our own module's source
    for key, value in list(ns.items()):
        if key in _PYTHON_PRIMITIVES:
            ns[key] = _PYTHON_PRIMITIVES[key]
        elif hasattr(value, "py_func"):
            ns[key] = value.py_func
    ns["literal_unroll"] = lambda entries: entries
    return types.SimpleNamespace(**ns)


def numpy_errors():
    """The error state the numpy path runs under: a value not selected may overflow or divide by zero."""
    return np.errstate(all="ignore")
