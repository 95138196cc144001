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


# --- the earlier numpy functions, used by components not yet on the laws above (removed with them) -------


def skew(a: np.ndarray) -> np.ndarray:
    """S(a) with S(a) b = a x b; shape (..., 3) -> (..., 3, 3)."""
    a = np.asarray(a, dtype=float)
    z = np.zeros(a.shape[:-1])
    x, y, w = a[..., 0], a[..., 1], a[..., 2]
    return np.stack([np.stack([z, -w, y], -1), np.stack([w, z, -x], -1), np.stack([-y, x, z], -1)], -2)


def rotation(Q: np.ndarray) -> np.ndarray:
    """R(Q) as printed (inertial -> body); shape (..., 4) -> (..., 3, 3)."""
    Q = np.asarray(Q, dtype=float)
    q, eta = Q[..., :3], Q[..., 3]
    qq = np.sum(q * q, axis=-1)
    eye = np.broadcast_to(np.eye(3), Q.shape[:-1] + (3, 3))
    return (
        (eta**2 - qq)[..., None, None] * eye
        + 2.0 * q[..., :, None] * q[..., None, :]
        - 2.0 * eta[..., None, None] * skew(q)
    )


def body_z_inertial(Q: np.ndarray) -> np.ndarray:
    """R(Q)^T e3: the body b3 axis in inertial coordinates; shape (..., 4) -> (..., 3)."""
    Q = np.asarray(Q, dtype=float)
    q1, q2, q3, eta = Q[..., 0], Q[..., 1], Q[..., 2], Q[..., 3]
    # third row of R, i.e. R^T e3 = column of R^T = row 3 of R
    return np.stack([2.0 * (q1 * q3 + eta * q2), 2.0 * (q2 * q3 - eta * q1), eta**2 - q1**2 - q2**2 + q3**2], -1)


def kinematics_matrix(Q: np.ndarray) -> np.ndarray:
    """E(Q) = [eta I + S(q); -q^T], shape (..., 4) -> (..., 4, 3)."""
    Q = np.asarray(Q, dtype=float)
    q, eta = Q[..., :3], Q[..., 3]
    top = eta[..., None, None] * np.eye(3) + skew(q)
    return np.concatenate([top, -q[..., None, :]], axis=-2)


def derivative(Q: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Qdot = 1/2 E(Q) w (eq. 2), written out for speed; shapes (..., 4), (..., 3) -> (..., 4)."""
    q, eta = Q[..., :3], Q[..., 3:4]
    dq = 0.5 * (eta * w + np.cross(q, w))
    deta = -0.5 * np.sum(q * w, axis=-1, keepdims=True)
    return np.concatenate([dq, deta], axis=-1)


def product(Q1: np.ndarray, Q2: np.ndarray) -> np.ndarray:
    """Corrected eq. (4): R(Q1 (x) Q2) = R(Q2) R(Q1)."""
    Q1 = np.asarray(Q1, dtype=float)
    Q2 = np.asarray(Q2, dtype=float)
    q1, e1 = Q1[..., :3], Q1[..., 3:4]
    q2, e2 = Q2[..., :3], Q2[..., 3:4]
    vec = e1 * q2 + e2 * q1 + np.cross(q1, q2)
    sc = e1 * e2 - np.sum(q1 * q2, axis=-1, keepdims=True)
    return np.concatenate([vec, sc], axis=-1)


def inverse(Q: np.ndarray) -> np.ndarray:
    """Q^-1 = [-q; eta] for a unit quaternion."""
    Q = np.asarray(Q, dtype=float)
    return np.concatenate([-Q[..., :3], Q[..., 3:]], axis=-1)


def error(Qd: np.ndarray, Q: np.ndarray) -> np.ndarray:
    """Attitude error Q~ = Qd^-1 (x) Q with the shortest-rotation sign (eta~ >= 0); R(Q~) = R(Q) R(Qd)^T."""
    Qe = product(inverse(Qd), Q)
    sign = np.where(Qe[..., 3:4] < 0.0, -1.0, 1.0)
    return Qe * sign


def normalize(Q: np.ndarray) -> np.ndarray:
    """Q / |Q| along the last axis."""
    return Q / np.linalg.norm(Q, axis=-1, keepdims=True)


def bilinear_table(f, n: int, m: int) -> np.ndarray:
    """Table T (n m, k) with ``f(u, v) = (u (x) v).ravel() @ T`` for a bilinear f on R^n x R^m."""
    eu, ev = np.eye(n), np.eye(m)
    return np.array([np.asarray(f(eu[i], ev[j]), dtype=float).ravel() for i in range(n) for j in range(m)])


def quadratic_table(f, n: int) -> np.ndarray:
    """Table T (n n, k) with ``f(u) = (u (x) u).ravel() @ T`` for a homogeneous quadratic f (polarisation)."""
    return bilinear_table(lambda u, v: 0.5 * (f(u + v) - f(u) - f(v)), n, n)


ERROR_TABLE = bilinear_table(lambda qd, q: product(inverse(qd), q), 4, 4)  # (16, 4)
ROTATION_TABLE = quadratic_table(rotation, 4)  # (16, 9)
BODY_Z_TABLE = quadratic_table(body_z_inertial, 4)  # (16, 3)
VECTOR_RATE_TABLE = bilinear_table(lambda Q, w: derivative(Q, w)[:3], 4, 3)  # (12, 3)
#: (4, 12): ``(Q @ KINEMATICS_T_TABLE).reshape(-1, 3, 4)`` is E(Q)^T row by row (each entry +-1 times one
#: component of Q, so it is exact)
KINEMATICS_T_TABLE = np.ascontiguousarray(
    bilinear_table(lambda Q, x: kinematics_matrix(Q).T @ x, 4, 4).reshape(4, 4, 3).transpose(0, 2, 1).reshape(4, 12)
)
_P1 = np.array([1, 2, 0])  # cyclic index permutations: (a x b)_k = a_{k+1} b_{k+2} - a_{k+2} b_{k+1}
_P2 = np.array([2, 0, 1])


def _outer_rows(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise outer products flattened, (N, n), (N, m) -> (N, n m)."""
    return (a[:, :, None] * b[:, None, :]).reshape(len(a), -1)


def error_rows(Qd: np.ndarray, Q: np.ndarray) -> np.ndarray:
    """Q~ = Qd^-1 (x) Q with eta~ >= 0 (shortest rotation), the values of :func:`error`; (N, 4) -> (N, 4).

    Rows with eta~ = -0.0 are flipped too (sign of the zero); :func:`error` leaves them.
    """
    Qe = _outer_rows(Qd, Q) @ ERROR_TABLE
    Qe *= np.copysign(1.0, Qe[:, 3:4])
    return Qe


def rotation_rows(Q: np.ndarray) -> np.ndarray:
    """R(Q) of :func:`rotation` (inertial -> body); (N, 4) -> (N, 3, 3)."""
    return (_outer_rows(Q, Q) @ ROTATION_TABLE).reshape(len(Q), 3, 3)


def body_z_rows(Q: np.ndarray) -> np.ndarray:
    """R(Q)^T e3 of :func:`body_z_inertial`; (N, 4) -> (N, 3)."""
    return _outer_rows(Q, Q) @ BODY_Z_TABLE


def vector_rate_rows(Q: np.ndarray, w: np.ndarray) -> np.ndarray:
    """q_dot = 1/2 (eta I + S(q)) w, the vector part of :func:`derivative` (eq. 2); (N, 4), (N, 3) -> (N, 3)."""
    return _outer_rows(Q, w) @ VECTOR_RATE_TABLE


def kinematics_transpose_rows(Q: np.ndarray) -> np.ndarray:
    """E(Q)^T of :func:`kinematics_matrix`, (N, 4) -> (N, 3, 4) (exact: every entry is +-Q_i)."""
    return (Q @ KINEMATICS_T_TABLE).reshape(-1, 3, 4)


def cross_rows(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a x b row-wise for (N, 3) arrays, with the same values as ``np.cross`` (several times cheaper)."""
    return a.take(_P1, 1) * b.take(_P2, 1) - a.take(_P2, 1) * b.take(_P1, 1)
