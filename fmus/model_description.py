"""``modelDescription.xml`` of a quadfleet FMU (FMI 2.0 and 3.0), written from the component's :class:`Layout`.

One writer for both versions, so the two descriptions say the same things where the standards allow:

* capability flags: co-simulation only, variable communication step sizes (the components take any
  ``h``), FMU state get/set (no serialisation), no directional derivatives, no interpolation of inputs,
  any number of instances per process, no event mode (FMI 3.0); ``needsExecutionTool`` is true because
  the FMU runs its model in a Python interpreter (its runtime is declared, below);
* ``UnitDefinitions``: every unit once, with its SI ``BaseUnit`` where the unit has integer SI exponents
  (``adapter.base_unit``: ``1/(m s)``, ``s/m2``, ``s/rad2`` have one; ``m^0.5/s`` cannot);
* variables: FMI 2.0 scalars named in the Modelica convention (``position[2,3]``), value references
  by type in layout order; FMI 3.0 arrays with ``<Dimension start=...>``, value reference 0 the
  independent variable ``time``. Start values are the shortest decimals that round-trip exactly.
  Structural parameters (``n_agents``, ``actuation``) are constants fixed at export: the variable table
  of a component comes from validated parameter values (``Component.variables``), so another fleet size
  is another export (``export-fmus --agents N``), not an FMI 3.0 structural parameter;
* ``ModelStructure``: plant and leader outputs depend on no input (``dependencies=""``; their outputs
  after initialisation are the start values, ``initial="exact"``); controller outputs depend on the
  inputs (``initial="calculated"``, listed as initial unknowns);
* the declared runtime (``adapter`` / ``boot``): ``VendorAnnotations`` (FMI 2.0) or ``Annotations``
  (FMI 3.0) with one ``Runtime`` element, the same content as ``resources/quadfleet_runtime.json`` and
  ``documentation/index.html``.
"""

from __future__ import annotations

import datetime
from typing import Any
from xml.etree.ElementTree import Element, ElementTree, SubElement, indent, tostring

from quadfleet.fmus.adapter import Layout, base_unit_attributes, format_values, scalar_names

RUNTIME_ANNOTATION = "org.quadfleet.runtime"
LOG_CATEGORIES = {
    "logStatusWarning": "Warnings (an optional runtime package older than declared)",
    "logStatusError": "Errors: a rejected parameter, a failed step, a non-finite input, a missing runtime",
    "logAll": "Every message, with debug logging on",
    "quadfleet": "Machine-readable reports of failures (one JSON line: quadfleet-report: {...})",
}
_CAUSALITY = {"input": "input", "output": "output", "parameter": "parameter", "constant": "local"}
_FMI3_TYPES = {"Real": "Float64", "Integer": "Int64", "Boolean": "Boolean", "String": "String"}


def _bool(flag: bool) -> str:
    return "true" if flag else "false"


def _co_simulation(version: int, config: dict) -> dict[str, str]:
    common = {
        "modelIdentifier": config["model_identifier"],
        "needsExecutionTool": "true",
        "canHandleVariableCommunicationStepSize": "true",
        "canBeInstantiatedOnlyOncePerProcess": "false",
        "maxOutputDerivativeOrder": "0",
    }
    if version == 2:
        return {
            **common,
            "canInterpolateInputs": "false",
            "canRunAsynchronuously": "false",
            "canNotUseMemoryManagementFunctions": "true",
            "canGetAndSetFMUstate": "true",
            "canSerializeFMUstate": "false",
            "providesDirectionalDerivative": "false",
        }
    return {
        **common,
        "canGetAndSetFMUState": "true",
        "canSerializeFMUState": "false",
        "providesDirectionalDerivatives": "false",
        "providesAdjointDerivatives": "false",
        "providesPerElementDependencies": "false",
        "providesIntermediateUpdate": "false",
        "mightReturnEarlyFromDoStep": "false",
        "canReturnEarlyAfterIntermediateUpdate": "false",
        "hasEventMode": "false",
        "providesEvaluateDiscreteStates": "false",
    }


def unit_definitions(units: list[str]) -> Element:
    """``<UnitDefinitions>`` (the same in FMI 2.0 and 3.0): each unit once, with its SI base units if any."""
    root = Element("UnitDefinitions")
    for name in dict.fromkeys(units):
        unit = SubElement(root, "Unit", {"name": name})
        attrs = base_unit_attributes(name)
        if attrs is not None:
            SubElement(unit, "BaseUnit", attrs)
    return root


def runtime_element(runtime: dict) -> Element:
    """The declared runtime as one ``<Runtime>`` element (annotation content)."""
    python = runtime["python"]
    root = Element(
        "Runtime",
        {"configuration": "resources/quadfleet_runtime.json", "documentation": "documentation/index.html"},
    )
    SubElement(
        root,
        "Python",
        {
            "implementation": python["implementation"],
            "requires": python["requires"],
            "builtWith": python["built_with"],
            "library": python.get("library", ""),
            "executable": python.get("executable", ""),
        },
    )
    for p in runtime["packages"]:
        attrs = {
            "name": p["name"],
            "requires": p["requires"],
            "optional": _bool(p.get("optional", False)),
            "builtWith": p.get("built_with") or "",
            "purpose": p.get("purpose", ""),
        }
        SubElement(root, "Package", attrs)
    return root


def _header(version: int, config: dict, guid: str) -> Element:
    now = datetime.datetime.now(datetime.timezone.utc).replace(microsecond=0).isoformat().replace("+00:00", "Z")
    attrs = {
        "fmiVersion": f"{version}.0",
        "modelName": config["model_identifier"],
        ("guid" if version == 2 else "instantiationToken"): guid,
        "description": config["description"],
        "author": "quadfleet",
        "version": config["quadfleet_version"],
        "generationTool": f"quadfleet {config['quadfleet_version']}",
        "generationDateAndTime": now,
        "variableNamingConvention": "structured",
    }
    if version == 2:
        attrs["numberOfEventIndicators"] = "0"
    root = Element("fmiModelDescription", attrs)
    SubElement(root, "CoSimulation", _co_simulation(version, config))
    return root


def _common(root: Element, version: int, config: dict, layout: Layout, runtime: dict) -> None:
    units = (["s"] if version == 3 else []) + layout.units()  # (FMI 3.0: time is in s)
    if units:
        root.append(unit_definitions(units))
    cats = SubElement(root, "LogCategories")
    for name, text in LOG_CATEGORIES.items():
        SubElement(cats, "Category", {"name": name, "description": text})
    SubElement(root, "DefaultExperiment", {"startTime": "0.0", "stepSize": repr(float(config["step_size"]))})
    if version == 2:  # (FMI 3.0: the Annotations element comes last, after ModelStructure)
        tool = SubElement(SubElement(root, "VendorAnnotations"), "Tool", {"name": RUNTIME_ANNOTATION})
        tool.append(runtime_element(runtime))


def _fmi3_annotations(root: Element, runtime: dict) -> None:
    note = SubElement(SubElement(root, "Annotations"), "Annotation", {"type": RUNTIME_ANNOTATION})
    note.append(runtime_element(runtime))


def _attributes(slot: Any, feedthrough: bool) -> dict[str, str]:
    attrs = {"causality": _CAUSALITY[slot.role], "variability": slot.variability}
    if slot.role == "output":
        attrs["initial"] = "calculated" if feedthrough else "exact"
    elif slot.role in ("parameter", "constant"):
        attrs["initial"] = "exact"
    return attrs


def _has_start(slot: Any, feedthrough: bool) -> bool:
    return not (slot.role == "output" and feedthrough)


def fmi2_description(config: dict, layout: Layout, runtime: dict, guid: str) -> ElementTree:
    """The FMI 2.0 model description: one ScalarVariable per array element."""
    feedthrough = bool(config["feedthrough"])
    root = _header(2, config, guid)
    _common(root, 2, config, layout, runtime)
    variables = SubElement(root, "ModelVariables")
    base, vr = {}, 0
    for t in ("Real", "Integer", "Boolean", "String"):
        base[t] = vr
        vr += layout.sizes[t]
    outputs: list[int] = []
    index = 0
    for s in layout.slots:
        starts = [s.start] if s.fmi_type == "String" else list(format_values(s.fmi_type, s.start).split())
        for k, name in enumerate(scalar_names(s.name, s.shape)):
            index += 1
            attrs = {"name": name, "valueReference": str(base[s.fmi_type] + s.offset + k)}
            if s.description:
                attrs["description"] = s.description
            attrs.update(_attributes(s, feedthrough))
            sv = SubElement(variables, "ScalarVariable", attrs)
            typed = {}
            if _has_start(s, feedthrough):
                typed["start"] = starts[k]
            if s.fmi_type == "Real" and s.unit:
                typed["unit"] = s.unit
            SubElement(sv, s.fmi_type, typed)
            if s.role == "output":
                outputs.append(index)
    structure = SubElement(root, "ModelStructure")
    if outputs:
        out_el = SubElement(structure, "Outputs")
        for i in outputs:
            SubElement(out_el, "Unknown", {"index": str(i)} if feedthrough else {"index": str(i), "dependencies": ""})
        if feedthrough:
            initial = SubElement(structure, "InitialUnknowns")
            for i in outputs:
                SubElement(initial, "Unknown", {"index": str(i)})
    return ElementTree(root)


def fmi3_description(config: dict, layout: Layout, runtime: dict, guid: str) -> ElementTree:
    """The FMI 3.0 model description: one array variable per slot, value reference 0 = time."""
    feedthrough = bool(config["feedthrough"])
    root = _header(3, config, guid)
    _common(root, 3, config, layout, runtime)
    variables = SubElement(root, "ModelVariables")
    SubElement(
        variables,
        "Float64",
        {
            "name": "time",
            "valueReference": "0",
            "description": "simulation time",
            "causality": "independent",
            "variability": "continuous",
            "unit": "s",
        },
    )
    outputs: list[int] = []
    for vr, s in enumerate(layout.fmi3_slots(), start=1):
        attrs = {"name": s.name, "valueReference": str(vr)}
        if s.description:
            attrs["description"] = s.description
        attrs.update(_attributes(s, feedthrough))
        if _has_start(s, feedthrough) and s.fmi_type != "String":
            attrs["start"] = format_values(s.fmi_type, s.start)
        if s.fmi_type == "Real" and s.unit:
            attrs["unit"] = s.unit
        el = SubElement(variables, _FMI3_TYPES[s.fmi_type], attrs)
        if s.fmi_type == "String" and _has_start(s, feedthrough):
            SubElement(el, "Start", {"value": str(s.start)})
        for n in s.shape:
            SubElement(el, "Dimension", {"start": str(n)})
        if s.role == "output":
            outputs.append(vr)
    structure = SubElement(root, "ModelStructure")
    for vr in outputs:
        SubElement(
            structure,
            "Output",
            {"valueReference": str(vr)} if feedthrough else {"valueReference": str(vr), "dependencies": ""},
        )
    if feedthrough:
        for vr in outputs:
            SubElement(structure, "InitialUnknown", {"valueReference": str(vr)})
    _fmi3_annotations(root, runtime)
    return ElementTree(root)


def to_bytes(tree: ElementTree) -> bytes:
    indent(tree, space="  ")
    return b'<?xml version="1.0" encoding="UTF-8"?>\n' + tostring(tree.getroot(), encoding="utf-8") + b"\n"
