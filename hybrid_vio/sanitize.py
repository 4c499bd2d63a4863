"""Bad samples at the data boundary: the one implementation that the loaders and the fault suite share.

What a loader does with samples a valid `Sequence` cannot hold, instead of refusing the whole file:
- IMU samples that are not finite or beyond any vehicle IMU's range (`usable_imu_samples`: a glitch, not a
  motion), or whose time does not exceed the last kept sample's, are dropped (`clean_imu_samples`), with one
  warning giving the count and the first one;
- camera frames whose time is not finite or does not exceed the last kept frame's (a duplicated or decreasing row
  of an image list or times.txt) are dropped (`increasing`, `warn_dropped_frames`); the caller drops the same rows
  of everything attached to them (images, ground truth), so the frames stay aligned. (The loaders' readers refuse
  a camera time that is not a number first: a NaN in times.txt is a one-line error naming its line.)

The IMU-gap rule (`imu_interval_coverage`): a frame interval is IMU-valid when samples bracket it and no spacing
of samples inside it exceeds MAX_BRIDGED_SPACING_PERIODS nominal sample periods. A lone missing sample (a spacing of
2 periods) is bridged by linear interpolation, as the network's resampling (`windows.imu_for_pair`) and the
preintegration do between any two samples; two or more in a row make a gap. The graph's `imu_gap_s` is derived
from the same rule (`imu_gap_threshold_s`), so the loader and the graph agree on what a gap is.

Upsampled stretches (`linearly_filled_rows`, `intervals_touching`): rows that a data set filled by linear
interpolation between low-rate values (the KITTI IMU files: about 1.6 s stretches from 10 Hz in 00, 02, 05, 06)
are samples, but not measurements; the loader marks the frame intervals that use them, which are then not
IMU-valid either.
"""
from __future__ import annotations

import logging

import numpy as np

from hybrid_vio.errors import HybridVioError
from hybrid_vio.sequence import ImuSamples

log = logging.getLogger(__name__)

MAX_BRIDGED_SPACING_PERIODS = 2.5
LINEAR_FILL_TOLERANCE = 1e-9
"""A block of rows counts as filled by linear interpolation when every second difference of its inner rows is
below this (the KITTI files hold the interpolated values to double precision; measured rows differ by far more)."""


def imu_gap_threshold_s(sample_period_s: float) -> float:
    """The longest spacing of IMU samples (s) that is bridged, not a gap, for a nominal sample period (s)."""
    return MAX_BRIDGED_SPACING_PERIODS * float(sample_period_s)


def increasing(t_s: np.ndarray) -> np.ndarray:
    """(N,) bool: the entries of t_s (N,) (float or integer) that are finite and exceed every earlier kept entry (the
    first of a run of duplicates is kept; a time that goes back is dropped until the times pass the last kept one)."""
    t_s = np.asarray(t_s)  # integers (ns) are compared exactly
    keep = np.zeros(len(t_s), bool)
    last = -np.inf
    for i, t in enumerate(t_s):
        if np.isfinite(t) and t > last:
            keep[i] = True
            last = t
    return keep


def warn_dropped_frames(where: str, keep: np.ndarray, t_s: np.ndarray, lines: np.ndarray | None = None) -> None:
    """One warning for the camera frames that `keep` (N,) drops: the count and the first (its file line if given)."""
    bad = np.flatnonzero(~np.asarray(keep, bool))
    if not bad.size:
        return
    first = int(bad[0])
    at = f"line {int(lines[first])}" if lines is not None else f"frame {first}"
    log.warning("%s: dropped %d of %d camera frames whose time is not finite or does not increase (first: %s, "
                "t = %r s); their images and ground truth are dropped with them", where, bad.size, len(keep), at,
                float(np.asarray(t_s, float)[first]))


MAX_ACCEL_M_S2 = 490.0  # 50 g
MAX_GYRO_RAD_S = 35.0
"""The largest specific force (50 g) and turn rate (35 rad/s, 2000 deg/s) an IMU sample may read: above the full
scale of the vehicle and drone IMUs this project reads (the EuRoC ADIS16448: 18 g, 17 rad/s; consumer MEMS up to
16 g, 2000 deg/s). A sample beyond them is a glitch (a bit flip, a driver fault), and one of 1e3 m/s^2 took a
EuRoC run's ATE from 4 to 26 m."""


def usable_imu_samples(accel_m_s2: np.ndarray, gyro_rad_s: np.ndarray) -> np.ndarray:
    """(M,) bool: the samples of accel_m_s2 (M, 3) and gyro_rad_s (M, 3) that are finite and within
    MAX_ACCEL_M_S2 / MAX_GYRO_RAD_S (norms)."""
    accel, gyro = np.asarray(accel_m_s2, float), np.asarray(gyro_rad_s, float)
    with np.errstate(invalid="ignore", over="ignore"):
        return (np.isfinite(accel).all(axis=1) & np.isfinite(gyro).all(axis=1)
                & (np.linalg.norm(accel, axis=1) <= MAX_ACCEL_M_S2) & (np.linalg.norm(gyro, axis=1) <= MAX_GYRO_RAD_S))


def clean_imu_samples(t_s: np.ndarray, gyro_rad_s: np.ndarray, accel_m_s2: np.ndarray, where: str,
                      lines: np.ndarray | None = None) -> tuple[ImuSamples, np.ndarray]:
    """(ImuSamples, keep (M,) bool) from raw samples t_s (M,), gyro_rad_s (M, 3), accel_m_s2 (M, 3): the samples
    that are not finite or beyond the range (`usable_imu_samples`), or whose time does not exceed the last kept
    one's, are dropped, with one warning (count and first; `lines` (M,) names its file line)."""
    t = np.asarray(t_s, float)
    gyro, accel = np.asarray(gyro_rad_s, float), np.asarray(accel_m_s2, float)
    usable = usable_imu_samples(accel, gyro)
    keep = np.zeros(len(t), bool)
    keep[usable] = increasing(t[usable])
    bad = np.flatnonzero(~keep)
    if bad.size:
        first = int(bad[0])
        at = f"line {int(lines[first])}" if lines is not None else f"sample {first}"
        n_unusable = int((~usable).sum())
        log.warning("%s: dropped %d of %d IMU samples (%d not finite or beyond %g m/s^2 / %g rad/s, %d whose time "
                    "does not increase; first: %s, t = %.6f s); a lone one is bridged, two or more in a row make an "
                    "IMU gap", where, bad.size, len(t), n_unusable, MAX_ACCEL_M_S2, MAX_GYRO_RAD_S,
                    bad.size - n_unusable, at, t[first])
    return ImuSamples(t[keep], gyro[keep], accel[keep]), keep


def imu_interval_coverage(imu_t_s: np.ndarray, cam_t_s: np.ndarray, sample_period_s: float) -> np.ndarray:
    """(N-1,) bool: True where IMU samples at imu_t_s (M,) bracket [t_k, t_k+1] of cam_t_s (N,) and no spacing of
    them inside it exceeds `imu_gap_threshold_s(sample_period_s)`."""
    imu_t_s, cam_t_s = np.asarray(imu_t_s, float), np.asarray(cam_t_s, float)
    valid = np.zeros(max(len(cam_t_s) - 1, 0), bool)
    if len(imu_t_s) < 2 or not len(valid):
        return valid
    lo = np.searchsorted(imu_t_s, cam_t_s[:-1], side="right") - 1   # last sample at or before t_k
    hi = np.searchsorted(imu_t_s, cam_t_s[1:], side="left")         # first sample at or after t_k+1
    inside = (lo >= 0) & (hi < len(imu_t_s))
    too_long = np.diff(imu_t_s) > imu_gap_threshold_s(sample_period_s)
    # intervals with a long spacing among spacings lo .. hi-1: a prefix sum of the long ones (hi > lo always)
    count = np.concatenate([[0], np.cumsum(too_long)])
    lo_c, hi_c = np.clip(lo, 0, len(too_long)), np.clip(hi, 0, len(too_long))
    valid[inside] = (count[hi_c] - count[lo_c])[inside] == 0
    return valid


def check_imu_covers_images(imu_t_s: np.ndarray, cam_t_s: np.ndarray, covered: np.ndarray, path) -> None:
    """A HybridVioError naming the IMU file `path` where its samples imu_t_s (M,) cover none of the image intervals
    of cam_t_s (N,) (`covered` (N-1,), imu_interval_coverage's): every mode reads the IMU between the images, and a
    stream in another clock or unit (seconds for ns) would otherwise run on nothing."""
    if not len(covered) or covered.any():
        return
    if not len(imu_t_s):
        raise HybridVioError("the IMU holds no usable sample", path=path)
    raise HybridVioError(f"the IMU covers none of the {len(covered)} image intervals: its samples span "
                         f"{imu_t_s[0]:.3f} to {imu_t_s[-1]:.3f} s, the images {cam_t_s[0]:.3f} to {cam_t_s[-1]:.3f} s "
                         "(the same clock and unit?)", path=path)


def linearly_filled_rows(rows: np.ndarray, rows_per_block: int) -> np.ndarray:
    """(R,) bool: the inner rows of each block of rows_per_block + 1 rows (rows b*p .. (b+1)*p of rows (R, C)) whose
    values lie on straight lines between the block's end rows, i.e. were filled by linear interpolation from one
    value per block. Non-finite rows are never flagged."""
    rows = np.asarray(rows, float)
    per = int(rows_per_block)
    filled = np.zeros(len(rows), bool)
    n_blocks = (len(rows) - 1) // per if len(rows) > per else 0
    if per < 2 or not n_blocks:
        return filled
    d2 = np.abs(rows[2:] - 2 * rows[1:-1] + rows[:-2]).max(axis=1)  # d2[r - 1] belongs to row r
    d2 = np.append(np.where(np.isfinite(d2), d2, np.inf), np.inf)  # (R - 1,): whole blocks can be cut out
    blocks = d2[:n_blocks * per].reshape(n_blocks, per)[:, :per - 1]  # rows b*p+1 .. b*p+p-1 of each block
    linear = blocks.max(axis=1) < LINEAR_FILL_TOLERANCE
    r = np.arange(n_blocks * per + 1)
    inner = r % per != 0
    filled[r[inner]] = linear[r[inner] // per]
    return filled


def intervals_touching(row_t_s: np.ndarray, flagged: np.ndarray, cam_t_s: np.ndarray) -> np.ndarray:
    """(N-1,) bool: frame intervals [t_k, t_k+1] of cam_t_s (N,) that use a flagged row: one timed inside it, or
    one of the two rows bracketing it, the last at or before t_k and the first at or after t_k+1 (preintegration
    and resampling interpolate from those, as `graph.imu.ImuBuffer.segments` does). row_t_s (R,) increasing,
    flagged (R,) bool."""
    row_t_s, cam_t_s = np.asarray(row_t_s, float), np.asarray(cam_t_s, float)
    flagged = np.asarray(flagged, bool)
    out = np.zeros(max(len(cam_t_s) - 1, 0), bool)
    if not flagged.any() or not len(out):
        return out
    # the last row at or before t_k and the first at or after t_k+1 (a row at t_k itself is its own bracket)
    lo = np.searchsorted(row_t_s, cam_t_s[:-1], side="right") - 1
    hi = np.searchsorted(row_t_s, cam_t_s[1:], side="left")
    lo, hi = np.clip(lo, 0, len(row_t_s) - 1), np.clip(hi, 0, len(row_t_s) - 1)
    count = np.concatenate([[0], np.cumsum(flagged)])
    return (count[hi + 1] - count[lo]) > 0
