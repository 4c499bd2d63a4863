"""IMU simulation from continuous-time motion: specific force and angular rate in the IMU (body) frame.

    accel_m_s2(t) = R_world_imu(t)^T (a_world(t) - g_world) + b_a(t) + n_a
    gyro_rad_s(t) = (1 + s_g) * w_body(t) + b_g(t) + n_g

s_g (3,) is a per-axis scale-factor error drawn once per sequence (the real KITTI gyro reads turns a few tenths of a
percent off the ground truth, and roll / pitch by 1-3%: `calibration.gyro_scale_errors`). White noise of density
sigma (unit/sqrt(Hz)) has per-sample standard deviation sigma * sqrt(rate); the biases are random walks with
per-sample step sigma_rw * sqrt(dt), started from N(0, init sigma). Samples are instantaneous (point samples of the
continuous signals at the sample times), as the KITTI OXTS rows are.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from hybrid_vio.synthetic.config import ImuConfig
from hybrid_vio.synthetic.motion import SplineMotion


@dataclass(frozen=True)
class SimulatedImu:
    """t_s (M,); accel_m_s2, gyro_rad_s (M, 3) measured (with noise and bias); accel_bias_m_s2, gyro_bias_rad_s (M, 3)
    the true biases at each sample; gyro_scale_error (3,) the sequence's gyro scale-factor error; all in the IMU
    frame."""

    t_s: np.ndarray
    accel_m_s2: np.ndarray
    gyro_rad_s: np.ndarray
    accel_bias_m_s2: np.ndarray
    gyro_bias_rad_s: np.ndarray
    gyro_scale_error: np.ndarray = field(default_factory=lambda: np.zeros(3))

    def rows(self) -> np.ndarray:
        """(M, 6) [accel xyz, gyro xyz], the column order of the KITTI .mat files."""
        return np.concatenate([self.accel_m_s2, self.gyro_rad_s], axis=1)


def ideal_imu(motion: SplineMotion, t_s: np.ndarray, gravity_world_m_s2: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Noise-free specific force (M, 3) m/s^2 and angular rate (M, 3) rad/s of the motion's body at t_s (M,)."""
    R = motion.rotation(t_s)
    f_world = motion.acceleration(t_s) - np.asarray(gravity_world_m_s2, dtype=float)
    accel = np.einsum("mji,mj->mi", R, f_world)
    return accel, motion.angular_velocity(t_s)


def simulate_imu(motion: SplineMotion, t_s: np.ndarray, gravity_world_m_s2: np.ndarray, cfg: ImuConfig | None,
                 rng: np.random.Generator | None = None) -> SimulatedImu:
    """Simulate the IMU at the uniformly spaced times t_s (M,); cfg None gives noise-free, bias-free samples."""
    t_s = np.asarray(t_s, dtype=float)
    accel, gyro = ideal_imu(motion, t_s, gravity_world_m_s2)
    m = len(t_s)
    if cfg is None:
        zeros = np.zeros((m, 3))
        return SimulatedImu(t_s, accel, gyro, zeros, zeros.copy())
    if rng is None:
        raise ValueError("simulate_imu with noise needs a random generator")
    dt = float(np.median(np.diff(t_s))) if m > 1 else 0.01
    rate = 1.0 / dt

    def random_walk(init_sigma: float, rw_density: float) -> np.ndarray:
        steps = rng.normal(0.0, rw_density * np.sqrt(dt), (m, 3))
        steps[0] = rng.normal(0.0, init_sigma, 3)
        return np.cumsum(steps, axis=0)

    b_a = random_walk(cfg.accel_bias_init_sigma, cfg.accel_bias_random_walk)
    b_g = random_walk(cfg.gyro_bias_init_sigma, cfg.gyro_bias_random_walk)
    n_a = rng.normal(0.0, cfg.accel_noise_density * np.sqrt(rate), (m, 3))
    n_g = rng.normal(0.0, cfg.gyro_noise_density * np.sqrt(rate), (m, 3))
    # drawn last and only when it varies, so that a config without it gives the same samples as before it existed
    sigma = np.asarray(cfg.gyro_scale_error_sigma)
    s_g = np.asarray(cfg.gyro_scale_error) + (sigma * rng.normal(0.0, 1.0, 3) if sigma.any() else 0.0)
    return SimulatedImu(t_s, accel + b_a + n_a, (1.0 + s_g) * gyro + b_g + n_g, b_a, b_g, s_g)


def imu_noise_sigmas(cfg: ImuConfig) -> dict:
    """The continuous-time noise densities of cfg as a plain dict (for calibration files and estimators)."""
    return {"accel_noise_density": cfg.accel_noise_density, "gyro_noise_density": cfg.gyro_noise_density,
            "accel_bias_random_walk": cfg.accel_bias_random_walk, "gyro_bias_random_walk": cfg.gyro_bias_random_walk}
