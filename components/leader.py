"""The virtual leader (node 0): an analytic reference trajectory.

    p0(t)     = origin + velocity t + amplitude (.) sin(frequency (.) t)
    v0(t)     = velocity + amplitude (.) frequency (.) cos(frequency (.) t)
    v0_dot(t) = -amplitude (.) frequency^2 (.) sin(frequency (.) t)

The defaults are the paper's p0(t) = [-0.1 sin(t / (2 pi)), 2.5 t, 0.5 t] (NED: z = 0.5 t descends).
The leader is not simulated as a rigid body; it is exact at every time.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from quadfleet.components import dispatch
from quadfleet.components.interface import Component, ParameterSpec, Variable, var
from quadfleet.components.kernel import law, rows


@law
def leader_reference(t: float, origin, velocity, amplitude, frequency, c):
    """``(p0, v0, v0_dot)`` on axis ``c`` at time ``t``: the trajectory and its exact derivatives."""
    s = np.sin(frequency[c] * t)
    p = origin[c] + velocity[c] * t + amplitude[c] * s
    v = velocity[c] + amplitude[c] * frequency[c] * np.cos(frequency[c] * t)
    a = -amplitude[c] * frequency[c] * frequency[c] * s
    return p, v, a


def leader_state(t: float, origin, velocity, amplitude, frequency) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(p0, v0, v0_dot)`` at time ``t``, each (3,): :func:`leader_reference` on every axis (set-up, analysis)."""
    args = [np.asarray(a, dtype=float) for a in (origin, velocity, amplitude, frequency)]
    return tuple(np.array(axis) for axis in zip(*(leader_reference(float(t), *args, c) for c in range(3))))


class LeaderParams(NamedTuple):
    origin: np.ndarray  # (3,) m
    velocity: np.ndarray  # (3,) m/s
    amplitude: np.ndarray  # (3,) m
    frequency: np.ndarray  # (3,) rad/s


class LeaderState(NamedTuple):
    pass


class LeaderOutputs(NamedTuple):
    leader_position: np.ndarray
    leader_velocity: np.ndarray
    leader_acceleration: np.ndarray


class LeaderInputs(NamedTuple):
    pass


class LeaderData(NamedTuple):
    params: LeaderParams
    state: LeaderState
    inputs: LeaderInputs
    outputs: LeaderOutputs
    work: LeaderState


@law
def write_leader(d: LeaderData, t: float) -> None:
    """The outputs at time ``t``."""
    p, y = d.params, d.outputs
    for c in rows(0, 3):
        pos, vel, acc = leader_reference(t, p.origin, p.velocity, p.amplitude, p.frequency, c)
        y.leader_position[c] = pos
        y.leader_velocity[c] = vel
        y.leader_acceleration[c] = acc


@law
def leader_initialize(d: LeaderData, t0: float) -> int:
    """The reference at t0."""
    write_leader(d, t0)
    return 0


@law
def leader_step(d: LeaderData, t: float, h: float) -> int:
    """The reference at the end of the step, t + h."""
    write_leader(d, t + h)
    return 0


dispatch.register(LeaderData, leader_initialize, leader_step)


class LeaderReference(Component):
    """Outputs ``leader_position`` (m), ``leader_velocity`` (m/s), ``leader_acceleration`` (m/s^2), (3,).

    After ``exit_initialization_mode()`` they are the values at t0, after ``do_step(t, h)`` at t + h.
    No internal state: the outputs are a function of time only.
    """

    KIND = "leader"
    FEEDTHROUGH = False  # outputs depend on the state (time) only, not on the current inputs
    OUTPUTS_AT = "end"  # continuous-time model: after do_step(t, h) the outputs are the values at t + h
    PARAMETERS = (
        ParameterSpec("origin", [0.0, 0.0, 0.0], "m", "p0(0) minus the sine term", kind="array", shape=(3,)),
        ParameterSpec("velocity", [0.0, 2.5, 0.5], "m/s", "constant velocity part", kind="array", shape=(3,)),
        ParameterSpec("sine_amplitude", [-0.1, 0.0, 0.0], "m", "amplitude of the sine term", kind="array", shape=(3,)),
        ParameterSpec(
            "sine_frequency",
            [1.0 / (2.0 * math.pi), 0.0, 0.0],
            "rad/s",
            "angular frequency of the sine term (>= 0; put the sign in the amplitude)",
            kind="array",
            shape=(3,),
            minimum=0.0,
        ),
    )

    def _declare(self) -> list[Variable]:
        p = self.params
        p0, v0, a0 = leader_state(0.0, p["origin"], p["velocity"], p["sine_amplitude"], p["sine_frequency"])
        return [
            var("leader_position", "output", (3,), "m", "leader position p0 (NED)", start=p0),
            var("leader_velocity", "output", (3,), "m/s", "leader velocity v0", start=v0),
            var("leader_acceleration", "output", (3,), "m/s2", "leader acceleration v0_dot", start=a0),
        ]

    def _build(self) -> LeaderData:
        p = self.params
        params = LeaderParams(*(np.array(p[k], dtype=float) for k in ("origin", "velocity", "sine_amplitude",
                                                                       "sine_frequency")))  # fmt: skip
        return LeaderData(params, LeaderState(), LeaderInputs(), self.ports(LeaderOutputs, "output"), LeaderState())
