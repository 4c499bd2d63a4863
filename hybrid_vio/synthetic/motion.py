"""Continuous-time motion of the IMU body, and its generators (car, free 6-DoF, along a given trajectory).

World frame of the generators: z up, gravity (0, 0, -g), the ground is z = 0. The body frame is the IMU frame (for
a car, OXTS-like: x forward, y left, z up); a camera rigidly attached has `T_world_cam = T_world_body @ T_body_cam`.

`SplineMotion` is the one continuous-time interface: an interpolating cubic spline on position (C2, so acceleration
exists and is continuous everywhere) and scipy's `RotationSpline` on rotation (cubic in rotation vectors, continuous
angular velocity and acceleration). Velocity, acceleration and angular velocity are the exact derivatives of the
same curves that give the poses, so simulated IMU and rendered images agree to rounding.
"""
from __future__ import annotations

import numpy as np
from scipy.integrate import cumulative_trapezoid
from scipy.interpolate import CubicSpline
from scipy.spatial.transform import Rotation, RotationSpline

from hybrid_vio.conventions import make_transform
from hybrid_vio.errors import HybridVioError
from hybrid_vio.synthetic.config import MotionConfig


class SplineMotion:
    """Continuous-time pose T_world_body(t) through knot poses, with exact derivatives.

    t_knots_s (K,) strictly increasing; T_world_body (K, 4, 4). Valid for t in [t_start_s, t_end_s].
    """

    def __init__(self, t_knots_s: np.ndarray, T_world_body: np.ndarray):
        t = np.asarray(t_knots_s, dtype=float)
        T = np.asarray(T_world_body, dtype=float)
        if t.ndim != 1 or len(t) < 4 or T.shape != (len(t), 4, 4):
            raise HybridVioError(f"spline motion needs >= 4 knots (K,) and poses (K, 4, 4); got {t.shape}, {T.shape}")
        if np.any(np.diff(t) <= 0):
            raise HybridVioError("spline motion knot times must increase strictly")
        self.t_knots_s = t
        self._pos = CubicSpline(t, T[:, :3, 3], axis=0, bc_type="not-a-knot")
        self._vel = self._pos.derivative(1)
        self._acc = self._pos.derivative(2)
        self._rot = RotationSpline(t, Rotation.from_matrix(T[:, :3, :3]))

    @property
    def t_start_s(self) -> float:
        return float(self.t_knots_s[0])

    @property
    def t_end_s(self) -> float:
        return float(self.t_knots_s[-1])

    def _check(self, t_s) -> np.ndarray:
        t = np.atleast_1d(np.asarray(t_s, dtype=float))
        eps = 1e-9 * max(1.0, abs(self.t_end_s))
        if t.size and (t.min() < self.t_start_s - eps or t.max() > self.t_end_s + eps):
            raise HybridVioError(f"motion queried at {t.min():.4f}..{t.max():.4f} s, outside its span "
                                 f"[{self.t_start_s:.4f}, {self.t_end_s:.4f}] s")
        return np.clip(t, self.t_start_s, self.t_end_s)

    def pose(self, t_s) -> np.ndarray:
        """T_world_body (M, 4, 4) at times t_s (M,)."""
        t = self._check(t_s)
        return make_transform(self._rot(t).as_matrix(), self._pos(t))

    def position(self, t_s) -> np.ndarray:
        """Body origin in the world (M, 3), metres."""
        return self._pos(self._check(t_s))

    def rotation(self, t_s) -> np.ndarray:
        """R_world_body (M, 3, 3)."""
        return self._rot(self._check(t_s)).as_matrix()

    def velocity(self, t_s) -> np.ndarray:
        """Velocity of the body origin in the world frame (M, 3), m/s."""
        return self._vel(self._check(t_s))

    def acceleration(self, t_s) -> np.ndarray:
        """Acceleration of the body origin in the world frame (M, 3), m/s^2 (no gravity)."""
        return self._acc(self._check(t_s))

    def angular_velocity(self, t_s) -> np.ndarray:
        """Angular velocity of the body in the body frame (M, 3), rad/s: dR/dt = R [w]x."""
        return self._rot(self._check(t_s), 1)

    def angular_acceleration(self, t_s) -> np.ndarray:
        """Time derivative of the body angular velocity (M, 3), rad/s^2."""
        return self._rot(self._check(t_s), 2)


def trajectory_motion(t_s: np.ndarray, T_world_body: np.ndarray) -> SplineMotion:
    """Motion through given poses (e.g. KITTI ground truth at 10 Hz): passes exactly through every pose."""
    return SplineMotion(t_s, T_world_body)


# ---------------------------------------------------------------- car
_DT_FINE_S = 0.01
_KNOT_STEP = 5  # knots every 0.05 s of the fine grid


def _cos_ramp(n: int) -> np.ndarray:
    """(n,) smooth step from 0 to 1 (zero slope at both ends)."""
    return 0.5 - 0.5 * np.cos(np.linspace(0.0, np.pi, n))


def _speed_profile(n: int, cfg: MotionConfig, rng: np.random.Generator) -> np.ndarray:
    """(n,) speed on the fine grid: holds at random cruise speeds or stops, joined by smooth ramps."""
    v = np.empty(n)
    stop = rng.random() < cfg.stop_probability
    current = 0.0 if stop else rng.uniform(0.3, 1.0) * cfg.max_speed_m_s
    k = 0
    while k < n:
        hold = rng.uniform(1.5, 5.0) if current == 0.0 else rng.uniform(3.0, 12.0)
        m = min(n - k, max(1, int(hold / _DT_FINE_S)))
        v[k:k + m] = current
        k += m
        if k >= n:
            break
        target = 0.0 if (current > 0.0 and rng.random() < cfg.stop_probability) else \
            rng.uniform(0.15, 1.0) * cfg.max_speed_m_s
        # cosine ramp of duration T: peak acceleration pi/2 * dv / T
        ramp_s = max(0.8, 0.5 * np.pi * abs(target - current) / cfg.max_long_accel_m_s2)
        m = min(n - k, int(ramp_s / _DT_FINE_S))
        v[k:k + m] = current + (target - current) * _cos_ramp(int(ramp_s / _DT_FINE_S))[:m]
        k += m
        current = target
    return v


def _curvature_profile(s_grid: np.ndarray, v_of_s, cfg: MotionConfig, rng: np.random.Generator) -> np.ndarray:
    """Curvature (1/m) on the arc-length grid: straights with slight waviness and smooth turns.

    A turn of angle a is a sin^2 bump of curvature over length L = 2 a R, whose peak is 1/R; R is drawn and then
    enlarged until v^2 / R stays below the lateral acceleration limit for the speeds driven through the turn.
    """
    kappa = np.zeros_like(s_grid)
    ds = s_grid[1] - s_grid[0] if len(s_grid) > 1 else 1.0
    s = rng.uniform(5.0, 40.0)
    s_end = s_grid[-1]
    while s < s_end:
        angle = np.deg2rad(rng.uniform(20.0, 100.0)) * rng.choice([-1.0, 1.0])
        radius = rng.uniform(12.0, 60.0)
        for _ in range(4):
            length = 2.0 * abs(angle) * radius
            v_peak = v_of_s(s, s + length)
            needed = v_peak**2 / cfg.max_lateral_accel_m_s2
            if needed <= radius:
                break
            radius = needed * 1.05
        length = 2.0 * abs(angle) * radius
        i0, i1 = int(s / ds), min(len(s_grid), int((s + length) / ds))
        if i1 > i0:
            x = (s_grid[i0:i1] - s) / length
            kappa[i0:i1] += np.sign(angle) / radius * np.sin(np.pi * x) ** 2
        s += length + rng.uniform(20.0, 150.0)
    # gentle waviness of the road: a few long sinusoids, amplitude ~1/1000 m^-1
    for _ in range(3):
        wavelength = rng.uniform(80.0, 400.0)
        kappa += rng.normal(0.0, 1.0 / 1500.0) * np.sin(2 * np.pi * s_grid / wavelength + rng.uniform(0, 2 * np.pi))
    return kappa


def car_motion(duration_s: float, cfg: MotionConfig, rng: np.random.Generator, body_height_m: float = 0.9,
               margin_s: float = 1.0) -> SplineMotion:
    """Planar, non-holonomic car motion of the IMU body on [-margin_s, duration_s + margin_s].

    The body moves along its own x axis (no side slip): heading rate = curvature(s) * speed, so it cannot turn while
    stopped. Speeds 0..max_speed with stops, smooth ramps limited by max_long_accel; turns limited by the lateral
    acceleration. Roll and pitch follow the accelerations as a car body on its suspension does (about 0.35 deg and
    0.23 deg per m/s^2). The body origin stays at body_height_m above the ground z = 0.
    """
    if cfg.kind != "car":
        raise HybridVioError(f"car_motion needs motion kind 'car', got {cfg.kind!r}")
    n = int(round((duration_s + 2 * margin_s) / _DT_FINE_S)) + 1
    t = -margin_s + np.arange(n) * _DT_FINE_S
    v = _speed_profile(n, cfg, rng)
    s_t = np.concatenate([[0.0], cumulative_trapezoid(v, t)])
    s_grid = np.arange(0.0, s_t[-1] + 1.0, 0.05)

    def v_of_s(s0: float, s1: float) -> float:
        i0, i1 = np.searchsorted(s_t, [s0, s1])
        return float(v[max(0, i0 - 1):min(n, i1 + 1)].max()) if i0 < n else 0.0

    kappa = np.interp(s_t, s_grid, _curvature_profile(s_grid, v_of_s, cfg, rng))
    yaw_rate = kappa * v
    yaw = rng.uniform(-np.pi, np.pi) + np.concatenate([[0.0], cumulative_trapezoid(yaw_rate, t)])
    x = np.concatenate([[0.0], cumulative_trapezoid(v * np.cos(yaw), t)])
    y = np.concatenate([[0.0], cumulative_trapezoid(v * np.sin(yaw), t)])
    a_long = np.gradient(v, t)
    a_lat = v * yaw_rate
    pitch = -0.004 * a_long  # nose dips when braking
    roll = 0.006 * a_lat  # body leans out of the turn
    idx = np.arange(0, n, _KNOT_STEP)
    R = Rotation.from_euler("ZYX", np.stack([yaw[idx], pitch[idx], roll[idx]], axis=1)).as_matrix()
    p = np.stack([x[idx], y[idx], np.full(len(idx), body_height_m)], axis=1)
    return SplineMotion(t[idx], make_transform(R, p))


# ---------------------------------------------------------------- free 6-DoF
def free_motion(duration_s: float, cfg: MotionConfig, rng: np.random.Generator, margin_s: float = 1.0,
                knot_step_s: float = 0.5) -> SplineMotion:
    """Free 6-DoF motion (handheld / drone) on [-margin_s, duration_s + margin_s].

    Knots every knot_step_s: horizontal velocity as a mean-reverting random walk with speeds up to max_speed,
    height drifting within free_height_m, heading that follows the direction of travel with a random look-around
    offset, and random roll / pitch of scale free_tilt_deg. The spline through the knots is smooth (C2).
    """
    if cfg.kind != "free":
        raise HybridVioError(f"free_motion needs motion kind 'free', got {cfg.kind!r}")
    k = int(np.ceil((duration_s + 2 * margin_s) / knot_step_s)) + 4
    t = -margin_s + np.arange(k) * knot_step_s
    vmax = cfg.max_speed_m_s
    heading = rng.uniform(-np.pi, np.pi)
    vel = np.zeros((k, 2))
    speed_target = rng.uniform(0.3, 1.0) * vmax
    direction = heading
    for i in range(k):
        if rng.random() < 0.1:
            speed_target = rng.uniform(0.0, 1.0) * vmax
        direction += rng.normal(0.0, 0.12)  # a street-like path: heading drifts slowly
        vel[i] = speed_target * np.array([np.cos(direction), np.sin(direction)])
    # smooth the knot velocities so the acceleration stays moderate
    kernel = np.array([0.25, 0.5, 0.25])
    for _ in range(2):
        vel = np.stack([np.convolve(np.pad(vel[:, j], 1, mode="edge"), kernel, "valid") for j in range(2)], axis=1)
    xy = np.concatenate([[[0.0, 0.0]], np.cumsum(0.5 * (vel[1:] + vel[:-1]) * knot_step_s, axis=0)])
    lo, hi = cfg.free_height_m
    z = np.empty(k)
    z[0] = rng.uniform(lo, hi)
    for i in range(1, k):
        z[i] = np.clip(z[i - 1] + rng.normal(0.0, 0.15 * knot_step_s * max(vmax, 0.5)), lo, hi)
    travel = np.unwrap(np.arctan2(vel[:, 1], vel[:, 0]))
    look = np.zeros(k)
    tilt = np.deg2rad(cfg.free_tilt_deg)
    roll, pitch = np.zeros(k), np.zeros(k)
    for i in range(1, k):
        look[i] = 0.8 * look[i - 1] + rng.normal(0.0, 0.25)
        roll[i] = 0.7 * roll[i - 1] + rng.normal(0.0, 0.5 * tilt)
        pitch[i] = 0.7 * pitch[i - 1] + rng.normal(0.0, 0.5 * tilt)
    yaw = travel + look
    R = Rotation.from_euler("ZYX", np.stack([yaw, pitch, roll], axis=1)).as_matrix()
    p = np.concatenate([xy, z[:, None]], axis=1)
    return SplineMotion(t, make_transform(R, p))


def generate_motion(duration_s: float, cfg: MotionConfig, rng: np.random.Generator,
                    body_height_m: float) -> SplineMotion:
    """The motion of `cfg.kind`, covering at least [-1, duration_s + 1] s."""
    if cfg.kind == "car":
        return car_motion(duration_s, cfg, rng, body_height_m=body_height_m)
    return free_motion(duration_s, cfg, rng)
