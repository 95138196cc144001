"""Tests of the AFTNTSC inner loop (components/inner_aftntsc.py, eq. 51-69) and of sliding.strip_terms.

What is checked and against what:
- the surface (eq. 52-53) and the adaptation step (eq. 58-66) called with floats, against the formulas
  written out here; beta2 against central finite differences along analytic attitude trajectories;
- the commanded sliding dynamics x_dot = -s sgn(x) - reaching(x) + I^-1 d, by finite differences
  (Richardson) of the component's own x while the true rigid body I w_dot = Gamma - w x I w + d is
  integrated with its torque, with a constant and a time-varying Q_d, and what lump_known leaves in x_dot;
- the reaching phase against the closed-form fixed-time settling time (sliding.settling_time_fixed_time);
- the first torque from the paper's initial yaw computed by hand (about -77 N m);
- the shortest-rotation sign, closed-loop convergence from [0, 0, 0.6, 0.8] with and without the
  sin(pi t) disturbance (RK4 rigid body at 1 ms), the adaptive gain (rise, caps, the steady value
  |I^-1 d|/beta + mu = 37.6 |sin pi t| + 1.5), the strip option (S), snapshots, parameter validation, the
  step-size guard, the variable table.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from helpers.attitude_loop import (
    IDENTITY,
    axis_angle,
    derivative,
    error,
    normalize,
    product,
    q4,
    rk4_body,
    rotating_command,
    rotation,
    scalar,
    set_inputs,
    started,
    v3,
    vec,
)

from quadfleet.components import sliding
from quadfleet.components.inner_aftntsc import InnerAftntsc, adaptation_step, aftntsc_torque, attitude_surface
from quadfleet.errors import ComponentError, ScenarioError

Q0 = np.array([0.0, 0.0, 0.6, 0.8])  # the paper's initial attitude (73.74 deg yaw)
INERTIA = np.array([0.039, 0.039, 0.12])
DEFAULTS = InnerAftntsc.parameter_defaults()
EPS = 0.05
_AT = math.atan(EPS)
_PHI_E, _DPHI_E = 2 * math.sqrt(_AT) * (1 + EPS**2), (1 + 4 * EPS * _AT) / math.sqrt(_AT)
C3 = (_DPHI_E * EPS - _PHI_E) / (2 * EPS**3)  # the odd cubic matching phi and phi' at eps_a = 0.05
C1 = _DPHI_E - 3 * C3 * EPS**2


# --- formulas written out ----------------------------------------------------------------------------------
def g_nu(e, nu):
    """e |e|^(-1/2) for |e| >= nu, e (5/4 nu^(-1/2) - 1/4 nu^(-5/2) |e|^2) below."""
    r = np.linalg.norm(e, axis=-1, keepdims=True)
    return e * np.where(r >= nu, np.maximum(r, nu) ** -0.5, 1.25 * nu**-0.5 - 0.25 * nu**-2.5 * r * r)


def phi_exact(y):
    """phi = 2 sgn(y) sqrt(atan|y|) (1 + y^2), phi' = (1 + 4|y| atan|y|) / sqrt(atan|y|)."""
    at = np.arctan(np.abs(y))
    with np.errstate(divide="ignore"):
        return np.sign(y) * 2 * np.sqrt(at) * (1 + y * y), (1 + 4 * np.abs(y) * at) / np.sqrt(at)


def phi_regularised(y):
    p, dp = phi_exact(y)
    inside = np.abs(y) < EPS
    return np.where(inside, C1 * y + C3 * y**3, p), np.where(inside, C1 + 3 * C3 * y * y, dp)


def reaching(x, s, p=DEFAULTS):
    """s sgn(x) + (L3/4)|x|^2 x + L4 2^(-3/4) theta(|x|) x, theta = |x|^(-1/2) patched below nu1."""
    r = np.linalg.norm(x, axis=-1, keepdims=True)
    nu = p["nu1"]
    theta = np.where(r >= nu, np.maximum(r, nu) ** -0.5, 1.25 * nu**-0.5 - 0.25 * nu**-2.5 * r * r)
    return np.asarray(s)[..., None] * np.sign(x) + (0.25 * p["lam3"] * r * r + p["lam4"] * 2**-0.75 * theta) * x


# --- helpers -------------------------------------------------------------------------------------------
def params_of(comp):
    """The kernel's params of a component (the constants the laws take)."""
    return comp.kernel_data.params


def make(params=None, Q=None, w=None, Qd=None, wd=None, wd_dot=None, a=None):
    """An initialised component (t0 = 0) with the given inputs and, optionally, the state a."""
    comp = started(InnerAftntsc("inner", params), Q, w, Qd, wd, wd_dot)
    if a is not None:
        snap = comp.get_state()
        snap["state"]["a"] = np.array(a, dtype=float)
        comp.set_state(snap)
    return comp


def outputs_now(comp, t=0.0):
    """The evaluation at t for the current inputs and state (a do_step, then the state restored)."""
    snap = comp.get_state()
    comp.do_step(t, 1e-6)
    out = {name: comp.get_output(name).copy() for name in comp.outputs}
    comp.set_state(snap)
    return out


def random_quaternions(rng, n):
    return normalize(rng.normal(size=(n, 4)))


def _random_state(n, seed, a_scale):
    rng = np.random.default_rng(seed)
    Q = random_quaternions(rng, n)
    w = rng.normal(scale=0.8, size=(n, 3))
    a = rng.normal(scale=a_scale, size=(n, 3))
    inertia = INERTIA * rng.uniform(0.7, 1.3, size=(n, 3))
    return Q, w, a, inertia


# --- the laws, with floats ---------------------------------------------------------------------------------
def test_surface_by_hand():
    """Q~ = [0, 0, 0.6, 0.8], w~ = 0: a_dot_z = 0.6 (5 * 0.6 + 5 / sqrt(0.6)), beta2 = 0; phi at a."""
    p = params_of(InnerAftntsc("i"))
    assert p.phi_c1 == pytest.approx(11.18500, abs=1e-5) and p.phi_c3 == pytest.approx(-888.840, abs=1e-3)
    a_dot, beta2, x, slope = attitude_surface(q4(Q0), v3(0, 0, 0), v3(0, 0, 0), p)
    a_dot_z = 0.6 * (5 * 0.6 + 5 / np.sqrt(0.6))
    np.testing.assert_allclose(vec(a_dot), [0, 0, a_dot_z], rtol=1e-15)
    np.testing.assert_array_equal(vec(beta2), 0.0)
    np.testing.assert_allclose(vec(x), [0, 0, a_dot_z], rtol=1e-15)
    np.testing.assert_allclose(vec(slope), C1, rtol=1e-14)
    a = np.array([0.02, -0.3, 1.5])  # inside the cubic patch, outside it on both sides
    _, _, x, slope = attitude_surface(q4(Q0), v3(0, 0, 0), v3(*a), p)
    ph, dph = phi_regularised(a)
    np.testing.assert_allclose(vec(x), [0, 0, a_dot_z] + 10.0 * ph, rtol=1e-14)
    np.testing.assert_allclose(vec(slope), dph, rtol=1e-14)
    # strip mode: the exact phi (phi'(0) = inf)
    strip = params_of(InnerAftntsc("i", {"singular_mode": "strip"}))
    with np.errstate(divide="ignore"):  # phi'(0) = inf
        _, _, _, slope = attitude_surface(q4(Q0), v3(0, 0, 0), v3(0.0, -0.3, 1.5), strip)
    np.testing.assert_allclose(vec(slope)[1:], phi_exact(a[1:])[1], rtol=1e-14)
    assert vec(slope)[0] == np.inf


def test_surface_matches_the_formulas_with_a_rate_error():
    rng = np.random.default_rng(3)
    p = params_of(InnerAftntsc("i"))
    for Qe in (random_quaternions(rng, 1)[0], axis_angle([0.0, 0.6, 0.8], 0.004), IDENTITY):  # |q~| > nu, < nu, 0
        Qe = Qe * np.sign(Qe[3])
        we, a = rng.normal(size=3), rng.normal(scale=0.2, size=3)
        a_dot, beta2, x, _ = attitude_surface(q4(Qe), v3(*we), v3(*a), p)
        q = Qe[:3]
        want = 5 * q * np.linalg.norm(q) + 5 * g_nu(q, 0.01) + we
        np.testing.assert_allclose(vec(a_dot), want, rtol=1e-13, atol=1e-14)
        np.testing.assert_allclose(vec(x), want + 10 * phi_regularised(a)[0], rtol=1e-13, atol=1e-14)
        assert np.all(np.isfinite(vec(beta2)))


@pytest.mark.parametrize("error_angle", [1.3, 0.012])  # |q~| about 0.6 and 0.006 (< nu_q: the patch)
def test_beta2_against_finite_differences(error_angle):
    """beta2 = d/dt (k3 q~|q~| + k4 g(q~)) along Q(t), Q_d(t) with w~ = w - R(Q~) w_d.

    Q_d(t) turns about n2, Q(t) = Q_d(t) (x) E(t) with E(t) a rotation about the turning axis n3(t) by
    error_angle (0.2 + 2 t), so Q~(t) = E(t) changes in size and direction; the body rates come from the
    kinematics w = 2 E(Q)^T Q_dot (eq. 51), here 2 [Q^-1 (x) Q_dot]_vector.
    """
    n2 = np.array([1.0, 0.0, 0.0])

    def n3(t):
        return np.array([0.6 * np.sin(0.5 * t), 0.6 * np.cos(0.5 * t), 0.8])

    def Qd_of(t):
        return axis_angle(n2, 0.2 + 0.7 * t + 0.3 * t * t)

    def Q_of(t):
        return product(Qd_of(t), axis_angle(n3(t), error_angle * (0.2 + 2.0 * t)))

    def body_rate(Qf, t, h=1e-6):
        Qdot = (Qf(t + h) - Qf(t - h)) / (2 * h)
        return 2.0 * product(np.concatenate([-Qf(t)[:3], Qf(t)[3:]]), Qdot)[:3]

    def core(t):
        qe = error(Qd_of(t), Q_of(t))[:3]
        return 5.0 * qe * np.linalg.norm(qe) + 5.0 * g_nu(qe, 0.01)

    t0 = 0.4
    Qe = error(Qd_of(t0), Q_of(t0))
    np.testing.assert_allclose(Qe, axis_angle(n3(t0), error_angle), atol=1e-12)
    w, wd = body_rate(Q_of, t0), body_rate(Qd_of, t0)
    np.testing.assert_allclose(derivative(Q_of(t0), w), (Q_of(t0 + 1e-6) - Q_of(t0 - 1e-6)) / 2e-6, atol=1e-8)
    w_err = w - rotation(Qe) @ wd
    _, beta2, _, _ = attitude_surface(q4(Qe), v3(*w_err), v3(0, 0, 0), params_of(InnerAftntsc("i")))
    delta = 1e-4
    fd = (core(t0 + delta) - core(t0 - delta)) / (2 * delta)
    assert np.abs(fd).max() > 0.3
    np.testing.assert_allclose(vec(beta2), fd, rtol=0, atol=1e-6 * np.abs(fd).max())


def test_adaptation_step_by_hand():
    p = params_of(InnerAftntsc("i"))
    h = 1e-3
    # |Gbar| = 0.5: xi = 2 - 0.5 / 0.99 - 1.5 < 0, so s rises by h (b0 + b)(|xi|^3 + |xi|^(1/2)); b by
    # h varpi (|xi|^4 + |xi|^(3/2)) only above the dead band xi0 = 0.01 (|xi| = 0.00505: no)
    s, b, gbar = adaptation_step(2.0, 0.5, v3(0.3, 0.4, 0.0), v3(2.0, -2.0, 2.0), h, p)
    xi = 2.0 - 0.5 / 0.99 - 1.5
    assert scalar(s) == pytest.approx(2.0 + h * (0.5 + 0.5) * (abs(xi) ** 3 + abs(xi) ** 0.5), rel=1e-14)
    assert scalar(b) == 0.5
    np.testing.assert_allclose(vec(gbar), [0.3, 0.4, 0.0] + (h / 0.02) * (np.array([2, -2, 2]) - [0.3, 0.4, 0]))
    # s = 3 with |Gbar| = 0: xi = 1.5 > 0, s falls by h b0 (xi^3 + xi^(1/2)), b rises by h varpi (xi^4 + xi^1.5)
    s, b, _ = adaptation_step(3.0, 0.0, v3(0, 0, 0), v3(0, 0, 0), h, p)
    assert scalar(s) == pytest.approx(3.0 - h * 0.5 * (1.5**3 + 1.5**0.5), rel=1e-14)
    assert scalar(b) == pytest.approx(h * 800 * (1.5**4 + 1.5**1.5), rel=1e-14)
    # with b = 999 that step would pass xi = 0: it stops there (s = mu); b stops at its cap b_max = 1000
    s, b, _ = adaptation_step(10.0, 999.0, v3(0, 0, 0), v3(0, 0, 0), h, p)
    assert scalar(s) == 1.5 and scalar(b) == 1000.0
    # |Gbar| = 500: xi = -306.5, s would rise to mu + |Gbar|/beta = 506.6: it stops at s_max = 200
    s, _, _ = adaptation_step(199.99, 999.0, v3(0, 0, 500.0), v3(0, 0, 0), h, p)
    assert scalar(s) == 200.0


def test_torque_law_by_hand():
    """Q~ = Q0, w = 0, a = 0, s = 1.5: beta2 = 0, gyro = 0, Gamma_z = I_z (-iota2 c1 a_dot - reach)."""
    p = params_of(InnerAftntsc("i"))
    a_dot_z = 0.6 * (5 * 0.6 + 5 / np.sqrt(0.6))
    torque, x, a_dot, switch, Qe, branch = aftntsc_torque(
        q4(Q0), v3(0, 0, 0), q4(IDENTITY), v3(0, 0, 0), v3(0, 0, 0), v3(0, 0, 0), 1.5, v3(*INERTIA), p
    )
    reach = 1.5 + 0.12 / 4 * a_dot_z**3 + 0.85 * 2**-0.75 * a_dot_z**-0.5 * a_dot_z
    torque_z = 0.12 * (-10 * C1 * a_dot_z - reach)
    assert torque_z == pytest.approx(-77.1245, abs=1e-4)
    np.testing.assert_allclose(vec(torque), [0, 0, torque_z], rtol=1e-13)
    np.testing.assert_allclose(vec(switch), [0, 0, 1.5])
    np.testing.assert_allclose(vec(Qe), Q0)
    assert scalar(branch) == 0


# --- sliding.strip_terms -----------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "y, rho, case",
    [(0.004, 2.0, "off"), (-0.004, 0.05, "on"), (0.3, 2.0, "outside"), (0.0, 0.0, "on")],
)
def test_strip_terms_by_hand(y, rho, case):
    y_dot, dphi, reach, push, iota = -0.7, phi_exact(np.array(y))[1], 3.25, 4.0, 10.0
    singular, new_reach, in_strip, off = sliding.strip_terms(y, y_dot, rho, dphi, reach, push, iota, 0.01, 0.1)
    assert bool(in_strip) == (case != "outside") and bool(off) == (case == "off")
    if case == "off":  # no singular term, the push -push sgn(y_dot) instead of the reaching term
        assert scalar(singular) == 0.0 and scalar(new_reach) == -4.0 * -1.0
    elif case == "on":  # -iota^2 phi phi' = -100 * 2 sgn(y) (1 + y^2)(1 + 4|y| atan|y|), 0 at y = 0
        want = -100 * 2 * np.sign(y) * (1 + y * y) * (1 + 4 * abs(y) * np.arctan(abs(y)))
        assert scalar(singular) == pytest.approx(want, rel=1e-14, abs=0.0) and scalar(new_reach) == reach
    else:
        assert scalar(singular) == pytest.approx(iota * dphi * y_dot, rel=1e-15) and scalar(new_reach) == reach


# --- the commanded sliding dynamics ------------------------------------------------------------------------
def _x_dot_fd(comp, Q, w, inertia, t, delta, dist, desired):
    """One-sided difference quotient of the component's x over delta with the true body integrated."""
    snap = comp.get_state()
    n = len(Q)
    set_inputs(comp, Q, w, *desired(t, n))
    comp.do_step(t, delta)
    x0, torque = comp.get_output("x").copy(), comp.get_output("torque").copy()
    a_dot0 = comp.get_output("a_dot").copy()
    Q1, w1 = rk4_body(Q, w, torque, inertia, t, delta, dist)
    set_inputs(comp, Q1, w1, *desired(t + delta, n))
    comp.do_step(t + delta, delta)
    x1, a_dot1 = comp.get_output("x").copy(), comp.get_output("a_dot").copy()
    comp.set_state(snap)
    return x0, (x1 - x0) / delta, (a_dot1 - a_dot0) / delta


def richardson_rates(comp, Q, w, inertia, t, dist, desired, delta=5e-6):
    """x(t), x_dot and a_ddot by Richardson extrapolation of two one-sided differences (error O(delta^2))."""
    x0, xd1, ad1 = _x_dot_fd(comp, Q, w, inertia, t, delta, dist, desired)
    _, xd2, ad2 = _x_dot_fd(comp, Q, w, inertia, t, delta / 2, dist, desired)
    return x0, 2 * xd2 - xd1, 2 * ad2 - ad1


def fixed_command(t, n):
    return np.tile(axis_angle([0.0, 0.0, 1.0], 0.3), (n, 1)), np.zeros((n, 3)), np.zeros((n, 3))


@pytest.mark.parametrize("a_scale", [0.3, 0.02])  # phi outside / inside its cubic patch
@pytest.mark.parametrize("moving", [True, False])  # time-varying Q_d (Mode C) / constant Q_d (Mode D)
@pytest.mark.parametrize("with_disturbance", [False, True])
def test_commanded_reaching_law_by_finite_differences(a_scale, moving, with_disturbance):
    """x_dot = -s sgn(x) - reaching(x) + I^-1 d under the component's torque (exact cancellation)."""
    n = 5
    Q, w, a, inertia = _random_state(n, 10, a_scale)
    d_const = np.array([0.3, -0.2, 0.5]) if with_disturbance else np.zeros(3)
    desired = rotating_command if moving else fixed_command
    comp = make({"n_agents": n, "inertia": inertia}, Q, w, *desired(0.2, n), a=a)
    s = comp.get_output("s_gain").copy()
    x0, x_dot, _ = richardson_rates(comp, Q, w, inertia, 0.2, lambda t: np.tile(d_const, (n, 1)), desired)
    expected = -reaching(x0, s) + d_const / inertia
    assert np.abs(expected).max() > 1.0  # a non-trivial check
    np.testing.assert_allclose(x_dot, expected, rtol=0, atol=2e-5 * np.abs(expected).max())


def test_lump_known_leaves_the_known_terms_in_x_dot():
    """lump_known: x_dot = -reach - I^-1 (w x I w) + S(w~) R(Q~) w_d - R(Q~) w_d_dot (printed eq. 56)."""
    n = 4
    Q, w, a, inertia = _random_state(n, 11, 0.3)
    t = 0.2
    Qd, wd, wdd = rotating_command(t, n)
    comp = make({"n_agents": n, "inertia": inertia, "lump_known": True}, Q, w, Qd, wd, wdd, a=a)
    s = comp.get_output("s_gain").copy()
    x0, x_dot, _ = richardson_rates(comp, Q, w, inertia, t, None, rotating_command)
    R = rotation(error(Qd, Q))
    Rwd, Rwdd = np.einsum("nij,nj->ni", R, wd), np.einsum("nij,nj->ni", R, wdd)
    known = -np.cross(w, inertia * w) / inertia + np.cross(w - Rwd, Rwd) - Rwdd
    expected = -reaching(x0, s) + known
    assert np.abs(known).max() > 0.5
    np.testing.assert_allclose(x_dot, expected, rtol=0, atol=2e-5 * np.abs(expected).max())


@pytest.mark.parametrize("yaw_deg, w0", [(10.0, 0.0), (73.74, 0.0), (170.0, 0.0), (120.0, 15.0)])
def test_reaching_time_is_the_fixed_time_settling_time(yaw_deg, w0):
    """With the adaptation frozen (b0 = varpi = 0, s = mu = 1e-9) r = |x| obeys r_dot = -f(r),
    f(r) = (L3/4) r^3 + L4 2^(-3/4) r^(1/2) above nu1: from r0 to r1 = 0.1 in T(r0) - T(r1), T the settling time
    of Lemma 1, below the uniform bound T_inf - T(r1) whatever r0 (fixed time). Ten times the default L3, L4
    (T_inf = 0.74 s). Sampled at h the loop is forward Euler on r, whose crossing time is earlier by
    (h/2) ln(f(r0)/f(r1)) + O(h^2) (its modified equation r_dot = -f - (h/2) f' f)."""
    h = 1e-3
    params = {"n_agents": 1, "inertia": [INERTIA], "b0": 0.0, "varpi": 0.0, "mu": 1e-9, "lam3": 1.2, "lam4": 8.5}
    lam_a, lam_b = 0.25 * 1.2, 8.5 * 2**-0.75

    def settle(r):
        return sliding.settling_time_fixed_time(r, lam_a, lam_b, 3.0, 0.5)

    def f(r):
        return lam_a * r**3 + lam_b * r**0.5

    Q = axis_angle([0.0, 0.0, 1.0], np.deg2rad(yaw_deg))[None]
    w = np.array([[w0, -0.5 * w0, 0.0]])
    comp = make(params, Q, w)
    r1 = 0.1
    r = []  # |x(k h)|: the evaluation of step k
    while not r or r[-1] > r1:
        t = len(r) * h
        set_inputs(comp, Q, w)
        comp.do_step(t, h)
        r.append(np.linalg.norm(comp.get_output("x")))
        Q, w = rk4_body(Q, w, comp.get_output("torque").copy(), INERTIA, t, h)
        assert t < 1.0
    crossing = (len(r) - 2 + (r[-2] - r1) / (r[-2] - r[-1])) * h
    r0 = r[0]
    assert r0 > 1.0 and settle(r0) - settle(r1) > 0.3
    expected = settle(r0) - settle(r1) - 0.5 * h * math.log(f(r0) / f(r1))
    assert crossing == pytest.approx(expected, abs=h)
    assert crossing < settle(math.inf) - settle(r1)
    np.testing.assert_array_equal(comp.get_output("s_gain"), 1e-9)  # the gain stayed frozen


# --- hand-computed values, sign conventions ------------------------------------------------------------
def test_first_torque_from_the_paper_initial_attitude():
    """t = 0: Q = [0,0,0.6,0.8], Q_d = identity, w = 0, a = 0, s = 1.5 (about -77 N m)."""
    comp = make(Q=np.tile(Q0, (6, 1)))
    a_dot_z = 0.6 * (5 * 0.6 + 5 / np.sqrt(0.6))
    reach = 1.5 + 0.12 / 4 * a_dot_z**3 + 0.85 * 2**-0.75 * a_dot_z**-0.5 * a_dot_z
    torque_z = 0.12 * (-10 * C1 * a_dot_z - reach)  # beta2 = 0 and gyro = 0 at w = 0
    expected = np.tile([0.0, 0.0, torque_z], (6, 1))
    np.testing.assert_allclose(comp.get_output("torque"), expected, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(comp.get_output("x"), np.tile([0, 0, a_dot_z], (6, 1)), rtol=1e-12)
    np.testing.assert_allclose(comp.get_output("attitude_error"), np.tile(Q0, (6, 1)), atol=1e-15)
    assert np.all(comp.get_output("s_gain") == 1.5) and np.all(comp.get_output("b_gain") == 0.0)
    np.testing.assert_array_equal(comp.get_output("a"), 0.0)
    # the first do_step applies the same evaluation (the command held on [0, h)) and then integrates
    comp.do_step(0.0, 1e-3)
    np.testing.assert_allclose(comp.get_output("torque"), expected, rtol=1e-12, atol=1e-12)
    np.testing.assert_array_equal(comp.get_output("a"), 0.0)  # a at the sampling instant t = 0
    comp.do_step(1e-3, 1e-3)
    np.testing.assert_allclose(comp.get_output("a")[:, 2], 1e-3 * a_dot_z, rtol=1e-12)
    # Gbar(h) = (h / tau) s sgn(x): the filter input of the first step
    np.testing.assert_allclose(comp.get_output("switch_filtered")[:, 2], 1e-3 / 0.02 * 1.5, rtol=1e-12)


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
def paper_disturbance(t):
    """d_Gamma = [sin pi t, sin pi t, sin pi t] N m for all six followers."""
    return np.full((6, 3), np.sin(np.pi * t))


def simulate(params=None, t_end=2.0, dist=None, h=1e-3):
    """The paper's six followers from Q0 at rest, Q_d = identity, RK4 rigid body at h."""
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
    assert 0.2 < t_q < 1.0  # 0.49-0.50 s
    steady = log["q_norm"][log["t"] >= 1.5].max()
    assert steady < (1e-5 if case == "nominal" else 2e-4)
    np.testing.assert_array_equal(log["branch"], 0)


def test_adaptive_gain_rises_stays_capped_and_tracks_the_disturbance(runs):
    log = runs["disturbed"]
    t, s, b = log["t"], log["s_gain"], log["b_gain"]
    assert np.all(s[0] == 1.5)
    assert np.all(s[t <= 0.3].max(axis=0) > 20.0)  # rises during reaching (all axes switch together)
    assert np.all((s >= 0.0) & (s <= 200.0)) and np.all((b >= 0.0) & (b <= 1000.0))
    # steady state: s follows |I^-1 d|/beta + mu = |[1/0.039, 1/0.039, 1/0.12]| |sin pi t| / 0.99 + 1.5
    assert np.linalg.norm(1 / INERTIA) / 0.99 == pytest.approx(37.6, abs=0.05)
    late = t >= 2.0
    ratio = s[late, 0] / (37.6 * np.abs(np.sin(np.pi * t[late])) + 1.5)
    assert 0.9 < np.median(ratio) < 1.1
    peaks = np.isin(np.round(t, 6), [2.5, 3.5])
    np.testing.assert_allclose(s[peaks, 0], 39.1, rtol=0.1)
    assert b[-1].min() == 1000.0  # the second layer at its cap under the paper's disturbance


def test_gain_caps_bind():
    log = simulate({"s_max": 10.0, "b_max": 50.0}, t_end=0.5, dist=paper_disturbance)
    assert log["s_gain"].max() == 10.0 and log["b_gain"].max() == 50.0
    assert log["s_gain"].min() >= 0.0


# --- option (S): the singular strip ----------------------------------------------------------------------
@pytest.mark.parametrize("literal", [False, True])
def test_strip_push_and_on_manifold_value(literal):
    """Inside |a_k| < strip_epsilon: off the manifold a_ddot_k = s sgn(a_dot_k) (a is pushed through;
    strip_literal_sign: -s sgn(a_dot_k)); on the manifold the singular term takes -iota2^2 phi phi', i.e.
    x_dot_k = -reach_k + iota2 phi'(a_k) x_k."""
    n = 3
    Q, w, a, inertia = _random_state(n, 12, 0.3)
    a[0] = [0.004, 0.3, -0.2]  # agent 0, axis 0 in the strip
    a[1:] = [[0.2, -0.1, 0.4], [-0.3, 0.05, 0.15]]  # everything else outside it
    params = {"n_agents": n, "inertia": inertia, "singular_mode": "strip", "strip_literal_sign": literal}
    Qd, wd, wdd = rotating_command(0.2, n)

    def rates_with_x00(x_target):
        """Shift w_0 along body axis 0 so that x_00 = x_target (x is affine in w~), then differentiate."""
        comp = make(params, Q, w, Qd, wd, wdd, a=a)
        w2 = w.copy()
        w2[0, 0] -= outputs_now(comp, 0.2)["x"][0, 0] - x_target
        comp = make(params, Q, w2, Qd, wd, wdd, a=a)
        now = outputs_now(comp, 0.2)
        assert now["x"][0, 0] == pytest.approx(x_target, abs=1e-9)
        s, a_dot, branch = now["s_gain"], now["a_dot"], now["branch"].tolist()
        x0, x_dot, a_ddot = richardson_rates(comp, Q, w2, inertia, 0.2, None, rotating_command)
        return branch, s, a_dot, x0, x_dot, a_ddot, reaching(x0, s)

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
    expected = -reach[0, 0] + DEFAULTS["iota2"] * phi_exact(a[0, 0])[1] * x0[0, 0]
    assert x_dot[0, 0] == pytest.approx(expected, rel=1e-4)
    np.testing.assert_allclose(x_dot[nominal], -reach[nominal], rtol=0, atol=2e-5 * np.abs(reach).max())


def test_strip_mode_closed_loop_converges_without_disturbance():
    log = simulate({"singular_mode": "strip"}, t_end=1.5)
    assert log["branch"][0].tolist() == [1] * 6  # a(0) = 0 with x(0) = a_dot(0) = 5.67: the push starts
    assert settling_time(log["t"], log["q_norm"], 0.01) < 1.0
    assert np.all(np.isfinite(log["torque"]))


# --- snapshots, validation, the variable table ------------------------------------------------------------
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
    assert sorted(snap["state"]) == ["a", "b", "gbar", "s"]
    first = run(6)
    comp.set_state(snap)
    second = run(6)
    for o1, o2 in zip(first, second):
        for name in o1:
            np.testing.assert_array_equal(o1[name], o2[name])
    assert comp.time == pytest.approx(12e-3)


def test_initialization_restarts_the_states():
    comp = make(Q=np.tile(Q0, (6, 1)))
    first = {k: comp.get_output(k).copy() for k in comp.outputs}
    for k in range(5):
        comp.do_step(k * 1e-3, 1e-3)
    assert np.abs(comp.get_output("a")).max() > 0.0
    comp.enter_initialization_mode(0.0)
    comp.exit_initialization_mode()
    for name, value in first.items():
        np.testing.assert_array_equal(comp.get_output(name), value)


def test_inertia_rows():
    one = InnerAftntsc("i", {"n_agents": 3, "inertia": [[0.1, 0.2, 0.3]]})
    np.testing.assert_array_equal(one.params["inertia"], np.tile([0.1, 0.2, 0.3], (3, 1)))
    rows = np.array([[0.1, 0.2, 0.3], [0.2, 0.2, 0.2], [0.3, 0.1, 0.4]])
    np.testing.assert_array_equal(InnerAftntsc("i", {"n_agents": 3, "inertia": rows}).params["inertia"], rows)
    assert InnerAftntsc("i").params["inertia"].shape == (6, 3)


def test_per_follower_inertia_is_used():
    """The torque of follower j scales with its own inertia (Gamma = I accel at w = 0)."""
    rows = np.array([[0.1, 0.2, 0.3], [0.2, 0.4, 0.6]])
    comp = make({"n_agents": 2, "inertia": rows}, Q=np.tile(Q0, (2, 1)))
    torque = comp.get_output("torque")
    np.testing.assert_allclose(torque[1, 2], 2.0 * torque[0, 2], rtol=1e-14)


@pytest.mark.parametrize(
    "params, field, words",
    [
        ({"inertia": np.ones((3, 3))}, "inertia", "expected 1 or n_agents = 6 rows"),
        ({"inertia": [[0.1, 0.1]]}, "inertia", "expected shape Nx3"),
        ({"inertia": [[0.1, -0.1, 0.1]]}, "inertia", "every entry must be > 0.0"),
        ({"n_agents": 0}, "n_agents", "must be >= 1"),
        ({"beta": 1.5}, "beta", "must be in (0, 1]"),
        ({"beta": 0.0}, "beta", "must be > 0.0"),
        ({"mu": 300.0}, "mu", "s(0) = mu must not exceed s_max = 200.0"),
        ({"k3": 0.0, "k4": 0.0}, "k4", "k3 and k4 must not both be 0"),
        ({"k3": -1.0}, "k3", "must be >= 0.0"),
        ({"nu_q": 0.0}, "nu_q", "must be > 0.0"),
        ({"nu1": -0.01}, "nu1", "must be > 0.0"),
        ({"eps_a": 0.0}, "eps_a", "must be > 0.0"),
        ({"tau": 0.0}, "tau", "must be > 0.0"),
        ({"s_max": 0.0}, "s_max", "must be > 0.0"),
        ({"singular_mode": "clipped"}, "singular_mode", "must be one of regularised, strip"),
        ({"lump_known": "yes"}, "lump_known", "expected true or false"),
        ({"strip_epsilon": 0.0}, "strip_epsilon", "must be > 0.0"),
        ({"gain": 1.0}, "gain", "unknown parameter"),
    ],
)
def test_bad_parameters_raise_scenario_error(params, field, words):
    with pytest.raises(ScenarioError) as err:
        InnerAftntsc("inner", params)
    assert err.value.field == f"inner.{field}"
    assert words in str(err.value)


@pytest.mark.parametrize("h", [0.0, -1e-3, 0.04, 0.1, math.nan])
def test_step_outside_the_filter_stability_limit_is_refused(h):
    comp = make(Q=np.tile(Q0, (6, 1)))
    before = comp.get_state()
    with pytest.raises(ComponentError) as err:
        comp.do_step(0.25, h)
    assert "'inner'" in str(err.value) and "t = 0.25" in str(err.value)
    assert f"step h = {h} outside (0, 2 tau = 0.04)" in str(err.value)
    after = comp.get_state()  # nothing changed
    for key in ("a", "s", "b", "gbar"):
        np.testing.assert_array_equal(after["state"][key], before["state"][key])
    np.testing.assert_array_equal(after["outputs"]["torque"], before["outputs"]["torque"])


def test_largest_step_below_the_limit_is_accepted():
    comp = make(Q=np.tile(Q0, (6, 1)))
    comp.do_step(0.0, 0.0399)
    assert comp.time == pytest.approx(0.0399)


def test_variable_table():
    comp = InnerAftntsc("i", {"n_agents": 2, "mu": 2.5})
    table = {v.name: v for v in comp.variables}
    assert [v.name for v in comp.variables if v.causality == "input"] == [
        "quaternion", "angular_velocity", "attitude_desired", "rate_desired", "rate_desired_dot"]  # fmt: skip
    outputs = ["torque", "x", "a", "a_dot", "s_gain", "b_gain", "switch_filtered", "attitude_error", "branch"]
    assert [v.name for v in comp.variables if v.causality == "output"] == outputs
    units = {"torque": "N.m", "x": "rad/s", "a": "rad", "a_dot": "rad/s", "s_gain": "rad/s2", "b_gain": "1",
             "switch_filtered": "rad/s2", "attitude_error": "1", "branch": "1",
             "rate_desired_dot": "rad/s2"}  # fmt: skip
    assert {k: table[k].unit for k in units} == units
    assert table["s_gain"].shape == (2,) and table["x"].shape == (2, 3) and table["quaternion"].shape == (2, 4)
    assert table["branch"].dtype == "int64" and table["torque"].dtype == "float64"
    assert table["s_gain"].start == 2.5
    np.testing.assert_array_equal(comp.get_output("s_gain"), 2.5)  # before the initialisation too
    np.testing.assert_array_equal(comp.get_output("attitude_error"), np.tile(IDENTITY, (2, 1)))
