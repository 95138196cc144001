"""Measurement model between the plant and the controllers: noise, sample-and-hold, delay (docs/faults.md).

Per communication point ``k`` (the sensor steps once per communication step):

1. **Sample and hold.** At ``k % sample_every == 0`` the sensor takes a new sample of the true state
   ``x_k`` (its inputs, the plant outputs at ``t_k``) with fresh noise; in between it repeats the last
   sample: ``y_k = y_{k-1}``.
2. **Noise** (drawn once per sample, standard normal (4, N, 3) in the fixed order position, velocity,
   attitude, rate, whatever the sigmas are, so a signal's noise does not depend on the others'):

   * position ``p + sigma_p n_p``, velocity ``v + sigma_v n_v``, rate ``w + sigma_w n_w``;
   * attitude: a small body-frame rotation ``Q_m = Q (x) exp(theta / 2)``, ``theta = sigma_a n_a`` (rad,
     each component of the rotation vector has standard deviation ``sigma_a``), renormalised. With the
     corrected product of eq. (4) ``R(Q_m) = R(exp) R(Q)``, so ``Q^-1 (x) Q_m`` is exactly the noise
     rotation (tests/test_sensing.py recovers ``theta`` from it).
3. **Delay.** The output at point ``k`` is the held sample of point ``k - delay_steps`` (ring buffers of
   ``delay_steps + 1`` slots, exact shift); before ``k = delay_steps`` it is the sample of point 0.

So the output is ``z_k = x_{s floor((k - d) / s)} + noise`` for ``k >= d``: the newest sample that was
taken at least ``d`` steps ago (sampling happens at the sensor, the delay is on the way to the
controller). With every sigma 0, ``delay_steps = 0`` and ``sample_every = 1`` the outputs are the
inputs bit for bit (the noise is drawn but not added).

The laws run compiled or on numpy columns (``quadfleet.components.kernel``); the noise comes from the
component's ``numpy.random.Generator(PCG64(seed))``, kept in the kernel data's ``state`` and drawn as
one whole (4, N, 3) array per sample in both modes (the same stream).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from quadfleet.components import dispatch
from quadfleet.components.interface import Component, ParameterSpec, Variable, var
from quadfleet.components.kernel import copy_array, fill_normal, inline_law, law, rows
from quadfleet.components.quaternion import quat_normalized, quat_product
from quadfleet.components.vec import norm3, put4, quat, scale3, vec3, vec4

#: the measured signals, in the order of the noise draw
SIGNALS = ("position", "velocity", "quaternion", "angular_velocity")
#: input name of each measured signal: variable names are unique per component (FMI), so the true
#: signals come in as ``true_<name>`` and the measurements go out under the plant's output names
INPUT_NAMES = {name: f"true_{name}" for name in SIGNALS}


# --- laws -----------------------------------------------------------------------------------------------
@inline_law
def rotation_vector_quaternion(theta):
    """``exp(theta / 2) = [sin(|theta|/2) theta/|theta|; cos(|theta|/2)]`` of a rotation vector (rad).

    Exact at ``theta = 0``: the vector part is ``f * 0 = 0`` for the finite ``f`` the guarded division gives.
    """
    angle = norm3(theta)
    half = 0.5 * angle
    return quat(scale3(np.sin(half) / np.maximum(angle, 1e-300), theta), np.cos(half))


@inline_law
def perturb_attitude(Q, theta):
    """``Q (x) exp(theta / 2)`` renormalised (corrected eq. 4): the attitude turned by a body-frame error.

    ``R(result) = R(exp(theta/2)) R(Q)``: the measured body axes are the true ones turned by ``theta`` (rad).
    """
    return quat_normalized(quat_product(Q, rotation_vector_quaternion(theta)))


@inline_law
def noisy(x, sigma, n):
    """``x + sigma n``: the measurement of a true value ``x`` with the standard normal draw ``n``."""
    return x + sigma * n


@law
def sample_entries(out, truth, sigma: float, noise) -> None:
    """Every entry of ``out`` from ``truth`` and ``noise`` (arrays of one shape, C order): ``truth + sigma noise``.

    A zero sigma copies ``truth`` bit for bit (the noise is not added, not even as ``0 n``).
    """
    o, x, n = out.reshape(out.size), truth.reshape(truth.size), noise.reshape(noise.size)
    if sigma > 0.0:
        for e in rows(0, o.shape[0]):
            o[e] = noisy(x[e], sigma, n[e])
    else:
        copy_array(o, x)


@law
def sample_attitude(out, truth, sigma: float, noise) -> None:
    """Every row of ``out`` (N, 4): the true attitude turned by the body-frame error ``sigma noise`` (N, 3)."""
    if sigma > 0.0:
        for j in rows(0, out.shape[0]):
            put4(out, j, perturb_attitude(vec4(truth, j), scale3(sigma, vec3(noise, j))))
    else:
        copy_array(out, truth)


class SensorParams(NamedTuple):
    position_noise: float  # m, sigma_p
    velocity_noise: float  # m/s, sigma_v
    attitude_noise: float  # rad, sigma_a
    rate_noise: float  # rad/s, sigma_w
    delay_steps: int  # d
    sample_every: int  # s


class SensorState(NamedTuple):
    rng: np.random.Generator  # PCG64(seed): the noise stream
    k: np.ndarray  # int64 (1,) the current point
    noise_k: np.ndarray  # int64 (1,) the point whose draw ``noise`` holds (-1: none)
    noise: np.ndarray  # (4, N, 3) the standard normal draw of the newest sample
    # ring buffers of the held samples, (d + 1, N, 3) or (d + 1, N, 4); slot k % (d + 1) is point k
    held_position: np.ndarray
    held_velocity: np.ndarray
    held_quaternion: np.ndarray
    held_angular_velocity: np.ndarray


class SensorInputs(NamedTuple):
    true_position: np.ndarray  # (N, 3) m
    true_velocity: np.ndarray  # (N, 3) m/s
    true_quaternion: np.ndarray  # (N, 4)
    true_angular_velocity: np.ndarray  # (N, 3) rad/s


class SensorOutputs(NamedTuple):
    position: np.ndarray
    velocity: np.ndarray
    quaternion: np.ndarray
    angular_velocity: np.ndarray


class SensorWork(NamedTuple):
    pass


class SensorData(NamedTuple):
    params: SensorParams
    state: SensorState
    inputs: SensorInputs
    outputs: SensorOutputs
    work: SensorWork


@law
def sensor_point(d: SensorData) -> None:
    """Point ``k``: a new sample (``k % sample_every == 0``, one draw per point) or the held one into slot
    ``k % (d + 1)`` of the ring buffers; the sample of point ``max(k - d, 0)`` to the outputs."""
    p, s, u, y = d.params, d.state, d.inputs, d.outputs
    k = s.k[0]
    size = s.held_position.shape[0]
    slot = k % size
    if k % p.sample_every == 0:
        if s.noise_k[0] != k:  # one draw per sampling point, reused if the point is processed again
            fill_normal(s.rng, s.noise)
            s.noise_k[0] = k
        sample_entries(s.held_position[slot], u.true_position, p.position_noise, s.noise[0])
        sample_entries(s.held_velocity[slot], u.true_velocity, p.velocity_noise, s.noise[1])
        sample_attitude(s.held_quaternion[slot], u.true_quaternion, p.attitude_noise, s.noise[2])
        sample_entries(s.held_angular_velocity[slot], u.true_angular_velocity, p.rate_noise, s.noise[3])
    elif size > 1:  # hold (with one slot, the slot already holds the last sample)
        last = (k - 1) % size
        copy_array(s.held_position[slot], s.held_position[last])
        copy_array(s.held_velocity[slot], s.held_velocity[last])
        copy_array(s.held_quaternion[slot], s.held_quaternion[last])
        copy_array(s.held_angular_velocity[slot], s.held_angular_velocity[last])
    src = max(k - p.delay_steps, 0) % size
    copy_array(y.position, s.held_position[src])
    copy_array(y.velocity, s.held_velocity[src])
    copy_array(y.quaternion, s.held_quaternion[src])
    copy_array(y.angular_velocity, s.held_angular_velocity[src])


@law
def sensor_initialize(d: SensorData, t0: float) -> int:
    """The measurement of point 0 from the inputs at t0 (the component restarts the stream from the seed)."""
    s = d.state
    s.k[0] = 0
    s.noise_k[0] = -1
    s.noise.fill(0.0)
    s.held_position.fill(0.0)
    s.held_velocity.fill(0.0)
    s.held_quaternion.fill(0.0)
    s.held_angular_velocity.fill(0.0)
    sensor_point(d)
    return 0


@law
def sensor_step(d: SensorData, t: float, h: float) -> int:
    """The measurement of the current point from the inputs at ``t``, then on to the next point."""
    sensor_point(d)
    d.state.k[0] += 1
    return 0


dispatch.register(SensorData, sensor_initialize, sensor_step)


class SensorModel(Component):
    """Noisy, sampled and delayed measurements of the plant outputs (module docstring).

    Inputs ``true_position``, ``true_velocity`` (N, 3), ``true_quaternion`` (N, 4),
    ``true_angular_velocity`` (N, 3): the plant outputs at ``t``. Outputs ``position``, ``velocity``,
    ``quaternion``, ``angular_velocity``: the measured signals under the plant's output names, units and
    shapes, so the builder reconnects the controllers' inputs from ``plant.X`` to ``sensor.X`` and feeds
    ``plant.X -> sensor.true_X`` (variable names are unique per component, as in FMI, hence the prefix).

    Timing: ``FEEDTHROUGH = True``, ``OUTPUTS_AT = "start"`` (like a controller): ``do_step(t, h)`` reads
    the plant at ``t`` and writes the measurement that the controllers use at ``t``; in the Gauss-Seidel
    order it goes **before** the controllers (``sensor, outer, inner, plant, leader``).
    ``exit_initialization_mode()`` restarts the noise stream from ``seed`` and computes the measurement
    of point 0, and the ``do_step(t0, h)`` that follows recomputes it with the same noise draw (the
    point is the same), then advances to point 1. ``delay_steps`` and ``sample_every`` count the
    sensor's own steps (rate 1: communication steps).
    """

    KIND = "sensor"
    FEEDTHROUGH = True
    OUTPUTS_AT = "start"
    PARAMETERS = (
        ParameterSpec("n_agents", 6, "1", "number of followers N", kind="int", minimum=1),
        ParameterSpec("position_noise", 0.0, "m", "standard deviation of the position noise", minimum=0.0),
        ParameterSpec("velocity_noise", 0.0, "m/s", "standard deviation of the velocity noise", minimum=0.0),
        ParameterSpec(
            "attitude_noise",
            0.0,
            "rad",
            "standard deviation of each rotation-vector component of the attitude error",
            minimum=0.0,
        ),
        ParameterSpec("rate_noise", 0.0, "rad/s", "standard deviation of the body-rate noise", minimum=0.0),
        ParameterSpec(
            "delay_steps", 0, "1", "measurement delay d (steps): output k = sample k - d", kind="int", minimum=0
        ),
        ParameterSpec("sample_every", 1, "1", "sample every s-th step and hold in between", kind="int", minimum=1),
        ParameterSpec("seed", 0, "1", "seed of the component's PCG64 generator", kind="int", minimum=0),
    )

    def _declare(self) -> list[Variable]:
        n = self.params["n_agents"]
        q0 = np.zeros((n, 4))
        q0[:, 3] = 1.0
        out: list[Variable] = []
        for causality, what in (("input", "true"), ("output", "measured")):
            prefix = "true_" if causality == "input" else ""
            out += [
                var(f"{prefix}position", causality, (n, 3), "m", f"{what} inertial position p", start=0.0),
                var(f"{prefix}velocity", causality, (n, 3), "m/s", f"{what} inertial velocity v", start=0.0),
                var(f"{prefix}quaternion", causality, (n, 4), "1", f"{what} attitude Q = [q1 q2 q3 eta]", start=q0),
                var(f"{prefix}angular_velocity", causality, (n, 3), "rad/s", f"{what} body rate w", start=0.0),
            ]
        return out

    def _build(self) -> SensorData:
        p = self.params
        n = p["n_agents"]
        params = SensorParams(
            float(p["position_noise"]),
            float(p["velocity_noise"]),
            float(p["attitude_noise"]),
            float(p["rate_noise"]),
            int(p["delay_steps"]),
            int(p["sample_every"]),
        )
        self._seeded = np.random.PCG64(p["seed"]).state
        size = p["delay_steps"] + 1
        state = SensorState(
            rng=np.random.Generator(np.random.PCG64(p["seed"])),
            k=np.zeros(1, dtype=np.int64),
            noise_k=np.full(1, -1, dtype=np.int64),
            noise=np.zeros((4, n, 3)),
            held_position=np.zeros((size, n, 3)),
            held_velocity=np.zeros((size, n, 3)),
            held_quaternion=np.zeros((size, n, 4)),
            held_angular_velocity=np.zeros((size, n, 3)),
        )
        return SensorData(
            params, state, self.ports(SensorInputs, "input"), self.ports(SensorOutputs, "output"), SensorWork()
        )

    def exit_initialization_mode(self) -> None:
        """Restart the noise stream from ``seed``, then the measurement of point 0 (FMI exitInitializationMode)."""
        self.kernel_data.state.rng.bit_generator.state = self._seeded
        super().exit_initialization_mode()
