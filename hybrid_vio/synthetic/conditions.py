"""Hard conditions and sensor faults: image formation (gain, noise, flicker) and the fault draws, all seeded.

Image formation: DN = 255 * gain * flicker_k * radiance; noise with variance read^2 + shot * DN (grey levels^2);
rounded and clipped to uint8. 'overcast' lowers the gain and raises the noise, 'low_light' more so (with the flat
lighting of `render.LIGHTING`). Faults: dropped frames (no image file), IMU gaps (frame intervals marked invalid;
their rows are replaced by a straight line between the valid rows at the gap's ends, as the holes of the real KITTI
files are), timestamp jitter (times.txt differs from the true capture times).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from hybrid_vio.synthetic.config import ConditionsConfig


@dataclass(frozen=True)
class Exposure:
    """Gain (radiance 1 -> 255 * gain grey levels), read-noise factor and shot-noise factor of a light setting."""

    gain: float
    read_noise_factor: float
    shot_noise: float


EXPOSURE = {
    "day": Exposure(gain=0.95, read_noise_factor=1.0, shot_noise=0.05),
    "overcast": Exposure(gain=0.5, read_noise_factor=3.0, shot_noise=0.5),
    "low_light": Exposure(gain=0.3, read_noise_factor=4.0, shot_noise=1.0),
}


def form_image(radiance: np.ndarray, cond: ConditionsConfig, rng: np.random.Generator,
               flicker_gain: float = 1.0) -> np.ndarray:
    """uint8 image from radiance under the light setting of cond: grey (H, W) from (H, W), RGB (H, W, 3) from
    (H, W, 3) (each channel exposed and noised alike, its noise drawn on its own)."""
    e = EXPOSURE[cond.light]
    dn = radiance * np.float32(255.0 * e.gain * flicker_gain)
    read = cond.image_noise_std * e.read_noise_factor
    sigma = np.sqrt(read**2 + e.shot_noise * np.clip(dn, 0.0, None))
    dn = dn + sigma * rng.standard_normal(dn.shape, dtype=np.float32)
    return np.clip(np.rint(dn), 0, 255).astype(np.uint8)


def flicker_gains(n: int, sigma: float, rng: np.random.Generator) -> np.ndarray:
    """(n,) per-frame gain factors: log-gain = half a slow AR(1) drift (auto-exposure hunting) + half white, std sigma."""
    if sigma == 0.0:
        return np.ones(n)
    slow = np.zeros(n)
    rho = 0.8
    for k in range(1, n):
        slow[k] = rho * slow[k - 1] + np.sqrt(1 - rho**2) * rng.standard_normal()
    log_gain = sigma * np.sqrt(0.5) * (slow + rng.standard_normal(n))
    return np.exp(log_gain)


def dropped_frames(n: int, probability: float, rng: np.random.Generator) -> np.ndarray:
    """(n,) bool, True where the image is dropped; frame 0 is kept."""
    dropped = rng.random(n) < probability
    dropped[:1] = False
    return dropped


def imu_gaps(n_frames: int, frame_period_s: float, per_minute: float, duration_s: tuple[float, float],
             rng: np.random.Generator) -> np.ndarray:
    """(n_frames - 1,) uint8 frame_valid: 0 for the frame intervals that overlap an IMU gap.

    The number of gaps is Poisson with mean per_minute * length / 60; starts are uniform, durations uniform in
    duration_s.
    """
    valid = np.ones(max(n_frames - 1, 0), np.uint8)
    length = (n_frames - 1) * frame_period_s
    if per_minute == 0.0 or n_frames < 2:
        return valid
    for _ in range(rng.poisson(per_minute * length / 60.0)):
        t0 = rng.uniform(0.0, length)
        t1 = t0 + rng.uniform(*duration_s)
        k0 = int(np.floor(t0 / frame_period_s))
        k1 = int(np.ceil(t1 / frame_period_s))
        valid[k0:min(k1, len(valid))] = 0
    return valid


def fill_imu_gaps(rows: np.ndarray, frame_valid: np.ndarray, rows_per_frame: int) -> np.ndarray:
    """Copy of rows ((N-1) * rows_per_frame + 1, 6) where the rows strictly inside each run of invalid frame
    intervals lie on the straight line between the rows at the run's ends (what a recorder's interpolation over a
    hole leaves). Rows at interval boundaries keep their values."""
    out = np.array(rows, dtype=float)
    bad = np.flatnonzero(np.asarray(frame_valid) == 0)
    if not len(bad):
        return out
    runs = np.split(bad, np.flatnonzero(np.diff(bad) > 1) + 1)
    for run in runs:
        r0, r1 = run[0] * rows_per_frame, (run[-1] + 1) * rows_per_frame
        w = np.linspace(0.0, 1.0, r1 - r0 + 1)[:, None]
        out[r0:r1 + 1] = (1 - w) * out[r0] + w * out[r1]
    return out


def jitter_times(t_s: np.ndarray, sigma_s: float, rng: np.random.Generator) -> np.ndarray:
    """t_s (N,) plus Gaussian errors of std sigma_s, cut at +-0.3 of the smallest frame step (stays increasing)."""
    t_s = np.asarray(t_s, dtype=float)
    if sigma_s == 0.0 or len(t_s) < 2:
        return t_s.copy()
    limit = 0.3 * float(np.diff(t_s).min())
    return t_s + np.clip(rng.normal(0.0, sigma_s, len(t_s)), -limit, limit)


def describe(cond: ConditionsConfig) -> str:
    """One line naming the conditions that are switched on."""
    parts = [cond.light] if cond.light != "day" else []
    if cond.wet_ground:
        parts.append("wet ground")
    if cond.low_texture:
        parts.append("low texture")
    if cond.motion_blur_exposure_s > 0:
        parts.append(f"motion blur {cond.motion_blur_exposure_s * 1e3:.0f} ms")
    if cond.exposure_flicker > 0:
        parts.append(f"flicker {cond.exposure_flicker:g}")
    if cond.dropped_frame_probability > 0:
        parts.append(f"dropped frames {cond.dropped_frame_probability:g}")
    if cond.imu_gaps_per_minute > 0:
        parts.append(f"IMU gaps {cond.imu_gaps_per_minute:g}/min")
    if cond.timestamp_jitter_s > 0:
        parts.append(f"jitter {cond.timestamp_jitter_s * 1e3:g} ms")
    return ", ".join(parts) or "clear day"
