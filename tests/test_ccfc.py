"""Tests of the CCFC baseline (spec §5.1) and of the shared outer-loop parameters (outer_common)."""

import numpy as np
import pytest
import scipy.linalg

from quadfleet.components import avoidance, formation, quaternion
from quadfleet.components.attitude_command import body_z_fast
from quadfleet.components.ccfc import OuterCcfc
from quadfleet.components.outer_common import unreachable_followers
from quadfleet.errors import ScenarioError

G = 9.8
E3 = np.array([0.0, 0.0, 1.0])
P_INITIAL = np.array(  # spec §4.1
    [[-0.1, 0.1, 0.1], [0.45, 5.2, 2.8], [1, 8.5, 8.5], [0.25, 4.5, 6.5], [0.85, 13.5, 10.5], [0.75, 1.5, -1.5]]
)


# --- helpers shared with test_ftc ---------------------------------------------------------------------
def leader(t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Spec §1.4 virtual leader p0, v0, v0_dot."""
    w = 1.0 / (2.0 * np.pi)
    return (
        np.array([-0.1 * np.sin(w * t), 2.5 * t, 0.5 * t]),
        np.array([-0.1 * w * np.cos(w * t), 2.5, 0.5]),
        np.array([0.1 * w * w * np.sin(w * t), 0.0, 0.0]),
    )


def started(comp, p, v, lead, Q=None):
    """Set the outer-loop inputs and leave initialization mode at t = 0."""
    comp.enter_initialization_mode(0.0)
    set_outer_inputs(comp, p, v, lead, Q)
    comp.exit_initialization_mode()
    return comp


def set_outer_inputs(comp, p, v, lead, Q=None):
    comp.set_input("position", p)
    comp.set_input("velocity", v)
    comp.set_input("leader_position", lead[0])
    comp.set_input("leader_velocity", lead[1])
    comp.set_input("leader_acceleration", lead[2])
    if Q is not None:
        comp.set_input("quaternion", Q)


def fly(comp, p, v, t_end, h=1e-3, lead=leader, ideal_attitude=False, record=None):
    """Point masses m v_dot = m g e3 - U under the outer loop, U held per step (exact integration).

    With ``ideal_attitude`` (actuation thrust) the body attitude is the latest Q_d and the applied force
    is T R(Q)^T e3. ``record(k, comp, p, v)`` is called after every step. Returns p, v.
    """
    m = comp.params["mass"][:, None]
    Q = np.tile([0.0, 0.0, 0.0, 1.0], (len(p), 1))
    started(comp, p, v, lead(0.0), Q)
    for k in range(int(round(t_end / h))):
        t = k * h
        set_outer_inputs(comp, p, v, lead(t), Q)
        comp.do_step(t, h)
        if ideal_attitude:
            Q = comp.outputs["attitude_desired"].copy()
            U = comp.outputs["thrust"][:, None] * body_z_fast(Q)
        else:
            U = comp.outputs["thrust_vector"]
        a = G * E3 - U / m
        p = p + v * h + 0.5 * a * h * h
        v = v + a * h
        if record is not None:
            record(k, comp, p, v)
    return p, v


def two_followers(**extra):
    """Follower 1 pinned, follower 2 hears only follower 1 (hand-computable configuration)."""
    par = {
        "n_agents": 2,
        "adjacency": [[0, 1], [1, 0]],
        "pinning": [1, 0],
        "offsets": [[1, 0, 0], [0, 1, 0]],
        "mass": [1.0, 2.0],
        "obstacle_centers": [],
        "obstacle_inner_radius": [],
        "obstacle_outer_radius": [],
        "repulsion_inner_radius": 0.5,
        "repulsion_outer_radius": 1.0,
    }
    par.update(extra)
    return par


P2 = np.array([[1.5, 0.2, -0.1], [0.3, 1.0, 0.4]])
V2 = np.array([[0.1, 0.0, 0.0], [0.0, -0.2, 0.1]])
LEAD2 = (np.zeros(3), np.array([0.0, 0.5, 0.0]), np.array([0.01, 0.0, 0.0]))
# by hand: e_p1 = (p1 - p2 - (D1 - D2)) + (p1 - p0 - D1) = [0.2, 0.2, -0.5] + [0.5, 0.2, -0.1]
#          e_p2 = p2 - p1 - (D2 - D1) = [-0.2, -0.2, 0.5]
#          e_v1 = (v1 - v2) + (v1 - v0) = [0.2, -0.3, -0.1],  e_v2 = v2 - v1 = [-0.1, -0.2, 0.1]
EP2 = np.array([[0.7, 0.4, -0.6], [-0.2, -0.2, 0.5]])
EV2 = np.array([[0.2, -0.3, -0.1], [-0.1, -0.2, 0.1]])


def barrier_by_hand(d, r, R):
    return 4 * (R * R - r * r) * (R * R - d * d) / (d * d - r * r) ** 3


# --- the outer law ---------------------------------------------------------------------------------------
def test_hand_computed_thrust_vector():
    c = started(OuterCcfc("ccfc", two_followers()), P2, V2, LEAD2)
    # d_bar = [2, 1]; e_dot_des = -15 (e_p + e_v):
    #   U1 = (1/2)[2 g e3 - a0 - e_dot_des1] = 0.5 [13.5 - 0.01, 1.5, 19.6 - 10.5]
    #   U2 = (2/1)[g e3 - e_dot_des2] = 2 [-4.5, -6, 9.8 + 9]
    want = np.array([[6.745, 0.75, 4.55], [-9.0, -12.0, 37.6]])
    np.testing.assert_allclose(c.outputs["thrust_vector"], want, atol=1e-12)
    np.testing.assert_allclose(c.outputs["thrust"], np.linalg.norm(want, axis=1), atol=1e-12)
    np.testing.assert_array_equal(c.outputs["attitude_desired"], [[0, 0, 0, 1]] * 2)
    np.testing.assert_array_equal(c.outputs["rate_desired"], 0.0)
    np.testing.assert_array_equal(c.outputs["rate_desired_dot"], 0.0)
    np.testing.assert_array_equal(c.outputs["avoidance"], 0.0)
    np.testing.assert_array_equal(c.outputs["branch"], [0, 0])
    c.do_step(0.0, 1e-3)  # a static law: same inputs, same outputs
    np.testing.assert_allclose(c.outputs["thrust_vector"], want, atol=1e-12)
    e_p, e_v = formation.local_errors(P2, V2, c._setup.adjacency, c._setup.pinning, c._setup.offsets, *LEAD2[:2])
    np.testing.assert_allclose(e_p, EP2, atol=1e-15)
    np.testing.assert_allclose(e_v, EV2, atol=1e-15)


def test_hand_computed_obstacle_and_repulsion_terms():
    f = np.array([0.001, 0.0015, 0.0015])
    obstacle = P2[0] + [2.0, 0.0, 0.0]  # follower 1 at d = 2 inside (1.5, 2.5)
    par = two_followers(
        obstacle_centers=[obstacle],
        obstacle_inner_radius=[1.5],
        obstacle_outer_radius=[2.5],
        repulsion_inner_radius=1.5,
        repulsion_outer_radius=3.0,
    )
    c = started(OuterCcfc("ccfc", par), P2, V2, LEAD2)
    # obstacle: B(2; 1.5, 2.5) = 4 * 4 * 2.25 / 1.75^3 = 6.7172 (spec §1.5 table), away from the obstacle
    a_obs = f * barrier_by_hand(2.0, 1.5, 2.5) * np.array([-2.0, 0.0, 0.0])
    # vehicles: d = |p1 - p2| = 1.526 < clamp floor 1.5 + 0.1 * 1.5 = 1.65, so B is evaluated at 1.65
    r12 = P2[0] - P2[1]
    assert np.linalg.norm(r12) < 1.65
    b12 = barrier_by_hand(1.65, 1.5, 3.0)
    a_av = np.array([a_obs + f * b12 * r12, -f * b12 * r12])
    np.testing.assert_allclose(c.outputs["avoidance"], a_av, rtol=1e-12)
    want = np.array([[6.745, 0.75, 4.55], [-9.0, -12.0, 37.6]]) - np.array([[1.0], [2.0]]) * a_av
    np.testing.assert_allclose(c.outputs["thrust_vector"], want, rtol=1e-12)
    # the gate reproduces the shared functions exactly
    A = avoidance.obstacle_apf(P2, V2, np.array([obstacle]), np.array([1.5]), np.array([2.5]), f, 0.1)[0]
    A += avoidance.vehicle_apf(P2, V2, np.ones((2, 2)) - np.eye(2), 1.5, 3.0, f, 0.1)[0]
    np.testing.assert_array_equal(c.outputs["avoidance"], A)


def test_neighbours_only_repulsion_uses_adjacency_weights():
    par = two_followers(
        n_agents=3,
        adjacency=[[0, 1, 0], [1, 0, 1], [0, 1, 0]],
        pinning=[1, 0, 0],
        offsets=[[0, 0, 0]] * 3,
        mass=[1.0] * 3,
        repulsion_inner_radius=1.5,
        repulsion_outer_radius=3.0,
        repulsion_pairs="neighbours",
    )
    p = np.array([[0.0, 0, 0], [0.0, 2.0, 0], [0.0, 0.0, 2.0]])  # 1-3 close but not neighbours
    c = started(OuterCcfc("ccfc", par), p, np.zeros((3, 3)), LEAD2)
    f = np.array([0.001, 0.0015, 0.0015])
    b12, b23 = barrier_by_hand(2.0, 1.5, 3.0), barrier_by_hand(np.sqrt(8.0), 1.5, 3.0)
    want = f * np.array([b12 * (p[0] - p[1]), b12 * (p[1] - p[0]) + b23 * (p[1] - p[2]), b23 * (p[2] - p[1])])
    np.testing.assert_allclose(c.outputs["avoidance"], want, rtol=1e-12)


def test_thrust_mode_runs_the_shaper():
    c = started(OuterCcfc("ccfc", two_followers(actuation="thrust")), P2, V2, LEAD2)
    U = np.array([[6.745, 0.75, 4.55], [-9.0, -12.0, 37.6]])
    # follower 1: tilt 56 deg, U_z = 4.55 >= 0.2 m g: unlimited; follower 2: U_z = 37.6 <= 4 m g = 78.4
    np.testing.assert_allclose(c.outputs["thrust_vector"], U, atol=1e-12)
    np.testing.assert_array_equal(c.outputs["branch"], [0, 0])
    np.testing.assert_allclose(c.outputs["thrust"], U[:, 2], atol=1e-12)  # level body: projection = U_z
    z = U / np.linalg.norm(U, axis=1, keepdims=True)
    np.testing.assert_allclose(quaternion.body_z_inertial(c.outputs["attitude_desired"]), z, atol=1e-14)
    # v2x = -3 gives U1x = 0.5 (13.49 + 45) and U2x = 2 (-49.5): both tilt beyond 60 deg, branch 2
    set_outer_inputs(c, P2, V2 + [[0, 0, 0], [-3.0, 0, 0]], LEAD2)
    c.do_step(0.0, 1e-3)
    np.testing.assert_array_equal(c.outputs["branch"], [2, 2])
    Ul = c.outputs["thrust_vector"]
    np.testing.assert_allclose(np.degrees(np.arctan2(np.hypot(Ul[:, 0], Ul[:, 1]), Ul[:, 2])), 60.0)
    np.testing.assert_allclose(Ul[:, 2], [4.55, 37.6], atol=1e-12)  # U_z within its limits: kept


def test_state_round_trip():
    c = started(OuterCcfc("ccfc", two_followers(actuation="thrust")), P2, V2, LEAD2)
    for k in range(5):
        set_outer_inputs(c, P2 + 0.01 * k, V2, LEAD2)
        c.do_step(k * 1e-3, 1e-3)
    snap = c.get_state()
    set_outer_inputs(c, P2 + 0.2, V2 - 0.1, LEAD2)
    c.do_step(5e-3, 1e-3)
    first = {k: v.copy() for k, v in c.outputs.items()}
    set_outer_inputs(c, np.zeros((2, 3)), np.zeros((2, 3)), LEAD2)
    c.do_step(6e-3, 1e-3)
    c.set_state(snap)
    set_outer_inputs(c, P2 + 0.2, V2 - 0.1, LEAD2)
    c.do_step(5e-3, 1e-3)
    for k, v in c.outputs.items():
        np.testing.assert_array_equal(v, first[k], err_msg=k)
    assert np.any(first["rate_desired"] != 0.0)  # the shaper state really was exercised


# --- closed loop -------------------------------------------------------------------------------------------
def test_closed_loop_matches_the_linear_consensus_solution():
    # no avoidance, leader at constant velocity: xi_ddot = -D^-1 H (gamma0 xi + gamma1 xi_dot) exactly
    par = {"obstacle_centers": [], "obstacle_inner_radius": [], "obstacle_outer_radius": []}
    par["repulsion_weight"] = [0.0, 0.0, 0.0]
    c = OuterCcfc("ccfc", par)
    v0 = np.array([0.0, 2.5, 0.5])
    lead = lambda t: (v0 * t, v0, np.zeros(3))
    D = c.params["offsets"]
    times, xis = [], []

    def record(k, comp, p, v):
        if (k + 1) % 1000 == 0:
            times.append((k + 1) * 1e-3)
            xis.append(p - v0 * (k + 1) * 1e-3 - D)

    fly(c, P_INITIAL.copy(), np.zeros((6, 3)), 6.0, lead=lead, record=record)
    A = c._setup.adjacency
    H = np.diag(A.sum(1) + c._setup.pinning) - A
    M = np.diag(1.0 / c._setup.d_bar) @ H
    np.testing.assert_allclose(np.sort(np.linalg.eigvals(M).real), [0.121, 0.5, 0.621, 1.379, 1.5, 1.879], atol=1e-3)
    Acl = np.block([[np.zeros((6, 6)), np.eye(6)], [-15.0 * M, -15.0 * M]])
    z0 = np.vstack([P_INITIAL - D, -np.tile(v0, (6, 1))])  # per axis: [xi; xi_dot]
    for t, xi in zip(times, xis):
        exact = (scipy.linalg.expm(Acl * t) @ z0)[:6]
        assert np.max(np.abs(xi - exact)) < 5e-4 * np.max(np.abs(z0[:6])), t
    assert np.max(np.linalg.norm(xis[-1], axis=1)) < 0.1


def test_closed_loop_converges_in_the_default_scenario():
    err = []

    def record(k, comp, p, v):
        err.append(
            np.max(
                np.linalg.norm(formation.formation_error(p, comp.params["offsets"], leader((k + 1) * 1e-3)[0]), axis=1)
            )
        )

    fly(OuterCcfc("ccfc"), P_INITIAL.copy(), np.zeros((6, 3)), 15.0, record=record)
    err = np.array(err)
    assert err[0] > 17.0
    assert np.all(err[8000:] < 0.05)
    # the residual is the leader acceleration the unpinned followers do not receive (< 0.0025 m/s^2)
    assert err[-1] < 3e-3


def test_thrust_mode_closed_loop_with_ideal_attitude_converges():
    err = []
    limited = []

    def record(k, comp, p, v):
        limited.append(comp.outputs["branch"].max())
        err.append(
            np.max(
                np.linalg.norm(formation.formation_error(p, comp.params["offsets"], leader((k + 1) * 1e-3)[0]), axis=1)
            )
        )

    fly(
        OuterCcfc("ccfc", {"actuation": "thrust"}),
        P_INITIAL.copy(),
        np.zeros((6, 3)),
        12.0,
        ideal_attitude=True,
        record=record,
    )
    assert limited[0] == 2  # the first commands exceed the tilt / thrust limits
    assert err[-1] < 0.01


# --- shared parameter validation -----------------------------------------------------------------------------
def test_default_parameters_are_the_spec_scenario():
    c = OuterCcfc("ccfc")
    np.testing.assert_array_equal(c._setup.d_bar, [3, 2, 2, 3, 2, 2])
    np.testing.assert_allclose(c.params["offsets"][4], [-0.2, 6.0, -3.0])
    np.testing.assert_allclose(c.params["obstacle_centers"][:, 0], -0.1 * np.sin(np.array([10, 20, 30]) / np.pi))
    assert c.params["gamma0"] == c.params["gamma1"] == 15.0


def test_unreachable_follower_is_named():
    A = np.zeros((4, 4))
    A[0, 1] = A[1, 0] = A[2, 3] = A[3, 2] = 1.0
    assert unreachable_followers(A, np.array([1.0, 0, 0, 0])) == [2, 3]
    par = {"n_agents": 4, "adjacency": A, "pinning": [1, 0, 0, 0], "offsets": np.zeros((4, 3)), "mass": [1.0] * 4}
    with pytest.raises(ScenarioError) as err:
        OuterCcfc("ccfc", par)
    assert err.value.field == "ccfc.adjacency"
    assert "3, 4 not reachable" in err.value.reason


@pytest.mark.parametrize(
    "change, field, words",
    [
        ({"obstacle_inner_radius": [1.5, 2.5, 1.5]}, "ccfc.obstacle_inner_radius", ["obstacle 2", "2.5", "2.5"]),
        ({"obstacle_outer_radius": [2.5, 2.5, 1.0]}, "ccfc.obstacle_inner_radius", ["obstacle 3", "1.5", "1.0"]),
        ({"repulsion_inner_radius": 3.0}, "ccfc.repulsion_inner_radius", ["3.0"]),
        ({"adjacency": np.ones((6, 6))}, "ccfc.adjacency", ["diagonal"]),
        ({"adjacency": np.triu(np.ones((6, 6)), 1)}, "ccfc.adjacency", ["symmetric"]),
        ({"adjacency": np.zeros((5, 5))}, "ccfc.adjacency", ["6x6"]),
        ({"adjacency": [[0, 1]] * 6}, "ccfc.adjacency", ["shape"]),
        ({"pinning": [0.0] * 6}, "ccfc.pinning", ["pinned"]),
        ({"pinning": [1.0, 0, 0, -1.0, 0, 0]}, "ccfc.pinning", [">= 0"]),
        ({"pinning": [1.0] * 5}, "ccfc.pinning", ["(6,)"]),
        ({"offsets": np.zeros((6, 2))}, "ccfc.offsets", ["shape"]),
        ({"offsets": np.zeros((5, 3))}, "ccfc.offsets", ["(6, 3)"]),
        ({"mass": [1.0] * 5}, "ccfc.mass", ["(6,)"]),
        ({"mass": [1.0, 1, 1, 1, 1, 0]}, "ccfc.mass", ["> 0"]),
        ({"obstacle_centers": [[0, 0]]}, "ccfc.obstacle_centers", ["Kx3"]),
        ({"obstacle_inner_radius": [1.5, 1.5]}, "ccfc.obstacle_inner_radius", ["(3,)"]),
        ({"actuation": "rotor"}, "ccfc.actuation", ["force, thrust"]),
        ({"repulsion_pairs": "some"}, "ccfc.repulsion_pairs", ["all, neighbours"]),
        ({"barrier_clamp": 1.0}, "ccfc.barrier_clamp", ["< 1"]),
        ({"thrust_min_factor": 5.0}, "ccfc.thrust_min_factor", ["thrust_max_factor"]),
        ({"tilt_max_deg": 90.0}, "ccfc.tilt_max_deg", ["< 90"]),
        ({"command_attitude": "smooth"}, "ccfc.command_attitude", ["filtered, raw"]),
        ({"gamma0": 0.0}, "ccfc.gamma0", ["> 0"]),
        ({"gains": 1.0}, "ccfc.gains", ["unknown"]),
    ],
)
def test_bad_parameters(change, field, words):
    with pytest.raises(ScenarioError) as err:
        OuterCcfc("ccfc", change)
    assert err.value.field == field
    for w in words:
        assert w in str(err.value)


def test_empty_obstacle_set_is_accepted():
    c = OuterCcfc("ccfc", {"obstacle_centers": [], "obstacle_inner_radius": [], "obstacle_outer_radius": []})
    assert c.params["obstacle_centers"].shape == (0, 3)
