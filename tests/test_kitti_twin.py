"""The simulated KITTI IMU (the twin of the held-back 09/10 IMU) follows the ground truth as the real OXTS does:
the rotation smoothing against a second library (scipy's Gaussian filter) and closed forms, and the twin's
per-frame disagreement with KITTI's ground truth against the real IMU's on a real validation sequence."""
import numpy as np
import pytest
import scipy.io
from scipy.ndimage import gaussian_filter1d
from scipy.spatial.transform import Rotation

from hybrid_vio.calibration import pair_disagreement_mrad
from hybrid_vio.datasets.kitti import KittiImuTiming, kitti_calibration
from hybrid_vio.formats import read_kitti_poses
from hybrid_vio.synthetic.config import kitti_oxts_imu
from hybrid_vio.synthetic.generate import resolve_kitti_timing, simulate_kitti_imu, smooth_rotations


@pytest.mark.parametrize("sigma", [0.6, 1.5])
def test_smoothing_about_one_axis_is_the_gaussian_filter_of_the_angle(sigma):
    rng = np.random.default_rng(3)
    axis = np.array([0.3, -0.5, 0.8]) / np.linalg.norm([0.3, -0.5, 0.8])
    angle = np.cumsum(rng.normal(0.0, 0.05, 80))  # rad; steps far below pi, so Log is the angle difference
    R = Rotation.from_rotvec(angle[:, None] * axis).as_matrix()
    smoothed = Rotation.from_matrix(smooth_rotations(R, sigma)).as_rotvec()
    np.testing.assert_allclose(smoothed, gaussian_filter1d(angle, sigma, mode="nearest")[:, None] * axis, atol=1e-12)


def test_a_constant_rate_rotation_is_unchanged_away_from_the_ends_and_jitter_is_damped():
    rate = np.array([0.02, -0.01, 0.15])  # rad per frame, about an axis that is not a coordinate axis
    R = Rotation.from_rotvec(np.arange(40)[:, None] * rate).as_matrix()
    np.testing.assert_allclose(smooth_rotations(R, 0.6)[3:-3], R[3:-3], atol=1e-12)
    # roll jitter of +-1 mrad on top: the filter's response at the Nyquist rate, sum_j w_j (-1)^j
    jitter = 1e-3 * (-1.0) ** np.arange(40)
    J = R @ Rotation.from_rotvec(jitter[:, None] * [1.0, 0.0, 0.0]).as_matrix()
    left = Rotation.from_matrix(np.swapaxes(R, 1, 2) @ smooth_rotations(J, 0.6)).as_rotvec()[5:-5, 0]
    offsets = np.arange(-2, 3)
    weights = np.exp(-0.5 * (offsets / 0.6) ** 2)
    gain = np.sum(weights * (-1.0) ** offsets) / weights.sum()
    np.testing.assert_allclose(left, gain * jitter[5:-5], rtol=1e-2)  # first order in the jitter
    assert np.array_equal(smooth_rotations(J, 0.0), J)


def _per_pair_disagreement_mrad(kitti_dir, seq, gyro_rows):
    """Median over 100-pair stretches of the gyro's per-pair disagreement (3,) with KITTI's ground truth, mrad."""
    timing, _ = resolve_kitti_timing(None)
    poses = read_kitti_poses(kitti_dir / "poses" / f"{seq}.txt")
    R_world_imu = poses[:, :3, :3] @ kitti_calibration(seq).T_cam_imu[:3, :3]
    return np.median(pair_disagreement_mrad(R_world_imu, gyro_rows, timing), axis=0)


def test_pair_disagreement_is_zero_for_an_exact_gyro_and_twice_an_alternating_jitter():
    """A constant yaw rate, read exactly by the gyro (nominal clock, no rotation correction): no disagreement. Roll
    jitter of +-a on the ground truth's frames: every pair's relative rotation is off by 2a."""
    timing = KittiImuTiming(frame_period_s=0.1, image_row_offset=0.0)
    n, rate = 401, np.array([0.0, 0.0, 0.3])  # rad/s
    R = Rotation.from_rotvec(0.1 * np.arange(n)[:, None] * rate).as_matrix()
    gyro = np.tile(rate, ((n - 1) * 10 + 1, 1))
    exact = pair_disagreement_mrad(R, gyro, timing)
    assert exact.shape[1] == 3 and np.abs(exact).max() < 1e-9
    a = 2e-4
    jitter = Rotation.from_rotvec((a * (-1.0) ** np.arange(n))[:, None] * [1.0, 0.0, 0.0]).as_matrix()
    np.testing.assert_allclose(pair_disagreement_mrad(R @ jitter, gyro, timing)[:, 0], 2e3 * a, rtol=1e-3)


def _twin_gyro(kitti_dir, seq, **smoothing):
    timing, _ = resolve_kitti_timing(None)
    poses = read_kitti_poses(kitti_dir / "poses" / f"{seq}.txt")
    imu, _ = simulate_kitti_imu(poses, kitti_calibration(seq).T_cam_imu, timing, kitti_oxts_imu(),
                                np.random.default_rng(7), **smoothing)
    return imu.gyro_rad_s


def test_the_twin_disagrees_with_the_ground_truth_as_much_as_the_real_gyro_does(kitti_dir):
    """07 (validation, real IMU): per frame pair the real gyro misses KITTI's ground-truth roll and pitch by a few
    tenths of a mrad (the ground truth's jitter, which no IMU reads). The twin, whose rotations are smoothed by
    GT_ROTATION_SMOOTHING_FRAMES, misses them by as much; without the smoothing it follows the jitter and misses
    them by about a tenth of that, which would make simulated 09/10 easier for the network than real ones."""
    real_rows = scipy.io.loadmat(kitti_dir / "imu" / "07.mat")["imu_data_interp"]
    real = _per_pair_disagreement_mrad(kitti_dir, "07", real_rows[:, 3:])
    twin = _per_pair_disagreement_mrad(kitti_dir, "07", _twin_gyro(kitti_dir, "07"))
    assert np.all(real[:2] > 0.25)
    np.testing.assert_allclose(twin[:2], real[:2], rtol=0.25)
    unsmoothed = _per_pair_disagreement_mrad(kitti_dir, "07", _twin_gyro(kitti_dir, "07", rotation_smoothing_frames=0))
    assert np.all(unsmoothed[:2] < 0.4 * real[:2])


@pytest.mark.parametrize("row_offset", [None, -3.0])  # the shipped timing (rows start before image 0), rows after the last
def test_a_constant_turn_reads_a_constant_gyro_up_to_the_last_row(row_offset):
    """Noise-free twin along a constant-rate turn: both smoothings run over poses extrapolated past the ends, so the
    gyro reads the same rate in every row, the last ones included (with 'nearest' edges the last frames were pulled
    back by about a sixth of a frame's rotation); a negative image_row_offset puts the last rows after the last
    image, where the motion is extrapolated too."""
    import dataclasses
    from hybrid_vio.conventions import se3_exp
    from hybrid_vio.synthetic.config import ImuConfig
    quiet = ImuConfig().without_errors()
    twist = np.array([0.0, 0.15, 0.0, 0.0, 0.0, 1.0])  # per frame, [rotation, translation] in camera axes: yaw 0.15 rad, forward 1 m
    poses = np.array([se3_exp(k * twist) for k in range(30)])
    timing, _ = resolve_kitti_timing(None)
    if row_offset is not None:
        timing = dataclasses.replace(timing, image_row_offset=row_offset)
    imu, _ = simulate_kitti_imu(poses, kitti_calibration("07").T_cam_imu, timing, quiet, np.random.default_rng(0))
    rate = np.linalg.norm(imu.gyro_rad_s, axis=1)
    np.testing.assert_allclose(rate, 0.15 / timing.frame_period_s, rtol=1e-6)
    np.testing.assert_allclose(imu.gyro_rad_s, np.broadcast_to(imu.gyro_rad_s[0], imu.gyro_rad_s.shape), atol=1e-6)


def test_the_smoothing_width_must_be_finite_and_not_negative():
    R = np.tile(np.eye(3), (5, 1, 1))
    for bad in (-0.5, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="sigma_frames"):
            smooth_rotations(R, bad)


def test_the_twin_refuses_sources_and_timings_it_would_not_honour(tmp_path, kitti_dir):
    """A folder whose sequence has its own calib.yaml (prepare-kitti's output: rows at its frame times, gaps in
    frame_valid) and a timing whose rows follow the frame times or come 5 to a frame: refused before any output."""
    from hybrid_vio.errors import HybridVioError
    from hybrid_vio.synthetic.generate import generate_kitti_motion
    prepared = tmp_path / "prepared"
    (prepared / "poses").mkdir(parents=True)
    (prepared / "poses" / "07.txt").symlink_to(kitti_dir / "poses" / "07.txt")
    (prepared / "sequences" / "07").mkdir(parents=True)
    (prepared / "sequences" / "07" / "calib.yaml").write_text("{}\n")
    with pytest.raises(HybridVioError, match="has its own calib.yaml"):
        generate_kitti_motion(prepared, ["07"], tmp_path / "out1", max_frames=5, progress=False)
    for text in ("rows_follow_frame_times: true\n", "rows_per_frame: 5\n"):
        timing = tmp_path / "timing.yaml"
        timing.write_text("frame_period_s: 0.1\n" + text)
        with pytest.raises(HybridVioError, match="the twin reads and writes 10 rows per frame"):
            generate_kitti_motion(kitti_dir, ["07"], tmp_path / "out2", calib_file=timing, max_frames=5,
                                  progress=False)
    marked = tmp_path / "marked"
    (marked / "poses").mkdir(parents=True)
    (marked / "imu").mkdir()
    (marked / "poses" / "07.txt").symlink_to(kitti_dir / "poses" / "07.txt")
    scipy.io.savemat(marked / "imu" / "07.mat", {"imu_data_interp": np.zeros((11001, 6)),
                                                 "frame_valid": np.ones(1100, np.uint8)})
    with pytest.raises(HybridVioError, match="this IMU file marks gaps"):
        generate_kitti_motion(marked, ["07"], tmp_path / "out3", max_frames=5, progress=False)
    assert not any((tmp_path / f"out{k}").exists() for k in (1, 2, 3))


def test_rows_that_end_on_the_last_frame_add_no_extrapolated_frame(kitti_dir):
    """With image_row_offset 0 the last row falls on the last frame's time, up to float round-off (period 0.103 s,
    100 frames): the motion must be the one without any frame extrapolated past the end."""
    from hybrid_vio.synthetic.generate import GT_ROTATION_SMOOTHING_FRAMES, _imu_body_motion
    poses = read_kitti_poses(kitti_dir / "poses" / "07.txt")[:100]
    period = 0.103
    t_s = np.arange(100) * period
    row_t = np.arange(99 * 10 + 1) * (period / 10)
    assert row_t[-1] > t_s[-1]  # the round-off this is about
    with_end = _imu_body_motion(t_s, poses, row_t[0], GT_ROTATION_SMOOTHING_FRAMES, t_last_s=row_t[-1])
    without = _imu_body_motion(t_s, poses, row_t[0], GT_ROTATION_SMOOTHING_FRAMES)
    np.testing.assert_array_equal(with_end.pose(row_t[:-1]), without.pose(row_t[:-1]))
