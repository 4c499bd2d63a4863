"""Metrics against closed forms worked out by hand and against evo's APE / RPE on the same trajectories."""
import copy

import numpy as np
import pytest
from evo.core import metrics as evo_metrics
from evo.core.trajectory import PosePath3D
from scipy.spatial.transform import Rotation

from hybrid_vio.conventions import make_transform, so3_exp
from hybrid_vio.errors import HybridVioError
from hybrid_vio.metrics import (DEVKIT_LENGTHS_M, KittiSegmentErrors, ate_rmse, evaluate, frame_step_errors,
                                horizontal_position_error, kitti_relative_errors, rotation_around_pairs, rpe,
                                four_dof_alignment, step_error_pct, umeyama_alignment)
from hybrid_vio.trajectory import Trajectory


def straight_line(n, step_m=1.0):
    p = np.zeros((n, 3))
    p[:, 2] = step_m * np.arange(n)  # camera z forward
    return Trajectory(np.arange(n, dtype=float), make_transform(np.tile(np.eye(3), (n, 1, 1)), p))


def test_devkit_scale_error_on_a_straight_line_closed_form():
    # 1 m per frame, estimate 1% too long. The devkit's segment ends at the first frame MORE than L metres away:
    # j = i + L + 1, so the error is 0.01 (L + 1) m over L m.
    n = 1001
    gt = straight_line(n)
    est = straight_line(n, step_m=1.01)
    errors = kitti_relative_errors(gt, est)
    for L in DEVKIT_LENGTHS_M:
        sel = errors.length_m == np.float32(L)
        np.testing.assert_allclose(errors.t_err[sel], 0.01 * (L + 1) / L, rtol=1e-5)
        # first frames i = 0, 10, ... with i + L + 1 <= n - 1
        assert sel.sum() == len(range(0, int(n - 1 - L - 1) + 1, 10))
    assert np.all(errors.r_err == 0)
    expected = np.mean([0.01 * (L + 1) / L for L in errors.length_m.astype(float)]) * 100
    assert errors.t_rel_pct == pytest.approx(expected, rel=1e-5)


def test_devkit_rotation_error_closed_form():
    # Straight line; the estimate yaws by a constant 1e-4 rad per frame about the camera y axis. Over a segment of
    # L + 1 frame steps the estimated relative rotation is (L + 1) * 1e-4 rad; angle(E) is exactly that.
    n = 901
    gt = straight_line(n)
    yaw = 1e-4 * np.arange(n)
    R = so3_exp(np.stack([np.zeros(n), yaw, np.zeros(n)], axis=1))
    est = Trajectory(gt.t_s, make_transform(R, gt.positions))
    errors = kitti_relative_errors(gt, est)
    np.testing.assert_allclose(errors.r_err, (errors.length_m + 1) * 1e-4 / errors.length_m, rtol=2e-3)
    r100 = errors.per_length()[100.0]["r_rel_deg_per_100m"]
    assert r100 == pytest.approx(np.degrees(101e-4 / 100) * 100, rel=2e-3)


def test_devkit_skips_lengths_longer_than_the_sequence():
    errors = kitti_relative_errors(straight_line(150), straight_line(150))
    assert set(errors.length_m.tolist()) == {100.0}
    assert errors.segments == len(range(0, 150 - 102 + 1, 10))
    assert KittiSegmentErrors.concatenate([errors, errors]).segments == 2 * errors.segments


def test_devkit_perfect_estimate_is_zero_on_real_kitti(kitti_dir):
    from hybrid_vio.formats import read_kitti_poses
    poses = read_kitti_poses(kitti_dir / "poses" / "07.txt")
    gt = Trajectory(np.arange(len(poses), dtype=float), poses)
    errors = kitti_relative_errors(gt, gt)
    dist = np.concatenate([[0], np.cumsum(np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1))])
    assert errors.segments == sum(dist[-1] > dist[i] + L for i in range(0, len(poses), 10) for L in DEVKIT_LENGTHS_M)
    # exactly as the devkit: its general inverse leaves no rotation error where the file's rotations are not quite
    # orthonormal (a rigid inverse gave 0.003 deg/100 m here, and 0.016 deg of RPE per frame)
    assert errors.t_rel_pct < 1e-9 and errors.r_rel_deg_per_100m == 0.0
    assert rpe(gt, gt).rot_deg < 1e-9 and rpe(gt, gt).trans_m < 1e-9


@pytest.mark.parametrize("angle", [1e-9, 1e-6, 1e-3, 0.5, 3.0, np.pi - 1e-7])
def test_rotation_angle_is_scipys_magnitude_at_every_scale(angle):
    from scipy.spatial.transform import Rotation

    from hybrid_vio.conventions import rotation_angle
    rng = np.random.default_rng(4)
    axes = rng.normal(size=(20, 3))
    rotvecs = angle * axes / np.linalg.norm(axes, axis=1, keepdims=True)
    R = Rotation.from_rotvec(rotvecs).as_matrix()
    np.testing.assert_allclose(rotation_angle(R), Rotation.from_matrix(R).magnitude(), rtol=1e-6, atol=1e-15)


def test_rpe_by_distance_refuses_a_delta_that_is_no_length():
    gt = random_walk(20)
    for delta in (0.0, -1.0, np.nan):
        with pytest.raises(HybridVioError, match="a distance delta must be a length > 0 m"):
            rpe(gt, gt, delta, "m")


def random_walk(n=300, seed=0):
    rng = np.random.default_rng(seed)
    rel = [make_transform(so3_exp(rng.normal(0, 0.02, 3)), rng.normal([0, 0, 1.0], 0.1)) for _ in range(n - 1)]
    return Trajectory.from_relative(np.arange(n, dtype=float), np.array(rel))


def noisy_copy(traj, seed=1, sigma_r=0.003, sigma_t=0.05):
    rng = np.random.default_rng(seed)
    rel = [r @ make_transform(so3_exp(rng.normal(0, sigma_r, 3)), rng.normal(0, sigma_t, 3)) for r in traj.relative()]
    return Trajectory.from_relative(traj.t_s, np.array(rel), traj.poses[0])


def to_evo(traj):
    return PosePath3D(poses_se3=list(traj.poses))


@pytest.mark.parametrize("align", ["none", "se3", "sim3"])
def test_ate_matches_evo_ape(align):
    gt, est = random_walk(), noisy_copy(random_walk())
    ref_evo, est_evo = to_evo(gt), copy.deepcopy(to_evo(est))
    if align != "none":
        est_evo.align(ref_evo, correct_scale=align == "sim3")
    ape = evo_metrics.APE(evo_metrics.PoseRelation.translation_part)
    ape.process_data((ref_evo, est_evo))
    assert ate_rmse(gt, est, align) == pytest.approx(ape.get_statistic(evo_metrics.StatisticsType.rmse), rel=1e-9)


@pytest.mark.parametrize("delta,unit", [(1, "frames"), (10, "frames"), (20.0, "m")])
def test_rpe_matches_evo(delta, unit):
    gt, est = random_walk(), noisy_copy(random_walk())
    evo_unit = evo_metrics.Unit.frames if unit == "frames" else evo_metrics.Unit.meters
    ours = rpe(gt, est, delta, unit)
    for relation, value in ((evo_metrics.PoseRelation.translation_part, ours.trans_m),
                            (evo_metrics.PoseRelation.rotation_angle_deg, ours.rot_deg)):
        metric = evo_metrics.RPE(relation, delta=delta, delta_unit=evo_unit, all_pairs=False,
                                 pairs_from_reference=True)  # ours: pairs by ground-truth distance
        metric.process_data((to_evo(gt), to_evo(est)))
        assert value == pytest.approx(metric.get_statistic(evo_metrics.StatisticsType.rmse), rel=1e-9)
        assert ours.pairs == len(metric.error)


def test_step_error_closed_form_on_a_jittering_line():
    # 1 m per frame; the estimate's positions alternate 0.1 m ahead and on the truth, so every frame-to-frame
    # motion is 0.1 m off (1.1 m, 0.9 m, ...) while it never drifts: step error 10 %, t_rel about 0
    n = 301
    gt = straight_line(n)
    P = gt.poses.copy()
    P[1::2, 2, 3] += 0.1
    est = Trajectory(gt.t_s, P)
    errors, distances = frame_step_errors(gt, est)
    np.testing.assert_allclose(errors, 0.1, atol=1e-12)
    np.testing.assert_allclose(distances, 1.0, atol=1e-12)
    assert step_error_pct(errors, distances) == pytest.approx(10.0)
    assert kitti_relative_errors(gt, est).t_rel_pct < 0.11
    # a pair without an estimate is left out; none at all: NaN
    errors[5] = np.nan
    assert step_error_pct(errors, distances) == pytest.approx(10.0)
    assert np.isnan(step_error_pct(np.full(3, np.nan), np.ones(3)))


def test_step_errors_are_evos_one_frame_rpe():
    gt, est = random_walk(), noisy_copy(random_walk())
    errors, _ = frame_step_errors(gt, est)
    metric = evo_metrics.RPE(evo_metrics.PoseRelation.translation_part, delta=1, delta_unit=evo_metrics.Unit.frames,
                             all_pairs=True)
    metric.process_data((to_evo(gt), to_evo(est)))
    np.testing.assert_allclose(errors, metric.error, rtol=1e-9, atol=1e-12)


def turning_drive(yaw_per_pair_rad, step_m=1.0):
    """len(yaw_per_pair_rad) + 1 frames 1 s apart: from frame k to k+1 the camera moves step_m along its z and turns
    by yaw_per_pair_rad[k] about its y axis."""
    yaw = np.r_[0.0, np.cumsum(yaw_per_pair_rad)]
    R = Rotation.from_rotvec(np.outer(yaw, [0.0, 1.0, 0.0])).as_matrix()
    p = np.r_[np.zeros((1, 3)), np.cumsum(step_m * R[:-1, :, 2], axis=0)]
    return Trajectory(np.arange(len(yaw), dtype=float), make_transform(R, p))


def test_rotation_around_pairs_closed_form_on_an_arc():
    # 0.01 rad per frame: pair k spans frames k - 3 ... k + 4 (7 frame steps) away from the ends
    n, w = 50, 0.01
    turn = rotation_around_pairs(turning_drive(np.full(n - 1, w)), frames=6)
    assert turn.shape == (n - 1,)
    np.testing.assert_allclose(turn[3:n - 5], 7 * w, rtol=1e-9)
    # cut at the ends: pair 0 spans frames 0 ... 4, the last pair frames n - 5 ... n - 1
    assert turn[0] == pytest.approx(4 * w, rel=1e-9) and turn[-1] == pytest.approx(4 * w, rel=1e-9)
    np.testing.assert_allclose(rotation_around_pairs(turning_drive(np.full(n - 1, w)), frames=0), w, rtol=1e-9)
    np.testing.assert_allclose(rotation_around_pairs(straight_line(n), frames=6), 0.0, atol=1e-12)
    with pytest.raises(HybridVioError, match="window of frames"):
        rotation_around_pairs(straight_line(n), frames=-1)


def test_umeyama_recovers_a_known_similarity():
    rng = np.random.default_rng(5)
    src = rng.normal(0, 10, (100, 3))
    R = Rotation.random(random_state=5).as_matrix()
    t, s = np.array([3.0, -2.0, 7.0]), 1.7
    R_hat, t_hat, s_hat = umeyama_alignment(src, s * src @ R.T + t, with_scale=True)
    np.testing.assert_allclose(R_hat, R, atol=1e-12)
    np.testing.assert_allclose(t_hat, t, atol=1e-10)
    assert s_hat == pytest.approx(s, rel=1e-12)


def _rotz(yaw):
    return so3_exp(np.array([0.0, 0.0, yaw]))


def test_four_dof_alignment_recovers_a_yaw_and_shift_and_keeps_a_tilt_in_the_ate():
    """A drive rotated about the vertical by 1.1 rad and shifted: recovered exactly (ATE 0). Tilted by 2 deg on
    top: SE(3) rotates the tilt away (ATE ~0), 4-DoF keeps it, and its ATE is the minimum over every yaw (scipy's
    bounded scalar minimiser on the same residual: an independent solution)."""
    from scipy.optimize import minimize_scalar
    gt = random_walk(300)
    gt = Trajectory(gt.t_s, make_transform(gt.poses[:, :3, :3], gt.positions * [1.0, 1.0, 0.1]))  # a drive: flat-ish
    shift = np.array([4.0, -7.0, 1.5])
    moved = Trajectory(gt.t_s, make_transform(_rotz(1.1) @ gt.poses[:, :3, :3], gt.positions @ _rotz(1.1).T + shift))
    R, t = four_dof_alignment(moved.positions, gt.positions, [0, 0, 1], [0, 0, 1])
    np.testing.assert_allclose(R, _rotz(-1.1), atol=1e-12)
    assert ate_rmse(gt, moved, "4dof", [0, 0, 1], [0, 0, 1]) == pytest.approx(0.0, abs=1e-9)
    tilt = so3_exp(np.array([np.radians(2.0), 0.0, 0.0]))
    tilted = Trajectory(gt.t_s, make_transform(tilt @ moved.poses[:, :3, :3], moved.positions @ tilt.T))
    ate_4dof = ate_rmse(gt, tilted, "4dof", [0, 0, 1], [0, 0, 1])
    assert ate_rmse(gt, tilted, "se3") < 1e-9 < 0.5 < ate_4dof

    def yawed_ate(yaw):
        p = tilted.positions @ _rotz(yaw).T
        p += gt.positions.mean(axis=0) - p.mean(axis=0)  # the best shift for a fixed rotation: the means agree
        return np.sqrt(np.mean(np.sum((p - gt.positions) ** 2, axis=1)))
    best = minimize_scalar(yawed_ate, bounds=(-1.1 - 0.5, -1.1 + 0.5), method="bounded", options={"xatol": 1e-10})
    assert ate_4dof == pytest.approx(best.fun, rel=1e-8)


def test_four_dof_alignment_across_worlds_with_different_up_axes():
    """The same drive written in a z-up world and in KITTI's y-down camera world (x right, y down, z forward), then
    yawed: the alignment with each world's up direction (z, -y) finds it exactly, and refuses a zero up vector."""
    gt = random_walk(200)
    R_kitti_zup = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])  # z-up (x fwd, y left) -> KITTI
    est_zup = gt.positions @ R_kitti_zup  # the inverse rotation: positions in the z-up world
    est_zup = est_zup @ _rotz(0.4).T + [10.0, 2.0, -3.0]
    R, t = four_dof_alignment(est_zup, gt.positions, [0, 0, 1], [0, -1, 0])
    np.testing.assert_allclose(est_zup @ R.T + t, gt.positions, atol=1e-9)
    np.testing.assert_allclose(R @ [0, 0, 1], [0, -1, 0], atol=1e-12)
    with pytest.raises(HybridVioError, match="up_source must be a nonzero 3-vector"):
        four_dof_alignment(est_zup, gt.positions, [0, 0, 0], [0, -1, 0])


def test_ate_and_horizontal_error_closed_form():
    gt = straight_line(100)
    shifted = Trajectory(gt.t_s, gt.poses @ np.eye(4))
    P = shifted.poses.copy()
    P[:, :3, 3] += [3.0, 4.0, 12.0]  # constant offset: |d| = 13, horizontal (x, y with z vertical) = 5
    est = Trajectory(gt.t_s, P)
    assert ate_rmse(gt, est, "none") == pytest.approx(13.0)
    assert ate_rmse(gt, est, "se3") == pytest.approx(0.0, abs=1e-9)
    assert horizontal_position_error(gt, est, vertical_axis=2) == pytest.approx(5.0)
    assert horizontal_position_error(gt, est, vertical_axis=1) == pytest.approx(np.hypot(3.0, 12.0))


def test_evaluate_summary_keys_and_values():
    gt, est = random_walk(1200), noisy_copy(random_walk(1200))
    summary = evaluate(gt, est).as_dict()
    for key in ("t_rel_pct", "r_rel_deg_per_100m", "ate_m", "rpe_trans_m", "rpe_rot_deg", "step_error_pct", "hpe_m",
                "segments"):
        assert key in summary
    assert summary["segments"] == kitti_relative_errors(gt, est).segments > 0
    # the step error is the 1-frame RPE over the mean distance per frame
    distance = np.linalg.norm(np.diff(gt.positions, axis=0), axis=1).mean()
    assert summary["step_error_pct"] == pytest.approx(100 * summary["rpe_trans_m"] / distance, rel=1e-9)
