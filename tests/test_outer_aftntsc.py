"""Tests of the AFTNTSC outer loop (components/outer_aftntsc.py), spec §2.

The key checks: the control law produces the commanded reaching law (ρ̇ by central finite differences
along the true plant motion equals −reaching_term), Ȧ is the time derivative of A, the hand-computable
hover equilibrium, the information pattern, conditional integration in thrust mode, exact snapshot /
restore, and a closed-loop point-mass run that converges from the paper's initial positions.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from quadfleet.components import sliding
from quadfleet.components.outer_aftntsc import (
    OuterAftntsc,
    attraction_apf,
    connectivity_barrier,
    strip_control_terms,
)
from quadfleet.components.outer_common import DEFAULT_OFFSETS
from quadfleet.errors import ComponentError, ScenarioError

P_INIT = np.array(
    [[-0.1, 0.1, 0.1], [0.45, 5.2, 2.8], [1.0, 8.5, 8.5], [0.25, 4.5, 6.5], [0.85, 13.5, 10.5], [0.75, 1.5, -1.5]]
)
OFFSETS = np.array(DEFAULT_OFFSETS)
G_E3 = np.array([0.0, 0.0, 9.8])
RNG = np.random.default_rng(7)


@pytest.fixture(autouse=True)
def _fresh_rng():
    """Each test draws from its own seeded stream, so results do not depend on test order (xdist)."""
    global RNG
    RNG = np.random.default_rng(7)
    yield


def leader(t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """p0, v0, v̇0 of spec §1.4."""
    w = 1.0 / (2.0 * math.pi)
    return (
        np.array([-0.1 * math.sin(w * t), 2.5 * t, 0.5 * t]),
        np.array([-0.1 * w * math.cos(w * t), 2.5, 0.5]),
        np.array([0.1 * w * w * math.sin(w * t), 0.0, 0.0]),
    )


def set_inputs(c: OuterAftntsc, p, v, p0, v0, a0) -> None:
    c.set_input("position", p)
    c.set_input("velocity", v)
    c.set_input("leader_position", p0)
    c.set_input("leader_velocity", v0)
    c.set_input("leader_acceleration", a0)


def make(params=None, p=P_INIT, v=None, t=0.0) -> OuterAftntsc:
    c = OuterAftntsc("outer", params)
    c.enter_initialization_mode(t)
    set_inputs(c, p, np.zeros((6, 3)) if v is None else v, *leader(t))
    c.exit_initialization_mode()
    return c


# --- the connectivity barrier (spec §4.3 item 6) -----------------------------------------------------
def test_connectivity_barrier_values_and_derivative():
    # B̃(15; 13, 18) = 4 (324 − 169)(225 − 169)/(324 − 225)³
    B, dB = connectivity_barrier(np.array([15.0, 12.0]), 13.0, 18.0, 0.1)
    assert B[0] == pytest.approx(4.0 * 155.0 * 56.0 / 99.0**3, rel=1e-14)
    assert B[1] == 0.0 and dB[1] == 0.0
    d = np.linspace(13.2, 17.4, 15)
    fd = (
        connectivity_barrier(d + 1e-6, 13.0, 18.0, 0.1)[0] - connectivity_barrier(d - 1e-6, 13.0, 18.0, 0.1)[0]
    ) / 2e-6
    np.testing.assert_allclose(connectivity_barrier(d, 13.0, 18.0, 0.1)[1], fd, rtol=1e-6)
    # clamped beyond R − 0.1 (R − r) = 17.5: constant value, zero slope, still active beyond R
    B_far, dB_far = connectivity_barrier(np.array([17.6, 25.0]), 13.0, 18.0, 0.1)
    B_ceiling = connectivity_barrier(np.array([17.5]), 13.0, 18.0, 0.1)[0]
    np.testing.assert_allclose(B_far, [B_ceiling[0], B_ceiling[0]])
    assert np.all(dB_far == 0.0)


def test_attraction_pulls_neighbours_together():
    p = np.array([[0.0, 0.0, 0.0], [15.0, 0.0, 0.0]])
    adj = np.array([[0.0, 1.0], [1.0, 0.0]])
    A, _ = attraction_apf(p, np.zeros((2, 3)), adj, 13.0, 18.0, np.array([1.0, 1.0, 1.0]), 0.1)
    B = connectivity_barrier(np.array([15.0]), 13.0, 18.0, 0.1)[0][0]
    # A_1 = −B̃ (p1 − p2) = +15 B̃ e1: ẏ = s0 − A pushes vehicle 1 towards vehicle 2 (v1 lower)
    np.testing.assert_allclose(A, [[15.0 * B, 0.0, 0.0], [-15.0 * B, 0.0, 0.0]])
    A0, _ = attraction_apf(p, np.zeros((2, 3)), np.zeros((2, 2)), 13.0, 18.0, np.ones(3), 0.1)
    assert np.all(A0 == 0.0)


# --- configurations with every avoidance band active ---------------------------------------------------
def banded_state() -> tuple[dict, np.ndarray, np.ndarray]:
    """Parameters and (p, v) where an obstacle, two repulsion pairs and one attraction pair are active."""
    p = OFFSETS + np.array([0.0, 0.0, 0.0]) + 0.3 * RNG.normal(size=(6, 3))
    p[2] = p[1] + np.array([2.2, 0.0, 0.3])  # 2-3 (neighbours) in the repulsion band
    p[3] = p[0] + np.array([0.0, 2.4, -0.5])  # 1-4 (not neighbours) in the repulsion band
    p[5] = p[4] + np.array([14.0, 3.0, 1.0])  # 5-6 (neighbours) in the attraction band
    params = {
        "obstacle_centers": [(p[0] + np.array([1.2, -1.4, 0.5])).tolist()],  # 1.91 m from follower 1
        "obstacle_inner_radius": [1.5],
        "obstacle_outer_radius": [2.5],
        "attraction_weight": [0.01, 0.02, 0.015],
    }
    v = RNG.normal(size=(6, 3))
    return params, p, v


def test_avoidance_rate_is_the_time_derivative_along_a_trajectory():
    params, p_c, v_c = banded_state()
    acc = RNG.normal(size=(6, 3))
    c = make(params, p=p_c, v=v_c)
    p0, v0, a0 = leader(0.0)

    def A_at(t):
        set_inputs(c, p_c + v_c * t + 0.5 * acc * t * t, v_c + acc * t, p0, v0, a0)
        _, _, A, A_dot = c.surface_terms()
        return A.copy(), A_dot.copy()

    A_mid, _ = A_at(0.0)
    assert np.all(np.abs(A_mid[[0, 1, 2, 3, 4, 5]]).sum(axis=1) > 0.0)  # every follower feels a band
    dt = 1e-6
    for t in (-0.05, 0.0, 0.04):
        _, A_dot = A_at(t)
        fd = (A_at(t + dt)[0] - A_at(t - dt)[0]) / (2.0 * dt)
        np.testing.assert_allclose(A_dot, fd, rtol=1e-5, atol=1e-7)


def test_repulsion_pairs_neighbours_ignores_non_neighbours():
    params, p, v = banded_state()
    params = dict(params, obstacle_centers=[[0.0, 500.0, 0.0]], attraction_weight=[0.0, 0.0, 0.0])
    A_all = make(params, p=p, v=v).outputs["avoidance"].copy()
    A_nb = make(dict(params, repulsion_pairs="neighbours"), p=p, v=v).outputs["avoidance"].copy()
    # followers 1 and 4 are only close to each other, and are not neighbours in the ring
    assert np.abs(A_all[[0, 3]]).max() > 0.0
    assert np.all(A_nb[[0, 3]] == 0.0)
    np.testing.assert_allclose(A_nb[[1, 2]], A_all[[1, 2]])  # 2-3 are neighbours


# --- the control law produces the commanded reaching law (spec §2.5, §2.7) ---------------------------
def rho_along_plant_motion(c: OuterAftntsc, j: int, p, v, y, U, t, dt):
    """ρ_j at t ± dt when follower j moves with v̇ = g e3 − U_j/m, the others at constant velocity,
    the leader on its reference and y with its own rate (ZOH command)."""
    out = []
    p0, v0, a0 = leader(t)
    c.y = y
    y_dot = c.surface_terms()[0][j].copy()
    for s in (dt, -dt):
        acc = np.zeros((6, 3))
        acc[j] = G_E3 - U[j]  # m = 1
        p0s, v0s, a0s = leader(t + s)
        set_inputs(c, p + s * v + 0.5 * s * s * acc, v + s * acc, p0s, v0s, a0s)
        c.y = y.copy()
        c.y[j] = y[j] + s * y_dot
        out.append((c.surface_terms()[0][j] + c.params["iota1"] * sliding.phi(c.y[j], c._phi_eps)[0]).copy())
    set_inputs(c, p, v, p0, v0, a0)
    c.y = y
    return out, y_dot


def richardson_rate(c: OuterAftntsc, j: int, p, v, y, U, t, dt, extract=lambda rho, y_j: rho):
    """d/dt extract(ρ_j, y_j) by central differences with one Richardson step (error O(dt⁴)).

    The commanded accelerations reach hundreds of m/s², so plain central differences carry a visible
    O(dt²) error; (4 D(dt/2) − D(dt))/3 removes it.
    """
    rates = []
    for step in (dt, dt / 2.0):
        (rp, rm), y_dot = rho_along_plant_motion(c, j, p, v, y.copy(), U, t, step)
        yp, ym = y[j] + step * y_dot, y[j] - step * y_dot
        rates.append((extract(rp, yp) - extract(rm, ym)) / (2.0 * step))
    return (4.0 * rates[1] - rates[0]) / 3.0, y_dot


@pytest.mark.parametrize("mode", ["regularised", "strip"])
def test_control_law_produces_the_reaching_law(mode):
    params, p, v = banded_state()
    params = dict(params, singular_mode=mode)
    t = 3.7
    c = make(params, p=p, v=v, t=t)
    set_inputs(c, p, v, *leader(t))
    y = RNG.uniform(-1.0, 1.0, size=(6, 3))
    y[:, 0] = [0.01, -0.03, 0.2, -0.04, 0.6, 0.045]  # regularised: several inside the patch |y| < 0.05
    if mode == "strip":
        y = np.where(np.abs(y) < 0.02, 0.02 * np.sign(y), y)  # outside the strip: the exact φ everywhere
    c.y = y.copy()
    c.n_gain = RNG.uniform(1.5, 6.0, size=6)
    U = c.evaluate().copy()
    rho = c.outputs["rho"].copy()
    assert np.all(c.outputs["branch"] == 0)
    target = -sliding.reaching_term(rho, c.n_gain, c.params["lam1"], c.params["lam2"], c.params["nu0"])
    for j in range(6):
        fd, _ = richardson_rate(c, j, p, v, y, U, t, 2e-5)
        # Richardson-extrapolated differences of rho: ~1e-7 relative truncation error where phi' is steep
        # (the exact phi near |y| = 0.02 in strip mode); a wrong term in the law is off by O(1)
        np.testing.assert_allclose(fd, target[j], rtol=1e-6, atol=1e-6 * (1.0 + np.abs(target[j]).max()))


def test_strip_off_manifold_pushes_y_through_the_strip():
    """Inside Ω_k off the manifold: ÿ_k = n sgn(ẏ_k) (spec §2.7 option S); other axes: the reaching law."""
    params, p, v = banded_state()
    params = dict(params, singular_mode="strip")
    t = 1.3
    c = make(params, p=p, v=v, t=t)
    set_inputs(c, p, v, *leader(t))
    y = RNG.uniform(0.2, 1.0, size=(6, 3)) * RNG.choice([-1.0, 1.0], size=(6, 3))
    y[2, 1] = 0.004  # follower 3, axis y: inside the strip |y| < 0.01
    c.y = y.copy()
    c.n_gain = np.full(6, 3.0)
    U = c.evaluate().copy()
    rho = c.outputs["rho"].copy()
    assert abs(rho[2, 1]) > c.params["strip_nu"]  # off the manifold
    np.testing.assert_array_equal(c.outputs["branch"], [0, 0, 1, 0, 0, 0])
    # ÿ from the differences of ẏ = ρ − ι1 φ(y) along the same motion
    iota = c.params["iota1"]
    y_rate = lambda rho_j, y_j: rho_j - iota * sliding.phi(y_j, 0.0)[0]
    ydd, y_dot = richardson_rate(c, 2, p, v, y, U, t, 2e-5, extract=y_rate)
    assert float(ydd[1]) == pytest.approx(3.0 * np.sign(y_dot[1]), rel=1e-8)
    target = -sliding.reaching_term(rho, c.n_gain, c.params["lam1"], c.params["lam2"], c.params["nu0"])[2]
    fd, _ = richardson_rate(c, 2, p, v, y, U, t, 2e-5)
    np.testing.assert_allclose(fd[[0, 2]], target[[0, 2]], rtol=1e-8, atol=1e-8 * (1 + np.abs(target).max()))


def test_strip_terms_on_the_manifold_use_the_bounded_singular_value():
    y = np.array([[0.005, -0.004, 0.5]])
    y_dot = np.array([[0.3, -0.2, 1.0]])
    rho = np.array([[0.05, -0.02, 2.0]])  # |ρ| ≤ ν_s on the two strip axes: on the manifold
    _, dphi = sliding.phi(y, 0.0)
    reach = np.array([[1.0, 2.0, 3.0]])
    singular, reach_out, in_strip, off = strip_control_terms(
        y, y_dot, rho, dphi, reach, np.array([4.0]), 10.0, 0.01, 0.1
    )
    np.testing.assert_array_equal(in_strip, [[True, True, False]])
    assert not off.any()
    np.testing.assert_allclose(singular[0, :2], -100.0 * sliding.phi_times_dphi(y[0, :2]))
    assert singular[0, 2] == pytest.approx(10.0 * float(dphi[0, 2]) * 1.0)
    np.testing.assert_array_equal(reach_out, reach)
    rho_off = np.array([[0.5, -0.02, 2.0]])  # axis 0 now off the manifold: switching push −n sgn(ẏ)
    singular, reach_out, _, off = strip_control_terms(y, y_dot, rho_off, dphi, reach, np.array([4.0]), 10.0, 0.01, 0.1)
    np.testing.assert_array_equal(off, [[True, False, False]])
    assert singular[0, 0] == 0.0 and reach_out[0, 0] == -4.0
    np.testing.assert_array_equal(reach_out[0, 1:], reach[0, 1:])


# --- hand-computable outputs, options, validation ------------------------------------------------------
def test_hover_equilibrium_in_formation():
    p0, v0, _ = leader(0.0)
    c = OuterAftntsc("outer")
    c.enter_initialization_mode(0.0)
    a0 = np.array([0.01, 0.0, 0.0])
    set_inputs(c, p0 + OFFSETS, np.tile(v0, (6, 1)), p0, v0, a0)
    c.exit_initialization_mode()
    U = c.outputs["thrust_vector"]
    # ρ = 0 and U = (m/d̄)[d̄ g e3 − b v̇0]: d̄ = [3,2,2,3,2,2], b = [1,0,0,1,0,0]
    np.testing.assert_allclose(c.outputs["rho"], 0.0, atol=1e-12)
    want = np.tile(G_E3, (6, 1))
    want[[0, 3]] -= a0 / 3.0
    np.testing.assert_allclose(U, want, atol=1e-12)
    np.testing.assert_allclose(c.outputs["thrust"], np.linalg.norm(want, axis=1))
    np.testing.assert_array_equal(c.outputs["attitude_desired"], np.tile([0.0, 0.0, 0.0, 1.0], (6, 1)))
    assert np.all(c.outputs["rate_desired"] == 0.0) and np.all(c.outputs["rate_desired_dot"] == 0.0)
    np.testing.assert_array_equal(c.outputs["n_gain"], np.full(6, 1.5))
    assert c.outputs["branch"].dtype == np.int64 and np.all(c.outputs["branch"] == 0)


def test_lump_gravity_drops_exactly_m_g_e3():
    params, p, v = banded_state()
    U = make(params, p=p, v=v).outputs["thrust_vector"].copy()
    U_lumped = make(dict(params, lump_gravity=True), p=p, v=v).outputs["thrust_vector"].copy()
    np.testing.assert_allclose(U - U_lumped, np.tile(G_E3, (6, 1)), atol=1e-9 * np.abs(U).max())


def test_first_command_with_y_zero_and_on_manifold_start():
    c = make()
    # spec §8: the first command with ι1 = 10 and y(0) = 0 is about 2.8 kN (largest follower)
    assert 2.5e3 < c.outputs["thrust"].max() < 3.1e3
    c_m = make({"y_initial": "on_manifold"})
    np.testing.assert_allclose(c_m.outputs["rho"], 0.0, atol=1e-9)
    assert c_m.outputs["thrust"].max() < 0.5 * c.outputs["thrust"].max()  # no singular-line spike


def test_information_pattern():
    """Follower 1 (ring neighbours 2, 6; pinned) does not react to a far non-neighbour, and an unpinned
    follower does not react to the leader's acceleration."""
    p = P_INIT.copy()
    p[3] += [0.0, 30.0, 0.0]  # follower 4 far from everybody
    c = make(p=p)
    U = c.outputs["thrust_vector"].copy()
    p2 = p.copy()
    p2[3] += [1.0, -2.0, 0.5]
    set_inputs(c, p2, np.zeros((6, 3)), *leader(0.0))
    U2 = c.evaluate()
    np.testing.assert_array_equal(U2[[0, 1, 5]], U[[0, 1, 5]])
    assert np.abs(U2[[2, 3, 4]] - U[[2, 3, 4]]).max() > 0.0
    p0, v0, _ = leader(0.0)
    set_inputs(c, p, np.zeros((6, 3)), p0, v0, np.array([0.3, -0.2, 0.1]))
    U3 = c.evaluate()
    np.testing.assert_array_equal(U3[[1, 2, 4, 5]], U[[1, 2, 4, 5]])
    assert np.abs(U3[[0, 3]] - U[[0, 3]]).max() > 0.0


@pytest.mark.parametrize(
    "params, field",
    [
        ({"mu": 25.0}, "outer.mu"),
        ({"attraction_inner_radius": 20.0}, "outer.attraction_outer_radius"),
        ({"attraction_weight": [0.1, 0.0, 0.0], "barrier_clamp": 0.0}, "outer.barrier_clamp"),
        ({"singular_mode": "exact"}, "outer.singular_mode"),
        ({"iota1": 0.0}, "outer.iota1"),
        ({"tau": -0.1}, "outer.tau"),
        ({"kappa1": 10.0}, "outer.kappa1"),
        ({"attraction_weight": [0.1, 0.0]}, "outer.attraction_weight"),
    ],
)
def test_bad_parameters_raise_scenario_error(params, field):
    with pytest.raises(ScenarioError) as err:
        OuterAftntsc("outer", params)
    assert err.value.field == field


def test_step_longer_than_the_filter_constant_is_refused():
    c = make()
    with pytest.raises(ComponentError):
        c.do_step(0.0, 0.05)


# --- state: adaptation step, snapshot / restore ------------------------------------------------------
def test_one_step_updates_the_states_by_forward_euler():
    params, p, v = banded_state()
    c = make(params, p=p, v=v)
    n0, s0, y0, f0 = c.n_gain.copy(), c.sigma.copy(), c.y.copy(), c.f_bar.copy()
    rho, y_dot = c.outputs["rho"].copy(), c.outputs["y_dot"].copy()
    h = 1e-3
    c.do_step(0.0, h)
    P = c.params
    f1 = f0 + h / P["tau"] * (n0[:, None] * np.sign(rho) - f0)
    np.testing.assert_allclose(c.f_bar, f1, rtol=1e-14)
    chi = n0 - np.linalg.norm(f1, axis=1) / P["beta"] - P["mu"]
    n1, s1 = sliding.dual_layer_step(n0, s0, chi, h, P["sigma0"], P["gamma"], P["chi0"], P["n_max"], P["sigma_max"])
    np.testing.assert_allclose(c.n_gain, n1, rtol=1e-14)
    np.testing.assert_allclose(c.sigma, s1, rtol=1e-14)
    np.testing.assert_allclose(c.y, y0 + h * y_dot, rtol=1e-14)
    assert np.all(c.n_gain > n0)  # reaching phase: ‖F̄‖ ≈ √3 n > β(n − μ), so χ < 0 and n grows


@pytest.mark.parametrize("actuation", ["force", "thrust"])
def test_snapshot_restore_is_exact(actuation):
    c = make({"actuation": actuation})
    q = np.tile([0.0, 0.0, 0.6, 0.8], (6, 1))
    c.set_input("quaternion", q)
    p = P_INIT.copy()
    v = np.zeros((6, 3))
    for k in range(5):
        c.do_step(k * 1e-3, 1e-3)
    snap = c.get_state()
    runs = []
    for _ in range(2):
        c.set_state(snap)
        outs = []
        for k in range(5, 12):
            set_inputs(c, p + 0.01 * k, v + 0.1, *leader(k * 1e-3))
            c.do_step(k * 1e-3, 1e-3)
            outs.append({name: val.copy() for name, val in c.outputs.items()})
        runs.append(outs)
    for a, b in zip(*runs):
        for name in a:
            np.testing.assert_array_equal(a[name], b[name], err_msg=name)


def test_thrust_mode_freezes_y_n_sigma_while_limited():
    c = make({"actuation": "thrust"})
    c.set_input("quaternion", np.tile([0.0, 0.0, 0.6, 0.8], (6, 1)))
    limited = c.outputs["branch"] == 2
    assert limited.any()  # the kN first command exceeds 4 m g
    n0, s0, y0, f0 = c.n_gain.copy(), c.sigma.copy(), c.y.copy(), c.f_bar.copy()
    c.do_step(0.0, 1e-3)
    lim = c.outputs["branch"] == 2
    np.testing.assert_array_equal(c.n_gain[lim], n0[lim])
    np.testing.assert_array_equal(c.sigma[lim], s0[lim])
    np.testing.assert_array_equal(c.y[lim], y0[lim])
    assert np.all(np.abs(c.f_bar[lim] - f0[lim]).sum(axis=1) > 0.0)  # the filter keeps running
    U = c.outputs["thrust_vector"]
    assert np.all(U[:, 2] <= 4.0 * 9.8 + 1e-9) and np.all(U[:, 2] >= 0.2 * 9.8 - 1e-9)
    tilt = np.degrees(np.arctan2(np.linalg.norm(U[:, :2], axis=1), U[:, 2]))
    assert np.all(tilt <= 60.0 + 1e-9)
    np.testing.assert_allclose(np.linalg.norm(c.outputs["attitude_desired"], axis=1), 1.0)


# --- closed loop with point masses -------------------------------------------------------------------
def run_point_masses(params=None, T=10.0, h=1e-3, disturbance=False):
    """m v̇ = m g e3 − U (+ [sin t]·3), exact ZOH integration of the double integrator; returns the
    formation error max_j ‖ξ_j‖ on the grid, the min pair separation and the component."""
    c = make(params)
    p = P_INIT.copy()
    v = np.zeros((6, 3))
    n = int(round(T / h))
    err = np.empty(n + 1)
    err[0] = np.linalg.norm(p - leader(0.0)[0] - OFFSETS, axis=1).max()
    sep = np.inf
    iu = np.triu_indices(6, 1)
    for k in range(n):
        t = k * h
        set_inputs(c, p, v, *leader(t))
        c.do_step(t, h)
        a = G_E3 - c.outputs["thrust_vector"]
        if disturbance:
            a = a + math.sin(t)
        p = p + h * v + 0.5 * h * h * a
        v = v + h * a
        err[k + 1] = np.linalg.norm(p - leader(t + h)[0] - OFFSETS, axis=1).max()
        d = p[:, None, :] - p[None, :, :]
        sep = min(sep, float(np.sqrt((d * d).sum(-1))[iu].min()))
    return err, sep, c


def convergence_time(err: np.ndarray, h: float, delta: float = 0.1) -> float:
    """Enters and stays below delta (spec §6.1); inf if it never does."""
    above = np.flatnonzero(err >= delta)
    if len(above) == 0:
        return 0.0
    if above[-1] == len(err) - 1:
        return math.inf
    return (above[-1] + 1) * h


def test_closed_loop_converges_from_the_paper_initial_positions():
    err, sep, c = run_point_masses()
    Tc = convergence_time(err, 1e-3)
    assert Tc < 10.0  # spec §8 expects 4.5–5.5 s; measured 5.23 s
    assert err[-1000:].max() < 1e-3  # steady residual (spec §8: ≤ 1e-3 m at 1 kHz)
    assert sep > 1.5  # never inside the repulsion inner radius
    assert np.all(np.isfinite(c.n_gain)) and np.all(c.n_gain <= 20.0)


def test_closed_loop_strip_mode_converges_with_a_small_iota1():
    """Option S (ε_Ω = 0.01, ν_s = 0.1) converges with ι1 = 0.5 (measured 4.7 s, residual 1e-5 m).

    It is fragile, as spec §2.7 warns: with ι1 = 1 this implementation ends in a 0.1–0.16 m limit cycle
    with the gain near its cap (the on-manifold replacement of ι1 φ' ẏ errs by ι1 φ'(y) ρ, unbounded as
    y → 0), which is why the regularised φ is the default.
    """
    err, sep, _ = run_point_masses({"singular_mode": "strip", "iota1": 0.5})
    assert convergence_time(err, 1e-3) < 10.0
    assert err[-1000:].max() < 1e-3
    assert sep > 1.5


def test_closed_loop_with_disturbance_adaptive_gain_follows_it():
    """d_F = [sin t]·3 (spec §1.3): the formation stays within 1e-3 m and n ≈ 1.75 d̄|sin t| + 1.5 (§2.8).

    Measured: residual 6e-5 m over 7–10 s, n / (1.75 d̄|sin t| + 1.5) in [0.84, 1.16].
    """
    c = make()
    p, v, h = P_INIT.copy(), np.zeros((6, 3)), 1e-3
    d_bar = np.array([3.0, 2.0, 2.0, 3.0, 2.0, 2.0])
    ratios, errs = [], []
    for k in range(10000):
        t = k * h
        set_inputs(c, p, v, *leader(t))
        c.do_step(t, h)
        a = G_E3 - c.outputs["thrust_vector"] + math.sin(t)
        p = p + h * v + 0.5 * h * h * a
        v = v + h * a
        if t > 7.0 and k % 50 == 0:
            ratios.append(c.n_gain / (1.75 * d_bar * abs(math.sin(t)) + 1.5))
            errs.append(np.linalg.norm(p - leader(t + h)[0] - OFFSETS, axis=1).max())
    assert max(errs) < 1e-3
    assert 0.7 < np.min(ratios) and np.max(ratios) < 1.3
