"""The run's collision monitor: a follower inside an obstacle body, or two followers touching, stops the run.

A cheap conservative movement bound decides when the exact test must run (docs/architecture.md).
"""

from __future__ import annotations

import math

import numpy as np

from quadfleet.errors import DivergenceError

#: relative slack of the monitor's bounds: covers every rounding in them (each below 1e-14 relative)
MONITOR_SLACK = 1e-12
#: absolute slack of the monitor's bounds (m): covers underflow in the squares of tiny differences
MONITOR_TINY = 1e-150


#: relative slack of the k-d tree's search radius (the exact test filters what it returns)
SEARCH_SLACK = 1e-9


def close_pairs(p: np.ndarray, radius: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(a, b, d2)``: every pair ``a < b`` of rows of ``p`` (N, 3) within ``radius`` (and perhaps a few
    slightly farther), from scipy's k-d tree, with ``d2 = sum((p_a - p_b)^2)`` computed as the all-pairs
    test computes it, so that both tests decide alike."""
    from scipy.spatial import cKDTree  # imported on first use: small fleets never need scipy (start-up)

    pairs = cKDTree(p).query_pairs(radius * (1.0 + SEARCH_SLACK), output_type="ndarray")
    a, b = pairs[:, 0].astype(np.intp), pairs[:, 1].astype(np.intp)
    diff = p[a] - p[b]
    return a, b, np.add.reduce(diff * diff, -1)


def _lower(x: float) -> float:
    """``x`` lowered by the monitor's slack: below the exact value of the difference ``x`` was rounded from."""
    return x - MONITOR_SLACK * abs(x) - MONITOR_TINY


class SafetyMonitor:
    """Stops the run when a follower is inside an obstacle's body or two followers touch.

    The decision and the message are those of the plain test (kept in :meth:`exact_obstacles` /
    :meth:`exact_pairs`): squared distances, a follower inside an obstacle if ``d2 < body^2`` (the first
    follower, then obstacle, in index order), two followers touching if the smallest pair ``d2`` is below
    ``(2 vehicle_radius)^2`` (the closest pair, the first in (i, j) order on ties).

    Running that test every step would cost ~10 us at N = 6 and ~5 ms at N = 384, so the monitor runs it
    only when a cheap conservative bound cannot exclude a crash (a Verlet-list argument):

    * After each exact test it keeps the positions ``ref`` it tested and lower bounds of the margins there,
      ``M_o <= min_jk (d_jk - b_k)`` (follower to obstacle centre, minus the body radius) and
      ``M_p <= min_ij (d_ij - 2 r) / 2`` (between followers, minus the contact distance, halved).
    * Each step the step loop computes ``moved >= max_j |p_j - ref_j|`` (``steploop.largest_movement``).
      By the triangle inequality ``d_jk(now) >= d_jk(ref) - moved`` and ``d_ij(now) >= d_ij(ref) -
      2 moved``, so ``moved < M_o`` proves that no follower is in an obstacle body and ``moved < M_p``
      that no two followers touch: the plain test would not raise, and the step is done.
    * Otherwise the plain test of the part not proven safe runs on the current positions (raising exactly
      as before), which become the new ``ref`` with its margin recomputed; the other part's margin is
      carried over as ``M - moved``, still a lower bound at the new ``ref``.
    * The step loop flags the steps where the bound does not hold (``steploop.movement_flag``); only then
      does Python call :meth:`check`, which computes the same bound and runs the exact tests it needs.

    Every bound is shrunk by ``MONITOR_SLACK`` (relative) and ``MONITOR_TINY`` (absolute), far more
    than the rounding of the squared distances, square roots and products involved (< 1e-14 relative),
    so the bound proves the plain test's floating-point outcome, not only the real-number one: the monitor
    raises at exactly the calls, with exactly the messages, of the plain test. Non-finite positions make
    every bound NaN (comparisons false), so they always take the plain test.

    Above ``TREE_MIN_FOLLOWERS`` followers the plain pair test takes its pairs from the k-d tree
    (:func:`quadfleet.components.neighbours.pair_distances2`) within ``2 r + 2 PAIR_SKIN`` instead of all
    N (N - 1) / 2 pairs; the closest pair below the contact distance, if any, is among them with the
    same squared distance, and every other pair is farther than the search radius, which bounds the
    margin. Non-finite positions use the all-pairs form (its NaN semantics: argmin picks a NaN first).
    """

    #: above this many followers the exact pair test uses the k-d tree (the two cost the same near 48)
    TREE_MIN_FOLLOWERS = 48
    #: the tree pair test searches to 2 r + 2 PAIR_SKIN, so its margin can be up to PAIR_SKIN (m)
    PAIR_SKIN = 1.0

    def __init__(self, sc: dict):
        obs = sc["obstacles"]
        self.centers = np.array([o["center"] for o in obs], dtype=float).reshape(-1, 3)
        self.body = np.array([o["body_radius"] for o in obs], dtype=float)
        self.body2 = self.body**2
        self.pair_limit = 2.0 * float(sc["safety"]["vehicle_radius"])
        self.pair_limit2 = self.pair_limit**2  # the plain test's threshold, the same double every call
        n = len(sc["fleet"]["initial_position"])
        self.n = n
        self.use_tree = n > self.TREE_MIN_FOLLOWERS
        self._iu: tuple[np.ndarray, np.ndarray] | None = None if self.use_tree else np.triu_indices(n, 1)
        self.check_pairs = self.pair_limit > 0 and n >= 2
        self.check_obstacles = len(self.centers) > 0
        self.search_radius = self.pair_limit + 2.0 * self.PAIR_SKIN
        #: the positions of the last exact test
        self.reference = np.zeros((n, 3))
        inf = float("inf")
        #: lower bounds of the obstacle and pair margins at the reference; no exact test yet: -inf forces
        #: one; a part that is never checked is safe forever (+inf)
        self.margins = np.array([-inf if self.check_obstacles else inf, -inf if self.check_pairs else inf])
        self.exact_obstacle_checks = 0
        self.exact_pair_checks = 0

    @property
    def iu(self) -> tuple[np.ndarray, np.ndarray]:
        """``np.triu_indices(N, 1)``, the pairs of the all-pairs test (built on first use above the tree size)."""
        if self._iu is None:
            self._iu = np.triu_indices(self.n, 1)
        return self._iu

    @property
    def obstacle_margin(self) -> float:
        return float(self.margins[0])

    @property
    def pair_margin(self) -> float:
        return float(self.margins[1])

    def check(self, t: float, p: np.ndarray) -> None:
        """Raise :class:`DivergenceError` if a follower is in an obstacle body or two followers touch."""
        from quadfleet.cosim.steploop import largest_movement

        moved = largest_movement(p, self.reference, MONITOR_SLACK, MONITOR_TINY)  # NaN for non-finite positions
        obstacles_safe = moved < self.margins[0]
        pairs_safe = moved < self.margins[1]
        if obstacles_safe and pairs_safe:
            return
        # the plain test of what the bound cannot exclude, in the plain order (obstacles first)
        m_o = _lower(self.margins[0] - moved) if obstacles_safe else self.exact_obstacles(t, p)
        m_p = _lower(self.margins[1] - moved) if pairs_safe else self.exact_pairs(t, p)
        self.reference[...] = p
        if self.check_obstacles:
            self.margins[0] = m_o
        if self.check_pairs:
            self.margins[1] = m_p

    def exact_obstacles(self, t: float, p: np.ndarray) -> float:
        """The plain follower-obstacle test at ``p``; return a lower bound of min (d_jk - b_k) (-inf if NaN)."""
        if not self.check_obstacles:
            return float("inf")
        self.exact_obstacle_checks += 1
        rel = p[:, None, :] - self.centers[None, :, :]
        d2 = (rel * rel).sum(-1)
        if (d2 < self.body2).any():
            j, k = map(int, np.argwhere(d2 < self.body2)[0])
            raise DivergenceError(
                t,
                f"follower {j + 1} crashed into obstacle {k + 1} "
                f"(distance {np.sqrt(d2[j, k]):.3f} m < body radius {self.body[k]} m)",
            )
        gap = np.sqrt(d2) * (1.0 - MONITOR_SLACK) - self.body * (1.0 + MONITOR_SLACK)
        return self._finite_or_minus_inf(float(gap.min()) - MONITOR_TINY)

    def exact_pairs(self, t: float, p: np.ndarray) -> float:
        """The plain follower-follower test at ``p``; return a lower bound of min (d_ij - 2 r) / 2."""
        if not self.check_pairs:
            return float("inf")
        self.exact_pair_checks += 1
        if self.use_tree and np.isfinite(p).all():
            a, b, d2 = close_pairs(p, self.search_radius)
            inside = d2 < self.pair_limit2
            if inside.any():
                a, b, d2 = a[inside], b[inside], d2[inside]
                m = int(np.lexsort((b, a, d2))[0])  # the smallest d2, first in (i, j) order, as argmin
                self._collided(t, int(a[m]), int(b[m]), d2[m])
            closest = min(math.sqrt(float(d2.min())), self.search_radius) if len(d2) else self.search_radius
        else:
            iu = self.iu
            diff = p[iu[0]] - p[iu[1]]
            d2 = (diff * diff).sum(-1)
            m = int(d2.argmin())
            if d2[m] < self.pair_limit2:
                self._collided(t, int(iu[0][m]), int(iu[1][m]), d2[m])
            closest = math.sqrt(float(d2[m]))
        gap = 0.5 * (closest * (1.0 - MONITOR_SLACK) - self.pair_limit * (1.0 + MONITOR_SLACK))
        return self._finite_or_minus_inf(gap - MONITOR_TINY)

    def _collided(self, t: float, i: int, j: int, d2: np.floating) -> None:
        raise DivergenceError(
            t, f"followers {i + 1} and {j + 1} collided (distance {np.sqrt(d2):.3f} m < {self.pair_limit} m)"
        )

    @staticmethod
    def _finite_or_minus_inf(x: float) -> float:
        return x if math.isfinite(x) else float("-inf")
