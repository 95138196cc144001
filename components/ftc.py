"""FTC baseline of Table 1 (spec §5.2): nonsingular terminal sliding mode and a homogeneous attitude loop.

The paper never defines its "FTC"; spec §5.2 proposes the classical NTSM of Feng, Yu & Man (2002) per
axis on the local errors of spec §2.1, with a constant switching gain and no adaptation::

    s_j         = e_p + (1/beta_f) sig(e_v)^gamma_f                          (1 < gamma_f < 2)
    e_v_dot_des = -(beta_f/gamma_f) sig(e_v)^(2 - gamma_f) - K_f sgn(s)
    U_j         = (m_j/d_bar_j)[d_bar_j g e3 - b_j v0_dot - e_v_dot_des] - m_j a_av,j

so that ``s_dot = (gamma_f/beta_f)|e_v|^(gamma_f - 1)(-K_f sgn s + r)``: nonsingular because
``gamma_f - 1 > 0``; on ``s = 0``, ``e_p_dot = -sig(beta_f e_p)^(1/gamma_f)`` reaches 0 in finite time
``gamma_f/(gamma_f - 1) |e_p|^(1 - 1/gamma_f) / beta_f^(1/gamma_f)``. The attitude loop is the
homogeneous finite-time law (same bandwidth as the CCFC PD)::

    Gamma = I[-k_qf sig(q~)^alpha1 - k_wf sig(w~)^alpha2 + ff] + w x I w,   alpha1 = alpha2/(2 - alpha2)

with the desired-rate feed-forward ``ff`` of :func:`attitude_tracking_terms` (0 in Mode D).
"""

from __future__ import annotations

import numpy as np

from quadfleet.components.inner_common import AttitudeTrackingLoop, inner_parameter_specs
from quadfleet.components.interface import ParameterSpec, Variable, var
from quadfleet.components.outer_common import ConsensusOuterLoop, outer_parameter_specs
from quadfleet.errors import ScenarioError


def sig(x: np.ndarray, a: float) -> np.ndarray:
    """``sig(x)^a = sgn(x)|x|^a`` element-wise (spec legend); 0 at 0."""
    return np.copysign(np.abs(x) ** a, x)


def ntsm_surface(e_p: np.ndarray, e_v: np.ndarray, beta: float, gamma: float) -> np.ndarray:
    """NTSM sliding variable ``s = e_p + (1/beta) sig(e_v)^gamma`` (spec §5.2)."""
    return e_p + sig(e_v, gamma) / beta


def ntsm_error_acceleration(s: np.ndarray, e_v: np.ndarray, beta: float, gamma: float, k_switch: float) -> np.ndarray:
    """``e_v_dot_des = -(beta/gamma) sig(e_v)^(2 - gamma) - K sgn(s)`` (spec §5.2)."""
    return -(beta / gamma) * sig(e_v, 2.0 - gamma) - k_switch * np.sign(s)


def homogeneous_attitude_acceleration(
    q_err: np.ndarray, w_err: np.ndarray, k_q: float, k_w: float, alpha2: float
) -> np.ndarray:
    """``-k_q sig(q~)^alpha1 - k_w sig(w~)^alpha2``, ``alpha1 = alpha2/(2 - alpha2)`` (spec §5.2)."""
    alpha1 = alpha2 / (2.0 - alpha2)
    return -k_q * sig(q_err, alpha1) - k_w * sig(w_err, alpha2)


class OuterFtc(ConsensusOuterLoop):
    """NTSM finite-time formation outer loop (spec §5.2) with the shared APF avoidance.

    Parameters: the shared outer set and ``beta_f = 2`` (surface gain), ``gamma_f = 5/3`` (exponent,
    in (1, 2)), ``k_f = 5`` (m/s^2, switching gain). Outputs: the shared command ports plus ``avoidance``,
    ``branch`` and ``sliding`` (N, 3) = s. Optional inputs ``link_active`` / ``leader_link_active``: the
    law runs on the active graph, a follower hearing nobody hovers (branch 3), or with ``on_link_failure =
    "hold"`` on the fixed graph with the last values the failed links delivered (docs/faults.md).
    """

    KIND = "outer"
    PARAMETERS = outer_parameter_specs() + (
        ParameterSpec("beta_f", 2.0, "1", "NTSM surface gain beta_f", minimum=0.0, exclusive_minimum=True),
        ParameterSpec(
            "gamma_f",
            5.0 / 3.0,
            "1",
            "NTSM exponent gamma_f, 1 < gamma_f < 2",
            minimum=1.0,
            exclusive_minimum=True,
        ),
        ParameterSpec("k_f", 5.0, "m/s2", "switching gain K_f", minimum=0.0),
    )

    def _validate_parameters(self) -> None:
        super()._validate_parameters()
        if self.params["gamma_f"] >= 2.0:
            raise ScenarioError(f"{self.name}.gamma_f", self.params["gamma_f"], "must be < 2 (1 < gamma_f < 2)")

    def extra_variables(self, n: int) -> list[Variable]:
        return [var("sliding", "output", (n, 3), "m", "NTSM sliding variable s_j")]

    def error_acceleration(self, e_p: np.ndarray, e_v: np.ndarray) -> np.ndarray:
        par = self.params
        surf = ntsm_surface(e_p, e_v, par["beta_f"], par["gamma_f"])
        self.outputs["sliding"][...] = surf
        return ntsm_error_acceleration(surf, e_v, par["beta_f"], par["gamma_f"], par["k_f"])

    def kernel_law(self) -> tuple[str, list[float]]:
        """:func:`ntsm_surface` and :func:`ntsm_error_acceleration` for ``jit_kernels.consensus_outer_step``:
        [beta_f, gamma_f, -(beta_f / gamma_f), 2 - gamma_f, K_f], the constants as the numpy functions form them."""
        beta, gamma = self.params["beta_f"], self.params["gamma_f"]
        return "ftc", [beta, gamma, -(beta / gamma), 2.0 - gamma, self.params["k_f"]]


class InnerFtc(AttitudeTrackingLoop):
    """Homogeneous finite-time attitude loop of the FTC baseline (spec §5.2).

    Parameters: ``n_agents``, ``inertia`` (N, 3), ``k_qf = 128``, ``k_omegaf = 14.4``, ``alpha2 = 0.6``
    (in (0, 1); ``alpha1 = alpha2/(2 - alpha2)`` derived). Outputs: ``torque``, ``attitude_error``,
    ``branch`` (always 0).
    """

    PARAMETERS = inner_parameter_specs() + (
        ParameterSpec("k_qf", 128.0, "1/s2", "attitude gain", minimum=0.0, exclusive_minimum=True),
        ParameterSpec("k_omegaf", 14.4, "1/s", "rate gain", minimum=0.0, exclusive_minimum=True),
        ParameterSpec("alpha2", 0.6, "1", "rate exponent, 0 < alpha2 < 1", minimum=0.0, exclusive_minimum=True),
    )

    def _validate_parameters(self) -> None:
        super()._validate_parameters()
        if self.params["alpha2"] >= 1.0:
            raise ScenarioError(f"{self.name}.alpha2", self.params["alpha2"], "must be < 1 (0 < alpha2 < 1)")

    def attitude_acceleration(self, q_err: np.ndarray, w_err: np.ndarray) -> np.ndarray:
        par = self.params
        return homogeneous_attitude_acceleration(q_err, w_err, par["k_qf"], par["k_omegaf"], par["alpha2"])

    def kernel_law(self) -> tuple[str, list[float]]:
        """:func:`homogeneous_attitude_acceleration` for ``jit_kernels.tracking_inner_step``:
        [-k_qf, k_omegaf, alpha1, alpha2], alpha1 formed as there."""
        alpha2 = self.params["alpha2"]
        return "homogeneous", [-self.params["k_qf"], self.params["k_omegaf"], alpha2 / (2.0 - alpha2), alpha2]
