"""Tests of the FTC baseline (spec §5.2): NTSM formation loop and homogeneous finite-time attitude loop."""

import numpy as np
import pytest
from test_ccfc import EP2, EV2, LEAD2, P2, P_INITIAL, V2, fly, leader, started, two_followers

from quadfleet.components import formation
from quadfleet.components.ftc import OuterFtc, sig
from quadfleet.errors import ScenarioError

BETA, GAMMA, K = 2.0, 5.0 / 3.0, 5.0
ONE = {
    "n_agents": 1,
    "adjacency": [[0]],
    "pinning": [1],
    "offsets": [[0, 0, 0]],
    "mass": [1.0],
    "obstacle_centers": [],
    "obstacle_inner_radius": [],
    "obstacle_outer_radius": [],
}


def test_sig():
    np.testing.assert_allclose(sig(np.array([-8.0, 0.0, 27.0]), 1.0 / 3.0), [-2.0, 0.0, 3.0])


def test_hand_computed_surface_and_thrust_vector():
    c = started(OuterFtc("ftc", two_followers()), P2, V2, LEAD2)
    # s = e_p + sig(e_v)^(5/3) / 2, e_dot_des = -(2 / (5/3)) sig(e_v)^(1/3) - 5 sgn(s)  (e_p, e_v by hand)
    s = EP2 + np.sign(EV2) * np.abs(EV2) ** (5 / 3) / 2
    np.testing.assert_allclose(c.outputs["sliding"], s, atol=1e-15)
    assert np.all(np.sign(s) == np.sign(EP2))  # here |e_v| is too small to flip any sign
    des = -1.2 * np.sign(EV2) * np.abs(EV2) ** (1 / 3) - 5.0 * np.sign(EP2)
    # U_j = (m_j / d_j)[d_j g e3 - b_j a0 - e_dot_des_j] with d = [2, 1], b = [1, 0], m = [1, 2]
    U1 = 0.5 * (np.array([0, 0, 19.6]) - LEAD2[2] - des[0])
    U2 = 2.0 * (np.array([0, 0, 9.8]) - des[1])
    np.testing.assert_allclose(c.outputs["thrust_vector"], [U1, U2], atol=1e-12)
    # first row written out: e_v1 = [0.2, -0.3, -0.1], s1 > 0, > 0, < 0
    row = 0.5 * np.array([-0.01 + 1.2 * 0.2 ** (1 / 3) + 5, -1.2 * 0.3 ** (1 / 3) + 5, 19.6 - 1.2 * 0.1 ** (1 / 3) - 5])
    np.testing.assert_allclose(U1, row, atol=1e-12)
    np.testing.assert_array_equal(c.outputs["branch"], [0, 0])


def test_surface_is_reached_in_finite_time_and_the_error_follows_the_ntsm_law():
    # one pinned follower at rest relative to a constant-velocity leader: axes decouple exactly
    v0 = np.array([0.0, 2.5, 0.5])
    lead = lambda t: (v0 * t, v0, np.zeros(3))
    e0 = np.array([3.0, -1.0, 0.4])
    s_hist, ep_hist = [], []

    def record(k, comp, p, v):
        s_hist.append(comp.outputs["sliding"][0].copy())
        ep_hist.append(p[0] - v0 * (k + 1) * 1e-3)

    fly(OuterFtc("ftc", ONE), e0[None, :].copy(), v0[None, :].copy(), 3.5, lead=lead, record=record)
    s_hist, ep_hist = np.array(s_hist), np.array(ep_hist)
    for ax in range(3):
        # reaching phase: with u = -sgn(e0) e_v >= 0, u' = K - (beta/gamma) u^(1/3), |e_p|' = -u until
        # s = 0, i.e. |e_p| = u^gamma / beta. Integrate that smooth ODE finely (RK4, 10 us).
        h = 1e-5
        F = lambda z: np.array([-z[1], K - (BETA / GAMMA) * z[1] ** (1 / 3)])
        z, t_reach = np.array([abs(e0[ax]), 0.0]), 0.0
        while z[0] - z[1] ** GAMMA / BETA > 0.0:
            k1 = F(z)
            k2 = F(z + h / 2 * k1)
            k3 = F(z + h / 2 * k2)
            k4 = F(z + h * k3)
            z = z + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
            t_reach += h
        k_reach = np.argmax(np.sign(s_hist[:, ax]) != np.sign(e0[ax]))
        assert abs((k_reach + 1) * 1e-3 - t_reach) < 3e-3, ax
        assert np.max(np.abs(s_hist[k_reach + 5 :, ax])) < 0.01  # stays in an O(h) band
        # sliding phase: |e_p|' = -(beta |e_p|)^(1/gamma), so |e_p| = delta at
        # t_reach + gamma/(gamma - 1) (e1^(1 - 1/gamma) - delta^(1 - 1/gamma)) / beta^(1/gamma)
        e1, delta = z[0], 1e-3
        t_delta = t_reach + 2.5 * (e1**0.4 - delta**0.4) / BETA**0.6
        k_delta = np.argmax(np.abs(ep_hist[:, ax]) < delta)
        assert abs((k_delta + 1) * 1e-3 - t_delta) < 1e-2, ax
        assert np.max(np.abs(ep_hist[-200:, ax])) < 2e-5  # reached zero (to the O(h^2) chatter), not decaying


def test_closed_loop_converges_in_the_default_scenario():
    err = []

    def record(k, comp, p, v):
        xi = formation.formation_error(p, comp.params["offsets"], leader((k + 1) * 1e-3)[0])
        err.append(np.max(np.linalg.norm(xi, axis=1)))

    fly(OuterFtc("ftc"), P_INITIAL.copy(), np.zeros((6, 3)), 12.0, record=record)
    err = np.array(err)
    assert err[0] > 17.0
    assert np.all(err[9000:] < 1e-3)
    assert err[-1] < 1e-4  # robust to the leader acceleration the unpinned followers do not receive


def test_state_round_trip_thrust_mode():
    c = started(OuterFtc("ftc", two_followers(actuation="thrust")), P2, V2, LEAD2)
    c.do_step(0.0, 1e-3)
    snap = c.get_state()
    c.set_input("velocity", V2 * 0.5)
    c.do_step(1e-3, 1e-3)
    first = {k: v.copy() for k, v in c.outputs.items()}
    c.do_step(2e-3, 1e-3)
    c.set_state(snap)
    c.set_input("velocity", V2 * 0.5)
    c.do_step(1e-3, 1e-3)
    for k, v in c.outputs.items():
        np.testing.assert_array_equal(v, first[k], err_msg=k)


@pytest.mark.parametrize(
    "change, field",
    [
        ({"gamma_f": 2.0}, "ftc.gamma_f"),
        ({"gamma_f": 1.0}, "ftc.gamma_f"),
        ({"beta_f": 0.0}, "ftc.beta_f"),
        ({"k_f": -1.0}, "ftc.k_f"),
        ({"obstacle_outer_radius": [2.5, 1.5, 2.5]}, "ftc.obstacle_inner_radius"),
    ],
)
def test_bad_parameters(change, field):
    with pytest.raises(ScenarioError) as err:
        OuterFtc("ftc", change)
    assert err.value.field == field
