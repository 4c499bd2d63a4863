"""Association of two trajectories by timestamp (the core logic behind `hybrid-vio evaluate` on TUM / EuRoC files).

Like evo's `core/sync.py` (nearest time within a tolerance), with one difference: an estimate pose is matched to at
most one ground-truth pose (the first of those that chose it), so a metric never counts one estimate twice.
"""
from __future__ import annotations

import numpy as np

from hybrid_vio.errors import HybridVioError
from hybrid_vio.trajectory import Trajectory


def matching_indices(t_ref_s: np.ndarray, t_s: np.ndarray, max_diff_s: float) -> tuple[np.ndarray, np.ndarray]:
    """(i_ref (K,), i (K,)): for each time of t_ref_s (M,) the nearest of t_s (N,) (both increasing; a tie goes to
    the earlier one), kept where they differ by at most max_diff_s and that entry of t_s was not taken by an earlier
    reference time."""
    t_ref_s, t_s = np.asarray(t_ref_s, float), np.asarray(t_s, float)
    if not len(t_ref_s) or not len(t_s):
        return np.zeros(0, int), np.zeros(0, int)
    right = np.clip(np.searchsorted(t_s, t_ref_s), 1, max(len(t_s) - 1, 1))
    left = right - 1
    if len(t_s) == 1:
        nearest = np.zeros(len(t_ref_s), int)
    else:
        left_closer = np.abs(t_s[left] - t_ref_s) <= np.abs(t_s[right] - t_ref_s)
        nearest = np.where(left_closer, left, right)
    ok = np.abs(t_s[nearest] - t_ref_s) <= max_diff_s
    _, first = np.unique(nearest[ok], return_index=True)
    i_ref = np.flatnonzero(ok)[np.sort(first)]
    return i_ref, nearest[i_ref]


def associate(gt: Trajectory, est: Trajectory, max_diff_s: float) -> tuple[Trajectory, Trajectory]:
    """The pairs of poses whose timestamps differ by at most max_diff_s (nearest estimate for each truth pose, each
    estimate used once), as two trajectories of equal length; at least 2 pairs, else a HybridVioError."""
    i_gt, i_est = matching_indices(gt.t_s, est.t_s, max_diff_s)
    if len(i_gt) < 2:
        raise HybridVioError(f"fewer than 2 poses of the estimate lie within {max_diff_s} s of a ground-truth pose")
    return gt.subset(i_gt), est.subset(i_est)
