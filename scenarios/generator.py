"""Generated scenarios for N followers: a lattice formation, a sparse graph, obstacles along the path.

``grid_scenario(N)`` builds a complete scenario dict (the structure of the built-in ``paper-sim1``, which
supplies every value not listed here) for scaling studies (docs/scaling.md):

- **formation offsets** ``D_j`` on a near-cubic 3-D lattice of ``spacing`` m (default 4 m, outside the
  (1.5, 3) m repulsion band, so that the converged formation has no active repulsion pair), one lattice
  axis along the leader's velocity, centred on the leader;
- **communication graph**: each follower linked to its lattice neighbours (6-neighbourhood, degree <= 6,
  O(N) edges). Slots are filled layer by layer, so the occupied set is always connected (the outer loops
  need every follower reachable from the leader);
- **pinned followers** (``b_j = 1``): a few, spread over the lattice by farthest-point sampling;
- **initial positions**: the lattice slots ``p0(0) + D_j`` plus a seeded perturbation drawn uniformly in a
  ball of radius ``perturbation`` <= (spacing - R_d)/2, so no two followers start inside the repulsion
  inner radius R_d of each other (neighbours may start inside the band, which exercises the avoidance);
- **obstacles** along the leader's path at ``t_k = (k + 1) duration / (K + 1)``: ``placement = "gaps"``
  (default) puts each centre in a gap of the lattice as seen along the direction of travel, so every
  follower's nominal path ``p0(t) + D_j`` stays outside the obstacle's outer radius R_a (avoidance idle in
  the nominal formation); ``placement = "paths"`` puts it (R_b + R_a)/2 from one follower's nominal path,
  inside its band (that follower has to swerve) and outside every other follower's band.

The result passes ``scenarios.schema.validate``; ``quadfleet scenario grid`` writes it as TOML.
"""

from __future__ import annotations

import copy
import math
from typing import Any

import numpy as np
from scipy.spatial import cKDTree

from quadfleet.components.leader import leader_state
from quadfleet.errors import ScenarioError
from quadfleet.scenarios.loader import load_scenario
from quadfleet.scenarios.schema import validate

PLACEMENTS = ("gaps", "paths")


def lattice_shape(n: int) -> tuple[int, int, int]:
    """(n_a, n_b, n_c) of the smallest near-cubic box holding n slots (a: along travel, fills fastest).

    ``n_a = ceil(n^(1/3))``, ``n_b = ceil(sqrt(n / n_a))``, ``n_c = ceil(n / (n_a n_b))``.
    """
    if n < 1:
        raise ScenarioError("followers", n, "must be >= 1")
    na = max(1, math.ceil(round(n ** (1.0 / 3.0), 9)))
    nb = max(1, math.ceil(round(math.sqrt(n / na), 9)))
    nc = max(1, math.ceil(n / (na * nb)))
    return na, nb, nc


def lattice_indices(n: int) -> np.ndarray:
    """Integer lattice coordinates (n, 3) of the first n slots, axis a fastest, then b, then c.

    The occupied set is full layers (c), then full rows (b), then a partial row: always connected.
    """
    na, nb, _ = lattice_shape(n)
    k = np.arange(n)
    return np.stack([k % na, (k // na) % nb, k // (na * nb)], axis=1)


def lattice_edges(idx: np.ndarray) -> np.ndarray:
    """Pairs (M, 2), 0-based i < j, of slots at lattice distance 1 (6-neighbourhood), sorted."""
    if len(idx) < 2:
        return np.zeros((0, 2), dtype=np.int64)
    pairs = cKDTree(idx.astype(float)).query_pairs(1.0 + 1e-9, output_type="ndarray")
    pairs = np.sort(pairs, axis=1)
    return pairs[np.lexsort((pairs[:, 1], pairs[:, 0]))]


def spread_pins(idx: np.ndarray, count: int) -> np.ndarray:
    """``count`` slots spread over the lattice: farthest-point sampling from slot 0 (ties: lowest index)."""
    n = len(idx)
    count = min(max(count, 1), n)
    pts = idx.astype(float)
    chosen = [0]
    dmin = np.sum((pts - pts[0]) ** 2, axis=1)
    for _ in range(count - 1):
        j = int(np.argmax(dmin))
        chosen.append(j)
        dmin = np.minimum(dmin, np.sum((pts - pts[j]) ** 2, axis=1))
    return np.sort(np.array(chosen, dtype=np.int64))


def travel_frame(velocity: np.ndarray) -> np.ndarray:
    """Orthonormal rows (e_a, e_b, e_c): e_a along the leader velocity, e_b the world x axis made orthogonal.

    A zero velocity uses e_a = y; a velocity along x uses the world z axis for e_b.
    """
    v = np.asarray(velocity, dtype=float)
    speed = float(np.sqrt(v @ v))
    ea = v / speed if speed > 0.0 else np.array([0.0, 1.0, 0.0])
    for ref in (np.array([1.0, 0.0, 0.0]), np.array([0.0, 0.0, 1.0])):
        eb = ref - (ref @ ea) * ea
        nb = float(np.sqrt(eb @ eb))
        if nb > 1e-6:
            eb = eb / nb
            break
    ec = np.cross(ea, eb)
    return np.stack([ea, eb, ec])


def path_distances(centers: np.ndarray, offsets: np.ndarray, origin: np.ndarray, frame: np.ndarray) -> np.ndarray:
    """(K, N) distances from each centre to the line ``origin + D_j + s e_a`` (follower j's straight path)."""
    rel = centers[:, None, :] - origin[None, None, :] - offsets[None, :, :]
    perp = rel - (rel @ frame[0])[..., None] * frame[0]
    return np.sqrt(np.sum(perp * perp, axis=-1))


def _sine_bound(leader: dict) -> float:
    """Largest distance of the leader's path from its straight line: |sine_amplitude|."""
    a = np.asarray(leader["sine_amplitude"], dtype=float)
    return float(np.sqrt(a @ a))


def place_obstacles(
    count: int,
    placement: str,
    offsets: np.ndarray,
    idx: np.ndarray,
    spacing: float,
    leader: dict,
    duration: float,
    inner: float,
    outer: float,
) -> np.ndarray:
    """Obstacle centres (count, 3) along the leader's path (see the module docstring), or raise ScenarioError.

    Candidates live in the plane across the direction of travel: ``gaps`` the centres of the lattice cells
    (and of a ring of cells around the lattice), ``paths`` points (R_b + R_a)/2 from a lattice column towards
    a cell centre. Each obstacle takes the next candidate by distance from the leader's line, kept only if
    its straight-line distance to every follower's path, reduced by the sine bound, is >= R_a (``gaps``),
    or, widened by the sine bound, lies in (R_b, R_a) for the followers of one or more columns and is >= R_a
    for all others (``paths``).
    """
    if count == 0:
        return np.zeros((0, 3))
    origin = np.asarray(leader["origin"], dtype=float)
    frame = travel_frame(np.asarray(leader["velocity"], dtype=float))
    wobble = _sine_bound(leader)
    lateral = offsets @ frame[1:].T  # (N, 2) column coordinates across the path
    if placement == "gaps":
        nb = int(idx[:, 1].max()) + 1
        nc = int(idx[:, 2].max()) + 1
        base = lateral[0] - spacing * idx[0, 1:]  # lateral position of lattice index (0, 0)
        gb, gc = np.meshgrid(np.arange(-1, nb) + 0.5, np.arange(-1, nc) + 0.5, indexing="ij")
        cand = base + spacing * np.stack([gb.ravel(), gc.ravel()], axis=1)
    elif placement == "paths":
        cols = np.unique(idx[:, 1:], axis=0)
        base = lateral[0] - spacing * idx[0, 1:]
        step = 0.5 * (inner + outer) / math.sqrt(2.0)
        cand = base + spacing * cols + step  # diagonal towards the cell centre (+b, +c)
    else:
        raise ScenarioError("placement", placement, f"must be one of {', '.join(PLACEMENTS)}")
    order = np.lexsort((cand[:, 1], cand[:, 0], np.round(np.sum(cand * cand, axis=1), 9)))
    cand = cand[order]
    times = duration * (np.arange(count) + 1.0) / (count + 1.0)
    centers = []
    for k, t in enumerate(times):
        p0 = leader_state(
            float(t),
            origin,
            np.asarray(leader["velocity"], dtype=float),
            np.asarray(leader["sine_amplitude"], dtype=float),
            np.asarray(leader["sine_frequency"], dtype=float),
        )[0]
        found = None
        for j in range(len(cand)):
            c = p0 + cand[(k + j) % len(cand)] @ frame[1:]
            d = path_distances(c[None, :], offsets, origin, frame)[0]
            lo, hi = d - wobble, d + wobble
            if placement == "gaps" and np.all(lo >= outer):
                found = c
                break
            inside = (lo > inner) & (hi < outer)  # certainly in the band, never in the inner radius
            if placement == "paths" and inside.any() and np.all(inside | (lo >= outer)):
                found = c
                break
        if found is None:
            raise ScenarioError(
                "spacing",
                spacing,
                f"no obstacle position for placement '{placement}' with obstacle radii ({inner}, {outer}) m",
            )
        centers.append(found)
    return np.array(centers)


#: the largest generated fleet: a run holds (N, N) float arrays (adjacency, repulsion weights), 0.8 GB each here
MAX_FOLLOWERS = 10_000


def grid_scenario(
    followers: int,
    seed: int = 0,
    *,
    spacing: float = 4.0,
    perturbation: float = 1.0,
    pinned: int | None = None,
    obstacles: int = 3,
    placement: str = "gaps",
    duration: float | None = None,
    base: str = "paper-sim1",
) -> dict[str, Any]:
    """A validated scenario dict for ``followers`` followers on a lattice (module docstring for the layout).

    ``pinned``: number of followers that hear the leader (default ``max(2, round(N^(1/3)))``, at most N);
    ``obstacles``: their number K (radii and body size of the base scenario's first obstacle, or 1.5 / 2.5 /
    0.5 m); ``duration``: default the base's. ``seed`` seeds the initial perturbation and is the scenario's
    ``seed``. Raises :class:`ScenarioError` for values that cannot give the promised layout.
    """
    for field, value in (("followers", followers), ("seed", seed), ("obstacles", obstacles)):
        if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
            raise ScenarioError(field, value, "expected an integer")
    if followers < 1:
        raise ScenarioError("followers", followers, "must be >= 1")
    if followers > MAX_FOLLOWERS:
        raise ScenarioError(
            "followers", followers, f"at most {MAX_FOLLOWERS} (the graph and repulsion weights are N x N arrays)"
        )
    if seed < 0:
        raise ScenarioError("seed", seed, "must be >= 0")
    if obstacles < 0:
        raise ScenarioError("obstacles", obstacles, "must be >= 0")
    if placement not in PLACEMENTS:
        raise ScenarioError("placement", placement, f"must be one of {', '.join(PLACEMENTS)}")
    sc = copy.deepcopy(load_scenario(base))
    n = int(followers)
    av = sc["avoidance"]
    r_in, r_out = float(av["repulsion_inner_radius"]), float(av["repulsion_outer_radius"])
    if not (np.isfinite(spacing) and spacing >= r_out):
        raise ScenarioError("spacing", spacing, f"must be >= the repulsion outer radius {r_out} m")
    max_pert = 0.5 * (spacing - r_in)
    if not (np.isfinite(perturbation) and 0.0 <= perturbation < max_pert):
        raise ScenarioError(
            "perturbation", perturbation, f"must be in [0, {max_pert}) m: (spacing - repulsion inner radius) / 2"
        )
    if duration is None:
        duration = float(sc["duration"])
    if not (np.isfinite(duration) and duration > 0.0):
        raise ScenarioError("duration", duration, "must be > 0")
    n_pins = min(n, max(2, round(n ** (1.0 / 3.0)))) if pinned is None else pinned
    if isinstance(n_pins, bool) or not isinstance(n_pins, (int, np.integer)) or not 1 <= n_pins <= n:
        raise ScenarioError("pinned", pinned, f"must be an integer in [1, {n}]")
    n_pins = int(n_pins)

    leader = sc["leader"]
    frame = travel_frame(np.asarray(leader["velocity"], dtype=float))
    idx = lattice_indices(n)
    local = spacing * (idx - idx.mean(axis=0))
    offsets = local @ frame  # rows: a e_a + b e_b + c e_c
    edges = lattice_edges(idx)
    pins = spread_pins(idx, n_pins)

    rng = np.random.default_rng(seed)
    direction = rng.normal(size=(n, 3))
    norm = np.sqrt(np.sum(direction * direction, axis=1, keepdims=True))
    direction = direction / np.where(norm > 0.0, norm, 1.0)
    radius = perturbation * rng.random(n) ** (1.0 / 3.0)
    p0 = leader_state(
        0.0,
        np.asarray(leader["origin"], dtype=float),
        np.asarray(leader["velocity"], dtype=float),
        np.asarray(leader["sine_amplitude"], dtype=float),
        np.asarray(leader["sine_frequency"], dtype=float),
    )[0]
    initial = p0 + offsets + radius[:, None] * direction

    ob0 = sc["obstacles"][0] if sc["obstacles"] else {"inner_radius": 1.5, "outer_radius": 2.5, "body_radius": 0.5}
    o_in, o_out, o_body = float(ob0["inner_radius"]), float(ob0["outer_radius"]), float(ob0["body_radius"])
    centers = place_obstacles(obstacles, placement, offsets, idx, spacing, leader, duration, o_in, o_out)
    if len(centers):
        rel = initial[:, None, :] - centers[None, :, :]
        if np.any(np.sum(rel * rel, axis=-1) <= o_in * o_in):
            raise ScenarioError("obstacles", obstacles, "an obstacle lies on a follower's initial position")

    fleet = sc["fleet"]
    row = {key: fleet[key][0] for key in ("mass", "inertia", "initial_velocity", "initial_quaternion")}
    row["initial_angular_velocity"] = fleet["initial_angular_velocity"][0]
    for key, value in row.items():
        fleet[key] = [copy.deepcopy(value) for _ in range(n)]
    fleet["initial_position"] = initial.tolist()
    shape = "x".join(str(s) for s in lattice_shape(n))
    sc["name"] = f"grid-{n}"
    sc["description"] = (
        f"Generated: {n} followers on a {shape} lattice ({spacing:g} m), lattice-neighbour graph "
        f"({len(edges)} edges), {n_pins} pinned, {obstacles} obstacles ({placement}), seed {seed}"
    )
    sc["seed"] = int(seed)
    sc["duration"] = float(duration)
    sc["graph"] = {"edges": (edges + 1).tolist(), "pinned": (pins + 1).tolist()}
    sc["formation"] = {"offsets": offsets.tolist()}
    sc["obstacles"] = [
        {"center": c.tolist(), "inner_radius": o_in, "outer_radius": o_out, "body_radius": o_body} for c in centers
    ]
    validate(sc)
    return sc
