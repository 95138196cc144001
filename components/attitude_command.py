"""Thrust and desired-attitude command shaping of spec §2.10 Mode C (thrust vectoring).

An outer loop produces the thrust vector ``U_j = T_j R(Q_j)^T e3`` (N, the force on the body is ``-U``).
A quadrotor can only push along its body axis ``b3``, so in actuation mode ``thrust`` the vector is turned
into a scalar thrust and an attitude command for the inner loop:

1. limits (the safeguards Mode C cannot do without, §2.10): ``U_z`` clipped to
   ``[thrust_min_factor m g, thrust_max_factor m g]``, then the horizontal part scaled so that
   ``|U_xy| <= tan(tilt_max) U_z``;
2. thrust ``T = max(0, U^T R(Q)^T e3)``: projection on the *current* body axis (measured better than
   ``|U|`` in the spec prototype);
3. desired attitude with yaw reference 0: ``z_d = U/|U|``, ``y_d = z_d x e1 / |z_d x e1|``,
   ``x_d = y_d x z_d``, ``R(Q_d) = C_d^T`` with ``C_d = [x_d y_d z_d]``; the quaternion by the trace
   formula of §1.2 (Shepperd's method of :func:`quaternion.from_rotation` only where the trace is <= 0,
   which the tilt limit excludes), its sign kept continuous with the previous ``Q_d``;
4. desired rate and its derivative (eq. 51) from a second-order filter on the four components of ``Q_d``:
   ``Qf'' = w_f^2 (Q_d - Qf) - 2 zeta w_f Qf'``, ``Qf(0) = Q_d(0)``, ``Qf'(0) = 0``,
   ``w_d = 2 E(Qbar)^T Qf' / |Qf|``, ``w_d' = 2 E(Qbar)^T Qf'' / |Qf|``, ``Qbar = Qf/|Qf|``.

The filter is integrated by its **exact zero-order-hold discretisation** (the 2x2 state-transition matrix
``expm(A h)`` of the error ``[Qf - Q_d, Qf']``, computed once per step size): exact for the held input
and stable for every ``h``. The attitude command returned is, by default, the filter output
``Qbar`` (consistent with ``w_d``, ``w_d'`` and free of the chatter of a switching ``U``; the raw
extraction of step 3 is an option, see :class:`AttitudeCommandShaper`). Because the command is a staircase
(held per step), ``Qf''`` jumps by ``w_f^2 dQ_d`` at every sample (+-1.9 /s^2 on the components for a
1.2 rad/s rotation at 1 kHz), so its end-of-step value is biased by half a jump; ``w_d'`` therefore uses
the step average ``(Qf'(t + h) - Qf'(t))/h`` of ``Qf''`` (exact for the filter, ripple-free).
``Qf'`` itself is continuous; its sampled value carries a relative bias of about ``(w_f h)^2/12``
(5e-4 at 80 rad/s and 1 ms) from the hold.

The other side of the same command, shared by the inner loops (the tracking terms ``Q~``, ``w~`` and the
desired-rate feed-forward, the rigid-body torque map, the inner-loop parameters and ports of the
contract), is in :mod:`quadfleet.components.inner_common` (re-exported here).
"""

from __future__ import annotations

import numpy as np

from quadfleet.components import quaternion, safety_filter

# the inner-loop helpers moved to ``inner_common``; re-exported for existing imports
from quadfleet.components.inner_common import (  # noqa: F401
    DEFAULT_INERTIA,
    attitude_tracking_terms,
    inner_parameter_specs,
    inner_variables,
    rigid_body_torque,
    validate_inertia,
)

#: batched matrix-vector product and row-wise dot product (numpy >= 2.2 / 2.0 ufuncs, with fallbacks)
matvec = getattr(np, "matvec", None) or (lambda M, x: (M @ x[..., None])[..., 0])
vecdot = getattr(np, "vecdot", None) or (lambda a, b: np.sum(a * b, axis=-1))
_matvec, _vecdot = matvec, vecdot


# --- quaternion maps: the batched kernels of ``quaternion`` (one implementation for the whole code base) --
error_fast = quaternion.error_rows  #: ``quaternion.error`` for (N, 4) rows
rotation_fast = quaternion.rotation_rows  #: ``quaternion.rotation`` for (N, 4) rows
body_z_fast = quaternion.body_z_rows  #: ``quaternion.body_z_inertial`` (``R(Q)^T e3``) for (N, 4) rows
cross = quaternion.cross_rows  #: row-wise ``a x b`` for (N, 3) arrays


def rate_from_quaternion_derivative(Qf: np.ndarray, Qdot: np.ndarray) -> np.ndarray:
    """``2 E(Qbar)^T Qdot / |Qf|`` with ``Qbar = Qf/|Qf|`` (eq. 51 on the filter state, §2.10).

    ``E`` is linear in its argument, so this is ``2 E(Qf)^T Qdot / |Qf|^2``. ``Qdot`` is (N, 4) -> (N, 3)
    or (N, 4, k) -> (N, 3, k) (several derivatives at once).
    """
    M = quaternion.kinematics_transpose_rows(Qf)
    s = 2.0 / _vecdot(Qf, Qf)
    if Qdot.ndim == 3:
        return (M @ Qdot) * s[:, None, None]
    return _matvec(M, Qdot) * s[:, None]


# --- the shaper -----------------------------------------------------------------------------------------
def limit_thrust_vector(
    U: np.ndarray, lo: np.ndarray, hi: np.ndarray, tan_tilt: float
) -> tuple[np.ndarray, np.ndarray]:
    """Clip ``U_z`` to ``[lo, hi]`` (N,) and the tilt to ``|U_xy| <= tan_tilt U_z`` (spec §2.10 Mode C).

    Returns the limited (N, 3) vector and the (N,) bool mask of the followers where a limit was active.
    """
    uz = U[:, 2]
    uz_c = np.minimum(np.maximum(uz, lo), hi)
    max_xy = tan_tilt * uz_c
    nxy = np.sqrt(_vecdot(U[:, :2], U[:, :2]))
    tilted = nxy > max_xy
    if np.count_nonzero(tilted):
        out = U * np.where(tilted, max_xy / np.maximum(nxy, 1e-300), 1.0)[:, None]
    else:
        out = U.copy()
    out[:, 2] = uz_c
    return out, tilted | (uz_c != uz)


def projected_thrust(U: np.ndarray, Q: np.ndarray) -> np.ndarray:
    """``T = max(0, U^T R(Q)^T e3)``: the thrust vector projected on the current body axis b3 (§2.10)."""
    return np.maximum(0.0, _vecdot(U, body_z_fast(Q)))


def desired_frame(U: np.ndarray) -> np.ndarray:
    """``R(Q_d) = C_d^T`` for yaw reference 0: rows ``x_d, y_d, z_d``; (N, 3) -> (N, 3, 3) (§2.10).

    ``z_d = U/|U|``, ``y_d = z_d x e1/|z_d x e1|``, ``x_d = y_d x z_d``. Requires ``U`` not parallel to e1
    (excluded by the tilt limit).
    """
    z = U / np.sqrt(_vecdot(U, U))[:, None]
    y = np.cross(z, [1.0, 0.0, 0.0])
    y /= np.sqrt(_vecdot(y, y))[:, None]
    return np.stack([np.cross(y, z), y, z], axis=1)


def desired_quaternion(U: np.ndarray, Q_prev: np.ndarray | None = None) -> np.ndarray:
    """``Q_d`` with ``R(Q_d) =`` :func:`desired_frame` ``(U)``, sign continuous with ``Q_prev`` (§2.10).

        The frame rows are ``x_d = [s, -z1 z2/s, -z1 z3/s]``, ``y_d = [0, z3/s, -z2/s]``, ``z_d = z``,
        ``s = sqrt(z2^2 + z3^2)``; the trace formula of §1.2 (``eta = sqrt(1 + tr R)/2``,
        ``q = [R23 - R32, R31 - R13, R12 - R21]/(4 eta)``) is evaluated as ``4 eta Q_d`` in the unnormalised
        ``U`` (``r = |U|``, ``w = sqrt(U2^2 + U3^2)``, ``tr = (w + U3)/r + U3/w``) and divided by its norm
    ``4 eta = 2 sqrt(1 + tr)``. Rows
        whose trace is <= 0 (never under a tilt limit below 90 deg with yaw 0) go through
        :func:`quaternion.from_rotation` (Shepperd's branch). The result is a (N, 4) view.
    """
    u1, u2, u3 = U.T
    w2 = u2 * u2 + u3 * u3
    ir = 1.0 / np.sqrt(w2 + u1 * u1)
    w = np.sqrt(w2)
    iw = 1.0 / w
    c = u3 * iw  # z3/s
    a = u1 * ir  # z1
    X = np.array([-u2 * (iw + ir), a + a * c, -a * (u2 * iw), 1.0 + (w + u3) * ir + c])  # (4, N)
    bad = X[3] <= 1.0  # tr <= 0
    if np.count_nonzero(bad):
        X[3, bad] = 4.0  # placeholder, keeps the normalisation finite
        X *= 0.5 / np.sqrt(X[3])
        X[:, bad] = quaternion.from_rotation(desired_frame(U[bad])).T
    else:
        X *= 0.5 / np.sqrt(X[3])  # |4 eta Q_d| = 4 eta = 2 sqrt(1 + tr)
    if Q_prev is not None:
        X *= np.where(_vecdot(X.T, Q_prev) < 0.0, -1.0, 1.0)
    return X.T


def filter_transition(omega: float, zeta: float, h: float) -> np.ndarray:
    """Exact 2x2 transition ``expm(A h)``, ``A = [[0, 1], [-w^2, -2 zeta w]]``, of the command filter."""
    A = np.array([[0.0, 1.0], [-omega * omega, -2.0 * zeta * omega]])
    import scipy.linalg  # imported on first use: only actuation "thrust" needs it (start-up)

    return scipy.linalg.expm(A * h)


class AttitudeCommandShaper:
    """Stateful Mode C command shaper (spec §2.10): ``U -> (T, Q_d, w_d, w_d', limited)``.

    ``filtered_attitude`` (default True) selects the attitude command handed to the inner loop: the
    filter output ``Qbar = Qf/|Qf|``, whose rate *is* ``w_d`` and which carries no switching chatter
    (spec §2.10: "the filter also removes the switching chatter of U from the attitude command"), or the
    raw extraction ``Q_d`` (False), which jumps with every sign switch of a sliding-mode ``U``.

    State (plain numpy arrays and floats, so ``copy.deepcopy`` snapshots it exactly): the filter state
    ``F`` (N, 4, 2) = ``[Qf, Qf_dot]`` per component, the latest raw ``Q_d`` (``Qd_raw``, also used for
    sign continuity), the last limited ``U`` and the cached transition matrix.
    """

    def __init__(
        self,
        n_agents: int,
        mass: np.ndarray | float,
        gravity: float,
        thrust_min_factor: float = 0.2,
        thrust_max_factor: float = 4.0,
        tilt_max_deg: float = 60.0,
        filter_omega: float = 80.0,
        filter_zeta: float = 1.0,
        filtered_attitude: bool = True,
        safety: dict | None = None,
    ):
        if not 0.0 <= thrust_min_factor < thrust_max_factor:
            raise ValueError(
                f"need 0 <= thrust_min_factor < thrust_max_factor, got {thrust_min_factor}, {thrust_max_factor}"
            )
        if not 0.0 < tilt_max_deg < 90.0:
            raise ValueError(f"tilt_max_deg must be in (0, 90), got {tilt_max_deg}")
        if filter_omega <= 0.0 or filter_zeta <= 0.0:
            raise ValueError(f"filter_omega and filter_zeta must be > 0, got {filter_omega}, {filter_zeta}")
        self.n_agents = n = int(n_agents)
        mg = np.broadcast_to(np.asarray(mass, dtype=float) * float(gravity), (n,))
        self.lo = float(thrust_min_factor) * mg
        self.hi = float(thrust_max_factor) * mg
        self.tan_tilt = float(np.tan(np.radians(tilt_max_deg)))
        self.omega = float(filter_omega)
        self.zeta = float(filter_zeta)
        self.filtered_attitude = bool(filtered_attitude)
        # optional braking-distance safety filter on U before the limits (components/safety_filter.py):
        # keys radius, a_brake, latency, alpha; applied only when step/initialize get positions and velocities
        self.safety = (
            None if safety is None else {k: float(safety[k]) for k in ("radius", "a_brake", "latency", "alpha")}
        )
        self._mass = np.broadcast_to(np.asarray(mass, dtype=float), (n,)).copy()
        self._gravity = float(gravity)
        self._pairs = ~np.eye(n, dtype=bool)
        self.safety_active = np.zeros(n, dtype=bool)
        self.F = np.zeros((n, 4, 2))
        self.F[:, 3, 0] = 1.0
        self.Qd_raw = np.tile([0.0, 0.0, 0.0, 1.0], (n, 1))
        self.U_limited = np.zeros((n, 3))
        self._h = -1.0
        self._big = np.zeros((2, 4))
        self._big_input = np.zeros(4)

    @property
    def Qf(self) -> np.ndarray:
        """Filter output ``Qf`` (N, 4)."""
        return self.F[:, :, 0]

    @property
    def Qf_dot(self) -> np.ndarray:
        """Filter rate ``Qf_dot`` (N, 4)."""
        return self.F[:, :, 1]

    def _shape(
        self, U: np.ndarray, Q: np.ndarray, p: np.ndarray | None = None, v: np.ndarray | None = None
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        if self.safety is not None and p is not None:
            s = self.safety
            U, self.safety_active = safety_filter.filter_thrust_vector(
                U, p, v, self._mass, self._gravity, s["radius"], s["a_brake"], s["latency"], s["alpha"], self._pairs
            )
        U_lim, limited = limit_thrust_vector(U, self.lo, self.hi, self.tan_tilt)
        if self.safety is not None and p is not None:
            limited = limited | self.safety_active  # conditional integration also while the filter acts
        Qd = desired_quaternion(U_lim, self.Qd_raw)
        self.Qd_raw = Qd
        self.U_limited = U_lim
        return projected_thrust(U_lim, Q), Qd, limited

    def initialize(
        self, U: np.ndarray, Q: np.ndarray, p: np.ndarray | None = None, v: np.ndarray | None = None
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Start the filter at rest on the first command: ``Qf(0) = Q_d(0)``, ``Qf'(0) = 0``.

        ``p``, ``v`` (N, 3): follower positions and velocities for the safety filter (ignored without one).
        """
        self.Qd_raw = np.tile([0.0, 0.0, 0.0, 1.0], (self.n_agents, 1))
        T, Qd, limited = self._shape(U, Q, p, v)
        self.F = np.zeros((self.n_agents, 4, 2))
        self.F[:, :, 0] = Qd
        z = np.zeros((self.n_agents, 3))
        return T, Qd, z, z.copy(), limited

    def step(
        self, U: np.ndarray, Q: np.ndarray, h: float, p: np.ndarray | None = None, v: np.ndarray | None = None
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Shape ``U`` (held over the step), advance the filter from t to t + h, return the commands.

        ``T`` (N,) is from this ``U``; the attitude command (N, 4) is the filter output ``Qbar(t + h)``
        (``filtered_attitude``, default) or the raw extraction of this ``U`` (kept in ``Qd_raw`` either
        way); ``w_d`` (N, 3) is the filter's at ``t + h`` (the raw ``Q_d`` held over the step: exact
        discretisation), ``w_d'`` uses the step average of ``Qf''``, ``(Qf'(t + h) - Qf'(t))/h`` (see the
        module docstring); ``limited`` is the (N,) limit mask (including the followers whose ``U`` the safety
        filter changed, when a filter is configured and ``p``, ``v`` are given).
        """
        T, Qd, limited = self._shape(U, Q, p, v)
        if h != self._h:
            self._set_step(h)
        # one product gives [Qf(t + h), Qf'(t + h), Qf'(t + h), (Qf'(t + h) - Qf'(t))/h] per component
        ZZ = self.F @ self._big + Qd[:, :, None] * self._big_input
        self.F = ZZ[:, :, :2]
        Qf = ZZ[:, :, 0]
        W = rate_from_quaternion_derivative(Qf, ZZ[:, :, 2:])
        if self.filtered_attitude:
            Qd = Qf * (1.0 / np.sqrt(_vecdot(Qf, Qf)))[:, None]
        return T, Qd, W[:, :, 0], W[:, :, 1], limited

    def _set_step(self, h: float) -> None:
        """Cache the exact transition for step ``h`` as one right factor on the rows ``[Qf, Qf']``.

        With ``e = Qf - Q_d`` and ``Phi = expm(A h)``: ``[e, e'](t + h) = [e, e'](t) Phi^T`` and the step
        average of ``Qf''`` is ``(e'(t + h) - e'(t))/h``; substituting ``e = Qf - Q_d`` gives
        ``[Qf, Qf'](t) @ big + Q_d * big_input``.
        """
        P = filter_transition(self.omega, self.zeta, h)
        on_e = np.hstack([P.T, np.array([[P[1, 0], P[1, 0] / h], [P[1, 1], (P[1, 1] - 1.0) / h]])])
        self._big = on_e  # rows: coefficients of Qf and of Qf'
        self._big_input = -on_e[0] + np.array([1.0, 0.0, 0.0, 0.0])  # -Q_d in e, +Q_d back into Qf(t + h)
        self._h = h
