"""Thrust and desired-attitude commands from the thrust vector U (actuation "thrust": the physical quadrotor).

An outer loop produces ``U_j = T_j R(Q_j)^T e3`` (the force on the body is ``-U``). A quadrotor pushes along
its body axis b3 only, so U becomes a scalar thrust and an attitude command for the inner loop:

1. limits: ``U_z`` clipped to ``[thrust_min_factor m g, thrust_max_factor m g]``, then the horizontal part
   scaled so that ``|U_xy| <= tan(tilt_max) U_z`` (:func:`limit_thrust_vector`);
2. thrust ``T = max(0, U . R(Q)^T e3)``: U projected on the current body axis (:func:`projected_thrust`);
3. desired attitude with yaw reference 0: ``z_d = U/|U|``, ``y_d = z_d x e1 / |z_d x e1|``,
   ``x_d = y_d x z_d``, ``R(Q_d) = [x_d y_d z_d]^T``, by the trace formula (the tilt limit keeps the trace
   positive), its sign continuous with the previous command (:func:`desired_quaternion`);
4. desired rate and its derivative from a second-order filter on the four components of ``Q_d``:
   ``Qf'' = w_f^2 (Q_d - Qf) - 2 zeta w_f Qf'``, ``Qf(0) = Q_d(0)``, ``Qf'(0) = 0``, integrated by its exact
   zero-order-hold discretisation (:func:`filter_transition`); ``w_d = 2 E(Qf)^T Qf' / |Qf|^2``, and
   ``w_d'`` from the step average ``(Qf'(t + h) - Qf'(t))/h`` of ``Qf''`` (the held staircase input makes
   ``Qf''`` jump at every sample; its average is exact for the filter and ripple-free).

The attitude command is the filter output ``Qf/|Qf|`` (consistent with ``w_d``, free of the chatter of a
switching U) or, with ``command_attitude = "raw"``, the extraction of step 3.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from quadfleet.components.kernel import law, select
from quadfleet.components.quaternion import body_rate, body_z
from quadfleet.components.vec import add4, dot3, dot4, put3, put4, quat, scale3, scale4, sub4, vec4, vector


class ShaperParams(NamedTuple):
    thrust_min: np.ndarray  # (N,) N, thrust_min_factor m g
    thrust_max: np.ndarray  # (N,) N
    tan_tilt: float
    omega: float  # rad/s, filter bandwidth
    zeta: float  # filter damping
    filtered: bool  # the attitude command is the filter output (else the raw extraction)


class ShaperState(NamedTuple):
    q_filter: np.ndarray  # (N, 4) Qf
    q_filter_rate: np.ndarray  # (N, 4) Qf'
    q_raw: np.ndarray  # (N, 4) the last raw Q_d (its sign continuity)


@law
def limit_thrust_vector(U, lo, hi, tan_tilt: float):
    """``(U_lim, limited)``: ``U_z`` clipped to ``[lo, hi]``, then ``|U_xy| <= tan_tilt U_z``."""
    uz = np.minimum(np.maximum(U[2], lo), hi)
    max_xy = tan_tilt * uz
    nxy = np.sqrt(U[0] * U[0] + U[1] * U[1])
    tilted = nxy > max_xy
    f = select(tilted, max_xy / np.maximum(nxy, 1e-300), 1.0)
    return vector(f * U[0], f * U[1], uz), np.logical_or(tilted, uz != U[2])


@law
def projected_thrust(U, Q):
    """``T = max(0, U . R(Q)^T e3)``."""
    return np.maximum(0.0, dot3(U, body_z(Q)))


@law
def desired_quaternion(U, Q_previous):
    """``Q_d`` with ``R(Q_d)^T = [x_d y_d z_d]`` for yaw 0 (module docstring), sign continuous with ``Q_previous``.

    The frame rows are ``x_d = [s, -z1 z2/s, -z1 z3/s]``, ``y_d = [0, z3/s, -z2/s]``, ``z_d = z``,
    ``s = sqrt(z2^2 + z3^2)``; the trace formula ``eta = sqrt(1 + tr R)/2``, ``q = [R23 - R32, R31 - R13,
    R12 - R21]/(4 eta)`` is evaluated as ``4 eta Q_d`` in the unnormalised U (``r = |U|``,
    ``w = sqrt(U2^2 + U3^2)``) and divided by its norm ``2 sqrt(1 + tr)``.
    """
    u1, u2, u3 = U[0], U[1], U[2]
    w2 = u2 * u2 + u3 * u3
    ir = 1.0 / np.sqrt(w2 + u1 * u1)
    w = np.sqrt(w2)
    iw = 1.0 / w
    c = u3 * iw
    a = u1 * ir
    Q = quat(vector(-u2 * (iw + ir), a + a * c, -a * (u2 * iw)), 1.0 + (w + u3) * ir + c)
    Q = scale4(0.5 / np.sqrt(Q[3]), Q)
    return scale4(select(dot4(Q, Q_previous) < 0.0, -1.0, 1.0), Q)


def filter_transition(omega: float, zeta: float, h: float) -> np.ndarray:
    """``expm(A h)`` for ``A = [[0, 1], [-w^2, -2 zeta w]]``, in closed form (2x2)."""
    return np.array(transition_entries(omega, zeta, h)).reshape(2, 2)


@law
def transition_entries(omega: float, zeta: float, h: float):
    """The entries ``(P00, P01, P10, P11)`` of ``expm(A h)``, ``A = [[0, 1], [-w^2, -2 zeta w]]``.

    With ``a = zeta w`` and ``expm(A h) = e^(-a h) [c I + s (A + a I)]``: ``c = cos(b h)``, ``s = sin(b h)/b``,
    ``b = w sqrt(1 - zeta^2)`` (underdamped); ``cosh``/``sinh`` with ``b = w sqrt(zeta^2 - 1)``
    (overdamped); ``c = 1``, ``s = h`` (critical).
    """
    a = zeta * omega
    d = zeta * zeta - 1.0
    if d < 0.0:
        b = omega * np.sqrt(-d)
        c, s = np.cos(b * h), np.sin(b * h) / b
    elif d > 0.0:
        b = omega * np.sqrt(d)
        c, s = np.cosh(b * h), np.sinh(b * h) / b
    else:
        c, s = 1.0, h
    e = np.exp(-a * h)
    return e * (c + a * s), e * s, -e * omega * omega * s, e * (c - a * s)


@law
def shape_start(prm: ShaperParams, st: ShaperState, j, U, Q):
    """The command at t0 for follower ``j``: ``(U_lim, T, Q_d, limited)``; the filter starts at rest on Q_d."""
    U_lim, limited = limit_thrust_vector(U, prm.thrust_min[j], prm.thrust_max[j], prm.tan_tilt)
    Qd = desired_quaternion(U_lim, quat(vector(0.0, 0.0, 0.0), 1.0))
    put4(st.q_raw, j, Qd)
    put4(st.q_filter, j, Qd)
    put4(st.q_filter_rate, j, scale4(0.0, Qd))
    return U_lim, projected_thrust(U_lim, Q), Qd, limited


@law
def shape_step(prm: ShaperParams, st: ShaperState, j, U, Q, h: float):
    """The command for U held over ``[t, t + h]`` for follower ``j``: ``(U_lim, T, Q_cmd, w_d, w_d', limited)``.

    The filter advances from t to t + h; ``Q_cmd`` is its output ``Qf/|Qf|`` at t + h (or the raw
    extraction), ``w_d`` its rate at t + h, ``w_d'`` the step average of ``Qf''``.
    """
    U_lim, limited = limit_thrust_vector(U, prm.thrust_min[j], prm.thrust_max[j], prm.tan_tilt)
    Qd = desired_quaternion(U_lim, vec4(st.q_raw, j))
    put4(st.q_raw, j, Qd)
    p00, p01, p10, p11 = transition_entries(prm.omega, prm.zeta, h)
    Qf, Qf_rate = vec4(st.q_filter, j), vec4(st.q_filter_rate, j)
    e = sub4(Qf, Qd)  # the filter error; Q_d is held over the step, so e' = Qf'
    new_f = add4(Qd, add4(scale4(p00, e), scale4(p01, Qf_rate)))
    new_rate = add4(scale4(p10, e), scale4(p11, Qf_rate))
    accel = scale4(1.0 / h, sub4(new_rate, Qf_rate))
    put4(st.q_filter, j, new_f)
    put4(st.q_filter_rate, j, new_rate)
    Q_cmd = scale4(1.0 / np.sqrt(dot4(new_f, new_f)), new_f) if prm.filtered else Qd
    return U_lim, projected_thrust(U_lim, Q), Q_cmd, body_rate(new_f, new_rate), body_rate(new_f, accel), limited


@law
def write_command(outputs, j, U, T, Qd, w_d, w_d_dot) -> None:
    """The outer loop's command ports for follower ``j``."""
    put3(outputs.thrust_vector, j, U)
    outputs.thrust[j] = T
    put4(outputs.attitude_desired, j, Qd)
    put3(outputs.rate_desired, j, w_d)
    put3(outputs.rate_desired_dot, j, w_d_dot)


@law
def force_command(outputs, j, U) -> None:
    """The command ports in actuation "force": U itself, ``|U|``, the level attitude and zero rates."""
    zero = scale3(0.0, U)
    write_command(outputs, j, U, np.sqrt(dot3(U, U)), quat(zero, 1.0 + 0.0 * U[0]), zero, zero)
