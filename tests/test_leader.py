"""The virtual leader: the law ``leader_reference`` (called with floats), ``leader_state`` and the
``LeaderReference`` component through its ports. Printed values, exact derivatives, timing, parameters."""

from __future__ import annotations

import math

import numpy as np
import pytest
from helpers.laws import num

from quadfleet.components.leader import LeaderReference, leader_reference, leader_state
from quadfleet.errors import ScenarioError

TWO_PI = 2.0 * math.pi
OUTPUTS = ("leader_position", "leader_velocity", "leader_acceleration")


def make_leader(t0: float = 0.0, **params) -> LeaderReference:
    leader = LeaderReference("leader", params)
    leader.enter_initialization_mode(t0)
    leader.exit_initialization_mode()
    return leader


def paper(t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The paper's leader as printed, p0(t) = [-0.1 sin(t / (2 pi)), 2.5 t, 0.5 t], and its derivatives."""
    p = [-0.1 * math.sin(t / TWO_PI), 2.5 * t, 0.5 * t]
    v = [-(0.1 / TWO_PI) * math.cos(t / TWO_PI), 2.5, 0.5]
    a = [(0.1 / TWO_PI**2) * math.sin(t / TWO_PI), 0.0, 0.0]
    return np.array(p), np.array(v), np.array(a)


def assert_outputs(leader: LeaderReference, p, v, a) -> None:
    np.testing.assert_allclose(leader.outputs["leader_position"], p, rtol=0, atol=1e-13)
    np.testing.assert_allclose(leader.outputs["leader_velocity"], v, rtol=0, atol=1e-15)
    np.testing.assert_allclose(leader.outputs["leader_acceleration"], a, rtol=0, atol=1e-16)


CUSTOM = dict(
    origin=np.array([1.0, -2.0, 0.5]),
    velocity=np.array([0.3, 2.5, -0.5]),
    amplitude=np.array([-0.1, 2.0, 0.7]),
    frequency=np.array([1.0 / TWO_PI, 1.3, 0.0]),
)


@pytest.mark.parametrize("t", [0.0, 1.0, 7.3, 20.0, 40.0, 75.0])
def test_defaults_are_the_papers_leader(t):
    assert_outputs(make_leader(t), *paper(t))


def test_printed_values_at_the_obstacle_times():
    # the obstacle x-coordinates of Simulation I are the leader's x at 20, 40, 60 s
    for t, x in ((20.0, 0.0041), (40.0, -0.0083), (60.0, 0.0124)):
        assert make_leader(t).outputs["leader_position"][0] == pytest.approx(x, abs=5e-5)
    np.testing.assert_allclose(make_leader(20.0).outputs["leader_position"][1:], [50.0, 10.0], rtol=1e-15)
    # |v0x| <= 0.1 / (2 pi) = 0.0159 at t = 0
    assert make_leader(0.0).outputs["leader_velocity"][0] == pytest.approx(-0.0159155, abs=1e-7)


def test_leader_reference_by_hand():
    # origin [1,0,0], velocity [0,0,1], amplitude [0,2,0] at 0.5 rad/s, t = pi:
    # p = [1, 2 sin(pi/2), pi], v = [0, 2 * 0.5 cos(pi/2), 1], a = [0, -2 * 0.25 sin(pi/2), 0]
    args = [np.array(a) for a in ([1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, 2.0, 0.0], [0.0, 0.5, 0.0])]
    want = ([1.0, 2.0, math.pi], [0.0, 0.0, 1.0], [0.0, -0.5, 0.0])
    for c in range(3):
        got = leader_reference(math.pi, *args, c)
        for value, w in zip(got, want):
            assert num(value) == pytest.approx(w[c], abs=1e-15)
    for got, w in zip(leader_state(math.pi, *args), want):
        assert got.shape == (3,)
        np.testing.assert_allclose(got, w, rtol=0, atol=1e-15)


@pytest.mark.parametrize("t", [0.3, 4.0, 12.5])
def test_derivatives_by_finite_differences(t):
    eps = 1e-5
    p_plus, v_plus, _ = leader_state(t + eps, **CUSTOM)
    p_minus, v_minus, _ = leader_state(t - eps, **CUSTOM)
    _, v, a = leader_state(t, **CUSTOM)
    np.testing.assert_allclose((p_plus - p_minus) / (2 * eps), v, rtol=0, atol=1e-9)
    np.testing.assert_allclose((v_plus - v_minus) / (2 * eps), a, rtol=0, atol=1e-9)


def test_outputs_after_do_step_are_at_t_plus_h():
    leader = make_leader(0.0)
    leader.do_step(3.0, 0.25)
    assert_outputs(leader, *paper(3.25))
    assert leader.time == pytest.approx(3.25)
    leader.do_step(3.25, 0.5)
    assert_outputs(leader, *paper(3.75))


def test_custom_parameters_by_hand():
    leader = make_leader(math.pi, origin=[1.0, 0.0, 0.0], velocity=[0.0, 0.0, 1.0], sine_amplitude=[0.0, 2.0, 0.0],
                         sine_frequency=[0.0, 0.5, 0.0])  # fmt: skip
    assert_outputs(leader, [1.0, 2.0, math.pi], [0.0, 0.0, 1.0], [0.0, -0.5, 0.0])
    leader.do_step(math.pi, math.pi)  # t = 2 pi: sin(pi) = 0, cos(pi) = -1
    assert_outputs(leader, [1.0, 0.0, 2.0 * math.pi], [0.0, -1.0, 1.0], [0.0, 0.0, 0.0])


def test_component_outputs_are_leader_state():
    names = dict(origin="origin", velocity="velocity", amplitude="sine_amplitude", frequency="sine_frequency")
    leader = make_leader(0.0, **{names[k]: v for k, v in CUSTOM.items()})
    for k in range(4):
        leader.do_step(0.7 * k, 0.7)
        for name, want in zip(OUTPUTS, leader_state(0.7 * k + 0.7, **CUSTOM)):
            np.testing.assert_allclose(leader.outputs[name], want, rtol=1e-15, atol=1e-16)


def test_start_values_are_the_reference_at_zero():
    leader = LeaderReference("leader", {"origin": [1.0, 2.0, 3.0]})
    p, v, a = paper(0.0)
    np.testing.assert_allclose(leader.outputs["leader_position"], p + [1.0, 2.0, 3.0], atol=1e-15)
    np.testing.assert_allclose(leader.outputs["leader_velocity"], v, atol=1e-15)
    np.testing.assert_allclose(leader.outputs["leader_acceleration"], a, atol=1e-16)


def test_state_round_trip():
    leader = make_leader(0.0)
    leader.do_step(0.0, 1.0)
    snap = leader.get_state()
    leader.do_step(1.0, 1.0)
    first = {k: v.copy() for k, v in leader.outputs.items()}
    leader.set_state(snap)
    assert leader.time == pytest.approx(1.0)
    np.testing.assert_allclose(leader.outputs["leader_position"], paper(1.0)[0], rtol=0, atol=1e-14)
    leader.do_step(1.0, 1.0)
    for k, v in first.items():
        np.testing.assert_array_equal(leader.outputs[k], v)


def test_variable_table():
    leader = LeaderReference("leader")
    names = {v.name: v for v in leader.variables}
    assert set(names) == set(OUTPUTS)
    assert all(v.causality == "output" and v.shape == (3,) for v in names.values())
    assert [names[k].unit for k in OUTPUTS] == ["m", "m/s", "m/s2"]
    assert leader.inputs == {}


@pytest.mark.parametrize(
    "params, field",
    [
        ({"origin": [0.0, 0.0]}, "leader.origin"),
        ({"velocity": [[0.0, 2.5, 0.5]]}, "leader.velocity"),
        ({"sine_amplitude": [0.0, np.inf, 0.0]}, "leader.sine_amplitude"),
        ({"sine_frequency": [-1.0, 0.0, 0.0]}, "leader.sine_frequency"),
        ({"speed": 2.5}, "leader.speed"),
    ],
)
def test_bad_parameters_raise_scenario_error_naming_the_field(params, field):
    with pytest.raises(ScenarioError) as info:
        LeaderReference("leader", params)
    assert info.value.field == field
