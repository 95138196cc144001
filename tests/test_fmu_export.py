"""FMU export (quadfleet.fmus): naming, layout, build cache, model descriptions, fmpy validate, CLI.

Every FMU that can be built (each importable component, FMI 2.0 and 3.0) must pass ``fmpy validate``
with no problems and describe exactly the component's variable table. FMUs come from the build cache
(``build/fmus``), so a repeated session does not rebuild them; ``test_build_cache`` builds into a
fresh folder to exercise the builder itself.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
import zipfile
from pathlib import Path

import fmpy
import numpy as np
import pytest
from click.testing import CliRunner

import quadfleet.components
from quadfleet.errors import ScenarioError
from quadfleet.fmus import adapter
from quadfleet.fmus.build import (
    COMPONENTS,
    available_components,
    build_fmu,
    component_class,
    fmu_config,
    role_of,
    validate,
)

AVAILABLE = available_components()
CASES = [(c, v) for c in AVAILABLE for v in (2, 3)]


@pytest.fixture(scope="session")
def fmu():
    """build_fmu with a per-session memo on top of the on-disk cache."""
    memo: dict = {}

    def get(component: str, version: int = 2, **kwargs) -> Path:
        key = (component, version, tuple(sorted((k, repr(v)) for k, v in kwargs.items())))
        if key not in memo:
            memo[key] = build_fmu(component, fmi_version=version, **kwargs)
        return memo[key]

    return get


def _native(component: str, **params):
    cls = component_class(component)
    return cls(role_of(component), params)


# --- pure helpers ---------------------------------------------------------------------------------------
def test_scalar_names_follow_the_modelica_convention():
    assert adapter.scalar_names("gravity", ()) == ["gravity"]
    assert adapter.scalar_names("thrust", (3,)) == ["thrust[1]", "thrust[2]", "thrust[3]"]
    assert adapter.scalar_names("p", (2, 3)) == ["p[1,1]", "p[1,2]", "p[1,3]", "p[2,1]", "p[2,2]", "p[2,3]"]
    assert adapter.scalar_names("a", (1, 2, 2))[-1] == "a[1,2,2]"


def test_format_values_is_exact():
    x = np.array([0.1, 1.0 / 3.0, 9.8, -1e-300])
    text = adapter.format_values("Real", x)
    assert np.array_equal(np.array(text.split(), dtype=float), x)  # round trip, bit for bit
    assert adapter.format_values("Boolean", [True, False]) == "true false"
    assert adapter.format_values("Integer", np.int64(6)) == "6"


def test_plant_layout_blocks():
    """Inputs first, then outputs, parameters, constants; structural parameters are constants."""
    comp = _native("plant")
    layout = adapter.Layout.from_component(comp, {"n_agents": 6, "actuation": "force"})
    real = [s for s in layout.slots if s.fmi_type == "Real"]
    assert [s.name for s in real[:6]] == [
        "thrust_vector",
        "torque",
        "position",
        "velocity",
        "quaternion",
        "angular_velocity",
    ]
    assert layout.block("input", "Real") == (0, 36)
    assert layout.block("output", "Real") == (36, 36 + 18 + 18 + 24 + 18)
    assert layout.by_name["mass"].shape == (6,) and layout.by_name["mass"].role == "parameter"
    assert layout.by_name["n_agents"].role == "constant" and layout.by_name["n_agents"].fmi_type == "Integer"
    assert layout.by_name["actuation"].role == "constant" and layout.by_name["actuation"].fmi_type == "String"
    assert layout.by_name["disturbance"].fmi_type == "Boolean"
    thrust = adapter.Layout.from_component(_native("plant", actuation="thrust"), {"actuation": "thrust"})
    assert thrust.by_name["thrust"].shape == (6,) and "thrust_vector" not in thrust.by_name


def test_report_round_trip():
    exc = adapter.ComponentFailure({"error": "ScenarioError", "message": "m", "field": "plant.mass", "value": [1]})
    assert str(exc) == "ScenarioError: m"  # the readable line; the report is a line of its own
    assert adapter.parse_reports("plant: ScenarioError: m\n" + exc.report_line) == [exc.report]


@pytest.mark.parametrize(
    "unit, base",
    [
        ("1", {}),
        ("m", {"m": "1"}),
        ("N.m", {"kg": "1", "m": "2", "s": "-2"}),
        ("kg.m2", {"kg": "1", "m": "2"}),
        ("m/s2", {"m": "1", "s": "-2"}),
        ("1/(m s)", {"m": "-1", "s": "-1"}),
        ("s/m2", {"m": "-2", "s": "1"}),
        ("s/rad2", {"rad": "-2", "s": "1"}),
        ("1/s2", {"s": "-2"}),
        ("rad/s", {"rad": "1", "s": "-1"}),
        ("m^0.5/s", None),  # FMI base-unit exponents are integers
        ("rad^0.5/s^1.5", None),
        ("furlong", None),
    ],
)
def test_base_units(unit, base):
    assert adapter.base_unit_attributes(unit) == base
    deg = adapter.base_unit_attributes("deg")
    assert deg["rad"] == "1" and float(deg["factor"]) == np.pi / 180.0


# --- export arguments -----------------------------------------------------------------------------------
def test_bad_export_arguments():
    with pytest.raises(ScenarioError, match="component"):
        build_fmu("nope")
    with pytest.raises(ScenarioError, match="fmi_version"):
        build_fmu("plant", fmi_version=4)
    with pytest.raises(ScenarioError, match="n_agents"):
        build_fmu("plant", n_agents=0)
    with pytest.raises(ScenarioError, match="actuation"):
        build_fmu("plant", actuation="rotor")
    # the plant's default initial positions are six rows: four agents need export-time values
    with pytest.raises(ScenarioError, match="plant.initial_position"):
        fmu_config("plant", n_agents=4)
    with pytest.raises(ScenarioError, match="plant.mass"):
        fmu_config("plant", parameters={"mass": -1.0})
    with pytest.raises(ScenarioError, match="conflicts"):
        fmu_config("plant", n_agents=6, parameters={"n_agents": 5})


def test_config_records_scheduling_and_structure():
    cfg = fmu_config("plant", 3, n_agents=6, actuation="thrust")
    assert cfg["structural"] == {"n_agents": 6, "actuation": "thrust"}
    assert (cfg["feedthrough"], cfg["outputs_at"], cfg["kind"]) == (False, "end", "plant")
    leader = fmu_config("leader")
    assert leader["structural"] == {} and leader["role"] == "leader"


# --- builds ---------------------------------------------------------------------------------------------
def test_build_cache(tmp_path):
    first = build_fmu("leader", 2, out_dir=tmp_path)
    stamp = first.stat().st_mtime_ns
    again = build_fmu("leader", 2, out_dir=tmp_path)
    assert again == first and again.stat().st_mtime_ns == stamp  # cache hit, not rebuilt
    other = build_fmu("leader", 2, out_dir=tmp_path, parameters={"velocity": [0.0, 1.0, 0.0]})
    assert other != first and other.is_file()
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".build-")]  # staging removed
    with zipfile.ZipFile(first) as zf:
        names = set(zf.namelist())
        comps = Path(quadfleet.components.__file__).parent
        assert zf.read("resources/quadfleet/components/leader.py") == (comps / "leader.py").read_bytes()
        assert "resources/quadfleet/errors.py" in names and "resources/quadfleet_adapter.py" in names
        cfg = json.loads(zf.read("resources/quadfleet_fmu.json"))
        assert cfg["class"] == COMPONENTS["leader"] and cfg["fmi_version"] == 2
        assert {
            "resources/quadfleet_boot.py",
            "resources/quadfleet_runtime.json",
            "binaries/linux64/quadfleet_leader.so",
        } <= names
        assert not [n for n in names if n.startswith("sources/")]  # no sources shipped (no buildDescription)
    assert validate(first) == [] and validate(other) == []


@pytest.mark.parametrize("component,version", CASES)
def test_export_validates_and_matches_the_component(fmu, component, version):
    path = fmu(component, version)
    assert validate(path) == []
    md = fmpy.read_model_description(str(path))
    assert md.fmiVersion == f"{version}.0"
    assert md.coSimulation.modelIdentifier == f"quadfleet_{component}"
    assert md.coSimulation.canGetAndSetFMUstate
    assert md.defaultExperiment.stepSize == "0.001" or float(md.defaultExperiment.stepSize) == 0.001
    comp = _native(component, **({} if component == "leader" else {"n_agents": 6}))
    variables = [v for v in md.modelVariables if v.causality != "independent"]
    units = {u.name for u in md.unitDefinitions}
    by_name = {v.name: v for v in variables}
    for v in comp.variables:
        names = adapter.scalar_names(v.name, v.shape) if version == 2 else [v.name]
        for name in names:
            mv = by_name[name]
            assert mv.causality == v.causality
            if version == 3:
                assert tuple(mv.shape) == tuple(v.shape)
            if v.dtype == "float64" and v.unit:
                assert mv.unit == v.unit and v.unit in units
    for spec in comp.PARAMETERS:
        value = comp.params[spec.name]
        shape = () if isinstance(value, str) else np.shape(value)
        names = adapter.scalar_names(spec.name, shape) if version == 2 else [spec.name]
        for name in names:
            mv = by_name[name]
            if spec.name in ("n_agents", "actuation"):
                assert (mv.causality, mv.variability) == ("local", "constant")
            else:
                assert (mv.causality, mv.variability) == ("parameter", "fixed")
    outputs = [o for o in md.outputs]
    expected_outputs = sum(v.size if version == 2 else 1 for v in comp.variables if v.causality == "output")
    assert len(outputs) == expected_outputs
    if not comp.FEEDTHROUGH:  # plant, leader: outputs depend on no input
        assert all(o.dependencies == [] for o in outputs)


def test_fmi2_scalar_attributes(fmu):
    md = fmpy.read_model_description(str(fmu("plant", 2)))
    v = {x.name: x for x in md.modelVariables}
    pos = v["position[2,3]"]  # follower 2, z: the paper's 2.8 m
    assert (pos.causality, pos.variability, pos.initial, pos.unit, float(pos.start)) == (
        "output",
        "continuous",
        "exact",
        "m",
        2.8,
    )
    assert float(v["thrust_vector[4,3]"].start) == 9.8  # hover: m g
    assert (v["mass[1]"].causality, v["mass[1]"].unit, float(v["mass[1]"].start)) == ("parameter", "kg", 1.0)
    assert v["n_agents"].type == "Integer" and int(v["n_agents"].start) == 6
    assert v["actuation"].type == "String" and v["actuation"].start == "force"
    assert v["disturbance"].type == "Boolean" and v["disturbance"].start == "true"
    assert v["torque_disturbance_frequency"].start == repr(np.pi)  # exact start values
    refs = [v[f"thrust_vector[{i},{j}]"].valueReference for i in range(1, 7) for j in range(1, 4)]
    assert refs == list(range(18))  # the input block is contiguous, C order


@pytest.mark.skipif("outer_ccfc" not in AVAILABLE, reason="OuterCcfc does not import")
def test_feedthrough_outputs_are_calculated(fmu):
    md = fmpy.read_model_description(str(fmu("outer_ccfc", 2)))
    outputs = [u.variable for u in md.outputs]
    assert outputs and all(o.initial == "calculated" for o in outputs)
    assert {u.variable.name for u in md.initialUnknowns} == {o.name for o in outputs}


def test_fmi3_array_attributes(fmu):
    md = fmpy.read_model_description(str(fmu("plant", 3)))
    v = {x.name: x for x in md.modelVariables}
    assert v["time"].causality == "independent"
    q = v["quaternion"]
    assert (q.type, tuple(q.shape), q.unit, q.initial) == ("Float64", (6, 4), "1", "exact")
    assert np.array_equal(np.array(q.start.split(), dtype=float), np.tile([0.0, 0.0, 0.6, 0.8], 6))
    assert tuple(v["inertia"].shape) == (6, 3) and v["inertia"].causality == "parameter"
    assert v["n_agents"].type == "Int64" and v["n_agents"].variability == "constant"


def test_export_for_another_fleet_size(fmu):
    """Four agents with export-time values; the FMU runs with them."""
    from quadfleet.cosim.fmu_component import FmuComponent

    pos = [[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [1.0, 1.0, 0.0]]
    path = fmu("plant", 2, n_agents=4, parameters={"initial_position": pos})
    assert validate(path) == []
    comp = FmuComponent("plant", path, {"n_agents": 4, "initial_position": pos})
    try:
        comp.exit_initialization_mode()
        assert comp.outputs["position"].shape == (4, 3)
        assert np.array_equal(comp.outputs["position"], pos)
    finally:
        comp.terminate()


# --- the FMU needs nothing from the repository ---------------------------------------------------------
ISOLATED = textwrap.dedent(
    """
    import importlib.util, json, os, sys
    # make the repository's package unimportable: drop the editable-install finder and path hook
    sys.meta_path[:] = [f for f in sys.meta_path if "editable" not in repr(f).lower()]
    sys.path_hooks[:] = [h for h in sys.path_hooks if "editable" not in repr(h).lower()]
    sys.path_importer_cache.clear()
    # (the checkout itself leaves the path; a virtual environment inside the checkout stays, as in CI)
    sys.path[:] = [p for p in sys.path if not (p.startswith(sys.argv[3]) and "site-packages" not in p)]
    assert importlib.util.find_spec("quadfleet") is None, "quadfleet is still importable"
    import fmpy, fmpy.fmi2, fmpy.fmi3
    path, version = sys.argv[1], int(sys.argv[2])
    md = fmpy.read_model_description(path)
    unzip = str(fmpy.extract(path))
    cls = fmpy.fmi2.FMU2Slave if version == 2 else fmpy.fmi3.FMU3Slave
    fmu = cls(guid=md.guid, unzipDirectory=unzip, modelIdentifier=md.coSimulation.modelIdentifier,
              instanceName="plant")
    fmu.instantiate()
    vr = {v.name: v.valueReference for v in md.modelVariables}
    torque = [0.01 * (k + 1) for k in range(18)]
    if version == 2:
        fmu.setupExperiment(startTime=0.0)
        fmu.enterInitializationMode()
        fmu.exitInitializationMode()
        fmu.setReal([vr[f"torque[{i},{j}]"] for i in range(1, 7) for j in range(1, 4)], torque)
        get = lambda: fmu.getReal([vr[f"quaternion[{i},{j}]"] for i in range(1, 7) for j in range(1, 5)])
    else:
        fmu.enterInitializationMode(startTime=0.0)
        fmu.exitInitializationMode()
        fmu.enterStepMode()
        fmu.setFloat64([vr["torque"]], torque)
        get = lambda: fmu.getFloat64([vr["quaternion"]], 24)
    for k in range(50):
        fmu.doStep(k * 0.001, 0.001)
    out = {"quaternion": get(), "loaded": "quadfleet" in sys.modules,
           "on_path": any(unzip in p for p in sys.path)}
    fmu.terminate()
    fmu.freeInstance()
    import shutil
    shutil.rmtree(unzip, ignore_errors=True)
    print(json.dumps(out), flush=True)
    """
)


@pytest.mark.parametrize("version", [2, 3])
def test_fmu_runs_where_quadfleet_is_not_importable(fmu, version, tmp_path):
    script = tmp_path / "isolated.py"
    script.write_text(ISOLATED)
    repo = str(Path(__file__).resolve().parents[1])
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    res = subprocess.run(
        [sys.executable, str(script), str(fmu("plant", version)), str(version), repo],
        capture_output=True,
        text=True,
        timeout=120,
        env=env,
        cwd=tmp_path,
    )
    assert res.returncode == 0, res.stderr
    out = json.loads(res.stdout.strip().splitlines()[-1])
    assert out["loaded"] is False and out["on_path"] is False  # the host's modules and path are untouched
    native = _native("plant")
    native.enter_initialization_mode(0.0)
    native.exit_initialization_mode()
    native.set_input("torque", np.arange(1, 19).reshape(6, 3) * 0.01)
    for k in range(50):
        native.do_step(k * 0.001, 0.001)
    assert np.array_equal(np.array(out["quaternion"]).reshape(6, 4), native.outputs["quaternion"])


# --- CLI ------------------------------------------------------------------------------------------------
def test_cli_export_fmus(tmp_path):
    from quadfleet.cli.main import main

    assert "export-fmus" in main.commands
    runner = CliRunner()
    # (fmpy validate parses every FMI 2 scalar name, ~5 ms each: the small leader keeps this test fast)
    res = runner.invoke(main, ["export-fmus", "-o", str(tmp_path), "--fmi", "both", "--component", "leader"])
    assert res.exit_code == 0, res.output
    written = sorted(p.name for p in tmp_path.glob("*.fmu"))
    assert written == ["quadfleet_leader_fmi2.fmu", "quadfleet_leader_fmi3.fmu"]
    assert res.output.count("no problems") == 2
    assert fmpy.read_model_description(str(tmp_path / "quadfleet_leader_fmi3.fmu")).fmiVersion == "3.0"
    bad = runner.invoke(main, ["export-fmus", "-o", str(tmp_path), "--component", "rotor"])
    assert bad.exit_code == 2 and "rotor" in bad.output
    too_few = runner.invoke(main, ["export-fmus", "-o", str(tmp_path / "n4"), "--component", "plant", "--agents", "4"])
    assert too_few.exit_code == 1 and "plant.initial_position" in too_few.output


@pytest.mark.skipif("outer_ccfc" not in AVAILABLE, reason="OuterCcfc does not import")
@pytest.mark.parametrize("version", [2, 3])
def test_empty_array_parameters(fmu, version):
    """No obstacles: the (0, 3) array has no FMI variable; the config lists it, the importer accepts it."""
    from quadfleet.cosim.fmu_component import FmuComponent

    none = {"obstacle_centers": np.zeros((0, 3)), "obstacle_inner_radius": [], "obstacle_outer_radius": []}
    path = fmu("outer_ccfc", version, parameters=none)
    if version == 3:  # (the FMI 2 description comes from the same layout; its validation is slow)
        assert validate(path) == []
    names = {v.name for v in fmpy.read_model_description(str(path)).modelVariables}
    assert not any(n.startswith("obstacle_centers") for n in names)
    comp = FmuComponent("outer", path, none)
    try:
        assert comp.params["obstacle_centers"].shape == (0, 3)
    finally:
        comp.terminate()
    with pytest.raises(ScenarioError, match=r"outer\.obstacle_centers .*no entries"):
        FmuComponent("outer", path, {"obstacle_centers": [[0.0, 0.0, 0.0]]})


def test_prune_cache_keeps_the_newest(tmp_path):
    from quadfleet.fmus.build import prune_cache

    stem = "quadfleet_plant_fmi2_n6_force"
    files = []
    for i in range(6):
        p = tmp_path / f"{stem}_{i:012x}.fmu"
        p.write_bytes(b"x")
        os.utime(p, ns=(10**18 + i * 10**9, 10**18 + i * 10**9))
        files.append(p)
    other = tmp_path / f"{stem}_x_{0:012x}.fmu"  # another stem: untouched
    other.write_bytes(b"x")
    removed = prune_cache(tmp_path, stem, keep=4)
    assert sorted(removed) == files[:2]
    assert all(p.exists() for p in files[2:]) and other.exists()


def test_the_wrapped_component_keeps_its_own_ports_and_follows_the_fmu_buffers(fmu):
    """The component's port arrays are never rebound (its kernel data holds them): the FMU's input buffer
    is copied into them before each step and the outputs back after it, in one copy per run of
    neighbouring ports; the values equal the native component's, also after a reset."""
    from quadfleet.cosim.fmu_component import extract_once

    root = extract_once(fmu("inner_aftntsc", 3))
    host = adapter.ComponentHost(str(root / "resources"), "copying")
    host.setup_experiment(0.0)
    host.enter_initialization_mode()
    comp = host.component
    q = host.view(host.layout.by_name["quaternion"])
    ports = {name: comp.inputs[name] for name in comp.inputs}
    assert not np.shares_memory(comp.inputs["quaternion"], host.buffers["Real"])
    n_inputs = len([s for s in host.layout.of_role("input") if s.size])
    assert len(host._in_copies) < n_inputs  # neighbouring ports: fewer copies than ports
    host.exit_initialization_mode()
    reference = _native("inner_aftntsc")
    reference.enter_initialization_mode(0.0)
    rng = np.random.default_rng(3)
    quats = rng.normal(size=(5, 6, 4))
    reference.exit_initialization_mode()
    for k, qk in enumerate(quats / np.linalg.norm(quats, axis=2, keepdims=True)):
        q[...] = qk  # what fmi3SetFloat64 does
        reference.set_input("quaternion", qk)
        host.do_step(k * 0.001, 0.001)
        reference.do_step(k * 0.001, 0.001)
        for name in ("torque", "x", "s_gain", "branch"):
            assert np.array_equal(host.view(host.layout.by_name[name]), reference.outputs[name]), (k, name)
    assert all(comp.inputs[name] is ports[name] for name in ports)  # never rebound
    if comp.kernel_data is not None:  # the arrays the kernels read are the component's ports
        assert comp.kernel_data.inputs.quaternion is comp.inputs["quaternion"]
        assert np.array_equal(comp.kernel_data.inputs.quaternion, qk)
    host.enter_initialization_mode()  # a reset: a new component, copied again
    assert host.component is not comp and host._in_copies
    host.terminate()


def test_extraction_cache_repairs_damage_and_tolerates_read_only(fmu, tmp_path, monkeypatch):
    from quadfleet.cosim import fmu_component

    path = fmu("leader", 3)
    cache = tmp_path / "cache"
    first = fmu_component.extract_once(path, cache)
    assert (first / fmu_component.PERSISTENT_MARK).is_file() and (first.stat().st_mode & 0o777) == 0o755
    config = first / "resources" / adapter.CONFIG_FILE
    config.unlink()  # damaged: a listed file is missing
    again = fmu_component.extract_once(path, cache)
    assert again == first and config.is_file()
    config.write_text(config.read_text() + " ")  # damaged: a listed file changed size
    fmu_component.extract_once(path, cache)
    assert fmu_component._extraction_intact(first)

    def read_only(*args, **kwargs):
        raise OSError(30, "Read-only file system")

    monkeypatch.setattr(fmu_component.os, "utime", read_only)  # a filled, read-only cache still serves
    assert fmu_component.extract_once(path, cache) == first
    blocker = tmp_path / "a-file"
    blocker.write_text("")
    with pytest.raises(ScenarioError, match="QUADFLEET_FMU_DIR.*cannot unpack"):
        fmu_component.extract_once(path, blocker / "cache")


def test_unwritable_fmu_folders_are_one_line_errors(tmp_path):
    blocker = tmp_path / "a-file"
    blocker.write_text("")
    with pytest.raises(ScenarioError, match="out_dir.*cannot build the FMU there"):
        build_fmu("leader", fmi_version=3, out_dir=blocker / "fmus")
    from quadfleet.cli.main import main

    res = CliRunner().invoke(main, ["export-fmus", "--fmi", "3", "-o", str(blocker / "out")])
    assert res.exit_code == 2 and res.output.count("\n") == 1 and "error: --output" in res.output
