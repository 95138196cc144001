"""Braking-distance safety filter on the thrust vector U (Mode C, thrust actuation; docs/safety.md).

Why: in actuation ``thrust`` the commanded ``U`` is limited (thrust ``[0.2, 4] m g``, tilt <= 60 deg, spec
§2.10) and has to wait for the attitude loop, so the velocity-level barrier of spec §2.3 (which starts to
act at ``R_c = 3`` m, weight 0.0015) cannot stop a pair that closes at 12 m/s: in ``physical`` followers
2 and 3 cross at 0.53 m. The filter is a decentralised control-barrier-function projection of each
follower's ``U`` *before* the limits, on the braking-distance barrier of every ordered pair (j, i):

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
Pure functions, vectorised over the (N, N) ordered pairs; the pair terms are evaluated only on the
closing pairs inside the gate distance (none during formation flight: the cost is then one broadcast).
"""

from __future__ import annotations

import numpy as np


def braking_barrier(d: np.ndarray, v_c: np.ndarray, radius: float, a_brake: float, latency: float) -> np.ndarray:
    """``h = d - R - tau v_c - v_c^2/(2 a_b)`` for closing speeds ``v_c >= 0`` (docs/safety.md)."""
    vc = np.maximum(v_c, 0.0)
    return d - radius - latency * vc - vc * vc / (2.0 * a_brake)


def separation_demand(
    d: np.ndarray,
    v_c: np.ndarray,
    v_perp2: np.ndarray,
    radius: float,
    a_brake: float,
    latency: float,
    alpha: float,
) -> np.ndarray:
    """Required separating relative acceleration ``b`` of the CBF condition ``h' >= -alpha h`` (v_c > 0).

    ``b = (v_c - alpha h)/(tau + v_c/a_b) - |v_perp|^2/d`` (module docstring); the pair constraint is
    ``n^T (a_j - a_i) >= b``.
    """
    h = braking_barrier(d, v_c, radius, a_brake, latency)
    return (v_c - alpha * h) / (latency + v_c / a_brake) - v_perp2 / d


def filter_thrust_vector(
    U: np.ndarray,
    p: np.ndarray,
    v: np.ndarray,
    mass: np.ndarray,
    gravity: float,
    radius: float,
    a_brake: float,
    latency: float,
    alpha: float,
    pair_mask: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Project ``U`` (N, 3) onto the pairwise braking-barrier half-constraints; return ``(U_f, active)``.

    ``p``, ``v`` (N, 3) follower positions and velocities, ``mass`` (N,), ``pair_mask`` (N, N) bool of
    the pairs that are filtered (default: every i != j). ``active`` (N,) marks the followers whose ``U``
    was changed. ``U`` itself is not modified; when nothing is active ``U_f`` is ``U``.
    """
    n = U.shape[0]
    active = np.zeros(n, dtype=bool)
    if n < 2:
        return U, active
    a = U * (-1.0 / mass)[:, None]  # nominal accelerations g e3 - U/m
    a[:, 2] += gravity
    amag = np.sqrt(np.add.reduce(a * a, 1))  # |a_j| (N,)
    r = p[:, None, :] - p[None, :, :]
    w = v[:, None, :] - v[None, :, :]
    d2 = np.add.reduce(r * r, -1)
    rw = np.add.reduce(r * w, -1)
    # cheap per-pair gate: a correction needs b/2 > n^T a_j >= -|a_j| and b <= (v_c - alpha h)/(tau + v_c/a_b),
    # i.e. v_c > 0 and alpha h < v_c + 2 |a_j| (tau + v_c/a_b); the full demand is evaluated on those pairs only
    d = np.sqrt(d2)
    v_c = -rw / np.maximum(d, 1e-300)
    h = braking_barrier(d, v_c, radius, a_brake, latency)
    near = (rw < 0.0) & (alpha * h < v_c + 2.0 * amag[:, None] * (latency + v_c / a_brake))
    near &= ~np.eye(n, dtype=bool) if pair_mask is None else pair_mask
    if not np.count_nonzero(near):
        return U, active
    jj, ii = np.nonzero(near)
    d, v_c, ws = d[jj, ii], v_c[jj, ii], w[jj, ii]
    nrm = r[jj, ii] / d[:, None]
    v_perp2 = np.maximum(np.add.reduce(ws * ws, -1) - v_c * v_c, 0.0)
    b = separation_demand(d, v_c, v_perp2, radius, a_brake, latency, alpha)
    delta = 0.5 * b - np.add.reduce(nrm * a[jj], -1)
    on = delta > 0.0
    if not np.count_nonzero(on):
        return U, active
    jj, nrm, delta = jj[on], nrm[on], delta[on]
    corr = np.zeros((n, 3))
    np.add.at(corr, jj, (mass[jj] * delta)[:, None] * nrm)
    active[jj] = True
    return U - corr, active
