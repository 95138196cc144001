"""What every inner (attitude) loop shares: the tracking errors, the torque map, parameters, ports, a frame.

The inner loops (``InnerAftntsc``, ``InnerPd``, ``InnerFtc``) track the attitude command
``(Q_d, w_d, w_d_dot)`` of the outer loop. Per follower (``Q = [q1 q2 q3 eta]``, scalar last):

* the error quaternion ``Q~ = Q_d^-1 (x) Q`` with the shortest-rotation sign ``eta~ >= 0``
  (``quaternion.quat_error``, corrected eq. 4), ``R(Q~) = R(Q) R(Q_d)^T``;
* :func:`rate_error` ``w~ = w - R(Q~) w_d``, the body rate relative to the desired one;
* :func:`desired_rate_feedforward` ``ff = R(Q~) w_d_dot - w~ x R(Q~) w_d``. Along the motion
  ``w~_dot = w_dot + S(w~) R(Q~) w_d - R(Q~) w_d_dot`` (the desired-rate terms of eq. 54), so a body
  acceleration ``w_dot = u + ff`` gives ``w~_dot = u``. Both desired-rate terms vanish for
  ``w_d = w_d_dot = 0`` (Mode D): then ``w~ = w`` and ``ff = 0`` exactly;
* :func:`tracking_errors` the three of them from the inputs of one follower;
* :func:`rigid_body_torque` ``Gamma = I accel + w x (I w)`` for the diagonal inertia: with
  ``I w_dot = Gamma - w x (I w)`` (eq. 1) it gives ``w_dot = accel``.

Also here: the parameters (:func:`inner_parameter_specs`, :func:`validate_inertia`) and ports
(:func:`inner_variables`) of the baseline attitude loops, and their component frame
(:class:`AttitudeTrackingLoop`, the laws :func:`tracking_control`): ``Gamma = I [u(q~, w~) + ff] + w x I w``
with a baseline's attitude acceleration ``u``. The laws run on the vectors of
``quadfleet.components.vec`` (compiled per follower, or on all followers at once on the numpy path).
"""

from __future__ import annotations

from typing import ClassVar, NamedTuple

import numpy as np

from quadfleet.components.interface import Component, ParameterSpec, Variable, var
from quadfleet.components.kernel import any_of, inline_law, law, rows
from quadfleet.components.quaternion import quat_error, rotate
from quadfleet.components.vec import (
    add3,
    cross3,
    dot3,
    mul3,
    put3,
    put4,
    sign3,
    sub3,
    vec3,
    vec4,
    vector,
    vector_part,
)
from quadfleet.errors import ScenarioError

DEFAULT_INERTIA = [[0.039, 0.039, 0.12]] * 6  # kg m^2 (diagonal), the paper's six followers


# --- the laws ----------------------------------------------------------------------------------------
@law
def rate_error(Qe, w, wd):
    """``(w~, R(Q~) w_d)``: the rate error ``w~ = w - R(Q~) w_d`` and the desired rate in the body frame."""
    Rwd = rotate(Qe, wd)
    return sub3(w, Rwd), Rwd


@law
def desired_rate_feedforward(Qe, w_err, Rwd, wd_dot):
    """``ff = R(Q~) w_d_dot - w~ x R(Q~) w_d``: ``w_dot = u + ff`` gives ``w~_dot = u`` (eq. 54)."""
    return sub3(rotate(Qe, wd_dot), cross3(w_err, Rwd))


@law
def tracking_errors(Qd, Q, w, wd, wd_dot):
    """``(Q~, w~, ff)`` of one follower: error quaternion (``eta~ >= 0``), rate error, feed-forward.

    Without a rotating command (``w_d = w_d_dot = 0``: Mode D) ``w~ = w`` and ``ff = 0``, the values of
    :func:`rate_error` and :func:`desired_rate_feedforward` there, without evaluating them (the test is
    ``sum_c |w_d,c| + |w_d_dot,c| != 0``, for all followers at once on the numpy path).
    """
    Qe = quat_error(Qd, Q)
    if any_of(dot3(wd, sign3(wd)) + dot3(wd_dot, sign3(wd_dot)) != 0.0):
        w_err, Rwd = rate_error(Qe, w, wd)
        return Qe, w_err, desired_rate_feedforward(Qe, w_err, Rwd, wd_dot)
    return Qe, w, vector(0.0, 0.0, 0.0)


@law
def rigid_body_torque(inertia, w, accel):
    """``Gamma = I accel + w x (I w)`` for the diagonal ``inertia`` (a 3-vector): ``w_dot = accel`` (eq. 1)."""
    return add3(mul3(inertia, accel), cross3(w, mul3(inertia, w)))


# --- the baselines' frame ------------------------------------------------------------------------------
class TrackingState(NamedTuple):
    """The baseline attitude loops are memoryless."""


class TrackingInputs(NamedTuple):
    quaternion: np.ndarray  # (N, 4) Q
    angular_velocity: np.ndarray  # (N, 3) rad/s, w
    attitude_desired: np.ndarray  # (N, 4) Q_d
    rate_desired: np.ndarray  # (N, 3) rad/s, w_d (desired frame)
    rate_desired_dot: np.ndarray  # (N, 3) rad/s^2, w_d_dot


class TrackingOutputs(NamedTuple):
    torque: np.ndarray  # (N, 3) N m, Gamma
    attitude_error: np.ndarray  # (N, 4) Q~


@inline_law
def tracking_control(d, acceleration) -> int:
    """``Gamma = I [u(q~, w~) + ff] + w x (I w)`` for every follower; writes ``torque`` and ``attitude_error``.

    ``acceleration(q~, w~, params)`` is the baseline's attitude law (a law of the vector part ``q~`` of
    ``Q~``, the rate error and ``d.params``); with exact cancellation the error dynamics are
    ``w~_dot = u(q~, w~)``. ``d.params.inertia`` is the (N, 3) diagonal inertia.
    """
    u, y, p = d.inputs, d.outputs, d.params
    for j in rows(0, u.quaternion.shape[0]):
        w = vec3(u.angular_velocity, j)
        Qe, w_err, ff = tracking_errors(
            vec4(u.attitude_desired, j), vec4(u.quaternion, j), w, vec3(u.rate_desired, j), vec3(u.rate_desired_dot, j)
        )
        accel = add3(acceleration(vector_part(Qe), w_err, p), ff)
        put3(y.torque, j, rigid_body_torque(vec3(p.inertia, j), w, accel))
        put4(y.attitude_error, j, Qe)
    return 0


def inner_parameter_specs() -> tuple[ParameterSpec, ...]:
    """The baselines' shared inner-loop parameters: ``n_agents`` and the diagonal ``inertia`` (N, 3)."""
    return (
        ParameterSpec("n_agents", 6, "1", "number of followers N", kind="int", minimum=1),
        ParameterSpec(
            "inertia",
            DEFAULT_INERTIA,
            "kg.m2",
            "diagonal inertia (N, 3)",
            kind="array",
            shape=(-1, 3),
            minimum=0.0,
            exclusive_minimum=True,
        ),
    )


def validate_inertia(name: str, params: dict) -> None:
    """The inertia table must have one row per follower; ScenarioError names ``name.inertia``."""
    n = params["n_agents"]
    if params["inertia"].shape != (n, 3):
        raise ScenarioError(
            f"{name}.inertia", params["inertia"].tolist(), f"expected shape ({n}, 3) for n_agents = {n}"
        )


def inner_variables(n: int) -> list[Variable]:
    """The baselines' ports: the attitude command and state in, ``torque``, ``attitude_error``, ``branch`` out."""
    return [
        var("quaternion", "input", (n, 4), "1", "follower attitudes Q_j", [0.0, 0.0, 0.0, 1.0]),
        var("angular_velocity", "input", (n, 3), "rad/s", "body rates w_j"),
        var("attitude_desired", "input", (n, 4), "1", "desired attitudes Q_d", [0.0, 0.0, 0.0, 1.0]),
        var("rate_desired", "input", (n, 3), "rad/s", "desired body rates w_d (desired frame)"),
        var("rate_desired_dot", "input", (n, 3), "rad/s2", "desired body angular accelerations"),
        var("torque", "output", (n, 3), "N.m", "control torque Gamma_j"),
        var(
            "attitude_error",
            "output",
            (n, 4),
            "1",
            "error quaternion Q~ = Q_d^-1 (x) Q",
            [0.0, 0.0, 0.0, 1.0],
        ),
        var("branch", "output", (n,), "1", "0 nominal (the baseline loops have no limiter)", 0, dtype="int64"),
    ]


class AttitudeTrackingLoop(Component):
    """The frame of the baseline attitude loops: ``Gamma = I [u(q~, w~) + ff] + w x (I w)``.

    A subclass gives its ``PARAMETERS`` (:func:`inner_parameter_specs` and its gains), its kernel data
    class ``DATA`` (registered with its kernels, which call :func:`tracking_control` with its law), and
    :meth:`law_params`, the params tuple of ``DATA`` (the inertia first). Memoryless: each step writes the
    command from the inputs at its start (held over the step); ``branch`` stays 0.
    """

    KIND = "inner"
    DATA: ClassVar[type]

    def _validate_parameters(self) -> None:
        validate_inertia(self.name, self.params)

    def _declare(self) -> list[Variable]:
        return inner_variables(self.params["n_agents"])

    def law_params(self, inertia: np.ndarray) -> tuple:
        """The ``params`` of the kernel data for the contiguous (N, 3) ``inertia``."""
        raise NotImplementedError

    def _build(self):
        inertia = np.ascontiguousarray(self.params["inertia"], dtype=float)
        return self.DATA(
            self.law_params(inertia),
            TrackingState(),
            self.ports(TrackingInputs, "input"),
            self.ports(TrackingOutputs, "output"),
            TrackingState(),
        )
