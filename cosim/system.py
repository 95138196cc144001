"""System description: components, connections (with array slices), schedule; checked before running.

A connection reads ``"comp.output"`` or ``"comp.output[index]"`` and writes ``"comp.input"`` or
``"comp.input[index]"``, where ``index`` is a numpy basic index of integers and slices
(``[0]``, ``[0:3]``, ``[:, 2]``, ``[1, 0:3]``). :func:`check_system` rejects unknown components or
variables, wrong causalities, shape and unit mismatches, inputs written twice, and inputs (or parts of
inputs) that nothing writes, each with a message naming the connection.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field

import numpy as np

from quadfleet.components.interface import Component
from quadfleet.errors import ConnectionError_

_ENDPOINT = re.compile(r"^\s*([A-Za-z_][\w-]*)\.([A-Za-z_]\w*)\s*(\[(.*)\])?\s*$")


@dataclass(frozen=True)
class Endpoint:
    component: str
    variable: str
    index: tuple = ()
    text: str = ""


@dataclass(frozen=True)
class Connection:
    """``source`` output (or slice) feeds ``target`` input (or slice)."""

    source: str
    target: str


@dataclass
class SystemDescription:
    """What the master runs: components by name, connections, and the schedule."""

    components: dict[str, Component]
    connections: list[Connection]
    step: float
    scheme: str = "gauss-seidel"  # or "jacobi"
    order: list[str] = field(default_factory=list)  # Gauss-Seidel order; also the Jacobi call order
    rates: dict[str, int] = field(default_factory=dict)  # step every k-th communication point


def _parse_index(text: str, where: str) -> tuple:
    parts = []
    for raw in text.split(","):
        raw = raw.strip()
        if re.fullmatch(r"-?\d+", raw):
            parts.append(int(raw))
        elif re.fullmatch(r"(-?\d+)?:(-?\d+)?(:(-?\d+)?)?", raw):
            bits = [int(b) if b not in ("", None) else None for b in (raw.split(":") + [""])[:3]]
            parts.append(slice(*bits))
        else:
            raise ConnectionError_(f"{where}: bad index '[{text}]' (use integers and slices like 0:3)")
    return tuple(parts)


def parse_endpoint(text: str) -> Endpoint:
    m = _ENDPOINT.match(text)
    if not m:
        raise ConnectionError_(f"bad connection endpoint '{text}' (expected component.variable[index])")
    index = _parse_index(m.group(4), text) if m.group(3) else ()
    return Endpoint(m.group(1), m.group(2), index, text.strip())


def _view_shape(shape: tuple[int, ...], index: tuple, where: str) -> tuple[int, ...]:
    try:
        return np.empty(shape)[index].shape
    except IndexError as exc:
        raise ConnectionError_(f"{where}: index out of range for shape {shape} ({exc})") from None


def check_system(system: SystemDescription) -> list[tuple[Endpoint, Endpoint]]:
    """Validate the description; return the parsed (source, target) endpoint pairs."""
    comps = system.components
    if system.step <= 0 or not np.isfinite(system.step):
        raise ConnectionError_(f"communication step must be > 0, got {system.step}")
    if system.scheme not in ("gauss-seidel", "jacobi"):
        raise ConnectionError_(f"unknown master scheme '{system.scheme}'")
    if sorted(system.order) != sorted(comps):
        raise ConnectionError_(f"order {system.order} must list every component once: {sorted(comps)}")
    for name, k in system.rates.items():
        if name not in comps:
            raise ConnectionError_(f"rate given for unknown component '{name}'")
        if not isinstance(k, int) or k < 1:
            raise ConnectionError_(f"rate of '{name}' must be a positive integer, got {k!r}")
    pairs = []
    coverage: dict[tuple[str, str], np.ndarray] = {}
    for conn in system.connections:
        src, dst = parse_endpoint(conn.source), parse_endpoint(conn.target)
        where = f"connection {conn.source} -> {conn.target}"
        for ep in (src, dst):
            if ep.component not in comps:
                raise ConnectionError_(f"{where}: unknown component '{ep.component}'")
            if ep.variable not in comps[ep.component]._by_name:
                raise ConnectionError_(f"{where}: component '{ep.component}' has no variable '{ep.variable}'")
        sv = comps[src.component].variable(src.variable)
        dv = comps[dst.component].variable(dst.variable)
        if sv.causality != "output":
            raise ConnectionError_(f"{where}: source '{src.text}' is a {sv.causality}, not an output")
        if dv.causality != "input":
            raise ConnectionError_(f"{where}: target '{dst.text}' is a {dv.causality}, not an input")
        s_shape = _view_shape(sv.shape, src.index, where)
        d_shape = _view_shape(dv.shape, dst.index, where)
        if s_shape != d_shape:
            raise ConnectionError_(f"{where}: shape mismatch {s_shape} -> {d_shape}")
        if sv.unit != dv.unit:
            raise ConnectionError_(f"{where}: unit mismatch '{sv.unit}' -> '{dv.unit}'")
        key = (dst.component, dst.variable)
        mask = coverage.setdefault(key, np.zeros(dv.shape, dtype=bool))
        if np.any(mask[dst.index]):
            raise ConnectionError_(f"{where}: input '{dst.text}' is already written by another connection")
        mask[dst.index] = True
        pairs.append((src, dst))
    for cname, comp in comps.items():
        for v in comp.variables:
            if v.causality != "input":
                continue
            mask = coverage.get((cname, v.name))
            if mask is None and not v.required:
                continue  # an optional input left unconnected keeps its start value
            if mask is None or not mask.all():
                part = "is not connected" if mask is None else "is only partly connected"
                raise ConnectionError_(f"input '{cname}.{v.name}' {part}")
    return pairs
