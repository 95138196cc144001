"""SSP export (``quadfleet export-ssp``, ``quadfleet.cosim.ssp``): a well-formed SSP 1.0 package of FMI 2.0 FMUs.

The package is validated against the SSP 1.0 XML schemas shipped with fmpy (offline), read back with
fmpy's SSD reader (which validates too), and checked for what a schema cannot express: every connector
is a variable of its FMU with the same causality, type and unit; every connection goes from an output to
an input of the same type and unit; every input is connected exactly once; every bound parameter exists.
Counts are computed by hand from the port contract (docs/architecture.md) for N = 6, K = 3 obstacles.
"""

from __future__ import annotations

import zipfile
from pathlib import Path
from xml.etree import ElementTree as ET

import numpy as np
import pytest
from click.testing import CliRunner
from fmpy.ssp.ssd import read_ssd

from quadfleet.cli.main import main
from quadfleet.cli.ssp_cmd import export_system_ssp
from quadfleet.components.interface import Component, ParameterSpec, var
from quadfleet.cosim.ssp import SSD_NAME, SSD_NS, SSV_NS, check_ssp, scalar_connections
from quadfleet.cosim.system import Connection, SystemDescription
from quadfleet.scenarios.loader import load_scenario

N = 6


@pytest.fixture(scope="module")
def package(tmp_path_factory) -> Path:
    sc = load_scenario(None, ["outer.k1=0.07", "duration=12.5"])
    path, problems = export_system_ssp(sc, tmp_path_factory.mktemp("ssp") / "paper-sim1.ssp")
    assert problems == []
    return path


def _ssd(path: Path) -> ET.Element:
    with zipfile.ZipFile(path) as zf:
        return ET.fromstring(zf.read(SSD_NAME))


def _rewrite(src: Path, dst: Path, edit) -> Path:
    """A copy of the package whose SSD was changed by ``edit(root)``."""
    root = _ssd(src)
    edit(root)
    with zipfile.ZipFile(src) as zin, zipfile.ZipFile(dst, "w") as zout:
        for item in zin.infolist():
            data = ET.tostring(root, xml_declaration=True, encoding="UTF-8") if item.filename == SSD_NAME else None
            zout.writestr(item, data if data is not None else zin.read(item.filename))
    return dst


def test_fmpy_reads_the_package(package):
    ssd = read_ssd(str(package))  # validates against SystemStructureDescription.xsd and each SSV's schema
    elements = {e.name: e for e in ssd.system.elements}
    assert list(elements) == ["outer", "inner", "plant", "leader"]  # the Gauss-Seidel order
    # connectors = every input, output and parameter scalar
    plant = elements["plant"]
    kinds = {}
    for c in plant.connectors:
        kinds[c.kind] = kinds.get(c.kind, 0) + 1
    assert kinds["input"] == 2 * N * 3  # thrust_vector, torque
    assert kinds["output"] == N * (3 + 3 + 4 + 3)  # position, velocity, quaternion, angular_velocity
    assert {e.name: len(e.connectors) for e in elements.values() if e.name == "leader"} == {"leader": 9 + 12}
    # connections, one per scalar: p, v, Q -> outer; leader p0, v0, a0 -> outer; Q, w -> inner;
    # Qd, wd, wd_dot -> inner; torque -> plant; U -> plant
    assert len(ssd.system.connections) == N * (3 + 3 + 4) + 9 + N * (4 + 3) + N * (4 + 3 + 3) + N * 3 + N * 3
    first = ssd.system.connections[0]
    assert (first.startElement, first.startConnector, first.endElement, first.endConnector) == (
        "plant",
        "position[1,1]",
        "outer",
        "position[1,1]",
    )
    # parameter values: one SSV per component, bound by source
    outer_set = elements["outer"].parameterBindings[0].parameterValues[0]
    values = {p.name: (p.type, p.value) for p in outer_set.parameters}
    assert values["k1"] == ("Real", "0.07")  # the scenario's value, not the default 0.05
    assert values["adjacency[1,2]"] == ("Real", "1.0") and values["adjacency[1,3]"] == ("Real", "0.0")
    assert values["repulsion_pairs"] == ("String", "all") and values["lump_gravity"] == ("Boolean", "false")
    assert "n_agents" not in values and "actuation" not in values  # structural: constants of the FMU
    centers = np.array([float(values[f"obstacle_centers[{k},{i}]"][1]) for k in (1, 2, 3) for i in (1, 2, 3)])
    assert np.array_equal(centers.reshape(3, 3)[:, 1:], [[50.0, 10.0], [106.0, 23.5], [159.0, 39.5]])


def test_package_contents_and_experiment(package):
    with zipfile.ZipFile(package) as zf:
        names = set(zf.namelist())
        toml = zf.read("resources/scenario.toml").decode()
    root = _ssd(package)
    sources = {c.get("source") for c in root.iter(f"{{{SSD_NS}}}Component")}
    assert sources <= names and len(sources) == 4 and all(s.startswith("resources/") for s in sources)
    assert {f"resources/{n}.ssv" for n in ("plant", "leader", "outer", "inner")} <= names
    assert "k1 = 0.07" in toml
    experiment = root.find(f"{{{SSD_NS}}}DefaultExperiment")
    assert experiment.get("stopTime") == "12.5"
    step = experiment.find(".//{http://opensimulationplatform.com/SSP/OSPAnnotations}FixedStepAlgorithm")
    assert step.get("baseStepSize") == "0.001"
    master = root.find(".//{urn:quadfleet:ssp:1}Master")
    assert master.get("scheme") == "gauss-seidel" and master.get("order") == "outer inner plant leader"
    units = {u.get("name") for u in root.iter("{http://ssp-standard.org/SSP1/SystemStructureCommon}Unit")}
    assert {"m", "m/s", "N", "N.m", "rad/s", "kg", "kg.m2"} <= units


def test_ssv_values_round_trip_exactly(package):
    sc = load_scenario(None)
    with zipfile.ZipFile(package) as zf:
        ssv = ET.fromstring(zf.read("resources/plant.ssv"))
    values = {p.get("name"): p[0].get("value") for p in ssv.iter(f"{{{SSV_NS}}}Parameter")}
    got = np.array([[float(values[f"initial_quaternion[{j},{i}]"]) for i in range(1, 5)] for j in range(1, 7)])
    assert np.array_equal(got, sc["fleet"]["initial_quaternion"])
    assert float(values["torque_disturbance_frequency"]) == np.pi  # shortest round-trip decimal, exact
    assert values["disturbance"] == "true" and values["substeps"] == "1"


@pytest.mark.parametrize(
    "edit, expected",
    [
        (
            lambda r: _connector(r, "plant", "torque[1,1]").set("kind", "output"),
            "plant.torque[1,1]: kind output, but the FMU's causality is input",
        ),
        (
            lambda r: _first(r, "Connection").set("endConnector", "position[9,9]"),
            "unknown element or connector",
        ),
        (lambda r: _drop(r, "Connection", endConnector="torque[2,3]"), "input plant.torque[2,3] is not connected"),
        (lambda r: _first(r, "Component", name="leader").set("source", "resources/none.fmu"), "is not in the package"),
        (lambda r: _connector(r, "plant", "thrust_vector[1,1]")[0].set("unit", "kN"), "unit kN is not defined"),
        (lambda r: r.set("version", "2"), "SystemStructure.ssd line"),  # the schema: version 1.x
    ],
)
def test_check_finds_broken_packages(package, tmp_path, edit, expected):
    broken = _rewrite(package, tmp_path / "broken.ssp", edit)
    problems = check_ssp(broken)
    assert any(expected in p for p in problems), problems


def _first(root: ET.Element, tag: str, **attrs) -> ET.Element:
    for el in root.iter(f"{{{SSD_NS}}}{tag}"):
        if all(el.get(k) == v for k, v in attrs.items()):
            return el
    raise KeyError(tag)


def _connector(root: ET.Element, component: str, name: str) -> ET.Element:
    return _first(_first(root, "Component", name=component), "Connector", name=name)


def _drop(root: ET.Element, tag: str, **attrs) -> None:
    for parent in root.iter():
        for el in list(parent):
            if el.tag == f"{{{SSD_NS}}}{tag}" and all(el.get(k) == v for k, v in attrs.items()):
                parent.remove(el)
                return
    raise KeyError(tag)


class _Source(Component):
    PARAMETERS = (ParameterSpec("n", 3, "1", "rows", kind="int"),)

    def _declare(self):
        return [var("p", "output", (self.params["n"], 3), "m", "positions")]

    def _step(self, t, h):
        pass


class _Sink(Component):
    def _declare(self):
        return [var("nb", "input", (2, 3), "m", "two sensed rows"), var("own", "input", (1, 3), "m", "own row")]

    def _step(self, t, h):
        pass


def test_slices_become_scalar_connections():
    system = SystemDescription(
        components={"a": _Source("a"), "b": _Sink("b")},
        connections=[
            Connection("a.p[2]", "b.nb[0]"),
            Connection("a.p[0]", "b.nb[1]"),
            Connection("a.p[1:2]", "b.own"),
        ],
        step=0.001,
        order=["a", "b"],
    )
    got = scalar_connections(system, {"a", "b"})
    assert got[:3] == [
        ("a", "p[3,1]", "b", "nb[1,1]"),
        ("a", "p[3,2]", "b", "nb[1,2]"),
        ("a", "p[3,3]", "b", "nb[1,3]"),
    ]
    assert got[3] == ("a", "p[1,1]", "b", "nb[2,1]")
    assert got[6:] == [
        ("a", "p[2,1]", "b", "own[1,1]"),
        ("a", "p[2,2]", "b", "own[1,2]"),
        ("a", "p[2,3]", "b", "own[1,3]"),
    ]


def test_cli_export_ssp(tmp_path):
    out = tmp_path / "ccfc.ssp"
    res = CliRunner().invoke(main, ["export-ssp", "paper-sim1-ccfc", "-o", str(out)])
    assert res.exit_code == 0, res.output
    assert "schemas and cross-references checked" in res.output
    names = [e.name for e in read_ssd(str(out)).system.elements]
    assert names == ["outer", "inner", "plant", "leader"]
    assert check_ssp(out) == []
    bad = CliRunner().invoke(main, ["export-ssp", "--set", "layout=per-vehicle", "-o", str(tmp_path / "pv.ssp")])
    assert bad.exit_code == 2 and 'layout = "fleet"' in bad.output
    assert not (tmp_path / "pv.ssp").exists()
    bad = CliRunner().invoke(main, ["export-ssp", "--set", "outer.k1=-1", "-o", str(tmp_path / "k.ssp")])
    assert bad.exit_code == 2 and "outer.k1 = -1.0: must be >= 0.0" in bad.output


def test_fmpy_ssp_runs_the_package_as_its_algorithm_says(tmp_path):
    """fmpy's SSP runner on the exported package = its algorithm on the native components, to the bit.

    No connector is left for the optional link inputs (fmpy would start it at 0.0: every link down); what
    remains against our Jacobi run is fmpy's start with 0.0 on every connected input
    (``ssp.run_like_fmpy_ssp``; 5.2e-5 m at t = 10 s, ``benchmarks/bench_fmu.py --fmpy-ssp 10``).
    """
    from fmpy.ssp.simulation import simulate_ssp

    from quadfleet.cosim.builder import build_system
    from quadfleet.cosim.master import Master
    from quadfleet.cosim.ssp import run_like_fmpy_ssp, scenario_fmus, write_ssp

    steps = 200
    sc = load_scenario(None, [f"duration={steps * 0.001}", "timing.scheme=jacobi"])
    system, fmus = scenario_fmus(sc)
    path = write_ssp(system, fmus, tmp_path / "fmpy.ssp", "fmpy")
    names = {(e.name, c.name) for e in read_ssd(str(path)).system.elements for c in e.connectors}
    assert not [n for n in names if "link_active" in n[1]]
    assert check_ssp(path) == []
    res = simulate_ssp(str(path), stop_time=steps * 0.001, step_size=0.001)
    fmpy_p = np.stack([res[f"plant.position[{i},{j}]"] for i in range(1, N + 1) for j in (1, 2, 3)], axis=1)
    fmpy_p = fmpy_p.reshape(-1, N, 3)[:steps]
    same = run_like_fmpy_ssp(build_system(sc), steps, 0.001, {"plant": ["position"]})["plant.position"]
    assert np.array_equal(fmpy_p, same)
    master = Master(build_system(sc))
    master.initialize(0.0)
    ours = []
    for _ in range(steps):
        master.step()
        ours.append(master.system.components["plant"].outputs["position"].copy())
    master.terminate()
    gap = np.abs(np.array(ours) - same).max()
    assert 1e-6 < gap < 0.1  # fmpy's zero start only (every link down, before: metres within a second)
