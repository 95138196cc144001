"""Tests of the virtual leader reference (spec §1.4): printed values, exact derivatives, timing."""

from __future__ import annotations

import math

import numpy as np
import pytest

from quadfleet.components import leader as leader_module
from quadfleet.components.leader import LeaderReference, leader_constants, leader_reference, leader_values
from quadfleet.errors import ScenarioError

TWO_PI = 2.0 * math.pi


def make_leader(t0: float = 0.0, **params) -> LeaderReference:
    leader = LeaderReference("leader", params)
    leader.enter_initialization_mode(t0)
    leader.exit_initialization_mode()
    return leader


def paper(t: float):
    """Spec §1.4 as printed: p0, v0, v0_dot of the paper's leader."""
    p = [-0.1 * math.sin(t / TWO_PI), 2.5 * t, 0.5 * t]
    v = [-(0.1 / TWO_PI) * math.cos(t / TWO_PI), 2.5, 0.5]
    a = [(0.1 / TWO_PI**2) * math.sin(t / TWO_PI), 0.0, 0.0]
    return np.array(p), np.array(v), np.array(a)


@pytest.mark.parametrize("t", [0.0, 1.0, 7.3, 20.0, 40.0, 75.0])
def test_defaults_are_the_paper_leader(t):
    leader = make_leader(t)
    p, v, a = paper(t)
    np.testing.assert_allclose(leader.outputs["leader_position"], p, rtol=0, atol=1e-13)
    np.testing.assert_allclose(leader.outputs["leader_velocity"], v, rtol=0, atol=1e-15)
    np.testing.assert_allclose(leader.outputs["leader_acceleration"], a, rtol=0, atol=1e-16)


def test_printed_values_at_obstacle_times():
    # spec §4.1: the obstacle x-coordinates are the leader's x at 20, 40, 60 s.
    for t, x in ((20.0, 0.0041), (40.0, -0.0083), (60.0, 0.0124)):
        assert make_leader(t).outputs["leader_position"][0] == pytest.approx(x, abs=5e-5)
    np.testing.assert_allclose(make_leader(20.0).outputs["leader_position"][1:], [50.0, 10.0])
    # |v0x| <= 0.1 / (2 pi) = 0.0159 at t = 0; |v0_dot| <= 0.1 / (2 pi)^2 = 0.00253
    assert make_leader(0.0).outputs["leader_velocity"][0] == pytest.approx(-0.0159155, abs=1e-7)


@pytest.mark.parametrize("t", [0.3, 4.0, 12.5])
def test_derivatives_by_finite_differences(t):
    params = dict(
        origin=np.array([1.0, -2.0, 0.5]),
        velocity=np.array([0.3, 2.5, -0.5]),
        amplitude=np.array([-0.1, 2.0, 0.7]),
        frequency=np.array([1.0 / TWO_PI, 1.3, 0.0]),
    )
    eps = 1e-5
    p_plus, v_plus, _ = leader_reference(t + eps, **params)
    p_minus, v_minus, _ = leader_reference(t - eps, **params)
    _, v, a = leader_reference(t, **params)
    np.testing.assert_allclose((p_plus - p_minus) / (2 * eps), v, rtol=0, atol=1e-8)
    np.testing.assert_allclose((v_plus - v_minus) / (2 * eps), a, rtol=0, atol=1e-8)


def test_outputs_after_do_step_are_at_t_plus_h():
    leader = make_leader(0.0)
    leader.do_step(3.0, 0.25)
    p, v, a = paper(3.25)
    np.testing.assert_allclose(leader.outputs["leader_position"], p, atol=1e-14)
    np.testing.assert_allclose(leader.outputs["leader_velocity"], v, atol=1e-15)
    np.testing.assert_allclose(leader.outputs["leader_acceleration"], a, atol=1e-16)
    assert leader.time == pytest.approx(3.25)


def test_custom_parameters_by_hand():
    # origin [1,0,0], velocity [0,0,1], amplitude [0,2,0] at frequency 0.5 rad/s, t = pi:
    # p = [1, 2 sin(pi/2), pi] = [1, 2, pi], v = [0, 2 * 0.5 cos(pi/2), 1] = [0, 0, 1], a = [0, -0.5, 0].
    leader = make_leader(
        math.pi,
        origin=[1.0, 0.0, 0.0],
        velocity=[0.0, 0.0, 1.0],
        sine_amplitude=[0.0, 2.0, 0.0],
        sine_frequency=[0.0, 0.5, 0.0],
    )
    np.testing.assert_allclose(leader.outputs["leader_position"], [1.0, 2.0, math.pi], atol=1e-15)
    np.testing.assert_allclose(leader.outputs["leader_velocity"], [0.0, 0.0, 1.0], atol=1e-15)
    np.testing.assert_allclose(leader.outputs["leader_acceleration"], [0.0, -0.5, 0.0], atol=1e-15)


def test_state_round_trip():
    leader = make_leader(0.0)
    leader.do_step(0.0, 1.0)
    snap = leader.get_state()
    leader.do_step(1.0, 1.0)
    first = {k: v.copy() for k, v in leader.outputs.items()}
    leader.set_state(snap)
    np.testing.assert_allclose(leader.outputs["leader_position"], paper(1.0)[0], atol=1e-14)
    leader.do_step(1.0, 1.0)
    for k, v in first.items():
        np.testing.assert_array_equal(leader.outputs[k], v)


def test_variable_table():
    leader = LeaderReference("leader")
    names = {v.name: v for v in leader.variables}
    assert set(names) == {"leader_position", "leader_velocity", "leader_acceleration"}
    assert all(v.causality == "output" and v.shape == (3,) for v in names.values())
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
def test_bad_parameters_raise_scenario_error(params, field):
    with pytest.raises(ScenarioError) as info:
        LeaderReference("leader", params)
    assert info.value.field == field


def bits(*arrays) -> bytes:
    """The exact bytes of the values (distinguishes -0.0 from 0.0, unlike ==)."""
    return b"".join(np.asarray(a, dtype=float).tobytes() for a in arrays)


def step_path_mismatches(leader: LeaderReference, h: float, n_steps: int, every: int = 1) -> list[int]:
    """Steps k at which do_step(t0 + k h, h) differs in any bit from leader_reference(t0 + k h + h)."""
    p = leader.params
    args = (p["origin"], p["velocity"], p["sine_amplitude"], p["sine_frequency"])
    out = leader.outputs
    bad = []
    for k in range(0, n_steps, every):
        t = 0.0 + k * h  # as the master forms it
        leader.do_step(t, h)
        want = leader_reference(t + h, *args)
        if bits(out["leader_position"], out["leader_velocity"], out["leader_acceleration"]) != bits(*want):
            bad.append(k)
    return bad


def test_step_path_is_bit_identical_over_the_whole_paper_sim1_run():
    # paper-sim1 (and every built-in scenario: they share this leader): 75 s at 1 ms, every step
    leader = make_leader(0.0)
    assert bits(*(leader.outputs[k] for k in leader.outputs)) == bits(*leader._evaluate(0.0))
    assert step_path_mismatches(leader, 0.001, 75_000) == []


@pytest.mark.parametrize("use_libm", [True, False])
@pytest.mark.parametrize(
    "params",
    [
        # the FMU equivalence test's leader
        {"origin": [1.0, 2.0, 3.0], "sine_amplitude": [-0.1, 0.2, 0.0], "sine_frequency": [0.5, 2.0, 0.0]},
        # negative and zero entries everywhere (signed zeros), fast and slow sines
        {
            "origin": [-3.5, 0.0, 1e-3],
            "velocity": [-2.5, 0.0, 7.25],
            "sine_amplitude": [0.0, -3.0, 1e-6],
            "sine_frequency": [0.0, 40.0, 1e-4],
        },
    ],
)
def test_step_path_is_bit_identical_for_other_settings(params, use_libm, monkeypatch):
    leader = make_leader(0.0, **params)
    monkeypatch.setattr(leader, "_libm", use_libm)  # also the numpy-sine fallback of other platforms
    assert step_path_mismatches(leader, 0.001, 200_000, every=17) == []
    assert step_path_mismatches(make_leader(0.0, **params), 0.0137, 3_000) == []


def test_leader_values_by_hand():
    # origin [1,0,0], velocity [0,0,1], amplitude [0,2,0] at 0.5 rad/s, t = pi: as the printed case above
    c = leader_constants([1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, 2.0, 0.0], [0.0, 0.5, 0.0])
    for use_libm in (True, False):
        p, v, a = leader_values(math.pi, c, use_libm)
        np.testing.assert_allclose(p, [1.0, 2.0, math.pi], atol=1e-15)
        np.testing.assert_allclose(v, [0.0, 0.0, 1.0], atol=1e-15)
        np.testing.assert_allclose(a, [0.0, -0.5, 0.0], atol=1e-15)


def test_platform_check_agrees_with_a_direct_comparison():
    x = leader_module._CHECK_ARGS
    direct = all(float(np.sin(np.array([v, 0.0, 0.0]))[0]) == math.sin(v) for v in x[::5])
    if leader_module.libm_matches_numpy():  # a match on the whole sample implies one on any part of it
        assert direct
    assert LeaderReference("leader")._libm is leader_module.libm_matches_numpy()


def test_platform_check_detects_a_one_ulp_difference(monkeypatch):
    odd = float(leader_module._CHECK_ARGS[1234])

    class OneUlpOff:
        """libm as it would be on a platform whose numpy sine differs in one last bit."""

        @staticmethod
        def sin(v):
            return math.nextafter(math.sin(v), 2.0) if v == odd else math.sin(v)

        cos = staticmethod(math.cos)

    monkeypatch.setattr(leader_module, "_LIBM_MATCHES", None)
    monkeypatch.setattr(leader_module, "math", OneUlpOff)
    assert leader_module.libm_matches_numpy() is False
    leader = make_leader(0.0)
    assert leader._libm is False  # falls back to numpy's sine, still bit-identical to leader_reference
    assert step_path_mismatches(leader, 0.001, 20_000, every=7) == []
