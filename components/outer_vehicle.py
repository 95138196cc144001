"""One follower's outer loop for the per-vehicle layout: the fleet-wide law, fed only what follower j knows.

The fleet-wide outer loops (:class:`~quadfleet.components.outer_aftntsc.OuterAftntsc`,
:class:`~quadfleet.components.ccfc.OuterCcfc`, :class:`~quadfleet.components.ftc.OuterFtc`) compute every
follower's command from fleet arrays, but follower j's row is meant to use only (the information pattern of
the paper):

- its own position, velocity and attitude;
- the positions and velocities of its graph neighbours (``a_ji > 0``: the local formation errors and
  the connectivity barrier);
- the leader's p0, v0, v̇0 if it is pinned (``b_j > 0``);
- for ``repulsion_pairs = "all"`` (sensing-based repulsion) the positions and velocities of every other
  vehicle.

:class:`VehicleOuter` is a thin adapter with exactly that information as inputs: ``position``,
``velocity`` (1, 3) and ``quaternion`` (1, 4) of follower j; ``neighbour_position`` /
``neighbour_velocity`` (M, 3) of the M vehicles :func:`sensed_vehicles` lists (ascending); the three
leader inputs only when j is pinned. It scatters them into the fleet-sized inputs of a private instance
of the fleet-wide class (same parameters), steps it, and publishes row j of every output as (1, ...)
arrays. The math therefore lives once, in the fleet-wide class. The rows of vehicles j does not sense
hold fixed placeholders (the inputs' start values: origin, hover attitude; the leader at rest at the
origin for an unpinned j), so if the law read anything outside the pattern, the per-vehicle layout would
differ from the fleet layout, which ``tests/test_layout.py`` checks.

Numerics: for a pinned follower, row j is computed by the same operations on the same doubles as in the
fleet-wide instance. An unpinned follower does not receive p0, so its local errors
``sum_i a_ji (xi_j - xi_i)`` with ``xi = p - p0 - D`` are rounded with the placeholder p0 instead of the
true one: the same value up to rounding (differences of a few ulp, about 1e-15 m).
"""

from __future__ import annotations

from typing import Any, ClassVar, NamedTuple

import numpy as np

from quadfleet.components import dispatch
from quadfleet.components.interface import Component, ParameterSpec, Variable
from quadfleet.components.kernel import law
from quadfleet.components.outer_aftntsc import OuterAftntsc
from quadfleet.components.outer_ccfc import OuterCcfc
from quadfleet.components.outer_ftc import OuterFtc
from quadfleet.errors import ScenarioError

LEADER_INPUTS = ("leader_position", "leader_velocity", "leader_acceleration")
OWN_INPUTS = ("position", "velocity", "quaternion")
#: fleet input -> the adapter input that carries the sensed vehicles' rows of it
SENSED_INPUTS = {"position": "neighbour_position", "velocity": "neighbour_velocity"}
#: the fleet loops' optional link-state inputs. Not exposed here: the fault models are wired in the fleet
#: layout only, so the private fleet instance keeps their start value 1 (the fixed graph)
LINK_INPUTS = ("link_active", "leader_link_active")

VEHICLE_PARAMETER = ParameterSpec(
    "vehicle", 1, "1", "follower j whose outer loop this is (1-based)", kind="int", minimum=1
)


def sensed_vehicles(adjacency: np.ndarray, vehicle: int, repulsion_pairs: str) -> list[int]:
    """The other vehicles (1-based, ascending) whose position and velocity follower ``vehicle`` receives.

    Its graph neighbours (``a_ji > 0``), or every other vehicle for all-pairs (sensing-based) repulsion.
    """
    n = len(adjacency)
    j = vehicle - 1
    if repulsion_pairs == "all":
        return [i + 1 for i in range(n) if i != j]
    return [int(i) + 1 for i in np.flatnonzero(np.asarray(adjacency)[j] > 0.0) if i != j]


class VehicleParams(NamedTuple):
    sensed: np.ndarray  # int64 (M,) 0-based rows of the sensed vehicles


class VehicleInputs(NamedTuple):
    neighbour_position: np.ndarray  # (M, 3) ((0, 3) when nobody is sensed)
    neighbour_velocity: np.ndarray


class VehicleWork(NamedTuple):
    fleet: Any  # the private fleet-wide instance's kernel data (computing row j only)


class VehicleState(NamedTuple):
    fleet: Any  # its state


class Nothing(NamedTuple):
    pass


class VehicleData(NamedTuple):
    params: VehicleParams
    state: VehicleState
    inputs: VehicleInputs
    outputs: Nothing
    work: VehicleWork


@law
def scatter_sensed(d: VehicleData) -> None:
    """The sensed vehicles' positions and velocities into their rows of the fleet instance's inputs."""
    fin = d.work.fleet.inputs
    for m in range(d.params.sensed.shape[0]):
        i = d.params.sensed[m]
        for c in range(3):
            fin.position[i, c] = d.inputs.neighbour_position[m, c]
            fin.velocity[i, c] = d.inputs.neighbour_velocity[m, c]


@law
def vehicle_initialize(d: VehicleData, t0: float) -> int:
    scatter_sensed(d)
    return dispatch.initialize(d.work.fleet, t0)


@law
def vehicle_step(d: VehicleData, t: float, h: float) -> int:
    scatter_sensed(d)
    return dispatch.step(d.work.fleet, t, h)


dispatch.register(VehicleData, vehicle_initialize, vehicle_step)


class VehicleOuter(Component):
    """Outer loop of follower ``vehicle`` over the fleet-wide law ``FLEET_CLASS`` (see the module docstring).

    Parameters: every parameter of ``FLEET_CLASS`` (fleet-sized, as for the fleet layout) plus ``vehicle``.
    Inputs: ``position``, ``velocity`` (1, 3), ``quaternion`` (1, 4); ``neighbour_position``,
    ``neighbour_velocity`` (M, 3) for :func:`sensed_vehicles` (absent if M = 0); ``leader_position``,
    ``leader_velocity``, ``leader_acceleration`` (3,) only if the follower is pinned. Outputs: those of
    ``FLEET_CLASS``, row j, shape (1, ...).

    The private instance computes row j only; the follower's own inputs and its outputs are views of row j
    of the instance's ports (no copies), the leader inputs its leader ports, and the kernel copies the
    sensed vehicles' rows in before each step.
    """

    FLEET_CLASS: ClassVar[type[Component]] = OuterAftntsc
    KIND = "outer"
    FEEDTHROUGH = True
    OUTPUTS_AT = "start"
    PARAMETERS = OuterAftntsc.PARAMETERS + (VEHICLE_PARAMETER,)

    def _validate_parameters(self) -> None:
        n, j = self.params["n_agents"], self.params["vehicle"]
        if j > n:
            raise ScenarioError(f"{self.name}.vehicle", j, f"must be <= n_agents = {n}")
        # the fleet-wide instance validates everything else, naming <name>.<field>; it computes row j only
        fleet = self.FLEET_CLASS.__new__(self.FLEET_CLASS)
        fleet.rows = (j - 1, j)
        fleet.__init__(self.name, {k: v for k, v in self.params.items() if k != "vehicle"})
        self._fleet = fleet

    def _declare(self) -> list[Variable]:
        fleet = self._fleet
        p = fleet.params
        j = self.params["vehicle"] - 1
        self._row = j
        self._sensed = np.array(sensed_vehicles(p["adjacency"], j + 1, p["repulsion_pairs"]), dtype=np.int64) - 1
        self._pinned = bool(p["pinning"][j] > 0.0)
        variables = []
        for v in fleet.variables:
            if v.causality == "input":
                if v.name in LEADER_INPUTS and not self._pinned:
                    continue
                if v.name in LINK_INPUTS:
                    continue
                if v.name in OWN_INPUTS:
                    variables.append(_row_variable(v, j, "follower j's own"))
                    if v.name in SENSED_INPUTS and len(self._sensed):
                        variables.append(_sensed_variable(v, SENSED_INPUTS[v.name], len(self._sensed)))
                    continue
                if v.name not in LEADER_INPUTS:
                    raise TypeError(f"{self.FLEET_CLASS.__name__} input {v.name} has no per-vehicle mapping")
                variables.append(v)
            elif v.causality == "output":
                if not v.shape or v.shape[0] != p["n_agents"]:
                    raise TypeError(f"{self.FLEET_CLASS.__name__} output {v.name} is not per follower")
                variables.append(_row_variable(v, j, "follower j's"))
        return variables

    def _build(self) -> VehicleData:
        fleet, j = self._fleet, self._row
        fin, fout = fleet.inputs, fleet.outputs
        for name in list(self.inputs):  # the own and leader inputs are the instance's rows / ports
            if name in OWN_INPUTS:
                fin[name][j] = self.inputs[name][0]
                self.inputs[name] = fin[name][j : j + 1]
            elif name in LEADER_INPUTS:
                fin[name][...] = self.inputs[name]
                self.inputs[name] = fin[name]
        for name in list(self.outputs):
            self.outputs[name] = fout[name][j : j + 1]
        empty = np.zeros((0, 3))
        inputs = VehicleInputs(
            self.inputs.get("neighbour_position", empty), self.inputs.get("neighbour_velocity", empty)
        )
        data = fleet.kernel_data
        return VehicleData(VehicleParams(self._sensed), VehicleState(data.state), inputs, Nothing(), VehicleWork(data))

    def _failure(self, status: int, t: float, h: float) -> Exception:
        return self._fleet.failure(status, t, h)


def _row_variable(v: Variable, j: int, what: str) -> Variable:
    start = None if v.start is None else np.broadcast_to(np.asarray(v.start), v.shape)[j : j + 1].copy()
    return Variable(
        v.name,
        v.causality,
        v.variability,
        (1, *v.shape[1:]),
        v.unit,
        start,
        f"{what} {v.description}",
        v.dtype,
        v.required,
    )


def _sensed_variable(v: Variable, name: str, m: int) -> Variable:
    return Variable(
        name,
        "input",
        v.variability,
        (m, *v.shape[1:]),
        v.unit,
        0.0,
        f"sensed vehicles' {v.description} (ascending vehicle number)",
        v.dtype,
    )


class VehicleOuterAftntsc(VehicleOuter):
    """Follower ``vehicle``'s AFTNTSC outer loop (:class:`OuterAftntsc`, row j)."""

    FLEET_CLASS = OuterAftntsc
    PARAMETERS = OuterAftntsc.PARAMETERS + (VEHICLE_PARAMETER,)


class VehicleOuterCcfc(VehicleOuter):
    """Follower ``vehicle``'s CCFC outer loop (:class:`OuterCcfc`, row j)."""

    FLEET_CLASS = OuterCcfc
    PARAMETERS = OuterCcfc.PARAMETERS + (VEHICLE_PARAMETER,)


class VehicleOuterFtc(VehicleOuter):
    """Follower ``vehicle``'s FTC outer loop (:class:`OuterFtc`, row j)."""

    FLEET_CLASS = OuterFtc
    PARAMETERS = OuterFtc.PARAMETERS + (VEHICLE_PARAMETER,)
