"""Tests of the AFTNTSC inner loop (components/inner_aftntsc.py, spec §3, §4.2, §7).

What is checked and against what:
- the fast kernels against the shared functions they stand for (quaternion.error / rotation / derivative,
  np.cross), and the surface against sliding.g_nu / phi / jacobian_e_norm_e / jacobian_g_nu;
- beta2 against central finite differences along analytic attitude trajectories (spec §3);
- the commanded sliding dynamics x_dot = -reaching_term(x) + I^-1 d by finite differences (Richardson) of
  the component's own x while the true rigid body I w_dot = Gamma - w x I w + d is integrated with its
  torque, with a time-varying Q_d (spec §3), and what lump_known leaves in x_dot;
- the first torque from the paper's initial yaw computed by hand (spec §3: about 77 N m);
- the shortest-rotation sign, closed-loop convergence from [0, 0, 0.6, 0.8] with and without the
  sin(pi t) disturbance (RK4 rigid body at 1 ms), the adaptive gain (rise, caps, steady value
  37.6 |sin pi t| + mu of spec §3), the strip option (S), state snapshots and parameter validation.
"""

from __future__ import annotations

import numpy as np
import pytest

from quadfleet.components import inner_aftntsc as M
from quadfleet.components import quaternion, sliding
from quadfleet.components.inner_aftntsc import InnerAftntsc
from quadfleet.errors import ComponentError, ScenarioError

Q0 = np.array([0.0, 0.0, 0.6, 0.8])  # the paper's initial attitude (73.74 deg yaw)
INERTIA = np.array([0.039, 0.039, 0.12])


# --- helpers -------------------------------------------------------------------------------------------
def axis_angle(axis, angle) -> np.ndarray:
    """Unit quaternion (scalar last) of a rotation by ``angle`` about the unit ``axis``."""
    axis = np.asarray(axis, dtype=float)
    angle = np.asarray(angle, dtype=float)[..., None]
    return np.concatenate([axis * np.sin(angle / 2), np.cos(angle / 2)], axis=-1)


def rigid_body_rhs(Q, w, torque, inertia, d):
    """Q_dot = 1/2 E(Q) w (eq. 2); I w_dot = Gamma - w x I w + d (diagonal I)."""
    return quaternion.derivative(Q, w), (torque - np.cross(w, inertia * w) + d) / inertia


def rk4_body(Q, w, torque, inertia, t, h, dist=None):
    """One classical RK4 step of the rigid body with the torque held and d(t) at the stage times."""

    def d(tt):
        return np.zeros_like(w) if dist is None else dist(tt)

    k1 = rigid_body_rhs(Q, w, torque, inertia, d(t))
    k2 = rigid_body_rhs(Q + h / 2 * k1[0], w + h / 2 * k1[1], torque, inertia, d(t + h / 2))
    k3 = rigid_body_rhs(Q + h / 2 * k2[0], w + h / 2 * k2[1], torque, inertia, d(t + h / 2))
    k4 = rigid_body_rhs(Q + h * k3[0], w + h * k3[1], torque, inertia, d(t + h))
    Q = Q + h / 6 * (k1[0] + 2 * k2[0] + 2 * k3[0] + k4[0])
    w = w + h / 6 * (k1[1] + 2 * k2[1] + 2 * k3[1] + k4[1])
    return quaternion.normalize(Q), w


def paper_disturbance(t):
    """d_Gamma = [sin pi t, sin pi t, sin pi t] N m for all six followers (spec §4.1)."""
    return np.full((6, 3), np.sin(np.pi * t))


def make(params=None, Q=None, w=None, Qd=None, wd=None, wd_dot=None, a=None):
    """An initialised component (t0 = 0) with the given inputs and, optionally, the state a."""
    comp = InnerAftntsc("inner", params)
    comp.enter_initialization_mode(0.0)
    set_inputs(comp, Q, w, Qd, wd, wd_dot)
    comp.exit_initialization_mode()
    if a is not None:
        snap = comp.get_state()
        snap["state"]["_a"] = np.array(a, dtype=float)
        comp.set_state(snap)
    return comp


def outputs_now(comp, t=0.0):
    """The evaluation at t for the current inputs and state (a do_step, then the state restored)."""
    snap = comp.get_state()
    comp.do_step(t, 1e-6)
    out = {name: comp.get_output(name).copy() for name in comp.outputs}
    comp.set_state(snap)
    return out


def set_inputs(comp, Q=None, w=None, Qd=None, wd=None, wd_dot=None):
    for name, value in (
        ("quaternion", Q),
        ("angular_velocity", w),
        ("attitude_desired", Qd),
        ("rate_desired", wd),
        ("rate_desired_dot", wd_dot),
    ):
        if value is not None:
            comp.set_input(name, value)


def random_quaternions(rng, n):
    return quaternion.normalize(rng.normal(size=(n, 4)))


# --- kernels against the shared functions ----------------------------------------------------------------
def test_quaternion_kernels_match_shared_functions():
    rng = np.random.default_rng(1)
    Qd, Q = random_quaternions(rng, 64), random_quaternions(rng, 64)
    w = rng.normal(size=(64, 3))
    raw_eta = quaternion.product(quaternion.inverse(Qd), Q)[:, 3]
    assert (raw_eta < 0).any() and (raw_eta > 0).any()  # both signs of eta~ occur before the flip
    np.testing.assert_allclose(M.error_quaternion(Qd, Q), quaternion.error(Qd, Q), rtol=0, atol=1e-15)
    np.testing.assert_allclose(M.rotation_matrices(Q), quaternion.rotation(Q), rtol=0, atol=1e-15)
    np.testing.assert_allclose(M.vector_rate(Q, w), quaternion.derivative(Q, w)[:, :3], rtol=0, atol=1e-15)
    np.testing.assert_allclose(M._cross(Q[:, :3], w), np.cross(Q[:, :3], w), rtol=0, atol=1e-15)
    inertia = rng.uniform(0.01, 0.2, size=(64, 3))
    gyro = M.gyroscopic_coefficients(inertia) * (w[:, [1, 2, 0]] * w[:, [2, 0, 1]])
    np.testing.assert_allclose(gyro, np.cross(w, inertia * w) / inertia, rtol=1e-13, atol=1e-13)


def test_surface_matches_sliding_functions():
    """a_dot, x, phi'(a) and beta2 of spec §3 against g_nu, phi and the (N,3,3) Jacobians of sliding."""
    rng = np.random.default_rng(3)
    n = 8
    Qe = random_quaternions(rng, n)
    Qe[1] = axis_angle([0.0, 0.6, 0.8], 0.004)  # |q~| = 0.002 < nu_q: inside the g_nu patch
    Qe[2] = [0.0, 0.0, 0.0, 1.0]  # q~ = 0
    Qe *= np.where(Qe[:, 3:4] < 0, -1.0, 1.0)
    w_err = rng.normal(size=(n, 3))
    a = rng.normal(scale=0.2, size=(n, 3))
    a[3] = [0.01, -0.02, 0.0]  # inside the phi patch
    p = InnerAftntsc.parameter_defaults()
    g = M.make_gains(InnerAftntsc("x", {"n_agents": n}).params)
    a_dot, x, dp, beta2 = M.surface(Qe, w_err, a, g)

    qe = Qe[:, :3]
    nq = np.linalg.norm(qe, axis=1, keepdims=True)
    a_dot_ref = p["k3"] * qe * nq + p["k4"] * sliding.g_nu(qe, p["nu_q"]) + w_err
    phi_ref, dphi_ref = sliding.phi(a, p["eps_a"])
    qe_dot = quaternion.derivative(Qe, w_err)[:, :3]
    J = p["k3"] * sliding.jacobian_e_norm_e(qe) + p["k4"] * sliding.jacobian_g_nu(qe, p["nu_q"])
    np.testing.assert_allclose(a_dot, a_dot_ref, rtol=1e-13, atol=1e-13)
    np.testing.assert_allclose(x, a_dot_ref + p["iota2"] * phi_ref, rtol=1e-13, atol=1e-13)
    np.testing.assert_allclose(dp, dphi_ref, rtol=1e-13)
    np.testing.assert_allclose(beta2, (J @ qe_dot[:, :, None])[:, :, 0], rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("error_angle", [1.3, 0.012])  # |q~| about 0.6 and 0.006 (< nu_q: the patch)
def test_beta2_against_finite_differences(error_angle):
    """beta2 = d/dt (k3 q~|q~| + k4 g(q~)) along Q(t), Q_d(t) with w~ = w - R(Q~) w_d (spec §3).

    Q_d(t) turns about n2, Q(t) = Q_d(t) (x) E(t) with E(t) a rotation about the turning axis n3(t) by
    error_angle (0.2 + 2 t), so Q~(t) = E(t) changes in size and direction; the body rates come from the
    kinematics w = 2 E(Q)^T Q_dot (eq. 51).
    """
    n2 = np.array([1.0, 0.0, 0.0])

    def n3(t):
        return np.array([0.6 * np.sin(0.5 * t), 0.6 * np.cos(0.5 * t), 0.8])

    def Qd_of(t):
        return axis_angle(n2, 0.2 + 0.7 * t + 0.3 * t * t)

    def Q_of(t):
        return quaternion.product(Qd_of(t), axis_angle(n3(t), error_angle * (0.2 + 2.0 * t)))

    def body_rate(Qf, t, h=1e-6):
        return 2.0 * quaternion.kinematics_matrix(Qf(t)).T @ ((Qf(t + h) - Qf(t - h)) / (2 * h))

    g = M.make_gains(InnerAftntsc("x", {"n_agents": 1}).params)

    def f(t):
        qe = quaternion.error(Qd_of(t)[None], Q_of(t)[None])[:, :3]
        return g.k3 * qe * np.linalg.norm(qe) + g.k4 * sliding.g_nu(qe, g.nu_q)

    t0 = 0.4
    Qe = quaternion.error(Qd_of(t0)[None], Q_of(t0)[None])
    np.testing.assert_allclose(Qe[0], axis_angle(n3(t0), error_angle), atol=1e-12)
    w, wd = body_rate(Q_of, t0), body_rate(Qd_of, t0)
    w_err = w[None] - (quaternion.rotation(Qe) @ wd[:, None])[:, :, 0]
    _, _, _, beta2 = M.surface(Qe, w_err, np.zeros((1, 3)), g)
    delta = 1e-4
    fd = (f(t0 + delta) - f(t0 - delta)) / (2 * delta)
    assert np.abs(fd).max() > 0.3
    np.testing.assert_allclose(beta2, fd, rtol=0, atol=1e-6 * np.abs(fd).max())


# --- the commanded sliding dynamics ------------------------------------------------------------------
def _desired(t):
    """A time-varying Q_d: rotation about a fixed axis by th(t) = 0.4 + 0.7 t + 0.3 t^2 (w_d = th_dot n)."""
    n = np.array([2.0, -1.0, 2.0]) / 3.0
    th, thd, thdd = 0.4 + 0.7 * t + 0.3 * t * t, 0.7 + 0.6 * t, 0.6
    return axis_angle(n, th), thd * n, thdd * n


def _x_dot_fd(comp, Q, w, inertia, t, delta, dist, desired):
    """One-sided difference quotient of the component's x over delta with the true body integrated."""
    snap = comp.get_state()
    Qd, wd, wdd = desired(t)
    set_inputs(comp, Q, w, Qd, wd, wdd)
    comp.do_step(t, delta)
    x0, torque = comp.get_output("x").copy(), comp.get_output("torque").copy()
    a_dot0 = comp.get_output("a_dot").copy()
    Q1, w1 = rk4_body(Q, w, torque, inertia, t, delta, dist)
    Qd, wd, wdd = desired(t + delta)
    set_inputs(comp, Q1, w1, Qd, wd, wdd)
    comp.do_step(t + delta, delta)
    x1, a_dot1 = comp.get_output("x").copy(), comp.get_output("a_dot").copy()
    comp.set_state(snap)
    return x0, (x1 - x0) / delta, (a_dot1 - a_dot0) / delta


def richardson_rates(comp, Q, w, inertia, t, dist, desired, delta=5e-6):
    """x(t), x_dot and a_ddot by Richardson extrapolation of two one-sided differences (error O(delta^2))."""
    x0, xd1, ad1 = _x_dot_fd(comp, Q, w, inertia, t, delta, dist, desired)
    _, xd2, ad2 = _x_dot_fd(comp, Q, w, inertia, t, delta / 2, dist, desired)
    return x0, 2 * xd2 - xd1, 2 * ad2 - ad1


def _random_state(n, seed, a_scale):
    rng = np.random.default_rng(seed)
    Q = random_quaternions(rng, n)
    w = rng.normal(scale=0.8, size=(n, 3))
    a = rng.normal(scale=a_scale, size=(n, 3))
    inertia = INERTIA * rng.uniform(0.7, 1.3, size=(n, 3))
    return Q, w, a, inertia


@pytest.mark.parametrize("a_scale", [0.3, 0.02])  # phi outside / inside its cubic patch
@pytest.mark.parametrize("moving", [True, False])  # time-varying Q_d (Mode C) / constant Q_d (Mode D)
@pytest.mark.parametrize("with_disturbance", [False, True])
def test_commanded_reaching_law_by_finite_differences(a_scale, moving, with_disturbance):
    """x_dot = -reaching_term(x, s) + I^-1 d under the component's torque (spec §3, exact cancellation)."""
    n = 5
    Q, w, a, inertia = _random_state(n, 10, a_scale)
    d_const = np.array([0.3, -0.2, 0.5]) if with_disturbance else np.zeros(3)

    def dist(t):
        return np.tile(d_const, (n, 1))

    if moving:
        desired = _desired
    else:
        Qd_fixed = axis_angle([0.0, 0.0, 1.0], 0.3)

        def desired(t):
            return Qd_fixed, np.zeros(3), np.zeros(3)

    Qd, wd, wdd = desired(0.2)
    comp = make({"n_agents": n, "inertia": inertia}, Q, w, Qd, wd, wdd, a=a)
    s = comp.get_output("s_gain").copy()
    x0, x_dot, _ = richardson_rates(comp, Q, w, inertia, 0.2, dist, desired)
    p = comp.params
    expected = -sliding.reaching_term(x0, s, p["lam3"], p["lam4"], p["nu1"]) + d_const / inertia
    assert np.abs(expected).max() > 1.0  # a non-trivial check
    np.testing.assert_allclose(x_dot, expected, rtol=0, atol=2e-5 * np.abs(expected).max())


def test_lump_known_leaves_the_known_terms_in_x_dot():
    """lump_known: x_dot = -reach - I^-1 (w x I w) + S(w~) R(Q~) w_d - R(Q~) w_d_dot (printed eq. 56)."""
    n = 4
    Q, w, a, inertia = _random_state(n, 11, 0.3)
    t = 0.2
    Qd, wd, wdd = _desired(t)
    comp = make({"n_agents": n, "inertia": inertia, "lump_known": True}, Q, w, Qd, wd, wdd, a=a)
    s = comp.get_output("s_gain").copy()
    x0, x_dot, _ = richardson_rates(comp, Q, w, inertia, t, None, _desired)
    p = comp.params
    Qe = quaternion.error(np.tile(Qd, (n, 1)), Q)
    R = quaternion.rotation(Qe)
    Rwd, Rwdd = R @ wd, R @ wdd
    w_err = w - Rwd
    known = -np.cross(w, inertia * w) / inertia + np.cross(w_err, Rwd) - Rwdd
    expected = -sliding.reaching_term(x0, s, p["lam3"], p["lam4"], p["nu1"]) + known
    assert np.abs(known).max() > 0.5
    np.testing.assert_allclose(x_dot, expected, rtol=0, atol=2e-5 * np.abs(expected).max())


# --- hand-computed values, sign conventions ------------------------------------------------------------
def test_first_torque_from_the_paper_initial_attitude():
    """t = 0: Q = [0,0,0.6,0.8], Q_d = identity, w = 0, a = 0, s = 1.5 (spec §3: about 77 N m)."""
    comp = make(Q=np.tile(Q0, (6, 1)))
    # hand computation: q~ = [0, 0, 0.6], |q~| = 0.6 > nu_q; a_dot_z = 0.6 (5*0.6 + 5/sqrt(0.6))
    a_dot_z = 0.6 * (5 * 0.6 + 5 / np.sqrt(0.6))
    # phi'(0) of the cubic patch: c1 = phi'(eps) - 3 c3 eps^2, c3 = (phi'(eps) eps - phi(eps)) / (2 eps^3)
    eps = 0.05
    at = np.arctan(eps)
    phi_e, dphi_e = 2 * np.sqrt(at) * (1 + eps**2), (1 + 4 * eps * at) / np.sqrt(at)
    c3 = (dphi_e * eps - phi_e) / (2 * eps**3)
    c1 = dphi_e - 3 * c3 * eps**2
    assert c1 == pytest.approx(11.18500, abs=1e-5) and c3 == pytest.approx(-888.840, abs=1e-3)  # spec §2.4
    reach = 1.5 + 0.12 / 4 * a_dot_z**3 + 0.85 * 2**-0.75 * a_dot_z**-0.5 * a_dot_z
    torque_z = 0.12 * (-10 * c1 * a_dot_z - reach)  # beta2 = 0 and gyro = 0 at w = 0
    assert torque_z == pytest.approx(-77.1245, abs=1e-4)
    expected = np.tile([0.0, 0.0, torque_z], (6, 1))
    np.testing.assert_allclose(comp.get_output("torque"), expected, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(comp.get_output("x"), np.tile([0, 0, a_dot_z], (6, 1)), rtol=1e-12)
    np.testing.assert_allclose(comp.get_output("attitude_error"), np.tile(Q0, (6, 1)), atol=1e-15)
    assert np.all(comp.get_output("s_gain") == 1.5) and np.all(comp.get_output("b_gain") == 0.0)
    # the first do_step applies the same evaluation (the command held on [0, h)) and then integrates
    comp.do_step(0.0, 1e-3)
    np.testing.assert_allclose(comp.get_output("torque"), expected, rtol=1e-12, atol=1e-12)
    comp.do_step(1e-3, 1e-3)
    np.testing.assert_allclose(comp.get_output("a")[:, 2], 1e-3 * a_dot_z, rtol=1e-12)


def test_shortest_rotation_sign():
    """Q and -Q are the same attitude; a 200 deg yaw error is corrected the short way (-160 deg)."""
    rng = np.random.default_rng(4)
    Q = random_quaternions(rng, 6)
    Qd = random_quaternions(rng, 6)
    w = rng.normal(size=(6, 3))
    c1, c2 = make(Q=Q, w=w, Qd=Qd), make(Q=-Q, w=w, Qd=-Qd)
    for name in ("torque", "x", "a_dot", "attitude_error"):
        np.testing.assert_allclose(c1.get_output(name), c2.get_output(name), rtol=1e-12, atol=1e-12)
    assert np.all(c1.get_output("attitude_error")[:, 3] >= 0.0)

    Q200 = np.tile(axis_angle([0.0, 0.0, 1.0], np.deg2rad(200.0)), (6, 1))  # raw error eta = cos(100 deg) < 0
    comp = make(Q=Q200)
    Qe = comp.get_output("attitude_error")[0]
    np.testing.assert_allclose(Qe, axis_angle([0.0, 0.0, 1.0], np.deg2rad(-160.0)), atol=1e-15)
    assert np.all(comp.get_output("torque")[:, 2] > 0.0)  # turns back through +z, i.e. by +160 deg


# --- closed loop ---------------------------------------------------------------------------------------
def simulate(params=None, t_end=2.0, dist=None, h=1e-3):
    """The paper's six followers from Q0 at rest, Q_d = identity, RK4 rigid body at h (spec §7)."""
    comp = make(params, Q=np.tile(Q0, (6, 1)))
    inertia = comp.params["inertia"]
    Q, w = np.tile(Q0, (6, 1)), np.zeros((6, 3))
    steps = int(round(t_end / h))
    names = ("attitude_error", "s_gain", "b_gain", "torque", "branch")
    log = {k: np.empty((steps,) + comp.get_output(k).shape) for k in names}
    for k in range(steps):
        t = k * h
        set_inputs(comp, Q, w)
        comp.do_step(t, h)
        for name, buf in log.items():
            buf[k] = comp.get_output(name)
        Q, w = rk4_body(Q, w, comp.get_output("torque").copy(), inertia, t, h, dist)
    log["t"] = np.arange(steps) * h
    log["q_norm"] = np.linalg.norm(log["attitude_error"][:, :, :3], axis=2).max(axis=1)
    return log


def settling_time(t, err, tol):
    """First time after which err stays below tol (inf if it ends above)."""
    above = np.nonzero(err >= tol)[0]
    if len(above) == 0:
        return 0.0
    return np.inf if above[-1] == len(t) - 1 else t[above[-1] + 1]


@pytest.fixture(scope="module")
def runs():
    return {
        "nominal": simulate(t_end=2.0),
        "disturbed": simulate(t_end=4.0, dist=paper_disturbance),
    }


@pytest.mark.parametrize("case", ["nominal", "disturbed"])
def test_closed_loop_convergence_from_paper_initial_attitude(runs, case):
    log = runs[case]
    assert np.all(np.isfinite(log["torque"]))
    t_q = settling_time(log["t"], log["q_norm"], 0.01)
    assert 0.2 < t_q < 1.0  # spec §3: 0.49-0.50 s measured
    steady = log["q_norm"][log["t"] >= 1.5].max()
    assert steady < (1e-5 if case == "nominal" else 2e-4)  # spec §3: <= 5e-5 at 1 kHz with d_Gamma


def test_adaptive_gain_rises_stays_capped_and_tracks_the_disturbance(runs):
    log = runs["disturbed"]
    t, s, b = log["t"], log["s_gain"], log["b_gain"]
    assert np.all(s[0] == 1.5)
    assert np.all(s[t <= 0.3].max(axis=0) > 20.0)  # rises during reaching (all axes switch together)
    assert np.all((s >= 0.0) & (s <= 200.0)) and np.all((b >= 0.0) & (b <= 1000.0))
    # steady state: s follows |I^-1 d|/beta + mu = 37.6 |sin pi t| + 1.5 (spec §3)
    late = t >= 2.0
    ratio = s[late, 0] / (37.6 * np.abs(np.sin(np.pi * t[late])) + 1.5)
    assert 0.9 < np.median(ratio) < 1.1
    peaks = np.isin(np.round(t, 6), [2.5, 3.5])
    np.testing.assert_allclose(s[peaks, 0], 39.1, rtol=0.1)


def test_gain_caps_bind():
    log = simulate({"s_max": 10.0, "b_max": 50.0}, t_end=0.5, dist=paper_disturbance)
    assert log["s_gain"].max() == 10.0 and log["b_gain"].max() == 50.0
    assert log["s_gain"].min() >= 0.0


# --- option (S): the singular strip ----------------------------------------------------------------------
@pytest.mark.parametrize("literal", [False, True])
def test_strip_push_and_on_manifold_value(literal):
    """Inside |a_k| < strip_epsilon: off the manifold a_ddot_k = s sgn(a_dot_k) (a is pushed through;
    strip_literal_sign: -s sgn(a_dot_k) as written in spec §3); on the manifold the singular term takes
    -iota2^2 phi phi', i.e. x_dot_k = -reach_k + iota2 phi'(a_k) x_k."""
    n = 3
    Q, w, a, inertia = _random_state(n, 12, 0.3)
    a[0] = [0.004, 0.3, -0.2]  # agent 0, axis 0 in the strip
    a[1:] = [[0.2, -0.1, 0.4], [-0.3, 0.05, 0.15]]  # everything else outside it
    params = {"n_agents": n, "inertia": inertia, "singular_mode": "strip", "strip_literal_sign": literal}
    Qd, wd, wdd = _desired(0.2)
    p = InnerAftntsc("i", params).params

    def rates_with_x00(x_target):
        """Shift w_0 along body axis 0 so that x_00 = x_target (x is affine in w~), then differentiate."""
        comp = make(params, Q, w, Qd, wd, wdd, a=a)
        w2 = w.copy()
        w2[0, 0] -= outputs_now(comp, 0.2)["x"][0, 0] - x_target
        comp = make(params, Q, w2, Qd, wd, wdd, a=a)
        now = outputs_now(comp, 0.2)
        assert now["x"][0, 0] == pytest.approx(x_target, abs=1e-9)
        s, a_dot, branch = now["s_gain"], now["a_dot"], now["branch"].tolist()
        x0, x_dot, a_ddot = richardson_rates(comp, Q, w2, inertia, 0.2, None, _desired)
        reach = sliding.reaching_term(x0, s, p["lam3"], p["lam4"], p["nu1"])
        return branch, s, a_dot, x0, x_dot, a_ddot, reach

    # off the manifold (|x_00| = 2 > strip_nu): the push, and the nominal law everywhere else
    branch, s, a_dot, x0, x_dot, a_ddot, reach = rates_with_x00(2.0)
    assert branch == [1, 0, 0]
    assert abs(a_dot[0, 0]) > 0.5
    assert a_ddot[0, 0] == pytest.approx((-1 if literal else 1) * s[0] * np.sign(a_dot[0, 0]), rel=1e-4)
    nominal = np.ones((n, 3), dtype=bool)
    nominal[0, 0] = False
    np.testing.assert_allclose(x_dot[nominal], -reach[nominal], rtol=0, atol=2e-5 * np.abs(reach).max())

    # on the manifold (|x_00| = 0.05 <= strip_nu): the bounded substitute of the singular term
    branch, s, a_dot, x0, x_dot, a_ddot, reach = rates_with_x00(0.05)
    assert branch == [0, 0, 0]
    _, dphi = sliding.phi(a, 0.0)
    expected = -reach[0, 0] + p["iota2"] * dphi[0, 0] * x0[0, 0]
    assert x_dot[0, 0] == pytest.approx(expected, rel=1e-4)
    np.testing.assert_allclose(x_dot[nominal], -reach[nominal], rtol=0, atol=2e-5 * np.abs(reach).max())


def test_strip_mode_closed_loop_converges_without_disturbance():
    log = simulate({"singular_mode": "strip"}, t_end=1.5)
    assert log["branch"][0].tolist() == [1] * 6  # a(0) = 0 with x(0) = a_dot(0) = 5.67: the push starts
    assert settling_time(log["t"], log["q_norm"], 0.01) < 1.0
    assert np.all(np.isfinite(log["torque"]))


# --- snapshots, validation ---------------------------------------------------------------------------------
@pytest.mark.parametrize("mode", ["regularised", "strip"])
def test_get_set_state_round_trip(mode):
    rng = np.random.default_rng(5)
    comp = make({"singular_mode": mode}, Q=np.tile(Q0, (6, 1)))
    inputs = [(random_quaternions(rng, 6), rng.normal(size=(6, 3))) for _ in range(6)]

    def run(k0):
        out = []
        for k, (Q, w) in enumerate(inputs):
            set_inputs(comp, Q, w)
            comp.do_step((k0 + k) * 1e-3, 1e-3)
            out.append({n: comp.get_output(n).copy() for n in comp.outputs})
        return out

    run(0)
    snap = comp.get_state()
    first = run(6)
    comp.set_state(snap)
    second = run(6)
    for o1, o2 in zip(first, second):
        for name in o1:
            np.testing.assert_array_equal(o1[name], o2[name])
    assert comp.time == pytest.approx(12e-3)


def test_inertia_rows():
    one = InnerAftntsc("i", {"n_agents": 3, "inertia": [[0.1, 0.2, 0.3]]})
    np.testing.assert_array_equal(one.params["inertia"], np.tile([0.1, 0.2, 0.3], (3, 1)))
    rows = np.array([[0.1, 0.2, 0.3], [0.2, 0.2, 0.2], [0.3, 0.1, 0.4]])
    np.testing.assert_array_equal(InnerAftntsc("i", {"n_agents": 3, "inertia": rows}).params["inertia"], rows)
    assert InnerAftntsc("i").params["inertia"].shape == (6, 3)


@pytest.mark.parametrize(
    "params, field",
    [
        ({"inertia": np.ones((3, 3))}, "inertia"),
        ({"inertia": [[0.1, 0.1]]}, "inertia"),
        ({"inertia": [[0.1, -0.1, 0.1]]}, "inertia"),
        ({"n_agents": 0}, "n_agents"),
        ({"beta": 1.5}, "beta"),
        ({"beta": 0.0}, "beta"),
        ({"mu": 300.0}, "mu"),
        ({"k3": 0.0, "k4": 0.0}, "k4"),
        ({"k3": -1.0}, "k3"),
        ({"nu_q": 0.0}, "nu_q"),
        ({"nu1": -0.01}, "nu1"),
        ({"eps_a": 0.0}, "eps_a"),
        ({"tau": 0.0}, "tau"),
        ({"s_max": 0.0}, "s_max"),
        ({"singular_mode": "clipped"}, "singular_mode"),
        ({"lump_known": "yes"}, "lump_known"),
        ({"strip_epsilon": 0.0}, "strip_epsilon"),
        ({"gain": 1.0}, "gain"),
    ],
)
def test_bad_parameters_raise_scenario_error(params, field):
    with pytest.raises(ScenarioError) as err:
        InnerAftntsc("inner", params)
    assert err.value.field == f"inner.{field}"


@pytest.mark.parametrize("h", [0.0, -1e-3, 0.04, 0.1])
def test_step_outside_the_filter_stability_limit_is_refused(h):
    comp = make(Q=np.tile(Q0, (6, 1)))
    with pytest.raises(ComponentError):
        comp.do_step(0.0, h)
