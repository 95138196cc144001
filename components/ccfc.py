"""CCFC baseline (spec §5.1): second-order consensus formation control and a quaternion PD attitude loop.

Outer loop (the paper's [38], as a 3-D formation law on the local errors of spec §2.1)::

    e_v_dot_des = -gamma0 e_p - gamma1 e_v
    U_j = (m_j/d_bar_j)[d_bar_j g e3 - b_j v0_dot - e_v_dot_des] - m_j a_av,j

with the shared APF avoidance ``a_av`` (:meth:`OuterSetup.avoidance`, the A part of spec §2.3 R-a).
Inner loop::

    Gamma = I[-k_q q~ - k_w w~ + R(Q~) w_d_dot - w~ x R(Q~) w_d] + w x I w,   w~ = w - R(Q~) w_d

The printed PD (``w_d = 0``) is the first two terms plus the gyroscopic cancellation. The two
desired-rate terms are the feed-forward (:func:`attitude_tracking_terms`) that makes the error dynamics
exactly ``w~_dot = -k_q q~ - k_w w~`` for a time-varying ``Q_d`` (Mode C); they vanish in Mode D.
"""

from __future__ import annotations

import numpy as np

from quadfleet.components.inner_common import AttitudeTrackingLoop, inner_parameter_specs
from quadfleet.components.interface import ParameterSpec
from quadfleet.components.outer_common import ConsensusOuterLoop, outer_parameter_specs


def ccfc_error_acceleration(e_p: np.ndarray, e_v: np.ndarray, gamma0: float, gamma1: float) -> np.ndarray:
    """Desired velocity-error derivative of the consensus law: ``-gamma0 e_p - gamma1 e_v`` (spec §5.1)."""
    return -gamma0 * e_p - gamma1 * e_v


def pd_attitude_acceleration(q_err: np.ndarray, w_err: np.ndarray, k_q: float, k_w: float) -> np.ndarray:
    """Quaternion PD ``-k_q q~ - k_w w~`` (spec §5.1); ``q~`` is the vector part of the error quaternion."""
    return -k_q * q_err - k_w * w_err


class OuterCcfc(ConsensusOuterLoop):
    """CCFC formation outer loop (spec §5.1): consensus PD on the local errors plus APF avoidance.

    Parameters: the shared outer set (:func:`outer_parameter_specs`) and ``gamma0 = 15`` (1/s^2),
    ``gamma1 = 15`` (1/s). Outputs: the shared command ports plus ``avoidance`` (a_av, m/s^2) and
    ``branch`` (0 nominal, 2 Mode C command limited, 3 every link down: hover). Optional inputs
    ``link_active`` / ``leader_link_active``: the law runs on the active graph, or with ``on_link_failure =
    "hold"`` on the fixed graph with the last values the failed links delivered (docs/faults.md).
    """

    KIND = "outer"
    PARAMETERS = outer_parameter_specs() + (
        ParameterSpec("gamma0", 15.0, "1/s2", "consensus position gain", minimum=0.0, exclusive_minimum=True),
        ParameterSpec("gamma1", 15.0, "1/s", "consensus velocity gain", minimum=0.0, exclusive_minimum=True),
    )

    def error_acceleration(self, e_p: np.ndarray, e_v: np.ndarray) -> np.ndarray:
        return ccfc_error_acceleration(e_p, e_v, self.params["gamma0"], self.params["gamma1"])

    def kernel_law(self) -> tuple[str, list[float]]:
        """:func:`ccfc_error_acceleration` for ``jit_kernels.consensus_outer_step``: [-gamma0, gamma1]."""
        return "ccfc", [-self.params["gamma0"], self.params["gamma1"]]


class InnerPd(AttitudeTrackingLoop):
    """Quaternion PD attitude loop of the CCFC baseline (spec §5.1) with desired-rate feed-forward.

    Parameters: ``n_agents``, ``inertia`` (N, 3), ``k_q = 128`` (1/s^2), ``k_omega = 14.4`` (1/s)
    (``k_q = 2 w_a^2``, ``k_omega = 2 zeta w_a``, ``w_a = 8`` rad/s, ``zeta = 0.9``).
    Outputs: ``torque`` (N m), ``attitude_error`` (Q~), ``branch`` (always 0).
    """

    PARAMETERS = inner_parameter_specs() + (
        ParameterSpec("k_q", 128.0, "1/s2", "attitude gain", minimum=0.0, exclusive_minimum=True),
        ParameterSpec("k_omega", 14.4, "1/s", "rate gain", minimum=0.0, exclusive_minimum=True),
    )

    def attitude_acceleration(self, q_err: np.ndarray, w_err: np.ndarray) -> np.ndarray:
        return pd_attitude_acceleration(q_err, w_err, self.params["k_q"], self.params["k_omega"])

    def kernel_law(self) -> tuple[str, list[float]]:
        """:func:`pd_attitude_acceleration` for ``jit_kernels.tracking_inner_step``: [-k_q, k_omega]."""
        return "pd", [-self.params["k_q"], self.params["k_omega"]]
