"""benchmarks/covariance_analysis.py against closed-form cases."""
from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))

from covariance_analysis import analyse, leave_one_out  # noqa: E402
from hybrid_vio.uncertainty import share_in_95_ellipse  # noqa: E402


def _truth(n, rng):
    gt = np.zeros((n, 6))
    gt[:, 2] = rng.uniform(0.2, 1.5, n)  # forward motion per frame, m
    gt[:, 3:] = rng.normal(0, 0.01, (n, 3))
    return gt


def test_gaussian_errors_with_their_true_variance_are_calibrated():
    rng = np.random.default_rng(0)
    n = 20000
    gt = _truth(n, rng)
    sigma = np.array([0.01, 0.01, 0.1, 1e-3, 2e-3, 1e-3])
    r = analyse(gt + rng.normal(size=(n, 6)) * sigma, np.tile(sigma ** 2, (n, 1)), gt)
    assert abs(r["share_in_95_ellipse"] - 0.95) < 0.01 and abs(r["scale_for_95"] - 1) < 0.05
    np.testing.assert_allclose(r["mean_z2"], 1.0, atol=0.05)
    np.testing.assert_allclose(r["rms_error"], sigma, rtol=0.03)
    assert all(abs(c) < 0.05 for c in r["lag1_autocorr"])
    assert abs(r["forward_fit"]["slope"]) < 0.02


def test_a_constant_forward_prediction_has_slope_minus_one_and_twice_the_sigma_needs_scale_four():
    rng = np.random.default_rng(1)
    n = 5000
    gt = _truth(n, rng)
    pred = gt + rng.normal(size=(n, 6)) * 2e-3
    pred[:, 2] = 0.8  # the same forward motion whatever the speed
    r = analyse(pred, np.full((n, 6), 1e-6), gt)
    assert abs(r["forward_fit"]["slope"] + 1) < 1e-9 and r["forward_fit"]["corr"] < -0.999
    assert abs(r["forward_fit"]["offset_m"] - 0.8) < 1e-9
    # rotation errors of sigma 2e-3 stated as 1e-3: e^2 / var = 4 on average
    np.testing.assert_allclose(r["mean_z2"][3:], 4.0, rtol=0.05)
    missing = pred.copy()
    missing[:10] = np.nan
    assert analyse(missing, np.full((n, 6), 1e-6), gt)["pairs"] == n - 10


def test_leave_one_out_fits_the_scale_on_the_other_sequences():
    """Three sequences of Gaussian errors, raw variance 1: two with variance 1, one with variance 4. Left out, the
    variance-4 one sees the others' scale of about 1 (so far fewer than 95% inside: the share of a chi-square
    variable with 6 dof below 12.59 / 4), and each variance-1 one a pooled scale between 1 and 4."""
    from scipy.stats import chi2
    rng = np.random.default_rng(2)
    z2 = {"a": rng.normal(size=(40000, 6)) ** 2, "b": rng.normal(size=(40000, 6)) ** 2,
          "c": (2 * rng.normal(size=(40000, 6))) ** 2}
    result = leave_one_out(z2, np.ones(6))
    assert result["c"][0] == share_in_95_ellipse(z2["c"], np.ones(6))
    assert abs(result["c"][1] - chi2.cdf(chi2.ppf(0.95, 6) / 4, 6)) < 0.01
    assert abs(result["a"][0] - 0.95) < 0.005 and result["a"][1] > 0.97


def test_turns_with_twice_the_forward_error_show_in_their_bin_only():
    rng = np.random.default_rng(3)
    n = 30000
    gt = _truth(n, rng)
    gt[:, 4] = rng.choice([0.001, 0.01, 0.05], n)  # straight, bend, turn (rad per frame about the vertical axis)
    sigma = np.array([0.01, 0.01, 0.1, 1e-3, 2e-3, 1e-3])
    err = rng.normal(size=(n, 6)) * sigma
    turn = gt[:, 4] > 0.02
    err[turn, 2] *= 2.0  # the forward error doubles in turns; the stated sigma does not
    bins = analyse(gt + err, np.tile(sigma ** 2, (n, 1)), gt)["by_turn"]
    assert [b["to_rad"] for b in bins] == [0.005, 0.02, np.inf]
    assert sum(b["pairs"] for b in bins) == n
    for b, z2 in zip(bins, (1.0, 1.0, 4.0)):
        assert abs(b["mean_z2_tz"] - z2) < 0.06 * z2
    assert abs(bins[0]["share_in_95_ellipse"] - 0.95) < 0.01 and bins[2]["share_in_95_ellipse"] < 0.85


def test_leave_one_out_by_trajectory_reports_each_trajectory_over_all_its_worlds():
    """07 in two worlds with error variance 9, the blocks of 00 with variance 1 (raw variance 1). 07 left out whole
    gets the scale of 00 alone (about 1): 1/9 of the 95% ellipse's chi-square threshold. With the checkpoint's scale
    9, 07 is calibrated (95% inside) and 00 has nearly everything inside."""
    from scipy.stats import chi2
    from hybrid_vio.training import trajectory_of_set
    rng = np.random.default_rng(5)
    z2 = {"07": (3 * rng.normal(size=(40000, 6))) ** 2, "07_w1": (3 * rng.normal(size=(40000, 6))) ** 2,
          "blocks of 00": rng.normal(size=(40000, 6)) ** 2}
    result = leave_one_out(z2, np.full(6, 9.0), "pooled", trajectory_of_set)
    assert set(result) == {"07", "00"}
    assert abs(result["07"][0] - 0.95) < 0.005 and result["00"][0] > 0.999
    assert abs(result["07"][1] - chi2.cdf(chi2.ppf(0.95, 6) / 9, 6)) < 0.01


def test_held_out_blocks_cut_only_the_training_trajectories(tmp_path):
    """A config that trains on 00 and holds out every second 5-frame block: 00 and its world 00_w1 keep only pairs
    5-9 and 15-19 (the middle block of each period of two), 07 stays whole; a config holding out nothing is an
    error that names it."""
    from types import SimpleNamespace

    import pytest
    from covariance_analysis import _held_out_blocks
    from hybrid_vio.errors import HybridVioError
    from test_block_holdout import _arrays
    rng = np.random.default_rng(8)
    def loaded(name, n=21):
        return SimpleNamespace(name=name), _arrays(name, n, rng)
    cfg = tmp_path / "train.yaml"
    cfg.write_text("model_config: tiny.yaml\ntrain_seqs: ['00', '00_w1']\nval_seqs: ['07']\n"
                   "calibration_holdout_share: 0.5\nholdout_block_frames: 5\n")
    cut = _held_out_blocks(str(cfg), [loaded("00"), loaded("00_w1"), loaded("07")])
    for _, arrays in cut[:2]:
        assert np.flatnonzero(arrays.pair_ok).tolist() == list(range(5, 10)) + list(range(15, 20))
    assert cut[2][1].pair_ok.all()
    with pytest.raises(HybridVioError, match="00 has no held-out pair"):  # 4 pairs: all in the first block
        _held_out_blocks(str(cfg), [loaded("00", n=5)])
    cfg.write_text("model_config: tiny.yaml\ntrain_seqs: ['00']\nval_seqs: ['07']\n")
    with pytest.raises(HybridVioError, match="holds out no blocks"):
        _held_out_blocks(str(cfg), [loaded("00")])


def test_a_refit_on_the_feature_that_sets_the_variance_carries_over_and_a_scale_does_not():
    """Three trajectories whose error variance is exp(phi) per pair, phi drawn around a different level in each
    (-1, 0, +1). The log-linear fit recovers exp(phi); left out in turn, each trajectory has 95% of its errors inside
    with the refit (pooled level), while one scale fitted on the other two misses the outer trajectories."""
    from variance_refit import fit_log_linear, refit_left_out
    rng = np.random.default_rng(6)
    sets = {}
    for name, level in (("a", -1.0), ("b", 0.0), ("blocks of c", 1.0)):
        phi = rng.normal(level, 0.5, (30000, 1))
        sets[name] = (rng.normal(size=(30000, 6)) ** 2 * np.exp(phi), phi)
    z2 = np.concatenate([z for z, _ in sets.values()])
    phi = np.concatenate([p for _, p in sets.values()])
    np.testing.assert_allclose(fit_log_linear(z2, phi, ridge=0.0)(np.array([[0.0], [1.0]])),
                               np.exp([[0.0] * 6, [1.0] * 6]), rtol=0.03)
    refit = refit_left_out(sets, "pooled")
    assert set(refit) == {"a", "b", "c"} and all(abs(s - 0.95) < 0.01 for s in refit.values())
    scale_only = refit_left_out({name: (z, np.zeros((len(z), 0))) for name, (z, _) in sets.items()}, "pooled")
    assert scale_only["a"] > 0.99 and scale_only["c"] < 0.8


def test_whitening_gives_unit_variance_components_and_leaves_out_dead_units():
    from variance_refit import whitening
    rng = np.random.default_rng(7)
    hidden = np.hstack([rng.normal(size=(5000, 3)) * [1.0, 5.0, 0.2], np.zeros((5000, 2))])  # two units never fire
    reduced = whitening(hidden, components=16)(hidden)
    assert reduced.shape == (5000, 3)
    np.testing.assert_allclose(np.cov(reduced.T, bias=True), np.eye(3), atol=1e-9)
