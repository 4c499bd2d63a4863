"""Training: resume gives the same weights, DDP on two CPU processes equals one process, bad checkpoints refused."""
import os
import subprocess
import sys

import numpy as np
import pytest
import torch

from conftest import REPO_ROOT
from hybrid_vio.cli import main
from hybrid_vio.conventions import make_transform, so3_exp
from hybrid_vio.datasets.kitti import kitti_calibration, write_kitti_sequence
from hybrid_vio.errors import HybridVioError
from hybrid_vio.sequence import Calibration, CameraIntrinsics
from hybrid_vio.checkpoint import load_checkpoint, model_from_checkpoint, save_checkpoint
from hybrid_vio.training import train

TINY_MODEL = """\
name: tiny
seq_len: 3
visual:
  image_height: 32
  image_width: 64
  conv_channels: [4, 4, 8, 8, 8, 8]
  pool_size: [1, 2]
  feature_dim: 16
inertial:
  channels: 8
fusion:
  memory_size: 4
regressor:
  hidden_dim: 16
"""


def write_dataset(root, names=("00", "01"), n=24, seed=0, channels=1):
    """Small KITTI-layout sequences: a moving textured bar (so images relate to motion), IMU from the motion;
    grey images in image_0/, or with channels = 3 RGB ones in image_2/."""
    rng = np.random.default_rng(seed)
    calib = Calibration(CameraIntrinsics(50.0, 50.0, 32.0, 16.0, 64, 32), kitti_calibration("05").T_cam_imu, "test")
    for s, name in enumerate(names):
        speed = 0.5 + 0.5 * s
        poses = np.stack([make_transform(so3_exp(np.array([0.0, 0.01 * k, 0.0])), [0.0, 0.0, speed * k])
                          for k in range(n)])
        base = (rng.random((32, 256) + ((3,) if channels == 3 else ())) * 255).astype(np.uint8)
        images = [(k, np.roll(base, -int(4 * speed * k), axis=1)[:, :64].copy()) for k in range(n)]
        imu = rng.normal(0, 0.1, ((n - 1) * 10 + 1, 6))
        write_kitti_sequence(root, name, cam_t_s=0.1 * np.arange(n), poses_T_world_cam=poses, calib=calib,
                             imu_rows=imu, imu_source="simulated", images=images)


@pytest.fixture
def run_setup(tmp_path):
    data = tmp_path / "data"
    write_dataset(data)
    (tmp_path / "tiny.yaml").write_text(TINY_MODEL)
    cfg = tmp_path / "train.yaml"
    cfg.write_text("model_config: tiny.yaml\ntrain_seqs: ['00']\nval_seqs: ['01']\nepochs: 2\nbatch_size: 4\n"
                   "lr: 0.003\nwarmup_steps: 2\ncheckpoint_every_steps: 3\nseed: 5\n")
    return cfg, data, tmp_path


def weights(path):
    return load_checkpoint(path)["model"]


@pytest.mark.slow  # about 2.3 s: three trainings
def test_resume_after_interruption_gives_identical_weights(run_setup):
    cfg, data, tmp = run_setup
    train(cfg, data, tmp / "straight", show_progress=False)
    # interrupted at step 7 (the last checkpoint was written at step 6), then resumed
    train(cfg, data, tmp / "resumed", show_progress=False, stop_after_steps=7)
    assert load_checkpoint(tmp / "resumed" / "checkpoints" / "last.pt")["global_step"] == 6
    train(cfg, data, tmp / "resumed", resume=True, show_progress=False)
    a, b = weights(tmp / "straight" / "checkpoints" / "last.pt"), weights(tmp / "resumed" / "checkpoints" / "last.pt")
    assert a.keys() == b.keys()
    for key in a:
        assert torch.equal(a[key], b[key]), key
    rows = (tmp / "resumed" / "metrics.csv").read_text().splitlines()
    assert len(rows) == 3 and rows[0].startswith("epoch,global_step,loss")
    assert (tmp / "straight" / "checkpoints" / "best.pt").is_file()
    model, mcfg = model_from_checkpoint(tmp / "straight" / "checkpoints" / "best.pt")
    assert mcfg.seq_len == 3


def test_variance_scale_is_fitted_on_the_calibration_seqs(tmp_path, caplog):
    """best.pt's variance scale is the one `fit_variance_scale` gives on calibration_seqs (not on val_seqs) at the
    config's level rule, and the checkpoint names both; the training does not warn that its own best.pt has no
    fusion noise model yet."""
    from hybrid_vio.checkpoint import load_network
    from hybrid_vio.training import fit_variance_scale, load_sequences
    data = tmp_path / "data"
    write_dataset(data, names=("00", "01", "02"))
    (tmp_path / "tiny.yaml").write_text(TINY_MODEL)
    cfg = tmp_path / "train.yaml"
    cfg.write_text("model_config: tiny.yaml\ntrain_seqs: ['00']\nval_seqs: ['01']\ncalibration_seqs: ['01', '02']\n"
                   "variance_scale_level: every_sequence\nepochs: 1\nbatch_size: 4\nlr: 0.003\nwarmup_steps: 2\nseed: 5\n")
    with caplog.at_level("WARNING"):
        train(cfg, data, tmp_path / "run", show_progress=False)
    assert not any("no fusion noise model" in r.getMessage() for r in caplog.records)
    best = tmp_path / "run" / "checkpoints" / "best.pt"
    stored = load_checkpoint(best)
    assert stored["variance_scale_seqs"] == ["01", "02"] and stored["variance_scale_level"] == "every_sequence"
    net = load_network(best)
    both = fit_variance_scale(net.model, [(s.name, [(s, a)]) for s, a in load_sequences(data, ["01", "02"], net.cfg)],
                              "every_sequence")
    only_val = fit_variance_scale(net.model, [("01", load_sequences(data, ["01"], net.cfg))], "every_sequence")
    np.testing.assert_allclose(net.variance_scale, both, rtol=1e-12)
    assert not np.allclose(both, only_val, rtol=1e-3)


def test_variance_scale_of_gaussian_errors_is_their_variance_and_of_heavy_tails_covers_95_percent():
    from scipy.stats import chi2
    from hybrid_vio.training import scale_from_normalised_errors
    rng = np.random.default_rng(0)
    true_var = np.array([4.0, 1.0, 9.0, 0.25, 2.0, 1.0])
    z2 = rng.normal(0.0, np.sqrt(true_var), (200_000, 6)) ** 2  # predicted variance 1
    np.testing.assert_allclose(scale_from_normalised_errors([z2]), true_var, rtol=0.02)
    heavy = (rng.standard_t(3, (200_000, 6)) * np.sqrt(true_var)) ** 2
    nees = (heavy / scale_from_normalised_errors([heavy])).sum(axis=1)
    assert np.mean(nees <= chi2.ppf(0.95, 6)) == pytest.approx(0.95, abs=1e-3)


def test_every_sequence_level_covers_the_hardest_sequence():
    """Gaussian errors, predicted variance 1, in an easy sequence (variance 1) and a hard one (variance 4), equal
    sizes. Pooled: the shape is their mean variance, 2.5, and the hard sequence falls short of 95%. Every sequence:
    the level is the hard one's own, so its scale is 4 (in closed form: the 95% quantile of 4 * chi-square(6) is 4
    times chi-square(6)'s), and 95% of it lies inside."""
    from scipy.stats import chi2
    from hybrid_vio.training import scale_from_normalised_errors
    rng = np.random.default_rng(1)
    easy, hard = rng.normal(size=(100_000, 6)) ** 2, (2 * rng.normal(size=(100_000, 6))) ** 2

    def inside(z2, scale):
        return np.mean((z2 / scale).sum(axis=1) <= chi2.ppf(0.95, 6))

    pooled = scale_from_normalised_errors([easy, hard])
    assert inside(np.concatenate([easy, hard]), pooled) == pytest.approx(0.95, abs=1e-3)
    assert inside(hard, pooled) < 0.92
    every = scale_from_normalised_errors([easy, hard], "every_sequence")
    np.testing.assert_allclose(every, 4.0, rtol=0.02)
    assert inside(hard, every) == pytest.approx(0.95, abs=1e-3) and inside(easy, every) > 0.999
    np.testing.assert_array_equal(scale_from_normalised_errors([hard], "every_sequence"),
                                  scale_from_normalised_errors([hard]))
    with pytest.raises(ValueError, match="level must be one of pooled, every_sequence"):
        scale_from_normalised_errors([hard], "worst")


def test_training_progress_off_a_terminal_keeps_to_its_interval(run_setup, capsys, monkeypatch):
    """Off a terminal the bar writes a line per interval, not per step (the loss in its postfix changes each step)."""
    from hybrid_vio import progress
    monkeypatch.setattr(progress, "LINE_INTERVAL_S", 1000.0)
    cfg, data, tmp = run_setup
    train(cfg, data, tmp / "run", show_progress=True)
    assert "train: " not in capsys.readouterr().err


@pytest.mark.slow  # about 4.5 s: two epochs
def test_training_reduces_the_loss(run_setup):
    cfg, data, tmp = run_setup
    cfg.write_text(cfg.read_text().replace("epochs: 2", "epochs: 12"))
    train(cfg, data, tmp / "run", show_progress=False)
    losses = [float(r.split(",")[2]) for r in (tmp / "run" / "metrics.csv").read_text().splitlines()[1:]]
    assert losses[-1] < 0.5 * losses[0]


def test_existing_run_is_not_overwritten(run_setup):
    cfg, data, tmp = run_setup
    train(cfg, data, tmp / "run", show_progress=False, stop_after_steps=3)
    with pytest.raises(HybridVioError, match="--resume"):
        train(cfg, data, tmp / "run", show_progress=False)


def test_resume_with_another_config_is_refused(run_setup):
    cfg, data, tmp = run_setup
    train(cfg, data, tmp / "run", show_progress=False, stop_after_steps=3)
    cfg.write_text(cfg.read_text().replace("lr: 0.003", "lr: 0.001"))
    with pytest.raises(HybridVioError, match="another training or model config"):
        train(cfg, data, tmp / "run", resume=True, show_progress=False)


def test_corrupt_and_foreign_checkpoints_are_refused(tmp_path, run_setup, capsys):
    cfg, data, tmp = run_setup
    train(cfg, data, tmp / "run", show_progress=False, stop_after_steps=3)
    last = tmp / "run" / "checkpoints" / "last.pt"
    last.write_bytes(last.read_bytes()[: len(last.read_bytes()) // 2])
    with pytest.raises(HybridVioError, match="corrupt or truncated"):
        load_checkpoint(last)
    foreign = tmp_path / "foreign.pt"
    torch.save({"state_dict": {"w": torch.zeros(2)}}, foreign)
    with pytest.raises(HybridVioError, match="not a hybrid-vio checkpoint"):
        load_checkpoint(foreign)
    assert main(["train", "--config", str(cfg), "--data", str(data), "--out", str(tmp / "run"), "--resume",
                 "--no-progress"]) == 2
    assert "last.pt: not a readable checkpoint" in capsys.readouterr().err
    import yaml

    from hybrid_vio.checkpoint import load_network, save_checkpoint
    from hybrid_vio.config import from_dict, to_dict
    from network.config import ModelConfig
    from network.model import build_model
    network, model_cfg = tmp_path / "network.pt", from_dict(yaml.safe_load(TINY_MODEL), ModelConfig)
    weights = build_model(model_cfg).state_dict()
    for scale in ([1.0, 2.0], [1.0, -1.0, 1.0, 1.0, 1.0, 1.0], [float("nan")] * 6):
        save_checkpoint(network, {"model": weights, "model_config": to_dict(model_cfg), "variance_scale": scale})
        with pytest.raises(HybridVioError, match="the variance scale must be 6 finite numbers > 0"):
            load_network(network)


def test_config_errors_name_the_key(run_setup, capsys):
    cfg, data, tmp = run_setup
    cfg.write_text(cfg.read_text() + "epoch: 3\n")
    assert main(["train", "--config", str(cfg), "--data", str(data), "--out", str(tmp / "x")]) == 2
    assert "key 'epoch': unknown key; allowed keys:" in capsys.readouterr().err
    cfg.write_text(cfg.read_text().replace("epoch: 3\n", "").replace("val_seqs: ['01']", "val_seqs: ['00']"))
    assert main(["train", "--config", str(cfg), "--data", str(data), "--out", str(tmp / "x")]) == 2
    assert "in both train_seqs and val_seqs" in capsys.readouterr().err
    for key, value in (("variance_scale_level", "worst"), ("fusion_grid", "coarse")):
        cfg.write_text(cfg.read_text().replace("val_seqs: ['00']", "val_seqs: ['01']") + f"{key}: {value}\n")
        assert main(["train", "--config", str(cfg), "--data", str(data), "--out", str(tmp / "x")]) == 2
        err = capsys.readouterr().err
        assert key in err and value in err, err
        cfg.write_text(cfg.read_text().replace(f"{key}: {value}\n", ""))
    # held-out blocks of 2 frames hold no window of the tiny model's pairs: said before any training
    cfg.write_text(cfg.read_text() + "variance_holdout_share: 0.1\nholdout_block_frames: 2\n")
    assert main(["train", "--config", str(cfg), "--data", str(data), "--out", str(tmp / "x")]) == 2
    assert "key 'holdout_block_frames': no held-out window" in capsys.readouterr().err


@pytest.mark.slow  # two processes that each import torch: about 20 s
def test_two_process_ddp_equals_one_process(run_setup):
    cfg, data, tmp = run_setup
    # RMSE over a batch is not a mean over samples: 2 processes = 1 process averaging 2 chunk losses; windows
    # streamed from disk, read by one worker process per DDP process (none in the single process)
    cfg.write_text(cfg.read_text().replace("val_seqs: ['01']", "val_seqs: []") + "image_cache: none\n")
    single = tmp / "single.yaml"
    single.write_text(cfg.read_text() + "micro_batches: 2\n")
    cfg.write_text(cfg.read_text() + "num_workers: 1\n")
    train(single, data, tmp / "single", show_progress=False)
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    ddp = subprocess.run([sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2", "--master_port",
                          "29517", "-m", "hybrid_vio", "train", "--config", str(cfg), "--data", str(data), "--out",
                          str(tmp / "ddp"), "--no-progress"], cwd=REPO_ROOT, env=env, check=True,
                         capture_output=True, text=True, timeout=240)
    a, b = weights(tmp / "single" / "checkpoints" / "last.pt"), weights(tmp / "ddp" / "checkpoints" / "last.pt")
    for key in a:
        torch.testing.assert_close(a[key], b[key], rtol=1e-4, atol=1e-5)
    # the loss of metrics.csv is the whole batch's (both processes' shards), and one process reports the run
    losses = [load_checkpoint(tmp / run / "checkpoints" / "last.pt")["history"] for run in ("single", "ddp")]
    np.testing.assert_allclose([r["loss"] for r in losses[0]], [r["loss"] for r in losses[1]], rtol=1e-4)
    assert ddp.stdout.count("done: epoch 1") == 1, ddp.stdout


def test_blinding_augmentation_is_seeded_per_window_and_leaves_other_frames_alone():
    import torch

    from hybrid_vio.train_data import blind_windows
    rng = np.random.default_rng(0)
    clean = torch.from_numpy(rng.uniform(0.05, 0.5, (400, 5, 1, 4, 6)).astype(np.float32))
    ids = np.arange(1000, 1400)
    out = blind_windows(clean.clone(), ids, 0.25, seed=3, epoch=2)
    changed = (out != clean).flatten(2).any(dim=2)  # (B, S+1) frames touched
    hit = changed.any(dim=1).numpy()
    assert 0.18 < hit.mean() < 0.32  # about a quarter of the windows
    for b in np.flatnonzero(hit):
        frames = np.flatnonzero(changed[b].numpy())
        assert np.array_equal(frames, np.arange(frames[0], frames[-1] + 1))  # one run of consecutive frames
        run, before = out[b, frames], clean[b, frames]
        if not bool((run == 0).all()):  # else black; overexposed: one gain of 4-10, then clipped at 1
            unclipped = run < 1.0
            gain = (run[unclipped] / before[unclipped]).numpy()
            assert np.ptp(gain) < 1e-4 and 4.0 <= gain[0] <= 10.0
            assert torch.allclose(run, torch.clamp(before * float(gain[0]), max=1.0))
    # the same window in another batch position, another chunk or after a resume is blinded the same way
    again = blind_windows(torch.flip(clean, [0]), ids[::-1], 0.25, seed=3, epoch=2)
    assert torch.equal(again, torch.flip(out, [0]))
    assert not torch.equal(blind_windows(clean.clone(), ids, 0.25, seed=3, epoch=3), out)  # a new draw each epoch
    assert torch.equal(blind_windows(clean.clone(), ids, 0.0, seed=3, epoch=2), clean)


def test_resume_accepts_other_data_loading_and_checkpoints_older_than_a_field():
    import dataclasses

    from hybrid_vio.config import to_dict
    from hybrid_vio.training import TrainConfig, same_training
    cfg = TrainConfig(model_config="m.yaml", train_seqs=("00",), val_seqs=("01",), precision="bf16")
    saved = to_dict(cfg)
    assert same_training(saved, cfg)
    for field, value in (("num_workers", 4), ("image_cache", "disk"), ("image_cache_dir", "/tmp/x")):
        assert same_training(saved, dataclasses.replace(cfg, **{field: value}))  # reads data otherwise, same windows
    assert not same_training(saved, dataclasses.replace(cfg, lr=0.002))
    older = {k: v for k, v in saved.items() if k != "fit_fusion"}  # a checkpoint from before that field: its default
    assert same_training(older, cfg) and not same_training(older, dataclasses.replace(cfg, fit_fusion=True))


def _real_kitti_folder(root, kitti_dir, seq="07", size=(1226, 370)):
    """Real KITTI sequence seq as a user's folder holds it: poses, the real IMU, images of the camera's size and no
    calib.yaml (one black image: with cache "none" no other image is read)."""
    import cv2
    for sub in ("poses", "imu", f"sequences/{seq}/image_0"):
        (root / sub).mkdir(parents=True)
    os.symlink(kitti_dir / "poses" / f"{seq}.txt", root / "poses" / f"{seq}.txt")
    os.symlink(kitti_dir / "imu" / f"{seq}.mat", root / "imu" / f"{seq}.mat")
    cv2.imwrite(str(root / "sequences" / seq / "image_0" / "000000.png"), np.zeros(size[::-1], np.uint8))
    return root


def test_training_reads_real_kitti_with_the_imu_timing_that_run_uses(tmp_path, kitti_dir):
    from hybrid_vio.datasets import load_sequence
    from hybrid_vio.datasets.kitti import KittiImuTiming
    from hybrid_vio.config import load_config
    from hybrid_vio.training import load_sequences
    from network.config import ModelConfig
    data = _real_kitti_folder(tmp_path, kitti_dir)
    model_cfg = load_config(REPO_ROOT / "configs" / "model" / "ema_vio_cpu.yaml", ModelConfig)
    (trained, _), = load_sequences(data, ["07"], model_cfg, cache="none")
    ran = load_sequence(data, "07", None)
    np.testing.assert_array_equal(trained.cam_t_s, ran.cam_t_s)
    np.testing.assert_array_equal(trained.imu.t_s, ran.imu.t_s)
    nominal = load_sequences(data, ["07"], model_cfg, KittiImuTiming(), cache="none")[0][0]
    assert abs(ran.cam_t_s[1] - 0.1) > 1e-3 and nominal.cam_t_s[1] == 0.1  # the shipped calibration is not nominal


def test_the_fusion_fit_after_training_reads_with_the_configs_imu_timing(run_setup, monkeypatch):
    import hybrid_vio.fusion_fit as fusion_fit
    cfg, data, tmp = run_setup
    (tmp / "timing.yaml").write_text("frame_period_s: 0.1\n")
    cfg.write_text(cfg.read_text().replace("epochs: 2", "epochs: 1") + "imu_timing: timing.yaml\nfit_fusion: true\n")
    seen = {}

    def fake_fit(checkpoint, val_data, **kwargs):
        seen.update(kwargs)
        return None, []
    monkeypatch.setattr(fusion_fit, "fit_checkpoint", fake_fit)
    monkeypatch.setattr(fusion_fit, "format_table", lambda table: "")
    train(cfg, data, tmp / "run", show_progress=False)
    assert seen["imu_timing"] == tmp / "timing.yaml"


def test_resume_keeps_the_chunks_a_batch_is_split_into_and_the_runs_clock(run_setup, capsys):
    cfg, data, tmp = run_setup
    assert main(["train", "--config", str(cfg), "--data", str(data), "--out", str(tmp / "run"), "--no-progress",
                 "--max-steps", "3"]) == 0
    last = tmp / "run" / "checkpoints" / "last.pt"
    saved = load_checkpoint(last)
    assert saved["elapsed_s"] > 0
    saved["elapsed_s"] = 1000.0  # as if the first 3 steps had taken that long
    save_checkpoint(last, {k: v for k, v in saved.items() if k not in ("format", "version")})
    two = tmp / "two.yaml"
    two.write_text(cfg.read_text() + "micro_batches: 2\n")
    capsys.readouterr()
    assert main(["train", "--config", str(two), "--data", str(data), "--out", str(tmp / "run"), "--resume"]) == 2
    assert "the run split each batch into 1 chunks (processes x micro_batches), this one into 2" in \
        capsys.readouterr().err
    train(cfg, data, tmp / "run", resume=True, show_progress=False)
    history = load_checkpoint(last)["history"]
    # the clock went on from the checkpoint, not from 0 (the record rounds to 0.1 s: a fast step stays at 1000.0)
    assert 1000.0 <= history[0]["elapsed_s"] < 1100.0


def test_best_epoch_scores_of_different_kinds_are_not_compared():
    from hybrid_vio.training import _epoch_score, _is_better
    nan = float("nan")
    state = {"best_val": float("inf"), "best_kind": None}
    rows = [  # epoch 1's validation went to NaN: its small RPE (metres) must not beat epoch 0's t_rel (%)
        ({"val_t_rel_pct": 3.0, "val_rpe_trans_m": 0.2, "loss": 0.5}, True),
        ({"val_t_rel_pct": nan, "val_rpe_trans_m": 0.1, "loss": 0.1}, False),
        ({"val_t_rel_pct": 2.5, "val_rpe_trans_m": 0.3, "loss": 0.4}, True),
        ({"val_t_rel_pct": 2.7, "val_rpe_trans_m": 0.1, "loss": 0.1}, False),
    ]
    for row, better in rows:
        score = _epoch_score(row)
        assert _is_better(score, state) == better, row
        if better:
            state["best_kind"], state["best_val"] = score
    assert state == {"best_val": 2.5, "best_kind": 0}
    # without validation the training loss chooses, and a later validation figure would be preferred
    assert _epoch_score({"val_t_rel_pct": nan, "val_rpe_trans_m": nan, "loss": 0.3}) == (2, 0.3)
    assert _is_better((1, 5.0), {"best_val": 0.3, "best_kind": 2})
