"""Quaternion conventions of the paper, in one place: ``Q = [q1, q2, q3, eta]``, scalar last, unit norm.

``R(Q) = (eta^2 - q.q) I + 2 q q^T - 2 eta S(q)`` maps inertial (NED) coordinates into body coordinates
(``v_B = R(Q) v_E``); the kinematics are ``Q_dot = 1/2 E(Q) w`` with ``E(Q) = [eta I + S(q); -q^T]`` and
``w`` the body rate (eq. 2). The product is the **corrected** eq. (4),
``Q1 (x) Q2 = [eta1 q2 + eta2 q1 + q1 x q2; eta1 eta2 - q1.q2]``, for which ``R(Q1 (x) Q2) = R(Q2) R(Q1)``
(docs/deviations.md). The laws work on the vectors of ``quadfleet.components.vec`` (one element compiled,
all elements on the numpy path).
"""

from __future__ import annotations

import numpy as np

from quadfleet.components.kernel import inline_law
from quadfleet.components.vec import add3, cross3, dot3, dot4, quat, scale3, scale4, sub3, vector, vector_part


@inline_law
def quat_product(a, b):
    """The corrected eq. (4): ``a (x) b = [eta_a q_b + eta_b q_a + q_a x q_b; eta_a eta_b - q_a.q_b]``."""
    qa, qb = vector_part(a), vector_part(b)
    return quat(add3(add3(scale3(a[3], qb), scale3(b[3], qa)), cross3(qa, qb)), a[3] * b[3] - dot3(qa, qb))


@inline_law
def quat_inverse(Q):
    """``Q^-1 = [-q; eta]`` of a unit quaternion."""
    return quat(scale3(-1.0, vector_part(Q)), Q[3])


@inline_law
def quat_error(Qd, Q):
    """The attitude error ``Q~ = Qd^-1 (x) Q`` with the shortest-rotation sign ``eta~ >= 0``.

    ``R(Q~) = R(Q) R(Qd)^T``: the rotation from the desired to the actual body frame.
    """
    e = quat_product(quat_inverse(Qd), Q)
    return scale4(np.copysign(1.0, e[3]), e)


@inline_law
def rotate(Q, v):
    """``R(Q) v``: an inertial vector in body coordinates, ``(eta^2 - q.q) v + 2 (q.v) q - 2 eta q x v``."""
    q = vector_part(Q)
    r = add3(scale3(Q[3] * Q[3] - dot3(q, q), v), scale3(2.0 * dot3(q, v), q))
    return sub3(r, scale3(2.0 * Q[3], cross3(q, v)))


@inline_law
def rotate_back(Q, v):
    """``R(Q)^T v``: a body vector in inertial coordinates, ``(eta^2 - q.q) v + 2 (q.v) q + 2 eta q x v``."""
    q = vector_part(Q)
    r = add3(scale3(Q[3] * Q[3] - dot3(q, q), v), scale3(2.0 * dot3(q, v), q))
    return add3(r, scale3(2.0 * Q[3], cross3(q, v)))


@inline_law
def body_z(Q):
    """``R(Q)^T e3``, the body axis b3 in inertial coordinates (the thrust acts along -b3)."""
    q1, q2, q3, eta = Q[0], Q[1], Q[2], Q[3]
    return vector(2.0 * (q1 * q3 + eta * q2), 2.0 * (q2 * q3 - eta * q1), eta * eta - q1 * q1 - q2 * q2 + q3 * q3)


@inline_law
def quat_rate(Q, w):
    """Eq. (2): ``Q_dot = 1/2 E(Q) w = [1/2 (eta w + q x w); -1/2 q.w]``."""
    q = vector_part(Q)
    return quat(scale3(0.5, add3(scale3(Q[3], w), cross3(q, w))), -0.5 * dot3(q, w))


@inline_law
def body_rate(Q, Q_dot):
    """``w = 2 E(Q)^T Q_dot / |Q|^2``: the body rate of a (not necessarily unit) quaternion path, the inverse
    of eq. (2) (``E(Q)^T E(Q) = |Q|^2 I``); ``E(Q)^T x = eta x_v - q x x_v - x_4 q``."""
    q = vector_part(Q)
    x = vector_part(Q_dot)
    r = sub3(sub3(scale3(Q[3], x), cross3(q, x)), scale3(Q_dot[3], q))
    return scale3(2.0 / dot4(Q, Q), r)


@inline_law
def quat_normalized(Q):
    """``Q / |Q|``."""
    return scale4(1.0 / np.sqrt(dot4(Q, Q)), Q)


# --- arrays (set-up, analysis, tests): the laws above on rows of (..., 4) arrays ------------------------
def columns(a: np.ndarray) -> tuple:
    """The last axis of an array as a tuple of arrays (the form the laws take on numpy data)."""
    a = np.asarray(a, dtype=float)
    return tuple(a[..., i] for i in range(a.shape[-1]))


def stacked(t: tuple) -> np.ndarray:
    """The inverse of :func:`columns`."""
    return np.stack(np.broadcast_arrays(*t), axis=-1)


def from_rotation(R: np.ndarray) -> np.ndarray:
    """Unit quaternion (this convention) of a rotation matrix R (inertial -> body), Shepperd's method.

    Inverse of ``R(Q)`` up to sign; the result has eta >= 0.
    """
    R = np.asarray(R, dtype=float)
    batch = R.shape[:-2]
    Rf = R.reshape(-1, 3, 3)
    out = np.empty((Rf.shape[0], 4))
    for n, M in enumerate(Rf):
        tr = M[0, 0] + M[1, 1] + M[2, 2]
        if tr > 0.0:
            eta = 0.5 * np.sqrt(1.0 + tr)
            f = 0.25 / eta
            q = np.array([(M[1, 2] - M[2, 1]) * f, (M[2, 0] - M[0, 2]) * f, (M[0, 1] - M[1, 0]) * f])
        else:
            i = int(np.argmax([M[0, 0], M[1, 1], M[2, 2]]))
            j, k = (i + 1) % 3, (i + 2) % 3
            qi = 0.5 * np.sqrt(max(1.0 + M[i, i] - M[j, j] - M[k, k], 0.0))
            f = 0.25 / qi
            q = np.empty(3)
            q[i] = qi
            q[j] = (M[i, j] + M[j, i]) * f
            q[k] = (M[i, k] + M[k, i]) * f
            eta = (M[j, k] - M[k, j]) * f
        Qn = np.concatenate([q, [eta]])
        out[n] = Qn if Qn[3] >= 0 else -Qn
    return out.reshape(batch + (4,))


def yaw(psi: float) -> np.ndarray:
    """Unit quaternion of a rotation by psi about e3 (this convention)."""
    return np.array([0.0, 0.0, np.sin(psi / 2.0), np.cos(psi / 2.0)])
