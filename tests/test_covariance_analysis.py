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
