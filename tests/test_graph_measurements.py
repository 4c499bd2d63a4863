"""graph.measurements: camera -> body move of relative poses and covariances, chi-square threshold, and the
IMU-prediction covariance used by the gate, each against an independent check (Monte Carlo, scipy, gtsam)."""
from __future__ import annotations

import gtsam
import numpy as np
import pytest
from scipy.stats import chi2

from graph.config import ImuNoiseConfig
from graph.imu import ImuBuffer, make_params, preintegrate
from graph.measurements import (camera_to_body, chi2_cdf_even, chi2_ppf_even, mahalanobis2,
                                predicted_relative_cov)


def _random_pose(rng, rot_scale=1.0, trans_scale=1.0) -> np.ndarray:
    xi = np.concatenate([rng.normal(0, rot_scale, 3), rng.normal(0, trans_scale, 3)])
    return gtsam.Pose3.Expmap(xi).matrix()


def _random_cov(rng) -> np.ndarray:
    A = rng.normal(size=(6, 6)) * np.array([0.01] * 3 + [0.05] * 3)
    return A @ A.T + np.diag([1e-6] * 3 + [1e-4] * 3)


def test_camera_to_body_pose_is_the_conjugation():
    rng = np.random.default_rng(1)
    T_body_cam = _random_pose(rng, 1.0, 0.5)
    T_ci_cj = _random_pose(rng, 0.1, 1.0)
    T_b, _ = camera_to_body(T_body_cam, T_ci_cj, np.eye(6) * 1e-4)
    # the same relative motion seen from the body: T_bi_bj = T_bc T_ci_cj T_bc^-1, with plain numpy
    expected = T_body_cam @ T_ci_cj @ np.linalg.inv(T_body_cam)
    np.testing.assert_allclose(T_b, expected, atol=1e-12)


def test_camera_to_body_covariance_matches_monte_carlo():
    rng = np.random.default_rng(2)
    T_body_cam = _random_pose(rng, 1.0, 0.5)
    T_ci_cj = _random_pose(rng, 0.1, 1.0)
    cov_cam = _random_cov(rng)
    T_b, cov_b = camera_to_body(T_body_cam, T_ci_cj, cov_cam)
    # sample xi_c, perturb in the camera frame, move each sample into the body frame, read back its body-frame
    # perturbation Log(T_b^-1 T_b_sample): its sample covariance must be cov_b
    n = 20000
    L = np.linalg.cholesky(cov_cam)
    xs = rng.normal(size=(n, 6)) @ L.T
    inv_bc = np.linalg.inv(T_body_cam)
    T_b_inv = gtsam.Pose3(T_b).inverse()
    xi_b = np.empty((n, 6))
    for k in range(n):
        sample = T_body_cam @ (T_ci_cj @ gtsam.Pose3.Expmap(xs[k]).matrix()) @ inv_bc
        xi_b[k] = gtsam.Pose3.Logmap(T_b_inv.compose(gtsam.Pose3(sample)))
    emp = np.cov(xi_b.T)
    scale = np.sqrt(np.outer(np.diag(cov_b), np.diag(cov_b)))
    # 20000 samples: the sampling error of a correlation is ~1/sqrt(n) = 0.007; the 1st-order model is exact
    # up to BCH terms of order |xi|^2 ~ 1e-3
    assert np.max(np.abs(emp - cov_b) / scale) < 0.04
    np.testing.assert_allclose(np.diag(emp), np.diag(cov_b), rtol=0.05)


def test_camera_to_body_identity_extrinsic_is_identity():
    rng = np.random.default_rng(3)
    T = _random_pose(rng, 0.2, 1.0)
    C = _random_cov(rng)
    T_b, C_b = camera_to_body(np.eye(4), T, C)
    np.testing.assert_allclose(T_b, T, atol=1e-12)
    np.testing.assert_allclose(C_b, C, atol=1e-15)


@pytest.mark.parametrize("dof", [2, 4, 6, 10])
@pytest.mark.parametrize("p", [0.5, 0.9, 0.99, 0.999, 0.9999])
def test_chi2_ppf_matches_scipy(dof, p):
    assert chi2_ppf_even(p, dof) == pytest.approx(chi2.ppf(p, dof), rel=1e-9)
    assert chi2_cdf_even(chi2.ppf(p, dof), dof) == pytest.approx(p, abs=1e-12)


def test_chi2_rejects_odd_dof():
    with pytest.raises(ValueError):
        chi2_ppf_even(0.99, 3)


def test_mahalanobis_matches_direct_inverse():
    rng = np.random.default_rng(4)
    C = _random_cov(rng)
    r = rng.normal(size=6) * 0.01
    assert mahalanobis2(r, C) == pytest.approx(float(r @ np.linalg.solve(C, r)), rel=1e-10)
    assert mahalanobis2(r, -np.eye(6)) == np.inf


@pytest.mark.slow  # about 4 s of Monte Carlo
def test_predicted_relative_cov_matches_monte_carlo():
    """Sample IMU noise, state-i velocity/tilt errors and bias errors, predict T_bi_bj with gtsam, and compare the
    spread of the prediction with the first-order covariance the gate uses."""
    rng = np.random.default_rng(5)
    noise = ImuNoiseConfig(accel_noise_density=0.05, gyro_noise_density=1e-3, integration_sigma=1e-4,
                           accel_bias_random_walk=1e-3, gyro_bias_random_walk=1e-5)
    g = np.array([0.0, 0.0, -9.81])
    params = make_params(noise, g)
    rate = 100.0
    t = np.arange(0, 0.1 + 1e-9, 1 / rate)
    acc_true = np.tile([0.3, 0.1, 9.81], (len(t), 1))
    gyr_true = np.tile([0.02, -0.01, 0.2], (len(t), 1))
    R_i = gtsam.Rot3.RzRyRx(0.1, -0.05, 0.8)
    v_i = np.array([8.0, 3.0, 0.2])
    cov_rot = np.diag([1e-6, 1e-6, 4e-6])
    cov_vel = np.diag([0.01, 0.02, 0.005])
    cov_bias = np.diag([1e-4] * 3 + [1e-8] * 3)
    zero = gtsam.imuBias.ConstantBias()

    def predict(acc, gyr, dR_i, dv, db):
        buf = ImuBuffer()
        buf.add(t, acc, gyr)
        b = gtsam.imuBias.ConstantBias(db[:3], db[3:])
        pim = preintegrate(params, b, buf.segments(0.0, 0.1, 0.05))
        nav_i = gtsam.NavState(gtsam.Pose3(R_i.compose(gtsam.Rot3.Expmap(dR_i)), np.zeros(3)), v_i + dv)
        nav_j = pim.predict(nav_i, b)
        return nav_i.pose().between(nav_j.pose()), pim

    T_ref, pim_ref = predict(acc_true, gyr_true, np.zeros(3), np.zeros(3), np.zeros(6))
    cov_model = predicted_relative_cov(pim_ref.preintMeasCov(), pim_ref.deltaRij().matrix(), R_i.matrix(), v_i, g,
                                       pim_ref.deltaTij(), cov_rot, cov_vel, cov_bias)
    n = 3000
    xi = np.empty((n, 6))
    sd_acc = noise.accel_noise_density * np.sqrt(rate)  # discrete sigma of one sample
    sd_gyr = noise.gyro_noise_density * np.sqrt(rate)
    for k in range(n):
        acc = acc_true + rng.normal(0, sd_acc, acc_true.shape)
        gyr = gyr_true + rng.normal(0, sd_gyr, gyr_true.shape)
        dR = rng.multivariate_normal(np.zeros(3), cov_rot)
        dv = rng.multivariate_normal(np.zeros(3), cov_vel)
        # the estimator's bias estimate is off by db: the true bias is db, it integrates with bias 0
        db = rng.multivariate_normal(np.zeros(6), cov_bias)
        acc = acc + db[:3]
        gyr = gyr + db[3:]
        T, _ = predict(acc, gyr, dR, dv, np.zeros(6))
        xi[k] = gtsam.Pose3.Logmap(T_ref.between(T))
    emp = np.cov(xi.T)
    # the diagonal within 15% (sampling error ~2.6% at n = 3000; the discrete sample noise vs. the continuous-time
    # density and the midpoint interpolation account for the rest)
    np.testing.assert_allclose(np.diag(emp), np.diag(cov_model), rtol=0.15)
