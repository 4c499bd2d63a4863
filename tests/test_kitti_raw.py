"""KITTI raw reader and `hybrid-vio prepare-kitti`, on raw-format drives written here from a known motion.

The motion's IMU signals are linear in time (constant yaw rate plus linearly changing rates and accelerations), so
linear interpolation reproduces them exactly: every row of the .mat must equal the closed form at its
frame-aligned instant. The raw stream is not aligned to the frames (its own start, 10 ms +- jitter), has a hole and
one timestamp that goes backwards; the expected gap mask is worked out by brute force over the intervals.
"""
from __future__ import annotations

import datetime as dt
from pathlib import Path

import numpy as np
import pytest
import scipy.io

from hybrid_vio.cli import main
from hybrid_vio.datasets.kitti import DRIVES, kitti_calibration, load_kitti_odometry, read_sequence_calib
from hybrid_vio.datasets.kitti_raw import (
    OXTS_FIELDS, align_imu_to_frames, find_drive, parse_timestamp_ns, read_calib_file, read_oxts,
    read_raw_calibration, read_timestamps)
from hybrid_vio.errors import HybridVioError

BASE = dt.datetime(2011, 9, 30, 12, 40, 42)
BASE_NS = int((BASE - dt.datetime(1970, 1, 1)).total_seconds()) * 1_000_000_000
HOLE_S = (7.0, 7.37)  # raw samples inside are missing
BACKWARDS_INDEX = 1000  # this raw sample's time is set 25 ms back

R_VELO_IMU = "9.999976e-01 7.553071e-04 -2.035826e-03 -7.854027e-04 9.998898e-01 -1.482298e-02 " \
             "2.024406e-03 1.482454e-02 9.998881e-01"
T_VELO_IMU = "-8.086759e-01 3.195559e-01 -7.997231e-01"
R_CAM_VELO = "7.027555e-03 -9.999753e-01 2.599616e-05 -2.254837e-03 -4.184312e-05 -9.999975e-01 " \
             "9.999728e-01 7.027479e-03 -2.255075e-03"
T_CAM_VELO = "-7.137748e-03 -7.482656e-02 -3.336324e-01"


def accel_truth(t_s):
    """Specific force (M, 3) [ax ay az] m/s^2 at seconds t_s from BASE."""
    t = np.asarray(t_s, float)
    return np.stack([0.5 + 0.2 * t, -0.1 * t, 9.81 + 0.05 * t], axis=1)


def gyro_truth(t_s):
    """Angular rate (M, 3) [wx wy wz] rad/s: constant yaw rate, linear roll rate."""
    t = np.asarray(t_s, float)
    return np.stack([0.01 * t, np.full_like(t, -0.02), np.full_like(t, 0.2)], axis=1)


def stamp(t_ns: int) -> str:
    seconds, ns = divmod(int(t_ns), 1_000_000_000)
    return (dt.datetime(1970, 1, 1) + dt.timedelta(seconds=seconds)).strftime("%Y-%m-%d %H:%M:%S") + f".{ns:09d}"


def packet(t_s: float) -> str:
    values = np.arange(len(OXTS_FIELDS), dtype=float) * 1.5 + 100.0  # distinct decoys in the other columns
    values[[11, 12, 13]] = accel_truth([t_s])[0]
    values[[17, 18, 19]] = gyro_truth([t_s])[0]
    values[[14, 15, 16]] = accel_truth([t_s])[0][::-1] + 3.0  # af al au: not the IMU-frame columns
    values[[20, 21, 22]] = gyro_truth([t_s])[0][::-1] - 1.0  # wf wl wu
    return " ".join(f"{v:.12e}" for v in values) + "\n"


def make_raw(root: Path, n_sync: int = 275, seed: int = 0, date: str = "2011_09_30", drive: str = "0016"):
    """Write a raw root with one date (calib files), its _sync drive (n_sync frames) and _extract drive.

    Returns (frame_t_ns (n_sync,), raw_t_ns (M,) as written).
    """
    rng = np.random.default_rng(seed)
    date_dir = root / date
    date_dir.mkdir(parents=True)
    (date_dir / "calib_imu_to_velo.txt").write_text(
        f"calib_time: 25-May-2012 16:47:16\nR: {R_VELO_IMU}\nT: {T_VELO_IMU}\n")
    (date_dir / "calib_velo_to_cam.txt").write_text(
        f"calib_time: 15-Mar-2012 11:37:16\nR: {R_CAM_VELO}\nT: {T_CAM_VELO}\n"
        "delta_f: 0.000000e+00 0.000000e+00\ndelta_c: 0.000000e+00 0.000000e+00\n")
    (date_dir / "calib_cam_to_cam.txt").write_text(
        "calib_time: 09-Jan-2012 14:00:15\ncorner_dist: 9.950000e-02\nS_00: 1.392000e+03 5.120000e+02\n"
        "S_rect_00: 1.226000e+03 3.700000e+02\n"
        "R_rect_00: 9.999280e-01 8.085985e-03 -8.866797e-03 -8.123205e-03 9.999583e-01 -4.169750e-03 "
        "8.832711e-03 4.241477e-03 9.999520e-01\n"
        "P_rect_00: 7.070912e+02 0.000000e+00 6.018873e+02 0.000000e+00 0.000000e+00 7.070912e+02 "
        "1.831104e+02 0.000000e+00 0.000000e+00 0.000000e+00 1.000000e+00 0.000000e+00\n")
    # camera frames: 103.7 ms +- 2 ms, starting 0.3 s after BASE
    frame_t_ns = BASE_NS + 300_000_000 + np.cumsum(
        np.r_[0, np.full(n_sync - 1, 103_700_000) + rng.integers(-2_000_000, 2_000_000, n_sync - 1)])
    sync = date_dir / f"{date}_drive_{drive}_sync"
    for cam in range(2):
        (sync / f"image_{cam:02d}" / "data").mkdir(parents=True)
        (sync / f"image_{cam:02d}" / "timestamps.txt").write_text("".join(stamp(t) + "\n" for t in frame_t_ns))
    # raw stream: from BASE (before the first frame) to past the last frame, 10 ms +- 0.3 ms
    m = int((frame_t_ns[-1] - BASE_NS) / 10_000_000) + 20
    raw_t_ns = BASE_NS + np.arange(m) * 10_000_000 + rng.integers(-300_000, 300_000, m)
    t_s = (raw_t_ns - BASE_NS) * 1e-9
    keep = ~((t_s > HOLE_S[0]) & (t_s < HOLE_S[1]))
    raw_t_ns = raw_t_ns[keep]
    if len(raw_t_ns) > BACKWARDS_INDEX + 1:
        raw_t_ns[BACKWARDS_INDEX] -= 25_000_000
    oxts = date_dir / f"{date}_drive_{drive}_extract" / "oxts"
    (oxts / "data").mkdir(parents=True)
    (oxts / "timestamps.txt").write_text("".join(stamp(t) + "\n" for t in raw_t_ns))
    for k, t in enumerate(raw_t_ns):
        (oxts / "data" / f"{k:010d}.txt").write_text(packet((t - BASE_NS) * 1e-9))
    return frame_t_ns, raw_t_ns


def write_poses(odom: Path, seq: str, n: int) -> Path:
    path = odom / "poses" / f"{seq}.txt"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("".join(f"1 0 0 {0.5 * k} 0 1 0 0 0 0 1 {1.1 * k}\n" for k in range(n)))
    return path


def expected_mask(frame_t_ns: np.ndarray, raw_t_ns: np.ndarray) -> np.ndarray:
    """Brute force: interval i is bad when it overlaps the hole (the backwards sample, dropped, leaves a spacing of
    2 periods, which the loaders' rule bridges)."""
    t = raw_t_ns.astype(np.int64)
    holes = []
    before = t[t < BASE_NS + int(HOLE_S[0] * 1e9)].max()
    after = t[t > BASE_NS + int(HOLE_S[1] * 1e9)].min()
    holes.append((before, after))
    valid = []
    for a, b in zip(frame_t_ns[:-1], frame_t_ns[1:]):
        valid.append(all(max(a, h0) >= min(b, h1) for h0, h1 in holes))
    return np.array(valid)


@pytest.fixture(scope="module")
def prepared(tmp_path_factory):
    """prepare-kitti run once on a raw root for sequence 04 (devkit: 2011_09_30 drive 0016, frames 0-270)."""
    root = tmp_path_factory.mktemp("kitti_raw")
    raw, odom, out = root / "raw", root / "odom", root / "out"
    frame_t_ns, raw_t_ns = make_raw(raw)
    write_poses(odom, "04", 271)
    code = main(["prepare-kitti", "--raw", str(raw), "--odometry", str(odom), "--seqs", "04", "--out", str(out)])
    assert code == 0
    return out, frame_t_ns[:271], raw_t_ns


def test_devkit_table_entry_used():
    assert DRIVES["04"] == ("2011_09_30", "0016", 0, 270)


def test_rows_match_closed_form_at_frame_aligned_instants(prepared):
    out, frame_t_ns, _ = prepared
    mat = scipy.io.loadmat(out / "imu" / "04.mat")
    rows = mat["imu_data_interp"]
    assert rows.shape == (270 * 10 + 1, 6)
    tf = (frame_t_ns - BASE_NS) * 1e-9
    t_rows = np.concatenate([np.linspace(a, b, 11)[:10] for a, b in zip(tf[:-1], tf[1:])] + [tf[-1:]])
    np.testing.assert_allclose(rows[:, :3], accel_truth(t_rows), atol=1e-9)
    np.testing.assert_allclose(rows[:, 3:], gyro_truth(t_rows), atol=1e-9)
    # row 10 i is frame i exactly
    np.testing.assert_allclose(rows[::10, 5], 0.2, atol=1e-12)
    np.testing.assert_allclose(rows[::10, 0], accel_truth(tf)[:, 0], atol=1e-9)


def test_frame_valid_marks_the_hole_and_the_backwards_stamp(prepared):
    out, frame_t_ns, raw_t_ns = prepared
    valid = scipy.io.loadmat(out / "imu" / "04.mat")["frame_valid"].reshape(-1)
    assert valid.dtype == np.uint8 and valid.shape == (270,)
    want = expected_mask(frame_t_ns, raw_t_ns)
    assert 4 <= (~want).sum() <= 8  # a 0.37 s hole spans 4-5 intervals, the backwards stamp 1-2
    np.testing.assert_array_equal(valid.astype(bool), want)


def test_times_and_poses_written(prepared):
    out, frame_t_ns, _ = prepared
    times = np.loadtxt(out / "sequences" / "04" / "times.txt")
    np.testing.assert_allclose(times, (frame_t_ns - frame_t_ns[0]) * 1e-9, atol=1e-6)
    poses = np.loadtxt(out / "poses" / "04.txt")
    assert poses.shape == (271, 12) and poses[10, 3] == 5.0


def test_prepared_folder_loads_with_the_odometry_loader(prepared):
    out, frame_t_ns, raw_t_ns = prepared
    seq = load_kitti_odometry(out, "04", with_images=False)
    want = expected_mask(frame_t_ns, raw_t_ns)
    # rows follow the real (jittered) frame times, so the loader's coverage check finds exactly the gap mask
    np.testing.assert_array_equal(seq.imu_interval_valid, want)
    frame_rows = seq.imu.t_s[np.isin(seq.imu.t_s, seq.cam_t_s)]
    assert len(frame_rows) >= 0.9 * len(seq.cam_t_s)  # row 10 k sits exactly at frame k (bar rows inside gaps)
    # calibration parsed from the raw files equals the project's constants of that date (notes/kitti.md)
    np.testing.assert_allclose(seq.calib.T_cam_imu, kitti_calibration("04").T_cam_imu, atol=1e-12)
    assert (seq.calib.camera.fx, seq.calib.camera.width, seq.calib.camera.height) == (707.0912, 1226, 370)
    timing = read_sequence_calib(out / "sequences" / "04" / "calib.yaml").imu_timing
    assert timing.image_row_offset == 0.0 and timing.rows_per_frame == 10 and timing.rows_follow_frame_times
    mean_period = (frame_t_ns[-1] - frame_t_ns[0]) * 1e-9 / 270
    assert abs(timing.frame_period_s - mean_period) < 1e-12
    np.testing.assert_allclose(seq.imu.t_s[-1], seq.cam_t_s[-1], atol=1e-6)
    assert abs(np.median(np.diff(seq.imu.t_s)) - mean_period / 10) < 1e-4


def test_report_printed(tmp_path, capsys):
    raw, odom, out = tmp_path / "raw", tmp_path / "odom", tmp_path / "out"
    frame_t_ns, raw_t_ns = make_raw(raw)
    write_poses(odom, "04", 271)
    assert main(["prepare-kitti", "--raw", str(raw), "--odometry", str(odom), "--seqs", "04", "--out", str(out)]) == 0
    text = capsys.readouterr().out
    n_valid = int(expected_mask(frame_t_ns[:271], raw_t_ns).sum())
    assert "seq 04: 271 frames" in text
    assert "1 gaps found (1 samples with non-increasing time dropped)" in text
    assert f"{n_valid}/270 intervals valid ({100 * n_valid / 270:.1f}%)" in text


def test_official_times_are_cross_checked(tmp_path, capsys):
    raw, odom, out = tmp_path / "raw", tmp_path / "odom", tmp_path / "out"
    frame_t_ns, _ = make_raw(raw)
    write_poses(odom, "04", 271)
    times = (frame_t_ns[:271] - frame_t_ns[0]) * 1e-9
    times[100] += 0.0012  # as if the official file were 1.2 ms off at one frame
    (odom / "sequences" / "04").mkdir(parents=True)
    (odom / "sequences" / "04" / "times.txt").write_text("".join(f"{t:.9e}\n" for t in times))
    assert main(["prepare-kitti", "--raw", str(raw), "--odometry", str(odom), "--seqs", "04", "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "differs from these frame times by at most 1.200 ms" in text and "WARNING" not in text
    (odom / "sequences" / "04" / "times.txt").write_text("".join(f"{t}\n" for t in times[:-1]))
    assert main(["prepare-kitti", "--raw", str(raw), "--odometry", str(odom), "--seqs", "04", "--out", str(out)]) == 2
    assert "270 frame times, but sequence 04 is 271 frames" in capsys.readouterr().err


def test_frame_range_of_the_synced_drive(tmp_path):
    """A sequence that starts inside its drive (like 08: frames 1100-5170) takes those synced frames' times."""
    from hybrid_vio.datasets.kitti_raw import prepare_sequence

    raw, odom, out = tmp_path / "raw", tmp_path / "odom", tmp_path / "out"
    frame_t_ns, raw_t_ns = make_raw(raw, n_sync=120, drive="0099")
    write_poses(odom, "xx", 61)
    report = prepare_sequence(raw, odom, "xx", out, drive=("2011_09_30", "0099", 50, 110))
    assert report["frames"] == 61
    rows = scipy.io.loadmat(out / "imu" / "xx.mat")["imu_data_interp"]
    tf = (frame_t_ns[50:111] - BASE_NS) * 1e-9
    np.testing.assert_allclose(rows[::10, :3], accel_truth(tf), atol=1e-9)
    np.testing.assert_allclose(np.loadtxt(out / "sequences" / "xx" / "times.txt"), tf - tf[0], atol=1e-6)
    valid = scipy.io.loadmat(out / "imu" / "xx.mat")["frame_valid"].reshape(-1).astype(bool)
    np.testing.assert_array_equal(valid, expected_mask(frame_t_ns[50:111], raw_t_ns))


# ---------------------------------------------------------------- parsing units
def test_timestamp_parsing():
    assert parse_timestamp_ns("2011-09-30 12:40:42.123456789") == BASE_NS + 123456789
    assert parse_timestamp_ns("1970-01-01 00:00:01.5") == 1_500_000_000
    assert parse_timestamp_ns("1970-01-01 00:00:02") == 2_000_000_000
    for bad in ("2011-09-30 12:40:42,123", "2011-09-30T12:40:42.1", "2011-09-30 12:40:42.1234567890", "x"):
        with pytest.raises(HybridVioError, match="not a timestamp"):
            parse_timestamp_ns(bad, "f.txt", 3)


def test_read_calibration(tmp_path):
    make_raw(tmp_path, n_sync=3)
    calib = read_raw_calibration(tmp_path / "2011_09_30")
    R = np.array(R_VELO_IMU.split(), float).reshape(3, 3)
    np.testing.assert_allclose(calib.T_velo_imu[:3, :3], R)
    np.testing.assert_allclose(calib.T_cam0_imu, kitti_calibration("05").T_cam_imu, atol=1e-12)
    assert calib.cam0_rect.cx == 601.8873
    assert read_calib_file(tmp_path / "2011_09_30" / "calib_velo_to_cam.txt")["calib_time"] == "15-Mar-2012 11:37:16"


def test_align_leaves_uncovered_intervals_invalid():
    raw_t = np.arange(0, 101) * 10_000_000  # 0 .. 1 s
    values = np.arange(101, dtype=float)[:, None]
    frames = np.array([-50, 100, 500, 900, 1200]) * 1_000_000  # ms -> ns: first and last intervals stick out
    out = align_imu_to_frames(raw_t, values, frames, rows_per_frame=4)
    np.testing.assert_array_equal(out.frame_valid, [False, True, True, False])
    np.testing.assert_allclose(out.rows[4:12, 0], [10, 20, 30, 40, 50, 60, 70, 80])
    assert out.gaps == 0 and out.dropped == 0


# ---------------------------------------------------------------- bad input: one line, exit 2, the file named
def _oxts_file(raw: Path) -> Path:
    return raw / "2011_09_30" / "2011_09_30_drive_0016_extract" / "oxts" / "data" / "0000000007.txt"


def _mutate_short_packet(raw, odom):
    path = _oxts_file(raw)
    path.write_text(" ".join(path.read_text().split()[:29]) + "\n")
    return f"{path}:1", "expected 30 columns"


def _mutate_not_a_number(raw, odom):
    path = _oxts_file(raw)
    fields = path.read_text().split()
    fields[12] = "abc"
    path.write_text(" ".join(fields) + "\n")
    return f"{path}:1", "not a number"


def _mutate_bad_stamp(raw, odom):
    path = raw / "2011_09_30" / "2011_09_30_drive_0016_extract" / "oxts" / "timestamps.txt"
    lines = path.read_text().splitlines(keepends=True)
    lines[6] = "2011-09-30 12:4O:42.000000000\n"
    path.write_text("".join(lines))
    return f"{path}:7", "not a timestamp"


def _mutate_frames_backwards(raw, odom):
    path = raw / "2011_09_30" / "2011_09_30_drive_0016_sync" / "image_00" / "timestamps.txt"
    lines = path.read_text().splitlines(keepends=True)
    lines[20], lines[21] = lines[21], lines[20]
    path.write_text("".join(lines))
    return f"{path}:22", "does not increase"


def _mutate_missing_extract(raw, odom):
    import shutil
    path = raw / "2011_09_30" / "2011_09_30_drive_0016_extract"
    shutil.rmtree(path)
    return str(path), "drive folder not found"


def _mutate_pose_count(raw, odom):
    path = write_poses(odom, "04", 270)
    return str(path), "270 poses"


def _mutate_calib_number(raw, odom):
    path = raw / "2011_09_30" / "calib_velo_to_cam.txt"
    path.write_text(path.read_text().replace("T: -7.137748e-03", "T: -7.1377q8e-03"))
    return f"{path}:3", "not a number"


def _mutate_calib_not_rotation(raw, odom):
    path = raw / "2011_09_30" / "calib_imu_to_velo.txt"
    path.write_text(path.read_text().replace("R: 9.999976e-01", "R: 1.999976e-01"))
    return str(path), "not a rotation"


def _mutate_packet_count(raw, odom):
    path = _oxts_file(raw)
    path.unlink()
    return "timestamps.txt", "packet files"


@pytest.mark.parametrize("mutate", [  # three kinds in the default suite, the other six (1-2 s each) slow
    _mutate_short_packet, _mutate_missing_extract, _mutate_calib_not_rotation,
    *(pytest.param(m, marks=pytest.mark.slow) for m in (_mutate_not_a_number, _mutate_bad_stamp,
                                                         _mutate_frames_backwards, _mutate_pose_count,
                                                         _mutate_calib_number, _mutate_packet_count))])
def test_bad_input_exit_2_names_the_file(tmp_path, capsys, mutate):
    raw, odom, out = tmp_path / "raw", tmp_path / "odom", tmp_path / "out"
    make_raw(raw)
    write_poses(odom, "04", 271)
    where, what = mutate(raw, odom)
    code = main(["prepare-kitti", "--raw", str(raw), "--odometry", str(odom), "--seqs", "04", "--out", str(out)])
    err = capsys.readouterr().err.strip()
    assert code == 2
    assert len(err.splitlines()) == 1
    assert where in err and what in err, err
    assert not (out / "imu" / "04.mat").exists()


def test_unknown_sequence(tmp_path, capsys):
    code = main(["prepare-kitti", "--raw", str(tmp_path), "--odometry", str(tmp_path), "--seqs", "42",
                 "--out", str(tmp_path / "o")])
    assert code == 2 and "not in the devkit drive table" in capsys.readouterr().err


@pytest.mark.parametrize("seqs, out_is_file, message", [
    (["04", "42"], False, "sequence '42' is not in the devkit drive table"),
    (["04"], True, "--out must name a folder, but it is an existing file"),
])
def test_out_and_every_sequence_are_checked_before_any_drive_is_read(tmp_path, capsys, monkeypatch, seqs,
                                                                      out_is_file, message):
    import hybrid_vio.datasets.kitti_raw as kitti_raw
    monkeypatch.setattr(kitti_raw, "prepare_sequence", lambda *a, **k: pytest.fail("a drive was read"))
    out = tmp_path / "out"
    if out_is_file:
        out.write_text("not a folder")
    code = main(["prepare-kitti", "--raw", str(tmp_path), "--odometry", str(tmp_path), "--seqs", *seqs,
                 "--out", str(out)])
    err = capsys.readouterr().err.strip()
    assert code == 2 and len(err.splitlines()) == 1 and message in err, err


def test_reader_units(tmp_path):
    frame_t_ns, raw_t_ns = make_raw(tmp_path, n_sync=5)
    drive = find_drive(tmp_path, "2011_09_30", "0016", "extract")
    stream = read_oxts(drive.path / "oxts")
    np.testing.assert_array_equal(stream.t_ns, raw_t_ns)
    np.testing.assert_allclose(stream.gyro_rad_s, gyro_truth((raw_t_ns - BASE_NS) * 1e-9), atol=1e-12)
    sync = find_drive(tmp_path, "2011_09_30", "0016", "sync")
    np.testing.assert_array_equal(sync.camera_timestamps_ns(1), frame_t_ns)
    np.testing.assert_array_equal(read_timestamps(sync.path / "image_00" / "timestamps.txt"), frame_t_ns)
    for k in (2, 0, 10, 1):
        (sync.path / "image_00" / "data" / f"{k:010d}.png").write_bytes(b"")
    assert [p.name for p in sync.image_paths(0)] == [f"{k:010d}.png" for k in (0, 1, 2, 10)]
    assert sync.has_camera(1) and not sync.has_camera(2)


def test_timestamps_with_digits_or_bytes_that_are_not_ascii_text_are_named(tmp_path):
    with pytest.raises(HybridVioError, match="not a timestamp of the form"):
        parse_timestamp_ns("2011-09-30 12:40:42.\u00b2")  # isdigit() alone takes it, int() does not
    path = tmp_path / "timestamps.txt"
    path.write_bytes(b"2011-09-30 12:40:42.100000000\n2011-09-30 12:40:42.2\xe9\n")
    with pytest.raises(HybridVioError, match=r"timestamps.txt:2: not a text file"):
        read_timestamps(path)
    path.write_bytes(b"2011-09-30 12:40:42.100000000\r\n2011-09-30 12:40:42.200000000\r\n")  # CRLF as before
    assert np.diff(read_timestamps(path)).tolist() == [100_000_000]
    calib = tmp_path / "calib_cam_to_cam.txt"
    calib.write_bytes(b"calib_time: 09-Jan-2012 13:57:47\nS_00: 1.392e+03 5.12e+02\n")
    assert read_calib_file(calib)["S_00"].tolist() == [1392.0, 512.0]
    calib.write_bytes(b"calib_time: 09-Jan-2012 13:57:47\nS_00: 1.392e+03 5\xb5\n")
    with pytest.raises(HybridVioError, match=r"calib_cam_to_cam.txt:2: not a text file"):
        read_calib_file(calib)
