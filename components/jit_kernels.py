"""numba-compiled step kernels of the outer and inner loops, the plant and the leader (see ``jit``), and the
compiled time loop that runs them for many steps in one call (``run_block``, see ``cosim/compiled_loop.py``).

Importing this module imports numba (ImportError without it); :func:`quadfleet.components.jit.kernels`
does that lazily. Each kernel is the scalar-loop form of the numpy step path it replaces, equation by
equation and in the same order of operations (the numpy functions named in each docstring are the
reference); the differences are the rounding of BLAS sums (explicit sums here), of numpy's SIMD
``power``/``arctan`` (libm here) and ``x**3``, ``x**4`` written as products. Inputs are the components'
buffers; states are updated in place; outputs are written into the output buffers. No allocation of
Python objects, no exceptions: the callers check the returned status and fall back to the numpy path
for diagnostics.
"""

from __future__ import annotations

import math

import numba as nb
import numpy as np

_TWO_POW_M34 = 2.0**-0.75
#: error_model "numpy": a division by zero gives inf/NaN as on the numpy reference path (the plant's health
#: check then stops the run) instead of a per-division check that raises; measured, session 4: run_block
#: over 15 s of paper-sim1 0.142 -> 0.118-0.121 s, FTC 0.107 -> 0.095 s, logs byte-identical
_jit = nb.njit(cache=True, nogil=True, error_model="numpy")
_inline = nb.njit(cache=True, nogil=True, inline="always", error_model="numpy")


# --- scalar pieces (sliding, avoidance) ----------------------------------------------------------------
@_inline
def _sign(x: float) -> float:
    """np.sign: -1, 0 or 1 (NaN stays NaN)."""
    if x > 0.0:
        return 1.0
    if x < 0.0:
        return -1.0
    return x * 0.0


@_inline
def _patch(r: float, r2: float, nu: float) -> float:
    """sliding._patch_coefficient: r^(-1/2) for r >= nu, (5/4) nu^(-1/2) - (1/4) nu^(-5/2) r^2 below."""
    if r >= nu:
        return r**-0.5
    return (1.25 * nu**-0.5) - (0.25 * nu**-2.5) * r2


@_inline
def _fixed_time_core(e, ed, k1, k2, nu, core, rate):
    """sliding.fixed_time_core for one row: core = k1 e|e| + k2 g_nu(e), rate = [k1 J1 + k2 Jg] e_dot."""
    r2 = (e[0] * e[0] + e[1] * e[1]) + e[2] * e[2]
    r = math.sqrt(r2)
    if r >= nu:
        c = r**-0.5
        w2 = (0.5 * k2) * c / r2
        inv = k1 / r
    else:
        c = (1.25 * nu**-0.5) - (0.25 * nu**-2.5) * r2
        w2 = 0.5 * k2 * nu**-2.5
        inv = k1 / max(r, 1e-300)
    diag = k1 * r + k2 * c
    radial = (inv - w2) * ((e[0] * ed[0] + e[1] * ed[1]) + e[2] * ed[2])
    for i in range(3):
        core[i] = diag * e[i]
        rate[i] = diag * ed[i] + radial * e[i]


@_inline
def _phi(y: float, eps: float, c1: float, c3: float):
    """sliding.phi for one entry: (phi, phi'), the odd cubic on |y| < eps."""
    ay = abs(y)
    y2 = y * y
    if ay < eps:
        return y * (c1 + c3 * y2), c1 + (3.0 * c3) * y2
    a = math.atan(ay)
    sa = math.sqrt(a)
    return math.copysign(2.0 * sa * (1.0 + y2), y), (1.0 + 4.0 * ay * a) / sa


@_inline
def _dual_layer(gain, sigma, chi, h, sigma0, gamma, chi0, gain_max, sigma_max):
    """sliding.dual_layer_step for one agent: (new gain, new sigma)."""
    ac = abs(chi)
    sq = math.sqrt(ac)
    a2 = ac * ac
    step = min((h * (sigma0 + sigma)) * (a2 * ac + sq), ac)
    new_gain = min(max(gain - math.copysign(step, chi), 0.0), gain_max)
    rate = (a2 * a2 + ac * sq) * (1.0 if ac > chi0 else 0.0)
    new_sigma = min(max(sigma + (h * gamma) * rate, 0.0), sigma_max)
    return new_gain, new_sigma


@_inline
def _clamped_barrier(d, r, R, clamp):
    """avoidance.clamped_barrier for one pair: (B-hat, dB-hat/dd) at d_eff = max(d, r + clamp (R - r))."""
    clamped = False
    if clamp > 0.0:
        floor = r + clamp * (R - r)
        if d < floor:
            clamped = True
            d = floor
    if not (d > r and d < R):
        return 0.0, 0.0
    d2 = d * d
    base = d2 - r * r
    B = 4.0 * (R * R - r * r) * (R * R - d2) / (base * base * base)
    if clamped:
        return B, 0.0
    return B, -8.0 * d * (R * R - r * r) * (3 * R * R - r * r - 2 * d2) / ((base * base) * (base * base))


# --- outer loop --------------------------------------------------------------------------------------------
@_jit
def outer_evaluate(p, v, p0, v0, a0, H_ptr, H_idx, H_val, D, C, r_in, r_out, pair_w, nb_ptr, nb_idx, known,
                   pin, m_over_d, w_obs, w_rep, prm, y, n_gain, sigma, f_bar, U, rho_o, y_o, y_dot_o, n_o, sigma_o,
                   f_bar_o, avoid_o, switch):  # fmt: skip
    """OuterAftntsc.evaluate (regularised phi, no attraction): U and the internals outputs; switch for advance.

    formation.local_errors, sliding.fixed_time_core, OuterSetup.avoidance (obstacles then vehicles, only
    pairs inside their band), sliding.phi, sliding.reaching_smooth, the bracket of spec §2.7.
    ``H`` is CSR (``H_ptr``, ``H_idx`` ascending, ``H_val``) and the repulsion visits the candidate
    neighbours ``nb_idx[nb_ptr[j]:nb_ptr[j + 1]]`` (ascending, a superset of the pairs within R_c:
    ``neighbours.VerletLists``, or every pair with a non-zero weight), so both sums add the same non-zero
    terms in the same order as loops over all i: the same result bit for bit (a sum that starts at +0
    never becomes -0, so the skipped ``0 * x`` terms change nothing for finite x), in O(N) per step
    for a sparse graph and bounded density.
    ``prm`` = [k1, k2, nu_e, iota1, eps_y, c1, c3, lam1, lam2, nu0, clamp, R_d, R_c].
    """
    k1, k2, nu, iota1, eps, c1, c3 = prm[0], prm[1], prm[2], prm[3], prm[4], prm[5], prm[6]
    lam1, lam2, nu0, clamp, Rd, Rc = prm[7], prm[8], prm[9], prm[10], prm[11], prm[12]
    n = p.shape[0]
    n_obs = C.shape[0]
    xi = np.empty((n, 3))
    vi = np.empty((n, 3))
    for j in range(n):
        for c in range(3):
            xi[j, c] = (p[j, c] - p0[c]) - D[j, c]
            vi[j, c] = v[j, c] - v0[c]
    A = np.zeros((n, 3))
    A_dot = np.zeros((n, 3))
    S = np.empty(3)
    Sd = np.empty(3)
    rel = np.empty(3)
    relv = np.empty(3)
    for j in range(n):
        any_obs = False
        S[:] = 0.0
        Sd[:] = 0.0
        for k in range(n_obs):
            for c in range(3):
                rel[c] = p[j, c] - C[k, c]
            d = math.sqrt((rel[0] * rel[0] + rel[1] * rel[1]) + rel[2] * rel[2])
            if d < r_out[k]:
                B, dB = _clamped_barrier(d, r_in[k], r_out[k], clamp)
                safe_d = d if d > 0.0 else 1.0
                f = dB / safe_d * ((rel[0] * v[j, 0] + rel[1] * v[j, 1]) + rel[2] * v[j, 2])
                for c in range(3):
                    S[c] += B * rel[c]
                    Sd[c] += B * v[j, c] + f * rel[c]
                any_obs = True
        if any_obs:
            for c in range(3):
                A[j, c] = w_obs[c] * S[c]
                A_dot[j, c] = w_obs[c] * Sd[c]
        any_rep = False
        S[:] = 0.0
        Sd[:] = 0.0
        for q in range(nb_ptr[j], nb_ptr[j + 1]):
            i = nb_idx[q]
            w = pair_w[j, i]
            if w == 0.0:
                continue
            for c in range(3):
                rel[c] = p[j, c] - p[i, c]
            d = math.sqrt((rel[0] * rel[0] + rel[1] * rel[1]) + rel[2] * rel[2])
            if d < Rc:
                B, dB = _clamped_barrier(d, Rd, Rc, clamp)
                for c in range(3):
                    relv[c] = v[j, c] - v[i, c]
                safe_d = d if d > 0.0 else 1.0
                f = dB / safe_d * ((rel[0] * relv[0] + rel[1] * relv[1]) + rel[2] * relv[2])
                for c in range(3):
                    S[c] += w * (B * rel[c])
                    Sd[c] += w * (B * relv[c] + f * rel[c])
                any_rep = True
        if any_rep:
            for c in range(3):
                A[j, c] = A[j, c] + w_rep[c] * S[c]
                A_dot[j, c] = A_dot[j, c] + w_rep[c] * Sd[c]
    ep = np.empty(3)
    ev = np.empty(3)
    core = np.empty(3)
    beta1 = np.empty(3)
    y_dot = np.empty(3)
    rho = np.empty(3)
    dphi = np.empty(3)
    for j in range(n):
        for c in range(3):
            sp = 0.0
            sv = 0.0
            for q in range(H_ptr[j], H_ptr[j + 1]):
                i = H_idx[q]
                sp += H_val[q] * xi[i, c]
                sv += H_val[q] * vi[i, c]
            ep[c] = sp
            ev[c] = sv
        _fixed_time_core(ep, ev, k1, k2, nu, core, beta1)
        for c in range(3):
            y_dot[c] = (ev[c] + core[c]) - A[j, c]
            ph, dphi[c] = _phi(y[j, c], eps, c1, c3)
            rho[c] = y_dot[c] + iota1 * ph
        r2 = (rho[0] * rho[0] + rho[1] * rho[1]) + rho[2] * rho[2]
        coef = (0.25 * lam1) * r2 + (lam2 * _TWO_POW_M34) * _patch(math.sqrt(r2), r2, nu0)
        g = n_gain[j]
        for c in range(3):
            sw = g * _sign(rho[c])
            bracket = (known[j, c] - pin[j] * a0[c]) + beta1[c]
            bracket = bracket - A_dot[j, c]
            bracket = bracket + (iota1 * dphi[c]) * y_dot[c]
            bracket = bracket + (sw + coef * rho[c])
            U[j, c] = m_over_d[j] * bracket
            switch[j, c] = sw
            rho_o[j, c] = rho[c]
            y_o[j, c] = y[j, c]
            y_dot_o[j, c] = y_dot[c]
            f_bar_o[j, c] = f_bar[j, c]
            avoid_o[j, c] = A[j, c]
        n_o[j] = g
        sigma_o[j] = sigma[j]


@_jit
def outer_advance(prm, switch, y_dot, limited, y, n_gain, sigma, f_bar):
    """OuterAftntsc._advance: F-bar, then n, sigma (dual layer) and y, frozen where ``limited`` (in place).

    ``prm`` = [h, tau, beta, mu, sigma0, gamma, chi0, n_max, sigma_max].
    """
    h, tau, beta, mu, sigma0, gamma, chi0, n_max, sigma_max = (
        prm[0], prm[1], prm[2], prm[3], prm[4], prm[5], prm[6], prm[7], prm[8]
    )  # fmt: skip
    for j in range(y.shape[0]):
        fb2 = 0.0
        for c in range(3):
            f = f_bar[j, c] + (h / tau) * (switch[j, c] - f_bar[j, c])
            f_bar[j, c] = f
            fb2 += f * f
        if limited[j]:
            continue
        chi = n_gain[j] - math.sqrt(fb2) * (1.0 / beta) - mu
        n_gain[j], sigma[j] = _dual_layer(n_gain[j], sigma[j], chi, h, sigma0, gamma, chi0, n_max, sigma_max)
        for c in range(3):
            y[j, c] = y[j, c] + h * y_dot[j, c]


@_jit
def outer_step_force(p, v, p0, v0, a0, H_ptr, H_idx, H_val, D, C, r_in, r_out, pair_w, nb_ptr, nb_idx, known,
                     pin, m_over_d, w_obs, w_rep, prm, y, n_gain, sigma, f_bar, U, rho_o, y_o, y_dot_o, n_o,
                     sigma_o, fbar_o, avoid_o, switch, adv, none, thrust_vector_o, thrust_o, branch_o):  # fmt: skip
    """One AFTNTSC outer-loop step in actuation "force" (Mode D): :func:`outer_evaluate`, the command
    output (``CommandOutput``: thrust_vector = U, thrust = |U| as a plain sum of squares, branch 0) and
    :func:`outer_advance` with nobody limited (``none``, all False); the states are updated in place.

    One call instead of two kernels and a numpy command step, so that the component's step and the
    compiled loop (``jit_kernels.run_block``) run the same code.
    """
    outer_evaluate(p, v, p0, v0, a0, H_ptr, H_idx, H_val, D, C, r_in, r_out, pair_w, nb_ptr, nb_idx, known,
                   pin, m_over_d, w_obs, w_rep, prm, y, n_gain, sigma, f_bar, U, rho_o, y_o, y_dot_o, n_o,
                   sigma_o, fbar_o, avoid_o, switch)  # fmt: skip
    for j in range(U.shape[0]):
        u0, u1, u2 = U[j, 0], U[j, 1], U[j, 2]
        thrust_vector_o[j, 0] = u0
        thrust_vector_o[j, 1] = u1
        thrust_vector_o[j, 2] = u2
        thrust_o[j] = math.sqrt((u0 * u0 + u1 * u1) + u2 * u2)
        branch_o[j] = 0
    outer_advance(adv, switch, y_dot_o, none, y, n_gain, sigma, f_bar)


@_jit
def leader_outputs(t, consts, pos_o, vel_o, acc_o):
    """LeaderReference outputs at ``t``: :func:`quadfleet.components.leader.leader_values` on the rows of
    ``consts`` (6, 3) = its ``leader_constants`` (origin, velocity, amplitude, frequency, amplitude
    frequency, -amplitude frequency^2), the same operations in the same order with libm sin / cos.
    """
    for i in range(3):
        x = consts[3, i] * t
        s = math.sin(x)
        c = math.cos(x)
        pos_o[i] = consts[0, i] + consts[1, i] * t + consts[2, i] * s
        vel_o[i] = consts[1, i] + consts[4, i] * c
        acc_o[i] = consts[5, i] * s


# --- inner loop --------------------------------------------------------------------------------------------
@_jit
def inner_step(Q, w, Qd, wd, wd_dot, inertia, gyro, prm, lump_known, a, s, b, gbar,
               torque_o, x_o, a_o, a_dot_o, s_o, b_o, gbar_o, q_err_o):  # fmt: skip
    """InnerAftntsc._step (regularised phi): evaluate, publish, then the dual-layer adaptation and a.

    quaternion.error_rows, inner_common.desired_rate_terms, quaternion.vector_rate_rows,
    sliding.fixed_time_core, sliding.phi, sliding.reaching_smooth, adaptation_step.
    ``prm`` = [k3, k4, nu_q, iota2, eps_a, c1, c3, lam3, lam4, nu1, h, tau, beta, mu, b0, varpi, xi0,
    s_max, b_max]; ``s``, ``b`` are (N, 1) columns.
    """
    k3, k4, nu_q, iota2, eps, c1, c3 = prm[0], prm[1], prm[2], prm[3], prm[4], prm[5], prm[6]
    lam3, lam4, nu1, h, tau, beta, mu = prm[7], prm[8], prm[9], prm[10], prm[11], prm[12], prm[13]
    b0, varpi, xi0, s_max, b_max = prm[14], prm[15], prm[16], prm[17], prm[18]
    qe = np.empty(3)
    we = np.empty(3)
    ff = np.empty(3)
    qdot = np.empty(3)
    core = np.empty(3)
    beta2 = np.empty(3)
    a_dot = np.empty(3)
    x = np.empty(3)
    dp = np.empty(3)
    gy = np.empty(3)
    e4 = np.empty(4)
    for j in range(Q.shape[0]):
        desired = False
        for c in range(3):
            if wd[j, c] != 0.0 or wd_dot[j, c] != 0.0:
                desired = True
        _tracking_terms(j, Q, w, Qd, wd, wd_dot, desired, e4, we, ff)  # Q~ (eta~ >= 0), w~, ff
        e0, e1, e2, e3 = e4[0], e4[1], e4[2], e4[3]
        q_err_o[j, 0] = e0
        q_err_o[j, 1] = e1
        q_err_o[j, 2] = e2
        q_err_o[j, 3] = e3
        qe[0] = e0
        qe[1] = e1
        qe[2] = e2
        # q~_dot = 1/2 (eta~ I + S(q~)) w~
        qdot[0] = (0.5 * e1 * we[2] - 0.5 * e2 * we[1]) + 0.5 * e3 * we[0]
        qdot[1] = (-0.5 * e0 * we[2] + 0.5 * e2 * we[0]) + 0.5 * e3 * we[1]
        qdot[2] = (0.5 * e0 * we[1] - 0.5 * e1 * we[0]) + 0.5 * e3 * we[2]
        _fixed_time_core(qe, qdot, k3, k4, nu_q, core, beta2)
        for c in range(3):
            a_dot[c] = core[c] + we[c]
            ph, dp[c] = _phi(a[j, c], eps, c1, c3)
            x[c] = iota2 * ph + a_dot[c]
        r2 = (x[0] * x[0] + x[1] * x[1]) + x[2] * x[2]
        coef = (0.25 * lam3) * r2 + (lam4 * _TWO_POW_M34) * _patch(math.sqrt(r2), r2, nu1)
        gy[0] = gyro[j, 0] * (w[j, 1] * w[j, 2])
        gy[1] = gyro[j, 1] * (w[j, 2] * w[j, 0])
        gy[2] = gyro[j, 2] * (w[j, 0] * w[j, 1])
        sj = s[j, 0]
        gb2 = 0.0
        for c in range(3):
            if lump_known:
                known = -beta2[c]
            else:
                known = gy[c] - beta2[c]
                if desired:
                    known = known + ff[c]
            sw = sj * _sign(x[c])
            reach = sw + coef * x[c]
            torque_o[j, c] = inertia[j, c] * ((known - reach) - (iota2 * dp[c]) * a_dot[c])
            x_o[j, c] = x[c]
            a_o[j, c] = a[j, c]
            a_dot_o[j, c] = a_dot[c]
            gbar_o[j, c] = gbar[j, c]
            gb2 += gbar[j, c] * gbar[j, c]
            gbar[j, c] = gbar[j, c] + (h / tau) * (sw - gbar[j, c])
            a[j, c] = a[j, c] + h * a_dot[c]
        s_o[j] = sj
        b_o[j] = b[j, 0]
        xi = sj - math.sqrt(gb2) / beta - mu
        s[j, 0], b[j, 0] = _dual_layer(sj, b[j, 0], xi, h, b0, varpi, xi0, s_max, b_max)


# --- plant ---------------------------------------------------------------------------------------------------
@_inline
def _rigid_body_rhs(z, u, torque, inv_m, inv_i, gyro, g, thrust_mode, dist_f, dist_g, out):
    """plant.RK4Integrator._rhs: eq. (1)-(2) at the stage state z with the held inputs and disturbances.

    ``u`` is U (N, 3), or T as a (N, 1) column in thrust mode; ``dist_f`` (N, 3) = d_F / m, ``dist_g``
    (N, 3) = d_Gamma / I at the stage time.
    """
    for j in range(z.shape[0]):
        q1, q2, q3, eta = z[j, 6], z[j, 7], z[j, 8], z[j, 9]
        w1, w2, w3 = z[j, 10], z[j, 11], z[j, 12]
        out[j, 0] = z[j, 3]
        out[j, 1] = z[j, 4]
        out[j, 2] = z[j, 5]
        if thrust_mode:
            tm = u[j, 0] * -inv_m[j]
            b1 = 2.0 * (q1 * q3) + 2.0 * (eta * q2)
            b2 = 2.0 * (q2 * q3) - 2.0 * (eta * q1)
            b3 = ((-(q1 * q1) - q2 * q2) + q3 * q3) + eta * eta
            out[j, 3] = b1 * tm + dist_f[j, 0]
            out[j, 4] = b2 * tm + dist_f[j, 1]
            out[j, 5] = b3 * tm + (dist_f[j, 2] + g)
        else:
            out[j, 3] = dist_f[j, 0] + u[j, 0] * -inv_m[j]
            out[j, 4] = dist_f[j, 1] + u[j, 1] * -inv_m[j]
            out[j, 5] = dist_f[j, 2] + (g + u[j, 2] * -inv_m[j])
        out[j, 6] = (0.5 * (q2 * w3) - 0.5 * (q3 * w2)) + 0.5 * (eta * w1)
        out[j, 7] = (-0.5 * (q1 * w3) + 0.5 * (q3 * w1)) + 0.5 * (eta * w2)
        out[j, 8] = (0.5 * (q1 * w2) - 0.5 * (q2 * w1)) + 0.5 * (eta * w3)
        out[j, 9] = ((-0.5 * (q1 * w1)) - 0.5 * (q2 * w2)) - 0.5 * (q3 * w3)
        out[j, 10] = gyro[j, 0] * (w2 * w3) + (dist_g[j, 0] + torque[j, 0] * inv_i[j, 0])
        out[j, 11] = gyro[j, 1] * (w3 * w1) + (dist_g[j, 1] + torque[j, 1] * inv_i[j, 1])
        out[j, 12] = gyro[j, 2] * (w1 * w2) + (dist_g[j, 2] + torque[j, 2] * inv_i[j, 2])


@_jit
def plant_rk4(x, u, torque, inv_m, inv_i, gyro, g, thrust_mode, dist, sines, h, tol, xn):
    """plant.RK4Integrator.step plus the health check and renormalisation of QuadrotorPlant._step.

    ``dist`` (2, N, 13): d_F/m and d_Gamma/I per unit sine (``RigidBodyModel.disturbance_columns``);
    ``sines`` (3, 2): sin(w_F t), sin(w_Gamma t) at t, t + h/2, t + h. Writes the new state into ``xn``
    and returns 0, or returns 1 (and leaves ``xn`` before renormalisation) when a quaternion norm drifts
    beyond ``tol`` or the state is not finite.
    """
    n = x.shape[0]
    k = np.empty((4, n, 13))
    z = np.empty((n, 13))
    df = np.empty((3, n, 3))
    dg = np.empty((3, n, 3))
    for s in range(3):
        for j in range(n):
            for c in range(3):
                df[s, j, c] = sines[s, 0] * dist[0, j, 3 + c] + sines[s, 1] * dist[1, j, 3 + c]
                dg[s, j, c] = sines[s, 0] * dist[0, j, 10 + c] + sines[s, 1] * dist[1, j, 10 + c]
    _rigid_body_rhs(x, u, torque, inv_m, inv_i, gyro, g, thrust_mode, df[0], dg[0], k[0])
    for j in range(n):
        for c in range(13):
            z[j, c] = k[0, j, c] * (0.5 * h) + x[j, c]
    _rigid_body_rhs(z, u, torque, inv_m, inv_i, gyro, g, thrust_mode, df[1], dg[1], k[1])
    for j in range(n):
        for c in range(13):
            z[j, c] = k[1, j, c] * (0.5 * h) + x[j, c]
    _rigid_body_rhs(z, u, torque, inv_m, inv_i, gyro, g, thrust_mode, df[1], dg[1], k[2])
    for j in range(n):
        for c in range(13):
            z[j, c] = k[2, j, c] * h + x[j, c]
    _rigid_body_rhs(z, u, torque, inv_m, inv_i, gyro, g, thrust_mode, df[2], dg[2], k[3])
    h6 = h / 6.0
    status = 0
    for j in range(n):
        for c in range(13):
            xn[j, c] = (((h6 * k[0, j, c] + (2.0 * h6) * k[1, j, c]) + (2.0 * h6) * k[2, j, c]) + h6 * k[3, j, c]) + x[
                j, c
            ]
            if not math.isfinite(xn[j, c]):
                status = 1
    if status:
        return status
    for j in range(n):
        norm = math.sqrt(((xn[j, 6] * xn[j, 6] + xn[j, 7] * xn[j, 7]) + xn[j, 8] * xn[j, 8]) + xn[j, 9] * xn[j, 9])
        if not abs(norm - 1.0) <= tol:
            return 1
    for j in range(n):
        norm = math.sqrt(((xn[j, 6] * xn[j, 6] + xn[j, 7] * xn[j, 7]) + xn[j, 8] * xn[j, 8]) + xn[j, 9] * xn[j, 9])
        for c in range(6, 10):
            xn[j, c] = xn[j, c] / norm
    return 0


@_jit
def plant_step(t, h, substeps, x, xw, xn, u, torque, inv_m, inv_i, gyro, g, thrust_mode, dist, sines, wf, wg,
               disturbed, tol, pos_o, vel_o, quat_o, omega_o):  # fmt: skip
    """QuadrotorPlant._step over [t, t + h]: ``substeps`` :func:`plant_rk4` steps, then the outputs.

    ``x`` (N, 13) is the state, updated in place only when every sub-step succeeded; ``xw``, ``xn`` are
    scratch buffers of its shape. The disturbance sines at the RK4 stage times are those of
    ``QuadrotorPlant._step_compiled`` (libm). Returns -1, or the index of the failing sub-step (``xn``
    then holds its state before renormalisation, for the component's diagnosis).
    """
    hs = h / substeps
    xw[:, :] = x
    for k in range(substeps):
        tk = t + k * hs
        if disturbed:
            tm, te = tk + 0.5 * hs, tk + hs
            sines[0, 0], sines[0, 1] = math.sin(wf * tk), math.sin(wg * tk)
            sines[1, 0], sines[1, 1] = math.sin(wf * tm), math.sin(wg * tm)
            sines[2, 0], sines[2, 1] = math.sin(wf * te), math.sin(wg * te)
        if plant_rk4(xw, u, torque, inv_m, inv_i, gyro, g, thrust_mode, dist, sines, hs, tol, xn):
            return k
        xw[:, :] = xn
    x[:, :] = xw
    for j in range(x.shape[0]):
        for c in range(3):
            pos_o[j, c] = x[j, c]
            vel_o[j, c] = x[j, 3 + c]
            omega_o[j, c] = x[j, 10 + c]
        for c in range(4):
            quat_o[j, c] = x[j, 6 + c]
    return -1


# --- baseline controllers (CCFC, FTC of Table 1): outer and inner loops ---------------------------------------
_LAW_CCFC = 0
_LAW_FTC = 1
_LAW_PD = 0
_LAW_HOMOGENEOUS = 1
#: the outer laws of :func:`consensus_outer_step` (``prm[9]``), by name (``ConsensusOuterLoop.kernel_law``)
CONSENSUS_LAWS = {"ccfc": _LAW_CCFC, "ftc": _LAW_FTC}
#: the attitude laws of :func:`tracking_inner_step` (``prm[0]``), by name (``AttitudeTrackingLoop.kernel_law``)
TRACKING_LAWS = {"pd": _LAW_PD, "homogeneous": _LAW_HOMOGENEOUS}


@_inline
def _sig(x: float, a: float) -> float:
    """ftc.sig for one entry: sgn(x)|x|^a, 0 at 0."""
    return math.copysign(abs(x) ** a, x)


@_inline
def _apf_row(j, p, obs, pair_w, nb_ptr, nb_idx, prm, out):
    """OuterSetup.avoidance_or_none for follower j: its a_av = A_j (3,) into ``out`` (A_dot is not needed).

    Obstacles first (f1 (.) sum_k B-hat r, ``obs`` rows [c, r_in, r_out]), then the vehicles (f2 (.) sum_i
    w_ji B-hat r over the candidates ``nb_idx[nb_ptr[j]:nb_ptr[j + 1]]``, ascending), each block added only
    when one of its pairs is inside the band, in the order of the numpy gate and ``avoidance.pair_sums``.
    ``prm`` starts [clamp, R_d, R_c, f1 (3), f2 (3)].
    """
    clamp, Rd, Rc = prm[0], prm[1], prm[2]
    a0 = a1 = a2 = 0.0
    s0 = s1 = s2 = 0.0
    hit = False
    for k in range(obs.shape[0]):
        r0 = p[j, 0] - obs[k, 0]
        r1 = p[j, 1] - obs[k, 1]
        r2 = p[j, 2] - obs[k, 2]
        d = math.sqrt((r0 * r0 + r1 * r1) + r2 * r2)
        if d < obs[k, 4]:
            B = _clamped_barrier(d, obs[k, 3], obs[k, 4], clamp)[0]
            s0 += B * r0
            s1 += B * r1
            s2 += B * r2
            hit = True
    if hit:
        a0, a1, a2 = prm[3] * s0, prm[4] * s1, prm[5] * s2
    s0 = s1 = s2 = 0.0
    hit = False
    for q in range(nb_ptr[j], nb_ptr[j + 1]):
        i = nb_idx[q]
        w = pair_w[j, i]
        if w == 0.0:
            continue
        r0 = p[j, 0] - p[i, 0]
        r1 = p[j, 1] - p[i, 1]
        r2 = p[j, 2] - p[i, 2]
        d = math.sqrt((r0 * r0 + r1 * r1) + r2 * r2)
        if d < Rc:
            B = _clamped_barrier(d, Rd, Rc, clamp)[0]
            s0 += w * (B * r0)
            s1 += w * (B * r1)
            s2 += w * (B * r2)
            hit = True
    if hit:
        a0, a1, a2 = a0 + prm[6] * s0, a1 + prm[7] * s1, a2 + prm[8] * s2
    out[0] = a0
    out[1] = a1
    out[2] = a2


@_jit
def consensus_outer_step(p, v, p0, v0, a0, link, leader_link, H_ptr, H_idx, H_val, nb_ptr, nb_idx, pair_w, fleet,
                         obs, prm, U_o, T_o, avoid_o, branch_o, sliding_o):  # fmt: skip
    """ConsensusOuterLoop._step for actuation force on the fixed graph ("drop", every link up); 0, or 1 if not.

    Returns 1 without writing anything when some entry of ``link`` (N, N) or ``leader_link`` (N,) is not 1
    (the caller takes the numpy path, which switches to the active graph). Otherwise, per follower:
    formation.local_errors_from_matrix (``H`` in CSR, columns ascending), OuterSetup.avoidance_or_none
    (:func:`_apf_row`), the law's desired error acceleration (``prm[9]``: ccfc_error_acceleration,
    prm[10:12] = [-gamma0, gamma1]; or ntsm_surface + ntsm_error_acceleration, prm[10:15] = [beta_f,
    gamma_f, -(beta_f / gamma_f), 2 - gamma_f, K_f], writing s into ``sliding_o`` when it has N rows),
    OuterSetup.consensus_thrust_vector and CommandOutput (force: U, |U|), branch 0.
    ``fleet`` (N, 7) rows [D_j (3), -m_j/d_bar_j, -m_j b_j/d_bar_j, m_j g, m_j]; ``obs`` (K, 5) rows
    [c_k (3), R_b, R_a]; ``prm`` = [clamp, R_d, R_c, f1 (3), f2 (3), law, law parameters].
    """
    n = p.shape[0]
    for j in range(n):
        if leader_link[j] != 1.0:
            return 1
        for i in range(n):
            if link[j, i] != 1.0:
                return 1
    ftc = prm[9] == _LAW_FTC
    write_s = sliding_o.shape[0] == n
    xi = np.empty((n, 3))
    vi = np.empty((n, 3))
    for j in range(n):
        for c in range(3):
            xi[j, c] = (p[j, c] - p0[c]) - fleet[j, c]
            vi[j, c] = v[j, c] - v0[c]
    av = np.empty(3)
    for j in range(n):
        _apf_row(j, p, obs, pair_w, nb_ptr, nb_idx, prm, av)
        t2 = 0.0
        for c in range(3):
            ep = 0.0
            ev = 0.0
            for q in range(H_ptr[j], H_ptr[j + 1]):
                i = H_idx[q]
                ep += H_val[q] * xi[i, c]
                ev += H_val[q] * vi[i, c]
            if ftc:
                s = ep + _sig(ev, prm[11]) / prm[10]
                des = prm[12] * _sig(ev, prm[13]) - prm[14] * _sign(s)
                if write_s:
                    sliding_o[j, c] = s
            else:
                des = prm[10] * ep - prm[11] * ev
            u = fleet[j, 3] * des + fleet[j, 4] * a0[c]
            if c == 2:
                u = u + fleet[j, 5]
            u = u - fleet[j, 6] * av[c]
            U_o[j, c] = u
            avoid_o[j, c] = av[c]
            t2 += u * u
        T_o[j] = math.sqrt(t2)
        branch_o[j] = 0
    return 0


@_inline
def _tracking_terms(j, Q, w, Qd, wd, wd_dot, desired, e, we, ff):
    """inner_common.attitude_tracking_terms for row j: Q~ (eta~ >= 0) into ``e`` (4,), w~ and ff into (3,).

    ``desired``: some entry of w_d or w_d_dot is non-zero (fleet-wide, as desired_rate_terms decides);
    otherwise w~ = w and ff = 0 exactly.
    """
    d0, d1, d2, de = Qd[j, 0], Qd[j, 1], Qd[j, 2], Qd[j, 3]
    q0, q1, q2, eta = Q[j, 0], Q[j, 1], Q[j, 2], Q[j, 3]
    # Q~ = Qd^-1 (x) Q = [eta_d q - eta q_d - q_d x q; eta_d eta + q_d . q], then eta~ >= 0
    e0 = ((-(d0 * eta) - d1 * q2) + d2 * q1) + de * q0
    e1 = ((d0 * q2 - d1 * eta) - d2 * q0) + de * q1
    e2 = ((-(d0 * q1) + d1 * q0) - d2 * eta) + de * q2
    e3 = ((d0 * q0 + d1 * q1) + d2 * q2) + de * eta
    sg = math.copysign(1.0, e3)
    e[0] = e0 * sg
    e[1] = e1 * sg
    e[2] = e2 * sg
    e[3] = e3 * sg
    if not desired:
        for c in range(3):
            we[c] = w[j, c]
            ff[c] = 0.0
        return
    e0, e1, e2, e3 = e[0], e[1], e[2], e[3]
    # R(Q~) = (eta^2 - q.q) I + 2 q q^T - 2 eta S(q)
    tr = e3 * e3 - ((e0 * e0 + e1 * e1) + e2 * e2)
    R00 = tr + 2.0 * e0 * e0
    R11 = tr + 2.0 * e1 * e1
    R22 = tr + 2.0 * e2 * e2
    R01 = 2.0 * e0 * e1 + 2.0 * e3 * e2
    R10 = 2.0 * e0 * e1 - 2.0 * e3 * e2
    R02 = 2.0 * e0 * e2 - 2.0 * e3 * e1
    R20 = 2.0 * e0 * e2 + 2.0 * e3 * e1
    R12 = 2.0 * e1 * e2 + 2.0 * e3 * e0
    R21 = 2.0 * e1 * e2 - 2.0 * e3 * e0
    r0 = (R00 * wd[j, 0] + R01 * wd[j, 1]) + R02 * wd[j, 2]
    r1 = (R10 * wd[j, 0] + R11 * wd[j, 1]) + R12 * wd[j, 2]
    r2 = (R20 * wd[j, 0] + R21 * wd[j, 1]) + R22 * wd[j, 2]
    we[0] = w[j, 0] - r0
    we[1] = w[j, 1] - r1
    we[2] = w[j, 2] - r2
    ff[0] = ((R00 * wd_dot[j, 0] + R01 * wd_dot[j, 1]) + R02 * wd_dot[j, 2]) - (we[1] * r2 - we[2] * r1)
    ff[1] = ((R10 * wd_dot[j, 0] + R11 * wd_dot[j, 1]) + R12 * wd_dot[j, 2]) - (we[2] * r0 - we[0] * r2)
    ff[2] = ((R20 * wd_dot[j, 0] + R21 * wd_dot[j, 1]) + R22 * wd_dot[j, 2]) - (we[0] * r1 - we[1] * r0)


@_jit
def tracking_inner_step(Q, w, Qd, wd, wd_dot, inertia, prm, torque_o, q_err_o):
    """AttitudeTrackingLoop._control: the baseline attitude laws with feed-forward and the rigid-body torque.

    attitude_tracking_terms (:func:`_tracking_terms`), the law (``prm[0]``: pd_attitude_acceleration,
    prm[1:3] = [-k_q, k_w]; or homogeneous_attitude_acceleration, prm[1:5] = [-k_q, k_w, alpha1, alpha2]),
    ``+ ff``, then rigid_body_torque ``I acc + w x (I w)``. Writes the torque and Q~.
    """
    homogeneous = prm[0] == _LAW_HOMOGENEOUS
    nkq, kw = prm[1], prm[2]
    n = Q.shape[0]
    desired = False
    for j in range(n):
        for c in range(3):
            if wd[j, c] != 0.0 or wd_dot[j, c] != 0.0:
                desired = True
    e = np.empty(4)
    we = np.empty(3)
    ff = np.empty(3)
    acc = np.empty(3)
    for j in range(n):
        _tracking_terms(j, Q, w, Qd, wd, wd_dot, desired, e, we, ff)
        for c in range(4):
            q_err_o[j, c] = e[c]
        for c in range(3):
            if homogeneous:
                a = nkq * _sig(e[c], prm[3]) - kw * _sig(we[c], prm[4])
            else:
                a = nkq * e[c] - kw * we[c]
            acc[c] = a + ff[c]
        w0, w1, w2 = w[j, 0], w[j, 1], w[j, 2]
        I0, I1, I2 = inertia[j, 0], inertia[j, 1], inertia[j, 2]
        torque_o[j, 0] = I0 * acc[0] + (w1 * (I2 * w2) - w2 * (I1 * w1))
        torque_o[j, 1] = I1 * acc[1] + (w2 * (I0 * w0) - w0 * (I2 * w2))
        torque_o[j, 2] = I2 * acc[2] + (w0 * (I1 * w1) - w1 * (I0 * w0))


# --- the compiled time loop --------------------------------------------------------------------------------
# Many communication steps of a standard system in one call (cosim/compiled_loop.py decides when and does the
# Python work between calls). In this file, next to the kernels it calls, so that numba's cache, which is
# keyed by the source file of the function it holds, is rebuilt whenever any of them changes: a block loop
# cached apart from them would keep running their old code.
#
# A step of ``paper-sim1`` through the master cost ~75 µs, of which these kernels were ~13 µs: the rest was
# Python (the master's copies and calls, the argument marshalling, numba's dispatch, the log staging, the
# safety monitor). :func:`run_block` does exactly what the master (Gauss-Seidel, every rate 1) and the
# runner's per-step logging do, with the kernels above on the components' own buffers and the arguments
# the components give (``compiled_step_args``), so the log is the master path's bit for bit
# (tests/test_compiled_loop.py).

#: the roles of the components in ``order`` (the master's Gauss-Seidel order)
OUTER, INNER, PLANT, LEADER = 0, 1, 2, 3
#: flags returned by :func:`run_block` after the step they concern
FULL = 1  # a staged log table is full: write the tables before the next step
MONITOR = 2  # the movement bound cannot exclude a crash: run the exact safety test on this step
PLANT_FAILED = 4  # the plant's health check failed in this step (its outputs are those before it)


@_inline
def _stage_rows(t, h, stages, table_off, rows, counts, r_block, r_word, r_len, r_ptr, g_ptr, every, end_label, blocks):
    """The run log's rows of the step ``[t, t + h]``: :data:`FULL` when a staging table filled up, else 0.

    ``stages`` holds every topic's staging table, (rows, width) row-major from ``table_off[i]`` (one
    flat buffer, so the kernels' signature, and their compiled code, do not depend on the number of
    topics). Each staged topic ``i`` whose label time (``t``, or ``t + h`` where ``end_label``) is a
    multiple of ``every[i]`` steps takes row ``counts[i]`` of its table, ``g_ptr[i + 1] - g_ptr[i]``
    words wide: the runs ``r_ptr[i] : r_ptr[i + 1]`` one after the other, run ``r`` the label time
    (``r_block[r] < 0``, one word) or the ``r_len[r]`` consecutive words of ``blocks[r_block[r]]`` from
    ``r_word[r]`` (every output as 8-byte words): what the runner's Python staging
    (``mcap_log._StagedTopic``) writes, one value copied once. Inlined into the block loops (a call
    would copy the tuple of arrays every step); :func:`stage_step` is the master path's entry point.
    """
    flags = 0
    for i in range(len(counts)):
        label = t + h if end_label[i] else t
        if int(np.rint(label / h)) % every[i] != 0:
            continue
        col = table_off[i] + counts[i] * (g_ptr[i + 1] - g_ptr[i])
        for r in range(r_ptr[i], r_ptr[i + 1]):
            n = r_len[r]
            b = r_block[r]
            if b < 0:
                stages[col] = label
            else:
                src = blocks[b]
                w0 = r_word[r]
                for w in range(n):
                    stages[col + w] = src[w0 + w]
            col += n
        counts[i] += 1
        if counts[i] == rows:
            flags |= FULL
    return flags


@_jit
def stage_step(t, h, stages, table_off, rows, counts, r_block, r_word, r_len, r_ptr, g_ptr, every, end_label, blocks):
    """:func:`_stage_rows` for the master path (``cosim.staging``): one call per communication step."""
    return _stage_rows(t, h, stages, table_off, rows, counts, r_block, r_word, r_len, r_ptr, g_ptr, every, end_label,
                       blocks)  # fmt: skip


@_inline
def _copy_in(r, copy_dst, copy_src, copy_ptr):
    """The master's transfers into role ``r`` (its copy plan, flattened views)."""
    for c in range(copy_ptr[r], copy_ptr[r + 1]):
        copy_dst[c][:] = copy_src[c]


@_inline
def _monitor_flag(mon_p, mon_ref, mon_margins, mon_slack, mon_tiny):
    """:data:`MONITOR` when ``SafetyMonitor.check``'s movement bound cannot exclude a crash, else 0.

    The bound is the largest displacement of one follower, ``max_j |p_j - ref_j|`` (NaN if any is
    not finite): always the tightest form here, where it costs what the sum of all squared
    displacements costs. ``SafetyMonitor.check`` may use that looser sum; it then also finds that the
    bound does not hold, so the flag never skips a test the master path would run to a crash.
    """
    moved2 = 0.0
    n = mon_p.shape[0]
    for j in range(n):
        row2 = 0.0
        for c in range(3):
            d = mon_p[j, c] - mon_ref[j, c]
            row2 += d * d
        if row2 > moved2 or row2 != row2:
            moved2 = row2
    moved = math.sqrt(moved2) * (1.0 + mon_slack) + mon_tiny
    if not (moved < mon_margins[0] and moved < mon_margins[1]):
        return MONITOR
    return 0


@_inline
def _scene_state(k, scene_every, n_scene, p, q, leader, scene_p, scene_q, scene_leader):
    """After step ``k``: at a scene update (``k + 1`` a multiple of ``scene_every``), the states the 3D
    scene shows (positions ``p``, quaternions ``q``, the leader position) as entry ``n_scene`` of the
    ``scene_*`` buffers, so the block runs on while Python writes the scene later. Returns the entries
    filled."""
    if (k + 1) % scene_every != 0:
        return n_scene
    scene_p[n_scene] = p
    scene_q[n_scene] = q
    scene_leader[n_scene] = leader
    return n_scene + 1


@_jit
def run_block(k0, k_stop, t0, h, order, copy_dst, copy_src, copy_ptr, outer_args, inner_args, inner_branch,
              plant_args, leader_args, mon_p, mon_ref, mon_margins, mon_slack, mon_tiny, scene_every, quat,
              leader_p, scene_p, scene_q, scene_leader, stages, table_off, rows, counts, r_block, r_word, r_len,
              r_ptr, g_ptr, every, end_label, blocks):  # fmt: skip
    """Steps ``k0, k0 + 1, ...`` (times ``t0 + k h``) of the AFTNTSC system until ``k_stop`` or a step
    that raises a flag.

    Per step, for each role in ``order``: its incoming transfers ``copy_dst[c][:] = copy_src[c]`` for
    ``c`` in ``copy_ptr[role] : copy_ptr[role + 1]`` (the master's copy plan, flattened views), then its
    kernel (``outer_step_force``, ``inner_step``, ``plant_step``, ``leader_outputs``). Then the log rows
    (:func:`_stage_rows`), the safety monitor's movement bound (``SafetyMonitor.check`` without its
    exact part) and, every ``scene_every`` steps, the scene's states (:func:`_scene_state`: the plant's
    ``mon_p`` and ``quat``, the leader's ``leader_p``; the caller leaves room for every scene update
    before ``k_stop``).

    Returns ``(k, flags, substep, scenes)``: the next step to run, the flags of step ``k - 1`` (0 when
    ``k_stop`` was reached without one), with ``PLANT_FAILED`` the failing plant sub-step (then ``k``
    is the failing step itself, which is not logged), and the scene entries filled.
    """
    n_scene = 0
    for k in range(k0, k_stop):
        t = t0 + k * h
        for r in order:
            _copy_in(r, copy_dst, copy_src, copy_ptr)
            if r == OUTER:
                outer_step_force(*outer_args)
            elif r == INNER:
                inner_step(*inner_args)
                inner_branch[:] = 0
            elif r == PLANT:
                failed = plant_step(t, h, *plant_args)
                if failed >= 0:
                    return k, PLANT_FAILED, failed, n_scene
            else:
                leader_outputs(t + h, *leader_args)
        flags = _stage_rows(t, h, stages, table_off, rows, counts, r_block, r_word, r_len, r_ptr, g_ptr, every,
                            end_label, blocks)  # fmt: skip
        flags |= _monitor_flag(mon_p, mon_ref, mon_margins, mon_slack, mon_tiny)
        n_scene = _scene_state(k, scene_every, n_scene, mon_p, quat, leader_p, scene_p, scene_q, scene_leader)
        if flags:
            return k + 1, flags, -1, n_scene
    return k_stop, 0, -1, n_scene


@_jit
def run_block_consensus(k0, k_stop, t0, h, order, copy_dst, copy_src, copy_ptr, outer_args, inner_args,
                        inner_branch, plant_args, leader_args, mon_p, mon_ref, mon_margins, mon_slack,
                        mon_tiny, scene_every, quat, leader_p, scene_p, scene_q, scene_leader, stages,
                        table_off, rows, counts, r_block, r_word, r_len, r_ptr, g_ptr, every, end_label,
                        blocks):  # fmt: skip
    """:func:`run_block` for the CCFC and FTC baselines: ``consensus_outer_step`` and
    ``tracking_inner_step`` (whose ``branch`` output stays 0) in place of the AFTNTSC kernels."""
    n_scene = 0
    for k in range(k0, k_stop):
        t = t0 + k * h
        for r in order:
            _copy_in(r, copy_dst, copy_src, copy_ptr)
            if r == OUTER:
                consensus_outer_step(*outer_args)  # 0: every link is up (the loop covers no link model)
            elif r == INNER:
                tracking_inner_step(*inner_args)
            elif r == PLANT:
                failed = plant_step(t, h, *plant_args)
                if failed >= 0:
                    return k, PLANT_FAILED, failed, n_scene
            else:
                leader_outputs(t + h, *leader_args)
        flags = _stage_rows(t, h, stages, table_off, rows, counts, r_block, r_word, r_len, r_ptr, g_ptr, every,
                            end_label, blocks)  # fmt: skip
        flags |= _monitor_flag(mon_p, mon_ref, mon_margins, mon_slack, mon_tiny)
        n_scene = _scene_state(k, scene_every, n_scene, mon_p, quat, leader_p, scene_p, scene_q, scene_leader)
        if flags:
            return k + 1, flags, -1, n_scene
    return k_stop, 0, -1, n_scene
