"""AFTNTSC outer loop (formation / position control, paper eq. 8–29; spec §2, §4.2 profile ``paper-D``).

Per follower j, with the local errors of the consensus graph (spec §2.1, ``formation.local_errors``):

    s0   = e_v + k1 e_p‖e_p‖ + k2 g_ν(e_p)                       fixed-time surface core      (§2.2)
    β1   = [k1 J1(e_p) + k2 Jg(e_p)] e_v                           its rate along e_p           (§2.2)
    A, Ȧ = velocity-level APF (obstacles, repulsion, attraction)   safety term, exact rate      (§2.3 R-a)
    ẏ    = s0 − A,   ρ = ẏ + ι1 φ(y)                               dynamic variable, surface    (§2.4, §2.5)
    U    = (m/d̄)[ d̄ g e3 − b v̇0 + β1 − Ȧ + ι1 φ'(y) ⊙ ẏ + reaching_term(ρ, n) ]            (§2.7)

so that, with the plant m v̇ = m g e3 − U + d_F, ρ̇ = −reaching_term(ρ, n) + r_or (§2.6), where the lumped
unknown r_or = d̄ d_F/m − Σ a_ji v̇_i (neighbours' accelerations are not communicated) is dominated by the
adaptive gain n(t) of the dual-layer law (§2.8): τ dF̄/dt = n sgn(ρ) − F̄, χ = n − ‖F̄‖/β − μ.

Options: ``lump_gravity`` (the printed variant: d̄ g e3 is left out of U and must be absorbed by n),
``singular_mode = "strip"`` (exact φ with the paper's per-axis switching in the singular strip
|y_k| < ε_Ω, spec §2.7 option S) instead of the regularised φ, ``y_initial = "on_manifold"`` (y(0) with
ρ(0) = 0), ``actuation = "thrust"`` (U shaped into thrust and attitude commands by
``attitude_command.AttitudeCommandShaper``, with conditional integration: y, n, σ frozen while a shaping
limit is active, spec §2.10).

Information pattern: follower j uses its own state, its graph neighbours' positions and velocities
(through the local errors), the leader's p0, v0, v̇0 if pinned, the obstacles, and — only for the
default all-pairs repulsion (``repulsion_pairs = "all"``, sensing-based, spec §2.3) — the positions and
velocities of every vehicle inside its repulsion band. A failed link (optional inputs ``link_active``,
``leader_link_active``, docs/faults.md) drops the neighbour from the law (``on_link_failure = "drop"``, the
active graph) or leaves the receiver with the last value it delivered (``"hold"``, ``outer_common.LinkHold``).

Timing (sample and hold, spec §7): ``do_step(t, h)`` samples the inputs at t, writes the command held over
[t, t + h) together with the internals it was computed from (ρ, y, ẏ, n, σ, F̄, A at t), and then
advances y, n, σ, F̄ to t + h by forward Euler (the gains with the overshoot-free step of §2.8). Under the
Gauss–Seidel order outer → inner → plant this has no exchange delay. ``exit_initialization_mode`` writes
the same outputs for t0 without advancing the states.

Speed: with the numba kernels (``components/jit.py``, the default when numba is installed) ``do_step`` runs
the same law as two compiled kernels (``jit_kernels.outer_evaluate`` / ``outer_advance``) for the regularised
φ without attraction; the numpy methods here remain the reference. The kernel takes H in CSR and the
repulsion candidates as neighbour lists: all pairs below ``outer_common.SPARSE_MIN_AGENTS`` followers,
``neighbours.VerletLists`` (R_c plus ``NEIGHBOUR_SKIN``) from there, O(N) per step and bit-identical to the
all-pairs loops (docs/scaling.md).
"""

from __future__ import annotations

import numpy as np

from quadfleet.components import jit, neighbours
from quadfleet.components import legacy_sliding as sliding
from quadfleet.components.interface import Component, ParameterSpec, Variable, var
from quadfleet.components.outer_common import (
    BRANCH_NO_LINK,
    NEIGHBOUR_SKIN,
    CommandOutput,
    OuterSetup,
    attach_link_hold,
    outer_parameter_specs,
    outer_variables,
    validate_outer_parameters,
)
from quadfleet.errors import ComponentError, ScenarioError

# --- AFTNTSC-specific gains (spec §4.2, profile paper-D) ------------------------------------------------
AFTNTSC_OUTER_PARAMETERS: tuple[ParameterSpec, ...] = (
    ParameterSpec("k1", 0.05, "1/(m s)", "surface gain of e_p‖e_p‖ (§2.2, §4.2)", minimum=0.0),
    ParameterSpec("k2", 1.0, "m^0.5/s", "surface gain of g_ν(e_p) (§2.2, §4.2)", minimum=0.0),
    ParameterSpec("lam1", 0.01, "s/m2", "reaching-law cubic gain Λ1 (§2.6, §4.2)", minimum=0.0),
    ParameterSpec("lam2", 0.85, "m^0.5/s^1.5", "reaching-law gain Λ2 (§2.6, eq. 27)", minimum=0.0),
    ParameterSpec(
        "iota1", 10.0, "m/s", "y-surface gain ι1 (eq. 8; φ is dimensionless)", minimum=0.0, exclusive_minimum=True
    ),
    ParameterSpec("nu_e", 0.01, "m", "g_ν patch radius ν_e (§2.2)", minimum=0.0, exclusive_minimum=True),
    ParameterSpec(
        "nu0",
        0.01,
        "m/s",
        "θ patch radius ν0 of the reaching law (§2.6)",
        minimum=0.0,
        exclusive_minimum=True,
    ),
    ParameterSpec(
        "eps_y",
        0.05,
        "m",
        "φ regularisation half-width ε_y (§2.4, regularised mode)",
        minimum=0.0,
        exclusive_minimum=True,
    ),
    ParameterSpec("beta", 0.99, "1", "adaptation safety factor β_or (eq. 20)", minimum=0.0, exclusive_minimum=True),
    ParameterSpec("mu", 1.5, "m/s2", "adaptation margin μ_or, also n(0) (§2.8, §4.2)", minimum=0.0),
    ParameterSpec("sigma0", 0.5, "1", "first-layer constant σ0 (eq. 21)", minimum=0.0),
    ParameterSpec("gamma", 800.0, "1", "second-layer gain γ (eq. 22)", minimum=0.0),
    ParameterSpec("chi0", 0.01, "m/s2", "second-layer dead-band χ0 (§2.8)", minimum=0.0),
    ParameterSpec(
        "tau",
        0.02,
        "s",
        "equivalent-control filter time constant τ1 (§2.8)",
        minimum=0.0,
        exclusive_minimum=True,
    ),
    ParameterSpec("n_max", 20.0, "m/s2", "projection cap of the adaptive gain n (§2.8)", minimum=0.0),
    ParameterSpec("sigma_max", 1000.0, "1", "projection cap of σ (§2.8)", minimum=0.0),
    ParameterSpec(
        "y_initial",
        "zero",
        "",
        "y(0): 0, or on the manifold ρ(0) = 0 (§2.8)",
        kind="str",
        choices=("zero", "on_manifold"),
    ),
    ParameterSpec(
        "singular_mode",
        "regularised",
        "",
        "regularised φ (§2.4) or the singular strip option S (§2.7)",
        kind="str",
        choices=("regularised", "strip"),
    ),
    ParameterSpec(
        "strip_epsilon",
        0.01,
        "m",
        "singular strip half-width ε_Ω (strip mode, §2.7)",
        minimum=0.0,
        exclusive_minimum=True,
    ),
    ParameterSpec("strip_nu", 0.1, "m/s", "on-manifold band ν_s inside the strip (strip mode, §2.7)", minimum=0.0),
    ParameterSpec("lump_gravity", False, "", "literal variant: gravity not compensated, left to n (§2.7)", kind="bool"),
    ParameterSpec(
        "attraction_weight",
        [0.0, 0.0, 0.0],
        "1",
        "connectivity-barrier attraction weight f3 per axis (§4.3 item 6; 0 = off)",
        kind="array",
        shape=(3,),
        minimum=0.0,
    ),
    ParameterSpec(
        "attraction_inner_radius",
        13.0,
        "m",
        "connectivity barrier: zero below this distance (§4.3 item 6)",
        minimum=0.0,
    ),
    ParameterSpec(
        "attraction_outer_radius",
        18.0,
        "m",
        "connectivity barrier: communication radius (§4.3 item 6)",
        minimum=0.0,
        exclusive_minimum=True,
    ),
)


# --- pure math -------------------------------------------------------------------------------------------
def connectivity_barrier(d: np.ndarray, r: float, R: float, clamp: float) -> tuple[np.ndarray, np.ndarray]:
    """B̃(d; r, R) = 4(R² − r²)(d² − r²)/(R² − d²)³ on (r, R), 0 for d ≤ r, and dB̃/dd (spec §4.3 item 6).

    dB̃/dd = 8 d (R² − r²)(R² + 2d² − 3r²)/(R² − d²)⁴. B̃ is infinite at the communication radius R, so it
    is evaluated at d_eff = min(d, R − clamp (R − r)) and kept active beyond (the mirror image of the
    obstacle-barrier guard of §1.5); dB̃/dd = 0 where the clamp is active. ``clamp`` must be in (0, 1).
    """
    d = np.asarray(d, dtype=float)
    ceiling = R - clamp * (R - r)
    clamped = d > ceiling
    de = np.minimum(d, ceiling)
    active = de > r
    K = R * R - r * r
    d2 = de * de
    w = R * R - d2
    B = np.where(active, 4.0 * K * (d2 - r * r) / (w * w * w), 0.0)
    dB = np.where(active & ~clamped, 8.0 * de * K * (R * R + 2.0 * d2 - 3.0 * r * r) / (w * w * w * w), 0.0)
    return B, dB


def attraction_apf(
    positions: np.ndarray,
    velocities: np.ndarray,
    adjacency: np.ndarray,
    inner: float,
    outer: float,
    weight: np.ndarray,
    clamp: float,
    neighbour_positions: np.ndarray | None = None,
    neighbour_velocities: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Attraction part of A_j and Ȧ_j: −Σ_i a_ji f3 ⊙ B̃(m_ji)(p_j − p_i) and its time derivative (§2.3).

    Neighbours only (a_ji), Jacobian of B̃(d) r is B̃ I + (B̃'/d) r rᵀ. Shapes (N, 3) -> (N, 3), (N, 3).
    ``neighbour_positions`` / ``neighbour_velocities`` (N, N, 3): the values of sender i as follower j has
    them (``on_link_failure = "hold"``: held over a failed link, docs/faults.md) instead of the current ones.
    """
    nb_p = positions[None, :, :] if neighbour_positions is None else neighbour_positions
    nb_v = velocities[None, :, :] if neighbour_velocities is None else neighbour_velocities
    rel_p = positions[:, None, :] - nb_p
    rel_v = velocities[:, None, :] - nb_v
    d = np.sqrt(np.sum(rel_p * rel_p, axis=-1))
    if not np.any((d > inner) & (adjacency > 0.0)):  # no neighbour pair in the band: exactly zero
        z = np.zeros_like(positions)
        return z, z.copy()
    B, dB = connectivity_barrier(d, inner, outer, clamp)
    B = B * adjacency
    dB = dB * adjacency
    radial = np.sum(rel_p * rel_v, axis=-1)
    safe_d = np.where(d > 0.0, d, 1.0)
    term = B[..., None] * rel_p
    term_dot = B[..., None] * rel_v + (dB / safe_d * radial)[..., None] * rel_p
    return -weight * term.sum(axis=1), -weight * term_dot.sum(axis=1)


def strip_control_terms(
    y: np.ndarray,
    y_dot: np.ndarray,
    rho: np.ndarray,
    dphi: np.ndarray,
    reach: np.ndarray,
    gain: np.ndarray,
    iota1: float,
    strip_epsilon: float,
    strip_nu: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Per-axis singular-strip switching of spec §2.7 option (S); returns (singular, reach, in_strip, off).

    ``singular`` replaces ι1 φ'(y) ⊙ ẏ and ``reach`` the reaching term in the bracket of U:
    in Ω_k = {|y_k| < ε_Ω} off the manifold (|ρ_k| > ν_s, mask ``off``): singular 0, reach −n sgn(ẏ_k)
    (so that ÿ_k = n sgn(ẏ_k) + r_k: |ẏ_k| does not decrease and the strip is crossed); in Ω_k on the
    manifold: singular −ι1² φ(y_k)φ'(y_k) (its bounded on-manifold value), nominal reach; elsewhere the
    nominal terms with the exact φ. ``dphi`` is the exact φ' (its inf at y = 0 is never used).
    """
    in_strip = np.abs(y) < strip_epsilon
    off = in_strip & (np.abs(rho) > strip_nu)
    nominal = iota1 * np.where(in_strip, 0.0, dphi) * y_dot
    if in_strip.any():
        on_value = np.where(off, 0.0, (-iota1 * iota1) * sliding.phi_times_dphi(y))
        singular = np.where(in_strip, on_value, nominal)
        reach = np.where(off, -gain[:, None] * np.sign(y_dot), reach)
    else:
        singular = nominal
    return singular, reach, in_strip, off


def _csr_lists(mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(indptr, indices), int64, of the True entries of an (N, N) mask, each row's columns ascending."""
    rows, cols = np.nonzero(mask)  # row-major: rows, then columns, ascending
    indptr = np.zeros(len(mask) + 1, dtype=np.int64)
    np.cumsum(np.bincount(rows, minlength=len(mask)), out=indptr[1:])
    return indptr, cols.astype(np.int64)


class OuterAftntsc(Component):
    """The AFTNTSC formation controller for N followers (spec §2), sample-and-hold at the step h.

    Parameters: the shared outer-loop set (``outer_common.outer_parameter_specs``) plus
    :data:`AFTNTSC_OUTER_PARAMETERS`. Inputs: ``position``, ``velocity`` (N,3), ``quaternion`` (N,4),
    ``leader_position``, ``leader_velocity``, ``leader_acceleration`` (3,), and the optional
    ``link_active`` (N,N), ``leader_link_active`` (N,) (a failed link: ``on_link_failure`` "drop" the neighbour,
    the active graph, or "hold" its last value; docs/faults.md). Outputs: the shared command
    ports (``outer_common.CommandOutput``) and the internals ``rho``, ``y``, ``y_dot``, ``n_gain``,
    ``sigma``, ``switch_filtered`` (F̄), ``avoidance`` (A), ``branch`` (0 nominal, 1 singular strip,
    2 limited, 3 every link down: hover), all at the sample time t of the command.
    """

    KIND = "outer"
    PARAMETERS = outer_parameter_specs() + AFTNTSC_OUTER_PARAMETERS
    STATE = ("y", "n_gain", "sigma", "f_bar", "_command")  # + "_hold" under "hold" (LinkHold)

    # --- instantiation ------------------------------------------------------------------------------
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

    def _declare(self) -> list[Variable]:
        P = self.params
        n = P["n_agents"]
        self._setup = OuterSetup(P)
        self._command = CommandOutput(P)
        attach_link_hold(self)  # the receiver's memory under "hold" (state); None under "drop"
        shared = [v for v in outer_variables(n) if v.name not in ("avoidance", "branch")]
        return shared + [
            var("rho", "output", (n, 3), "m/s", "sliding variable rho = y_dot + iota1 phi(y) (eq. 8, §2.5)"),
            var("y", "output", (n, 3), "m", "dynamic variable y (eq. 11, §2.4)"),
            var("y_dot", "output", (n, 3), "m/s", "y_dot = s0 - A (eq. 11)"),
            var("n_gain", "output", (n,), "m/s2", "adaptive switching gain n (§2.8)", start=P["mu"]),
            var("sigma", "output", (n,), "1", "second-layer adaptive gain sigma (§2.8)"),
            var("switch_filtered", "output", (n, 3), "m/s2", "filtered switching term F_bar (§2.8)"),
            var("avoidance", "output", (n, 3), "m/s", "velocity-level safety term A (§2.3 R-a)"),
            var(
                "branch",
                "output",
                (n,),
                "1",
                "0 nominal, 1 singular strip, 2 command limited, 3 every link down (hover)",
                0,
                dtype="int64",
            ),
        ]

    # --- lifecycle ----------------------------------------------------------------------------------
    def _initialize(self, t0: float) -> None:
        P = self.params
        s = self._setup
        n = s.n
        s.reset_links()  # the constants below are the fixed graph's; the active graph is applied after them
        d_bar = s.d_bar
        self._known = np.zeros((n, 3))  # d_bar g e3 (0 with lump_gravity); - b v0_dot added per step
        if not P["lump_gravity"]:
            self._known[:, 2] = d_bar * s.gravity
        self._pin_col = s.pinning[:, None].copy()
        self._m_over_d = (s.mass / d_bar)[:, None]
        self._nominal_terms = (self._known, self._pin_col, self._m_over_d)
        self._apply_links(initial=True)
        self._attract = bool(np.any(P["attraction_weight"] > 0.0))
        self._strip = P["singular_mode"] == "strip"
        self._phi_eps = 0.0 if self._strip else P["eps_y"]
        self.n_gain = np.full(n, float(P["mu"]))
        self.sigma = np.zeros(n)
        self.f_bar = np.zeros((n, 3))
        self.y = np.zeros((n, 3))
        if P["y_initial"] == "on_manifold":
            self.y = sliding.phi_inverse(-self.surface_terms()[0] / P["iota1"], self._phi_eps)
        U = self.evaluate()
        inp = self.inputs
        limited = self._command.initialize(U, inp["quaternion"], self.outputs, inp["position"], inp["velocity"])
        self._write_branch(limited)
        self._mark_isolated(None)
        self._setup_kernels()

    def _step(self, t: float, h: float) -> None:
        if h > self.params["tau"]:
            raise ComponentError(
                self.name, t, f"step h = {h} s exceeds the filter time constant tau = {self.params['tau']} s"
            )
        all_up = self._apply_links()
        if self._kernels is not None and all_up:  # the kernels know the fixed graph only
            self._step_compiled(h)
            return
        U = self.evaluate()
        inp = self.inputs
        limited = self._command.step(U, inp["quaternion"], h, self.outputs, inp["position"], inp["velocity"])
        self._advance(h, self._mark_isolated(limited if self._write_branch(limited) else None))

    # --- link failures (docs/faults.md: "drop the neighbour" or "hold the last value") -----------------
    def _apply_links(self, initial: bool = False) -> bool:
        """Put the law on the link state of the inputs; True when every link is up.

        ``on_link_failure = "hold"``: the graph and the constants stay the fixed ones, ``self._hold``
        receives the step's messages (``initial``: its memory starts with the inputs at t0) and
        :meth:`_surface` / :meth:`evaluate` use the held ones. ``"drop"``: ``OuterSetup.apply_links``
        switches H and d_bar; here the per-follower constants of the bracket follow: d_bar(t) g e3, b(t)
        and m/d_bar(t) (d_bar = 1 for an isolated follower, whose row is then replaced by hover in
        :meth:`evaluate`). Every link up: the constants built at initialisation.
        """
        s = self._setup
        inp = self.inputs
        if self._hold is not None:
            return s.receive(inp, self._hold, initial)
        was_nominal = s.links_nominal
        if s.apply_links(inp["link_active"], inp["leader_link_active"]):
            if not was_nominal:
                self._known, self._pin_col, self._m_over_d = self._nominal_terms
            return True
        if not s.links_changed:
            return False  # the same outage as at the last step: the constants are those already set
        known = np.zeros((s.n, 3))
        if not self.params["lump_gravity"]:
            known[:, 2] = s.d_bar * s.gravity
        self._known = known
        self._pin_col = s.active_pinning[:, None]
        self._m_over_d = -s._neg_m_over_d  # m / d_bar(t), exactly
        return False

    def _mark_isolated(self, freeze: np.ndarray | None) -> np.ndarray | None:
        """branch = 3 for followers hearing nobody; returns ``freeze`` extended by them (y, n, sigma held)."""
        iso = self._setup.isolated
        if iso is None:
            return freeze
        self.outputs["branch"][iso] = BRANCH_NO_LINK
        return iso if freeze is None else freeze | iso

    # --- optional compiled step (numba, ``jit``): same law, one call for evaluate and one for advance -----
    def _setup_kernels(self) -> None:
        """Use the numba kernels when available and the options are theirs (regularised phi, no attraction)."""
        kernels = jit.kernels()
        if kernels is None or self._strip or self._attract:
            self._kernels = None
            return
        P = self.params
        s = self._setup
        c1, c3 = sliding.phi_cubic_coefficients(self._phi_eps)
        names = ("k1", "k2", "nu_e", "iota1")
        self._k_eval = np.array([*(P[k] for k in names), self._phi_eps, c1, c3, P["lam1"], P["lam2"], P["nu0"],
                                 s.clamp, s.repulsion_inner, s.repulsion_outer])  # fmt: skip
        self._k_pin = np.ascontiguousarray(self._pin_col[:, 0])
        self._k_m_over_d = np.ascontiguousarray(self._m_over_d[:, 0])
        self._k_U = np.zeros((s.n, 3))
        self._k_switch = np.zeros((s.n, 3))
        self._k_none = np.zeros(s.n, dtype=bool)
        self._k_h = None
        self._k_H = None  # (H object, its CSR arrays): rebuilt when OuterSetup.apply_links replaces H
        if s.sparse:  # candidates within R_c + skin, rebuilt when some follower has moved skin / 2
            self._k_lists = neighbours.VerletLists(s.repulsion_outer, NEIGHBOUR_SKIN)
            self._k_pairs = None
        else:  # constant: every pair with a non-zero weight, rows ascending (the all-pairs loop)
            self._k_lists = None
            self._k_pairs = _csr_lists(s.pair_weights != 0.0)
        self._kernels = kernels

    def _kernel_graph(self) -> tuple[np.ndarray, ...]:
        """(H_ptr, H_idx, H_val, nb_ptr, nb_idx) for ``outer_evaluate``: H in CSR, the repulsion candidates.

        The CSR arrays hold the entries of the current ``H`` (the fixed graph's: the kernels run only
        while every link is up) and the candidate lists a superset of the pairs within R_c in ascending
        order, so the kernel adds the same non-zero terms in the same order as loops over all i: the
        cache changes the cost, never the values, and is no part of the state (docs/scaling.md).
        """
        s = self._setup
        if self._k_H is None or self._k_H[0] is not s.H:
            self._k_H = (s.H, *neighbours.csr_arrays(s.H))
        nb = self._k_pairs if self._k_lists is None else self._k_lists.lists(self.inputs["position"])
        return (*self._k_H[1:], *nb)

    def _step_compiled(self, h: float) -> None:
        """:meth:`evaluate`, the command output and :meth:`_advance` with ``jit_kernels`` (see ``jit``)."""
        inp, out = self.inputs, self.outputs
        # the states are replaced, not changed in place, as on the numpy path
        y, n_gain = np.array(self.y, dtype=float), np.array(self.n_gain, dtype=float)
        sigma, f_bar = np.array(self.sigma, dtype=float), np.array(self.f_bar, dtype=float)
        if self._command.shaper is None:  # actuation "force": the whole step in one kernel
            self._kernels.outer_step_force(*self.compiled_step_args(h, y, n_gain, sigma, f_bar))
            self.y, self.n_gain, self.sigma, self.f_bar = y, n_gain, sigma, f_bar
            return
        self._kernels.outer_evaluate(*self._evaluate_args(y, n_gain, sigma, f_bar))
        out["branch"].fill(0)
        limited = self._command.step(self._k_U, inp["quaternion"], h, out, inp["position"], inp["velocity"])
        if not self._write_branch(limited):
            limited = self._k_none
        self._kernels.outer_advance(self._advance_parameters(h), self._k_switch, out["y_dot"], limited, y, n_gain,
                                    sigma, f_bar)  # fmt: skip
        self.y, self.n_gain, self.sigma, self.f_bar = y, n_gain, sigma, f_bar

    def _advance_parameters(self, h: float) -> np.ndarray:
        """[h, tau, beta, mu, sigma0, gamma, chi0, n_max, sigma_max] for ``outer_advance`` (cached per h)."""
        if h != self._k_h:
            names = ("tau", "beta", "mu", "sigma0", "gamma", "chi0", "n_max", "sigma_max")
            self._k_adv = np.array([h, *(float(self.params[k]) for k in names)])
            self._k_h = h
        return self._k_adv

    def _evaluate_args(self, y: np.ndarray, n_gain: np.ndarray, sigma: np.ndarray, f_bar: np.ndarray) -> tuple:
        """The arguments of ``jit_kernels.outer_evaluate`` on the states given (updated by the caller)."""
        s = self._setup
        inp, out = self.inputs, self.outputs
        H_ptr, H_idx, H_val, nb_ptr, nb_idx = self._kernel_graph()
        return (
            inp["position"], inp["velocity"], inp["leader_position"], inp["leader_velocity"],
            inp["leader_acceleration"], H_ptr, H_idx, H_val, s.offsets, s.obstacle_centers, s.obstacle_inner,
            s.obstacle_outer, s.pair_weights, nb_ptr, nb_idx, self._known, self._k_pin, self._k_m_over_d,
            s.obstacle_weight, s.repulsion_weight, self._k_eval, y, n_gain, sigma, f_bar, self._k_U, out["rho"],
            out["y"], out["y_dot"], out["n_gain"], out["sigma"], out["switch_filtered"], out["avoidance"],
            self._k_switch,
        )  # fmt: skip

    def compiled_step_args(
        self, h: float, y: np.ndarray, n_gain: np.ndarray, sigma: np.ndarray, f_bar: np.ndarray
    ) -> tuple:
        """The arguments of ``jit_kernels.outer_step_force`` (actuation "force", every link up).

        Shared with the compiled loop (``jit_kernels.run_block``), which passes the component's own state arrays and
        keeps the tuple while the graph is constant (no Verlet lists, no link outage).
        """
        out = self.outputs
        return (
            *self._evaluate_args(y, n_gain, sigma, f_bar), self._advance_parameters(h), self._k_none,
            out["thrust_vector"], out["thrust"], out["branch"],
        )  # fmt: skip

    # --- the law ------------------------------------------------------------------------------------
    def _surface(self) -> tuple[np.ndarray, np.ndarray, np.ndarray | None, np.ndarray | None]:
        """(y_dot, beta1, A, A_dot) from the current inputs (spec §2.1–2.3); A, A_dot None when A = 0."""
        P = self.params
        s = self._setup
        inp = self.inputs
        p = inp["position"]
        v = inp["velocity"]
        hold = self._hold
        e_p, e_v = s.local_errors(inp, hold)  # H xi, H (v - v0); with the held messages under "hold"
        core, beta1 = sliding.fixed_time_core(e_p, e_v, P["k1"], P["k2"], P["nu_e"])
        A, A_dot = s.avoidance_or_none(p, v)
        if self._attract:
            neighbours = hold.neighbour_states() if hold is not None and hold.stale else (None, None)
            a, a_dot = attraction_apf(
                p,
                v,
                s.active_adjacency,
                P["attraction_inner_radius"],
                P["attraction_outer_radius"],
                P["attraction_weight"],
                s.clamp,
                *neighbours,
            )
            if A is None:
                A, A_dot = a, a_dot
            else:
                A = A + a
                A_dot = A_dot + a_dot
        y_dot = e_v + core
        if A is not None:
            y_dot -= A
        return y_dot, beta1, A, A_dot

    def surface_terms(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(y_dot, beta1, A, A_dot) from the current inputs (spec §2.1–2.3)."""
        y_dot, beta1, A, A_dot = self._surface()
        if A is None:
            A = np.zeros_like(y_dot)
            A_dot = np.zeros_like(y_dot)
        return y_dot, beta1, A, A_dot

    def evaluate(self) -> np.ndarray:
        """U (N, 3) at the current inputs and states (spec §2.5–2.7); writes the internals outputs.

        Also keeps the switching term fed to the F̄ filter and ẏ for :meth:`_advance`.
        """
        P = self.params
        out = self.outputs
        y_dot, beta1, A, A_dot = self._surface()
        y = self.y
        iota1 = P["iota1"]
        phi, dphi = sliding.phi(y, self._phi_eps)
        rho = np.multiply(phi, iota1, out=out["rho"])
        rho += y_dot  # rho = y_dot + iota1 phi
        gain = self.n_gain
        switch = gain[:, None] * np.sign(rho)
        # reaching_term(rho, gain) = switch + smooth, sharing sgn(rho) with the filter input
        reach = switch + sliding.reaching_smooth(rho, P["lam1"], P["lam2"], P["nu0"])
        if self._strip:
            singular, reach, in_strip, off = strip_control_terms(
                y, y_dot, rho, dphi, reach, gain, iota1, P["strip_epsilon"], P["strip_nu"]
            )
            switch = np.where(off, reach, switch)  # the applied switching term: −n sgn(ẏ_k) where off
            out["branch"][...] = in_strip.any(axis=1)
        else:
            singular = (iota1 * dphi) * y_dot
            out["branch"][...] = 0
        bracket = self._known - self._pin_col * self._setup.leader_acceleration(self.inputs, self._hold)
        bracket += beta1
        if A_dot is not None:
            bracket -= A_dot
        bracket += singular
        bracket += reach
        iso = self._setup.isolated
        if iso is not None:  # no information: F_bar held (its input is its own value), y, n, sigma frozen
            switch[iso] = self.f_bar[iso]
        self._switch = switch
        self._y_dot = y_dot
        out["y"][...] = y
        out["y_dot"][...] = y_dot
        out["n_gain"][...] = gain
        out["sigma"][...] = self.sigma
        out["switch_filtered"][...] = self.f_bar
        if A is None:
            out["avoidance"].fill(0.0)
        else:
            out["avoidance"][...] = A
        U = self._m_over_d * bracket
        if iso is not None:  # hover plus the acceleration-level part of the safety term (docs/faults.md)
            self._setup.hover_rows(U, A_dot)
        return U

    def _write_branch(self, limited: np.ndarray | None) -> bool:
        """branch = 2 where a Mode C limit is active (over the 0 / 1 written by :meth:`evaluate`).

        Returns whether any follower is limited (``limited`` None: actuation force, nobody).
        """
        if limited is not None and limited.any():
            self.outputs["branch"][limited] = 2
            return True
        return False

    def _advance(self, h: float, limited: np.ndarray | None) -> None:
        """Forward-Euler update of F̄, then n, σ (overshoot-free, projected) and y (spec §2.8, §2.9).

        χ uses the updated F̄ (the order of spec §2.9); y, n, σ stay frozen where ``limited``
        (conditional integration, spec §2.10; ``None``: nobody limited).
        """
        P = self.params
        fb = self.f_bar = self.f_bar + (h / P["tau"]) * (self._switch - self.f_bar)
        chi = self.n_gain - np.sqrt(np.add.reduce(fb * fb, 1)) * (1.0 / P["beta"]) - P["mu"]
        n_new, s_new = sliding.dual_layer_step(
            self.n_gain, self.sigma, chi, h, P["sigma0"], P["gamma"], P["chi0"], P["n_max"], P["sigma_max"]
        )
        y_new = self.y + h * self._y_dot
        if limited is not None:
            n_new = np.where(limited, self.n_gain, n_new)
            s_new = np.where(limited, self.sigma, s_new)
            y_new = np.where(limited[:, None], self.y, y_new)
        self.n_gain = n_new
        self.sigma = s_new
        self.y = y_new
