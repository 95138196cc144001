"""Braking-distance safety filter on the thrust vector U (Mode C, thrust actuation; docs/safety.md).

Why: in actuation ``thrust`` the commanded ``U`` is limited (thrust ``[0.2, 4] m g``, tilt <= 60 deg) and
has to wait for the attitude loop, so the velocity-level barrier (which starts to act at ``R_c = 3`` m,
weight 0.0015) cannot stop a pair that closes at 12 m/s: in ``physical`` followers 2 and 3 would cross
at 0.53 m. The filter is a decentralised control-barrier-function projection of each
follower's ``U`` *before* the limits, on the braking-distance barrier of every ordered pair (j, i) of a
follower j and a vehicle i it senses (the repulsion's pairs: every other vehicle, or its graph neighbours):

    r = p_j - p_i,  d = |r|,  n = r/d,  v_c = -n^T (v_j - v_i)   (closing speed, > 0 when approaching)
    h = d - R - tau v_c - v_c^2 / (2 a_b)                         (distance left after braking at a_b)

With ``s = n^T (a_j - a_i)`` (separating relative acceleration) and ``|v_perp|^2 = |v_j - v_i|^2 - v_c^2``,
``v_c' = -s - |v_perp|^2/d`` and, for ``v_c > 0``, ``h' = -v_c + (tau + v_c/a_b)(s + |v_perp|^2/d)``.
The CBF condition ``h' >= -alpha h`` is then ``s >= b`` with

    b = (v_c - alpha h) / (tau + v_c/a_b) - |v_perp|^2 / d        (< a_b on h >= 0: bounded demand)

split equally between the two vehicles (the usual decentralised split: each vehicle, knowing only the
pair's relative state, guarantees its half ``n^T a_j >= b/2``; the partner, seeing ``-n``, does the same).
With the plant ``m a = m g e3 - U`` the smallest change of ``U_j`` meeting the half-constraint of one pair
is ``U_j <- U_j - m_j delta n``, ``delta = max(0, b/2 - n^T a_j)``; the corrections of several active
pairs are summed (an over-approximation of the exact projection, conservative where constraints share a
direction). Pairs that separate (``v_c <= 0``) are never touched, nor pairs whose constraint already holds.

``a_b`` is the relative braking the limited thrust can always give (each vehicle's worst direction is
down, ``(1 - thrust_min_factor) g``), ``tau`` the attitude-loop latency before a new thrust direction acts.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from quadfleet.components.kernel import law, rows, scatter_add, scatter_add2, select
from quadfleet.components.vec import dot3, scale3, sub3, vec3, vector


class SafetyParams(NamedTuple):
    on: bool  # the filter is configured
    radius: float  # R (m), the distance kept
    brake: float  # a_b (m/s^2), the relative braking the limited thrust always gives
    latency: float  # tau (s), the attitude latency before a new thrust direction acts
    alpha: float  # CBF rate (1/s)
    rows: np.ndarray  # int64 ordered pairs (j, i), i != j, i sensed by j: the receiver j
    cols: np.ndarray  # int64 the other vehicle i


@law
def braking_barrier(d, v_c, radius: float, brake: float, latency: float):
    """``h = d - R - tau v_c - v_c^2/(2 a_b)`` for closing speeds ``v_c >= 0`` (negative ``v_c`` count as 0)."""
    vc = np.maximum(v_c, 0.0)
    return d - radius - latency * vc - vc * vc / (2.0 * brake)


@law
def separation_demand(d, v_c, v_perp2, radius: float, brake: float, latency: float, alpha: float):
    """The separating relative acceleration ``b`` the CBF condition ``h' >= -alpha h`` needs (``v_c > 0``):
    ``b = (v_c - alpha h)/(tau + v_c/a_b) - |v_perp|^2/d``; the pair constraint is ``n^T (a_j - a_i) >= b``."""
    h = braking_barrier(d, v_c, radius, brake, latency)
    return (v_c - alpha * h) / (latency + v_c / brake) - v_perp2 / d


@law
def filter_thrust_vectors(s: SafetyParams, U, p, v, mass, gravity: float, correction, active) -> None:
    """Project every row of ``U`` (N, 3) onto its pairs' braking-barrier half-constraints, in place.

    ``correction`` (N, 3) and ``active`` (N,) are scratch and result: ``active[j] = 1`` where follower j's
    U was changed. The nominal acceleration is ``g e3 - U/m``; for each closing pair with an unmet
    half-constraint ``n^T a_j >= b/2`` the correction ``m_j (b/2 - n^T a_j) n`` is added (summed over the
    pairs of a follower) and subtracted from U.
    """
    n = U.shape[0]
    correction[:, :] = 0.0
    active[:] = 0.0
    for q in rows(0, s.rows.shape[0]):
        j, i = s.rows[q], s.cols[q]
        a_j = sub3(vector(0.0, 0.0, gravity), scale3(1.0 / mass[j], vec3(U, j)))
        r = sub3(vec3(p, j), vec3(p, i))
        w = sub3(vec3(v, j), vec3(v, i))
        d = np.sqrt(dot3(r, r))
        rw = dot3(r, w)
        v_c = -rw / np.maximum(d, 1e-300)
        h = braking_barrier(d, v_c, s.radius, s.brake, s.latency)
        # a correction needs b/2 > n^T a_j >= -|a_j| and b <= (v_c - alpha h)/(tau + v_c/a_b)
        reach = v_c + 2.0 * np.sqrt(dot3(a_j, a_j)) * (s.latency + v_c / s.brake)
        near = np.logical_and(rw < 0.0, s.alpha * h < reach)
        safe_d = select(d > 0.0, d, 1.0)
        normal = scale3(1.0 / safe_d, r)
        v_perp2 = np.maximum(dot3(w, w) - v_c * v_c, 0.0)
        b = separation_demand(safe_d, v_c, v_perp2, s.radius, s.brake, s.latency, s.alpha)
        delta = select(near, 0.5 * b - dot3(normal, a_j), 0.0)
        on = delta > 0.0
        push = select(on, mass[j] * delta, 0.0)
        for c in range(3):
            scatter_add2(correction, j, c, push * normal[c])
        scatter_add(active, j, select(on, 1.0, 0.0))
    for j in rows(0, n):
        for c in range(3):
            U[j, c] = U[j, c] - correction[j, c]
