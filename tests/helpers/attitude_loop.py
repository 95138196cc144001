"""A rigid body and an attitude command for the inner-loop tests, written out in numpy (independent of the laws).

Quaternions ``[q1 q2 q3 eta]`` (scalar last); ``R(Q)`` maps inertial into body coordinates; the body obeys
``Q_dot = 1/2 E(Q) w`` and ``I w_dot = Gamma - w x (I w) + d`` with a diagonal ``I``.
"""

from __future__ import annotations

import numpy as np

from quadfleet.components.vec import quat, vector

INPUTS = ("quaternion", "angular_velocity", "attitude_desired", "rate_desired", "rate_desired_dot")
IDENTITY = np.array([0.0, 0.0, 0.0, 1.0])


def axis_angle(axis, angle) -> np.ndarray:
    """The unit quaternion of a rotation by ``angle`` about the unit ``axis``."""
    axis = np.asarray(axis, dtype=float)
    angle = np.asarray(angle, dtype=float)[..., None]
    return np.concatenate([axis * np.sin(angle / 2), np.cos(angle / 2)], axis=-1)


def normalize(Q: np.ndarray) -> np.ndarray:
    return Q / np.linalg.norm(Q, axis=-1, keepdims=True)


def product(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``a (x) b = [eta_a q_b + eta_b q_a + q_a x q_b; eta_a eta_b - q_a . q_b]``."""
    qa, ea, qb, eb = a[..., :3], a[..., 3:], b[..., :3], b[..., 3:]
    return np.concatenate([ea * qb + eb * qa + np.cross(qa, qb), ea * eb - np.sum(qa * qb, -1, keepdims=True)], -1)


def inverse(Q: np.ndarray) -> np.ndarray:
    return np.concatenate([-Q[..., :3], Q[..., 3:]], axis=-1)


def error(Qd: np.ndarray, Q: np.ndarray) -> np.ndarray:
    """``Q~ = Q_d^-1 (x) Q`` with ``eta~ >= 0``."""
    e = product(inverse(Qd), Q)
    return e * np.where(e[..., 3:] < 0.0, -1.0, 1.0)


def rotation(Q: np.ndarray) -> np.ndarray:
    """``R(Q) = (eta^2 - q.q) I + 2 q q^T - 2 eta S(q)``, (..., 3, 3)."""
    q, eta = Q[..., :3], Q[..., 3]
    S = np.zeros(Q.shape[:-1] + (3, 3))
    S[..., 0, 1], S[..., 0, 2], S[..., 1, 2] = -q[..., 2], q[..., 1], -q[..., 0]
    S[..., 1, 0], S[..., 2, 0], S[..., 2, 1] = q[..., 2], -q[..., 1], q[..., 0]
    qq = np.sum(q * q, -1)[..., None, None]
    return (
        (eta[..., None, None] ** 2 - qq) * np.eye(3)
        + 2 * q[..., :, None] * q[..., None, :]
        - 2 * eta[..., None, None] * S
    )


def derivative(Q: np.ndarray, w: np.ndarray) -> np.ndarray:
    """``Q_dot = 1/2 E(Q) w = [1/2 (eta w + q x w); -1/2 q . w]``."""
    q, eta = Q[..., :3], Q[..., 3:]
    return np.concatenate([0.5 * (eta * w + np.cross(q, w)), -0.5 * np.sum(q * w, -1, keepdims=True)], -1)


def rk4_body(Q, w, torque, inertia, t, h, dist=None):
    """One classical RK4 step of the rigid body with the torque held and ``dist(t)`` at the stage times."""

    def f(Q, w, tt):
        d = 0.0 if dist is None else dist(tt)
        return derivative(Q, w), (torque - np.cross(w, inertia * w) + d) / inertia

    k1 = f(Q, w, t)
    k2 = f(Q + h / 2 * k1[0], w + h / 2 * k1[1], t + h / 2)
    k3 = f(Q + h / 2 * k2[0], w + h / 2 * k2[1], t + h / 2)
    k4 = f(Q + h * k3[0], w + h * k3[1], t + h)
    Q = Q + h / 6 * (k1[0] + 2 * k2[0] + 2 * k3[0] + k4[0])
    w = w + h / 6 * (k1[1] + 2 * k2[1] + 2 * k3[1] + k4[1])
    return normalize(Q), w


def rotating_command(t: float, n: int):
    """A time-varying ``Q_d``: a rotation about a fixed axis by ``th(t) = 0.4 + 0.7 t + 0.3 t^2``.

    Its body rate is ``w_d = th_dot axis`` and ``w_d_dot = th_ddot axis`` (the same in both frames).
    """
    axis = np.array([2.0, -1.0, 2.0]) / 3.0
    th, thd, thdd = 0.4 + 0.7 * t + 0.3 * t * t, 0.7 + 0.6 * t, 0.6
    return np.tile(axis_angle(axis, th), (n, 1)), np.tile(thd * axis, (n, 1)), np.tile(thdd * axis, (n, 1))


def set_inputs(comp, Q=None, w=None, Qd=None, wd=None, wd_dot=None) -> None:
    for name, value in zip(INPUTS, (Q, w, Qd, wd, wd_dot)):
        if value is not None:
            comp.set_input(name, value)


def started(comp, Q=None, w=None, Qd=None, wd=None, wd_dot=None):
    """``comp`` with these inputs, out of initialisation at t0 = 0."""
    comp.enter_initialization_mode(0.0)
    set_inputs(comp, Q, w, Qd, wd, wd_dot)
    comp.exit_initialization_mode()
    return comp


def spin(comp, Q0, t_end, h=1e-3, track=False, feedforward=True, dist=None):
    """Rigid bodies from ``Q0`` at rest under ``comp``'s torque; with ``track``, ``Q_d`` turns as
    :func:`rotating_command` (its rates given to the loop unless ``feedforward`` is off). Returns the largest
    ``|q~|`` over the followers after every step."""
    n = comp.params["n_agents"]
    inertia = np.broadcast_to(comp.params["inertia"], (n, 3))
    Q = np.tile(Q0, (n, 1)).astype(float)
    w = np.zeros((n, 3))
    started(comp, Q)
    out = []
    for k in range(int(round(t_end / h))):
        t = k * h
        set_inputs(comp, Q, w)
        if track:
            Qd, wd, wdd = rotating_command(t, n)
            set_inputs(comp, Qd=Qd)
            if feedforward:
                set_inputs(comp, wd=wd, wd_dot=wdd)
        comp.do_step(t, h)
        Q, w = rk4_body(Q, w, comp.get_output("torque").copy(), inertia, t, h, dist)
        Qd_next = rotating_command(t + h, n)[0] if track else np.tile(IDENTITY, (n, 1))
        out.append(np.linalg.norm(error(Qd_next, Q)[:, :3], axis=1).max())
    return np.array(out)


def v3(x, y, z):
    """A 3-vector of floats as the laws take it (a tuple compiled, a (3, 1) array on the numpy path)."""
    return vector(float(x), float(y), float(z))


def q4(Q):
    """A quaternion of floats as the laws take it."""
    return quat(v3(Q[0], Q[1], Q[2]), float(Q[3]))


def scalar(x) -> float:
    """A law's element value (a float compiled, a (1,) array from (3, 1) vectors on the numpy path)."""
    a = np.asarray(x, dtype=float).reshape(-1)
    assert a.size == 1
    return float(a[0])


def vec(x) -> np.ndarray:
    """A law's vector result (a tuple of floats compiled, a (3,) or (3, 1) array on the numpy path) as (k,)."""
    return np.asarray(x, dtype=float).reshape(-1)
