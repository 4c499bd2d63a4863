"""Association of two trajectories by timestamp (the core logic behind `hybrid-vio evaluate` on TUM / EuRoC files).

Like evo's `core/sync.py` (nearest time within a tolerance), with one difference: an estimate pose is matched to at
most one ground-truth pose (the nearest of those that chose it), so a metric never counts one estimate twice, and
ground truth denser than the estimate (EuRoC's 200 Hz against 20 Hz frames) pairs each frame with the truth at its
own time, not with one up to the tolerance earlier.
"""
from __future__ import annotations

import numpy as np

from hybrid_vio.errors import HybridVioError
from hybrid_vio.trajectory import Trajectory


def matching_indices(t_ref_s: np.ndarray, t_s: np.ndarray, max_diff_s: float) -> tuple[np.ndarray, np.ndarray]:
    """(i_ref (K,), i (K,)): for each time of t_ref_s (M,) the nearest of t_s (N,) (both increasing; a tie goes to
    the earlier one), kept where they differ by at most max_diff_s; of the reference times that chose the same
    entry of t_s, the nearest one keeps it (a tie: the earlier)."""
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
    diff = np.abs(t_s[nearest] - t_ref_s)
    candidates = np.flatnonzero(diff <= max_diff_s)
    by_entry_then_diff = candidates[np.lexsort((diff[candidates], nearest[candidates]))]  # stable: earlier first
    _, first = np.unique(nearest[by_entry_then_diff], return_index=True)
    i_ref = np.sort(by_entry_then_diff[first])
    return i_ref, nearest[i_ref]


def associate(gt: Trajectory, est: Trajectory, max_diff_s: float, min_pairs: int = 2,
              what: str | None = None) -> tuple[Trajectory, Trajectory]:
    """The pairs of poses whose timestamps differ by at most max_diff_s (nearest estimate for each truth pose, each
    estimate used once), as two trajectories of equal length; at least min_pairs pairs, else a HybridVioError
    (its message starts with `what`, e.g. the files, when given)."""
    i_gt, i_est = matching_indices(gt.t_s, est.t_s, max_diff_s)
    if len(i_gt) < min_pairs:
        raise HybridVioError(f"{what + ': ' if what else ''}only {len(i_gt)} poses of the estimate lie within "
                             f"{max_diff_s} s of a ground-truth pose ({min_pairs} needed)")
    return gt.subset(i_gt), est.subset(i_est)
