"""System builder: a validated scenario -> components (native or FMU), connections and schedule.

This is the only place that knows how scenario fields map to component parameters, and which outputs
feed which inputs. The wiring is the co-simulation port contract of docs/architecture.md.
"""

from __future__ import annotations

import importlib
from typing import Any

import numpy as np

from quadfleet.components.interface import Component
from quadfleet.cosim.system import Connection, SystemDescription
from quadfleet.scenarios.schema import adjacency_matrix, pinning_vector

# method -> (outer class path, inner class path)
METHOD_CLASSES = {
    "aftntsc": ("quadfleet.components.outer_aftntsc:OuterAftntsc", "quadfleet.components.inner_aftntsc:InnerAftntsc"),
    "ccfc": ("quadfleet.components.ccfc:OuterCcfc", "quadfleet.components.ccfc:InnerPd"),
    "ftc": ("quadfleet.components.ftc:OuterFtc", "quadfleet.components.ftc:InnerFtc"),
}

# outputs of the controllers that are exchanged with other components; every other output is an internal
EXCHANGED = {
    "outer": ("thrust_vector", "thrust", "attitude_desired", "rate_desired", "rate_desired_dot"),
    "inner": ("torque",),
}


def load_class(path: str) -> type[Component]:
    module, name = path.split(":")
    return getattr(importlib.import_module(module), name)


def controller_classes(method: str) -> tuple[type[Component], type[Component]]:
    outer, inner = METHOD_CLASSES[method]
    return load_class(outer), load_class(inner)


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
    }


def inner_shared_parameters(sc: dict) -> dict[str, Any]:
    fleet = sc["fleet"]
    return {"n_agents": len(fleet["initial_position"]), "inertia": np.array(fleet["inertia"], dtype=float)}


def _gains(sc: dict, method: str, loop: str) -> dict[str, Any]:
    return dict(sc.get("controllers", {}).get(method, {}).get(loop, {}))


def _plain(value: Any) -> Any:
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    return value


def make_controllers(sc: dict) -> tuple[Component, Component]:
    """Instantiate the active method's outer and inner loop (gain errors name ``outer.<gain>``)."""
    outer_cls, inner_cls = controller_classes(sc["method"])
    outer = outer_cls("outer", {**outer_shared_parameters(sc), **_gains(sc, sc["method"], "outer")})
    inner = inner_cls("inner", {**inner_shared_parameters(sc), **_gains(sc, sc["method"], "inner")})
    return outer, inner


def make_plant(sc: dict) -> Component:
    backend = sc["plant"]["backend"]
    if backend == "native":
        from quadfleet.components.plant import QuadrotorPlant

        return QuadrotorPlant("plant", plant_parameters(sc))
    from quadfleet.cosim.fmu_component import FmuComponent
    from quadfleet.errors import ScenarioError
    from quadfleet.fmus.build import build_fmu

    params = plant_parameters(sc)
    version = 3 if backend == "fmu3" else 2
    export = {"fmi_version": version, "n_agents": params["n_agents"], "actuation": sc["actuation"]}
    try:  # one cached FMU per fleet size and actuation, whatever the other values
        fmu_path = build_fmu("plant", **export)
    except ScenarioError:  # the component's defaults do not fit this fleet size: export with the scenario's
        fmu_path = build_fmu("plant", **export, parameters=params)
    return FmuComponent("plant", fmu_path, params)


def build_system(sc: dict) -> SystemDescription:
    """Components and connections for a validated scenario."""
    from quadfleet.components.leader import LeaderReference

    leader = LeaderReference("leader", leader_parameters(sc))
    plant = make_plant(sc)
    outer, inner = make_controllers(sc)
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
    return SystemDescription(
        components={"leader": leader, "plant": plant, "outer": outer, "inner": inner},
        connections=conns,
        step=float(timing["step"]),
        scheme=timing["scheme"],
        order=list(timing["order"]),
        rates={k: int(v) for k, v in timing["rates"].items()},
    )


def resolved_scenario(sc: dict, system: SystemDescription) -> dict:
    """The scenario with the active method's gain tables filled in from the instantiated components."""
    out = {k: v for k, v in sc.items()}
    ctrl = {m: {loop: dict(g) for loop, g in t.items()} for m, t in sc.get("controllers", {}).items()}
    shared = {"outer": set(outer_shared_parameters(sc)), "inner": set(inner_shared_parameters(sc))}
    for loop in ("outer", "inner"):
        comp = system.components[loop]
        table = ctrl.setdefault(sc["method"], {}).setdefault(loop, {})
        for key, value in comp.params.items():
            if key not in shared[loop]:
                table[key] = _plain(value)
    out["controllers"] = ctrl
    return out


def internals(comp: Component, role: str) -> list[str]:
    """Outputs of a controller that no other component reads: the method's internals."""
    return [v.name for v in comp.variables if v.causality == "output" and v.name not in EXCHANGED.get(role, ())]
