"""train_data.BlockHoldout: which blocks of a training sequence train only the covariance head (variance hold-out),
or nothing and calibrate the variance scale (calibration hold-out)."""
from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch

from hybrid_vio.checkpoint import load_checkpoint, load_network
from hybrid_vio.synthetic.generate import trajectory_name, world_name
from hybrid_vio.train_data import BlockHoldout, WindowDataset, collate_windows
from hybrid_vio.training import (TrainConfig, config_calibration_sets, fit_variance_scale, leave_one_set_out,
                                 load_sequences, normalised_errors, scale_from_normalised_errors, train,
                                 trajectory_of_set)
from hybrid_vio.uncertainty import share_in_95_ellipse
from hybrid_vio.windows import SequenceArrays
from network.loss import vio_loss


def test_every_tenth_block_is_held_out_from_its_middle_one():
    held = BlockHoldout(0.1, 200).pair_blocks(4100)
    # period 10, the middle block of each period: blocks 5 and 15 (pairs 1000-1199 and 3000-3199)
    expected = np.zeros(4100, bool)
    expected[1000:1200] = expected[3000:3200] = True
    assert np.array_equal(held, expected)
    assert not BlockHoldout(0.0).pair_blocks(4100).any()
    assert np.flatnonzero(BlockHoldout(0.5, 3).pair_blocks(12)).tolist() == [3, 4, 5, 9, 10, 11]


def test_windows_across_a_block_edge_are_dropped():
    seq_len, n_pairs = 10, 2100
    starts = np.arange(n_pairs - seq_len + 1)
    kept, flags = BlockHoldout(0.1, 200).split(starts, n_pairs, seq_len)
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
                       holdout=BlockHoldout(0.5, 10))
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
    with pytest.raises(ValueError, match="calibration_holdout_share"):
        TrainConfig(model_config="m.yaml", train_seqs=("00",), calibration_holdout_share=-0.1)
    with pytest.raises(ValueError, match="holdout_block_frames"):
        TrainConfig(model_config="m.yaml", train_seqs=("00",), holdout_block_frames=0)
    with pytest.raises(ValueError, match="cannot both be > 0"):
        TrainConfig(model_config="m.yaml", train_seqs=("00",), variance_holdout_share=0.1,
                    calibration_holdout_share=0.1)


def test_a_calibration_holdout_leaves_out_every_window_that_touches_a_block():
    rng = np.random.default_rng(1)
    ds = WindowDataset([_arrays("00", 61, rng)], seq_len=4, stride=1, excluded=BlockHoldout(0.5, 10))
    # pairs 10-19, 30-39, 50-59 held out; a window k covers pairs k .. k+3
    expected = [k for k in range(57) if not any(10 <= p < 20 or 30 <= p < 40 or 50 <= p < 60
                                                for p in range(k, k + 4))]
    assert [s for _, s in ds.index] == expected and not any(ds.variance_only)


def test_blocks_only_streams_just_the_held_out_pairs():
    arrays = _arrays("00", 61, np.random.default_rng(2))
    arrays.pair_ok[12] = False
    blocks = BlockHoldout(0.5, 10).blocks_only(arrays)
    assert np.flatnonzero(blocks.pair_ok).tolist() == [10, 11] + list(range(13, 20)) + list(range(30, 40)) + \
        list(range(50, 60))
    assert arrays.pair_ok.sum() == 59 and blocks.images is arrays.images


def test_trajectory_name_inverts_world_name():
    for seq in ("00", "07", "seq_a", "a_wb"):
        for world in (0, 1, 5, 12):
            assert trajectory_name(world_name(seq, world)) == seq
    assert trajectory_name("_w1") == "_w1" and trajectory_name("x_w") == "x_w"


def test_trajectory_of_set_names_the_real_trajectory_of_worlds_and_blocks():
    assert [trajectory_of_set(name) for name in ("07", "07_w3", "blocks of 02", "blocks of seq_a")] == \
        ["07", "07", "02", "seq_a"]


def test_a_trajectory_left_out_takes_all_its_worlds_with_it():
    """07 in two worlds with errors of variance 4, the blocks of 00 with variance 1 (raw variance 1 everywhere).
    By trajectory, 07 is left out whole: the scale comes from the blocks of 00 (about 1), so the share inside is that
    of a chi-square variable (6 dof) below 12.59 / 4. Set by set, 07's twin world stays in and lifts the scale."""
    from scipy.stats import chi2
    rng = np.random.default_rng(4)
    z2 = {"07": (2 * rng.normal(size=(40000, 6))) ** 2, "07_w1": (2 * rng.normal(size=(40000, 6))) ** 2,
          "blocks of 00": rng.normal(size=(40000, 6)) ** 2}
    by_trajectory = leave_one_set_out(z2, "pooled", trajectory_of_set)
    assert set(by_trajectory) == {"07", "00"}
    assert abs(by_trajectory["07"] - chi2.cdf(chi2.ppf(0.95, 6) / 4, 6)) < 0.01
    pooled_07 = share_in_95_ellipse(np.concatenate([z2["07"], z2["07_w1"]]),
                                    scale_from_normalised_errors([z2["blocks of 00"]], "pooled"))
    assert by_trajectory["07"] == pooled_07
    assert leave_one_set_out(z2, "pooled")["07"] > by_trajectory["07"] + 0.3
    with pytest.raises(ValueError, match="two groups"):
        leave_one_set_out({"07": z2["07"], "07_w1": z2["07_w1"]}, "pooled", trajectory_of_set)


def _train_with_blocks(tmp_path, more_config: str):
    """A tiny network trained on 00 and its world 00_w1 (24 frames each), validated on 01, with every second block of
    5 frames held out for calibration, and more_config's lines: (train config path, data folder)."""
    from test_training import TINY_MODEL, write_dataset
    data = tmp_path / "data"
    write_dataset(data, names=("00", "00_w1", "01"), n=24)
    (tmp_path / "tiny.yaml").write_text(TINY_MODEL)
    cfg = tmp_path / "train.yaml"
    cfg.write_text("model_config: tiny.yaml\ntrain_seqs: ['00', '00_w1']\nval_seqs: ['01']\nepochs: 1\n"
                   "batch_size: 2\ncalibration_holdout_share: 0.5\nholdout_block_frames: 5\n" + more_config)
    train(cfg, data, tmp_path / "run", show_progress=False)
    return cfg, data


def test_the_variance_scale_is_fitted_on_the_held_out_blocks_of_each_trajectory_too(tmp_path, caplog):
    """best.pt's scale: the calibration sequence 01, plus the blocks of trajectory 00 in its two worlds as one set,
    recomputed here from a mask written out by hand; config_calibration_sets reads the same sets again, and the log
    gives each set's share with the scale fitted on the other one."""
    with caplog.at_level("INFO", logger="hybrid_vio.training"):
        cfg, data = _train_with_blocks(tmp_path, "lr: 0.003\nwarmup_steps: 2\nseed: 3\n"
                                                 "variance_scale_level: every_sequence\n")
    metrics = (tmp_path / "run" / "metrics.csv").read_text().splitlines()
    nll = float(metrics[1].split(",")[metrics[0].split(",").index("loss_nll")])
    assert nll != 0.0  # no variance hold-out: every training window trains the covariance head too
    best = tmp_path / "run" / "checkpoints" / "best.pt"
    assert load_checkpoint(best)["variance_scale_seqs"] == ["01", "blocks of 00"]
    net = load_network(best)
    loaded = load_sequences(data, ["00", "00_w1", "01"], net.cfg)
    in_blocks = np.zeros(23, bool)
    in_blocks[5:10] = in_blocks[15:20] = True  # period 2 of 5-frame blocks: the second block of each period
    blocks = [(seq, replace(arrays, pair_ok=arrays.pair_ok & in_blocks)) for seq, arrays in loaded[:2]]
    z2 = [normalised_errors(net.model, loaded[2:]), normalised_errors(net.model, blocks)]
    assert len(z2[1]) == 20
    np.testing.assert_allclose(net.variance_scale, scale_from_normalised_errors(z2, "every_sequence"), rtol=1e-12)
    assert not np.allclose(net.variance_scale, scale_from_normalised_errors(z2[:1], "every_sequence"), rtol=1e-3)
    again = config_calibration_sets(cfg, data, net.cfg)
    assert [name for name, _ in again] == ["01", "blocks of 00"]
    np.testing.assert_allclose(fit_variance_scale(net.model, again, "every_sequence"), net.variance_scale, rtol=1e-12)
    left_out = leave_one_set_out({"01": z2[0], "blocks of 00": z2[1]}, "every_sequence", trajectory_of_set)
    assert left_out["01"] == share_in_95_ellipse(z2[0], scale_from_normalised_errors(z2[1:], "every_sequence"))
    assert left_out["00"] == share_in_95_ellipse(z2[1], scale_from_normalised_errors(z2[:1], "every_sequence"))
    logged = caplog.text.split("left out in turn")[1]
    assert f"01 {100 * left_out['01']:.1f}%" in logged and f"00 {100 * left_out['00']:.1f}%" in logged


def test_the_variance_only_flags_split_the_loss_only_under_a_variance_holdout():
    """Batches always carry the flags (all False without a hold-out); only with a variance hold-out do they take
    the windows out of the NLL, so without one the covariance head (the logvar rows of the regressor's last layer)
    gets its gradient."""
    import yaml
    from network.config import LossConfig, ModelConfig
    from network.model import build_model
    from test_training import TINY_MODEL
    from hybrid_vio.config import from_dict
    from hybrid_vio.train_data import Batch
    from hybrid_vio.training import _accumulate_gradients
    torch.manual_seed(0)
    model = build_model(from_dict(yaml.safe_load(TINY_MODEL), ModelConfig))
    batch = Batch(torch.rand(2, 4, 1, 32, 64), torch.randn(2, 3, 11, 6), torch.randn(2, 3, 6) * 0.1,
                  torch.zeros(2, dtype=torch.bool))
    head = dict(model.named_parameters())["pose_regressor.fc2.weight"]
    for holdout, trained in ((False, True), (True, False)):
        model.zero_grad()
        terms = _accumulate_gradients(model, [batch], torch.device("cpu"), vio_loss, LossConfig(),
                                      variance_holdout=holdout)
        assert (float(terms["nll"]) != 0.0) == trained
        assert bool(head.grad[6:].abs().sum() > 0) == trained


def test_block_spans_are_the_runs_of_the_held_out_pairs():
    """KITTI 00 (4,540 pairs) at share 0.1: the middle 200-frame block of each 2,000 frames; 01 (1,100 pairs) keeps
    the part of its middle block that it has."""
    holdout = BlockHoldout(0.1, 200)
    assert holdout.block_spans(4540) == [(1000, 1200), (3000, 3200)]
    assert holdout.block_spans(1100) == [(1000, 1100)]
    assert holdout.block_spans(999) == [] and BlockHoldout().block_spans(4540) == []
    for n in (23, 100, 4540):
        mask = np.zeros(n, bool)
        for first, end in BlockHoldout(0.5, 5).block_spans(n):
            mask[first:end] = True
        np.testing.assert_array_equal(mask, BlockHoldout(0.5, 5).pair_blocks(n))


@pytest.mark.slow  # about 4.5 s: a training and a fit
def test_training_records_its_hold_out_and_the_fusion_fit_replays_each_block_after_its_warm_up(tmp_path,
                                                                                               monkeypatch):
    """A checkpoint trained with a calibration hold-out records one world of each training trajectory by
    fingerprint, and train's own fusion fit asks for the blocks where fit_fusion_on_blocks says so; the fusion fit's
    blocks are that world's held-out pairs, each after BLOCK_WARMUP_S of the frames
    before it, with the ground truth of those frames; the network, causal, gives on a cut that starts at frame 0
    what it gives on the whole sequence. A folder whose sequence differs is refused."""
    from hybrid_vio import fusion_fit
    from hybrid_vio.datasets.kitti import load_kitti_odometry
    from hybrid_vio.errors import HybridVioError
    from hybrid_vio.pipeline import run_sequence
    calls = []  # train's own fit, seen here; the real one is run below on a small grid
    monkeypatch.setattr(fusion_fit, "fit_checkpoint", lambda *a, **k: calls.append(k) or (None, []))
    _, data = _train_with_blocks(tmp_path, "max_steps_per_epoch: 2\nfit_fusion: true\nfit_fusion_on_blocks: true\n")
    monkeypatch.undo()
    assert len(calls) == 1 and calls[0]["blocks"] is True and calls[0]["train_data"] == data
    best = tmp_path / "run" / "checkpoints" / "best.pt"
    record = load_checkpoint(best)["calibration_holdout"]
    assert record == {"data": str(data), "share": 0.5, "block_frames": 5,
                      "sequences": {"00": fusion_fit.sequence_fingerprint(data, "00")}}  # one world per trajectory
    blocks = fusion_fit.held_out_blocks(record)
    assert blocks.seqs == ("00",)
    net = load_network(best)
    seq = load_kitti_odometry(data, "00")
    monkeypatch.setattr(fusion_fit, "BLOCK_WARMUP_S", 0.3)  # three frames at 10 Hz
    cached = fusion_fit.cache_held_out_blocks(net, blocks)
    assert [(c.seq.name, c.scored_from) for c in cached] == [("00[2:11]", 3), ("00[12:21]", 3)]
    for c, (start, stop) in zip(cached, ((2, 11), (12, 21))):
        np.testing.assert_array_equal(c.seq.gt.poses, seq.gt.poses[start:stop])
        assert c.pose6.shape == (stop - start - 1, 6) and c.seq.images is None
    monkeypatch.setattr(fusion_fit, "BLOCK_WARMUP_S", 100.0)  # longer than the sequence: from its first frame
    cached = fusion_fit.cache_held_out_blocks(net, blocks)
    assert [(c.seq.name, c.scored_from) for c in cached] == [("00[0:11]", 5), ("00[0:21]", 15)]
    whole = run_sequence(seq, "network", model=net)
    np.testing.assert_allclose(cached[1].pose6, whole.net_pose6[:20], rtol=1e-6, atol=1e-7)
    grid = fusion_fit.Grid(trans_scales=(1.0,), along_axis_scales=None, rot_scales=(1.0,), correlated_trans_scales=(),
                           correlated_rot_scales=())
    fitted = tmp_path / "fitted.pt"
    _, table = fusion_fit.fit_checkpoint(best, data, out=fitted, grid=grid, blocks=True)
    stored = load_checkpoint(fitted)
    assert stored["fusion_fit"]["held_out_blocks"] == {"data": str(data), "sequences": ["00"], "warmup_s": 100.0,
                                                       "blocks": ["00[0:11]", "00[0:21]"]}
    assert set(table[0]["per_seq"]) == {"01", "00[0:11]", "00[0:21]"} and stored["calibration_holdout"] == record
    monkeypatch.setattr(fusion_fit, "sequence_fingerprint", lambda folder, name: "another sequence")
    with pytest.raises(HybridVioError, match="not the training sequence 00"):
        fusion_fit.held_out_blocks(record)


def test_an_old_checkpoints_hold_out_comes_from_its_train_config_only_where_its_scale_names_the_blocks(tmp_path):
    from test_training import write_dataset
    from hybrid_vio.errors import HybridVioError
    from hybrid_vio.fusion_fit import holdout_from_train_config, holdout_record
    data = tmp_path / "data"
    write_dataset(data, names=("00", "00_w1", "09"), n=12)
    cfg = tmp_path / "train.yaml"
    cfg.write_text("model_config: tiny.yaml\ntrain_seqs: ['00', '00_w1', '09']\nval_seqs: ['07']\n"
                   "calibration_holdout_share: 0.1\n")
    ckpt = {"variance_scale_seqs": ["07", "blocks of 00"]}
    # 09's blocks were not in the calibration, so they are not taken as held out
    assert holdout_from_train_config(ckpt, cfg, data) == holdout_record(data, ["00"], 0.1, 200)
    for named in (["07"], ["blocks of 00", "blocks of 05"]):
        with pytest.raises(HybridVioError, match="not fitted on this config's held-out blocks"):
            holdout_from_train_config({"variance_scale_seqs": named}, cfg, data)
    cfg.write_text("model_config: tiny.yaml\ntrain_seqs: ['00']\n")
    with pytest.raises(HybridVioError, match="holds out no blocks"):
        holdout_from_train_config(ckpt, cfg, data)


def test_fitting_on_the_blocks_needs_the_fusion_fit_and_a_calibration_hold_out():
    TrainConfig(model_config="m.yaml", train_seqs=("00",), val_seqs=("07",), fit_fusion=True,
                fit_fusion_on_blocks=True, calibration_holdout_share=0.1)
    for other in ({"fit_fusion": False, "calibration_holdout_share": 0.1}, {"fit_fusion": True}):
        with pytest.raises(ValueError, match="fit_fusion_on_blocks needs"):
            TrainConfig(model_config="m.yaml", train_seqs=("00",), val_seqs=("07",), fit_fusion_on_blocks=True,
                        **other)
