"""FmuComponent (fmpy) running our FMUs is the native component: same outputs, errors, state, schedule.

The plant and the leader are run through their FMI 2.0 and 3.0 FMUs and natively with the same inputs;
the outputs must agree to 1e-12 (they are bit-identical: the FMU runs the same Python code on the same
doubles, and FMI passes doubles unchanged). Errors must survive the FMI boundary: a bad parameter is a
ScenarioError naming it, a divergence a DivergenceError with the plant's reason.
"""

from __future__ import annotations

import gc
import sys

import numpy as np
import pytest

from quadfleet.components.interface import Component, ParameterSpec, var
from quadfleet.components.leader import LeaderReference
from quadfleet.components.plant import PAPER_INITIAL_POSITIONS, QuadrotorPlant
from quadfleet.cosim.fmu_component import FmuComponent, variable_table
from quadfleet.cosim.master import Master
from quadfleet.cosim.system import Connection, SystemDescription
from quadfleet.errors import ComponentError, DivergenceError, ScenarioError
from quadfleet.fmus.build import available_components, build_fmu, component_class, role_of

VERSIONS = [2, 3]
H = 0.001


@pytest.fixture(scope="session")
def fmu():
    memo: dict = {}

    def get(component: str, version: int = 2, **kwargs):
        key = (component, version, tuple(sorted(kwargs.items())))
        if key not in memo:
            memo[key] = build_fmu(component, fmi_version=version, **kwargs)
        return memo[key]

    return get


@pytest.fixture
def opened():
    """FmuComponents created by a test, terminated afterwards."""
    made: list[FmuComponent] = []
    yield made
    for comp in made:
        comp.terminate()


def _pair(fmu, opened, component, cls, version, params, **export):
    f = FmuComponent(component, fmu(component, version, **export), params)
    opened.append(f)
    n = cls(component, params)
    return f, n


def _initialise(*comps):
    for c in comps:
        c.enter_initialization_mode(0.0)
        c.exit_initialization_mode()


def _max_diff(a: Component, b: Component) -> float:
    return max(float(np.max(np.abs(a.outputs[k] - b.outputs[k]))) for k in b.outputs)


PLANT = {
    "substeps": 2,
    "disturbance": True,
    "initial_angular_velocity": [0.1, -0.2, 0.05],
    "mass": [1.0, 1.1, 0.9, 1.2, 1.0, 0.8],
}


@pytest.mark.parametrize("version", VERSIONS)
def test_plant_fmu_matches_native(fmu, opened, version):
    f, n = _pair(fmu, opened, "plant", QuadrotorPlant, version, PLANT)
    assert [(v.name, v.shape, v.unit) for v in f.variables] == [(v.name, v.shape, v.unit) for v in n.variables]
    assert (f.FEEDTHROUGH, f.OUTPUTS_AT, f.KIND) == (False, "end", "plant")
    _initialise(f, n)
    assert _max_diff(f, n) == 0.0
    rng = np.random.default_rng(7)
    worst = 0.0
    for k in range(200):
        thrust = rng.normal(0.0, 0.5, (6, 3)) + [0.0, 0.0, 9.8]
        torque = rng.normal(0.0, 0.02, (6, 3))
        for c in (f, n):
            c.set_input("thrust_vector", thrust)
            c.set_input("torque", torque)
            c.do_step(k * H, H)
        worst = max(worst, _max_diff(f, n))
    assert worst <= 1e-12
    assert f.time == pytest.approx(200 * H)
    assert np.any(n.outputs["angular_velocity"] != 0.0)  # the inputs did something


def test_plant_fmu_thrust_actuation(fmu, opened):
    params = {**PLANT, "actuation": "thrust"}
    f, n = _pair(fmu, opened, "plant", QuadrotorPlant, 2, params, actuation="thrust")
    assert f.inputs["thrust"].shape == (6,)
    _initialise(f, n)
    for k in range(100):
        for c in (f, n):
            c.set_input("thrust", 9.8 + 0.1 * np.sin(k * H * np.arange(1, 7)))
            c.set_input("torque", np.full((6, 3), 0.003))
            c.do_step(k * H, H)
    assert _max_diff(f, n) <= 1e-12


@pytest.mark.parametrize("version", VERSIONS)
def test_leader_fmu_matches_native_and_the_formula(fmu, opened, version):
    params = {"origin": [1.0, 2.0, 3.0], "sine_amplitude": [-0.1, 0.2, 0.0], "sine_frequency": [0.5, 2.0, 0.0]}
    f, n = _pair(fmu, opened, "leader", LeaderReference, version, params)
    assert (f.FEEDTHROUGH, f.OUTPUTS_AT) == (False, "end")
    _initialise(f, n)
    for k in range(200):
        f.do_step(k * H, H)
        n.do_step(k * H, H)
        assert _max_diff(f, n) <= 1e-12
    t = 200 * H  # p0 = origin + v t + a sin(w t), v = [0, 2.5, 0.5] by default
    expected = (
        np.array([1.0, 2.0, 3.0])
        + np.array([0.0, 2.5, 0.5]) * t
        + np.array([-0.1, 0.2, 0.0]) * np.sin(np.array([0.5, 2.0, 0.0]) * t)
    )
    assert np.allclose(f.outputs["leader_position"], expected, rtol=0, atol=1e-15)


def _controller_inputs(comp: Component, t: float) -> dict[str, np.ndarray]:
    """Smooth, valid inputs for any controller: unit quaternions, spread-out positions, a moving leader."""
    out = {}
    for v in comp.variables:
        if v.causality != "input":
            continue
        n = v.shape[0] if v.shape else 1
        if v.name in ("quaternion", "attitude_desired"):
            q = np.tile([0.0, 0.0, 0.6, 0.8], (n, 1)) + 0.01 * np.sin(t + np.arange(4 * n).reshape(n, 4))
            out[v.name] = q / np.sqrt(np.sum(q * q, axis=1, keepdims=True))
        elif v.name == "position":  # far from the formation: large errors (Mode C limits the command)
            out[v.name] = np.array(PAPER_INITIAL_POSITIONS) * [[1.0], [60.0], [1.0], [-40.0], [1.0], [1.0]] + 0.1 * t
        elif v.name == "leader_position":
            out[v.name] = np.array([0.0, 2.5 * t, 0.5 * t])
        elif v.name == "leader_velocity":
            out[v.name] = np.array([0.0, 2.5, 0.5])
        else:
            out[v.name] = 0.05 * np.cos(t + np.arange(v.size).reshape(v.shape))
    return out


CONTROLLERS = [
    (c, v, a)
    for c in available_components()
    if component_class(c).FEEDTHROUGH
    for v in VERSIONS
    for a in (("force", "thrust") if c == "outer_ccfc" else ("force",))
]


@pytest.mark.parametrize("component,version,actuation", CONTROLLERS)
def test_controller_fmus_match_native(fmu, opened, component, version, actuation):
    """Sampled controllers (feedthrough, outputs at the step start), float and integer outputs."""
    cls = component_class(component)
    params = {"actuation": actuation} if "actuation" in {p.name for p in cls.PARAMETERS} else {}
    role = role_of(component)
    export = {"actuation": actuation} if params else {}
    f = FmuComponent(role, fmu(component, version, **export), params)
    opened.append(f)
    n = cls(role, params)
    assert (f.FEEDTHROUGH, f.OUTPUTS_AT) == (True, "start")
    assert {k: v.dtype for k, v in f.outputs.items()} == {k: v.dtype for k, v in n.outputs.items()}
    branches = set()
    for k in range(30):
        for c in (f, n):
            for name, value in _controller_inputs(c, k * H).items():
                c.set_input(name, value)
            if k == 0:
                c.enter_initialization_mode(0.0)
                c.exit_initialization_mode()  # the command from the inputs at t0
            else:
                c.do_step(k * H, H)
        assert _max_diff(f, n) <= 1e-12
        branches |= set(f.outputs["branch"].tolist()) if "branch" in f.outputs else set()
    if component == "outer_ccfc" and actuation == "thrust":
        assert 2 in branches  # the integer path carries a non-zero value


@pytest.mark.parametrize("version", VERSIONS)
def test_bad_parameter_is_a_scenario_error_naming_it(fmu, opened, version):
    path = fmu("plant", version)
    mass = [1.0, 1.0, -2.0, 1.0, 1.0, 1.0]
    with pytest.raises(ScenarioError) as native:
        QuadrotorPlant("plant", {"mass": mass})
    with pytest.raises(ScenarioError) as through_fmu:
        FmuComponent("plant", path, {"mass": mass})
    assert through_fmu.value.field == "plant.mass"
    assert str(through_fmu.value) == str(native.value)  # the component's own words, across FMI
    with pytest.raises(ScenarioError, match=r"plant\.n_agents .*rebuild"):
        FmuComponent("plant", path, {"n_agents": 5})
    with pytest.raises(ScenarioError, match=r"plant\.inertia .*shape"):
        FmuComponent("plant", path, {"inertia": [1.0, 2.0]})
    with pytest.raises(ScenarioError, match=r"plant\.rotor_count .*unknown"):
        FmuComponent("plant", path, {"rotor_count": 4})
    with pytest.raises(ScenarioError, match=r"plant\.disturbance"):
        FmuComponent("plant", path, {"disturbance": "yes"})
    ok = FmuComponent("plant", path, {"inertia": [0.05, 0.05, 0.1]})  # one row for every vehicle
    opened.append(ok)
    assert ok.params["inertia"].shape == (6, 3) and np.all(ok.params["inertia"][:, 2] == 0.1)


@pytest.mark.parametrize("version", VERSIONS)
def test_divergence_survives_the_fmu(fmu, opened, version):
    f, n = _pair(fmu, opened, "plant", QuadrotorPlant, version, {})
    _initialise(f, n)
    errors = []
    for c in (f, n):
        c.set_input("torque", np.full((6, 3), 500.0))
        with pytest.raises(DivergenceError) as exc:
            for k in range(1000):
                c.do_step(k * H, H)
        errors.append(exc.value)
    assert errors[0].time == errors[1].time
    assert errors[0].reason == errors[1].reason and "quaternion norm" in errors[0].reason


@pytest.mark.parametrize("version", VERSIONS)
def test_state_snapshot_and_restore(fmu, opened, version):
    f = FmuComponent("plant", fmu("plant", version), PLANT)
    opened.append(f)
    _initialise(f)
    f.set_input("torque", np.full((6, 3), 0.02))
    for k in range(20):
        f.do_step(k * H, H)
    snap = f.get_state()
    first = []
    for k in range(20, 40):
        f.do_step(k * H, H)
        first.append({k: v.copy() for k, v in f.outputs.items()})
    f.set_input("torque", np.zeros((6, 3)))  # changed after the snapshot: restored too
    f.set_state(snap)
    assert f.time == pytest.approx(20 * H) and np.all(f.inputs["torque"] == 0.02)
    for i, k in enumerate(range(20, 40)):
        f.do_step(k * H, H)
        assert all(np.array_equal(first[i][name], f.outputs[name]) for name in first[i])
    f.set_state(snap)  # a snapshot can be restored more than once
    f.do_step(20 * H, H)
    assert np.array_equal(first[0]["position"], f.outputs["position"])
    del snap
    gc.collect()  # frees the FMU state


@pytest.mark.parametrize("version", VERSIONS)
def test_restart_at_another_start_time(fmu, opened, version):
    f, n = _pair(fmu, opened, "plant", QuadrotorPlant, version, PLANT)
    for c in (f, n):
        c.enter_initialization_mode(0.5)  # the FMU is reset and re-parameterised
        c.exit_initialization_mode()
    for k in range(10):
        for c in (f, n):
            # (input start values are the exported ones, m g for the export masses: set every input)
            c.set_input("thrust_vector", [0.0, 0.1, 9.0])
            c.set_input("torque", np.full((6, 3), 0.01))
            c.do_step(0.5 + k * H, H)
    assert _max_diff(f, n) <= 1e-12


def test_variable_table_regroups_fmi2_scalars(fmu):
    import fmpy

    table = {v.name: v for v in variable_table(fmpy.read_model_description(str(fmu("plant", 2))))}
    pos = table["position"]
    assert pos.shape == (6, 3) and pos.causality == "output" and len(pos.vrs) == 18
    assert np.array_equal(pos.start[1], [0.45, 5.2, 2.8])
    assert table["gravity"].shape == () and table["mass"].shape == (6,)
    assert table["actuation"].kind == "String" and table["actuation"].start == "force"


def test_host_package_is_untouched(fmu, opened):
    before = {k: v for k, v in sys.modules.items() if k == "quadfleet" or k.startswith("quadfleet.")}
    f = FmuComponent("plant", fmu("plant", 2))
    opened.append(f)
    _initialise(f)
    f.do_step(0.0, H)
    after = {k: v for k, v in sys.modules.items() if k == "quadfleet" or k.startswith("quadfleet.")}
    assert all(after[k] is v for k, v in before.items())
    assert not any(str(f._unzip) in p for p in sys.path)


class _Hover(Component):
    """A sampled controller for the master test: hover thrust, a small torque pattern."""

    PARAMETERS = (ParameterSpec("n_agents", 6, "1", "N", kind="int"),)

    def _declare(self):
        n = self.params["n_agents"]
        return [
            var("position", "input", (n, 3), "m", "p"),
            var("thrust_vector", "output", (n, 3), "N", "U"),
            var("torque", "output", (n, 3), "N.m", "G"),
        ]

    def _initialize(self, t0):
        self._step(t0, 0.0)

    def _step(self, t, h):
        self.outputs["thrust_vector"][...] = [0.0, 0.0, 9.8]
        self.outputs["thrust_vector"][:, 2] += 0.5 * (self.inputs["position"][:, 2] - 1.0)
        self.outputs["torque"][...] = 0.01 * np.sin(t + np.arange(18).reshape(6, 3))


@pytest.mark.parametrize("scheme", ["gauss-seidel", "jacobi"])
def test_fmu_plant_in_the_master(fmu, opened, scheme):
    """The master schedules the FMU exactly as the native plant (FEEDTHROUGH / OUTPUTS_AT kept)."""
    results = []
    for backend in ("native", "fmu"):
        plant = QuadrotorPlant("plant", PLANT) if backend == "native" else FmuComponent("plant", fmu("plant"), PLANT)
        if backend == "fmu":
            opened.append(plant)
        system = SystemDescription(
            components={"ctrl": _Hover("ctrl"), "plant": plant},
            connections=[
                Connection("plant.position", "ctrl.position"),
                Connection("ctrl.thrust_vector", "plant.thrust_vector"),
                Connection("ctrl.torque", "plant.torque"),
            ],
            step=H,
            scheme=scheme,
            order=["ctrl", "plant"],
            rates={"ctrl": 1, "plant": 2},
        )
        master = Master(system)
        master.initialize(0.0)
        master.run(100)
        results.append({k: v.copy() for k, v in plant.outputs.items()})
    assert all(np.max(np.abs(results[0][k] - results[1][k])) <= 1e-12 for k in results[0])


@pytest.mark.parametrize("version", VERSIONS)
def test_unexpected_failure_is_a_component_error(fmu, opened, version):
    """A call the FMU refuses (here: stepping before initialisation ended) names component, time and why."""
    f = FmuComponent("plant", fmu("plant", version))
    opened.append(f)
    with pytest.raises(ComponentError) as exc:
        f.do_step(0.25, H)  # still in Initialization Mode
    assert exc.value.component == "plant" and exc.value.time == 0.25
    assert "doStep returned error" in exc.value.reason
    assert "doStep is not allowed in Initialization Mode" in exc.value.reason


def _scenario_or_skip(overrides):
    from quadfleet.cosim.builder import build_system
    from quadfleet.scenarios.loader import load_scenario

    sc = load_scenario(None, overrides)
    try:
        system = build_system(sc)
        master = Master(system)
        master.initialize(0.0)
        master.run(5)
    except Exception as exc:  # noqa: BLE001 - the lead's system is still being assembled
        pytest.skip(f"the native system does not run yet: {type(exc).__name__}: {exc}")
    return sc


@pytest.mark.parametrize("backend", ["fmu2", "fmu3"])
def test_scenario_with_fmu_plant_matches_native(backend):
    from quadfleet.cosim.builder import build_system

    _scenario_or_skip(["duration=0.2"])
    from quadfleet.scenarios.loader import load_scenario

    out = []
    for b in ("native", backend):
        system = build_system(load_scenario(None, ["duration=0.2", f"plant.backend={b}"]))
        master = Master(system)
        try:
            master.initialize(0.0)
            master.run(200)
            out.append({k: v.copy() for k, v in system.components["plant"].outputs.items()})
        finally:
            master.terminate()
    assert all(np.max(np.abs(out[0][k] - out[1][k])) <= 1e-12 for k in out[0])


def test_cli_run_with_fmu2_plant(tmp_path):
    from click.testing import CliRunner

    from quadfleet.cli.main import main

    _scenario_or_skip(["duration=1"])
    res = CliRunner().invoke(
        main, ["run", "--set", "plant.backend=fmu2", "--set", "duration=1", "-q", "-o", str(tmp_path / "r.mcap")]
    )
    assert res.exit_code == 0, res.output
    assert (tmp_path / "r.mcap").stat().st_size > 0
