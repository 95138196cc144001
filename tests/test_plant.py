"""Tests of the quadrotor plant (spec §1.3, §7): analytic solutions, an independent rhs, RK4 order."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from quadfleet.components import quaternion as qt
from quadfleet.components.plant import (
    QuadrotorPlant,
    RigidBodyModel,
    coefficient_matrix,
    disturbance_force,
    disturbance_torque,
    rigid_body_derivative,
    rk4_step,
)
from quadfleet.errors import DivergenceError, ScenarioError

G = 9.8
IDENTITY = [0.0, 0.0, 0.0, 1.0]


def make_plant(t0: float = 0.0, **params) -> QuadrotorPlant:
    plant = QuadrotorPlant("plant", params)
    plant.enter_initialization_mode(t0)
    plant.exit_initialization_mode()
    return plant


def run(plant: QuadrotorPlant, t0: float, h: float, steps: int) -> float:
    t = t0
    for _ in range(steps):
        plant.do_step(t, h)
        t += h
    return t


def reference_rhs(x, t, u, torque, mass, gravity, inertia, thrust_mode, aF, wF, aG, wG):
    """Eq. (1)-(2) written with the general matrices (R, E, cross products), one vehicle at a time."""
    out = np.empty_like(x)
    dF = aF * math.sin(wF * t)
    dG = aG * math.sin(wG * t)
    for j in range(x.shape[0]):
        v, Q, w = x[j, 3:6], x[j, 6:10], x[j, 10:13]
        if thrust_mode:
            force = -u[j] * qt.rotation(Q).T @ np.array([0.0, 0.0, 1.0])
        else:
            force = -u[j]
        I = np.diag(inertia[j])
        out[j, 0:3] = v
        out[j, 3:6] = np.array([0.0, 0.0, gravity]) + (force + dF) / mass[j]
        out[j, 6:10] = 0.5 * qt.kinematics_matrix(Q) @ w
        out[j, 10:13] = np.linalg.solve(I, torque[j] - np.cross(w, I @ w) + dG)
    return out


def random_setup(thrust_mode: bool, seed: int, n: int = 4):
    rng = np.random.default_rng(seed)
    x = rng.normal(size=(n, 13))
    x[:, 10:13] *= 3.0
    mass = rng.uniform(0.5, 2.0, n)
    inertia = rng.uniform(0.02, 0.2, (n, 3))
    u = rng.uniform(5.0, 15.0, n) if thrust_mode else rng.normal(size=(n, 3)) * 5.0
    torque = rng.normal(size=(n, 3))
    aF, aG = rng.normal(size=3), rng.normal(size=3)
    model = RigidBodyModel(mass, 9.81, inertia, thrust_mode, aF, 1.3, aG, 2.1)
    return x, mass, inertia, u, torque, aF, aG, model


@pytest.mark.parametrize("thrust_mode", [False, True])
def test_rhs_matches_independent_formula(thrust_mode):
    """Non-unit quaternions too: the rhs is the exact polynomial vector field RK4 integrates."""
    x, mass, inertia, u, torque, aF, aG, model = random_setup(thrust_mode, 1)
    for t in (0.0, 0.37, 5.2):
        got = rigid_body_derivative(x, t, u, torque, model)
        want = reference_rhs(x, t, u, torque, mass, 9.81, inertia, thrust_mode, aF, 1.3, aG, 2.1)
        np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-12)


def test_gyroscopic_term_by_hand():
    # I = diag(1, 2, 3), w = [1, 1, 1]: w x (I w) = [1,1,1] x [1,2,3] = [1, -2, 1]; w_dot = -[1, -1, 1/3].
    model = RigidBodyModel(np.ones(1), 0.0, np.array([[1.0, 2.0, 3.0]]), False, np.zeros(3), 1.0, np.zeros(3), 1.0)
    x = np.zeros((1, 13))
    x[0, 6:10] = IDENTITY
    x[0, 10:13] = 1.0
    d = rigid_body_derivative(x, 0.0, np.zeros((1, 3)), np.zeros((1, 3)), model)
    np.testing.assert_allclose(d[0, 10:13], [-1.0, 1.0, -1.0 / 3.0], atol=1e-15)


def test_coefficient_matrix_has_no_thrust_terms_in_force_mode():
    assert not np.any(coefficient_matrix(False)[:, 0:6])
    assert np.any(coefficient_matrix(True)[:, 3:6])


def test_disturbance_values():
    model = RigidBodyModel(np.ones(1), G, np.ones((1, 3)), False, np.array([1.0, 2.0, 3.0]), 1.0, np.ones(3), math.pi)
    np.testing.assert_allclose(disturbance_force(model, math.pi / 2), [1.0, 2.0, 3.0])
    np.testing.assert_allclose(disturbance_torque(model, 0.5), [1.0, 1.0, 1.0])
    np.testing.assert_allclose(disturbance_torque(model, 1.0), [0.0, 0.0, 0.0], atol=1e-15)


@pytest.mark.parametrize("actuation", ["force", "thrust"])
def test_hover_stays_put(actuation):
    n = 3
    p0 = np.array([[0.0, 0.0, 0.0], [1.0, -2.0, 3.0], [-5.0, 4.0, -1.0]])
    plant = make_plant(
        n_agents=n,
        actuation=actuation,
        disturbance=False,
        initial_position=p0,
        initial_quaternion=IDENTITY,
        mass=[1.0, 1.3, 0.7],
    )
    mg = np.array([1.0, 1.3, 0.7]) * G
    if actuation == "force":
        np.testing.assert_allclose(plant.inputs["thrust_vector"][:, 2], mg)  # hover is the start value
        assert "thrust" not in plant.inputs
        U = np.zeros((n, 3))
        U[:, 2] = mg
        plant.set_input("thrust_vector", U)
    else:
        assert "thrust_vector" not in plant.inputs
        plant.set_input("thrust", mg)
    run(plant, 0.0, 1e-3, 1000)
    np.testing.assert_allclose(plant.outputs["position"], p0, rtol=0, atol=1e-12)
    np.testing.assert_allclose(plant.outputs["velocity"], 0.0, atol=1e-12)
    np.testing.assert_allclose(plant.outputs["quaternion"], np.tile(IDENTITY, (n, 1)), atol=1e-15)
    np.testing.assert_allclose(plant.outputs["angular_velocity"], 0.0, atol=0)


def test_free_fall_matches_half_g_t_squared():
    v0 = np.array([[0.0, 0.0, 0.0], [1.0, 0.5, -3.0]])
    p0 = np.array([[0.0, 0.0, 0.0], [2.0, 1.0, 0.0]])
    plant = make_plant(
        n_agents=2, disturbance=False, initial_position=p0, initial_velocity=v0, initial_quaternion=IDENTITY
    )
    plant.set_input("thrust_vector", np.zeros((2, 3)))
    t = run(plant, 0.0, 1e-3, 1000)
    e3 = np.array([0.0, 0.0, 1.0])
    np.testing.assert_allclose(plant.outputs["position"], p0 + v0 * t + 0.5 * G * t * t * e3, atol=1e-12)
    np.testing.assert_allclose(plant.outputs["velocity"], v0 + G * t * e3, atol=1e-12)
    assert plant.outputs["position"][0, 2] == pytest.approx(4.9, abs=1e-12)


@pytest.mark.parametrize("actuation", ["force", "thrust"])
def test_constant_rate_about_b3_gives_analytic_quaternion(actuation):
    """I w_dot = 0 exactly about a principal axis: Q(t) = yaw(psi0 + w t) = [0, 0, sin, cos]."""
    w0, psi0 = 2.0, 0.3
    plant = make_plant(
        n_agents=2,
        actuation=actuation,
        disturbance=False,
        initial_quaternion=[IDENTITY, qt.yaw(psi0)],
        initial_angular_velocity=[0.0, 0.0, w0],
        initial_position=[0.0, 0.0, 0.0],
    )
    t = run(plant, 0.0, 1e-3, 2000)
    np.testing.assert_allclose(
        plant.outputs["quaternion"][0], [0, 0, math.sin(w0 * t / 2), math.cos(w0 * t / 2)], atol=1e-12
    )
    np.testing.assert_allclose(plant.outputs["quaternion"][1], qt.yaw(psi0 + w0 * t), atol=1e-12)
    np.testing.assert_array_equal(plant.outputs["angular_velocity"], [[0.0, 0.0, w0]] * 2)


def test_constant_rate_about_b1_on_a_symmetric_body():
    w0 = 1.5
    plant = make_plant(
        n_agents=1,
        disturbance=False,
        initial_quaternion=IDENTITY,
        initial_angular_velocity=[w0, 0.0, 0.0],
        initial_position=[0.0, 0.0, 0.0],
    )
    t = run(plant, 0.0, 1e-3, 1000)
    np.testing.assert_allclose(
        plant.outputs["quaternion"][0], [math.sin(w0 * t / 2), 0, 0, math.cos(w0 * t / 2)], atol=1e-12
    )


def _smooth_case(**extra) -> dict:
    """Coupled thrust-mode case with both disturbances and constant torques (smooth, non-trivial)."""
    return dict(
        n_agents=2,
        actuation="thrust",
        initial_position=[[0.0, 0.0, 0.0], [1.0, 2.0, -1.0]],
        initial_velocity=[[0.5, -0.2, 0.1], [0.0, 1.0, 0.0]],
        initial_quaternion=[[0.0, 0.0, 0.6, 0.8], list(qt.normalize(np.array([0.1, -0.2, 0.3, 0.9])))],
        initial_angular_velocity=[[0.3, -0.5, 0.8], [1.0, 0.2, -0.4]],
        force_disturbance_amplitude=[1.0, -0.5, 2.0],
        torque_disturbance_amplitude=[0.02, 0.03, -0.05],
        **extra,
    )


def _exact_reference(
    plant: QuadrotorPlant, t0: float, t1: float, thrust, torque, freeze_time: bool = False
) -> np.ndarray:
    """Tight DOP853 solution of the same vector field; ``freeze_time`` holds the disturbances at t0."""
    x0 = plant.state_vector()
    model = plant.model
    f = lambda t, y: rigid_body_derivative(y.reshape(x0.shape), t0 if freeze_time else t, thrust, torque, model)
    sol = solve_ivp(lambda t, y: f(t, y).ravel(), (t0, t1), x0.ravel(), method="DOP853", rtol=1e-13, atol=1e-13)
    return sol.y[:, -1].reshape(x0.shape)


def test_rk4_fourth_order_convergence():
    thrust = np.array([10.5, 9.0])
    torque = np.array([[0.01, -0.02, 0.005], [0.0, 0.01, 0.02]])
    t0, t1 = 0.2, 1.2
    ref = None
    errors = []
    for steps in (10, 20, 40):
        plant = make_plant(t0, **_smooth_case())
        plant.set_input("thrust", thrust)
        plant.set_input("torque", torque)
        if ref is None:
            ref = _exact_reference(plant, t0, t1, thrust, torque)
        h = (t1 - t0) / steps
        run(plant, t0, h, steps)
        errors.append(np.abs(plant.state_vector() - ref).max())
    ratios = [errors[0] / errors[1], errors[1] / errors[2]]
    assert errors[-1] > 1e-11  # well above the reference's own error
    for r in ratios:
        assert 15.0 < r < 17.0, (errors, ratios)


def test_one_step_with_disturbance_matches_tight_solve_ivp():
    thrust = np.array([10.0, 9.5])
    torque = np.zeros((2, 3))
    plant = make_plant(0.4, **_smooth_case())
    plant.set_input("thrust", thrust)
    ref = _exact_reference(plant, 0.4, 0.41, thrust, torque)
    held = _exact_reference(plant, 0.4, 0.41, thrust, torque, freeze_time=True)
    plant.do_step(0.4, 0.01)
    assert plant.time == pytest.approx(0.41)
    # RK4 local error O(h^5) ~ 1e-11 here; disturbances held at t would be off by O(h^2) ~ 1e-5.
    np.testing.assert_allclose(plant.state_vector(), ref, rtol=0, atol=1e-9)
    assert np.abs(held - ref).max() > 1e-6


def test_force_disturbance_enters_at_stage_times_simpson():
    """Force mode, level, no rotation: one RK4 step is Simpson's rule on a(t) = g e3 - U/m + d_F(t)/m.

    v1 = v0 + h/6 (a(t) + 4 a(t + h/2) + a(t + h)),  p1 = p0 + h v0 + h^2/6 (a(t) + 2 a(t + h/2)).
    Holding d_F at t instead would give v1 - v0 = h a(t), off by O(h^2) ~ 5e-4 here.
    """
    m, h, t = 1.5, 0.05, 0.7
    aF = np.array([1.0, -2.0, 0.5])
    U = np.array([[0.3, 0.1, 12.0]])
    plant = make_plant(
        t,
        n_agents=1,
        mass=m,
        initial_position=[1.0, 2.0, 3.0],
        initial_velocity=[0.2, 0.0, -0.1],
        initial_quaternion=IDENTITY,
        torque_disturbance_amplitude=[0.0, 0.0, 0.0],
        force_disturbance_amplitude=aF,
        force_disturbance_frequency=2.0,
    )
    plant.set_input("thrust_vector", U)
    plant.do_step(t, h)
    acc = lambda s: np.array([0.0, 0.0, G]) - U[0] / m + aF * math.sin(2.0 * s) / m
    v1 = np.array([0.2, 0.0, -0.1]) + h / 6 * (acc(t) + 4 * acc(t + h / 2) + acc(t + h))
    p1 = np.array([1.0, 2.0, 3.0]) + h * np.array([0.2, 0.0, -0.1]) + h * h / 6 * (acc(t) + 2 * acc(t + h / 2))
    np.testing.assert_allclose(plant.outputs["velocity"][0], v1, rtol=0, atol=1e-14)
    np.testing.assert_allclose(plant.outputs["position"][0], p1, rtol=0, atol=1e-14)
    held = np.array([0.2, 0.0, -0.1]) + h * acc(t)
    assert np.abs(held - v1).max() > 1e-4


def test_torque_disturbance_enters_at_stage_times():
    """Level, at rest, symmetric rates stay about b3 only: w3 after one step is Simpson on d_G3 / I3."""
    h, t, w = 0.04, 0.3, math.pi
    plant = make_plant(
        t,
        n_agents=1,
        initial_quaternion=IDENTITY,
        initial_position=[0.0, 0.0, 0.0],
        force_disturbance_amplitude=[0.0, 0.0, 0.0],
        torque_disturbance_amplitude=[0.0, 0.0, 0.6],
    )
    plant.do_step(t, h)
    g = lambda s: 0.6 * math.sin(w * s) / 0.12
    want = h / 6 * (g(t) + 4 * g(t + h / 2) + g(t + h))
    np.testing.assert_allclose(plant.outputs["angular_velocity"][0], [0.0, 0.0, want], rtol=0, atol=1e-15)


def test_thrust_mode_tilted_attitude_accelerates_sideways():
    """Roll phi about b1: R(Q)^T e3 = [0, -sin phi, cos phi] (spec §1.2), so with T = m g / cos phi
    the force -T b3 + m g e3 = [0, m g tan phi, 0]: constant acceleration g tan phi along +e2."""
    phi, m = math.radians(30.0), 1.2
    Q = [math.sin(phi / 2), 0.0, 0.0, math.cos(phi / 2)]
    plant = make_plant(
        n_agents=1,
        actuation="thrust",
        mass=m,
        disturbance=False,
        initial_quaternion=Q,
        initial_position=[0.0, 0.0, 0.0],
    )
    T = m * G / math.cos(phi)
    plant.set_input("thrust", [T])
    d = rigid_body_derivative(plant.state_vector(), 0.0, np.array([T]), np.zeros((1, 3)), plant.model)
    np.testing.assert_allclose(d[0, 3:6], [0.0, G * math.tan(phi), 0.0], atol=1e-14)
    assert G * math.tan(phi) == pytest.approx(5.65803, abs=1e-5)
    t = run(plant, 0.0, 1e-3, 200)
    np.testing.assert_allclose(plant.outputs["position"][0], [0.0, 0.5 * G * math.tan(phi) * t * t, 0.0], atol=1e-12)
    np.testing.assert_allclose(plant.outputs["quaternion"][0], Q, atol=1e-15)


def test_force_mode_ignores_attitude():
    plant = make_plant(
        n_agents=1, disturbance=False, initial_quaternion=[0.0, 0.6, 0.0, 0.8], initial_position=[0.0, 0.0, 0.0]
    )
    plant.set_input("thrust_vector", [[1.0, 0.0, G]])
    d = rigid_body_derivative(plant.state_vector(), 0.0, np.array([[1.0, 0.0, G]]), np.zeros((1, 3)), plant.model)
    np.testing.assert_allclose(d[0, 3:6], [-1.0, 0.0, 0.0], atol=1e-15)


def test_substeps_equal_smaller_steps():
    a = make_plant(0.0, **_smooth_case(substeps=4))
    b = make_plant(0.0, **_smooth_case())
    for p in (a, b):
        p.set_input("thrust", [10.0, 9.0])
        p.set_input("torque", [[0.01, 0.0, 0.0], [0.0, 0.0, -0.01]])
    a.do_step(0.0, 0.02)
    run(b, 0.0, 0.005, 4)
    np.testing.assert_allclose(a.state_vector(), b.state_vector(), rtol=0, atol=1e-13)


def test_quaternion_renormalised_after_each_step():
    plant = make_plant(**_smooth_case())
    run(plant, 0.0, 0.01, 50)
    np.testing.assert_allclose(np.linalg.norm(plant.outputs["quaternion"], axis=1), 1.0, atol=1e-15)


def test_rk4_step_function_is_pure():
    x, mass, inertia, u, torque, aF, aG, model = random_setup(True, 3)
    x[:, 6:10] /= np.linalg.norm(x[:, 6:10], axis=1, keepdims=True)
    x_copy = x.copy()
    a = rk4_step(x, 0.1, 1e-3, u, torque, model)
    b = rk4_step(x, 0.1, 1e-3, u, torque, model)
    np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(x, x_copy)


def test_outputs_are_set_from_the_initial_state():
    plant = QuadrotorPlant("plant", {})
    np.testing.assert_allclose(plant.outputs["position"][1], [0.45, 5.2, 2.8])  # start values already
    plant.enter_initialization_mode(0.0)
    plant.exit_initialization_mode()
    np.testing.assert_allclose(plant.outputs["position"][5], [0.75, 1.5, -1.5])
    np.testing.assert_allclose(plant.outputs["quaternion"], np.tile([0.0, 0.0, 0.6, 0.8], (6, 1)))
    np.testing.assert_array_equal(plant.outputs["velocity"], 0.0)
    np.testing.assert_array_equal(plant.outputs["angular_velocity"], 0.0)
    assert plant.params["mass"].shape == (6,) and plant.params["inertia"].shape == (6, 3)


def test_nan_input_raises_divergence_naming_the_agent():
    plant = make_plant(n_agents=3, initial_position=[0.0, 0.0, 0.0])
    run(plant, 0.0, 1e-3, 5)
    before = {k: v.copy() for k, v in plant.outputs.items()}
    U = plant.inputs["thrust_vector"].copy()
    U[1, 0] = np.nan
    plant.set_input("thrust_vector", U)
    with pytest.raises(DivergenceError) as info:
        plant.do_step(0.005, 1e-3)
    assert "agent 2" in info.value.reason
    assert "velocity" in info.value.reason and "thrust_vector" in info.value.reason
    assert info.value.time == pytest.approx(0.006)
    for k, v in before.items():  # the failing step is not committed
        np.testing.assert_array_equal(plant.outputs[k], v)


@pytest.mark.filterwarnings("ignore:invalid value encountered")
def test_nan_torque_names_the_agent_and_input():
    plant = make_plant(n_agents=2, initial_position=[0.0, 0.0, 0.0])
    plant.set_input("torque", [[0.0, 0.0, 0.0], [0.0, np.inf, 0.0]])
    with pytest.raises(DivergenceError, match="agent 2: non-finite .*angular_velocity") as info:
        plant.do_step(0.0, 1e-3)
    assert info.value.reason.endswith("non-finite input torque")


def test_quaternion_drift_raises_divergence():
    plant = make_plant(
        n_agents=2,
        initial_position=[0.0, 0.0, 0.0],
        initial_angular_velocity=[[0.0, 0.0, 1.0], [0.0, 0.0, 400.0]],
    )
    with pytest.raises(DivergenceError, match="agent 2: quaternion norm") as info:
        plant.do_step(0.0, 0.01)
    assert "quaternion_drift_tolerance" in info.value.reason
    # the same step is fine with a loose tolerance, and fine with small sub-steps
    make_plant(
        n_agents=2,
        initial_position=[0.0, 0.0, 0.0],
        quaternion_drift_tolerance=1.0,
        initial_angular_velocity=[[0.0, 0.0, 1.0], [0.0, 0.0, 400.0]],
    ).do_step(0.0, 0.01)
    make_plant(
        n_agents=2,
        initial_position=[0.0, 0.0, 0.0],
        substeps=20,
        initial_angular_velocity=[[0.0, 0.0, 1.0], [0.0, 0.0, 400.0]],
    ).do_step(0.0, 0.01)


@pytest.mark.parametrize(
    "params, field",
    [
        ({"mass": 0.0}, "plant.mass"),
        ({"mass": -1.0}, "plant.mass"),
        ({"mass": [1.0, 1.0, 0.0, 1.0, 1.0, 1.0]}, "plant.mass"),
        ({"mass": [1.0, 1.0]}, "plant.mass"),
        ({"inertia": [0.039, 0.0, 0.12]}, "plant.inertia"),
        ({"inertia": [[0.039, 0.039, 0.12]] * 5}, "plant.inertia"),
        ({"initial_quaternion": [0.0, 0.0, 0.6, 0.81]}, "plant.initial_quaternion"),
        ({"initial_quaternion": [0.0, 0.0, 1.0]}, "plant.initial_quaternion"),
        ({"initial_position": [[0.0, 0.0, 0.0]] * 5}, "plant.initial_position"),
        ({"n_agents": 3}, "plant.initial_position"),  # the default has the paper's six rows
        ({"initial_velocity": [0.0, 0.0]}, "plant.initial_velocity"),
        ({"initial_angular_velocity": [[0.0, 0.0, 0.0, 0.0]] * 6}, "plant.initial_angular_velocity"),
        ({"n_agents": 0}, "plant.n_agents"),
        ({"actuation": "torque"}, "plant.actuation"),
        ({"substeps": 0}, "plant.substeps"),
        ({"gravity": -9.8}, "plant.gravity"),
        ({"force_disturbance_amplitude": [1.0, 1.0]}, "plant.force_disturbance_amplitude"),
        ({"quaternion_drift_tolerance": 0.0}, "plant.quaternion_drift_tolerance"),
        ({"initial_position": [0.0, np.nan, 0.0]}, "plant.initial_position"),
        ({"thrust": 1.0}, "plant.thrust"),
    ],
)
def test_bad_parameters_raise_scenario_error(params, field):
    with pytest.raises(ScenarioError) as info:
        QuadrotorPlant("plant", params)
    assert info.value.field == field


def test_non_unit_quaternion_names_the_agent():
    Q = np.tile([0.0, 0.0, 0.6, 0.8], (6, 1))
    Q[4] = [0.0, 0.0, 0.6, 0.8 + 1e-8]
    with pytest.raises(ScenarioError, match="agent 5"):
        QuadrotorPlant("plant", {"initial_quaternion": Q})
    Q[4] = [0.0, 0.0, 0.6, 0.8 + 1e-10]  # within 1e-9: accepted and normalised
    plant = QuadrotorPlant("plant", {"initial_quaternion": Q})
    assert abs(np.linalg.norm(plant.params["initial_quaternion"][4]) - 1.0) < 1e-15


def test_get_set_state_round_trip():
    plant = make_plant(**_smooth_case())
    plant.set_input("thrust", [10.0, 9.0])
    run(plant, 0.0, 1e-3, 20)
    snap = plant.get_state()
    plant.set_input("torque", [[0.01, 0.0, 0.0], [0.0, 0.02, 0.0]])
    run(plant, plant.time, 1e-3, 10)
    first = {k: v.copy() for k, v in plant.outputs.items()}
    state_first = plant.state_vector()
    plant.set_state(snap)
    assert plant.time == pytest.approx(0.02)
    np.testing.assert_array_equal(plant.inputs["torque"], 0.0)
    plant.set_input("torque", [[0.01, 0.0, 0.0], [0.0, 0.02, 0.0]])
    run(plant, plant.time, 1e-3, 10)
    for k, v in first.items():
        np.testing.assert_array_equal(plant.outputs[k], v)
    np.testing.assert_array_equal(plant.state_vector(), state_first)
    assert not np.array_equal(plant.state_vector(), snap["state"]["_x"])


def test_default_is_paper_simulation_one_and_stays_bounded_in_hover():
    """Six vehicles with the paper's disturbances and hover thrust: a short open-loop run stays finite."""
    plant = make_plant()
    assert set(plant.inputs) == {"thrust_vector", "torque"}
    assert set(plant.outputs) == {"position", "velocity", "quaternion", "angular_velocity"}
    run(plant, 0.0, 1e-3, 100)
    # d_F = sin t: v_z(0.1) = (1 - cos 0.1) / m to RK4 accuracy (hover cancels gravity, level attitude)
    np.testing.assert_allclose(plant.outputs["velocity"][:, 2], 1.0 - math.cos(0.1), rtol=1e-10)
