"""Trajectory: validation, relative poses and composition, interpolation on the manifold, path length."""
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from hybrid_vio.conventions import make_transform, so3_exp
from hybrid_vio.errors import HybridVioError
from hybrid_vio.trajectory import Trajectory


def circle(n=50, radius=10.0, yaw_rate=0.1):
    t = np.arange(n, dtype=float)
    yaw = yaw_rate * t
    R = so3_exp(np.stack([np.zeros(n), np.zeros(n), yaw], axis=1))
    p = np.stack([radius * np.sin(yaw), radius * (1 - np.cos(yaw)), np.zeros(n)], axis=1)
    return Trajectory(t, make_transform(R, p))


def test_relative_then_compose_is_identity():
    traj = circle()
    back = Trajectory.from_relative(traj.t_s, traj.relative(), traj.poses[0])
    np.testing.assert_allclose(back.poses, traj.poses, atol=1e-12)


def test_relative_pose_of_a_circle_is_constant():
    rel = circle(yaw_rate=0.1, radius=10.0).relative()
    chord = 2 * 10.0 * np.sin(0.05)
    np.testing.assert_allclose(np.linalg.norm(rel[:, :3, 3], axis=1), chord, rtol=1e-12)
    np.testing.assert_allclose(Rotation.from_matrix(rel[:, :3, :3]).magnitude(), 0.1, rtol=1e-12)


def test_path_length_of_a_circle():
    traj = circle(n=11, radius=10.0, yaw_rate=0.1)
    np.testing.assert_allclose(traj.path_length()[-1], 10 * 2 * 10.0 * np.sin(0.05), rtol=1e-12)


def test_interpolation_rotates_on_the_manifold():
    R0, R1 = np.eye(3), so3_exp(np.array([0.0, 0.0, 2.0]))  # 2 rad: a component-wise average would not be a rotation
    traj = Trajectory([0.0, 1.0], make_transform(np.stack([R0, R1]), np.array([[0, 0, 0], [2.0, 4.0, 6.0]])))
    mid = traj.interpolate(np.array([0.25]))
    np.testing.assert_allclose(mid.poses[0, :3, :3], so3_exp(np.array([0.0, 0.0, 0.5])), atol=1e-12)
    np.testing.assert_allclose(mid.positions[0], [0.5, 1.0, 1.5])
    with pytest.raises(HybridVioError, match="outside"):
        traj.interpolate(np.array([1.5]))


def test_with_frame_and_transformed():
    traj = circle(n=5)
    T = make_transform(so3_exp(np.array([0.1, 0.2, 0.3])), [1.0, 2.0, 3.0])
    np.testing.assert_allclose(traj.with_frame(T).poses, traj.poses @ T)
    np.testing.assert_allclose(traj.transformed(T).poses, T @ traj.poses)
    # relative motion is invariant to a change of world frame
    np.testing.assert_allclose(traj.transformed(T).relative(), traj.relative(), atol=1e-12)


@pytest.mark.parametrize("mutate,message", [
    (lambda t, P: (t[::-1].copy(), P), "does not increase"),
    (lambda t, P: (np.where(np.arange(len(t)) == 2, np.nan, t), P), "not finite"),
    (lambda t, P: (t, P[:-1]), "shape"),
    (lambda t, P: (t, P * np.array([1, 1, 1, 1])[None, :, None] * 1.1), "not a rotation|last row"),
])
def test_validation_names_the_problem(mutate, message):
    traj = circle(n=5)
    t, P = mutate(traj.t_s.copy(), traj.poses.copy())
    with pytest.raises(HybridVioError, match=message):
        Trajectory(t, P)


def test_not_a_rotation_names_the_frame():
    P = circle(n=5).poses.copy()
    P[3, :3, :3] *= 1.01
    with pytest.raises(HybridVioError, match="frame 3"):
        Trajectory(np.arange(5.0), P)


def test_nonfinite_pose_names_the_frame():
    P = circle(n=5).poses.copy()
    P[2, 0, 3] = np.inf
    with pytest.raises(HybridVioError, match="frame 2"):
        Trajectory(np.arange(5.0), P)


def test_arrays_are_read_only():
    traj = circle(n=3)
    with pytest.raises(ValueError):
        traj.poses[0, 0, 3] = 1.0
