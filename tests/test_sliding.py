"""The sliding-mode laws shared by the AFTNTSC loops (components/sliding.py), called with floats.

Every expected value is written out in the test (a hand computation, the reference values of the
dynamic variable, an analytic solution) or is a central finite difference of the law itself.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from helpers.laws import arr, central_jacobian, num, tup

from quadfleet.components import sliding
from quadfleet.components.kernel import numpy_errors

RNG = np.random.default_rng(20240607)
K1, K2, NU = 0.05, 1.0, 0.01


def d1(y: float) -> float:
    """The dynamic variable's d1(y) = sgn(y) sqrt(arctan|y|) (eq. 8)."""
    return math.copysign(math.sqrt(math.atan(abs(y))), y)


def d1_prime(y: float) -> float:
    """d1'(y) = 1 / (2 sqrt(arctan|y|) (1 + y^2))."""
    return 1.0 / (2.0 * math.sqrt(math.atan(abs(y))) * (1.0 + y * y))


def core(e, e_dot, k1: float = K1, k2: float = K2, nu: float = NU) -> tuple[np.ndarray, np.ndarray]:
    value, rate = sliding.fixed_time_core(tup(e), tup(e_dot), k1, k2, nu)
    return arr(value), arr(rate)


def phi(y: float, eps: float = 0.0) -> tuple[float, float]:
    """``(phi, phi')`` (the exact phi' is inf at 0: the numpy path computes it as the components do)."""
    c1, c3 = sliding.phi_cubic_coefficients(eps)
    with numpy_errors():
        value, slope = sliding.phi(float(y), eps, c1, c3)
    return num(value), num(slope)


def patch(r: float, nu: float = NU) -> float:
    return num(sliding.patch_coefficient(float(r), nu))


# --- the patch coefficient c(r) and g_nu(e) = c(|e|) e -------------------------------------------------
def test_patch_coefficient_values():
    for r in (0.01, 0.02, 1.0, 25.0):
        assert patch(r) == pytest.approx(r**-0.5, rel=1e-15)
    # below nu: (5/4) nu^(-1/2) - (1/4) nu^(-5/2) r^2 = 12.5 - 25000 r^2
    for r in (0.0, 0.003, 0.005, 0.0099):
        assert patch(r) == pytest.approx(12.5 - 25000.0 * r * r, rel=1e-14)
    assert patch(0.0) == pytest.approx(1.25 * NU**-0.5, rel=1e-15)


def test_patch_coefficient_is_c1_at_nu():
    below, above = NU * (1 - 1e-9), NU * (1 + 1e-9)
    assert patch(below) == pytest.approx(patch(above), rel=1e-8)
    h = 1e-7
    slope = lambda r: (patch(r + h) - patch(r - h)) / (2 * h)
    # the slope of r^(-1/2) at nu is -1/2 nu^(-3/2) = -500; the patch's -1/2 nu^(-5/2) nu = -500 too
    assert slope(NU - 1e-5) == pytest.approx(-500.0 * (NU - 1e-5) / NU, rel=1e-6)
    assert slope(NU + 1e-5) == pytest.approx(-0.5 * (NU + 1e-5) ** -1.5, rel=1e-6)


def test_fixed_time_core_values_inside_and_outside_the_patch():
    # k1 = 0, k2 = 1: the core is g_nu(e); |e| = 5 outside, e / sqrt(5)
    e = (3.0, 0.0, 4.0)
    np.testing.assert_allclose(core(e, (0.0, 0.0, 0.0), 0.0, 1.0)[0], np.array(e) / math.sqrt(5.0), rtol=1e-15)
    # |e| = 0.005 < nu: e (12.5 - 25000 |e|^2)
    e = (0.003, 0.004, 0.0)
    want = np.array(e) * (12.5 - 25000.0 * 0.005**2)
    np.testing.assert_allclose(core(e, (0.0, 0.0, 0.0), 0.0, 1.0)[0], want, rtol=1e-14)
    # k1 = 1, k2 = 0: e |e|
    e = (1.0, -2.0, 2.0)
    np.testing.assert_allclose(core(e, (0.0, 0.0, 0.0), 1.0, 0.0)[0], 3.0 * np.array(e), rtol=1e-15)
    # both: k1 e |e| + k2 g_nu(e)
    e = (0.3, -0.4, 1.2)
    np.testing.assert_allclose(core(e, (1.0, 1.0, 1.0))[0], (K1 * 1.3 + K2 / math.sqrt(1.3)) * np.array(e), rtol=1e-14)


def test_jacobian_of_e_norm_e_by_hand():
    # J1(e) = |e| I + e e^T / |e|; e = [1, 2, 2], |e| = 3: the rate for e_dot = e_k is column k
    e = np.array([1.0, 2.0, 2.0])
    J = np.column_stack([core(e, ek, 1.0, 0.0)[1] for ek in np.eye(3)])
    np.testing.assert_allclose(J, 3.0 * np.eye(3) + np.outer(e, e) / 3.0, rtol=1e-15)


@pytest.mark.parametrize("scale", [0.004, 0.0099, 0.0101, 0.3, 7.0])
def test_fixed_time_core_rate_is_the_jacobian_product(scale):
    """[k1 J1(e) + k2 Jg(e)] e_dot with the Jacobian of the core by central differences, inside and outside."""
    for _ in range(3):
        e = RNG.normal(size=3)
        e *= scale / np.linalg.norm(e)
        e_dot = RNG.normal(size=3)
        J = central_jacobian(lambda x: core(x, (0.0, 0.0, 0.0))[0], e, step=1e-5 * scale)
        rate = core(e, e_dot)[1]
        np.testing.assert_allclose(rate, J @ e_dot, rtol=1e-7, atol=1e-7 * np.abs(J).max())


def test_fixed_time_core_rate_is_the_time_derivative_along_a_path():
    """d/dt [k1 e|e| + k2 g_nu(e)] along e(t) = e0 + e_dot t (central differences in t)."""
    dt = 1e-6
    for e0, ed in (([0.5, -1.0, 2.0], [0.3, 0.1, -0.2]), ([0.004, 0.002, -0.003], [0.01, -0.02, 0.005])):
        e0, ed = np.array(e0), np.array(ed)
        fd = (core(e0 + dt * ed, ed)[0] - core(e0 - dt * ed, ed)[0]) / (2 * dt)
        np.testing.assert_allclose(core(e0, ed)[1], fd, rtol=1e-7, atol=1e-10)


def test_fixed_time_core_limit_at_zero():
    """At e = 0: core 0 and rate k2 c(0) e_dot (J1(0) = 0, Jg(0) = c(0) I), the limit of small e."""
    e_dot = (0.3, -1.0, 2.0)
    value, rate = core((0.0, 0.0, 0.0), e_dot)
    np.testing.assert_array_equal(value, 0.0)
    np.testing.assert_allclose(rate, K2 * 1.25 * NU**-0.5 * np.array(e_dot), rtol=1e-15)
    np.testing.assert_allclose(core((1e-9, -2e-9, 1e-9), e_dot)[1], rate, rtol=1e-7)


def test_fixed_time_core_is_c1_across_the_patch_edge():
    u = np.array([0.6, -0.8, 0.0])
    e_dot = (0.2, 0.5, -1.0)
    inside, outside = core((NU - 1e-11) * u, e_dot), core((NU + 1e-11) * u, e_dot)
    np.testing.assert_allclose(inside[0], outside[0], rtol=0, atol=1e-8)
    np.testing.assert_allclose(inside[1], outside[1], rtol=0, atol=1e-6)


# --- phi, the companion of the dynamic variable (eq. 8, 52) ----------------------------------------------
def test_phi_reference_values():
    """phi(0.05) = 0.448145, phi'(0.05) = 4.51870; the patch of eps = 0.05: c1 = 11.18500, c3 = -888.840."""
    p, dp = phi(0.05)
    assert p == pytest.approx(0.448145, abs=5e-7)
    assert dp == pytest.approx(4.51870, abs=5e-6)
    c1, c3 = sliding.phi_cubic_coefficients(0.05)
    assert c1 == pytest.approx(11.18500, abs=5e-6)
    assert c3 == pytest.approx(-888.840, abs=5e-4)
    assert sliding.phi_cubic_coefficients(0.0) == (0.0, 0.0)


@pytest.mark.parametrize("y", [-3.0, -0.7, -0.051, 0.02, 0.3, 2.5, 40.0])
def test_phi_is_sgn_over_d1_prime_and_its_slope_the_derivative(y):
    p, dp = phi(y)
    assert p == pytest.approx(math.copysign(1.0, y) / d1_prime(y), rel=1e-14)
    assert p == pytest.approx(math.copysign(2.0 * math.sqrt(math.atan(abs(y))) * (1 + y * y), y), rel=1e-15)
    h = 1e-7 * max(1.0, abs(y))
    assert dp == pytest.approx((phi(y + h)[0] - phi(y - h)[0]) / (2 * h), rel=1e-6)
    assert phi(-y) == pytest.approx((-p, dp), rel=1e-15)  # odd, even slope


def test_phi_at_zero():
    p, dp = phi(0.0)
    assert p == 0.0 and math.isinf(dp)  # the exact phi' is singular at 0
    c1, _ = sliding.phi_cubic_coefficients(0.05)
    assert phi(0.0, 0.05) == (0.0, pytest.approx(c1, rel=1e-15))


@pytest.mark.parametrize("y", [-0.3, -0.049, -0.01, 0.013, 0.04, 0.06, 1.0])
def test_regularised_phi_inside_and_outside_the_patch(y):
    eps = 0.05
    c1, c3 = sliding.phi_cubic_coefficients(eps)
    p, dp = phi(y, eps)
    if abs(y) < eps:
        assert p == pytest.approx(c1 * y + c3 * y**3, rel=1e-15)
        assert dp == pytest.approx(c1 + 3 * c3 * y * y, rel=1e-15)
    else:
        assert (p, dp) == phi(y)
    h = 1e-7
    assert dp == pytest.approx((phi(y + h, eps)[0] - phi(y - h, eps)[0]) / (2 * h), rel=1e-6)


def test_regularised_phi_is_c1_at_eps_odd_and_increasing():
    eps = 0.05
    c1, c3 = sliding.phi_cubic_coefficients(eps)
    p, dp = phi(eps)  # the cubic meets the exact function with value and slope
    assert c1 * eps + c3 * eps**3 == pytest.approx(p, rel=1e-14)
    assert c1 + 3 * c3 * eps**2 == pytest.approx(dp, rel=1e-14)
    for side in (1.0, -1.0):
        p_in, dp_in = phi(side * (eps - 1e-10), eps)
        p_out, dp_out = phi(side * (eps + 1e-10), eps)
        assert p_in == pytest.approx(p_out, abs=1e-8)
        assert dp_in == pytest.approx(dp_out, abs=1e-6)
    for y in np.linspace(0.0, 0.2, 21):
        (p, dp), (q, dq) = phi(y, eps), phi(-y, eps)
        assert p == -q and dp == dq and dp > 0.0


def test_phi_times_dphi_and_its_one_sided_limits():
    for y in (-1.5, -0.2, 0.1, 2.0):
        p, dp = phi(y)
        assert num(sliding.phi_times_dphi(y)) == pytest.approx(p * dp, rel=1e-14)
    # 2 sgn(y) (1 + y^2)(1 + 4|y| arctan|y|) -> +-2 as y -> 0+-, and 0 at 0 (where phi phi' is 0 inf)
    assert num(sliding.phi_times_dphi(1e-12)) == pytest.approx(2.0, rel=1e-12)
    assert num(sliding.phi_times_dphi(-1e-12)) == pytest.approx(-2.0, rel=1e-12)
    assert num(sliding.phi_times_dphi(0.0)) == 0.0


@pytest.mark.parametrize("eps", [0.0, 0.05])
def test_phi_inverse_round_trip(eps):
    c1, c3 = sliding.phi_cubic_coefficients(eps)
    for y in (-30.0, -4.0, -0.5, -0.03, 0.0, 0.001, 0.07, 1.3, 12.0):
        v = phi(y, eps)[0]
        with numpy_errors():
            y_back = num(sliding.phi_inverse(v, eps, c1, c3))
        assert y_back == pytest.approx(y, rel=1e-14, abs=1e-15)


def test_on_manifold_dynamics_settle_in_d1_over_iota():
    """y_dot = -iota phi(y) (exact phi) makes d/dt d1(y) = -iota sgn(y): y(t) = tan((d1(y0) - iota t)^2)."""
    iota, y0, h = 1.0, 2.0, 5e-4
    f = lambda y: -iota * phi(y)[0]
    y, t = y0, 0.0
    for _ in range(int(0.6 * d1(y0) / iota / h)):  # RK4 on the smooth part of the trajectory
        k1 = f(y)
        k2 = f(y + 0.5 * h * k1)
        k3 = f(y + 0.5 * h * k2)
        k4 = f(y + h * k3)
        y += h / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
        t += h
    assert y == pytest.approx(math.tan((d1(y0) - iota * t) ** 2), rel=1e-8)


# --- the reaching law (eq. 27, 68) -----------------------------------------------------------------------
def test_reaching_coefficient_hand_values():
    lam1, lam2, nu0 = 0.01, 0.85, 0.01
    # |rho| = 5: (L1/4) 25 + L2 2^(-3/4) 5^(-1/2)
    got = num(sliding.reaching_coefficient((3.0, 0.0, -4.0), lam1, lam2, nu0))
    assert got == pytest.approx(0.0025 * 25.0 + 0.85 * 2**-0.75 / math.sqrt(5.0), rel=1e-15)
    # |rho| = 0.005 < nu0: theta = 12.5 - 25000 * 0.005^2
    got = num(sliding.reaching_coefficient((0.0, 0.003, 0.004), lam1, lam2, nu0))
    assert got == pytest.approx(0.0025 * 0.005**2 + 0.85 * 2**-0.75 * (12.5 - 25000.0 * 0.005**2), rel=1e-14)
    assert num(sliding.reaching_coefficient((0.0, 0.0, 0.0), lam1, lam2, nu0)) == pytest.approx(
        0.85 * 2**-0.75 * 12.5, rel=1e-15
    )


def test_reaching_theta_is_the_corrected_power_and_c1_at_nu0():
    """With L1 = 0 the coefficient is L2 2^(-3/4) theta(|rho|); theta |rho|^2 = |rho|^(3/2) above nu0."""
    nu0 = 0.01
    theta = lambda r: num(sliding.reaching_coefficient((r, 0.0, 0.0), 0.0, 2**0.75, nu0))
    for r in (0.02, 1.0, 25.0):
        assert theta(r) * r * r == pytest.approx(r**1.5, rel=1e-14)
    assert theta(nu0 - 1e-9) == pytest.approx(theta(nu0 + 1e-9), abs=1e-6)
    h = 1e-7
    slope = lambda r: (theta(r + h) - theta(r - h)) / (2 * h)
    assert slope(nu0 - 1e-5) == pytest.approx(-500.0, rel=2e-3)
    assert slope(nu0 + 1e-5) == pytest.approx(-500.0, rel=2e-3)


# --- the dual-layer adaptation (eq. 20-22, 61-63) ----------------------------------------------------------
def dual(gain, sigma, chi, h=1e-3, sigma0=0.5, gamma=800.0, chi0=0.01, gain_max=20.0, sigma_max=1000.0):
    g, s = sliding.dual_layer_step(float(gain), float(sigma), float(chi), h, sigma0, gamma, chi0, gain_max, sigma_max)
    return num(g), num(s)


def test_dual_layer_one_step_by_hand():
    h, sigma0, gamma = 1e-3, 0.5, 800.0
    g, s = dual(2.0, 1.0, 0.5)
    assert g == pytest.approx(2.0 - h * (sigma0 + 1.0) * (0.5**3 + 0.5**0.5), rel=1e-15)
    assert s == pytest.approx(1.0 + h * gamma * (0.5**4 + 0.5**1.5), rel=1e-15)
    g, s = dual(2.0, 1.0, -0.25)  # chi < 0: the gain grows
    assert g == pytest.approx(2.0 + h * (sigma0 + 1.0) * (0.25**3 + 0.25**0.5), rel=1e-15)
    assert s == pytest.approx(1.0 + h * gamma * (0.25**4 + 0.25**1.5), rel=1e-15)
    assert dual(2.0, 1.0, 0.0) == (2.0, 1.0)


def test_dual_layer_gain_and_sigma_use_sigma_at_the_start_of_the_step():
    # a large sigma increase in this step does not enter this step's gain update
    h, chi = 0.01, 0.4
    g, s = dual(5.0, 2.0, chi, h=h, gamma=1e4)
    assert s > 10.0
    assert g == pytest.approx(5.0 - h * (0.5 + 2.0) * (chi**3 + chi**0.5), rel=1e-15)


def test_dual_layer_overshoot_free_dead_band_and_projections():
    # a huge step is cut at |chi|: the gain lands exactly on chi = 0 instead of jumping past it
    assert dual(5.0, 900.0, 0.2, h=1.0)[0] == pytest.approx(4.8, rel=1e-15)
    assert dual(5.0, 900.0, -0.3, h=1.0)[0] == pytest.approx(5.3, rel=1e-15)
    # dead band: sigma unchanged for |chi| <= chi0, the gain still moves
    g, s = dual(3.0, 7.0, 0.005)
    assert s == 7.0 and g < 3.0
    g, s = dual(3.0, 7.0, -0.01)
    assert s == 7.0 and g > 3.0
    # projections: gain in [0, gain_max], sigma in [0, sigma_max]
    assert dual(0.001, 999.9, 0.5, h=1.0) == (0.0, 1000.0)
    assert dual(19.9, 999.9, -0.5, h=1.0) == (20.0, 1000.0)


# --- fixed-time settling (Lemma 1) -------------------------------------------------------------------------
def time_to_reach(x0: np.ndarray, a: float, b: float, p: float, q: float, h: float, x_tol: float) -> np.ndarray:
    """RK4 on x_dot = -a sig(x)^p - b sig(x)^q; the first time |x| <= x_tol (interpolated in the step).

    (Fixed-step RK4 loses accuracy near 0 for q = 1/2, a stiff tail, so the run stops at x_tol; the closed
    form is compared on the same interval, T(x0) - T(x_tol).)
    """
    sig = lambda x, k: np.sign(x) * np.abs(x) ** k
    f = lambda x: -a * sig(x, p) - b * sig(x, q)
    x = np.array(x0, dtype=float)
    t = 0.0
    T = np.full(x.shape, np.nan)
    while np.isnan(T).any():
        k1 = f(x)
        k2 = f(x + 0.5 * h * k1)
        k3 = f(x + 0.5 * h * k2)
        k4 = f(x + h * k3)
        xn = x + h / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
        hit = np.isnan(T) & (np.abs(xn) <= x_tol)
        ax, axn = np.abs(x[hit]), np.abs(xn[hit])
        T[hit] = t + h * (ax - x_tol) / (ax - axn)
        x = np.where(np.isnan(T), xn, x_tol)
        t += h
    return T


def test_fixed_time_settling_numerical_vs_closed_form():
    a, b, p, q = 2.0, 3.0, 1.5, 0.5
    x0 = np.array([0.1, -1.0, 10.0, 300.0])
    x_tol = 1e-4
    T_num = time_to_reach(x0, a, b, p, q, h=5e-4, x_tol=x_tol)
    T_closed = np.array([sliding.settling_time_fixed_time(x, a, b, p, q) for x in x0])
    T_tail = sliding.settling_time_fixed_time(x_tol, a, b, p, q)  # about 2 sqrt(x_tol) / 3 = 6.7e-3 s
    np.testing.assert_allclose(T_num, T_closed - T_tail, rtol=5e-5)
    # the fixed-time property: T grows with |x0| but stays below T_inf and below Lemma 1's bound
    T_inf = sliding.settling_time_fixed_time(math.inf, a, b, p, q)
    assert np.all(np.diff(T_closed[[0, 2, 3]]) > 0.0) and T_closed.max() < T_inf
    assert T_inf < 1.0 / (a * (p - 1.0)) + 1.0 / (b * (1.0 - q))
    assert sliding.settling_time_fixed_time(1e12, a, b, p, q) == pytest.approx(T_inf, rel=1e-5)
    assert sliding.settling_time_fixed_time(0.0, a, b, p, q) == 0.0


def test_fixed_time_settling_special_closed_form():
    """p = 2, q = 1/2, a = b = 1: k = 3, T_inf = (1 / 0.5)(pi / 3) / sin(pi / 3) = 4 pi / (3 sqrt 3)."""
    T_inf = sliding.settling_time_fixed_time(math.inf, 1.0, 1.0, 2.0, 0.5)
    assert T_inf == pytest.approx(4.0 * math.pi / (3.0 * math.sqrt(3.0)), rel=1e-12)
    # x0 = 1: int_0^1 dx / (x^2 + sqrt x) with u = sqrt x is 2 int_0^1 du / (u^3 + 1) = 2 (ln 2 / 3 + pi / (3 sqrt 3))
    want = 2.0 * (math.log(2.0) / 3.0 + math.pi / (3.0 * math.sqrt(3.0)))
    assert sliding.settling_time_fixed_time(1.0, 1.0, 1.0, 2.0, 0.5) == pytest.approx(want, rel=1e-12)
    assert sliding.settling_time_fixed_time(-1.0, 1.0, 1.0, 2.0, 0.5) == pytest.approx(want, rel=1e-12)
    for bad in ((1.0, 1.0, 0.9, 0.5), (0.0, 1.0, 2.0, 0.5), (1.0, 1.0, 2.0, 1.0)):
        with pytest.raises(ValueError):
            sliding.settling_time_fixed_time(1.0, *bad)
