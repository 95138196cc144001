"""The quaternion laws (components/quaternion.py): hand-computed matrices, identities, finite differences.

R(Q) is built from the law ``rotate`` on the basis vectors (tests/helpers/laws.py), so every matrix
identity below checks the laws themselves.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from helpers.laws import arr, axis_angle, rotation_back_matrix, rotation_matrix, skew, tup, unit_quaternions

from quadfleet.components import quaternion as qt

IDENTITY = (0.0, 0.0, 0.0, 1.0)


def product(a, b) -> np.ndarray:
    return arr(qt.quat_product(tup(a), tup(b)))


def inverse(Q) -> np.ndarray:
    return arr(qt.quat_inverse(tup(Q)))


def error(Qd, Q) -> np.ndarray:
    return arr(qt.quat_error(tup(Qd), tup(Q)))


def rate(Q, w) -> np.ndarray:
    return arr(qt.quat_rate(tup(Q), tup(w)))


def same_up_to_sign(a, b, atol: float) -> bool:
    return bool(np.allclose(a, b, rtol=0, atol=atol) or np.allclose(a, -b, rtol=0, atol=atol))


# --- R(Q) by hand -------------------------------------------------------------------------------------
@pytest.mark.parametrize("psi", [0.0, 0.3, -1.2, 2.0 * math.atan2(0.6, 0.8), math.pi])
def test_yaw_rotation_matrix_by_hand(psi):
    c, s = math.cos(psi), math.sin(psi)
    np.testing.assert_allclose(qt.yaw(psi), [0.0, 0.0, math.sin(psi / 2), math.cos(psi / 2)], rtol=0, atol=0)
    want = np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]])  # inertial -> body
    np.testing.assert_allclose(rotation_matrix(qt.yaw(psi)), want, rtol=0, atol=1e-15)


def test_roll_and_pitch_rotation_matrices_by_hand():
    phi, theta = 0.7, -0.4
    c, s = math.cos(phi), math.sin(phi)
    want = np.array([[1.0, 0.0, 0.0], [0.0, c, s], [0.0, -s, c]])
    np.testing.assert_allclose(rotation_matrix(axis_angle([1, 0, 0], phi)), want, rtol=0, atol=1e-15)
    c, s = math.cos(theta), math.sin(theta)
    want = np.array([[c, 0.0, -s], [0.0, 1.0, 0.0], [s, 0.0, c]])
    np.testing.assert_allclose(rotation_matrix(axis_angle([0, 1, 0], theta)), want, rtol=0, atol=1e-15)


def test_paper_initial_attitude_is_a_level_yaw_of_73_74_degrees():
    Q = (0.0, 0.0, 0.6, 0.8)
    psi = 2.0 * math.atan2(0.6, 0.8)
    assert math.degrees(psi) == pytest.approx(73.7397952917, abs=1e-9)
    np.testing.assert_allclose(rotation_matrix(Q), rotation_matrix(qt.yaw(psi)), rtol=0, atol=1e-15)
    np.testing.assert_allclose(arr(qt.body_z(Q)), [0.0, 0.0, 1.0], rtol=0, atol=1e-15)


def test_rotation_is_orthogonal_with_unit_determinant():
    for Q in unit_quaternions(20, 1):
        R = rotation_matrix(Q)
        np.testing.assert_allclose(R @ R.T, np.eye(3), rtol=0, atol=1e-14)
        assert np.linalg.det(R) == pytest.approx(1.0, abs=1e-14)


def test_rotate_by_hand():
    # a quarter turn about e3: R = [[0, 1, 0], [-1, 0, 0], [0, 0, 1]], so R e1 = -e2 and R^T e1 = e2
    Q = axis_angle([0, 0, 1], math.pi / 2)
    np.testing.assert_allclose(arr(qt.rotate(tup(Q), (1.0, 0.0, 0.0))), [0.0, -1.0, 0.0], rtol=0, atol=1e-15)
    np.testing.assert_allclose(arr(qt.rotate_back(tup(Q), (1.0, 0.0, 0.0))), [0.0, 1.0, 0.0], rtol=0, atol=1e-15)
    np.testing.assert_allclose(arr(qt.rotate(tup(Q), (2.0, 3.0, 4.0))), [3.0, -2.0, 4.0], rtol=0, atol=1e-15)


def test_rotate_back_is_the_transpose():
    rng = np.random.default_rng(2)
    for Q in unit_quaternions(20, 3):
        R = rotation_matrix(Q)
        np.testing.assert_allclose(rotation_back_matrix(Q), R.T, rtol=0, atol=1e-15)
        v = tup(rng.normal(size=3))
        np.testing.assert_allclose(arr(qt.rotate_back(tup(Q), qt.rotate(tup(Q), v))), v, rtol=0, atol=1e-14)


def test_body_z_is_the_body_axis_b3_in_inertial_coordinates():
    for Q in unit_quaternions(20, 4):
        R = rotation_matrix(Q)
        np.testing.assert_allclose(arr(qt.body_z(tup(Q))), R.T @ [0.0, 0.0, 1.0], rtol=0, atol=1e-15)
        np.testing.assert_allclose(arr(qt.body_z(tup(Q))), arr(qt.rotate_back(tup(Q), (0.0, 0.0, 1.0))), atol=1e-15)
    # a roll phi about b1 tilts b3 to [0, -sin phi, cos phi]
    phi = math.radians(30.0)
    np.testing.assert_allclose(
        arr(qt.body_z(tup(axis_angle([1, 0, 0], phi)))), [0.0, -math.sin(phi), math.cos(phi)], atol=1e-15
    )


# --- product, inverse, error -------------------------------------------------------------------------
def test_product_composes_rotations():
    for Q1, Q2 in zip(unit_quaternions(25, 5), unit_quaternions(25, 6)):
        R12 = rotation_matrix(product(Q1, Q2))
        np.testing.assert_allclose(R12, rotation_matrix(Q2) @ rotation_matrix(Q1), rtol=0, atol=1e-14)


def test_product_by_hand():
    # [1,0,0,0] (x) [0,1,0,0]: vector eta1 q2 + eta2 q1 + q1 x q2 = e1 x e2 = e3, scalar -q1.q2 = 0
    np.testing.assert_allclose(product([1.0, 0, 0, 0], [0, 1.0, 0, 0]), [0.0, 0.0, 1.0, 0.0], atol=0)
    a, b = [0.1, -0.2, 0.3, 0.9], [0.4, 0.5, -0.6, 0.2]
    # vector: 0.9 [0.4, 0.5, -0.6] + 0.2 [0.1, -0.2, 0.3] + [0.1, -0.2, 0.3] x [0.4, 0.5, -0.6]
    cross = [(-0.2) * (-0.6) - 0.3 * 0.5, 0.3 * 0.4 - 0.1 * (-0.6), 0.1 * 0.5 - (-0.2) * 0.4]
    vec = [0.9 * bi + 0.2 * ai + ci for ai, bi, ci in zip(a[:3], b[:3], cross)]
    scalar = 0.9 * 0.2 - (0.1 * 0.4 - 0.2 * 0.5 - 0.3 * 0.6)
    np.testing.assert_allclose(product(a, b), [*vec, scalar], rtol=1e-15, atol=1e-16)
    # two yaws add, and the identity is neutral
    np.testing.assert_allclose(product(qt.yaw(0.4), qt.yaw(0.9)), qt.yaw(1.3), rtol=0, atol=1e-15)
    np.testing.assert_array_equal(product(IDENTITY, b), b)


def test_inverse():
    for Q in unit_quaternions(10, 7):
        np.testing.assert_array_equal(inverse(Q), [-Q[0], -Q[1], -Q[2], Q[3]])
        np.testing.assert_allclose(product(Q, inverse(Q)), IDENTITY, rtol=0, atol=1e-15)
        np.testing.assert_allclose(product(inverse(Q), Q), IDENTITY, rtol=0, atol=1e-15)
        np.testing.assert_allclose(rotation_matrix(inverse(Q)), rotation_matrix(Q).T, rtol=0, atol=1e-15)


def test_error_quaternion_sign_and_relative_rotation():
    raw_negative = 0
    for Qd, Q in zip(unit_quaternions(40, 8), unit_quaternions(40, 9)):
        Qe = error(Qd, Q)
        assert Qe[3] >= 0.0
        raw = product(inverse(Qd), Q)
        raw_negative += raw[3] < 0.0
        np.testing.assert_allclose(Qe, np.copysign(1.0, raw[3]) * raw, rtol=0, atol=0)
        # the rotation from the desired to the actual body frame
        want = rotation_matrix(Q) @ rotation_matrix(Qd).T
        np.testing.assert_allclose(rotation_matrix(Qe), want, rtol=0, atol=1e-14)
        # zero error for Q = Qd, whichever sign Q has
        np.testing.assert_allclose(error(Q, -Q), IDENTITY, rtol=0, atol=1e-15)
        np.testing.assert_allclose(error(Q, Q), IDENTITY, rtol=0, atol=1e-15)
    assert raw_negative > 5, "the sample must exercise the sign flip"


def test_error_by_hand_for_two_yaws():
    np.testing.assert_allclose(error(qt.yaw(0.2), qt.yaw(0.5)), qt.yaw(0.3), rtol=0, atol=1e-15)
    # beyond a half turn the shortest rotation is the other way round: yaw(2.5 - 2 pi)
    np.testing.assert_allclose(error(qt.yaw(-1.5), qt.yaw(2.0)), -qt.yaw(3.5), rtol=0, atol=1e-15)
    assert error(qt.yaw(-1.5), qt.yaw(2.0))[3] > 0.0


# --- kinematics (eq. 2) ------------------------------------------------------------------------------
def test_quat_rate_is_half_E_w_by_hand():
    rng = np.random.default_rng(10)
    for Q, w in zip(unit_quaternions(15, 11), rng.normal(size=(15, 3))):
        E = np.vstack([Q[3] * np.eye(3) + skew(Q[:3]), -Q[:3]])  # E(Q) = [eta I + S(q); -q^T]
        np.testing.assert_allclose(rate(Q, w), 0.5 * E @ w, rtol=0, atol=1e-15)
        assert abs(np.dot(Q, rate(Q, w))) < 1e-15  # |Q| is preserved


def test_quat_rate_gives_the_rotation_rate_by_finite_differences():
    """R_dot = -S(w) R along Q_dot = 1/2 E(Q) w (central differences of R built from ``rotate``)."""
    rng = np.random.default_rng(12)
    eps = 1e-5
    for Q, w in zip(unit_quaternions(8, 13), rng.normal(size=(8, 3))):
        Q_dot = rate(Q, w)
        R_dot = (rotation_matrix(Q + eps * Q_dot) - rotation_matrix(Q - eps * Q_dot)) / (2.0 * eps)
        np.testing.assert_allclose(R_dot, -skew(w) @ rotation_matrix(Q), rtol=0, atol=1e-9)


def test_body_rate_inverts_quat_rate():
    rng = np.random.default_rng(14)
    for Q, w in zip(unit_quaternions(15, 15), rng.normal(size=(15, 3)) * 3.0):
        Q_dot = rate(Q, w)
        np.testing.assert_allclose(arr(qt.body_rate(tup(Q), tup(Q_dot))), w, rtol=0, atol=1e-14)
        # a path with a changing norm: the radial part of Q_dot (along Q) carries no rotation
        np.testing.assert_allclose(arr(qt.body_rate(tup(Q), tup(Q_dot + 0.7 * Q))), w, rtol=0, atol=1e-14)
        # a non-unit quaternion: Q(t) = s Q_u(t) has Q_dot = s Q_u_dot and the same body rate
        s = 1.7
        np.testing.assert_allclose(arr(qt.body_rate(tup(s * Q), tup(s * Q_dot))), w, rtol=0, atol=1e-14)


def test_body_rate_of_a_yaw_path_by_hand():
    # Q(t) = yaw(psi(t)): Q_dot = psi_dot [0, 0, cos/2, -sin/2], w = [0, 0, psi_dot]
    psi, psi_dot = 0.8, -1.3
    Q_dot = psi_dot * np.array([0.0, 0.0, 0.5 * math.cos(psi / 2), -0.5 * math.sin(psi / 2)])
    np.testing.assert_allclose(arr(qt.body_rate(tup(qt.yaw(psi)), tup(Q_dot))), [0, 0, psi_dot], atol=1e-15)


def test_quat_normalized():
    np.testing.assert_allclose(arr(qt.quat_normalized((0.0, 0.0, 3.0, 4.0))), [0.0, 0.0, 0.6, 0.8], atol=1e-16)
    np.testing.assert_allclose(arr(qt.quat_normalized((1.0, 1.0, 1.0, 1.0))), [0.5] * 4, atol=1e-16)


# --- from_rotation, yaw, array helpers --------------------------------------------------------------
def test_from_rotation_round_trip_generic():
    for Q in unit_quaternions(50, 16):
        back = qt.from_rotation(rotation_matrix(Q))
        assert back[3] >= 0.0
        assert same_up_to_sign(back, Q, 1e-13)


@pytest.mark.parametrize("axis", [[1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 1, 0], [1, -2, 3], [0.3, 0.0, -0.95]])
@pytest.mark.parametrize("angle", [math.pi, math.pi - 1e-7, math.pi - 1e-3, 3.0, 2.5])
def test_from_rotation_near_a_half_turn(axis, angle):
    """trace R = 1 + 2 cos(angle) <= 0 for angle >= 2 pi / 3: Shepperd's branch on the largest diagonal."""
    Q = axis_angle(axis, angle)
    R = rotation_matrix(Q)
    assert np.trace(R) <= 0.0
    back = qt.from_rotation(R)
    assert abs(np.linalg.norm(back) - 1.0) < 1e-14
    assert back[3] >= 0.0
    assert same_up_to_sign(back, Q, 1e-12)
    np.testing.assert_allclose(rotation_matrix(back), R, rtol=0, atol=1e-14)


def test_from_rotation_keeps_the_batch_shape():
    Q = unit_quaternions(6, 17)
    R = np.stack([rotation_matrix(q) for q in Q]).reshape(2, 3, 3, 3)
    back = qt.from_rotation(R)
    assert back.shape == (2, 3, 4)
    for a, b in zip(back.reshape(-1, 4), Q):
        assert same_up_to_sign(a, b, 1e-13)


def test_columns_and_stacked_are_inverse():
    Q = unit_quaternions(5, 18)
    cols = qt.columns(Q)
    assert len(cols) == 4 and all(c.shape == (5,) for c in cols)
    np.testing.assert_array_equal(qt.stacked(cols), Q)
