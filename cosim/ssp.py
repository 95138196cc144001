"""SSP 1.0 export of a quadfleet system: ``SystemStructure.ssd``, one SSV parameter set per component, the FMUs.

:func:`write_ssp` turns a :class:`~quadfleet.cosim.system.SystemDescription` whose components are FMI 2.0
FMUs (:class:`~quadfleet.cosim.fmu_component.FmuComponent`; a
:class:`~quadfleet.cosim.fleet_view.FleetView` is a logging view and is left out) into a System Structure
and Parameterization package (a zip, Modelica Association SSP 1.0):

- ``SystemStructure.ssd``: one ``ssd:Component`` per FMU (``source="resources/<fmu>"``) with a connector
  for every input, output and parameter scalar (FMI 2.0 names, ``position[2,3]``; kind, type, unit);
  one ``ssd:Connection`` per connected scalar (a quadfleet connection of an array, or of a slice such
  as ``plant_2.position[0] -> outer_1.neighbour_position[1]``, becomes one connection per element);
  ``ssd:Units`` for every unit with SI base-unit exponents (a unit without integer exponents, such as the
  gain unit ``m^0.5/s``, is left off its connectors); ``ssd:DefaultExperiment`` (start, stop) with the
  Open Simulation Platform's fixed-step annotation (``osp:FixedStepAlgorithm baseStepSize``, read by
  libcosim) and, per component, ``osp:StepSizeHint`` (its rate times the step);
- ``resources/<component>.ssv``: the component's parameter values (every FMU parameter, the scenario's
  values, shortest round-trip decimals), bound by ``ssd:ParameterBinding source=...``;
- ``resources/*.fmu``: the FMUs; ``resources/scenario.toml``: the resolved scenario, when given.

SSP 1.0 has no vocabulary for the master's schedule, so an ``ssc:Annotation`` of type
:data:`ANNOTATION_TYPE` records it (scheme, step, order, rates). A tool's own fixed-step master (e.g.
libcosim) steps every FMU from the outputs of the previous communication point: quadfleet's
``timing.scheme = "jacobi"``.

:func:`check_ssp` is the well-formedness check: the SSD and every SSV against the SSP 1.0 XML schemas
shipped with fmpy (offline), plus the cross-references a schema cannot express (sources, connector names,
kinds and types against each FMU's model description, connections, units, parameter names).
"""

from __future__ import annotations

import datetime
import io
import json
import re
import zipfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any
from xml.etree import ElementTree as ET

import numpy as np

import quadfleet
from quadfleet.cosim.system import SystemDescription, parse_endpoint
from quadfleet.errors import ScenarioError
from quadfleet.fmus.adapter import base_unit_attributes, scalar_names

SSD_NS = "http://ssp-standard.org/SSP1/SystemStructureDescription"
SSC_NS = "http://ssp-standard.org/SSP1/SystemStructureCommon"
SSV_NS = "http://ssp-standard.org/SSP1/SystemStructureParameterValues"
OSP_NS = "http://opensimulationplatform.com/SSP/OSPAnnotations"
QF_NS = "urn:quadfleet:ssp:1"
ANNOTATION_TYPE = "org.quadfleet.cosimulation"
OSP_ANNOTATION_TYPE = "com.opensimulationplatform"
SSD_NAME = "SystemStructure.ssd"
FMU_MIME = "application/x-fmu-sharedlibrary"

# libcosim reads the SSD with fixed prefixes (ssd:, ssc:, ssv:, osp:), so these are the prefixes written
for _prefix, _uri in (("ssd", SSD_NS), ("ssc", SSC_NS), ("ssv", SSV_NS), ("osp", OSP_NS), ("qf", QF_NS)):
    ET.register_namespace(_prefix, _uri)

_KINDS = {"input": "input", "output": "output", "parameter": "parameter"}
_SSC_TYPE = {"Real": "Real", "Integer": "Integer", "Boolean": "Boolean", "String": "String"}


def _q(ns: str, tag: str) -> str:
    return f"{{{ns}}}{tag}"


@dataclass
class Connector:
    """One scalar connector of an SSP component: FMI 2.0 variable name, kind, SSC type, unit."""

    name: str
    kind: str
    fmi_type: str
    unit: str


@dataclass
class SspComponent:
    """What the SSD says about one FMU: name, file, connectors, parameter values, step size hint."""

    name: str
    fmu: Path
    source: str  # path inside the SSP
    connectors: list[Connector] = field(default_factory=list)
    parameters: list[tuple[str, str, Any, str]] = field(default_factory=list)  # name, type, value, unit
    step_size: float = 0.0


def _exact(fmi_type: str, value: Any) -> str:
    """An attribute value: shortest round-trip decimal for Reals, xs:boolean, integers, strings as they are."""
    if fmi_type == "Real":
        return repr(float(value))
    if fmi_type == "Boolean":
        return "true" if bool(value) else "false"
    if fmi_type == "Integer":
        return str(int(value))
    return str(value)


def _unit(unit: str) -> str:
    """The unit if it has SI base-unit exponents (declared in ``ssd:Units``), else '' (left off)."""
    return unit if unit and base_unit_attributes(unit) is not None else ""


def describe_component(
    name: str,
    fmu: Path,
    params: dict[str, Any],
    source: str,
    step_size: float,
    connected: set[str] | None = None,
) -> SspComponent:
    """The SSP view of component ``name`` run as the FMI 2.0 FMU ``fmu`` with parameter values ``params``.

    Connectors: every input, output and parameter scalar of the FMU's model description (read with fmpy,
    the FMU is not instantiated), except the scalars of optional inputs (the FMU's config lists them,
    e.g. the outer loops' ``link_active``) that are not in ``connected`` (the component's connected
    input scalars; None: all): an unconnected optional input keeps the FMU's start value, which a
    connector would override (SSP tools start connectors at zero: every link would read as down).
    Parameter values: ``params[name]`` (the validated values of the native component, which the FMU
    takes as they are) for every FMU parameter.
    """
    import fmpy

    from quadfleet.cosim.fmu_component import variable_table

    md = fmpy.read_model_description(str(fmu))
    if not md.fmiVersion.startswith("2") or md.coSimulation is None:
        raise ScenarioError(f"{name}.fmu", str(fmu), "an SSP 1.0 package needs FMI 2.0 co-simulation FMUs")
    out = SspComponent(name, Path(fmu), source, step_size=step_size)
    optional = set(_optional_inputs(Path(fmu)))
    for v in variable_table(md):
        if v.causality not in _KINDS:
            continue
        names = scalar_names(v.name, v.shape)
        unit = _unit(v.unit) if v.kind == "Real" else ""
        if v.causality == "input" and v.name in optional and connected is not None:
            names_kept = [n for n in names if n in connected]
        else:
            names_kept = names
        out.connectors.extend(Connector(n, _KINDS[v.causality], v.kind, unit) for n in names_kept)
        if v.causality == "parameter":
            value = params[v.name]
            values = [value] if v.kind == "String" else np.asarray(value).reshape(v.shape).ravel().tolist()
            out.parameters.extend((n, v.kind, x, unit) for n, x in zip(names, values))
    return out


def scalar_connections(system: SystemDescription, names: set[str]) -> list[tuple[str, str, str, str]]:
    """(start element, start connector, end element, end connector) per connected scalar, in system order."""
    out = []
    for conn in system.connections:
        src, dst = parse_endpoint(conn.source), parse_endpoint(conn.target)
        if src.component not in names or dst.component not in names:
            continue
        sv = system.components[src.component].variable(src.variable)
        dv = system.components[dst.component].variable(dst.variable)
        s_idx = np.arange(sv.size).reshape(sv.shape)[src.index + (Ellipsis,)].ravel()
        d_idx = np.arange(dv.size).reshape(dv.shape)[dst.index + (Ellipsis,)].ravel()
        s_names, d_names = scalar_names(sv.name, sv.shape), scalar_names(dv.name, dv.shape)
        out.extend((src.component, s_names[a], dst.component, d_names[b]) for a, b in zip(s_idx, d_idx))
    return out


def _source_names(fmus: dict[str, Path]) -> dict[str, str]:
    """FMU path -> ``resources/<name>.fmu`` (the cache name without its hash; one file per distinct FMU)."""
    out: dict[str, str] = {}
    used: set[str] = set()
    for fmu in fmus.values():
        path = str(Path(fmu).resolve())
        if path in out:
            continue
        stem = re.sub(r"_[0-9a-f]{12}$", "", Path(path).stem)
        name, k = stem, 2
        while name in used:
            name, k = f"{stem}_{k}", k + 1
        used.add(name)
        out[path] = f"resources/{name}.fmu"
    return out


def ssv_document(name: str, parameters: list[tuple[str, str, Any, str]]) -> ET.ElementTree:
    """An SSV parameter set (``ssv:ParameterSet``) with one ``ssv:Parameter`` per scalar."""
    root = ET.Element(_q(SSV_NS, "ParameterSet"), {"version": "1.0", "name": name})
    params = ET.SubElement(root, _q(SSV_NS, "Parameters"))
    for pname, fmi_type, value, unit in parameters:
        p = ET.SubElement(params, _q(SSV_NS, "Parameter"), {"name": pname})
        attrs = {"value": _exact(fmi_type, value)}
        if fmi_type == "Real" and unit:
            attrs["unit"] = unit
        ET.SubElement(p, _q(SSV_NS, _SSC_TYPE[fmi_type]), attrs)
    return ET.ElementTree(root)


def _units_element(units: list[str]) -> ET.Element:
    root = ET.Element(_q(SSD_NS, "Units"))
    for name in units:
        unit = ET.SubElement(root, _q(SSC_NS, "Unit"), {"name": name})
        ET.SubElement(unit, _q(SSC_NS, "BaseUnit"), base_unit_attributes(name))
    return root


def ssd_document(
    system: SystemDescription,
    components: list[SspComponent],
    connections: list[tuple[str, str, str, str]],
    name: str,
    description: str = "",
    stop_time: float | None = None,
    parameter_sources: dict[str, str] | None = None,
) -> ET.ElementTree:
    """The ``ssd:SystemStructureDescription`` of the system (see the module docstring)."""
    now = datetime.datetime.now(datetime.timezone.utc).replace(microsecond=0).isoformat().replace("+00:00", "Z")
    root = ET.Element(
        _q(SSD_NS, "SystemStructureDescription"),
        {
            "version": "1.0",
            "name": name,
            "generationTool": f"quadfleet {quadfleet.__version__}",
            "generationDateAndTime": now,
        },
    )
    sys_attrs = {"name": name}
    if description:
        sys_attrs["description"] = description
    system_el = ET.SubElement(root, _q(SSD_NS, "System"), sys_attrs)
    elements = ET.SubElement(system_el, _q(SSD_NS, "Elements"))
    units: dict[str, None] = {}
    for c in components:
        el = ET.SubElement(
            elements,
            _q(SSD_NS, "Component"),
            {"name": c.name, "type": FMU_MIME, "source": c.source, "implementation": "CoSimulation"},
        )
        connectors = ET.SubElement(el, _q(SSD_NS, "Connectors"))
        for k in c.connectors:
            cel = ET.SubElement(connectors, _q(SSD_NS, "Connector"), {"name": k.name, "kind": k.kind})
            ET.SubElement(cel, _q(SSC_NS, _SSC_TYPE[k.fmi_type]), {"unit": k.unit} if k.unit else {})
            if k.unit:
                units.setdefault(k.unit, None)
        if parameter_sources and c.name in parameter_sources:
            bindings = ET.SubElement(el, _q(SSD_NS, "ParameterBindings"))
            ET.SubElement(bindings, _q(SSD_NS, "ParameterBinding"), {"source": parameter_sources[c.name]})
        if c.step_size > 0:
            ann = ET.SubElement(ET.SubElement(el, _q(SSD_NS, "Annotations")), _q(SSC_NS, "Annotation"))
            ann.set("type", OSP_ANNOTATION_TYPE)
            ET.SubElement(ann, _q(OSP_NS, "StepSizeHint"), {"value": repr(float(c.step_size))})
    if connections:
        conns = ET.SubElement(system_el, _q(SSD_NS, "Connections"))
        for a, ac, b, bc in connections:
            ET.SubElement(
                conns,
                _q(SSD_NS, "Connection"),
                {"startElement": a, "startConnector": ac, "endElement": b, "endConnector": bc},
            )
    if units:
        root.append(_units_element(list(units)))
    exp_attrs = {"startTime": "0.0"}
    if stop_time is not None:
        exp_attrs["stopTime"] = repr(float(stop_time))
    experiment = ET.SubElement(root, _q(SSD_NS, "DefaultExperiment"), exp_attrs)
    ann = ET.SubElement(ET.SubElement(experiment, _q(SSD_NS, "Annotations")), _q(SSC_NS, "Annotation"))
    ann.set("type", OSP_ANNOTATION_TYPE)
    algorithm = ET.SubElement(ann, _q(OSP_NS, "Algorithm"))
    ET.SubElement(algorithm, _q(OSP_NS, "FixedStepAlgorithm"), {"baseStepSize": repr(float(system.step))})
    top = ET.SubElement(ET.SubElement(root, _q(SSD_NS, "Annotations")), _q(SSC_NS, "Annotation"))
    top.set("type", ANNOTATION_TYPE)
    names = {c.name for c in components}
    order = [n for n in system.order if n in names]
    master = ET.SubElement(
        top,
        _q(QF_NS, "Master"),
        {"scheme": system.scheme, "step": repr(float(system.step)), "order": " ".join(order)},
    )
    for n in order:
        ET.SubElement(master, _q(QF_NS, "Rate"), {"component": n, "rate": str(int(system.rates.get(n, 1)))})
    return ET.ElementTree(root)


def _xml_bytes(tree: ET.ElementTree) -> bytes:
    ET.indent(tree, space="  ")
    buf = io.BytesIO()
    tree.write(buf, encoding="UTF-8", xml_declaration=True)
    return buf.getvalue()


def write_ssp(
    system: SystemDescription,
    fmus: dict[str, Path],
    path: str | Path,
    name: str,
    description: str = "",
    stop_time: float | None = None,
    scenario_toml: str | None = None,
) -> Path:
    """Write ``system`` as an SSP package at ``path``; ``fmus[component]`` is each component's FMI 2.0 FMU.

    The components' parameter values (``comp.params``) go into the SSV parameter sets; their variable
    tables and the FMUs' must agree (as for a native component and its export). Components without an
    FMU must be :class:`~quadfleet.cosim.fleet_view.FleetView` logging views (left out).
    """
    from quadfleet.components.fleet_view import FleetView

    names = []
    for cname in system.order:
        if cname in fmus:
            names.append(cname)
        elif not isinstance(system.components[cname], FleetView):
            raise ScenarioError(f"{cname}.backend", "native", "has no FMI 2.0 FMU to put into the SSP package")
    sources = _source_names({n: fmus[n] for n in names})
    connections = scalar_connections(system, set(names))
    described = [
        describe_component(
            n,
            Path(fmus[n]),
            system.components[n].params,
            sources[str(Path(fmus[n]).resolve())],
            system.rates.get(n, 1) * system.step,
            connected={end for _, _, element, end in connections if element == n},
        )
        for n in names
    ]
    parameter_sources = {c.name: f"resources/{c.name}.ssv" for c in described if c.parameters}
    ssd = ssd_document(system, described, connections, name, description, stop_time, parameter_sources)
    out = Path(path)
    tmp = out.with_name(f".{out.name}.tmp")
    with zipfile.ZipFile(tmp, "w", compression=zipfile.ZIP_DEFLATED) as zf:
        zf.writestr(SSD_NAME, _xml_bytes(ssd))
        for c in described:
            if c.name in parameter_sources:
                zf.writestr(parameter_sources[c.name], _xml_bytes(ssv_document(c.name, c.parameters)))
        for fmu, arcname in sources.items():
            zf.write(fmu, arcname, compress_type=zipfile.ZIP_STORED)  # FMUs are zips already
        if scenario_toml is not None:
            zf.writestr("resources/scenario.toml", scenario_toml)
    tmp.replace(out)
    return out


def scenario_fmus(sc: dict) -> tuple[SystemDescription, dict[str, Path]]:
    """The scenario's system built natively (the validated values) and the FMI 2.0 FMU of each component.

    The FMUs are built or taken from the build cache (``cosim.builder.fmu_path``), never instantiated here,
    with the scenario's values as their start values: a tool may read the plant's and the leader's outputs
    in initialisation mode, where they are their start values (``initial="exact"``), and the SSV parameter
    sets then agree with them. Only the fleet layout has an FMU for every component.
    """
    import copy

    from quadfleet.cosim.builder import build_system, fmu_export_name, fmu_path

    if sc.get("layout", "fleet") != "fleet":
        raise ScenarioError("layout", sc.get("layout"), 'an SSP export needs layout = "fleet" (every component an FMU)')
    native = copy.deepcopy(sc)
    for role in ("plant", "leader"):
        native[role]["backend"] = "native"
    for loop in ("outer", "inner"):
        native.setdefault("controllers", {}).setdefault(sc["method"], {}).setdefault(loop, {})["backend"] = "native"
    system = build_system(native)
    fmus = {  # exported with the scenario's values as start values (see cosim.builder.fmu_path)
        role: Path(fmu_path(fmu_export_name(sc, role), 2, system.components[role].params, start_values=True))
        for role in system.order
    }
    return system, fmus


# --- well-formedness ---------------------------------------------------------------------------------------
def schema_dir() -> Path:
    """The SSP 1.0 XML schemas shipped with fmpy (``fmpy/ssp/schema``)."""
    import fmpy.ssp

    return Path(fmpy.ssp.__file__).resolve().parent / "schema"


def _schema_problems(data: bytes, schema_file: str, what: str) -> list[str]:
    from lxml import etree

    schema = etree.XMLSchema(etree.parse(str(schema_dir() / schema_file)))
    try:
        doc = etree.fromstring(data)
    except etree.XMLSyntaxError as exc:
        return [f"{what}: not well-formed XML: {exc}"]
    if schema.validate(doc):
        return []
    return [f"{what} line {e.line}: {e.message}" for e in schema.error_log]


def check_ssp(path: str | Path) -> list[str]:
    """Problems found in the SSP at ``path`` (empty if none): XML schemas and cross-references."""
    import tempfile

    import fmpy

    problems: list[str] = []
    with zipfile.ZipFile(path) as zf:
        members = set(zf.namelist())
        if SSD_NAME not in members:
            return [f"no {SSD_NAME} in the package"]
        data = zf.read(SSD_NAME)
        problems += _schema_problems(data, "SystemStructureDescription.xsd", SSD_NAME)
        root = ET.fromstring(data)
        units = {u.get("name") for u in root.iterfind(f"{_q(SSD_NS, 'Units')}/{_q(SSC_NS, 'Unit')}")}
        system = root.find(_q(SSD_NS, "System"))
        if system is None:
            return [*problems, "no ssd:System"]
        kinds: dict[tuple[str, str], tuple[str, str, str]] = {}  # (component, connector) -> kind, type, unit
        inputs: set[tuple[str, str]] = set()
        optional: set[tuple[str, str]] = set()
        names: set[str] = set()
        with tempfile.TemporaryDirectory() as tmp:
            for comp in system.iterfind(f"{_q(SSD_NS, 'Elements')}/{_q(SSD_NS, 'Component')}"):
                cname, source = comp.get("name"), comp.get("source")
                if cname in names:
                    problems.append(f"component {cname}: name used twice")
                names.add(cname)
                if comp.get("type", FMU_MIME) != FMU_MIME:
                    problems.append(f"component {cname}: type {comp.get('type')} is not an FMU")
                if source not in members:
                    problems.append(f"component {cname}: source {source} is not in the package")
                    continue
                fmu = Path(tmp) / f"{cname}.fmu"
                fmu.write_bytes(zf.read(source))
                md = fmpy.read_model_description(str(fmu))
                optional |= {(cname, name) for name in _optional_inputs(fmu)}
                if md.fmiVersion != "2.0" or md.coSimulation is None:
                    problems.append(f"component {cname}: {source} is not an FMI 2.0 co-simulation FMU")
                variables = {v.name: v for v in md.modelVariables}
                for k in comp.iterfind(f"{_q(SSD_NS, 'Connectors')}/{_q(SSD_NS, 'Connector')}"):
                    kname, kind = k.get("name"), k.get("kind")
                    typed = [t for t in k if t.tag.startswith(f"{{{SSC_NS}}}")]
                    ctype = typed[0].tag.split("}")[1] if typed else ""
                    unit = typed[0].get("unit", "") if typed else ""
                    kinds[(cname, kname)] = (kind, ctype, unit)
                    v = variables.get(kname)
                    if v is None:
                        problems.append(f"{cname}.{kname}: no such variable in {source}")
                        continue
                    if v.causality != kind:
                        problems.append(f"{cname}.{kname}: kind {kind}, but the FMU's causality is {v.causality}")
                    if ctype != v.type:
                        problems.append(f"{cname}.{kname}: type {ctype or 'missing'}, the FMU's is {v.type}")
                    if unit and unit not in units:
                        problems.append(f"{cname}.{kname}: unit {unit} is not defined in ssd:Units")
                    if unit and unit != (v.unit or ""):
                        problems.append(f"{cname}.{kname}: unit {unit}, the FMU's is {v.unit}")
                    if kind == "input":
                        inputs.add((cname, kname))
                for binding in comp.iterfind(f"{_q(SSD_NS, 'ParameterBindings')}/{_q(SSD_NS, 'ParameterBinding')}"):
                    problems += _check_binding(zf, members, cname, binding, variables)
        connected: dict[tuple[str, str], int] = {}
        for c in system.iterfind(f"{_q(SSD_NS, 'Connections')}/{_q(SSD_NS, 'Connection')}"):
            start = (c.get("startElement"), c.get("startConnector"))
            end = (c.get("endElement"), c.get("endConnector"))
            label = f"connection {'.'.join(start)} -> {'.'.join(end)}"
            if start not in kinds or end not in kinds:
                problems.append(f"{label}: unknown element or connector")
                continue
            if kinds[start][0] != "output" or kinds[end][0] != "input":
                problems.append(f"{label}: must go from an output to an input")
            if kinds[start][1] != kinds[end][1]:
                problems.append(f"{label}: type {kinds[start][1]} -> {kinds[end][1]}")
            if kinds[start][2] != kinds[end][2]:
                problems.append(f"{label}: unit {kinds[start][2]!r} -> {kinds[end][2]!r}")
            connected[end] = connected.get(end, 0) + 1
        for end, count in connected.items():
            if count > 1:
                problems.append(f"input {'.'.join(end)} is written by {count} connections")
        for missing in sorted(inputs - set(connected)):
            # (other tools give every input connector a value, zero for an unconnected one)
            hint = (
                " (an optional input: leave its connector out)"
                if (missing[0], missing[1].split("[", 1)[0]) in optional
                else ""
            )
            problems.append(f"input {'.'.join(missing)} is not connected{hint}")
    return problems


def _optional_inputs(fmu: Path) -> list[str]:
    """Inputs the FMU's quadfleet config marks optional (unconnected, they keep their start value)."""
    from quadfleet.fmus.adapter import CONFIG_FILE

    with zipfile.ZipFile(fmu) as z:
        try:
            config = json.loads(z.read(f"resources/{CONFIG_FILE}"))
        except KeyError:
            return []
    return list(config.get("optional_inputs", ()))


def _check_binding(
    zf: zipfile.ZipFile, members: set[str], cname: str, binding: ET.Element, variables: dict
) -> list[str]:
    source = binding.get("source")
    if source is None:
        return []  # inline values: SSD schema (lax) only
    if source not in members:
        return [f"component {cname}: parameter set {source} is not in the package"]
    data = zf.read(source)
    problems = _schema_problems(data, "SystemStructureParameterValues.xsd", source)
    for p in ET.fromstring(data).iterfind(f"{_q(SSV_NS, 'Parameters')}/{_q(SSV_NS, 'Parameter')}"):
        v = variables.get(p.get("name"))
        typed = [
            t.tag.split("}")[1] for t in p if t.tag.startswith(f"{{{SSV_NS}}}") and not t.tag.endswith("}Annotations")
        ]
        if v is None:
            problems.append(f"{source}: {p.get('name')} is not a variable of component {cname}")
        elif v.causality not in ("parameter", "input"):
            problems.append(f"{source}: {p.get('name')} has causality {v.causality} (not a parameter)")
        elif typed and typed[0] != v.type:
            problems.append(f"{source}: {p.get('name')} is given as {typed[0]}, the FMU's type is {v.type}")
    return problems


# --- what fmpy's SSP runner does with a package ---------------------------------------------------------
def run_like_fmpy_ssp(system: SystemDescription, steps: int, step: float, record: dict[str, list[str]]) -> dict:
    """Run ``system``'s components with the algorithm of ``fmpy.ssp.simulate_ssp``; return the recording.

    That runner starts every connector at 0.0, initialises each FMU on its own (enter and exit
    initialisation mode with its start values, no exchange), then per communication point sets every
    connected input from its connector, steps every component (Jacobi), copies every output to the
    connectors it feeds, and advances the time by adding the step (``t += h``). So the first step of
    every component sees 0.0 on each connected input, where quadfleet's Jacobi master (and libcosim)
    exchange the initial values first: the one difference between an exported system under fmpy.ssp and
    our Jacobi run (``benchmarks/bench_fmu.py --fmpy-ssp``). ``record``: component -> output names;
    the result maps ``"<component>.<output>"`` to an array (steps, *shape) of the values after each step.
    """
    comps = {name: system.components[name] for name in system.order}
    links = []
    for conn in system.connections:
        src, dst = parse_endpoint(conn.source), parse_endpoint(conn.target)
        if src.component in comps and dst.component in comps:
            links.append((src, dst))
    for comp in comps.values():
        comp.enter_initialization_mode(0.0)
        comp.exit_initialization_mode()
    for _, dst in links:  # the connectors' 0.0, set as the inputs of the first step
        comps[dst.component].inputs[dst.variable][dst.index] = 0.0
    rows: dict[str, list] = {f"{c}.{v}": [] for c, names in record.items() for v in names}
    t = 0.0
    for _ in range(steps):
        for comp in comps.values():
            comp.do_step(t, step)
        for src, dst in links:
            comps[dst.component].inputs[dst.variable][dst.index] = comps[src.component].outputs[src.variable][src.index]
        for key in rows:
            c, v = key.split(".")
            rows[key].append(comps[c].outputs[v].copy())
        t += step
    for comp in comps.values():
        comp.terminate()
    return {k: np.stack(v) for k, v in rows.items()}
