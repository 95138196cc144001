"""The FTC outer loop (components/outer_ftc.py): the NTSM surface and law by hand, through the ports.

s_j         = e_p + (1/beta_f) sig(e_v)^gamma_f
e_v_dot_des = -(beta_f/gamma_f) sig(e_v)^(2 - gamma_f) - K_f sgn(s)
U_j         = (m_j/d_bar_j)[d_bar_j g e3 - b_j v0_dot - e_v_dot_des] - m_j A_j
"""

from __future__ import annotations

import numpy as np
import pytest
from helpers.outer_cases import (
    E3,
    NO_OBSTACLES,
    TWO,
    G,
    arr,
    feed,
    local_errors_by_hand,
    outputs,
    rotation,
    started,
    two_followers,
    v3,
)
from scipy.integrate import solve_ivp

from quadfleet.components.outer_ftc import OuterFtc, ntsm_error_acceleration, ntsm_surface
from quadfleet.components.vec import sig3
from quadfleet.errors import ScenarioError

BETA, GAMMA, K = 2.0, 5.0 / 3.0, 5.0
H = 1e-3


def ntsm_by_hand(params: dict, x: dict, A_vec=None, adjacency=None, **held) -> tuple[np.ndarray, np.ndarray]:
    """``(s, U)`` of every follower from the errors by hand."""
    A = np.asarray(params["adjacency"] if adjacency is None else adjacency, dtype=float)
    b, m = np.asarray(params["pinning"], dtype=float), np.asarray(params["mass"], dtype=float)
    e_p, e_v = local_errors_by_hand(A, b, params["offsets"], x["position"], x["velocity"], x["leader_position"],
                                    x["leader_velocity"], **held)  # fmt: skip
    beta, gamma, k = params.get("beta_f", BETA), params.get("gamma_f", GAMMA), params.get("k_f", K)
    s = e_p + np.sign(e_v) * np.abs(e_v) ** gamma / beta
    des = -(beta / gamma) * np.sign(e_v) * np.abs(e_v) ** (2.0 - gamma) - k * np.sign(s)
    d_bar = A.sum(axis=1) + b
    with np.errstate(divide="ignore", invalid="ignore"):
        U = (m / d_bar)[:, None] * (d_bar[:, None] * G * E3 - b[:, None] * x["leader_acceleration"] - des)
    return s, U if A_vec is None else U - m[:, None] * A_vec


# --- the laws with floats ----------------------------------------------------------------------------------------
def test_sig():
    np.testing.assert_allclose(arr(sig3(v3([-8.0, 0.0, 27.0]), 1.0 / 3.0)), [-2.0, 0.0, 3.0], rtol=1e-15)
    assert arr(sig3(v3([-0.0, 0.0, 0.0]), 0.5)).tolist() == [0.0, 0.0, 0.0]
    np.testing.assert_allclose(arr(sig3(v3([-4.0, 0.25, 9.0]), 0.5)), [-2.0, 0.5, 3.0], rtol=1e-15)


def test_ntsm_surface_and_law():
    e_p, e_v = np.array([0.7, -0.6, 0.01]), np.array([0.2, -0.3, -0.5])
    s = arr(ntsm_surface(v3(e_p), v3(e_v), BETA, GAMMA))
    np.testing.assert_allclose(s, e_p + np.sign(e_v) * np.abs(e_v) ** GAMMA / BETA, rtol=1e-15)
    assert np.sign(s[2]) == -1.0  # the velocity term flips the sign of the third axis
    des = arr(ntsm_error_acceleration(v3(s), v3(e_v), BETA, GAMMA, K))
    np.testing.assert_allclose(des, -1.2 * np.sign(e_v) * np.abs(e_v) ** (1.0 / 3.0) - K * np.sign(s), rtol=1e-15)


# --- the component ------------------------------------------------------------------------------------------------
def test_surface_and_command_by_hand():
    c = started(OuterFtc, two_followers(), TWO)
    s, U = ntsm_by_hand(two_followers(), TWO)
    np.testing.assert_allclose(c.outputs["sliding"], s, rtol=1e-15)
    np.testing.assert_allclose(c.outputs["thrust_vector"], U, rtol=1e-14)
    # follower 1 written out: e_v1 = [0.2, -0.3, 0.5], s1 > 0, < 0, < 0; d_bar = 2, b = 1, m = 1
    e_v1 = np.array([0.2, -0.3, 0.5])
    row = 0.5 * (2 * G * E3 - TWO["leader_acceleration"] + 1.2 * np.sign(e_v1) * np.abs(e_v1) ** (1 / 3)
                 + K * np.array([1.0, -1.0, -1.0]))  # fmt: skip
    assert np.array_equal(np.sign(s[0]), [1.0, -1.0, -1.0])
    np.testing.assert_allclose(U[0], row, rtol=1e-14)
    np.testing.assert_array_equal(c.outputs["branch"], [0, 0])
    np.testing.assert_array_equal(c.outputs["attitude_desired"], [[0.0, 0.0, 0.0, 1.0]] * 2)
    c.do_step(0.0, H)  # memoryless
    np.testing.assert_allclose(c.outputs["thrust_vector"], U, rtol=1e-14)
    np.testing.assert_allclose(c.outputs["sliding"], s, rtol=1e-15)


def test_avoidance_enters_the_command_with_the_sign_of_an_acceleration_away():
    x = {**TWO, "position": np.array([[0.5, 0.2, -0.1], [1.8, 1.2, 0.4]])}  # 1.71 m apart: repulsion band
    c = started(OuterFtc, two_followers(), x)
    A = c.outputs["avoidance"]
    rel = x["position"][0] - x["position"][1]
    assert A[0] @ rel > 0.0 and A[1] @ rel < 0.0  # each away from the other
    np.testing.assert_allclose(A[0], -A[1], rtol=1e-15)  # equal weights, equal and opposite
    s, U = ntsm_by_hand(two_followers(), x, A)
    np.testing.assert_allclose(c.outputs["thrust_vector"], U, rtol=1e-14)
    np.testing.assert_allclose(c.outputs["sliding"], s, rtol=1e-15)  # the surface itself has no avoidance


def test_drop_and_hold():
    x = {**TWO, "position": TWO["position"] + [[0.0, 0.0, 0.0], [-4.5, 0.0, 0.0]]}  # repulsion band
    cut = np.array([[1.0, 0.0], [0.0, 1.0]])
    drop = started(OuterFtc, two_followers(), x)
    drop.set_input("link_active", cut)
    drop.do_step(0.0, H)
    A = drop.outputs["avoidance"]
    assert np.all(A[1] != 0.0)
    np.testing.assert_array_equal(drop.outputs["branch"], [0, 3])
    np.testing.assert_allclose(drop.outputs["thrust_vector"][1], 2.0 * (G * E3 - A[1]), rtol=1e-15)
    s, U = ntsm_by_hand(two_followers(), x, A, adjacency=np.zeros((2, 2)))
    np.testing.assert_allclose(drop.outputs["thrust_vector"][0], U[0], rtol=1e-14)
    np.testing.assert_allclose(drop.outputs["sliding"][0], s[0], rtol=1e-15)
    np.testing.assert_array_equal(drop.outputs["sliding"][1], 0.0)  # no information: zero local errors
    hold = started(OuterFtc, two_followers(on_link_failure="hold"), x)
    later = {**x, "position": x["position"] + [[0.1, 0.0, 0.0], [0.0, -0.1, 0.0]], "velocity": x["velocity"] * 2}
    feed(hold, later)
    hold.set_input("link_active", cut)
    hold.do_step(0.0, H)
    P = np.array([[x["position"][0], x["position"][1]]] * 2)  # each has the other's state of t0
    V = np.array([[x["velocity"][0], x["velocity"][1]]] * 2)
    s, U = ntsm_by_hand(two_followers(), later, hold.outputs["avoidance"], P=P, V=V)
    np.testing.assert_allclose(hold.outputs["sliding"], s, rtol=1e-14)
    np.testing.assert_allclose(hold.outputs["thrust_vector"], U, rtol=1e-14)
    np.testing.assert_array_equal(hold.outputs["branch"], [0, 0])


def test_thrust_actuation():
    c = started(OuterFtc, two_followers(actuation="thrust"), TWO)
    _, U = ntsm_by_hand(two_followers(), TWO)
    np.testing.assert_allclose(c.outputs["thrust_vector"], U, rtol=1e-14)  # inside the limits
    np.testing.assert_array_equal(c.outputs["branch"], [0, 0])
    for j in range(2):
        np.testing.assert_allclose(rotation(c.outputs["attitude_desired"][j]).T @ E3, U[j] / np.linalg.norm(U[j]),
                                   atol=1e-14)  # fmt: skip
    # e_vz = -1000 m/s: U_z = (19.6 - v0_dot_z - 1.2 * 10 - 5)/2 < 0.2 m g, raised to it
    feed(c, {"velocity": TWO["velocity"] + [[0.0, 0.0, -500.15], [0.0, 0.0, 0.0]]})
    c.do_step(0.0, H)
    np.testing.assert_array_equal(c.outputs["branch"], [2, 0])
    Ul = c.outputs["thrust_vector"][0]
    assert Ul[2] == pytest.approx(0.2 * G, rel=1e-15)
    assert np.degrees(np.arctan2(np.hypot(Ul[0], Ul[1]), Ul[2])) <= 60.0 + 1e-9


def test_one_follower_reaches_the_surface_and_the_origin_in_finite_time():
    """One pinned follower, a constant-velocity leader, no avoidance: the axes decouple. Reaching phase
    (u = -sgn(e0) e_v >= 0): ``u' = K - (beta/gamma) u^(1/3)``, ``|e_p|' = -u`` until ``|e_p| = u^gamma / beta``
    (s = 0); sliding phase: ``|e_p|' = -(beta |e_p|)^(1/gamma)``, so ``|e_p| = delta`` at
    ``t_reach + gamma/(gamma - 1) (e1^(1 - 1/gamma) - delta^(1 - 1/gamma)) / beta^(1/gamma)``."""
    one = {"n_agents": 1, "adjacency": [[0.0]], "pinning": [1.0], "offsets": [[0.0, 0.0, 0.0]], "mass": [1.0],
           **NO_OBSTACLES}  # fmt: skip
    v0, e0 = np.array([0.0, 2.5, 0.5]), np.array([1.5, -1.0, 0.4])
    c = started(OuterFtc, one, {"position": e0[None, :], "velocity": v0[None, :], "leader_position": np.zeros(3),
                                "leader_velocity": v0, "leader_acceleration": np.zeros(3)})  # fmt: skip
    p, v = e0[None, :].copy(), v0[None, :].copy()
    s_hist, e_hist = [], []
    for k in range(2300):
        t = k * H
        feed(c, {"position": p, "velocity": v, "leader_position": v0 * t})
        c.do_step(t, H)
        s_hist.append(c.outputs["sliding"][0].copy())
        a = G * E3 - c.outputs["thrust_vector"]
        p, v = p + H * v + 0.5 * H * H * a, v + H * a
        e_hist.append(p[0] - v0 * (t + H))
    s_hist, e_hist = np.array(s_hist), np.array(e_hist)
    reached = lambda t, z: z[0] - z[1] ** GAMMA / BETA  # noqa: E731
    reached.terminal = True
    for ax in range(3):
        sol = solve_ivp(lambda t, z: [-z[1], K - (BETA / GAMMA) * max(z[1], 0.0) ** (1 / 3)], (0.0, 5.0),
                        [abs(e0[ax]), 0.0], events=reached, rtol=1e-10, atol=1e-12)  # fmt: skip
        t_reach, e1 = sol.t_events[0][0], sol.y_events[0][0][0]
        k_reach = int(np.argmax(np.sign(s_hist[:, ax]) != np.sign(e0[ax])))
        assert abs(k_reach * H - t_reach) < 3e-3, ax
        assert np.abs(s_hist[k_reach + 5 :, ax]).max() < 0.01  # then stays in an O(h) band
        delta = 1e-3
        t_delta = t_reach + GAMMA / (GAMMA - 1.0) * (e1 ** (1 - 1 / GAMMA) - delta ** (1 - 1 / GAMMA)) / BETA ** (
            1 / GAMMA
        )
        k_delta = int(np.argmax(np.abs(e_hist[:, ax]) < delta))
        assert abs((k_delta + 1) * H - t_delta) < 1e-2, ax
        assert t_delta < 2.1 and np.abs(e_hist[-100:, ax]).max() < 1e-4  # at the origin, not decaying towards it


# --- parameters, ports, state -----------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "change, field, value",
    [
        ({"gamma_f": 2.0}, "outer.gamma_f", 2.0),
        ({"gamma_f": 1.0}, "outer.gamma_f", 1.0),
        ({"beta_f": 0.0}, "outer.beta_f", 0.0),
        ({"k_f": -1.0}, "outer.k_f", -1.0),
        ({"obstacle_outer_radius": [2.5, 1.5, 2.5]}, "outer.obstacle_inner_radius", [1.5, 1.5, 1.5]),
    ],
)
def test_bad_parameters_name_the_field_and_the_value(change, field, value):
    with pytest.raises(ScenarioError) as err:
        OuterFtc("outer", change)
    assert err.value.field == field and err.value.value == value


def test_ports():
    c = OuterFtc("outer", two_followers())
    names = [v.name for v in c.variables if v.causality == "output"]
    assert names == ["thrust_vector", "thrust", "attitude_desired", "rate_desired", "rate_desired_dot", "sliding",
                     "avoidance", "branch"]  # fmt: skip
    assert c.variable("sliding").shape == (2, 3) and c.variable("sliding").unit == "m"


def test_state_round_trip_in_thrust_actuation():
    c = started(OuterFtc, two_followers(actuation="thrust"), TWO)
    c.do_step(0.0, H)
    snap = c.get_state()
    c.set_input("velocity", TWO["velocity"] * 0.5)
    c.do_step(H, H)
    first = outputs(c)
    c.do_step(2 * H, H)
    c.set_state(snap)
    c.set_input("velocity", TWO["velocity"] * 0.5)
    c.do_step(H, H)
    for k, v in outputs(c).items():
        np.testing.assert_array_equal(v, first[k], err_msg=k)
