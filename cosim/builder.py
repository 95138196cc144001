"""System builder: a validated scenario -> components (native or FMU), connections and schedule.

This is the only place that knows how scenario fields map to component parameters, and which outputs
feed which inputs. The wiring is the co-simulation port contract of docs/architecture.md.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from quadfleet.components import registry
from quadfleet.components.interface import Component
from quadfleet.cosim.fault_wiring import active_fault_models, add_fault_models
from quadfleet.cosim.system import Connection, SystemDescription
from quadfleet.errors import ScenarioError
from quadfleet.fmus.adapter import plain_value
from quadfleet.scenarios.schema import adjacency_matrix, pinning_vector

# outputs of the controllers that are exchanged with other components; every other output is an internal
EXCHANGED = {
    "outer": ("thrust_vector", "thrust", "attitude_desired", "rate_desired", "rate_desired_dot"),
    "inner": ("torque",),
}


def controller_classes(method: str) -> tuple[type[Component], type[Component]]:
    """The outer and inner loop classes of ``method`` (``components.registry``)."""
    m = registry.method(method)
    return registry.load_class(m.outer), registry.load_class(m.inner)


def plant_parameters(sc: dict) -> dict[str, Any]:
    fleet, dist = sc["fleet"], sc["disturbance"]
    n = len(fleet["initial_position"])
    return {
        "n_agents": n,
        "mass": np.array(fleet["mass"], dtype=float),
        "gravity": float(fleet["gravity"]),
        "inertia": np.array(fleet["inertia"], dtype=float),
        "actuation": sc["actuation"],
        "substeps": int(sc["timing"]["plant_substeps"]),
        "disturbance": bool(dist["enabled"]),
        "force_disturbance_amplitude": np.array(dist["force_amplitude"], dtype=float),
        "force_disturbance_frequency": float(dist["force_frequency"]),
        "torque_disturbance_amplitude": np.array(dist["torque_amplitude"], dtype=float),
        "torque_disturbance_frequency": float(dist["torque_frequency"]),
        "initial_position": np.array(fleet["initial_position"], dtype=float),
        "initial_velocity": np.array(fleet["initial_velocity"], dtype=float),
        "initial_quaternion": np.array(fleet["initial_quaternion"], dtype=float),
        "initial_angular_velocity": np.array(fleet["initial_angular_velocity"], dtype=float),
        "quaternion_drift_tolerance": float(sc["safety"]["quaternion_drift_tolerance"]),
    }


def leader_parameters(sc: dict) -> dict[str, Any]:
    return {
        k: np.array(sc["leader"][k], dtype=float) for k in ("origin", "velocity", "sine_amplitude", "sine_frequency")
    }


def outer_shared_parameters(sc: dict) -> dict[str, Any]:
    fleet, av, obs = sc["fleet"], sc["avoidance"], sc["obstacles"]
    n = len(fleet["initial_position"])
    return {
        "n_agents": n,
        "adjacency": adjacency_matrix(n, sc["graph"]["edges"]),
        "pinning": pinning_vector(n, sc["graph"]["pinned"]),
        "offsets": np.array(sc["formation"]["offsets"], dtype=float),
        "mass": np.array(fleet["mass"], dtype=float),
        "gravity": float(fleet["gravity"]),
        "actuation": sc["actuation"],
        "obstacle_centers": np.array([o["center"] for o in obs], dtype=float).reshape(-1, 3),
        "obstacle_inner_radius": np.array([o["inner_radius"] for o in obs], dtype=float),
        "obstacle_outer_radius": np.array([o["outer_radius"] for o in obs], dtype=float),
        "repulsion_inner_radius": float(av["repulsion_inner_radius"]),
        "repulsion_outer_radius": float(av["repulsion_outer_radius"]),
        "obstacle_weight": np.array(av["obstacle_weight"], dtype=float),
        "repulsion_weight": np.array(av["repulsion_weight"], dtype=float),
        "repulsion_pairs": av["repulsion_pairs"],
        "barrier_clamp": float(av["barrier_clamp"]),
        "barrier_extension": av["barrier_extension"],
    }


def inner_shared_parameters(sc: dict) -> dict[str, Any]:
    fleet = sc["fleet"]
    return {"n_agents": len(fleet["initial_position"]), "inertia": np.array(fleet["inertia"], dtype=float)}


def _gains(sc: dict, method: str, loop: str) -> dict[str, Any]:
    """The loop's gain table without ``backend`` (which implementation runs the loop, not a gain)."""
    table = dict(sc.get("controllers", {}).get(method, {}).get(loop, {}))
    table.pop("backend", None)
    return table


# --- backends: native class or exported FMU, per component ------------------------------------------------


def backend_of(sc: dict, role: str) -> str:
    """``native``, ``fmu2`` or ``fmu3`` for ``role``: ``plant.backend``, ``leader.backend``, ``outer.backend``
    (``controllers.<method>.outer.backend``, default native) or ``inner.backend``."""
    if role in ("plant", "leader"):
        return str(sc[role].get("backend", "native"))
    return str(sc.get("controllers", {}).get(sc["method"], {}).get(role, {}).get("backend", "native"))


def fmu_export_name(sc: dict, role: str) -> str:
    """The ``quadfleet.fmus.build.COMPONENTS`` name of the component that plays ``role``."""
    if role in ("plant", "leader"):
        return role
    m = registry.method(sc["method"])
    return m.outer_export if role == "outer" else m.inner_export


def fmu_path(
    component: str,
    fmi_version: int,
    params: dict[str, Any],
    memo: dict | None = None,
    start_values: bool = False,
) -> Any:
    """The FMU of ``component`` for these parameter values (built, or found in the build cache).

    Every parameter but the structural ones (``n_agents``, ``actuation``) stays an FMU parameter, set when
    the FMU is instantiated, so one export serves every value of them. Array parameters fix their shapes
    at export (e.g. the number of obstacles): if the scenario's shapes are those of the component's
    defaults, the default export is used (one cached FMU per structure); otherwise the FMU is exported
    with these values. ``start_values=True`` always exports with these values, so that the FMU's start
    values (parameters and the outputs declared ``initial="exact"``) are this scenario's: for packages
    given to other tools (SSP), which may read outputs in initialisation mode. ``memo`` (a dict) shares
    one export between components of the same structure and shapes (the per-vehicle plants and inner
    loops).
    """
    from quadfleet.errors import ScenarioError
    from quadfleet.fmus.build import STRUCTURAL, build_fmu, component_class, role_of

    cls = component_class(component)
    names = {spec.name for spec in cls.PARAMETERS}
    structural = {k: params[k] for k in STRUCTURAL if k in names and k in params}
    n = int(structural.get("n_agents", 6))
    actuation = str(structural.get("actuation", "force"))
    shapes = tuple(sorted((k, np.shape(v)) for k, v in params.items() if not isinstance(v, str)))
    key = (component, fmi_version, n, actuation, shapes, start_values)
    if memo is not None and key in memo:
        return memo[key]
    try:
        defaults = cls(role_of(component), structural).params
    except ScenarioError:  # the defaults are for another fleet size
        defaults = None
    fits = (
        not start_values
        and defaults is not None
        and all(
            np.shape(defaults[k]) == np.shape(v)
            for k, v in params.items()
            if k in defaults and isinstance(defaults[k], np.ndarray)
        )
    )
    path = build_fmu(component, fmi_version, n, actuation, parameters=None if fits else params)
    if memo is not None:
        memo[key] = path
    return path


def instantiate(
    name: str, native: type[Component], component: str, params: dict[str, Any], backend: str, memo: dict | None = None
) -> Component:
    """``native(name, params)``, or the FMU of ``component`` (``backend`` fmu2 / fmu3) with the same parameters.

    A value the component rejects is a ScenarioError naming ``<name>.<parameter>`` either way (through an
    FMU: reported by the wrapped component with an error status, re-raised by ``FmuComponent``).
    """
    if backend == "native":
        return native(name, params)
    from quadfleet.cosim.fmu_component import FmuComponent

    return FmuComponent(name, fmu_path(component, 3 if backend == "fmu3" else 2, params, memo), params)


def make_controllers(sc: dict, memo: dict | None = None) -> tuple[Component, Component]:
    """Instantiate the active method's outer and inner loop (gain errors name ``outer.<gain>``)."""
    method = sc["method"]
    outer_cls, inner_cls = controller_classes(method)
    outer_fmu, inner_fmu = registry.method(method).outer_export, registry.method(method).inner_export
    outer_params = {**outer_shared_parameters(sc), **_gains(sc, method, "outer")}
    inner_params = {**inner_shared_parameters(sc), **_gains(sc, method, "inner")}
    outer = instantiate("outer", outer_cls, outer_fmu, outer_params, backend_of(sc, "outer"), memo)
    inner = instantiate("inner", inner_cls, inner_fmu, inner_params, backend_of(sc, "inner"), memo)
    return outer, inner


def make_plant(sc: dict, memo: dict | None = None) -> Component:
    from quadfleet.components.plant import QuadrotorPlant

    return instantiate("plant", QuadrotorPlant, "plant", plant_parameters(sc), backend_of(sc, "plant"), memo)


def make_leader(sc: dict, memo: dict | None = None) -> Component:
    from quadfleet.components.leader import LeaderReference

    return instantiate("leader", LeaderReference, "leader", leader_parameters(sc), backend_of(sc, "leader"), memo)


def _terminate_all(comps: list[Component]) -> None:
    for comp in comps:
        try:
            comp.terminate()
        except Exception:  # noqa: BLE001 - best effort after a failed build
            pass


def build_system(sc: dict) -> SystemDescription:
    """Components and connections for a validated scenario (``layout`` fleet or per-vehicle)."""
    if sc.get("layout", "fleet") == "per-vehicle":
        active = active_fault_models(sc)
        if active:
            raise ScenarioError(
                f"faults.{active[0]}", sc["faults"][active[0]], "fault models are wired in the fleet layout only"
            )
        return build_per_vehicle_system(sc)
    made: list[Component] = []
    memo: dict = {}
    try:
        made.append(make_leader(sc, memo))
        made.append(make_plant(sc, memo))
        made.extend(make_controllers(sc, memo))
    except BaseException:
        _terminate_all(made)  # FMUs instantiated before the failure
        raise
    leader, plant, outer, inner = made
    conns = [
        Connection("plant.position", "outer.position"),
        Connection("plant.velocity", "outer.velocity"),
        Connection("plant.quaternion", "outer.quaternion"),
        Connection("leader.leader_position", "outer.leader_position"),
        Connection("leader.leader_velocity", "outer.leader_velocity"),
        Connection("leader.leader_acceleration", "outer.leader_acceleration"),
        Connection("plant.quaternion", "inner.quaternion"),
        Connection("plant.angular_velocity", "inner.angular_velocity"),
        Connection("outer.attitude_desired", "inner.attitude_desired"),
        Connection("outer.rate_desired", "inner.rate_desired"),
        Connection("outer.rate_desired_dot", "inner.rate_desired_dot"),
        Connection("inner.torque", "plant.torque"),
    ]
    if sc["actuation"] == "force":
        conns.append(Connection("outer.thrust_vector", "plant.thrust_vector"))
    else:
        conns.append(Connection("outer.thrust", "plant.thrust"))
    timing = sc["timing"]
    system = SystemDescription(
        components={"leader": leader, "plant": plant, "outer": outer, "inner": inner},
        connections=conns,
        step=float(timing["step"]),
        scheme=timing["scheme"],
        order=list(timing["order"]),
        rates={k: int(v) for k, v in timing["rates"].items()},
    )
    try:
        return add_fault_models(sc, system)
    except BaseException:
        _terminate_all(made)
        raise


# --- the per-vehicle layout ---------------------------------------------------------------------------------
#: plant parameters with one row per follower (sliced to follower j's row in the per-vehicle layout)
PLANT_PER_VEHICLE = (
    "mass",
    "inertia",
    "initial_position",
    "initial_velocity",
    "initial_quaternion",
    "initial_angular_velocity",
)


def vehicle_name(role: str, j: int) -> str:
    """``<role>_<j>``: follower j's (1-based) component of ``role`` in the per-vehicle layout."""
    return f"{role}_{j}"


def vehicle_plant_parameters(sc: dict, j: int) -> dict[str, Any]:
    """Follower j's (1-based) plant: the fleet plant's parameters, its row of each per-vehicle array, N = 1."""
    params = plant_parameters(sc)
    params.update({k: params[k][j - 1 : j].copy() for k in PLANT_PER_VEHICLE})
    params["n_agents"] = 1
    return params


def vehicle_inner_parameters(sc: dict, j: int) -> dict[str, Any]:
    params = {**inner_shared_parameters(sc), **_gains(sc, sc["method"], "inner")}
    params["inertia"] = params["inertia"][j - 1 : j].copy()
    params["n_agents"] = 1
    return params


def vehicle_outer_parameters(sc: dict, j: int) -> dict[str, Any]:
    """The fleet outer loop's parameters (graph, offsets, gains, ...) plus ``vehicle = j``."""
    return {**outer_shared_parameters(sc), **_gains(sc, sc["method"], "outer"), "vehicle": j}


def vehicle_connections(sc: dict, j: int, sensed: list[int], pinned: bool) -> list[Connection]:
    """Follower j's wiring: own plant -> own loops, sensed plants -> outer_j, leader -> outer_j if pinned."""
    plant, outer, inner = (vehicle_name(r, j) for r in ("plant", "outer", "inner"))
    conns = [
        Connection(f"{plant}.position", f"{outer}.position"),
        Connection(f"{plant}.velocity", f"{outer}.velocity"),
        Connection(f"{plant}.quaternion", f"{outer}.quaternion"),
        Connection(f"{plant}.quaternion", f"{inner}.quaternion"),
        Connection(f"{plant}.angular_velocity", f"{inner}.angular_velocity"),
        Connection(f"{outer}.attitude_desired", f"{inner}.attitude_desired"),
        Connection(f"{outer}.rate_desired", f"{inner}.rate_desired"),
        Connection(f"{outer}.rate_desired_dot", f"{inner}.rate_desired_dot"),
        Connection(f"{inner}.torque", f"{plant}.torque"),
    ]
    if sc["actuation"] == "force":
        conns.append(Connection(f"{outer}.thrust_vector", f"{plant}.thrust_vector"))
    else:
        conns.append(Connection(f"{outer}.thrust", f"{plant}.thrust"))
    for m, i in enumerate(sensed):
        other = vehicle_name("plant", i)
        conns.append(Connection(f"{other}.position[0]", f"{outer}.neighbour_position[{m}]"))
        conns.append(Connection(f"{other}.velocity[0]", f"{outer}.neighbour_velocity[{m}]"))
    if pinned:
        for signal in ("leader_position", "leader_velocity", "leader_acceleration"):
            conns.append(Connection(f"leader.{signal}", f"{outer}.{signal}"))
    return conns


def build_per_vehicle_system(sc: dict) -> SystemDescription:
    """One plant, outer loop and inner loop per follower (N = 1 each), wired by the communication graph.

    Follower j's outer loop (:mod:`quadfleet.components.outer_vehicle`) receives its own plant's state, the
    position and velocity of the vehicles it senses (graph neighbours; everyone for all-pairs repulsion)
    and the leader only if pinned. :class:`~quadfleet.cosim.fleet_view.FleetView` components named
    ``plant``, ``outer`` and ``inner``, scheduled right after the vehicles' components, present the fleet
    arrays the runner logs. ``timing.order`` / ``timing.rates`` apply per role. The per-vehicle outer
    adapter has no FMU export: ``outer.backend`` must be native; plants, inner loops and the leader may be
    FMUs (one export of N = 1, shared by the followers).
    """
    from quadfleet.components.fleet_view import FleetView
    from quadfleet.components.outer_vehicle import sensed_vehicles
    from quadfleet.components.plant import QuadrotorPlant
    from quadfleet.errors import ScenarioError

    method = sc["method"]
    if backend_of(sc, "outer") != "native":
        raise ScenarioError(
            f"controllers.{method}.outer.backend",
            backend_of(sc, "outer"),
            'layout = "per-vehicle" runs the per-vehicle outer loops natively (they have no FMU export)',
        )
    n = len(sc["fleet"]["initial_position"])
    shared = outer_shared_parameters(sc)
    outer_cls = registry.load_class(registry.method(method).vehicle_outer)
    inner_cls = controller_classes(method)[1]
    inner_fmu = registry.method(method).inner_export
    memo: dict = {}
    made: list[Component] = []
    comps: dict[str, Component] = {}
    conns: list[Connection] = []
    try:
        comps["leader"] = make_leader(sc, memo)
        made.append(comps["leader"])
        for j in range(1, n + 1):
            plant = instantiate(
                vehicle_name("plant", j),
                QuadrotorPlant,
                "plant",
                vehicle_plant_parameters(sc, j),
                backend_of(sc, "plant"),
                memo,
            )
            made.append(plant)
            outer = outer_cls(vehicle_name("outer", j), vehicle_outer_parameters(sc, j))
            inner = instantiate(
                vehicle_name("inner", j),
                inner_cls,
                inner_fmu,
                vehicle_inner_parameters(sc, j),
                backend_of(sc, "inner"),
                memo,
            )
            made.append(inner)
            for comp in (plant, outer, inner):
                comps[comp.name] = comp
            sensed = sensed_vehicles(shared["adjacency"], j, shared["repulsion_pairs"])
            conns.extend(vehicle_connections(sc, j, sensed, bool(shared["pinning"][j - 1] > 0.0)))
    except BaseException:
        _terminate_all(made)
        raise
    order: list[str] = []
    rates: dict[str, int] = {}
    timing = sc["timing"]
    for role in timing["order"]:
        rate = int(timing["rates"][role])
        if role == "leader":
            names = ["leader"]
        else:
            members = [vehicle_name(role, j) for j in range(1, n + 1)]
            comps[role] = FleetView(role, [comps[m] for m in members])
            names = [*members, role]  # the view right after its sources, at their rate
        order.extend(names)
        rates.update(dict.fromkeys(names, rate))
    return SystemDescription(
        components=comps,
        connections=conns,
        step=float(timing["step"]),
        scheme=timing["scheme"],
        order=order,
        rates=rates,
    )


def representative(system: SystemDescription, role: str) -> Component:
    """The component whose parameters stand for ``role`` (a per-vehicle layout's first follower)."""
    comp = system.components[role]
    sources = getattr(comp, "sources", None)
    return sources[0] if sources else comp


def resolved_scenario(sc: dict, system: SystemDescription) -> dict:
    """The scenario with the active method's gain tables filled in from the instantiated components."""
    out = {k: v for k, v in sc.items()}
    ctrl = {m: {loop: dict(g) for loop, g in t.items()} for m, t in sc.get("controllers", {}).items()}
    shared = {"outer": {*outer_shared_parameters(sc), "vehicle"}, "inner": set(inner_shared_parameters(sc))}
    for loop in ("outer", "inner"):
        comp = representative(system, loop)
        table = ctrl.setdefault(sc["method"], {}).setdefault(loop, {})
        for key, value in comp.params.items():
            if key not in shared[loop]:
                table[key] = plain_value(value)
    out["controllers"] = ctrl
    return out


def internals(comp: Component, role: str) -> list[str]:
    """Outputs of a controller that no other component reads: the method's internals."""
    return [v.name for v in comp.variables if v.causality == "output" and v.name not in EXCHANGED.get(role, ())]
