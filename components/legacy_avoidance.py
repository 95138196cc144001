"""The avoidance barrier B-hat of eq. (5), its derivative, and the APF vector shared by every method.

Spec §1.5 and §2.3 (resolution R-a): the printed integral of B-hat does not exist and the printed
division by velocity is singular, so the avoidance term is the velocity-level artificial-potential-field
vector

    A_j = sum_k f1 (.) Bh(l_jk; Rb, Ra) (p_j - c_k) + sum_{i != j} w_ji f2 (.) Bh(m_ji; Rd, Rc) (p_j - p_i)

(pointing away from obstacles and close vehicles) with its exact time derivative A_dot. ``Bh`` is
evaluated at ``d_eff = max(d, r + clamp (R - r))`` and stays active inside the inner radius (spec §1.5,
guards 1 and 2); while the clamp is active ``Bh`` is constant, so its derivative is taken as 0 there.
"""

from __future__ import annotations

import numpy as np


def barrier(d: np.ndarray, r: float | np.ndarray, R: float | np.ndarray) -> np.ndarray:
    """B-hat(d; r, R) = 4 (R^2 - r^2)(R^2 - d^2) / (d^2 - r^2)^3 on (r, R), else 0 (eq. 5, as printed)."""
    d = np.asarray(d, dtype=float)
    inside = (d > r) & (d < R)
    d2 = np.where(inside, d * d, 0.0)
    den = np.where(inside, (d2 - r * r) ** 3, 1.0)
    return np.where(inside, 4.0 * (R * R - r * r) * (R * R - d2) / den, 0.0)


def barrier_derivative(d: np.ndarray, r: float | np.ndarray, R: float | np.ndarray) -> np.ndarray:
    """dB-hat/dd = -8 d (R^2 - r^2)(3R^2 - r^2 - 2d^2) / (d^2 - r^2)^4 on (r, R), else 0 (spec §1.5 [D])."""
    d = np.asarray(d, dtype=float)
    inside = (d > r) & (d < R)
    d2 = np.where(inside, d * d, 0.0)
    den = np.where(inside, (d2 - r * r) ** 4, 1.0)
    return np.where(inside, -8.0 * d * (R * R - r * r) * (3 * R * R - r * r - 2 * d2) / den, 0.0)


def potential(d: np.ndarray, r: float, R: float) -> np.ndarray:
    """V(d) = ((R^2 - d^2)/(d^2 - r^2))^2 on (r, R), 0 for d >= R; dV/dd = -d B-hat(d) (spec §1.5)."""
    d = np.asarray(d, dtype=float)
    inside = (d > r) & (d < R)
    d2 = np.where(inside, d * d, 0.0)
    den = np.where(inside, d2 - r * r, 1.0)
    return np.where(inside, ((R * R - d2) / den) ** 2, 0.0)


def clamped_barrier(
    d: np.ndarray, r: float | np.ndarray, R: float | np.ndarray, clamp: float
) -> tuple[np.ndarray, np.ndarray]:
    """B-hat and dB-hat/dd at d_eff = max(d, r + clamp (R - r)); derivative 0 where clamped.

    With ``clamp = 0`` this is the printed function (0 inside the inner radius, unbounded near it).
    """
    d = np.asarray(d, dtype=float)
    if clamp <= 0.0:
        return barrier(d, r, R), barrier_derivative(d, r, R)
    floor = r + clamp * (np.asarray(R, dtype=float) - r)
    clamped = d < floor
    d_eff = np.where(clamped, floor, d)
    return barrier(d_eff, r, R), np.where(clamped, 0.0, barrier_derivative(d_eff, r, R))


def _pair_terms(rel_p: np.ndarray, rel_v: np.ndarray, r, R, clamp: float) -> tuple[np.ndarray, np.ndarray]:
    """B-hat(|r|) r and its time derivative [B I + (B'/d) r r^T] r_dot for relative vectors (..., 3)."""
    d = np.sqrt(np.sum(rel_p * rel_p, axis=-1))
    B, dB = clamped_barrier(d, r, R, clamp)
    safe_d = np.where(d > 0.0, d, 1.0)
    radial = np.sum(rel_p * rel_v, axis=-1)
    term = B[..., None] * rel_p
    term_dot = B[..., None] * rel_v + (dB / safe_d * radial)[..., None] * rel_p
    return term, term_dot


def active_pair_terms(
    d: np.ndarray, rel_p: np.ndarray, rel_v: np.ndarray, r, R, clamp: float
) -> tuple[np.ndarray, np.ndarray]:
    """:func:`_pair_terms` for pairs known to be active (:func:`active_pairs`), with their distances ``d``.

    On such pairs ``d_eff = max(d, r + clamp (R - r))`` lies in (r, R), so the masks of :func:`barrier` and
    :func:`barrier_derivative` are all true and drop out: the same expressions, evaluated in the same
    order, give the same values with a third of the numpy calls.
    """
    clamped = None
    if clamp > 0.0:
        floor = r + clamp * (np.asarray(R, dtype=float) - r)
        clamped = d < floor
        d_eff = np.where(clamped, floor, d)
    else:
        d_eff = d
    d2 = d_eff * d_eff
    K = R * R - r * r
    base = d2 - r * r
    B = 4.0 * K * (R * R - d2) / base**3
    dB = -8.0 * d_eff * K * (3 * R * R - r * r - 2 * d2) / base**4
    if clamped is not None:
        dB = np.where(clamped, 0.0, dB)
    safe_d = np.where(d > 0.0, d, 1.0)
    radial = np.add.reduce(rel_p * rel_v, -1)
    Bc = B[:, None]
    return Bc * rel_p, Bc * rel_v + (dB / safe_d * radial)[:, None] * rel_p


def pair_sums(
    rows: np.ndarray,
    d: np.ndarray,
    rel_p: np.ndarray,
    rel_v: np.ndarray,
    r,
    R,
    clamp: float,
    n: int,
    pair_weights: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Per-row sums of B-hat(|r|) r and its time derivative over a list of active pairs, (n, 3) each.

    ``rows`` (M,) is the agent j of each pair (non-decreasing, as ``np.nonzero`` lists them), ``d`` (M,)
    the distances, ``rel_p``, ``rel_v`` (M, 3) the relative positions and velocities, ``r``, ``R`` the radii
    (scalars or (M,)), ``pair_weights`` (M,) optional w_ji; every pair must be active
    (:func:`active_pairs`). The terms are accumulated in list order (``np.add.at`` is sequential), so
    this gives, bit for bit, the sums over all pairs that :func:`obstacle_apf` and :func:`vehicle_apf`
    form (every inactive pair adds an exact 0 there).
    """
    term, term_dot = active_pair_terms(d, rel_p, rel_v, r, R, clamp)
    if pair_weights is not None:
        w = pair_weights[:, None]
        term = w * term
        term_dot = w * term_dot
    S = np.zeros((n, 3))
    S_dot = np.zeros((n, 3))
    np.add.at(S, rows, term)
    np.add.at(S_dot, rows, term_dot)
    return S, S_dot


def active_pairs(d: np.ndarray, r, R, clamp: float) -> np.ndarray:
    """Mask of the pairs at distance ``d`` whose clamped barrier or its derivative can be non-zero.

    B-hat at ``d_eff = max(d, r + clamp (R - r))`` is non-zero only for ``r < d_eff < R``: ``d < R`` with
    the clamp (``d_eff > r`` always), ``r < d < R`` without it (:func:`clamped_barrier`).
    """
    if clamp > 0.0:
        return d < R
    return (d > r) & (d < R)


def obstacle_apf(
    positions: np.ndarray,
    velocities: np.ndarray,
    centers: np.ndarray,
    inner: np.ndarray,
    outer: np.ndarray,
    weight: np.ndarray,
    clamp: float,
) -> tuple[np.ndarray, np.ndarray]:
    """Obstacle part of A_j and A_dot_j: sum_k f1 (.) B-hat(l_jk)(p_j - c_k); shapes (N,3) -> (N,3)."""
    if len(centers) == 0:
        z = np.zeros_like(positions)
        return z, z.copy()
    rel_p = positions[:, None, :] - centers[None, :, :]  # (N, K, 3)
    rel_v = np.broadcast_to(velocities[:, None, :], rel_p.shape)
    term, term_dot = _pair_terms(rel_p, rel_v, inner[None, :], outer[None, :], clamp)
    return weight * term.sum(axis=1), weight * term_dot.sum(axis=1)


def vehicle_apf(
    positions: np.ndarray,
    velocities: np.ndarray,
    pair_weights: np.ndarray,
    inner: float,
    outer: float,
    weight: np.ndarray,
    clamp: float,
) -> tuple[np.ndarray, np.ndarray]:
    """Inter-vehicle repulsion part of A_j and A_dot_j: sum_i w_ji f2 (.) B-hat(m_ji)(p_j - p_i).

    ``pair_weights`` is the (N, N) matrix w_ji with a zero diagonal (all ones off the diagonal for
    all-pairs, sensing-based repulsion; the adjacency matrix for the paper's neighbours-only variant).
    """
    rel_p = positions[:, None, :] - positions[None, :, :]  # (N, N, 3): p_j - p_i
    rel_v = velocities[:, None, :] - velocities[None, :, :]
    term, term_dot = _pair_terms(rel_p, rel_v, inner, outer, clamp)
    w = pair_weights[:, :, None]
    return weight * (w * term).sum(axis=1), weight * (w * term_dot).sum(axis=1)


def min_pair_distance(positions: np.ndarray) -> float:
    """Smallest distance over all pairs of rows of ``positions`` (inf for fewer than two)."""
    n = len(positions)
    if n < 2:
        return float("inf")
    diff = positions[:, None, :] - positions[None, :, :]
    d = np.sqrt(np.sum(diff * diff, axis=-1))
    d[np.diag_indices(n)] = np.inf
    return float(d.min())
