"""Tests of the measurement model (components/sensing.py): noise statistics, delay, hold, seeding, timing.

Every test runs in both modes of the laws (``QUADFLEET_NUMBA=0`` for the numpy path).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from helpers import quat_numpy as quat_np

from quadfleet.components import quaternion as quat
from quadfleet.components.interface import Component, ParameterSpec, var
from quadfleet.components.plant import QuadrotorPlant
from quadfleet.components.sensing import SensorModel, perturb_attitude, rotation_vector_quaternion
from quadfleet.components.vec import quat as quaternion_of
from quadfleet.components.vec import vector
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
    """Rotation vector theta with exp(theta / 2) = Q (eta >= 0 branch), row-wise."""
    Q = np.atleast_2d(Q)
    Q = np.where(Q[:, 3:4] < 0.0, -Q, Q)
    v = Q[:, :3]
    s = np.linalg.norm(v, axis=1)
    angle = 2.0 * np.arctan2(s, Q[:, 3])
    return v * np.where(s > 0, angle / np.where(s > 0, s, 1.0), 2.0)[:, None]


def vec_of(a) -> object:
    """A 3- or 4-vector of floats in the form the laws take in this mode."""
    a = [float(x) for x in a]
    return vector(*a) if len(a) == 3 else quaternion_of(vector(*a[:3]), a[3])


def values(v) -> np.ndarray:
    """A law's vector result as a flat array (a tuple compiled, a (k, 1) array on the numpy path)."""
    return np.asarray(v, dtype=float).ravel()


# --- the laws, called with floats ------------------------------------------------------------------------
def test_rotation_vector_quaternion_by_hand():
    assert values(rotation_vector_quaternion(vec_of([0.0, 0.0, 0.0]))).tolist() == [0.0, 0.0, 0.0, 1.0]
    cases = {
        (0.3, 0.0, 0.0): [math.sin(0.15), 0.0, 0.0, math.cos(0.15)],
        (0.0, -2.0, 0.0): [0.0, -math.sin(1.0), 0.0, math.cos(1.0)],
    }
    for theta, want in cases.items():
        np.testing.assert_allclose(values(rotation_vector_quaternion(vec_of(theta))), want, rtol=0, atol=1e-16)
    theta = [1.0, 2.0, -0.5]
    Q = values(rotation_vector_quaternion(vec_of(theta)))
    assert abs(np.linalg.norm(Q) - 1.0) < 1e-15
    np.testing.assert_allclose(log_map(Q)[0], theta, rtol=0, atol=1e-14)


def test_perturb_attitude_composes_yaws():
    """About the body z axis of a yaw attitude, the error rotation adds to the yaw angle."""
    got = values(perturb_attitude(vec_of(quat.yaw(0.7)), vec_of([0.0, 0.0, 0.2])))
    np.testing.assert_allclose(got, quat.yaw(0.9), rtol=0, atol=2e-16)


def test_perturb_attitude_is_the_corrected_product_and_a_body_rotation():
    rng = np.random.default_rng(0)
    for _ in range(5):
        Q = quat_np.normalize(rng.normal(size=4))
        theta = rng.normal(size=3) * 0.2
        Qm = values(perturb_attitude(vec_of(Q), vec_of(theta)))
        D = values(rotation_vector_quaternion(vec_of(theta)))
        np.testing.assert_allclose(Qm, quat_np.normalize(quat_np.product(Q, D)), rtol=0, atol=1e-15)
        # R(Q (x) D) = R(D) R(Q): the measured body axes are the true ones turned by theta
        np.testing.assert_allclose(quat_np.rotation(Qm), quat_np.rotation(D) @ quat_np.rotation(Q), rtol=0, atol=1e-14)
        np.testing.assert_allclose(log_map(quat_np.product(quat_np.inverse(Q), Qm))[0], theta, rtol=0, atol=1e-13)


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
        err["quaternion"][k] = log_map(quat_np.product(quat_np.inverse(truth["quaternion"]), s.outputs["quaternion"]))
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


def test_the_noise_is_the_seeded_standard_normal_stream():
    """Sample k's position noise is sigma times block 0 of the k-th (4, N, 3) standard normal draw of
    PCG64(seed): one whole array per sample, in the order position, velocity, attitude, rate."""
    n, sigma = 3, 0.25
    truth = {"position": np.zeros((n, 3))}
    s = make(truth, n_agents=n, seed=99, position_noise=sigma, rate_noise=0.5, sample_every=2)
    stream = np.random.Generator(np.random.PCG64(99))
    for k in range(40):
        s.do_step(k * 0.01, 0.01)
        if k % 2 == 0:
            draw = stream.standard_normal((4, n, 3))
        np.testing.assert_array_equal(s.outputs["position"], sigma * draw[0])
        np.testing.assert_array_equal(s.outputs["angular_velocity"], 0.5 * draw[3])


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


def drive(s: SensorModel, steps: int, k0: int = 0) -> list[dict[str, np.ndarray]]:
    """Feed ramp(k) at point k (as the plant would) and collect the outputs of every do_step."""
    seen = []
    n = s.params["n_agents"]
    for k in range(k0, k0 + steps):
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
    for k in range(80):
        for name in SIGNALS:
            np.testing.assert_array_equal(delayed[k][name], plain[max(k - 6, 0)][name])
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


def test_a_zero_sigma_leaves_its_signal_untouched():
    truth = random_truth(np.random.default_rng(8), 4)
    truth["velocity"][0, 1] = -0.0
    s = make(truth, n_agents=4, seed=3, position_noise=0.1, attitude_noise=0.01)
    for k in range(10):
        s.do_step(k * 0.01, 0.01)
        for name in ("velocity", "angular_velocity"):
            assert s.outputs[name].tobytes() == truth[name].tobytes(), name
        assert not np.array_equal(s.outputs["position"], truth["position"])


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


def test_snapshot_restore_continues_the_same_stream():
    kw = dict(n_agents=3, seed=8, delay_steps=4, sample_every=3, **SIGMA)
    s = make(ramp(0, 3), **kw)
    drive(s, 20)
    snap = s.get_state()
    first = drive(s, 25, k0=20)
    s.set_state(snap)
    again = drive(s, 25, k0=20)
    other = make(ramp(0, 3), **kw)  # a fresh instance restored from the snapshot
    other.set_state(snap)
    elsewhere = drive(other, 25, k0=20)
    for x, y, z in zip(first, again, elsewhere):
        for name in SIGNALS:
            np.testing.assert_array_equal(x[name], y[name])
            np.testing.assert_array_equal(x[name], z[name])
    # the snapshot is a copy: stepping after it does not change it
    s.set_state(snap)
    assert [o["position"].tolist() for o in drive(s, 25, k0=20)] == [o["position"].tolist() for o in first]


def test_reinitialisation_restarts_the_stream():
    s = make(ramp(0, 3), n_agents=3, seed=12, **SIGMA)
    a = drive(s, 30)
    s.enter_initialization_mode(0.0)
    for name, value in ramp(0, 3).items():
        s.set_input(f"true_{name}", value)
    s.exit_initialization_mode()
    b = drive(s, 30)
    for x, y in zip(a, b):
        for name in SIGNALS:
            np.testing.assert_array_equal(x[name], y[name])


@pytest.mark.parametrize(
    "params, field, value, message",
    [
        ({"position_noise": -0.1}, "position_noise", -0.1, ">= 0"),
        ({"rate_noise": "x"}, "rate_noise", "x", "number"),
        ({"delay_steps": -1}, "delay_steps", -1, ">= 0"),
        ({"delay_steps": 1.5}, "delay_steps", 1.5, "integer"),
        ({"sample_every": 0}, "sample_every", 0, ">= 1"),
        ({"seed": "a"}, "seed", "a", "integer"),
        ({"n_agents": 0}, "n_agents", 0, ">= 1"),
        ({"gain": 1.0}, "gain", 1.0, "unknown parameter"),
    ],
)
def test_bad_parameters_name_the_field_and_value(params, field, value, message):
    with pytest.raises(ScenarioError, match=message) as info:
        SensorModel("sensor", params)
    assert info.value.field == f"sensor.{field}"
    assert info.value.value == value


def test_a_nan_sigma_is_rejected():
    with pytest.raises(ScenarioError, match="finite") as info:
        SensorModel("sensor", {"attitude_noise": float("nan")})
    assert info.value.field == "sensor.attitude_noise" and math.isnan(info.value.value)


def test_ports_and_timing_class():
    s = SensorModel("sensor", {"n_agents": 2})
    assert set(s.inputs) == {f"true_{k}" for k in SIGNALS} and set(s.outputs) == set(SIGNALS)
    assert s.variable("quaternion").shape == (2, 4) and s.variable("true_angular_velocity").unit == "rad/s"
    assert SensorModel.FEEDTHROUGH is True and SensorModel.OUTPUTS_AT == "start"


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
    for delay in (0, 3):
        master, plant, ctrl = sensed_system(delay)
        master.initialize(0.0)
        truth = []
        for _ in range(40):
            truth.append(plant.outputs["position"].copy())
            master.step()
        for k in range(40):
            np.testing.assert_array_equal(ctrl.seen[k], truth[max(k - delay, 0)])
