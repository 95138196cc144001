"""Tests of the shared sliding-mode math (components/sliding.py) and the barrier table of spec §1.5.

Every expected value is hand-computed (formula written out in the test), taken from the spec tables,
an analytic solution, or a central finite difference.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from quadfleet.components import avoidance, sliding

RNG = np.random.default_rng(20240607)


def central_jacobian(f, x: np.ndarray, step: float = 1e-6) -> np.ndarray:
    """∂f/∂x by central differences for f: (3,) -> (3,); returns (3, 3) with [i, k] = ∂f_i/∂x_k."""
    J = np.empty((3, 3))
    for k in range(3):
        dx = np.zeros(3)
        dx[k] = step
        J[:, k] = (f(x + dx) - f(x - dx)) / (2.0 * step)
    return J


# --- B-hat of eq. (5): the magnitude table of spec §1.5 ---------------------------------------------------
@pytest.mark.parametrize(
    "d, expected",
    [(2.4, 0.181), (2.2, 1.30), (2.0, 6.72), (1.8, 49.6), (1.7, 205.0), (1.6, 1982.0), (1.55, 1.74e4), (1.52, 2.86e5)],
)
def test_barrier_table_obstacle_band(d, expected):
    """B̂1(d; 1.5, 2.5) against the table (3 significant digits)."""
    assert avoidance.barrier(np.array(d), 1.5, 2.5) == pytest.approx(expected, rel=5e-3)


@pytest.mark.parametrize(
    "d, expected, half_unit",
    [
        (2.4, 0.0007, 5e-5),
        (2.2, 0.004, 5e-4),
        (2.0, 0.020, 5e-4),
        (1.8, 0.134, 5e-4),
        (1.7, 0.52, 5e-3),
        (1.6, 4.76, 5e-3),
        (1.55, 40.4, 5e-2),
        (1.52, 652.0, 0.5),
    ],
)
def test_barrier_force_row(d, expected, half_unit):
    """f·B̂1·d with f = 0.0015 against the second row of the table (to the printed digits)."""
    assert 0.0015 * avoidance.barrier(np.array(d), 1.5, 2.5) * d == pytest.approx(expected, abs=half_unit)


def test_barrier_hand_values_and_derivative():
    # B̂(2; 1.5, 2.5) = 4 (6.25 − 2.25)(6.25 − 4)/(4 − 2.25)³ = 36/5.359375
    assert avoidance.barrier(np.array(2.0), 1.5, 2.5) == pytest.approx(36.0 / 5.359375, rel=1e-14)
    # B̂'(2) = −8·2·4·(18.75 − 2.25 − 8)/1.75⁴ = −544/9.37890625
    assert avoidance.barrier_derivative(np.array(2.0), 1.5, 2.5) == pytest.approx(-544.0 / 9.37890625, rel=1e-14)
    d = np.linspace(1.55, 2.45, 19)
    fd = (avoidance.barrier(d + 1e-7, 1.5, 2.5) - avoidance.barrier(d - 1e-7, 1.5, 2.5)) / 2e-7
    np.testing.assert_allclose(avoidance.barrier_derivative(d, 1.5, 2.5), fd, rtol=1e-6)
    # outside the band: zero
    assert avoidance.barrier(np.array([1.4, 2.5, 3.0]), 1.5, 2.5).tolist() == [0.0, 0.0, 0.0]


# --- sig, d1, phi ------------------------------------------------------------------------------------------
def test_sig():
    x = np.array([-8.0, -1.0, 0.0, 0.25, 4.0])
    np.testing.assert_allclose(sliding.sig(x, 0.5), [-math.sqrt(8.0), -1.0, 0.0, 0.5, 2.0])
    np.testing.assert_allclose(sliding.sig(x, 3.0), x**3)


def test_d1_values_oddness_and_derivative():
    y = np.array([-2.0, -0.3, 0.05, 1.0, 7.0])
    np.testing.assert_allclose(sliding.d1(y), np.sign(y) * np.sqrt(np.arctan(np.abs(y))))
    assert sliding.d1(np.array(1.0)) == pytest.approx(math.sqrt(math.pi / 4.0))
    assert sliding.d1(np.array(1e12)) == pytest.approx(math.sqrt(math.pi / 2.0), rel=1e-6)  # sup |d1|
    np.testing.assert_allclose(sliding.d1(-y), -sliding.d1(y))
    # d1'(1) = 1/(2 √(π/4) · 2)
    assert sliding.d1_prime(np.array(1.0)) == pytest.approx(1.0 / (4.0 * math.sqrt(math.pi / 4.0)))
    fd = (sliding.d1(y + 1e-7) - sliding.d1(y - 1e-7)) / 2e-7
    np.testing.assert_allclose(sliding.d1_prime(y), fd, rtol=1e-6)
    assert np.isinf(sliding.d1_prime(np.array(0.0)))


def test_phi_reference_values_of_spec():
    """φ(0.05) = 0.448145, φ'(0.05) = 4.51870, c1 = 11.18500, c3 = −888.840 (spec §2.4)."""
    p, dp = sliding.phi(np.array(0.05), 0.0)
    assert float(p) == pytest.approx(0.448145, abs=5e-7)
    assert float(dp) == pytest.approx(4.51870, abs=5e-6)
    c1, c3 = sliding.phi_cubic_coefficients(0.05)
    assert c1 == pytest.approx(11.18500, abs=5e-6)
    assert c3 == pytest.approx(-888.840, abs=5e-4)


def test_phi_is_sign_over_d1_prime_and_derivative_matches_finite_differences():
    y = np.array([-3.0, -0.7, -0.051, 0.02, 0.3, 2.5])
    p, dp = sliding.phi(y, 0.0)
    np.testing.assert_allclose(p, np.sign(y) / sliding.d1_prime(y), rtol=1e-14)
    fd = (sliding.phi(y + 1e-7, 0.0)[0] - sliding.phi(y - 1e-7, 0.0)[0]) / 2e-7
    np.testing.assert_allclose(dp, fd, rtol=1e-6)
    # regularised: the same derivative check inside and outside the patch
    yr = np.array([-0.3, -0.049, -0.01, 0.0, 0.013, 0.04, 0.06, 1.0])
    pr, dpr = sliding.phi(yr, 0.05)
    fdr = (sliding.phi(yr + 1e-7, 0.05)[0] - sliding.phi(yr - 1e-7, 0.05)[0]) / 2e-7
    np.testing.assert_allclose(dpr, fdr, rtol=1e-6)
    c1, c3 = sliding.phi_cubic_coefficients(0.05)
    inside = np.abs(yr) < 0.05
    np.testing.assert_allclose(pr[inside], c1 * yr[inside] + c3 * yr[inside] ** 3)
    np.testing.assert_allclose(pr[~inside], sliding.phi(yr[~inside], 0.0)[0])
    assert float(dpr[yr == 0.0][0]) == pytest.approx(c1)


def test_regularised_phi_is_c1_at_the_patch_edge_and_odd():
    eps = 0.05
    for side in (1.0, -1.0):
        y_in, y_out = side * (eps - 1e-10), side * (eps + 1e-10)
        p_in, dp_in = sliding.phi(np.array(y_in), eps)
        p_out, dp_out = sliding.phi(np.array(y_out), eps)
        assert float(p_in) == pytest.approx(float(p_out), abs=1e-8)
        assert float(dp_in) == pytest.approx(float(dp_out), abs=1e-6)
    y = np.linspace(-0.2, 0.2, 41)
    p, dp = sliding.phi(y, eps)
    np.testing.assert_allclose(sliding.phi(-y, eps)[0], -p)
    np.testing.assert_allclose(sliding.phi(-y, eps)[1], dp)
    assert np.all(dp > 0.0)  # increasing (φ_ε is increasing on the patch)


def test_phi_times_dphi_and_its_one_sided_limits():
    y = np.array([-1.5, -0.2, 0.1, 2.0])
    p, dp = sliding.phi(y, 0.0)
    np.testing.assert_allclose(sliding.phi_times_dphi(y), p * dp, rtol=1e-14)
    # 2 sgn(y)(1 + y²)(1 + 4|y| arctan|y|) -> ±2 as y -> 0±, and 0 at 0
    np.testing.assert_allclose(sliding.phi_times_dphi(np.array([1e-12, -1e-12, 0.0])), [2.0, -2.0, 0.0])


def test_phi_inverse_round_trip():
    y = np.array([-4.0, -0.5, -0.03, 0.0, 0.001, 0.07, 1.3])
    for eps in (0.0, 0.05):
        np.testing.assert_allclose(sliding.phi_inverse(sliding.phi(y, eps)[0], eps), y, atol=1e-12)


def test_on_manifold_y_dynamics_settle_in_d1_over_iota():
    """ẏ = −ι1 φ(y) (exact φ) gives d/dt d1(y) = −ι1 sgn(y): y(t) = tan((d1(y0) − ι1 t)²) (spec §2.4)."""
    iota, y0, h = 1.0, 2.0, 1e-4
    T = float(sliding.d1(np.array(y0))) / iota
    y = np.array([y0, -y0])
    t = 0.0
    while t < 0.6 * T - 1e-12:  # RK4 on the smooth part of the trajectory
        k1 = -iota * sliding.phi(y, 0.0)[0]
        k2 = -iota * sliding.phi(y + 0.5 * h * k1, 0.0)[0]
        k3 = -iota * sliding.phi(y + 0.5 * h * k2, 0.0)[0]
        k4 = -iota * sliding.phi(y + h * k3, 0.0)[0]
        y = y + h / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
        t += h
    exact = math.tan((float(sliding.d1(np.array(y0))) - iota * t) ** 2)
    np.testing.assert_allclose(y, [exact, -exact], rtol=1e-8)


# --- g_nu, Jacobians, fixed-time core ------------------------------------------------------------------
def test_g_nu_values_inside_and_outside_the_patch():
    nu = 0.01
    e = np.array([[3.0, 0.0, 4.0], [0.003, 0.004, 0.0], [0.0, 0.0, 0.0]])
    g = sliding.g_nu(e, nu)
    np.testing.assert_allclose(g[0], e[0] / math.sqrt(5.0))
    # ‖e‖ = 0.005 < ν: e ((5/4) ν^(−1/2) − (1/4) ν^(−5/2) ‖e‖²) = e (12.5 − 2500·0.25·... )
    coef = 1.25 * nu**-0.5 - 0.25 * nu**-2.5 * 0.005**2
    np.testing.assert_allclose(g[1], e[1] * coef)
    assert np.all(g[2] == 0.0)


def test_g_nu_patch_is_c1_at_nu():
    nu = 0.01
    u = np.array([0.6, -0.8, 0.0])
    e_in, e_out = (nu - 1e-11) * u, (nu + 1e-11) * u
    np.testing.assert_allclose(sliding.g_nu(e_in[None], nu), sliding.g_nu(e_out[None], nu), atol=1e-8)
    np.testing.assert_allclose(sliding.jacobian_g_nu(e_in[None], nu), sliding.jacobian_g_nu(e_out[None], nu), atol=1e-6)


@pytest.mark.parametrize("scale", [0.004, 0.0099, 0.0101, 0.3, 7.0])
def test_jacobians_match_finite_differences(scale):
    nu = 0.01
    e = RNG.normal(size=3)
    e *= scale / np.linalg.norm(e)
    J = sliding.jacobian_g_nu(e[None], nu)[0]
    fd = central_jacobian(lambda x: sliding.g_nu(x[None], nu)[0], e, step=1e-4 * scale)
    np.testing.assert_allclose(J, fd, rtol=1e-6, atol=1e-6 * np.abs(J).max())
    J1 = sliding.jacobian_e_norm_e(e[None])[0]
    fd1 = central_jacobian(lambda x: x * np.linalg.norm(x), e, step=1e-4 * scale)
    np.testing.assert_allclose(J1, fd1, rtol=1e-6, atol=1e-8)


def test_jacobian_e_norm_e_at_zero_and_closed_form():
    assert np.all(sliding.jacobian_e_norm_e(np.zeros((1, 3))) == 0.0)
    e = np.array([[1.0, 2.0, 2.0]])  # ‖e‖ = 3
    np.testing.assert_allclose(sliding.jacobian_e_norm_e(e)[0], 3.0 * np.eye(3) + np.outer(e[0], e[0]) / 3.0)


def test_fixed_time_core_equals_jacobian_products():
    k1, k2, nu = 0.05, 1.0, 0.01
    e = RNG.normal(size=(8, 3)) * np.array([[1e-3], [5e-3], [0.02], [1.0], [10.0], [0.0], [0.009], [0.011]])
    e_dot = RNG.normal(size=(8, 3))
    core, rate = sliding.fixed_time_core(e, e_dot, k1, k2, nu)
    norms = np.linalg.norm(e, axis=1)[:, None]
    np.testing.assert_allclose(core, k1 * e * norms + k2 * sliding.g_nu(e, nu), rtol=1e-13, atol=1e-15)
    J = k1 * sliding.jacobian_e_norm_e(e) + k2 * sliding.jacobian_g_nu(e, nu)
    np.testing.assert_allclose(rate, np.einsum("nij,nj->ni", J, e_dot), rtol=1e-12, atol=1e-12)


def test_fixed_time_core_rate_is_the_time_derivative():
    """β1 = d/dt [k1 e‖e‖ + k2 g_ν(e)] along e(t) = e0 + ė t (central differences in t)."""
    k1, k2, nu = 0.05, 1.0, 0.01
    e0 = np.array([[0.5, -1.0, 2.0], [0.004, 0.002, -0.003]])
    ed = np.array([[0.3, 0.1, -0.2], [0.01, -0.02, 0.005]])
    dt = 1e-6
    fd = (
        sliding.fixed_time_core(e0 + dt * ed, ed, k1, k2, nu)[0]
        - sliding.fixed_time_core(e0 - dt * ed, ed, k1, k2, nu)[0]
    ) / (2 * dt)
    np.testing.assert_allclose(sliding.fixed_time_core(e0, ed, k1, k2, nu)[1], fd, rtol=1e-6, atol=1e-9)


# --- theta and the reaching term ---------------------------------------------------------------------
def test_theta_patch_continuity_of_value_and_slope():
    nu0 = 0.01
    lo, hi = nu0 - 1e-9, nu0 + 1e-9
    assert float(sliding.theta(np.array(lo), nu0)) == pytest.approx(float(sliding.theta(np.array(hi), nu0)), abs=1e-6)
    h = 1e-7
    slope = lambda r: (sliding.theta(np.array(r + h), nu0) - sliding.theta(np.array(r - h), nu0)) / (2 * h)
    # slope of r^(−1/2) at ν0 is −½ ν0^(−3/2) = −500; of the patch −½ ν0^(−5/2) ν0 = −500
    assert float(slope(nu0 - 1e-5)) == pytest.approx(-500.0, rel=2e-3)
    assert float(slope(nu0 + 1e-5)) == pytest.approx(-500.0, rel=2e-3)
    r = np.array([0.02, 1.0, 25.0])
    np.testing.assert_allclose(sliding.theta(r, nu0), r**-0.5)
    np.testing.assert_allclose(sliding.theta(r, nu0) * r**2, r**1.5)  # the corrected Θ = ‖ρ‖^(3/2)
    assert float(sliding.theta(np.array(0.0), nu0)) == pytest.approx(1.25 * nu0**-0.5)


def test_reaching_term_hand_values():
    lam1, lam2, nu0 = 0.01, 0.85, 0.01
    rho = np.array([[3.0, 0.0, -4.0], [0.0, 0.003, 0.004]])
    gain = np.array([2.0, 0.5])
    out = sliding.reaching_term(rho, gain, lam1, lam2, nu0)
    # row 0: ‖ρ‖ = 5: 2 sgn(ρ) + 0.0025·25 ρ + 0.85 · 2^(−3/4) · 5^(−1/2) ρ
    want0 = 2.0 * np.array([1.0, 0.0, -1.0]) + (0.0025 * 25.0 + 0.85 * 2**-0.75 / math.sqrt(5.0)) * rho[0]
    # row 1: ‖ρ‖ = 0.005 < ν0: θ = 1.25·10 − 0.25·10^5·2.5e−5
    th = 1.25 * 0.01**-0.5 - 0.25 * 0.01**-2.5 * 0.005**2
    want1 = 0.5 * np.array([0.0, 1.0, 1.0]) + (0.0025 * 0.005**2 + 0.85 * 2**-0.75 * th) * rho[1]
    np.testing.assert_allclose(out, [want0, want1], rtol=1e-14)


# --- dual-layer adaptation -----------------------------------------------------------------------------
def test_dual_layer_one_step_by_hand():
    gain, sigma = np.array([2.0, 2.0]), np.array([1.0, 1.0])
    chi = np.array([0.5, -0.25])
    h, sigma0, gamma, chi0 = 1e-3, 0.5, 800.0, 0.01
    g, s = sliding.dual_layer_step(gain, sigma, chi, h, sigma0, gamma, chi0, 20.0, 1000.0)
    step0 = h * (sigma0 + 1.0) * (0.5**3 + 0.5**0.5)
    step1 = h * (sigma0 + 1.0) * (0.25**3 + 0.25**0.5)
    np.testing.assert_allclose(g, [2.0 - step0, 2.0 + step1], rtol=1e-14)
    np.testing.assert_allclose(
        s, [1.0 + h * gamma * (0.5**4 + 0.5**1.5), 1.0 + h * gamma * (0.25**4 + 0.25**1.5)], rtol=1e-14
    )


def test_dual_layer_overshoot_free_dead_band_and_projections():
    # a huge step is cut at |χ|: the gain lands exactly on χ = 0 instead of jumping past it
    g, _ = sliding.dual_layer_step(
        np.array([5.0, 5.0]), np.array([900.0, 900.0]), np.array([0.2, -0.3]), 1.0, 0.5, 800.0, 0.01, 20.0, 1000.0
    )
    np.testing.assert_allclose(g, [4.8, 5.3])
    # dead-band: σ unchanged for |χ| ≤ χ0, the gain still moves
    g, s = sliding.dual_layer_step(
        np.array([3.0]), np.array([7.0]), np.array([0.005]), 1e-3, 0.5, 800.0, 0.01, 20.0, 1000.0
    )
    assert s[0] == 7.0 and g[0] < 3.0
    # projections: gain ∈ [0, gain_max], σ ∈ [0, σ_max]
    g, s = sliding.dual_layer_step(
        np.array([0.001, 19.9]), np.array([999.9, 999.9]), np.array([0.5, -0.5]), 1.0, 0.5, 800.0, 0.01, 20.0, 1000.0
    )
    np.testing.assert_allclose(g, [0.0, 20.0])
    np.testing.assert_allclose(s, [1000.0, 1000.0])


# --- fixed-time settling (Lemma 1, spec §4.3 item 17) -------------------------------------------------
def _time_to_reach(x0: np.ndarray, a: float, b: float, p: float, q: float, h: float, x_tol: float) -> np.ndarray:
    """RK4 on ẋ = −a sig(x)^p − b sig(x)^q; first time |x| ≤ x_tol (linear interpolation in the step).

    (Fixed-step RK4 stalls at |x| ~ 1e-10 for q = 1/2 (stiff tail), so the run stops at x_tol; the
    closed form is compared on the same interval, T(x0) − T(x_tol).)
    """
    f = lambda x: -a * sliding.sig(x, p) - b * sliding.sig(x, q)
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
    x_tol = 1e-6
    T_num = _time_to_reach(x0, a, b, p, q, h=1e-4, x_tol=x_tol)
    T_closed = np.array([sliding.settling_time_fixed_time(x, a, b, p, q) for x in x0])
    T_tail = sliding.settling_time_fixed_time(x_tol, a, b, p, q)  # ≈ 2√x_tol/3 = 6.7e-4 s
    np.testing.assert_allclose(T_num, T_closed - T_tail, rtol=1e-4)
    # the fixed-time property: T grows with |x0| but stays below T∞ and the Lemma 1 bound
    T_inf = sliding.settling_time_fixed_time(math.inf, a, b, p, q)
    assert np.all(np.diff(T_closed[[0, 2, 3]]) > 0.0) and T_closed.max() < T_inf
    assert T_inf < 1.0 / (a * (p - 1.0)) + 1.0 / (b * (1.0 - q))
    assert sliding.settling_time_fixed_time(1e12, a, b, p, q) == pytest.approx(T_inf, rel=1e-5)


def test_fixed_time_settling_special_case_closed_form():
    """p = 2, q = 1/2, a = b = 1: k = 3, T∞ = (1/0.5)·(π/3)/sin(π/3) = 4π/(3√3)."""
    assert sliding.settling_time_fixed_time(math.inf, 1.0, 1.0, 2.0, 0.5) == pytest.approx(
        4.0 * math.pi / (3.0 * math.sqrt(3.0)), rel=1e-12
    )
    # x0 = 1: ∫_0^1 dx/(x² + √x) by the substitution u = √x: 2∫_0^1 du/(u³ + 1) = 2 (ln 2/3 + π/(3√3))
    assert sliding.settling_time_fixed_time(1.0, 1.0, 1.0, 2.0, 0.5) == pytest.approx(
        2.0 * (math.log(2.0) / 3.0 + math.pi / (3.0 * math.sqrt(3.0))), rel=1e-12
    )
    with pytest.raises(ValueError):
        sliding.settling_time_fixed_time(1.0, 1.0, 1.0, 0.9, 0.5)


@pytest.mark.parametrize("scales", [[0.5, 1.0, 3.0, 40.0], [1e-3, 5e-3, 9e-3, 0.0], [1e-3, 0.5, 0.0099, 0.0101]])
def test_fixed_time_core_all_outside_all_inside_and_mixed(scales):
    """The one-branch fast paths (every row outside / inside the patch) agree with the Jacobians."""
    k1, k2, nu = 0.05, 1.0, 0.01
    e = RNG.normal(size=(4, 3))
    e *= (np.array(scales) / np.linalg.norm(e, axis=1))[:, None]
    e_dot = RNG.normal(size=(4, 3))
    core, rate = sliding.fixed_time_core(e, e_dot, k1, k2, nu)
    np.testing.assert_allclose(core, k1 * e * np.linalg.norm(e, axis=1)[:, None] + k2 * sliding.g_nu(e, nu))
    J = k1 * sliding.jacobian_e_norm_e(e) + k2 * sliding.jacobian_g_nu(e, nu)
    np.testing.assert_allclose(rate, np.einsum("nij,nj->ni", J, e_dot), rtol=1e-12, atol=1e-12)
    with pytest.raises(ValueError):
        sliding.fixed_time_core(e, e_dot, k1, k2, 0.0)


def test_theta_mixed_rows_equal_rowwise_values():
    r = np.array([0.005, 0.02, 0.0, 0.01])
    np.testing.assert_allclose(sliding.theta(r, 0.01), [float(sliding.theta(np.array([x]), 0.01)[0]) for x in r])
