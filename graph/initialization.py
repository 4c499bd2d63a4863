"""Starting the estimator without ground truth: from a still IMU, or from a moving start's relative poses.

Still start: over a still stretch the mean specific force is -gravity in the body frame (its direction gives the
tilt) and the mean gyro is its bias. Moving start: relative poses of metric scale between consecutive frames (the
network's) are aligned with the IMU preintegration of the same intervals, the linear visual-inertial alignment of
VINS-Mono (Qin, Li, Shen 2018, Sec. V-B) with the scale known: velocities and the gravity vector in the first body
frame solve one linear least-squares problem, then gravity is refined on the sphere of its known magnitude.

World frame of both (`level_world_rotation`): gravity-aligned with z up (gravity = [0, 0, -g]), the first camera at
the origin, the first camera's optical axis (z) projected on the horizontal plane along world +x (ROS REP-103: x
forward, z up); if the optical axis is within 25 degrees of vertical, the image's up direction (-y) is used instead.

gtsam + numpy only. Conventions as in `graph.estimator`: body = IMU frame, T_body_cam camera into body, pose
covariances [rotation, translation] of the right perturbation, velocity in the world frame, bias [acc, gyro].
"""
from __future__ import annotations

from dataclasses import dataclass

import gtsam
import numpy as np

from graph.config import EstimatorConfig, InitConfig, speed_beyond_limit
from graph.imu import ImuBuffer, make_params, preintegrate

Z_UP = np.array([0.0, 0.0, 1.0])
VERTICAL_AXIS_COS = np.cos(np.radians(25.0))  # an optical axis closer than this to vertical has no usable heading


@dataclass(frozen=True)
class Stillness:
    """How still an IMU stretch was: spreads (norm of the per-axis standard deviations) of block means, and the
    magnitude of the mean specific force."""

    accel_spread_m_s2: float
    gyro_spread_rad_s: float
    specific_force_m_s2: float
    duration_s: float
    still: bool

    def describe(self, config: InitConfig) -> str:
        return (f"accelerometer spread {self.accel_spread_m_s2:.3g} m/s^2 (still if below "
                f"{config.static_accel_spread_m_s2:g}), gyro spread {self.gyro_spread_rad_s:.3g} rad/s (still if below "
                f"{config.static_gyro_spread_rad_s:g}), mean specific force {self.specific_force_m_s2:.3f} m/s^2 "
                f"(still if within {100 * config.static_gravity_tolerance:g}% of gravity) over {self.duration_s:.2f} s")


@dataclass(frozen=True)
class StartState:
    """The first state and its prior: T_world_body (4, 4), v_world_m_s (3,), bias_acc_gyro (6,), cov_pose (6, 6)
    [rot, trans] body frame, cov_vel (3, 3) world, cov_bias (6, 6) [acc, gyro], gravity_world_m_s2 (3,); how: one line
    on where it came from."""

    T_world_body: np.ndarray
    v_world_m_s: np.ndarray
    bias_acc_gyro: np.ndarray
    cov_pose: np.ndarray
    cov_vel: np.ndarray
    cov_bias: np.ndarray
    gravity_world_m_s2: np.ndarray
    how: str


def block_means(t_s: np.ndarray, values: np.ndarray, block_s: float) -> np.ndarray:
    """Means (B, 3) of values (M, 3) over consecutive blocks of block_s seconds from t_s[0]; blocks holding fewer
    than 3/4 of the typical count (the ends, gaps) are left out."""
    if not len(t_s):
        return np.zeros((0, values.shape[1]))
    idx = np.floor((np.asarray(t_s, float) - t_s[0]) / block_s + 1e-9).astype(int)
    counts = np.bincount(idx)
    sums = np.stack([np.bincount(idx, weights=values[:, i]) for i in range(values.shape[1])], axis=1)
    full = counts >= 0.75 * np.median(counts[counts > 0])
    return sums[full] / counts[full, None]


def stillness(t_s: np.ndarray, accel_m_s2: np.ndarray, gyro_rad_s: np.ndarray, config: InitConfig,
              gravity_m_s2: float) -> Stillness:
    """Spreads of the block means (config.static_block_s) of accel (M, 3) and gyro (M, 3) over t_s (M,), and whether
    both are below the config's thresholds (needs at least 3 blocks) and the mean specific force is gravity's."""
    t_s = np.asarray(t_s, float)
    accel_m_s2 = np.asarray(accel_m_s2, float).reshape(-1, 3)
    acc = block_means(t_s, accel_m_s2, config.static_block_s)
    gyr = block_means(t_s, np.asarray(gyro_rad_s, float).reshape(-1, 3), config.static_block_s)
    a = float(np.linalg.norm(acc.std(axis=0))) if len(acc) >= 3 else np.inf
    g = float(np.linalg.norm(gyr.std(axis=0))) if len(gyr) >= 3 else np.inf
    f = float(np.linalg.norm(accel_m_s2.mean(axis=0))) if len(accel_m_s2) else np.nan
    still = a < config.static_accel_spread_m_s2 and g < config.static_gyro_spread_rad_s \
        and abs(f - gravity_m_s2) <= config.static_gravity_tolerance * gravity_m_s2
    return Stillness(a, g, f, float(t_s[-1] - t_s[0]) if len(t_s) else 0.0, bool(still))


def rotation_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The smallest rotation R (3, 3) with R a = b, for unit vectors a, b (3,) (a half turn if they are opposite)."""
    v = np.cross(a, b)
    c = float(np.dot(a, b))
    s = float(np.linalg.norm(v))
    if s < 1e-12:
        if c > 0:
            return np.eye(3)
        axis = np.cross(a, [1.0, 0.0, 0.0])
        if np.linalg.norm(axis) < 1e-6:
            axis = np.cross(a, [0.0, 1.0, 0.0])
        return gtsam.Rot3.Rodrigues(axis / np.linalg.norm(axis) * np.pi).matrix()
    return gtsam.Rot3.Rodrigues(v / s * np.arctan2(s, c)).matrix()


def level_world_rotation(up_body: np.ndarray, T_body_cam: np.ndarray) -> np.ndarray:
    """R_world_body (3, 3) of the module's world frame, for the up direction up_body (3,) seen in the body frame."""
    up_body = np.asarray(up_body, float) / np.linalg.norm(up_body)
    R_level = rotation_between(up_body, Z_UP)
    R_body_cam = np.asarray(T_body_cam, float)[:3, :3]
    axis = R_level @ R_body_cam @ np.array([0.0, 0.0, 1.0])
    if abs(axis[2]) > VERTICAL_AXIS_COS:
        axis = R_level @ R_body_cam @ np.array([0.0, -1.0, 0.0])
    yaw = np.arctan2(axis[1], axis[0])
    return gtsam.Rot3.Rz(-yaw).matrix() @ R_level


def _tilt_yaw_cov(up_body: np.ndarray, tilt_cov_perp: np.ndarray, yaw_sigma_rad: float) -> np.ndarray:
    """Rotation covariance (3, 3) in the body frame: tilt_cov_perp (3, 3) for the axes orthogonal to up_body and
    yaw_sigma_rad about it."""
    u = np.asarray(up_body, float) / np.linalg.norm(up_body)
    return tilt_cov_perp + yaw_sigma_rad ** 2 * np.outer(u, u)


def _camera_anchored_cov(cov_rot: np.ndarray, T_body_cam: np.ndarray, pos_sigma_m: float) -> np.ndarray:
    """Pose covariance (6, 6) [rot, trans] of the body (right perturbation) whose rotation has cov_rot (3, 3) while
    the camera stays at the origin (to pos_sigma_m): with T_world_body Exp([phi, rho]) the camera moves by
    R (rho - t_bc x phi), so rho = t_bc x phi plus a small independent part."""
    B = np.vstack([np.eye(3), _skew(np.asarray(T_body_cam, float)[:3, 3])])
    cov = B @ cov_rot @ B.T
    cov[3:, 3:] += np.eye(3) * pos_sigma_m ** 2
    return 0.5 * (cov + cov.T)


def _start_pose(R_world_body: np.ndarray, T_body_cam: np.ndarray) -> np.ndarray:
    """T_world_body (4, 4) with the camera at the world origin."""
    T = np.eye(4)
    T[:3, :3] = R_world_body
    T[:3, 3] = -R_world_body @ np.asarray(T_body_cam, float)[:3, 3]
    return T


def static_start(accel_m_s2: np.ndarray, gyro_rad_s: np.ndarray, T_body_cam: np.ndarray,
                 config: EstimatorConfig, gravity_m_s2: float) -> StartState:
    """The first state of a body at rest from its IMU samples accel (M, 3), gyro (M, 3): tilt from the mean specific
    force, gyro bias the mean gyro, velocity 0, accelerometer bias 0 (at rest it cannot be told from tilt, so the
    tilt prior is as wide as the accelerometer-bias prior makes it)."""
    acc = np.asarray(accel_m_s2, float).reshape(-1, 3)
    gyr = np.asarray(gyro_rad_s, float).reshape(-1, 3)
    f_mean = acc.mean(axis=0)
    up_body = f_mean / np.linalg.norm(f_mean)
    R = level_world_rotation(up_body, T_body_cam)
    tilt = max(config.init_rot_sigma_rad, config.imu.accel_bias_prior_sigma_m_s2 / gravity_m_s2)
    cov_rot = _tilt_yaw_cov(up_body, tilt ** 2 * (np.eye(3) - np.outer(up_body, up_body)), config.init_rot_sigma_rad)
    cov_pose = _camera_anchored_cov(cov_rot, T_body_cam, config.init_pos_sigma_m)
    bias = np.concatenate([np.zeros(3), gyr.mean(axis=0)])
    return StartState(_start_pose(R, T_body_cam), np.zeros(3), bias, cov_pose,
                      np.eye(3) * config.init_vel_sigma_m_s ** 2, _bias_prior(config), _gravity(gravity_m_s2),
                      f"still start: gravity and gyro bias from {len(acc)} IMU samples")


def _gravity(gravity_m_s2: float) -> np.ndarray:
    return np.array([0.0, 0.0, -float(gravity_m_s2)])


def _bias_prior(config: EstimatorConfig) -> np.ndarray:
    imu = config.imu
    return np.diag([imu.accel_bias_prior_sigma_m_s2 ** 2] * 3 + [imu.gyro_bias_prior_sigma_rad_s ** 2] * 3)


@dataclass(frozen=True)
class Alignment:
    """The outcome of `align_moving`: start (None if not consistent), the unconstrained gravity magnitude, the
    velocities v_world_m_s (N+1, 3) of all frames of the run, the reduced chi-square of the fit, and why it failed."""

    start: StartState | None
    gravity_norm_m_s2: float
    velocities_world_m_s: np.ndarray | None
    chi2_per_dof: float
    reason: str = ""


def align_moving(frame_t_s: np.ndarray, rel_cam: np.ndarray, cov_trans_cam: np.ndarray, imu: ImuBuffer,
                 T_body_cam: np.ndarray, config: EstimatorConfig, gravity_m_s2: float,
                 gyro_bias_rad_s: np.ndarray | None = None) -> Alignment:
    """Linear visual-inertial alignment of a run of N+1 frames at frame_t_s (N+1,).

    rel_cam (N, 4, 4): relative poses T_ck_ck+1 (metric), NaN where a pair has none (a lost image: that interval
    keeps its velocity row, the IMU bridges it; at least 2 must be measured); cov_trans_cam (N, 3, 3): the
    covariance of their translation (camera k frame); imu: samples covering the run (body frame); gravity_m_s2: its
    magnitude.
    Rotations come from the gyro (over a second or two far better than learned relative rotations), translations
    from the relative poses.

    In the first body frame b0, with R_k the body-k orientation (gyro), per interval k (gtsam's preintegration
    dP, dV, dt; t_k the relative translation in body k):
        v_k dt + g dt^2 / 2 = R_k (t_k - dP_k)        (position)
        v_k+1 - v_k - g dt  = R_k dV_k                 (velocity)
    weighted by the relative poses' and the preintegration's covariances, for v_0 .. v_N and g (b0 frame).
    """
    n = len(rel_cam)
    frame_t_s = np.asarray(frame_t_s, float)
    shapes_fit = np.shape(rel_cam) == (n, 4, 4) and np.shape(cov_trans_cam) == (n, 3, 3) and len(frame_t_s) == n + 1
    measured = (np.isfinite(np.asarray(rel_cam, float)).all(axis=(1, 2))
                & np.isfinite(np.asarray(cov_trans_cam, float)).all(axis=(1, 2))) if shapes_fit else np.zeros(0, bool)
    n_measured = int(measured.sum())
    if n_measured < 2 or not shapes_fit:
        raise ValueError(f"align_moving needs N >= 2 relative poses for N+1 frames, got {n_measured} measured of {n} "
                         f"and {len(frame_t_s)} frames")
    T_bc = np.asarray(T_body_cam, float)
    T_cb = np.linalg.inv(T_bc)
    R_bc = T_bc[:3, :3]
    gb = np.zeros(3) if gyro_bias_rad_s is None else np.asarray(gyro_bias_rad_s, float)
    bias = gtsam.imuBias.ConstantBias(np.zeros(3), gb)
    params = make_params(config.imu, _gravity(gravity_m_s2))
    rows, rhs, covs = [], [], []
    n_x = 3 * (n + 1) + 3
    R_k = np.eye(3)
    rotations = [R_k]
    for k in range(n):
        seg = imu.segments(frame_t_s[k], frame_t_s[k + 1], config.imu_gap_s)
        pim = preintegrate(params, bias, seg)
        dt = pim.deltaTij()
        C = pim.preintMeasCov()  # [rot, pos, vel, bias acc, bias gyro]
        if measured[k]:
            t_body = (T_bc @ np.asarray(rel_cam[k], float) @ T_cb)[:3, 3]
            cov_t = R_bc @ np.asarray(cov_trans_cam[k], float) @ R_bc.T
            a = np.zeros((3, n_x))
            a[:, 3 * k:3 * k + 3] = np.eye(3) * dt
            a[:, -3:] = np.eye(3) * 0.5 * dt ** 2
            rows.append(a)
            rhs.append(R_k @ (t_body - np.asarray(pim.deltaPij(), float)))
            covs.append(R_k @ (cov_t + C[3:6, 3:6]) @ R_k.T)
        b = np.zeros((3, n_x))
        b[:, 3 * (k + 1):3 * k + 6] = np.eye(3)
        b[:, 3 * k:3 * k + 3] = -np.eye(3)
        b[:, -3:] = -np.eye(3) * dt
        rows.append(b)
        rhs.append(R_k @ np.asarray(pim.deltaVij(), float))
        # the velocity rows are near-exact constraints: floor their noise at the accelerometer's over dt
        floor = (config.imu.accel_noise_density ** 2) * dt * np.eye(3)
        covs.append(R_k @ (C[6:9, 6:9] + floor) @ R_k.T)
        R_k = R_k @ pim.deltaRij().matrix()
        rotations.append(R_k)
    A, y = _whiten(rows, rhs, covs)
    A_v, A_g = A[:, :-3], A[:, -3:]
    velocities = _FixedPartLeastSquares(A_v)  # the velocity columns never change; only gravity's do
    _, g_free, _, chi2 = velocities.solve(A_g, y)
    g_norm = float(np.linalg.norm(g_free))
    G = float(gravity_m_s2)
    if not abs(g_norm - G) <= config.init.moving_gravity_tolerance * G:
        return Alignment(None, g_norm, None, chi2 / max(A.shape[0] - A.shape[1], 1),
                         f"gravity magnitude {g_norm:.2f} m/s^2 (expected {G:.2f})")
    # refine on the sphere |g| = G: g = G * normalize(g_dir + basis @ delta), a few Gauss-Newton steps
    g_dir = g_free / g_norm
    for _ in range(4):
        basis = _tangent_basis(g_dir)
        B = A_g @ (G * basis)
        x_v, delta, P_dd, chi2 = velocities.solve(B, y - A_g @ (G * g_dir))
        g_dir = g_dir + basis @ delta
        g_dir /= np.linalg.norm(g_dir)
    dof = max(A.shape[0] - A_v.shape[1] - 2, 1)
    inflate = max(1.0, chi2 / dof)
    velocities_b0 = x_v.reshape(n + 1, 3)
    up_b0 = -g_dir
    R_world_b0 = level_world_rotation(up_b0, T_bc)
    basis = _tangent_basis(g_dir)
    # a change d of the gravity direction seen in b0 is a tilt xi (body frame) with d = g_dir x xi
    M = -_skew(g_dir) @ basis
    P_delta = _floor_eigen(P_dd * inflate, config.init.moving_min_tilt_sigma_rad ** 2)
    cov_rot = _tilt_yaw_cov(up_b0, M @ P_delta @ M.T, config.init_rot_sigma_rad)
    cov_pose = _camera_anchored_cov(0.5 * (cov_rot + cov_rot.T), T_bc, config.init_pos_sigma_m)
    cov_v_b0 = _floor_eigen(velocities.head_covariance(B, P_dd, 3) * inflate, config.init.moving_min_vel_sigma_m_s ** 2)
    cov_vel = R_world_b0 @ cov_v_b0 @ R_world_b0.T
    v_world = (R_world_b0 @ velocities_b0.T).T
    too_fast = speed_beyond_limit(v_world[0], config)
    if too_fast:  # the graph would call its first state diverged: refuse the alignment
        return Alignment(None, g_norm, None, chi2 / dof, too_fast)
    n_bridged = n - n_measured
    bridged = f" ({n_bridged} pair{'s' if n_bridged > 1 else ''} without one bridged by the IMU)" if n_bridged else ""
    start = StartState(_start_pose(R_world_b0, T_bc), v_world[0], np.concatenate([np.zeros(3), gb]), cov_pose,
                       0.5 * (cov_vel + cov_vel.T), _bias_prior(config), _gravity(G),
                       f"moving start: {n_measured} relative poses over {frame_t_s[-1] - frame_t_s[0]:.2f} s{bridged} "
                       f"aligned with the IMU (unconstrained gravity {g_norm:.2f} m/s^2, speed "
                       f"{np.linalg.norm(v_world[0]):.2f} m/s)")
    return Alignment(start, g_norm, v_world, chi2 / dof)


def _whiten(rows, rhs, covs) -> tuple[np.ndarray, np.ndarray]:
    A_blocks, y_blocks = [], []
    for a, b, c in zip(rows, rhs, covs):
        L = np.linalg.cholesky(0.5 * (c + c.T))
        A_blocks.append(np.linalg.solve(L, a))
        y_blocks.append(np.linalg.solve(L, b))
    return np.vstack(A_blocks), np.concatenate(y_blocks)


class _FixedPartLeastSquares:
    """min |A_v x + B d - r| (whitened) for a fixed A_v (m, p) of full column rank and a few columns B (m, k) that
    change from solve to solve: A_v's QR once, then each solve costs O(m p) instead of a new factorization of the
    whole (m, p + k) problem (the alignment's p = 3 (N + 1) velocity unknowns; N = 200: 0.11 s against 0.49 s with
    one BLAS thread, `benchmarks/alignment_speed.py`)."""

    def __init__(self, A_v: np.ndarray):
        self.Q, R = np.linalg.qr(A_v)
        self.R_inv = np.linalg.inv(R)

    def solve(self, B: np.ndarray, r: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
        """x (p,), d (k,), the covariance of d (k, k), the squared residual norm."""
        QtB, Qtr = self.Q.T @ B, self.Q.T @ r
        B_perp, r_perp = B - self.Q @ QtB, r - self.Q @ Qtr  # what A_v cannot explain
        d, *_ = np.linalg.lstsq(B_perp, r_perp, rcond=None)
        P_dd = np.linalg.inv(B_perp.T @ B_perp)
        residual = r_perp - B_perp @ d
        return self.R_inv @ (Qtr - QtB @ d), d, P_dd, float(residual @ residual)

    def head_covariance(self, B: np.ndarray, P_dd: np.ndarray, n: int) -> np.ndarray:
        """The covariance (n, n) of x's first n unknowns in the solve with columns B (d's covariance P_dd)."""
        head = self.R_inv[:n]
        M = head @ (self.Q.T @ B)
        return head @ head.T + M @ P_dd @ M.T


def _tangent_basis(u: np.ndarray) -> np.ndarray:
    """Two unit vectors (3, 2) orthogonal to the unit vector u and to each other."""
    helper = np.array([1.0, 0.0, 0.0]) if abs(u[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    b1 = np.cross(u, helper)
    b1 /= np.linalg.norm(b1)
    return np.stack([b1, np.cross(u, b1)], axis=1)


def _skew(v: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def _floor_eigen(cov: np.ndarray, floor: float) -> np.ndarray:
    w, U = np.linalg.eigh(0.5 * (cov + cov.T))
    return (U * np.maximum(w, floor)) @ U.T
