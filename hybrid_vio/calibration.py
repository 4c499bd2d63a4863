"""IMU timing and residual rotation of the KITTI IMU rows, fitted by matching integrated gyro to ground truth.

The KITTI IMU files hold `rows_per_frame` rows per camera frame interval, but they are not on their nominal clock
(`../shared/data/kitti/README.md`). The model fitted here:

- IMU row r is a sample of the gyro (rad/s, IMU *data* frame) at a uniform row period `frame_period_s /
  rows_per_frame`; between rows the rate is linear in time.
- Image i sits at (fractional) row `rows_per_frame * i + image_row_offset`.
- The IMU data frame is rotated from the nominal IMU frame: `T_cam_imu_data = T_cam_imu_nominal @ [Exp(c), 0; 0, 1]`
  with `c = rotation_correction_rad` (rotation vector, rad). So a rotation R_nom expressed in the nominal IMU frame
  reads `Exp(c)^T R_nom Exp(c)` in the data frame.

The residual of one window of `window_frames` frames starting at frame i is
`Log(R_gt_data(i, i+W)^T R_gyro(i, i+W))` (rad, data frame), where R_gt_data is the ground-truth relative rotation of
camera 0 moved into the IMU data frame and R_gyro the gyro integrated over the window's rows. Note that the frame period
acts as a scale factor on the gyro increments (the window's length in rows does not depend on it), the row offset
slides the window along the rows, and the rotation turns the axes: the three are separable, which makes the fit
well-posed on sequences that turn.

Fit: a grid over the offset, where for each offset the scale and the rotation have a closed form (similarity
Procrustes on the windows' rotation vectors, since `Log(Q R Q^T) = Q Log(R)`), then a joint robust refinement of all
five numbers with `scipy.optimize.least_squares` on the exact residuals.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from hybrid_vio.errors import HybridVioError

NOMINAL_FRAME_PERIOD_S = 0.1
DEFAULT_WINDOW_FRAMES = 10


@dataclass(frozen=True)
class GyroWindowData:
    """One sequence's inputs to the fit.

    name: sequence name; gyro_rad_s (M, 3): the IMU rows' gyro, data frame; R_imu_rel (K, 3, 3): ground-truth
    rotation from frame starts[k] to frame starts[k] + window_frames, in the *nominal* IMU frame
    (R_imu_i^T R_imu_j); starts (K,) int: first frame of each window; rows_per_frame: IMU rows per frame interval.
    """

    name: str
    gyro_rad_s: np.ndarray
    R_imu_rel: np.ndarray
    starts: np.ndarray
    window_frames: int
    rows_per_frame: int


@dataclass(frozen=True)
class TimingFit:
    """The fitted numbers and the residual statistics before and after.

    frame_period_s, image_row_offset (rows), rotation_correction_rad (3,) as in the module docstring;
    rms_before_mrad / rms_after_mrad (3,): RMS per data-frame axis (x fwd, y left, z up) of the window residuals in
    mrad, before = nominal period, offset 0, no rotation; mean_abs_*: the same as mean absolute values;
    windows: number of windows used, per sequence name.
    """

    frame_period_s: float
    image_row_offset: float
    rotation_correction_rad: np.ndarray
    rows_per_frame: int
    window_frames: int
    rms_before_mrad: np.ndarray
    rms_after_mrad: np.ndarray
    mean_abs_before_mrad: np.ndarray
    mean_abs_after_mrad: np.ndarray
    windows: dict


# ---------------------------------------------------------------- gyro integration
def integrate_gyro(gyro_rad_s: np.ndarray, row_dt_s: float, start_row: np.ndarray,
                   end_row: np.ndarray) -> np.ndarray:
    """Rotations R_start_end (K, 3, 3) from integrating the gyro between fractional rows.

    gyro_rad_s (M, 3): rate samples at rows 0..M-1, one every row_dt_s seconds, linear in between.
    start_row, end_row (K,): fractional row coordinates with 0 <= start <= end <= M - 1.
    Each window is cut at the integer rows; over each piece the rate at its midpoint times its duration is one
    rotation increment (exact for the integral of a linear rate; the composition error is second order in the
    10 ms piece).
    """
    gyro = np.asarray(gyro_rad_s, dtype=float)
    s0 = np.asarray(start_row, dtype=float)
    s1 = np.asarray(end_row, dtype=float)
    m = len(gyro)
    if np.any(s0 < -1e-9) or np.any(s1 > m - 1 + 1e-9) or np.any(s1 < s0):
        raise HybridVioError(f"gyro windows must lie inside the rows 0..{m - 1}")
    base = np.floor(s0)
    n_steps = int(np.max(np.ceil(s1) - base)) if len(s0) else 0
    rot = Rotation.identity(len(s0))
    a = s0.copy()
    for k in range(1, n_steps + 1):
        b = np.clip(base + k, s0, s1)
        length = b - a
        mid = 0.5 * (a + b)
        r0 = np.clip(np.floor(mid).astype(int), 0, m - 2)
        w = (mid - r0)[:, None]
        rate = (1.0 - w) * gyro[r0] + w * gyro[r0 + 1]
        rot = rot * Rotation.from_rotvec(rate * (length * row_dt_s)[:, None])
        a = b
    return rot.as_matrix()


def window_rotations(data: GyroWindowData, frame_period_s: float, image_row_offset: float) -> np.ndarray:
    """Integrated gyro R_gyro (K, 3, 3) over each window of `data`, data frame.

    The gyro is integrated once per frame interval (rows rows_per_frame*j + offset .. rows_per_frame*(j+1) + offset)
    and the windows are products of W consecutive intervals: W times less work than integrating every window.
    """
    members = data.starts[:, None] + np.arange(data.window_frames)[None, :]  # (K, W) intervals of each window
    intervals, where = np.unique(members, return_inverse=True)
    where = where.reshape(members.shape)
    start = data.rows_per_frame * intervals + image_row_offset
    F = integrate_gyro(data.gyro_rad_s, frame_period_s / data.rows_per_frame, start, start + data.rows_per_frame)
    R = F[where[:, 0]]
    for k in range(1, data.window_frames):
        R = R @ F[where[:, k]]
    return R


def window_residuals(data: GyroWindowData, frame_period_s: float, image_row_offset: float,
                     rotation_correction_rad: np.ndarray) -> np.ndarray:
    """Residuals (K, 3) rad, data frame: Log(R_gt_data^T R_gyro) of each window of `data`."""
    R_gyro = window_rotations(data, frame_period_s, image_row_offset)
    Q = Rotation.from_rotvec(np.asarray(rotation_correction_rad, dtype=float)).as_matrix()
    R_gt_data = Q.T @ data.R_imu_rel @ Q
    return Rotation.from_matrix(np.swapaxes(R_gt_data, 1, 2) @ R_gyro).as_rotvec()


def gyro_scale_errors(data: GyroWindowData, frame_period_s: float, image_row_offset: float,
                      rotation_correction_rad: np.ndarray, outlier_mrad: float = 20.0) -> np.ndarray:
    """Scale-factor error s (3,) per data-frame axis of the gyro against the ground truth, on the windows of `data`
    with the timing applied: the least-squares fit of residual = s * theta_gt + b (b a constant rate times the window
    length: bias, Earth rate), axis by axis, theta_gt the window's ground-truth rotation vector (data frame); exact to
    first order in s (the residual couples the axes at second order).
    Windows with a residual over outlier_mrad (an upsampled stretch of the recording) are left out."""
    res = window_residuals(data, frame_period_s, image_row_offset, rotation_correction_rad)
    Q = Rotation.from_rotvec(np.asarray(rotation_correction_rad, dtype=float)).as_matrix()
    theta = Rotation.from_matrix(Q.T @ data.R_imu_rel @ Q).as_rotvec()
    keep = np.abs(res).max(axis=1) < outlier_mrad * 1e-3
    scale = np.zeros(3)
    for axis in range(3):
        X = np.stack([theta[keep, axis], np.ones(keep.sum())], axis=1)
        scale[axis] = np.linalg.lstsq(X, res[keep, axis], rcond=None)[0][0]
    return scale


def windows_for_offsets(n_frames: int, n_rows: int, rows_per_frame: int, window_frames: int,
                        max_offset_rows: float, interval_valid: np.ndarray | None = None) -> np.ndarray:
    """First frames (K,) of the windows usable for every offset in [-max_offset_rows, max_offset_rows].

    A window i..i+W is kept when its rows stay inside 0..n_rows-1 for every such offset and, where interval_valid
    (n_frames-1,) bool is given, all W of its frame intervals (and one neighbour on each side, since the offset
    moves the window by up to that much) are valid.
    """
    starts = np.arange(0, n_frames - window_frames)
    first_row = rows_per_frame * starts - max_offset_rows
    last_row = rows_per_frame * (starts + window_frames) + max_offset_rows
    keep = (first_row >= 0) & (last_row <= n_rows - 1)
    if interval_valid is not None:
        valid = np.asarray(interval_valid, dtype=bool)
        reach = int(np.ceil(max_offset_rows / rows_per_frame))
        bad = np.concatenate([np.zeros(1, int), np.cumsum(~valid)])  # bad[k] = invalid intervals among 0..k-1
        lo = np.clip(starts - reach, 0, len(valid))
        hi = np.clip(starts + window_frames + reach, 0, len(valid))
        keep &= (bad[hi] - bad[lo]) == 0
    return starts[keep]


def make_window_data(name: str, R_world_imu: np.ndarray, gyro_rad_s: np.ndarray, rows_per_frame: int = 10,
                     window_frames: int = DEFAULT_WINDOW_FRAMES, max_offset_rows: float = 20.0,
                     interval_valid: np.ndarray | None = None) -> GyroWindowData:
    """Windows of one sequence from its nominal-IMU-frame orientations R_world_imu (N, 3, 3) and gyro rows (M, 3).

    R_world_imu[k] = R_world_cam0[k] @ R_cam0_imu_nominal; the gyro rows are in the IMU data frame.
    """
    R = np.asarray(R_world_imu, dtype=float)
    starts = windows_for_offsets(len(R), len(gyro_rad_s), rows_per_frame, window_frames, max_offset_rows,
                                 interval_valid)
    if len(starts) == 0:
        raise HybridVioError(f"sequence {name}: no usable {window_frames}-frame window (too short, or every window "
                             f"has an IMU gap)")
    R_rel = np.swapaxes(R[starts], 1, 2) @ R[starts + window_frames]
    return GyroWindowData(name, np.asarray(gyro_rad_s, dtype=float), R_rel, starts, window_frames, rows_per_frame)


# ---------------------------------------------------------------- the fit
def _similarity_procrustes(theta_gyro: np.ndarray, theta_gt: np.ndarray) -> tuple[float, np.ndarray, float]:
    """min over s > 0, Q in SO(3) of sum |s theta_gyro - Q theta_gt|^2; returns (s, Q, cost)."""
    M = theta_gyro.T @ theta_gt
    U, _, Vt = np.linalg.svd(M)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    Q = U @ D @ Vt
    mapped = theta_gt @ Q.T
    s = float(np.sum(mapped * theta_gyro) / np.sum(theta_gyro * theta_gyro))
    cost = float(np.sum((s * theta_gyro - mapped) ** 2))
    return s, Q, cost


def fit_timing(datasets: list[GyroWindowData], max_offset_rows: float = 20.0, grid_step_rows: float = 0.5,
               robust_scale_mrad: float = 2.0) -> TimingFit:
    """Fit frame period, image row offset and rotation correction to all windows of `datasets` together.

    The offset is searched over [-max_offset_rows, max_offset_rows] (the windows must have been made with at least
    that margin), then refined jointly with the other four numbers by least squares with a soft-L1 loss of scale
    robust_scale_mrad (so stretches of bad IMU, such as KITTI's upsampled holes, do not pull the fit).
    """
    if not datasets:
        raise HybridVioError("no sequences to fit the IMU timing on")
    rows = {d.rows_per_frame for d in datasets}
    windows = {d.window_frames for d in datasets}
    if len(rows) != 1 or len(windows) != 1:
        raise HybridVioError("all sequences must have the same rows per frame and window length")
    rows_per_frame, window_frames = rows.pop(), windows.pop()
    theta_gt = np.concatenate([Rotation.from_matrix(d.R_imu_rel).as_rotvec() for d in datasets])
    if np.linalg.matrix_rank(theta_gt, tol=1e-3 * max(np.abs(theta_gt).max(), 1e-12)) < 2:
        raise HybridVioError("the ground truth does not rotate about two independent axes: the IMU rotation "
                             "correction is not observable on these sequences")

    p0 = NOMINAL_FRAME_PERIOD_S
    best = None
    for offset in np.arange(-max_offset_rows, max_offset_rows + 1e-9, grid_step_rows):
        theta_gyro = np.concatenate([Rotation.from_matrix(window_rotations(d, p0, offset)).as_rotvec()
                                     for d in datasets])
        s, Q, cost = _similarity_procrustes(theta_gyro, theta_gt)
        if best is None or cost < best[0]:
            best = (cost, offset, s, Q)
    _, offset0, s0, Q0 = best
    # Q maps nominal-frame vectors into the data frame: Q = Exp(c)^T
    # s scales the gyro angles of the nominal period onto the truth's: the period is s times the nominal one
    x0 = np.concatenate([[p0 * s0, offset0], Rotation.from_matrix(Q0.T).as_rotvec()])

    def residuals(x):
        return 1e3 * np.concatenate([window_residuals(d, x[0], x[1], x[2:]).ravel() for d in datasets])

    from hybrid_vio.datasets.kitti import MAX_ROTATION_CORRECTION_RAD as c_max
    lower = [0.5 * p0, -max_offset_rows, -c_max, -c_max, -c_max]
    upper = [2.0 * p0, max_offset_rows, c_max, c_max, c_max]
    x0 = np.clip(x0, np.add(lower, 1e-9), np.subtract(upper, 1e-9))
    sol = least_squares(residuals, x0, loss="soft_l1", f_scale=robust_scale_mrad, bounds=(lower, upper),
                        x_scale=[1e-4, 0.1, 1e-3, 1e-3, 1e-3], diff_step=[1e-6, 1e-4, 1e-4, 1e-4, 1e-4])
    x = sol.x
    before = residuals(np.array([p0, 0.0, 0.0, 0.0, 0.0])).reshape(-1, 3)
    after = residuals(x).reshape(-1, 3)
    return TimingFit(
        frame_period_s=float(x[0]), image_row_offset=float(x[1]), rotation_correction_rad=x[2:].copy(),
        rows_per_frame=rows_per_frame, window_frames=window_frames,
        rms_before_mrad=np.sqrt(np.mean(before ** 2, axis=0)), rms_after_mrad=np.sqrt(np.mean(after ** 2, axis=0)),
        mean_abs_before_mrad=np.mean(np.abs(before), axis=0), mean_abs_after_mrad=np.mean(np.abs(after), axis=0),
        windows={d.name: len(d.starts) for d in datasets})


def residual_stats_mrad(datasets: list[GyroWindowData], frame_period_s: float, image_row_offset: float,
                        rotation_correction_rad: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(RMS (3,), mean absolute (3,)) per data-frame axis, mrad, of the window residuals of all `datasets`."""
    res = 1e3 * np.concatenate([window_residuals(d, frame_period_s, image_row_offset, rotation_correction_rad)
                                for d in datasets])
    return np.sqrt(np.mean(res ** 2, axis=0)), np.mean(np.abs(res), axis=0)


def pair_disagreement_mrad(R_world_imu: np.ndarray, gyro_rad_s: np.ndarray, timing, stretch_pairs: int = 100,
                           rows_per_frame: int = 10) -> np.ndarray:
    """How far the gyro misses the ground truth frame pair by frame pair: RMS (K, 3), mrad, per data-frame axis and
    per stretch of `stretch_pairs` consecutive pairs, of Log(R_gt_data^T R_gyro) over one frame interval.

    R_world_imu (N, 3, 3): ground-truth orientations in the nominal IMU frame; gyro_rad_s (M, 3): the IMU rows
    (data frame, rows_per_frame per interval); timing: a `KittiImuTiming` (its clock and rotation correction).
    Pairs with a window cut off by the rows' ends are left out; K = usable pairs // stretch_pairs.
    """
    margin = max(20.0, np.ceil(abs(timing.image_row_offset)) + 1.0)  # the windows the timing's offset keeps inside
    data = make_window_data("pairs", R_world_imu, gyro_rad_s, rows_per_frame, window_frames=1,
                            max_offset_rows=margin)
    r = window_residuals(data, timing.frame_period_s, timing.image_row_offset,
                         np.asarray(timing.rotation_correction_rad, dtype=float))
    k = len(r) // stretch_pairs
    return 1e3 * np.sqrt(np.mean(r[:k * stretch_pairs].reshape(k, stretch_pairs, 3) ** 2, axis=1))


# ---------------------------------------------------------------- data in the KITTI odometry layout
def sequence_window_data(root, seq: str, *, imu_dir=None, rows_per_frame: int = 10,
                         window_frames: int = DEFAULT_WINDOW_FRAMES, max_offset_rows: float = 20.0,
                         frames: tuple[int, int] | None = None) -> GyroWindowData:
    """The fit's windows of one sequence of a KITTI-odometry-layout folder (read with `load_kitti_odometry`).

    The IMU is loaded on the nominal row clock (row r at r * 0.1 / rows_per_frame s), which recovers each row's
    index; rows of intervals that frame_valid marks bad are absent there and the windows touching them are left
    out. The ground truth is camera 0, moved into the nominal IMU frame with the sequence's T_cam_imu.
    frames: optional (first, stop) to use frames first..stop-1 only (and their rows).
    """
    from hybrid_vio.datasets.kitti import KittiImuTiming, load_kitti_odometry

    nominal = KittiImuTiming(frame_period_s=NOMINAL_FRAME_PERIOD_S, rows_per_frame=rows_per_frame)
    s = load_kitti_odometry(root, seq, imu_dir=imu_dir, imu_timing=nominal, with_images=False)
    if s.imu is None or s.gt is None:
        missing = "IMU (imu/NN.mat)" if s.imu is None else "ground truth (poses/NN.txt)"
        raise HybridVioError(f"sequence {seq} has no {missing}: the IMU calibration needs both", path=root)
    row_dt = NOMINAL_FRAME_PERIOD_S / rows_per_frame
    idx = np.rint(s.imu.t_s / row_dt).astype(int)
    gyro = np.full((idx.max() + 1, 3), np.nan)
    gyro[idx] = s.imu.gyro_rad_s
    R_world_imu = s.gt.poses[:, :3, :3] @ s.calib.T_cam_imu[:3, :3]
    valid = np.asarray(s.imu_interval_sampled, dtype=bool)  # upsampled rows too: the robust scale handles them
    if frames is not None:
        first, stop = frames
        if not 0 <= first < stop <= len(R_world_imu):
            raise HybridVioError(f"sequence {seq}: frames {first}..{stop - 1} are outside 0..{len(R_world_imu) - 1}")
        R_world_imu = R_world_imu[first:stop]
        gyro = gyro[rows_per_frame * first: rows_per_frame * (stop - 1) + 1]
        valid = valid[first:stop - 1]
    data = make_window_data(seq, R_world_imu, gyro, rows_per_frame, window_frames, max_offset_rows, valid)
    start = rows_per_frame * data.starts - max_offset_rows
    used = np.zeros(len(gyro) + 1, int)
    np.add.at(used, np.floor(start).astype(int), 1)
    np.add.at(used, np.ceil(start + rows_per_frame * window_frames + 2 * max_offset_rows).astype(int) + 1, -1)
    if np.any(np.isnan(gyro[np.cumsum(used)[:-1] > 0])):
        raise HybridVioError(f"sequence {seq}: gyro rows inside the usable windows are missing", path=root)
    return data


def white_noise_density(t_s: np.ndarray, samples: np.ndarray) -> np.ndarray:
    """Noise density (3,) (unit/sqrt(Hz)) of the white part of IMU samples (M, 3) taken at the times t_s (M,).

    The second difference x[k+1] - 2 x[k] + x[k-1] of white noise of sigma s per sample has variance 6 s^2, while a
    smooth motion contributes almost nothing at 100 Hz; s comes from its median absolute value (robust to spikes),
    and density = s sqrt(dt). Exactly-zero second differences (stretches a recorder filled by linear interpolation)
    are left out.
    """
    x = np.asarray(samples, dtype=float)
    if x.ndim != 2 or x.shape[1] != 3 or len(x) < 3 or len(t_s) != len(x):
        raise HybridVioError(f"white_noise_density needs (M >= 3, 3) samples and (M,) times; got {x.shape}, "
                             f"{np.shape(t_s)}")
    d2 = x[2:] - 2.0 * x[1:-1] + x[:-2]
    d2 = d2[np.abs(d2).max(axis=1) > 1e-12]
    if not len(d2):
        return np.zeros(3)
    sigma = 1.4826 * np.median(np.abs(d2), axis=0) / np.sqrt(6.0)
    return sigma * np.sqrt(float(np.median(np.diff(t_s))))
