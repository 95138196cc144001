"""Tests of the measurement model (components/sensing.py): noise statistics, delay, hold, seeding, timing."""

from __future__ import annotations

import math

import numpy as np
import pytest

from quadfleet.components import quaternion as quat
from quadfleet.components.interface import Component, ParameterSpec, var
from quadfleet.components.plant import QuadrotorPlant
from quadfleet.components.sensing import SensorModel, perturb_attitude, rotation_vector_quaternion
from quadfleet.cosim.master import Master
from quadfleet.cosim.system import Connection, SystemDescription
from quadfleet.errors import ScenarioError

SIGNALS = ("position", "velocity", "quaternion", "angular_velocity")


def random_truth(rng: np.random.Generator, n: int) -> dict[str, np.ndarray]:
    q = rng.normal(size=(n, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    return {
        "position": rng.normal(size=(n, 3)) * 10.0,
        "velocity": rng.normal(size=(n, 3)),
        "quaternion": q,
        "angular_velocity": rng.normal(size=(n, 3)),
    }


def make(truth: dict[str, np.ndarray] | None = None, **params) -> SensorModel:
    s = SensorModel("sensor", params)
    s.enter_initialization_mode(0.0)
    for name, value in (truth or {}).items():
        s.set_input(f"true_{name}", value)
    s.exit_initialization_mode()
    return s


def outputs(s: SensorModel) -> dict[str, np.ndarray]:
    return {k: s.outputs[k].copy() for k in SIGNALS}


def log_map(Q: np.ndarray) -> np.ndarray:
    """Rotation vector theta with exp(theta / 2) = Q (eta >= 0 branch)."""
    Q = np.where(Q[:, 3:4] < 0.0, -Q, Q)
    v = Q[:, :3]
    s = np.linalg.norm(v, axis=1)
    angle = 2.0 * np.arctan2(s, Q[:, 3])
    return v * np.where(s > 0, angle / np.where(s > 0, s, 1.0), 2.0)[:, None]


# --- pure functions -------------------------------------------------------------------------------------
def test_rotation_vector_quaternion_is_exact():
    theta = np.array([[0.0, 0.0, 0.0], [0.3, 0.0, 0.0], [0.0, -2.0, 0.0], [1.0, 2.0, -0.5]])
    Q = rotation_vector_quaternion(theta)
    np.testing.assert_array_equal(Q[0], [0.0, 0.0, 0.0, 1.0])
    np.testing.assert_allclose(Q[1], [math.sin(0.15), 0.0, 0.0, math.cos(0.15)], rtol=0, atol=1e-16)
    np.testing.assert_allclose(Q[2], [0.0, -math.sin(1.0), 0.0, math.cos(1.0)], rtol=0, atol=1e-16)
    np.testing.assert_allclose(np.linalg.norm(Q, axis=1), 1.0, rtol=0, atol=1e-15)
    np.testing.assert_allclose(log_map(Q), theta, rtol=0, atol=1e-14)


def test_perturb_attitude_is_the_corrected_product_and_a_body_rotation():
    rng = np.random.default_rng(0)
    Q = quat.normalize(rng.normal(size=(5, 4)))
    theta = rng.normal(size=(5, 3)) * 0.2
    Qm = perturb_attitude(Q, theta)
    D = rotation_vector_quaternion(theta)
    np.testing.assert_allclose(Qm, quat.normalize(quat.product(Q, D)), rtol=0, atol=1e-15)
    # R(Q (x) D) = R(D) R(Q): the measured body axes are the true ones turned by theta
    np.testing.assert_allclose(quat.rotation(Qm), quat.rotation(D) @ quat.rotation(Q), rtol=0, atol=1e-14)
    np.testing.assert_allclose(log_map(quat.product(quat.inverse(Q), Qm)), theta, rtol=0, atol=1e-13)


# --- noise statistics -------------------------------------------------------------------------------------
SIGMA = {"position_noise": 0.05, "velocity_noise": 0.02, "attitude_noise": 0.01, "rate_noise": 0.03}


@pytest.fixture(scope="module")
def noise_samples():
    """Measurement minus truth for 100 agents over 1000 samples (1e5 per component and axis)."""
    n, steps = 100, 1000
    truth = random_truth(np.random.default_rng(1), n)
    s = make(truth, n_agents=n, seed=2024, **SIGMA)
    err = {k: np.empty((steps, n, 3)) for k in SIGNALS}
    qm = np.empty((steps, n, 4))
    for k in range(steps):
        s.do_step(k * 0.001, 0.001)
        for name in ("position", "velocity", "angular_velocity"):
            err[name][k] = s.outputs[name] - truth[name]
        qm[k] = s.outputs["quaternion"]
        err["quaternion"][k] = log_map(quat.product(quat.inverse(truth["quaternion"]), s.outputs["quaternion"]))
    return err, qm


@pytest.mark.parametrize(
    "signal, sigma",
    [
        ("position", SIGMA["position_noise"]),
        ("velocity", SIGMA["velocity_noise"]),
        ("quaternion", SIGMA["attitude_noise"]),
        ("angular_velocity", SIGMA["rate_noise"]),
    ],
)
def test_noise_mean_and_variance(noise_samples, signal, sigma):
    err, _ = noise_samples
    e = err[signal].reshape(-1, 3)
    m = e.shape[0]
    # mean: 4 standard errors sigma / sqrt(m); variance: 4 standard errors sigma^2 sqrt(2 / m)
    np.testing.assert_array_less(np.abs(e.mean(axis=0)), 4.0 * sigma / math.sqrt(m))
    np.testing.assert_allclose(e.var(axis=0), sigma**2, rtol=4.0 * math.sqrt(2.0 / m))
    # Gaussian: the fourth standardised moment is 3
    kurt = ((e - e.mean(axis=0)) ** 4).mean(axis=0) / e.var(axis=0) ** 2
    np.testing.assert_allclose(kurt, 3.0, atol=0.1)
    # the axes and the time steps are uncorrelated
    c = np.corrcoef(e.T)
    assert np.abs(c[np.triu_indices(3, 1)]).max() < 4.0 / math.sqrt(m)
    series = err[signal][:, :, 0]
    lag1 = np.mean(series[1:] * series[:-1]) / np.mean(series * series)
    assert abs(lag1) < 4.0 / math.sqrt(series[1:].size)


def test_measured_quaternions_are_unit(noise_samples):
    _, qm = noise_samples
    np.testing.assert_allclose(np.linalg.norm(qm, axis=2), 1.0, rtol=0, atol=2e-16 * 4)


def test_signals_use_separate_draws(noise_samples):
    err, _ = noise_samples
    a = err["position"].ravel() / SIGMA["position_noise"]
    b = err["velocity"].ravel() / SIGMA["velocity_noise"]
    assert abs(np.mean(a * b)) < 4.0 / math.sqrt(a.size)


# --- delay and sample-and-hold (exact) -----------------------------------------------------------------
def ramp(k: int, n: int = 2) -> dict[str, np.ndarray]:
    """A distinct, exactly representable input for every point k (the quaternion is a unit yaw)."""
    base = float(k)
    return {
        "position": np.full((n, 3), base) + np.arange(3),
        "velocity": np.full((n, 3), -base),
        "quaternion": np.tile(quat.yaw(0.001 * k), (n, 1)),
        "angular_velocity": np.full((n, 3), 0.5 * base),
    }


def drive(s: SensorModel, steps: int) -> list[dict[str, np.ndarray]]:
    """Feed ramp(k) at point k (as the plant would) and collect the outputs of every do_step."""
    seen = []
    n = s.params["n_agents"]
    for k in range(steps):
        for name, value in ramp(k, n).items():
            s.set_input(f"true_{name}", value)
        s.do_step(k * 0.001, 0.001)
        seen.append(outputs(s))
    return seen


@pytest.mark.parametrize("delay, every", [(0, 1), (3, 1), (0, 4), (5, 3), (2, 7), (1, 1)])
def test_delay_and_hold_exact(delay, every):
    s = make(ramp(0), n_agents=2, delay_steps=delay, sample_every=every)
    seen = drive(s, 60)
    for k, out in enumerate(seen):
        # newest sample taken at least `delay` steps ago; before that the sample of point 0
        source = every * ((k - delay) // every) if k >= delay else 0
        for name in SIGNALS:
            np.testing.assert_array_equal(out[name], ramp(source)[name], err_msg=f"{name} at k = {k}")


def test_delay_shift_is_exact_with_noise():
    """With noise, the delayed output at k is bit for bit the undelayed output at k - d."""
    kw = dict(n_agents=3, seed=4, **SIGMA)
    plain = drive(make(ramp(0, 3), **kw), 80)
    delayed = drive(make(ramp(0, 3), delay_steps=6, **kw), 80)
    for k in range(6, 80):
        for name in SIGNALS:
            np.testing.assert_array_equal(delayed[k][name], plain[k - 6][name])
    held = drive(make(ramp(0, 3), sample_every=5, **kw), 80)
    for k in range(80):
        for name in SIGNALS:
            np.testing.assert_array_equal(held[k][name], held[5 * (k // 5)][name])


def test_zero_noise_zero_delay_is_the_identity_bit_for_bit():
    rng = np.random.default_rng(7)
    n = 6
    s = make(n_agents=n, seed=1)
    for k in range(50):
        truth = random_truth(rng, n)
        truth["position"][0, 0] = -0.0
        truth["velocity"][1] = [1e-300, -1e300, 5e-324]
        truth["quaternion"][2] = [1e-9, 0.0, -1e-9, 1.0]  # not exactly unit: passed through untouched
        for name, value in truth.items():
            s.set_input(f"true_{name}", value)
        s.do_step(k * 0.01, 0.01)
        for name in SIGNALS:
            assert s.outputs[name].tobytes() == truth[name].tobytes(), name


# --- seeding, initialisation and state ------------------------------------------------------------------
def test_seeded_reproducibility_and_common_random_numbers():
    kw = dict(n_agents=4, **SIGMA)
    a = drive(make(ramp(0, 4), seed=10, **kw), 30)
    b = drive(make(ramp(0, 4), seed=10, **kw), 30)
    c = drive(make(ramp(0, 4), seed=11, **kw), 30)
    d = drive(make(ramp(0, 4), seed=10, **{**kw, "velocity_noise": 0.5, "rate_noise": 0.0}), 30)
    for k in range(30):
        for name in SIGNALS:
            np.testing.assert_array_equal(a[k][name], b[k][name])
        assert not np.array_equal(a[k]["position"], c[k]["position"])
        # changing another signal's sigma leaves the position and attitude noise unchanged
        np.testing.assert_array_equal(a[k]["position"], d[k]["position"])
        np.testing.assert_array_equal(a[k]["quaternion"], d[k]["quaternion"])
        np.testing.assert_allclose(
            d[k]["velocity"] - ramp(k, 4)["velocity"], 25 * (a[k]["velocity"] - ramp(k, 4)["velocity"])
        )


def test_initialisation_and_first_step_share_the_point_zero_draw():
    truth = random_truth(np.random.default_rng(3), 6)
    s = make(truth, seed=5, **SIGMA)
    at_init = outputs(s)
    s.do_step(0.0, 0.001)
    for name in SIGNALS:
        np.testing.assert_array_equal(s.outputs[name], at_init[name])
    s.do_step(0.001, 0.001)  # point 1: a new draw
    assert not np.array_equal(s.outputs["position"], at_init["position"])


def test_snapshot_restore_round_trip():
    s = make(ramp(0, 3), n_agents=3, seed=8, delay_steps=4, sample_every=3, **SIGMA)
    drive(s, 20)
    snap = s.get_state()

    def continue_from(k0: int, steps: int) -> list[dict[str, np.ndarray]]:
        seen = []
        for k in range(k0, k0 + steps):
            for name, value in ramp(k, 3).items():
                s.set_input(f"true_{name}", value)
            s.do_step(k * 0.001, 0.001)
            seen.append(outputs(s))
        return seen

    first = continue_from(20, 25)
    s.set_state(snap)
    again = continue_from(20, 25)
    for x, y in zip(first, again):
        for name in SIGNALS:
            np.testing.assert_array_equal(x[name], y[name])


@pytest.mark.parametrize(
    "params, message",
    [
        ({"position_noise": -0.1}, ">= 0"),
        ({"delay_steps": -1}, ">= 0"),
        ({"delay_steps": 1.5}, "integer"),
        ({"sample_every": 0}, ">= 1"),
        ({"seed": "a"}, "integer"),
        ({"attitude_noise": float("nan")}, "finite"),
    ],
)
def test_bad_parameters(params, message):
    with pytest.raises(ScenarioError, match=message):
        SensorModel("sensor", params)


# --- in the co-simulation graph -----------------------------------------------------------------------
class Recorder(Component):
    """A stand-in controller: reads the measured state, commands hover, remembers what it saw."""

    PARAMETERS = (ParameterSpec("n_agents", 2, "1", "N", kind="int"),)

    def _declare(self):
        n = self.params["n_agents"]
        hover = np.zeros((n, 3))
        hover[:, 2] = 9.8
        return [
            var("position", "input", (n, 3), "m", "measured p"),
            var("velocity", "input", (n, 3), "m/s", "measured v"),
            var("thrust_vector", "output", (n, 3), "N", "U", start=hover),
            var("torque", "output", (n, 3), "N.m", "Gamma"),
        ]

    def _initialize(self, t0):
        self.seen = []

    def _step(self, t, h):
        self.seen.append(self.inputs["position"].copy())
        self.outputs["thrust_vector"][:, 0] = 0.5 * np.sin(10.0 * t)  # make the state move


def sensed_system(delay: int) -> tuple[Master, QuadrotorPlant, Recorder]:
    plant = QuadrotorPlant(
        "plant", {"n_agents": 2, "initial_position": [[0.0, 0.0, 0.0], [1.0, 2.0, 3.0]], "disturbance": False}
    )
    sensor = SensorModel("sensor", {"n_agents": 2, "delay_steps": delay})
    ctrl = Recorder("ctrl", {"n_agents": 2})
    conns = [Connection(f"plant.{k}", f"sensor.true_{k}") for k in SIGNALS]
    conns += [Connection("sensor.position", "ctrl.position"), Connection("sensor.velocity", "ctrl.velocity")]
    conns += [Connection("ctrl.thrust_vector", "plant.thrust_vector"), Connection("ctrl.torque", "plant.torque")]
    comps = {"plant": plant, "sensor": sensor, "ctrl": ctrl}
    system = SystemDescription(comps, conns, step=0.01, order=["sensor", "ctrl", "plant"])
    return Master(system), plant, ctrl


def test_in_gauss_seidel_order_the_controller_sees_the_plant_at_the_same_time():
    master, plant, ctrl = sensed_system(delay=0)
    master.initialize(0.0)
    truth = []
    for _ in range(40):
        truth.append(plant.outputs["position"].copy())
        master.step()
    for k in range(40):
        np.testing.assert_array_equal(ctrl.seen[k], truth[k])
    master2, plant2, ctrl2 = sensed_system(delay=3)
    master2.initialize(0.0)
    truth2 = []
    for _ in range(40):
        truth2.append(plant2.outputs["position"].copy())
        master2.step()
    for k in range(40):
        np.testing.assert_array_equal(ctrl2.seen[k], truth2[max(k - 3, 0)])
    assert SensorModel.FEEDTHROUGH is True and SensorModel.OUTPUTS_AT == "start"
