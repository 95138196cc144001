"""The velocity-level avoidance vector of every follower: obstacles and inter-vehicle repulsion.

    A_j = f1 (.) sum_k B(l_jk; R_b,k, R_a,k) (p_j - c_k) + f2 (.) sum_i w_ji B(m_ji; R_d, R_c) (p_j - p_i)

with the barrier ``B`` of eq. (5) (``quadfleet.components.barrier``), ``l_jk = |p_j - c_k|``,
``m_ji = |p_j - p_i|``, the per-axis weights f1, f2 and the pair weights ``w_ji`` (1 for every other
vehicle: sensing-based repulsion; or ``a_ji``: the paper's neighbours only), and its exact time derivative
``A_dot_j``. A points away from obstacles and close vehicles. The vehicle pairs come from a Verlet list
(``quadfleet.components.neighbours``); pairs outside their band add exact zeros.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from quadfleet.components.barrier import BarrierFloor, barrier_term, connectivity_term
from quadfleet.components.kernel import any_of, law, rows, scatter_add2
from quadfleet.components.neighbours import PairList, refresh_pairs
from quadfleet.components.vec import add3, const3, dot3, mul3, put3, sub3, vec3


class Obstacles(NamedTuple):
    """Spherical obstacles and the (follower, obstacle) pairs (all of them, follower-major)."""

    centers: np.ndarray  # (K, 3) c_k
    inner: np.ndarray  # (K,) R_b
    outer: np.ndarray  # (K,) R_a
    rows: np.ndarray  # int64 (N K,) follower of pair q
    cols: np.ndarray  # int64 (N K,) obstacle of pair q


class Repulsion(NamedTuple):
    """The inter-vehicle band and the pair weights."""

    inner: float  # R_d
    outer: float  # R_c
    weights: np.ndarray  # (N, N) w_ji, zero diagonal
    skin: float  # margin of the Verlet list (m)


class AvoidanceWork(NamedTuple):
    obstacle_sum: np.ndarray  # (N, 3) sum_k B r
    obstacle_rate: np.ndarray
    vehicle_sum: np.ndarray  # (N, 3) sum_i w B r
    vehicle_rate: np.ndarray


def obstacle_pairs(centers: np.ndarray, inner: np.ndarray, outer: np.ndarray, n: int) -> Obstacles:
    k = centers.shape[0]
    rows_, cols_ = np.divmod(np.arange(n * k, dtype=np.int64), max(k, 1))
    return Obstacles(np.ascontiguousarray(centers, dtype=float).reshape(-1, 3), inner.astype(float),
                     outer.astype(float), rows_, cols_)  # fmt: skip


def new_avoidance_work(n: int) -> AvoidanceWork:
    return AvoidanceWork(*(np.zeros((n, 3)) for _ in range(4)))


@law
def obstacle_sums(ob: Obstacles, floor: BarrierFloor, p, v, w: AvoidanceWork) -> None:
    """``sum_k B(l_jk) (p_j - c_k)`` and its rate into ``w`` (zero where no obstacle band holds a follower)."""
    w.obstacle_sum[:, :] = 0.0
    w.obstacle_rate[:, :] = 0.0
    hit = False
    for q in rows(0, ob.rows.shape[0]):
        rel = sub3(vec3(p, ob.rows[q]), vec3(ob.centers, ob.cols[q]))
        hit = np.logical_or(hit, dot3(rel, rel) < ob.outer[ob.cols[q]] * ob.outer[ob.cols[q]])
    if not any_of(hit):
        return
    for q in rows(0, ob.rows.shape[0]):
        j, k = ob.rows[q], ob.cols[q]
        term, rate = barrier_term(sub3(vec3(p, j), vec3(ob.centers, k)), vec3(v, j), ob.inner[k], ob.outer[k], floor)
        for c in range(3):
            scatter_add2(w.obstacle_sum, j, c, term[c])
            scatter_add2(w.obstacle_rate, j, c, rate[c])


@law
def vehicle_sums(rep: Repulsion, pairs: PairList, floor: BarrierFloor, p, v, w: AvoidanceWork) -> None:
    """``sum_i w_ji B(m_ji) (p_j - p_i)`` and its rate into ``w``, over the Verlet list's pairs."""
    w.vehicle_sum[:, :] = 0.0
    w.vehicle_rate[:, :] = 0.0
    refresh_pairs(pairs, p, rep.weights, rep.outer, rep.skin)
    count = pairs.count[0]
    hit = False
    for q in rows(0, count):
        rel = sub3(vec3(p, pairs.rows[q]), vec3(p, pairs.cols[q]))
        hit = np.logical_or(hit, dot3(rel, rel) < rep.outer * rep.outer)
    if not any_of(hit):
        return
    for q in rows(0, count):
        j, i = pairs.rows[q], pairs.cols[q]
        term, rate = barrier_term(sub3(vec3(p, j), vec3(p, i)), sub3(vec3(v, j), vec3(v, i)), rep.inner, rep.outer,
                                  floor)  # fmt: skip
        weight = rep.weights[j, i]
        for c in range(3):
            scatter_add2(w.vehicle_sum, j, c, weight * term[c])
            scatter_add2(w.vehicle_rate, j, c, weight * rate[c])


@law
def avoidance(ob: Obstacles, rep: Repulsion, pairs: PairList, f1, f2, floor: BarrierFloor, p, v, w: AvoidanceWork,
              A, A_dot) -> None:  # fmt: skip
    """``A`` and ``A_dot`` (N, 3): ``f1 (.) obstacle sums + f2 (.) vehicle sums``."""
    obstacle_sums(ob, floor, p, v, w)
    vehicle_sums(rep, pairs, floor, p, v, w)
    for j in rows(0, p.shape[0]):
        put3(A, j, add_weighted(f1, vec3(w.obstacle_sum, j), f2, vec3(w.vehicle_sum, j)))
        put3(A_dot, j, add_weighted(f1, vec3(w.obstacle_rate, j), f2, vec3(w.vehicle_rate, j)))


@law
def add_weighted(f1, a, f2, b):
    """``f1 (.) a + f2 (.) b`` for per-axis weights (3,)."""
    return add3(mul3(const3(f1), a), mul3(const3(f2), b))


@law
def attraction(edges_rows, weights, msg_p, msg_v, f3, r: float, R: float, clamp: float, p, v, A,
               A_dot) -> None:  # fmt: skip
    """Subtract the connectivity attraction ``f3 (.) sum_q w_q B~(|p_j - P_q|) (p_j - P_q)`` (and its rate)
    over the graph edges from ``A``, ``A_dot``: neighbours drifting towards the communication radius R pull."""
    for q in rows(0, edges_rows.shape[0]):
        j = edges_rows[q]
        term, rate = connectivity_term(sub3(vec3(p, j), vec3(msg_p, q)), sub3(vec3(v, j), vec3(msg_v, q)), r, R,
                                       clamp)  # fmt: skip
        for c in range(3):
            scatter_add2(A, j, c, -f3[c] * weights[q] * term[c])
            scatter_add2(A_dot, j, c, -f3[c] * weights[q] * rate[c])
