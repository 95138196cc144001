"""O(N) pairwise interactions for large fleets: neighbour search instead of (N, N) matrices (issue 6).

:func:`vehicle_apf_sparse` is :func:`quadfleet.components.avoidance.vehicle_apf` (the inter-vehicle part of
the velocity-level APF of spec §2.3, R-a, with the clamped barrier of spec §1.5)

    A_j = sum_{i != j} w_ji f2 (.) B-hat(m_ji)(p_j - p_i),  A_dot_j = its exact time derivative,

evaluated only on the pairs closer than the repulsion outer radius R_c, found by a k-d tree
(``scipy.spatial.cKDTree.query_pairs``): every other pair has B-hat = B-hat' = 0 and adds an exact zero to
the dense sums. For bounded density (a formation whose spacing exceeds the band) the number of such pairs
is O(N), so the cost is O(N log N) for the tree and O(N) for the terms, instead of the O(N^2) memory and
time of the (N, N, 3) broadcast. Each unordered pair is evaluated once: B-hat depends on |p_j - p_i| only,
so the (i, j) terms are the exact negatives of the (j, i) terms (IEEE subtraction is antisymmetric). The
results equal the dense ones up to the order of summation (a few ulps of the largest term).

:func:`consensus_matrix_sparse` and :func:`local_errors_sparse` are the CSR form of the consensus matrix
H = L + B of spec §1.4 and of the local errors ``(e_p, e_v) = (H xi, H (v - v0))`` of spec §2.1, O(edges)
per product instead of O(N^2) (docs/scaling.md: 32 us dense vs 8 us CSR per product at N = 384, but
0.7 vs 3 us at N = 6).

:func:`avoidance_sparse` is the whole APF (obstacles + repulsion) in that form, the drop-in for the outer
loops' avoidance at large N (``OuterSetup`` uses it from ``SPARSE_MIN_AGENTS`` followers; docs/scaling.md).

:func:`neighbour_lists` gives the same pairs as CSR neighbour lists for compiled per-agent loops, and
:class:`VerletLists` keeps such lists at a radius plus a skin across steps (rebuilt when needed).

:func:`closest_pair` is the O(N) form of the runner's vehicle-vehicle contact check, and
:func:`pair_distances2` the candidate pairs with their squared distances, from which the runner's
``SafetyMonitor`` takes both the contact decision and its distance margin for large fleets.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from quadfleet.components import legacy_formation as formation
from quadfleet.components.legacy_avoidance import clamped_barrier, obstacle_apf

if TYPE_CHECKING:
    import scipy.sparse

#: below this many agents the pairs come from a cached upper-triangle index list (a broadcast over the
#: N (N - 1) / 2 pairs is cheaper than building a tree: 4 us vs 9 us at N = 6, equal near N = 20)
BRUTE_FORCE_MAX = 16
#: the k-d tree is queried at R (1 + SEARCH_SLACK) and the pairs filtered with the exact distance the dense
#: code computes, so that a pair at d = R - ulp cannot be lost to the tree's own rounding
SEARCH_SLACK = 1e-9

_TRIU: dict[int, tuple[np.ndarray, np.ndarray]] = {}


def _triu(n: int) -> tuple[np.ndarray, np.ndarray]:
    """Cached ``np.triu_indices(n, 1)`` (pairs i < j in row-major order)."""
    pairs = _TRIU.get(n)
    if pairs is None:
        pairs = _TRIU[n] = np.triu_indices(n, 1)
    return pairs


def close_pairs(positions: np.ndarray, radius: float) -> tuple[np.ndarray, np.ndarray]:
    """Index arrays (a, b), a < b, of every pair of rows of ``positions`` (N, 3) within ``radius``.

    May include pairs slightly farther than ``radius`` (up to a relative ``SEARCH_SLACK``): callers filter
    with their own exact distances. Order unspecified. Up to ``BRUTE_FORCE_MAX`` rows the pairs come from
    a squared-distance test over all pairs, above from a k-d tree.
    """
    n = len(positions)
    if n < 2:
        empty = np.zeros(0, dtype=np.intp)
        return empty, empty
    reach = radius * (1.0 + SEARCH_SLACK)
    if n <= BRUTE_FORCE_MAX:
        a, b = _triu(n)
        diff = positions[a] - positions[b]
        keep = np.add.reduce(diff * diff, -1) <= reach * reach
        return a[keep], b[keep]
    from scipy.spatial import cKDTree  # imported on first use: small fleets never need scipy (start-up)

    pairs = cKDTree(positions).query_pairs(reach, output_type="ndarray")
    return pairs[:, 0].astype(np.intp), pairs[:, 1].astype(np.intp)


def neighbour_lists(positions: np.ndarray, radius: float) -> tuple[np.ndarray, np.ndarray]:
    """Candidate neighbours of every row as CSR (indptr (N + 1,), indices), both directions, ascending.

    Row j lists every i != j with |p_j - p_i| <= ``radius`` (plus the near misses of :func:`close_pairs`)
    in increasing i. A loop ``for i in indices[indptr[j]:indptr[j + 1]]`` that skips pairs at or beyond
    the radius therefore visits the contributing pairs in the same order as ``for i in range(N)``: the
    form the compiled all-pairs kernels can use without changing a single rounding (docs/scaling.md).
    """
    n = len(positions)
    a, b = close_pairs(positions, radius)
    rows = np.concatenate([a, b]).astype(np.int64)
    cols = np.concatenate([b, a]).astype(np.int64)
    order = np.argsort(rows * n + cols, kind="stable")
    indptr = np.zeros(n + 1, dtype=np.int64)
    np.cumsum(np.bincount(rows, minlength=n), out=indptr[1:])
    return indptr, cols[order]


class VerletLists:
    """:func:`neighbour_lists` at ``radius + skin``, rebuilt only when some row has moved more than skin / 2.

    Between rebuilds the lists stay a superset of the pairs within ``radius``: a pair closer than
    ``radius`` now was closer than ``radius + skin`` at the last build, since neither member moved more
    than skin / 2 (checked on every call against the positions of the build). The lists hold more
    candidates than a fresh search, never fewer, so a loop that skips pairs beyond the radius gives the
    same result whatever the history: the cache changes the cost, never the values, and is no part of a
    component's state. At 1 ms steps and a few m/s a 0.5 m skin rebuilds every ~75 steps (docs/scaling.md).
    """

    def __init__(self, radius: float, skin: float):
        if not (radius > 0.0 and skin > 0.0):
            raise ValueError(f"radius {radius} and skin {skin} must be > 0")
        self.radius = float(radius)
        self.skin = float(skin)
        self._limit2 = (0.5 * self.skin) ** 2
        self._ref: np.ndarray | None = None
        self._lists: tuple[np.ndarray, np.ndarray] | None = None
        self.rebuilds = 0

    def lists(self, positions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(indptr, indices) as :func:`neighbour_lists`, valid for ``positions`` (N, 3)."""
        ref = self._ref
        if ref is not None and ref.shape == positions.shape:
            moved = positions - ref
            if np.add.reduce(moved * moved, -1).max(initial=0.0) <= self._limit2:
                return self._lists
        self._ref = np.array(positions, dtype=float)
        self._lists = neighbour_lists(self._ref, self.radius + self.skin)
        self.rebuilds += 1
        return self._lists


def _row_sums(n: int, a: np.ndarray, b: np.ndarray, x_ab: np.ndarray, x_ba: np.ndarray) -> np.ndarray:
    """S (n, 3) with S[a] += x_ab and S[b] += x_ba, summed by ``np.bincount`` (one pass per axis)."""
    rows = np.concatenate([a, b])
    vals = np.concatenate([x_ab, x_ba])
    S = np.empty((n, 3))
    for axis in range(3):
        S[:, axis] = np.bincount(rows, weights=vals[:, axis], minlength=n)
    return S


def _vehicle_sums(
    positions: np.ndarray,
    velocities: np.ndarray,
    inner: float,
    outer: float,
    clamp: float,
    pair_mask: np.ndarray | None,
) -> tuple[np.ndarray, np.ndarray] | None:
    """The unweighted-by-f2 sums of :func:`vehicle_apf_sparse`, or None when no pair is active."""
    n = len(positions)
    a, b = close_pairs(positions, outer)
    if len(a) == 0:
        return None
    rel_p = positions[a] - positions[b]  # p_a - p_b, the (a, b) term's vector; (b, a) is its negative
    d = np.sqrt(np.sum(rel_p * rel_p, axis=-1))  # as the dense code computes it
    act = d < outer if clamp > 0.0 else (d > inner) & (d < outer)
    if pair_mask is not None:
        w_ab = pair_mask[a, b]
        w_ba = pair_mask[b, a]
        act &= (w_ab != 0.0) | (w_ba != 0.0)
    if not act.any():
        return None
    a, b, d, rel_p = a[act], b[act], d[act], rel_p[act]
    rel_v = velocities[a] - velocities[b]
    B, dB = clamped_barrier(d, inner, outer, clamp)
    safe_d = np.where(d > 0.0, d, 1.0)
    radial = np.sum(rel_p * rel_v, axis=-1)
    term = B[:, None] * rel_p
    term_dot = B[:, None] * rel_v + (dB / safe_d * radial)[:, None] * rel_p
    if pair_mask is None:
        return _row_sums(n, a, b, term, -term), _row_sums(n, a, b, term_dot, -term_dot)
    wa, wb = w_ab[act][:, None], w_ba[act][:, None]
    return (
        _row_sums(n, a, b, wa * term, -(wb * term)),
        _row_sums(n, a, b, wa * term_dot, -(wb * term_dot)),
    )


def vehicle_apf_sparse(
    positions: np.ndarray,
    velocities: np.ndarray,
    inner: float,
    outer: float,
    weight: np.ndarray,
    clamp: float,
    pair_mask: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Inter-vehicle repulsion (A, A_dot), each (N, 3), from the pairs within ``outer`` (module docstring).

    Same arguments and results as ``avoidance.vehicle_apf(positions, velocities, W, inner, outer, weight,
    clamp)`` with ``W = pair_mask`` (an (N, N) array of weights w_ji, zero diagonal; a 0/1 adjacency for the
    paper's neighbours-only variant), or ``W = 1 - I`` (all pairs, the default ``repulsion_pairs = "all"``)
    when ``pair_mask`` is None. The barrier is active where ``avoidance.clamped_barrier`` is non-zero:
    d < R with the clamp, r < d < R without it.
    """
    sums = _vehicle_sums(positions, velocities, inner, outer, clamp, pair_mask)
    if sums is None:
        return np.zeros((len(positions), 3)), np.zeros((len(positions), 3))
    return weight * sums[0], weight * sums[1]


def avoidance_sparse(
    positions: np.ndarray,
    velocities: np.ndarray,
    centers: np.ndarray,
    obstacle_inner: np.ndarray,
    obstacle_outer: np.ndarray,
    obstacle_weight: np.ndarray,
    repulsion_inner: float,
    repulsion_outer: float,
    repulsion_weight: np.ndarray,
    clamp: float,
    pair_mask: np.ndarray | None = None,
) -> tuple[np.ndarray | None, np.ndarray | None]:
    """The whole APF of spec §2.3 (R-a) in O(N K + N): obstacles plus repulsion, (None, None) when zero.

    ``avoidance.obstacle_apf(...) + avoidance.vehicle_apf(...)`` evaluated on the followers within some
    obstacle's outer radius (an (N, K) squared-distance gate) and on the vehicle pairs within the repulsion
    outer radius (:func:`vehicle_apf_sparse`); (None, None) when no term is active, which is the contract of
    ``outer_common.OuterSetup.avoidance_or_none`` (A = A_dot = 0 exactly).
    """
    n = len(positions)
    A = A_dot = None
    if len(centers):
        rel = positions[:, None, :] - centers[None, :, :]
        rows = np.flatnonzero((np.add.reduce(rel * rel, -1) < obstacle_outer * obstacle_outer).any(axis=1))
        if len(rows):
            a, a_dot = obstacle_apf(
                positions[rows], velocities[rows], centers, obstacle_inner, obstacle_outer, obstacle_weight, clamp
            )
            A = np.zeros((n, 3))
            A_dot = np.zeros((n, 3))
            A[rows] = a
            A_dot[rows] = a_dot
    sums = _vehicle_sums(positions, velocities, repulsion_inner, repulsion_outer, clamp, pair_mask)
    if sums is not None:
        if A is None:
            A, A_dot = repulsion_weight * sums[0], repulsion_weight * sums[1]
        else:
            A += repulsion_weight * sums[0]
            A_dot += repulsion_weight * sums[1]
    return A, A_dot


def closest_pair(positions: np.ndarray, radius: float) -> tuple[int, int, float] | None:
    """(i, j, d), 0-based i < j, of the closest pair of rows closer than ``radius``, else None.

    The O(N) replacement of an all-pairs minimum for contact checks (``cosim.runner.SafetyMonitor``):
    only pairs within ``radius`` are examined. Ties: the first in (i, j) order.
    """
    a, b = close_pairs(positions, radius)
    if len(a) == 0:
        return None
    diff = positions[a] - positions[b]
    d2 = np.sum(diff * diff, axis=-1)
    inside = d2 < radius * radius
    if not inside.any():
        return None
    a, b, d2 = a[inside], b[inside], d2[inside]
    k = int(np.lexsort((b, a, d2))[0])
    return int(a[k]), int(b[k]), float(np.sqrt(d2[k]))


def pair_distances2(positions: np.ndarray, radius: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(a, b, d2): the pairs of :func:`close_pairs` (a < b) and their squared distances.

    ``d2 = sum over the axis of (p_a - p_b)^2``, the same operations, in the same order, as the all-pairs
    broadcast ``diff = p[iu[0]] - p[iu[1]]; (diff * diff).sum(-1)`` computes for that pair, so a decision
    or a message taken from these values equals the broadcast's bit for bit. Every pair closer than
    ``radius`` is among them (and some slightly farther ones); a pair not returned is farther than ``radius``.
    """
    a, b = close_pairs(positions, radius)
    diff = positions[a] - positions[b]
    return a, b, np.add.reduce(diff * diff, -1)


def consensus_matrix_sparse(adjacency: np.ndarray, pinning: np.ndarray) -> scipy.sparse.csr_array:
    """H = L + B = diag(sum_i a_ji + b_j) - A (spec §1.4) as a CSR matrix; build it once.

    Equal entry by entry to ``formation.consensus_matrix`` for integer weights; with other weights the
    degree sums may differ in the last bit (a different summation order), which is why ``OuterSetup``
    converts its dense ``H`` instead. A product ``H @ x`` costs O(edges).
    """
    import scipy.sparse

    A = scipy.sparse.csr_array(np.asarray(adjacency, dtype=float))
    degree = np.asarray(A.sum(axis=1)).ravel() + np.asarray(pinning, dtype=float)
    H = scipy.sparse.diags_array(degree, format="csr") - A
    H.sort_indices()
    return H


#: (e_p, e_v) for a CSR ``H``: the dense step-path form works unchanged (``H @ x`` is the same operation)
local_errors_sparse = formation.local_errors_from_matrix


def csr_arrays(H) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(indptr, indices int64, values float64) of a dense (N, N) array or a scipy CSR array, each row's
    columns ascending: the non-zero entries, copied (the kernels' form of the consensus matrix).

    A dense ``H`` is converted with numpy alone (row-major ``np.nonzero``: the entries and the order of
    ``scipy.sparse.csr_array(H)`` after ``sort_indices``), so small fleets never import scipy.
    """
    if isinstance(H, np.ndarray):
        nz = H != 0.0
        rows, cols = np.nonzero(nz)
        indptr = np.zeros(len(H) + 1, dtype=np.int64)
        np.cumsum(np.bincount(rows, minlength=len(H)), out=indptr[1:])
        return indptr, cols.astype(np.int64), H[nz].astype(float)
    H.sort_indices()
    return H.indptr.astype(np.int64), H.indices.astype(np.int64), H.data.astype(float)
