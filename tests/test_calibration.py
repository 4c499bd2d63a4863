"""IMU timing calibration: gyro integration against closed forms, recovery of a known timing and rotation from
synthetic IMU rows, and the effect of the fitted (and the shipped) calibration on real KITTI gyro data."""
from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
import scipy.io
import yaml
from scipy.spatial.transform import Rotation

from hybrid_vio.calibration import (
    fit_timing, gyro_scale_errors, integrate_gyro, make_window_data, residual_stats_mrad, sequence_window_data)
from hybrid_vio.cli import main
from hybrid_vio.datasets.kitti import KittiImuTiming, kitti_calibration, load_imu_timing
from hybrid_vio.formats import write_kitti_poses

REPO = Path(__file__).resolve().parents[1]
SHIPPED = REPO / "configs" / "calibration" / "kitti_imu.yaml"

TRUE_PERIOD_S = 0.10414
TRUE_OFFSET_ROWS = 6.4
TRUE_ROTATION_RAD = np.array([-7.8e-3, -4.3e-3, 11.1e-3])


# ---------------------------------------------------------------- a known rotation history
def euler_zyx(t):
    """Yaw, pitch, roll (rad) and their rates: R_world_body = Rz(yaw) Ry(pitch) Rx(roll); a car-like drive."""
    t = np.asarray(t, float)
    yaw = 0.25 * t + 0.8 * np.sin(0.21 * t)
    pitch = 0.06 * np.sin(1.1 * t) + 0.03 * np.sin(0.37 * t)
    roll = 0.08 * np.sin(0.9 * t + 1.0)
    d_yaw = 0.25 + 0.168 * np.cos(0.21 * t)
    d_pitch = 0.066 * np.cos(1.1 * t) + 0.0111 * np.cos(0.37 * t)
    d_roll = 0.072 * np.cos(0.9 * t + 1.0)
    return (yaw, pitch, roll), (d_yaw, d_pitch, d_roll)


def R_world_body(t):
    (yaw, pitch, roll), _ = euler_zyx(t)
    return Rotation.from_euler("ZYX", np.stack([yaw, pitch, roll], axis=1)).as_matrix()


def body_rate(t):
    """(M, 3) body angular rate of R_world_body, the closed form for Z-Y-X Euler angles."""
    (_, pitch, roll), (dy, dp, dr) = euler_zyx(t)
    return np.stack([dr - dy * np.sin(pitch),
                     dp * np.cos(roll) + dy * np.sin(roll) * np.cos(pitch),
                     -dp * np.sin(roll) + dy * np.cos(roll) * np.cos(pitch)], axis=1)


def test_body_rate_closed_form_matches_numerical_derivative():
    t = np.linspace(0.0, 60.0, 50)
    h = 1e-6
    dR = (R_world_body(t + h) - R_world_body(t - h)) / (2 * h)
    W = np.swapaxes(R_world_body(t), 1, 2) @ dR
    np.testing.assert_allclose(np.stack([W[:, 2, 1], W[:, 0, 2], W[:, 1, 0]], axis=1), body_rate(t), atol=1e-7)


def synthetic_kitti(n_frames=600, period=TRUE_PERIOD_S, offset=TRUE_OFFSET_ROWS, rotation=TRUE_ROTATION_RAD,
                    seq="05"):
    """(poses T_world_cam0 (N, 4, 4), rows ((N-1)*10+1, 6)) of a drive whose IMU data frame is the body.

    Image i is at time i * period; IMU row r at (r - offset) * period / 10; the data frame is
    T_cam_imu_nominal @ Exp(rotation), so the camera is R_world_body @ Exp(rotation)^T @ R_cam_imu_nominal^T.
    """
    R_ci = kitti_calibration(seq).T_cam_imu[:3, :3]
    Q = Rotation.from_rotvec(rotation).as_matrix()
    t_frames = np.arange(n_frames) * period
    poses = np.tile(np.eye(4), (n_frames, 1, 1))
    poses[:, :3, :3] = R_world_body(t_frames) @ Q.T @ R_ci.T
    poses[:, :3, 3] = np.stack([t_frames, 0 * t_frames, 2 * t_frames], axis=1)
    n_rows = (n_frames - 1) * 10 + 1
    t_rows = (np.arange(n_rows) - offset) * period / 10
    rows = np.concatenate([np.tile([0.0, 0.0, 9.81], (n_rows, 1)), body_rate(t_rows)], axis=1)
    return poses, rows


def write_layout(root: Path, seq: str, poses, rows, frame_valid=None):
    write_kitti_poses(root / "poses" / f"{seq}.txt", poses)
    (root / "imu").mkdir(parents=True, exist_ok=True)
    variables = {"imu_data_interp": rows}
    if frame_valid is not None:
        variables["frame_valid"] = np.asarray(frame_valid, np.uint8)
    scipy.io.savemat(root / "imu" / f"{seq}.mat", variables)


# ---------------------------------------------------------------- integration
def test_integrate_constant_rate_with_fractional_bounds():
    w = np.array([0.3, -0.2, 0.5])
    gyro = np.tile(w, (40, 1))
    R = integrate_gyro(gyro, 0.01, np.array([2.3, 0.0]), np.array([17.8, 39.0]))
    np.testing.assert_allclose(R[0], Rotation.from_rotvec(w * 15.5 * 0.01).as_matrix(), atol=1e-14)
    np.testing.assert_allclose(R[1], Rotation.from_rotvec(w * 39 * 0.01).as_matrix(), atol=1e-14)


def test_integrate_linear_rate_about_a_fixed_axis():
    """Rate a + b t about one axis: the angle is the exact integral, from any fractional row to any other."""
    dt = 0.0104
    r = np.arange(50)
    axis = np.array([1.0, 2.0, -2.0]) / 3.0
    gyro = (0.1 + 0.7 * r * dt)[:, None] * axis
    s0, s1 = np.array([0.0, 3.25, 11.6]), np.array([49.0, 3.75, 40.05])
    angle = 0.1 * (s1 - s0) * dt + 0.35 * ((s1 * dt) ** 2 - (s0 * dt) ** 2)
    R = integrate_gyro(gyro, dt, s0, s1)
    np.testing.assert_allclose(Rotation.from_matrix(R).as_rotvec(), angle[:, None] * axis, atol=1e-13)


# ---------------------------------------------------------------- recovery of a known calibration
def test_fit_recovers_known_period_offset_and_rotation():
    poses, rows = synthetic_kitti()
    R_world_imu = poses[:, :3, :3] @ kitti_calibration("05").T_cam_imu[:3, :3]
    fit = fit_timing([make_window_data("syn", R_world_imu, rows[:, 3:])])
    assert abs(fit.frame_period_s - TRUE_PERIOD_S) < 2e-7
    assert abs(fit.image_row_offset - TRUE_OFFSET_ROWS) < 2e-3
    np.testing.assert_allclose(fit.rotation_correction_rad, TRUE_ROTATION_RAD, atol=2e-5)
    assert np.all(fit.rms_after_mrad < 0.01)
    assert np.all(fit.rms_before_mrad > 1.0)


@pytest.mark.slow  # about 2.5 s; the positive case stays in the default suite
def test_fit_recovers_a_negative_offset_and_other_period():
    poses, rows = synthetic_kitti(n_frames=400, period=0.0987, offset=-13.3, rotation=np.array([0.02, -0.01, 0.0]))
    R_world_imu = poses[:, :3, :3] @ kitti_calibration("05").T_cam_imu[:3, :3]
    fit = fit_timing([make_window_data("syn", R_world_imu, rows[:, 3:])])
    assert abs(fit.frame_period_s - 0.0987) < 2e-7
    assert abs(fit.image_row_offset + 13.3) < 2e-3
    np.testing.assert_allclose(fit.rotation_correction_rad, [0.02, -0.01, 0.0], atol=2e-5)


def test_gyro_scale_errors_recover_a_known_scale_under_a_bias():
    """A gyro that reads (1 + s) times the true rate plus a constant bias: the per-axis fit gives s back to first
    order (the window residual couples the axes at second order: 6e-4 on this drive that yaws 1.3 rad in a 10-frame
    window, against the real sequences' spread of 3e-3 to 1.2e-2)."""
    poses, rows = synthetic_kitti()
    scale, bias = np.array([-0.01, -0.03, 0.004]), np.array([2e-4, -1e-4, 3e-4])
    gyro = (1.0 + scale) * rows[:, 3:] + bias
    R_world_imu = poses[:, :3, :3] @ kitti_calibration("05").T_cam_imu[:3, :3]
    data = make_window_data("syn", R_world_imu, gyro)
    np.testing.assert_allclose(gyro_scale_errors(data, TRUE_PERIOD_S, TRUE_OFFSET_ROWS, TRUE_ROTATION_RAD), scale,
                               atol=1e-3)
    exact = make_window_data("syn", R_world_imu, rows[:, 3:])
    np.testing.assert_allclose(gyro_scale_errors(exact, TRUE_PERIOD_S, TRUE_OFFSET_ROWS, TRUE_ROTATION_RAD), 0.0,
                               atol=1e-5)


@pytest.mark.slow  # about 4 s
def test_calibrate_command_on_synthetic_layout_with_a_masked_gap(tmp_path, capsys):
    """The whole command: files in the KITTI layout, a corrupted stretch marked invalid by frame_valid."""
    poses, rows = synthetic_kitti()
    valid = np.ones(599, np.uint8)
    valid[300:310] = 0
    rows[3001:3100, 3:] += 0.5  # garbage inside the masked intervals: must be left out
    write_layout(tmp_path, "05", poses, rows, valid)
    out = tmp_path / "calib" / "imu.yaml"
    assert main(["calibrate", "--data", str(tmp_path), "--seqs", "05", "--out", str(out)]) == 0
    timing = load_imu_timing(out)
    assert abs(timing.frame_period_s - TRUE_PERIOD_S) < 2e-7
    assert abs(timing.image_row_offset - TRUE_OFFSET_ROWS) < 2e-3
    np.testing.assert_allclose(timing.rotation_correction_rad, TRUE_ROTATION_RAD, atol=2e-5)
    assert timing.rows_per_frame == 10 and timing.source.startswith("hybrid-vio calibrate --data")
    text = capsys.readouterr().out
    assert "frame period       0.104140 s" in text and "image row offset   6.400 rows" in text


def test_calibrate_refuses_test_sequences(tmp_path, capsys):
    code = main(["calibrate", "--data", str(tmp_path), "--seqs", "05", "09", "--out", str(tmp_path / "c.yaml")])
    assert code == 2 and "test split" in capsys.readouterr().err
    assert not (tmp_path / "c.yaml").exists()


def test_calibrate_sequence_without_imu(tmp_path, capsys):
    poses, _ = synthetic_kitti(n_frames=50)
    write_kitti_poses(tmp_path / "poses" / "06.txt", poses)
    code = main(["calibrate", "--data", str(tmp_path), "--seqs", "06", "--out", str(tmp_path / "c.yaml")])
    err = capsys.readouterr().err
    assert code == 2 and "sequence 06 has no IMU" in err and len(err.strip().splitlines()) == 1


def test_straight_drive_is_refused():
    """No rotation about two axes: the correction is not observable, and the fit must say so, not guess."""
    t = np.arange(200) * 0.1
    R = Rotation.from_euler("z", (0.1 * t)[:, None]).as_matrix()
    gyro = np.tile([0.0, 0.0, 0.1], (1991, 1))
    from hybrid_vio.errors import HybridVioError
    with pytest.raises(HybridVioError, match="not observable"):
        fit_timing([make_window_data("flat", R, gyro)])


# ---------------------------------------------------------------- real KITTI
@pytest.mark.slow  # about 2.9 s
def test_fit_on_part_of_a_real_training_sequence(kitti_dir):
    """Seq 07, frames 0-699: the fit lands on the published measurement (data README) and cuts the error."""
    data = sequence_window_data(kitti_dir, "07", frames=(0, 700))
    fit = fit_timing([data])
    assert abs(fit.frame_period_s - 0.10414) < 5e-4
    assert abs(fit.image_row_offset - 6.4) < 0.3
    np.testing.assert_allclose(fit.rotation_correction_rad[:2], [-7.8e-3, -4.3e-3], atol=1e-3)
    assert np.all(fit.rms_after_mrad < 0.5 * fit.rms_before_mrad)
    assert fit.rms_after_mrad[2] < 0.2 * fit.rms_before_mrad[2]


def test_the_shipped_calibration_holds_every_field_calibrate_writes():
    written = yaml.safe_load(SHIPPED.read_text())  # `calibrate` writes the fields in their order (sort_keys=False)
    assert list(written) == [f.name for f in dataclasses.fields(KittiImuTiming)]


def test_shipped_calibration_reduces_gyro_error_on_a_training_sequence(kitti_dir):
    timing = load_imu_timing(SHIPPED)
    assert timing.source.startswith("hybrid-vio calibrate") and "--seqs 05 06 07 08" in timing.source
    data = [sequence_window_data(kitti_dir, "06", frames=(0, 600))]
    before, _ = residual_stats_mrad(data, 0.1, 0.0, np.zeros(3))
    after, _ = residual_stats_mrad(data, timing.frame_period_s, timing.image_row_offset,
                                   np.array(timing.rotation_correction_rad))
    assert np.all(after < 0.5 * before), (before, after)
    assert np.all(after < 1.0)


def test_shipped_calibration_through_the_odometry_loader(kitti_dir):
    """The file's conventions agree with load_kitti_odometry's: with its row times and its corrected T_cam_imu,
    an independent integration (fine time grid, rate interpolated in time) gives the same window residuals as the
    fit's own integration, and far smaller ones than with the nominal timing."""
    from hybrid_vio.calibration import GyroWindowData, window_residuals
    from hybrid_vio.datasets.kitti import load_kitti_odometry

    starts = np.arange(10, 600, 10)

    def loader_residuals(timing):
        s = load_kitti_odometry(kitti_dir, "07", imu_timing=timing, with_images=False)
        R_ci = s.calib.T_cam_imu[:3, :3]
        t = np.linspace(s.cam_t_s[starts], s.cam_t_s[starts + 10], 2001, axis=1)  # (K, 2001)
        mid = 0.5 * (t[:, 1:] + t[:, :-1])
        w = np.stack([np.interp(mid, s.imu.t_s, s.imu.gyro_rad_s[:, i]) for i in range(3)], axis=-1)
        inc = w * np.diff(t, axis=1)[..., None]
        R_gyro = Rotation.identity(len(starts))
        for step in range(inc.shape[1]):
            R_gyro = R_gyro * Rotation.from_rotvec(inc[:, step])
        R = s.gt.poses[:, :3, :3] @ R_ci
        R_rel = np.swapaxes(R[starts], 1, 2) @ R[starts + 10]
        return 1e3 * (Rotation.from_matrix(R_rel).inv() * R_gyro).as_rotvec()

    shipped = load_imu_timing(SHIPPED)
    before = loader_residuals(KittiImuTiming())
    after = loader_residuals(shipped)
    rms_before, rms_after = np.sqrt(np.mean(before ** 2, axis=0)), np.sqrt(np.mean(after ** 2, axis=0))
    assert np.all(rms_after < 0.5 * rms_before), (rms_before, rms_after)

    poses = np.loadtxt(kitti_dir / "poses" / "07.txt").reshape(-1, 3, 4)[:, :, :3]
    gyro = scipy.io.loadmat(kitti_dir / "imu" / "07.mat")["imu_data_interp"][:, 3:]
    R_n = poses @ kitti_calibration("07").T_cam_imu[:3, :3]
    data = GyroWindowData("07", gyro, np.swapaxes(R_n[starts], 1, 2) @ R_n[starts + 10], starts, 10, 10)
    own = 1e3 * window_residuals(data, shipped.frame_period_s, shipped.image_row_offset,
                                 np.array(shipped.rotation_correction_rad))
    np.testing.assert_allclose(after, own, atol=0.02)


def test_white_noise_density_recovers_a_known_density_under_smooth_motion_and_a_filled_hole():
    from hybrid_vio.calibration import white_noise_density
    rng = np.random.default_rng(4)
    dt, density = 0.0104, np.array([2e-3, 5e-3, 1e-2])
    t = dt * np.arange(20000)
    motion = np.stack([np.sin(0.7 * t), 3 * np.cos(0.2 * t), 0.5 * t], axis=1)  # car-like, far below 48 Hz
    x = motion + rng.normal(0.0, 1.0, (len(t), 3)) * density / np.sqrt(dt)
    x[5000:5200] = np.linspace(x[5000], x[5199], 200)  # a stretch a recorder filled by interpolation
    np.testing.assert_allclose(white_noise_density(t, x), density, rtol=0.03)
    with pytest.raises(Exception, match="white_noise_density"):
        white_noise_density(t[:2], x[:2])


def test_the_simulated_kitti_imu_has_the_white_noise_of_the_real_training_imu(kitti_dir):
    """The stand-in for the held-back 09/10 IMU (synthetic.config.kitti_oxts_imu) against the real OXTS of the
    training sequences: within a factor 2 of the median per-axis density (vibration makes x and y noisier than z)."""
    from hybrid_vio.calibration import white_noise_density
    from hybrid_vio.datasets.kitti import load_kitti_odometry
    from hybrid_vio.synthetic.config import kitti_oxts_imu
    acc, gyr = [], []
    for name in ("00", "01", "02", "04", "05", "06", "07", "08"):
        seq = load_kitti_odometry(kitti_dir, name, with_images=False)
        acc.append(white_noise_density(seq.imu.t_s, seq.imu.accel_m_s2))
        gyr.append(white_noise_density(seq.imu.t_s, seq.imu.gyro_rad_s))
    sim = kitti_oxts_imu()
    assert 0.5 < sim.accel_noise_density / np.median(acc) < 2.0
    assert 0.5 < sim.gyro_noise_density / np.median(gyr) < 2.0
    # the graph's noise model (configs/graph/kitti.yaml, 1 s prediction errors) is far above the samples' noise
    assert np.median(acc) < 0.05 / 10 and np.median(gyr) < 8.75e-4 / 5


def test_the_simulated_kitti_imu_has_the_gyro_scale_error_of_the_real_training_imu(kitti_dir):
    """The twin's mean gyro scale error (synthetic.config.kitti_oxts_imu) against the real OXTS of two training
    sequences: each sequence's measured scale error lies within 3 of the twin's per-sequence sigmas of its mean."""
    from hybrid_vio.synthetic.config import kitti_oxts_imu
    from hybrid_vio.synthetic.generate import resolve_kitti_timing
    timing, _ = resolve_kitti_timing(None)
    twin = kitti_oxts_imu()
    for name in ("01", "06"):
        real = gyro_scale_errors(sequence_window_data(kitti_dir, name), timing.frame_period_s,
                                 timing.image_row_offset, np.array(timing.rotation_correction_rad))
        assert np.all(np.abs(real - np.array(twin.gyro_scale_error)) < 3 * np.array(twin.gyro_scale_error_sigma)), name


@pytest.mark.parametrize("extra, says", [
    (["--rows-per-frame", "5"], "04.mat: 2701 IMU rows do not follow 271 frames at 5 rows per frame"),
    (["--max-offset-rows", "150"], "--max-offset-rows must be at most 10 frames of rows (100), got 150"),
])
def test_calibrate_refuses_a_row_layout_the_file_does_not_have(kitti_dir, tmp_path, capsys, extra, says):
    """--rows-per-frame 5 on a 10-row file used to fit every parameter onto its bound and exit 0."""
    out = tmp_path / "timing.yaml"
    code = main(["calibrate", "--data", str(kitti_dir), "--seqs", "04", "--out", str(out), *extra])
    err = capsys.readouterr().err
    assert code == 2 and says in err and len(err.strip().splitlines()) == 1, err
    assert not out.exists()


def test_generate_renders_a_sequence_named_twice_once(kitti_dir, tmp_path, capsys):
    import json
    out = tmp_path / "motion"
    assert main(["generate", "--kitti-motion", str(kitti_dir), "--seqs", "04", "04", "--max-frames", "4", "--out",
                 str(out), "--no-progress"]) == 0
    assert "wrote 1 sequence(s)" in capsys.readouterr().out
    assert [s["name"] for s in json.loads((out / "generation.json").read_text())["sequences"]] == ["04"]
