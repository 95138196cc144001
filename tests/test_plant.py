"""The quadrotor plant: the rigid-body laws (components/rigid_body.py, called with floats) and the
``QuadrotorPlant`` component through its ports. Analytic solutions, an independent right-hand side
integrated by scipy, RK4's order, the divergence checks and the parameter checks."""

from __future__ import annotations

import math

import numpy as np
import pytest
from helpers.laws import arr, as_vector, axis_angle, element, num, skew
from scipy.integrate import solve_ivp

from quadfleet.components import quaternion as qt
from quadfleet.components import rigid_body as rb
from quadfleet.components.plant import PAPER_INITIAL_POSITIONS, QuadrotorPlant
from quadfleet.errors import DivergenceError, ScenarioError

G = 9.8
IDENTITY = [0.0, 0.0, 0.0, 1.0]
E3 = np.array([0.0, 0.0, 1.0])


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


# --- an independent right-hand side of eq. (1)-(2) ------------------------------------------------------
def rotation(Q) -> np.ndarray:
    """R(Q) = (eta^2 - q.q) I + 2 q q^T - 2 eta S(q), as printed (for any, also non-unit, Q)."""
    q, eta = np.asarray(Q[:3]), Q[3]
    return (eta * eta - q @ q) * np.eye(3) + 2.0 * np.outer(q, q) - 2.0 * eta * skew(q)


def reference_rhs(t, x, actuation, torque, mass, inertia, gravity, thrust_mode, aF, wF, aG, wG) -> np.ndarray:
    """x_dot of the (N, 13) rows [p, v, Q, w] with the matrices R, E and cross products written out."""
    out = np.empty_like(x)
    dF, dG = np.asarray(aF) * math.sin(wF * t), np.asarray(aG) * math.sin(wG * t)
    for j in range(x.shape[0]):
        v, Q, w = x[j, 3:6], x[j, 6:10], x[j, 10:13]
        force = actuation[j] * (rotation(Q).T @ E3) if thrust_mode else actuation[j]
        E = np.vstack([Q[3] * np.eye(3) + skew(Q[:3]), -Q[:3]])
        I = np.diag(inertia[j])
        out[j, 0:3] = v
        out[j, 3:6] = gravity * E3 + (dF - force) / mass[j]
        out[j, 6:10] = 0.5 * E @ w
        out[j, 10:13] = np.linalg.solve(I, torque[j] - np.cross(w, I @ w) + dG)
    return out


def tight_solution(x0, t0, t1, rhs) -> np.ndarray:
    """DOP853 at rtol = atol = 1e-13 (its own error is far below RK4's at the steps used here)."""
    f = lambda t, y: rhs(t, y.reshape(x0.shape)).ravel()
    sol = solve_ivp(f, (t0, t1), x0.ravel(), method="DOP853", rtol=1e-13, atol=1e-13)
    return sol.y[:, -1].reshape(x0.shape)


# --- the laws, called with floats ---------------------------------------------------------------------
def law_rates(x: np.ndarray, j: int, force, torque, mass, inertia, gravity, d_force, d_torque) -> np.ndarray:
    out = np.full_like(x, np.nan)
    vectors = [as_vector(a) for a in (force, torque, inertia, d_force, d_torque)]
    f, tau, i, d_f, d_g = vectors
    rb.rigid_body_rates(x, element(j), f, tau, float(mass), i, float(gravity), d_f, d_g, out)
    return out[j]


@pytest.mark.parametrize("thrust_mode", [False, True])
def test_rigid_body_rates_against_the_independent_rhs(thrust_mode):
    """Random states (non-unit quaternions too: the polynomial field RK4 integrates), both actuation modes."""
    rng = np.random.default_rng(1)
    n = 4
    x = rng.normal(size=(n, 13))
    x[:, 10:13] *= 3.0
    mass, inertia = rng.uniform(0.5, 2.0, n), rng.uniform(0.02, 0.2, (n, 3))
    act = rng.uniform(5.0, 15.0, n) if thrust_mode else rng.normal(size=(n, 3)) * 5.0
    thrust_vector, thrust = (np.zeros((0, 3)), act) if thrust_mode else (act, np.zeros(0))
    torque = rng.normal(size=(n, 3))
    aF, aG = rng.normal(size=3), rng.normal(size=3)
    for t in (0.0, 0.37, 5.2):
        want = reference_rhs(t, x, act, torque, mass, inertia, 9.81, thrust_mode, aF, 1.3, aG, 2.1)
        d_f = arr(rb.disturbance(aF, 1.3, t))
        d_g = arr(rb.disturbance(aG, 2.1, t))
        for j in range(n):
            force = arr(rb.actuation_force(x, element(j), thrust_vector, thrust, thrust_mode))
            got = law_rates(x, j, force, torque[j], mass[j], inertia[j], 9.81, d_f, d_g)
            np.testing.assert_allclose(got, want[j], rtol=1e-13, atol=1e-13)


def test_gyroscopic_term_by_hand():
    # I = diag(1, 2, 3), w = [1, 1, 1]: w x (I w) = [1,1,1] x [1,2,3] = [1, -2, 1]; w_dot = -[1, -1, 1/3]
    x = np.zeros((1, 13))
    x[0, 6:10] = IDENTITY
    x[0, 10:13] = 1.0
    zero = (0.0, 0.0, 0.0)
    got = law_rates(x, 0, zero, zero, 1.0, (1.0, 2.0, 3.0), 0.0, zero, zero)
    np.testing.assert_allclose(got[10:13], [-1.0, 1.0, -1.0 / 3.0], rtol=0, atol=1e-15)
    np.testing.assert_allclose(got[6:10], [0.5, 0.5, 0.5, 0.0], rtol=0, atol=1e-15)  # 1/2 E(identity) w


def test_disturbance_values():
    a = np.array([1.0, 2.0, 3.0])
    np.testing.assert_allclose(arr(rb.disturbance(a, 1.0, math.pi / 2)), [1.0, 2.0, 3.0], rtol=1e-15)
    np.testing.assert_allclose(arr(rb.disturbance(a, math.pi, 1.0 / 6.0)), 0.5 * a, rtol=1e-15)
    np.testing.assert_allclose(arr(rb.disturbance(a, math.pi, 1.0)), 0.0, atol=1e-15)


def test_actuation_force_of_the_two_modes():
    x = np.zeros((2, 13))
    x[:, 6:10] = axis_angle([1, 0, 0], math.radians(30.0))
    U = np.array([[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]])
    T = np.array([7.0, 2.0])
    # force mode: U itself, whatever the attitude; thrust mode: T R(Q)^T e3 = T [0, -sin 30, cos 30]
    np.testing.assert_array_equal(arr(rb.actuation_force(x, element(1), U, T, False)), U[1])
    want = 2.0 * np.array([0.0, -0.5, math.sqrt(3.0) / 2.0])
    np.testing.assert_allclose(arr(rb.actuation_force(x, element(1), U, T, True)), want, rtol=0, atol=1e-15)


def test_quaternion_drift_and_renormalisation():
    x = np.zeros((3, 13))
    x[0, 6:10] = [0.0, 0.0, 0.6, 0.8]
    x[1, 6:10] = [0.0, 0.0, 3.0, 4.0]
    x[2, 6:10] = IDENTITY
    x[2, 4] = np.nan  # a non-finite entry anywhere in the row
    assert num(rb.quaternion_drift(x, element(0))) == pytest.approx(0.0, abs=1e-16)
    assert num(rb.quaternion_drift(x, element(1))) == pytest.approx(4.0, rel=1e-15)
    assert math.isnan(num(rb.quaternion_drift(x, element(2))))
    rb.renormalize_quaternion(x, element(1))
    np.testing.assert_allclose(x[1, 6:10], [0.0, 0.0, 0.6, 0.8], rtol=0, atol=2e-16)
    np.testing.assert_array_equal(x[1, :6], 0.0)


# --- the component: analytic solutions ------------------------------------------------------------------
@pytest.mark.parametrize("actuation", ["force", "thrust"])
def test_hover_without_disturbance_stays_put(actuation):
    n = 3
    p0 = np.array([[0.0, 0.0, 0.0], [1.0, -2.0, 3.0], [-5.0, 4.0, -1.0]])
    masses = np.array([1.0, 1.3, 0.7])
    plant = make_plant(n_agents=n, actuation=actuation, disturbance=False, initial_position=p0,
                       initial_quaternion=IDENTITY, mass=masses)  # fmt: skip
    mg = masses * G
    if actuation == "force":
        assert "thrust" not in plant.inputs
        np.testing.assert_allclose(plant.inputs["thrust_vector"], np.outer(mg, E3))  # hover is the start value
    else:
        assert "thrust_vector" not in plant.inputs
        np.testing.assert_allclose(plant.inputs["thrust"], mg)
    run(plant, 0.0, 5e-3, 200)
    np.testing.assert_allclose(plant.outputs["position"], p0, rtol=0, atol=1e-12)
    np.testing.assert_allclose(plant.outputs["velocity"], 0.0, rtol=0, atol=1e-12)
    np.testing.assert_allclose(plant.outputs["quaternion"], np.tile(IDENTITY, (n, 1)), rtol=0, atol=1e-15)
    np.testing.assert_array_equal(plant.outputs["angular_velocity"], 0.0)


def test_free_fall_is_half_g_t_squared():
    v0 = np.array([[0.0, 0.0, 0.0], [1.0, 0.5, -3.0]])
    p0 = np.array([[0.0, 0.0, 0.0], [2.0, 1.0, 0.0]])
    plant = make_plant(n_agents=2, disturbance=False, initial_position=p0, initial_velocity=v0,
                       initial_quaternion=IDENTITY)  # fmt: skip
    plant.set_input("thrust_vector", np.zeros((2, 3)))
    t = run(plant, 0.0, 5e-3, 200)  # RK4 is exact on the quadratic
    np.testing.assert_allclose(plant.outputs["position"], p0 + v0 * t + 0.5 * G * t * t * E3, rtol=0, atol=1e-12)
    np.testing.assert_allclose(plant.outputs["velocity"], v0 + G * t * E3, rtol=0, atol=1e-12)
    assert plant.outputs["position"][0, 2] == pytest.approx(4.9, abs=1e-12)


@pytest.mark.parametrize("actuation", ["force", "thrust"])
def test_constant_rate_about_b3_gives_the_analytic_quaternion(actuation):
    """I w_dot = 0 exactly about a principal axis: Q(t) = yaw(psi0 + w t)."""
    w0, psi0 = 2.0, 0.3
    plant = make_plant(n_agents=2, actuation=actuation, disturbance=False, initial_position=[0.0, 0.0, 0.0],
                       initial_quaternion=[IDENTITY, list(qt.yaw(psi0))],
                       initial_angular_velocity=[0.0, 0.0, w0])  # fmt: skip
    t = run(plant, 0.0, 2e-3, 500)  # RK4's phase error (w h / 2)^5 / 120 per step: 1e-13 in all
    np.testing.assert_allclose(plant.outputs["quaternion"][0], qt.yaw(w0 * t), rtol=0, atol=1e-12)
    np.testing.assert_allclose(plant.outputs["quaternion"][1], qt.yaw(psi0 + w0 * t), rtol=0, atol=1e-12)
    np.testing.assert_array_equal(plant.outputs["angular_velocity"], [[0.0, 0.0, w0]] * 2)


def test_constant_rate_about_b1_on_the_symmetric_body():
    w0 = 1.5
    plant = make_plant(n_agents=1, disturbance=False, initial_position=[0.0, 0.0, 0.0],
                       initial_quaternion=IDENTITY, initial_angular_velocity=[w0, 0.0, 0.0])  # fmt: skip
    t = run(plant, 0.0, 2e-3, 500)
    np.testing.assert_allclose(plant.outputs["quaternion"][0], axis_angle([1, 0, 0], w0 * t), rtol=0, atol=1e-12)


def smooth_case(**extra) -> dict:
    """A coupled thrust-mode case with both disturbances and a spinning, tilted start (smooth, non-trivial)."""
    Q1 = np.array([0.1, -0.2, 0.3, 0.9])
    case = dict(
        n_agents=2,
        actuation="thrust",
        initial_position=[[0.0, 0.0, 0.0], [1.0, 2.0, -1.0]],
        initial_velocity=[[0.5, -0.2, 0.1], [0.0, 1.0, 0.0]],
        initial_quaternion=[[0.0, 0.0, 0.6, 0.8], list(Q1 / np.linalg.norm(Q1))],
        initial_angular_velocity=[[0.3, -0.5, 0.8], [1.0, 0.2, -0.4]],
        force_disturbance_amplitude=[1.0, -0.5, 2.0],
        torque_disturbance_amplitude=[0.02, 0.03, -0.05],
    )
    return case | extra


def smooth_rhs(plant: QuadrotorPlant, thrust, torque, freeze_at: float | None = None):
    """The independent rhs with the plant's parameters; ``freeze_at`` holds the disturbances at that time."""
    p = plant.params

    def rhs(t, x):
        ts = t if freeze_at is None else freeze_at
        return reference_rhs(ts, x, thrust, torque, p["mass"], p["inertia"], p["gravity"], True,
                             p["force_disturbance_amplitude"], p["force_disturbance_frequency"],
                             p["torque_disturbance_amplitude"], p["torque_disturbance_frequency"])  # fmt: skip

    return rhs


def test_rk4_fourth_order_convergence():
    thrust = np.array([10.5, 9.0])
    torque = np.array([[0.01, -0.02, 0.005], [0.0, 0.01, 0.02]])
    t0, t1 = 0.2, 1.2
    ref = None
    errors = []
    for steps in (10, 20, 40):
        plant = make_plant(t0, **smooth_case())
        plant.set_input("thrust", thrust)
        plant.set_input("torque", torque)
        if ref is None:
            ref = tight_solution(plant.state_vector(), t0, t1, smooth_rhs(plant, thrust, torque))
        run(plant, t0, (t1 - t0) / steps, steps)
        errors.append(np.abs(plant.state_vector() - ref).max())
    ratios = [errors[0] / errors[1], errors[1] / errors[2]]
    assert errors[-1] > 1e-10  # far above the reference's own error
    for r in ratios:
        assert 15.0 < r < 17.0, (errors, ratios)


def test_one_step_with_disturbance_matches_a_tight_solve_ivp():
    thrust, torque = np.array([10.0, 9.5]), np.zeros((2, 3))
    plant = make_plant(0.4, **smooth_case())
    plant.set_input("thrust", thrust)
    x0 = plant.state_vector()
    ref = tight_solution(x0, 0.4, 0.41, smooth_rhs(plant, thrust, torque))
    held = tight_solution(x0, 0.4, 0.41, smooth_rhs(plant, thrust, torque, freeze_at=0.4))
    plant.do_step(0.4, 0.01)
    assert plant.time == pytest.approx(0.41)
    # RK4's local error is O(h^5) ~ 1e-11 here; disturbances held at t would be off by O(h^2) ~ 1e-5
    x1 = plant.state_vector()
    np.testing.assert_allclose(x1, ref, rtol=0, atol=1e-9)
    assert np.abs(held - ref).max() > 1e-6
    np.testing.assert_array_equal(plant.outputs["position"], x1[:, 0:3])
    np.testing.assert_array_equal(plant.outputs["quaternion"], x1[:, 6:10])


def test_force_disturbance_enters_at_the_rk_stage_times():
    """Force mode, level, no rotation: one RK4 step is Simpson's rule on a(t) = g e3 - U/m + d_F(t)/m.

    v1 = v0 + h/6 (a(t) + 4 a(t + h/2) + a(t + h)),  p1 = p0 + h v0 + h^2/6 (a(t) + 2 a(t + h/2)).
    Holding d_F at t would give v1 - v0 = h a(t), off by O(h^2) ~ 5e-4 here.
    """
    m, h, t = 1.5, 0.05, 0.7
    aF = np.array([1.0, -2.0, 0.5])
    U = np.array([0.3, 0.1, 12.0])
    p0, v0 = np.array([1.0, 2.0, 3.0]), np.array([0.2, 0.0, -0.1])
    plant = make_plant(t, n_agents=1, mass=m, initial_position=p0, initial_velocity=v0, initial_quaternion=IDENTITY,
                       torque_disturbance_amplitude=[0.0, 0.0, 0.0], force_disturbance_amplitude=aF,
                       force_disturbance_frequency=2.0)  # fmt: skip
    plant.set_input("thrust_vector", [U])
    plant.do_step(t, h)
    acc = lambda s: G * E3 - U / m + aF * math.sin(2.0 * s) / m
    v1 = v0 + h / 6 * (acc(t) + 4 * acc(t + h / 2) + acc(t + h))
    p1 = p0 + h * v0 + h * h / 6 * (acc(t) + 2 * acc(t + h / 2))
    np.testing.assert_allclose(plant.outputs["velocity"][0], v1, rtol=0, atol=1e-14)
    np.testing.assert_allclose(plant.outputs["position"][0], p1, rtol=0, atol=1e-14)
    assert np.abs(v0 + h * acc(t) - v1).max() > 1e-4


def test_torque_disturbance_enters_at_the_rk_stage_times():
    """Level and at rest, a torque about b3 only: w3 after one step is Simpson's rule on d_G3 / I3."""
    h, t, w = 0.04, 0.3, math.pi
    plant = make_plant(t, n_agents=1, initial_quaternion=IDENTITY, initial_position=[0.0, 0.0, 0.0],
                       force_disturbance_amplitude=[0.0, 0.0, 0.0],
                       torque_disturbance_amplitude=[0.0, 0.0, 0.6])  # fmt: skip
    plant.do_step(t, h)
    g = lambda s: 0.6 * math.sin(w * s) / 0.12
    want = h / 6 * (g(t) + 4 * g(t + h / 2) + g(t + h))
    np.testing.assert_allclose(plant.outputs["angular_velocity"][0], [0.0, 0.0, want], rtol=0, atol=1e-15)


def test_thrust_mode_accelerates_along_minus_b3():
    """Roll phi about b1: b3 = R(Q)^T e3 = [0, -sin phi, cos phi]; with T = m g / cos phi the force
    m g e3 - T b3 = [0, m g tan phi, 0]: a constant acceleration g tan phi along +e2."""
    phi, m = math.radians(30.0), 1.2
    Q = axis_angle([1, 0, 0], phi)
    plant = make_plant(n_agents=1, actuation="thrust", mass=m, disturbance=False, initial_quaternion=Q,
                       initial_position=[0.0, 0.0, 0.0])  # fmt: skip
    plant.set_input("thrust", [m * G / math.cos(phi)])
    assert G * math.tan(phi) == pytest.approx(5.65803, abs=1e-5)
    t = run(plant, 0.0, 5e-3, 40)
    want = [0.0, 0.5 * G * math.tan(phi) * t * t, 0.0]
    np.testing.assert_allclose(plant.outputs["position"][0], want, rtol=0, atol=1e-12)
    np.testing.assert_allclose(plant.outputs["velocity"][0], [0.0, G * math.tan(phi) * t, 0.0], rtol=0, atol=1e-12)
    np.testing.assert_allclose(plant.outputs["quaternion"][0], Q, rtol=0, atol=1e-15)


def test_thrust_acts_along_minus_b3_for_any_attitude():
    """Without gravity and disturbances, a tilted body at rest: v(t) = -(T / m) t R(Q)^T e3."""
    Q = np.array([0.3, -0.5, 0.2, 0.8])
    Q /= np.linalg.norm(Q)
    m, T, h, steps = 0.8, 3.0, 5e-3, 40
    plant = make_plant(n_agents=1, actuation="thrust", mass=m, gravity=0.0, disturbance=False, initial_quaternion=Q,
                       initial_position=[0.0, 0.0, 0.0])  # fmt: skip
    plant.set_input("thrust", [T])
    t = run(plant, 0.0, h, steps)
    b3 = rotation(Q).T @ E3
    np.testing.assert_allclose(plant.outputs["velocity"][0], -(T / m) * t * b3, rtol=0, atol=1e-14)
    np.testing.assert_allclose(plant.outputs["position"][0], -(T / m) * 0.5 * t * t * b3, rtol=0, atol=1e-14)


def test_force_mode_ignores_attitude():
    m, h, steps = 1.3, 5e-3, 40
    plant = make_plant(n_agents=2, mass=m, disturbance=False, initial_position=[0.0, 0.0, 0.0],
                       initial_quaternion=[[0.0, 0.6, 0.0, 0.8], list(axis_angle([1, 2, 3], 2.0))])  # fmt: skip
    plant.set_input("thrust_vector", [[1.0, 0.0, m * G]] * 2)
    t = run(plant, 0.0, h, steps)
    a = np.array([-1.0 / m, 0.0, 0.0])
    for j in range(2):
        np.testing.assert_allclose(plant.outputs["velocity"][j], a * t, rtol=0, atol=1e-14)
        np.testing.assert_allclose(plant.outputs["position"][j], 0.5 * a * t * t, rtol=0, atol=1e-14)


def test_substeps_equal_smaller_steps():
    a = make_plant(0.0, **smooth_case(substeps=4))
    b = make_plant(0.0, **smooth_case())
    for p in (a, b):
        p.set_input("thrust", [10.0, 9.0])
        p.set_input("torque", [[0.01, 0.0, 0.0], [0.0, 0.0, -0.01]])
    a.do_step(0.0, 0.02)
    run(b, 0.0, 0.005, 4)
    np.testing.assert_allclose(a.state_vector(), b.state_vector(), rtol=0, atol=1e-14)
    assert a.time == pytest.approx(0.02)


def test_quaternion_is_renormalised_after_each_step():
    plant = make_plant(**smooth_case(initial_angular_velocity=[[3.0, -5.0, 8.0], [10.0, 2.0, -4.0]]))
    run(plant, 0.0, 0.01, 50)
    np.testing.assert_allclose(np.linalg.norm(plant.outputs["quaternion"], axis=1), 1.0, rtol=0, atol=2e-16)


def test_outputs_are_set_from_the_initial_state():
    plant = QuadrotorPlant("plant", {})
    np.testing.assert_allclose(plant.outputs["position"][1], [0.45, 5.2, 2.8])  # start values already
    plant.enter_initialization_mode(0.0)
    plant.exit_initialization_mode()
    np.testing.assert_allclose(plant.outputs["position"], PAPER_INITIAL_POSITIONS)
    np.testing.assert_allclose(plant.outputs["quaternion"], np.tile([0.0, 0.0, 0.6, 0.8], (6, 1)))
    np.testing.assert_array_equal(plant.outputs["velocity"], 0.0)
    np.testing.assert_array_equal(plant.outputs["angular_velocity"], 0.0)


# --- divergence ---------------------------------------------------------------------------------------
def test_nan_input_raises_divergence_naming_the_agent_and_the_input():
    plant = make_plant(n_agents=3, initial_position=[0.0, 0.0, 0.0])
    run(plant, 0.0, 1e-3, 5)
    before = {k: v.copy() for k, v in plant.outputs.items()}
    state = plant.state_vector()
    U = plant.inputs["thrust_vector"].copy()
    U[1, 0] = np.nan
    plant.set_input("thrust_vector", U)
    with pytest.raises(DivergenceError) as info:
        plant.do_step(0.005, 1e-3)
    assert "agent 2" in info.value.reason and "agent 1" not in info.value.reason
    assert "velocity" in info.value.reason and "thrust_vector" in info.value.reason
    assert info.value.time == pytest.approx(0.006)
    for k, v in before.items():  # the failing step is not committed
        np.testing.assert_array_equal(plant.outputs[k], v)
    np.testing.assert_array_equal(plant.state_vector(), state)


def test_nan_thrust_in_thrust_mode_names_the_agent_and_the_input():
    plant = make_plant(n_agents=3, actuation="thrust", initial_position=[0.0, 0.0, 0.0])
    plant.set_input("thrust", [G, G, np.nan])
    with pytest.raises(DivergenceError, match="agent 3: non-finite") as info:
        plant.do_step(0.0, 1e-3)
    assert info.value.reason.endswith("non-finite input thrust")


def test_nan_torque_names_the_agent_and_the_input():
    plant = make_plant(n_agents=2, initial_position=[0.0, 0.0, 0.0])
    plant.set_input("torque", [[0.0, 0.0, 0.0], [0.0, np.inf, 0.0]])
    with pytest.raises(DivergenceError, match="agent 2: non-finite .*angular_velocity") as info:
        plant.do_step(0.0, 1e-3)
    assert info.value.reason.endswith("non-finite input torque")
    assert info.value.reason.startswith("plant: ")


def test_failure_in_a_later_substep_is_named_at_its_end_time():
    """A torque spins the body up over the step: the first of 4 sub-steps passes, the second drifts."""
    plant = make_plant(n_agents=1, initial_position=[0.0, 0.0, 0.0], initial_quaternion=IDENTITY, substeps=4,
                       disturbance=False)  # fmt: skip
    plant.set_input("torque", [[0.0, 0.0, 2.0]])
    with pytest.raises(DivergenceError, match="agent 1: quaternion norm") as info:
        plant.do_step(1.0, 0.4)
    assert info.value.time == pytest.approx(1.2)
    np.testing.assert_array_equal(plant.outputs["angular_velocity"], 0.0)  # the step is not committed
    plant.set_input("torque", [[0.0, 0.0, 1.0]])
    plant.do_step(1.0, 0.4)
    np.testing.assert_allclose(plant.outputs["angular_velocity"], [[0.0, 0.0, 0.4 / 0.12]], rtol=1e-14)


def test_quaternion_drift_raises_divergence():
    spin = [[0.0, 0.0, 1.0], [0.0, 0.0, 400.0]]
    plant = make_plant(n_agents=2, initial_position=[0.0, 0.0, 0.0], initial_angular_velocity=spin)
    with pytest.raises(DivergenceError, match="agent 2: quaternion norm") as info:
        plant.do_step(0.0, 0.01)
    assert "quaternion_drift_tolerance" in info.value.reason and "agent 1" not in info.value.reason
    # the same step passes with a loose tolerance, or with small sub-steps
    loose = make_plant(n_agents=2, initial_position=[0.0, 0.0, 0.0], initial_angular_velocity=spin,
                       quaternion_drift_tolerance=1.0)  # fmt: skip
    loose.do_step(0.0, 0.01)
    fine = make_plant(n_agents=2, initial_position=[0.0, 0.0, 0.0], initial_angular_velocity=spin, substeps=20)
    fine.do_step(0.0, 0.01)
    assert fine.time == pytest.approx(0.01)


# --- parameters and state -----------------------------------------------------------------------------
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
def test_bad_parameters_raise_scenario_error_naming_the_field(params, field):
    with pytest.raises(ScenarioError) as info:
        QuadrotorPlant("plant", params)
    assert info.value.field == field


def test_non_unit_initial_quaternion_names_the_agent():
    Q = np.tile([0.0, 0.0, 0.6, 0.8], (6, 1))
    Q[4] = [0.0, 0.0, 0.6, 0.8 + 1e-8]
    with pytest.raises(ScenarioError, match="agent 5") as info:
        QuadrotorPlant("plant", {"initial_quaternion": Q})
    assert info.value.field == "plant.initial_quaternion"
    Q[4] = [0.0, 0.0, 0.6, 0.8 + 1e-10]  # within 1e-9: accepted and normalised
    plant = make_plant(initial_quaternion=Q)
    assert abs(np.linalg.norm(plant.outputs["quaternion"][4]) - 1.0) < 1e-15


def test_get_set_state_round_trip():
    plant = make_plant(**smooth_case())
    plant.set_input("thrust", [10.0, 9.0])
    run(plant, 0.0, 1e-3, 20)
    snap = plant.get_state()
    at_snap = plant.state_vector()
    torque = [[0.01, 0.0, 0.0], [0.0, 0.02, 0.0]]
    plant.set_input("torque", torque)
    run(plant, plant.time, 1e-3, 10)
    first = {k: v.copy() for k, v in plant.outputs.items()}
    state_first = plant.state_vector()
    plant.set_state(snap)
    assert plant.time == pytest.approx(0.02)
    np.testing.assert_array_equal(plant.state_vector(), at_snap)
    np.testing.assert_array_equal(plant.inputs["torque"], 0.0)
    np.testing.assert_array_equal(plant.inputs["thrust"], [10.0, 9.0])
    np.testing.assert_array_equal(plant.outputs["position"], at_snap[:, 0:3])
    plant.set_input("torque", torque)
    run(plant, plant.time, 1e-3, 10)
    for k, v in first.items():
        np.testing.assert_array_equal(plant.outputs[k], v)
    np.testing.assert_array_equal(plant.state_vector(), state_first)
    assert not np.array_equal(state_first, at_snap)


def test_default_is_the_papers_simulation_one():
    """Six 1 kg vehicles, diag(0.039, 0.039, 0.12), at rest at the printed positions, Q = [0, 0, 0.6, 0.8],
    d_F = sin(t) and d_Gamma = sin(pi t) on every axis, force actuation with hover as the start input."""
    plant = make_plant()
    assert set(plant.inputs) == {"thrust_vector", "torque"}
    assert set(plant.outputs) == {"position", "velocity", "quaternion", "angular_velocity"}
    p = plant.params
    np.testing.assert_array_equal(p["mass"], np.ones(6))
    np.testing.assert_array_equal(p["inertia"], np.tile([0.039, 0.039, 0.12], (6, 1)))
    assert p["gravity"] == 9.8 and p["actuation"] == "force" and p["disturbance"] is True
    np.testing.assert_array_equal(p["force_disturbance_amplitude"], [1.0, 1.0, 1.0])
    np.testing.assert_array_equal(p["torque_disturbance_amplitude"], [1.0, 1.0, 1.0])
    assert p["force_disturbance_frequency"] == 1.0 and p["torque_disturbance_frequency"] == math.pi
    np.testing.assert_array_equal(plant.inputs["thrust_vector"], np.tile([0.0, 0.0, 9.8], (6, 1)))
    run(plant, 0.0, 2e-3, 50)
    # hover cancels gravity, d_F = sin t (1 kg): v(0.1) = (1 - cos 0.1) on every axis to RK4 accuracy
    np.testing.assert_allclose(plant.outputs["velocity"], 1.0 - math.cos(0.1), rtol=1e-10)
    # d_Gamma = sin(pi t); I1 = I2 makes (w x I w)_3 = 0: w3(0.1) = (1 - cos 0.1 pi) / (pi I3)
    w = plant.outputs["angular_velocity"]
    np.testing.assert_allclose(w[:, 2], (1.0 - math.cos(0.1 * math.pi)) / (math.pi * 0.12), rtol=1e-10)
