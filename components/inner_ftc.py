"""The FTC baseline's attitude loop: a homogeneous finite-time law with the desired-rate feed-forward.

Per follower, with the tracking errors of ``quadfleet.components.attitude``::

    Gamma = I [-k_qf sig(q~)^alpha1 - k_omegaf sig(w~)^alpha2 + ff] + w x (I w),   alpha1 = alpha2/(2 - alpha2)

(``sig(x)^a = sgn(x)|x|^a`` per axis, ``0 < alpha2 < 1``): the error dynamics
``w~_dot = -k_qf sig(q~)^alpha1 - k_omegaf sig(w~)^alpha2`` are homogeneous of negative degree, so the
error reaches zero in finite time; the gains give the bandwidth of the CCFC PD. ``ff`` is the
desired-rate feed-forward (0 in Mode D).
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
from quadfleet.components.vec import add3, scale3, sig3
from quadfleet.errors import ScenarioError


def homogeneous_exponent(alpha2: float) -> float:
    """``alpha1 = alpha2 / (2 - alpha2)``: the attitude exponent of the homogeneous law."""
    return alpha2 / (2.0 - alpha2)


@law
def homogeneous_attitude_acceleration(q_err, w_err, k_q: float, k_omega: float, alpha1: float, alpha2: float):
    """``u = -k_q sig(q~)^alpha1 - k_omega sig(w~)^alpha2`` (``q~`` the vector part of ``Q~``)."""
    return add3(scale3(-k_q, sig3(q_err, alpha1)), scale3(-k_omega, sig3(w_err, alpha2)))


class FtcParams(NamedTuple):
    inertia: np.ndarray  # (N, 3) kg m^2, the diagonal of I
    k_q: float  # 1/s^2, k_qf
    k_omega: float  # 1/s, k_omegaf
    alpha1: float  # alpha2 / (2 - alpha2)
    alpha2: float


class FtcData(NamedTuple):
    params: FtcParams
    state: TrackingState
    inputs: TrackingInputs
    outputs: TrackingOutputs
    work: TrackingState


@law
def ftc_law(q_err, w_err, p: FtcParams):
    """:func:`homogeneous_attitude_acceleration` with the component's gains."""
    return homogeneous_attitude_acceleration(q_err, w_err, p.k_q, p.k_omega, p.alpha1, p.alpha2)


@law
def ftc_initialize(d: FtcData, t0: float) -> int:
    """The command from the inputs at t0."""
    return tracking_control(d, ftc_law)


@law
def ftc_step(d: FtcData, t: float, h: float) -> int:
    """The command from the inputs at t, held over [t, t + h)."""
    return tracking_control(d, ftc_law)


dispatch.register(FtcData, ftc_initialize, ftc_step)


class InnerFtc(AttitudeTrackingLoop):
    """Homogeneous finite-time attitude loop of the FTC baseline.

    Parameters: ``n_agents``, ``inertia`` (N, 3), ``k_qf = 128``, ``k_omegaf = 14.4``, ``alpha2 = 0.6``
    (in (0, 1); ``alpha1 = alpha2/(2 - alpha2)`` derived). Outputs: ``torque``, ``attitude_error``,
    ``branch`` (always 0).
    """

    DATA = FtcData
    PARAMETERS = inner_parameter_specs() + (
        ParameterSpec("k_qf", 128.0, "1/s2", "attitude gain", minimum=0.0, exclusive_minimum=True),
        ParameterSpec("k_omegaf", 14.4, "1/s", "rate gain", minimum=0.0, exclusive_minimum=True),
        ParameterSpec("alpha2", 0.6, "1", "rate exponent, 0 < alpha2 < 1", minimum=0.0, exclusive_minimum=True),
    )

    def _validate_parameters(self) -> None:
        super()._validate_parameters()
        if self.params["alpha2"] >= 1.0:
            raise ScenarioError(f"{self.name}.alpha2", self.params["alpha2"], "must be < 1 (0 < alpha2 < 1)")

    def law_params(self, inertia: np.ndarray) -> FtcParams:
        p = self.params
        alpha2 = float(p["alpha2"])
        return FtcParams(inertia, float(p["k_qf"]), float(p["k_omegaf"]), homogeneous_exponent(alpha2), alpha2)
