"""An independent numpy reading of the quaternion algebra, as an oracle for tests.

The convention of the package: ``Q = [q1, q2, q3, eta]``, ``R(Q)`` maps inertial to body coordinates,
and the product is the paper's eq. (4) corrected so that ``R(Q1 (x) Q2) = R(Q2) R(Q1)``. Written from the
formulas, not from the laws it checks.
"""

from __future__ import annotations

import numpy as np


def skew(a: np.ndarray) -> np.ndarray:
    """S(a) with S(a) b = a x b; shape (..., 3) -> (..., 3, 3)."""
    a = np.asarray(a, dtype=float)
    z = np.zeros(a.shape[:-1])
    x, y, w = a[..., 0], a[..., 1], a[..., 2]
    return np.stack([np.stack([z, -w, y], -1), np.stack([w, z, -x], -1), np.stack([-y, x, z], -1)], -2)


def rotation(Q: np.ndarray) -> np.ndarray:
    """R(Q) = (eta^2 - q.q) I + 2 q q^T - 2 eta S(q) (inertial -> body); shape (..., 4) -> (..., 3, 3)."""
    Q = np.asarray(Q, dtype=float)
    q, eta = Q[..., :3], Q[..., 3]
    qq = np.sum(q * q, axis=-1)
    eye = np.broadcast_to(np.eye(3), Q.shape[:-1] + (3, 3))
    return (
        (eta**2 - qq)[..., None, None] * eye
        + 2.0 * q[..., :, None] * q[..., None, :]
        - 2.0 * eta[..., None, None] * skew(q)
    )


def product(Q1: np.ndarray, Q2: np.ndarray) -> np.ndarray:
    """Q1 (x) Q2 = [e1 q2 + e2 q1 + q1 x q2; e1 e2 - q1.q2]."""
    Q1, Q2 = np.asarray(Q1, dtype=float), np.asarray(Q2, dtype=float)
    q1, e1 = Q1[..., :3], Q1[..., 3:4]
    q2, e2 = Q2[..., :3], Q2[..., 3:4]
    return np.concatenate([e1 * q2 + e2 * q1 + np.cross(q1, q2), e1 * e2 - np.sum(q1 * q2, axis=-1, keepdims=True)], -1)


def inverse(Q: np.ndarray) -> np.ndarray:
    """Q^-1 = [-q; eta] for a unit quaternion."""
    Q = np.asarray(Q, dtype=float)
    return np.concatenate([-Q[..., :3], Q[..., 3:]], axis=-1)


def normalize(Q: np.ndarray) -> np.ndarray:
    """Q / |Q| along the last axis."""
    return Q / np.linalg.norm(Q, axis=-1, keepdims=True)
