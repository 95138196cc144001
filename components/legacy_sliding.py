"""Shared sliding-mode math of the AFTNTSC loops (spec §2.2, §2.4, §2.6, §2.8, §4.3 item 17).

Pure, vectorised functions used by both the outer (position) and the inner (attitude) AFTNTSC loops:

* ``sig``                           sgn(x)|x|^a element-wise;
* ``g_nu``, ``jacobian_g_nu``       the C¹-patched e‖e‖^(−1/2) of the fixed-time surface and its Jacobian
                                    (spec §2.2: without the patch β1 is unbounded when e → 0 with ė ≠ 0);
* ``jacobian_e_norm_e``             J1(e) = ∂(e‖e‖)/∂e = ‖e‖I + eeᵀ/‖e‖;
* ``d1``, ``d1_prime``              the odd extension sgn(y)√(arctan|y|) of the paper's d1 (spec §2.4);
* ``phi``                           the odd companion φ = sgn(y)/d1'(y) and φ', optionally regularised by
                                    the odd cubic on |y| < ε (spec §2.4; the printed ι1/d1' is even, which
                                    makes y < 0 run away);
* ``theta``, ``reaching_term``      the reaching law with the corrected Θ = ‖ρ‖^(3/2) (§2.6, §4.3 item 9);
* ``fixed_time_core``               k1 e‖e‖ + k2 g_ν(e) and its time derivative without 3×3 matrices;
* ``phi_times_dphi``, ``phi_inverse``  the bounded on-manifold singular term and φ⁻¹ (y on the manifold);
* ``dual_layer_step``               one Euler step of the clean dual-layer gain adaptation (spec §2.8);
* ``settling_time_fixed_time``      closed-form settling time of ẋ = −a sig(x)^p − b sig(x)^q (Lemma 1,
                                    spec §4.3 item 17), used by the analytic fixed-time tests.

Vectors are on the last axis (…, 3); per-agent scalars are (N,). Every function is written for small N
(a handful of agents): direct ufunc reductions, one-branch fast paths of the patches, no
``np.linalg.norm`` / ``np.einsum`` / ``np.clip`` in the step path.
"""

from __future__ import annotations

import numpy as np

_TWO_POW_M34 = 2.0**-0.75
_add_reduce = np.add.reduce  # the ufunc methods directly: ``x.sum(-1)`` adds a Python wrapper per call
_max_reduce = np.maximum.reduce
_min_reduce = np.minimum.reduce


def sig(x: np.ndarray, a: float) -> np.ndarray:
    """sig(x)^a = sgn(x)|x|^a element-wise (spec legend)."""
    x = np.asarray(x, dtype=float)
    return np.sign(x) * np.abs(x) ** a


def _norm(e: np.ndarray) -> np.ndarray:
    """‖e‖ over the last axis (``np.add.reduce(e*e, -1)`` is the fastest form for a handful of rows)."""
    return np.sqrt(_add_reduce(e * e, -1))


def _patch_coefficient(r: np.ndarray, nu: float, r2: np.ndarray | None = None) -> np.ndarray:
    """c(r) = r^(−1/2) for r ≥ ν, (5/4)ν^(−1/2) − (1/4)ν^(−5/2) r² below (value and slope match at ν).

    This is both the scalar factor of g_ν (spec §2.2) and the corrected θ of the reaching law (spec §2.6).
    ``r2`` = r² if the caller has it. ν ≤ 0 gives the unpatched r^(−1/2).
    """
    if nu <= 0.0:
        return r**-0.5
    if r2 is None:
        r2 = r * r
    if _min_reduce(r, None) >= nu:  # all outside the patch (the two one-branch cases skip the where)
        return r**-0.5
    patch = (1.25 * nu**-0.5) - (0.25 * nu**-2.5) * r2
    if _max_reduce(r, None) < nu:  # all inside
        return patch
    return np.where(r >= nu, np.maximum(r, nu) ** -0.5, patch)


def g_nu(e: np.ndarray, nu: float) -> np.ndarray:
    """g_ν(e) = e‖e‖^(−1/2) for ‖e‖ ≥ ν, e((5/4)ν^(−1/2) − (1/4)ν^(−5/2)‖e‖²) below (spec §2.2).

    Shape (…, 3) -> (…, 3); ν > 0 (the C¹ polynomial patch removes the terminal-sliding singularity).
    """
    e = np.asarray(e, dtype=float)
    return _patch_coefficient(_norm(e), nu)[..., None] * e


def jacobian_g_nu(e: np.ndarray, nu: float) -> np.ndarray:
    """Jg(e) = ∂g_ν/∂e, shape (…, 3) -> (…, 3, 3) (spec §2.2).

    ‖e‖ ≥ ν: ‖e‖^(−1/2)(I − ½eeᵀ/‖e‖²);  ‖e‖ < ν: ((5/4)ν^(−1/2) − (1/4)ν^(−5/2)‖e‖²)I − ½ν^(−5/2)eeᵀ.
    """
    e = np.asarray(e, dtype=float)
    r = _norm(e)
    c = _patch_coefficient(r, nu)
    rs = np.maximum(r, nu)
    # coefficient of e e^T: -1/2 r^(-5/2) outside, -1/2 nu^(-5/2) on the patch (same expression at r = nu)
    w = -0.5 * rs**-2.5
    out = w[..., None, None] * (e[..., :, None] * e[..., None, :])
    out[..., 0, 0] += c
    out[..., 1, 1] += c
    out[..., 2, 2] += c
    return out


def jacobian_e_norm_e(e: np.ndarray) -> np.ndarray:
    """J1(e) = ∂(e‖e‖)/∂e = ‖e‖I + eeᵀ/‖e‖, shape (…, 3) -> (…, 3, 3); 0 at e = 0 (its limit)."""
    e = np.asarray(e, dtype=float)
    r = _norm(e)
    inv = np.where(r > 0.0, 1.0 / np.where(r > 0.0, r, 1.0), 0.0)
    out = inv[..., None, None] * (e[..., :, None] * e[..., None, :])
    out[..., 0, 0] += r
    out[..., 1, 1] += r
    out[..., 2, 2] += r
    return out


def fixed_time_core(e: np.ndarray, e_dot: np.ndarray, k1: float, k2: float, nu: float) -> tuple[np.ndarray, np.ndarray]:
    """(k1 e‖e‖ + k2 g_ν(e), [k1 J1(e) + k2 Jg(e)] ė): the surface core and its time derivative (spec §2.2).

    The outer loop's s0 = e_v + core(e_p) and β1 = rate(e_p, e_v). Written as a matrix-free product:
    [k1 J1 + k2 Jg] ė = (k1‖e‖ + k2 c) ė + (k1/‖e‖ + k2 w)(eᵀė) e with c the patch coefficient of g_ν and
    w = −½ max(‖e‖, ν)^(−5/2); equal to the product with :func:`jacobian_e_norm_e` and :func:`jacobian_g_nu`.
    Shapes (N, 3), (N, 3) -> (N, 3), (N, 3).
    """
    if nu <= 0.0:
        raise ValueError(f"fixed_time_core needs a patch radius nu > 0, got {nu}")
    r2 = _add_reduce(e * e, -1)
    r = np.sqrt(r2)
    # c: patch coefficient of g_ν; w2 = ½ k2 max(r, ν)^(−5/2) (the e eᵀ coefficient of k2 Jg, sign −)
    if _min_reduce(r, None) >= nu:  # every row outside the patch
        c = r**-0.5
        w2 = (0.5 * k2) * c / r2
        if nu >= 1e-300:  # then r >= 1e-300 on every row: max(r, 1e-300) below is r itself
            diag = (k1 * r + k2 * c)[..., None]
            radial = ((k1 / r - w2) * _add_reduce(e * e_dot, -1))[..., None]
            return diag * e, diag * e_dot + radial * e
    elif _max_reduce(r, None) < nu:  # every row inside (the converged formation)
        c = (1.25 * nu**-0.5) - (0.25 * nu**-2.5) * r2
        w2 = 0.5 * k2 * nu**-2.5
    else:
        rs = np.maximum(r, nu)
        inv_sqrt = rs**-0.5
        c = np.where(r >= nu, inv_sqrt, (1.25 * nu**-0.5) - (0.25 * nu**-2.5) * r2)
        w2 = (0.5 * k2) * inv_sqrt / (rs * rs)
    diag = (k1 * r + k2 * c)[..., None]
    proj = _add_reduce(e * e_dot, -1)
    # e = 0 implies proj = 0: any finite 1/r gives the limit 0 of the e e^T / r term
    radial = ((k1 / np.maximum(r, 1e-300) - w2) * proj)[..., None]
    return diag * e, diag * e_dot + radial * e


def d1(y: np.ndarray) -> np.ndarray:
    """Odd extension d1(y) = sgn(y)√(arctan|y|) of the paper's d1 (spec §2.4); sup|d1| = √(π/2)."""
    y = np.asarray(y, dtype=float)
    return np.sign(y) * np.sqrt(np.arctan(np.abs(y)))


def d1_prime(y: np.ndarray) -> np.ndarray:
    """d1'(y) = 1/(2√(arctan|y|)(1 + y²)), even and > 0, +inf at y = 0 (spec §2.4)."""
    y = np.asarray(y, dtype=float)
    with np.errstate(divide="ignore"):
        return 1.0 / (2.0 * np.sqrt(np.arctan(np.abs(y))) * (1.0 + y * y))


def _phi_exact(y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """φ = 2 sgn(y)√a(1 + y²) and φ' = (1 + 4|y|a)/√a with a = arctan|y| (φ'(0) = inf)."""
    ay = np.abs(y)
    a = np.arctan(ay)
    sa = np.sqrt(a)
    with np.errstate(divide="ignore"):
        dphi = (1.0 + 4.0 * ay * a) / sa
    return np.copysign(2.0 * sa * (1.0 + y * y), y), dphi


def phi_cubic_coefficients(eps: float) -> tuple[float, float]:
    """(c1, c3) of the odd cubic c1 y + c3 y³ matching φ and φ' at ε > 0 (spec §2.4)."""
    p, dp = _phi_exact(np.array(float(eps)))
    c3 = (float(dp) * eps - float(p)) / (2.0 * eps**3)
    return float(dp) - 3.0 * c3 * eps * eps, c3


def phi(y: np.ndarray, eps: float) -> tuple[np.ndarray, np.ndarray]:
    """(φ(y), φ'(y)): the odd companion φ = sgn(y)/d1'(y) and its derivative (spec §2.4).

    Exact: φ = 2 sgn(y)√(arctan|y|)(1 + y²), φ' = (1 + 4|y| arctan|y|)/√(arctan|y|). With ``eps > 0`` the
    function is replaced on |y| < eps by the odd cubic c1 y + c3 y³ with the same value and slope at eps
    (C¹, φ' finite everywhere, the y-dynamics exponential inside the patch); ``eps = 0`` gives the exact
    function (φ'(0) = inf).
    """
    y = np.asarray(y, dtype=float)
    if eps <= 0.0:
        return _phi_exact(y)
    c1, c3 = _cubic_cache(eps)
    ay = np.abs(y)
    y2 = y * y
    if _max_reduce(ay, None) < eps:  # the common case once y has converged: the cubic only
        return y * (c1 + c3 * y2), c1 + (3.0 * c3) * y2
    if _min_reduce(ay, None) >= eps:  # the transient: the exact branch only (same values as below)
        a = np.arctan(ay)
        sa = np.sqrt(a)
        return np.copysign(2.0 * sa * (1.0 + y2), y), (1.0 + 4.0 * ay * a) / sa
    inside = ay < eps
    ayc = np.maximum(ay, eps)  # exact branch evaluated off the singular point only
    a = np.arctan(ayc)
    sa = np.sqrt(a)
    p = np.where(inside, y * (c1 + c3 * y2), np.copysign(2.0 * sa * (1.0 + y2), y))
    dp = np.where(inside, c1 + 3.0 * c3 * y2, (1.0 + 4.0 * ayc * a) / sa)
    return p, dp


_CUBIC: dict[float, tuple[float, float]] = {}


def _cubic_cache(eps: float) -> tuple[float, float]:
    """Memoised :func:`phi_cubic_coefficients` (called every step with the same ε)."""
    c = _CUBIC.get(eps)
    if c is None:
        c = _CUBIC[eps] = phi_cubic_coefficients(eps)
    return c


def phi_times_dphi(y: np.ndarray) -> np.ndarray:
    """φ(y)φ'(y) = 2 sgn(y)(1 + y²)(1 + 4|y| arctan|y|) for the exact φ: bounded, → ±2 at 0± (spec §2.7).

    The on-manifold value of the singular term is ι1 φ' ẏ = −ι1² φ φ' (because ẏ = −ι1 φ there); this
    product form avoids the 0·inf of φ(0)φ'(0).
    """
    y = np.asarray(y, dtype=float)
    ay = np.abs(y)
    return np.copysign(2.0 * (1.0 + y * y) * (1.0 + 4.0 * ay * np.arctan(ay)), y) * (y != 0.0)


def phi_inverse(v: np.ndarray, eps: float, iterations: int = 200) -> np.ndarray:
    """The y with φ(y) = v (φ of :func:`phi`, odd and strictly increasing), by vectorised bisection.

    Used once at initialisation to start on the manifold (ρ(0) = 0 ⇔ φ(y0) = −(s0 − A)/ι1, spec §2.8).
    Bracket: φ(y) > y² for y ≥ 1, so the root lies in [0, max(1, √|v|)].
    """
    v = np.asarray(v, dtype=float)
    av = np.abs(v)
    lo = np.zeros_like(av)
    hi = np.maximum(1.0, np.sqrt(av))
    for _ in range(iterations):
        mid = 0.5 * (lo + hi)
        below = phi(mid, eps)[0] < av
        lo = np.where(below, mid, lo)
        hi = np.where(below, hi, mid)
    return np.copysign(0.5 * (lo + hi), v) * (v != 0.0)


def theta(r: np.ndarray, nu0: float) -> np.ndarray:
    """Corrected θ(r) = Θ/r² = r^(−1/2) for r ≥ ν0, (5/4)ν0^(−1/2) − (1/4)ν0^(−5/2) r² below (spec §2.6)."""
    return _patch_coefficient(np.asarray(r, dtype=float), nu0)


def reaching_term(rho: np.ndarray, gain: np.ndarray, lam1: float, lam2: float, nu0: float) -> np.ndarray:
    """gain·sgn(ρ) + (Λ1/4)‖ρ‖²ρ + Λ2 2^(−3/4) θ(‖ρ‖) ρ, shape (N, 3) with gain (N,) (spec §2.6).

    The commanded reaching law is ρ̇_des = −reaching_term(ρ, …).
    """
    return np.asarray(gain)[..., None] * np.sign(rho) + reaching_smooth(rho, lam1, lam2, nu0)


def reaching_smooth(rho: np.ndarray, lam1: float, lam2: float, nu0: float) -> np.ndarray:
    """The continuous part (Λ1/4)‖ρ‖²ρ + Λ2 2^(−3/4) θ(‖ρ‖) ρ of :func:`reaching_term` (spec §2.6)."""
    r2 = _add_reduce(rho * rho, -1)
    coef = (0.25 * lam1) * r2 + (lam2 * _TWO_POW_M34) * _patch_coefficient(np.sqrt(r2), nu0, r2)
    return coef[..., None] * rho


def dual_layer_step(
    gain: np.ndarray,
    sigma: np.ndarray,
    chi: np.ndarray,
    h: float,
    sigma0: float,
    gamma: float,
    chi0: float,
    gain_max: float,
    sigma_max: float,
) -> tuple[np.ndarray, np.ndarray]:
    """One forward-Euler step of the clean dual-layer adaptation (spec §2.8); returns (gain, sigma).

    gain ← gain − sgn(χ) min(h(σ0 + σ)(|χ|³ + |χ|^½), |χ|)   (overshoot-free: never steps past χ = 0)
    σ    ← σ + h γ(|χ|⁴ + |χ|^(3/2))  if |χ| > χ0 (dead-band otherwise)
    then the projections gain ∈ [0, gain_max], σ ∈ [0, sigma_max]. Both updates use the σ at the start of
    the step (explicit Euler). ``chi`` is computed by the caller (outer loop: χ = n − ‖F̄‖/β − μ).
    """
    chi = np.asarray(chi, dtype=float)
    ac = np.abs(chi)
    sq = np.sqrt(ac)
    a2 = ac * ac
    step = np.minimum((h * (sigma0 + sigma)) * (a2 * ac + sq), ac)
    new_gain = np.minimum(np.maximum(gain - np.copysign(step, chi), 0.0), gain_max)
    rate = (a2 * a2 + ac * sq) * (ac > chi0)
    new_sigma = np.minimum(np.maximum(sigma + (h * gamma) * rate, 0.0), sigma_max)
    return new_gain, new_sigma


def settling_time_fixed_time(x0: float, a: float, b: float, p: float, q: float) -> float:
    """Settling time of the scalar ẋ = −a sig(x)^p − b sig(x)^q from x(0) = x0 (a, b > 0, p > 1 > q > 0).

    T(x0) = ∫_0^{|x0|} dx / (a x^p + b x^q). With u = x^(1−q), k = (p − q)/(1 − q):
    T = 1/(1 − q) ∫_0^{u0} du / (b + a u^k) = u0 / (b(1 − q)) · ₂F₁(1, 1/k; 1 + 1/k; −a u0^k / b),
    evaluated through the Pfaff transformation (argument in [0, 1)). ``x0 = inf`` gives the uniform
    (fixed-time) bound T∞ = (b/a)^(1/k) π / (b(1 − q) k sin(π/k)), which is below the Lemma 1 bound
    1/(a(p − 1)) + 1/(b(1 − q)) (spec §4.3 item 17).
    """
    if not (a > 0.0 and b > 0.0 and p > 1.0 > q > 0.0):
        raise ValueError("need a, b > 0 and p > 1 > q > 0")
    k = (p - q) / (1.0 - q)
    x0 = abs(float(x0))
    if np.isinf(x0):
        return float((b / a) ** (1.0 / k) * np.pi / (b * (1.0 - q) * k * np.sin(np.pi / k)))
    if x0 == 0.0:
        return 0.0
    u0 = x0 ** (1.0 - q)
    z = -a * u0**k / b
    # Pfaff: 2F1(1, c-1; c; z) = (1 - z)^-1 2F1(1, 1; c; z/(z - 1)), c = 1 + 1/k
    w = z / (z - 1.0)
    from scipy.special import hyp2f1  # imported on first use (start-up of every run)

    f = hyp2f1(1.0, 1.0, 1.0 + 1.0 / k, w) / (1.0 - z)
    return float(u0 / (b * (1.0 - q)) * f)
