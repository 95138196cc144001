"""The generic FMI 2.0 co-simulation slave (pythonfmu) that wraps any quadfleet :class:`Component`.

Which component, and with which structural parameters, is read from the FMU's resources
(``quadfleet_fmu.json``); the version-independent work (isolated import of the bundled package, the
variable layout, building and stepping the component, error reports) is ``quadfleet_adapter.py``
(``fmus/adapter.py``), loaded by path so that FMUs built at different times never share it.

FMI 2.0 has no arrays: every element is a scalar variable named in the Modelica convention, 1-based
(``position[2,3]``, ``thrust[4]``); value references run over Real, Integer, Boolean, String in turn,
each type ordered inputs, outputs, parameters, constants (:class:`adapter.Layout`). ``get_real`` /
``set_real`` are vectorised over those flat buffers (the default pythonfmu dispatch calls one Python
getter per scalar, which costs ~1 µs each), with a fast path for the exact "all inputs" / "all outputs"
lists that ``quadfleet.cosim.fmu_component`` uses.

Errors: a Python exception in a pythonfmu callback becomes ``fmi2Fatal`` with ``repr(exception)`` logged;
the adapter's exceptions carry a readable line plus a JSON report line. A failed ``do_step`` (divergence)
logs the report with ``fmi2Error`` category and returns ``fmi2Discard`` instead, so the instance stays
usable (its state can still be read or restored).

The build copies this file into the FMU under a unique module name (one per build), because the
pythonfmu loader imports the slave module by name and the interpreter caches modules by name.
"""

from __future__ import annotations

import hashlib
import importlib.util
import os
import sys

import numpy as np
from pythonfmu import (
    Boolean,
    DefaultExperiment,
    Fmi2Causality,
    Fmi2Initial,
    Fmi2Slave,
    Fmi2Variability,
    Integer,
    Real,
    String,
)
from pythonfmu.enums import Fmi2Status

_ADAPTERS: dict[str, object] = {}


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


class _UnitReal(Real):
    """pythonfmu's Real with a ``unit`` attribute (pythonfmu 0.7 writes none)."""

    def __init__(self, name: str, unit: str = "", **kwargs):
        super().__init__(name, **kwargs)
        self._unit = unit

    def to_xml(self):
        node = super().to_xml()
        if self._unit:
            node.find("Real").set("unit", self._unit)
        return node


_CAUSALITY = {
    "input": Fmi2Causality.input,
    "output": Fmi2Causality.output,
    "parameter": Fmi2Causality.parameter,
    "constant": Fmi2Causality.local,
}
_VARIABILITY = {
    "continuous": Fmi2Variability.continuous,
    "discrete": Fmi2Variability.discrete,
    "fixed": Fmi2Variability.fixed,
    "tunable": Fmi2Variability.tunable,
    "constant": Fmi2Variability.constant,
}
_CLASSES = {"Real": _UnitReal, "Integer": Integer, "Boolean": Boolean, "String": String}


class QuadfleetSlave2(Fmi2Slave):
    """FMI 2.0 slave over :class:`adapter.ComponentHost` (see the module docstring)."""

    log_categories = {
        **Fmi2Slave.log_categories,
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
        layout = host.layout
        # value-reference base of each FMI type: Real, Integer, Boolean, String in turn
        self._base = {}
        vr = 0
        for t in adapter.FMI_TYPES:
            self._base[t] = vr
            vr += layout.sizes[t]
        self._scalars = {}  # scalar name -> (FMI type, index in the type's buffer)
        for s in layout.slots:
            for k, name in enumerate(adapter.scalar_names(s.name, s.shape)):
                self.register_variable(self._scalar(s, name), nested=False)
                self._scalars[name] = (s.fmi_type, s.offset + k)
        self._in_block = {t: layout.block("input", t) for t in adapter.FMI_TYPES}
        self._out_block = {t: layout.block("output", t) for t in adapter.FMI_TYPES}
        self._in_vrs = {t: list(range(self._base[t] + a, self._base[t] + b)) for t, (a, b) in self._in_block.items()}
        self._out_vrs = {t: list(range(self._base[t] + a, self._base[t] + b)) for t, (a, b) in self._out_block.items()}

    def _scalar(self, s, name: str):
        kwargs = dict(
            causality=_CAUSALITY[s.role],
            description=s.description,
            variability=_VARIABILITY[s.variability],
        )
        if s.role == "output":
            # plant/leader outputs are the start values after initialisation (exact); a controller's depend
            # on its inputs (calculated, listed in InitialUnknowns by to_xml)
            kwargs["initial"] = Fmi2Initial.calculated if self._feedthrough else Fmi2Initial.exact
        elif s.role in ("parameter", "constant"):
            kwargs["initial"] = Fmi2Initial.exact
        if s.fmi_type == "Real":
            kwargs["unit"] = s.unit
        return _CLASSES[s.fmi_type](name, **kwargs)

    # --- model description -------------------------------------------------------------------------
    def to_xml(self, model_options=None):
        """pythonfmu's description plus UnitDefinitions, output dependencies and InitialUnknowns."""
        from xml.etree.ElementTree import SubElement

        root = super().to_xml(model_options or {})
        adapter = self._adapter
        adapter.insert_after(root, ("CoSimulation",), adapter.unit_definitions(self.host.layout.units()))
        for sv in root.find("ModelVariables"):
            fmi_type, index = self._scalars[sv.get("name")]
            value = sv[0]
            if fmi_type != "String" and value.get("start") is not None:  # exact start values
                value.set("start", adapter.format_values(fmi_type, self.host.buffers[fmi_type][index]))
        structure = root.find("ModelStructure")
        outputs = structure.find("Outputs")
        if outputs is not None and not self._feedthrough:
            for unknown in outputs:
                unknown.set("dependencies", "")  # no direct feedthrough: outputs depend on no input
        if self._feedthrough and outputs is not None:
            initial = SubElement(structure, "InitialUnknowns")
            for unknown in outputs:
                SubElement(initial, "Unknown", {"index": unknown.get("index")})
        return root

    # --- lifecycle ----------------------------------------------------------------------------------
    def setup_experiment(self, start_time, stop_time=None, tolerance=None):
        self.host.setup_experiment(start_time)

    def enter_initialization_mode(self):
        self.host.enter_initialization_mode()

    def exit_initialization_mode(self):
        self.host.exit_initialization_mode()

    def do_step(self, current_time, step_size):
        try:
            self.host.do_step(current_time, step_size)
        except self._adapter.ComponentFailure as exc:
            self.log(str(exc), Fmi2Status.error, "quadfleet")
            return False  # fmi2Discard, with the report logged
        return True

    def terminate(self):
        self.host.terminate()

    # --- values -------------------------------------------------------------------------------------
    def _index(self, fmi_type: str, vrs) -> np.ndarray:
        index = np.asarray(vrs, dtype=np.int64) - self._base[fmi_type]
        size = self.host.layout.sizes[fmi_type]
        if index.size and (index.min() < 0 or index.max() >= size):
            raise TypeError(f"value reference not of type {fmi_type}")
        return index

    def _get(self, fmi_type: str, vrs) -> list:
        buf = self.host.buffers[fmi_type]
        if vrs == self._out_vrs[fmi_type]:
            a, b = self._out_block[fmi_type]
            return buf[a:b].tolist()
        index = self._index(fmi_type, vrs)
        if fmi_type == "String":
            return [buf[i] for i in index]
        return buf[index].tolist()

    def _set(self, fmi_type: str, vrs, values) -> None:
        buf = self.host.buffers[fmi_type]
        if vrs == self._in_vrs[fmi_type]:
            a, b = self._in_block[fmi_type]
            buf[a:b] = values
            return
        index = self._index(fmi_type, vrs)
        self.host.check_writable(fmi_type, index)
        if fmi_type == "String":
            for i, v in zip(index, values):
                buf[i] = str(v)
        else:
            buf[index] = values

    def get_real(self, vrs):
        return self._get("Real", vrs)

    def get_integer(self, vrs):
        return self._get("Integer", vrs)

    def get_boolean(self, vrs):
        return self._get("Boolean", vrs)

    def get_string(self, vrs):
        return self._get("String", vrs)

    def set_real(self, vrs, values):
        self._set("Real", vrs, values)

    def set_integer(self, vrs, values):
        self._set("Integer", vrs, values)

    def set_boolean(self, vrs, values):
        self._set("Boolean", vrs, values)

    def set_string(self, vrs, values):
        self._set("String", vrs, values)

    # --- FMU state (canGetAndSetFMUstate) -----------------------------------------------------------
    def _get_fmu_state(self):
        return self.host.get_state()

    def _set_fmu_state(self, state):
        self.host.set_state(state)
