"""Relative-pose measurements: moving them from the camera into the IMU body frame, and the chi-square gate.

Tangent order and perturbation are gtsam's: xi = [rotation (3), translation (3)], `T = T_hat * Exp(xi)`.
"""
from __future__ import annotations

import math

import gtsam
import numpy as np


def camera_to_body(T_body_cam: np.ndarray, T_ci_cj: np.ndarray, cov_cam: np.ndarray
                   ) -> tuple[np.ndarray, np.ndarray]:
    """Move a relative pose between two camera frames into the body (IMU) frame.

    T_body_cam (4, 4): camera frame into body frame (= inv(T_cam_imu)); T_ci_cj (4, 4): camera j in camera i;
    cov_cam (6, 6): covariance of xi_c in `T_ci_cj * Exp(xi_c)`, gtsam order [rot, trans].
    Returns T_bi_bj = T_body_cam T_ci_cj T_body_cam^-1 (4, 4) and its covariance (6, 6) in the same convention:
    since T_bc (T_ci_cj Exp(xi_c)) T_bc^-1 = T_bi_bj Exp(Ad(T_bc) xi_c), cov_body = Ad(T_bc) cov_cam Ad(T_bc)^T.
    """
    T_bc = gtsam.Pose3(np.asarray(T_body_cam, dtype=float))
    T_c = gtsam.Pose3(np.asarray(T_ci_cj, dtype=float))
    T_b = T_bc.compose(T_c).compose(T_bc.inverse())
    A = T_bc.AdjointMap()
    cov_body = A @ np.asarray(cov_cam, dtype=float) @ A.T
    return T_b.matrix(), 0.5 * (cov_body + cov_body.T)


def chi2_cdf_even(x: float, dof: int) -> float:
    """Chi-square CDF for an even number of degrees of freedom (closed form: a Poisson tail)."""
    if dof <= 0 or dof % 2:
        raise ValueError(f"dof must be a positive even integer, got {dof!r}")
    if x <= 0:
        return 0.0
    half = 0.5 * x
    term, total = 1.0, 1.0
    for i in range(1, dof // 2):
        term *= half / i
        total += term
    return 1.0 - math.exp(-half) * total


def chi2_ppf_even(probability: float, dof: int) -> float:
    """Inverse of chi2_cdf_even: the threshold x with P(chi2_dof <= x) = probability, by bisection."""
    if not 0.0 < probability < 1.0:
        raise ValueError(f"probability must be in (0, 1), got {probability!r}")
    lo, hi = 0.0, float(dof)
    while chi2_cdf_even(hi, dof) < probability:
        hi *= 2.0
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if chi2_cdf_even(mid, dof) < probability:
            lo = mid
        else:
            hi = mid
        if hi - lo < 1e-12 * hi:
            break
    return 0.5 * (lo + hi)


def mahalanobis2(residual: np.ndarray, cov: np.ndarray) -> float:
    """r^T cov^-1 r for residual (n,) and covariance (n, n) (Cholesky; inf if cov is not positive definite)."""
    try:
        L = np.linalg.cholesky(0.5 * (cov + cov.T))
    except np.linalg.LinAlgError:
        return math.inf
    z = np.linalg.solve(L, residual)
    return float(z @ z)


def predicted_relative_cov(pim_cov: np.ndarray, dR_ij: np.ndarray, R_world_bi: np.ndarray, v_world_i: np.ndarray,
                           gravity_nav: np.ndarray, dt_s: float, cov_rot_i: np.ndarray, cov_vel_i: np.ndarray,
                           cov_bias_i: np.ndarray | None) -> np.ndarray:
    """First-order covariance (6, 6) [rot, trans] of the IMU-predicted relative pose T_bi_bj.

    The translation of T_bi_bj is R_i^T (v_i dt + g dt^2 / 2) + dP_ij. Terms: the preintegration noise
    (pim_cov, its [rot, pos] block), the uncertainty of state i's velocity (cov_vel_i, world frame) and tilt
    (cov_rot_i, right perturbation), and of its bias (cov_bias_i [acc, gyro], through dt and dt^2 / 2). Cross
    covariances of state i are neglected; the gate only needs the scale right.
    """
    w = v_world_i * dt_s + 0.5 * gravity_nav * dt_s ** 2
    Rt = R_world_bi.T
    v_i = Rt @ w
    J_tilt = np.array([[0.0, -v_i[2], v_i[1]], [v_i[2], 0.0, -v_i[0]], [-v_i[1], v_i[0], 0.0]])
    cov_t = pim_cov[3:6, 3:6] + (Rt @ cov_vel_i @ Rt.T) * dt_s ** 2 + J_tilt @ cov_rot_i @ J_tilt.T
    cov_r = pim_cov[0:3, 0:3].copy()
    cov_rt = pim_cov[0:3, 3:6].copy()
    if cov_bias_i is not None:
        cov_t = cov_t + cov_bias_i[:3, :3] * (0.5 * dt_s ** 2) ** 2
        cov_r = cov_r + cov_bias_i[3:, 3:] * dt_s ** 2
    out = np.zeros((6, 6))
    # the pose tangent's translation is expressed in frame j: rotate by dR_ij^T
    out[:3, :3] = cov_r
    out[:3, 3:] = cov_rt @ dR_ij
    out[3:, :3] = dR_ij.T @ cov_rt.T
    out[3:, 3:] = dR_ij.T @ cov_t @ dR_ij
    return 0.5 * (out + out.T)
