"""The fusion noise model (hybrid_vio.fusion_noise) and its fit on validation sequences (hybrid_vio.fusion_fit):
the factors each model makes, the statistics the fit rests on (against closed forms), that fitting reads validation
sequences only, that an old checkpoint still loads and runs, and that the fit is reproducible."""
from __future__ import annotations

import json
import logging

import numpy as np
import pytest

from hybrid_vio.cli import main
from hybrid_vio.config import from_dict
from hybrid_vio.conventions import pose6_cov_to_tangent_cov, pose6_to_matrix
from hybrid_vio.errors import HybridVioError
from hybrid_vio.fusion_fit import (CachedSequence, Grid, autocorrelation, candidate_models, fit, fit_checkpoint,
                                   fit_offset_process, grid_model, sequence_fingerprint)
from hybrid_vio.fusion_noise import PER_FRAME, FusionNoiseModel
from hybrid_vio.synthetic.config import SyntheticDatasetConfig
from hybrid_vio.synthetic.generate import generate_dataset

POSE6 = np.array([0.02, -0.01, 1.1, 0.002, 0.03, -0.001])
VAR = np.array([1e-4, 2e-4, 4e-3, 1e-6, 4e-6, 2e-6])
SMALL_GRID = Grid(trans_scales=(1.0, 30.0), along_axis_scales=None, rot_scales=(1.0, 100.0),
                  correlated_trans_scales=(3.0,), correlated_rot_scales=(10.0,), acf_fit_lags=(20,))


# ---------------------------------------------------------------- the models' factors
def test_per_frame_and_inflated_factors():
    m = PER_FRAME.relative_pose(1.5, POSE6, VAR)
    assert m.t_i_s == 1.5 and m.offset is None
    np.testing.assert_allclose(m.T_ci_cj, pose6_to_matrix(POSE6))
    np.testing.assert_allclose(m.cov, pose6_cov_to_tangent_cov(POSE6, np.diag(VAR)))
    scale = np.array([10.0, 10.0, 10.0, 100.0, 100.0, 100.0])
    inflated = FusionNoiseModel("inflated", scale=tuple(scale)).relative_pose(1.5, POSE6, VAR)
    np.testing.assert_allclose(inflated.cov, pose6_cov_to_tangent_cov(POSE6, np.diag(VAR * scale)))



def test_grid_model_scales_the_translation_along_the_optical_axis_on_its_own():
    """Without rotation the factor's translation block (GTSAM tangent [rot, trans], camera i frame) is the scaled
    variance itself: t_x, t_y by `across`, t_z (the optical axis) by `along`."""
    no_rotation = np.array([0.02, -0.01, 1.1, 0.0, 0.0, 0.0])
    m = grid_model(10.0, 300.0, 100.0).relative_pose(0.0, no_rotation, VAR)
    np.testing.assert_allclose(np.diag(m.cov)[3:], [10.0 * VAR[0], 10.0 * VAR[1], 300.0 * VAR[2]], rtol=1e-12)
    np.testing.assert_allclose(m.cov[3:, 3:], np.diag(np.diag(m.cov)[3:]), atol=1e-15)
    assert grid_model(10.0, 300.0, 100.0).name == "grid txy10 tz300 r100"
    assert grid_model(30.0, 30.0, 1.0) == FusionNoiseModel("inflated", scale=(30.0,) * 3 + (1.0,) * 3,
                                                           label="grid t30 r1")


def test_the_grid_crosses_across_and_along_axis_scales_unless_tied(monkeypatch):
    import hybrid_vio.fusion_fit as ff
    monkeypatch.setattr(ff, "normalised_errors", lambda cached: [np.random.default_rng(0).normal(size=(50, 6))])
    grid = Grid(trans_scales=(1.0, 30.0), along_axis_scales=(1.0, 300.0), rot_scales=(100.0,), acf_fit_lags=(20,))
    names = [m.name for m in candidate_models([], grid) if m.name.startswith("grid")]
    assert names == ["grid t1 r100", "grid txy1 tz300 r100", "grid txy30 tz1 r100", "grid txy30 tz300 r100"]
    tied = Grid(trans_scales=(1.0, 30.0), along_axis_scales=None, rot_scales=(100.0,), acf_fit_lags=(20,))
    assert [m.name for m in candidate_models([], tied) if m.name.startswith("grid")] == ["grid t1 r100",
                                                                                         "grid t30 r100"]


def test_the_decades_grid_keeps_the_full_span_without_correlated_models(monkeypatch):
    """The named grids: "decades" is the full grid's span at a decade per step (4 x 4 x 4 crossed scales, the
    baseline and the autocorrelation inflation: 66 candidates), and the names match train's and fit-fusion's."""
    import hybrid_vio.fusion_fit as ff
    from hybrid_vio.commands.fit_fusion import register
    from hybrid_vio.training import FUSION_GRIDS
    monkeypatch.setattr(ff, "normalised_errors", lambda cached: [np.random.default_rng(0).normal(size=(50, 6))])
    models = candidate_models([], ff.GRIDS["decades"])
    assert len(models) == 66 and not any(m.name.startswith("correlated") for m in models)
    scales = {m.scale for m in models if m.name.startswith("grid")}
    assert (1.0, 1.0, 1000.0, 10.0, 10.0, 10.0) in scales and (1000.0,) * 6 in scales
    assert max(max(s) for s in scales) == max(ff.TRANS_SCALES[-1], ff.ROT_SCALES[-1])
    assert len(candidate_models([], ff.GRIDS["full"])) == 222
    only = candidate_models([], ff.GRIDS["correlated"])
    full_correlated = [m for m in candidate_models([], ff.GRIDS["full"]) if m.kind == "correlated"]
    assert [m.name for m in only] == ["per_frame", "autocorrelation"] + [m.name for m in full_correlated]
    import argparse
    sub = argparse.ArgumentParser().add_subparsers()
    register(sub)
    grid_arg = next(a for a in sub.choices["fit-fusion"]._actions if a.dest == "grid")
    assert tuple(ff.GRIDS) == tuple(grid_arg.choices) == FUSION_GRIDS + ("correlated",)  # not a grid train ships


def test_correlated_factor_splits_the_scaled_variance_and_carries_the_offset_in_units_of_its_sigma():
    """White part + offset = the scaled variance; the offset state's component k (whose rho is rho[k]) is the pose
    6-vector's component k in units of its offset sigma: scale[:, k] is the GTSAM tangent of moving that component
    of the pose by one sigma (gtsam's Logmap, by finite differences), and a pair with 100x the variance carries the
    same unitless state at 10x the offset."""
    import gtsam
    share = (0.9, 0.8, 0.7, 0.6, 0.5, 0.4)
    rho = (0.91, 0.92, 0.93, 0.94, 0.95, 0.96)
    model = FusionNoiseModel("correlated", scale=(2.0,) * 6, correlated_share=share, rho=rho, rho_dt_s=0.05)
    m = model.relative_pose(0.0, POSE6, VAR)
    np.testing.assert_allclose(m.marginal_cov, pose6_cov_to_tangent_cov(POSE6, np.diag(2 * VAR)), rtol=1e-12)
    B = m.offset.scale
    np.testing.assert_allclose(B @ B.T, pose6_cov_to_tangent_cov(POSE6, np.diag(2 * VAR * np.array(share))))
    sigma = np.sqrt(2 * VAR * np.array(share))
    T_inv = gtsam.Pose3(pose6_to_matrix(POSE6)).inverse()
    for k in range(6):
        step = np.eye(6)[k] * sigma[k] * 1e-3
        moved = gtsam.Pose3.Logmap(T_inv.compose(gtsam.Pose3(pose6_to_matrix(POSE6 + step))))
        np.testing.assert_allclose(moved * 1e3, B[:, k], rtol=1e-3, atol=1e-12)
    np.testing.assert_allclose(m.offset.rho, rho)
    assert m.offset.rho_dt_s == 0.05
    np.testing.assert_allclose(model.relative_pose(0.0, POSE6, 100 * VAR).offset.scale, 10 * B, rtol=1e-12)
    np.testing.assert_allclose(model.marginal_variance(VAR), 2 * VAR)


def test_a_correlated_model_stored_before_rho_dt_s_reads_as_10_hz():
    stored = FusionNoiseModel("correlated", correlated_share=(0.5,) * 6, rho=(0.9,) * 6).to_dict()
    del stored["rho_dt_s"]
    assert FusionNoiseModel.from_dict(stored).rho_dt_s == 0.1


def test_correlated_candidates_take_rho_per_the_fit_datas_frame_interval(monkeypatch):
    """rho is fitted at a lag of one frame, so a candidate's rho_dt_s is the data's median frame interval (a 20 Hz
    sequence with one dropped frame and a 10 Hz one: more 0.05 s steps than others); without data, the default."""
    from types import SimpleNamespace
    from hybrid_vio.fusion_fit import frame_interval_s
    fast = SimpleNamespace(seq=SimpleNamespace(cam_t_s=np.delete(np.arange(0, 10, 0.05), 7)))
    slow = SimpleNamespace(seq=SimpleNamespace(cam_t_s=np.arange(0, 5, 0.1)))
    assert frame_interval_s([fast, slow]) == pytest.approx(0.05)
    assert frame_interval_s([]) == FusionNoiseModel().rho_dt_s == 0.1
    import hybrid_vio.fusion_fit as ff
    z = np.random.default_rng(0).normal(size=(400, 6)).cumsum(axis=0) * 0.05  # errors that stay correlated
    monkeypatch.setattr(ff, "normalised_errors", lambda cached: [z])
    correlated = [m for m in candidate_models([fast, slow], ff.GRIDS["correlated"]) if m.kind == "correlated"]
    assert correlated and all(m.rho_dt_s == pytest.approx(0.05) for m in correlated)


def test_model_round_trips_and_refuses_bad_values():
    model = FusionNoiseModel("correlated", scale=(3.0,) * 3 + (10.0,) * 3, correlated_share=(0.5,) * 6,
                             rho=(0.9,) * 6, label="correlated t3 r10")
    assert FusionNoiseModel.from_dict(model.to_dict()) == model
    for bad in ({"kind": "magic"}, {"scale": [1.0] * 5}, {"rho": [1.0] * 6}, {"scale": [0.0] * 6},
                {"rho_dt_s": 0.0}, {"colour": "red"}):
        with pytest.raises(HybridVioError, match="fusion_noise"):
            FusionNoiseModel.from_dict(bad)


# ---------------------------------------------------------------- statistics of the fit
def test_autocorrelation_is_the_zero_mean_one_pooled_over_sequences():
    rng = np.random.default_rng(1)
    z = [rng.normal(size=(500, 6)).cumsum(axis=0) * 0.1 + rng.normal(size=(500, 6)) + 0.3, rng.normal(size=(80, 6))]
    acf = autocorrelation(z, max_lag=5)
    x = [zz[:, 2] for zz in z]  # not centred: a sequence's own bias counts as correlated error
    expected = [sum(np.dot(v[:-lag], v[lag:]) for v in x) / sum(np.dot(v, v) for v in x) for lag in range(1, 6)]
    np.testing.assert_allclose(acf[:, 2], expected, rtol=1e-12)


def test_offset_process_fit_recovers_a_known_ar1_plus_white_noise():
    """x_k = c_k + w_k, c_k = rho c_k-1 + u_k with var(c) = a, var(w) = 1 - a: acf(lag) = a rho^lag."""
    rng = np.random.default_rng(2)
    a, rho, n = np.array([0.8, 0.5, 0.9, 0.3, 0.6, 0.7]), np.array([0.95, 0.9, 0.97, 0.8, 0.93, 0.85]), 60000
    c = np.zeros((n, 6))
    u = rng.normal(size=(n, 6)) * np.sqrt(a * (1 - rho ** 2))
    c[0] = rng.normal(size=6) * np.sqrt(a)
    for k in range(1, n):
        c[k] = rho * c[k - 1] + u[k]
    x = c + rng.normal(size=(n, 6)) * np.sqrt(1 - a)
    share, fitted_rho = fit_offset_process(autocorrelation([x]))
    np.testing.assert_allclose(share, a, atol=0.06)
    np.testing.assert_allclose(fitted_rho, rho, atol=0.02)


# ---------------------------------------------------------------- the fit on cached outputs
@pytest.fixture(scope="module")
def folders(tmp_path_factory):
    """A validation folder and a test folder whose sequences have the same names but other content."""
    out = {}
    for name, seed in (("val", 21), ("test", 31)):
        root = tmp_path_factory.mktemp(name)
        ds = from_dict({"sequences": [{"name": "00", "seed": seed, "duration_s": 20.0}]}, SyntheticDatasetConfig)
        generate_dataset(root, ds, progress=False)
        out[name] = root
    return out


def _cached_with_correlated_errors(root, seed=0):
    """A sequence without images and 'network' outputs made from its ground truth: an AR(1) offset (rho 0.95) plus
    white noise on the pose 6-vector, and that total variance as the per-frame variance."""
    from hybrid_vio.conventions import matrix_to_pose6
    from hybrid_vio.datasets.kitti import load_kitti_odometry
    from hybrid_vio.pipeline import default_graph_config, load_graph_config
    seq = load_kitti_odometry(root, "00", with_images=False)
    truth = matrix_to_pose6(seq.gt.relative())
    sigma = np.array([0.02, 0.02, 0.05, 5e-4, 1e-3, 5e-4])
    rng = np.random.default_rng(seed)
    offset = np.zeros_like(truth)
    for k in range(1, len(truth)):
        offset[k] = 0.95 * offset[k - 1] + rng.normal(size=6) * sigma * np.sqrt(0.8 * (1 - 0.95 ** 2))
    noisy = truth + offset + rng.normal(size=truth.shape) * sigma * np.sqrt(0.2)
    return [CachedSequence(seq, load_graph_config(default_graph_config(seq, root)), noisy,
                           np.tile(sigma ** 2, (len(truth), 1)))]


@pytest.mark.slow  # about 20 s of CPU
def test_fit_is_reproducible_and_reports_every_candidate(folders):
    """Same data, same table, also when the candidates are replayed in two processes."""
    cached = _cached_with_correlated_errors(folders["val"])
    best, table = fit(cached, grid=SMALL_GRID)
    best_again, table_again = fit(_cached_with_correlated_errors(folders["val"]), grid=SMALL_GRID, jobs=2)
    assert best == best_again
    assert [(r["name"], r["score"]) for r in table] == [(r["name"], r["score"]) for r in table_again]
    assert {r["name"] for r in table} == {"per_frame", "autocorrelation", "grid t1 r1", "grid t1 r100",
                                          "grid t30 r1", "grid t30 r100", "correlated L20 t3 r10"}
    robust = [r for r in table if r["robust"]]
    assert robust and table[0]["score"] == min(r["score"] for r in robust) and best.name == table[0]["name"]
    assert all(r["robust"] == (r["jitter_t_rel_pct"] <= 2.0 * r["t_rel_pct"]) for r in table)
    assert "graph_relative_in_95_ellipse" in table[0]
    # the fitted offset process resembles the one the errors were made with (rho 0.95, share 0.8; 200 pairs only)
    correlated = next(r for r in table if r["name"].startswith("correlated"))["model"]
    assert np.all((np.array(correlated["rho"]) > 0.75) & (np.array(correlated["rho"]) < 0.995))
    assert np.all((np.array(correlated["correlated_share"]) > 0.4) & (np.array(correlated["correlated_share"]) <= 0.99))


@pytest.mark.slow  # with its folders fixture, about 9 s
def test_the_score_adds_the_fused_step_error_to_the_drift(folders):
    """score = t_rel + r_rel + step error, the step error being evo's 1-frame RPE of the fused online trajectory over
    the mean distance per frame: a model that drifts little but jitters from frame to frame does not win."""
    from evo.core import metrics as evo_metrics
    from evo.core.trajectory import PosePath3D

    from hybrid_vio.fusion_fit import ReplaySource, evaluate_model
    from hybrid_vio.pipeline import run_sequence
    cached = _cached_with_correlated_errors(folders["val"])
    row = evaluate_model(cached, PER_FRAME)
    c = cached[0]
    fused = run_sequence(c.seq, "fused", graph_config=c.graph_config, source=ReplaySource(c.pose6, c.var),
                         fusion_noise=PER_FRAME).trajectory
    rpe = evo_metrics.RPE(evo_metrics.PoseRelation.translation_part, delta=1, delta_unit=evo_metrics.Unit.frames,
                          all_pairs=True)
    rpe.process_data((PosePath3D(poses_se3=list(c.seq.gt.poses)), PosePath3D(poses_se3=list(fused.poses))))
    distance = np.linalg.norm(np.diff(c.seq.gt.positions, axis=0), axis=1).mean()
    expected = 100 * rpe.get_statistic(evo_metrics.StatisticsType.rmse) / distance
    assert row["step_error_pct"] == pytest.approx(expected, rel=1e-9) and row["step_error_pct"] > 0
    assert row["per_seq"]["00"]["step_error_pct"] == pytest.approx(expected, rel=1e-9)
    assert row["score"] == pytest.approx(row["t_rel_pct"] + row["r_rel_deg_per_100m"] + row["step_error_pct"])


@pytest.mark.slow  # the folders fixture
def test_frames_of_a_sequence_are_a_sequence_of_their_own(folders):
    from hybrid_vio.datasets.kitti import load_kitti_odometry
    seq = load_kitti_odometry(folders["val"], "00")
    part = seq.frames(50, 120)
    assert part.name == "00[50:120]" and len(part) == 70
    np.testing.assert_array_equal(part.cam_t_s, seq.cam_t_s[50:120])
    np.testing.assert_array_equal(part.gt.poses, seq.gt.poses[50:120])
    for k in (0, 69):
        np.testing.assert_array_equal(part.images.read(k), seq.images.read(50 + k))
    np.testing.assert_array_equal(part.imu_interval_valid, seq.imu_interval_valid[50:119])
    np.testing.assert_array_equal(part.imu_interval_upsampled, seq.imu_interval_upsampled[50:119])
    inside = (seq.imu.t_s >= seq.cam_t_s[50] - 1.0) & (seq.imu.t_s <= seq.cam_t_s[119] + 1.0)
    np.testing.assert_array_equal(part.imu.t_s, seq.imu.t_s[inside])
    np.testing.assert_array_equal(part.imu.gyro_rad_s, seq.imu.gyro_rad_s[inside])
    for start, stop in ((10, 11), (0, len(seq) + 1), (-1, 5)):
        with pytest.raises(HybridVioError, match="are not two or more"):
            seq.frames(start, stop)


@pytest.mark.slow  # the folders fixture
def test_only_the_scored_pairs_count_after_a_warm_up(folders):
    """Frames before scored_from are replayed, not scored: warm-up measurements 10 sigma off stay out of the share
    inside the ellipse (chi-square, 6 dof), and the devkit errors and the step error (evo's 1-frame RPE) are those
    of the scored frames of the fused trajectory."""
    import dataclasses

    from evo.core import metrics as evo_metrics
    from evo.core.trajectory import PosePath3D
    from scipy.stats import chi2

    from hybrid_vio.fusion_fit import ReplaySource, evaluate_model
    from hybrid_vio.metrics import kitti_relative_errors
    from hybrid_vio.pipeline import run_sequence
    from hybrid_vio.uncertainty import pose6_errors
    c = _cached_with_correlated_errors(folders["val"])[0]
    s0 = 60
    pose6 = c.pose6.copy()
    pose6[:s0] += 10 * np.sqrt(c.var[:s0])
    warm = dataclasses.replace(c, pose6=pose6, scored_from=s0)
    row = evaluate_model([warm], PER_FRAME)
    nees = np.sum(pose6_errors(pose6, c.seq.gt) ** 2 / c.var, axis=1)
    limit = chi2.ppf(0.95, 6)
    assert np.all(nees[:s0] > limit) and np.mean(nees[s0:] <= limit) > 0.8
    assert row["network_errors_in_95_ellipse"] == pytest.approx(np.mean(nees[s0:] <= limit), rel=1e-12)
    fused = run_sequence(c.seq, "fused", graph_config=c.graph_config, source=ReplaySource(pose6, c.var),
                         fusion_noise=PER_FRAME).trajectory
    gt, est = c.seq.gt.subset(slice(s0, None)), fused.subset(slice(s0, None))
    errors = kitti_relative_errors(gt, est, row["segment_lengths_m"])
    assert errors.segments > 0 and row["per_seq"]["00"]["segments"] == errors.segments
    assert row["t_rel_pct"] == pytest.approx(errors.t_rel_pct, rel=1e-9)
    rpe = evo_metrics.RPE(evo_metrics.PoseRelation.translation_part, delta=1, delta_unit=evo_metrics.Unit.frames,
                          all_pairs=True)
    rpe.process_data((PosePath3D(poses_se3=list(gt.poses)), PosePath3D(poses_se3=list(est.poses))))
    distance = np.linalg.norm(np.diff(gt.positions, axis=0), axis=1).mean()
    assert row["step_error_pct"] == pytest.approx(100 * rpe.get_statistic(evo_metrics.StatisticsType.rmse)
                                                  / distance, rel=1e-9)


def test_fit_takes_the_best_robust_candidate_and_the_best_score_when_none_is_robust(monkeypatch, caplog):
    """A candidate whose t_rel under 10 ms stamp jitter exceeds twice its clean t_rel is not chosen, however well
    it scores; when every candidate is fragile the best score wins, with a warning."""
    import hybrid_vio.fusion_fit as fusion_fit
    models = [PER_FRAME.replace(label="per_frame"), FusionNoiseModel("inflated", scale=(30.0,) * 6, label="wide"),
              FusionNoiseModel("correlated", correlated_share=(0.9,) * 6, rho=(0.9,) * 6, label="offsets")]
    scores = {"per_frame": (3.0, 3.1), "wide": (2.0, 2.2), "offsets": (1.0, 9.0)}  # (clean t_rel, jittered t_rel)

    def rows(cached, models, progress, jobs, factor=1.0):
        return [{"name": m.name, "model": m.to_dict(), "score": scores[m.name][0], "t_rel_pct": scores[m.name][0],
                 "jitter_t_rel_pct": factor * scores[m.name][1],
                 "robust": factor * scores[m.name][1] <= 2.0 * scores[m.name][0]} for m in models]
    monkeypatch.setattr(fusion_fit, "candidate_models", lambda cached, grid: models)
    monkeypatch.setattr(fusion_fit, "evaluate_model", lambda cached, model, consistency=False: {})
    monkeypatch.setattr(fusion_fit, "_evaluate_all", rows)
    best, table = fusion_fit.fit([])
    assert best.name == "wide" and [r["name"] for r in table] == ["wide", "per_frame", "offsets"]
    monkeypatch.setattr(fusion_fit, "_evaluate_all", lambda *a: rows(*a, factor=10.0))
    with caplog.at_level(logging.WARNING):
        best, _ = fusion_fit.fit([])
    assert best.name == "offsets" and "fragile" in caplog.text


def test_a_candidate_whose_graph_diverges_ranks_last_and_the_fit_goes_on(monkeypatch, caplog):
    """fit() with one candidate whose replays raise GraphDiverged: its row has no figures (None, so the JSON table
    stays JSON), says why, ranks last and is printed as diverged; the others are scored and chosen as before. When
    every candidate diverges the fit says so in one line."""
    import hybrid_vio.fusion_fit as fusion_fit
    from hybrid_vio.errors import GraphDiverged
    models = [FusionNoiseModel("inflated", scale=(1e-4,) * 6, label="wild"), PER_FRAME.replace(label="per_frame"),
              FusionNoiseModel("inflated", scale=(30.0,) * 6, label="wide")]
    diverging = {"wild"}
    jittered = [object()]  # the jittered validation set (a marker here)
    fragile = False
    monkeypatch.setattr(fusion_fit, "jittered", lambda cached: jittered)

    def evaluate(cached, model, consistency=False):
        if model.name in diverging or (model.name == "wide" and cached is jittered):
            raise GraphDiverged("the graph diverged after a known start, the estimate ran away at frame 7")
        t_rel = {"per_frame": 3.0, "wide": 2.0}[model.name] * (10.0 if cached is jittered and fragile else 1.0)
        return {"name": model.name, "model": model.to_dict(), "t_rel_pct": t_rel, "r_rel_deg_per_100m": 1.0,
                "step_error_pct": 5.0, "score": t_rel + 6.0, "network_errors_in_95_ellipse": 0.95}
    monkeypatch.setattr(fusion_fit, "candidate_models", lambda cached, grid: models)
    monkeypatch.setattr(fusion_fit, "evaluate_model", evaluate)
    with caplog.at_level(logging.WARNING):
        best, table = fusion_fit.fit([])
    # wide diverges with the stamps jittered only: it keeps its figures, but is not robust
    assert best.name == "per_frame" and [r["name"] for r in table] == ["per_frame", "wide", "wild"]
    assert table[1]["score"] == 8.0 and not table[1]["robust"] and "frame 7" in table[1]["jitter_diverged"]
    wild = table[-1]
    assert wild["score"] is None and not wild["robust"] and "ran away at frame 7" in wild["diverged"]
    assert "fusion model wild: the graph diverged" in caplog.text and "fragile" not in caplog.text
    json.dumps(table, allow_nan=False)
    lines = fusion_fit.format_table(table).splitlines()
    assert lines[3].split()[:2] == ["wild", "diverged:"] and "diverged !" in lines[2]
    fragile = True  # no candidate is robust now: the best score among them, but one that diverged jittered is last
    best, table = fusion_fit.fit([])
    assert best.name == "per_frame" and [r["name"] for r in table] == ["per_frame", "wide", "wild"]
    diverging.update({"per_frame", "wide"})
    with pytest.raises(HybridVioError, match="diverged with every one of the 3 fusion model candidates"):
        fusion_fit.fit([])


# ---------------------------------------------------------------- validation only, old checkpoints
@pytest.fixture(scope="module")
def checkpoint(folders, tmp_path_factory):
    """A tiny network trained on the validation folder's sequence (what it learns does not matter here)."""
    from test_training import TINY_MODEL
    from hybrid_vio.training import train
    work = tmp_path_factory.mktemp("tiny_fit")
    (work / "tiny.yaml").write_text(TINY_MODEL)
    (work / "train.yaml").write_text("model_config: tiny.yaml\ntrain_seqs: ['00']\nval_seqs: ['00']\nepochs: 1\n"
                                     "batch_size: 8\nmax_steps_per_epoch: 2\n")
    train(work / "train.yaml", folders["test"], work / "run", show_progress=False, val_data=folders["val"])
    return work / "run" / "checkpoints" / "best.pt"


@pytest.mark.slow  # the folders fixture
def test_training_records_its_validation_sequences_and_fitting_refuses_a_test_folder(folders, checkpoint, capsys):
    from hybrid_vio.checkpoint import load_checkpoint
    record = load_checkpoint(checkpoint)["validation"]
    assert record["sequences"] == {"00": sequence_fingerprint(folders["val"], "00")}
    code = main(["fit-fusion", "--checkpoint", str(checkpoint), "--val-data", str(folders["test"]),
                 "--no-progress"])
    err = capsys.readouterr().err.strip()
    assert code == 2 and len(err.splitlines()) == 1
    assert "not one of this checkpoint's validation sequences" in err
    code = main(["fit-fusion", "--checkpoint", str(checkpoint), "--val-data", str(folders["val"]), "--train-data",
                 str(folders["test"]), "--no-progress"])
    err = capsys.readouterr().err.strip()
    assert code == 2 and len(err.splitlines()) == 1 and "go with --held-out-blocks" in err
    code = main(["fit-fusion", "--checkpoint", str(checkpoint), "--val-data", str(folders["val"]),
                 "--held-out-blocks", "--no-progress"])
    err = capsys.readouterr().err.strip()
    assert code == 2 and len(err.splitlines()) == 1 and "records no calibration hold-out" in err
    folder = folders["val"]  # an --out that is a folder: refused before the fit, not after it
    code = main(["fit-fusion", "--checkpoint", str(checkpoint), "--val-data", str(folder), "--out", str(folder),
                 "--no-progress"])
    err = capsys.readouterr().err.strip()
    assert code == 2 and len(err.splitlines()) == 1 and f"{folder}: --out must name a file" in err
    code = main(["fit-fusion", "--checkpoint", str(checkpoint), "--val-data", str(folder), "--grid", "correlated",
                 "--no-progress"])  # the study grid's pick must not replace the checkpoint's model in place
    err = capsys.readouterr().err.strip()
    assert code == 2 and len(err.splitlines()) == 1 and "name the copy to write with --out" in err


@pytest.mark.slow  # about 15 s of CPU
def test_fit_checkpoint_stores_the_model_that_run_then_uses(folders, checkpoint, tmp_path, monkeypatch):
    from hybrid_vio import fusion_fit
    from hybrid_vio.checkpoint import load_checkpoint, load_network
    out = tmp_path / "fitted.pt"
    best, table = fit_checkpoint(checkpoint, folders["val"], out=out, grid=SMALL_GRID)
    stored = load_checkpoint(out)
    assert FusionNoiseModel.from_dict(stored["fusion_noise"]) == best
    assert [r["name"] for r in stored["fusion_fit"]["table"]] == [r["name"] for r in table]
    assert load_network(out).fusion_noise == best
    run_dir = tmp_path / "run"  # run says which model it fused with
    assert main(["run", "--data", str(folders["val"]), "--seq", "00", "--checkpoint", str(out), "--mode", "fused",
                 "--out", str(run_dir), "--no-progress"]) == 0
    assert json.loads((run_dir / "summary.json").read_text())["fusion_noise"]["label"] == best.name
    monkeypatch.setattr(fusion_fit, "sequence_fingerprint", lambda data, name: "another sequence")
    with pytest.raises(HybridVioError, match="validation sequences"):
        fit_checkpoint(out, folders["val"], grid=SMALL_GRID)


@pytest.mark.slow  # about 4 s
def test_checkpoint_without_fusion_model_loads_with_a_warning_and_runs_per_frame(folders, checkpoint, caplog):
    from hybrid_vio.datasets.kitti import load_kitti_odometry
    from hybrid_vio.pipeline import run_sequence
    from hybrid_vio.checkpoint import load_network
    with caplog.at_level(logging.WARNING):
        net = load_network(checkpoint)
    assert net.fusion_noise == PER_FRAME
    assert any("no fusion noise model" in r.getMessage() for r in caplog.records)
    seq = load_kitti_odometry(folders["val"], "00")
    result = run_sequence(seq, "fused", model=net)
    explicit = run_sequence(seq, "fused", model=net, fusion_noise=PER_FRAME)
    np.testing.assert_array_equal(result.trajectory.poses, explicit.trajectory.poses)
    assert result.stats["accepted"] > 0
