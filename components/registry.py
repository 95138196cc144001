"""The one registry of control methods and exportable components.

A method is an outer (formation) loop and an inner (attitude) loop with the ports of docs/architecture.md,
plus the per-vehicle form of its outer loop. The system builder, the scenario schema (method names and
their gain tables), the FMU export and the command line read this table; a new method is a new entry
here and its component modules.

Classes are named by ``"module:Class"`` and imported on first use, so that reading the table costs no
import of the laws (``quadfleet --help`` and the analysis stay fast).
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass

from quadfleet.errors import ScenarioError


@dataclass(frozen=True)
class Method:
    """One control method: its components and their FMU export names."""

    name: str  # the scenario's ``method``
    title: str  # as tables and figures name it
    description: str
    outer: str  # "module:Class" of the fleet outer loop
    inner: str  # of the inner loop
    vehicle_outer: str  # of the per-vehicle outer loop (layout "per-vehicle")
    outer_export: str  # FMU export name of the outer loop
    inner_export: str  # of the inner loop


_C = "quadfleet.components"
METHODS: dict[str, Method] = {
    m.name: m
    for m in (
        Method(
            "aftntsc", "AFTNTSC", "adaptive fixed-time nonsingular terminal sliding mode (the paper's controller)",
            f"{_C}.outer_aftntsc:OuterAftntsc", f"{_C}.inner_aftntsc:InnerAftntsc",
            f"{_C}.outer_vehicle:VehicleOuterAftntsc", "outer_aftntsc", "inner_aftntsc",
        ),
        Method(
            "ccfc", "CCFC", "consensus formation control with a quaternion PD attitude loop (baseline)",
            f"{_C}.outer_ccfc:OuterCcfc", f"{_C}.inner_pd:InnerPd",
            f"{_C}.outer_vehicle:VehicleOuterCcfc", "outer_ccfc", "inner_pd",
        ),
        Method(
            "ftc", "FTC", "nonsingular terminal sliding mode with a homogeneous attitude loop (baseline)",
            f"{_C}.outer_ftc:OuterFtc", f"{_C}.inner_ftc:InnerFtc",
            f"{_C}.outer_vehicle:VehicleOuterFtc", "outer_ftc", "inner_ftc",
        ),
    )
}  # fmt: skip

#: every component that can be exported as an FMU: name -> "module:Class"
COMPONENTS: dict[str, str] = {
    "plant": f"{_C}.plant:QuadrotorPlant",
    "leader": f"{_C}.leader:LeaderReference",
    **{m.outer_export: m.outer for m in METHODS.values()},
    **{m.inner_export: m.inner for m in METHODS.values()},
}


def method(name: str, field: str = "method") -> Method:
    """The method called ``name``; a ScenarioError naming ``field`` for anything else."""
    try:
        return METHODS[name]
    except (KeyError, TypeError):
        raise ScenarioError(field, name, f"unknown method (methods: {', '.join(METHODS)})") from None


def load_class(path: str) -> type:
    """The class named ``"module:Class"``."""
    module, name = path.split(":")
    return getattr(importlib.import_module(module), name)


def component_class(name: str) -> type:
    """The class of the exportable component ``name`` (a ScenarioError for an unknown name)."""
    if name not in COMPONENTS:
        raise ScenarioError("component", name, f"must be one of {', '.join(COMPONENTS)}")
    return load_class(COMPONENTS[name])


def role_of(component: str) -> str:
    """The system role (instance name) an exportable component plays: plant, leader, outer or inner."""
    return component.split("_", 1)[0]
