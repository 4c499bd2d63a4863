"""Association by timestamp (hybrid_vio/sync.py) against evo's `core.sync.matching_time_indices` (a second library)
and against a brute-force restatement of the one rule where they differ (an estimate is used at most once)."""
import numpy as np
import pytest

from hybrid_vio.errors import HybridVioError
from hybrid_vio.sync import associate, matching_indices
from hybrid_vio.trajectory import Trajectory


def brute_force(t_ref, t, max_diff):
    best = {}  # estimate j -> (|dt|, i) of the nearest reference time that chose it
    for i, tr in enumerate(t_ref):
        d = np.abs(t - tr)
        j = int(np.flatnonzero(d == d.min())[0])  # the earlier of two equally near ones
        if d[j] <= max_diff and (j not in best or d[j] < best[j][0]):
            best[j] = (d[j], i)
    return sorted((i, j) for j, (_, i) in best.items())


@pytest.mark.parametrize("seed", range(6))
def test_matches_evo_where_every_estimate_is_near_one_truth_pose(seed):
    from evo.core import sync as evo_sync  # a test dependency (pyproject)
    rng = np.random.default_rng(seed)
    t_gt = np.cumsum(rng.uniform(0.04, 0.06, 300))            # 20 Hz truth
    t_est = t_gt[::2] + rng.normal(0, 0.004, len(t_gt[::2]))  # 10 Hz estimate, 4 ms of time noise
    t_est = t_est[rng.random(len(t_est)) < 0.9]                # with dropped estimates
    ours = matching_indices(t_gt, t_est, 0.01)
    theirs = evo_sync.matching_time_indices(t_gt, t_est, max_diff=0.01)
    np.testing.assert_array_equal(ours[0], theirs[0])
    np.testing.assert_array_equal(ours[1], theirs[1])
    assert len(ours[0]) > 100


@pytest.mark.parametrize("seed", range(6))
def test_an_estimate_is_used_once(seed):
    """Truth at 200 Hz, estimate at 20 Hz with a wide tolerance: several truth poses are nearest to one estimate
    (evo keeps them all); only the nearest of them is paired."""
    rng = np.random.default_rng(seed)
    t_gt = np.arange(0, 5, 0.005)
    t_est = np.sort(rng.uniform(-0.1, 5.1, 80))
    i_gt, i_est = matching_indices(t_gt, t_est, 0.02)
    assert list(zip(i_gt, i_est)) == brute_force(t_gt, t_est, 0.02)
    assert len(np.unique(i_est)) == len(i_est)


def test_associate_returns_equal_length_trajectories_and_refuses_fewer_than_two_pairs():
    poses = np.tile(np.eye(4), (5, 1, 1))
    poses[:, 0, 3] = np.arange(5)
    gt = Trajectory(np.arange(5.0), poses)
    est = Trajectory(np.array([0.004, 2.0, 2.006, 3.5, 4.02]), poses)
    a, b = associate(gt, est, 0.01)
    np.testing.assert_array_equal(a.t_s, [0.0, 2.0])
    np.testing.assert_array_equal(b.t_s, [0.004, 2.0])
    with pytest.raises(HybridVioError, match="only 1 poses of the estimate lie within 0.001 s of a ground-truth pose .2 needed."):
        associate(gt, est, 0.001)
    single = Trajectory(np.array([1.0]), poses[:1])
    assert matching_indices(gt.t_s, single.t_s, 0.5)[1].tolist() == [0]
