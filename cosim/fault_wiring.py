"""Insert the fault models of ``[faults.*]`` between the plant and the controllers (docs/faults.md).

* ``[faults.sensing]`` -> a :class:`SensorModel` named ``sensor``: the plant's outputs feed its
  ``true_*`` inputs and the controllers read its measured outputs instead of the plant's. It steps
  right before the first controller in the Gauss-Seidel order, so the controllers see the measurement
  of the same communication point (plus the configured delay).
* ``[faults.actuation]`` -> an :class:`ActuatorModel` named ``actuators``: the controllers' commands
  feed its ``commanded_*`` inputs and the plant is driven by its applied outputs. It steps right before
  the plant.
* ``[faults.links]`` -> a :class:`LinkNetwork` named ``links`` whose ``link_active`` /
  ``leader_link_active`` outputs feed the outer loop's optional inputs of the same names. The table's
  ``on_failure`` ("drop" | "hold", not a ``LinkNetwork`` parameter) is what a failed link means to the
  receiver, a property of the receiving controller: it becomes the outer loop's ``on_link_failure``
  (drop the neighbour, the active graph ``a_ji(t) = a_ji link_ji(t)``; or hold its last delivered value,
  docs/faults.md). It is the scenario's one switch for this: an outer gain table's ``on_link_failure``
  that disagrees with it is a ScenarioError.

A model whose table is absent, or whose every setting is "off", is not built at all, so a scenario
without faults runs exactly the system it ran before. Each model's seed is derived from the scenario
seed (``SeedSequence([seed, k])``), so models draw independent, reproducible streams.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from quadfleet.components.interface import Component
from quadfleet.cosim.system import Connection, SystemDescription
from quadfleet.errors import ScenarioError
from quadfleet.scenarios.schema import adjacency_matrix, pinning_vector
from quadfleet.seeds import seed_stream

SENSED = ("position", "velocity", "quaternion", "angular_velocity")
SEED_STREAM = {"sensing": 1, "links": 2}


def derived_seed(seed: int, model: str) -> int:
    """An independent 63-bit seed for one fault model from the scenario seed."""
    return seed_stream(seed, SEED_STREAM[model])


def _is_off(table: dict, defaults: dict[str, Any]) -> bool:
    """True when every given setting equals the component's 'off' default."""
    for key, value in table.items():
        if key not in defaults:
            return False  # let the component report the unknown key
        if not np.array_equal(np.asarray(value, dtype=object), np.asarray(defaults[key], dtype=object)):
            return False
    return True


def _instantiate(cls: type[Component], name: str, field: str, params: dict) -> Component:
    """Build a fault component; re-label its parameter errors with the scenario field ``faults.<model>``."""
    try:
        return cls(name, params)
    except ScenarioError as exc:
        key = exc.field.split(".", 1)[1] if "." in exc.field else exc.field
        raise ScenarioError(f"faults.{field}.{key}", exc.value, exc.reason) from None


def with_link_failure_mode(outer: Component, mode: str) -> Component:
    """``outer`` with ``on_link_failure = mode`` (``faults.links.on_failure``): itself if it has it already,
    else a new instance with the same parameters (native class or the same FMU), the old one terminated."""
    field = "faults.links.on_failure"
    if "on_link_failure" not in outer.params:
        raise ScenarioError(field, mode, f"the outer loop {outer.name} has no on_link_failure parameter")
    if outer.params["on_link_failure"] == mode:
        return outer
    params = {**outer.params, "on_link_failure": mode}
    fmu = getattr(outer, "fmu_path", None)
    try:
        if fmu is None:
            new = type(outer)(outer.name, params)
        else:
            from quadfleet.cosim.fmu_component import FmuComponent

            new = FmuComponent(outer.name, fmu, params)
    except ScenarioError as exc:
        if exc.field == f"{outer.name}.on_link_failure":
            raise ScenarioError(field, exc.value, exc.reason) from None
        raise
    outer.terminate()
    return new


def _insert_before(order: list[str], new: str, anchors: tuple[str, ...]) -> list[str]:
    pos = min(order.index(a) for a in anchors if a in order)
    return order[:pos] + [new] + order[pos:]


def active_fault_models(sc: dict) -> list[str]:
    """The ``[faults.*]`` models whose settings are not all "off" (those the builder inserts)."""
    from quadfleet.components.actuators import ActuatorModel
    from quadfleet.components.links import LinkNetwork
    from quadfleet.components.sensing import SensorModel

    structural = {"n_agents", "seed", "actuation", "adjacency", "pinning"}
    classes = {"sensing": SensorModel, "actuation": ActuatorModel, "links": LinkNetwork}
    active = []
    for model, table in (sc.get("faults") or {}).items():
        defaults = {p.name: p.default for p in classes[model].PARAMETERS if p.name not in structural}
        table = {k: v for k, v in (table or {}).items() if (model, k) != ("links", "on_failure")}  # outer's
        if table and not _is_off(table, defaults):
            active.append(model)
    return active


def add_fault_models(sc: dict, system: SystemDescription) -> SystemDescription:
    """Return ``system`` with the configured fault models inserted (unchanged when none is on)."""
    faults = sc.get("faults") or {}
    comps = dict(system.components)
    conns = list(system.connections)
    order = list(system.order)
    rates = dict(system.rates)
    n = len(sc["fleet"]["initial_position"])

    sensing = dict(faults.get("sensing") or {})
    if sensing:
        from quadfleet.components.sensing import SensorModel

        defaults = {p.name: p.default for p in SensorModel.PARAMETERS if p.name not in ("n_agents", "seed")}
        if not _is_off(sensing, defaults):
            params = {"n_agents": n, "seed": derived_seed(sc["seed"], "sensing"), **sensing}
            comps["sensor"] = _instantiate(SensorModel, "sensor", "sensing", params)
            rewired = []
            for c in conns:
                src_comp, src_var = c.source.split(".", 1)
                base = src_var.split("[", 1)[0]
                if src_comp == "plant" and base in SENSED and c.target.split(".", 1)[0] in ("outer", "inner"):
                    rewired.append(Connection(f"sensor.{src_var}", c.target))
                else:
                    rewired.append(c)
            conns = rewired + [Connection(f"plant.{v}", f"sensor.true_{v}") for v in SENSED]
            order = _insert_before(order, "sensor", ("outer", "inner"))
            rates["sensor"] = 1

    actuation = dict(faults.get("actuation") or {})
    if actuation:
        from quadfleet.components.actuators import ActuatorModel

        defaults = {p.name: p.default for p in ActuatorModel.PARAMETERS if p.name not in ("n_agents", "actuation")}
        if not _is_off(actuation, defaults):
            params = {"n_agents": n, "actuation": sc["actuation"], **actuation}
            comps["actuators"] = _instantiate(ActuatorModel, "actuators", "actuation", params)
            thrust = "thrust_vector" if sc["actuation"] == "force" else "thrust"
            rewired = []
            for c in conns:
                if c.target in (f"plant.{thrust}", "plant.torque"):
                    var = c.target.split(".", 1)[1]
                    rewired.append(Connection(c.source, f"actuators.commanded_{var}"))
                    rewired.append(Connection(f"actuators.{var}", c.target))
                else:
                    rewired.append(c)
            conns = rewired
            order = _insert_before(order, "actuators", ("plant",))
            rates["actuators"] = 1

    links = dict(faults.get("links") or {})
    on_failure = links.pop("on_failure", None)  # the receivers' semantics: an outer-loop parameter
    if links:
        from quadfleet.components.links import LinkNetwork

        defaults = {
            p.name: p.default
            for p in LinkNetwork.PARAMETERS
            if p.name not in ("n_agents", "adjacency", "pinning", "seed")
        }
        if not _is_off(links, defaults):
            outer = comps["outer"]
            if "link_active" not in outer.inputs:
                raise ScenarioError("faults.links", links, f"the {sc['method']} outer loop has no link_active input")
            params = {
                "n_agents": n,
                "adjacency": adjacency_matrix(n, sc["graph"]["edges"]),
                "pinning": pinning_vector(n, sc["graph"]["pinned"]),
                "seed": derived_seed(sc["seed"], "links"),
                **links,
            }
            comps["links"] = _instantiate(LinkNetwork, "links", "links", params)
            conns = [c for c in conns if c.target not in ("outer.link_active", "outer.leader_link_active")]
            conns += [
                Connection("links.link_active", "outer.link_active"),
                Connection("links.leader_link_active", "outer.leader_link_active"),
            ]
            order = order + ["links"]
            rates["links"] = 1
    if on_failure is not None:
        method = sc.get("method", "")
        table = ((sc.get("controllers") or {}).get(method) or {}).get("outer") or {}
        if "on_link_failure" in table and table["on_link_failure"] != on_failure:
            raise ScenarioError(
                f"controllers.{method}.outer.on_link_failure",
                table["on_link_failure"],
                f"conflicts with faults.links.on_failure = {on_failure!r}: set faults.links.on_failure instead",
            )
        comps["outer"] = with_link_failure_mode(comps["outer"], on_failure)

    return SystemDescription(comps, conns, system.step, system.scheme, order, rates)
