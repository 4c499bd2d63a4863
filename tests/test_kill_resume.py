"""Training survives SIGKILL: `python -m hybrid_vio train` killed in the middle of an epoch (after a checkpoint
exists), then `--resume`, ends with exactly the weights of an uninterrupted run with the same seed (CPU, one thread).

The kill is a real SIGKILL of a real process (no clean-up handler runs), sent as soon as checkpoints/last.pt
appears; the mid-epoch checkpoint is then the only state the resumed run has.
"""
import os
import signal
import subprocess
import sys
import time

import pytest
import torch

from conftest import REPO_ROOT
from hybrid_vio.checkpoint import load_checkpoint
from hybrid_vio.train_data import epoch_batches
from test_training import TINY_MODEL, write_dataset

FRAMES = 80          # 77 windows of 3 pairs -> 19 steps of 4 per epoch
STEPS_PER_EPOCH = 19
EPOCHS = 3
TRAIN_YAML = ("model_config: tiny.yaml\ntrain_seqs: ['00']\nval_seqs: []\nepochs: 3\nbatch_size: 4\nlr: 0.003\n"
              "warmup_steps: 2\ncheckpoint_every_steps: 4\nseed: 11\n")
ENV = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}


def train_cmd(cfg, data, out, *extra):
    return [sys.executable, "-m", "hybrid_vio", "train", "--config", str(cfg), "--data", str(data), "--out",
            str(out), "--no-progress", *extra]


@pytest.fixture
def setup(tmp_path):
    data = tmp_path / "data"
    write_dataset(data, names=("00",), n=FRAMES, seed=3)
    (tmp_path / "tiny.yaml").write_text(TINY_MODEL)
    cfg = tmp_path / "train.yaml"
    cfg.write_text(TRAIN_YAML)
    return cfg, data, tmp_path


@pytest.mark.slow  # about 10 s of CPU: three training processes
def test_sigkill_mid_epoch_then_resume_gives_identical_weights(setup):
    cfg, data, tmp = setup
    assert len(epoch_batches(FRAMES - 3, 4, 11, 0, 0)) == STEPS_PER_EPOCH

    victim = subprocess.Popen(train_cmd(cfg, data, tmp / "killed"), cwd=REPO_ROOT, env=ENV,
                              stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    last = tmp / "killed" / "checkpoints" / "last.pt"
    deadline = time.monotonic() + 60
    while not last.exists():
        assert victim.poll() is None, f"training ended before its first checkpoint: {victim.stderr.read()!r}"
        assert time.monotonic() < deadline, "no checkpoint within 60 s"
        time.sleep(0.002)
    victim.send_signal(signal.SIGKILL)
    victim.wait(timeout=10)
    victim.stderr.close()
    assert victim.returncode == -signal.SIGKILL

    state = load_checkpoint(last)  # atomic writes: whatever the kill interrupted, last.pt is whole
    assert state["epoch"] == 0 and 0 < state["step_in_epoch"] < STEPS_PER_EPOCH, \
        (state["epoch"], state["step_in_epoch"])  # a mid-epoch checkpoint, so the kill came mid-epoch
    assert state["global_step"] < EPOCHS * STEPS_PER_EPOCH

    # the uninterrupted reference runs while nothing else trains (same thread count, same seed)
    subprocess.run(train_cmd(cfg, data, tmp / "straight"), cwd=REPO_ROOT, env=ENV, check=True, capture_output=True,
                   timeout=120)
    subprocess.run(train_cmd(cfg, data, tmp / "killed", "--resume"), cwd=REPO_ROOT, env=ENV, check=True,
                   capture_output=True, timeout=120)

    a = load_checkpoint(tmp / "straight" / "checkpoints" / "last.pt")
    b = load_checkpoint(last)
    assert a["global_step"] == b["global_step"] == EPOCHS * STEPS_PER_EPOCH
    assert a["model"].keys() == b["model"].keys()
    for key in a["model"]:
        assert torch.equal(a["model"][key], b["model"][key]), key
    for group_a, group_b in zip(a["optimizer"]["state"].values(), b["optimizer"]["state"].values()):
        for key in group_a:
            assert torch.equal(torch.as_tensor(group_a[key]), torch.as_tensor(group_b[key])), key


def test_resumed_run_writes_the_same_metrics(tmp_path):
    from hybrid_vio.training import train
    data = tmp_path / "data"
    write_dataset(data, names=("00",), n=24, seed=3)
    (tmp_path / "tiny.yaml").write_text(TINY_MODEL)
    cfg = tmp_path / "train.yaml"
    cfg.write_text(TRAIN_YAML.replace("epochs: 3", "epochs: 2"))
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        train(cfg, data, tmp_path / "straight", show_progress=False)
        # 5 steps per epoch, checkpoints at steps 4, 5, 8: stopped after 9, the run resumes mid-epoch 1
        train(cfg, data, tmp_path / "resumed", show_progress=False, stop_after_steps=9)
        train(cfg, data, tmp_path / "resumed", resume=True, show_progress=False)
    finally:
        torch.set_num_threads(threads)

    def losses(run):
        rows = (tmp_path / run / "metrics.csv").read_text().splitlines()
        return [row.split(",")[:6] for row in rows]  # epoch, global_step and the four loss columns
    assert losses("straight") == losses("resumed")
