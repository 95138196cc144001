"""AFTNTSC inner (attitude) loop of the paper, eq. (51)–(69), as restated and corrected in spec §3.

Per follower, with the attitude error ``Q~ = Q_d^-1 (x) Q`` (shortest rotation, ``eta~ >= 0``) and the
rate error ``w~ = w - R(Q~) w_d``:

    a_dot = k3 q~ |q~| + k4 g_nuq(q~) + w~                      (eq. 53, g patched as in spec §2.2)
    x     = a_dot + iota2 phi(a)                                (eq. 52, odd phi of spec §2.4)
    beta2 = [k3 J1(q~) + k4 Jg(q~)] q~_dot,  q~_dot = 1/2 (eta~ I + S(q~)) w~
    Gamma = I [ -beta2 + I^-1 (w x I w) - S(w~) R(Q~) w_d + R(Q~) w_d_dot - iota2 phi'(a) (.) a_dot
                - s sgn(x) - (L3/4)|x|^2 x - L4 2^(-3/4) theta(|x|) x ]

so that, with ``I w_dot = Gamma - w x I w + d``, the sliding variable obeys
``x_dot = -reaching_term(x) + I^-1 d`` (exact cancellation of every known term). ``lump_known`` drops the
gyroscopic and desired-rate terms (the printed eq. 56 leaves them in the unknown ``r_ir``). The switching
gain ``s(t)`` adapts by the clean dual-layer law of spec §2.8 / §3 driven by the low-pass filtered
switching term ``Gbar`` (filter constant ``tau``).

Singular handling (spec §3, §2.7): ``singular_mode = "regularised"`` (default) uses the C¹ cubic patch of
``phi`` on ``|a| < eps_a``; ``"strip"`` uses the exact ``phi`` and, per axis inside the strip
``|a_k| < strip_epsilon`` while off the manifold ``|x_k| > strip_nu``, replaces the singular term and the
reaching law by a switching push ``+s sgn(a_dot_k)`` that gives ``a_ddot_k = s sgn(a_dot_k)`` (a crosses the
strip); inside the strip on the manifold the singular term takes its bounded on-manifold value
``-iota2^2 phi'(a) phi(a)``. Spec §3 writes the push as ``-s sgn(a_dot_k)`` (copied from the outer loop,
where U enters with a minus sign); for the torque that sign gives ``a_ddot_k = -s sgn(a_dot_k)``, which
brakes a_dot instead of pushing a through, and is kept as ``strip_literal_sign = true``.

Discrete-time realisation (spec §7): ``do_step(t, h)`` samples the inputs at ``t``, evaluates the law
with the states at ``t`` and writes that evaluation (the torque held on ``[t, t + h)`` and the internals
that produced it) to the outputs, then advances the states ``a, s, b, Gbar`` to ``t + h`` by forward
Euler. ``exit_initialization_mode`` writes the same evaluation at ``t0``.

Speed (budget: well under 60 µs per ``do_step`` at N = 6): at this size a numpy call costs about
0.3-1 µs whatever its length, so the hot path minimises calls. The quaternion maps are the batched
kernels of ``quaternion`` (``error_rows``, ``rotation_rows``, ``vector_rate_rows``, ``cross_rows``: the
values of ``quaternion.error``, ``quaternion.rotation``, ``quaternion.derivative`` and ``np.cross``, 5-7
times faster at N = 6, from coefficient tables built from those very functions, tested equal), the
desired-rate terms those of ``inner_common.desired_rate_terms``. The sliding-mode math is
``sliding.fixed_time_core``, ``sliding.phi``, ``sliding.phi_times_dphi``, ``sliding.reaching_smooth`` and
``sliding.dual_layer_step``.
With ``QUADFLEET_NUMBA=1`` (``components/jit.py``) the regularised step runs as one numba kernel
(``jit_kernels.inner_step``); the numpy functions here remain the reference and the default.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from quadfleet.components import jit, quaternion
from quadfleet.components import legacy_sliding as sliding
from quadfleet.components.inner_common import desired_rate_terms
from quadfleet.components.interface import Component, ParameterSpec, Variable, var
from quadfleet.errors import ComponentError, ScenarioError

DEFAULT_INERTIA = (0.039, 0.039, 0.12)  # kg m^2, diagonal, spec §4.1


# --- small vector kernels --------------------------------------------------------------------------------
# The quaternion maps are the batched kernels of ``quaternion`` (one outer product and one matrix product
# with a coefficient table built from the shared functions each, 5-7 times faster than the general
# functions at N = 6); the names below are kept for existing callers.
error_quaternion = quaternion.error_rows  #: Q~ = Qd^-1 (x) Q with eta~ >= 0, (N, 4) -> (N, 4)
rotation_matrices = quaternion.rotation_rows  #: R(Q), (N, 4) -> (N, 3, 3)
vector_rate = quaternion.vector_rate_rows  #: q_dot = 1/2 (eta I + S(q)) w, (N, 4), (N, 3) -> (N, 3)
_cross = quaternion.cross_rows  #: a x b row-wise, (N, 3)
_P1 = np.array([1, 2, 0])  # cyclic index permutations: (a x b)_k = a_{k+1} b_{k+2} - a_{k+2} b_{k+1}
_P2 = np.array([2, 0, 1])
_ONES31 = np.ones((3, 1))


def _dot(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a . b row-wise as a column, (N, 3), (N, 3) -> (N, 1) (per-agent scalars broadcast over axes)."""
    return (a * b) @ _ONES31


def gyroscopic_coefficients(inertia: np.ndarray) -> np.ndarray:
    """K with I^-1 (w x I w) = K (.) [w2 w3, w3 w1, w1 w2] for diagonal I (N, 3): K1 = (I3 - I2)/I1, ..."""
    return (inertia.take(_P2, 1) - inertia.take(_P1, 1)) / inertia


# --- the law -----------------------------------------------------------------------------------------
class Gains(NamedTuple):
    """Resolved constants of the inner law (spec §3, §4.2 profile paper-D); see :func:`make_gains`."""

    k3: float
    k4: float
    lam3: float
    lam4: float
    iota2: float
    nu_q: float
    nu1: float
    eps_a: float  # cubic patch half-width of phi; 0 selects the exact phi (strip mode)
    lump_known: bool
    strip: bool
    strip_epsilon: float
    strip_nu: float
    push_sign: float  # +1: a_ddot = s sgn(a_dot) in the strip branch (push through); -1: as in spec §3


class Evaluation(NamedTuple):
    """One evaluation of the inner law at a sampling instant ((N, 3) unless stated)."""

    torque: np.ndarray
    x: np.ndarray
    a_dot: np.ndarray
    switch: np.ndarray  # s sgn(x): the input of the switching-term filter
    attitude_error: np.ndarray  # (N, 4)
    branch: np.ndarray  # (N,) int64: 0 nominal, 1 strip branch on some axis


def make_gains(p: dict) -> Gains:
    """Gains from a validated parameter dict."""
    strip = p["singular_mode"] == "strip"
    return Gains(
        p["k3"], p["k4"], p["lam3"], p["lam4"], p["iota2"], p["nu_q"], p["nu1"], 0.0 if strip else p["eps_a"],
        p["lump_known"], strip, p["strip_epsilon"], p["strip_nu"], -1.0 if p["strip_literal_sign"] else 1.0,
    )  # fmt: skip


def surface(
    Qe: np.ndarray, w_err: np.ndarray, a: np.ndarray, g: Gains
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(a_dot, x, phi'(a), beta2) of spec §3 for the error quaternion Q~ (N, 4), w~ and the state a (N, 3).

    ``a_dot = k3 q~|q~| + k4 g_nuq(q~) + w~`` (eq. 53, g with the C1 patch of spec §2.2),
    ``x = a_dot + iota2 phi(a)`` (eq. 52, phi regularised on |a| < eps_a, exact if eps_a = 0) and
    ``beta2 = [k3 J1(q~) + k4 Jg(q~)] q~_dot``, the rate of the surface core along the error kinematics
    ``q~_dot = 1/2 (eta~ I + S(q~)) w~`` (``sliding.fixed_time_core``, matrix-free).
    """
    core, beta2 = sliding.fixed_time_core(Qe[:, :3], vector_rate(Qe, w_err), g.k3, g.k4, g.nu_q)
    a_dot = core + w_err
    p, dp = sliding.phi(a, g.eps_a)
    return a_dot, g.iota2 * p + a_dot, dp, beta2


def evaluate(
    Q: np.ndarray,
    w: np.ndarray,
    Qd: np.ndarray,
    wd: np.ndarray,
    wd_dot: np.ndarray,
    a: np.ndarray,
    s: np.ndarray,
    inertia: np.ndarray,
    gyro: np.ndarray,
    g: Gains,
) -> Evaluation:
    """Torque and internals of spec §3 for the sampled inputs and the states (a, s) at the same instant.

    Q, Qd (N, 4); w, wd, wd_dot, a (N, 3); s (N, 1) (a column); inertia (N, 3) diagonal entries;
    gyro = :func:`gyroscopic_coefficients` (inertia); g from :func:`make_gains`.
    """
    Qe = error_quaternion(Qd, Q)
    desired = desired_rate_terms(Qe, w, wd, wd_dot)  # (w~, R w_d_dot - w~ x R w_d), None in Mode D
    w_err = w if desired is None else desired[0]

    a_dot, x, dp, beta2 = surface(Qe, w_err, a, g)

    # known terms (eq. 54): gyroscopic I^-1 (w x I w) and the desired-rate terms R w_d_dot - S(w~) R w_d
    if g.lump_known:
        known = -beta2
    else:
        known = gyro * (w.take(_P1, 1) * w.take(_P2, 1)) - beta2
        if desired is not None:
            known += desired[1]

    # reaching law (spec §2.6 with L3, L4, nu1 and the corrected theta); s sgn(x) also feeds the filter
    switch = s * np.sign(x)
    reach = switch + sliding.reaching_smooth(x, g.lam3, g.lam4, g.nu1)

    if not g.strip:
        torque = inertia * (known - reach - (g.iota2 * dp) * a_dot)
        return Evaluation(torque, x, a_dot, switch, Qe, _ZERO_BRANCH[len(Q)])
    in_strip = np.abs(a) < g.strip_epsilon
    push = in_strip & (np.abs(x) > g.strip_nu)
    # in the strip on the manifold: the bounded on-manifold value of iota2 phi'(a) a_dot (phi'(0) = inf is
    # masked before the product); off it (push) the singular term is not used at all
    dp = np.where(in_strip, 0.0, dp)
    singular = np.where(in_strip, -(g.iota2 * g.iota2) * sliding.phi_times_dphi(a), (g.iota2 * dp) * a_dot)
    # strip branch: no singular term, no reaching law, the push s sgn(a_dot) (a_ddot = s sgn(a_dot))
    pushed = known + (g.push_sign * s) * np.sign(a_dot)
    torque = inertia * np.where(push, pushed, known - reach - singular)
    return Evaluation(torque, x, a_dot, switch, Qe, push.any(axis=1).astype(np.int64))


class _ZeroBranch(dict):
    """Read-only int64 zero vectors by length (the branch output of the regularised mode)."""

    def __missing__(self, n: int) -> np.ndarray:
        z = np.zeros(n, dtype=np.int64)
        z.flags.writeable = False
        self[n] = z
        return z


_ZERO_BRANCH = _ZeroBranch()


def adaptation_step(
    s: np.ndarray,
    b: np.ndarray,
    gbar: np.ndarray,
    switch: np.ndarray,
    h: float,
    beta: float,
    mu: float,
    b0: float,
    varpi: float,
    xi0: float,
    tau: float,
    s_max: float,
    b_max: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One forward-Euler step of the dual-layer gain (spec §3, eq. 58-66 in the clean form of §2.8).

    ``xi = s - |Gbar|/beta - mu``; ``(s, b)`` by ``sliding.dual_layer_step`` (overshoot-free first layer,
    dead-band ``xi0`` on the second, caps ``s in [0, s_max]``, ``b in [0, b_max]``); filter
    ``tau Gbar_dot = s sgn(x) - Gbar``. All right-hand sides use the values at the start of the step.
    """
    xi = s - np.sqrt(_dot(gbar, gbar)) / beta - mu
    s_new, b_new = sliding.dual_layer_step(s, b, xi, h, b0, varpi, xi0, s_max, b_max)
    return s_new, b_new, gbar + (h / tau) * (switch - gbar)


# --- the component -------------------------------------------------------------------------------------
def _p(name, default, unit, description, **kw) -> ParameterSpec:
    return ParameterSpec(name, default, unit, description, **kw)


class InnerAftntsc(Component):
    """AFTNTSC attitude loop for N followers (spec §3): torque from attitude/rate errors, adaptive gain.

    Inputs ``quaternion``, ``attitude_desired`` (N, 4); ``angular_velocity``, ``rate_desired``,
    ``rate_desired_dot`` (N, 3). Outputs ``torque`` (N, 3) then the internals ``x``, ``a``, ``a_dot``,
    ``s_gain``, ``b_gain``, ``switch_filtered``, ``attitude_error``, ``branch``, all evaluated at the
    sampling instant of the last step (see the module docstring).
    """

    KIND = "inner"
    STATE = ("_a", "_s", "_b", "_gbar")
    PARAMETERS = (
        _p("n_agents", 6, "1", "number of followers N", kind="int", minimum=1),
        _p("inertia", [list(DEFAULT_INERTIA)], "kg.m2",
           "diagonal inertia, one row per follower (N, 3); a single row applies to all",
           kind="array", shape=(-1, 3), minimum=0.0, exclusive_minimum=True),
        _p("k3", 5.0, "1/s", "surface gain on q~|q~| (eq. 53, spec §4.2)", minimum=0.0),
        _p("k4", 5.0, "1/s", "surface gain on g_nuq(q~) (eq. 53, spec §4.2)", minimum=0.0),
        _p("lam3", 0.12, "s/rad2", "cubic reaching-law gain Lambda3 (eq. 68)", minimum=0.0),
        _p("lam4", 0.85, "rad^0.5/s^1.5", "fractional reaching-law gain Lambda4 (eq. 68)", minimum=0.0),
        _p("iota2", 10.0, "rad/s", "a-surface gain iota2 (eq. 52)", minimum=0.0),
        _p("nu_q", 0.01, "1", "C1 patch radius of g_nu on |q~| (spec §2.2)", minimum=0.0,
           exclusive_minimum=True),
        _p("nu1", 0.01, "1/s", "patch radius of theta in the reaching law (spec §2.6)", minimum=0.0,
           exclusive_minimum=True),
        _p("eps_a", 0.05, "rad", "cubic regularisation radius of phi(a) (spec §2.4)", minimum=0.0,
           exclusive_minimum=True),
        _p("beta", 0.99, "1", "adaptation safety factor beta_ir (eq. 61), in (0, 1]", minimum=0.0,
           exclusive_minimum=True),
        _p("mu", 1.5, "rad/s2", "adaptation margin mu_ir and s(0) (spec §4.2)", minimum=0.0,
           exclusive_minimum=True),
        _p("b0", 0.5, "1", "first-layer constant b0 (spec §4.2, printed r0)", minimum=0.0),
        _p("varpi", 800.0, "1", "second-layer gain varpi (eq. 63)", minimum=0.0),
        _p("xi0", 0.01, "rad/s2", "second-layer dead-band xi0 (eq. 63)", minimum=0.0),
        _p("tau", 0.02, "s", "time constant of the switching-term filter tau2 (spec §2.8)", minimum=0.0,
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
           "option S with -s sgn(a_dot_k) as written in spec §3 (a_ddot = -s sgn(a_dot): a stays in the "
           "strip while a_dot slides to 0) instead of the push +s sgn(a_dot_k)", kind="bool"),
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

    def _initialize(self, t0: float) -> None:
        p = self.params
        n = p["n_agents"]
        self._gains = make_gains(p)
        self._inertia = p["inertia"]
        self._gyro = gyroscopic_coefficients(p["inertia"])
        self._adapt = tuple(p[k] for k in ("beta", "mu", "b0", "varpi", "xi0", "tau", "s_max", "b_max"))
        self._h_max = 2.0 * p["tau"]  # forward-Euler stability limit of the switching-term filter
        self._a = np.zeros((n, 3))
        self._s = np.full((n, 1), p["mu"])  # per-agent scalars are kept as (N, 1) columns
        self._b = np.zeros((n, 1))
        self._gbar = np.zeros((n, 3))
        self._publish(self._evaluate())
        kernels = jit.kernels()
        self._kernels = None if self._gains.strip else kernels  # the strip option stays on the numpy path
        self._k_h = None

    def _evaluate(self) -> Evaluation:
        i = self.inputs
        return evaluate(
            i["quaternion"], i["angular_velocity"], i["attitude_desired"], i["rate_desired"],
            i["rate_desired_dot"], self._a, self._s, self._inertia, self._gyro, self._gains,
        )  # fmt: skip

    def _publish(self, ev: Evaluation) -> None:
        o = self.outputs
        o["torque"][...] = ev.torque
        o["x"][...] = ev.x
        o["a"][...] = self._a
        o["a_dot"][...] = ev.a_dot
        o["s_gain"][...] = self._s[:, 0]
        o["b_gain"][...] = self._b[:, 0]
        o["switch_filtered"][...] = self._gbar
        o["attitude_error"][...] = ev.attitude_error
        o["branch"][...] = ev.branch

    def _step(self, t: float, h: float) -> None:
        if not 0.0 < h < self._h_max:
            raise ComponentError(self.name, t, f"step h = {h} outside (0, 2 tau = {self._h_max})")
        if self._kernels is not None:
            self._step_compiled(h)
            return
        ev = self._evaluate()
        self._publish(ev)
        self._s, self._b, self._gbar = adaptation_step(self._s, self._b, self._gbar, ev.switch, h, *self._adapt)
        self._a = self._a + h * ev.a_dot

    def _step_compiled(self, h: float) -> None:
        """:meth:`_evaluate`, :meth:`_publish` and the state update in one ``jit_kernels`` call (see ``jit``)."""
        # the states are replaced, not changed in place, as on the numpy path
        a, s, b, gbar = (np.array(v, dtype=float) for v in (self._a, self._s, self._b, self._gbar))
        self._kernels.inner_step(*self.compiled_step_args(h, a, s, b, gbar))
        self.outputs["branch"].fill(0)
        self._a, self._s, self._b, self._gbar = a, s, b, gbar

    def compiled_step_args(self, h: float, a: np.ndarray, s: np.ndarray, b: np.ndarray, gbar: np.ndarray) -> tuple:
        """The arguments of ``jit_kernels.inner_step`` on the states given (updated in place by the kernel).

        Shared with the compiled loop (``jit_kernels.run_block``), which passes the component's own state arrays.
        """
        if h != self._k_h:
            g = self._gains
            c1, c3 = sliding.phi_cubic_coefficients(g.eps_a)
            adapt = [float(self.params[k]) for k in ("tau", "beta", "mu", "b0", "varpi", "xi0", "s_max", "b_max")]
            self._k_prm = np.array([g.k3, g.k4, g.nu_q, g.iota2, g.eps_a, c1, c3, g.lam3, g.lam4, g.nu1, h, *adapt])
            self._k_h = h
        i, o = self.inputs, self.outputs
        return (
            i["quaternion"], i["angular_velocity"], i["attitude_desired"], i["rate_desired"], i["rate_desired_dot"],
            self._inertia, self._gyro, self._k_prm, self._gains.lump_known, a, s, b, gbar, o["torque"], o["x"],
            o["a"], o["a_dot"], o["s_gain"], o["b_gain"], o["switch_filtered"], o["attitude_error"],
        )  # fmt: skip
