"""Candidate pairs for the inter-vehicle terms: a Verlet list, so that a step costs O(N) for any fleet size.

The repulsion of follower j sums over the vehicles i closer than the outer radius R_c. The list keeps
every ordered pair (j, i) with a non-zero weight ``w_ji`` closer than ``R_c + skin`` at the positions it
was built from; it stays a superset of the pairs within R_c until some vehicle has moved ``skin / 2``,
when it is built again. The pairs are in row-major order (j, then i ascending), so the sums over the list
add the same terms in the same order whatever the list's age.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from quadfleet.components.kernel import law

#: the list's margin beyond R_c (m): a rebuild when some vehicle has moved half of it
DEFAULT_SKIN = 0.5


class PairList(NamedTuple):
    """A Verlet list of ordered pairs: ``rows[:count[0]]`` receive from ``cols[:count[0]]``."""

    rows: np.ndarray  # int64 (capacity,)
    cols: np.ndarray  # int64 (capacity,)
    count: np.ndarray  # int64 (1,): pairs in the list; -1: to be built
    reference: np.ndarray  # (N, 3) the positions it was built from


def new_pair_list(n: int, weights: np.ndarray) -> PairList:
    """An empty list for ``n`` vehicles, large enough for every pair with a non-zero weight."""
    capacity = max(int(np.count_nonzero(weights)), 1)
    return PairList(
        np.zeros(capacity, dtype=np.int64),
        np.zeros(capacity, dtype=np.int64),
        np.full(1, -1, dtype=np.int64),
        np.zeros((n, 3)),
    )


@law(allocates=True)
def build_pairs(pairs: PairList, p: np.ndarray, weights: np.ndarray, reach: float) -> None:
    """Every ordered pair with a non-zero weight within ``reach`` of each other at ``p``, row-major."""
    n = p.shape[0]
    count = 0
    reach2 = reach * reach
    for j in range(n):
        dx = p[:, 0] - p[j, 0]
        dy = p[:, 1] - p[j, 1]
        dz = p[:, 2] - p[j, 2]
        near = np.flatnonzero(np.logical_and(dx * dx + dy * dy + dz * dz < reach2, weights[j] != 0.0))
        m = near.shape[0]
        pairs.rows[count : count + m] = j
        pairs.cols[count : count + m] = near
        count += m
    pairs.count[0] = count
    pairs.reference[:, :] = p


@law(allocates=True)
def refresh_pairs(pairs: PairList, p: np.ndarray, weights: np.ndarray, radius: float, skin: float) -> None:
    """Keep the list valid for ``radius``: rebuild it when some vehicle moved ``skin / 2`` since it was built
    (or it never was)."""
    if pairs.count[0] >= 0:
        d = p - pairs.reference
        if np.max(d[:, 0] * d[:, 0] + d[:, 1] * d[:, 1] + d[:, 2] * d[:, 2]) < 0.25 * skin * skin:
            return
    build_pairs(pairs, p, weights, radius + skin)
