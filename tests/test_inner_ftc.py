"""Tests of the FTC baseline's attitude loop (components/inner_ftc.py): the homogeneous finite-time law."""

from __future__ import annotations

import numpy as np
import pytest
from helpers.attitude_loop import IDENTITY, spin, started, v3, vec

from quadfleet.components import vec as V
from quadfleet.components.inner_ftc import InnerFtc, homogeneous_attitude_acceleration, homogeneous_exponent
from quadfleet.errors import ScenarioError

ONE = {"n_agents": 1, "inertia": [[0.039, 0.039, 0.12]]}


def test_sig3_by_hand():
    np.testing.assert_allclose(vec(V.sig3(v3(-8.0, 0.0, 27.0), 1.0 / 3.0)), [-2.0, 0.0, 3.0], rtol=1e-15)
    np.testing.assert_array_equal(vec(V.sig3(v3(-0.0, 0.0, 0.0), 0.6)), 0.0)


def test_homogeneous_law_by_hand():
    assert homogeneous_exponent(0.6) == pytest.approx(0.6 / 1.4, rel=1e-15)
    a1 = 0.6 / 1.4
    u = homogeneous_attitude_acceleration(v3(0.0, 0.0, 0.6), v3(1.0, -8.0, 0.0), 128.0, 14.4, a1, 0.6)
    np.testing.assert_allclose(vec(u), [-14.4, 14.4 * 8**0.6, -128 * 0.6**a1], rtol=1e-14)


def test_hand_computed_torque():
    c = started(InnerFtc("ftc_inner"), Q=np.tile([0, 0, 0.6, 0.8], (6, 1)), w=np.tile([1.0, -8.0, 0.0], (6, 1)))
    a1 = 0.6 / 1.4
    # accel = -128 sig([0, 0, 0.6])^a1 - 14.4 sig([1, -8, 0])^0.6; I w = [0.039, -0.312, 0]; w x I w = 0
    acc = np.array([-14.4, 14.4 * 8**0.6, -128 * 0.6**a1])
    want = np.array([0.039, 0.039, 0.12]) * acc
    np.testing.assert_allclose(c.get_output("torque"), np.tile(want, (6, 1)), atol=1e-13)
    np.testing.assert_array_equal(c.get_output("branch"), 0)


def test_brings_the_printed_initial_attitude_to_identity():
    err = spin(InnerFtc("ftc_inner"), [0, 0, 0.6, 0.8], 2.0)
    assert err[0] > 0.55
    assert err[999] < 1e-3 and err[-1] < 1e-7


def test_converges_faster_than_exponentially():
    # a linear loop needs a fixed time per decade of error; the homogeneous one (negative degree) needs
    # less and less: last times above 10^-d of the initial error, d = 1..4
    th0 = 1e-2
    err = spin(InnerFtc("ftc_inner", ONE), [0, 0, np.sin(th0 / 2), np.cos(th0 / 2)], 0.6)
    last = np.array([np.nonzero(err >= th0 / 2 * 10.0**-d)[0].max() + 1 for d in range(1, 5)]) * 1e-3
    per_decade = np.diff(last)
    assert np.all(np.diff(per_decade) < 0.0), last
    assert last[-1] < 0.35  # the PD with the same gains needs 1.4 s for four decades


def test_tracks_with_feedforward():
    err = spin(InnerFtc("ftc_inner", ONE), IDENTITY, 2.5, track=True)
    assert err[1500:].max() < 1e-6


@pytest.mark.parametrize(
    "params, field, words",
    [
        ({"alpha2": 1.0}, "fi.alpha2", "must be < 1 (0 < alpha2 < 1)"),
        ({"alpha2": 0.0}, "fi.alpha2", "must be > 0.0"),
        ({"inertia": [[0.039, 0.039, 0.12]] * 5}, "fi.inertia", "expected shape (6, 3) for n_agents = 6"),
        ({"k_qf": 0.0}, "fi.k_qf", "must be > 0.0"),
        ({"k_omegaf": "fast"}, "fi.k_omegaf", "expected a number"),
    ],
)
def test_bad_parameters_name_field_and_value(params, field, words):
    with pytest.raises(ScenarioError) as err:
        InnerFtc("fi", params)
    assert err.value.field == field
    assert words in str(err.value)


def test_state_round_trip():
    c = started(InnerFtc("fi", ONE), Q=[[0.0, 0.6, 0.0, 0.8]])
    snap = c.get_state()
    c.do_step(0.0, 1e-3)
    first = c.get_output("torque").copy()
    c.set_state(snap)
    c.do_step(0.0, 1e-3)
    np.testing.assert_array_equal(c.get_output("torque"), first)
    assert c.time == pytest.approx(1e-3)
