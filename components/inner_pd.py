"""The CCFC baseline's attitude loop: a quaternion PD with the desired-rate feed-forward.

Per follower, with the tracking errors of ``quadfleet.components.attitude``::

    Gamma = I [-k_q q~ - k_omega w~ + R(Q~) w_d_dot - w~ x R(Q~) w_d] + w x (I w),   w~ = w - R(Q~) w_d

The printed PD (``w_d = 0``) is the first two terms plus the gyroscopic cancellation. The two desired-rate
terms are the feed-forward that makes the error dynamics exactly ``w~_dot = -k_q q~ - k_omega w~`` for a
time-varying ``Q_d`` (Mode C); they vanish in Mode D. Near the identity (``q~ = theta/2``) this is
``theta'' + k_omega theta' + (k_q/2) theta = 0``: the defaults ``k_q = 2 w_a^2``, ``k_omega = 2 zeta w_a``
with ``w_a = 8`` rad/s, ``zeta = 0.9``.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from quadfleet.components import dispatch
from quadfleet.components.attitude import (
    AttitudeTrackingLoop,
    TrackingInputs,
    TrackingOutputs,
    TrackingState,
    inner_parameter_specs,
    tracking_control,
)
from quadfleet.components.interface import ParameterSpec
from quadfleet.components.kernel import law
from quadfleet.components.vec import add3, scale3


@law
def pd_attitude_acceleration(q_err, w_err, k_q: float, k_omega: float):
    """The quaternion PD ``u = -k_q q~ - k_omega w~`` (``q~`` the vector part of ``Q~``)."""
    return add3(scale3(-k_q, q_err), scale3(-k_omega, w_err))


class PdParams(NamedTuple):
    inertia: np.ndarray  # (N, 3) kg m^2, the diagonal of I
    k_q: float  # 1/s^2
    k_omega: float  # 1/s


class PdData(NamedTuple):
    params: PdParams
    state: TrackingState
    inputs: TrackingInputs
    outputs: TrackingOutputs
    work: TrackingState


@law
def pd_law(q_err, w_err, p: PdParams):
    """:func:`pd_attitude_acceleration` with the component's gains."""
    return pd_attitude_acceleration(q_err, w_err, p.k_q, p.k_omega)


@law
def pd_initialize(d: PdData, t0: float) -> int:
    """The command from the inputs at t0."""
    return tracking_control(d, pd_law)


@law
def pd_step(d: PdData, t: float, h: float) -> int:
    """The command from the inputs at t, held over [t, t + h)."""
    return tracking_control(d, pd_law)


dispatch.register(PdData, pd_initialize, pd_step)


class InnerPd(AttitudeTrackingLoop):
    """Quaternion PD attitude loop of the CCFC baseline with desired-rate feed-forward.

    Parameters: ``n_agents``, ``inertia`` (N, 3), ``k_q = 128`` (1/s^2), ``k_omega = 14.4`` (1/s)
    (``k_q = 2 w_a^2``, ``k_omega = 2 zeta w_a``, ``w_a = 8`` rad/s, ``zeta = 0.9``).
    Outputs: ``torque`` (N m), ``attitude_error`` (Q~), ``branch`` (always 0).
    """

    DATA = PdData
    PARAMETERS = inner_parameter_specs() + (
        ParameterSpec("k_q", 128.0, "1/s2", "attitude gain", minimum=0.0, exclusive_minimum=True),
        ParameterSpec("k_omega", 14.4, "1/s", "rate gain", minimum=0.0, exclusive_minimum=True),
    )

    def law_params(self, inertia: np.ndarray) -> PdParams:
        return PdParams(inertia, float(self.params["k_q"]), float(self.params["k_omega"]))
