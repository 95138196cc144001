"""The quadrotor rigid body, eq. (1)-(2), and its classical RK4 integration.

Per vehicle j (NED inertial frame, e3 down; thrust along -b3; Q = [q1 q2 q3 eta], scalar last)::

    p_dot = v
    m v_dot = m g e3 - F + d_F(t)            F = U (actuation "force": the paper's decoupled set-up)
                                             F = T R(Q)^T e3 (actuation "thrust": the physical quadrotor)
    Q_dot = 1/2 E(Q) w                        (eq. 2, quaternion.quat_rate)
    I w_dot = Gamma - w x (I w) + d_Gamma(t)  (I diagonal)

with d_F = a_F (.) sin(w_F t) and d_Gamma = a_Gamma (.) sin(w_Gamma t) on every axis, the same for
every vehicle, evaluated at the RK stage times. The state row is ``x = [p, v, Q, w]`` (13 entries).
"""

from __future__ import annotations

import numpy as np

from quadfleet.components.kernel import law, rk4_combine, row_sum, row_update
from quadfleet.components.quaternion import body_z, quat_normalized, quat_rate
from quadfleet.components.vec import (
    add3,
    const3,
    cross3,
    div3,
    dot4,
    mul3,
    put3_at,
    put4_at,
    scale3,
    sub3,
    vec3,
    vec3_at,
    vec4_at,
    vector,
)

#: column blocks of a state row
POSITION, VELOCITY, QUATERNION, ANGULAR_VELOCITY = slice(0, 3), slice(3, 6), slice(6, 10), slice(10, 13)
STATE_SIZE = 13


@law
def disturbance(amplitude, frequency: float, t: float):
    """``a (.) sin(w t)``: the force (N) or torque (N m) disturbance at time ``t``, the same for every vehicle."""
    return scale3(np.sin(frequency * t), const3(amplitude))


@law
def rigid_body_rates(z, j, force, torque, mass, inertia, gravity: float, d_force, d_torque, out) -> None:
    """Eq. (1)-(2) for vehicle ``j`` at the state rows ``z``: ``x_dot`` into row ``j`` of ``out``.

    ``force`` is the actuation force F as a 3-vector (U, or T R(Q)^T e3 evaluated by the caller at this
    stage's attitude), ``torque`` Gamma, ``mass`` m, ``inertia`` the diagonal of I (3-vector),
    ``d_force`` / ``d_torque`` the disturbances at the stage time.
    """
    v = vec3_at(z, j, 3)
    Q = vec4_at(z, j, 6)
    w = vec3_at(z, j, 10)
    v_dot = add3(scale3(1.0 / mass, sub3(d_force, force)), vector(0.0, 0.0, gravity))
    w_dot = div3(add3(sub3(torque, cross3(w, mul3(inertia, w))), d_torque), inertia)
    put3_at(out, j, 0, v)
    put3_at(out, j, 3, v_dot)
    put4_at(out, j, 6, quat_rate(Q, w))
    put3_at(out, j, 10, w_dot)


@law
def actuation_force(z, j, thrust_vector, thrust, thrust_mode: bool):
    """The force F of eq. (1) on vehicle ``j`` at the state rows ``z``: ``U_j``, or ``T_j R(Q_j)^T e3``."""
    if thrust_mode:
        return scale3(thrust[j], body_z(vec4_at(z, j, 6)))
    return vec3(thrust_vector, j)


@law
def rk4_step(x, j, t: float, h: float, actuation, torque, body, k, z, out) -> None:
    """One classical RK4 step of eq. (1)-(2) for vehicle ``j`` from the rows ``x`` at ``t``, into ``out``.

    The inputs are held over the step (zero-order hold); the disturbances are evaluated at the stage
    times t, t + h/2, t + h/2, t + h. ``actuation`` = (thrust_vector, thrust, thrust_mode); ``body`` the
    plant's parameters (mass, inertia, gravity, disturbance amplitudes and frequencies); ``k`` (4, N, 13)
    and ``z`` (N, 13) are scratch. No renormalisation here.
    """
    U, T, thrust_mode = actuation
    m, inertia, g = body.mass[j], vec3(body.inertia, j), body.gravity
    tau = vec3(torque, j)
    times = (t, t + 0.5 * h, t + 0.5 * h, t + h)
    weights = (0.5 * h, 0.5 * h, h)
    row_update(z, j, x, 0.0, x)
    for s in range(4):
        if s > 0:
            row_update(z, j, x, weights[s - 1], k[s - 1])
        d_f = disturbance(body.force_amplitude, body.force_frequency, times[s])
        d_g = disturbance(body.torque_amplitude, body.torque_frequency, times[s])
        force = actuation_force(z, j, U, T, thrust_mode)
        rigid_body_rates(z, j, force, tau, m, inertia, g, d_f, d_g, k[s])
    rk4_combine(out, j, x, h / 6.0, k)


@law
def quaternion_drift(x, j):
    """``| |Q_j| - 1 |`` of state row ``j``; NaN if any entry of the row is not finite."""
    Q = vec4_at(x, j, 6)
    return np.abs(np.sqrt(dot4(Q, Q)) - 1.0) + 0.0 * row_sum(x, j)


@law
def renormalize_quaternion(x, j) -> None:
    """Scale the quaternion of state row ``j`` back to unit norm."""
    put4_at(x, j, 6, quat_normalized(vec4_at(x, j, 6)))
