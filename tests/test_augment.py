"""Training augmentations (hybrid_vio.augment) on a known window: a car drive from the synthetic motion model with its
noise-free IMU, in the network's input form. Time reversal must stay physics: integrating the reversed IMU from the
reversed start state gives the reversed relative poses, as integrating the original IMU gives the original ones."""
from __future__ import annotations

import numpy as np
import pytest

from hybrid_vio.augment import PhotometricRanges, photometric, reverse_window
from hybrid_vio.conventions import matrix_to_pose6, pose6_to_matrix, se3_inverse, so3_exp, so3_log
from hybrid_vio.synthetic.config import MotionConfig
from hybrid_vio.synthetic.generate import kitti_extrinsic
from hybrid_vio.synthetic.imu_sim import simulate_imu
from hybrid_vio.synthetic.motion import car_motion
from hybrid_vio.windows import imu_for_pair

G_WORLD = np.array([0.0, 0.0, -9.80665])
T_CAM_IMU = kitti_extrinsic("kitti_2011_09_30")
N_IMU, S, FRAME_DT = 11, 4, 0.1


@pytest.fixture(scope="module")
def drive():
    """A turning, accelerating car (seed 3), its IMU at 1 kHz, and a window of S pairs starting at 4.0 s."""
    motion = car_motion(10.0, MotionConfig(stop_probability=0.0), np.random.default_rng(3))
    t_imu = np.arange(0.0, 9.0, 0.001)
    sim = simulate_imu(motion, t_imu, G_WORLD, None)
    from hybrid_vio.sequence import ImuSamples
    imu_samples = ImuSamples(t_imu, sim.gyro_rad_s, sim.accel_m_s2)
    t = 4.0 + FRAME_DT * np.arange(S + 1)
    imu = np.stack([imu_for_pair(imu_samples, t[k], t[k + 1], N_IMU) for k in range(S)]).astype(np.float32)
    T_world_cam = motion.pose(t) @ se3_inverse(T_CAM_IMU)
    targets = matrix_to_pose6(se3_inverse(T_world_cam[:-1]) @ T_world_cam[1:]).astype(np.float32)
    images = np.random.default_rng(0).random((S + 1, 1, 16, 24)).astype(np.float32)
    return motion, t, images, imu, targets


def _integrate_pair(R0, v0, imu_pair, dt_pair):
    """Trapezoidal strapdown over one pair's n_imu samples: the body's relative pose T_b0_b1 (4, 4) and end state."""
    dt = dt_pair / (len(imu_pair) - 1)
    R, v, p = R0.copy(), v0.copy(), np.zeros(3)
    for j in range(len(imu_pair) - 1):
        a0 = R @ imu_pair[j, :3] + G_WORLD
        R_next = R @ so3_exp(0.5 * (imu_pair[j, 3:] + imu_pair[j + 1, 3:]) * dt)
        a1 = R_next @ imu_pair[j + 1, :3] + G_WORLD
        p = p + v * dt + 0.25 * (a0 + a1) * dt ** 2
        v = v + 0.5 * (a0 + a1) * dt
        R = R_next
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R0.T @ R, R0.T @ p
    return T, R, v


def _window_errors(R0, v0, imu, targets):
    """Per pair: translation (m) and rotation (rad) error of the camera relative pose integrated from the IMU."""
    errors = []
    R, v = R0, v0
    for k in range(len(imu)):
        T_b, R, v = _integrate_pair(R, v, imu[k].astype(float), FRAME_DT)
        T_c = T_CAM_IMU @ T_b @ se3_inverse(T_CAM_IMU)
        E = se3_inverse(pose6_to_matrix(targets[k].astype(float))) @ T_c
        errors.append((np.linalg.norm(E[:3, 3]), np.linalg.norm(so3_log(E[:3, :3]))))
    return np.array(errors)


def test_reversing_twice_gives_the_window_back(drive):
    _, _, images, imu, targets = drive
    twice = reverse_window(*reverse_window(images, imu, targets))
    np.testing.assert_array_equal(twice[0], images)
    np.testing.assert_array_equal(twice[1], imu)
    np.testing.assert_allclose(twice[2], targets, atol=2e-6)  # float32 targets through a float64 inverse


def test_reversed_imu_integrates_to_the_reversed_motion(drive):
    """Forward: the original IMU from the true state at t_0 reproduces the targets. Backward: the reversed IMU from
    the state at t_S with the velocity negated reproduces the reversed targets, as accurately. With the gyro not
    negated (a wrong reversal) the reversed motion is not reproduced."""
    motion, t, images, imu, targets = drive
    forward = _window_errors(motion.rotation([t[0]])[0], motion.velocity([t[0]])[0], imu, targets)
    r_images, r_imu, r_targets = reverse_window(images, imu, targets)
    R_end, v_end = motion.rotation([t[-1]])[0], -motion.velocity([t[-1]])[0]
    backward = _window_errors(R_end, v_end, r_imu, r_targets)
    assert forward[:, 0].max() < 2e-3 and forward[:, 1].max() < 1e-4, forward
    assert backward[:, 0].max() < 2e-3 and backward[:, 1].max() < 1e-4, backward
    wrong = r_imu.copy()
    wrong[..., 3:] *= -1.0
    assert _window_errors(R_end, v_end, wrong, r_targets)[:, 1].max() > 10 * backward[:, 1].max()
    np.testing.assert_array_equal(r_images, images[::-1])
    np.testing.assert_allclose(r_targets[0], matrix_to_pose6(se3_inverse(pose6_to_matrix(targets[-1]))), atol=1e-6)


def test_photometric_changes_only_the_images_and_keeps_their_order_and_range(drive):
    _, _, images, imu, targets = drive
    out = photometric(images, np.random.default_rng(1))
    assert out.shape == images.shape and out.dtype == np.float32
    assert out.min() >= 0.0 and out.max() <= 1.0
    assert not np.allclose(out, images)
    again = photometric(images, np.random.default_rng(1))
    np.testing.assert_array_equal(out, again)  # seeded: resume and DDP see the same window
    # gamma alone (no noise, no blur) is monotonic per pixel and maps 0 and 1 onto themselves
    gamma_only = photometric(images, np.random.default_rng(2), PhotometricRanges(gamma=(0.5, 0.5),
                                                                                  noise_std=(0.0, 0.0),
                                                                                  blur_sigma_px=(0.0, 0.0)))
    np.testing.assert_allclose(gamma_only, images ** 0.5, rtol=1e-6)


def test_training_hooks_apply_with_their_probability_in_config_order(drive):
    from hybrid_vio.augment import Photometric, TimeReversal
    from hybrid_vio.config import from_dict
    from hybrid_vio.train_data import Blinding, Window, window_rng
    from hybrid_vio.training import TrainConfig, augmentations
    _, _, images, imu, targets = drive
    window = Window(images, imu, targets)
    rng = np.random.default_rng(0)
    assert TimeReversal(0.0)(window, rng) is window and Photometric(0.0)(window, rng) is window
    reversed_window = TimeReversal(1.0)(window, window_rng(0, 1, 7, TimeReversal.tag))
    for got, want in zip((reversed_window.images, reversed_window.imu, reversed_window.targets),
                         reverse_window(images, imu, targets)):
        np.testing.assert_array_equal(got, want)
    changed = Photometric(1.0)(window, window_rng(0, 1, 7, Photometric.tag))
    assert changed.imu is window.imu and changed.targets is window.targets
    cfg = from_dict({"model_config": "m.yaml", "train_seqs": ["00"], "reverse_probability": 0.5,
                     "blind_probability": 0.2, "photometric_probability": 0.3}, TrainConfig)
    assert [type(a) for a in augmentations(cfg)] == [TimeReversal, Blinding, Photometric]
    assert len({a.tag for a in augmentations(cfg)}) == 3  # each its own random stream
