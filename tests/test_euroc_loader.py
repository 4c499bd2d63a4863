"""EuRoC ASL loader on the real V1_01 clip: gyro integration agrees with the ground-truth relative rotation."""
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from hybrid_vio.conventions import rotation_angle, se3_inverse
from hybrid_vio.datasets.euroc import load_euroc
from hybrid_vio.errors import HybridVioError


@pytest.fixture(scope="module")
def clip(euroc_clip_dir):
    return load_euroc(euroc_clip_dir)


def test_clip_contents(clip):
    assert len(clip) == 185 and len(clip.imu) == 29120
    assert clip.imu.rate_hz == pytest.approx(200.0, rel=1e-3)
    assert clip.calib.camera.width == 752 and len(clip.calib.camera.distortion) == 4
    assert clip.images.read(0).shape == (480, 752)
    assert clip.imu_noise["gyroscope_noise_density"] == pytest.approx(1.6968e-4)


def integrate_gyro(imu, t0, t1, bias):
    """Rotation R_imu(t0)_imu(t1) from gyro samples, zero-order hold, clipped to [t0, t1]."""
    t = imu.t_s
    i0, i1 = np.searchsorted(t, t0, "right") - 1, np.searchsorted(t, t1, "left")
    edges = np.clip(t[i0:i1 + 1], t0, t1)
    R = np.eye(3)
    for k in range(len(edges) - 1):
        R = R @ Rotation.from_rotvec((imu.gyro_rad_s[i0 + k] - bias) * (edges[k + 1] - edges[k])).as_matrix()
    return R


def test_gyro_matches_ground_truth_rotation_between_frames(clip):
    # As ../shared/data/euroc/README.md: over the moving segment, 0.05 deg mean, 0.14 deg worst.
    T_imu_cam = se3_inverse(clip.calib.T_cam_imu)
    rel = clip.gt.relative()
    errors = []
    for k in range(len(clip) - 1):
        t0, t1 = clip.cam_t_s[k], clip.cam_t_s[k + 1]
        if t1 - t0 > 0.06 or t0 < 1403715285.0:  # the moving segment, no image gap
            continue
        R_gt_imu = T_imu_cam[:3, :3] @ rel[k][:3, :3] @ T_imu_cam[:3, :3].T
        R_gyro = integrate_gyro(clip.imu, t0, t1, clip.gt_states["gyro_bias_rad_s"][k])
        errors.append(np.degrees(rotation_angle(R_gyro.T @ R_gt_imu)))
    assert len(errors) == 89
    assert np.mean(errors) < 0.08 and np.max(errors) < 0.2
    mean_rotation = np.mean([np.degrees(rotation_angle(r[:3, :3])) for r in rel[95:]])
    assert mean_rotation > 5 * np.mean(errors)  # the check is not trivially met by a still drone


def test_bad_imu_line_is_named(tmp_path, euroc_clip_dir):
    import shutil
    dst = tmp_path / "clip"
    shutil.copytree(euroc_clip_dir / "mav0" / "cam0", dst / "mav0" / "cam0", ignore=shutil.ignore_patterns("*.png"))
    shutil.copytree(euroc_clip_dir / "mav0" / "imu0", dst / "mav0" / "imu0")
    csv = dst / "mav0" / "imu0" / "data.csv"
    lines = csv.read_text().splitlines()
    lines[5] = lines[5].rsplit(",", 1)[0]  # one column short
    csv.write_text("\n".join(lines) + "\n")
    with pytest.raises(HybridVioError, match=r"imu0/data.csv:6: expected 7 columns, found 6"):
        load_euroc(dst)


def test_missing_camera_calibration(tmp_path):
    (tmp_path / "mav0" / "cam0").mkdir(parents=True)
    with pytest.raises(HybridVioError, match="sensor.yaml: file not found"):
        load_euroc(tmp_path)


def _lines(path):
    return path.read_text().splitlines()


def _boundary_messages(caplog):
    return [r.getMessage() for r in caplog.records if r.name == "hybrid_vio.sanitize"]


@pytest.mark.parametrize("kind", ["duplicated", "decreasing"])
def test_non_increasing_image_rows_are_dropped_and_the_rest_stays_aligned(euroc_clip_copy, clip, caplog, kind):
    csv = euroc_clip_copy / "mav0" / "cam0" / "data.csv"
    lines = _lines(csv)  # line 0 is the header
    if kind == "duplicated":
        lines.insert(11, lines[10])               # image 9 listed twice
    else:
        lines.insert(21, lines[5])                # an old row (image 4) between images 19 and 20
    csv.write_text("\n".join(lines) + "\n")
    caplog.set_level("WARNING", logger="hybrid_vio.sanitize")
    seq = load_euroc(euroc_clip_copy)
    np.testing.assert_array_equal(seq.cam_t_s, clip.cam_t_s)
    assert [p.name for p in seq.images.paths] == [p.name for p in clip.images.paths]
    np.testing.assert_allclose(seq.gt.poses, clip.gt.poses, atol=1e-12)
    np.testing.assert_array_equal(seq.gt_states["gyro_bias_rad_s"], clip.gt_states["gyro_bias_rad_s"])
    (message,) = _boundary_messages(caplog)
    assert f"{csv}: dropped 1 of 186 camera frames" in message and f"line {12 if kind == 'duplicated' else 22}" \
        in message


@pytest.mark.parametrize("rows, gap_intervals", [((43,), 0), ((43, 44), 1)])  # images at samples 0, 10, 20, ...
def test_nan_imu_rows_are_dropped_and_only_runs_make_a_gap(euroc_clip_copy, clip, caplog, rows, gap_intervals):
    csv = euroc_clip_copy / "mav0" / "imu0" / "data.csv"
    lines = _lines(csv)
    for r in rows:
        fields = lines[r + 1].split(",")
        fields[5] = "nan"
        lines[r + 1] = ",".join(fields)
    csv.write_text("\n".join(lines) + "\n")
    caplog.set_level("WARNING", logger="hybrid_vio.sanitize")
    seq = load_euroc(euroc_clip_copy, with_images=False)
    assert len(seq.imu) == len(clip.imu) - len(rows)
    np.testing.assert_array_equal(seq.imu.t_s, np.delete(clip.imu.t_s, list(rows)))
    (message,) = _boundary_messages(caplog)
    assert f"dropped {len(rows)} of {len(clip.imu)} IMU samples ({len(rows)} not finite" in message
    assert f"first: line {rows[0] + 2}" in message
    assert seq.imu_period_s == pytest.approx(0.005)  # sensor.yaml's rate_hz: 200
    assert (~seq.imu_interval_valid).sum() == gap_intervals
    assert clip.imu_interval_valid.all()


def test_a_command_s_default_sequence_is_the_euroc_folder_s_own_and_00_elsewhere(euroc_clip_dir, tmp_path):
    from hybrid_vio.datasets import load_sequence, sequence_or_default
    assert sequence_or_default(euroc_clip_dir, None) is None
    assert sequence_or_default(euroc_clip_dir / "mav0", None) is None
    assert load_sequence(euroc_clip_dir, sequence_or_default(euroc_clip_dir, None), None).name == "V1_01_clip"
    assert sequence_or_default(tmp_path, None) == "00"  # a KITTI-layout folder: the default
    assert sequence_or_default(tmp_path, "07") == "07" and sequence_or_default(euroc_clip_dir, "x") == "x"


def test_clip_distortion_model_is_read(clip):
    assert clip.calib.camera.distortion_model == "radial-tangential"
    assert clip.calib.camera.distortion == (-0.28340811, 0.07395907, 0.00019359, 1.76187114e-05)


def _cam0_yaml(tmp_path, euroc_clip_dir, model_line, coefficients_line):
    """A copy of the clip's cam0/sensor.yaml with its distortion lines replaced (None: the line left out)."""
    lines = (euroc_clip_dir / "mav0" / "cam0" / "sensor.yaml").read_text().splitlines()
    lines = [line for line in lines if not line.startswith(("distortion_model", "distortion_coefficients"))]
    lines += [line for line in (model_line, coefficients_line) if line is not None]
    mav0 = tmp_path / "mav0"
    (mav0 / "cam0").mkdir(parents=True)
    (mav0 / "cam0" / "sensor.yaml").write_text("\n".join(lines) + "\n")
    return mav0


@pytest.mark.parametrize("model_line, coefficients_line, model, n", [
    ("distortion_model: equidistant", "distortion_coefficients: [0.1, 0.01, -0.002, 0.0003]", "equidistant", 4),
    ("distortion_model: radtan", "distortion_coefficients: [0.1, 0.01, 0.0, 0.0]", "radial-tangential", 4),
    (None, "distortion_coefficients: [0.1, 0.01, 0.0, 0.0, 0.001]", "radial-tangential", 5),  # EuRoC's default
    (None, None, "none", 0),
    ("distortion_model: none", "distortion_coefficients: []", "none", 0),
    ("distortion_model: none", "distortion_coefficients: [0.0, 0.0, 0.0, 0.0]", "none", 4),  # zeros: no distortion
    ("distortion_model: radial-tangential", "distortion_coefficients: []", "radial-tangential", 0),
])
def test_distortion_model_goes_with_its_coefficients(tmp_path, euroc_clip_dir, model_line, coefficients_line, model,
                                                     n):
    from hybrid_vio.datasets.euroc import read_camera_calibration
    camera, _ = read_camera_calibration(_cam0_yaml(tmp_path, euroc_clip_dir, model_line, coefficients_line))
    assert camera.distortion_model == model and len(camera.distortion) == n


@pytest.mark.parametrize("model_line, coefficients_line, message", [
    ("distortion_model: fov", "distortion_coefficients: [0.9]", "unknown distortion model 'fov'"),
    ("distortion_model: equidistant", "distortion_coefficients: [0.1, 0.01, 0.0, 0.0, 0.001]",
     "distortion model 'equidistant' takes 4 coefficients, got 5"),
    ("distortion_model: radial-tangential", "distortion_coefficients: [0.1, 0.01, 0.0]",
     "distortion model 'radial-tangential' takes 4 or 5 coefficients, got 3"),
])
def test_distortion_that_does_not_fit_its_model_is_refused(tmp_path, euroc_clip_dir, model_line, coefficients_line,
                                                           message):
    from hybrid_vio.datasets.euroc import read_camera_calibration
    mav0 = _cam0_yaml(tmp_path, euroc_clip_dir, model_line, coefficients_line)
    with pytest.raises(HybridVioError, match=message) as err:
        read_camera_calibration(mav0)
    assert str(mav0 / "cam0" / "sensor.yaml") in str(err.value)


def test_intrinsics_with_coefficients_and_no_model_read_them_as_radial_tangential():
    """As EuRoC and Kalibr do, and as the project's calib.yaml files written before the model was kept mean."""
    from hybrid_vio.sequence import CameraIntrinsics
    assert CameraIntrinsics(5.0, 5.0, 3.0, 2.0, 8, 6, (0.1, 0.01, 0.0, 0.0)).distortion_model == "radial-tangential"
    assert CameraIntrinsics(5.0, 5.0, 3.0, 2.0, 8, 6).distortion_model == "none"
    assert CameraIntrinsics(5.0, 5.0, 3.0, 2.0, 8, 6, (0.0,) * 4, "none").distortion == (0.0,) * 4
    as_array = CameraIntrinsics(5.0, 5.0, 3.0, 2.0, 8, 6, np.array([0.1, 0.01, 0.0, 0.0]))  # coefficients as numpy
    assert as_array == CameraIntrinsics(5.0, 5.0, 3.0, 2.0, 8, 6, (0.1, 0.01, 0.0, 0.0), "radtan")



# ---------------------------------------------------------------- the input boundary (review of 2026-12-24)
def _replace_in(path, old, new):
    text = path.read_text()
    assert old in text, (path, old)
    path.write_text(text.replace(old, new, 1))


def test_the_official_ground_truth_that_starts_after_cam0_leaves_the_first_images_out(euroc_clip_copy, euroc_clip_dir,
                                                                                      clip, caplog):
    """The clip's original EuRoC ground truth (200 Hz) starts at 1403715274.307 s, a second after cam0, as in an
    official ASL download: the images before it are left out with a warning, the others load on that truth."""
    from decimal import Decimal
    rows = ["#timestamp,px,py,pz,qw,qx,qy,qz"]
    for line in (euroc_clip_dir / "groundtruth_euroc_original_200hz_tum.txt").read_text().splitlines():
        if line and not line.startswith("#"):
            t, x, y, z, qx, qy, qz, qw = line.split()
            rows.append(f"{int(Decimal(t) * 10**9)},{x},{y},{z},{qw},{qx},{qy},{qz}")
    gt_csv = euroc_clip_copy / "mav0" / "state_groundtruth_estimate0" / "data.csv"
    gt_csv.write_text("\n".join(rows) + "\n")
    with caplog.at_level("WARNING"):
        seq = load_euroc(euroc_clip_copy)
    first_gt_s = int(Decimal(rows[1].split(",")[0])) * 1e-9
    kept = clip.cam_t_s >= first_gt_s
    assert 0 < (~kept).sum() < len(kept)
    np.testing.assert_array_equal(seq.cam_t_s, clip.cam_t_s[kept])
    assert [p.name for p in seq.images.paths] == [p.name for p, k in zip(clip.images.paths, kept) if k]
    assert f"{(~kept).sum()} of {len(kept)} images lie outside the ground truth's time span" in caplog.text
    # both truths are of the same flight: camera positions within a few cm of the re-estimate's
    assert np.abs(seq.gt.poses[:, :3, 3] - clip.gt.poses[kept, :3, 3]).max() < 0.1


def test_ground_truth_that_covers_no_image_is_refused(euroc_clip_copy):
    gt_csv = euroc_clip_copy / "mav0" / "state_groundtruth_estimate0" / "data.csv"
    lines = gt_csv.read_text().splitlines()
    gt_csv.write_text("\n".join(lines[:1] + [lines[1]]) + "\n")
    with pytest.raises(HybridVioError, match="state_groundtruth_estimate0/data.csv: the ground truth holds 1 pose"):
        load_euroc(euroc_clip_copy)
    shifted = [lines[0]] + [str(int(r.split(",", 1)[0]) - 10**12) + "," + r.split(",", 1)[1] for r in lines[1:]]
    gt_csv.write_text("\n".join(shifted) + "\n")
    with pytest.raises(HybridVioError, match=r"data.csv: the ground truth \(1403714273.262 to .* s\) covers none of "
                                             r"the images \(1403715273.262 to 1403715289.712 s\)"):
        load_euroc(euroc_clip_copy)


def test_an_imu_in_another_unit_or_clock_is_refused_naming_both_spans(euroc_clip_copy):
    csv = euroc_clip_copy / "mav0" / "imu0" / "data.csv"
    lines = csv.read_text().splitlines()
    in_seconds = [lines[0]] + [f"{int(r.split(',', 1)[0]) // 10**9}," + r.split(",", 1)[1] for r in lines[1:]]
    csv.write_text("\n".join(in_seconds) + "\n")
    with pytest.raises(HybridVioError, match=r"imu0/data.csv: the IMU covers none of the 184 image intervals: its "
                                             r"samples span 1.404 to 1.404 s, the images 1403715273.262"):
        load_euroc(euroc_clip_copy)
    csv.write_text("\n".join(lines[:2]) + "\n")
    with pytest.raises(HybridVioError, match="imu0/data.csv: the IMU holds 1 usable sample"):
        load_euroc(euroc_clip_copy)


@pytest.mark.parametrize("sensor, old, new, message", [
    ("imu0", "data: [1.0, 0.0, 0.0, 0.0,", "data: [.nan, 0.0, 0.0, 0.0,", "imu0/sensor.yaml: T_BS has a value that is NaN"),
    ("imu0", "data: [1.0, 0.0, 0.0, 0.0,", "data: [2.0, 0.0, 0.0, 0.0,",
     r"imu0/sensor.yaml: T_BS's rotation block is not a rotation"),
    ("imu0", "rate_hz: 200", "rate_hz: .inf", "key 'rate_hz': rate_hz must be a finite number > 0, got inf"),
    ("imu0", "gyroscope_noise_density: 1.6968e-04", "gyroscope_noise_density: abc",
     "imu0/sensor.yaml, key 'gyroscope_noise_density': expected a finite number >= 0, got 'abc'"),
    ("imu0", "gyroscope_noise_density: 1.6968e-04", "gyroscope_noise_density: -1",
     "key 'gyroscope_noise_density': expected a finite number >= 0, got -1"),
    ("imu0", "gyroscope_noise_density: 1.6968e-04", "gyroscope_noise_density: 1" + "0" * 400,
     "key 'gyroscope_noise_density': expected a finite number >= 0"),
    ("imu0", "rate_hz: 200", "rate_hz: 1" + "0" * 400, "key 'rate_hz': rate_hz must be a number"),
    ("cam0", "resolution: [752, 480]", "resolution: [752.7, 480]", r"resolution must be two whole numbers, got "
                                                                  r"\[752.7, 480\]"),
])
def test_sensor_files_that_are_not_what_they_say_are_named(euroc_clip_copy, sensor, old, new, message):
    _replace_in(euroc_clip_copy / "mav0" / sensor / "sensor.yaml", old, new)
    with pytest.raises(HybridVioError, match=message):
        load_euroc(euroc_clip_copy)


@pytest.mark.parametrize("edit, message", [
    (lambda b: b.replace(b"#timestamp", b"#t\xe9mestamp", 1), r"cam0/data.csv:1: not a text file"),
    (lambda b: b.replace(b"\n1403715273312143104,", "\n\u00b2,".encode(), 1),
     r"cam0/data.csv:3: timestamp is not a whole number of ns: '\u00b2'"),
])
def test_image_lists_with_bytes_or_digits_that_are_not_ascii_are_named(euroc_clip_copy, edit, message):
    csv = euroc_clip_copy / "mav0" / "cam0" / "data.csv"
    csv.write_bytes(edit(csv.read_bytes()))
    with pytest.raises(HybridVioError, match=message):
        load_euroc(euroc_clip_copy)


def test_an_empty_distortion_model_reads_as_none_given(euroc_clip_copy, clip):
    """`distortion_model:` with no value: as if the key were absent (radial-tangential with the coefficients)."""
    _replace_in(euroc_clip_copy / "mav0" / "cam0" / "sensor.yaml", "distortion_model: radial-tangential",
                "distortion_model:")
    assert load_euroc(euroc_clip_copy, with_images=False).calib.camera == clip.calib.camera
