"""Tests of the Mode C command shaper (spec §2.10, §1.2); the inner-loop helpers are in tests/test_attitude.py."""

import copy

import numpy as np
import pytest

from quadfleet.components import attitude_command as ac
from quadfleet.components import quaternion

RNG = np.random.default_rng(12)
MG = 9.8


def random_unit(n: int) -> np.ndarray:
    return quaternion.normalize(RNG.normal(size=(n, 4)))


# --- batched maps agree with the reference implementations in quaternion --------------------------------
def test_fast_maps_equal_quaternion_module():
    Q, Qd = random_unit(7), random_unit(7)
    a, b = RNG.normal(size=(7, 3)), RNG.normal(size=(7, 3))
    np.testing.assert_allclose(ac.error_fast(Qd, Q), quaternion.error(Qd, Q), atol=1e-15)
    np.testing.assert_allclose(ac.rotation_fast(Q), quaternion.rotation(Q), atol=1e-15)
    np.testing.assert_allclose(ac.body_z_fast(Q), quaternion.body_z_inertial(Q), atol=1e-15)
    np.testing.assert_allclose(ac.cross(a, b), np.cross(a, b), atol=1e-15)


def test_rate_from_quaternion_derivative_is_eq51_on_the_normalised_state():
    Qf = 1.3 * random_unit(5)  # not unit: the function must normalise
    X = RNG.normal(size=(5, 4))
    Qbar = Qf / np.linalg.norm(Qf, axis=1, keepdims=True)
    E = quaternion.kinematics_matrix(Qbar)
    want = 2.0 * np.einsum("nij,ni->nj", E, X) / np.linalg.norm(Qf, axis=1, keepdims=True)
    np.testing.assert_allclose(ac.rate_from_quaternion_derivative(Qf, X), want, atol=1e-14)
    both = ac.rate_from_quaternion_derivative(Qf, np.stack([X, 2 * X], axis=2))
    np.testing.assert_allclose(both[:, :, 1], 2 * want, atol=1e-14)


def test_rate_of_a_known_rotation():
    # Q = [0,0,sin(psi/2),cos(psi/2)] at psi_dot = 1.5 rad/s has body rate [0,0,1.5]
    psi = 0.7
    Q = quaternion.yaw(psi)[None, :]
    Qdot = 0.75 * np.array([[0.0, 0.0, np.cos(psi / 2), -np.sin(psi / 2)]])
    np.testing.assert_allclose(ac.rate_from_quaternion_derivative(Q, Qdot), [[0, 0, 1.5]], atol=1e-15)


# --- desired attitude ---------------------------------------------------------------------------------
def test_hover_command_gives_identity():
    Qd = ac.desired_quaternion(np.array([[0.0, 0.0, 9.8], [0.0, 0.0, 1e-3]]))
    np.testing.assert_allclose(Qd, [[0, 0, 0, 1], [0, 0, 0, 1]], atol=1e-15)


@pytest.mark.parametrize("theta", [0.3, -0.9, 1.0])
def test_pure_roll_and_pitch_commands(theta):
    # z_d = [0, -sin, cos] is a rotation about e1: Q = [sin(theta/2), 0, 0, cos(theta/2)] (hand-derived)
    U = 12.0 * np.array([[0.0, -np.sin(theta), np.cos(theta)], [np.sin(theta), 0.0, np.cos(theta)]])
    Qd = ac.desired_quaternion(U)
    s, c = np.sin(theta / 2), np.cos(theta / 2)
    np.testing.assert_allclose(Qd, [[s, 0, 0, c], [0, s, 0, c]], atol=1e-15)


def test_tilted_commands_point_body_axis_along_u_with_zero_yaw():
    U = RNG.normal(size=(50, 3))
    U[:, 2] = np.abs(U[:, 2]) + 0.6 * np.linalg.norm(U[:, :2], axis=1)  # tilt below ~59 deg
    Qd = ac.desired_quaternion(U)
    np.testing.assert_allclose(np.linalg.norm(Qd, axis=1), 1.0, atol=1e-14)
    z = U / np.linalg.norm(U, axis=1, keepdims=True)
    np.testing.assert_allclose(quaternion.body_z_inertial(Qd), z, atol=1e-14)
    R = quaternion.rotation(Qd)
    np.testing.assert_allclose(R[:, 1, 0], 0.0, atol=1e-14)  # y_d = z_d x e1 has no e1 component
    assert np.all(R[:, 0, 0] > 0.0)  # x_d leans forward along e1 (yaw reference 0)
    np.testing.assert_allclose(Qd, quaternion.from_rotation(ac.desired_frame(U)), atol=1e-14)


def test_trace_fallback_and_sign_continuity():
    U = np.array([[0.1, 0.2, -0.97], [0.0, -0.3, 1.0]])  # first row: trace < 0 (Shepperd's branch)
    R = ac.desired_frame(U)
    assert np.trace(R[0]) <= 0.0 < np.trace(R[1])
    Qd = ac.desired_quaternion(U)
    np.testing.assert_allclose(quaternion.rotation(Qd), R, atol=1e-14)
    flipped = ac.desired_quaternion(U, Q_prev=-Qd)
    np.testing.assert_allclose(flipped, -Qd, atol=1e-15)
    np.testing.assert_allclose(ac.desired_quaternion(U, Q_prev=Qd), Qd, atol=1e-15)


# --- limits and thrust -----------------------------------------------------------------------------------
def test_limits():
    mg = np.array([9.8, 19.6, 9.8, 9.8, 9.8])
    lo, hi, tan60 = 0.2 * mg, 4.0 * mg, np.tan(np.radians(60.0))
    U = np.array(
        [
            [1.0, -2.0, 9.0],  # inside: unchanged
            [0.0, 0.0, 1.0],  # U_z below 0.2 m g (m = 2): raised to 3.92
            [0.0, 0.0, 100.0],  # above 4 m g: 39.2
            [30.0, 40.0, 10.0],  # tilt 78.7 deg: |U_xy| -> tan60 * 10
            [3.0, 4.0, -5.0],  # U_z < 0: raised to 1.96, then tilt-limited
        ]
    )
    out, limited = ac.limit_thrust_vector(U, lo, hi, tan60)
    np.testing.assert_array_equal(limited, [False, True, True, True, True])
    np.testing.assert_allclose(out[0], U[0])
    np.testing.assert_allclose(out[1], [0, 0, 3.92])
    np.testing.assert_allclose(out[2], [0, 0, 39.2])
    np.testing.assert_allclose(out[3], [0.6 * tan60 * 10, 0.8 * tan60 * 10, 10.0])
    np.testing.assert_allclose(out[4], [0.6 * tan60 * 1.96, 0.8 * tan60 * 1.96, 1.96])
    tilt = np.degrees(np.arctan2(np.linalg.norm(out[:, :2], axis=1), out[:, 2]))
    assert np.all(tilt <= 60.0 + 1e-9)


def test_projected_thrust():
    U = np.array([[1.0, 2.0, 9.0], [1.0, 2.0, 9.0], [0.0, 0.0, 5.0]])
    Q = np.vstack([[0, 0, 0, 1.0], ac.desired_quaternion(U[1:2]), [np.sin(1.0), 0, 0, np.cos(1.0)]])
    T = ac.projected_thrust(U, Q)
    # level body: T = U_z; aligned body: T = |U|; body tilted by 2 rad (b3 points up-ish): T = 0
    np.testing.assert_allclose(T, [9.0, np.sqrt(86.0), 0.0], atol=1e-13)


# --- the stateful shaper -----------------------------------------------------------------------------------
def rotating_command(theta: np.ndarray) -> np.ndarray:
    """Thrust vectors whose yaw-0 frame is a rotation by theta about e1 (agent 0) and e2 (agent 1)."""
    s, c = np.sin(theta), np.cos(theta)
    return MG * np.array([[0.0, -s, c], [s, 0.0, c]])


def test_initialize_starts_filter_at_rest_on_the_command():
    sh = ac.AttitudeCommandShaper(2, 1.0, MG)
    U = rotating_command(0.4)
    T, Qd, wd, wdd, limited = sh.initialize(U, np.tile([0, 0, 0, 1.0], (2, 1)))
    np.testing.assert_allclose(sh.Qf, Qd)
    np.testing.assert_array_equal(sh.Qf_dot, 0.0)
    np.testing.assert_array_equal(wd, 0.0)
    np.testing.assert_array_equal(wdd, 0.0)
    assert not limited.any()
    np.testing.assert_allclose(T, MG * np.cos(0.4))


@pytest.mark.parametrize("h", [1e-3, 4e-3])
def test_filter_step_response_is_exact(h):
    # critically damped: Qf - Qd1 = (Qd0 - Qd1)(1 + w t) exp(-w t), independent of the step size
    w = 80.0
    sh = ac.AttitudeCommandShaper(2, 1.0, MG, filter_omega=w, filter_zeta=1.0)
    Q = np.tile([0, 0, 0, 1.0], (2, 1))
    _, Qd0, *_ = sh.initialize(rotating_command(0.0), Q)
    Qd0 = Qd0.copy()
    U1 = rotating_command(0.5)
    Qd1 = ac.desired_quaternion(U1)
    t_end = 0.04
    for _ in range(int(round(t_end / h))):
        _, Qbar, wd, wdd, _ = sh.step(U1, Q, h)
    decay = (1 + w * t_end) * np.exp(-w * t_end)
    np.testing.assert_allclose(sh.Qd_raw, Qd1, atol=1e-15)
    np.testing.assert_allclose(sh.Qf, Qd1 + (Qd0 - Qd1) * decay, atol=1e-13)
    np.testing.assert_allclose(sh.Qf_dot, -(Qd0 - Qd1) * w * w * t_end * np.exp(-w * t_end), atol=1e-11)
    # the attitude command is the normalised filter output
    np.testing.assert_allclose(Qbar, sh.Qf / np.linalg.norm(sh.Qf, axis=1, keepdims=True), atol=1e-15)


def test_raw_attitude_option_returns_the_extraction():
    raw = ac.AttitudeCommandShaper(2, 1.0, MG, filtered_attitude=False)
    filt = ac.AttitudeCommandShaper(2, 1.0, MG)
    Q = np.tile([0, 0, 0, 1.0], (2, 1))
    for sh in (raw, filt):
        sh.initialize(rotating_command(0.0), Q)
    U = rotating_command(0.5)
    out_raw, out_filt = raw.step(U, Q, 1e-3), filt.step(U, Q, 1e-3)
    np.testing.assert_allclose(out_raw[1], ac.desired_quaternion(U), atol=1e-15)
    assert np.max(np.abs(out_filt[1] - ac.desired_quaternion(U))) > 0.1  # one step: Qbar barely moved
    for a, b in zip(out_raw[2:], out_filt[2:]):  # same rates and limits either way
        np.testing.assert_array_equal(a, b)


def test_desired_rate_of_a_constant_rate_rotation_converges_to_that_rate():
    h, rate = 1e-3, 0.8
    sh = ac.AttitudeCommandShaper(2, 1.0, MG)
    Q = np.tile([0, 0, 0, 1.0], (2, 1))
    sh.initialize(rotating_command(-0.6), Q)
    for k in range(1, 1201):
        _, Qd, wd, wdd, limited = sh.step(rotating_command(-0.6 + rate * k * h), Q, h)
    assert not limited.any()
    # rotation about e1 for agent 0, about e2 for agent 1 (body rates, desired frame); the sample-and-hold
    # of the command leaves a relative bias of about (w_f h)^2 / 12 = 5e-4
    np.testing.assert_allclose(wd, [[rate, 0, 0], [0, rate, 0]], rtol=0, atol=1e-3 * rate)
    np.testing.assert_allclose(wdd, 0.0, atol=5e-4)


def test_desired_rate_derivative_of_a_constant_acceleration():
    h, accel = 1e-3, 1.5
    sh = ac.AttitudeCommandShaper(2, 1.0, MG)
    Q = np.tile([0, 0, 0, 1.0], (2, 1))
    sh.initialize(rotating_command(-0.5), Q)
    n = 800
    for k in range(1, n + 1):
        _, _, wd, wdd, _ = sh.step(rotating_command(-0.5 + 0.5 * accel * (k * h) ** 2), Q, h)
    # ramp lag of the filter 2 zeta / w = 25 ms; the command held over (t - h, t] is the one at t (lead h/2)
    lagged_rate = accel * (n * h - 2.0 / 80.0 + h / 2)
    np.testing.assert_allclose(wd[0, 0], lagged_rate, atol=2e-3)
    np.testing.assert_allclose(wdd, [[accel, 0, 0], [0, accel, 0]], atol=5e-3)


def test_shaper_limits_and_state_snapshot():
    sh = ac.AttitudeCommandShaper(2, [1.0, 2.0], MG)
    Q = np.tile([0, 0, 0, 1.0], (2, 1))
    sh.initialize(rotating_command(0.1), Q)
    T, Qd, wd, wdd, limited = sh.step(np.array([[50.0, 0.0, 5.0], [0.0, 0.0, 300.0]]), Q, 1e-3)
    np.testing.assert_array_equal(limited, [True, True])
    np.testing.assert_allclose(sh.U_limited[1], [0, 0, 4 * 2 * MG])
    assert np.degrees(2 * np.arccos(sh.Qd_raw[0, 3])) == pytest.approx(60.0)
    snap = copy.deepcopy(sh)
    U = rotating_command(0.3)
    first = [x.copy() for x in sh.step(U, Q, 1e-3)]
    sh = snap
    second = sh.step(U, Q, 1e-3)
    for a, b in zip(first, second):
        np.testing.assert_array_equal(a, b)


def test_bad_shaper_settings():
    with pytest.raises(ValueError):
        ac.AttitudeCommandShaper(2, 1.0, MG, thrust_min_factor=5.0, thrust_max_factor=4.0)
    with pytest.raises(ValueError):
        ac.AttitudeCommandShaper(2, 1.0, MG, tilt_max_deg=90.0)
    with pytest.raises(ValueError):
        ac.AttitudeCommandShaper(2, 1.0, MG, filter_omega=0.0)
