"""Tests of the shared attitude-tracking laws (components/attitude.py) and of the baselines' frame.

Every expected value is computed by hand (written out below), by the independent numpy rigid body and
quaternion algebra of ``helpers/attitude_loop.py``, or by finite differences.
"""

from __future__ import annotations

import numpy as np
import pytest
from helpers.attitude_loop import (
    IDENTITY,
    axis_angle,
    derivative,
    error,
    normalize,
    q4,
    rk4_body,
    rotating_command,
    rotation,
    set_inputs,
    started,
    v3,
    vec,
)

from quadfleet.components import attitude
from quadfleet.components.inner_pd import InnerPd
from quadfleet.errors import ScenarioError

RNG = np.random.default_rng(12)
YAW90 = (0.0, 0.0, np.sqrt(0.5), np.sqrt(0.5))  # R(Q) = [[0, 1, 0], [-1, 0, 0], [0, 0, 1]]


def terms(Qd, Q, w, wd, wdd):
    """tracking_errors with floats, as arrays."""
    Qe, we, ff = attitude.tracking_errors(q4(Qd), q4(Q), v3(*w), v3(*wd), v3(*wdd))
    return vec(Qe), vec(we), vec(ff)


# --- hand values -------------------------------------------------------------------------------------------
def test_rate_error_and_feedforward_by_hand():
    # R(Q~) for a 90 deg yaw: e1 -> -e2, e2 -> e1; w_d = e1 gives R w_d = -e2, w_d_dot = 2 e2 gives R w_d_dot = 2 e1
    w = (0.5, 0.2, 0.3)
    we, Rwd = attitude.rate_error(q4(YAW90), v3(*w), v3(1.0, 0.0, 0.0))
    np.testing.assert_allclose(vec(Rwd), [0.0, -1.0, 0.0], atol=1e-15)
    np.testing.assert_allclose(vec(we), [0.5, 1.2, 0.3], atol=1e-15)
    # ff = R w_d_dot - w~ x R w_d = [2, 0, 0] - [0.5, 1.2, 0.3] x [0, -1, 0] = [2, 0, 0] - [0.3, 0, -0.5]
    ff = attitude.desired_rate_feedforward(q4(YAW90), we, Rwd, v3(0.0, 2.0, 0.0))
    np.testing.assert_allclose(vec(ff), [1.7, 0.0, 0.5], atol=1e-15)
    Qe, we2, ff2 = terms(IDENTITY, YAW90, w, (1.0, 0.0, 0.0), (0.0, 2.0, 0.0))
    np.testing.assert_allclose(Qe, YAW90, atol=1e-16)
    np.testing.assert_allclose(we2, [0.5, 1.2, 0.3], atol=1e-15)
    np.testing.assert_allclose(ff2, [1.7, 0.0, 0.5], atol=1e-15)


def test_error_quaternion_by_hand_and_shortest_rotation():
    # Q_d = identity: Q~ = Q; Q_d = Q: Q~ = identity; a 200 deg yaw error is the -160 deg one (eta~ >= 0)
    np.testing.assert_allclose(terms(IDENTITY, (0, 0, 0.6, 0.8), (0, 0, 0), (0, 0, 0), (0, 0, 0))[0], [0, 0, 0.6, 0.8])
    Q = normalize(np.array([0.1, -0.4, 0.3, 0.6]))
    np.testing.assert_allclose(terms(Q, Q, (0, 0, 0), (0, 0, 0), (0, 0, 0))[0], IDENTITY, atol=1e-15)
    Q200 = axis_angle([0.0, 0.0, 1.0], np.deg2rad(200.0))
    Qe = terms(IDENTITY, Q200, (0, 0, 0), (0, 0, 0), (0, 0, 0))[0]
    np.testing.assert_allclose(Qe, axis_angle([0.0, 0.0, 1.0], np.deg2rad(-160.0)), atol=1e-15)
    Qe_minus = terms(-IDENTITY, -Q200, (0, 0, 0), (0, 0, 0), (0, 0, 0))[0]  # Q and -Q: the same attitude
    np.testing.assert_allclose(Qe_minus, Qe, atol=1e-15)


def test_tracking_errors_against_the_rotation_matrix():
    for _ in range(5):
        Qd, Q = normalize(RNG.normal(size=4)), normalize(RNG.normal(size=4))
        w, wd, wdd = RNG.normal(size=(3, 3))
        Qe, we, ff = terms(Qd, Q, w, wd, wdd)
        R = rotation(error(Qd, Q))
        np.testing.assert_allclose(Qe, error(Qd, Q), atol=1e-15)
        np.testing.assert_allclose(rotation(Qe), rotation(Q) @ rotation(Qd).T, atol=1e-14)  # R(Q~) = R(Q) R(Q_d)^T
        np.testing.assert_allclose(we, w - R @ wd, atol=1e-14)
        np.testing.assert_allclose(ff, R @ wdd - np.cross(w - R @ wd, R @ wd), atol=1e-14)


def test_mode_d_gives_exactly_w_and_zero_feedforward():
    Qd, Q = normalize(RNG.normal(size=4)), normalize(RNG.normal(size=4))
    w = RNG.normal(size=3)
    _, we, ff = terms(Qd, Q, w, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0))
    np.testing.assert_array_equal(we, w)
    np.testing.assert_array_equal(ff, 0.0)
    _, we, ff = terms(Qd, Q, w, (0.0, 0.0, 0.0), (0.0, 1e-300, 0.0))  # any non-zero entry: the full terms
    np.testing.assert_array_equal(we, w)
    assert 0.0 < np.abs(ff).max() < 1e-299


def test_rigid_body_torque_by_hand():
    # I w = [0.039, 0.078, 0.36]; w x I w = [2 * 0.36 - 3 * 0.078, 3 * 0.039 - 0.36, 0.078 - 2 * 0.039]
    G = vec(attitude.rigid_body_torque(v3(0.039, 0.039, 0.12), v3(1.0, 2.0, 3.0), v3(-1.0, 0.5, 2.0)))
    np.testing.assert_allclose(G, [-0.039 + 0.486, 0.0195 - 0.243, 0.24 + 0.0], atol=1e-15)


def test_rigid_body_torque_gives_w_dot_equal_accel():
    inertia = RNG.uniform(0.02, 0.2, size=3)
    for _ in range(5):
        w, accel = RNG.normal(size=(2, 3))
        G = vec(attitude.rigid_body_torque(v3(*inertia), v3(*w), v3(*accel)))
        np.testing.assert_allclose((G - np.cross(w, inertia * w)) / inertia, accel, atol=1e-13)  # eq. (1)


def test_feedforward_is_the_rate_error_derivative():
    """Along Q(t), Q_d(t): d/dt w~ = w_dot - ff (so w_dot = u + ff gives w~_dot = u), central differences."""
    h = 1e-5
    Q0, Qd0 = normalize(RNG.normal(size=4)), normalize(RNG.normal(size=4))
    w0, wd0, w_dot, wd_dot = RNG.normal(size=(4, 3))

    def state(t):  # the right first derivatives at t = 0 (the curvature enters the difference at O(h^2))
        w, wd = w0 + t * w_dot, wd0 + t * wd_dot
        return normalize(Qd0 + t * derivative(Qd0, wd0)), normalize(Q0 + t * derivative(Q0, w0)), w, wd

    _, we0, ff = terms(*state(0.0), wd_dot)
    wep = terms(*state(h), wd_dot)[1]
    wem = terms(*state(-h), wd_dot)[1]
    np.testing.assert_allclose((wep - wem) / (2 * h), w_dot - ff, atol=1e-8)


# --- the frame, through InnerPd ------------------------------------------------------------------------------
def test_exact_cancellation_gives_the_error_dynamics_of_the_law():
    """A rigid body under the baseline's torque: w~_dot = -k_q q~ - k_omega w~ with a turning Q_d (Mode C)."""
    n = 3
    inertia = np.array([0.039, 0.039, 0.12]) * RNG.uniform(0.7, 1.3, size=(n, 3))
    Q, w = normalize(RNG.normal(size=(n, 4))), RNG.normal(size=(n, 3))
    comp = InnerPd("pd", {"n_agents": n, "inertia": inertia})
    t, dt = 0.3, 1e-5
    started(comp, Q, w, *rotating_command(t, n))
    torque = comp.get_output("torque").copy()

    def rate_error(t, Q, w):
        Qd, wd, _ = rotating_command(t, n)
        Qe = error(Qd, Q)
        return Qe, w - np.einsum("nij,nj->ni", rotation(Qe), wd)

    Qe, we = rate_error(t, Q, w)
    Q1, w1 = rk4_body(Q, w, torque, inertia, t, dt)
    Qm, wm = rk4_body(Q, w, torque, inertia, t, -dt)
    we_dot = (rate_error(t + dt, Q1, w1)[1] - rate_error(t - dt, Qm, wm)[1]) / (2 * dt)
    expected = -128.0 * Qe[:, :3] - 14.4 * we
    np.testing.assert_allclose(we_dot, expected, rtol=0, atol=1e-6 * np.abs(expected).max())
    np.testing.assert_allclose(comp.get_output("attitude_error"), Qe, atol=1e-15)


def test_inner_parameter_specs_and_inertia_validation():
    specs = {s.name: s for s in attitude.inner_parameter_specs()}
    assert specs["n_agents"].default == 6 and specs["inertia"].unit == "kg.m2"
    assert np.asarray(specs["inertia"].default).shape == (6, 3)
    with pytest.raises(ScenarioError) as err:
        attitude.validate_inertia("inner", {"n_agents": 2, "inertia": np.ones((3, 3))})
    assert err.value.field == "inner.inertia"
    assert "expected shape (2, 3) for n_agents = 2" in str(err.value)
    attitude.validate_inertia("inner", {"n_agents": 3, "inertia": np.ones((3, 3))})


def test_inner_variables_contract():
    table = {v.name: v for v in attitude.inner_variables(4)}
    ins = ("quaternion", "angular_velocity", "attitude_desired", "rate_desired", "rate_desired_dot")
    assert [n for n, v in table.items() if v.causality == "input"] == list(ins)
    assert [n for n, v in table.items() if v.causality == "output"] == ["torque", "attitude_error", "branch"]
    assert table["quaternion"].shape == (4, 4) and table["torque"].shape == (4, 3) and table["branch"].shape == (4,)
    assert table["branch"].dtype == "int64" and table["torque"].unit == "N.m"
    assert table["rate_desired_dot"].unit == "rad/s2"
    np.testing.assert_array_equal(table["attitude_desired"].start, IDENTITY)


def test_frame_writes_the_command_of_the_inputs_at_the_start_of_the_step():
    comp = started(InnerPd("pd", {"n_agents": 2, "inertia": [[0.039, 0.039, 0.12]] * 2}))
    np.testing.assert_array_equal(comp.get_output("torque"), 0.0)  # at rest on the command
    np.testing.assert_array_equal(comp.get_output("attitude_error"), np.tile(IDENTITY, (2, 1)))
    set_inputs(comp, Q=np.tile([0.0, 0.0, 0.6, 0.8], (2, 1)))
    comp.do_step(0.0, 1e-3)
    np.testing.assert_allclose(comp.get_output("torque")[:, 2], 0.12 * -128.0 * 0.6, rtol=1e-15)
    comp.do_step(1e-3, 1e-3)  # same inputs, no state: the same command
    np.testing.assert_allclose(comp.get_output("torque")[:, 2], 0.12 * -128.0 * 0.6, rtol=1e-15)
    np.testing.assert_array_equal(comp.get_output("branch"), 0)
