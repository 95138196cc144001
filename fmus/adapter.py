"""The Python side of quadfleet's FMUs: the wrapped :class:`Component`, its value buffers, the slave protocol.

An exported FMU carries, in its ``resources/`` folder, a copy of this file (``quadfleet_adapter.py``),
``quadfleet_boot.py`` (``fmus/boot.py``: the runtime check), the JSON configuration
(``quadfleet_fmu.json``: which component class, the structural parameters fixed at export, the start
values of the other parameters), the declared runtime (``quadfleet_runtime.json``), the interpreter
record for native hosts (``quadfleet_python.txt``) and a copy of the package source (every ``.py`` of
``core/`` as ``quadfleet/``, of ``components/`` as ``quadfleet/components/``). The FMU's shared library
(``fmus/native/``, C) embeds CPython, loads the boot module, which checks the runtime and creates a
:class:`Slave` of this file. The library then reads and writes the slave's value buffers directly
(one flat numpy array per FMI type, shared by address) and calls the slave for the lifecycle: every
method the library calls returns an FMI status (``| HAS_MESSAGES`` when log messages are queued, which
the library then takes with :meth:`Slave.take_messages`).

* The bundled package is imported under a private name (:func:`bundle_package`:
  ``_quadfleet_fmu_<hash of the sources>``), with ``import quadfleet...`` inside it redirected to that
  name, so the FMU always runs the code it was built with, even where another ``quadfleet`` (the host's
  own) is imported, and lazy imports inside the bundled code keep finding the bundled modules. The
  sources are imported from a persistent copy (:func:`runtime_folder`), so ``.pyc`` files and any
  compilation cache the bundled code keeps next to its sources (numba's) outlive the host's temporary
  extraction folder. Nothing here selects how the components compute: they decide as the native ones do.
* :class:`Layout` derives the FMU variable table from the component: one :class:`Slot` per input,
  output and parameter, each with an FMI base type, a shape and a place in one flat buffer per type.
* :class:`ComponentHost` instantiates the component from the parameter values at initialisation and
  steps it; the component reads its inputs from, and writes its outputs to, the buffers themselves.
* Every failure becomes :class:`ComponentFailure`, logged as one readable line plus one machine-readable
  line (``quadfleet-report: {json}``) that the importing side (``quadfleet.cosim.fmu_component``) parses
  to re-raise the same error type (ScenarioError naming the parameter, DivergenceError with its reason).

This module must not import ``quadfleet``: inside an FMU it is loaded before (and in order to) import the
bundled package.
"""

from __future__ import annotations

import builtins
import copy
import hashlib
import importlib
import importlib.abc
import importlib.machinery
import importlib.util
import json
import math
import os
import re
import shutil
import sys
import tempfile
from dataclasses import dataclass
from typing import Any

import numpy as np

CONFIG_FILE = "quadfleet_fmu.json"
ADAPTER_FILE = "quadfleet_adapter.py"
BOOT_FILE = "quadfleet_boot.py"
RUNTIME_FILE = "quadfleet_runtime.json"
PYTHON_FILE = "quadfleet_python.txt"
REPORT_PREFIX = "quadfleet-report: "
CONFIG_FORMAT = 2
BUNDLE_PREFIX = "_quadfleet_fmu_"

#: FMI base types in value-reference order, and the numpy dtype of each type's value buffer.
FMI_TYPES = ("Real", "Integer", "Boolean", "String")
BUFFER_DTYPES = {"Real": np.float64, "Integer": np.int64, "Boolean": np.bool_, "String": object}
#: Slot roles in value-reference order within one type.
ROLES = ("input", "output", "parameter", "constant")
#: the codes the FMU library uses for types and roles (fmus/native/qf_core.h)
C_TYPES = {t: i for i, t in enumerate(FMI_TYPES)}
C_ROLES = {"input": 0, "output": 1, "parameter": 2, "constant": 3, "independent": 4}
#: FMI status codes (FMI 2.0 and 3.0 alike) and the flag for queued log messages
OK, WARNING, DISCARD, ERROR, FATAL = 0, 1, 2, 3, 4
HAS_MESSAGES = 0x10


# --- units ------------------------------------------------------------------------------------------------
#: SI base units of FMI's <BaseUnit> (and SSP's); derived units in terms of them (factor, exponents)
_UNIT_SYMBOLS: dict[str, tuple[float, dict[str, int]]] = {
    "1": (1.0, {}),
    "m": (1.0, {"m": 1}),
    "s": (1.0, {"s": 1}),
    "kg": (1.0, {"kg": 1}),
    "g": (1e-3, {"kg": 1}),
    "A": (1.0, {"A": 1}),
    "K": (1.0, {"K": 1}),
    "mol": (1.0, {"mol": 1}),
    "cd": (1.0, {"cd": 1}),
    "rad": (1.0, {"rad": 1}),
    "deg": (math.pi / 180.0, {"rad": 1}),
    "N": (1.0, {"kg": 1, "m": 1, "s": -2}),
    "J": (1.0, {"kg": 1, "m": 2, "s": -2}),
    "W": (1.0, {"kg": 1, "m": 2, "s": -3}),
    "Hz": (1.0, {"s": -1}),
}


def base_unit(unit: str) -> tuple[float, dict[str, int]] | None:
    """(factor, SI base-unit exponents) of a Modelica/FMI unit string, or None if it has none.

    Grammar: factors separated by ``.``, ``*`` or spaces, one ``/`` (its right-hand side may be in
    parentheses), each factor a symbol with an optional integer exponent (``m2``, ``s-1``, ``s^2``):
    ``N.m``, ``kg.m2``, ``m/s2``, ``1/(m s)``, ``s/rad2``. A fractional exponent (``m^0.5/s``) or an
    unknown symbol has no SI base-unit representation (FMI's exponents are integers): None.
    """
    text = unit.strip()
    if not text or re.search(r"\^\s*-?\d*\.\d", text):  # empty, or a fractional exponent
        return None
    num, _, den = text.partition("/")
    if "/" in den:
        return None
    den = den.strip()
    if den.startswith("(") and den.endswith(")"):
        den = den[1:-1]
    factor, exps = 1.0, {}
    for part, sign in ((num, 1), (den, -1)):
        for token in part.replace("*", " ").replace(".", " ").split():
            if token == "1":
                continue
            sym = token.rstrip("0123456789-^")
            power_text = token[len(sym) :].lstrip("^")
            if sym not in _UNIT_SYMBOLS or "(" in token or ")" in token:
                return None
            try:
                power = int(power_text) if power_text else 1
            except ValueError:
                return None
            f, e = _UNIT_SYMBOLS[sym]
            factor *= f ** (power * sign)
            for k, v in e.items():
                exps[k] = exps.get(k, 0) + v * power * sign
    return factor, {k: v for k, v in exps.items() if v}


def base_unit_attributes(unit: str) -> dict[str, str] | None:
    """The attributes of ``<BaseUnit>`` for ``unit`` (``{}`` for ``1``), or None if it has none."""
    parsed = base_unit(unit)
    if parsed is None:
        return None
    factor, exps = parsed
    attrs = {k: str(v) for k, v in sorted(exps.items())}
    if factor != 1.0:
        attrs["factor"] = repr(factor)
    return attrs


# --- the bundled package ------------------------------------------------------------------------------
def read_config(resources: str) -> dict:
    """The JSON configuration written by ``quadfleet.fmus.build`` into the FMU resources."""
    with open(os.path.join(resources, CONFIG_FILE), encoding="utf-8") as fh:
        config = json.load(fh)
    if config.get("format") != CONFIG_FORMAT:
        raise RuntimeError(f"{CONFIG_FILE}: unsupported format {config.get('format')!r} (expected {CONFIG_FORMAT})")
    return config


def bundle_files(folder: str) -> list[str]:
    """The bundled package's source files below ``folder`` (relative paths, sorted)."""
    out = []
    for here, dirs, files in os.walk(folder):
        dirs[:] = sorted(d for d in dirs if d != "__pycache__")
        out += [os.path.relpath(os.path.join(here, f), folder) for f in files if f.endswith(".py")]
    return sorted(out)


def bundle_digest(resources: str) -> str:
    """SHA-256 of the bundled package files: FMUs (and extractions) with the same code share one import."""
    h = hashlib.sha256()
    base = os.path.join(resources, "quadfleet")
    for rel in bundle_files(base):
        with open(os.path.join(base, rel), "rb") as fh:
            h.update(rel.replace(os.sep, "/").encode() + b"\0" + fh.read() + b"\0")
    return h.hexdigest()


def runtime_root() -> str:
    """Where bundled sources are kept between processes: ``$QUADFLEET_FMU_RUNTIME_DIR``, else the user's
    cache folder (``$XDG_CACHE_HOME`` or ``~/.cache``) + ``quadfleet/fmu-runtime``."""
    env = os.environ.get("QUADFLEET_FMU_RUNTIME_DIR")
    if env:
        return env
    cache = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return os.path.join(cache, "quadfleet", "fmu-runtime")


#: copies of bundles kept in the runtime folder (the least recently used beyond this are removed)
KEEP_RUNTIMES = 8
_MANIFEST = "manifest.json"


def runtime_folder(resources: str, digest: str) -> str:
    """The folder holding a persistent copy of the bundled ``quadfleet/`` package for ``digest``.

    Made once (copied into a private temporary folder, renamed into place; concurrent processes agree
    on one); a copy whose files do not match its manifest is made again. Where the runtime root cannot
    be written, the FMU's own ``resources`` folder is used (everything works; caches next to the sources
    then last only as long as the host keeps the extraction).
    """
    root = runtime_root()
    target = os.path.join(root, digest[:16])
    source = os.path.join(resources, "quadfleet")
    files = bundle_files(source)
    if not _runtime_intact(target, files):
        try:
            os.makedirs(root, exist_ok=True)
            tmp = tempfile.mkdtemp(prefix=".copy-", dir=root)
        except OSError:
            return resources
        try:
            for rel in files:
                dest = os.path.join(tmp, "quadfleet", rel)
                os.makedirs(os.path.dirname(dest), exist_ok=True)
                shutil.copy2(os.path.join(source, rel), dest)
            sizes = {rel: os.path.getsize(os.path.join(tmp, "quadfleet", rel)) for rel in files}
            with open(os.path.join(tmp, _MANIFEST), "w", encoding="utf-8") as fh:
                json.dump({"digest": digest, "files": sizes}, fh)
            os.chmod(tmp, 0o755)
            if not _runtime_intact(target, files):
                if os.path.exists(target):
                    shutil.rmtree(target, ignore_errors=True)
                os.rename(tmp, target)
        except OSError:
            if not _runtime_intact(target, files):
                return resources
        finally:
            shutil.rmtree(tmp, ignore_errors=True)
    try:
        os.utime(target)
        _prune_runtimes(root)
    except OSError:
        pass
    return target


def _runtime_intact(folder: str, files: list[str]) -> bool:
    try:
        with open(os.path.join(folder, _MANIFEST), encoding="utf-8") as fh:
            listed = json.load(fh)["files"]
        return sorted(listed) == files and all(
            os.path.getsize(os.path.join(folder, "quadfleet", rel)) == size for rel, size in listed.items()
        )
    except (OSError, ValueError, KeyError, TypeError):
        return False


def _prune_runtimes(root: str) -> None:
    folders = [os.path.join(root, d) for d in os.listdir(root) if len(d) == 16 and not d.startswith(".")]
    folders.sort(key=lambda p: os.stat(p).st_mtime_ns, reverse=True)
    for old in folders[KEEP_RUNTIMES:]:
        shutil.rmtree(old, ignore_errors=True)


class _BundleLoader(importlib.machinery.SourceFileLoader):
    """A source loader that runs the module with builtins whose ``__import__`` redirects ``quadfleet``."""

    def __init__(self, fullname: str, path: str, table: dict):
        super().__init__(fullname, path)
        self._builtins = table

    def exec_module(self, module: Any) -> None:
        module.__dict__["__builtins__"] = self._builtins
        super().exec_module(module)


class _BundleFinder(importlib.abc.MetaPathFinder):
    """Finds ``<private name>`` and its submodules in the bundle folder (and nothing else)."""

    def __init__(self, name: str, folder: str):
        self.name = name
        self.folder = folder
        real = builtins.__import__

        def redirected(module, globals=None, locals=None, fromlist=(), level=0):  # noqa: A002 - __import__'s own
            if level == 0 and (module == "quadfleet" or module.startswith("quadfleet.")):
                module = name + module[len("quadfleet") :]
            return real(module, globals, locals, fromlist, level)

        self.builtins = dict(builtins.__dict__)
        self.builtins["__import__"] = redirected

    def find_spec(self, fullname, path=None, target=None):  # noqa: ARG002 - MetaPathFinder signature
        if fullname != self.name and not fullname.startswith(self.name + "."):
            return None
        base = os.path.join(self.folder, *fullname.split(".")[1:])
        init = os.path.join(base, "__init__.py")
        if os.path.isfile(init):
            loader = _BundleLoader(fullname, init, self.builtins)
            return importlib.util.spec_from_file_location(
                fullname, init, loader=loader, submodule_search_locations=[base]
            )
        if os.path.isfile(base + ".py"):
            return importlib.util.spec_from_file_location(
                fullname, base + ".py", loader=_BundleLoader(fullname, base + ".py", self.builtins)
            )
        return None


def bundle_package(resources: str) -> str:
    """The private package name under which the FMU's bundled ``quadfleet`` is imported (done once)."""
    digest = bundle_digest(resources)
    name = BUNDLE_PREFIX + digest[:16]
    if name not in sys.modules:
        folder = os.path.join(runtime_folder(resources, digest), "quadfleet")
        finder = next((f for f in sys.meta_path if isinstance(f, _BundleFinder) and f.name == name), None)
        if finder is None:
            sys.meta_path.insert(0, _BundleFinder(name, folder))
        importlib.import_module(name)
    return name


def load_component_class(resources: str, target: str) -> tuple[type, Any]:
    """(component class, bundled ``quadfleet.errors`` module) for ``target`` = ``"quadfleet.x.y:Class"``."""
    package = bundle_package(resources)
    module_name, _, class_name = target.partition(":")
    if module_name != "quadfleet" and not module_name.startswith("quadfleet."):
        raise ImportError(f"{target}: not a module of the bundled quadfleet package")
    module = importlib.import_module(package + module_name[len("quadfleet") :])
    return getattr(module, class_name), importlib.import_module(package + ".errors")


# --- naming ---------------------------------------------------------------------------------------------
def scalar_names(name: str, shape: tuple[int, ...]) -> list[str]:
    """FMI 2.0 scalar names of an array in the Modelica convention, 1-based, C order.

    ``()`` -> ``[name]``; ``(2,)`` -> ``name[1], name[2]``; ``(2, 3)`` -> ``name[1,1] ... name[2,3]``.
    """
    if not shape:
        return [name]
    return [f"{name}[{','.join(str(i + 1) for i in idx)}]" for idx in np.ndindex(*shape)]


# --- the variable table -------------------------------------------------------------------------------
@dataclass
class Slot:
    """One FMU variable group: a component input/output or a parameter, with its place in a buffer."""

    name: str
    role: str  # "input" | "output" | "parameter" | "constant"
    fmi_type: str  # "Real" | "Integer" | "Boolean" | "String"
    shape: tuple[int, ...]
    unit: str
    description: str
    variability: str  # FMI variability: continuous, discrete, fixed, constant
    start: Any  # np.ndarray of the slot's shape (str for String)
    dtype: str  # the component's dtype: float64, int64, bool, str
    offset: int = 0  # first index in the type's buffer
    size: int = 1


def _parameter_type(kind: str) -> tuple[str, str]:
    return {
        "float": ("Real", "float64"),
        "array": ("Real", "float64"),
        "int": ("Integer", "int64"),
        "bool": ("Boolean", "bool"),
        "str": ("String", "str"),
    }[kind]


def _io_type(dtype: str) -> str:
    return {"float64": "Real", "int64": "Integer", "bool": "Boolean"}[dtype]


class Layout:
    """The FMU's variables for one component class and export configuration, in value-reference order.

    Order: by FMI type (Real, Integer, Boolean, String), then role (inputs, outputs, parameters,
    constants), then the component's own order. So each type's inputs, and each type's outputs, are one
    contiguous block of its buffer (and of FMI 2.0 value references): the importer sets all inputs and
    gets all outputs with one call each. Structural parameters (``config["structural"]``, e.g.
    ``n_agents``, ``actuation``) fix the shapes and become constants; every other ``ParameterSpec`` is a
    fixed parameter whose shape is that of its resolved export-time value.
    """

    def __init__(self, slots: list[Slot]):
        order = {t: i for i, t in enumerate(FMI_TYPES)}
        roles = {r: i for i, r in enumerate(ROLES)}
        indexed = sorted(enumerate(slots), key=lambda p: (order[p[1].fmi_type], roles[p[1].role], p[0]))
        self.slots = [s for _, s in indexed]
        self.sizes = dict.fromkeys(FMI_TYPES, 0)
        for s in self.slots:
            s.size = int(np.prod(s.shape)) if s.shape else 1
            s.offset = self.sizes[s.fmi_type]
            self.sizes[s.fmi_type] += s.size
        self.by_name = {s.name: s for s in self.slots}

    @classmethod
    def from_component(cls, comp: Any, structural: dict[str, Any]) -> Layout:
        """The layout of an instantiated component (its variable table and resolved parameters)."""
        slots: list[Slot] = []
        for v in comp.variables:
            if v.causality not in ("input", "output"):
                continue
            start = np.array((comp.inputs if v.causality == "input" else comp.outputs)[v.name], copy=True)
            slots.append(
                Slot(
                    v.name,
                    v.causality,
                    _io_type(v.dtype),
                    tuple(v.shape),
                    v.unit,
                    v.description,
                    v.variability,
                    start,
                    v.dtype,
                )
            )
        for spec in comp.PARAMETERS:
            fmi_type, dtype = _parameter_type(spec.kind)
            value = comp.params[spec.name]
            role = "constant" if spec.name in structural else "parameter"
            if fmi_type == "String":
                start, shape = str(value), ()
            else:
                start = np.array(value, dtype=BUFFER_DTYPES[fmi_type])
                shape = tuple(start.shape)
            slots.append(
                Slot(
                    spec.name,
                    role,
                    fmi_type,
                    shape,
                    spec.unit,
                    spec.description,
                    "constant" if role == "constant" else "fixed",
                    start,
                    dtype,
                )
            )
        return cls(slots)

    def of_role(self, role: str, fmi_type: str | None = None) -> list[Slot]:
        return [s for s in self.slots if s.role == role and (fmi_type is None or s.fmi_type == fmi_type)]

    def block(self, role: str, fmi_type: str) -> tuple[int, int]:
        """[start, stop) of the contiguous buffer block of ``role`` slots of ``fmi_type``."""
        slots = self.of_role(role, fmi_type)
        if not slots:
            return (0, 0)
        return slots[0].offset, slots[-1].offset + slots[-1].size

    def units(self) -> list[str]:
        """Every non-empty unit of a Real slot, in first-use order."""
        seen: dict[str, None] = {}
        for s in self.slots:
            if s.fmi_type == "Real" and s.unit:
                seen.setdefault(s.unit, None)
        return list(seen)

    def fmi3_slots(self) -> list[Slot]:
        """The slots that are FMI 3.0 variables, in value-reference order 1, 2, ... (empty arrays are none)."""
        return [s for s in self.slots if s.size > 0]

    def element_name(self, slot: Slot, index: int) -> str:
        """The FMI 2.0 name of element ``index`` (flat, C order) of ``slot``: ``position[2,3]``."""
        if not slot.shape:
            return slot.name
        return f"{slot.name}[{','.join(str(i + 1) for i in np.unravel_index(index, slot.shape))}]"


def format_values(fmi_type: str, values: Any) -> str:
    """A start attribute: shortest round-trip decimal for Reals (exact), true/false, integers; space-separated."""
    flat = np.ravel(np.asarray(values))
    if fmi_type == "Real":
        return " ".join(repr(float(v)) for v in flat)
    if fmi_type == "Boolean":
        return " ".join("true" if bool(v) else "false" for v in flat)
    return " ".join(str(int(v)) for v in flat)


# --- failures -----------------------------------------------------------------------------------------
def plain_value(value: Any) -> Any:
    """A JSON-able rendering of a parameter value: numpy arrays -> nested lists, numpy scalars -> Python
    numbers, tuples -> lists, dicts and lists element by element; anything else its ``repr``."""
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, (list, tuple)):
        return [plain_value(v) for v in value]
    if isinstance(value, dict):
        return {k: plain_value(v) for k, v in value.items()}
    if isinstance(value, (str, int, float, bool)) or value is None:
        return value
    return repr(value)


class ComponentFailure(Exception):
    """A failure of the wrapped component: a readable line (``str``) and a JSON report (``report_line``)."""

    def __init__(self, report: dict):
        self.report = report
        super().__init__(f"{report['error']}: {report['message']}")

    @property
    def report_line(self) -> str:
        return f"{REPORT_PREFIX}{json.dumps(self.report)}"


def parse_reports(text: str) -> list[dict]:
    """Every report line in a log message (used by the importer)."""
    out = []
    for line in text.splitlines():
        at = line.find(REPORT_PREFIX)
        if at >= 0:
            try:
                out.append(json.loads(line[at + len(REPORT_PREFIX) :]))
            except json.JSONDecodeError:
                pass
    return out


def _declared_optional(resources: str) -> dict[str, str]:
    """Optional packages of the declared runtime: name -> purpose."""
    try:
        with open(os.path.join(resources, RUNTIME_FILE), encoding="utf-8") as fh:
            runtime = json.load(fh)
        return {p["name"]: p.get("purpose", "") for p in runtime.get("packages", []) if p.get("optional")}
    except (OSError, ValueError, KeyError, TypeError):
        return {}


# --- copying between the FMU's buffers and a component's ports ------------------------------------------
def _root(a: np.ndarray) -> np.ndarray:
    while isinstance(a.base, np.ndarray):
        a = a.base
    return a


def _flat_run(arrays: list[np.ndarray]) -> np.ndarray | None:
    """One flat view over ``arrays`` if they lie back to back in one buffer with one dtype, else None."""
    first = arrays[0]
    root = _root(first)
    if root.ndim != 1 or not root.flags.c_contiguous or root.itemsize != first.itemsize:
        return None
    base = root.__array_interface__["data"][0]
    start = first.__array_interface__["data"][0]
    at = start
    for a in arrays:
        if a.dtype != first.dtype or not a.flags.c_contiguous or _root(a) is not root:
            return None
        if a.__array_interface__["data"][0] != at:
            return None
        at += a.nbytes
    lo = (start - base) // root.itemsize
    hi = lo + (at - start) // root.itemsize
    return root[lo:hi].view(first.dtype)


def copy_plan(ports: dict, slots: list, to_component: bool) -> list[tuple[np.ndarray, np.ndarray]]:
    """(destination, source) pairs that copy the FMU buffer views ``slots`` (name, view) into the
    component's ``ports`` (``to_component``) or back. The component's arrays are never rebound (its
    kernel data holds them); ports that are neighbours in both the buffer and the component's own
    block are one pair, so a component whose inputs are all float64 copies them with one assignment."""
    pairs = [(ports[name], view) for name, view in slots if view.size]
    plan: list[tuple[np.ndarray, np.ndarray]] = []
    run: list[tuple[np.ndarray, np.ndarray]] = []

    def flush() -> None:
        if not run:
            return
        mine = _flat_run([p for p, _ in run]) if len(run) > 1 else None
        theirs = _flat_run([v for _, v in run]) if len(run) > 1 else None
        if mine is not None and theirs is not None and mine.dtype == theirs.dtype:
            plan.append((mine, theirs) if to_component else (theirs, mine))
        else:
            for p, v in run:
                plan.append((p, v.reshape(p.shape)) if to_component else (v, p.reshape(v.shape)))
        run.clear()

    for port, view in pairs:
        if run:
            prev_port, prev_view = run[-1]
            adjacent = (
                port.dtype == prev_port.dtype == view.dtype
                and port.flags.c_contiguous
                and port.__array_interface__["data"][0] == prev_port.__array_interface__["data"][0] + prev_port.nbytes
                and view.__array_interface__["data"][0] == prev_view.__array_interface__["data"][0] + prev_view.nbytes
            )
            if not adjacent:
                flush()
        run.append((port, view))
    flush()
    return plan


# --- the slave core -------------------------------------------------------------------------------------
class ComponentHost:
    """The wrapped component and the flat value buffers the FMI layer reads and writes.

    ``buffers[t]`` holds every value of FMI type ``t`` in layout order (inputs, outputs, parameters,
    constants). Parameters are read from the buffers when the component is (re)built: at
    ``enter_initialization_mode`` (so a bad value fails there, naming the parameter) and again at
    ``exit_initialization_mode`` if a parameter was set in between.
    """

    def __init__(self, resources: str, instance_name: str, config: dict | None = None):
        self.resources = resources
        self.instance_name = instance_name
        self.config = read_config(resources) if config is None else config
        self.cls, self.errors = load_component_class(resources, self.config["class"])
        self.structural = dict(self.config.get("structural", {}))
        try:
            template = self.cls(instance_name, {**self.config.get("parameters", {}), **self.structural})
        except Exception as exc:  # noqa: BLE001 - reported with the component's words
            raise self.failure(exc, "instantiate", 0.0) from None
        self.layout = Layout.from_component(template, self.structural)
        self.buffers: dict[str, Any] = {}
        for t in FMI_TYPES:
            if t == "String":
                self.buffers[t] = [""] * self.layout.sizes[t]
            else:
                self.buffers[t] = np.zeros(self.layout.sizes[t], dtype=BUFFER_DTYPES[t])
        for s in self.layout.slots:
            if s.fmi_type == "String":
                self.buffers["String"][s.offset] = s.start
            else:
                self.buffers[s.fmi_type][s.offset : s.offset + s.size] = np.ravel(s.start)
        self._start = copy.deepcopy(self.buffers)
        self._inputs = [(s.name, self.view(s)) for s in self.layout.of_role("input")]
        self._outputs = [(s.name, self.view(s)) for s in self.layout.of_role("output")]
        self.component: Any = None
        self._in_copies: list = []  # (destination, source) array pairs copied before / after each step
        self._out_copies: list = []
        self.phase = "instantiated"
        self.t0 = 0.0
        self.time = 0.0
        self._dirty = True

    # --- buffers ------------------------------------------------------------------------------------
    def view(self, slot: Slot) -> np.ndarray:
        """The slot's values as an array view of its buffer (String slots: not supported)."""
        return self.buffers[slot.fmi_type][slot.offset : slot.offset + slot.size].reshape(slot.shape)

    def slot_at(self, fmi_type: str, index: int) -> Slot:
        for s in self.layout.slots:
            if s.fmi_type == fmi_type and s.offset <= index < s.offset + s.size:
                return s
        raise IndexError(f"no {fmi_type} value at {index}")

    def parameters(self) -> dict[str, Any]:
        """The parameter dict for the component, from the buffers (structural values from the config)."""
        out: dict[str, Any] = dict(self.structural)
        for s in self.layout.of_role("parameter"):
            if s.fmi_type == "String":
                out[s.name] = self.buffers["String"][s.offset]
            elif s.shape:
                out[s.name] = self.view(s).copy()
            elif s.fmi_type == "Real":
                out[s.name] = float(self.buffers["Real"][s.offset])
            elif s.fmi_type == "Integer":
                out[s.name] = int(self.buffers["Integer"][s.offset])
            else:
                out[s.name] = bool(self.buffers["Boolean"][s.offset])
        return out

    def mark_dirty(self) -> None:
        """A parameter was set: the component is rebuilt before it runs."""
        self._dirty = True

    # --- failures -------------------------------------------------------------------------------------
    def failure(self, exc: BaseException, phase: str, t: float) -> ComponentFailure:
        """Wrap an exception of the component as :class:`ComponentFailure` (a report the importer reads)."""
        if isinstance(exc, ComponentFailure):
            return exc
        errors = getattr(self, "errors", None)
        report: dict[str, Any] = {
            "error": type(exc).__name__,
            "message": str(exc),
            "component": self.instance_name,
            "phase": phase,
            "time": float(t),
        }
        if errors is not None and isinstance(exc, errors.ScenarioError):
            report.update(error="ScenarioError", field=exc.field, value=plain_value(exc.value), reason=exc.reason)
        elif errors is not None and isinstance(exc, errors.DivergenceError):
            report.update(error="DivergenceError", time=float(exc.time), reason=exc.reason)
        elif errors is not None and isinstance(exc, errors.ComponentError):
            report.update(error="ComponentError", reason=exc.reason, time=float(exc.time))
        elif isinstance(exc, ModuleNotFoundError) and exc.name:
            package = exc.name.partition(".")[0]
            optional = _declared_optional(self.resources)
            declared = (
                f" (declared optional: {optional[package]})"
                if package in optional
                else " (not part of its declared runtime)"
            )
            reason = (
                f"needs the Python package {package}{declared}, which is not installed in the Python "
                f"environment of {sys.executable}"
            )
            report.update(error="MissingPackage", package=package, reason=reason, message=reason)
        else:
            report["reason"] = f"{type(exc).__name__}: {exc}"
        return ComponentFailure(report)

    # --- lifecycle ------------------------------------------------------------------------------------
    def _build(self) -> None:
        """(Re)instantiate the component from the parameter buffers; its variable table must not change."""
        try:
            comp = self.cls(self.instance_name, self.parameters())
        except Exception as exc:  # noqa: BLE001
            raise self.failure(exc, "initialization", self.t0) from None
        for name, view in self._inputs + self._outputs:
            have = (comp.inputs if self.layout.by_name[name].role == "input" else comp.outputs).get(name)
            if have is None or have.shape != view.shape:
                raise self.failure(
                    RuntimeError(f"variable {name} changed shape to {None if have is None else have.shape}"),
                    "initialization",
                    self.t0,
                )
        # the component keeps its own port arrays (its kernel data holds them): values are copied between
        # them and the FMU's buffers, one copy per run of ports that lie next to each other in both
        self._in_copies = copy_plan(comp.inputs, self._inputs, to_component=True)
        self._out_copies = copy_plan(comp.outputs, self._outputs, to_component=False)
        try:
            comp.enter_initialization_mode(self.t0)
        except Exception as exc:  # noqa: BLE001
            raise self.failure(exc, "initialization", self.t0) from None
        self.component = comp
        self._dirty = False

    def setup_experiment(self, start_time: float) -> None:
        self.t0 = float(start_time)
        self.time = self.t0

    def enter_initialization_mode(self) -> None:
        self._build()
        self.phase = "initialization"

    def exit_initialization_mode(self) -> None:
        if self._dirty or self.component is None:
            self._build()
        comp = self.component
        try:
            self._copy_inputs()
            comp.exit_initialization_mode()
        except Exception as exc:  # noqa: BLE001
            raise self.failure(exc, "initialization", self.t0) from None
        self._copy_outputs()
        self.phase = "stepping"

    def do_step(self, t: float, h: float) -> None:
        """Advance the component from t to t + h; raise :class:`ComponentFailure` if it fails."""
        comp = self.component
        try:
            self._copy_inputs()
            comp.do_step(t, h)
        except Exception as exc:  # noqa: BLE001
            raise self.failure(exc, "step", t) from None
        self._copy_outputs()
        self.time = t + h

    def _copy_inputs(self) -> None:
        for dst, src in self._in_copies:
            dst[...] = src

    def _copy_outputs(self) -> None:
        for dst, src in self._out_copies:
            dst[...] = src

    def terminate(self) -> None:
        if self.component is not None:
            self.component.terminate()
        self.phase = "terminated"

    def reset(self) -> None:
        """Back to the state after instantiation: start values in every buffer, no component."""
        for t in FMI_TYPES:
            if t == "String":
                self.buffers[t][:] = list(self._start[t])
            else:
                self.buffers[t][...] = self._start[t]
        self.component = None
        self._in_copies, self._out_copies = [], []
        self.phase = "instantiated"
        self.t0 = self.time = 0.0
        self._dirty = True

    # --- FMU state ------------------------------------------------------------------------------------
    def get_state(self) -> dict:
        """A deep snapshot: the component's own snapshot plus every buffer and the lifecycle phase."""
        return {
            "component": None if self.component is None else self.component.get_state(),
            "buffers": copy.deepcopy(self.buffers),
            "phase": self.phase,
            "time": self.time,
            "dirty": self._dirty,
        }

    def set_state(self, state: dict) -> None:
        """Restore a snapshot of :meth:`get_state` (the buffers in place: views stay valid)."""
        for t in FMI_TYPES:
            if t == "String":
                self.buffers[t][:] = list(state["buffers"][t])
            else:
                self.buffers[t][...] = state["buffers"][t]
        if state["component"] is not None:
            if self.component is None:
                self._build()
            self.component.set_state(state["component"])
        self.phase = state["phase"]
        self.time = state["time"]
        self._dirty = state["dirty"]


# --- the slave: what the FMU library calls -------------------------------------------------------------
class Slave:
    """One FMU instance as the library sees it (``fmus/native/qf_core.c``).

    Every method the library calls returns an FMI status, ``| HAS_MESSAGES`` when log messages are
    queued; exceptions never escape (a failure is logged, as a readable line and a report line, and
    returned as ``ERROR``). ``FATAL`` is never returned: a failed call leaves the instance usable (it can
    be reset, freed, or have a saved state restored).
    """

    def __init__(self, resources: str, name: str, fmi_version: int, config: dict, messages=()):
        self.name = name
        self.fmi_version = int(fmi_version)
        self.messages: list[tuple[int, str, str]] = list(messages)
        self.host = ComponentHost(resources, name, config)
        layout = self.host.layout
        self._roles = {}
        for t in FMI_TYPES:
            roles = np.zeros(layout.sizes[t], dtype=np.uint8)
            for s in layout.slots:
                if s.fmi_type == t:
                    roles[s.offset : s.offset + s.size] = C_ROLES[s.role]
            self._roles[t] = roles.tobytes()
        rows = [(C_TYPES["Real"], 0, 1, C_ROLES["independent"])]  # value reference 0: time (FMI 3.0)
        rows += [(C_TYPES[s.fmi_type], s.offset, s.size, C_ROLES[s.role]) for s in layout.fmi3_slots()]
        self._vars = np.array(rows, dtype=np.int64).tobytes()
        self._inputs = layout.block("input", "Real")

    def c_tables(self) -> tuple:
        """(address, size, roles) of each type's buffer, the Real input block, the FMI 3.0 variables."""
        out: list[Any] = []
        for t in FMI_TYPES:
            buf = self.host.buffers[t]
            address = buf.ctypes.data if t != "String" and len(buf) else 0
            out += [address, len(buf), self._roles[t]]
        return (*out, self._inputs[0], self._inputs[1], self._vars)

    # --- messages -----------------------------------------------------------------------------------
    def take_messages(self) -> list[tuple[int, str, str]]:
        out, self.messages = self.messages, []
        return out

    def _status(self, status: int) -> int:
        return status | HAS_MESSAGES if self.messages else status

    def _failed(self, exc: BaseException, phase: str, t: float) -> int:
        failure = self.host.failure(exc, phase, t)
        self.messages.append((ERROR, "logStatusError", f"{self.name}: {failure}"))
        self.messages.append((ERROR, "quadfleet", failure.report_line))
        return ERROR | HAS_MESSAGES

    # --- lifecycle ------------------------------------------------------------------------------------
    def enter_initialization_mode(self, t0: float, dirty: int) -> int:
        try:
            if dirty:
                self.host.mark_dirty()
            self.host.setup_experiment(t0)
            self.host.enter_initialization_mode()
        except Exception as exc:  # noqa: BLE001 - reported, never raised into C
            return self._failed(exc, "initialization", t0)
        return self._status(OK)

    def exit_initialization_mode(self, dirty: int) -> int:
        try:
            if dirty:
                self.host.mark_dirty()
            self.host.exit_initialization_mode()
        except Exception as exc:  # noqa: BLE001
            return self._failed(exc, "initialization", self.host.t0)
        return self._status(OK)

    def do_step(self, t: float, h: float) -> int:
        """One step (the library calls :meth:`step_function`'s result instead, and :meth:`step_failed`)."""
        try:
            self.host.do_step(t, h)
        except Exception as exc:  # noqa: BLE001
            return self._failed(exc, "step", t)
        return HAS_MESSAGES if self.messages else OK

    def step_function(self) -> Any:
        """What the library calls for one step ``(t, h)``; it raises when the step fails (then the library
        calls :meth:`step_failed`). The component's own ``do_step`` when it works on the buffers (nothing to
        copy), so that a step costs one Python call; else :meth:`ComponentHost.do_step`."""
        host = self.host
        if host.component is not None and not host._in_copies and not host._out_copies:
            return host.component.do_step
        return host.do_step

    def step_failed(self, exc: BaseException, t: float) -> int:
        """Log the exception a step raised (a readable line and a report line); the status is Error."""
        return self._failed(exc, "step", t)

    def reject_non_finite_inputs(self, t: float) -> int:
        """The library found a NaN or infinite Real input: name them (the step is not taken)."""
        layout, real = self.host.layout, self.host.buffers["Real"]
        a, b = self._inputs
        bad = [int(i) for i in np.flatnonzero(~np.isfinite(real[a:b])) + a]
        names = []
        for i in bad:
            slot = self.host.slot_at("Real", i)
            names.append(f"{layout.element_name(slot, i - slot.offset)} = {float(real[i])!r}")
        shown = ", ".join(names[:4]) + (f" and {len(names) - 4} more" if len(names) > 4 else "")
        message = f"non-finite input {shown} at t = {t!r} s: the step was not taken"
        report = {
            "error": "NonFiniteInput",
            "message": message,
            "reason": message,
            "component": self.name,
            "phase": "step",
            "time": float(t),
            "inputs": names,
        }
        self.messages.append((ERROR, "logStatusError", f"{self.name}: {message}"))
        self.messages.append((ERROR, "quadfleet", f"{REPORT_PREFIX}{json.dumps(report)}"))
        return ERROR | HAS_MESSAGES

    def terminate(self) -> int:
        try:
            self.host.terminate()
        except Exception as exc:  # noqa: BLE001
            return self._failed(exc, "terminate", self.host.time)
        return self._status(OK)

    def reset(self) -> int:
        try:
            self.host.reset()
        except Exception as exc:  # noqa: BLE001
            return self._failed(exc, "reset", self.host.time)
        return self._status(OK)

    # --- strings (the numbers go through the buffers) -----------------------------------------------
    def get_string(self, index: int) -> str:
        return str(self.host.buffers["String"][index])

    def set_string(self, index: int, value: str) -> int:
        self.host.buffers["String"][index] = value
        return self._status(OK)

    # --- FMU states -----------------------------------------------------------------------------------
    def get_state(self) -> dict:
        return self.host.get_state()

    def set_state(self, state: dict) -> int:
        try:
            self.host.set_state(state)
        except Exception as exc:  # noqa: BLE001
            return self._failed(exc, "setFMUState", self.host.time)
        return self._status(OK)
