"""Shared set-up of the outer-loop tests: small fleets, inputs, started components, vectors for the laws.

The laws take element values: a vector is built with ``vec.vector`` (a tuple of floats when compiled, a
(3, 1) array on the numpy path), so a law called from a test runs in either mode; :func:`arr` and
:func:`num` turn its results back into plain numpy values.
"""

from __future__ import annotations

import numpy as np

from quadfleet.components.outer_aftntsc import OuterAftntsc
from quadfleet.components.outer_ccfc import OuterCcfc
from quadfleet.components.outer_ftc import OuterFtc
from quadfleet.components.vec import quat, vector

G = 9.8
E3 = np.array([0.0, 0.0, 1.0])
CLASSES = (OuterAftntsc, OuterCcfc, OuterFtc)
LINK_INPUTS = ("link_active", "leader_link_active")
LEADER_INPUTS = ("leader_position", "leader_velocity", "leader_acceleration")
NO_OBSTACLES = {"obstacle_centers": [], "obstacle_inner_radius": [], "obstacle_outer_radius": []}


# --- vectors for the laws ---------------------------------------------------------------------------------
def v3(x) -> tuple | np.ndarray:
    """A 3-vector argument of a law."""
    return vector(float(x[0]), float(x[1]), float(x[2]))


def q4(x) -> tuple | np.ndarray:
    """A quaternion argument of a law ``[q1 q2 q3 eta]``."""
    return quat(v3(x[:3]), float(x[3]))


def arr(v) -> np.ndarray:
    """A law's vector result as a flat float array."""
    return np.asarray(v, dtype=float).reshape(-1)


def num(x) -> float:
    """A law's scalar result as a float."""
    return float(np.asarray(x, dtype=float).reshape(-1)[0])


# --- rotations (the convention of components/quaternion.py, written out) -----------------------------------
def rotation(Q) -> np.ndarray:
    """``R(Q) = (eta^2 - q.q) I + 2 q q^T - 2 eta S(q)`` (inertial -> body)."""
    q, eta = np.asarray(Q[:3], dtype=float), float(Q[3])
    S = np.array([[0.0, -q[2], q[1]], [q[2], 0.0, -q[0]], [-q[1], q[0], 0.0]])
    return (eta * eta - q @ q) * np.eye(3) + 2.0 * np.outer(q, q) - 2.0 * eta * S


def kinematics(Q) -> np.ndarray:
    """``E(Q) = [eta I + S(q); -q^T]`` (4 x 3): ``Q_dot = E(Q) w / 2``."""
    q, eta = np.asarray(Q[:3], dtype=float), float(Q[3])
    S = np.array([[0.0, -q[2], q[1]], [q[2], 0.0, -q[0]], [-q[1], q[0], 0.0]])
    return np.vstack([eta * np.eye(3) + S, -q[None, :]])


# --- the paper's leader and small fleets -----------------------------------------------------------------
def leader(t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The paper's virtual leader p0, v0, v0_dot at t."""
    w = 1.0 / (2.0 * np.pi)
    return (
        np.array([-0.1 * np.sin(w * t), 2.5 * t, 0.5 * t]),
        np.array([-0.1 * w * np.cos(w * t), 2.5, 0.5]),
        np.array([0.1 * w * w * np.sin(w * t), 0.0, 0.0]),
    )


def two_followers(**extra) -> dict:
    """Follower 1 pinned, follower 2 hears only follower 1; slots 6 m apart, masses 1 and 2, no obstacles."""
    return {
        "n_agents": 2,
        "adjacency": [[0.0, 1.0], [1.0, 0.0]],
        "pinning": [1.0, 0.0],
        "offsets": [[0.0, 0.0, 0.0], [6.0, 0.0, 0.0]],
        "mass": [1.0, 2.0],
        **NO_OBSTACLES,
        **extra,
    }


#: inputs of :func:`two_followers`: 6.2 m apart (no repulsion), errors of order 1
TWO = {
    "position": np.array([[0.5, 0.2, -0.1], [6.3, 1.0, 0.4]]),
    "velocity": np.array([[0.1, 0.0, 0.3], [0.0, -0.2, 0.1]]),
    "quaternion": np.array([[0.0, 0.0, 0.0, 1.0], [0.0, 0.0, 0.0, 1.0]]),
    "leader_position": np.zeros(3),
    "leader_velocity": np.array([0.0, 0.5, 0.0]),
    "leader_acceleration": np.array([0.01, 0.0, -0.02]),
}

#: formation slots 20 m apart (integers): with no obstacles, no avoidance band is ever active near them
GRID = np.array([[0, 0, 0], [20, 0, 0], [40, 0, 0], [0, 20, 0], [20, 20, 0], [40, 20, 0]], dtype=float)


def random_inputs(rng: np.random.Generator, n: int = 6, offsets: np.ndarray = GRID, spread: float = 0.5) -> dict:
    """Inputs near the formation ``offsets`` around a random leader, random velocities and attitudes."""
    q = rng.normal(size=(n, 4)) * 0.05 + [0.0, 0.0, 0.0, 1.0]
    q /= np.sqrt((q * q).sum(1))[:, None]
    lead = rng.normal(size=(3, 3))
    return {
        "position": lead[0] + offsets[:n] + rng.normal(scale=spread, size=(n, 3)),
        "velocity": rng.normal(size=(n, 3)),
        "quaternion": q,
        "leader_position": lead[0],
        "leader_velocity": lead[1],
        "leader_acceleration": lead[2],
    }


# --- components ------------------------------------------------------------------------------------------------
def feed(c, x: dict) -> None:
    """Set every input named in ``x``."""
    for name, value in x.items():
        c.set_input(name, value)


def started(cls, params: dict | None = None, x: dict | None = None, t0: float = 0.0):
    """``cls("outer", params)`` fed ``x`` and initialised at ``t0``."""
    c = cls("outer", params)
    c.enter_initialization_mode(t0)
    if x is not None:
        feed(c, x)
    c.exit_initialization_mode()
    return c


def outputs(c) -> dict[str, np.ndarray]:
    """Copies of every output."""
    return {k: np.array(v) for k, v in c.outputs.items()}


def controller_snapshot(c) -> dict:
    """``c.get_state()`` without the link inputs: for a reference component that keeps its own (all up)."""
    snap = c.get_state()
    for name in LINK_INPUTS:
        snap["inputs"].pop(name, None)
    return snap


def assert_outputs(got: dict, want: dict, rows=None, rtol: float = 0.0, where: str = "") -> None:
    """Every output equal at ``rows`` (all rows by default): bit for bit, or to ``rtol`` of each output's scale."""
    for k, w in want.items():
        a, b = np.asarray(got[k]), np.asarray(w)
        if rows is not None:
            a, b = a[rows], b[rows]
        if rtol == 0.0 or b.dtype.kind != "f":
            np.testing.assert_array_equal(a, b, err_msg=f"{where}: {k}")
        else:
            np.testing.assert_allclose(a, b, rtol=rtol, atol=rtol * max(1.0, float(np.abs(b).max(initial=0.0))),
                                       err_msg=f"{where}: {k}")  # fmt: skip


# --- the consensus errors, written out ---------------------------------------------------------------------
def local_errors_by_hand(A, b, D, p, v, p0, v0, P=None, V=None, P0=None, V0=None):
    """``e_pj = sum_i a_ji ((p_j - D_j) - (P[j,i] - D_i)) + b_j ((p_j - D_j) - P0[j])`` and ``e_v`` likewise,
    by loops. ``P[j, i]``, ``V[j, i]``: what receiver j has of sender i (default: the current values),
    ``P0[j]``, ``V0[j]``: its leader message (default: the current p0, v0)."""
    A, b, D, p, v = (np.asarray(x, dtype=float) for x in (A, b, D, p, v))
    n = len(b)
    P = np.broadcast_to(p, (n, n, 3)) if P is None else P
    V = np.broadcast_to(v, (n, n, 3)) if V is None else V
    P0 = np.broadcast_to(p0, (n, 3)) if P0 is None else P0
    V0 = np.broadcast_to(v0, (n, 3)) if V0 is None else V0
    e_p, e_v = np.zeros((n, 3)), np.zeros((n, 3))
    for j in range(n):
        for i in range(n):
            if A[j, i] != 0.0:
                e_p[j] += A[j, i] * ((p[j] - D[j]) - (P[j, i] - D[i]))
                e_v[j] += A[j, i] * (v[j] - V[j, i])
        e_p[j] += b[j] * ((p[j] - D[j]) - P0[j])
        e_v[j] += b[j] * (v[j] - V0[j])
    return e_p, e_v


def barrier_by_hand(d: float, r: float, R: float) -> float:
    """Eq. (5): ``4 (R^2 - r^2)(R^2 - d^2) / (d^2 - r^2)^3`` on ``r < d < R``."""
    return 4.0 * (R * R - r * r) * (R * R - d * d) / (d * d - r * r) ** 3 if r < d < R else 0.0
