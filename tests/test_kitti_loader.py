"""KITTI odometry layout: the real ground truth + IMU, and a write -> load round trip of every file of the layout;
what the loader drops or marks at its boundary (non-increasing times, NaN rows, upsampled IMU) and when the
built-in KITTI calibration may stand in for a missing calib.yaml."""
import logging

import cv2
import numpy as np
import pytest
import scipy.io
import yaml
from scipy.spatial.transform import Rotation

from hybrid_vio.conventions import make_transform, so3_exp
from hybrid_vio.datasets.kitti import (KittiImuTiming, default_imu_timing_file, kitti_calibration, load_imu_timing,
                                       load_kitti_odometry, write_kitti_sequence)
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
    # no gap; the one stretch of rows upsampled from 10 Hz is the only IMU-invalid part
    np.testing.assert_array_equal(seq.imu_interval_valid, ~seq.imu_interval_upsampled)
    assert seq.imu_period_s == pytest.approx(0.01)


def brute_force_upsampled(rows, row_t, cam_t):
    """Intervals using a row (inside, or bracketing the interval: the last at or before its start, the first at or
    after its end) of a 10-row block whose inner rows equal the straight line between its end rows (to 1e-9)."""
    filled = np.zeros(len(rows), bool)
    for b in range((len(rows) - 1) // 10):
        line = rows[10 * b] + (rows[10 * b + 10] - rows[10 * b]) * (np.arange(11) / 10)[:, None]
        if np.abs(rows[10 * b:10 * b + 11] - line).max() < 1e-9:
            filled[10 * b + 1:10 * b + 10] = True
    out = []
    for a, b in zip(cam_t[:-1], cam_t[1:]):
        before, after = np.flatnonzero(row_t <= a), np.flatnonzero(row_t >= b)
        first = before[-1] if len(before) else 0
        last = after[0] if len(after) else len(rows) - 1
        out.append(bool(filled[first:last + 1].any()))
    return np.array(out)


@pytest.mark.parametrize("seq_name, frames", [("05", 2761), ("07", 1101)])
def test_upsampled_imu_stretches_are_marked_on_the_shipped_timing(kitti_dir, seq_name, frames):
    """../shared/data/kitti/README.md: about 1.6 s of 05's rows are upsampled from 10 Hz; 07 has none."""
    timing = load_imu_timing(default_imu_timing_file())
    seq = load_kitti_odometry(kitti_dir, seq_name, imu_timing=timing, with_images=False)
    rows = scipy.io.loadmat(kitti_dir / "imu" / f"{seq_name}.mat")["imu_data_interp"]
    expected = brute_force_upsampled(rows, timing.row_times(len(rows)), seq.cam_t_s)
    np.testing.assert_array_equal(seq.imu_interval_upsampled, expected)
    flagged = np.flatnonzero(seq.imu_interval_upsampled)
    if seq_name == "05":
        assert 12 <= len(flagged) <= 20 and flagged.max() - flagged.min() == len(flagged) - 1
    else:
        assert len(flagged) == 0
    # image k at row 10 k + 6.4: the last frame lies after the last row, so only its interval is not covered
    np.testing.assert_array_equal(seq.imu_interval_valid[:-1], ~seq.imu_interval_upsampled[:-1])
    assert seq.imu_interval_sampled[:-1].all() and not seq.imu_interval_sampled[-1]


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
    path.write_text("rotation_correction_rad: [3, 0, 0]\n")  # the fit's bound: a residual, not a mounting
    with pytest.raises(HybridVioError, match=r"rotation_correction_rad must be within \+-0.2 rad per component"):
        load_imu_timing(path)
    with pytest.raises(ValueError, match="rotation_correction_rad must be within"):  # the API: a NaN anywhere
        KittiImuTiming(rotation_correction_rad=(0.0, float("nan"), 0.0))


@pytest.mark.parametrize("imu_source, flagged", [("real", [2]), ("simulated", [])])
def test_upsampled_rows_of_a_real_imu_file_are_marked(tmp_path, imu_source, flagged):
    """Block 2 (rows 20..30) filled by linear interpolation: in a real IMU file interval 2 uses its inner rows
    (nominal timing: interval k is rows 10 k .. 10 k + 10, its end rows on the frame times bracket it), in a
    simulated one nothing is flagged (the generator never upsamples)."""
    cam_t, poses, imu_rows, calib, _ = small_sequence()
    imu_rows[21:30] = imu_rows[20] + (imu_rows[30] - imu_rows[20]) * (np.arange(1, 10) / 10.0)[:, None]
    write_kitti_sequence(tmp_path, "00", cam_t_s=cam_t, poses_T_world_cam=poses, calib=calib, imu_rows=imu_rows,
                         imu_source=imu_source)
    seq = load_kitti_odometry(tmp_path, "00")
    expected = brute_force_upsampled(imu_rows, seq.imu.t_s, seq.cam_t_s) if imu_source == "real" else np.zeros(5, bool)
    np.testing.assert_array_equal(seq.imu_interval_upsampled, expected)
    assert np.flatnonzero(expected).tolist() == flagged
    np.testing.assert_array_equal(seq.imu_interval_valid, ~expected)
    assert len(seq.imu) == len(imu_rows)  # the samples stay: the network can still read them


@pytest.fixture
def boundary_log(caplog):
    caplog.set_level(logging.WARNING, logger="hybrid_vio.sanitize")
    return lambda: [r.getMessage() for r in caplog.records if r.name == "hybrid_vio.sanitize"]


@pytest.mark.parametrize("edit, dropped", [
    (lambda t: np.insert(np.delete(t, 3), 3, t[2]), [3]),   # row 4 repeats row 3's time
    (lambda t: np.where(np.arange(len(t)) == 4, t[1], t), [4]),  # row 5 goes back in time
])
def test_non_increasing_rows_of_times_txt_are_dropped_with_their_poses_and_images(tmp_path, boundary_log, edit,
                                                                                 dropped):
    cam_t, poses, imu_rows, calib, images = small_sequence()
    write_kitti_sequence(tmp_path, "00", cam_t_s=cam_t, poses_T_world_cam=poses, calib=calib, imu_rows=imu_rows,
                         imu_source="simulated", images=images)
    times = tmp_path / "sequences" / "00" / "times.txt"
    times.write_text("".join(f"{t:.6f}\n" for t in edit(cam_t)))
    seq = load_kitti_odometry(tmp_path, "00")
    kept = [k for k in range(len(cam_t)) if k not in dropped]
    np.testing.assert_allclose(seq.cam_t_s, edit(cam_t)[kept])
    np.testing.assert_allclose(seq.gt.poses, poses[kept], atol=1e-8)
    for i, k in enumerate(kept):
        np.testing.assert_array_equal(seq.images.read(i), images[k][1])
    (message,) = boundary_log()
    assert f"{times}" in message and f"dropped 1 of {len(cam_t)} camera frames" in message
    assert f"first: line {dropped[0] + 1}" in message


def test_nan_imu_rows_are_dropped_with_one_warning(tmp_path, boundary_log):
    cam_t, poses, imu_rows, calib, _ = small_sequence()
    imu_rows[[7, 33, 34], [1, 4, 0]] = np.nan
    write_kitti_sequence(tmp_path, "00", cam_t_s=cam_t, poses_T_world_cam=poses, calib=calib, imu_rows=imu_rows,
                         imu_source="simulated")
    seq = load_kitti_odometry(tmp_path, "00")
    assert len(seq.imu) == len(imu_rows) - 3
    (message,) = boundary_log()
    assert "imu/00.mat: dropped 3 of 51 IMU samples (3 not finite" in message
    # a lone missing row is bridged, two in a row (33, 34 in interval 3) make a gap
    np.testing.assert_array_equal(seq.imu_interval_valid, [True, True, True, False, True])


def _real_kitti_like(root, image_size):
    """Sequence 00 (a real KITTI number) without calib.yaml, with one image of the given (width, height)."""
    cam_t, poses, imu_rows, calib, _ = small_sequence()
    write_kitti_sequence(root, "00", cam_t_s=cam_t, poses_T_world_cam=poses, calib=calib, imu_rows=imu_rows,
                         imu_source="real")
    (root / "sequences" / "00" / "calib.yaml").unlink()
    folder = root / "sequences" / "00" / "image_0"
    folder.mkdir(parents=True)
    cv2.imwrite(str(folder / "000000.png"), np.zeros(image_size[::-1], np.uint8))


def test_real_kitti_images_may_use_the_built_in_calibration(tmp_path):
    _real_kitti_like(tmp_path, (1241, 376))  # sequence 00's camera
    seq = load_kitti_odometry(tmp_path, "00")
    assert seq.calib.camera == kitti_calibration("00").camera and "KITTI raw calibration" in seq.calib.source


def test_images_of_another_size_refuse_the_built_in_calibration(tmp_path):
    _real_kitti_like(tmp_path, (192, 64))  # rendered: a generated folder that lost its calib.yaml
    with pytest.raises(HybridVioError, match=r"calib.yaml: no calibration file, and the images are 192x64, not "
                                             r"the 1241x376 of KITTI sequence 00's camera"):
        load_kitti_odometry(tmp_path, "00")


def test_a_generated_folder_refuses_the_built_in_calibration(tmp_path):
    _real_kitti_like(tmp_path, (1241, 376))
    (tmp_path / "generation.json").write_text('{"source": "kitti-motion"}')
    with pytest.raises(HybridVioError, match="no calibration file in a generated folder"):
        load_kitti_odometry(tmp_path, "00", with_images=False)


def test_a_missing_sequence_is_named_as_such(tmp_path):
    cam_t, poses, _, calib, _ = small_sequence()
    write_kitti_sequence(tmp_path, "00", cam_t_s=cam_t, poses_T_world_cam=poses, calib=calib)
    with pytest.raises(HybridVioError, match=r"no sequence 07 here \(no poses/07.txt, no sequences/07/\)"):
        load_kitti_odometry(tmp_path, "07")


def test_imu_source_says_what_the_loader_takes_the_imu_for(tmp_path):
    from hybrid_vio.datasets.kitti import imu_source, write_sequence_calib
    assert imu_source(tmp_path, "09") == "none"  # no imu/09.mat
    (tmp_path / "imu").mkdir()
    (tmp_path / "imu" / "09.mat").write_bytes(b"")
    assert imu_source(tmp_path, "09") == "real"  # a KITTI folder of its own: no calib.yaml
    for source in ("simulated", "real"):
        write_sequence_calib(tmp_path, "09", kitti_calibration("09"), KittiImuTiming(), source)
        assert imu_source(tmp_path, "09") == source


# ---------------------------------------------------------------- the input boundary (review of 2026-12-24)
def _sequence_with_mat(tmp_path, **variables):
    cam_t, poses, imu_rows, calib, _ = small_sequence()
    write_kitti_sequence(tmp_path, "00", cam_t_s=cam_t, poses_T_world_cam=poses, calib=calib, imu_rows=imu_rows,
                         imu_source="simulated")
    scipy.io.savemat(tmp_path / "imu" / "00.mat", {"imu_data_interp": imu_rows, **variables})
    return imu_rows


@pytest.mark.parametrize("variables, message", [
    ({"imu_data_interp": "hello"}, "imu_data_interp must be a real numeric array, got an array of dtype <U5"),
    ({"imu_data_interp": np.ones((51, 6)) + 1j}, "got an array of dtype complex128"),
    ({"imu_data_interp": {"a": np.ones((51, 6))}}, "imu_data_interp must be a real numeric array"),
    ({"frame_valid": np.ones((1, 4), np.uint8)}, "frame_valid must have one entry per IMU row interval (5 for 51 rows "
                                                 "of 10 per frame), has 4"),
    ({"frame_valid": np.ones((1, 100), np.uint8)}, "has 100"),
    ({"frame_valid": np.full((1, 5), np.nan)}, "frame_valid must hold 0 (gap) or 1 (measured) only"),
    ({"frame_valid": "abcde"}, "frame_valid must be a real numeric array"),
])
def test_mat_variables_that_are_not_what_the_loader_reads_are_named(tmp_path, variables, message):
    _sequence_with_mat(tmp_path, **variables)
    with pytest.raises(HybridVioError) as err:
        load_kitti_odometry(tmp_path, "00")
    assert str(err.value).startswith(str(tmp_path / "imu" / "00.mat") + ": ") and message in str(err.value)


def test_a_frame_valid_of_the_right_length_marks_its_gaps(tmp_path):
    _sequence_with_mat(tmp_path, frame_valid=np.array([[1, 0, 1, 1, 1]], np.uint8))
    np.testing.assert_array_equal(load_kitti_odometry(tmp_path, "00").imu_interval_valid, [1, 0, 1, 1, 1])


def test_an_extrinsic_that_is_not_rigid_is_named_with_its_file(tmp_path):
    cam_t, poses, _, calib, _ = small_sequence()
    write_kitti_sequence(tmp_path, "00", cam_t_s=cam_t, poses_T_world_cam=poses, calib=calib)
    path = tmp_path / "sequences" / "00" / "calib.yaml"
    data = yaml.safe_load(path.read_text())
    data["T_cam_imu"][0] = 2.0
    path.write_text(yaml.safe_dump(data))
    with pytest.raises(HybridVioError, match=r"00/calib.yaml, key 'T_cam_imu': T_cam_imu's rotation block is not a "
                                             r"rotation \(\|R\^T R - I\| = "):
        load_kitti_odometry(tmp_path, "00")
