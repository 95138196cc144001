"""Local formation errors of the consensus graph (spec §2.1), shared by every outer-loop method.

    e_pj = sum_i a_ji (p_j - p_i - (D_j - D_i)) + b_j (p_j - p0 - D_j)
    e_vj = sum_i a_ji (v_j - v_i)               + b_j (v_j - v0)

Stacked, e_p = (H (x) I3) xi with H = L + B and the true formation error xi_j = p_j - p0 - D_j.
"""

from __future__ import annotations

import numpy as np


def formation_error(positions: np.ndarray, offsets: np.ndarray, leader_position: np.ndarray) -> np.ndarray:
    """xi_j = p_j - p0 - D_j, shape (N, 3): the true formation error used by the metrics."""
    return positions - leader_position[None, :] - offsets


def consensus_matrix(adjacency: np.ndarray, pinning: np.ndarray) -> np.ndarray:
    """H = L + B = diag(sum_i a_ji + b_j) - A, shape (N, N) (spec §1.4); constant: build it once."""
    return np.diag(adjacency.sum(axis=1) + pinning) - adjacency


def local_errors_from_matrix(
    H: np.ndarray,
    positions: np.ndarray,
    velocities: np.ndarray,
    offsets: np.ndarray,
    leader_position: np.ndarray,
    leader_velocity: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """(e_p, e_v) = (H xi, H (v - v0)) for a prebuilt ``H = consensus_matrix(...)`` (the step-path form)."""
    xi = positions - leader_position
    xi -= offsets
    return H @ xi, H @ (velocities - leader_velocity)


def local_errors(
    positions: np.ndarray,
    velocities: np.ndarray,
    adjacency: np.ndarray,
    pinning: np.ndarray,
    offsets: np.ndarray,
    leader_position: np.ndarray,
    leader_velocity: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """(e_p, e_v), each (N, 3), computed only from graph neighbours and the pinned leader.

    Written as H @ xi, which equals the neighbour sums above because (L xi)_j only involves
    the rows i with a_ji != 0 and (B xi)_j only the leader when b_j != 0. Components build H once
    (:func:`consensus_matrix`) and call :func:`local_errors_from_matrix`.
    """
    H = consensus_matrix(adjacency, pinning)
    return local_errors_from_matrix(H, positions, velocities, offsets, leader_position, leader_velocity)


def weighted_degree(adjacency: np.ndarray, pinning: np.ndarray) -> np.ndarray:
    """d_bar_j = sum_i a_ji + b_j, shape (N,)."""
    return adjacency.sum(axis=1) + pinning


def held_local_errors(
    e_p: np.ndarray, e_v: np.ndarray, weights: np.ndarray, fresh: np.ndarray, held: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """The local errors when some messages are replaced by held (older) values (docs/faults.md, "hold").

    ``e_p``, ``e_v`` (N, 3) are the errors with every message current (``local_errors_from_matrix``).
    Message k is one sender's ``[p, v]`` (a neighbour i, or the leader's ``[p0, v0]``) as received by
    follower r_k; ``weights`` (N, M) has ``W[r_k, k] = a_{r_k i}`` (or ``b_{r_k}``) and zeros elsewhere,
    ``fresh`` (M, 6) the sender's current values, ``held`` (M, 6) those the receiver uses instead.
    ``e_pj`` is linear in each sender's value with coefficient ``-a_ji`` (``-b_j`` for p0), so

        e_pj = sum_i a_ji((p_j - D_j) - (P_ji - D_i)) + b_j((p_j - D_j) - P0_j)
             = (H xi)_j + sum_k W[j, k] (p_fresh,k - p_held,k)

    and the same for the velocities. Returns the corrected ``(e_p, e_v)``; a row without a held message
    adds exact zeros (its bits are those of the current-message errors).
    """
    c = weights @ (fresh - held)
    return e_p + c[:, :3], e_v + c[:, 3:]
