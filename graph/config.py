"""Configuration of the sliding-window backend: IMU noise (from the IMU's specification) and the estimator.

Frozen dataclasses; YAML files under `configs/graph/` override the defaults (loaded by
`hybrid_vio.config.load_config(path, EstimatorConfig)`). Noise densities are continuous-time, as an IMU data sheet
or a Kalibr `imu.yaml` states them; gtsam's `Preintegration*Params` take their squares as covariances.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Literal


def _positive(name: str, value: float) -> None:
    if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
        raise ValueError(f"{name} must be a finite number > 0, got {value!r}")


def _non_negative(name: str, value: float) -> None:
    if not (isinstance(value, (int, float)) and math.isfinite(value) and value >= 0):
        raise ValueError(f"{name} must be a finite number >= 0, got {value!r}")


@dataclass(frozen=True)
class ImuNoiseConfig:
    """IMU noise model and bias prior, continuous-time densities as on a data sheet."""

    accel_noise_density: float = 2.0e-3
    """Accelerometer white noise, m/s^2/sqrt(Hz)."""
    gyro_noise_density: float = 1.7e-4
    """Gyroscope white noise, rad/s/sqrt(Hz)."""
    accel_bias_random_walk: float = 3.0e-3
    """Accelerometer bias random walk, m/s^3/sqrt(Hz)."""
    gyro_bias_random_walk: float = 2.0e-5
    """Gyroscope bias random walk, rad/s^2/sqrt(Hz)."""
    integration_sigma: float = 1.0e-4
    """Position integration error density (gtsam's integration covariance is its square), m/s/sqrt(Hz)."""
    accel_bias_prior_sigma_m_s2: float = 0.1
    """Prior sigma of the initial accelerometer bias, m/s^2."""
    gyro_bias_prior_sigma_rad_s: float = 1.0e-3
    """Prior sigma of the initial gyroscope bias, rad/s (decides online accuracy: take it from the IMU spec)."""

    def __post_init__(self):
        for name in ("accel_noise_density", "gyro_noise_density", "accel_bias_random_walk",
                     "gyro_bias_random_walk", "integration_sigma", "accel_bias_prior_sigma_m_s2",
                     "gyro_bias_prior_sigma_rad_s"):
            _positive(name, getattr(self, name))


@dataclass(frozen=True)
class InitConfig:
    """Starting without ground truth: when a start counts as still, and how long a moving start is aligned."""

    static_window_s: float = 1.0
    """Stillness is judged over this much IMU, up to the frame at which the start is decided, s."""
    static_block_s: float = 0.2
    """The spreads are those of means over blocks this long: they average out vibration (an engine, rotors) but
    keep motion; on EuRoC V1_01, standing with its rotors on, the raw accelerometer spread is about 1 m/s^2, that
    of 0.2-s means under 0.08 m/s^2, s."""
    static_accel_spread_m_s2: float = 0.05
    """Still if the spread (norm of the per-axis standard deviations) of the accelerometer's block means is below
    this, m/s^2. The default fits a MEMS IMU at rest (white noise alone: about 0.008 m/s^2 at 2e-3
    m/s^2/sqrt(Hz))."""
    static_gyro_spread_rad_s: float = 5.0e-3
    """Still if the spread of the gyro's block means is below this, rad/s (white noise alone: about 7e-4 rad/s at
    1.7e-4 rad/s/sqrt(Hz))."""
    static_gravity_tolerance: float = 0.03
    """Still only if the mean specific force's magnitude is within this fraction of gravity's (a body turning or
    accelerating steadily has steady, not spread, readings)."""
    static_max_speed_m_s: float = 0.2
    """An IMU cannot tell rest from constant velocity: where relative poses of the window's frames are known (the
    network's), their median speed must also be below this, m/s."""
    moving_window_s: float = 1.0
    """A moving start aligns the relative poses of at least this long a run of frames with the IMU, s (a stream that
    ends sooner is aligned over what it has, at its end)."""
    moving_min_window_s: float = 1.0
    """A stream that ends before `moving_window_s` is full is aligned over what it has if that spans at least this, s."""
    moving_max_window_s: float = 3.0
    """If the alignment of a run is not consistent (gravity magnitude off), it is tried again once
    `moving_min_window_s` more of frames have come, over a run that grows up to this long (its oldest frames are
    then dropped), s."""
    moving_gravity_tolerance: float = 0.1
    """The unconstrained alignment's gravity magnitude must be within this fraction of the configured one."""
    moving_min_tilt_sigma_rad: float = 0.01
    """Floor of the prior sigma of the aligned tilt (the relative poses' errors are correlated from frame to
    frame, so the alignment's own covariance is optimistic), rad."""
    moving_min_vel_sigma_m_s: float = 0.1
    """Floor of the prior sigma of the aligned velocity (per axis), m/s."""

    def __post_init__(self):
        for name in ("static_window_s", "static_block_s", "static_accel_spread_m_s2", "static_gyro_spread_rad_s",
                     "static_gravity_tolerance", "static_max_speed_m_s", "moving_window_s", "moving_min_window_s",
                     "moving_max_window_s", "moving_gravity_tolerance", "moving_min_tilt_sigma_rad",
                     "moving_min_vel_sigma_m_s"):
            _positive(name, getattr(self, name))
        if self.static_block_s * 3 > self.static_window_s:
            raise ValueError(f"static_window_s ({self.static_window_s}) must hold at least 3 blocks of "
                             f"static_block_s ({self.static_block_s})")
        if self.moving_max_window_s < self.moving_window_s:
            raise ValueError("moving_max_window_s must not be shorter than moving_window_s")
        if self.moving_min_window_s > self.moving_window_s:
            raise ValueError("moving_min_window_s must not be longer than moving_window_s")


@dataclass(frozen=True)
class EstimatorConfig:
    """The fixed-lag smoother, its initial priors, the measurement gate and the IMU-gap handling."""

    imu: ImuNoiseConfig = field(default_factory=ImuNoiseConfig)
    """IMU noise model and bias prior."""
    lag_s: float = 3.0
    """Length of the fixed-lag window, seconds; older states are marginalized."""
    marginalize_every_s: float = 0.5
    """States leave the window in blocks this long (their timestamps in the smoother are rounded down to it), so
    the window holds lag_s to lag_s + marginalize_every_s. Between two blocks the smoother marginalizes nothing and
    keeps the newest state at the root of its Bayes tree, where its marginal is cheap; 0: every state leaves on its
    own (each update then marginalizes, and the newest state's marginal costs a walk down the tree), s."""
    relinearize_threshold: float = 0.1
    """iSAM2 relinearization threshold on the tangent-space update (one value for all variables; gtsam's default)."""
    relinearize_skip: int = 10
    """iSAM2 checks for relinearization every this many updates (gtsam's default)."""
    gate_enabled: bool = True
    """Gate every relative-pose measurement with a chi-square test against the IMU prediction."""
    gate_probability: float = 0.999
    """Chi-square acceptance probability of the gate (6 degrees of freedom)."""
    gate_max_consecutive: int = 5
    """After this many consecutive gated measurements the next one is accepted regardless (then the IMU prediction,
    not the measurements, has gone wrong, and gating on would lock the estimator out for good); 0: never."""
    init_rot_sigma_rad: float = 1.0e-3
    """Prior sigma of the initial orientation (per axis), rad."""
    init_pos_sigma_m: float = 1.0e-3
    """Prior sigma of the initial position (per axis), m."""
    init_vel_sigma_m_s: float = 0.05
    """Prior sigma of the initial velocity (per axis), m/s."""
    imu_gap_s: float = 0.05
    """A spacing of IMU samples (or a frame time beyond the last sample) longer than this is a gap, seconds. The
    application derives it from the IMU's nominal rate by the loaders' gap rule (`hybrid_vio.pipeline.
    with_imu_gap_rule`) and refuses it in a config file; this default serves graph/ used on its own."""
    gap_noise_inflation: float = 100.0
    """Over a frame interval with a gap (or marked invalid), the accelerometer and gyroscope noise sigmas are
    multiplied by this. Large on purpose: values bridged over a gap are guesses with systematic errors
    (docs/experiments.md)."""
    frame_time_tolerance_s: float = 1.0e-3
    """A measurement time matches a frame if within this many seconds."""
    smoothed_covariance: Literal["full", "pose", "none"] = "none"
    """Marginals read for each state as it leaves the window, when its smoothed estimate is asked for at all: pose,
    velocity and bias ('full'), the pose only ('pose'), or none ('none', the smoothed mean only). The first marginal
    of an old state costs about as much as the whole rest of an update (its Bayes-tree shortcut to the root), the
    other two little, so 'pose' saves little over 'full'. The online marginals of the newest state are always read
    (the gate, a rebuild and the IMU fall-back need them): one joint marginal of its keys, near the root."""
    max_accel_bias_m_s2: float = 2.5
    max_gyro_bias_rad_s: float = 1.0
    """An estimated bias beyond these (norms) means the graph has diverged, as does a non-finite estimate: the bias
    limits of VINS-Mono's failure detection (Qin, Li, Shen 2018), 3 and 12 times the largest estimates of runs that
    work (0.83 m/s^2 and 0.08 rad/s, fused on the EuRoC clip: docs/experiments.md)."""
    max_speed_m_s: float = 150.0
    """An estimated speed beyond this means the graph has diverged too (VINS-Mono's test of a large step between
    frames, per second): 5.7 times the fastest KITTI drive (26.4 m/s on the highway of 01); raise it for aircraft."""
    init: InitConfig = field(default_factory=InitConfig)
    """Starting without ground truth (static or moving start)."""

    def __post_init__(self):
        if not isinstance(self.imu, ImuNoiseConfig):
            raise ValueError(f"imu must be an ImuNoiseConfig, got {type(self.imu).__name__}")
        if not isinstance(self.init, InitConfig):
            raise ValueError(f"init must be an InitConfig, got {type(self.init).__name__}")
        if not (isinstance(self.lag_s, (int, float)) and 0.2 <= self.lag_s <= 60.0):
            raise ValueError(f"lag_s must be within [0.2, 60] s, got {self.lag_s!r}")
        if not (isinstance(self.marginalize_every_s, (int, float)) and 0.0 <= self.marginalize_every_s <= self.lag_s):
            raise ValueError(f"marginalize_every_s must be within [0, lag_s], got {self.marginalize_every_s!r}")
        _positive("relinearize_threshold", self.relinearize_threshold)
        if not (isinstance(self.relinearize_skip, int) and 1 <= self.relinearize_skip <= 100):
            raise ValueError(f"relinearize_skip must be an integer in [1, 100], got {self.relinearize_skip!r}")
        if not (isinstance(self.gate_probability, (int, float)) and 0.5 <= self.gate_probability < 1.0):
            raise ValueError(f"gate_probability must be within [0.5, 1), got {self.gate_probability!r}")
        if not (isinstance(self.gate_max_consecutive, int) and 0 <= self.gate_max_consecutive <= 1000):
            raise ValueError(f"gate_max_consecutive must be an integer in [0, 1000], got {self.gate_max_consecutive!r}")
        for name in ("init_rot_sigma_rad", "init_pos_sigma_m", "init_vel_sigma_m_s", "imu_gap_s",
                     "frame_time_tolerance_s", "max_accel_bias_m_s2", "max_gyro_bias_rad_s", "max_speed_m_s"):
            _positive(name, getattr(self, name))
        if self.smoothed_covariance not in ("full", "pose", "none"):
            raise ValueError(f"smoothed_covariance must be 'full', 'pose' or 'none', got {self.smoothed_covariance!r}")
        if not (isinstance(self.gap_noise_inflation, (int, float)) and 1.0 <= self.gap_noise_inflation <= 1e4):
            raise ValueError(f"gap_noise_inflation must be within [1, 1e4], got {self.gap_noise_inflation!r}")


def speed_beyond_limit(v_world_m_s, config: EstimatorConfig) -> str:
    """Why a velocity (3,) is beyond the config's max_speed_m_s (the graph would call it diverged), or ""."""
    speed = math.hypot(*(float(v) for v in v_world_m_s))
    if speed <= config.max_speed_m_s:
        return ""
    return beyond_limit("speed", speed, "m/s", "max_speed_m_s", config.max_speed_m_s)


def beyond_limit(what: str, value: float, unit: str, name: str, limit: float) -> str:
    """'speed 13.4001 m/s, beyond max_speed_m_s = 13.4': a value beyond a limit (value > limit), each printed with
    as many digits as it takes to read the one beyond the other (the limit as set, 3 significant digits of the
    value or more)."""
    limit_text = f"{limit:g}" if float(f"{limit:g}") == limit else repr(limit)
    value_text = repr(value)
    for digits in range(3, 18):
        if float(f"{value:.{digits}g}") > limit:
            value_text = f"{value:.{digits}g}"
            break
    return f"{what} {value_text} {unit}, beyond {name} = {limit_text}"
