"""The scenario schema: every field a scenario file may hold, its type, and its rule.

A scenario is a nested dict read from TOML. ``validate`` checks it field by field and raises
:class:`quadfleet.errors.ScenarioError` naming the dotted field and the value; it also fills nothing in
(defaults come from the built-in base scenario a file extends, and from the component parameter tables).
Controller gain tables (``controllers.<method>.outer`` / ``.inner``) are checked by the components' own
parameter specs in ``cosim.builder``, so the rules for a gain live next to the equation that uses it.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Callable
from typing import Any

import numpy as np

from quadfleet.components import registry
from quadfleet.components.outer import LINK_FAILURE_MODES
from quadfleet.errors import ScenarioError

METHODS = tuple(registry.METHODS)
ACTUATIONS = ("force", "thrust")
SCHEMES = ("gauss-seidel", "jacobi")
COMPONENT_ROLES = ("leader", "outer", "inner", "plant")
#: optional fault-model tables ``[faults.<model>]`` and the component each configures (cosim.builder)
FAULT_MODELS = ("sensing", "actuation", "links")
BACKENDS = ("native", "fmu2", "fmu3")
#: fleet: one plant, outer and inner loop for the whole fleet; per-vehicle: one of each per follower (N = 1)
LAYOUTS = ("fleet", "per-vehicle")
#: what the per-step log topics hold (``log.content``; docs/architecture.md, "Log layout")
LOG_CONTENTS = ("compact", "full")
#: sanity bounds that keep the runner's arithmetic finite (found by tests/test_fuzz_scenarios.py)
MAX_SCENE_INTERVAL_STEPS = 1e15
MAX_VEHICLE_RADIUS = 1e6


def _number(field: str, v: Any, positive: bool = False, nonneg: bool = False) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise ScenarioError(field, v, "expected a number")
    try:
        v = float(v)
    except OverflowError:  # an integer beyond the float range
        raise ScenarioError(field, v, "out of range") from None
    if not np.isfinite(v):
        raise ScenarioError(field, v, "must be finite")
    if positive and v <= 0:
        raise ScenarioError(field, v, "must be > 0")
    if nonneg and v < 0:
        raise ScenarioError(field, v, "must be >= 0")
    return v


def _integer(field: str, v: Any, minimum: int | None = None) -> int:
    if isinstance(v, bool) or not isinstance(v, int):
        raise ScenarioError(field, v, "expected an integer")
    if minimum is not None and v < minimum:
        raise ScenarioError(field, v, f"must be >= {minimum}")
    return v


def _boolean(field: str, v: Any) -> bool:
    if not isinstance(v, bool):
        raise ScenarioError(field, v, "expected true or false")
    return v


def _choice(field: str, v: Any, choices: tuple[str, ...]) -> str:
    if not isinstance(v, str) or v not in choices:
        raise ScenarioError(field, v, f"must be one of {', '.join(choices)}")
    return v


def _string(field: str, v: Any) -> str:
    if not isinstance(v, str):
        raise ScenarioError(field, v, "expected a string")
    return v


#: the longest scenario name (UTF-8 bytes): it names the default output files (``<name>.mcap``, and a
#: Monte Carlo run's ``<name>-mc-<method>-<run>``), which must fit a file name (255 bytes)
MAX_NAME_BYTES = 200


def _file_name(field: str, v: Any) -> str:
    """A string that can be (part of) a file name: no path separators, no control characters, not ``.``
    or ``..``, at most :data:`MAX_NAME_BYTES` bytes. Empty is allowed (the source's name is used)."""
    _string(field, v)
    if "/" in v or "\\" in v:
        raise ScenarioError(field, v, "names the output file <name>.mcap: no '/' or '\\' allowed")
    if any(ord(c) < 0x20 or ord(c) == 0x7F for c in v):
        raise ScenarioError(field, v, "names the output file <name>.mcap: no control characters allowed")
    if v in (".", ".."):
        raise ScenarioError(field, v, "names the output file <name>.mcap: '.' and '..' are not names")
    if len(v.encode("utf-8")) > MAX_NAME_BYTES:
        raise ScenarioError(field, f"{v[:40]}...", f"longer than {MAX_NAME_BYTES} bytes (it names the output file)")
    return v


def _array(field: str, v: Any, shape: tuple[int | None, ...]) -> np.ndarray:
    """A numeric array of the given shape (None = any length); returns float64."""
    try:
        arr = np.array(v, dtype=float)
    except (TypeError, ValueError, OverflowError):
        raise ScenarioError(field, v, "expected an array of numbers (finite, in the float range)") from None
    if (
        isinstance(v, (int, float, bool))
        or arr.ndim != len(shape)
        or any(s is not None and s != a for s, a in zip(shape, arr.shape))
    ):
        want = " x ".join("N" if s is None else str(s) for s in shape)
        raise ScenarioError(field, v, f"expected an array of shape {want}, got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ScenarioError(field, v, "every entry must be finite")
    return arr


def _table(field: str, v: Any) -> dict:
    if not isinstance(v, dict):
        raise ScenarioError(field, v, "expected a table")
    return v


def _check_keys(field: str, table: dict, allowed: dict[str, Callable]) -> None:
    for key in table:
        if key not in allowed:
            name = f"{field}.{key}" if field else key
            raise ScenarioError(name, table[key], f"unknown key (allowed: {', '.join(sorted(allowed))})")


def _require(field: str, table: dict, key: str) -> Any:
    if key not in table:
        name = f"{field}.{key}" if field else key
        raise ScenarioError(name, None, "missing required field")
    return table[key]


def validate(sc: dict) -> int:
    """Check every field of a fully merged scenario; return the number of followers N."""
    top = {
        "name": _file_name,
        "description": _string,
        "extends": _string,
        "method": lambda f, v: _choice(f, v, METHODS),
        "actuation": lambda f, v: _choice(f, v, ACTUATIONS),
        "duration": lambda f, v: _number(f, v, positive=True),
        "seed": lambda f, v: _integer(f, v, minimum=0),
        "layout": lambda f, v: _choice(f, v, LAYOUTS),
        "timing": None,
        "log": None,
        "fleet": None,
        "graph": None,
        "formation": None,
        "leader": None,
        "obstacles": None,
        "avoidance": None,
        "disturbance": None,
        "safety": None,
        "plant": None,
        "controllers": None,
        "faults": None,
    }
    _check_keys("", sc, top)
    for key, check in top.items():
        if check is not None and key != "extends":
            check(key, _require("", sc, key))
    if "faults" in sc:
        faults = _table("faults", sc["faults"])
        _check_keys("faults", faults, dict.fromkeys(FAULT_MODELS))
        for model, table in faults.items():
            _table(f"faults.{model}", table)  # the fields are checked by the fault component's parameter specs
        links = faults.get("links") or {}
        if "on_failure" in links:  # the receivers' semantics, an outer-loop parameter (cosim.fault_wiring)
            _choice("faults.links.on_failure", links["on_failure"], LINK_FAILURE_MODES)

    timing = _table("timing", _require("", sc, "timing"))
    _check_keys("timing", timing, dict.fromkeys(("step", "scheme", "order", "rates", "plant_substeps")))
    step = _number("timing.step", _require("timing", timing, "step"), positive=True)
    if step * 1 > sc["duration"]:
        raise ScenarioError("timing.step", step, f"must not exceed the duration {sc['duration']}")
    _choice("timing.scheme", _require("timing", timing, "scheme"), SCHEMES)
    order = _require("timing", timing, "order")
    if (
        not isinstance(order, list)
        or not all(isinstance(o, str) for o in order)
        or sorted(order) != sorted(COMPONENT_ROLES)
    ):
        raise ScenarioError("timing.order", order, f"must list each of {', '.join(COMPONENT_ROLES)} once")
    rates = _table("timing.rates", _require("timing", timing, "rates"))
    _check_keys("timing.rates", rates, dict.fromkeys(COMPONENT_ROLES))
    for role in COMPONENT_ROLES:
        _integer(f"timing.rates.{role}", _require("timing.rates", rates, role), minimum=1)
    _integer("timing.plant_substeps", _require("timing", timing, "plant_substeps"), minimum=1)

    log = _table("log", _require("", sc, "log"))
    log_keys = ("every", "vehicle_every", "scene_rate", "trail_length", "content", "start_time")
    _check_keys("log", log, dict.fromkeys(log_keys))
    _integer("log.every", _require("log", log, "every"), minimum=1)
    _integer("log.vehicle_every", _require("log", log, "vehicle_every"), minimum=1)
    scene_rate = _number("log.scene_rate", _require("log", log, "scene_rate"), positive=True)
    if not scene_rate * step * MAX_SCENE_INTERVAL_STEPS >= 1.0:  # the runner logs every round(1/(rate h)) steps
        raise ScenarioError(
            "log.scene_rate", scene_rate, f"too small: at least {1.0 / (MAX_SCENE_INTERVAL_STEPS * step):.3g} Hz"
        )
    _integer("log.trail_length", _require("log", log, "trail_length"), minimum=0)
    if "content" in log:  # optional: "compact" when not given
        _choice("log.content", log["content"], LOG_CONTENTS)
    if "start_time" in log:  # optional: runlog.foxglove.DEFAULT_START_TIME when not given
        from quadfleet.runlog.foxglove import parse_start_time

        try:
            parse_start_time(log["start_time"])
        except ValueError as exc:
            raise ScenarioError("log.start_time", log["start_time"], str(exc)) from None

    fleet = _table("fleet", _require("", sc, "fleet"))
    fleet_keys = (
        "mass",
        "gravity",
        "inertia",
        "initial_position",
        "initial_velocity",
        "initial_quaternion",
        "initial_angular_velocity",
    )
    _check_keys("fleet", fleet, dict.fromkeys(fleet_keys))
    pos = _array("fleet.initial_position", _require("fleet", fleet, "initial_position"), (None, 3))
    n = len(pos)
    if n < 1:
        raise ScenarioError("fleet.initial_position", fleet["initial_position"], "needs at least one follower")
    mass = _array("fleet.mass", _require("fleet", fleet, "mass"), (n,))
    if np.any(mass <= 0):
        raise ScenarioError("fleet.mass", fleet["mass"], "every mass must be > 0")
    _number("fleet.gravity", _require("fleet", fleet, "gravity"), nonneg=True)
    inertia = _array("fleet.inertia", _require("fleet", fleet, "inertia"), (n, 3))
    if np.any(inertia <= 0):
        raise ScenarioError("fleet.inertia", fleet["inertia"], "every principal inertia must be > 0")
    _array("fleet.initial_velocity", _require("fleet", fleet, "initial_velocity"), (n, 3))
    quat = _array("fleet.initial_quaternion", _require("fleet", fleet, "initial_quaternion"), (n, 4))
    with np.errstate(over="ignore", invalid="ignore"):  # a huge entry: norm inf, reported below, no warning
        norms = np.linalg.norm(quat, axis=1)
    bad = np.flatnonzero(np.abs(norms - 1.0) > 1e-9)
    if len(bad):
        j = int(bad[0])
        raise ScenarioError(
            f"fleet.initial_quaternion[{j + 1}]", quat[j].tolist(), f"must be a unit quaternion (norm {norms[j]:.12g})"
        )
    _array("fleet.initial_angular_velocity", _require("fleet", fleet, "initial_angular_velocity"), (n, 3))

    graph = _table("graph", _require("", sc, "graph"))
    _check_keys("graph", graph, dict.fromkeys(("edges", "pinned")))
    edges = _require("graph", graph, "edges")
    if not isinstance(edges, list):
        raise ScenarioError("graph.edges", edges, "expected a list of [i, j] follower pairs")
    for e in edges:
        if not isinstance(e, list) or len(e) != 2 or any(isinstance(x, bool) or not isinstance(x, int) for x in e):
            raise ScenarioError("graph.edges", e, "each edge must be a pair of follower numbers [i, j]")
        if not (1 <= e[0] <= n and 1 <= e[1] <= n):
            raise ScenarioError("graph.edges", e, f"follower numbers run from 1 to {n}")
        if e[0] == e[1]:
            raise ScenarioError("graph.edges", e, "self-loops are not allowed")
    pinned = _require("graph", graph, "pinned")
    if not isinstance(pinned, list) or not pinned:
        raise ScenarioError("graph.pinned", pinned, "expected a non-empty list of follower numbers")
    for p in pinned:
        if isinstance(p, bool) or not isinstance(p, int) or not 1 <= p <= n:
            raise ScenarioError("graph.pinned", pinned, f"follower numbers run from 1 to {n}")
    unreachable = unreachable_followers(n, edges, pinned)
    if unreachable:
        raise ScenarioError(
            "graph.edges", edges, f"follower(s) {unreachable} cannot be reached from the leader through the graph"
        )

    formation = _table("formation", _require("", sc, "formation"))
    _check_keys("formation", formation, dict.fromkeys(("offsets",)))
    _array("formation.offsets", _require("formation", formation, "offsets"), (n, 3))

    leader = _table("leader", _require("", sc, "leader"))
    _check_keys("leader", leader, dict.fromkeys(("origin", "velocity", "sine_amplitude", "sine_frequency", "backend")))
    for key in ("origin", "velocity", "sine_amplitude", "sine_frequency"):
        _array(f"leader.{key}", _require("leader", leader, key), (3,))
    _choice("leader.backend", _require("leader", leader, "backend"), BACKENDS)

    obstacles = _require("", sc, "obstacles")
    if not isinstance(obstacles, list):
        raise ScenarioError("obstacles", obstacles, "expected an array of tables [[obstacles]]")
    for k, ob in enumerate(obstacles, start=1):
        f = f"obstacles[{k}]"
        _table(f, ob)
        _check_keys(f, ob, dict.fromkeys(("center", "inner_radius", "outer_radius", "body_radius")))
        _array(f"{f}.center", _require(f, ob, "center"), (3,))
        r_in = _number(f"{f}.inner_radius", _require(f, ob, "inner_radius"), positive=True)
        r_out = _number(f"{f}.outer_radius", _require(f, ob, "outer_radius"), positive=True)
        body = _number(f"{f}.body_radius", _require(f, ob, "body_radius"), nonneg=True)
        if r_in >= r_out:
            raise ScenarioError(f"{f}.inner_radius", r_in, f"must be smaller than {f}.outer_radius = {r_out}")
        if body > r_in:
            raise ScenarioError(f"{f}.body_radius", body, f"must not exceed {f}.inner_radius = {r_in}")

    av = _table("avoidance", _require("", sc, "avoidance"))
    av_keys = (
        "obstacle_weight",
        "repulsion_weight",
        "repulsion_inner_radius",
        "repulsion_outer_radius",
        "repulsion_pairs",
        "barrier_clamp",
        "barrier_extension",
    )
    _check_keys("avoidance", av, dict.fromkeys(av_keys))
    for key in ("obstacle_weight", "repulsion_weight"):
        w = _array(f"avoidance.{key}", _require("avoidance", av, key), (3,))
        if np.any(w < 0):
            raise ScenarioError(f"avoidance.{key}", av[key], "weights must be >= 0")
    r_in = _number(
        "avoidance.repulsion_inner_radius", _require("avoidance", av, "repulsion_inner_radius"), positive=True
    )
    r_out = _number(
        "avoidance.repulsion_outer_radius", _require("avoidance", av, "repulsion_outer_radius"), positive=True
    )
    if r_in >= r_out:
        raise ScenarioError(
            "avoidance.repulsion_inner_radius", r_in, f"must be smaller than avoidance.repulsion_outer_radius = {r_out}"
        )
    _choice("avoidance.repulsion_pairs", _require("avoidance", av, "repulsion_pairs"), ("all", "neighbours"))
    clamp = _number("avoidance.barrier_clamp", _require("avoidance", av, "barrier_clamp"), nonneg=True)
    if clamp >= 1:
        raise ScenarioError("avoidance.barrier_clamp", clamp, "must be < 1 (a fraction of the band width)")
    _choice("avoidance.barrier_extension", _require("avoidance", av, "barrier_extension"), ("tangent", "constant"))

    dist = _table("disturbance", _require("", sc, "disturbance"))
    _check_keys(
        "disturbance",
        dist,
        dict.fromkeys(("enabled", "force_amplitude", "force_frequency", "torque_amplitude", "torque_frequency")),
    )
    _boolean("disturbance.enabled", _require("disturbance", dist, "enabled"))
    _array("disturbance.force_amplitude", _require("disturbance", dist, "force_amplitude"), (3,))
    _array("disturbance.torque_amplitude", _require("disturbance", dist, "torque_amplitude"), (3,))
    _number("disturbance.force_frequency", _require("disturbance", dist, "force_frequency"))
    _number("disturbance.torque_frequency", _require("disturbance", dist, "torque_frequency"))

    safety = _table("safety", _require("", sc, "safety"))
    _check_keys("safety", safety, dict.fromkeys(("vehicle_radius", "quaternion_drift_tolerance")))
    radius = _number("safety.vehicle_radius", _require("safety", safety, "vehicle_radius"), nonneg=True)
    if radius > MAX_VEHICLE_RADIUS:  # the collision check squares it: keep it far from overflow
        raise ScenarioError("safety.vehicle_radius", radius, f"must not exceed {MAX_VEHICLE_RADIUS:g} m")
    _number(
        "safety.quaternion_drift_tolerance", _require("safety", safety, "quaternion_drift_tolerance"), positive=True
    )

    plant = _table("plant", _require("", sc, "plant"))
    _check_keys("plant", plant, dict.fromkeys(("backend",)))
    _choice("plant.backend", _require("plant", plant, "backend"), BACKENDS)

    ctrl = _table("controllers", _require("", sc, "controllers"))
    _check_keys("controllers", ctrl, dict.fromkeys(METHODS))
    for method, tables in ctrl.items():
        _table(f"controllers.{method}", tables)
        _check_keys(f"controllers.{method}", tables, dict.fromkeys(("outer", "inner")))
        for loop, gains in tables.items():
            _table(f"controllers.{method}.{loop}", gains)
            if "backend" in gains:  # not a gain: which implementation runs the loop (the builder pops it)
                _choice(f"controllers.{method}.{loop}.backend", gains["backend"], BACKENDS)
    return n


def unreachable_followers(n: int, edges: list, pinned: list) -> list[int]:
    """Followers (1-based) with no path to the leader through the undirected graph and the pins."""
    nbrs: dict[int, set[int]] = {j: set() for j in range(1, n + 1)}
    for i, j in edges:
        nbrs[i].add(j)
        nbrs[j].add(i)
    seen = set(pinned)
    queue = deque(pinned)
    while queue:
        j = queue.popleft()
        for i in nbrs[j] - seen:
            seen.add(i)
            queue.append(i)
    return [j for j in range(1, n + 1) if j not in seen]


def adjacency_matrix(n: int, edges: list) -> np.ndarray:
    """Symmetric 0/1 adjacency of the undirected follower graph from 1-based edges."""
    A = np.zeros((n, n))
    for i, j in edges:
        A[i - 1, j - 1] = A[j - 1, i - 1] = 1.0
    return A


def pinning_vector(n: int, pinned: list) -> np.ndarray:
    """b_j = 1 for followers that hear the leader, else 0."""
    b = np.zeros(n)
    for j in pinned:
        b[j - 1] = 1.0
    return b
