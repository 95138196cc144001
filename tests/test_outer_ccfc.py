"""The CCFC outer loop (components/outer_ccfc.py): the consensus force law through the component's ports.

    U_j = (m_j/d_bar_j)[d_bar_j g e3 - b_j v0_dot + gamma0 e_pj + gamma1 e_vj] - m_j A_j

with the local errors written out by hand (``helpers.outer_cases.local_errors_by_hand``).
"""

from __future__ import annotations

import numpy as np
import pytest
import scipy.linalg
from helpers.outer_cases import (
    E3,
    NO_OBSTACLES,
    TWO,
    G,
    arr,
    barrier_by_hand,
    feed,
    local_errors_by_hand,
    outputs,
    rotation,
    started,
    two_followers,
    v3,
)

from quadfleet.components.outer_ccfc import OuterCcfc, ccfc_error_acceleration
from quadfleet.errors import ScenarioError

H = 1e-3
F = np.array([0.001, 0.0015, 0.0015])  # the paper's f1 = f2


def consensus_by_hand(params: dict, x: dict, A_vec=None, adjacency=None, pinning=None, **held) -> np.ndarray:
    """``U`` of every follower from the errors by hand; ``A_vec`` the avoidance vector (default 0)."""
    A = np.asarray(params["adjacency"] if adjacency is None else adjacency, dtype=float)
    b = np.asarray(params["pinning"] if pinning is None else pinning, dtype=float)
    m = np.asarray(params["mass"], dtype=float)
    e_p, e_v = local_errors_by_hand(A, b, params["offsets"], x["position"], x["velocity"], x["leader_position"],
                                    x["leader_velocity"], **held)  # fmt: skip
    d_bar = A.sum(axis=1) + b
    g0, g1 = params.get("gamma0", 15.0), params.get("gamma1", 15.0)
    inner = d_bar[:, None] * G * E3 - b[:, None] * x["leader_acceleration"] + g0 * e_p + g1 * e_v
    with np.errstate(divide="ignore", invalid="ignore"):  # NaN for a follower that hears nobody
        U = (m / d_bar)[:, None] * inner
    if A_vec is not None:
        U = U - m[:, None] * A_vec
    return U


def test_error_acceleration_law():
    e_p, e_v = np.array([0.7, 0.4, -0.6]), np.array([0.2, -0.3, -0.1])
    np.testing.assert_allclose(arr(ccfc_error_acceleration(v3(e_p), v3(e_v), 15.0, 4.0)), -15.0 * e_p - 4.0 * e_v)


def test_consensus_force_law_by_hand():
    c = started(OuterCcfc, two_followers(), TWO)
    want = consensus_by_hand(two_followers(), TWO)
    # written out: e_p1 = (p1 - p2 + D2) + (p1 - p0) = [0.2, -0.8, -0.5] + [0.5, 0.2, -0.1],
    # e_v1 = (v1 - v2) + (v1 - v0) = [0.1, 0.2, 0.2] + [0.1, -0.5, 0.3]; d_bar = [2, 1]
    np.testing.assert_allclose(want[0], 0.5 * (2 * G * E3 - TWO["leader_acceleration"] + 15.0 * np.array(
        [0.7, -0.6, -0.6]) + 15.0 * np.array([0.2, -0.3, 0.5])), rtol=1e-14)  # fmt: skip
    np.testing.assert_allclose(c.outputs["thrust_vector"], want, rtol=1e-14)
    np.testing.assert_allclose(c.outputs["thrust"], np.linalg.norm(want, axis=1), rtol=1e-14)
    np.testing.assert_array_equal(c.outputs["attitude_desired"], [[0.0, 0.0, 0.0, 1.0]] * 2)
    np.testing.assert_array_equal(c.outputs["rate_desired"], 0.0)
    np.testing.assert_array_equal(c.outputs["rate_desired_dot"], 0.0)
    np.testing.assert_array_equal(c.outputs["avoidance"], 0.0)
    np.testing.assert_array_equal(c.outputs["branch"], [0, 0])
    c.do_step(0.0, H)  # memoryless: the same inputs give the same command
    np.testing.assert_allclose(c.outputs["thrust_vector"], want, rtol=1e-14)


def test_weighted_graph_and_gains():
    """Non-unit weights a_ji, b_j and gains: the normalisation m/d_bar uses the weighted degree."""
    params = {
        "n_agents": 3,
        "adjacency": [[0.0, 0.5, 2.0], [0.5, 0.0, 0.0], [2.0, 0.0, 0.0]],
        "pinning": [1.5, 0.0, 0.0],
        "offsets": [[0.0, 0.0, 0.0], [6.0, 0.0, 0.0], [0.0, 6.0, 0.0]],
        "mass": [1.0, 0.5, 3.0],
        "gamma0": 4.0,
        "gamma1": 2.5,
        **NO_OBSTACLES,
    }
    rng = np.random.default_rng(3)
    x = {"position": np.array(params["offsets"]) + rng.normal(scale=0.5, size=(3, 3)),
         "velocity": rng.normal(size=(3, 3)), "leader_position": rng.normal(size=3),
         "leader_velocity": rng.normal(size=3), "leader_acceleration": rng.normal(size=3)}  # fmt: skip
    x["position"] += x["leader_position"]
    c = started(OuterCcfc, params, x)
    np.testing.assert_allclose(c.outputs["thrust_vector"], consensus_by_hand(params, x), rtol=1e-13)


# --- avoidance ------------------------------------------------------------------------------------------------
def test_obstacle_and_repulsion_terms_by_hand_and_their_sign():
    """A_j = f1 (.) B(l) (p_j - c) + f2 (.) B(m) (p_j - p_i): it points away from the obstacle and the other
    vehicle, and the command loses m A, so the acceleration g e3 - U/m gains +A: away."""
    x = {**TWO, "position": np.array([[0.5, 0.2, -0.1], [1.8, 1.2, 0.4]])}  # 1.71 m apart
    obstacle = x["position"][0] + [0.0, -2.0, 0.0]  # follower 1 at 2 m, inside (1.5, 2.5)
    params = two_followers(obstacle_centers=[obstacle.tolist()], obstacle_inner_radius=[1.5],
                           obstacle_outer_radius=[2.5])  # fmt: skip
    c = started(OuterCcfc, params, x)
    r12 = x["position"][0] - x["position"][1]
    d12 = float(np.linalg.norm(r12))
    assert 1.575 < d12 < 3.0  # above the barrier floor 1.5 + 0.05 (3 - 1.5)
    rep = F * barrier_by_hand(d12, 1.5, 3.0) * r12
    obs = F * barrier_by_hand(2.0, 1.5, 2.5) * (x["position"][0] - obstacle)
    A = np.array([obs + rep, -rep])
    np.testing.assert_allclose(c.outputs["avoidance"], A, rtol=1e-13)
    np.testing.assert_allclose(c.outputs["thrust_vector"], consensus_by_hand(params, x, A), rtol=1e-13)
    assert obs @ (x["position"][0] - obstacle) > 0.0  # away from the obstacle
    assert A[1] @ (x["position"][1] - x["position"][0]) > 0.0  # follower 2 away from follower 1
    free = started(OuterCcfc, two_followers(repulsion_weight=[0.0] * 3), x).outputs
    delta_acc = -(c.outputs["thrust_vector"] - free["thrust_vector"]) / np.array([[1.0], [2.0]])
    np.testing.assert_allclose(delta_acc[1], A[1], rtol=1e-12)


def test_repulsion_inside_the_clamp_floor_and_neighbours_only_pairs():
    """Closer than the floor r + 0.05 (R - r) = 1.575 m the constant extension holds the barrier there; with
    ``repulsion_pairs = "neighbours"`` only graph neighbours repel (followers 1 and 3 are not neighbours on a path)."""
    params = {
        "n_agents": 3,
        "adjacency": [[0.0, 1.0, 0.0], [1.0, 0.0, 1.0], [0.0, 1.0, 0.0]],
        "pinning": [1.0, 0.0, 0.0],
        "offsets": [[0.0, 0.0, 0.0]] * 3,
        "mass": [1.0] * 3,
        "barrier_extension": "constant",
        **NO_OBSTACLES,
    }
    p = np.array([[0.0, 0.0, 0.0], [0.0, 1.55, 0.0], [0.0, 0.0, 2.0]])
    x = {**TWO, "position": p, "velocity": np.zeros((3, 3)), "quaternion": np.tile([0.0, 0.0, 0.0, 1.0], (3, 1))}
    b_clamped, b13, b23 = barrier_by_hand(1.575, 1.5, 3.0), barrier_by_hand(2.0, 1.5, 3.0), barrier_by_hand(
        np.sqrt(1.55**2 + 4.0), 1.5, 3.0)  # fmt: skip
    every = started(OuterCcfc, params, x).outputs["avoidance"]
    want = F * np.array([
        b_clamped * (p[0] - p[1]) + b13 * (p[0] - p[2]),
        b_clamped * (p[1] - p[0]) + b23 * (p[1] - p[2]),
        b13 * (p[2] - p[0]) + b23 * (p[2] - p[1]),
    ])  # fmt: skip
    np.testing.assert_allclose(every, want, rtol=1e-13)
    graph = started(OuterCcfc, {**params, "repulsion_pairs": "neighbours"}, x).outputs["avoidance"]
    want = F * np.array([b_clamped * (p[0] - p[1]), b_clamped * (p[1] - p[0]) + b23 * (p[1] - p[2]),
                         b23 * (p[2] - p[1])])  # fmt: skip
    np.testing.assert_allclose(graph, want, rtol=1e-13)


# --- link failures ----------------------------------------------------------------------------------------------
CUT = np.array([[1.0, 0.0], [0.0, 1.0]])


def test_drop_isolated_follower_hovers_with_its_avoidance():
    x = {**TWO, "position": np.array([[0.5, 0.2, -0.1], [1.8, 1.2, 0.4]])}  # in the repulsion band
    c = started(OuterCcfc, two_followers(), x)
    c.set_input("link_active", CUT)
    c.do_step(0.0, H)
    A = c.outputs["avoidance"]
    assert np.all(A != 0.0)
    np.testing.assert_array_equal(c.outputs["branch"], [0, 3])
    np.testing.assert_allclose(c.outputs["thrust_vector"][1], 2.0 * (G * E3 - A[1]), rtol=1e-15)
    alone = consensus_by_hand(two_followers(), x, A, adjacency=np.zeros((2, 2)))  # follower 1: the leader only
    np.testing.assert_allclose(c.outputs["thrust_vector"][0], alone[0], rtol=1e-14)
    c.set_input("leader_link_active", [0.0, 1.0])  # follower 1 loses the leader too
    c.do_step(H, H)
    np.testing.assert_array_equal(c.outputs["branch"], [3, 3])
    np.testing.assert_allclose(c.outputs["thrust_vector"], np.array([[1.0], [2.0]]) * (G * E3 - A), rtol=1e-15)


def test_hold_uses_the_values_of_the_last_delivered_step():
    c = started(OuterCcfc, two_followers(on_link_failure="hold"), TWO)
    moved = {**TWO, "position": TWO["position"] + 0.3, "velocity": TWO["velocity"] - 0.2,
             "leader_position": TWO["leader_position"] + 0.1, "leader_velocity": TWO["leader_velocity"] + 0.1,
             "leader_acceleration": TWO["leader_acceleration"] * 2.0}  # fmt: skip
    feed(c, moved)
    c.set_input("link_active", CUT)
    c.set_input("leader_link_active", [0.0, 1.0])
    c.do_step(0.0, H)
    P = np.array([[TWO["position"][0], TWO["position"][1]]] * 2)  # receiver j has sender i's values of t0
    V = np.array([[TWO["velocity"][0], TWO["velocity"][1]]] * 2)
    P0, V0 = np.array([TWO["leader_position"]] * 2), np.array([TWO["leader_velocity"]] * 2)
    stale = {**moved, "leader_acceleration": TWO["leader_acceleration"]}  # b_1 v0_dot held too
    want = consensus_by_hand(two_followers(), stale, P=P, V=V, P0=P0, V0=V0)
    np.testing.assert_allclose(c.outputs["thrust_vector"], want, rtol=1e-14)
    np.testing.assert_array_equal(c.outputs["branch"], [0, 0])  # nobody is isolated under hold


# --- actuation thrust -------------------------------------------------------------------------------------------
def test_thrust_actuation_runs_the_shaper():
    c = started(OuterCcfc, two_followers(actuation="thrust"), TWO)
    U = consensus_by_hand(two_followers(), TWO)
    tilt = np.degrees(np.arctan2(np.hypot(U[:, 0], U[:, 1]), U[:, 2]))
    assert np.all(tilt < 60.0) and np.all(U[:, 2] > 0.2 * G * np.array([1.0, 2.0]))  # inside the limits
    np.testing.assert_allclose(c.outputs["thrust_vector"], U, rtol=1e-14)
    np.testing.assert_array_equal(c.outputs["branch"], [0, 0])
    np.testing.assert_allclose(c.outputs["thrust"], U[:, 2], rtol=1e-14)  # level body: T = U . e3
    for j in range(2):  # the filter starts at rest on Q_d: the body axis of Q_d is U/|U|
        np.testing.assert_allclose(rotation(c.outputs["attitude_desired"][j]).T @ E3, U[j] / np.linalg.norm(U[j]),
                                   atol=1e-14)  # fmt: skip
    tilted = {**TWO, "velocity": TWO["velocity"] + [[0.0, 0.0, 0.0], [-3.0, 0.0, 0.0]]}
    feed(c, tilted)
    c.do_step(0.0, H)
    np.testing.assert_array_equal(c.outputs["branch"], [2, 2])  # both beyond 60 deg now
    Ul = c.outputs["thrust_vector"]
    np.testing.assert_allclose(np.degrees(np.arctan2(np.hypot(Ul[:, 0], Ul[:, 1]), Ul[:, 2])), 60.0, rtol=1e-12)
    np.testing.assert_allclose(Ul[:, 2], consensus_by_hand(two_followers(), tilted)[:, 2], rtol=1e-14)


def test_force_actuation_ignores_the_shaper_settings():
    plain = started(OuterCcfc, two_followers(), TWO).outputs
    other = started(OuterCcfc, two_followers(tilt_max_deg=5.0, thrust_max_factor=0.5, safety_filter=True), TWO)
    for name, value in plain.items():
        np.testing.assert_array_equal(other.outputs[name], value, err_msg=name)


# --- closed loop ------------------------------------------------------------------------------------------------
def test_closed_loop_is_the_linear_consensus_solution():
    """No avoidance, a constant-velocity leader, point masses ``m v_dot = m g e3 - U``: per axis
    ``xi_ddot = -D^-1 H (gamma0 xi + gamma1 xi_dot)`` exactly, so the formation error follows expm."""
    params = {**NO_OBSTACLES, "repulsion_weight": [0.0] * 3}
    c = OuterCcfc("outer", params)
    D = np.array(c.params["offsets"])
    A, b = np.array(c.params["adjacency"]), np.array(c.params["pinning"])
    v0 = np.array([0.0, 2.5, 0.5])
    p = np.array([[-0.1, 0.1, 0.1], [0.45, 5.2, 2.8], [1, 8.5, 8.5], [0.25, 4.5, 6.5], [0.85, 13.5, 10.5],
                  [0.75, 1.5, -1.5]])  # fmt: skip
    v = np.zeros((6, 3))
    Hm = np.diag(A.sum(1) + b) - A
    M = np.diag(1.0 / (A.sum(1) + b)) @ Hm
    Acl = np.block([[np.zeros((6, 6)), np.eye(6)], [-15.0 * M, -15.0 * M]])
    z0 = np.vstack([p - D, -np.tile(v0, (6, 1))])
    c.enter_initialization_mode(0.0)
    c.exit_initialization_mode()
    for k in range(2000):
        t = k * H
        feed(c, {"position": p, "velocity": v, "leader_position": v0 * t, "leader_velocity": v0})
        c.do_step(t, H)
        a = G * E3 - c.outputs["thrust_vector"]
        p, v = p + H * v + 0.5 * H * H * a, v + H * a
        if (k + 1) % 500 == 0:
            exact = (scipy.linalg.expm(Acl * (t + H)) @ z0)[:6]
            # the command is held over each step: the sampled loop is the continuous one to O(h)
            assert np.abs(p - v0 * (t + H) - D - exact).max() < 5e-4 * np.abs(z0[:6]).max(), t
    assert np.abs(p - v0 * 2.0 - D).max() < 0.1 * np.abs(z0[:6]).max()


# --- parameters, ports, state -----------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "change, field, value",
    [
        ({"gamma0": 0.0}, "outer.gamma0", 0.0),
        ({"gamma1": -1.0}, "outer.gamma1", -1.0),
        ({"gains": 1.0}, "outer.gains", 1.0),
        ({"adjacency": np.triu(np.ones((6, 6)), 1).tolist()}, "outer.adjacency", np.triu(np.ones((6, 6)), 1).tolist()),
        ({"repulsion_inner_radius": 3.0}, "outer.repulsion_inner_radius", 3.0),
        ({"actuation": "rotor"}, "outer.actuation", "rotor"),
    ],
)
def test_bad_parameters_name_the_field_and_the_value(change, field, value):
    with pytest.raises(ScenarioError) as err:
        OuterCcfc("outer", change)
    assert err.value.field == field and err.value.value == value


def test_unreachable_followers_are_named():
    A = np.zeros((4, 4))
    A[0, 1] = A[1, 0] = A[2, 3] = A[3, 2] = 1.0
    with pytest.raises(ScenarioError, match="3, 4 not reachable") as err:
        OuterCcfc("outer", {"n_agents": 4, "adjacency": A, "pinning": [1, 0, 0, 0], "offsets": np.zeros((4, 3)),
                            "mass": [1.0] * 4})  # fmt: skip
    assert err.value.field == "outer.adjacency"


def test_ports():
    c = OuterCcfc("outer", two_followers())
    assert [v.name for v in c.variables if v.causality == "output"] == [
        "thrust_vector", "thrust", "attitude_desired", "rate_desired", "rate_desired_dot", "avoidance", "branch",
    ]  # fmt: skip
    assert c.variable("avoidance").unit == "m/s2" and c.variable("branch").dtype == "int64"
    assert {v.name for v in c.variables if v.causality == "input" and not v.required} == {
        "link_active",
        "leader_link_active",
    }


def test_state_round_trip():
    c = started(OuterCcfc, two_followers(actuation="thrust"), TWO)
    for k in range(5):
        feed(c, {"position": TWO["position"] + 0.01 * k})
        c.do_step(k * H, H)
    snap = c.get_state()
    feed(c, {"position": TWO["position"] + 0.2, "velocity": TWO["velocity"] - 0.1})
    c.do_step(5 * H, H)
    first = outputs(c)
    feed(c, {"position": np.zeros((2, 3)), "velocity": np.zeros((2, 3))})
    c.do_step(6 * H, H)
    c.set_state(snap)
    feed(c, {"position": TWO["position"] + 0.2, "velocity": TWO["velocity"] - 0.1})
    c.do_step(5 * H, H)
    for k, v in outputs(c).items():
        np.testing.assert_array_equal(v, first[k], err_msg=k)
    assert np.any(first["rate_desired"] != 0.0)  # the shaper's filter state was exercised
