"""benchmarks/fusion_models.py: which rows of a fit's table it evaluates, and its step error by turn."""
from __future__ import annotations

import sys
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from hybrid_vio.errors import HybridVioError
from hybrid_vio.trajectory import Trajectory
from test_metrics import turning_drive

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))

from fusion_models import TURN_BINS_RAD, named_rows, step_error_by_turn, summary_rows  # noqa: E402


def _row(name, score, robust=True):
    return {"name": name, "score": score, "robust": robust}


def test_summary_keeps_the_chosen_the_baselines_and_each_familys_best_and_best_robust():
    table = [_row("grid t10 r100", 1.0), _row("correlated L50 t1 r10", 0.9, robust=False),
             _row("correlated L20 t3 r10", 1.2), _row("grid t1 r1", 1.5), _row("per_frame", 3.0),
             _row("autocorrelation", 2.0)]
    names = [r["name"] for r in summary_rows(table)]
    assert names == ["grid t10 r100", "per_frame", "autocorrelation", "correlated L50 t1 r10",
                     "correlated L20 t3 r10"]


def test_summary_of_a_table_without_correlated_models():
    """The decades grid (the KITTI train config's fusion fit) holds no correlated models."""
    table = [_row("grid txy1 tz100 r10", 0.8), _row("grid t10 r10", 1.0), _row("per_frame", 3.0),
             _row("autocorrelation", 2.0)]
    assert [r["name"] for r in summary_rows(table)] == ["grid txy1 tz100 r10", "per_frame", "autocorrelation"]


def test_step_error_by_turn_bins_closed_form():
    # frames 1 s apart, a 3 s window: pair k spans frames k - 1 ... k + 2. Turning 0.04 rad per frame from frame 25:
    # pairs 0-23 see no turn, 24 and 25 0.04 and 0.08 rad, 26-47 0.12 rad, the last (cut at the end) 0.08 rad
    gt = turning_drive(np.where(np.arange(49) >= 25, 0.04, 0.0))
    P = gt.poses.copy()
    P[1::2, 0, 3] += 0.1  # every frame-to-frame motion 0.1 m off: 10% of the 1 m steps, in every bin
    seq = SimpleNamespace(gt=gt, cam_t_s=gt.t_s)
    bins = step_error_by_turn(seq, Trajectory(gt.t_s, P), window_s=3.0)
    assert [(b["lo_rad"], b["hi_rad"]) for b in bins] == list(zip(TURN_BINS_RAD[:-1], TURN_BINS_RAD[1:]))
    assert [b["pairs"] for b in bins] == [24, 0, 3, 22]
    for b in (bins[0], bins[2], bins[3]):
        assert b["step_error_pct"] == pytest.approx(10.0)
        assert b["rms_step_error_m"] == pytest.approx(0.1) and b["mean_step_m"] == pytest.approx(1.0)
    assert np.isnan(bins[1]["step_error_pct"]) and np.isnan(bins[1]["rms_step_error_m"])


def test_named_rows_in_the_order_given_and_an_unknown_name_is_an_error():
    table = [_row("grid t10 r100", 1.0), _row("per_frame", 3.0), _row("grid txy1 tz1000 r1000", 2.0)]
    assert [r["name"] for r in named_rows(table, ["grid txy1 tz1000 r1000", "per_frame"])] == [
        "grid txy1 tz1000 r1000", "per_frame"]
    with pytest.raises(HybridVioError, match="no model 'grid t3 r3' in the checkpoint's fusion_fit table"):
        named_rows(table, ["per_frame", "grid t3 r3"])


def test_correlated_scales_pairs_each_inflated_model_with_offset_models_of_the_same_scales(monkeypatch):
    """benchmarks/correlated_scales.py: per scale triple the inflated model of the fit's grid, then one correlated
    model per lag count with the same per-component scale, the share and rho of the fit's own offset-process fit
    and rho per the data's frame interval."""
    import hybrid_vio.fusion_fit as ff
    from correlated_scales import models_at
    z = np.random.default_rng(3).normal(size=(600, 6)).cumsum(axis=0) * 0.05
    monkeypatch.setattr(ff, "normalised_errors", lambda cached: [z])
    cached = [SimpleNamespace(seq=SimpleNamespace(cam_t_s=np.arange(0, 60, 0.1)))]
    models = models_at(cached, [(10.0, 100.0, 1000.0)], [20, 50])
    assert [m.name for m in models] == ["grid txy10 tz100 r1000", "correlated L20 txy10 tz100 r1000",
                                        "correlated L50 txy10 tz100 r1000"]
    acf = ff.autocorrelation([z], 50)
    for model, lag in zip(models[1:], (20, 50)):
        assert model.kind == "correlated" and model.scale == models[0].scale
        share, rho = ff.fit_offset_process(acf[:lag])
        np.testing.assert_allclose(model.correlated_share, share)
        np.testing.assert_allclose(model.rho, rho)
        assert model.rho_dt_s == pytest.approx(0.1)


def test_correlated_scales_share_factor_and_offset_components_move_variance_to_the_white_part(monkeypatch):
    """--share-factor F scales the fitted share, --offset-on keeps it on the named components (0 elsewhere, so
    their whole variance is white): the white variance (1 - share) var scale grows by what the offset loses."""
    import hybrid_vio.fusion_fit as ff
    from correlated_scales import models_at
    z = np.random.default_rng(4).normal(size=(600, 6)).cumsum(axis=0) * 0.05
    monkeypatch.setattr(ff, "normalised_errors", lambda cached: [z])
    cached = [SimpleNamespace(seq=SimpleNamespace(cam_t_s=np.arange(0, 60, 0.1)))]
    models = models_at(cached, [(10.0, 100.0, 1000.0)], [50], [1.0, 0.25], ["t_z", "r_x"])
    assert [m.name for m in models] == ["grid txy10 tz100 r1000", "correlated L50 txy10 tz100 r1000 on t_z,r_x",
                                        "correlated L50 txy10 tz100 r1000 x0.25 on t_z,r_x"]
    share, rho = ff.fit_offset_process(ff.autocorrelation([z], 50))
    assert share[2] > 0.1 and share[3] > 0.1  # the random walks' offsets are large: the factor is visible
    expected = np.array([0, 0, share[2], share[3], 0, 0])
    np.testing.assert_allclose(models[1].correlated_share, expected)
    np.testing.assert_allclose(models[2].correlated_share, 0.25 * expected)
    np.testing.assert_allclose(models[2].rho, rho)  # the correlation stays the fit's
    var = np.full(6, 0.01)
    white = np.diag(models[2].relative_pose(0.1, np.zeros(6), var).cov)  # tangent [rot, trans]
    pose6_white = np.concatenate([white[3:], white[:3]])
    np.testing.assert_allclose(pose6_white, var * np.array(models[2].scale) * (1 - np.maximum(0.25 * expected, 1e-4)))
