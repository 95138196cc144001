"""The Mode C command shaper (components/command_shaper.py): limits, thrust, desired attitude, command filter.

The laws are called with floats (one follower); the stateful shaper runs on a shaper state of one row
built here; the last tests go through an outer loop's ports in actuation "thrust".
"""

from __future__ import annotations

import numpy as np
import pytest
import scipy.linalg
from helpers.outer_cases import E3, TWO, G, arr, feed, kinematics, num, q4, rotation, started, two_followers, v3

from quadfleet.components.command_shaper import (
    ShaperParams,
    ShaperState,
    desired_quaternion,
    filter_transition,
    limit_thrust_vector,
    projected_thrust,
    shape_start,
    shape_step,
)
from quadfleet.components.kernel import rows
from quadfleet.components.outer_ccfc import OuterCcfc

TAN60 = float(np.tan(np.radians(60.0)))
LEVEL = [0.0, 0.0, 0.0, 1.0]
J = next(iter(rows(0, 1)))  # the row index of a one-follower state in this mode


def limit(U, lo, hi, tan_tilt=TAN60) -> tuple[np.ndarray, bool]:
    U_lim, limited = limit_thrust_vector(v3(U), lo, hi, tan_tilt)
    return arr(U_lim), bool(np.asarray(limited).reshape(-1)[0])


def desired(U, previous=LEVEL) -> np.ndarray:
    return arr(desired_quaternion(v3(U), q4(previous)))


def body_axis(Q) -> np.ndarray:
    """``R(Q)^T e3``."""
    return rotation(Q).T @ E3


# --- limits and thrust ----------------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "U, mg, want, limited",
    [
        ([1.0, -2.0, 9.0], 9.8, [1.0, -2.0, 9.0], False),  # inside: unchanged
        ([0.0, 0.0, 1.0], 19.6, [0.0, 0.0, 3.92], True),  # U_z below 0.2 m g (m = 2)
        ([0.0, 0.0, 100.0], 9.8, [0.0, 0.0, 39.2], True),  # above 4 m g
        ([30.0, 40.0, 10.0], 9.8, [0.6 * TAN60 * 10, 0.8 * TAN60 * 10, 10.0], True),  # tilt 78.7 deg
        ([3.0, 4.0, -5.0], 9.8, [0.6 * TAN60 * 1.96, 0.8 * TAN60 * 1.96, 1.96], True),  # raised, then tilted
    ],
)
def test_limits_by_hand(U, mg, want, limited):
    got, flag = limit(U, 0.2 * mg, 4.0 * mg)
    np.testing.assert_allclose(got, want, rtol=1e-14)
    assert flag == limited


def test_limits_are_never_exceeded_and_the_flag_says_when_they_act():
    rng = np.random.default_rng(1)
    lo, hi = 1.96, 39.2
    acted = 0
    for U in rng.normal(scale=25.0, size=(400, 3)):
        got, flag = limit(U, lo, hi)
        assert lo <= got[2] <= hi
        assert np.hypot(got[0], got[1]) <= TAN60 * got[2] * (1.0 + 1e-15)
        assert flag == (not np.array_equal(got, U))
        if flag:
            acted += 1
            if np.hypot(U[0], U[1]) > 0.0:  # the horizontal direction is kept
                assert abs(got[0] * U[1] - got[1] * U[0]) <= 1e-12 * np.hypot(U[0], U[1]) ** 2
                assert got[:2] @ U[:2] >= 0.0
    assert 50 < acted < 400


def test_projected_thrust_is_u_along_the_body_axis():
    U = [1.0, 2.0, 9.0]
    assert num(projected_thrust(v3(U), q4(LEVEL))) == pytest.approx(9.0, rel=1e-15)  # level body: U_z
    aligned = desired(U)
    assert num(projected_thrust(v3(U), q4(aligned))) == pytest.approx(np.sqrt(86.0), rel=1e-14)
    upside = [np.sin(1.0), 0.0, 0.0, np.cos(1.0)]  # tilted by 2 rad: b3 points up, no pulling thrust
    assert num(projected_thrust(v3([0.0, 0.0, 5.0]), q4(upside))) == 0.0


# --- the desired attitude ---------------------------------------------------------------------------------------------
def test_hover_commands_the_level_attitude():
    np.testing.assert_allclose(desired([0.0, 0.0, 9.8]), LEVEL, atol=1e-15)
    np.testing.assert_allclose(desired([0.0, 0.0, 1e-3]), LEVEL, atol=1e-15)


@pytest.mark.parametrize("theta", [0.3, -0.9, 1.0])
def test_pure_roll_and_pitch(theta):
    """z_d = [0, -sin, cos] is a rotation by theta about e1: Q_d = [sin(theta/2), 0, 0, cos(theta/2)]."""
    s, c = np.sin(theta / 2), np.cos(theta / 2)
    np.testing.assert_allclose(desired(12.0 * np.array([0.0, -np.sin(theta), np.cos(theta)])), [s, 0, 0, c],
                               atol=1e-15)  # fmt: skip
    np.testing.assert_allclose(desired(12.0 * np.array([np.sin(theta), 0.0, np.cos(theta)])), [0, s, 0, c],
                               atol=1e-15)  # fmt: skip


def test_desired_body_axis_is_along_u_with_yaw_zero():
    rng = np.random.default_rng(2)
    for U in rng.normal(size=(200, 3)):
        U[2] = abs(U[2]) + 0.2 * np.hypot(U[0], U[1])  # tilts up to ~79 deg (beyond the 60 deg limit too)
        Q = desired(U)
        assert np.linalg.norm(Q) == pytest.approx(1.0, abs=1e-15)
        np.testing.assert_allclose(body_axis(Q), U / np.linalg.norm(U), atol=2e-15)
        R = rotation(Q)  # rows x_d, y_d, z_d
        assert abs(R[1, 0]) < 1e-15  # y_d = z_d x e1 / |z_d x e1| has no e1 component
        assert R[0, 0] > 0.0  # x_d leans along +e1: yaw reference 0
        assert Q[3] > 0.0


def test_sign_continuity():
    U = [0.4, -0.3, 5.0]
    Q = desired(U)
    np.testing.assert_allclose(desired(U, previous=-Q), -Q, atol=1e-16)
    np.testing.assert_allclose(desired(U, previous=Q), Q, atol=1e-16)
    # along a path of commands each Q_d stays on the side of the previous one
    previous = -np.array(LEVEL)
    for angle in np.linspace(0.0, 1.0, 20):
        Q = desired([np.sin(angle), 0.0, np.cos(angle)], previous)
        assert Q @ previous > 0.0
        previous = Q


# --- the command filter -------------------------------------------------------------------------------------------
@pytest.mark.parametrize("zeta", [0.3, 1.0, 1.7])
@pytest.mark.parametrize("omega, h", [(80.0, 1e-3), (80.0, 0.02), (5.0, 0.3)])
def test_filter_transition_is_the_matrix_exponential(zeta, omega, h):
    A = np.array([[0.0, 1.0], [-omega * omega, -2.0 * zeta * omega]])
    np.testing.assert_allclose(filter_transition(omega, zeta, h), scipy.linalg.expm(A * h), rtol=1e-12, atol=1e-14)


def shaper(mass: float = 1.0, omega: float = 80.0, zeta: float = 1.0, filtered: bool = True):
    prm = ShaperParams(np.array([0.2 * mass * G]), np.array([4.0 * mass * G]), TAN60, omega, zeta, filtered)
    unit = np.array([LEVEL])
    return prm, ShaperState(unit.copy(), np.zeros((1, 4)), unit.copy())


def start(prm, st, U, Q=LEVEL):
    U_lim, T, Qd, limited = shape_start(prm, st, J, v3(U), q4(Q))
    return arr(U_lim), num(T), arr(Qd), bool(np.asarray(limited).reshape(-1)[0])


def step(prm, st, U, h, Q=LEVEL):
    U_lim, T, Qc, w_d, w_d_dot, limited = shape_step(prm, st, J, v3(U), q4(Q), h)
    return arr(U_lim), num(T), arr(Qc), arr(w_d), arr(w_d_dot), bool(np.asarray(limited).reshape(-1)[0])


def roll_command(theta: float) -> np.ndarray:
    """A thrust vector whose yaw-0 frame is a rotation by theta about e1 (hover magnitude)."""
    return G * np.array([0.0, -np.sin(theta), np.cos(theta)])


def rate_of(Q: np.ndarray, Q_dot: np.ndarray) -> np.ndarray:
    """The body rate of a quaternion path: ``w = 2 E(Q)^T Q_dot / |Q|^2`` (eq. 2 inverted)."""
    return 2.0 * kinematics(Q).T @ Q_dot / (Q @ Q)


def test_start_puts_the_filter_at_rest_on_the_command():
    prm, st = shaper()
    U_lim, T, Qd, limited = start(prm, st, roll_command(0.4))
    np.testing.assert_allclose(Qd, [np.sin(0.2), 0.0, 0.0, np.cos(0.2)], atol=1e-15)
    np.testing.assert_array_equal(st.q_filter[0], Qd)
    np.testing.assert_array_equal(st.q_filter_rate[0], 0.0)
    assert not limited and T == pytest.approx(G * np.cos(0.4), rel=1e-15)


@pytest.mark.parametrize("h", [1e-3, 4e-3])
def test_step_response_is_exact_for_any_step(h):
    """Critically damped: ``Qf - Qd1 = (Qd0 - Qd1)(1 + w t) e^(-w t)``, ``Qf' = -(Qd0 - Qd1) w^2 t e^(-w t)``."""
    w = 80.0
    prm, st = shaper(omega=w)
    Qd0 = start(prm, st, roll_command(0.0))[2]
    Qd1 = desired(roll_command(0.5))
    t_end = 0.04
    for _ in range(int(round(t_end / h))):
        _, _, Q_cmd, *_ = step(prm, st, roll_command(0.5), h)
    np.testing.assert_allclose(st.q_filter[0], Qd1 + (Qd0 - Qd1) * (1 + w * t_end) * np.exp(-w * t_end), atol=1e-14)
    np.testing.assert_allclose(st.q_filter_rate[0], -(Qd0 - Qd1) * w * w * t_end * np.exp(-w * t_end), atol=1e-11)
    np.testing.assert_allclose(Q_cmd, st.q_filter[0] / np.linalg.norm(st.q_filter[0]), atol=1e-16)


def test_rate_outputs_are_those_of_the_filter_state():
    """``w_d`` is the body rate of the filter output at t + h, ``w_d'`` that of the step average of ``Qf''``;
    both agree with differences of the attitude command and of ``w_d`` along a smooth command."""
    h = 1e-3
    prm, st = shaper()
    start(prm, st, roll_command(-0.6))
    cmds, rates, accels = [], [], []
    for k in range(1, 400):
        before = st.q_filter_rate[0].copy()
        _, _, Q_cmd, w_d, w_d_dot, limited = step(prm, st, roll_command(-0.6 + 0.8 * k * h + 0.3 * (k * h) ** 2), h)
        Qf, Qf_rate = st.q_filter[0], st.q_filter_rate[0]
        np.testing.assert_allclose(w_d, rate_of(Qf, Qf_rate), rtol=1e-13, atol=1e-15)
        np.testing.assert_allclose(w_d_dot, rate_of(Qf, (Qf_rate - before) / h), rtol=1e-12, atol=1e-12)
        assert not limited
        cmds.append(Q_cmd)
        rates.append(w_d)
        accels.append(w_d_dot)
    cmds, rates, accels = np.array(cmds), np.array(rates), np.array(accels)
    for k in range(100, 398):
        # central differences across samples where Qf'' jumps (the held command): an O(h w_f^2 dQ_d) error
        fd = rate_of(cmds[k], (cmds[k + 1] - cmds[k - 1]) / (2 * h))
        np.testing.assert_allclose(rates[k], fd, atol=2e-3 * np.abs(rates[k]).max())
        np.testing.assert_allclose(accels[k], (rates[k] - rates[k - 1]) / h, atol=1e-2)
    assert np.abs(rates[-1, 0]) > 0.5 and np.abs(accels[-1, 0]) > 0.3  # about e1, growing


def test_a_constant_command_converges():
    prm, st = shaper()
    start(prm, st, roll_command(-0.3))
    target = desired(roll_command(0.7))
    for _ in range(300):
        U_lim, T, Q_cmd, w_d, w_d_dot, limited = step(prm, st, roll_command(0.7), 1e-3)
    np.testing.assert_allclose(Q_cmd, target, atol=1e-7)
    np.testing.assert_allclose(w_d, 0.0, atol=1e-5)
    np.testing.assert_allclose(w_d_dot, 0.0, atol=1e-3)
    np.testing.assert_allclose(U_lim, roll_command(0.7), rtol=1e-15)


def test_constant_rate_rotation_gives_that_rate():
    prm, st = shaper()
    start(prm, st, roll_command(-0.6))
    for k in range(1, 1001):
        _, _, _, w_d, w_d_dot, _ = step(prm, st, roll_command(-0.6 + 0.8 * k * 1e-3), 1e-3)
    # the held command lags by half a step; the bias of the sampled filter is ~(w_f h)^2 / 12
    np.testing.assert_allclose(w_d, [0.8, 0.0, 0.0], atol=1e-3 * 0.8)
    np.testing.assert_allclose(w_d_dot, 0.0, atol=5e-4)


def test_raw_attitude_is_the_extraction():
    raw, filtered = shaper(filtered=False), shaper()
    for prm, st in (raw, filtered):
        start(prm, st, roll_command(0.0))
    out_raw, out_filtered = step(*raw, roll_command(0.5), 1e-3), step(*filtered, roll_command(0.5), 1e-3)
    np.testing.assert_allclose(out_raw[2], desired(roll_command(0.5)), atol=1e-16)
    assert np.abs(out_filtered[2] - out_raw[2]).max() > 0.1  # one step: the filter barely moved
    for a, b in zip(out_raw[3:5], out_filtered[3:5]):  # the same rates either way
        np.testing.assert_array_equal(a, b)


# --- through an outer loop --------------------------------------------------------------------------------------
def test_outer_loop_commands_through_the_shaper():
    """Actuation thrust, raw attitude: the body axis of the command is U/|U| and T its projection on the
    current body axis; a constant U drives the filtered command to rest."""
    raw = started(OuterCcfc, two_followers(actuation="thrust", command_attitude="raw"), TWO)
    tilted = [np.sin(0.3), 0.0, 0.0, np.cos(0.3)]
    feed(raw, {"quaternion": [tilted, LEVEL]})
    raw.do_step(0.0, 1e-3)
    U = raw.outputs["thrust_vector"]
    for j in range(2):
        np.testing.assert_allclose(body_axis(raw.outputs["attitude_desired"][j]), U[j] / np.linalg.norm(U[j]),
                                   atol=1e-15)  # fmt: skip
    assert raw.outputs["thrust"][0] == pytest.approx(max(0.0, U[0] @ body_axis(tilted)), rel=1e-14)
    assert raw.outputs["thrust"][1] == pytest.approx(U[1, 2], rel=1e-14)
    c = started(OuterCcfc, two_followers(actuation="thrust"), TWO)
    feed(c, {"position": TWO["position"] + [[0.0, 0.3, 0.0], [-0.2, 0.0, 0.1]]})  # a new, constant command
    for k in range(300):
        c.do_step(k * 1e-3, 1e-3)
    np.testing.assert_allclose(c.outputs["rate_desired"], 0.0, atol=1e-5)
    np.testing.assert_allclose(c.outputs["rate_desired_dot"], 0.0, atol=1e-3)
    for j in range(2):
        U = c.outputs["thrust_vector"][j]
        np.testing.assert_allclose(body_axis(c.outputs["attitude_desired"][j]), U / np.linalg.norm(U), atol=1e-7)
