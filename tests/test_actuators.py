"""Tests of the actuator model (components/actuators.py): saturation, exact motor lag, loss of thrust.

Every test runs in both modes of the laws (``QUADFLEET_NUMBA=0`` for the numpy path).
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from quadfleet.components.actuators import (
    ActuatorModel,
    lag_coefficients,
    motor_lag,
    saturate_ball,
    saturate_box,
)
from quadfleet.components.interface import Component, ParameterSpec, var
from quadfleet.components.plant import QuadrotorPlant
from quadfleet.components.vec import vector
from quadfleet.cosim.master import Master
from quadfleet.cosim.system import Connection, SystemDescription
from quadfleet.errors import ScenarioError


def thrust_name(act: ActuatorModel) -> str:
    return "thrust_vector" if act.params["actuation"] == "force" else "thrust"


def make(thrust=None, torque=None, **params) -> ActuatorModel:
    act = ActuatorModel("actuators", params)
    act.enter_initialization_mode(0.0)
    if thrust is not None:
        act.set_input(f"commanded_{thrust_name(act)}", thrust)
    if torque is not None:
        act.set_input("commanded_torque", torque)
    act.exit_initialization_mode()
    return act


def step(act: ActuatorModel, k: int, h: float, thrust=None, torque=None) -> tuple[np.ndarray, np.ndarray]:
    if thrust is not None:
        act.set_input(f"commanded_{thrust_name(act)}", thrust)
    if torque is not None:
        act.set_input("commanded_torque", torque)
    act.do_step(k * h, h)
    return act.outputs[thrust_name(act)].copy(), act.outputs["torque"].copy()


def values(v) -> np.ndarray:
    """A law's vector result as a flat array (a tuple compiled, a (3, 1) array on the numpy path)."""
    return np.asarray(v, dtype=float).ravel()


# --- the laws, called with floats ------------------------------------------------------------------------
def test_ball_saturation_by_hand():
    np.testing.assert_allclose(values(saturate_ball(vector(3.0, 4.0, 0.0), 2.5)), [1.5, 2.0, 0.0], rtol=1e-15)
    np.testing.assert_allclose(values(saturate_ball(vector(0.0, 0.0, 20.0), 12.0)), [0.0, 0.0, 12.0], rtol=1e-15)
    zero = values(saturate_ball(vector(0.0, -0.0, 0.0), 1.0))  # no division by zero
    assert zero.tobytes() == np.array([0.0, -0.0, 0.0]).tobytes()
    on = values(saturate_ball(vector(1.0, 2.0, 2.0), 3.0))  # |U| = 3 = limit: unchanged bit for bit
    assert on.tobytes() == np.array([1.0, 2.0, 2.0]).tobytes()
    huge = values(saturate_ball(vector(1e100, 0.0, 0.0), 1e150))  # NO_LIMIT: unchanged
    assert huge.tolist() == [1e100, 0.0, 0.0]


def test_box_saturation_by_hand():
    assert float(saturate_box(5.0, 1.0, 3.0)) == 3.0
    assert float(saturate_box(-5.0, 1.0, 3.0)) == 1.0
    assert float(saturate_box(2.0, -math.inf, math.inf)) == 2.0
    assert float(saturate_box(-1e300, -math.inf, 3.0)) == -1e300


def test_lag_coefficients_and_one_step_by_hand():
    a, beta = lag_coefficients(0.05, 0.001)
    assert float(a) == pytest.approx(math.exp(-0.02), rel=1e-15)
    assert float(beta) == pytest.approx(50.0 * (1.0 - math.exp(-0.02)), rel=1e-13)
    assert a < beta < 1.0  # the step mean lies between the end points
    mean, end = motor_lag(10.0, 4.0, 0.5, 0.75)  # m - c = -6
    assert float(mean) == 10.0 - 0.75 * 6.0 and float(end) == 10.0 - 0.5 * 6.0


# --- saturation through the component ---------------------------------------------------------------------
@pytest.mark.parametrize("tau", [0.0, 0.03])
def test_force_saturation_never_exceeded(tau):
    rng = np.random.default_rng(0)
    n = 6
    tmax = rng.uniform(5.0, 20.0, n)
    tmax[2] = 0.0  # vehicle 3 unlimited
    gmax = rng.uniform(0.1, 1.0, (n, 3))
    act = make(n_agents=n, thrust_max=tmax, torque_max=gmax, motor_time_constant=tau)
    limit = np.where(tmax > 0, tmax, np.inf)
    for k in range(3000):
        U = rng.normal(size=(n, 3)) * rng.choice([1.0, 10.0, 100.0])
        G = rng.normal(size=(n, 3)) * rng.choice([0.1, 1.0, 10.0])
        u, g = step(act, k, 0.001, U, G)
        norm = np.sqrt((u * u).sum(axis=1))
        assert np.all(norm <= limit * (1.0 + 1e-14))
        assert np.all(np.abs(g) <= gmax)
        if tau == 0.0:
            # the direction is kept; inside the ball the command passes unchanged
            inside = np.sqrt((U * U).sum(axis=1)) <= limit
            np.testing.assert_array_equal(u[inside], U[inside])
            cross = np.cross(u, U)
            np.testing.assert_allclose(cross, 0.0, atol=1e-12 * np.abs(U).max() ** 2)
            assert np.all((u * U).sum(axis=1) >= 0.0)


@pytest.mark.parametrize("tau", [0.0, 0.02])
def test_thrust_saturation_never_exceeded(tau):
    rng = np.random.default_rng(1)
    n = 4
    tmin = np.array([0.5, 1.0, 0.0, 2.0])
    tmax = np.array([15.0, 12.0, 20.0, 0.0])  # vehicle 4: no upper limit
    act = make(
        n_agents=n, actuation="thrust", thrust_min=tmin, thrust_max=tmax, torque_max=0.3, motor_time_constant=tau
    )
    hi = np.where(tmax > 0, tmax, np.inf)
    lo = np.where(tmin > 0, tmin, -np.inf)  # 0 = no lower limit (vehicle 3 may get a negative command)
    for k in range(3000):
        T = rng.normal(10.0, 15.0, n)
        u, g = step(act, k, 0.001, T, rng.normal(size=(n, 3)))
        assert np.all(u <= hi) and np.all(u >= lo)
        assert np.all(np.abs(g) <= 0.3)
        if tau == 0.0:
            np.testing.assert_array_equal(u, np.clip(T, lo, hi))


def test_identity_when_everything_is_off_bit_for_bit():
    rng = np.random.default_rng(2)
    for actuation, shape in (("force", (6, 3)), ("thrust", (6,))):
        act = make(actuation=actuation)
        for k in range(200):
            T = rng.normal(size=shape) * 10.0 ** rng.integers(-300, 300, size=shape)
            T.flat[0] = -0.0
            G = rng.normal(size=(6, 3)) * 1e-3
            G[0, 0] = 5e-324
            u, g = step(act, k, 0.001, T, G)
            assert u.tobytes() == T.tobytes() and g.tobytes() == G.tobytes()
    # a loss of 0 or on vehicle 0 is off as well
    for kw in ({"loss_vehicle": 3, "loss_fraction": 0.0}, {"loss_vehicle": 0, "loss_fraction": 0.5}):
        act = make(**kw)
        T = rng.normal(size=(6, 3))
        u, _ = step(act, 0, 0.001, T, np.zeros((6, 3)))
        assert u.tobytes() == T.tobytes()


# --- motor lag ------------------------------------------------------------------------------------------
@pytest.mark.parametrize("actuation", ["force", "thrust"])
def test_lag_step_response_against_the_closed_form(actuation):
    """A step of the command from 0 to c: m(t) = c (1 - exp(-t/tau)), the applied value its exact step mean,
    and the delivered impulse the integral of the continuous response."""
    tau, h, c = 0.05, 0.001, 10.0
    n = 2
    shape = (n, 3) if actuation == "force" else (n,)
    act = make(np.zeros(shape), np.zeros((n, 3)), n_agents=n, actuation=actuation, motor_time_constant=tau)
    command = np.full(shape, c)
    total = 0.0
    for k in range(400):
        u, g = step(act, k, h, command, np.full((n, 3), -c))
        # the exact mean of c (1 - exp(-t/tau)) over [k h, (k + 1) h]
        mean = c * (1.0 - (tau / h) * math.exp(-k * h / tau) * (1.0 - math.exp(-h / tau)))
        np.testing.assert_allclose(u, mean, rtol=1e-12)
        np.testing.assert_allclose(g, -mean, rtol=1e-12)
        m_thrust, m_torque = act.motor_state()
        np.testing.assert_allclose(m_thrust, c * (1.0 - math.exp(-(k + 1) * h / tau)), rtol=1e-12)
        np.testing.assert_allclose(m_torque, -c * (1.0 - math.exp(-(k + 1) * h / tau)), rtol=1e-12)
        total += float(np.ravel(u)[0]) * h
    T = 400 * h
    assert total == pytest.approx(c * (T - tau * (1.0 - math.exp(-T / tau))), rel=1e-12)


def test_lag_follows_a_change_of_step_size():
    """The lag coefficients follow h: two steps of h equal one of 2 h for the motor state."""
    c, tau = 5.0, 0.02
    one = make(np.zeros((1, 3)), n_agents=1, motor_time_constant=tau)
    two = make(np.zeros((1, 3)), n_agents=1, motor_time_constant=tau)
    step(one, 0, 0.002, np.full((1, 3), c))
    step(two, 0, 0.001, np.full((1, 3), c))
    step(two, 1, 0.001)
    np.testing.assert_allclose(one.motor_state()[0], two.motor_state()[0], rtol=1e-14)
    np.testing.assert_allclose(one.motor_state()[0], c * (1.0 - math.exp(-0.002 / tau)), rtol=1e-13)


def test_lag_starts_at_the_initial_command_and_saturates_first():
    U0 = np.tile([0.0, 0.0, 30.0], (6, 1))
    act = make(U0, n_agents=6, thrust_max=12.0, motor_time_constant=0.1)
    np.testing.assert_allclose(act.outputs["thrust_vector"][:, 2], 12.0)  # saturated, no start transient
    u, _ = step(act, 0, 0.001, U0, np.zeros((6, 3)))
    np.testing.assert_allclose(u[:, 2], 12.0, rtol=1e-15)
    u, _ = step(act, 1, 0.001, np.zeros((6, 3)), np.zeros((6, 3)))  # decays from the saturated value
    beta = (0.1 / 0.001) * (1.0 - math.exp(-0.001 / 0.1))
    np.testing.assert_allclose(u[:, 2], 12.0 * beta, rtol=1e-12)


# --- loss of thrust -------------------------------------------------------------------------------------
@pytest.mark.parametrize("loss_time, first_k", [(0.02, 20), (0.0105, 11), (0.0, 0)])
def test_loss_applied_exactly_from_its_time(loss_time, first_k):
    h = 0.001
    rng = np.random.default_rng(3)
    act = make(n_agents=4, loss_vehicle=2, loss_time=loss_time, loss_fraction=0.3)
    for k in range(40):
        U = rng.normal(size=(4, 3))
        G = rng.normal(size=(4, 3))
        u, g = step(act, k, h, U, G)
        want = U.copy()
        if k >= first_k:
            want[1] *= 0.7
        np.testing.assert_array_equal(u, want, err_msg=f"k = {k}")
        np.testing.assert_array_equal(g, G)  # the torque is not affected


def test_loss_in_thrust_mode_after_saturation():
    act = make(np.full(3, 50.0), n_agents=3, actuation="thrust", thrust_max=20.0, loss_vehicle=3, loss_fraction=0.25)
    np.testing.assert_allclose(act.outputs["thrust"], [20.0, 20.0, 15.0])  # (1 - 0.25) * 20 from t0 = loss_time
    u, _ = step(act, 0, 0.01, np.full(3, 50.0))
    np.testing.assert_allclose(u, [20.0, 20.0, 15.0])


def test_loss_keeps_the_degraded_range():
    """The loss acts after saturation and lag: the degraded vehicle stays in (1 - f) [T_min, T_max]."""
    rng = np.random.default_rng(5)
    act = make(n_agents=2, actuation="thrust", thrust_min=1.0, thrust_max=10.0, motor_time_constant=0.01,
               loss_vehicle=1, loss_fraction=0.4)  # fmt: skip
    for k in range(1000):
        u, _ = step(act, k, 0.001, rng.normal(5.0, 20.0, 2))
        assert 0.6 * 1.0 <= u[0] <= 0.6 * 10.0 and 1.0 <= u[1] <= 10.0


# --- state, validation ----------------------------------------------------------------------------------
def test_snapshot_restore_round_trip():
    rng = np.random.default_rng(4)
    commands = [(rng.normal(size=(6, 3)) * 20, rng.normal(size=(6, 3))) for _ in range(60)]
    kw = dict(n_agents=6, thrust_max=15.0, torque_max=0.5, motor_time_constant=0.02, loss_vehicle=1,
              loss_time=0.035, loss_fraction=0.5)  # fmt: skip
    act = make(**kw)
    for k in range(30):
        step(act, k, 0.001, *commands[k])
    snap = act.get_state()
    first = [step(act, k, 0.001, *commands[k]) for k in range(30, 60)]
    act.set_state(snap)
    again = [step(act, k, 0.001, *commands[k]) for k in range(30, 60)]
    other = make(**kw)  # a fresh instance restored from the snapshot
    other.set_state(snap)
    elsewhere = [step(other, k, 0.001, *commands[k]) for k in range(30, 60)]
    for (u1, g1), (u2, g2), (u3, g3) in zip(first, again, elsewhere):
        np.testing.assert_array_equal(u1, u2)
        np.testing.assert_array_equal(g1, g2)
        np.testing.assert_array_equal(u1, u3)
        np.testing.assert_array_equal(g1, g3)


@pytest.mark.parametrize(
    "params, field, value, message",
    [
        ({"thrust_min": 1.0}, "thrust_min", [1.0] * 6, "thrust actuation only"),
        ({"actuation": "thrust", "thrust_min": 5.0, "thrust_max": 4.0}, "thrust_min", [5.0] * 6, "exceeds thrust_max"),
        ({"thrust_max": [1.0, 2.0]}, "thrust_max", [1.0, 2.0], "expected a number"),
        ({"torque_max": [[1.0, 1.0]]}, "torque_max", [[1.0, 1.0]], "expected a number"),
        ({"thrust_max": -1.0}, "thrust_max", -1.0, ">= 0"),
        ({"loss_vehicle": 7}, "loss_vehicle", 7, "1 to 6"),
        ({"loss_fraction": 1.5}, "loss_fraction", 1.5, "between 0 and 1"),
        ({"loss_fraction": -0.5}, "loss_fraction", -0.5, ">= 0"),
        ({"motor_time_constant": -0.1}, "motor_time_constant", -0.1, ">= 0"),
        ({"actuation": "rotor"}, "actuation", "rotor", "one of"),
        ({"loss_time": "soon"}, "loss_time", "soon", "number"),
    ],
)
def test_bad_parameters_name_the_field_and_value(params, field, value, message):
    with pytest.raises(ScenarioError, match=message) as info:
        ActuatorModel("actuators", params)
    assert info.value.field == f"actuators.{field}"
    got = info.value.value
    assert (got.tolist() if isinstance(got, np.ndarray) else got) == value


def test_port_names_and_timing_class():
    f = ActuatorModel("a", {})
    assert set(f.inputs) == {"commanded_thrust_vector", "commanded_torque"}
    assert set(f.outputs) == {"thrust_vector", "torque"}
    t = ActuatorModel("a", {"actuation": "thrust"})
    assert set(t.inputs) == {"commanded_thrust", "commanded_torque"}
    assert set(t.outputs) == {"thrust", "torque"} and t.variable("thrust").shape == (6,)
    assert t.variable("commanded_torque").unit == "N.m"
    assert ActuatorModel.FEEDTHROUGH is True and ActuatorModel.OUTPUTS_AT == "start"


# --- in the co-simulation graph -----------------------------------------------------------------------
class Hover(Component):
    """A stand-in controller commanding hover U = m g e3 and zero torque."""

    PARAMETERS = (ParameterSpec("n_agents", 2, "1", "N", kind="int"),)

    def _declare(self):
        n = self.params["n_agents"]
        hover = np.zeros((n, 3))
        hover[:, 2] = 9.8
        return [
            var("thrust_vector", "output", (n, 3), "N", "U", start=hover),
            var("torque", "output", (n, 3), "N.m", "G"),
        ]

    def _step(self, t, h):
        pass


def test_loss_of_thrust_in_the_loop_falls_at_f_g():
    """Hover command, vehicle 1 loses 50 % at t0: m v_dot = m g e3 - 0.5 m g e3, so z = 0.5 (0.5 g) t^2."""
    n = 2
    plant = QuadrotorPlant("plant", {"n_agents": n, "initial_position": [0.0, 0.0, 0.0], "disturbance": False})
    act = ActuatorModel("actuators", {"n_agents": n, "loss_vehicle": 1, "loss_fraction": 0.5})
    ctrl = Hover("ctrl", {"n_agents": n})
    conns = [
        Connection("ctrl.thrust_vector", "actuators.commanded_thrust_vector"),
        Connection("ctrl.torque", "actuators.commanded_torque"),
        Connection("actuators.thrust_vector", "plant.thrust_vector"),
        Connection("actuators.torque", "plant.torque"),
    ]
    comps = {"plant": plant, "actuators": act, "ctrl": ctrl}
    master = Master(SystemDescription(comps, conns, step=0.01, order=["ctrl", "actuators", "plant"]))
    master.initialize(0.0)
    for _ in range(100):
        master.step()
    z = plant.outputs["position"][:, 2]
    assert z[0] == pytest.approx(0.5 * 0.5 * 9.8 * 1.0**2, rel=1e-12)  # RK4 is exact on a quadratic
    assert z[1] == pytest.approx(0.0, abs=1e-12)
