"""What a caller pushes into `online.OnlineVio`, checked at the API's boundary: each function returns the value in
the form the stream keeps, or refuses it with a HybridVioError that says what was wrong."""
from __future__ import annotations

import numpy as np

from hybrid_vio.errors import HybridVioError
from hybrid_vio.sanitize import usable_imu_samples


def finite_vector(values, n: int, what: str) -> np.ndarray:
    try:
        v = np.asarray(values, dtype=float)
    except (TypeError, ValueError):
        raise HybridVioError(f"{what} must be {n} numbers") from None
    if v.shape != (n,) or not np.all(np.isfinite(v)):
        raise HybridVioError(f"{what} must be {n} finite numbers, got shape {v.shape}")
    return v


def number(value, what: str) -> float:
    """float(value) for a number (or a one-element array); anything else is refused naming `what`."""
    try:
        if value is None or isinstance(value, (str, bytes)) or np.size(value) != 1:
            raise TypeError
        return float(np.asarray(value, dtype=float).reshape(()))
    except (TypeError, ValueError):
        raise HybridVioError(f"{what} must be a number, got {value!r}") from None


def frame_time(t_s) -> float:
    if isinstance(t_s, (bool, np.bool_)):
        raise HybridVioError(f"a frame's t_s must be a number, got {t_s!r}")
    check_time_precision(t_s, "a frame's t_s")
    return number(t_s, "a frame's t_s")


def check_time_precision(value, what: str) -> None:
    """Refuse times in a float type narrower than float64: float32 rounds epoch seconds (1.4e9 s) to 128 s, and
    every sample after the first would then repeat a time and be dropped."""
    try:
        dtype = np.asarray(value).dtype  # a list of np.float32 too
    except (TypeError, ValueError):
        return  # not an array of numbers: refused where it is read
    if dtype.kind == "f" and dtype.itemsize < 8:
        raise HybridVioError(f"{what} must be float64 (or Python floats), got {dtype}: it rounds times such as "
                             "epoch seconds to minutes")


def whole_number(value, what: str, least: int = 1) -> int:
    """int(value) for a whole number >= least (an int, a numpy integer or 0-d array, or an integral float)."""
    try:
        if isinstance(value, (bool, str, bytes)):
            raise TypeError
        whole = int(value)
        if whole != value or whole < least:
            raise ValueError
    except (TypeError, ValueError, OverflowError):
        raise HybridVioError(f"{what} must be a whole number >= {least}, got {value!r}") from None
    return whole


def earth_gravity(g, what: str) -> np.ndarray:
    """`graph.estimator.check_gravity` at the API's boundary: its refusal as a HybridVioError."""
    from graph.estimator import check_gravity
    try:
        return check_gravity(g, what)
    except ValueError as err:
        raise HybridVioError(str(err)) from None


def _imu_rows(values, n: int, what: str) -> np.ndarray:
    """(n, 3) from (n, 3), or from (3,) for one sample; anything else is refused (a (3, n) array is not taken
    apart silently)."""
    v = np.asarray(values, dtype=float)
    if n == 0 and v.size == 0:
        return np.zeros((0, 3))
    if n == 1 and v.shape == (3,):
        v = v[None]
    if v.shape != (n, 3):
        raise HybridVioError(f"IMU {what} must be (M, 3) for M = {n} sample times (or (3,) for one), got "
                             f"{v.shape}")
    return v


def imu_arrays(t_s, accel_m_s2, gyro_rad_s) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(t (M,), accel (M, 3), gyro (M, 3)) of push_imu's arguments."""
    try:
        raw = np.asarray(t_s)
        check_time_precision(raw, "IMU sample times")
        if raw.dtype.kind not in "iuf":  # float("0.03") would take a string
            raise TypeError(f"times of type {raw.dtype}")
        t = raw.astype(float)
        if t.ndim > 1:
            raise HybridVioError(f"IMU sample times must be a number or (M,), got shape {t.shape}")
        t = np.atleast_1d(t)
        return t, _imu_rows(accel_m_s2, len(t), "accel_m_s2"), _imu_rows(gyro_rad_s, len(t), "gyro_rad_s")
    except (TypeError, ValueError) as err:
        raise HybridVioError(f"IMU samples must be numbers: {err}") from None


def imu_samples_kept(t: np.ndarray, acc: np.ndarray, gyr: np.ndarray, last_t_s: float
                     ) -> tuple[np.ndarray, int, int, int]:
    """Which IMU samples of a push (`imu_arrays`) the stream takes: (kept (M,) bool, how many are dropped as not
    finite, as beyond the physical range (`sanitize.usable_imu_samples`), and as not after the previous sample).
    A sample must come after every usable sample before it, in this push or before it (last_t_s); one dropped as
    not finite or out of range does not raise that bar (its time may be as wrong as its values)."""
    finite = np.isfinite(t) & np.isfinite(acc).all(axis=1) & np.isfinite(gyr).all(axis=1)
    usable = finite & usable_imu_samples(acc, gyr)
    latest_before = np.maximum.accumulate(np.concatenate([[last_t_s], np.where(usable, t, -np.inf)]))[:-1]
    kept = usable & (t > latest_before)
    return kept, int((~finite).sum()), int((finite & ~usable).sum()), int((usable & ~kept).sum())


def checked_measurement(measurement, t_s: float):
    """push_frame's measurement, refused (HybridVioError) unless it is None, a `graph.estimator.RelativePose`
    (checked when it was made) or (pose6 (6,), variance (6,)) with finite values and positive variances."""
    from graph.estimator import RelativePose
    if measurement is None or isinstance(measurement, RelativePose):
        return measurement
    what = f"the measurement of the frame at t={t_s:.6f} s"
    if not isinstance(measurement, (tuple, list)) or len(measurement) != 2:
        raise HybridVioError(f"{what} must be (pose6, variance), a RelativePose or None, got "
                             f"{type(measurement).__name__}")
    pose6 = finite_vector(measurement[0], 6, f"{what}: pose6")
    var = finite_vector(measurement[1], 6, f"{what}: variance")
    if np.any(var <= 0.0):
        raise HybridVioError(f"{what}: variances must be positive, got {var.tolist()}")
    return pose6, var
