"""The generic FMI 3.0 co-simulation slave (pythonfmu3) that wraps any quadfleet :class:`Component`.

Same design as ``slave2.py`` (the version-independent work is ``quadfleet_adapter.py`` =
``fmus/adapter.py``, loaded by path), with FMI 3.0 array variables: every component input, output and
array parameter is one ``Float64`` / ``Int64`` / ``Boolean`` variable with ``<Dimension start=...>``s of
its shape, value reference 1, 2, ... in layout order (0 is the independent variable ``time``).

``get_float64`` / ``set_float64`` etc. are overridden to copy whole slices of the adapter's flat
buffers: pythonfmu3's default array setter calls ``np.reshape(v, newshape=...)``, which numpy 2.4
rejects (toolchain.md), and its per-variable dispatch is slow. Every variable also gets an explicit
getter and setter onto those buffers, so pythonfmu3's own generic paths work too.

Errors: an exception in a callback becomes ``fmi3Fatal`` with ``repr(exception)`` logged (the adapter's
exceptions carry a JSON report line); a failed ``do_step`` (divergence) logs the report and returns
``fmi3Error``, after which the instance may still be reset or have a saved state restored (FMI 3.0).
"""

from __future__ import annotations

import hashlib
import importlib.util
import os
import sys

import numpy as np
from pythonfmu3 import (
    Boolean,
    DefaultExperiment,
    Dimension,
    Float64,
    Fmi3Causality,
    Fmi3Initial,
    Fmi3Slave,
    Fmi3Status,
    Fmi3StepResult,
    Fmi3Variability,
    Int64,
    String,
)

_ADAPTERS: dict[str, object] = {}
_STEP_OK = Fmi3StepResult()  # an immutable named tuple: one for every successful step


def _load_adapter(resources: str):
    """``quadfleet_adapter.py`` of this FMU, loaded by path under a private module name.

    Cached by content, so every extraction of an FMU (one per instance) shares one module.
    """
    path = os.path.join(resources, "quadfleet_adapter.py")
    with open(path, "rb") as fh:
        key = hashlib.sha256(fh.read()).hexdigest()[:16]
    if key not in _ADAPTERS:
        spec = importlib.util.spec_from_file_location(f"_quadfleet_adapter_{key}", path)
        module = importlib.util.module_from_spec(spec)
        sys.modules[spec.name] = module  # private, unique name (dataclasses look the module up)
        spec.loader.exec_module(module)
        _ADAPTERS[key] = module
    return _ADAPTERS[key]


_CAUSALITY = {
    "input": Fmi3Causality.input,
    "output": Fmi3Causality.output,
    "parameter": Fmi3Causality.parameter,
    "constant": Fmi3Causality.local,
}
_VARIABILITY = {
    "continuous": Fmi3Variability.continuous,
    "discrete": Fmi3Variability.discrete,
    "fixed": Fmi3Variability.fixed,
    "tunable": Fmi3Variability.tunable,
    "constant": Fmi3Variability.constant,
}
_CLASSES = {"Real": Float64, "Integer": Int64, "Boolean": Boolean, "String": String}


class QuadfleetSlave3(Fmi3Slave):
    """FMI 3.0 slave over :class:`adapter.ComponentHost` (see the module docstring)."""

    log_categories = {
        **Fmi3Slave.log_categories,
        "quadfleet": "Failures of the wrapped component, with a JSON report line (quadfleet-report: ...)",
    }

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        adapter = _load_adapter(self.resources)
        self._adapter = adapter
        self.host = host = adapter.ComponentHost(self.resources, self.instance_name)
        config = host.config
        self.modelName = config["model_identifier"]
        self.description = config["description"]
        self.author = "quadfleet"
        self.version = config["quadfleet_version"]
        self.default_experiment = DefaultExperiment(start_time=0.0, step_size=config.get("step_size", 0.001))
        self._feedthrough = bool(config["feedthrough"])
        self.time = 0.0
        self.register_variable(
            Float64(
                "time",
                causality=Fmi3Causality.independent,
                variability=Fmi3Variability.continuous,
                description="simulation time",
                unit="s",
                getter=lambda: host.time,
                setter=lambda v: None,
            )
        )
        self._slots = {}  # value reference -> slot
        for s in host.layout.slots:
            if s.size == 0:  # an empty array (e.g. no obstacles): no FMI variable, listed in the config
                continue
            var = self._variable(s)
            self.register_variable(var, nested=False)
            self._slots[var.value_reference] = s
        self._in_vrs, self._out_vrs, self._in_block, self._out_block = {}, {}, {}, {}
        for t in adapter.FMI_TYPES:
            self._in_vrs[t] = [vr for vr, s in self._slots.items() if s.role == "input" and s.fmi_type == t]
            self._out_vrs[t] = [vr for vr, s in self._slots.items() if s.role == "output" and s.fmi_type == t]
            self._in_block[t] = host.layout.block("input", t)
            self._out_block[t] = host.layout.block("output", t)

    def _variable(self, s):
        host = self.host
        kwargs = dict(
            causality=_CAUSALITY[s.role],
            description=s.description,
            variability=_VARIABILITY[s.variability],
        )
        if s.role == "output":
            kwargs["initial"] = Fmi3Initial.calculated if self._feedthrough else Fmi3Initial.exact
        elif s.role in ("parameter", "constant"):
            kwargs["initial"] = Fmi3Initial.exact
        if s.fmi_type == "String":
            return String(
                s.name,
                getter=lambda: host.buffers["String"][s.offset],
                setter=lambda v: self._set("String", [self._vr_of(s)], [v]),
                **kwargs,
            )
        if s.shape:
            kwargs["dimensions"] = [Dimension(start=str(n)) for n in s.shape]
            getter = lambda: host.view(s).ravel().tolist()  # noqa: E731
        else:
            getter = lambda: host.buffers[s.fmi_type][s.offset].item()  # noqa: E731
        setter = lambda v: self._set(s.fmi_type, [self._vr_of(s)], np.ravel(v).tolist())  # noqa: E731
        if s.fmi_type == "Real" and s.unit:
            kwargs["unit"] = s.unit
        return _CLASSES[s.fmi_type](s.name, getter=getter, setter=setter, **kwargs)

    def _vr_of(self, slot) -> int:
        for vr, s in self._slots.items():
            if s is slot:
                return vr
        raise KeyError(slot.name)

    # --- model description -------------------------------------------------------------------------
    def to_xml(self, model_options=None):
        """pythonfmu3's description plus UnitDefinitions (with base units) and output dependencies."""
        root = super().to_xml(model_options or {})
        adapter = self._adapter
        adapter.insert_after(
            root, ("ModelExchange", "CoSimulation"), adapter.unit_definitions(["s", *self.host.layout.units()])
        )
        slots = {s.name: s for s in self.host.layout.slots}
        for element in root.find("ModelVariables"):
            s = slots.get(element.get("name"))
            if s is not None and s.fmi_type != "String" and element.get("start") is not None:
                element.set("start", adapter.format_values(s.fmi_type, self.host.view(s)))  # exact, untruncated
        if not self._feedthrough:
            for output in root.find("ModelStructure").findall("Output"):
                output.set("dependencies", "")  # no direct feedthrough: outputs depend on no input
        return root

    # --- lifecycle ----------------------------------------------------------------------------------
    def setup_experiment(self, start_time):
        self.host.setup_experiment(start_time)

    def enter_initialization_mode(self):
        self.host.enter_initialization_mode()

    def exit_initialization_mode(self):
        self.host.exit_initialization_mode()

    def do_step(self, current_time, step_size):
        try:
            self.host.do_step(current_time, step_size)
        except self._adapter.ComponentFailure as exc:
            self.log(str(exc), Fmi3Status.error, "quadfleet")
            return Fmi3StepResult(status=Fmi3Status.error)
        return _STEP_OK

    def terminate(self):
        self.host.terminate()

    # --- values -------------------------------------------------------------------------------------
    def _spans(self, fmi_type: str, vrs) -> list[tuple[int, int]]:
        out = []
        for vr in vrs:
            s = self._slots.get(vr)
            if s is None or s.fmi_type != fmi_type:
                raise TypeError(f"variable with value reference {vr} is not of type {fmi_type}")
            out.append((s.offset, s.offset + s.size))
        return out

    def _get(self, fmi_type: str, vrs) -> list:
        buf = self.host.buffers[fmi_type]
        if vrs == self._out_vrs[fmi_type] and vrs:
            a, b = self._out_block[fmi_type]
            return buf[a:b].tolist()
        if fmi_type == "Real" and 0 in vrs:  # the independent variable
            out = []
            for vr in vrs:
                out.extend([self.host.time] if vr == 0 else self._get("Real", [vr]))
            return out
        out = []
        for a, b in self._spans(fmi_type, vrs):
            out.extend(buf[a:b] if fmi_type == "String" else buf[a:b].tolist())
        return out

    def _set(self, fmi_type: str, vrs, values) -> None:
        buf = self.host.buffers[fmi_type]
        if vrs == self._in_vrs[fmi_type] and vrs:
            a, b = self._in_block[fmi_type]
            buf[a:b] = values
            return
        spans = self._spans(fmi_type, vrs)
        if sum(b - a for a, b in spans) != len(values):
            raise ValueError(f"expected {sum(b - a for a, b in spans)} values, got {len(values)}")
        index = np.concatenate([np.arange(a, b) for a, b in spans]) if spans else np.zeros(0, dtype=np.int64)
        self.host.check_writable(fmi_type, index)
        if fmi_type == "String":
            for i, v in zip(index, values):
                buf[i] = str(v)
        else:
            buf[index] = values

    def get_float64(self, vrs):
        return self._get("Real", vrs)

    def get_int64(self, vrs):
        return self._get("Integer", vrs)

    def get_boolean(self, vrs):
        return self._get("Boolean", vrs)

    def get_string(self, vrs):
        return self._get("String", vrs)

    def set_float64(self, vrs, values):
        self._set("Real", vrs, values)

    def set_int64(self, vrs, values):
        self._set("Integer", vrs, values)

    def set_boolean(self, vrs, values):
        self._set("Boolean", vrs, values)

    def set_string(self, vrs, values):
        self._set("String", vrs, values)

    # --- FMU state (canGetAndSetFMUState) -----------------------------------------------------------
    def _get_fmu_state(self):
        return self.host.get_state()

    def _set_fmu_state(self, state):
        self.host.set_state(state)
