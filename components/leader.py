"""The virtual leader (node 0): an analytic reference trajectory, spec §1.4.

    p0(t)     = origin + velocity t + amplitude (.) sin(frequency (.) t)
    v0(t)     = velocity + amplitude (.) frequency (.) cos(frequency (.) t)
    v0_dot(t) = -amplitude (.) frequency^2 (.) sin(frequency (.) t)

The defaults are the paper's p0(t) = [-0.1 sin(t / (2 pi)), 2.5 t, 0.5 t] (NED, so z = 0.5 t descends,
spec §1.1). The leader is not simulated as a rigid body; it is exact at every time.

:func:`leader_reference` is the numpy form (any time array shape); :func:`leader_values` is the same
arithmetic on plain Python floats for the component's step path, ~10x cheaper than nine numpy calls on
(3,) arrays (issue 6). Both evaluate each entry with the same IEEE operations in the same order
(``(origin + velocity t) + amplitude s``, ``velocity + (amplitude frequency) c``,
``((-amplitude) frequency) frequency s``), so they agree bit for bit provided ``math.sin`` / ``math.cos``
(libm) return the same doubles as numpy's ``sin`` / ``cos`` loops. numpy may dispatch those to its own SIMD
implementations on some CPUs, so :func:`libm_matches_numpy` checks that on the running platform once and
:func:`leader_values` falls back to numpy's functions where they differ (tests/test_leader.py checks the
bit equality over the whole 75 s trajectory of paper-sim1).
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


#: arguments of the platform check: the sine arguments of the built-in scenarios' leader over 75 s at 1 ms
#: (every 13th step), plus a spread of other magnitudes; evaluated in (3,) chunks as the numpy path does
_CHECK_ARGS = np.concatenate(
    [
        0.15915494309189535 * (0.001 * np.arange(0, 75_001, 13)),
        np.random.default_rng(20240611).uniform(-1000.0, 1000.0, 1_500),
        np.geomspace(1e-8, 1e6, 300),
    ]
)
_LIBM_MATCHES: bool | None = None


def libm_matches_numpy() -> bool:
    """True if ``math.sin`` / ``math.cos`` equal numpy's ``sin`` / ``cos`` on (3,) arrays, bit for bit.

    Checked once per process on ``_CHECK_ARGS`` (~7,600 arguments, a few ms): where numpy uses its own
    SIMD implementation the last bits differ for a fraction of all arguments, which this sample reveals.
    """
    global _LIBM_MATCHES
    if _LIBM_MATCHES is None:
        x = _CHECK_ARGS[: len(_CHECK_ARGS) // 3 * 3].reshape(-1, 3)
        s = np.array([np.sin(row) for row in x]).ravel().tolist()
        c = np.array([np.cos(row) for row in x]).ravel().tolist()
        xs = x.ravel().tolist()
        _LIBM_MATCHES = s == [math.sin(v) for v in xs] and c == [math.cos(v) for v in xs]
    return _LIBM_MATCHES


def _sin_cos_numpy(x: tuple[float, float, float]) -> tuple[list[float], list[float]]:
    arg = np.array(x)
    return np.sin(arg).tolist(), np.cos(arg).tolist()


def leader_values(t: float, constants: tuple, use_libm: bool = True) -> tuple[tuple[float, ...], ...]:
    """(p0, v0, v0_dot) at time ``t`` as three tuples of 3 floats, bit-identical to :func:`leader_reference`.

    ``constants`` is :func:`leader_constants` of the parameters. With ``use_libm`` False the sines and
    cosines come from numpy (one call each on the (3,) argument, as in :func:`leader_reference`).
    """
    (o0, o1, o2), (u0, u1, u2), (a0, a1, a2), (f0, f1, f2), (g0, g1, g2), (k0, k1, k2) = constants
    x0, x1, x2 = f0 * t, f1 * t, f2 * t  # frequency * t
    if use_libm:
        s0, s1, s2 = math.sin(x0), math.sin(x1), math.sin(x2)
        c0, c1, c2 = math.cos(x0), math.cos(x1), math.cos(x2)
    else:
        (s0, s1, s2), (c0, c1, c2) = _sin_cos_numpy((x0, x1, x2))
    return (
        (o0 + u0 * t + a0 * s0, o1 + u1 * t + a1 * s1, o2 + u2 * t + a2 * s2),
        (u0 + g0 * c0, u1 + g1 * c1, u2 + g2 * c2),
        (k0 * s0, k1 * s1, k2 * s2),
    )


def leader_constants(origin: np.ndarray, velocity: np.ndarray, amplitude: np.ndarray, frequency: np.ndarray) -> tuple:
    """The per-axis floats :func:`leader_values` needs, the products formed exactly as numpy forms them.

    (origin, velocity, amplitude, frequency, amplitude * frequency, (-amplitude) * frequency * frequency),
    each a tuple of 3 floats.
    """
    origin, velocity, amplitude, frequency = (
        np.asarray(a, dtype=float) for a in (origin, velocity, amplitude, frequency)
    )
    return tuple(
        tuple(a.tolist())
        for a in (origin, velocity, amplitude, frequency, amplitude * frequency, -amplitude * frequency * frequency)
    )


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
        p = self.params  # the step path's constants (derived from the parameters: no state)
        self._constants = leader_constants(p["origin"], p["velocity"], p["sine_amplitude"], p["sine_frequency"])
        self._libm = libm_matches_numpy()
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
        pos, vel, acc = leader_values(t, self._constants, self._libm)
        out = self.outputs
        out["leader_position"][...] = pos
        out["leader_velocity"][...] = vel
        out["leader_acceleration"][...] = acc

    def _initialize(self, t0: float) -> None:
        self._write(t0)

    def _step(self, t: float, h: float) -> None:
        self._write(t + h)
