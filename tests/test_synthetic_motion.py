"""Continuous-time motion: derivatives against finite differences, car kinematics, determinism, fits of real truth."""
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from hybrid_vio.formats import read_kitti_poses
from hybrid_vio.synthetic.config import MotionConfig
from hybrid_vio.synthetic.motion import car_motion, free_motion, trajectory_motion


def _finite_difference_checks(m, t):
    h = 1e-4
    v_fd = (m.position(t + h) - m.position(t - h)) / (2 * h)
    a_fd = (m.velocity(t + h) - m.velocity(t - h)) / (2 * h)
    assert np.allclose(m.velocity(t), v_fd, atol=1e-5)
    assert np.allclose(m.acceleration(t), a_fd, atol=1e-3)
    # body angular velocity: R^T dR/dt = [w]x
    dR = (m.rotation(t + h) - m.rotation(t - h)) / (2 * h)
    W = np.einsum("nji,njk->nik", m.rotation(t), dR)
    w_fd = np.stack([W[:, 2, 1], W[:, 0, 2], W[:, 1, 0]], axis=1)
    assert np.allclose(m.angular_velocity(t), w_fd, atol=1e-5)


@pytest.mark.parametrize("seed", [0, 1])
def test_car_motion_derivatives_match_finite_differences(seed):
    m = car_motion(30.0, MotionConfig(), np.random.default_rng(seed))
    _finite_difference_checks(m, np.linspace(0.013, 29.9, 300))


def test_free_motion_derivatives_match_finite_differences():
    m = free_motion(20.0, MotionConfig(kind="free", max_speed_m_s=2.0), np.random.default_rng(4))
    _finite_difference_checks(m, np.linspace(0.013, 19.9, 300))


@pytest.mark.parametrize("seed", range(4))
def test_car_motion_is_non_holonomic_and_within_kitti_like_limits(seed):
    cfg = MotionConfig(stop_probability=0.3)
    m = car_motion(120.0, cfg, np.random.default_rng(seed), body_height_m=0.9)
    t = np.arange(0.0, 120.0, 0.01)
    R = m.rotation(t)
    v_body = np.einsum("nji,nj->ni", R, m.velocity(t))
    speed = np.linalg.norm(m.velocity(t), axis=1)
    # the body moves along its own x axis: no side slip, no vertical motion (up to the roll / pitch of the body)
    assert np.all(np.abs(v_body[:, 1]) <= 0.01 * speed + 1e-3)
    assert np.all(np.abs(m.position(t)[:, 2] - 0.9) < 1e-6)
    assert speed.max() <= cfg.max_speed_m_s * 1.01 and v_body[:, 0].min() > -1e-3  # never reverses
    yaw_rate = m.angular_velocity(t)[:, 2]
    assert np.abs(yaw_rate).max() < 0.9  # rad/s (KITTI turns peak at about 0.5)
    lateral = np.abs(speed * yaw_rate)
    assert lateral.max() < cfg.max_lateral_accel_m_s2 * 1.15
    assert np.abs(np.gradient(speed, t)).max() < cfg.max_long_accel_m_s2 * 1.15
    # it stops, and does not turn while stopped
    stopped = speed < 0.01
    assert stopped.mean() > 0.02
    assert np.abs(yaw_rate[stopped]).max() < 0.01
    # it turns: the heading changes by more than 60 deg over the sequence
    yaw = np.unwrap(Rotation.from_matrix(R).as_euler("ZYX")[:, 0])
    assert np.ptp(yaw) > np.deg2rad(60)


def test_motion_generators_are_deterministic_per_seed():
    for make, cfg in ((car_motion, MotionConfig()), (free_motion, MotionConfig(kind="free", max_speed_m_s=1.5))):
        a, b, c = (make(20.0, cfg, np.random.default_rng(s)) for s in (7, 7, 8))
        t = np.linspace(0, 20, 50)
        assert np.array_equal(a.pose(t), b.pose(t))
        assert not np.allclose(a.pose(t), c.pose(t))


def test_free_motion_stays_within_its_height_range_and_speed():
    cfg = MotionConfig(kind="free", max_speed_m_s=1.5, free_height_m=(1.0, 2.5))
    m = free_motion(60.0, cfg, np.random.default_rng(2))
    t = np.arange(0.0, 60.0, 0.05)
    z = m.position(t)[:, 2]
    assert z.min() > 0.8 and z.max() < 2.7  # the spline may overshoot its knots a little
    assert np.linalg.norm(m.velocity(t), axis=1).max() < 1.5 * cfg.max_speed_m_s
    assert np.abs(m.angular_velocity(t)).max() > 0.05  # it rotates about all axes
    assert np.all(np.abs(m.angular_velocity(t)).max(axis=0) > 0.05)


def test_trajectory_motion_passes_through_real_kitti_truth(kitti_dir):
    poses = read_kitti_poses(kitti_dir / "poses" / "07.txt")[:300]
    t = np.arange(len(poses)) * 0.1
    m = trajectory_motion(t, poses)
    assert np.allclose(m.pose(t), poses, atol=1e-9)
    # velocity agrees with central differences of the truth; the speed is KITTI-like
    v_fd = (poses[2:, :3, 3] - poses[:-2, :3, 3]) / 0.2
    assert np.abs(m.velocity(t[1:-1]) - v_fd).max() < 0.3
    _finite_difference_checks(m, np.linspace(0.05, t[-1] - 0.05, 200))
