"""The FMI-version-independent half of the FMU slave adapters: one wrapped :class:`Component`, its values.

An exported FMU carries, in its ``resources/`` folder, a copy of this file (``quadfleet_adapter.py``), a
JSON configuration (``quadfleet_fmu.json``: which component class, the structural parameters fixed at
export, the start values of the other parameters) and a copy of the package source (``core/*.py`` as
``quadfleet/``, ``components/*.py`` as ``quadfleet/components/``). The FMI 2.0 slave (``slave2.py``,
pythonfmu) and the FMI 3.0 slave (``slave3.py``, pythonfmu3) load this file by path and delegate to
:class:`ComponentHost`, which

* imports the bundled package in isolation (:func:`load_component_class`): the host's own ``quadfleet``
  modules, if any, are set aside while the bundled copy is imported and put back afterwards, so the FMU
  always runs the code it was built with and never replaces the host's package;
* derives the FMU variable table from the component (:class:`Layout`): one :class:`Slot` per input,
  output and parameter, each with an FMI base type, a shape and a place in one flat buffer per type;
* instantiates the component from the parameter values at initialisation, copies the input buffers
  into the component before ``do_step`` and its outputs back afterwards (the math lives once, in
  ``components/``);
* turns every failure into :class:`ComponentFailure`, whose text ends with one machine-readable line
  (``quadfleet-report: {json}``) that the importing side (``quadfleet.cosim.fmu_component``) parses to
  re-raise the same error type (ScenarioError naming the parameter, DivergenceError with its reason).

This module must not import ``quadfleet``: inside an FMU it is loaded before (and in order to) import the
bundled package.
"""

from __future__ import annotations

import copy
import hashlib
import importlib
import importlib.util
import json
import math
import os
import sys
from dataclasses import dataclass
from typing import Any

import numpy as np

CONFIG_FILE = "quadfleet_fmu.json"
ADAPTER_FILE = "quadfleet_adapter.py"
REPORT_PREFIX = "quadfleet-report: "
CONFIG_FORMAT = 1
#: a file of this name in an extraction folder's root marks quadfleet's persistent extraction cache
#: (``cosim/fmu_component.py``): only there does the bundled package run its compiled kernels
PERSISTENT_MARK = ".quadfleet-persistent"

#: FMI base types in value-reference order, and the numpy dtype of each type's value buffer.
FMI_TYPES = ("Real", "Integer", "Boolean", "String")
BUFFER_DTYPES = {"Real": np.float64, "Integer": np.int64, "Boolean": np.bool_, "String": object}
#: Slot roles in value-reference order within one type.
ROLES = ("input", "output", "parameter", "constant")

#: SI base-unit exponents (FMI ``<BaseUnit>``) of the unit strings the components use; others get none.
BASE_UNITS: dict[str, dict[str, float]] = {
    "1": {},
    "m": {"m": 1},
    "m/s": {"m": 1, "s": -1},
    "m/s2": {"m": 1, "s": -2},
    "m/s²": {"m": 1, "s": -2},
    "kg": {"kg": 1},
    "kg.m2": {"kg": 1, "m": 2},
    "kg m2": {"kg": 1, "m": 2},
    "N": {"kg": 1, "m": 1, "s": -2},
    "N.m": {"kg": 1, "m": 2, "s": -2},
    "N m": {"kg": 1, "m": 2, "s": -2},
    "s": {"s": 1},
    "1/s": {"s": -1},
    "1/s2": {"s": -2},
    "1/m": {"m": -1},
    "rad": {"rad": 1},
    "rad/s": {"rad": 1, "s": -1},
    "rad/s2": {"rad": 1, "s": -2},
    "deg": {"rad": 1, "factor": math.pi / 180.0},
}


# --- configuration and isolated import of the bundled package ---------------------------------------
def read_config(resources: str) -> dict:
    """The JSON configuration written by ``quadfleet.fmus.build`` into the FMU resources."""
    with open(os.path.join(resources, CONFIG_FILE), encoding="utf-8") as fh:
        config = json.load(fh)
    if config.get("format") != CONFIG_FORMAT:
        raise RuntimeError(f"{CONFIG_FILE}: unsupported format {config.get('format')!r} (expected {CONFIG_FORMAT})")
    return config


def _ours(module_name: str) -> bool:
    return module_name == "quadfleet" or module_name.startswith("quadfleet.")


_LOADED: dict[tuple[str, str, bool], tuple[type, Any]] = {}


def bundle_digest(resources: str) -> str:
    """SHA-256 of the bundled package files: FMUs (and extractions) with the same code share one import."""
    h = hashlib.sha256()
    base = os.path.join(resources, "quadfleet")
    for folder, dirs, files in sorted(os.walk(base)):
        dirs[:] = sorted(d for d in dirs if d != "__pycache__")
        for name in sorted(f for f in files if f.endswith(".py")):
            path = os.path.join(folder, name)
            with open(path, "rb") as fh:
                h.update(os.path.relpath(path, base).encode() + b"\0" + fh.read() + b"\0")
    return h.hexdigest()


def load_component_class(resources: str, target: str) -> tuple[type, Any]:
    """(component class, bundled ``quadfleet.errors`` module) for ``target`` = ``"module:Class"``.

    The bundled package in ``resources`` is imported with the host's ``quadfleet*`` modules set aside and
    ``resources`` first on ``sys.path``; afterwards the bundled modules are removed from ``sys.modules``
    and the host's restored. The classes keep working (their functions hold their module globals), so
    two FMUs built from different sources, and the host's own package, coexist in one interpreter.
    Cached per (content of the bundled package, target), so re-extracting the same FMU (one extraction
    per instance) does not import it again.
    """
    root = os.path.realpath(resources)
    persistent = os.path.isfile(os.path.join(os.path.dirname(root), PERSISTENT_MARK))
    key = (bundle_digest(root), target, persistent)
    if key in _LOADED:
        return _LOADED[key]
    module_name, _, class_name = target.partition(":")
    saved = {name: sys.modules.pop(name) for name in list(sys.modules) if _ours(name)}
    sys.path.insert(0, root)
    try:
        importlib.invalidate_caches()
        package = importlib.import_module("quadfleet")
        origin = os.path.realpath(getattr(package, "__file__", "") or "")
        if not origin.startswith(root + os.sep):
            raise ImportError(f"the bundled quadfleet package was not found in {root} (got {origin or 'nothing'})")
        errors = importlib.import_module("quadfleet.errors")
        # quadfleet's persistent extraction keeps the compiled laws' cache from run to run; a fresh
        # extraction folder (another tool's) would compile them in every process: the numpy path there
        # (the bundled package reads QUADFLEET_NUMBA once, when its laws are imported)
        setting = os.environ.get("QUADFLEET_NUMBA")
        if not persistent:
            os.environ["QUADFLEET_NUMBA"] = "0"
        try:
            cls = getattr(importlib.import_module(module_name), class_name)
        finally:
            if setting is None:
                os.environ.pop("QUADFLEET_NUMBA", None)
            else:
                os.environ["QUADFLEET_NUMBA"] = setting
    finally:
        sys.path.remove(root)
        for name in [n for n in sys.modules if _ours(n)]:
            del sys.modules[name]
        sys.modules.update(saved)
    _LOADED[key] = (cls, errors)
    return cls, errors


def forget_resources_path(resources: str | None) -> None:
    """Drop ``resources`` from ``sys.path`` (the pythonfmu loaders insert it on every instantiation).

    Called once the slave runs (setup/initialisation), never at build time: pythonfmu's builder removes
    the entry itself and fails if it is already gone.
    """
    if not resources:
        return
    root = os.path.realpath(resources)
    sys.path[:] = [p for p in sys.path if not p or os.path.realpath(p) != root]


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


def unit_definitions(units: list[str]) -> Any:
    """The ``<UnitDefinitions>`` element (same schema in FMI 2.0 and 3.0) for the given unit names."""
    from xml.etree.ElementTree import Element, SubElement

    root = Element("UnitDefinitions")
    for name in units:
        unit = SubElement(root, "Unit", {"name": name})
        base = BASE_UNITS.get(name)
        if base is not None:
            attrs = {k: (repr(v) if k == "factor" else str(int(v))) for k, v in base.items()}
            SubElement(unit, "BaseUnit", attrs)
    return root


def format_values(fmi_type: str, values: Any) -> str:
    """A start attribute: shortest round-trip decimal for Reals (exact), true/false, integers; space-separated.

    Used instead of pythonfmu's ``%.16g`` (not always exact) and pythonfmu3's array start, which it
    truncates to one character beyond 1000 characters.
    """
    flat = np.ravel(np.asarray(values))
    if fmi_type == "Real":
        return " ".join(repr(float(v)) for v in flat)
    if fmi_type == "Boolean":
        return " ".join("true" if bool(v) else "false" for v in flat)
    return " ".join(str(int(v)) for v in flat)


def insert_after(root: Any, anchor_tags: tuple[str, ...], element: Any) -> None:
    """Insert ``element`` into ``root`` right after the last child whose tag is in ``anchor_tags``."""
    index = 0
    for i, child in enumerate(list(root)):
        if child.tag in anchor_tags:
            index = i + 1
    root.insert(index, element)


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
    """A failure of the wrapped component, with a readable first line and a JSON report line.

    ``repr`` is the same text: pythonfmu logs ``repr(exception)`` when a Python call raises.
    """

    def __init__(self, report: dict):
        self.report = report
        super().__init__(f"{report['error']}: {report['message']}\n{REPORT_PREFIX}{json.dumps(report)}")

    def __repr__(self) -> str:
        return str(self)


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


# --- the slave core -------------------------------------------------------------------------------------
class ComponentHost:
    """The wrapped component and the flat value buffers the FMI layer reads and writes.

    ``buffers[t]`` holds every value of FMI type ``t`` in layout order (inputs, outputs, parameters,
    constants). Parameters are read from the buffers when the component is (re)built: at
    ``enter_initialization_mode`` (so a bad value fails there, naming the parameter) and again at
    ``exit_initialization_mode`` if a parameter was set in between.
    """

    def __init__(self, resources: str, instance_name: str):
        self.resources = resources
        self.instance_name = instance_name
        self.config = read_config(resources)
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
        self._inputs = [(s.name, self.view(s)) for s in self.layout.of_role("input")]
        self._outputs = [(s.name, self.view(s)) for s in self.layout.of_role("output")]
        self.writable = {}
        for t in FMI_TYPES:
            mask = np.zeros(self.layout.sizes[t], dtype=bool)
            for s in self.layout.slots:
                if s.fmi_type == t and s.role in ("input", "parameter"):
                    mask[s.offset : s.offset + s.size] = True
            self.writable[t] = mask
        self.parameter_mask = {t: np.zeros(self.layout.sizes[t], dtype=bool) for t in FMI_TYPES}
        for s in self.layout.of_role("parameter"):
            self.parameter_mask[s.fmi_type][s.offset : s.offset + s.size] = True
        self.component: Any = None
        self._in_copies = list(self._inputs)  # (name, buffer view) still copied (not shared) per step
        self._out_copies = list(self._outputs)
        self.phase = "instantiated"
        self.t0 = 0.0
        self.time = 0.0
        self._dirty = True

    # --- buffers ------------------------------------------------------------------------------------
    def view(self, slot: Slot) -> np.ndarray:
        """The slot's values as an array view of its buffer (String slots: not supported)."""
        return self.buffers[slot.fmi_type][slot.offset : slot.offset + slot.size].reshape(slot.shape)

    def check_writable(self, fmi_type: str, index: np.ndarray) -> None:
        """Raise unless every index may be set now (inputs always, parameters until initialisation ends)."""
        mask = self.writable[fmi_type]
        if index.size and (index.min() < 0 or index.max() >= mask.size):
            raise IndexError(f"{fmi_type} value reference out of range")
        if not mask[index].all():
            bad = int(index[~mask[index]][0])
            raise ValueError(f"{self.slot_at(fmi_type, bad).name} cannot be set (not an input or parameter)")
        if self.parameter_mask[fmi_type][index].any():
            if self.phase == "stepping":
                bad = int(index[self.parameter_mask[fmi_type][index]][0])
                raise ValueError(f"parameter {self.slot_at(fmi_type, bad).name} is fixed after initialisation")
            self._dirty = True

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
        # the component reads its inputs straight from the FMU's input buffer (no copy per step); its
        # outputs are shared the same way once initialisation is over (:meth:`_share_outputs`)
        self._in_copies = self._share(comp.inputs, self._inputs, outputs=False)
        self._out_copies = list(self._outputs)
        comp.enter_initialization_mode(self.t0)
        self.component = comp
        self._dirty = False

    @staticmethod
    def _share(arrays: dict, slots: list, outputs: bool) -> list:
        """Make ``arrays[name]`` the buffer view of each slot where dtype and shape agree; return the rest.

        For outputs the component's current values go to the buffer first. Components write outputs in
        place and read inputs where they are (the interface's contract), so sharing changes no value;
        the slots returned (other dtypes) keep being copied.
        """
        rest = []
        for name, view in slots:
            have = arrays[name]
            if have.dtype == view.dtype and have.shape == view.shape and view.flags.c_contiguous:
                if outputs:
                    view[...] = have
                arrays[name] = view
            else:
                rest.append((name, view))
        return rest

    def _share_outputs(self) -> None:
        self._out_copies = self._share(self.component.outputs, self._outputs, outputs=True)

    def setup_experiment(self, start_time: float) -> None:
        forget_resources_path(self.resources)
        self.t0 = float(start_time)
        self.time = self.t0

    def enter_initialization_mode(self) -> None:
        forget_resources_path(self.resources)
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
        self._share_outputs()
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
        inputs = self.component.inputs
        for name, view in self._in_copies:
            inputs[name][...] = view

    def _copy_outputs(self) -> None:
        outputs = self.component.outputs
        for name, view in self._out_copies:
            view[...] = outputs[name]

    def terminate(self) -> None:
        if self.component is not None:
            self.component.terminate()
        self.phase = "terminated"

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
