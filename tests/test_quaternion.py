"""Tests of the quaternion conventions (spec §1.2): hand-computed matrices, identities, finite differences."""

from __future__ import annotations

import math

import numpy as np
import pytest

from quadfleet.components import quaternion as qt


def random_unit_quaternions(n: int, seed: int) -> np.ndarray:
    Q = np.random.default_rng(seed).normal(size=(n, 4))
    return Q / np.linalg.norm(Q, axis=1, keepdims=True)


def axis_angle(axis, angle: float) -> np.ndarray:
    """Unit quaternion [sin(a/2) n, cos(a/2)] of this convention (rotation by a about unit axis n)."""
    n = np.asarray(axis, dtype=float)
    n = n / np.linalg.norm(n)
    return np.concatenate([math.sin(angle / 2.0) * n, [math.cos(angle / 2.0)]])


def test_skew_is_the_cross_product():
    a = np.array([1.0, -2.0, 3.0])
    b = np.array([0.5, 4.0, -1.0])
    # a x b by hand: [(-2)(-1) - 3*4, 3*0.5 - 1*(-1), 1*4 - (-2)(0.5)] = [-10, 2.5, 5]
    np.testing.assert_allclose(qt.skew(a) @ b, [-10.0, 2.5, 5.0], atol=1e-15)
    np.testing.assert_allclose(qt.skew(a), -qt.skew(a).T)


@pytest.mark.parametrize("psi", [0.0, 0.3, -1.2, 2.0 * math.atan2(0.6, 0.8), math.pi])
def test_yaw_rotation_matrix_as_in_spec(psi):
    c, s = math.cos(psi), math.sin(psi)
    expected = np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]])
    np.testing.assert_allclose(qt.rotation(qt.yaw(psi)), expected, atol=1e-15)


def test_paper_initial_attitude_is_a_level_yaw_of_73_74_degrees():
    Q = np.array([0.0, 0.0, 0.6, 0.8])
    psi = math.radians(73.7397952917)
    np.testing.assert_allclose(qt.rotation(Q), qt.rotation(qt.yaw(psi)), atol=1e-10)
    np.testing.assert_allclose(qt.body_z_inertial(Q), [0.0, 0.0, 1.0], atol=1e-15)


def test_roll_rotation_matrix_by_hand():
    # Rotation by phi about e1: the same pattern as the yaw matrix, R = [[1,0,0],[0,c,s],[0,-s,c]].
    phi = 0.7
    c, s = math.cos(phi), math.sin(phi)
    expected = np.array([[1.0, 0.0, 0.0], [0.0, c, s], [0.0, -s, c]])
    np.testing.assert_allclose(qt.rotation(axis_angle([1, 0, 0], phi)), expected, atol=1e-15)


def test_rotation_is_orthogonal_and_body_z_is_its_third_row():
    Q = random_unit_quaternions(20, 1)
    R = qt.rotation(Q)
    eye = np.broadcast_to(np.eye(3), R.shape)
    np.testing.assert_allclose(R @ np.swapaxes(R, -1, -2), eye, atol=1e-14)
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-14)
    np.testing.assert_allclose(qt.body_z_inertial(Q), R[:, 2, :], atol=1e-15)


def test_product_composes_rotations():
    Q1 = random_unit_quaternions(25, 2)
    Q2 = random_unit_quaternions(25, 3)
    np.testing.assert_allclose(qt.rotation(qt.product(Q1, Q2)), qt.rotation(Q2) @ qt.rotation(Q1), atol=1e-14)


def test_product_by_hand():
    # Q1 = [1,0,0,0] (180 deg about e1), Q2 = [0,1,0,0]: vec = S(q1) q2 = e1 x e2 = e3, scalar = -q1.q2 = 0.
    np.testing.assert_allclose(qt.product([1.0, 0, 0, 0], [0, 1.0, 0, 0]), [0.0, 0.0, 1.0, 0.0])
    # two yaws add: yaw(a) (x) yaw(b) = yaw(a + b)
    np.testing.assert_allclose(qt.product(qt.yaw(0.4), qt.yaw(0.9)), qt.yaw(1.3), atol=1e-15)


def test_inverse():
    Q = random_unit_quaternions(10, 4)
    ident = np.tile([0.0, 0.0, 0.0, 1.0], (10, 1))
    np.testing.assert_allclose(qt.product(Q, qt.inverse(Q)), ident, atol=1e-15)
    np.testing.assert_allclose(qt.product(qt.inverse(Q), Q), ident, atol=1e-15)
    np.testing.assert_allclose(qt.rotation(qt.inverse(Q)), np.swapaxes(qt.rotation(Q), -1, -2), atol=1e-15)


def test_error_quaternion_relative_rotation_and_sign():
    Qd = random_unit_quaternions(40, 5)
    Q = random_unit_quaternions(40, 6)
    Qe = qt.error(Qd, Q)
    assert np.all(Qe[:, 3] >= 0.0)
    raw = qt.product(qt.inverse(Qd), Q)
    assert np.any(raw[:, 3] < 0.0), "the sample must exercise the sign flip"
    np.testing.assert_allclose(qt.rotation(Qe), qt.rotation(Q) @ np.swapaxes(qt.rotation(Qd), -1, -2), atol=1e-14)
    # zero error when Q = Qd, for either sign of Q
    np.testing.assert_allclose(qt.error(Q, -Q), np.tile([0.0, 0, 0, 1], (40, 1)), atol=1e-15)


def test_error_by_hand_for_two_yaws():
    # Qd = yaw(0.2), Q = yaw(0.5): the error is yaw(0.3).
    np.testing.assert_allclose(qt.error(qt.yaw(0.2), qt.yaw(0.5)), qt.yaw(0.3), atol=1e-15)


def _same_up_to_sign(a: np.ndarray, b: np.ndarray, atol: float) -> bool:
    return bool(np.allclose(a, b, atol=atol) or np.allclose(a, -b, atol=atol))


def test_from_rotation_round_trip_generic():
    Q = random_unit_quaternions(50, 7)
    back = qt.from_rotation(qt.rotation(Q))
    assert np.all(back[:, 3] >= 0.0)
    for a, b in zip(Q, back):
        assert _same_up_to_sign(a, b, 1e-13)


@pytest.mark.parametrize(
    "axis",
    [[1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 1, 0], [1, -2, 3], [0.3, 0.0, -0.95]],
)
@pytest.mark.parametrize("angle", [math.pi, math.pi - 1e-7, math.pi - 1e-3, 3.0, 2.5])
def test_from_rotation_near_half_turn_shepperd_branch(axis, angle):
    # trace R = 1 + 2 cos(angle) <= 0 for angle >= 2 pi / 3: the Shepperd branch is taken.
    Q = axis_angle(axis, angle)
    R = qt.rotation(Q)
    assert np.trace(R) <= 0.0
    back = qt.from_rotation(R)
    assert abs(np.linalg.norm(back) - 1.0) < 1e-14
    assert back[3] >= 0.0
    assert _same_up_to_sign(back, Q, 1e-12)
    np.testing.assert_allclose(qt.rotation(back), R, atol=1e-14)


def test_from_rotation_keeps_batch_shape():
    Q = random_unit_quaternions(6, 8).reshape(2, 3, 4)
    assert qt.from_rotation(qt.rotation(Q)).shape == (2, 3, 4)


def test_kinematics_matrix_identities():
    Q = random_unit_quaternions(30, 9)
    E = qt.kinematics_matrix(Q)
    Et = np.swapaxes(E, -1, -2)
    np.testing.assert_allclose(Et @ E, np.broadcast_to(np.eye(3), (30, 3, 3)), atol=1e-15)
    np.testing.assert_allclose((Et @ Q[:, :, None])[:, :, 0], np.zeros((30, 3)), atol=1e-15)


def test_derivative_is_half_E_w_and_inverts_to_w():
    rng = np.random.default_rng(10)
    Q = random_unit_quaternions(15, 11)
    w = rng.normal(size=(15, 3))
    Qdot = qt.derivative(Q, w)
    np.testing.assert_allclose(Qdot, 0.5 * (qt.kinematics_matrix(Q) @ w[:, :, None])[:, :, 0], atol=1e-15)
    # w = 2 E(Q)^T Q_dot (eq. 51)
    back = 2.0 * (np.swapaxes(qt.kinematics_matrix(Q), -1, -2) @ Qdot[:, :, None])[:, :, 0]
    np.testing.assert_allclose(back, w, atol=1e-14)
    # |Q| is preserved: Q . Q_dot = 0
    np.testing.assert_allclose(np.sum(Q * Qdot, axis=1), 0.0, atol=1e-15)


def test_rotation_rate_by_finite_differences():
    """R_dot = -S(w) R along Q_dot = 1/2 E(Q) w (central differences, O(eps^2))."""
    rng = np.random.default_rng(12)
    for Q, w in zip(random_unit_quaternions(8, 13), rng.normal(size=(8, 3))):
        Qdot = qt.derivative(Q, w)
        eps = 1e-5
        Rdot = (qt.rotation(Q + eps * Qdot) - qt.rotation(Q - eps * Qdot)) / (2.0 * eps)
        np.testing.assert_allclose(Rdot, -qt.skew(w) @ qt.rotation(Q), atol=1e-9)


def test_normalize():
    Q = np.array([[0.0, 0.0, 3.0, 4.0], [1.0, 1.0, 1.0, 1.0]])
    np.testing.assert_allclose(qt.normalize(Q), [[0.0, 0.0, 0.6, 0.8], [0.5, 0.5, 0.5, 0.5]])
