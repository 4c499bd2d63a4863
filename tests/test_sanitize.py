"""The data boundary (hybrid_vio/sanitize.py), restated by brute force from the definitions in its docstring:
which samples and frames are dropped, which intervals are IMU gaps, which rows were filled by interpolation."""
import logging

import numpy as np
import pytest

from hybrid_vio import sanitize as S
from test_faults import brute_force_valid  # the same brute-force oracle of the gap rule


@pytest.fixture
def boundary_log(caplog):
    caplog.set_level(logging.WARNING, logger="hybrid_vio.sanitize")
    return lambda: [r.getMessage() for r in caplog.records if r.name == "hybrid_vio.sanitize"]


def brute_increasing(t):
    keep, last = [], -np.inf
    for v in t:
        ok = bool(np.isfinite(v) and v > last)
        keep.append(ok)
        last = v if ok else last
    return np.array(keep)


@pytest.mark.parametrize("seed", range(5))
def test_increasing_keeps_what_exceeds_every_kept_time(seed):
    rng = np.random.default_rng(seed)
    t = np.cumsum(rng.choice([-0.3, 0.0, 0.1, 0.1, 0.1], size=200))
    t[rng.choice(200, 5, replace=False)] = np.nan
    np.testing.assert_array_equal(S.increasing(t), brute_increasing(t))


def test_increasing_compares_nanoseconds_exactly():
    t_ns = np.array([1403715273262142976, 1403715273262142977, 1403715273262142977], dtype=np.int64)
    assert S.increasing(t_ns).tolist() == [True, True, False]  # 1 ns apart: equal as float64


def test_bad_imu_samples_are_dropped_with_one_warning(boundary_log):
    t = np.arange(20) * 0.01
    gyro, accel = np.zeros((20, 3)), np.ones((20, 3))
    gyro[3, 1] = np.nan
    accel[9, 0] = np.inf
    t[15] = t[14]
    imu, keep = S.clean_imu_samples(t, gyro, accel, "test.csv", lines=np.arange(20) + 2)
    assert np.flatnonzero(~keep).tolist() == [3, 9, 15]
    np.testing.assert_array_equal(imu.t_s, t[keep])
    (message,) = boundary_log()
    assert "test.csv: dropped 3 of 20 IMU samples (2 not finite or beyond 490 m/s^2 / 35 rad/s, 1 whose time does " \
           "not increase; first: line 5" in message


def test_imu_samples_beyond_any_vehicle_imus_range_are_glitches():
    """50 g and 35 rad/s (norms) are kept; a sample past either is dropped, as a non-finite one is."""
    accel = np.array([[490.0, 0, 0], [300.0, 300.0, 300.0], [1e3, 0, 0], [0, 0, 9.8], [0, 0, 9.8], [0, 0, 9.8]])
    gyro = np.array([[0, 0, 0], [0, 0, 0], [0, 0, 0], [35.0, 0, 0], [0, 30.0, 30.0], [0, 0, 1e30]])
    np.testing.assert_array_equal(S.usable_imu_samples(accel, gyro), [True, False, False, True, False, False])
    imu, keep = S.clean_imu_samples(np.arange(6) * 0.01, gyro, accel, "x")
    np.testing.assert_array_equal(keep, [True, False, False, True, False, False])


def test_no_warning_when_nothing_is_dropped(boundary_log):
    S.clean_imu_samples(np.arange(5.0), np.zeros((5, 3)), np.zeros((5, 3)), "x")
    S.warn_dropped_frames("x", np.ones(5, bool), np.arange(5.0))
    assert boundary_log() == []


@pytest.mark.parametrize("seed", range(4))
def test_gap_rule_against_brute_force(seed):
    rng = np.random.default_rng(seed)
    period = 0.01
    imu_t = np.arange(-0.05, 3.07, period)
    imu_t = imu_t[rng.random(len(imu_t)) > 0.15]  # single and runs of missing samples
    cam_t = np.sort(rng.uniform(-0.2, 3.3, 40))
    np.testing.assert_array_equal(S.imu_interval_coverage(imu_t, cam_t, period),
                                  brute_force_valid(imu_t, cam_t, period))


def test_one_missing_sample_is_bridged_two_make_a_gap():
    assert S.imu_gap_threshold_s(0.01) == pytest.approx(0.025)
    t = np.arange(0, 1.001, 0.01)
    cam = np.array([0.0, 0.5, 1.0])
    assert S.imu_interval_coverage(np.delete(t, [30]), cam, 0.01).tolist() == [True, True]
    assert S.imu_interval_coverage(np.delete(t, [30, 31]), cam, 0.01).tolist() == [False, True]


def test_linearly_filled_blocks_are_found():
    rng = np.random.default_rng(0)
    rows = rng.normal(size=(101, 6))
    rows[51:60] = rows[50] + (rows[60] - rows[50]) * (np.arange(1, 10) / 10.0)[:, None]  # block 5 interpolated
    rows[75] = np.nan
    filled = S.linearly_filled_rows(rows, 10)
    assert np.flatnonzero(filled).tolist() == list(range(51, 60))
    # brute force on another layout: every block whose inner rows equal the line between its end rows
    rows = rng.normal(size=(41, 3))
    for b in (0, 3):
        rows[4 * b:4 * b + 5] = rows[4 * b] + (rows[4 * b + 4] - rows[4 * b]) * (np.arange(5) / 4)[:, None]
    expected = [r for r in range(41) if r % 4 and r // 4 in (0, 3)]
    assert np.flatnonzero(S.linearly_filled_rows(rows, 4)).tolist() == expected


def test_intervals_touching_flagged_rows_include_the_bracketing_rows():
    """Rows at 0.01 s from -0.064 s (image k at row 10 k + 6.4); rows 51..59 flagged: interval k spans rows
    10 k + 6.4 .. 10 k + 16.4, plus the rows bracketing it, so intervals 4 and 5 use them."""
    row_t = (np.arange(101) - 6.4) * 0.01
    flagged = np.zeros(101, bool)
    flagged[51:60] = True
    cam_t = 0.1 * np.arange(10)
    brute = []
    for a, b in zip(cam_t[:-1], cam_t[1:]):
        used = [r for r in range(101) if a <= row_t[r] <= b]
        used += [max(used[0] - 1, 0), min(used[-1] + 1, 100)]
        brute.append(bool(flagged[used].any()))
    out = S.intervals_touching(row_t, flagged, cam_t)
    np.testing.assert_array_equal(out, brute)
    assert np.flatnonzero(out).tolist() == [4, 5]


def test_a_row_on_a_frame_time_brackets_the_interval_itself():
    """Nominal KITTI timing puts row 10 k on image k: a hole filled inside interval 1 (rows 11..19 flagged, 10 and
    20 measured) touches interval 1 only, not its neighbours, whose brackets are rows 10 and 20."""
    row_t = np.arange(101) * 0.01
    flagged = np.zeros(101, bool)
    flagged[11:20] = True
    out = S.intervals_touching(row_t, flagged, 0.1 * np.arange(11))
    assert np.flatnonzero(out).tolist() == [1]
