"""The virtual leader (node 0): an analytic reference trajectory, spec §1.4.

    p0(t)     = origin + velocity t + amplitude (.) sin(frequency (.) t)
    v0(t)     = velocity + amplitude (.) frequency (.) cos(frequency (.) t)
    v0_dot(t) = -amplitude (.) frequency^2 (.) sin(frequency (.) t)

The defaults are the paper's p0(t) = [-0.1 sin(t / (2 pi)), 2.5 t, 0.5 t] (NED, so z = 0.5 t descends,
spec §1.1). The leader is not simulated as a rigid body; it is exact at every time.
"""

from __future__ import annotations

import math

import numpy as np

from quadfleet.components.interface import Component, ParameterSpec, Variable, var


def leader_reference(
    t: float,
    origin: np.ndarray,
    velocity: np.ndarray,
    amplitude: np.ndarray,
    frequency: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(p0, v0, v0_dot) at time t, each (3,) (spec §1.4; the derivatives are exact)."""
    s = np.sin(frequency * t)
    c = np.cos(frequency * t)
    p = origin + velocity * t + amplitude * s
    v = velocity + amplitude * frequency * c
    a = -amplitude * frequency * frequency * s
    return p, v, a


class LeaderReference(Component):
    """Outputs ``leader_position`` (m), ``leader_velocity`` (m/s), ``leader_acceleration`` (m/s^2), (3,).

    After ``exit_initialization_mode()`` they are the values at t0, after ``do_step(t, h)`` at t + h.
    No internal state: the outputs are a function of time only.
    """

    KIND = "leader"
    FEEDTHROUGH = False  # outputs depend on the state (time) only, not on the current inputs
    OUTPUTS_AT = "end"  # continuous-time model: after do_step(t, h) the outputs are the values at t + h
    STATE = ()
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
        p0, v0, a0 = self._evaluate(0.0)
        return [
            var("leader_position", "output", (3,), "m", "leader position p0 (NED)", start=p0),
            var("leader_velocity", "output", (3,), "m/s", "leader velocity v0", start=v0),
            var("leader_acceleration", "output", (3,), "m/s2", "leader acceleration v0_dot", start=a0),
        ]

    def _evaluate(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        p = self.params
        return leader_reference(t, p["origin"], p["velocity"], p["sine_amplitude"], p["sine_frequency"])

    def _write(self, t: float) -> None:
        pos, vel, acc = self._evaluate(t)
        self.outputs["leader_position"][...] = pos
        self.outputs["leader_velocity"][...] = vel
        self.outputs["leader_acceleration"][...] = acc

    def _initialize(self, t0: float) -> None:
        self._write(t0)

    def _step(self, t: float, h: float) -> None:
        self._write(t + h)
