"""The estimator on real KITTI (training sequence 07, its real IMU) with relative-pose measurements made from the
ground truth: noise-free reproduction, the issue's accuracy criterion with the default noise, and outliers.

IMU timing: the shipped configs/calibration/kitti_imu.yaml (as the benchmark).
"""
from __future__ import annotations

import dataclasses
import sys
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "benchmarks"))

from graph_kitti import initial_velocity, run_kitti  # noqa: E402

from graph.estimator import RelativePose, SlidingWindowEstimator  # noqa: E402

SEQ = "07"  # a training sequence (design and tune on 00-08; 09 and 10 are held back)


def _timing():
    from hybrid_vio.datasets.kitti import default_imu_timing_file, load_imu_timing
    return load_imu_timing(default_imu_timing_file())


def _rotation_error(R_a: np.ndarray, R_b: np.ndarray) -> float:
    """|Log(R_a^T R_b)| with R_a first projected onto SO(3) (KITTI's printed rotations are orthonormal only to
    ~1e-7, which acos(trace) would turn into a 0.4 mrad angle)."""
    U, _, Vt = np.linalg.svd(R_a)
    R_a = U @ Vt
    from scipy.spatial.transform import Rotation
    return float(np.linalg.norm(Rotation.from_matrix(R_a.T @ R_b).as_rotvec()))


def test_kitti_noise_free_measurements_reproduce_ground_truth(kitti_dir):
    """Exact relative poses (stated sigma 1e-5 rad, 1e-4 m): within the window, every new frame's relative pose to
    the previous one equals the ground truth to 1 mm and 1e-4 rad, although the real IMU disagrees with it.

    The gate is off: at this stated precision it tests the real IMU against its own noise model at the 0.1 mm
    level, which the OXTS data do not meet (about a fifth of the frames would be gated)."""
    from hybrid_vio.datasets.kitti import load_kitti_odometry
    seq = load_kitti_odometry(kitti_dir, SEQ, imu_timing=_timing(), with_images=False)
    from hybrid_vio.pipeline import load_graph_config, with_imu_gap_rule
    cfg = dataclasses.replace(with_imu_gap_rule(load_graph_config(REPO / "configs" / "graph" / "kitti.yaml"), seq),
                              gate_enabled=False)
    n = 300
    t = seq.cam_t_s[:n]
    gt_cam = seq.gt.poses[:n]
    T_cam_imu = seq.calib.T_cam_imu
    gt_body = gt_cam @ T_cam_imu
    est = SlidingWindowEstimator(cfg, np.linalg.inv(T_cam_imu), seq.gravity_world_m_s2, history=True)
    est.add_imu(seq.imu.t_s, seq.imu.accel_m_s2, seq.imu.gyro_rad_s)
    est.initialize(t[0], gt_body[0], initial_velocity(t, gt_body[:, :3, 3]))
    cov = np.diag([1e-10] * 3 + [1e-8] * 3)
    err_t, err_r = [], []
    for k in range(1, n):
        est.add_frame(t[k], [RelativePose(t[k - 1], np.linalg.inv(gt_cam[k - 1]) @ gt_cam[k], cov)])
        a = est.window_estimate(t[k - 1]).T_world_body
        b = est.window_estimate(t[k]).T_world_body
        rel_est = np.linalg.inv(a) @ b
        rel_gt = np.linalg.inv(gt_body[k - 1]) @ gt_body[k]
        err_t.append(np.linalg.norm(rel_est[:3, 3] - rel_gt[:3, 3]))
        err_r.append(_rotation_error(rel_gt[:3, :3], rel_est[:3, :3]))
    assert max(err_t) < 1e-3
    assert max(err_r) < 1e-4
    assert len(est.online) == n


@pytest.fixture(scope="module")
def default_run(kitti_dir):
    return run_kitti(kitti_dir, SEQ)


@pytest.mark.slow
def test_kitti_fused_is_at_most_half_the_better_single_source(default_run):
    """The issue's criterion on a whole training sequence (1101 frames, default noise 0.002 rad, 0.03 m)."""
    r = default_run
    best_single = min(r["imu_only"]["t_rel_pct"], r["vo_only"]["t_rel_pct"])
    assert r["fused"]["t_rel_pct"] <= 0.5 * best_single, r
    assert r["fused_smoothed"]["t_rel_pct"] <= 0.5 * best_single, r
    # rotation: the IMU's gyro carries the heading, far better than composing measurements
    assert r["fused"]["r_rel_deg_per_100m"] < 0.5 * r["vo_only"]["r_rel_deg_per_100m"]
    # true covariance, p = 0.999: about one false rejection in 1100 expected
    assert r["gated"] <= 5 and r["rebuilds"] == 0
    assert len(r["_estimator"].online) == r["frames"] == 1101
    assert len(r["_estimator"].smoothed()) == 1101


TRAINING_SEQS = ("00", "01", "02", "04", "05", "06", "07", "08")  # 03 has no IMU; 09 and 10 are held back
SHORT_SEQ = "04"  # 271 frames: the whole-sequence criterion in the default suite; the others under -m slow


@pytest.mark.parametrize("seq", [s if s == SHORT_SEQ else pytest.param(s, marks=pytest.mark.slow)
                                 for s in TRAINING_SEQS])
def test_kitti_fused_is_at_most_half_the_better_single_source_on_every_training_sequence(kitti_dir, seq):
    """The criterion on each training sequence, t_rel averaged over three noise seeds: on a short sequence one draw
    of the measurement noise decides much (04, 271 frames: seed 0 gives online 0.63% where composing the noisy
    translations with the TRUE rotations already gives 0.64%, seeds 1-4 give 0.28-0.42%)."""
    from graph_kitti import run_kitti_seeds
    r = run_kitti_seeds(kitti_dir, seq, seeds=(0, 1, 2))
    best_single = min(r["imu_only"]["t_rel_pct"], r["vo_only"]["t_rel_pct"])
    assert r["fused"]["t_rel_pct"] <= 0.5 * best_single, r


@pytest.mark.slow
def test_kitti_outliers_are_gated(kitti_dir, default_run):
    r = run_kitti(kitti_dir, SEQ, outliers=0.05, seed=1)
    assert r["outliers_injected"] > 30
    assert r["outliers_gated"] == r["outliers_injected"]
    assert r["inliers_gated"] <= 5
    # losing 5% of the measurements to the gate costs little
    assert r["fused"]["t_rel_pct"] < 1.5 * default_run["fused"]["t_rel_pct"]
