"""Per-vehicle layout: one plant, outer loop and inner loop per follower, wired by the graph, = the fleet layout.

The per-vehicle outer loop (``components/outer_vehicle.py``) receives only its own state, the sensed
vehicles' positions and velocities (graph neighbours; everyone for all-pairs repulsion) and the leader if
pinned; every other row of the fleet-wide law it wraps holds a placeholder. That the two layouts give the
same trajectories therefore shows that follower j's command uses nothing else. They agree to round-off,
not bit for bit, for two reasons (both checked separately below):

- an unpinned follower has no p0 and forms ``xi = p - p0 - D`` with a placeholder p0 (the local errors are
  the same differences up to rounding);
- the N = 1 plants and inner loops evaluate their small matrix products (RK4 right-hand side, quaternion
  tables) through BLAS with one row instead of six, and BLAS picks kernels (blocking, FMA) by shape.

Measured on paper-sim1: plant states within 1.5e-14 after 1 s and 5e-13 after the whole 75 s.
"""

from __future__ import annotations

import numpy as np
import pytest
from helpers.log_compare import compare_topic, topics

from quadfleet.components import kernel
from quadfleet.components.fleet_view import FleetView
from quadfleet.components.outer import ring_adjacency
from quadfleet.components.outer_aftntsc import OuterAftntsc
from quadfleet.components.outer_ccfc import OuterCcfc
from quadfleet.components.outer_ftc import OuterFtc
from quadfleet.components.outer_vehicle import (
    VehicleOuterAftntsc,
    VehicleOuterCcfc,
    VehicleOuterFtc,
    sensed_vehicles,
)
from quadfleet.components.plant import PAPER_INITIAL_POSITIONS
from quadfleet.cosim import master as master_module
from quadfleet.cosim.builder import build_system, resolved_scenario
from quadfleet.cosim.master import Master
from quadfleet.cosim.runner import run_scenario
from quadfleet.errors import ScenarioError
from quadfleet.scenarios.loader import load_scenario

H = 0.001
PAIRS = {OuterAftntsc: VehicleOuterAftntsc, OuterCcfc: VehicleOuterCcfc, OuterFtc: VehicleOuterFtc}


# --- who senses whom ------------------------------------------------------------------------------------
def test_sensed_vehicles():
    ring = ring_adjacency(6)
    assert sensed_vehicles(ring, 1, "neighbours") == [2, 6]
    assert sensed_vehicles(ring, 4, "neighbours") == [3, 5]
    assert sensed_vehicles(ring, 4, "all") == [1, 2, 3, 5, 6]
    star = np.zeros((4, 4))
    star[0, 1:] = star[1:, 0] = 1.0
    assert sensed_vehicles(star, 1, "neighbours") == [2, 3, 4]
    assert sensed_vehicles(star, 3, "neighbours") == [1]


def test_vehicle_outer_ports_follow_the_information_pattern():
    pinned = VehicleOuterAftntsc("outer_4", {"vehicle": 4, "repulsion_pairs": "neighbours"})
    assert {n: v.shape for n, v in pinned.inputs.items()} == {
        "position": (1, 3),
        "velocity": (1, 3),
        "quaternion": (1, 4),
        "neighbour_position": (2, 3),
        "neighbour_velocity": (2, 3),
        "leader_position": (3,),
        "leader_velocity": (3,),
        "leader_acceleration": (3,),
    }
    unpinned = VehicleOuterAftntsc("outer_2", {"vehicle": 2})  # default: all-pairs repulsion, 1 and 4 pinned
    assert set(unpinned.inputs) == {"position", "velocity", "quaternion", "neighbour_position", "neighbour_velocity"}
    assert unpinned.inputs["neighbour_position"].shape == (5, 3)
    fleet = OuterAftntsc("outer")
    assert {n: v.shape[1:] for n, v in unpinned.outputs.items()} == {n: v.shape[1:] for n, v in fleet.outputs.items()}
    assert all(v.shape[0] == 1 for v in unpinned.outputs.values())
    assert unpinned.outputs["n_gain"][0] == fleet.outputs["n_gain"][1]  # start values of row j
    with pytest.raises(ScenarioError, match=r"outer_7\.vehicle = 7: must be <= n_agents = 6"):
        VehicleOuterAftntsc("outer_7", {"vehicle": 7})
    with pytest.raises(ScenarioError, match=r"outer_1\.k1"):  # the wrapped law validates, naming the instance
        VehicleOuterAftntsc("outer_1", {"vehicle": 1, "k1": -1.0})


def _fleet_inputs(t: float) -> dict[str, np.ndarray]:
    """Smooth inputs with the followers near their formation slots (repulsion and obstacles inactive or not)."""
    p = np.array(PAPER_INITIAL_POSITIONS) + 0.3 * np.sin(t + np.arange(18).reshape(6, 3))
    v = 0.5 * np.cos(2.0 * t + np.arange(18).reshape(6, 3))
    q = np.tile([0.0, 0.0, 0.6, 0.8], (6, 1)) + 0.02 * np.sin(t + np.arange(24).reshape(6, 4))
    q /= np.sqrt(np.sum(q * q, axis=1, keepdims=True))
    return {
        "position": p,
        "velocity": v,
        "quaternion": q,
        "leader_position": np.array([-0.1 * np.sin(t), 2.5 * t, 0.5 * t]),
        "leader_velocity": np.array([-0.1 * np.cos(t), 2.5, 0.5]),
        "leader_acceleration": np.array([0.1 * np.sin(t), 0.0, 0.0]),
    }


def _vehicle_inputs(comp, fleet_in: dict[str, np.ndarray], j: int, sensed: list[int]) -> dict[str, np.ndarray]:
    rows = [i - 1 for i in sensed]
    out = {}
    for name in comp.inputs:
        if name in ("position", "velocity", "quaternion"):
            out[name] = fleet_in[name][j - 1 : j]
        elif name.startswith("neighbour_"):
            out[name] = fleet_in[name.split("_", 1)[1]][rows]
        else:
            out[name] = fleet_in[name]
    return out


@pytest.mark.parametrize("fleet_cls", [OuterAftntsc, OuterCcfc, OuterFtc])
@pytest.mark.parametrize("pairs", ["all", "neighbours"])
def test_vehicle_outer_is_row_j_of_the_fleet_law(fleet_cls, pairs):
    """Same inputs -> same command: bit-identical for a pinned follower, round-off for an unpinned one."""
    params = {"repulsion_pairs": pairs, "repulsion_outer_radius": 8.0, "actuation": "force"}
    fleet = fleet_cls("outer", params)
    vehicles = {j: PAIRS[fleet_cls](f"outer_{j}", {**params, "vehicle": j}) for j in range(1, 7)}
    sensed = {j: sensed_vehicles(fleet.params["adjacency"], j, pairs) for j in vehicles}
    worst = {True: 0.0, False: 0.0}
    for k in range(40):
        t = k * H
        fin = _fleet_inputs(t)
        for name, value in fin.items():
            fleet.set_input(name, value)
        for j, comp in vehicles.items():
            for name, value in _vehicle_inputs(comp, fin, j, sensed[j]).items():
                comp.set_input(name, value)
        for comp in (fleet, *vehicles.values()):
            if k == 0:
                comp.enter_initialization_mode(0.0)
                comp.exit_initialization_mode()
            else:
                comp.do_step(t, H)
        for j, comp in vehicles.items():
            pinned = fleet.params["pinning"][j - 1] > 0.0
            for name, out in comp.outputs.items():
                ref = fleet.outputs[name][j - 1]
                d = float(np.max(np.abs(out[0] - ref) / np.maximum(1.0, np.abs(ref))))  # relative above 1
                worst[pinned] = max(worst[pinned], d)
    assert worst[True] == 0.0
    assert worst[False] <= 1e-13
    assert np.any(fleet.outputs["avoidance"] != 0.0) or pairs == "neighbours"  # repulsion band active


def test_vehicle_outer_state_snapshot_and_restore():
    comp = VehicleOuterAftntsc("outer_2", {"vehicle": 2})
    sensed = sensed_vehicles(comp.params["adjacency"], 2, "all")

    def feed(k):
        for name, value in _vehicle_inputs(comp, _fleet_inputs(k * H), 2, sensed).items():
            comp.set_input(name, value)

    feed(0)
    comp.enter_initialization_mode(0.0)
    comp.exit_initialization_mode()
    for k in range(1, 10):
        feed(k)
        comp.do_step(k * H, H)
    snap = comp.get_state()
    first = []
    for k in range(10, 20):
        feed(k)
        comp.do_step(k * H, H)
        first.append({n: v.copy() for n, v in comp.outputs.items()})
    comp.set_state(snap)
    for i, k in enumerate(range(10, 20)):
        feed(k)
        comp.do_step(k * H, H)
        assert all(np.array_equal(first[i][n], comp.outputs[n]) for n in first[i])
    assert not np.array_equal(first[0]["y"], first[-1]["y"])  # the states did evolve


# --- the system --------------------------------------------------------------------------------------------
def test_per_vehicle_system_wiring():
    sc = load_scenario(None, ["layout=per-vehicle", "duration=0.01", "timing.rates.inner=2"])
    system = build_system(sc)
    comps = system.components
    assert system.order == (
        [f"outer_{j}" for j in range(1, 7)]
        + ["outer"]
        + [f"inner_{j}" for j in range(1, 7)]
        + ["inner"]
        + [f"plant_{j}" for j in range(1, 7)]
        + ["plant", "leader"]
    )
    assert system.rates["inner_3"] == system.rates["inner"] == 2 and system.rates["plant_1"] == 1
    assert all(comps[f"plant_{j}"].params["n_agents"] == 1 for j in range(1, 7))
    assert comps["plant_5"].params["initial_position"].tolist() == [[0.85, 13.5, 10.5]]
    assert isinstance(comps["plant"], FleetView) and comps["plant"].outputs["position"].shape == (6, 3)
    # leader only to the pinned followers 1 and 4; each outer loop hears the 5 others (all-pairs repulsion)
    to_outer = {}
    for c in system.connections:
        target = c.target.split(".")[0]
        to_outer.setdefault(target, []).append(c.source)
    leaders = {t for t, srcs in to_outer.items() if any(s.startswith("leader.") for s in srcs)}
    assert leaders == {"outer_1", "outer_4"}
    assert sorted(s for s in to_outer["outer_3"] if "neighbour" not in s and s.endswith("position[0]")) == [
        f"plant_{i}.position[0]" for i in (1, 2, 4, 5, 6)
    ]
    gains = resolved_scenario(sc, system)["controllers"]["aftntsc"]
    assert gains["outer"]["k1"] == 0.05 and "vehicle" not in gains["outer"] and "inertia" not in gains["inner"]
    with pytest.raises(ScenarioError, match="per-vehicle"):
        build_system(load_scenario(None, ["layout=per-vehicle", "outer.backend=fmu2"]))


def _trajectory(overrides: list[str], steps: int) -> np.ndarray:
    sc = load_scenario(None, [f"duration={steps * H}", *overrides])
    system = build_system(sc)
    master = Master(system)
    plant = system.components["plant"]
    rows = []
    try:
        master.initialize(0.0)
        for _ in range(steps):
            master.step()
            rows.append(np.concatenate([plant.outputs[n].ravel() for n in plant.outputs]))
    finally:
        master.terminate()
    return np.array(rows)


@pytest.mark.parametrize("scheme", ["gauss-seidel", "jacobi"])
def test_layouts_agree_with_all_followers_pinned(scheme):
    """With every follower pinned only the N = 1 BLAS round-off remains: plant states within 1e-13."""
    common = [f"timing.scheme={scheme}", "graph.pinned=[1, 2, 3, 4, 5, 6]", "avoidance.repulsion_pairs=neighbours"]
    fleet = _trajectory(["layout=fleet", *common], 300)
    per_vehicle = _trajectory(["layout=per-vehicle", *common], 300)
    assert np.max(np.abs(fleet - per_vehicle)) <= 1e-13
    assert np.max(np.abs(fleet[-1] - fleet[0])) > 1e-3


def test_per_vehicle_fmu_plants_and_inner_loops():
    """N = 1 FMUs (one export, shared by the six followers) behave as the native N = 1 components."""
    native = _trajectory(["layout=per-vehicle"], 100)
    fmus = _trajectory(["layout=per-vehicle", "plant.backend=fmu3", "inner.backend=fmu3", "leader.backend=fmu2"], 100)
    assert np.array_equal(native, fmus)


@pytest.fixture(scope="module")
def layout_logs(tmp_path_factory):
    folder = tmp_path_factory.mktemp("layouts")
    out = {}
    for layout in ("fleet", "per-vehicle"):
        sc = load_scenario(None, ["duration=1", f"layout={layout}"])
        result = run_scenario(sc, folder / f"{layout}.mcap", handle_signals=False)
        assert result.status == "completed", result.reason
        out[layout] = result.log_path
    return out


def test_paper_sim1_logs_agree_between_layouts(layout_logs):
    fleet, per_vehicle = layout_logs["fleet"], layout_logs["per-vehicle"]
    t_fleet, t_pv = topics(fleet), topics(per_vehicle)
    assert all(t_pv[topic] == count for topic, count in t_fleet.items())  # every fleet topic, same counts
    extra = set(t_pv) - set(t_fleet)  # at most each vehicle's own components (the runner logs every component)
    assert extra <= {f"/signals/{r}_{j}" for r in ("plant", "outer", "inner") for j in range(1, 7)}
    plant = compare_topic(fleet, per_vehicle, "/signals/plant")
    assert plant.messages == 1001
    assert plant.max_abs <= 1e-12
    assert compare_topic(fleet, per_vehicle, "/signals/leader").max_abs == 0.0
    assert compare_topic(fleet, per_vehicle, "/detail/outer").max_abs <= 1e-9  # internals (m/s, m/s2)
    outer = compare_topic(fleet, per_vehicle, "/detail/outer")
    assert outer.per_field["thrust_vector"] <= 1e-10  # N; commands of ~10 N, relative 1e-11


def test_the_per_vehicle_layout_runs_compiled_as_the_python_loop_does(layout_logs, tmp_path, monkeypatch):
    """Like components step as one group through references in the compiled loop; the Python loop over
    the same components gives the same log, to the bit."""
    if not kernel.COMPILED:
        pytest.skip("the numpy path runs the Python loop only")
    master = Master(build_system(load_scenario(None, ["layout=per-vehicle", "duration=0.01"])))
    master.terminate()
    assert master.compiled
    assert [len(g) for g in master.schedule.groups] == [6, 1, 6, 1, 6, 1, 1]  # outer_j, outer, inner_j, ...
    monkeypatch.setattr(master_module, "COMPILED_LOOP_MAX", 0)
    sc = load_scenario(None, ["duration=1", "layout=per-vehicle"])
    result = run_scenario(sc, tmp_path / "python-loop.mcap", handle_signals=False)
    assert result.status == "completed", result.reason
    for topic in ("/signals/plant", "/signals/outer", "/signals/inner", "/detail/outer", "/detail/inner"):
        diff = compare_topic(layout_logs["per-vehicle"], result.log_path, topic)
        assert diff.messages > 0 and diff.max_abs == 0.0, topic
