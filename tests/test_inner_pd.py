"""Tests of the CCFC baseline's attitude loop (components/inner_pd.py): the quaternion PD with feed-forward."""

from __future__ import annotations

import numpy as np
import pytest
from helpers.attitude_loop import IDENTITY, set_inputs, spin, started, v3, vec

from quadfleet.components.inner_pd import InnerPd, pd_attitude_acceleration
from quadfleet.errors import ScenarioError

ONE = {"n_agents": 1, "inertia": [[0.039, 0.039, 0.12]]}


def test_pd_law_by_hand():
    u = pd_attitude_acceleration(v3(0.0, 0.0, 0.6), v3(1.0, 2.0, 3.0), 128.0, 14.4)
    np.testing.assert_allclose(vec(u), [-14.4, -28.8, -128 * 0.6 - 43.2], rtol=1e-15)


def test_hand_computed_torque():
    c = started(InnerPd("pd"), Q=np.tile([0, 0, 0.6, 0.8], (6, 1)), w=np.tile([1.0, 2.0, 3.0], (6, 1)))
    # accel = -128 [0, 0, 0.6] - 14.4 [1, 2, 3] = [-14.4, -28.8, -120]; I w = [0.039, 0.078, 0.36]
    # w x I w = [2 * 0.36 - 3 * 0.078, 3 * 0.039 - 0.36, 0.078 - 2 * 0.039] = [0.486, -0.243, 0]
    want = [0.039 * -14.4 + 0.486, 0.039 * -28.8 - 0.243, 0.12 * -120.0]
    np.testing.assert_allclose(c.get_output("torque"), np.tile(want, (6, 1)), atol=1e-13)
    np.testing.assert_allclose(c.get_output("attitude_error"), np.tile([0, 0, 0.6, 0.8], (6, 1)), atol=1e-15)
    np.testing.assert_array_equal(c.get_output("branch"), 0)


def test_small_error_matches_the_linear_second_order_response():
    # near identity q~ = theta/2 and w~_dot = -k_q q~ - k_w w~: theta'' + 14.4 theta' + 64 theta = 0
    th0 = 2e-3
    err = spin(InnerPd("pd", ONE), [0, 0, np.sin(th0 / 2), np.cos(th0 / 2)], 1.0)
    wn, zeta = 8.0, 0.9
    wdmp = wn * np.sqrt(1 - zeta**2)
    t = np.arange(1, 1001) * 1e-3
    theta = th0 * np.exp(-zeta * wn * t) * (np.cos(wdmp * t) + zeta * wn / wdmp * np.sin(wdmp * t))
    np.testing.assert_allclose(2 * err, np.abs(theta), atol=0.005 * th0)


def test_brings_the_printed_initial_attitude_to_identity():
    err = spin(InnerPd("pd"), [0, 0, 0.6, 0.8], 2.0)
    assert err[0] > 0.55
    assert err[999] < 1e-3 and err[-1] < 1e-5


def test_feedforward_tracks_a_time_varying_attitude():
    with_ff = spin(InnerPd("pd", ONE), IDENTITY, 2.5, track=True)
    without = spin(InnerPd("pd", ONE), IDENTITY, 2.5, track=True, feedforward=False)
    assert with_ff[1500:].max() < 1e-4
    assert without[1500:].max() > 1e-2


@pytest.mark.parametrize(
    "params, field, words",
    [
        ({"n_agents": 2}, "pd.inertia", "expected shape (2, 3) for n_agents = 2"),
        ({"k_q": -1.0}, "pd.k_q", "must be > 0.0"),
        ({"k_omega": 0.0}, "pd.k_omega", "must be > 0.0"),
        ({"n_agents": 0}, "pd.n_agents", "must be >= 1"),
        ({"inertia": [[0.039, 0.039, -0.12]] * 6}, "pd.inertia", "every entry must be > 0.0"),
        ({"gain": 1.0}, "pd.gain", "unknown parameter"),
    ],
)
def test_bad_parameters_name_field_and_value(params, field, words):
    with pytest.raises(ScenarioError) as err:
        InnerPd("pd", params)
    assert err.value.field == field
    assert words in str(err.value)


def test_state_round_trip():
    c = started(InnerPd("pd"))
    snap = c.get_state()
    set_inputs(c, Q=np.tile([0, 0.6, 0, 0.8], (6, 1)))
    c.do_step(0.0, 1e-3)
    first = c.get_output("torque").copy()
    assert np.abs(first).max() > 1.0
    c.set_state(snap)
    np.testing.assert_array_equal(c.get_output("torque"), 0.0)
    np.testing.assert_array_equal(c.inputs["quaternion"], np.tile(IDENTITY, (6, 1)))
    set_inputs(c, Q=np.tile([0, 0.6, 0, 0.8], (6, 1)))
    c.do_step(0.0, 1e-3)
    np.testing.assert_array_equal(c.get_output("torque"), first)
