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
