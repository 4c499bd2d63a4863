"""IMU sample buffer and preintegration over camera-frame intervals (gtsam + numpy).

Samples are point measurements at their timestamps. Over an interval [t0, t1] the preintegration splits time at
every sample time inside it and integrates each piece [a, b] with the signal linearly interpolated at (a + b) / 2
(held constant before the first and after the last sample), so frame times need not coincide with sample times.
A stretch of the interval not bracketed by two samples closer than a threshold is an IMU gap: the caller inflates
the noise for it (`make_params(..., inflation=...)`); the preintegrated covariance already grows with its length.
"""
from __future__ import annotations

from dataclasses import dataclass

import gtsam
import numpy as np

from graph.config import ImuNoiseConfig


def make_params(noise: ImuNoiseConfig, gravity_nav_m_s2: np.ndarray, inflation: float = 1.0
                ) -> gtsam.PreintegrationCombinedParams:
    """gtsam parameters for CombinedImuFactor; gravity_nav_m_s2 (3,) the gravity vector in the navigation frame.

    inflation multiplies the accelerometer and gyroscope white-noise sigmas (used over IMU gaps).
    """
    g = np.asarray(gravity_nav_m_s2, dtype=float).reshape(3)
    params = gtsam.PreintegrationCombinedParams(g)
    eye = np.eye(3)
    params.setAccelerometerCovariance(eye * (inflation * noise.accel_noise_density) ** 2)
    params.setGyroscopeCovariance(eye * (inflation * noise.gyro_noise_density) ** 2)
    params.setIntegrationCovariance(eye * noise.integration_sigma ** 2)
    params.setBiasAccCovariance(eye * noise.accel_bias_random_walk ** 2)
    params.setBiasOmegaCovariance(eye * noise.gyro_bias_random_walk ** 2)
    return params


@dataclass(frozen=True)
class ImuSegments:
    """Piecewise-constant IMU input over an interval: accel (K, 3) m/s^2, gyro (K, 3) rad/s, dt (K,) s.

    max_gap_s: the longest stretch of the interval without a sample on both sides closer than that (0 if none).
    n_samples: how many real samples lie inside the interval.
    """

    accel_m_s2: np.ndarray
    gyro_rad_s: np.ndarray
    dt_s: np.ndarray
    max_gap_s: float
    n_samples: int


class ImuBuffer:
    """A time-ordered store of IMU samples (IMU body frame), appended in order, pruned from the front."""

    def __init__(self, capacity: int = 4096):
        self._t = np.empty(capacity)
        self._acc = np.empty((capacity, 3))
        self._gyr = np.empty((capacity, 3))
        self._start = 0
        self._end = 0

    def __len__(self) -> int:
        return self._end - self._start

    @property
    def last_t_s(self) -> float:
        return float(self._t[self._end - 1]) if len(self) else -np.inf

    @property
    def first_t_s(self) -> float:
        return float(self._t[self._start]) if len(self) else np.inf

    def add(self, t_s, accel_m_s2, gyro_rad_s) -> None:
        """Append samples: t_s scalar or (M,), accel_m_s2 and gyro_rad_s (3,) or (M, 3); times strictly increase."""
        t = np.atleast_1d(np.asarray(t_s, dtype=float))
        acc = np.asarray(accel_m_s2, dtype=float).reshape(-1, 3)
        gyr = np.asarray(gyro_rad_s, dtype=float).reshape(-1, 3)
        if t.ndim != 1 or acc.shape != (len(t), 3) or gyr.shape != (len(t), 3):
            raise ValueError(f"IMU samples must be (M,), (M, 3), (M, 3); got {t.shape}, {acc.shape}, {gyr.shape}")
        if not (np.all(np.isfinite(t)) and np.all(np.isfinite(acc)) and np.all(np.isfinite(gyr))):
            raise ValueError("IMU samples must be finite")
        if len(t) == 0:
            return
        if np.any(np.diff(t) <= 0) or t[0] <= self.last_t_s:
            raise ValueError(f"IMU times must increase strictly (last {self.last_t_s!r}, new from {t[0]!r})")
        need = len(self) + len(t)
        if self._end + len(t) > len(self._t):
            cap = max(len(self._t), 2 * need)
            for name in ("_t", "_acc", "_gyr"):
                old = getattr(self, name)
                new = np.empty((cap,) + old.shape[1:])
                new[:len(self)] = old[self._start:self._end]
                setattr(self, name, new)
            self._end -= self._start
            self._start = 0
        self._t[self._end:self._end + len(t)] = t
        self._acc[self._end:self._end + len(t)] = acc
        self._gyr[self._end:self._end + len(t)] = gyr
        self._end += len(t)

    def arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Views t_s (M,), accel_m_s2 (M, 3), gyro_rad_s (M, 3) of the samples held (valid until the next add)."""
        return (self._t[self._start:self._end], self._acc[self._start:self._end],
                self._gyr[self._start:self._end])

    def discard_before(self, t_s: float) -> None:
        """Drop samples older than t_s, keeping the last one at or before t_s (needed to interpolate at t_s)."""
        t = self._t[self._start:self._end]
        k = int(np.searchsorted(t, t_s, side="right")) - 1
        if k > 0:
            self._start += k

    def segments(self, t0_s: float, t1_s: float, gap_s: float) -> ImuSegments:
        """The piecewise-constant input over [t0_s, t1_s] (see the module docstring); gap_s the gap threshold."""
        if not t1_s > t0_s:
            raise ValueError(f"interval end {t1_s!r} must be after its start {t0_s!r}")
        t = self._t[self._start:self._end]
        if len(t) == 0:
            raise ValueError("no IMU samples")
        lo = int(np.searchsorted(t, t0_s, side="right"))
        hi = int(np.searchsorted(t, t1_s, side="left"))
        inside = t[lo:hi]
        edges = np.concatenate([[t0_s], inside, [t1_s]])
        mid = 0.5 * (edges[:-1] + edges[1:])
        # only the samples bracketing the interval take part (the same values as interpolating over all of them)
        a, b = self._start + max(lo - 1, 0), self._start + min(hi + 1, len(t))
        near = self._t[a:b]
        acc = np.stack([np.interp(mid, near, self._acc[a:b, i]) for i in range(3)], axis=1)
        gyr = np.stack([np.interp(mid, near, self._gyr[a:b, i]) for i in range(3)], axis=1)
        return ImuSegments(acc, gyr, np.diff(edges), max_gap(t, t0_s, t1_s, gap_s), len(inside))


def max_gap(t_s: np.ndarray, t0_s: float, t1_s: float, gap_s: float) -> float:
    """The IMU-gap rule: the longest spacing of the samples t_s (M,) (increasing) that bracket [t0_s, t1_s] (the
    last one at or before t0_s, those inside, the first one at or after t1_s; an end without a sample counts from
    the interval's end), if longer than gap_s; else 0."""
    lo = int(np.searchsorted(t_s, t0_s, side="right"))
    hi = int(np.searchsorted(t_s, t1_s, side="left"))
    support = np.concatenate([[t_s[lo - 1] if lo > 0 else t0_s], t_s[lo:hi], [t_s[hi] if hi < len(t_s) else t1_s]])
    spacing = float(np.max(np.diff(support)))
    # the ends of the support may reach outside [t0, t1]; a gap counts only if longer than the threshold
    return spacing if spacing > gap_s else 0.0


def preintegrate(params: gtsam.PreintegrationCombinedParams, bias: gtsam.imuBias.ConstantBias,
                 seg: ImuSegments) -> gtsam.PreintegratedCombinedMeasurements:
    """Preintegrate the segments with gtsam around the bias estimate `bias`.

    gtsam applies each step's specific force in the orientation at the start of the step; the signal here is the
    value at the step's middle, so it is first rotated by half the step's rotation, Exp(w dt / 2) (a - b_a), which
    makes the scheme a midpoint rule (second order: on a constant-twist motion at 200 Hz it cuts the position drift
    of dead reckoning by over an order of magnitude). The bias is taken out before the rotation and put back after
    it, since gtsam subtracts it from what it is given: the bias sits on the sensor's axes, not the rotated ones.
    """
    pim = gtsam.PreintegratedCombinedMeasurements(params, bias)
    b_a = np.asarray(bias.accelerometer(), dtype=float)
    acc = _rotate_half_step(seg.accel_m_s2 - b_a, seg.gyro_rad_s - bias.gyroscope(), seg.dt_s) + b_a
    for a, w, dt in zip(acc, seg.gyro_rad_s, seg.dt_s):
        if dt > 0:
            pim.integrateMeasurement(a, w, float(dt))
    return pim


def _rotate_half_step(acc: np.ndarray, gyro: np.ndarray, dt: np.ndarray) -> np.ndarray:
    """Exp(gyro * dt / 2) applied to acc, row by row (Rodrigues); acc, gyro (K, 3), dt (K,)."""
    phi = gyro * (0.5 * dt)[:, None]
    theta = np.sqrt(np.einsum("ij,ij->i", phi, phi))
    safe = np.where(theta < 1e-12, 1.0, theta)
    k = phi / safe[:, None]
    cross = _cross(k, acc)
    dot = np.einsum("ij,ij->i", k, acc)
    c, s = np.cos(theta)[:, None], np.sin(theta)[:, None]
    return acc * c + cross * s + k * (dot[:, None] * (1.0 - c))


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise cross product of (K, 3) arrays (np.cross is slow on small arrays)."""
    out = np.empty_like(a)
    out[:, 0] = a[:, 1] * b[:, 2] - a[:, 2] * b[:, 1]
    out[:, 1] = a[:, 2] * b[:, 0] - a[:, 0] * b[:, 2]
    out[:, 2] = a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]
    return out


def dead_reckon(noise: ImuNoiseConfig, gravity_nav_m_s2: np.ndarray, buffer: ImuBuffer, frame_t_s: np.ndarray,
                T_world_body0: np.ndarray, v_world0_m_s: np.ndarray, bias_acc_gyro: np.ndarray | None = None,
                gap_s: float = 0.05) -> tuple[np.ndarray, np.ndarray]:
    """IMU-only integration from a given first state through frame times frame_t_s (N,).

    Returns T_world_body (N, 4, 4) and v_world_m_s (N, 3); the bias (6,) [acc, gyro] is held fixed.
    """
    params = make_params(noise, gravity_nav_m_s2)
    bias = gtsam.imuBias.ConstantBias() if bias_acc_gyro is None else gtsam.imuBias.ConstantBias(
        np.asarray(bias_acc_gyro[:3], float), np.asarray(bias_acc_gyro[3:], float))
    nav = gtsam.NavState(gtsam.Pose3(np.asarray(T_world_body0, float)), np.asarray(v_world0_m_s, float))
    poses = np.empty((len(frame_t_s), 4, 4))
    vels = np.empty((len(frame_t_s), 3))
    poses[0], vels[0] = nav.pose().matrix(), nav.velocity()
    for k in range(1, len(frame_t_s)):
        pim = preintegrate(params, bias, buffer.segments(frame_t_s[k - 1], frame_t_s[k], gap_s))
        nav = pim.predict(nav, bias)
        poses[k], vels[k] = nav.pose().matrix(), nav.velocity()
    return poses, vels
