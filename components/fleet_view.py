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
``exit_initialization_mode`` and on every ``do_step`` (a copy of every source row).
"""

from __future__ import annotations

from typing import Any, NamedTuple

import numpy as np

from quadfleet.components import dispatch
from quadfleet.components.interface import Component, Variable, _port_buffers
from quadfleet.components.kernel import COMPILED, Views, copy_views, law, views


class Nothing(NamedTuple):
    pass


class FleetViewWork(NamedTuple):
    destinations: Views  # 1-D float64 views of the stacked outputs' rows
    sources: Views  # the sources' output rows, as 1-D float64 views (int64 as their bits)


class FleetViewData(NamedTuple):
    params: Nothing
    state: Nothing
    inputs: Nothing
    outputs: Nothing
    work: FleetViewWork


@law
def refresh(d: FleetViewData, t: float, h: float) -> int:
    """Copy every source row into the stacked outputs."""
    w = d.work
    for i in range(w.sources.size.shape[0]):
        copy_views(w.destinations, i, w.sources, i)
    return 0


@law
def refresh_at_start(d: FleetViewData, t0: float) -> int:
    return refresh(d, t0, 0.0)


dispatch.register(FleetViewData, refresh_at_start, refresh)


def _words(a: np.ndarray) -> np.ndarray:
    return a.reshape(-1).view(np.float64)


class FleetView(Component):
    """Stacked outputs of ``sources`` (components with the same variable table), as one fleet component.

    ``FleetView(name, sources)``: ``name`` is the role (``plant``, ``outer``, ``inner``); the sources are
    the per-vehicle components in follower order. ``params`` holds the first source's parameters (for the
    resolved scenario's gain tables); ``sources`` the components themselves.
    """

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
        for v in first.variables:
            if v.causality != "output":
                continue
            parts = [src.outputs[v.name] for src in self.sources]
            shapes = {p.shape[1:] for p in parts}
            if len(shapes) != 1 or not v.shape or np.dtype(v.dtype).itemsize != 8:
                raise ValueError(f"FleetView {name}: output {v.name} differs in shape between the sources")
            shape = (sum(p.shape[0] for p in parts), *v.shape[1:])
            variables.append(Variable(v.name, "output", v.variability, shape, v.unit, None, v.description, v.dtype))
        self.variables = tuple(variables)
        self._by_name = {v.name: v for v in self.variables}
        self.inputs: dict[str, np.ndarray] = {}
        self.outputs = _port_buffers(list(self.variables))
        destinations, rows = [], []
        for v in self.variables:
            at = 0
            for src in self.sources:
                part = src.outputs[v.name]
                destinations.append(_words(self.outputs[v.name][at : at + part.shape[0]]))
                if not part.flags.c_contiguous:
                    raise ValueError(f"FleetView {name}: output {v.name} of {src.name} is not contiguous")
                rows.append(_words(part))
                at += part.shape[0]
        self._rows = (destinations, rows)  # the memory the kernel data's tables address
        self.time = 0.0
        self._phase = "instantiated"
        self.kernel_data = FleetViewData(Nothing(), Nothing(), Nothing(), Nothing(),
                                         FleetViewWork(views(destinations, python=not COMPILED),
                                                       views(rows, python=not COMPILED)))  # fmt: skip
        self._kernel_fns = dispatch.kernels_of(self.kernel_data)
        self._entry = None

    def _declare(self) -> list[Variable]:  # pragma: no cover - the table is built in __init__
        return list(self.variables)
