"""Fault injection (hybrid_vio/faults.py): each fault changes exactly what it should, and nothing else.

The expected results are restated by brute force from the definitions (which frames, which samples, which
intervals), not taken from the functions under test.
"""
import dataclasses
import logging

import cv2
import numpy as np
import pytest

from hybrid_vio import faults as F
from hybrid_vio.conventions import make_transform, matrix_to_pose6, pose6_to_matrix, rotation_angle, so3_exp
from hybrid_vio.sequence import Calibration, CameraIntrinsics, ImageSource, ImuSamples, Sequence
from hybrid_vio.trajectory import Trajectory

N = 60            # frames at 10 Hz (6 s)
PERIOD = 0.01     # IMU at 100 Hz, rows on the camera clock as in the KITTI layout


@pytest.fixture
def seq(tmp_path):
    rng = np.random.default_rng(0)
    paths = []
    for k in range(N):
        path = tmp_path / f"{k:06d}.png"
        cv2.imwrite(str(path), rng.integers(0, 200, (8, 12), dtype=np.uint8))
        paths.append(path)
    t_cam = 0.1 * np.arange(N)
    poses = np.stack([make_transform(so3_exp([0.0, 0.02 * k, 0.0]), [0.1 * k, 0.0, 1.0 * k]) for k in range(N)])
    t_imu = PERIOD * np.arange(10 * (N - 1) + 1)
    imu = ImuSamples(t_imu, rng.normal(0, 0.01, (len(t_imu), 3)), rng.normal(0, 0.1, (len(t_imu), 3)) + [0, 0, 9.8])
    calib = Calibration(CameraIntrinsics(10.0, 10.0, 6.0, 4.0, 12, 8), np.eye(4), "test")
    return Sequence("00", t_cam, calib, ImageSource(paths, 12, 8), imu, Trajectory(t_cam, poses))


def brute_force_valid(imu_t, cam_t, period):
    """Interval k is valid iff IMU samples exist at or before t_k and at or after t_k+1 and no spacing of more than
    2.5 periods (two or more missing samples in a row) overlaps (t_k, t_k+1)."""
    valid = []
    for a, b in zip(cam_t[:-1], cam_t[1:]):
        ok = imu_t[0] <= a and imu_t[-1] >= b
        for s0, s1 in zip(imu_t[:-1], imu_t[1:]):
            if s1 - s0 > 2.5 * period and s0 < b and s1 > a:
                ok = False
        valid.append(ok)
    return np.array(valid)


@pytest.fixture
def warnings(caplog):
    """The boundary's warnings (hybrid_vio.sanitize logs them), as a live list of messages."""
    caplog.set_level(logging.WARNING, logger="hybrid_vio.sanitize")

    class Messages:
        def __len__(self):
            return len(self.list())

        def __getitem__(self, i):
            return self.list()[i]

        def list(self):
            return [r.getMessage() for r in caplog.records if r.name == "hybrid_vio.sanitize"]
    return Messages()


def same_image(a: ImageSource, b: ImageSource, k: int) -> bool:
    return a.has(k) == b.has(k) and (not a.has(k) or np.array_equal(a.read(k), b.read(k)))


def assert_untouched_except_images(seq, out):
    assert out.cam_t_s is seq.cam_t_s and out.imu is seq.imu and out.gt is seq.gt
    np.testing.assert_array_equal(out.imu_interval_valid, seq.imu_interval_valid)


def test_drop_frames_removes_exactly_those_images(seq):
    out = F.drop_frames(seq, [3, 10, 11])
    assert_untouched_except_images(seq, out)
    for k in range(N):
        assert out.images.has(k) == (k not in (3, 10, 11))
        if k not in (3, 10, 11):
            np.testing.assert_array_equal(out.images.read(k), seq.images.read(k))
    assert all(seq.images.has(k) for k in range(N))  # the input is not changed


def test_burst_covers_the_stretch(seq):
    out = F.drop_frame_burst(seq, 2.0, 2.0)
    assert [k for k in range(N) if not out.images.has(k)] == list(range(20, 40))  # t in [2.0, 4.0)


def test_single_drops_are_isolated_and_seeded():
    a = F.single_drop_frames(500, 0.05, seed=3)
    assert len(a) == 25 and a.min() >= 1 and a.max() <= 498
    assert np.all(np.diff(a) >= 2)
    np.testing.assert_array_equal(a, F.single_drop_frames(500, 0.05, seed=3))
    assert not np.array_equal(a, F.single_drop_frames(500, 0.05, seed=4))


def test_single_drops_near_the_most_that_fit_end_instead_of_drawing_for_ever():
    np.testing.assert_array_equal(F.single_drop_frames(5, 0.4, seed=0), [1, 3])  # every other frame of 1..3
    with pytest.raises(ValueError, match="cannot place 3 non-adjacent"):
        F.single_drop_frames(5, 0.6, seed=0)
    with pytest.raises(ValueError, match="seed 8 placed 2 of 3 non-adjacent dropped frames among 8 frames and left no"):
        F.single_drop_frames(8, 0.375, seed=8)  # {2, 5} leaves no free frame for a third


def test_blackout_and_overexposure_change_only_the_stretch(seq):
    black = F.blackout(seq, 1.0, 0.5)
    bright = F.overexpose(seq, 1.0, 0.5, gain=4.0)
    for k in range(N):
        inside = 10 <= k < 15
        original = seq.images.read(k)
        if inside:
            assert not black.images.read(k).any()
            np.testing.assert_array_equal(bright.images.read(k), np.minimum(original.astype(int) * 4, 255))
        else:
            assert same_image(black.images, seq.images, k) and same_image(bright.images, seq.images, k)
    assert_untouched_except_images(seq, black)
    # faults compose: a burst on top of a blackout keeps both
    both = F.drop_frame_burst(black, 0.0, 0.3)
    assert [k for k in range(N) if not both.images.has(k)] == [0, 1, 2]
    assert not both.images.read(12).any()


def test_imu_gap_removes_the_samples_and_marks_the_intervals(seq):
    out = F.remove_imu(seq, 2.05, 0.5)
    removed = (seq.imu.t_s >= 2.05 - 1e-9) & (seq.imu.t_s < 2.55 - 1e-9)
    assert removed.sum() == 50
    np.testing.assert_array_equal(out.imu.t_s, seq.imu.t_s[~removed])
    np.testing.assert_array_equal(out.imu.gyro_rad_s, seq.imu.gyro_rad_s[~removed])
    np.testing.assert_array_equal(out.imu.accel_m_s2, seq.imu.accel_m_s2[~removed])
    expected = brute_force_valid(out.imu.t_s, seq.cam_t_s, PERIOD)
    np.testing.assert_array_equal(out.imu_interval_valid, expected)
    assert list(np.flatnonzero(~expected)) == [20, 21, 22, 23, 24, 25]  # (2.04, 2.55) overlaps t in (2.0, 2.6)
    assert out.images is seq.images and out.gt is seq.gt


def test_an_earlier_gap_is_kept(seq):
    out = F.remove_imu(F.remove_imu(seq, 0.55, 0.1), 4.0, 0.2)
    np.testing.assert_array_equal(out.imu_interval_valid, brute_force_valid(out.imu.t_s, seq.cam_t_s, PERIOD))
    assert not out.imu_interval_valid[5] and not out.imu_interval_valid[40]


def test_nan_imu_samples_are_dropped_at_the_boundary_and_lone_ones_bridged(seq, warnings):
    raw = F.nan_imu_samples(seq, 0.02, seed=1)
    bad = ~(np.isfinite(raw.gyro_rad_s).all(axis=1) & np.isfinite(raw.accel_m_s2).all(axis=1))
    assert bad.sum() == round(0.02 * len(seq.imu))
    with pytest.raises(Exception, match="not finite"):  # the data model refuses them
        ImuSamples(raw.t_s, raw.gyro_rad_s, raw.accel_m_s2)
    out = F.sanitize_imu(seq, raw)
    assert len(warnings) == 1 and f"dropped {bad.sum()} of {len(seq.imu)} IMU samples" in warnings[0]
    np.testing.assert_array_equal(out.imu.t_s, seq.imu.t_s[~bad])
    np.testing.assert_array_equal(out.imu.accel_m_s2, seq.imu.accel_m_s2[~bad])
    expected = brute_force_valid(seq.imu.t_s[~bad], seq.cam_t_s, PERIOD)
    np.testing.assert_array_equal(out.imu_interval_valid, expected)
    lone = np.array([r for r in np.flatnonzero(bad) if not bad[max(r - 1, 0)] and not bad[min(r + 1, len(bad) - 1)]])
    assert len(lone) >= bad.sum() - 2  # at 2% nearly every missing sample is alone ...
    assert (~expected).sum() <= 2 * (bad.sum() - len(lone))  # ... and is bridged: only runs make gaps


def test_two_missing_samples_in_a_row_make_a_gap_one_does_not(seq):
    for missing, gap in ((1, False), (2, True)):
        raw = F.RawImu(seq.imu.t_s.copy(), seq.imu.gyro_rad_s.copy(), seq.imu.accel_m_s2.copy())
        raw.gyro_rad_s[55:55 + missing] = np.nan  # inside interval 5 (samples 50..60)
        out = F.sanitize_imu(seq, raw)
        assert out.imu_interval_valid[5] == (not gap)
        assert out.imu_interval_valid[:5].all() and out.imu_interval_valid[6:].all()


def test_sanitize_imu_drops_times_that_do_not_increase(seq, warnings):
    t = seq.imu.t_s.copy()
    t[100] = t[99]  # a repeated stamp
    raw = F.RawImu(t, seq.imu.gyro_rad_s, seq.imu.accel_m_s2)
    out = F.sanitize_imu(seq, raw)
    assert len(out.imu) == len(seq.imu) - 1 and "sample 100" in warnings[0]


def test_jitter_moves_only_the_camera_stamps(seq):
    out = F.jitter_timestamps(seq, 0.004, seed=2)
    d = out.cam_t_s - seq.cam_t_s
    assert np.all(np.diff(out.cam_t_s) > 0) and np.abs(d).max() <= 0.1 / 3 + 1e-12
    assert 0.002 < d.std() < 0.006 and np.count_nonzero(d) == N
    np.testing.assert_array_equal(out.gt.poses, seq.gt.poses)
    np.testing.assert_array_equal(out.gt.t_s, out.cam_t_s)
    assert out.imu is seq.imu and out.images is seq.images


def test_duplicated_frames_are_dropped_and_give_back_the_sequence(seq, warnings):
    stream = F.duplicate_frames(seq, [5, 30])
    assert len(stream.t_s) == N + 2 and np.sum(np.diff(stream.t_s) == 0) == 2
    with pytest.raises(Exception, match="does not increase"):
        Sequence("00", stream.t_s, seq.calib)
    out = F.sanitize_camera_stream(stream)
    assert len(warnings) == 1 and f"dropped 2 of {N + 2} camera frames" in warnings[0]  # one warning, a count
    assert "first: frame 6" in warnings[0]  # the second delivery of frame 5
    np.testing.assert_array_equal(out.cam_t_s, seq.cam_t_s)
    np.testing.assert_array_equal(out.gt.poses, seq.gt.poses)
    np.testing.assert_array_equal(out.imu_interval_valid, seq.imu_interval_valid)
    assert all(same_image(out.images, seq.images, k) for k in range(N))


def test_a_stuck_clock_drops_the_frame_and_merges_its_intervals(seq, warnings):
    seq = F.remove_imu(seq, 3.02, 0.03)  # an IMU gap inside interval 30 (3.0 - 3.1)
    stream = F.repeat_timestamps(seq, [12, 31])
    out = F.sanitize_camera_stream(stream)
    kept = [k for k in range(N) if k not in (12, 31)]
    assert len(out) == N - 2 and len(warnings) == 1 and "dropped 2 of 60" in warnings[0]
    assert "first: frame 12" in warnings[0]
    np.testing.assert_array_equal(out.cam_t_s, seq.cam_t_s[kept])
    np.testing.assert_array_equal(out.gt.poses, seq.gt.poses[kept])
    assert [p.name for p in out.images.paths] == [f"{k:06d}.png" for k in kept]
    np.testing.assert_array_equal(out.images.read(12), seq.images.read(13))
    # the merged interval 30-32 holds the gap of interval 30; the merged 11-13 is covered
    valid = dict(zip(zip(kept[:-1], kept[1:]), out.imu_interval_valid))
    assert valid[(11, 13)] and not valid[(30, 32)]
    assert sum(not v for v in valid.values()) == 1


def test_a_clock_stuck_over_adjacent_frames_repeats_the_time_before_them(seq, warnings):
    out = F.sanitize_camera_stream(F.repeat_timestamps(seq, [20, 21]))
    kept = [k for k in range(N) if k not in (20, 21)]  # both dropped: none keeps a time that is not its own
    np.testing.assert_array_equal(out.cam_t_s, seq.cam_t_s[kept])
    np.testing.assert_array_equal(out.gt.poses, seq.gt.poses[kept])


def test_non_finite_camera_stamps_are_dropped(seq, warnings):
    t = seq.cam_t_s.copy()
    t[7] = np.nan
    out = F.sanitize_camera_stream(F.CameraStream(seq, t, np.arange(N)))
    assert len(out) == N - 1 and "first: frame 7" in warnings[0]


def test_upsampled_intervals_stay_flagged_through_the_faults(seq):
    """An interval the data set filled in keeps that flag under a camera-stream fault and a jitter, and becomes a
    plain gap where samples are then missing too."""
    upsampled = np.zeros(N - 1, bool)
    upsampled[[20, 40]] = True
    seq = dataclasses.replace(seq, imu_interval_valid=~upsampled, imu_interval_upsampled=upsampled)
    out = F.sanitize_camera_stream(F.duplicate_frames(seq, [5]))
    np.testing.assert_array_equal(out.imu_interval_upsampled, upsampled)
    np.testing.assert_array_equal(out.imu_interval_valid, ~upsampled)
    jittered = F.jitter_timestamps(seq, 0.002, seed=1)
    np.testing.assert_array_equal(jittered.imu_interval_upsampled, upsampled)
    gapped = F.remove_imu(seq, 2.0, 0.1)  # samples of interval 20 removed
    assert not gapped.imu_interval_upsampled[20] and not gapped.imu_interval_valid[20]
    assert gapped.imu_interval_upsampled[40]
    # merging an upsampled interval with a measured one keeps it usable for the network, not for the graph
    merged = F.sanitize_camera_stream(F.repeat_timestamps(seq, [41]))
    assert merged.imu_interval_upsampled[40] and not merged.imu_interval_valid[40]


@pytest.mark.parametrize("trans_m, rot_rad", [(0.5, 0.05), (2.0, 0.3)])
def test_an_outlier_is_off_by_exactly_the_stated_amount(trans_m, rot_rad):
    rng = np.random.default_rng(5)
    pose6 = np.array([0.1, -0.02, 1.2, 0.01, 0.03, -0.005])
    bad = F.corrupt_measurement(pose6, rng, trans_m, rot_rad)
    T0, T1 = pose6_to_matrix(pose6), pose6_to_matrix(bad)
    assert np.linalg.norm(T1[:3, 3] - T0[:3, 3]) == pytest.approx(trans_m, rel=1e-9)
    assert rotation_angle(T0[:3, :3].T @ T1[:3, :3]) == pytest.approx(rot_rad, rel=1e-6)
    np.testing.assert_allclose(matrix_to_pose6(T1), bad, atol=1e-12)
