"""A co-simulation FMU (FMI 2.0 or 3.0, loaded with fmpy) presented as a quadfleet :class:`Component`.

:class:`FmuComponent` reads the FMU's model description and rebuilds the variable table: FMI 2.0
scalars named in the Modelica convention (``position[2,3]``) are regrouped into arrays of their
shape, FMI 3.0 arrays are taken as they are. Inputs and outputs are numpy views into one contiguous
buffer per FMI type, so the master writes the inputs straight into the buffer that ``do_step`` passes
to ONE ``fmi2SetReal`` / ``fmi3SetFloat64`` call (precomputed value-reference array), and ONE
``fmi2GetReal`` / ``fmi3GetFloat64`` call writes every output into the arrays the master reads. The
per-step calls go through untyped ctypes function objects with prebuilt arguments (fmpy's typed ones
convert every argument on every call); for quadfleet FMUs they keep the GIL (their library takes it
anyway, ``fmus/native/qf_core.c``).

Parameters are given as a dict like the native component's. FMU parameters are set as given (an
array whose shape differs from the exported one is broadcast to it: the plant's "one row for every
vehicle" convention; a value that does not broadcast is a ScenarioError); the FMU's constants
(structural parameters fixed at export, e.g. ``n_agents``) must equal the given value or the error
says to rebuild the FMU. The FMU is instantiated and enters initialisation mode in the constructor,
so a value the wrapped component rejects fails there, as with the native class, before any log is
opened.

Extraction: every FMU is unpacked once into quadfleet's extraction cache (:func:`extract_once`, folder
``extracted/`` of the FMU build cache, one folder per FMU content hash), not into a fresh temporary
folder per instance: instances of the same FMU share it. (A quadfleet FMU's bundled package keeps its
own persistent copy for its caches, ``fmus/adapter.py``; its components choose their step path as the
native ones do, so they compute exactly what the native components compute.)

The scheduling attributes ``FEEDTHROUGH`` / ``OUTPUTS_AT`` / ``KIND`` come from the FMU's
``resources/quadfleet_fmu.json`` (FMUs from elsewhere: feedthrough from the model structure).

Failures: a status worse than warning becomes :class:`~quadfleet.errors.ComponentError` naming the
component and the time, with the FMU's log. quadfleet FMUs log a JSON report line with their errors
(``quadfleet.fmus.adapter``), which is re-raised as the original error type: ScenarioError (naming the
parameter), DivergenceError (the plant's reason, so the run stops as "diverged"; also a non-finite input
the FMU refused, which only a diverging run produces), ComponentError.
"""

from __future__ import annotations

import ctypes
import functools
import hashlib
import json
import os
import re
import shutil
import tempfile
import weakref
from collections import deque
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from quadfleet.components.interface import Component, Variable
from quadfleet.errors import ComponentError, DivergenceError, ScenarioError
from quadfleet.fmus.adapter import CONFIG_FILE, parse_reports, plain_value

#: a file of this name in an extraction folder's root lists its files (quadfleet's extraction cache)
PERSISTENT_MARK = ".quadfleet-persistent"

_STATUS = ("ok", "warning", "discard", "error", "fatal", "pending")
_ELEMENT = re.compile(r"^(?P<base>[A-Za-z_]\w*)\[(?P<index>\d+(?:,\d+)*)\]$")

#: FMI type name (fmpy's ``ModelVariable.type``) -> (value class, dtype the component side uses)
_TYPES = {
    "Real": ("Real", "float64"),
    "Float64": ("Real", "float64"),
    "Float32": ("Real", "float64"),
    "Integer": ("Integer", "int64"),
    "Int64": ("Integer", "int64"),
    "Int32": ("Integer", "int64"),
    "Enumeration": ("Integer", "int64"),
    "Boolean": ("Boolean", "bool"),
    "String": ("String", "str"),
}


#: fmpy's get/set method suffix per FMI version and value class
_FMPY_NAMES = {
    2: {"Real": "Real", "Integer": "Integer", "Boolean": "Boolean"},
    3: {"Real": "Float64", "Integer": "Int64", "Boolean": "Boolean"},
}


@dataclass
class FmuVariable:
    """One array (or scalar) of the FMU: the value references of its elements in C order."""

    name: str
    causality: str
    variability: str
    kind: str  # Real, Integer, Boolean, String
    dtype: str
    shape: tuple[int, ...]
    vrs: np.ndarray  # FMI 2: one per element; FMI 3: one (the array variable)
    unit: str
    description: str
    start: Any


def _parse_start(text: Any, kind: str, count: int) -> Any:
    """An element list from a start attribute (FMI 3 arrays: space-separated), or None."""
    if text is None:
        return None
    if kind == "String":
        return str(text)
    parts = str(text).split() if count != 1 or " " in str(text).strip() else [str(text)]
    if kind == "Boolean":
        return [p.lower() in ("true", "1") for p in parts]
    if kind == "Integer":
        return [int(p) for p in parts]
    return [float(p) for p in parts]


def variable_table(md: Any) -> list[FmuVariable]:
    """The FMU's variables as arrays: FMI 2 scalars regrouped by the ``name[i,j]`` convention."""
    fmi3 = md.fmiVersion.startswith("3")
    groups: dict[str, list] = {}
    order: list[str] = []
    for v in md.modelVariables:
        if v.causality == "independent":
            continue
        base, index = v.name, ()
        m = _ELEMENT.match(v.name) if not fmi3 else None
        if m:
            base, index = m.group("base"), tuple(int(i) - 1 for i in m.group("index").split(","))
        if base not in groups:
            groups[base] = []
            order.append(base)
        groups[base].append((index, v))
    out = []
    for base in order:
        items = groups[base]
        first = items[0][1]
        kind, dtype = _TYPES[first.type]
        if fmi3:
            shape = tuple(int(s) for s in (first.shape or ()))
            vrs = np.array([first.valueReference], dtype=np.uint32)
            count = int(np.prod(shape)) if shape else 1
            start = _parse_start(first.start, kind, count)
        else:
            rank = {len(i) for i, _ in items}
            if len(rank) != 1:
                raise ValueError(f"FMU variable {base}: elements of different rank")
            if rank == {0}:
                shape = ()
            else:
                shape = tuple(max(i[d] for i, _ in items) + 1 for d in range(rank.pop()))
            count = int(np.prod(shape)) if shape else 1
            if len(items) != count or len({i for i, _ in items}) != count:
                raise ValueError(f"FMU variable {base}: elements do not fill the shape {shape}")
            items.sort(key=lambda p: np.ravel_multi_index(p[0], shape) if shape else 0)
            vrs = np.array([v.valueReference for _, v in items], dtype=np.uint32)
            starts = [_parse_start(v.start, kind, 1) for _, v in items]
            start = None if any(s is None for s in starts) else [s[0] if isinstance(s, list) else s for s in starts]
            if kind == "String" and start is not None:
                start = start[0]
        if start is not None and kind != "String":
            start = np.array(start, dtype=dtype).reshape(shape)
        out.append(
            FmuVariable(
                base,
                first.causality,
                first.variability,
                kind,
                dtype,
                shape,
                vrs,
                getattr(first, "unit", None)
                or (first.declaredType.unit if first.declaredType is not None else "")
                or "",
                first.description or "",
                start,
            )
        )
    return out


def _read_config(unzip_dir: Path) -> dict:
    path = unzip_dir / "resources" / CONFIG_FILE
    if path.is_file():
        return json.loads(path.read_text(encoding="utf-8"))
    return {}


def _feedthrough_from_structure(md: Any) -> bool:
    """True unless every output declares an empty dependency list (FMUs without a quadfleet config)."""
    outputs = getattr(md, "outputs", None) or []
    if not outputs:
        return True
    return not all(u.dependencies is not None and len(u.dependencies) == 0 for u in outputs)


class _Buffer:
    """The values of one FMI type and direction: a contiguous array plus the value references."""

    def __init__(self, variables: list[FmuVariable], c_dtype: Any):
        self.variables = variables
        self.vrs = np.concatenate([v.vrs for v in variables]) if variables else np.zeros(0, dtype=np.uint32)
        sizes = [int(np.prod(v.shape)) if v.shape else 1 for v in variables]
        self.n_values = int(sum(sizes))
        self.raw = np.zeros(self.n_values, dtype=c_dtype)
        self.offsets = np.cumsum([0, *sizes]).tolist()
        self.n_vrs = len(self.vrs)


class FmuComponent(Component):
    """A co-simulation FMU as a Component (see the module docstring).

    ``FmuComponent(name, fmu_path, parameters)``: ``name`` is the component (and FMU instance) name,
    ``parameters`` a dict like the native component's.
    """

    #: an FMU runs its own code: no kernel data for the compiled step loop (the master steps it from Python)
    kernel_data = None
    _kernel_fns = None
    _entry = None

    def __init__(self, name: str, fmu_path: str | Path, parameters: dict[str, Any] | None = None):
        import fmpy

        self.name = name
        self.fmu_path = Path(fmu_path)
        if not self.fmu_path.is_file():
            raise ScenarioError(f"{name}.fmu", str(fmu_path), "no such FMU file")
        self.model_description = md = fmpy.read_model_description(str(self.fmu_path))
        self.fmi_version = 3 if md.fmiVersion.startswith("3") else 2
        if md.coSimulation is None:
            raise ScenarioError(f"{name}.fmu", str(fmu_path), "not a co-simulation FMU")
        self._unzip = extract_once(self.fmu_path)
        self.config = _read_config(self._unzip)
        self.FEEDTHROUGH = bool(self.config.get("feedthrough", _feedthrough_from_structure(md)))
        self.OUTPUTS_AT = self.config.get("outputs_at", "start" if self.FEEDTHROUGH else "end")
        self.KIND = self.config.get("kind", "fmu")
        self._empty = dict(self.config.get("empty_parameters", {}))
        self._log: deque = deque(maxlen=200)
        self._fmu: Any = None
        self._broken = False
        self._fatal = [False]  # shared with the finalizer
        self._closed = False
        self._phase = "instantiated"
        self.time = 0.0
        try:
            table = variable_table(md)
            self._instantiate()
        except BaseException:
            _release(self._fmu, self._unzip, self._fatal)
            raise
        self._finalizer = weakref.finalize(self, _release, self._fmu, self._unzip, self._fatal)
        try:
            self._build_buffers(table)
            self._fmu_parameters = {v.name: v for v in table if v.causality == "parameter"}
            self._constants = {v.name: v for v in table if v.variability == "constant" and v.causality != "output"}
            self.params = self._resolve_parameters(dict(parameters or {}))
            self._t0 = 0.0
            self._enter(0.0)
        except BaseException:
            self._closed = True
            self._finalizer()
            raise

    # --- construction ---------------------------------------------------------------------------------
    def _instantiate(self) -> None:
        import fmpy.fmi2 as f2
        import fmpy.fmi3 as f3

        md = self.model_description
        log = self._log
        ident = md.coSimulation.modelIdentifier
        if self.fmi_version == 2:
            fmu = f2.FMU2Slave(
                guid=md.guid, unzipDirectory=str(self._unzip), modelIdentifier=ident, instanceName=self.name
            )

            def on_log(env, instance, status, category, message):  # noqa: ARG001 - ctypes callback
                log.append((int(status), (category or b"").decode(), (message or b"").decode("utf-8", "replace")))

            callbacks = f2.fmi2CallbackFunctions()
            callbacks.logger = f2.fmi2CallbackLoggerTYPE(on_log)
            callbacks.allocateMemory = f2.fmi2CallbackAllocateMemoryTYPE(f2.calloc)
            callbacks.freeMemory = f2.fmi2CallbackFreeMemoryTYPE(f2.free)
            try:
                from fmpy.logging import addLoggerProxy

                addLoggerProxy(ctypes.byref(callbacks))
            except Exception:  # noqa: BLE001 - without the proxy, messages arrive unformatted
                pass
            self._callbacks = callbacks
            self._fmu = fmu
            self._guard("fmi2Instantiate", 0.0, lambda: fmu.instantiate(callbacks=callbacks, loggingOn=False))
        else:
            fmu = f3.FMU3Slave(
                guid=md.guid, unzipDirectory=str(self._unzip), modelIdentifier=ident, instanceName=self.name
            )

            def on_log3(env, status, category, message):  # noqa: ARG001 - ctypes callback
                log.append((int(status), (category or b"").decode(), (message or b"").decode("utf-8", "replace")))

            self._fmu = fmu
            self._guard("fmi3InstantiateCoSimulation", 0.0, lambda: fmu.instantiate(logMessage=on_log3))
        self._fmu = fmu
        self._c = fmu.component
        # the per-step calls go through fresh, untyped function objects of the same library (``dll[name]``)
        # with prebuilt ctypes arguments: fmpy's argtypes convert every argument on every call, which costs
        # more than the FMU's own work for a small step
        dll = fmu.dll
        if self.config:  # a quadfleet FMU: its library takes the GIL itself, so the calls keep it (PyDLL)
            dll = ctypes.PyDLL(dll._name, handle=dll._handle)
        if self.fmi_version == 2:
            names = {
                "set": ("fmi2SetReal", "fmi2SetInteger", "fmi2SetBoolean"),
                "get": ("fmi2GetReal", "fmi2GetInteger", "fmi2GetBoolean"),
                "step": "fmi2DoStep",
            }
        else:
            names = {
                "set": ("fmi3SetFloat64", "fmi3SetInt64", "fmi3SetBoolean"),
                "get": ("fmi3GetFloat64", "fmi3GetInt64", "fmi3GetBoolean"),
                "step": "fmi3DoStep",
            }
        self._c_set = dict(zip(("Real", "Integer", "Boolean"), (dll[n] for n in names["set"])))
        self._c_get = dict(zip(("Real", "Integer", "Boolean"), (dll[n] for n in names["get"])))
        instance = ctypes.c_void_p(fmu.component)
        self._t_arg, self._h_arg = ctypes.c_double(), ctypes.c_double()
        step = dll[names["step"]]
        if self.fmi_version == 2:
            self._step_call = functools.partial(step, instance, self._t_arg, self._h_arg, ctypes.c_int(0))
        else:
            self._step_flags = (ctypes.c_bool(), ctypes.c_bool(), ctypes.c_bool(), ctypes.c_double())
            refs = tuple(ctypes.byref(x) for x in self._step_flags)
            self._step_call = functools.partial(step, instance, self._t_arg, self._h_arg, ctypes.c_bool(False), *refs)
        self._instance_arg = instance

    def _c_types(self, kind: str) -> Any:
        if kind == "Real":
            return np.float64
        if self.fmi_version == 2:
            return np.int32  # fmi2Integer and fmi2Boolean are C ints
        return np.int64 if kind == "Integer" else np.bool_

    def _build_buffers(self, table: list[FmuVariable]) -> None:
        """Variable table, input/output arrays (views of the C buffers where the dtypes agree)."""
        variables = []
        self.inputs, self.outputs = {}, {}
        self._in, self._out = {}, {}
        self._in_copies, self._out_copies = [], []
        for kind in ("Real", "Integer", "Boolean"):
            for direction, store, buffers, copies in (
                ("input", self.inputs, self._in, self._in_copies),
                ("output", self.outputs, self._out, self._out_copies),
            ):
                vs = [v for v in table if v.causality == direction and v.kind == kind]
                if not vs:
                    continue
                buf = _Buffer(vs, self._c_types(kind))
                buffers[kind] = buf
                for i, v in enumerate(vs):
                    raw = buf.raw[buf.offsets[i] : buf.offsets[i + 1]].reshape(v.shape)
                    if raw.dtype == np.dtype(v.dtype):
                        arr = raw
                    else:
                        arr = np.zeros(v.shape, dtype=v.dtype)
                        copies.append((raw, arr))
                    if v.start is not None:
                        arr[...] = v.start
                        raw[...] = v.start
                    store[v.name] = arr
        optional = set(self.config.get("optional_inputs", ()))
        for v in table:
            if v.causality not in ("input", "output"):
                continue
            variables.append(
                Variable(
                    v.name,
                    v.causality,
                    v.variability,
                    v.shape,
                    v.unit,
                    v.start,
                    v.description,
                    v.dtype,
                    required=v.name not in optional,
                )
            )
        self.variables = tuple(variables)
        self._by_name = {v.name: v for v in self.variables}
        # (the call with its arguments bound, type) per FMI type: one set of every input, one get of every output
        self._in_calls = [(self._bound(self._c_set[k], b), k) for k, b in self._in.items()]
        self._out_calls = [(self._bound(self._c_get[k], b), k) for k, b in self._out.items()]
        # a communication step: the sets, the doStep, the gets (what each is, for an error message)
        self._step_calls = [c for c, _ in self._in_calls] + [self._step_call] + [c for c, _ in self._out_calls]
        self._call_names = {id(c): f"set {k} inputs" for c, k in self._in_calls}
        self._call_names.update({id(c): f"get {k} outputs" for c, k in self._out_calls})
        self._call_names[id(self._step_call)] = "doStep"

    def _bound(self, function: Any, buf: _Buffer) -> Any:
        """``function(instance, vrs, nvr, values[, nValues])`` with every argument prebuilt."""
        args = [self._instance_arg, buf.vrs.ctypes.data_as(ctypes.c_void_p), ctypes.c_size_t(buf.n_vrs)]
        args.append(buf.raw.ctypes.data_as(ctypes.c_void_p))
        if self.fmi_version == 3:
            args.append(ctypes.c_size_t(buf.n_values))
        return functools.partial(function, *args)

    def _read_value(self, v: FmuVariable) -> Any:
        """The current value of an FMU variable, read through the FMI get functions (exact doubles)."""
        fmu = self._fmu
        vrs = v.vrs.tolist()
        count = int(np.prod(v.shape)) if v.shape else 1
        if v.kind == "String":
            raw = fmu.getString(vrs)[0]
            return raw.decode("utf-8") if isinstance(raw, bytes) else raw
        name = _FMPY_NAMES[self.fmi_version][v.kind]
        getter = getattr(fmu, f"get{name}")
        values = self._guard(f"get{name}", 0.0, lambda: getter(vrs) if self.fmi_version == 2 else getter(vrs, count))
        return _value_of(np.array(values, dtype=v.dtype).reshape(v.shape), v)

    def _resolve_parameters(self, given: dict[str, Any]) -> dict[str, Any]:
        """Check the given parameters against the FMU's table, set them; return the full parameter dict."""
        resolved: dict[str, Any] = {k: np.zeros(shape) for k, shape in self._empty.items()}
        for name, v in {**self._constants, **self._fmu_parameters}.items():
            resolved[name] = self._read_value(v)
        for key, value in given.items():
            if key in self._constants:
                if not _same(value, resolved[key]):
                    raise ScenarioError(
                        f"{self.name}.{key}",
                        plain_value(value),
                        f"fixed at {plain_value(resolved[key])!r} when the FMU {self.fmu_path.name} was exported; "
                        f"rebuild it (quadfleet.fmus.build.build_fmu(..., {key}={plain_value(value)!r}))",
                    )
            elif key in self._empty:
                if np.size(value) != 0:
                    raise ScenarioError(
                        f"{self.name}.{key}",
                        plain_value(value),
                        f"exported with no entries (shape {tuple(self._empty[key])}) in {self.fmu_path.name}; "
                        "rebuild the FMU with export parameters of the wanted length",
                    )
            elif key not in self._fmu_parameters:
                raise ScenarioError(f"{self.name}.{key}", plain_value(value), "unknown parameter")
        for key, value in given.items():
            if key in self._fmu_parameters:
                resolved[key] = self._set_parameter(self._fmu_parameters[key], value)
        return resolved

    def _set_parameter(self, v: FmuVariable, value: Any) -> Any:
        field = f"{self.name}.{v.name}"
        if v.kind == "String":
            if not isinstance(value, str):
                raise ScenarioError(field, value, "expected a string")
            self._guard("setString", 0.0, lambda: self._fmu.setString(v.vrs.tolist(), [value]))
            return value
        if v.kind == "Boolean":
            if not isinstance(value, (bool, np.bool_)):
                raise ScenarioError(field, value, "expected true or false")
        elif isinstance(value, (bool, np.bool_)) or isinstance(value, str):
            raise ScenarioError(field, value, "expected a number" if not v.shape else "expected an array of numbers")
        try:
            arr = np.asarray(value, dtype=v.dtype)
        except (TypeError, ValueError):
            raise ScenarioError(field, plain_value(value), "expected a number or an array of numbers") from None
        if v.kind == "Integer" and not np.all(np.asarray(value) == arr):
            raise ScenarioError(field, plain_value(value), "expected an integer")
        try:
            arr = np.broadcast_to(arr, v.shape)
        except ValueError:
            raise ScenarioError(
                field,
                plain_value(value),
                f"expected shape {v.shape} (as exported in {self.fmu_path.name}), got {arr.shape}",
            ) from None
        values = arr.ravel().tolist()
        setter = f"set{_FMPY_NAMES[self.fmi_version][v.kind]}"
        fn = getattr(self._fmu, setter)
        self._guard(setter, 0.0, lambda: fn(v.vrs.tolist(), values))
        return _value_of(np.array(arr), v)

    def _enter(self, t0: float) -> None:
        """setupExperiment(t0) + enterInitializationMode: the wrapped component validates here."""
        fmu = self._fmu
        if self.fmi_version == 2:
            self._guard("fmi2SetupExperiment", t0, lambda: fmu.setupExperiment(startTime=t0))
            self._guard("fmi2EnterInitializationMode", t0, fmu.enterInitializationMode)
        else:
            self._guard("fmi3EnterInitializationMode", t0, lambda: fmu.enterInitializationMode(startTime=t0))
        self._t0 = float(t0)
        self.time = float(t0)
        self._phase = "initialization"

    # --- errors ---------------------------------------------------------------------------------------
    def _guard(self, function: str, t: float, call) -> Any:
        """Run an fmpy call; turn its FMICallException (status > warning) into our error types."""
        from fmpy.fmi1 import FMICallException

        try:
            return call()
        except FMICallException as exc:
            self._raise(function, exc.status, t)
        except Exception as exc:
            if "Failed to instantiate" in str(exc):
                self._raise(function, 3, t)
            raise

    def _raise(self, function: str, status: int, t: float) -> None:
        """Raise the error the FMU reported (its JSON report if any) for a failed call."""
        if status >= 3:
            self._broken = True
        if status >= 4:
            # fmi2Fatal / fmi3Fatal: no FMI function may be called any more, not even freeInstance
            self._fatal[0] = True
        label = _STATUS[status] if 0 <= status < len(_STATUS) else str(status)
        messages = [m for _, _, m in self._log]
        self._log.clear()  # consumed: a later failure is explained by later messages only
        reports = [r for m in messages for r in parse_reports(m)]
        if reports:
            r = reports[-1]
            if r.get("error") == "ScenarioError" and "field" in r:
                raise ScenarioError(r["field"], r.get("value"), r.get("reason", r.get("message", "")))
            if r.get("error") == "DivergenceError":
                raise DivergenceError(float(r.get("time", t)), r.get("reason", r.get("message", "")))
            if r.get("error") == "NonFiniteInput":  # NaN/inf reached the component: the run has diverged
                reason = f"{r.get('reason', r.get('message', ''))} (component {self.name})"
                raise DivergenceError(float(r.get("time", t)), reason)
            reason = r.get("reason") or f"{r.get('error')}: {r.get('message')}"
            raise ComponentError(self.name, float(r.get("time", t)), f"{reason} (FMU {function} -> {label})")
        tail = " | ".join(m.strip().replace("\n", " ") for m in messages[-3:]) or "no log messages"
        raise ComponentError(self.name, t, f"FMU {self.fmu_path.name}: {function} returned {label}; log: {tail}")

    def _check(self, function: str, status: int, t: float) -> None:
        if status > 1:
            self._raise(function, status, t)

    # --- FMI-style lifecycle --------------------------------------------------------------------------
    def enter_initialization_mode(self, t0: float = 0.0) -> None:
        """Already in initialisation mode at the constructor's t0 = 0; another t0 resets the FMU."""
        if self._phase == "initialization" and float(t0) == self._t0:
            return
        fmu = self._fmu
        self._guard("reset", self.time, fmu.reset)
        for key, value in self.params.items():
            if key in self._fmu_parameters:
                self._set_parameter(self._fmu_parameters[key], value)
        self._enter(t0)

    def _push_inputs(self, t: float) -> None:
        for raw, arr in self._in_copies:
            raw[...] = arr
        for call, kind in self._in_calls:
            st = call()
            if st > 1:
                self._raise(f"set {kind} inputs", st, t)

    def _pull_outputs(self, t: float) -> None:
        for call, kind in self._out_calls:
            st = call()
            if st > 1:
                self._raise(f"get {kind} outputs", st, t)
        for raw, arr in self._out_copies:
            arr[...] = raw

    def exit_initialization_mode(self) -> None:
        t = self._t0
        self._push_inputs(t)
        fmu = self._fmu
        name = "fmi2ExitInitializationMode" if self.fmi_version == 2 else "fmi3ExitInitializationMode"
        self._guard(name, t, fmu.exitInitializationMode)  # (FMI 3.0 without event mode: now in Step Mode)
        self._pull_outputs(t)
        self._phase = "stepping"

    def do_step(self, t: float, h: float) -> None:
        """One setReal (all inputs), one doStep, one getReal (all outputs); errors name component and t."""
        for raw, arr in self._in_copies:
            raw[...] = arr
        self._t_arg.value = t
        self._h_arg.value = h
        for call in self._step_calls:
            st = call()
            if st > 1:
                self._raise(self._call_names[id(call)], st, t)
        for raw, arr in self._out_copies:
            arr[...] = raw
        self.time = t + h

    def _step(self, t: float, h: float) -> None:  # pragma: no cover - do_step is overridden
        raise NotImplementedError

    def terminate(self) -> None:
        """fmiTerminate (unless the FMU failed), free the instance and the library, remove the files."""
        if self._closed:
            return
        self._closed = True
        fmu = self._fmu
        if fmu is not None and not self._broken and self._phase in ("initialization", "stepping"):
            try:
                fmu.terminate()
            except Exception:  # noqa: BLE001 - terminate is best effort
                pass
        self._finalizer()
        self._phase = "terminated"

    # --- FMU state ------------------------------------------------------------------------------------
    def _can_get_state(self) -> bool:
        cs = self.model_description.coSimulation
        return bool(getattr(cs, "canGetAndSetFMUstate", False) or getattr(cs, "canGetAndSetFMUState", False))

    def get_state(self) -> dict[str, Any]:
        """A snapshot through fmiGetFMUstate, plus copies of the host-side inputs and outputs."""
        if not self._can_get_state():
            raise NotImplementedError(f"FMU {self.fmu_path.name} cannot get and set its state (canGetAndSetFMUstate)")
        if self._closed:
            raise ComponentError(self.name, self.time, "get_state after terminate")
        getter = self._fmu.getFMUstate if self.fmi_version == 2 else self._fmu.getFMUState
        state = self._guard("getFMUstate", self.time, getter)
        return {
            "time": self.time,
            "fmu_state": _FmuState(self, state),
            "inputs": {k: v.copy() for k, v in self.inputs.items()},
            "outputs": {k: v.copy() for k, v in self.outputs.items()},
        }

    def set_state(self, snapshot: dict[str, Any]) -> None:
        """Restore a snapshot of :meth:`get_state` (fmiSetFMUstate) and the host-side arrays."""
        if not self._can_get_state():
            raise NotImplementedError(f"FMU {self.fmu_path.name} cannot get and set its state (canGetAndSetFMUstate)")
        handle = snapshot["fmu_state"]
        if handle.owner() is not self:
            raise ValueError("the snapshot belongs to another FmuComponent")
        setter = self._fmu.setFMUstate if self.fmi_version == 2 else self._fmu.setFMUState
        self._guard("setFMUstate", self.time, lambda: setter(handle.state))
        self.time = snapshot["time"]
        for k, v in snapshot["inputs"].items():
            self.inputs[k][...] = v
        for k, v in snapshot["outputs"].items():
            self.outputs[k][...] = v
        for raw, arr in self._out_copies:
            raw[...] = arr.astype(raw.dtype)


class _FmuState:
    """An FMU state pointer, freed (fmiFreeFMUstate) when the snapshot is dropped; copying shares it."""

    def __init__(self, owner: FmuComponent, state: Any):
        self.owner = weakref.ref(owner)
        self.state = state

    def __deepcopy__(self, memo: dict) -> _FmuState:
        return self

    def __del__(self) -> None:
        owner = self.owner()
        if owner is None or owner._closed:
            return
        try:
            (owner._fmu.freeFMUstate if owner.fmi_version == 2 else owner._fmu.freeFMUState)(self.state)
        except Exception:  # noqa: BLE001 - freeing during interpreter shutdown is best effort
            pass


def _release(fmu: Any, unzip: Path, fatal: list[bool]) -> None:
    """Free the FMU instance and library (also run by the GC); the extraction stays in the cache.

    After a fatal status the instance is left alone (FMI: no further calls), and so is the library.
    """
    if fmu is not None and getattr(fmu, "component", None) and not fatal[0]:
        try:
            fmu.freeInstance()
        except Exception:  # noqa: BLE001
            pass


#: extractions kept per FMU name (without its trailing build hash); older ones are of older builds
KEEP_EXTRACTIONS = 4
_BUILD_HASH = re.compile(r"_[0-9a-f]{12}$")


def extraction_cache() -> Path:
    """Where FMUs are unpacked: ``extracted/`` in the FMU build cache (``fmus.build.default_build_dir``)."""
    from quadfleet.fmus.build import default_build_dir

    return default_build_dir() / "extracted"


def extract_once(fmu_path: Path, cache: Path | None = None) -> Path:
    """The folder holding the unpacked ``fmu_path``: ``<cache>/<stem>-<sha256 of the file>``, made if absent.

    Made atomically (unpacked into a private temporary folder, its file list and sizes written into
    :data:`PERSISTENT_MARK`, renamed into place), so concurrent processes never see a half-extracted
    folder; a folder whose files no longer match its list (damaged, partly deleted) is unpacked anew.
    Every use touches the folder; beyond :data:`KEEP_EXTRACTIONS` per FMU name the least recently used
    ones are deleted. A filled cache may be read-only (touching and pruning are then skipped); an empty
    one that cannot be written is a ScenarioError naming ``QUADFLEET_FMU_DIR``.
    """
    import fmpy

    cache = Path(cache) if cache is not None else extraction_cache()
    digest = hashlib.sha256(Path(fmu_path).read_bytes()).hexdigest()[:16]
    target = cache / f"{Path(fmu_path).stem}-{digest}"
    if not _extraction_intact(target):
        try:
            cache.mkdir(parents=True, exist_ok=True)
            tmp = Path(tempfile.mkdtemp(prefix=".extract-", dir=cache))
        except OSError as exc:
            raise ScenarioError(
                "QUADFLEET_FMU_DIR", str(cache), f"cannot unpack the FMU there ({exc.strerror})"
            ) from None
        try:
            fmpy.extract(str(fmu_path), unzipdir=str(tmp))
            files = {str(f.relative_to(tmp)): f.stat().st_size for f in sorted(tmp.rglob("*")) if f.is_file()}
            (tmp / PERSISTENT_MARK).write_text(json.dumps({"fmu": Path(fmu_path).name, "files": files}, indent=0))
            os.chmod(tmp, 0o755)  # mkdtemp makes it private; a shared cache is read by other users
            if not _extraction_intact(target):  # (another process may have unpacked it meanwhile)
                if target.exists():  # damaged: replaced
                    shutil.rmtree(target, ignore_errors=True)
                os.rename(tmp, target)
        except OSError:
            if not _extraction_intact(target):  # not a concurrent extraction that won the rename
                raise
        finally:
            shutil.rmtree(tmp, ignore_errors=True)
    try:
        os.utime(target)
        _prune_extractions(cache, _BUILD_HASH.sub("", Path(fmu_path).stem))
    except OSError:  # a read-only cache: usable as it is
        pass
    return target


def _extraction_intact(folder: Path) -> bool:
    """Does ``folder`` hold every file its :data:`PERSISTENT_MARK` lists, with the listed sizes?"""
    try:
        listed = json.loads((folder / PERSISTENT_MARK).read_text())["files"]
        return all((folder / name).stat().st_size == size for name, size in listed.items())
    except (OSError, ValueError, KeyError, TypeError):
        return False


def _prune_extractions(cache: Path, name: str) -> None:
    from quadfleet.fmus.build import keep_newest

    same_fmu = (d for d in cache.glob(f"{name}*-{'?' * 16}") if _BUILD_HASH.sub("", d.name[:-17]) == name)
    keep_newest(same_fmu, KEEP_EXTRACTIONS)


def _value_of(start: Any, v: FmuVariable) -> Any:
    """A parameter value as the native component's dict holds it (arrays, floats, ints, bools, str)."""
    if v.kind == "String":
        return start
    if start is None:
        return None
    arr = np.array(start, dtype=v.dtype)
    if v.shape:
        return arr
    return arr.item()


def _same(value: Any, start: Any) -> bool:
    if isinstance(start, str) or isinstance(value, str):
        return value == start
    try:
        return bool(np.array_equal(np.asarray(value), np.asarray(start)))
    except (TypeError, ValueError):
        return False
