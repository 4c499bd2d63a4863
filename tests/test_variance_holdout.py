"""train_data.VarianceHoldout: which blocks of a training sequence train only the covariance head."""
from __future__ import annotations

import numpy as np
import pytest

from hybrid_vio.train_data import VarianceHoldout, WindowDataset, collate_windows
from hybrid_vio.training import TrainConfig
from hybrid_vio.windows import SequenceArrays


def test_every_tenth_block_is_held_out_from_its_middle_one():
    held = VarianceHoldout(0.1, 200).pair_blocks(4100)
    # period 10, the middle block of each period: blocks 5 and 15 (pairs 1000-1199 and 3000-3199)
    expected = np.zeros(4100, bool)
    expected[1000:1200] = expected[3000:3200] = True
    assert np.array_equal(held, expected)
    assert not VarianceHoldout(0.0).pair_blocks(4100).any()
    assert np.flatnonzero(VarianceHoldout(0.5, 3).pair_blocks(12)).tolist() == [3, 4, 5, 9, 10, 11]


def test_windows_across_a_block_edge_are_dropped():
    seq_len, n_pairs = 10, 2100
    starts = np.arange(n_pairs - seq_len + 1)
    kept, flags = VarianceHoldout(0.1, 200).split(starts, n_pairs, seq_len)
    # pairs 1000-1199 held out: windows starting 1000..1190 lie inside, 991..999 and 1191..1199 straddle an edge
    assert np.array_equal(kept[flags], np.arange(1000, 1191))
    assert set(starts) - set(kept) == set(range(991, 1000)) | set(range(1191, 1200))
    assert not flags[kept < 991].any() and not flags[kept > 1199].any()


def _arrays(name, n, rng):
    return SequenceArrays(name, rng.integers(0, 255, (n, 4, 6), dtype=np.uint8), np.ones(n, bool),
                          rng.normal(size=(n - 1, 3, 6)).astype(np.float32), np.ones(n - 1, bool),
                          rng.normal(size=(n - 1, 6)).astype(np.float32))


def test_two_worlds_of_a_trajectory_hold_out_the_same_frames_and_batches_carry_the_flag():
    rng = np.random.default_rng(0)
    ds = WindowDataset([_arrays("00", 61, rng), _arrays("00_w1", 61, rng)], seq_len=4, stride=1,
                       holdout=VarianceHoldout(0.5, 10))
    starts = {name: [(s, f) for (i, s), f in zip(ds.index, ds.variance_only) if i == k]
              for k, name in enumerate(("00", "00_w1"))}
    assert starts["00"] == starts["00_w1"]
    held = [s for s, f in starts["00"] if f]
    assert held == [10, 11, 12, 13, 14, 15, 16, 30, 31, 32, 33, 34, 35, 36, 50, 51, 52, 53, 54, 55, 56]
    batch = collate_windows([ds[(0, j)] for j in range(len(ds))])
    assert batch.variance_only.dtype.is_floating_point is False
    assert batch.variance_only.tolist() == ds.variance_only


def test_holdout_share_is_checked():
    with pytest.raises(ValueError, match="variance_holdout_share"):
        TrainConfig(model_config="m.yaml", train_seqs=("00",), variance_holdout_share=0.6)
    with pytest.raises(ValueError, match="variance_holdout_block_frames"):
        TrainConfig(model_config="m.yaml", train_seqs=("00",), variance_holdout_block_frames=0)
