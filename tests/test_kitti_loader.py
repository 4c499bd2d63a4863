"""KITTI odometry layout: the real ground truth + IMU, and a write -> load round trip of every file of the layout."""
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from hybrid_vio.conventions import make_transform, so3_exp
from hybrid_vio.datasets.kitti import (KittiImuTiming, kitti_calibration, load_imu_timing, load_kitti_odometry,
                                       write_kitti_sequence)
from hybrid_vio.errors import HybridVioError
from hybrid_vio.sequence import Calibration, CameraIntrinsics


def test_real_kitti_sequence_without_images(kitti_dir):
    seq = load_kitti_odometry(kitti_dir, "05", with_images=False)
    assert len(seq) == 2761 and seq.images is None
    assert len(seq.imu) == (2761 - 1) * 10 + 1  # the README's layout
    np.testing.assert_allclose(np.diff(seq.imu.t_s), 0.01, atol=1e-12)  # nominal timing by default
    # at rest-ish the accelerometer reads about +9.8 on z (specific force, z up)
    assert 9.0 < np.median(seq.imu.accel_m_s2[:, 2]) < 10.5
    # gravity estimated from truth + IMU points along camera-0's y (down) to within a few degrees
    angle = np.degrees(np.arccos(seq.gravity_world_m_s2[1] / np.linalg.norm(seq.gravity_world_m_s2)))
    assert angle < 5.0
    assert seq.imu_interval_valid.all()


def test_real_kitti_test_sequence_has_no_imu_here(kitti_dir):
    seq = load_kitti_odometry(kitti_dir, "10", with_images=False)
    assert len(seq) == 1201 and seq.gt is not None
    if not (kitti_dir / "imu" / "10.mat").exists():
        assert seq.imu is None and not seq.imu_interval_valid.any()


def test_kitti_extrinsic_constants_match_the_notes():
    # T_cam0_imu = T_cam0_velo @ T_velo_imu: the IMU's x (forward) is the camera's z, IMU z (up) is camera -y.
    T = kitti_calibration("09").T_cam_imu
    np.testing.assert_allclose(T[:3, :3] @ [1, 0, 0], [0, 0, 1], atol=0.03)
    np.testing.assert_allclose(T[:3, :3] @ [0, 0, 1], [0, -1, 0], atol=0.03)
    with pytest.raises(HybridVioError, match="no built-in KITTI calibration"):
        kitti_calibration("42")


def test_imu_timing_and_rotation_correction(kitti_dir):
    timing = KittiImuTiming(frame_period_s=0.10414, image_row_offset=6.4, rotation_correction_rad=(0.01, 0, 0))
    seq = load_kitti_odometry(kitti_dir, "07", imu_timing=timing, with_images=False)
    assert seq.imu.t_s[0] == pytest.approx(-6.4 * 0.010414)
    assert seq.cam_t_s[1] == pytest.approx(0.10414)
    nominal = kitti_calibration("07").T_cam_imu
    np.testing.assert_allclose(seq.calib.T_cam_imu[:3, :3], nominal[:3, :3] @ so3_exp(np.array([0.01, 0, 0])))


def small_sequence(n=6, rows_per_frame=10):
    rng = np.random.default_rng(2)
    cam_t = 0.1 * np.arange(n)
    poses = make_transform(Rotation.random(n, random_state=2).as_matrix(), rng.normal(0, 3, (n, 3)))
    imu_rows = rng.normal(0, 1, ((n - 1) * rows_per_frame + 1, 6))
    calib = Calibration(CameraIntrinsics(100.0, 101.0, 32.0, 16.5, 64, 32), kitti_calibration("05").T_cam_imu,
                        source="test")
    images = [(k, (rng.random((32, 64)) * 255).astype(np.uint8)) for k in range(n)]
    return cam_t, poses, imu_rows, calib, images


def test_write_then_load_round_trip(tmp_path):
    cam_t, poses, imu_rows, calib, images = small_sequence()
    valid = np.array([1, 1, 0, 1, 1], np.uint8)
    images[3] = (3, None)  # a dropped frame: no file
    write_kitti_sequence(tmp_path, "00", cam_t_s=cam_t, poses_T_world_cam=poses, calib=calib,
                         imu_rows=imu_rows, frame_valid=valid, imu_source="simulated",
                         gravity_world_m_s2=(0.0, 9.81, 0.0), images=images)
    seq = load_kitti_odometry(tmp_path, "00")
    np.testing.assert_allclose(seq.cam_t_s, cam_t)
    np.testing.assert_allclose(seq.gt.poses, poses, atol=1e-8)
    np.testing.assert_allclose(seq.calib.T_cam_imu, calib.T_cam_imu, atol=1e-12)
    assert seq.calib.camera == calib.camera
    np.testing.assert_allclose(seq.gravity_world_m_s2, [0, 9.81, 0])
    # rows strictly inside the invalid interval 2 are gone; its end rows (20, 30) belong to valid neighbours
    kept = np.setdiff1d(np.arange(len(imu_rows)), np.arange(21, 30))
    np.testing.assert_allclose(seq.imu.accel_m_s2, imu_rows[kept, :3])
    np.testing.assert_allclose(seq.imu.gyro_rad_s, imu_rows[kept, 3:])
    np.testing.assert_array_equal(seq.imu_interval_valid, [True, True, False, True, True])
    np.testing.assert_array_equal(seq.images.read(1), images[1][1])
    assert not seq.images.has(3)
    with pytest.raises(HybridVioError, match="frame 3"):
        seq.images.read(3)


def test_images_are_read_lazily(tmp_path, monkeypatch):
    cam_t, poses, imu_rows, calib, images = small_sequence()
    write_kitti_sequence(tmp_path, "01", cam_t_s=cam_t, poses_T_world_cam=poses, calib=calib, images=images)
    import cv2
    calls = []
    real = cv2.imread
    monkeypatch.setattr(cv2, "imread", lambda *a, **k: calls.append(a[0]) or real(*a, **k))
    seq = load_kitti_odometry(tmp_path, "01")
    assert calls == []  # loading reads no image
    seq.images.read(4)
    assert len(calls) == 1 and calls[0].endswith("000004.png")


def test_bad_images_are_named(tmp_path):
    cam_t, poses, _, calib, images = small_sequence()
    write_kitti_sequence(tmp_path, "02", cam_t_s=cam_t, poses_T_world_cam=poses, calib=calib, images=images)
    folder = tmp_path / "sequences" / "02" / "image_0"
    (folder / "000002.png").write_bytes((folder / "000002.png").read_bytes()[:40])  # truncated
    import cv2
    cv2.imwrite(str(folder / "000004.png"), np.zeros((10, 10), np.uint8))  # wrong size
    seq = load_kitti_odometry(tmp_path, "02")
    with pytest.raises(HybridVioError, match="000002.png, frame 2: image cannot be decoded"):
        seq.images.read(2)
    with pytest.raises(HybridVioError, match="000004.png, frame 4: image is 10x10, calibration says 64x32"):
        seq.images.read(4)


def test_bad_calibration_file_is_named(tmp_path):
    cam_t, poses, _, calib, _ = small_sequence()
    write_kitti_sequence(tmp_path, "03", cam_t_s=cam_t, poses_T_world_cam=poses, calib=calib)
    path = tmp_path / "sequences" / "03" / "calib.yaml"
    path.write_text(path.read_text().replace("imu_source:", "imu_sourse:"))
    with pytest.raises(HybridVioError, match="calib.yaml, key 'imu_sourse': unknown key"):
        load_kitti_odometry(tmp_path, "03")


def test_timing_file_round_trip_and_validation(tmp_path):
    path = tmp_path / "kitti_imu.yaml"
    path.write_text("frame_period_s: 0.10414\nimage_row_offset: 6.4\nrotation_correction_rad: [-0.0078, -0.0043, "
                    "0.0111]\nsource: test\n")
    timing = load_imu_timing(path)
    assert timing.frame_period_s == 0.10414 and timing.rotation_correction_rad == (-0.0078, -0.0043, 0.0111)
    path.write_text("frame_period_s: -1\n")
    with pytest.raises(HybridVioError, match="frame_period_s must be in"):
        load_imu_timing(path)
    path.write_text("frame_period_s: fast\n")
    with pytest.raises(HybridVioError, match="key 'frame_period_s': expected a number"):
        load_imu_timing(path)
