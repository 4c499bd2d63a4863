"""Streaming visual-inertial estimator: IMU preintegration + relative-pose factors in a fixed-lag iSAM2 window.

Numpy in, numpy out. One state (pose X, velocity V, bias B) per camera frame, keyed by the frame index k;
consecutive states are joined by a `CombinedImuFactor`; relative-pose measurements (from the network, or anything
else) become `BetweenFactorPose3` between two states after a chi-square gate against the IMU prediction.
`gtsam.IncrementalFixedLagSmoother` (QR factorization, `findUnusedFactorSlots`) marginalizes states older than
`lag_s` behind the newest one.

Frames and conventions:
- world = the navigation frame in which `gravity_nav_m_s2` is given; body = the IMU frame.
- poses are T_world_body (4, 4); velocities v_world (3,) m/s; biases (6,) [accel m/s^2, gyro rad/s];
- covariances of poses are 6x6 in gtsam's order [rotation, translation] of the right perturbation
  `T = T_hat * Exp(xi)`; velocity covariance 3x3 in the world frame; bias covariance 6x6 [acc, gyro].
- relative poses come in the camera frame: T_ci_cj maps camera-j points into camera i, with covariance of
  xi in `T_ci_cj * Exp(xi)`; `T_body_cam` (camera into body, = inv(T_cam_imu)) moves them into the body frame.

Usage: `add_imu(...)` as samples arrive (before the frames they cover), `initialize(...)` or
`initialize_static(...)` once, then per camera frame `add_frame(t_s, relative_poses=[...])`, which creates the
new state, adds the measurements that end at it and runs one smoother update; `add_relative_pose(...)` adds a late
measurement between two frames still in the window. `finalize()` at the end.

Memory: the estimator keeps only the window (its states, their online estimates and times, the IMU samples it
still needs). History is opt-in: with `history=True`, `online` holds the estimate of each frame as returned when it
was added, `smoothed()` the estimate as of when the frame left the window (or the end), and `stats` the latency,
the time split and the gate decision of every update; with `on_smoothed=callable`, each frame's smoothed estimate
is handed over as it leaves the window instead. Without either, a leaving state is not read at all.

Gate: the squared Mahalanobis distance of Log(T_meas^-1 T_pred), T_pred the IMU prediction of T_bi_bj from
state i's estimate, with covariance cov_meas + the first-order covariance of the prediction
(`graph.measurements.predicted_relative_cov`), against the chi-square quantile of `gate_probability` (6 dof).
After `gate_max_consecutive` rejections in a row the next measurement is accepted anyway (counted in
`stats.gate_forced`): a run of rejections means the prediction has gone wrong, and gating on would lock it out.

Robustness: IMU gaps are preintegrated over (the covariance grows with dt) and, if longer than `imu_gap_s` (or
when the caller passes `imu_valid=False`), the white noise of that interval is inflated by `gap_noise_inflation`;
frames without a measurement stay IMU-only states; a gtsam exception (RuntimeError, IndexError) makes the
estimator rebuild its window from the last good state (priors from its marginals) and retry with fewer factors;
if all fails the frame gets the IMU prediction and the window restarts from it. The run does not die and no
estimate already returned is lost, unless the estimate itself runs away: a non-finite estimate, or a bias beyond
`max_accel_bias_m_s2` / `max_gyro_bias_rad_s`, or a speed beyond `max_speed_m_s` (VINS-Mono's failure test; a
start from wrong relative poses, say)
makes `add_frame` raise `EstimatorDiverged`, and every later call too: nothing after it can be trusted.

Latency (`stats.last_latency_s`, every call in `stats.latency_s` with history): wall time of each add_frame /
add_relative_pose call, including preintegration, the gate, the iSAM2 update and the marginals; its parts
(`stats.last_split_s`, `stats.split_s`): `gtsam_update` (the smoother's own update), `online_marginals` (the new
state's estimate and joint marginal), `smoothed_marginals` (the estimate, and the marginals that
`EstimatorConfig.smoothed_covariance` asks for, of the states leaving the window).
"""
from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass, field
from typing import Callable

import gtsam
import numpy as np
from gtsam.symbol_shorthand import B, C, V, X

from graph.config import EstimatorConfig, beyond_limit, speed_beyond_limit
from graph.imu import ImuBuffer, make_params, preintegrate
from graph.initialization import rotation_between
from graph.measurements import chi2_ppf_even, mahalanobis2, predicted_relative_cov

GTSAM_ERRORS = (RuntimeError, IndexError)


class EstimatorDiverged(Exception):
    """The estimate ran away (see the module docstring); the message says at which frame and how. Not a
    RuntimeError, which the estimator takes for a gtsam failure to rebuild from."""


@dataclass(frozen=True)
class FrameEstimate:
    """The estimate of one camera frame's state.

    T_world_body (4, 4); v_world_m_s (3,); bias_acc_gyro (6,) [acc m/s^2, gyro rad/s];
    cov_pose (6, 6) [rot, trans] right perturbation; cov_vel (3, 3) world frame; cov_bias (6, 6) [acc, gyro].
    Online estimates always carry all three; smoothed ones carry what `smoothed_covariance` asks for (None else).
    source: 'smoother', or 'imu_prediction' when the smoother failed even after a rebuild.
    measurement_offset (6,) [rot, trans] camera frame: the estimated offset c_j of a correlated measurement that
    ended at this frame (online estimates only; None without one).
    """

    index: int
    t_s: float
    T_world_body: np.ndarray
    v_world_m_s: np.ndarray
    bias_acc_gyro: np.ndarray
    cov_pose: np.ndarray | None
    cov_vel: np.ndarray | None
    cov_bias: np.ndarray | None
    source: str = "smoother"
    measurement_offset: np.ndarray | None = None


GRAVITY_MAGNITUDE_RANGE_M_S2 = (9.0, 10.5)
"""What the estimator takes as gravity's magnitude: Earth's, anywhere on it, with room for rounding; a vector in g
units (about 1) or a stray factor is refused."""


def check_gravity(g, what: str = "gravity") -> np.ndarray:
    """g as a float (3,) vector of Earth's magnitude (GRAVITY_MAGNITUDE_RANGE_M_S2); ValueError naming `what`."""
    g = np.asarray(g, dtype=float)
    if g.shape != (3,) or not np.all(np.isfinite(g)):
        raise ValueError(f"{what} must be 3 finite numbers (m/s^2), got shape {g.shape}")
    low, high = GRAVITY_MAGNITUDE_RANGE_M_S2
    if not low < np.linalg.norm(g) < high:
        raise ValueError(f"{what} must have Earth's magnitude (strictly between {low:g} and {high:g} m/s^2), got |g| = "
                         f"{np.linalg.norm(g):.3f}")
    return g


MIN_VARIANCE = 1e-18
"""Smallest eigenvalue a measurement covariance may have (rad^2 / m^2: a standard deviation of 1 nrad or 1 nm).
Below about 1e-34 the information of such a factor outweighs the IMU's by more than double precision holds and
the smoother's solution goes wrong without an error; nothing measures a pose that well."""
RIGID_TOLERANCE = 1e-4  # |R^T R - I|, |det R - 1| and the bottom row of a transform (the loaders' tolerance)


def _check_covariance(cov, what: str) -> np.ndarray:
    cov = np.asarray(cov, dtype=float)
    if cov.shape != (6, 6) or not np.all(np.isfinite(cov)):
        raise ValueError(f"{what} must be a finite 6x6 matrix, got shape {cov.shape}")
    if np.abs(cov - cov.T).max() > 1e-9 * max(np.abs(cov).max(), 1e-300):
        raise ValueError(f"{what} must be symmetric")
    smallest = float(np.linalg.eigvalsh(cov).min())
    if smallest <= 0:
        raise ValueError(f"{what} must be positive definite (diagonal {np.diag(cov).tolist()})")
    if smallest < MIN_VARIANCE:
        raise ValueError(f"{what} has a variance of {smallest:.3g}, below {MIN_VARIANCE:g} (a standard deviation "
                         "under 1 nrad or 1 nm): beyond what the smoother can weigh in double precision")
    return cov


def _check_transform(T, what: str) -> np.ndarray:
    """T as a float (4, 4) rigid transform; ValueError naming `what` when it is not one."""
    T = np.asarray(T, dtype=float)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise ValueError(f"{what} must be a finite 4x4 matrix, got shape {T.shape}")
    R = T[:3, :3]
    off = max(np.abs(R.T @ R - np.eye(3)).max(), abs(np.linalg.det(R) - 1.0), np.abs(T[3] - [0, 0, 0, 1]).max())
    if off > RIGID_TOLERANCE:
        raise ValueError(f"{what} must be a rigid transform (rotation block and bottom row [0, 0, 0, 1]; off by "
                         f"{off:.2g})")
    return T


def _finite_vector(values, n: int, what: str) -> np.ndarray:
    v = np.asarray(values, dtype=float)
    if v.size != n or not np.all(np.isfinite(v)):
        raise ValueError(f"{what} must be {n} finite numbers, got shape {v.shape}")
    return v.reshape(n)


def _check_time(t_s, what: str) -> float:
    t = float(t_s)
    if not math.isfinite(t):
        raise ValueError(f"{what} must be a finite time in s, got {t_s!r}")
    return t


@dataclass(frozen=True)
class CorrelatedOffset:
    """The slowly varying offset c_j of a correlated relative-pose measurement (see `RelativePose`), in the units of
    the measurement it belongs to: c_j = scale @ n_j, n_j (6,) a unitless state with stationary distribution
    N(0, I) whose component k decays as rho[k]^(dt / rho_dt_s) over dt seconds between measurements.

    scale (6, 6): maps n_j to the tangent [rot, trans] of xi (camera frame), so scale @ scale^T is the offset's
    stationary covariance for this measurement; rho (6,) in [0, 1), one per component of n; rho_dt_s > 0 the
    interval rho holds over (a source's frame interval). Carrying n rather than c keeps the process stationary
    when the measurements' variances change from frame to frame, and keeps rho per second when frames drop."""

    scale: np.ndarray
    rho: np.ndarray
    rho_dt_s: float

    def __post_init__(self):
        scale = np.asarray(self.scale, dtype=float)
        if scale.shape != (6, 6) or not np.isfinite(scale).all():
            raise ValueError(f"a correlated offset's scale must be a finite 6x6 matrix, got shape {scale.shape}")
        rho = np.asarray(self.rho, dtype=float)
        if rho.shape != (6,) or not np.all((rho >= 0.0) & (rho < 1.0)):
            raise ValueError(f"a correlated offset's rho must be 6 numbers in [0, 1), got {rho!r}")
        if not (np.isfinite(self.rho_dt_s) and self.rho_dt_s > 0):
            raise ValueError(f"a correlated offset's rho_dt_s must be a positive time in s, got {self.rho_dt_s!r}")
        object.__setattr__(self, "scale", scale)
        object.__setattr__(self, "rho", rho)
        object.__setattr__(self, "rho_dt_s", float(self.rho_dt_s))

    def decay(self, dt_s: float) -> np.ndarray:
        """rho^(dt / rho_dt_s) (6,): the correlation of n over dt_s seconds."""
        return self.rho ** (dt_s / self.rho_dt_s)


@dataclass(frozen=True)
class RelativePose:
    """A relative-pose measurement from the frame at t_i_s to the frame being added (or t_j_s).

    T_ci_cj (4, 4) camera frame; cov (6, 6) gtsam order [rot, trans] of xi in `T_ci_cj * Exp(xi)`.

    Correlated errors (optional, `offset`, for measurements between consecutive frames): the error is then
    xi = c_j + w_j, with w_j ~ N(0, cov) white and c_j = offset.scale @ n_j a slowly varying offset of the
    measurement source, its unitless state n_j carried as a state C(j) of the graph: n_j = a * n_k + u_j over the
    dt seconds since the last offset state k, a = offset.decay(dt), u_j ~ N(0, diag(1 - a^2)). Measurements form a
    chain: each offset is tied to the newest offset state still in the window, over the frames in between (frames
    whose measurement was missing or gated are bridged). Without one (at the start, after a gap longer than the
    window, after a rebuild) n_j gets the prior N(a * n_last, I), n_last the last offset's estimate (0 at the
    start): it keeps what was learnt of the offset, and I, the stationary covariance, is never tighter than n_j's
    true conditional covariance (a^2 P + 1 - a^2, P <= I); its correlation with the other states is dropped, as
    for the seed frame's own priors after a rebuild. The gate and `stats` see cov + scale @ scale^T
    (`marginal_cov`).
    """

    t_i_s: float
    T_ci_cj: np.ndarray
    cov: np.ndarray
    offset: CorrelatedOffset | None = None

    def __post_init__(self):
        # checked here, before add_frame changes any state: a bad measurement must not cost the frame's IMU state
        _check_time(self.t_i_s, "a relative pose's t_i_s")
        _check_transform(self.T_ci_cj, "a relative pose's T_ci_cj")
        _check_covariance(self.cov, "a relative pose's cov")
        if self.offset is not None and not isinstance(self.offset, CorrelatedOffset):
            raise ValueError(f"a relative pose's offset must be a CorrelatedOffset, got {type(self.offset).__name__}")

    @property
    def marginal_cov(self) -> np.ndarray:
        """(6, 6) [rot, trans]: the covariance of the whole error xi (white part plus offset)."""
        if self.offset is None:
            return self.cov
        return self.cov + self.offset.scale @ self.offset.scale.T


SPLIT = ("gtsam_update", "online_marginals", "smoothed_marginals")


@dataclass
class EstimatorStats:
    """Counters of one run. last_latency_s: wall time of the last add_frame / add_relative_pose call, last_split_s
    its parts (keys SPLIT), updates: how many calls, last_gate: the last gate decision. With history, latency_s,
    split_s and gate_log hold every call's (else they stay empty)."""

    accepted: int = 0
    gated: int = 0
    gate_forced: int = 0  # accepted although outside the gate, after gate_max_consecutive rejections in a row
    late: int = 0
    dropped_on_rebuild: int = 0
    rebuilds: int = 0
    imu_gap_intervals: int = 0
    imu_prediction_frames: int = 0
    updates: int = 0
    last_latency_s: float = float("nan")
    last_split_s: dict = field(default_factory=lambda: dict.fromkeys(SPLIT, 0.0))
    last_gate: tuple | None = None  # (index_i, index_j, mahalanobis^2, accepted) of the last gated measurement
    gate_log: list = field(default_factory=list)  # (index_i, index_j, mahalanobis^2, accepted)
    latency_s: list = field(default_factory=list)
    split_s: dict = field(default_factory=lambda: {name: [] for name in SPLIT})


def _sym(c: np.ndarray) -> np.ndarray:
    c = np.asarray(c, dtype=float)
    return 0.5 * (c + c.T)


def _bias(vec6: np.ndarray) -> gtsam.imuBias.ConstantBias:
    vec6 = np.asarray(vec6, dtype=float)
    return gtsam.imuBias.ConstantBias(vec6[:3], vec6[3:])


class SlidingWindowEstimator:
    """See the module docstring. T_body_cam (4, 4) camera into IMU body; gravity_nav_m_s2 (3,) world frame.

    history: keep every frame's online and smoothed estimate and every update's statistics (`online`,
    `smoothed()`, `stats.latency_s`, ...); on_smoothed: called with each frame's smoothed FrameEstimate as it
    leaves the window (and at `finalize()` for the frames still in it)."""

    def __init__(self, config: EstimatorConfig, T_body_cam: np.ndarray, gravity_nav_m_s2: np.ndarray, *,
                 history: bool = False, on_smoothed: Callable[[FrameEstimate], None] | None = None):
        self.config = config
        self.T_body_cam = _check_transform(T_body_cam, "T_body_cam")
        self._T_bc = gtsam.Pose3(self.T_body_cam)  # made once: every measurement is moved through it
        self._T_cb = self._T_bc.inverse()
        self._Ad_body_cam = self._T_bc.AdjointMap()
        self._Ad_cam_body = self._T_cb.AdjointMap()
        self.gravity_nav_m_s2 = g = check_gravity(np.ravel(gravity_nav_m_s2), "gravity_nav_m_s2")
        self._params = make_params(config.imu, g)
        self._params_gap = make_params(config.imu, g, inflation=config.gap_noise_inflation)
        self._gate_threshold = chi2_ppf_even(config.gate_probability, 6)
        self.imu = ImuBuffer()
        self.stats = EstimatorStats()
        self.history = bool(history)
        self._on_smoothed = on_smoothed
        self._online_history: list[FrameEstimate] = []
        self._smoothed: dict[int, FrameEstimate] = {}  # with history: every frame that has left the window
        self._emitted: set[int] = set()     # live frames whose smoothed estimate was handed over (a rebuild)
        self._estimates: dict[int, FrameEstimate] = {}  # online estimates of the live frames (and the newest)
        self._frame_t: dict[int, float] = {}  # times of the live frames (and the newest)
        self._newest = -1                   # index of the newest frame
        self._live: list[int] = []          # frame indices in the window, oldest first
        self._pims: dict[int, gtsam.PreintegratedCombinedMeasurements] = {}  # interval (k-1, k) -> pim
        self._unreliable_imu: set[int] = set()  # live frames k whose interval (k-1, k) came with imu_valid=False
        self._t0 = None
        self._smoother = None
        self._consecutive_gated = 0
        self._chain_end = None             # the newest frame whose offset state C(k) the smoother holds: the next
        #                                    one chains to it (None after a rebuild: the new smoother has none)
        self._chain_t_s = None             # time of the last offset state ever added (kept across a rebuild)
        self._chain_state = np.zeros(6)    # its estimate, unitless n (kept: a rebuilt chain's prior mean)
        self._fault_hook = None            # tests: a callable(graph) run before each smoother update
        self._split = dict.fromkeys(SPLIT, 0.0)  # the time split of the call in progress
        self._diverged = ""                # why the estimate ran away (then every later call refuses)

    # ------------------------------------------------------------------ input
    def add_imu(self, t_s, accel_m_s2, gyro_rad_s) -> None:
        """IMU samples (body frame): t_s scalar or (M,); accel_m_s2 specific force and gyro_rad_s (3,) or (M, 3)."""
        self.imu.add(t_s, accel_m_s2, gyro_rad_s)

    @property
    def initialized(self) -> bool:
        return self._smoother is not None

    @property
    def online(self) -> list[FrameEstimate]:
        """Every frame's online estimate, as returned when it was added (only with history=True)."""
        if not self.history:
            raise ValueError("the estimator keeps no history: make it with history=True (or use `latest`)")
        return self._online_history

    @property
    def latest(self) -> FrameEstimate | None:
        """The online estimate of the newest frame (None before initialisation)."""
        return self._estimates.get(self._newest)

    @property
    def newest_t_s(self) -> float | None:
        """The time of the newest frame (None before initialisation)."""
        return self._frame_t.get(self._newest)

    @property
    def gate_threshold(self) -> float:
        """Chi-square threshold (6 dof) a measurement's squared Mahalanobis innovation must not exceed."""
        return self._gate_threshold

    def initialize(self, t_s: float, T_world_body: np.ndarray, v_world_m_s: np.ndarray,
                   bias_acc_gyro: np.ndarray | None = None, *, cov_pose: np.ndarray | None = None,
                   cov_vel: np.ndarray | None = None, cov_bias: np.ndarray | None = None) -> FrameEstimate:
        """Create frame 0 at t_s with priors on its pose, velocity (config sigmas) and bias (IMU spec sigmas);
        cov_pose (6, 6) [rot, trans], cov_vel (3, 3) world, cov_bias (6, 6) [acc, gyro] replace them if given."""
        if self.initialized:
            raise ValueError("the estimator is already initialized")
        cfg = self.config
        # every input checked before any state changes: a refused start leaves the estimator as it was
        t_s = _check_time(t_s, "the start's t_s")
        T_world_body = _check_transform(T_world_body, "T_world_body")
        v_world_m_s = _finite_vector(v_world_m_s, 3, "v_world_m_s")
        bias = np.zeros(6) if bias_acc_gyro is None else _finite_vector(bias_acc_gyro, 6, "bias_acc_gyro")
        if cov_pose is None:
            cov_pose = np.diag([cfg.init_rot_sigma_rad ** 2] * 3 + [cfg.init_pos_sigma_m ** 2] * 3)
        if cov_vel is None:
            cov_vel = np.eye(3) * cfg.init_vel_sigma_m_s ** 2
        if cov_bias is None:
            cov_bias = np.diag([cfg.imu.accel_bias_prior_sigma_m_s2 ** 2] * 3
                               + [cfg.imu.gyro_bias_prior_sigma_rad_s ** 2] * 3)
        for name, c, n in (("cov_pose", cov_pose, 6), ("cov_vel", cov_vel, 3), ("cov_bias", cov_bias, 6)):
            c = np.asarray(c, dtype=float)
            if c.shape != (n, n) or not np.all(np.isfinite(c)) or np.min(np.linalg.eigvalsh(_sym(c))) <= 0:
                raise ValueError(f"{name} must be a positive definite {n}x{n} matrix")
        # the first frame would count as diverged: say that the start is wrong, not the graph
        why = bias_beyond_limits(bias, cfg)
        if why:
            raise ValueError(f"the start's bias_acc_gyro is not a bias the graph takes: {why}")
        why = speed_beyond_limit(v_world_m_s, cfg)
        if why:
            raise ValueError(f"the start's v_world_m_s is not a velocity the graph takes: {why}")
        self._t0 = t_s
        self._frame_t[0] = t_s
        self._newest = 0
        seed = FrameEstimate(0, t_s, T_world_body, v_world_m_s, bias, np.asarray(cov_pose, float),
                             np.asarray(cov_vel, float), np.asarray(cov_bias, float))
        self._new_smoother()
        est = self._seed_window(seed)
        self._record_online(est)
        self._live = [0]
        self.imu.discard_before(t_s)
        return est

    def initialize_static(self, t_s: np.ndarray, accel_m_s2: np.ndarray, gyro_rad_s: np.ndarray,
                          position_world_m: np.ndarray | None = None) -> FrameEstimate:
        """Initialize from samples of a body at rest: t_s (M,), accel_m_s2 (M, 3), gyro_rad_s (M, 3).

        Gyro bias = the mean gyro; orientation = the smallest rotation taking the mean specific force onto
        -gravity (yaw is unobservable and set by that choice); velocity 0; accel bias 0. The samples are added
        to the IMU buffer; frame 0 is at the last sample's time.
        """
        t_s = np.asarray(t_s, dtype=float)
        acc = np.asarray(accel_m_s2, dtype=float).reshape(-1, 3)
        gyr = np.asarray(gyro_rad_s, dtype=float).reshape(-1, 3)
        if len(t_s) < 10:
            raise ValueError(f"a static initialization needs at least 10 IMU samples, got {len(t_s)}")
        f_mean = acc.mean(axis=0)
        up_body = f_mean / np.linalg.norm(f_mean)
        up_world = -self.gravity_nav_m_s2 / np.linalg.norm(self.gravity_nav_m_s2)
        R_world_body = rotation_between(up_body, up_world)
        T = np.eye(4)
        T[:3, :3] = R_world_body
        if position_world_m is not None:
            T[:3, 3] = position_world_m
        if t_s[-1] > self.imu.last_t_s:
            new = t_s > self.imu.last_t_s
            self.imu.add(t_s[new], acc[new], gyr[new])
        bias = np.concatenate([np.zeros(3), gyr.mean(axis=0)])
        return self.initialize(float(t_s[-1]), T, np.zeros(3), bias)

    # ------------------------------------------------------------------ frames and measurements
    def add_frame(self, t_s: float, relative_poses: tuple | list = (), imu_valid: bool = True) -> FrameEstimate:
        """Create the state of a new camera frame at t_s and add the measurements `relative_poses` (RelativePose,
        each from an earlier frame to this one); one smoother update. Returns the online estimate of the frame.

        imu_valid=False marks the IMU since the previous frame as unreliable although its samples are there (e.g.
        values interpolated by the data set, not measured): the interval is then treated as an IMU gap."""
        if not self.initialized:
            raise ValueError("initialize the estimator before adding frames")
        self._check_not_diverged()
        t_s = _check_time(t_s, "a frame's t_s")
        prev = self._newest
        if not t_s > self._frame_t[prev]:
            raise ValueError(f"frame time {t_s!r} must be after the previous frame's {self._frame_t[prev]!r}")
        start = self._start_call()
        j = prev + 1
        est_prev = self._estimates[prev]
        seg = self.imu.segments(self._frame_t[prev], t_s, self.config.imu_gap_s)
        gap = seg.max_gap_s > 0 or not imu_valid
        self.stats.imu_gap_intervals += int(gap)
        if not imu_valid:
            self._unreliable_imu.add(j)
        bias_prev = _bias(est_prev.bias_acc_gyro)
        pim = preintegrate(self._params_gap if gap else self._params, bias_prev, seg)
        nav_prev = gtsam.NavState(gtsam.Pose3(est_prev.T_world_body), est_prev.v_world_m_s)
        nav_pred = pim.predict(nav_prev, bias_prev)
        self._frame_t[j] = t_s
        self._pims[j] = pim

        imu_factor = gtsam.CombinedImuFactor(X(prev), V(prev), X(j), V(j), B(prev), B(j), pim)
        values = gtsam.Values()
        values.insert(X(j), nav_pred.pose())
        values.insert(V(j), nav_pred.velocity())
        values.insert(B(j), bias_prev)
        between, chain = [], None
        for m in relative_poses:
            gated = self._gated_measurement(m.t_i_s, j, m.T_ci_cj, m.marginal_cov, pred_j=(prev, nav_pred))
            if gated is None:
                continue
            i, meas, cov_b = gated
            if m.offset is not None and chain is None and i == prev:
                chain = self._offset_chain(prev, j, meas, m)
            else:
                between.append(gtsam.BetweenFactorPose3(X(i), X(j), meas, gtsam.noiseModel.Gaussian.Covariance(cov_b)))
        est = self._update_new_frame(j, t_s, imu_factor, between, values, nav_pred, pim, chain)
        self._check_runaway(est)
        self._newest = j
        self._record_online(est)
        self.imu.discard_before(self._frame_t[self._live[0]])
        self._pims.pop(prev, None)  # only the newest interval's preintegration is needed (by the gate)
        self._prune()
        self._end_call(start)
        return est

    def add_relative_pose(self, t_i_s: float, t_j_s: float, T_ci_cj: np.ndarray, cov: np.ndarray) -> bool:
        """A measurement between two frames already added (both must still be in the window, else it is counted
        as late and dropped). Gated like the others; runs one smoother update. Returns whether the graph holds it:
        False when late, gated, or when gtsam failed on the update (the window is then rebuilt without it).
        T_ci_cj and cov are checked as a `RelativePose`'s are (ValueError, before any state changes)."""
        self._check_not_diverged()
        _check_time(t_i_s, "t_i_s")  # all checked as a RelativePose is, before anything changes
        _check_time(t_j_s, "t_j_s")
        T_ci_cj = _check_transform(T_ci_cj, "T_ci_cj")
        cov = _check_covariance(cov, "cov")
        start = self._start_call()
        j = self._frame_index(t_j_s)
        if j is None or j not in self._live:
            self.stats.late += 1
            return False
        gated = self._gated_measurement(t_i_s, j, T_ci_cj, cov, pred_j=None)
        if gated is None:
            return False
        i, meas, cov_b = gated
        factor = gtsam.BetweenFactorPose3(X(i), X(j), meas, gtsam.noiseModel.Gaussian.Covariance(cov_b))
        graph = gtsam.NonlinearFactorGraph()
        graph.add(factor)
        added = True
        try:
            self._run_update(graph, gtsam.Values(), {})
        except GTSAM_ERRORS:
            added = False
            self.stats.dropped_on_rebuild += 1
            try:
                self._rebuild(self._live[-1])
            except GTSAM_ERRORS:
                pass
        self._end_call(start)
        if added:  # the newest state's mean (no marginals): a confidently wrong measurement can make it run away
            self._check_runaway(self.window_estimate(self._frame_t[self._live[-1]]))
        return added

    def window_estimate(self, t_s: float, with_covariance: bool = False) -> FrameEstimate:
        """The current smoother estimate of a frame still in the window (ValueError if it is not); covariances
        only if with_covariance (each costs a Bayes-tree query)."""
        self._check_not_diverged()
        k = self._frame_index(t_s)
        if k is None:
            raise ValueError(f"no frame at {t_s!r} in the window")
        if with_covariance:
            return self._read(k)
        s = self._smoother
        return FrameEstimate(k, self._frame_t[k], s.calculateEstimatePose3(X(k)).matrix(),
                             np.asarray(s.calculateEstimateVector(V(k)), float).copy(),
                             np.asarray(s.calculateEstimateConstantBias(B(k)).vector(), float).copy(), None, None, None)

    def relative_covariance(self, t_i_s: float, t_j_s: float) -> tuple[np.ndarray, np.ndarray]:
        """The current estimate of T_bi_bj (4, 4) between two frames still in the window and its covariance (6, 6)
        [rot, trans] of xi in `T_bi_bj * Exp(xi)`, from the joint marginal of X(i), X(j): with T_i Exp(xi_i) and
        T_j Exp(xi_j), xi = -Ad(T_bj_bi) xi_i + xi_j to first order. ValueError if a frame is not in the window."""
        self._check_not_diverged()
        i, j = self._frame_index(t_i_s), self._frame_index(t_j_s)
        if i is None or j is None or i == j:
            raise ValueError(f"frames at {t_i_s!r} and {t_j_s!r} must be two different frames in the window")
        joint = self._smoother.getISAM2().jointMarginalCovariance([X(i), X(j)])
        T_ij = self._smoother.calculateEstimatePose3(X(i)).between(self._smoother.calculateEstimatePose3(X(j)))
        A = -T_ij.inverse().AdjointMap()
        S_ij = joint.at(X(i), X(j))
        cov = A @ joint.at(X(i), X(i)) @ A.T + A @ S_ij + S_ij.T @ A.T + joint.at(X(j), X(j))
        return T_ij.matrix(), _sym(cov)

    def set_imu_gap_s(self, imu_gap_s: float) -> None:
        """The IMU-gap threshold (config.imu_gap_s) for the intervals still to come: for a caller that learns the
        IMU's rate only after the start."""
        self.config = dataclasses.replace(self.config, imu_gap_s=float(imu_gap_s))

    def finalize(self) -> list[FrameEstimate] | None:
        """Hand over the smoothed estimate of every frame still in the window (to `on_smoothed`, and to the
        history); returns `smoothed()` with history, else None."""
        self._check_not_diverged()
        self._save_leaving([k for k in self._live if k not in self._emitted])
        return self.smoothed() if self.history else None

    def smoothed(self) -> list[FrameEstimate]:
        """Per frame, the estimate as of when it left the window (after `finalize()`: every frame); frames not
        yet out of the window are absent. Only with history=True."""
        if not self.history:
            raise ValueError("the estimator keeps no history: make it with history=True (or pass on_smoothed)")
        return [self._smoothed[k] for k in sorted(self._smoothed)]

    # ------------------------------------------------------------------ internals
    def _check_not_diverged(self) -> None:
        if self._diverged:
            raise EstimatorDiverged(self._diverged)

    def _check_runaway(self, est: FrameEstimate) -> None:
        """Raise EstimatorDiverged (now and at every later call) if est shows that the graph has diverged."""
        why = _runaway(est, self.config)
        if why:
            self._diverged = f"the estimate ran away at frame {est.index} of the graph (t={est.t_s:.6f} s): {why}"
            self._check_not_diverged()

    @property
    def _wants_smoothed(self) -> bool:
        return self.history or self._on_smoothed is not None

    def _record_online(self, est: FrameEstimate) -> None:
        self._estimates[est.index] = est
        if self.history:
            self._online_history.append(est)

    def _emit_smoothed(self, est: FrameEstimate) -> None:
        self._check_runaway(est)
        self._emitted.add(est.index)
        if self.history:
            self._smoothed[est.index] = est
        if self._on_smoothed is not None:
            self._on_smoothed(est)

    def _prune(self) -> None:
        """Forget what belongs to frames that have left the window: the memory stays that of the window."""
        keep = set(self._live)
        keep.add(self._newest)
        for store in (self._estimates, self._frame_t):
            for k in [k for k in store if k not in keep]:
                del store[k]
        self._emitted &= keep
        self._unreliable_imu &= keep

    def _start_call(self) -> float:
        self._split = dict.fromkeys(SPLIT, 0.0)
        return time.perf_counter()

    def _end_call(self, start: float) -> None:
        s = self.stats
        s.updates += 1
        s.last_latency_s = time.perf_counter() - start
        s.last_split_s = self._split
        if self.history:
            s.latency_s.append(s.last_latency_s)
            for name, value in self._split.items():
                s.split_s[name].append(value)

    def _timed(self, name: str, start: float) -> None:
        self._split[name] += time.perf_counter() - start

    def _frame_index(self, t_s: float) -> int | None:
        """The live frame at time t_s (within the tolerance), else None; ValueError for a time that is not finite."""
        t_s = _check_time(t_s, "a frame time")
        best = min(self._live, key=lambda k: abs(self._frame_t[k] - t_s), default=None)
        if best is None or abs(self._frame_t[best] - t_s) > self.config.frame_time_tolerance_s:
            return None
        return best

    def _stamp(self, t_s: float) -> float:
        """The smoother's timestamp of a frame at t_s: its time since frame 0, rounded down to a block of
        `marginalize_every_s` (multiples of it are exact in binary for 0.5, 0.25, ...: the leaving rule below
        matches gtsam's strict `<` exactly)."""
        block = self.config.marginalize_every_s
        rel = float(t_s) - self._t0
        return math.floor(rel / block + 1e-9) * block if block > 0 else rel

    def _new_smoother(self) -> None:
        params = gtsam.ISAM2Params()
        params.setRelinearizeThreshold(self.config.relinearize_threshold)
        params.relinearizeSkip = self.config.relinearize_skip
        params.setFactorization("QR")
        params.findUnusedFactorSlots = True
        self._smoother = gtsam.IncrementalFixedLagSmoother(self.config.lag_s, params)

    def _seed_window(self, seed: FrameEstimate) -> FrameEstimate:
        """First update of a (new) smoother: priors on X, V, B of `seed` with its covariances."""
        k = seed.index
        graph = gtsam.NonlinearFactorGraph()
        pose = gtsam.Pose3(seed.T_world_body)
        graph.add(gtsam.PriorFactorPose3(X(k), pose, gtsam.noiseModel.Gaussian.Covariance(_sym(seed.cov_pose))))
        graph.add(gtsam.PriorFactorVector(V(k), seed.v_world_m_s,
                                          gtsam.noiseModel.Gaussian.Covariance(_sym(seed.cov_vel))))
        graph.add(gtsam.PriorFactorConstantBias(B(k), _bias(seed.bias_acc_gyro),
                                                gtsam.noiseModel.Gaussian.Covariance(_sym(seed.cov_bias))))
        values = gtsam.Values()
        values.insert(X(k), pose)
        values.insert(V(k), seed.v_world_m_s)
        values.insert(B(k), _bias(seed.bias_acc_gyro))
        stamp = self._stamp(seed.t_s)
        self._smoother.update(graph, values, {X(k): stamp, V(k): stamp, B(k): stamp})
        return self._read(k)

    def _read(self, k: int, source: str = "smoother") -> FrameEstimate:
        """The estimate of live frame k with its pose, velocity and bias covariance: one joint marginal of its
        three keys (one Bayes-tree query instead of three)."""
        s = self._smoother
        pose = s.calculateEstimatePose3(X(k))
        vel = s.calculateEstimateVector(V(k))
        bias = s.calculateEstimateConstantBias(B(k))
        joint = s.getISAM2().jointMarginalCovariance(gtsam.KeyVector([X(k), V(k), B(k)]))
        return FrameEstimate(k, self._frame_t[k], pose.matrix(), np.asarray(vel, float).copy(),
                             np.asarray(bias.vector(), float).copy(), _sym(joint.at(X(k), X(k))),
                             _sym(joint.at(V(k), V(k))), _sym(joint.at(B(k), B(k))), source)

    def _read_or_online(self, k: int) -> FrameEstimate:
        try:
            return self._read(k)
        except GTSAM_ERRORS:
            return self._estimates[k]

    def _run_update(self, graph, values, stamps) -> None:
        if self._fault_hook is not None:
            self._fault_hook(graph)
        start = time.perf_counter()
        try:
            self._smoother.update(graph, values, stamps)
        finally:
            self._timed("gtsam_update", start)

    def _gated_measurement(self, t_i_s: float, j: int, T_ci_cj, cov_cam, pred_j):
        """(frame index i, T_bi_bj as a Pose3, its covariance (6, 6)) of a measurement i -> j in the body frame,
        or None if late or gated.

        The prediction: state i (its current estimate) propagated to t_j with the IMU. pred_j = (prev, NavState)
        gives frame j's IMU prediction from frame prev = j - 1 for a frame being added.
        """
        i = self._frame_index(t_i_s)
        if i is None or i not in self._live or i >= j:
            self.stats.late += 1
            return None
        # T_ci_cj and cov_cam were checked where they came in (RelativePose, add_relative_pose)
        T_ci_cj = np.asarray(T_ci_cj, dtype=float)
        cov_cam = np.asarray(cov_cam, dtype=float)
        # camera -> body as `measurements.camera_to_body`, with the extrinsic's Pose3 and adjoint made once
        meas = self._T_bc.compose(gtsam.Pose3(T_ci_cj)).compose(self._T_cb)
        cov_b = self._Ad_body_cam @ cov_cam @ self._Ad_body_cam.T
        cov_b = 0.5 * (cov_b + cov_b.T)
        try:
            np.linalg.cholesky(cov_b)  # cheaper than the eigenvalues, and enough to tell positive definite
        except np.linalg.LinAlgError:
            raise ValueError("the covariance of a relative pose must be positive definite") from None
        if self.config.gate_enabled:
            d2 = self._innovation(i, j, meas, cov_b, pred_j)
            accepted = d2 <= self._gate_threshold
            limit = self.config.gate_max_consecutive
            forced = not accepted and limit > 0 and self._consecutive_gated >= limit
            self.stats.last_gate = (i, j, d2, bool(accepted or forced))
            if self.history:
                self.stats.gate_log.append(self.stats.last_gate)
            if forced:
                self.stats.gate_forced += 1
            elif not accepted:
                self.stats.gated += 1
                self._consecutive_gated += 1
                return None
            self._consecutive_gated = 0
        self.stats.accepted += 1
        return i, meas, cov_b

    def _offset_chain(self, prev: int, j: int, meas: gtsam.Pose3, m: RelativePose) -> "_OffsetChain":
        """The factors of a correlated measurement prev -> j: the measurement with offset state C(j), and the offset's
        AR(1) step from the last offset state C(k) still in the window over the time since (n_j = a n_k + u,
        a = decay(dt), u ~ N(0, diag(1 - a^2))); without one in the window, the prior N(a n_last, I)."""
        off = m.offset
        factors = [_offset_measurement_factor(X(prev), X(j), C(j), meas, self._Ad_cam_body, _sym(m.cov), off.scale)]
        a = np.zeros(6) if self._chain_t_s is None else off.decay(self._frame_t[j] - self._chain_t_s)
        guess = a * self._chain_state
        last = self._chain_end
        if last is not None and last in self._live:
            factors.append(_ar1_factor(C(last), C(j), a, np.sqrt(1.0 - a ** 2)))
        else:
            factors.append(gtsam.PriorFactorVector(C(j), guess, gtsam.noiseModel.Unit.Create(6)))
        return _OffsetChain(factors, C(j), off.scale, guess)

    def _innovation(self, i: int, j: int, meas: gtsam.Pose3, cov_meas: np.ndarray, pred_j) -> float:
        """Squared Mahalanobis distance of the measurement from the IMU prediction of T_bi_bj."""
        est_i = self._estimates[i]
        if pred_j is not None and pred_j[0] == i:
            pim = self._pims[j]
            nav_i = gtsam.NavState(gtsam.Pose3(est_i.T_world_body), est_i.v_world_m_s)
            nav_j = pred_j[1]
        else:
            # several intervals (or a late measurement): re-preintegrate i -> j from state i's current estimate
            try:
                pose_i = self._smoother.calculateEstimatePose3(X(i))
                vel_i = np.asarray(self._smoother.calculateEstimateVector(V(i)), float)
                bias_i = self._smoother.calculateEstimateConstantBias(B(i))
            except GTSAM_ERRORS:
                pose_i, vel_i, bias_i = gtsam.Pose3(est_i.T_world_body), est_i.v_world_m_s, _bias(est_i.bias_acc_gyro)
            seg = self.imu.segments(self._frame_t[i], self._frame_t[j], self.config.imu_gap_s)
            gap = seg.max_gap_s > 0 or any(k in self._unreliable_imu for k in range(i + 1, j + 1))
            pim = preintegrate(self._params_gap if gap else self._params, bias_i, seg)
            nav_i = gtsam.NavState(pose_i, vel_i)
            nav_j = pim.predict(nav_i, bias_i)
        T_pred = nav_i.pose().between(nav_j.pose())
        residual = gtsam.Pose3.Logmap(meas.between(T_pred))
        cov_pred = predicted_relative_cov(pim.preintMeasCov(), pim.deltaRij().matrix(),
                                          nav_i.pose().rotation().matrix(), np.asarray(nav_i.velocity(), float),
                                          self.gravity_nav_m_s2, pim.deltaTij(), est_i.cov_pose[:3, :3],
                                          est_i.cov_vel, est_i.cov_bias)
        return mahalanobis2(residual, cov_meas + cov_pred)

    def _leaving(self, t_new_s: float) -> list[int]:
        """Live frames that the next update (newest time t_new_s) will marginalize: gtsam's rule, stamp < newest
        stamp - lag (without blocks a little early rather than too late)."""
        if self.config.marginalize_every_s > 0:
            limit = self._stamp(t_new_s) - self.config.lag_s
            return [k for k in self._live if self._stamp(self._frame_t[k]) < limit]
        limit = t_new_s - self.config.lag_s + 1e-6
        return [k for k in self._live if self._frame_t[k] < limit]

    def _save_leaving(self, leaving: list[int]) -> None:
        """Hand over the smoothed estimates of the frames in `leaving` (if anybody asked for them)."""
        if not self._wants_smoothed:
            return
        start = time.perf_counter()
        mode = self.config.smoothed_covariance
        for k in leaving:
            if k in self._emitted:
                continue
            if mode == "full":
                self._emit_smoothed(self._read_or_online(k))
                continue
            try:
                s = self._smoother
                est = FrameEstimate(
                    k, self._frame_t[k], s.calculateEstimatePose3(X(k)).matrix(),
                    np.asarray(s.calculateEstimateVector(V(k)), float).copy(),
                    np.asarray(s.calculateEstimateConstantBias(B(k)).vector(), float).copy(),
                    _sym(s.marginalCovariance(X(k))) if mode == "pose" else None, None, None)
            except GTSAM_ERRORS:
                est = self._estimates[k]
            self._emit_smoothed(est)
        self._timed("smoothed_marginals", start)

    def _update_new_frame(self, j, t_s, imu_factor, between, values, nav_pred, pim, chain=None) -> FrameEstimate:
        """One smoother update for a new frame; on a gtsam error rebuild from the last good state and retry with
        fewer factors (a rebuild ends an offset chain); as a last resort return the IMU prediction and restart the
        window from it."""
        stamp = self._stamp(t_s)
        prev = j - 1
        leaving = self._leaving(t_s)
        self._save_leaving(leaving)
        first = between + (chain.factors if chain is not None else [])
        attempts = [first, [f for f in between if _first_key(f) == X(prev)], []]
        measurements = [len(between) + (chain is not None), len(attempts[1]), 0]  # a chain's factors are one
        for n, factors in enumerate(attempts):
            graph = gtsam.NonlinearFactorGraph()
            graph.add(imu_factor)
            for f in factors:
                graph.add(f)
            stamps = {X(j): stamp, V(j): stamp, B(j): stamp}
            new_values = values
            with_chain = n == 0 and chain is not None
            if with_chain:
                new_values = gtsam.Values(values)
                new_values.insert(chain.key, chain.guess)
                stamps[chain.key] = stamp
            try:
                if n > 0:
                    self.stats.dropped_on_rebuild += measurements[n - 1] - measurements[n]
                    self._rebuild(prev)
                self._run_update(graph, new_values, stamps)
                read_start = time.perf_counter()
                est = self._read(j)
                self._timed("online_marginals", read_start)
                if with_chain:
                    state = np.asarray(self._smoother.calculateEstimateVector(chain.key), float).copy()
                    est = dataclasses.replace(est, measurement_offset=chain.scale @ state)
            except GTSAM_ERRORS:
                continue
            if with_chain:
                self._chain_end, self._chain_t_s, self._chain_state = j, t_s, state
            self._sync_live(j, leaving if n == 0 else None)
            return est
        self._chain_end = None
        # the smoother failed three times: propagate the covariance with the IMU alone and restart from there
        self.stats.imu_prediction_frames += 1
        est_prev = self._estimates[prev]
        est = _imu_prediction(j, t_s, nav_pred, est_prev, pim)
        if self._wants_smoothed:
            for k in self._live:
                if k not in self._emitted:
                    self._emit_smoothed(self._estimates[k])
        self._new_smoother()
        try:
            self._seed_window(est)
        except GTSAM_ERRORS:
            pass
        self._live = [j]
        return est

    def _rebuild(self, seed_index: int) -> None:
        """Replace the smoother by a new one holding only frame seed_index, with priors from its estimate."""
        self.stats.rebuilds += 1
        self._chain_end = None
        # the failed smoother may be half-updated: keep the online estimates of the frames it held
        if self._wants_smoothed:
            for k in self._live:
                if k not in self._emitted and k != seed_index:
                    self._emit_smoothed(self._estimates[k])
        self._live = [seed_index]
        self._new_smoother()
        self._seed_window(self._estimates[seed_index])

    def _sync_live(self, j: int, leaving: list[int] | None = None) -> None:
        """After a successful update: the live frames are those whose keys the smoother still holds. leaving: the
        frames that this update could have marginalized (`_leaving`, a little early rather than late: no other frame
        can have left); None after a rebuild: ask the smoother for all of them."""
        if leaving is None:
            stamps = self._smoother.timestamps()
            self._live = [k for k in self._live + [j] if X(k) in stamps]
            return
        isam = self._smoother.getISAM2()
        gone = {k for k in leaving if not isam.valueExists(X(k))}
        self._live = [k for k in self._live if k not in gone] + [j]


def _runaway(est: FrameEstimate, config: EstimatorConfig) -> str:
    """Why an estimate shows that the graph has diverged, or "" (see the module docstring)."""
    parts = (est.T_world_body, est.v_world_m_s, est.bias_acc_gyro, est.cov_pose, est.cov_vel, est.cov_bias,
             est.measurement_offset)
    if not all(p is None or np.isfinite(p).all() for p in parts):
        return "it is not finite"
    return speed_beyond_limit(est.v_world_m_s, config) or bias_beyond_limits(est.bias_acc_gyro, config)


def bias_beyond_limits(bias_acc_gyro: np.ndarray, config: EstimatorConfig) -> str:
    """Which bias (6,) [acc, gyro] norm is beyond the config's limits, or ""."""
    acc, gyro = np.linalg.norm(bias_acc_gyro[:3]), np.linalg.norm(bias_acc_gyro[3:])
    if acc > config.max_accel_bias_m_s2:
        return beyond_limit("accelerometer bias", acc, "m/s^2", "max_accel_bias_m_s2", config.max_accel_bias_m_s2)
    if gyro > config.max_gyro_bias_rad_s:
        return beyond_limit("gyro bias", gyro, "rad/s", "max_gyro_bias_rad_s", config.max_gyro_bias_rad_s)
    return ""


def _first_key(factor) -> int:
    return factor.keys()[0]


@dataclass(frozen=True)
class _OffsetChain:
    """The factors of one correlated measurement, the offset key they add, the offset's scale (6, 6) (unitless
    state -> tangent) and the state's initial value."""

    factors: list
    key: int
    scale: np.ndarray
    guess: np.ndarray


def _offset_measurement_factor(key_i: int, key_j: int, key_c: int, meas_body: gtsam.Pose3, Ad_cam_body: np.ndarray,
                               cov_white_cam: np.ndarray, scale: np.ndarray) -> gtsam.CustomFactor:
    """Error Ad_cb Log(T_meas^-1 X_i^-1 X_j) + scale @ n_j (camera-frame tangent) with white covariance
    cov_white_cam: the measurement T_meas = T_ci_cj Exp(c_j + w_j) moved into the body frame, offset
    c_j = scale @ n_j, n_j the state key_c. Jacobians from the BetweenFactorPose3 of the same measurement
    (linearized with unit noise: A = H, b = -error)."""
    between = gtsam.BetweenFactorPose3(key_i, key_j, meas_body, gtsam.noiseModel.Unit.Create(6))

    def error(this, values, jacobians):
        A, b = between.linearize(values).jacobian()
        e = Ad_cam_body @ -b + scale @ values.atVector(key_c)
        if jacobians is not None:
            jacobians[0] = Ad_cam_body @ A[:, :6]
            jacobians[1] = Ad_cam_body @ A[:, 6:]
            jacobians[2] = scale
        return e

    return gtsam.CustomFactor(gtsam.noiseModel.Gaussian.Covariance(cov_white_cam), [key_i, key_j, key_c], error)


def _ar1_factor(key_prev: int, key_next: int, rho: np.ndarray, sigmas: np.ndarray) -> gtsam.CustomFactor:
    """n_next - rho * n_prev ~ N(0, diag(sigmas^2)): the first-order autoregressive step of an offset state."""
    d_prev = -np.diag(rho)

    def error(this, values, jacobians):
        if jacobians is not None:
            jacobians[0] = d_prev
            jacobians[1] = np.eye(6)
        return values.atVector(key_next) - rho * values.atVector(key_prev)

    return gtsam.CustomFactor(gtsam.noiseModel.Diagonal.Sigmas(sigmas), [key_prev, key_next], error)


def _imu_prediction(j, t_s, nav_pred, est_prev: FrameEstimate, pim) -> FrameEstimate:
    """Frame j from the IMU alone: the prediction with covariance of the previous state propagated plus the
    preintegration noise (first order, cross terms neglected)."""
    dt = pim.deltaTij()
    C = pim.preintMeasCov()
    R_prev = est_prev.T_world_body[:3, :3]
    dR = pim.deltaRij().matrix()
    cov_pose = np.zeros((6, 6))
    cov_pose[:3, :3] = dR.T @ est_prev.cov_pose[:3, :3] @ dR + C[:3, :3]
    R_j = nav_pred.pose().rotation().matrix()
    cov_p_world = R_prev @ est_prev.cov_pose[3:, 3:] @ R_prev.T + est_prev.cov_vel * dt ** 2
    cov_pose[3:, 3:] = R_j.T @ cov_p_world @ R_j + dR.T @ C[3:6, 3:6] @ dR
    cov_vel = est_prev.cov_vel + R_prev @ C[6:9, 6:9] @ R_prev.T
    cov_bias = est_prev.cov_bias + C[9:15, 9:15]
    return FrameEstimate(j, t_s, nav_pred.pose().matrix(), np.asarray(nav_pred.velocity(), float).copy(),
                         est_prev.bias_acc_gyro.copy(), _sym(cov_pose), _sym(cov_vel), _sym(cov_bias),
                         "imu_prediction")
