"""AFTNTSC outer loop: formation / position control with obstacle and inter-quadrotor avoidance (eq. 8-29).

Per follower j, with the local errors ``e_p``, ``e_v`` of the graph (eq. 6-7, ``formation``) and the
avoidance vector ``A`` with its rate (``avoidance``):

    y_dot = e_v + k1 e_p|e_p| + k2 g_nu(e_p) - A          the dynamic variable's rate   (eq. 9, 11)
    rho   = y_dot + iota1 phi(y)                            the sliding variable          (eq. 8)
    U     = (m/d_bar) [ d_bar g e3 - b v0_dot + beta1 - A_dot + iota1 phi'(y) (.) y_dot
                        + n sgn(rho) + ((L1/4)|rho|^2 + L2 2^(-3/4) theta(|rho|)) rho ]    (eq. 23-29)

with ``beta1 = [k1 J1(e_p) + k2 Jg(e_p)] e_v`` (``sliding.fixed_time_core``), so that with the plant
``m v_dot = m g e3 - U + d_F`` the sliding variable follows the reaching law ``rho_dot = -n sgn(rho) - ...``
plus the unknown lump ``d_bar d_F/m - sum_i a_ji v_dot_i``, which the adaptive gain n dominates: a filter
``tau F_bar' = n sgn(rho) - F_bar`` and the dual-layer law on ``chi = n - |F_bar|/beta - mu`` (eq. 20-22).

Options: ``lump_gravity`` (the printed variant: ``d_bar g e3`` left to n), ``singular_mode = "strip"`` (the
exact phi with the paper's per-axis switching in the singular strip ``|y_k| < eps_strip``: off the
manifold ``|rho_k| > nu_s`` the reaching term becomes ``-n sgn(y_dot_k)`` and the singular term 0, on it
the singular term takes its bounded value ``-iota1^2 phi phi'``), ``y_initial = "on_manifold"``
(``rho(0) = 0``), a connectivity attraction (``attraction_weight > 0``), actuation "thrust" (U through the
command shaper, with y, n, sigma frozen while a limit acts: conditional integration).

Timing (sample and hold): ``do_step(t, h)`` samples the inputs at t, writes the command held over
[t, t + h) with the internals it came from (rho, y, y_dot, n, sigma, F_bar, A at t), then advances
F_bar, n, sigma and y to t + h by forward Euler (the gain with the overshoot-free step). Initialisation
writes the same outputs for t0 without advancing.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from quadfleet.components import dispatch
from quadfleet.components.avoidance import attraction
from quadfleet.components.formation import leader_feedforward
from quadfleet.components.interface import ParameterSpec, Variable, var
from quadfleet.components.kernel import law, rows, select
from quadfleet.components.outer import (
    BRANCH_LIMITED,
    BRANCH_NO_LINK,
    BRANCH_NOMINAL,
    BRANCH_STRIP,
    STEP_TOO_LONG,
    FrameParams,
    FrameState,
    FrameWork,
    OuterLoop,
    frame_command,
    frame_data,
    frame_inputs,
    hover,
    isolated,
    outer_parameter_specs,
    validate_outer_parameters,
)
from quadfleet.components.sliding import (
    dual_layer_step,
    fixed_time_core,
    phi,
    phi_cubic_coefficients,
    phi_inverse,
    reaching_coefficient,
    strip_terms,
)
from quadfleet.components.vec import (
    add3,
    dot3,
    map3,
    mul3,
    put3,
    scale3,
    sign3,
    sub3,
    vec3,
    vector,
)
from quadfleet.errors import ScenarioError

# --- AFTNTSC gains (the paper's Simulation I, docs/deviations.md for the values it does not print) -------
AFTNTSC_OUTER_PARAMETERS: tuple[ParameterSpec, ...] = (
    ParameterSpec("k1", 0.05, "1/(m s)", "surface gain of e_p‖e_p‖", minimum=0.0),
    ParameterSpec("k2", 1.0, "m^0.5/s", "surface gain of g_ν(e_p)", minimum=0.0),
    ParameterSpec("lam1", 0.01, "s/m2", "reaching-law cubic gain Λ1", minimum=0.0),
    ParameterSpec("lam2", 0.85, "m^0.5/s^1.5", "reaching-law gain Λ2 (eq. 27)", minimum=0.0),
    ParameterSpec(
        "iota1", 10.0, "m/s", "y-surface gain ι1 (eq. 8; phi is dimensionless)", minimum=0.0, exclusive_minimum=True
    ),
    ParameterSpec("nu_e", 0.01, "m", "g_ν patch radius ν_e", minimum=0.0, exclusive_minimum=True),
    ParameterSpec(
        "nu0",
        0.01,
        "m/s",
        "θ patch radius ν0 of the reaching law",
        minimum=0.0,
        exclusive_minimum=True,
    ),
    ParameterSpec(
        "eps_y",
        0.05,
        "m",
        "φ regularisation half-width ε_y (regularised mode)",
        minimum=0.0,
        exclusive_minimum=True,
    ),
    ParameterSpec("beta", 0.99, "1", "adaptation safety factor β_or (eq. 20)", minimum=0.0, exclusive_minimum=True),
    ParameterSpec("mu", 1.5, "m/s2", "adaptation margin μ_or, also n(0)", minimum=0.0),
    ParameterSpec("sigma0", 0.5, "1", "first-layer constant σ0 (eq. 21)", minimum=0.0),
    ParameterSpec("gamma", 800.0, "1", "second-layer gain γ (eq. 22)", minimum=0.0),
    ParameterSpec("chi0", 0.01, "m/s2", "second-layer dead-band χ0", minimum=0.0),
    ParameterSpec(
        "tau",
        0.02,
        "s",
        "equivalent-control filter time constant τ1",
        minimum=0.0,
        exclusive_minimum=True,
    ),
    ParameterSpec("n_max", 20.0, "m/s2", "projection cap of the adaptive gain n", minimum=0.0),
    ParameterSpec("sigma_max", 1000.0, "1", "projection cap of σ", minimum=0.0),
    ParameterSpec(
        "y_initial",
        "zero",
        "",
        "y(0): 0, or on the manifold ρ(0) = 0",
        kind="str",
        choices=("zero", "on_manifold"),
    ),
    ParameterSpec(
        "singular_mode",
        "regularised",
        "",
        "regularised φ or the singular strip option S",
        kind="str",
        choices=("regularised", "strip"),
    ),
    ParameterSpec(
        "strip_epsilon",
        0.01,
        "m",
        "singular strip half-width ε_Ω (strip mode)",
        minimum=0.0,
        exclusive_minimum=True,
    ),
    ParameterSpec("strip_nu", 0.1, "m/s", "on-manifold band ν_s inside the strip (strip mode)", minimum=0.0),
    ParameterSpec("lump_gravity", False, "", "literal variant: gravity not compensated, left to n", kind="bool"),
    ParameterSpec(
        "attraction_weight",
        [0.0, 0.0, 0.0],
        "1",
        "connectivity-barrier attraction weight f3 per axis (0: off)",
        kind="array",
        shape=(3,),
        minimum=0.0,
    ),
    ParameterSpec(
        "attraction_inner_radius",
        13.0,
        "m",
        "connectivity barrier: zero below this distance",
        minimum=0.0,
    ),
    ParameterSpec(
        "attraction_outer_radius",
        18.0,
        "m",
        "connectivity barrier: communication radius",
        minimum=0.0,
        exclusive_minimum=True,
    ),
)


class AftntscParams(NamedTuple):
    frame: FrameParams
    k1: float
    k2: float
    nu_e: float
    iota1: float
    eps_y: float  # phi's cubic patch half-width (0: the exact phi, strip mode)
    c1: float  # the cubic's coefficients
    c3: float
    lam1: float
    lam2: float
    nu0: float
    beta: float
    mu: float
    sigma0: float
    gamma: float
    chi0: float
    tau: float
    n_max: float
    sigma_max: float
    lump_gravity: bool
    strip: bool
    strip_epsilon: float
    strip_nu: float
    attract: bool
    attraction_weight: np.ndarray  # (3,) f3
    attraction_inner: float
    attraction_outer: float
    on_manifold: bool  # y(0) with rho(0) = 0


class AftntscState(NamedTuple):
    frame: FrameState
    y: np.ndarray  # (N, 3)
    n_gain: np.ndarray  # (N,)
    sigma: np.ndarray  # (N,)
    f_bar: np.ndarray  # (N, 3)


class AftntscInputs(NamedTuple):
    position: np.ndarray
    velocity: np.ndarray
    quaternion: np.ndarray
    leader_position: np.ndarray
    leader_velocity: np.ndarray
    leader_acceleration: np.ndarray
    link_active: np.ndarray
    leader_link_active: np.ndarray


class AftntscOutputs(NamedTuple):
    thrust_vector: np.ndarray
    thrust: np.ndarray
    attitude_desired: np.ndarray
    rate_desired: np.ndarray
    rate_desired_dot: np.ndarray
    rho: np.ndarray
    y: np.ndarray
    y_dot: np.ndarray
    n_gain: np.ndarray
    sigma: np.ndarray
    switch_filtered: np.ndarray
    avoidance: np.ndarray
    branch: np.ndarray


class AftntscWork(NamedTuple):
    frame: FrameWork
    y_dot: np.ndarray  # (N, 3)
    switch: np.ndarray  # (N, 3) the filter's input n sgn(rho) (or the strip's push)


class AftntscData(NamedTuple):
    params: AftntscParams
    state: AftntscState
    inputs: AftntscInputs
    outputs: AftntscOutputs
    work: AftntscWork


@law
def surface(p: AftntscParams, w: AftntscWork, j):
    """``(y_dot, beta1, A, A_dot)`` of follower j (eq. 9, 11)."""
    core, beta1 = fixed_time_core(vec3(w.frame.e_p, j), vec3(w.frame.e_v, j), p.k1, p.k2, p.nu_e)
    A = vec3(w.frame.A, j)
    return sub3(add3(vec3(w.frame.e_v, j), core), A), beta1, A, vec3(w.frame.A_dot, j)


@law
def aftntsc_command(p: AftntscParams, s: AftntscState, u, y, w: AftntscWork, j) -> None:
    """Follower j's thrust vector (into ``w.frame.U``) and the internals of its evaluation (eq. 8, 23-29)."""
    fp = p.frame
    y_dot, beta1, A, A_dot = surface(p, w, j)
    y_j = vec3(s.y, j)
    ph, dph = map3(phi, y_j, (p.eps_y, p.c1, p.c3))
    rho = add3(y_dot, scale3(p.iota1, ph))
    gain = s.n_gain[j]
    switch = scale3(gain, sign3(rho))
    reach = add3(switch, scale3(reaching_coefficient(rho, p.lam1, p.lam2, p.nu0), rho))
    singular = scale3(p.iota1, mul3(dph, y_dot))
    branch = BRANCH_NOMINAL + 0.0 * gain
    if p.strip:  # the paper's per-axis switching in the singular strip (the exact phi)
        s0, r0, i0, o0 = strip_terms(y_j[0], y_dot[0], rho[0], dph[0], reach[0], gain, p.iota1, p.strip_epsilon,
                                     p.strip_nu)  # fmt: skip
        s1, r1, i1, o1 = strip_terms(y_j[1], y_dot[1], rho[1], dph[1], reach[1], gain, p.iota1, p.strip_epsilon,
                                     p.strip_nu)  # fmt: skip
        s2, r2, i2, o2 = strip_terms(y_j[2], y_dot[2], rho[2], dph[2], reach[2], gain, p.iota1, p.strip_epsilon,
                                     p.strip_nu)  # fmt: skip
        singular = vector(s0, s1, s2)
        reach = vector(r0, r1, r2)
        # the applied switching term, the filter's input: the push where it acts
        switch = vector(select(o0, r0, switch[0]), select(o1, r1, switch[1]), select(o2, r2, switch[2]))
        branch = select(np.logical_or(np.logical_or(i0, i1), i2), float(BRANCH_STRIP), branch)
    degree = s.frame.messages.degree[j]
    known = vector(0.0, 0.0, 0.0 if p.lump_gravity else 1.0)
    bracket = sub3(scale3(degree * fp.gravity, known), leader_feedforward(s.frame.messages, j))
    bracket = add3(add3(sub3(add3(bracket, beta1), A_dot), singular), reach)
    U = scale3(fp.mass[j] / select(degree > 0.0, degree, 1.0), bracket)
    alone = isolated(s.frame, j)
    U = select(alone, hover(fp, j, A_dot), U)
    switch = select(alone, vec3(s.f_bar, j), switch)  # F_bar held without information
    put3(w.frame.U, j, U)
    put3(w.switch, j, switch)
    put3(w.y_dot, j, y_dot)
    put3(y.rho, j, rho)
    put3(y.y, j, y_j)
    put3(y.y_dot, j, y_dot)
    y.n_gain[j] = gain
    y.sigma[j] = s.sigma[j]
    put3(y.switch_filtered, j, vec3(s.f_bar, j))
    put3(y.avoidance, j, A)
    y.branch[j] = select(alone, BRANCH_NO_LINK, branch)


@law
def advance(p: AftntscParams, s: AftntscState, w: AftntscWork, j, h: float, frozen) -> None:
    """F_bar, then n, sigma (dual layer) and y to t + h; n, sigma, y held where ``frozen`` (eq. 20-22)."""
    fb = add3(vec3(s.f_bar, j), scale3(h / p.tau, sub3(vec3(w.switch, j), vec3(s.f_bar, j))))
    put3(s.f_bar, j, fb)
    chi = s.n_gain[j] - np.sqrt(dot3(fb, fb)) * (1.0 / p.beta) - p.mu
    gain, sigma = dual_layer_step(s.n_gain[j], s.sigma[j], chi, h, p.sigma0, p.gamma, p.chi0, p.n_max, p.sigma_max)
    s.n_gain[j] = select(frozen, s.n_gain[j], gain)
    s.sigma[j] = select(frozen, s.sigma[j], sigma)
    y_j = vec3(s.y, j)
    put3(s.y, j, select(frozen, y_j, add3(y_j, scale3(h, vec3(w.y_dot, j)))))


@law
def aftntsc_inputs(d: AftntscData, initial: bool) -> None:
    """The frame's inputs and, with the attraction, its term in A."""
    p, s, u, w = d.params, d.state, d.inputs, d.work
    frame_inputs(p.frame, s.frame, w.frame, u, initial)
    if p.attract:
        m = s.frame.messages
        attraction(p.frame.graph.rows, m.weights, m.position, m.velocity, p.attraction_weight, p.attraction_inner,
                   p.attraction_outer, p.frame.floor.fraction, u.position, u.velocity, w.frame.A,
                   w.frame.A_dot)  # fmt: skip


@law
def aftntsc_initialize(d: AftntscData, t0: float) -> int:
    p, s, u, y, w = d.params, d.state, d.inputs, d.outputs, d.work
    aftntsc_inputs(d, True)
    for j in rows(p.frame.row_lo, p.frame.row_hi):
        s.n_gain[j] = p.mu
        s.sigma[j] = 0.0
        put3(s.f_bar, j, scale3(0.0, vec3(s.f_bar, j)))
        if p.on_manifold:  # y(0) with rho(0) = 0: phi(y) = -y_dot / iota1
            y_dot = surface(p, w, j)[0]
            target = scale3(-1.0 / p.iota1, y_dot)
            for c in range(3):
                s.y[j, c] = phi_inverse(target[c], p.eps_y, p.c1, p.c3)
        else:
            put3(s.y, j, scale3(0.0, vec3(s.y, j)))
        aftntsc_command(p, s, u, y, w, j)
    frame_command(p.frame, s.frame, w.frame, u, y, 0.0, True)
    for j in rows(p.frame.row_lo, p.frame.row_hi):
        y.branch[j] = select(w.frame.limited[j] > 0.0, BRANCH_LIMITED, y.branch[j])
    return 0


@law
def aftntsc_step(d: AftntscData, t: float, h: float) -> int:
    p, s, u, y, w = d.params, d.state, d.inputs, d.outputs, d.work
    if h > p.tau:
        return STEP_TOO_LONG
    aftntsc_inputs(d, False)
    for j in rows(p.frame.row_lo, p.frame.row_hi):
        aftntsc_command(p, s, u, y, w, j)
    frame_command(p.frame, s.frame, w.frame, u, y, h, False)
    for j in rows(p.frame.row_lo, p.frame.row_hi):
        limited = w.frame.limited[j] > 0.0
        y.branch[j] = select(limited, BRANCH_LIMITED, y.branch[j])
        advance(p, s, w, j, h, np.logical_or(limited, isolated(s.frame, j)))
    return 0


dispatch.register(AftntscData, aftntsc_initialize, aftntsc_step)


class OuterAftntsc(OuterLoop):
    """The AFTNTSC formation controller for N followers, sample-and-hold at the step h.

    Parameters: the shared outer-loop set (``outer.outer_parameter_specs``) plus
    :data:`AFTNTSC_OUTER_PARAMETERS`. Inputs: ``position``, ``velocity`` (N, 3), ``quaternion`` (N, 4),
    ``leader_position``, ``leader_velocity``, ``leader_acceleration`` (3,), and the optional
    ``link_active`` (N, N), ``leader_link_active`` (N,). Outputs: the shared command ports and the
    internals ``rho``, ``y``, ``y_dot``, ``n_gain``, ``sigma``, ``switch_filtered`` (F_bar), ``avoidance``
    (A), ``branch`` (0 nominal, 1 singular strip, 2 limited, 3 every link down: hover), all at the sample
    time t of the command.
    """

    PARAMETERS = outer_parameter_specs() + AFTNTSC_OUTER_PARAMETERS

    def _validate_parameters(self) -> None:
        validate_outer_parameters(self.name, self.params)
        P = self.params
        pre = f"{self.name}."
        if P["mu"] > P["n_max"]:
            raise ScenarioError(f"{pre}mu", P["mu"], f"n(0) = mu must not exceed n_max = {P['n_max']}")
        if P["attraction_outer_radius"] <= P["attraction_inner_radius"]:
            raise ScenarioError(
                f"{pre}attraction_outer_radius",
                P["attraction_outer_radius"],
                f"must exceed attraction_inner_radius = {P['attraction_inner_radius']}",
            )
        if np.any(P["attraction_weight"] > 0.0) and not P["barrier_clamp"] > 0.0:
            raise ScenarioError(
                f"{pre}barrier_clamp",
                P["barrier_clamp"],
                "the connectivity barrier (attraction_weight > 0) needs barrier_clamp > 0 (it is infinite "
                "at attraction_outer_radius)",
            )

    def extra_variables(self, n: int) -> list[Variable]:
        mu = self.params["mu"]
        return [
            var("rho", "output", (n, 3), "m/s", "sliding variable rho = y_dot + iota1 phi(y) (eq. 8)"),
            var("y", "output", (n, 3), "m", "dynamic variable y (eq. 11)"),
            var("y_dot", "output", (n, 3), "m/s", "y_dot = s0 - A (eq. 11)"),
            var("n_gain", "output", (n,), "m/s2", "adaptive switching gain n (eq. 20-22)", start=mu),
            var("sigma", "output", (n,), "1", "second-layer adaptive gain sigma (eq. 21-22)"),
            var("switch_filtered", "output", (n, 3), "m/s2", "filtered switching term F_bar (eq. 20)"),
        ]

    def _declare(self) -> list[Variable]:
        table = super()._declare()
        n = self.params["n_agents"]
        avoid = var("avoidance", "output", (n, 3), "m/s", "velocity-level safety term A (docs/deviations.md)")
        branch = var(
            "branch",
            "output",
            (n,),
            "1",
            "0 nominal, 1 singular strip, 2 command limited, 3 every link down (hover)",
            0,
            dtype="int64",
        )
        return [avoid if v.name == "avoidance" else branch if v.name == "branch" else v for v in table]  # fmt: skip

    def _build(self) -> AftntscData:
        P = self.params
        n = P["n_agents"]
        fp, fs, fw = frame_data(P, getattr(self, "rows", None))
        strip = P["singular_mode"] == "strip"
        eps = 0.0 if strip else float(P["eps_y"])
        c1, c3 = phi_cubic_coefficients(eps)
        params = AftntscParams(
            frame=fp, k1=float(P["k1"]), k2=float(P["k2"]), nu_e=float(P["nu_e"]), iota1=float(P["iota1"]),
            eps_y=eps, c1=c1, c3=c3, lam1=float(P["lam1"]), lam2=float(P["lam2"]), nu0=float(P["nu0"]),
            beta=float(P["beta"]), mu=float(P["mu"]), sigma0=float(P["sigma0"]), gamma=float(P["gamma"]),
            chi0=float(P["chi0"]), tau=float(P["tau"]), n_max=float(P["n_max"]), sigma_max=float(P["sigma_max"]),
            lump_gravity=bool(P["lump_gravity"]), strip=strip, strip_epsilon=float(P["strip_epsilon"]),
            strip_nu=float(P["strip_nu"]), attract=bool(np.any(P["attraction_weight"] > 0.0)),
            attraction_weight=np.array(P["attraction_weight"], dtype=float),
            attraction_inner=float(P["attraction_inner_radius"]), attraction_outer=float(P["attraction_outer_radius"]),
            on_manifold=P["y_initial"] == "on_manifold",
        )  # fmt: skip
        state = AftntscState(fs, np.zeros((n, 3)), np.full(n, float(P["mu"])), np.zeros(n), np.zeros((n, 3)))
        work = AftntscWork(fw, np.zeros((n, 3)), np.zeros((n, 3)))
        return AftntscData(params, state, self.ports(AftntscInputs, "input"), self.ports(AftntscOutputs, "output"),
                           work)  # fmt: skip

    def step_limit_message(self, h: float) -> str:
        return f"step h = {h} s exceeds the filter time constant tau = {self.params['tau']} s"
