"""The AFTNTSC inner (attitude) loop of the paper, eq. (51)-(69), with the corrections of docs/deviations.md.

Per follower, with the tracking errors of ``quadfleet.components.attitude`` (``Q~ = Q_d^-1 (x) Q`` with
``eta~ >= 0``, ``w~ = w - R(Q~) w_d``, the feed-forward ``ff = R(Q~) w_d_dot - w~ x R(Q~) w_d``)::

    a_dot = k3 q~|q~| + k4 g_nuq(q~) + w~                        (eq. 53, g with the C1 patch)
    x     = a_dot + iota2 phi(a)                                 (eq. 52, the odd phi)
    beta2 = [k3 J1(q~) + k4 Jg(q~)] q~_dot,  q~_dot = 1/2 (eta~ I + S(q~)) w~
    Gamma = I [ff - beta2 - iota2 phi'(a) (.) a_dot - s sgn(x) - (L3/4)|x|^2 x - L4 2^(-3/4) theta(|x|) x]
            + w x (I w)                                          (eq. 54-57, 67-69)

so that, with ``I w_dot = Gamma - w x (I w) + d``, the sliding variable obeys
``x_dot = -s sgn(x) - reaching(x) + I^-1 d`` (every known term cancelled exactly). ``lump_known`` drops the
gyroscopic and desired-rate terms (``Gamma = I [-beta2 - ...]``, the printed eq. 56 leaves them in the
unknown ``r_ir``). The switching gain ``s`` adapts by the dual-layer law (eq. 58-66,
``sliding.dual_layer_step``) on ``xi = s - |Gbar|/beta - mu``, where ``Gbar`` is the switching term
``s sgn(x)`` low-pass filtered with the time constant ``tau`` (``tau Gbar_dot = s sgn(x) - Gbar``).

Singular handling: ``singular_mode = "regularised"`` (default) replaces ``phi`` on ``|a| < eps_a`` by the
odd cubic with the same value and slope at ``eps_a``; ``"strip"`` uses the exact ``phi`` and the per-axis
substitutions of ``sliding.strip_terms`` in the strip ``|a_k| < strip_epsilon``: off the manifold
(``|x_k| > strip_nu``) the singular term and the reaching law give way to the push ``+s sgn(a_dot_k)``
(``a_ddot_k = s sgn(a_dot_k)``: ``a`` crosses the strip; ``strip_literal_sign`` keeps the written sign
``-s sgn(a_dot_k)``, which brakes ``a_dot`` instead, docs/deviations.md), and on the manifold the
singular term takes its bounded value ``-iota2^2 phi(a) phi'(a)``. ``branch`` is 1 for a follower with
some axis pushed. Both modes run on the same kernels (``params.strip``).

Timing: ``do_step(t, h)`` samples the inputs at ``t``, evaluates the law with the states ``a, s, b, Gbar``
at ``t``, writes that evaluation (the torque held over ``[t, t + h)`` and the internals it came from) to
the outputs, then advances the states to ``t + h`` by forward Euler; it refuses a step outside
``0 < h < 2 tau`` (the stability limit of the filter). ``exit_initialization_mode`` writes the same
evaluation at ``t0`` from the initial states ``a = 0, s = mu, b = 0, Gbar = 0``.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from quadfleet.components import dispatch
from quadfleet.components.attitude import rigid_body_torque, tracking_errors
from quadfleet.components.interface import Component, ParameterSpec, Variable, var
from quadfleet.components.kernel import law, rows, select
from quadfleet.components.quaternion import quat_rate
from quadfleet.components.sliding import (
    dual_layer_step,
    fixed_time_core,
    phi,
    phi_cubic_coefficients,
    reaching_coefficient,
    strip_terms,
)
from quadfleet.components.vec import (
    add3,
    map3,
    mul3,
    norm3,
    put3,
    put4,
    scale3,
    sign3,
    sub3,
    vec3,
    vec4,
    vector,
    vector_part,
)
from quadfleet.errors import ComponentError, ScenarioError

DEFAULT_INERTIA = (0.039, 0.039, 0.12)  # kg m^2, diagonal

#: status of a step outside 0 < h < 2 tau
STEP_OUTSIDE = 1


# --- kernel data ----------------------------------------------------------------------------------------
class InnerAftntscParams(NamedTuple):
    inertia: np.ndarray  # (N, 3) kg m^2, the diagonal of I
    k3: float
    k4: float
    lam3: float
    lam4: float
    iota2: float
    nu_q: float
    nu1: float
    eps_a: float  # cubic patch half-width of phi; 0 (the exact phi) in strip mode
    phi_c1: float  # the cubic's coefficients (sliding.phi_cubic_coefficients(eps_a))
    phi_c3: float
    beta: float
    mu: float
    b0: float
    varpi: float
    xi0: float
    tau: float
    s_max: float
    b_max: float
    h_max: float  # 2 tau
    lump_known: bool
    strip: bool
    strip_epsilon: float
    strip_nu: float
    push_sign: float  # +1: the push s sgn(a_dot) in the strip; -1: strip_literal_sign


class InnerAftntscState(NamedTuple):
    a: np.ndarray  # (N, 3) rad, the dynamic surface state
    s: np.ndarray  # (N,) rad/s^2, the switching gain
    b: np.ndarray  # (N,) the second-layer gain
    gbar: np.ndarray  # (N, 3) rad/s^2, the filtered switching term


class InnerAftntscInputs(NamedTuple):
    quaternion: np.ndarray
    angular_velocity: np.ndarray
    attitude_desired: np.ndarray
    rate_desired: np.ndarray
    rate_desired_dot: np.ndarray


class InnerAftntscOutputs(NamedTuple):
    torque: np.ndarray
    x: np.ndarray
    a: np.ndarray
    a_dot: np.ndarray
    s_gain: np.ndarray
    b_gain: np.ndarray
    switch_filtered: np.ndarray
    attitude_error: np.ndarray
    branch: np.ndarray


class InnerAftntscWork(NamedTuple):
    pass


class InnerAftntscData(NamedTuple):
    params: InnerAftntscParams
    state: InnerAftntscState
    inputs: InnerAftntscInputs
    outputs: InnerAftntscOutputs
    work: InnerAftntscWork


# --- the laws -------------------------------------------------------------------------------------------
@law
def surface_phi(y, p: InnerAftntscParams):
    """``(phi(y), phi'(y))`` of the component: regularised on ``|y| < eps_a``, exact in strip mode."""
    return phi(y, p.eps_a, p.phi_c1, p.phi_c3)


@law
def attitude_surface(Qe, w_err, a, p: InnerAftntscParams):
    """``(a_dot, beta2, x, phi'(a))`` of eq. (52)-(53) for the error quaternion, the rate error and ``a``.

    ``a_dot = k3 q~|q~| + k4 g_nuq(q~) + w~``; ``beta2 = [k3 J1(q~) + k4 Jg(q~)] q~_dot``, the rate of the
    surface core along the error kinematics ``q~_dot = 1/2 (eta~ I + S(q~)) w~`` (eq. 2 on ``Q~``);
    ``x = a_dot + iota2 phi(a)``.
    """
    q_dot = vector_part(quat_rate(Qe, w_err))
    core, beta2 = fixed_time_core(vector_part(Qe), q_dot, p.k3, p.k4, p.nu_q)
    a_dot = add3(core, w_err)
    value, slope = map3(surface_phi, a, (p,))
    return a_dot, beta2, add3(scale3(p.iota2, value), a_dot), slope


@law
def aftntsc_torque(Q, w, Qd, wd, wd_dot, a, s, inertia, p: InnerAftntscParams):
    """The torque of eq. (54)-(57), (67)-(69) and its internals ``(Gamma, x, a_dot, s sgn(x), Q~, branch)``.

    ``Gamma = I [ff - beta2 - iota2 phi'(a) (.) a_dot - s sgn(x) - c(x) x] + w x (I w)`` with the reaching
    coefficient ``c(x) = (L3/4)|x|^2 + L4 2^(-3/4) theta(|x|)`` (``sliding.reaching_coefficient``);
    ``lump_known``: ``Gamma = I [-beta2 - ...]``. Strip mode: the substitutions of ``sliding.strip_terms``
    per axis, ``branch`` 1 where some axis is pushed.
    """
    Qe, w_err, ff = tracking_errors(Qd, Q, w, wd, wd_dot)
    a_dot, beta2, x, slope = attitude_surface(Qe, w_err, a, p)
    switch = scale3(s, sign3(x))
    reach = add3(switch, scale3(reaching_coefficient(x, p.lam3, p.lam4, p.nu1), x))
    singular = mul3(scale3(p.iota2, slope), a_dot)
    branch = 0
    if p.strip:
        push, i2, eps, nu = p.push_sign * s, p.iota2, p.strip_epsilon, p.strip_nu
        g0, r0, _, o0 = strip_terms(a[0], a_dot[0], x[0], slope[0], reach[0], push, i2, eps, nu)
        g1, r1, _, o1 = strip_terms(a[1], a_dot[1], x[1], slope[1], reach[1], push, i2, eps, nu)
        g2, r2, _, o2 = strip_terms(a[2], a_dot[2], x[2], slope[2], reach[2], push, i2, eps, nu)
        singular, reach = vector(g0, g1, g2), vector(r0, r1, r2)
        branch = select(np.logical_or(np.logical_or(o0, o1), o2), 1, 0)
    if p.lump_known:
        torque = mul3(inertia, sub3(sub3(scale3(-1.0, beta2), reach), singular))
    else:
        torque = rigid_body_torque(inertia, w, sub3(sub3(sub3(ff, beta2), reach), singular))
    return torque, x, a_dot, switch, Qe, branch


@law
def adaptation_step(s, b, gbar, switch, h: float, p: InnerAftntscParams):
    """One forward-Euler step of the dual-layer gain (eq. 58-66) and of the switching-term filter.

    ``xi = s - |Gbar|/beta - mu``; ``(s, b)`` by ``sliding.dual_layer_step`` (no step past ``xi = 0``, the
    dead band ``xi0`` on the second layer, ``s in [0, s_max]``, ``b in [0, b_max]``); ``tau Gbar_dot =
    s sgn(x) - Gbar``. Every right-hand side uses the values at the start of the step.
    """
    xi = s - norm3(gbar) / p.beta - p.mu
    s_new, b_new = dual_layer_step(s, b, xi, h, p.b0, p.varpi, p.xi0, p.s_max, p.b_max)
    return s_new, b_new, add3(gbar, scale3(h / p.tau, sub3(switch, gbar)))


@law
def aftntsc_control(d: InnerAftntscData, h: float, advance: bool) -> None:
    """Evaluate the law for every follower, write the outputs, then (``advance``) the states to t + h."""
    p, u, y, z = d.params, d.inputs, d.outputs, d.state
    for j in rows(0, u.quaternion.shape[0]):
        a, s, b, gbar = vec3(z.a, j), z.s[j], z.b[j], vec3(z.gbar, j)
        torque, x, a_dot, switch, Qe, branch = aftntsc_torque(
            vec4(u.quaternion, j), vec3(u.angular_velocity, j), vec4(u.attitude_desired, j),
            vec3(u.rate_desired, j), vec3(u.rate_desired_dot, j), a, s, vec3(p.inertia, j), p,
        )  # fmt: skip
        put3(y.torque, j, torque)
        put3(y.x, j, x)
        put3(y.a, j, a)
        put3(y.a_dot, j, a_dot)
        y.s_gain[j] = s
        y.b_gain[j] = b
        put3(y.switch_filtered, j, gbar)
        put4(y.attitude_error, j, Qe)
        y.branch[j] = branch
        if advance:
            s_new, b_new, gbar_new = adaptation_step(s, b, gbar, switch, h, p)
            put3(z.a, j, add3(a, scale3(h, a_dot)))
            z.s[j] = s_new
            z.b[j] = b_new
            put3(z.gbar, j, gbar_new)


@law
def inner_aftntsc_initialize(d: InnerAftntscData, t0: float) -> int:
    """The initial states ``a = 0, s = mu, b = 0, Gbar = 0`` and the evaluation at t0 (no advance)."""
    z = d.state
    for j in rows(0, z.s.shape[0]):
        for c in range(3):
            z.a[j, c] = 0.0
            z.gbar[j, c] = 0.0
        z.s[j] = d.params.mu
        z.b[j] = 0.0
    aftntsc_control(d, 0.0, False)
    return 0


@law
def inner_aftntsc_step(d: InnerAftntscData, t: float, h: float) -> int:
    """The evaluation at t (outputs), then the states to t + h; :data:`STEP_OUTSIDE` unless 0 < h < 2 tau."""
    if not (h > 0.0 and h < d.params.h_max):
        return STEP_OUTSIDE
    aftntsc_control(d, h, True)
    return 0


dispatch.register(InnerAftntscData, inner_aftntsc_initialize, inner_aftntsc_step)


# --- the component -------------------------------------------------------------------------------------
#: the parameters copied as they are into the kernel's params
_FLOAT_PARAMS = ("k3", "k4", "lam3", "lam4", "iota2", "nu_q", "nu1", "beta", "mu", "b0", "varpi", "xi0", "tau",
                 "s_max", "b_max", "strip_epsilon", "strip_nu")  # fmt: skip


def _p(name, default, unit, description, **kw) -> ParameterSpec:
    return ParameterSpec(name, default, unit, description, **kw)


class InnerAftntsc(Component):
    """AFTNTSC attitude loop for N followers: torque from the attitude and rate errors, adaptive gain.

    Inputs ``quaternion``, ``attitude_desired`` (N, 4); ``angular_velocity``, ``rate_desired``,
    ``rate_desired_dot`` (N, 3). Outputs ``torque`` (N, 3) then the internals ``x``, ``a``, ``a_dot``,
    ``s_gain``, ``b_gain``, ``switch_filtered``, ``attitude_error``, ``branch``, all evaluated at the
    sampling instant of the last step (see the module docstring).
    """

    KIND = "inner"
    PARAMETERS = (
        _p("n_agents", 6, "1", "number of followers N", kind="int", minimum=1),
        _p("inertia", [list(DEFAULT_INERTIA)], "kg.m2",
           "diagonal inertia, one row per follower (N, 3); a single row applies to all",
           kind="array", shape=(-1, 3), minimum=0.0, exclusive_minimum=True),
        _p("k3", 5.0, "1/s", "surface gain on q~|q~| (eq. 53)", minimum=0.0),
        _p("k4", 5.0, "1/s", "surface gain on g_nuq(q~) (eq. 53)", minimum=0.0),
        _p("lam3", 0.12, "s/rad2", "cubic reaching-law gain Lambda3 (eq. 68)", minimum=0.0),
        _p("lam4", 0.85, "rad^0.5/s^1.5", "fractional reaching-law gain Lambda4 (eq. 68)", minimum=0.0),
        _p("iota2", 10.0, "rad/s", "a-surface gain iota2 (eq. 52)", minimum=0.0),
        _p("nu_q", 0.01, "1", "C1 patch radius of g_nu on |q~| (docs/deviations.md)", minimum=0.0,
           exclusive_minimum=True),
        _p("nu1", 0.01, "1/s", "patch radius of theta in the reaching law (eq. 68)", minimum=0.0,
           exclusive_minimum=True),
        _p("eps_a", 0.05, "rad", "cubic regularisation radius of phi(a) (eq. 52)", minimum=0.0,
           exclusive_minimum=True),
        _p("beta", 0.99, "1", "adaptation safety factor beta_ir (eq. 61), in (0, 1]", minimum=0.0,
           exclusive_minimum=True),
        _p("mu", 1.5, "rad/s2", "adaptation margin mu_ir and s(0) (eq. 61)", minimum=0.0,
           exclusive_minimum=True),
        _p("b0", 0.5, "1", "first-layer constant b0 (eq. 58-66, printed r0)", minimum=0.0),
        _p("varpi", 800.0, "1", "second-layer gain varpi (eq. 63)", minimum=0.0),
        _p("xi0", 0.01, "rad/s2", "second-layer dead-band xi0 (eq. 63)", minimum=0.0),
        _p("tau", 0.02, "s", "time constant of the switching-term filter tau2 (docs/deviations.md)", minimum=0.0,
           exclusive_minimum=True),
        _p("s_max", 200.0, "rad/s2", "cap of the switching gain s", minimum=0.0, exclusive_minimum=True),
        _p("b_max", 1000.0, "1", "cap of the second-layer gain b", minimum=0.0),
        _p("lump_known", False, "1",
           "true: leave gyroscopic and desired-rate terms in the unknown (printed eq. 56)", kind="bool"),
        _p("singular_mode", "regularised", "1", "regularised phi (default) or the paper's strip switch",
           kind="str", choices=("regularised", "strip")),
        _p("strip_epsilon", 0.01, "rad", "half-width of the singular strip |a_k| < eps (option S)",
           minimum=0.0, exclusive_minimum=True),
        _p("strip_nu", 0.1, "rad/s", "manifold band |x_k| <= nu inside the strip (option S)", minimum=0.0),
        _p("strip_literal_sign", False, "1",
           "option S with the written -s sgn(a_dot_k) (a_ddot = -s sgn(a_dot): a stays in the strip while "
           "a_dot slides to 0; docs/deviations.md) instead of the push +s sgn(a_dot_k)", kind="bool"),
    )  # fmt: skip

    def _validate_parameters(self) -> None:
        p = self.params
        n = p["n_agents"]
        inertia = p["inertia"]
        if inertia.shape[0] == 1:
            inertia = np.repeat(inertia, n, axis=0)
        elif inertia.shape[0] != n:
            raise ScenarioError(f"{self.name}.inertia", inertia.tolist(), f"expected 1 or n_agents = {n} rows")
        p["inertia"] = inertia
        if p["k3"] + p["k4"] <= 0.0:
            raise ScenarioError(f"{self.name}.k4", p["k4"], "k3 and k4 must not both be 0")
        if p["beta"] > 1.0:
            raise ScenarioError(f"{self.name}.beta", p["beta"], "must be in (0, 1]")
        if p["mu"] > p["s_max"]:
            raise ScenarioError(f"{self.name}.mu", p["mu"], f"s(0) = mu must not exceed s_max = {p['s_max']}")

    def _declare(self) -> list[Variable]:
        n = self.params["n_agents"]
        unit_q = [0.0, 0.0, 0.0, 1.0]
        return [
            var("quaternion", "input", (n, 4), "1", "attitude Q = [q1 q2 q3 eta]", start=unit_q),
            var("angular_velocity", "input", (n, 3), "rad/s", "body rate w"),
            var("attitude_desired", "input", (n, 4), "1", "desired attitude Q_d", start=unit_q),
            var("rate_desired", "input", (n, 3), "rad/s", "desired rate w_d (desired body frame)"),
            var("rate_desired_dot", "input", (n, 3), "rad/s2", "desired angular acceleration"),
            var("torque", "output", (n, 3), "N.m", "control torque Gamma (body)"),
            var("x", "output", (n, 3), "rad/s", "sliding variable x = a_dot + iota2 phi(a) (eq. 52)"),
            var("a", "output", (n, 3), "rad", "dynamic surface state a"),
            var("a_dot", "output", (n, 3), "rad/s", "fixed-time surface a_dot (eq. 53)"),
            var("s_gain", "output", (n,), "rad/s2", "adaptive switching gain s", start=self.params["mu"]),
            var("b_gain", "output", (n,), "1", "second-layer gain b"),
            var("switch_filtered", "output", (n, 3), "rad/s2", "filtered switching term Gbar"),
            var("attitude_error", "output", (n, 4), "1", "Q~ = Q_d^-1 (x) Q, eta~ >= 0", start=unit_q),
            var("branch", "output", (n,), "1", "0 nominal, 1 strip branch", start=0, dtype="int64"),
        ]

    def _build(self) -> InnerAftntscData:
        p = self.params
        n = p["n_agents"]
        strip = p["singular_mode"] == "strip"
        eps = 0.0 if strip else float(p["eps_a"])
        c1, c3 = phi_cubic_coefficients(eps)
        f = {k: float(p[k]) for k in _FLOAT_PARAMS}
        params = InnerAftntscParams(
            inertia=np.ascontiguousarray(p["inertia"], dtype=float),
            eps_a=eps,
            phi_c1=c1,
            phi_c3=c3,
            h_max=2.0 * f["tau"],
            lump_known=bool(p["lump_known"]),
            strip=strip,
            push_sign=-1.0 if p["strip_literal_sign"] else 1.0,
            **f,
        )
        state = InnerAftntscState(np.zeros((n, 3)), np.full(n, f["mu"]), np.zeros(n), np.zeros((n, 3)))
        return InnerAftntscData(
            params,
            state,
            self.ports(InnerAftntscInputs, "input"),
            self.ports(InnerAftntscOutputs, "output"),
            InnerAftntscWork(),
        )

    def _failure(self, status: int, t: float, h: float) -> Exception:
        """A step outside the forward-Euler stability limit of the switching-term filter."""
        if status == STEP_OUTSIDE:
            h_max = self.kernel_data.params.h_max
            return ComponentError(self.name, t, f"step h = {h} outside (0, 2 tau = {h_max})")
        return super()._failure(status, t, h)
