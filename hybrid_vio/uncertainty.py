"""Are the learned covariances honest? Compare the network's relative-pose errors with its predicted variances.

For a calibrated Gaussian, the normalised error e_i / sigma_i of each component is N(0, 1): the share within
k sigma is erf(k / sqrt 2), and the squared Mahalanobis norm over the 6 components (the NEES) is chi-square with 6
degrees of freedom: mean 6, and 95% of errors inside the 95% ellipse (NEES <= 12.59).
"""
from __future__ import annotations

import math

import numpy as np
from scipy.stats import chi2

from hybrid_vio.conventions import matrix_to_pose6
from hybrid_vio.trajectory import Trajectory

K_SIGMAS = (1.0, 2.0, 3.0)


def pose6_difference(pred_pose6: np.ndarray, gt_pose6: np.ndarray) -> np.ndarray:
    """(N, 6) prediction minus truth of pose 6-vectors, angles wrapped to [-pi, pi)."""
    err = pred_pose6 - gt_pose6
    err[:, 3:] = (err[:, 3:] + np.pi) % (2 * np.pi) - np.pi
    return err


def pose6_errors(pred_pose6: np.ndarray, gt: Trajectory) -> np.ndarray:
    """(N-1, 6) prediction minus truth of the relative pose 6-vectors of trajectory gt, angles wrapped."""
    return pose6_difference(pred_pose6, matrix_to_pose6(gt.relative()))


def share_in_95_ellipse(z2: np.ndarray, scale: np.ndarray) -> float:
    """Share of the errors with squared normalised errors z2 (N, 6) (e^2 / raw variance) inside the 95% ellipse
    of the variance scaled by scale (6,)."""
    return float(np.mean((z2 / scale).sum(axis=1) <= chi2.ppf(0.95, 6)))


SHARE_INTERVAL_BLOCK_PAIRS = 50
"""Block length of `share_interval`'s bootstrap: 50 pairs, about 5 s of driving at 10 Hz. On KITTI motion 07 the
interval stops widening at blocks of about 10 pairs (docs/experiments.md); 50 leaves room for longer stretches of
bad errors (a rough road, a fast turn) to stay in one block."""
SHARE_INTERVAL_MIN_BLOCKS = 4
"""Fewer blocks than this in a series: no interval (a resample of one or two blocks is the series again)."""


def share_interval(inside: np.ndarray, level: float = 0.95, block: int = SHARE_INTERVAL_BLOCK_PAIRS,
                   draws: int = 2000, seed: int = 0) -> tuple[float, float] | None:
    """Two-sided `level` interval of the share of True in inside (K,) bool, one entry per frame pair in time order,
    or None for K below SHARE_INTERVAL_MIN_BLOCKS blocks. A circular block bootstrap: each resample strings
    together blocks of `block` consecutive pairs, starting anywhere and wrapping round the end (so that the first
    and last pairs count as much as the others), cut to K pairs; the interval is the resamples' percentiles.
    Errors of consecutive pairs are not independent, so the binomial interval of K independent trials would be
    too narrow; with block = 1 this is that interval's bootstrap. Near a share of 0 or 1 a percentile interval is
    too narrow (no block with a miss, no spread): read 99.6-100.0 as "almost no misses", not as a precise bound.
    Fixed seed: the same data give the same interval."""
    inside = np.asarray(inside, dtype=float)
    n, block = len(inside), max(int(block), 1)
    if n < SHARE_INTERVAL_MIN_BLOCKS * block:
        return None
    blocks = -(-n // block)
    last = n - (blocks - 1) * block  # the last block is cut so that each resample has n pairs
    starts = np.random.default_rng(seed).integers(0, n, size=(draws, blocks))
    cumulative = np.concatenate([[0.0], np.cumsum(np.concatenate([inside, inside[:block]]))])  # wrapped round
    lengths = np.full(blocks, block)
    lengths[-1] = last
    shares = (cumulative[starts + lengths] - cumulative[starts]).sum(axis=1) / n
    tail = 100 * (1 - level) / 2
    lo, hi = np.percentile(shares, [tail, 100 - tail])
    return float(lo), float(hi)


def consistency(pred_pose6: np.ndarray, var: np.ndarray, gt: Trajectory) -> dict:
    """Share of errors in the 95% ellipse, mean NEES, and per-component shares within k sigma (with the Gaussian
    expectation). Pairs without a prediction (NaN) are left out."""
    err = pose6_errors(pred_pose6, gt)
    ok = np.isfinite(err).all(axis=1) & np.isfinite(var).all(axis=1)
    err, var = err[ok], var[ok]
    if not len(err):
        return {"pairs": 0}
    z = err / np.sqrt(var)
    nees = np.sum(z ** 2, axis=1)
    inside = nees <= chi2.ppf(0.95, 6)
    within = {f"{k:g}": float(np.mean(np.abs(z) <= k)) for k in K_SIGMAS}
    return {"pairs": int(len(err)),
            "share_in_95_ellipse": float(np.mean(inside)),
            "share_in_95_ellipse_interval": share_interval(inside),
            "nees_mean": float(nees.mean()), "nees_expected": 6.0,
            "share_within_k_sigma": within,
            "share_within_k_sigma_expected": {f"{k:g}": math.erf(k / math.sqrt(2)) for k in K_SIGMAS},
            "share_within_k_sigma_per_component": {
                f"{k:g}": [float(v) for v in np.mean(np.abs(z) <= k, axis=0)] for k in K_SIGMAS},
            "nees": nees}


class RelativeMotionConsistency:
    """Is the graph's own covariance honest? A `run_sequence(on_frame=...)` callback that, every `lag` frames, takes
    the graph's current estimate of the body motion over the last `lag` frames with its covariance (joint marginal,
    `SlidingWindowEstimator.relative_covariance`) and the NEES of its error against the ground truth. For a
    consistent estimator the NEES is chi-square with 6 dof (95% of them <= 12.59). Relative, because the absolute
    pose of an odometry drifts without bound in its unobservable directions. Motions that start before first_frame
    (a warm-up) are not taken."""

    def __init__(self, seq, lag: int, first_frame: int = 0):
        from hybrid_vio.conventions import se3_inverse
        self.lag, self.first_frame = int(lag), int(first_frame)
        self.t_s = seq.cam_t_s
        self.T_world_body = seq.gt.poses @ seq.calib.T_cam_imu
        self._inv = se3_inverse
        self.nees: list[float] = []

    def __call__(self, k: int, estimator) -> None:
        if k - self.lag < self.first_frame or k % self.lag:
            return
        from hybrid_vio.conventions import se3_log
        try:
            T_est, cov = estimator.relative_covariance(self.t_s[k - self.lag], self.t_s[k])
        except ValueError:  # a frame left the window early (a rebuild): no estimate of this motion
            return
        T_true = self._inv(self.T_world_body[k - self.lag]) @ self.T_world_body[k]
        xi = se3_log(self._inv(T_est) @ T_true)
        self.nees.append(float(xi @ np.linalg.solve(cov, xi)))
