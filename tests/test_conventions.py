"""Round trips and second-library checks of every convention conversion in hybrid_vio/conventions.py."""
import gtsam
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from hybrid_vio import conventions as cv

RNG = np.random.default_rng(7)


def random_pose6(n):
    psi = RNG.uniform([-1.2, -np.pi, -np.pi], [1.2, np.pi, np.pi], size=(n, 3))  # rx away from the +-90 deg lock
    return np.concatenate([RNG.normal(0, 5, (n, 3)), psi], axis=1)


def test_euler_convention_is_ry_rx_rz_by_elementary_rotations():
    rx, ry, rz = 0.3, -0.7, 1.1
    Rx = Rotation.from_rotvec([rx, 0, 0]).as_matrix()
    Ry = Rotation.from_rotvec([0, ry, 0]).as_matrix()
    Rz = Rotation.from_rotvec([0, 0, rz]).as_matrix()
    np.testing.assert_allclose(cv.euler_to_matrix(np.array([rx, ry, rz])), Ry @ Rx @ Rz, atol=1e-14)


def test_euler_round_trip():
    psi = random_pose6(500)[:, 3:]
    np.testing.assert_allclose(cv.matrix_to_euler(cv.euler_to_matrix(psi)), psi, atol=1e-10)


def test_pose6_round_trip_and_translation_first():
    p = random_pose6(200)
    T = cv.pose6_to_matrix(p)
    np.testing.assert_allclose(T[:, :3, 3], p[:, :3])
    np.testing.assert_allclose(cv.matrix_to_pose6(T), p, atol=1e-10)


def test_quaternion_orders_against_scipy_and_each_other():
    R = Rotation.random(100, random_state=3).as_matrix()
    q_xyzw = cv.matrix_to_quat_xyzw(R)
    q_scipy = Rotation.from_matrix(R).as_quat()
    np.testing.assert_allclose(np.abs(np.sum(q_xyzw * q_scipy, axis=1)), 1.0, atol=1e-12)  # same up to sign
    np.testing.assert_allclose(cv.quat_xyzw_to_matrix(q_xyzw), R, atol=1e-12)
    q_wxyz = cv.quat_xyzw_to_wxyz(q_xyzw)
    np.testing.assert_allclose(q_wxyz[:, 0], q_xyzw[:, 3])
    np.testing.assert_allclose(cv.quat_wxyz_to_xyzw(q_wxyz), q_xyzw)
    for q, Rk in zip(q_wxyz[:5], R[:5]):  # gtsam's Rot3.Quaternion takes w, x, y, z
        np.testing.assert_allclose(gtsam.Rot3.Quaternion(*q).matrix(), Rk, atol=1e-12)


def test_se3_exp_log_adjoint_match_gtsam():
    for _ in range(20):
        xi = np.concatenate([RNG.normal(0, 1.0, 3), RNG.normal(0, 3.0, 3)])
        T = cv.se3_exp(xi)
        np.testing.assert_allclose(T, gtsam.Pose3.Expmap(xi).matrix(), atol=1e-10)
        np.testing.assert_allclose(cv.se3_log(T), gtsam.Pose3.Logmap(gtsam.Pose3(T)), atol=1e-9)
        np.testing.assert_allclose(cv.adjoint(T), gtsam.Pose3(T).AdjointMap(), atol=1e-10)


def test_tangent_order_matches_gtsam_pose3():
    # A pure translation along x must be the 4th component of GTSAM's tangent ([rotation, translation]).
    xi_pose6_order = np.array([1.0, 0, 0, 0, 0, 0])  # [t, r]
    xi_gtsam = cv.trans_rot_to_rot_trans(xi_pose6_order)
    np.testing.assert_allclose(gtsam.Pose3.Expmap(xi_gtsam).translation(), [1.0, 0, 0])
    np.testing.assert_allclose(cv.rot_trans_to_trans_rot(xi_gtsam), xi_pose6_order)
    cov = np.diag([1.0, 2, 3, 4, 5, 6])
    np.testing.assert_allclose(np.diag(cv.trans_rot_to_rot_trans(cov)), [4, 5, 6, 1, 2, 3])
    np.testing.assert_allclose(cv.rot_trans_to_trans_rot(cv.trans_rot_to_rot_trans(cov)), cov)


def test_euler_right_jacobian_against_finite_differences():
    for psi in RNG.uniform([-1.2, -np.pi, -np.pi], [1.2, np.pi, np.pi], size=(10, 3)):
        R0 = cv.euler_to_matrix(psi)
        numeric = np.stack([(cv.so3_log(R0.T @ cv.euler_to_matrix(psi + h)) -
                             cv.so3_log(R0.T @ cv.euler_to_matrix(psi - h))) / 2e-6
                            for h in np.eye(3) * 1e-6], axis=1)
        np.testing.assert_allclose(cv.euler_right_jacobian(psi), numeric, atol=1e-8)


def _se3_log_many(T: np.ndarray) -> np.ndarray:
    """SE(3) logs (K, 6), [rotation, translation], of K transforms (K, 4, 4) with nonzero rotations: scipy's rotation
    vector and the closed-form inverse of the left Jacobian (an implementation independent of conventions')."""
    w = Rotation.from_matrix(T[:, :3, :3]).as_rotvec()
    theta = np.linalg.norm(w, axis=1)[:, None, None]
    W = np.zeros((len(w), 3, 3))
    W[:, 0, 1], W[:, 0, 2], W[:, 1, 2] = -w[:, 2], w[:, 1], -w[:, 0]
    W -= np.swapaxes(W, 1, 2)
    c = (1.0 - theta * np.sin(theta) / (2.0 * (1.0 - np.cos(theta)))) / theta ** 2
    V_inv = np.eye(3) - 0.5 * W + c * W @ W
    return np.concatenate([w, np.einsum("kij,kj->ki", V_inv, T[:, :3, 3])], axis=1)


def test_pose6_covariance_to_tangent_by_monte_carlo():
    pose6 = np.array([1.0, -0.2, 3.0, 0.05, 0.4, -0.1])
    sigma = np.array([0.02, 0.01, 0.05, 0.01, 0.02, 0.005])
    cov6 = np.diag(sigma ** 2)
    predicted = cv.pose6_cov_to_tangent_cov(pose6, cov6)
    T_inv = np.linalg.inv(cv.pose6_to_matrix(pose6))
    samples = pose6 + RNG.normal(size=(20000, 6)) * sigma
    xi = _se3_log_many(T_inv @ cv.pose6_to_matrix(samples))
    for k in range(5):  # the batch log is the one of conventions (and of gtsam.Pose3.Logmap)
        np.testing.assert_allclose(xi[k], cv.se3_log(T_inv @ cv.pose6_to_matrix(samples[k])), atol=1e-10)
    np.testing.assert_allclose(np.cov(xi.T), predicted, atol=3e-5 * 0.05 + 0.03 * np.abs(predicted).max())


def test_pose6_to_tangent_jacobian_against_finite_differences_of_gtsams_logmap():
    """Column k of J is the GTSAM tangent [rot, trans] of T(p)^-1 T(p + h e_k) / h, e_k in pose 6-vector order."""
    for pose6 in RNG.uniform([-3, -3, -3, -1.2, -np.pi, -np.pi], [3, 3, 3, 1.2, np.pi, np.pi], size=(5, 6)):
        T_inv = gtsam.Pose3(cv.pose6_to_matrix(pose6)).inverse()
        numeric = np.stack([(gtsam.Pose3.Logmap(T_inv.compose(gtsam.Pose3(cv.pose6_to_matrix(pose6 + h)))) -
                             gtsam.Pose3.Logmap(T_inv.compose(gtsam.Pose3(cv.pose6_to_matrix(pose6 - h))))) / 2e-6
                            for h in np.eye(6) * 1e-6], axis=1)
        np.testing.assert_allclose(cv.pose6_to_tangent_jacobian(pose6), numeric, atol=1e-7)


@pytest.mark.parametrize("shape", [(), (4,), (2, 3)])
def test_batched_shapes(shape):
    psi = RNG.uniform(-1, 1, shape + (3,))
    assert cv.euler_to_matrix(psi).shape == shape + (3, 3)
    assert cv.matrix_to_euler(cv.euler_to_matrix(psi)).shape == shape + (3,)
    T = cv.pose6_to_matrix(RNG.uniform(-1, 1, shape + (6,)))
    np.testing.assert_allclose(cv.se3_inverse(T) @ T, np.broadcast_to(np.eye(4), shape + (4, 4)), atol=1e-12)
