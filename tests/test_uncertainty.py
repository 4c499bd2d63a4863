"""hybrid_vio.uncertainty.share_interval against closed forms: the binomial interval of independent pairs, and the
wider one of errors that come in stretches."""
from __future__ import annotations

import math

import numpy as np
import pytest

from hybrid_vio.uncertainty import share_interval


def test_independent_pairs_give_the_binomial_interval():
    rng = np.random.default_rng(1)
    n, p = 20000, 0.95
    inside = rng.random(n) < p
    lo, hi = share_interval(inside, block=1)
    half = 1.959964 * math.sqrt(p * (1 - p) / n)  # normal approximation, fine at n p (1 - p) = 950
    assert abs((hi - lo) / 2 - half) < 0.1 * half
    assert lo < inside.mean() < hi


def test_errors_in_stretches_widen_the_interval_by_the_root_of_the_stretch_length():
    rng = np.random.default_rng(2)
    stretch, n_stretches = 100, 400
    inside = np.repeat(rng.random(n_stretches) < 0.95, stretch)  # every pair of a stretch alike
    lo1, hi1 = share_interval(inside, block=1)
    lo, hi = share_interval(inside, block=stretch)
    # a block of a whole stretch counts it once: the interval of 400 independent trials, sqrt(100) = 10x wider
    p = inside.mean()
    half = 1.959964 * math.sqrt(p * (1 - p) / n_stretches)
    assert abs((hi - lo) / 2 - half) < 0.2 * half
    assert 6 < (hi - lo) / (hi1 - lo1) < 14


def test_all_inside_gives_a_point_and_the_seed_fixes_the_interval():
    assert share_interval(np.ones(500, bool)) == (1.0, 1.0)
    inside = np.random.default_rng(3).random(1200) < 0.9
    assert share_interval(inside) == share_interval(inside)
    assert share_interval(inside, seed=1) != share_interval(inside, seed=2)


def test_a_block_longer_than_the_series_is_the_series_itself():
    inside = np.array([True, False, True, True])
    assert share_interval(inside, block=10) == (0.75, 0.75)
    with pytest.raises(ValueError):
        share_interval(np.array([], bool))
