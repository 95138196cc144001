"""The closest pair of followers over a block of samples, without looking at every pair.

``min over t, i < j of ||p_i(t) - p_j(t)||`` over all N(N-1)/2 pairs at every sample is what the minimum
separation needs; done pair by pair it costs N^2 per sample (and memory N^2 times the block). Here a
block of B samples is searched exactly with a k-d tree (``scipy.spatial.cKDTree``):

1. every follower's position relative to the fleet's mean, and how far it moves relative to that mean
   within the block, D_j = max_t ||r_j(t) - r_j(t0)||. Distances do not change under a common
   translation, so ||p_i(t) - p_j(t)|| >= ||p_i(t0) - p_j(t0)|| - D_i - D_j for every t of the block;
2. U = the smaller of the best distance so far and the closest pair at the block's first sample (one
   nearest-neighbour query): the block's minimum is at most U, and only a strictly smaller value can
   replace the best;
3. candidates: the pairs with ||p_i(t0) - p_j(t0)|| <= U + D_i + D_j (a tree query at U + 2 max D, then
   that test per pair, with a relative tolerance far above rounding); every pair that could reach the
   minimum is among them;
4. the exact squared distances of the candidates at every sample of the block (the same arithmetic as
   the all-pairs computation, so the same value), the smallest with the same tie rule (earliest sample,
   then the pair first in i, j order).

A block whose candidates would be too many (followers that move far relative to each other within it)
is halved until they are few; a block with non-finite positions is searched sample by sample among the
finite followers. The cost is about N log N per block plus the candidates: O(N) memory, and for a
formation a handful of candidates per follower.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.spatial import cKDTree

#: candidate pairs x samples computed at once; a block with more candidates is split in halves
MAX_CANDIDATE_WORK = 1 << 20
#: relative tolerance of the pruning tests (far above the rounding of the distances involved)
TOLERANCE = 1e-9
#: coordinates beyond this are searched sample by sample (their squares may overflow)
LARGE = 1e150


def _squared(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Σ (a − b)² over the last axis, one coordinate at a time (``metrics._squared_distances``' order)."""
    d2 = np.square(a[..., 0] - b[..., 0])
    for c in range(1, a.shape[-1]):
        d2 += np.square(a[..., c] - b[..., c])
    return d2


def _pair_squared(block: np.ndarray, ii: np.ndarray, jj: np.ndarray) -> np.ndarray:
    """``_squared(block[:, ii], block[:, jj])`` (B, P) gathering one coordinate at a time (no (B, P, 3)
    temporaries): the same operations in the same order, so the same values."""
    d2 = np.square(block[:, ii, 0] - block[:, jj, 0])
    for c in range(1, block.shape[-1]):
        d2 += np.square(block[:, ii, c] - block[:, jj, c])
    return d2


def _exact(block: np.ndarray, ii: np.ndarray, jj: np.ndarray) -> tuple[float, int, int] | None:
    """(d², sample, candidate) of the smallest finite squared distance of the pairs (ii, jj), sorted
    by (i, j), over the block (ties: earliest sample, then first pair); None if none is finite."""
    if len(ii) == 0:
        return None
    d2 = _pair_squared(block, ii, jj)
    k = int(np.argmin(d2))
    if np.isnan(d2.flat[k]):
        d2 = np.where(np.isnan(d2), np.inf, d2)
        k = int(np.argmin(d2))
    if not np.isfinite(d2.flat[k]):
        return None
    s, p = divmod(k, d2.shape[1])
    return float(d2[s, p]), s, p


def _sorted_pairs(pairs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(i, j) with i < j of an (M, 2) pair array, in i-then-j order."""
    if len(pairs) == 0:
        empty = np.zeros(0, dtype=np.intp)
        return empty, empty
    pairs = np.sort(pairs, axis=1)
    order = np.lexsort((pairs[:, 1], pairs[:, 0]))
    return pairs[order, 0].astype(np.intp), pairs[order, 1].astype(np.intp)


def _closest_at(points: np.ndarray) -> float:
    """The smallest distance between two of the (finite) points (inf for fewer than two)."""
    if len(points) < 2:
        return math.inf
    dist, _ = cKDTree(points).query(points, k=2)
    return float(np.min(dist[:, 1]))


def _one_sample(p: np.ndarray, best: float) -> tuple[float, int, int] | None:
    """(d², i, j) of the closest finite pair of one sample if below ``best`` (a squared distance)."""
    finite = np.flatnonzero(np.all(np.isfinite(p), axis=1) & np.all(np.abs(p) < LARGE, axis=1))
    large = np.flatnonzero(np.all(np.isfinite(p), axis=1) & ~np.all(np.abs(p) < LARGE, axis=1))
    if len(large):  # astronomically far followers: every pair with them, exactly (their distance may be inf)
        fin = np.flatnonzero(np.all(np.isfinite(p), axis=1))
        ii, jj = np.triu_indices(len(fin), 1)
        got = _exact(p[None], fin[ii], fin[jj])
        if got is None or not got[0] < best:
            return None
        return got[0], int(fin[ii][got[2]]), int(fin[jj][got[2]])
    if len(finite) < 2:
        return None
    pts = p[finite]
    u = min(_closest_at(pts), math.sqrt(best) if math.isfinite(best) else math.inf)
    if not math.isfinite(u):
        return None
    tree = cKDTree(pts)
    cand = tree.query_pairs(u * (1 + TOLERANCE) + TOLERANCE, output_type="ndarray")
    ii, jj = _sorted_pairs(finite[cand] if len(cand) else np.zeros((0, 2), dtype=np.intp))
    got = _exact(p[None], ii, jj)
    if got is None or not got[0] < best:
        return None
    return got[0], int(ii[got[2]]), int(jj[got[2]])


def block_minimum(block: np.ndarray, best: float = math.inf) -> tuple[float, int, int, int] | None:
    """(d², sample, i, j) of the closest pair i < j (0-based) over ``block`` (B, N, 3), if its squared
    distance is below ``best``; None otherwise. Exact: the value, sample and pair the all-pairs search
    over the block finds (finite distances only), with the same ties."""
    b, n = block.shape[:2]
    if n < 2 or b == 0:
        return None
    if not (np.all(np.isfinite(block)) and np.all(np.abs(block) < LARGE)):
        out = None
        for s in range(b):
            got = _one_sample(block[s], best if out is None else out[0])
            if got is not None:
                out = (got[0], s, got[1], got[2])
        return out
    rel = block - block.mean(axis=1, keepdims=True)
    moved = np.sqrt(_squared(rel, rel[:1]).max(axis=0))  # D_j, (N,)
    p0 = block[0]
    u = min(_closest_at(p0), math.sqrt(best) if math.isfinite(best) else math.inf)
    scale = float(np.abs(block).max()) + 1.0
    tol = TOLERANCE * scale
    cand = cKDTree(p0).query_pairs(u + 2.0 * float(moved.max()) + 2 * tol, output_type="ndarray")
    if len(cand):
        ci, cj = cand[:, 0], cand[:, 1]
        d0 = np.sqrt(_squared(p0[ci], p0[cj]))
        cand = cand[d0 <= u + moved[ci] + moved[cj] + tol]
    if len(cand) * b > MAX_CANDIDATE_WORK and b > 1:  # far relative motion: smaller blocks, tighter bounds
        half = b // 2
        first = block_minimum(block[:half], best)
        second = block_minimum(block[half:], best if first is None else first[0])
        if second is not None:
            return second[0], second[1] + half, second[2], second[3]
        return first
    ii, jj = _sorted_pairs(cand)
    got = _exact(block, ii, jj)
    if got is None or not got[0] < best:
        return None
    return got[0], got[1], int(ii[got[2]]), int(jj[got[2]])
