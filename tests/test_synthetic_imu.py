"""IMU simulation: gtsam preintegration of noise-free samples reproduces the motion; closed forms; noise statistics."""
import dataclasses

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from hybrid_vio.conventions import make_transform
from hybrid_vio.synthetic.config import ImuConfig, MotionConfig
from hybrid_vio.synthetic.imu_sim import simulate_imu
from hybrid_vio.synthetic.motion import SplineMotion, car_motion

G = 9.80665
G_WORLD = np.array([0.0, 0.0, -G])


def _car_10s(seed):
    m = car_motion(12.0, MotionConfig(stop_probability=0.0), np.random.default_rng(seed))
    T0, T1 = m.pose([0.0])[0], m.pose([10.0])[0]
    travelled = np.linalg.norm(np.diff(m.position(np.arange(0.0, 10.0, 0.01)), axis=0), axis=1).sum()
    turned = np.rad2deg(np.linalg.norm(Rotation.from_matrix(T0[:3, :3].T @ T1[:3, :3]).as_rotvec()))
    assert travelled > 50.0 and turned > 5.0, "the test motion must move and turn"
    return m, T0, T1


def _pose_error(R, p, T1):
    return np.linalg.norm(p - T1[:3, 3]), np.rad2deg(np.linalg.norm(Rotation.from_matrix(R.T @ T1[:3, :3]).as_rotvec()))


@pytest.mark.parametrize("seed", [0, pytest.param(1, marks=pytest.mark.slow), pytest.param(2, marks=pytest.mark.slow)])
def test_exact_integration_of_noise_free_100hz_imu_reproduces_10_s_of_car_motion(seed):  # seeds 1, 2: 3 s each
    """The project's own integrator: the navigation ODE (dq = q (0, w) / 2, dv = R f + g, dp = v) solved to 1e-10
    by scipy's DOP853 on a cubic interpolation of the 100 Hz samples, from the true initial state."""
    from scipy.integrate import solve_ivp
    from scipy.interpolate import CubicSpline

    m, T0, T1 = _car_10s(seed)
    t = np.arange(0.0, 10.0 + 1e-9, 0.01)
    imu = simulate_imu(m, t, G_WORLD, None)
    acc, gyr = CubicSpline(t, imu.accel_m_s2), CubicSpline(t, imu.gyro_rad_s)

    def f(tt, y):
        q = y[:4] / np.linalg.norm(y[:4])  # (x, y, z, w)
        w = gyr(tt)
        qv, qw = q[:3], q[3]
        dq = 0.5 * np.concatenate([qw * w + np.cross(qv, w), [-qv @ w]])
        a_world = Rotation.from_quat(q).apply(acc(tt)) + G_WORLD
        return np.concatenate([dq, a_world, y[4:7]])

    y0 = np.concatenate([Rotation.from_matrix(T0[:3, :3]).as_quat(), m.velocity([0.0])[0], T0[:3, 3]])
    sol = solve_ivp(f, (0.0, 10.0), y0, method="DOP853", rtol=1e-10, atol=1e-10)
    yT = sol.y[:, -1]
    err_m, err_deg = _pose_error(Rotation.from_quat(yT[:4]).as_matrix(), yT[7:10], T1)
    assert err_m < 0.01 and err_deg < 0.05, (err_m, err_deg)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_gtsam_preintegration_of_noise_free_imu_reproduces_10_s_of_car_motion(seed):
    """gtsam's PreintegratedCombinedMeasurements (first-order steps) on the simulator at 1 kHz, its configurable rate:
    at 100 Hz the same steps leave 1.4-3.0 cm of integration error over 10 s of turning (these seeds), which is the
    first-order scheme, not the data (the exact integrator above stays below 0.03 mm on the same 100 Hz samples)."""
    gtsam = pytest.importorskip("gtsam")
    m, T0, T1 = _car_10s(seed)
    t = np.arange(0.0, 10.0 + 1e-9, 0.001)
    imu = simulate_imu(m, t, G_WORLD, None)
    params = gtsam.PreintegrationCombinedParams.MakeSharedU(G)
    for setter in (params.setAccelerometerCovariance, params.setGyroscopeCovariance,
                   params.setIntegrationCovariance):
        setter(np.eye(3) * 1e-8)
    pim = gtsam.PreintegratedCombinedMeasurements(params, gtsam.imuBias.ConstantBias())
    acc = 0.5 * (imu.accel_m_s2[1:] + imu.accel_m_s2[:-1])  # each step with the mean of its two end samples
    gyr = 0.5 * (imu.gyro_rad_s[1:] + imu.gyro_rad_s[:-1])
    for k in range(len(t) - 1):
        pim.integrateMeasurement(acc[k], gyr[k], t[k + 1] - t[k])
    state = gtsam.NavState(gtsam.Rot3(T0[:3, :3]), gtsam.Point3(*T0[:3, 3]), m.velocity([0.0])[0])
    pred = pim.predict(state, gtsam.imuBias.ConstantBias()).pose()
    err_m, err_deg = _pose_error(pred.rotation().matrix(), pred.translation(), T1)
    assert err_m < 0.01 and err_deg < 0.05, (err_m, err_deg)


def _constant(T: np.ndarray, span_s: float = 5.0) -> SplineMotion:
    t = np.linspace(0.0, span_s, 6)
    return SplineMotion(t, np.repeat(T[None], 6, axis=0))


def test_a_tilted_imu_at_rest_reads_gravity_rotated_into_its_frame():
    R = Rotation.from_euler("xyz", [20, -35, 70], degrees=True).as_matrix()
    imu = simulate_imu(_constant(make_transform(R, [1.0, 2.0, 3.0])), np.linspace(0, 5, 11), G_WORLD, None)
    assert np.allclose(imu.accel_m_s2, R.T @ np.array([0.0, 0.0, G]), atol=1e-9)
    assert np.allclose(imu.gyro_rad_s, 0.0, atol=1e-12)


def test_circle_at_constant_speed_gives_centripetal_force_and_yaw_rate():
    radius, omega = 20.0, 0.4  # 8 m/s
    tk = np.linspace(0.0, 20.0, 2001)
    yaw = omega * tk
    T = make_transform(Rotation.from_euler("z", yaw[:, None]).as_matrix(),
                       np.stack([radius * np.sin(yaw), radius * (1 - np.cos(yaw)), np.zeros_like(yaw)], axis=1))
    imu = simulate_imu(SplineMotion(tk, T), np.linspace(5.0, 15.0, 101), G_WORLD, None)
    assert np.allclose(imu.gyro_rad_s, [0.0, 0.0, omega], atol=1e-6)
    # body frame: x forward, y left (towards the centre), z up
    assert np.allclose(imu.accel_m_s2, [0.0, omega**2 * radius, G], atol=1e-4)


def test_noise_and_bias_random_walk_have_the_configured_densities():
    cfg = ImuConfig()
    rate = 100.0
    t = np.arange(0.0, 600.0, 1.0 / rate)
    motion = _constant(np.eye(4), span_s=600.0)
    motion_t = t  # at rest: the ideal signals are constant
    sims = [simulate_imu(motion, motion_t, G_WORLD, cfg, np.random.default_rng(s)) for s in range(4)]
    # white noise: the difference of consecutive samples removes the slowly varying bias
    da = np.concatenate([np.diff(s.accel_m_s2, axis=0) for s in sims])
    dg = np.concatenate([np.diff(s.gyro_rad_s, axis=0) for s in sims])
    assert da.std() / np.sqrt(2) == pytest.approx(cfg.accel_noise_density * np.sqrt(rate), rel=0.03)
    assert dg.std() / np.sqrt(2) == pytest.approx(cfg.gyro_noise_density * np.sqrt(rate), rel=0.03)
    # bias random walk: increments over 10 s have std sigma_rw * sqrt(10)
    step = int(10 * rate)
    ba = np.concatenate([s.accel_bias_m_s2[step::step] - s.accel_bias_m_s2[:-step:step] for s in sims])
    bg = np.concatenate([s.gyro_bias_rad_s[step::step] - s.gyro_bias_rad_s[:-step:step] for s in sims])
    assert ba.std() == pytest.approx(cfg.accel_bias_random_walk * np.sqrt(10), rel=0.1)
    assert bg.std() == pytest.approx(cfg.gyro_bias_random_walk * np.sqrt(10), rel=0.1)
    # the measurement is truth + bias + white noise
    s = sims[0]
    ideal = simulate_imu(motion, motion_t, G_WORLD, None)
    resid = s.gyro_rad_s - ideal.gyro_rad_s - s.gyro_bias_rad_s
    assert resid.std() == pytest.approx(cfg.gyro_noise_density * np.sqrt(rate), rel=0.03)


def test_gyro_scale_error_multiplies_the_true_rate_and_is_drawn_once_per_sequence():
    """gyro = (1 + s) w + b + n with s = mean + sigma * N(0, 1) per axis, one draw per sequence; on a circle at a
    constant yaw rate without noise or bias the reading is exactly (1 + s_z) omega about z."""
    radius, omega = 20.0, 0.4
    tk = np.linspace(0.0, 20.0, 2001)
    yaw = omega * tk
    T = make_transform(Rotation.from_euler("z", yaw[:, None]).as_matrix(),
                       np.stack([radius * np.sin(yaw), radius * (1 - np.cos(yaw)), np.zeros_like(yaw)], axis=1))
    quiet = ImuConfig().without_errors()
    t = np.linspace(5.0, 15.0, 101)
    fixed = dataclasses.replace(quiet, gyro_scale_error=(0.01, -0.02, 0.003))
    motion = SplineMotion(tk, T)
    imu = simulate_imu(motion, t, G_WORLD, fixed, np.random.default_rng(0))
    assert np.allclose(imu.gyro_rad_s, [0.0, 0.0, 1.003 * omega], atol=1e-6)
    np.testing.assert_allclose(imu.gyro_scale_error, [0.01, -0.02, 0.003])
    varying = dataclasses.replace(quiet, gyro_scale_error=(0.0, 0.0, 0.002), gyro_scale_error_sigma=(0.0, 0.0, 0.004))
    draws = np.array([simulate_imu(motion, t, G_WORLD, varying, np.random.default_rng(s)).gyro_scale_error
                      for s in range(400)])
    assert draws[:, 2].mean() == pytest.approx(0.002, abs=3 * 0.004 / np.sqrt(400))
    assert draws[:, 2].std() == pytest.approx(0.004, rel=0.15)
    assert np.all(draws[:, :2] == 0.0)


def test_a_config_without_varying_scale_error_draws_the_same_samples_as_before():
    """The scale error is drawn last and only when it varies: the other draws of a seed stay what they were."""
    motion = _constant(np.eye(4), span_s=10.0)
    t = np.arange(0.0, 10.0, 0.01)
    plain = simulate_imu(motion, t, G_WORLD, ImuConfig(), np.random.default_rng(5))
    scaled = simulate_imu(motion, t, G_WORLD, ImuConfig(gyro_scale_error_sigma=(0.0, 0.0, 0.01)),
                          np.random.default_rng(5))
    np.testing.assert_array_equal(plain.gyro_rad_s, scaled.gyro_rad_s)  # at rest the scale has nothing to scale
    np.testing.assert_array_equal(plain.accel_m_s2, scaled.accel_m_s2)
    assert scaled.gyro_scale_error[2] != 0.0


def test_gyro_scale_error_values_are_checked():
    with pytest.raises(ValueError, match="gyro_scale_error"):
        ImuConfig(gyro_scale_error=(0.0, 0.5, 0.0))
    with pytest.raises(ValueError, match="gyro_scale_error_sigma"):
        ImuConfig(gyro_scale_error_sigma=(0.0, -0.01, 0.0))
    with pytest.raises(ValueError, match="3 values"):
        ImuConfig(gyro_scale_error=(0.0, 0.0))
