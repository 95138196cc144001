"""Measurement model between the plant and the controllers: noise, sample-and-hold, delay (issue 7, item 2).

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
3. **Delay.** The output at point ``k`` is the held sample of point ``k - delay_steps`` (a ring buffer of
   ``delay_steps + 1`` rows, exact shift); before ``k = delay_steps`` it is the sample of point 0.

So the output is ``z_k = x_{s floor((k - d) / s)} + noise`` for ``k >= d``: the newest sample that was
taken at least ``d`` steps ago (sampling happens at the sensor, the delay is on the way to the
controller). With every sigma 0, ``delay_steps = 0`` and ``sample_every = 1`` the outputs are the
inputs bit for bit (the noise is drawn but not added).
"""

from __future__ import annotations

import numpy as np

from quadfleet.components.interface import Component, ParameterSpec, Variable, var

#: column blocks of a measurement row [p, v, Q, w] (N, 13), as in the plant state
_P, _V, _Q, _W = slice(0, 3), slice(3, 6), slice(6, 10), slice(10, 13)
_SIGNALS = (("position", _P), ("velocity", _V), ("quaternion", _Q), ("angular_velocity", _W))
#: input name of each measured signal: variable names are unique per component (FMI), so the true
#: signals come in as ``true_<name>`` and the measurements go out under the plant's output names
INPUT_NAMES = {name: f"true_{name}" for name, _ in _SIGNALS}


#: left-multiplication table of the corrected product (eq. 4): (Q (x) d)_r = sum_c _SGN[r, c] Q[_IDX[r, c]] d[c]
_IDX = np.array([[3, 2, 1, 0], [2, 3, 0, 1], [1, 0, 3, 2], [0, 1, 2, 3]])
_SGN = np.array([[1.0, -1.0, 1.0, 1.0], [1.0, 1.0, -1.0, 1.0], [-1.0, 1.0, 1.0, 1.0], [-1.0, -1.0, -1.0, 1.0]])


def rotation_vector_quaternion(theta: np.ndarray) -> np.ndarray:
    """exp(theta / 2) = [sin(|theta|/2) theta/|theta|, cos(|theta|/2)], (N, 3) -> (N, 4), exact at 0.

    At ``theta = 0`` the vector part is ``f * 0 = 0`` for the finite ``f`` the guarded division gives.
    """
    angle = np.sqrt((theta * theta).sum(axis=1))
    half = 0.5 * angle
    out = np.empty((theta.shape[0], 4))
    np.multiply(theta, (np.sin(half) / np.maximum(angle, 1e-300))[:, None], out=out[:, :3])
    np.cos(half, out=out[:, 3])
    return out


def perturb_attitude(Q: np.ndarray, theta: np.ndarray) -> np.ndarray:
    """``Q (x) exp(theta / 2)`` renormalised (corrected eq. 4): a body-frame rotation error.

    ``Q`` (N, 4) [q1 q2 q3 eta], ``theta`` (N, 3) rad. ``R(result) = R(exp(theta/2)) R(Q)``, i.e. the
    measured body axes are the true ones turned by ``theta``. The product is written as the 4x4
    left-multiplication matrix of ``Q`` (one gather) times ``exp(theta / 2)``: a few numpy calls for
    the whole fleet instead of a dozen column expressions.
    """
    d = rotation_vector_quaternion(theta)
    L = Q[:, _IDX]
    L *= _SGN
    out = np.matmul(L, d[:, :, None])[:, :, 0]
    out /= np.sqrt((out * out).sum(axis=1))[:, None]
    return out


def add_noise(row: np.ndarray, noise: np.ndarray, sigmas: tuple[float, float, float, float]) -> None:
    """Turn a true [p, v, Q, w] row (N, 13) into a measurement in place, from a standard normal (4, N, 3).

    ``sigmas`` = (position m, velocity m/s, attitude rad, rate rad/s); a zero sigma leaves its block
    untouched (bit for bit).
    """
    sp, sv, sa, sw = sigmas
    if sp > 0.0:
        row[:, _P] += sp * noise[0]
    if sv > 0.0:
        row[:, _V] += sv * noise[1]
    if sa > 0.0:
        row[:, _Q] = perturb_attitude(row[:, _Q], sa * noise[2])
    if sw > 0.0:
        row[:, _W] += sw * noise[3]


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
    ``exit_initialization_mode()`` computes the measurement of point 0, and the ``do_step(t0, h)`` that
    follows recomputes it with the same noise draw (the point is the same), then advances to point 1.
    ``delay_steps`` and ``sample_every`` count the sensor's own steps (rate 1: communication steps).
    """

    KIND = "sensor"
    FEEDTHROUGH = True
    OUTPUTS_AT = "start"
    STATE = ("_rng", "_k", "_noise", "_noise_k", "_buffer")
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

    def _validate_parameters(self) -> None:
        p = self.params
        self._sigmas = (p["position_noise"], p["velocity_noise"], p["attitude_noise"], p["rate_noise"])
        self._noisy = any(s > 0.0 for s in self._sigmas)

    # --- lifecycle --------------------------------------------------------------------------------
    def _initialize(self, t0: float) -> None:
        p = self.params
        n = p["n_agents"]
        self._rng = np.random.Generator(np.random.PCG64(p["seed"]))
        self._k = 0
        self._noise = np.zeros((4, n, 3))
        self._noise_k = -1
        self._buffer = np.zeros((p["delay_steps"] + 1, n, 13))
        self._process_point()

    def _step(self, t: float, h: float) -> None:
        self._process_point()
        self._k += 1

    def _process_point(self) -> None:
        """Measurement of the current point ``_k`` from the current inputs -> buffer -> delayed outputs."""
        p = self.params
        k = self._k
        buf = self._buffer
        size = buf.shape[0]
        slot = k % size
        if k % p["sample_every"] == 0:
            if self._noise_k != k:  # one draw per sampling point, reused if the point is processed again
                self._noise = self._rng.standard_normal(self._noise.shape)
                self._noise_k = k
            row = buf[slot]
            inp = self.inputs
            for name, sl in _SIGNALS:
                row[:, sl] = inp[INPUT_NAMES[name]]
            if self._noisy:
                add_noise(row, self._noise, self._sigmas)
        elif size > 1:
            buf[slot] = buf[(k - 1) % size]  # hold (with size 1 the slot already holds the last sample)
        src = buf[max(k - p["delay_steps"], 0) % size]
        out = self.outputs
        for name, sl in _SIGNALS:
            out[name][...] = src[:, sl]
