"""The estimator on the real EuRoC V1_01 clip: ADIS16448 IMU at 200 Hz, relative-pose measurements made from the
ground truth with seeded noise (0.002 rad, 0.005 m per 20 Hz frame). Truth: the clip's ground truth (poses,
velocities, IMU biases)."""
from __future__ import annotations

from pathlib import Path

import gtsam
import numpy as np
import pytest

from graph.config import EstimatorConfig
from graph.estimator import RelativePose, SlidingWindowEstimator
from graph.imu import ImuBuffer, dead_reckon
from hybrid_vio.config import load_config

REPO = Path(__file__).resolve().parents[1]
SIG_ROT, SIG_TRANS = 0.002, 0.005
MOVING_FROM_S = 1403715285.25  # the clip's moving segment (README)


@pytest.fixture(scope="module")
def clip(euroc_clip_dir):
    from hybrid_vio.datasets.euroc import load_euroc
    return load_euroc(euroc_clip_dir, with_images=False)


@pytest.fixture(scope="module")
def config():
    return load_config(REPO / "configs" / "graph" / "euroc.yaml", EstimatorConfig)


def _noisy(rng, T):
    xi = np.concatenate([rng.normal(0, SIG_ROT, 3), rng.normal(0, SIG_TRANS, 3)])
    return T @ gtsam.Pose3.Expmap(xi).matrix()


def _feed(est, imu, fed, t):
    """Give the estimator the samples up to the first one at or after t; returns the new count fed."""
    upto = min(int(np.searchsorted(imu.t_s, t, side="left")) + 1, len(imu.t_s))
    if upto > fed:
        est.add_imu(imu.t_s[fed:upto], imu.accel_m_s2[fed:upto], imu.gyro_rad_s[fed:upto])
    return max(fed, upto)


def test_euroc_whole_clip_static_start_gap_and_flight(clip, config):
    """Static initialisation on the first 3 s, the standing frames, 7.3 s without images (IMU-only states every
    50 ms), then the flight."""
    imu, t_cam, T_cam_imu = clip.imu, clip.cam_t_s, clip.calib.T_cam_imu
    gt_cam = clip.gt.poses
    gt_body_traj = clip.gt.with_frame(T_cam_imu)
    t_init = t_cam[0] + 3.0
    est = SlidingWindowEstimator(config, np.linalg.inv(T_cam_imu), clip.gravity_world_m_s2, history=True)
    static = imu.t_s <= t_init
    e0 = est.initialize_static(imu.t_s[static], imu.accel_m_s2[static], imu.gyro_rad_s[static])
    fed = int(static.sum())

    # static initialisation against the ground truth: tilt and gyro bias
    R_gt = gt_body_traj.interpolate(np.array([e0.t_s])).poses[0, :3, :3]
    down = np.array([0.0, 0.0, -1.0])
    tilt = np.arccos(np.clip((e0.T_world_body[:3, :3].T @ down) @ (R_gt.T @ down), -1, 1))
    assert np.degrees(tilt) < 1.0
    k_init = int(np.searchsorted(t_cam, t_init))
    np.testing.assert_allclose(e0.bias_acc_gyro[3:], clip.gt_states["gyro_bias_rad_s"][k_init], atol=2e-3)

    # the frame stream: images after t_init, IMU-only frames every 50 ms where there are no images
    gap = int(np.argmax(np.diff(t_cam)))
    fill = np.arange(t_cam[gap] + 0.05, t_cam[gap + 1] - 0.025, 0.05)
    times = np.sort(np.concatenate([t_cam[t_cam > t_init], fill]))
    is_image = np.isin(times, t_cam)
    image_pose = dict(zip(t_cam, gt_cam))
    rng = np.random.default_rng(3)
    cov = np.diag([SIG_ROT ** 2] * 3 + [SIG_TRANS ** 2] * 3)
    prev_image, vo_rel = None, {}
    for k, t in enumerate(times):
        fed = _feed(est, imu, fed, t)
        meas = []
        if is_image[k] and prev_image is not None and t - prev_image < 0.06:
            T = _noisy(rng, np.linalg.inv(image_pose[prev_image]) @ image_pose[t])
            meas.append(RelativePose(prev_image, T, cov))
            vo_rel[t] = T
        if is_image[k]:
            prev_image = t
        est.add_frame(t, meas)
    smoothed = est.finalize()
    online = est.online
    assert len(online) == len(times) + 1 and len(smoothed) == len(online)
    assert est.stats.rebuilds == 0 and est.stats.gated <= 2

    # IMU-only states through the image gap: the position uncertainty grows at every one, and shrinks again
    in_gap = [e for e in online if t_cam[gap] < e.t_s < t_cam[gap + 1]]
    sig = np.array([np.sqrt(np.trace(e.cov_pose[3:, 3:])) for e in in_gap])
    assert len(sig) == len(fill) and np.all(np.diff(sig) > 0)
    resumed = [e for e in online if e.t_s > t_cam[gap + 1] + 1.0]
    assert np.sqrt(np.trace(resumed[0].cov_pose[3:, 3:])) < sig[-1]

    # the gyro bias, estimated through take-off and flight, agrees with the ground truth's (itself an estimate:
    # integrating the gyro with it drifts from the ground-truth rotation by ~3 mrad/s on this clip)
    np.testing.assert_allclose(online[-1].bias_acc_gyro[3:], clip.gt_states["gyro_bias_rad_s"][-1], atol=3e-3)

    # the flight, from its 10th image on: smoothed relative translation vs. composing the measurements alone
    moving = [k for k, e in enumerate(smoothed) if e.t_s >= MOVING_FROM_S and e.t_s in image_pose]
    k0 = moving[10]
    gt_at = gt_body_traj.interpolate(np.array([smoothed[k].t_s for k in moving[10:]])).poses
    err_fused = max(np.linalg.norm((np.linalg.inv(smoothed[k0].T_world_body) @ smoothed[k].T_world_body)[:3, 3]
                                   - (np.linalg.inv(gt_at[0]) @ g)[:3, 3]) for k, g in zip(moving[10:], gt_at))
    P = np.eye(4)
    err_vo = 0.0
    first = smoothed[k0].t_s
    for k in moving[11:]:
        t = smoothed[k].t_s
        P = P @ vo_rel[t]
        true_rel = np.linalg.inv(image_pose[first]) @ image_pose[t]
        err_vo = max(err_vo, np.linalg.norm(P[:3, 3] - true_rel[:3, 3]))
    # after 7.3 s of IMU-only states the accelerometer bias and tilt are still settling during the flight: over
    # seeds 0-5 the fused error was 0.97-1.9 times that of the measurements alone (0.07-0.18 m over ~1.3 m)
    assert err_fused < 2.5 * err_vo
    assert err_fused < 0.3


def test_euroc_flight_from_the_true_state(clip, config):
    """The moving segment from its first image, started at the ground-truth state: fused about as good as the
    measurements alone and far better than the IMU alone."""
    imu, T_cam_imu = clip.imu, clip.calib.T_cam_imu
    sel = clip.cam_t_s >= MOVING_FROM_S
    t = clip.cam_t_s[sel]
    gt_cam = clip.gt.poses[sel]
    gt_body = gt_cam @ T_cam_imu
    v = clip.gt_states["velocity_world_m_s"][sel]
    bias0 = np.concatenate([clip.gt_states["accel_bias_m_s2"][sel][0], clip.gt_states["gyro_bias_rad_s"][sel][0]])
    est = SlidingWindowEstimator(config, np.linalg.inv(T_cam_imu), clip.gravity_world_m_s2, history=True)
    fed = _feed(est, imu, 0, t[0])
    est.initialize(t[0], gt_body[0], v[0], bias0)
    rng = np.random.default_rng(4)
    cov = np.diag([SIG_ROT ** 2] * 3 + [SIG_TRANS ** 2] * 3)
    P = gt_cam[0].copy()
    for k in range(1, len(t)):
        fed = _feed(est, imu, fed, t[k])
        T = _noisy(rng, np.linalg.inv(gt_cam[k - 1]) @ gt_cam[k])
        P = P @ T
        est.add_frame(t[k], [RelativePose(t[k - 1], T, cov)])
    err_vo = np.linalg.norm(P[:3, 3] - gt_cam[-1][:3, 3])
    buf = ImuBuffer()
    buf.add(imu.t_s, imu.accel_m_s2, imu.gyro_rad_s)
    poses_imu, _ = dead_reckon(config.imu, clip.gravity_world_m_s2, buf, t, gt_body[0], v[0], bias0)
    err_imu = np.linalg.norm(poses_imu[-1][:3, 3] - gt_body[-1][:3, 3])
    err_fused = np.linalg.norm(est.online[-1].T_world_body[:3, 3] - gt_body[-1][:3, 3])
    assert err_fused < 1.2 * err_vo
    assert err_fused < 0.3 * err_imu
    assert len(est.online) == len(t) and est.stats.gated <= 2
