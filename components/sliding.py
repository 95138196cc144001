"""The sliding-mode laws shared by the AFTNTSC outer (position) and inner (attitude) loops.

* :func:`patch_coefficient`   ``c(r) = r^(-1/2)`` for ``r >= nu``, the C1 polynomial patch below: the factor of
                              ``g_nu(e) = c(|e|) e`` in the fixed-time surface and the corrected theta of the
                              reaching law (docs/deviations.md);
* :func:`fixed_time_core`     ``k1 e|e| + k2 g_nu(e)`` and its rate ``[k1 J1(e) + k2 Jg(e)] e_dot`` (eq. 9, 53);
* :func:`phi`                 the odd companion ``phi = sgn(y)/d1'(y)`` of the dynamic variable and ``phi'``,
                              regularised by an odd cubic on ``|y| < eps`` (eq. 8, 52);
* :func:`reaching_coefficient` the continuous reaching law ``(L1/4)|rho|^2 + L2 2^(-3/4) theta(|rho|)`` per
                              ``rho`` (eq. 27, 68);
* :func:`dual_layer_step`     one forward-Euler step of the dual-layer adaptive gain (eq. 20-22, 61-63);
* :func:`phi_times_dphi`      the bounded product ``phi phi'`` of the singular strip's on-manifold term;
* :func:`strip_terms`         the per-axis substitutions of the singular-strip option (S) (eq. 26-28);
* :func:`settling_time_fixed_time` the closed-form settling time of ``x_dot = -a sig(x)^p - b sig(x)^q``
                              (Lemma 1), for the analytic checks.

Vectors are those of :mod:`quadfleet.components.vec`; scalar laws take element values.
"""

from __future__ import annotations

import math

import numpy as np

from quadfleet.components.kernel import law, select
from quadfleet.components.vec import add3, dot3, scale3

TWO_POW_M34 = 2.0**-0.75


@law
def patch_coefficient(r, nu: float):
    """``c(r) = r^(-1/2)`` for ``r >= nu``, ``(5/4) nu^(-1/2) - (1/4) nu^(-5/2) r^2`` below (C1 at ``nu``)."""
    return select(r >= nu, np.maximum(r, nu) ** -0.5, 1.25 * nu**-0.5 - (0.25 * nu**-2.5) * (r * r))


@law
def fixed_time_core(e, e_dot, k1: float, k2: float, nu: float):
    """``(k1 e|e| + k2 g_nu(e), [k1 J1(e) + k2 Jg(e)] e_dot)``: the surface core and its time derivative.

    ``J1(e) = |e| I + e e^T/|e|`` and ``Jg`` the Jacobian of ``g_nu(e) = c(|e|) e``, as the matrix-free
    product ``(k1|e| + k2 c) e_dot + (k1/|e| - (k2/2) max(|e|, nu)^(-5/2)) (e . e_dot) e`` (its limit 0 at
    ``e = 0``). ``nu > 0`` removes the terminal-sliding singularity of ``e|e|^(-1/2)``.
    """
    r = np.sqrt(dot3(e, e))
    diag = k1 * r + k2 * patch_coefficient(r, nu)
    radial = (k1 / np.maximum(r, 1e-300) - (0.5 * k2) * np.maximum(r, nu) ** -2.5) * dot3(e, e_dot)
    return scale3(diag, e), add3(scale3(diag, e_dot), scale3(radial, e))


@law
def phi(y, eps: float, c1: float, c3: float):
    """``(phi(y), phi'(y))``: ``phi = 2 sgn(y) sqrt(arctan|y|) (1 + y^2)``, ``phi' = (1 + 4|y| arctan|y|) /
    sqrt(arctan|y|)``, replaced on ``|y| < eps`` by the odd cubic ``c1 y + c3 y^3`` with the same value and
    slope at ``eps`` (:func:`phi_cubic_coefficients`). ``eps = 0``: the exact function (``phi'(0) = inf``).
    """
    ay = np.abs(y)
    y2 = y * y
    a = np.arctan(np.maximum(ay, eps))
    sa = np.sqrt(a)
    inside = ay < eps
    value = select(inside, y * (c1 + c3 * y2), np.copysign(2.0 * sa * (1.0 + y2), y))
    slope = select(inside, c1 + (3.0 * c3) * y2, (1.0 + 4.0 * ay * a) / sa)
    return value, slope


def phi_cubic_coefficients(eps: float) -> tuple[float, float]:
    """``(c1, c3)`` of the odd cubic matching the exact ``phi`` and ``phi'`` at ``eps > 0`` (0, 0 for ``eps = 0``)."""
    if eps <= 0.0:
        return 0.0, 0.0
    a = math.atan(eps)
    p = 2.0 * math.sqrt(a) * (1.0 + eps * eps)
    dp = (1.0 + 4.0 * eps * a) / math.sqrt(a)
    c3 = (dp * eps - p) / (2.0 * eps**3)
    return dp - 3.0 * c3 * eps * eps, c3


@law
def phi_times_dphi(y):
    """``phi(y) phi'(y) = 2 sgn(y) (1 + y^2)(1 + 4|y| arctan|y|)`` of the exact ``phi``: bounded, 0 at 0.

    The singular term ``iota phi'(y) y_dot`` on the manifold (``y_dot = -iota phi``) is ``-iota^2 phi phi'``;
    this form avoids the ``0 inf`` of ``phi(0) phi'(0)``.
    """
    ay = np.abs(y)
    return np.sign(y) * (2.0 * (1.0 + y * y) * (1.0 + 4.0 * ay * np.arctan(ay)))


@law
def strip_terms(y, y_dot, rho, dphi, reach, push, iota: float, strip_epsilon: float, strip_nu: float):
    """The singular-strip option (S) on one axis: ``(singular, reach, in_strip, off)``.

    The singular term ``iota phi'(y) y_dot`` and the reaching term ``reach`` of the control law are
    replaced inside the strip ``|y| < strip_epsilon`` (``in_strip``, with the exact ``phi``):

    * off the manifold, ``|rho| > strip_nu`` (``off``): singular ``0``, reach ``-push sgn(y_dot)``, so that
      the law drives ``y_ddot = push sgn(y_dot)`` (plus the unknown) and ``y`` crosses the strip;
    * on the manifold: singular ``-iota^2 phi(y) phi'(y)`` (its bounded value on ``y_dot = -iota phi``,
      :func:`phi_times_dphi`), the nominal reach;
    * outside the strip the nominal terms (``dphi``, infinite at ``y = 0``, is used only there).

    ``push`` is the switching gain of the push (an element value); ``iota`` the gain of ``phi`` in ``rho``.
    """
    in_strip = np.abs(y) < strip_epsilon
    off = np.logical_and(in_strip, np.abs(rho) > strip_nu)
    on_manifold = select(off, 0.0, (-iota * iota) * phi_times_dphi(y))
    singular = select(in_strip, on_manifold, (iota * dphi) * y_dot)
    return singular, select(off, -push * np.sign(y_dot), reach), in_strip, off


@law
def reaching_coefficient(rho, lam1: float, lam2: float, nu0: float):
    """``(L1/4)|rho|^2 + L2 2^(-3/4) theta(|rho|)``: the continuous reaching law is this times ``rho``.

    ``theta = patch_coefficient`` (the corrected ``Theta(rho) = |rho|^(3/2)``, docs/deviations.md).
    """
    r2 = dot3(rho, rho)
    return (0.25 * lam1) * r2 + (lam2 * TWO_POW_M34) * patch_coefficient(np.sqrt(r2), nu0)


@law
def dual_layer_step(gain, sigma, chi, h: float, sigma0: float, gamma: float, chi0: float, gain_max: float,
                    sigma_max: float):  # fmt: skip
    """One forward-Euler step of the dual-layer adaptation; returns ``(gain, sigma)`` at t + h.

    ``gain <- gain - sgn(chi) min(h (sigma0 + sigma)(|chi|^3 + |chi|^(1/2)), |chi|)`` (never steps past
    ``chi = 0``), ``sigma <- sigma + h gamma (|chi|^4 + |chi|^(3/2))`` where ``|chi| > chi0`` (a dead band
    below), then the projections ``gain in [0, gain_max]``, ``sigma in [0, sigma_max]``. Both use the
    ``sigma`` at the start of the step. ``chi`` is the caller's (``n - |F_bar|/beta - mu``).
    """
    ac = np.abs(chi)
    sq = np.sqrt(ac)
    a2 = ac * ac
    step = np.minimum((h * (sigma0 + sigma)) * (a2 * ac + sq), ac)
    new_gain = np.minimum(np.maximum(gain - np.copysign(step, chi), 0.0), gain_max)
    rate = select(ac > chi0, a2 * a2 + ac * sq, 0.0)
    new_sigma = np.minimum(np.maximum(sigma + (h * gamma) * rate, 0.0), sigma_max)
    return new_gain, new_sigma


@law
def phi_inverse(v, eps: float, c1: float, c3: float):
    """The ``y`` with ``phi(y) = v`` (``phi`` of :func:`phi`, odd and increasing), by 200 bisection steps.

    Used once at initialisation to start on the manifold. Bracket: ``phi(y) > y^2`` for ``y >= 1``, so the
    root lies in ``[0, max(1, sqrt|v|)]``.
    """
    av = np.abs(v)
    lo = 0.0 * av
    hi = np.maximum(1.0, np.sqrt(av))
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        below = phi(mid, eps, c1, c3)[0] < av
        lo = select(below, mid, lo)
        hi = select(below, hi, mid)
    return np.copysign(0.5 * (lo + hi), v) * (v != 0.0)


def settling_time_fixed_time(x0: float, a: float, b: float, p: float, q: float) -> float:
    """Settling time of the scalar ``x_dot = -a sig(x)^p - b sig(x)^q`` from ``x(0) = x0`` (a, b > 0, p > 1 > q > 0).

    ``T(x0) = int_0^|x0| dx / (a x^p + b x^q)``. With ``u = x^(1-q)``, ``k = (p - q)/(1 - q)``:
    ``T = u0 / (b (1 - q)) 2F1(1, 1/k; 1 + 1/k; -a u0^k / b)``, evaluated through the Pfaff transformation
    (argument in [0, 1)). ``x0 = inf`` gives the uniform (fixed-time) bound
    ``T_inf = (b/a)^(1/k) pi / (b (1 - q) k sin(pi/k))``, below Lemma 1's ``1/(a (p - 1)) + 1/(b (1 - q))``.
    """
    if not (a > 0.0 and b > 0.0 and p > 1.0 > q > 0.0):
        raise ValueError("need a, b > 0 and p > 1 > q > 0")
    k = (p - q) / (1.0 - q)
    x0 = abs(float(x0))
    if math.isinf(x0):
        return float((b / a) ** (1.0 / k) * math.pi / (b * (1.0 - q) * k * math.sin(math.pi / k)))
    if x0 == 0.0:
        return 0.0
    u0 = x0 ** (1.0 - q)
    z = -a * u0**k / b
    w = z / (z - 1.0)  # Pfaff: 2F1(1, c-1; c; z) = (1 - z)^-1 2F1(1, 1; c; z/(z - 1)), c = 1 + 1/k
    from scipy.special import hyp2f1  # imported on first use (analytic checks only)

    return float(u0 / (b * (1.0 - q)) * hyp2f1(1.0, 1.0, 1.0 + 1.0 / k, w) / (1.0 - z))
