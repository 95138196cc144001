"""A fleet-level, read-only view of per-vehicle components, so the per-vehicle layout logs like the fleet one.

In the per-vehicle layout (``layout = "per-vehicle"``, ``cosim.builder``) follower j has its own plant,
outer loop and inner loop (``plant_<j>``, ``outer_<j>``, ``inner_<j>``, N = 1 each). The runner and the
log (``/signals/plant``, ``/signals/outer``, ``/vehicles/<j>/outer``, the safety monitor, the 3D scene)
address fleet components by role name with (N, ...) arrays. A :class:`FleetView` named after the role
presents the per-vehicle components' outputs stacked along the first axis, with their variable table
(names, units, dtypes, descriptions), ``KIND``, ``FEEDTHROUGH`` and ``OUTPUTS_AT``.

It is not a model component: it has no inputs and no parameters, and it reads its sources' outputs
directly (not through connections), because it must show them exactly as they are after the sources
stepped, under Gauss-Seidel and Jacobi alike (a Jacobi input would be one communication step old). The
builder schedules it right after its sources, at their rate; it refreshes on
``exit_initialization_mode`` and on every ``do_step`` (one ``np.concatenate`` per output).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from quadfleet.components.interface import Component, Variable


class FleetView(Component):
    """Stacked outputs of ``sources`` (components with the same variable table), as one fleet component.

    ``FleetView(name, sources)``: ``name`` is the role (``plant``, ``outer``, ``inner``); the sources are
    the per-vehicle components in follower order. ``params`` holds the first source's parameters (for the
    resolved scenario's gain tables); ``sources`` the components themselves.
    """

    STATE = ()

    def __init__(self, name: str, sources: list[Component]):  # noqa: D107 - no parameters to validate
        if not sources:
            raise ValueError("a FleetView needs at least one source component")
        first = sources[0]
        self.name = name
        self.sources = list(sources)
        self.params: dict[str, Any] = dict(getattr(first, "params", {}))
        self.KIND = getattr(first, "KIND", "component")
        self.FEEDTHROUGH = getattr(first, "FEEDTHROUGH", True)
        self.OUTPUTS_AT = getattr(first, "OUTPUTS_AT", "start")
        variables = []
        self.outputs: dict[str, np.ndarray] = {}
        self._gathers: list[tuple[np.ndarray, list[np.ndarray]]] = []
        for v in first.variables:
            if v.causality != "output":
                continue
            parts = [src.outputs[v.name] for src in self.sources]
            shapes = {p.shape[1:] for p in parts}
            if len(shapes) != 1 or not v.shape:
                raise ValueError(f"FleetView {name}: output {v.name} differs in shape between the sources")
            shape = (sum(p.shape[0] for p in parts), *v.shape[1:])
            variables.append(Variable(v.name, "output", v.variability, shape, v.unit, None, v.description, v.dtype))
            buf = np.concatenate(parts, axis=0)
            self.outputs[v.name] = buf
            self._gathers.append((buf, parts))
        self.variables = tuple(variables)
        self._by_name = {v.name: v for v in self.variables}
        self.inputs: dict[str, np.ndarray] = {}
        self.time = 0.0
        self._phase = "instantiated"

    def _declare(self) -> list[Variable]:  # pragma: no cover - the table is built in __init__
        return list(self.variables)

    def refresh(self) -> None:
        """Copy every source's current outputs into the stacked arrays."""
        for buf, parts in self._gathers:
            np.concatenate(parts, axis=0, out=buf)

    def _initialize(self, t0: float) -> None:
        self.refresh()

    def _step(self, t: float, h: float) -> None:
        self.refresh()
