"""configs/train/kitti_paper.yaml on this machine (CPU, 2 DataLoader workers): a few steps on a colour dataset the
test renders in the KITTI layout (sequences 00-09, as the config's split needs), a stop with --max-steps, --resume
to the end with exactly the weights of an uninterrupted run, and the checkpoint through `run --mode fused`.

The config is used as it is (split, batch size, precision, streaming, schedule, blinding) except for what a 2-core
CPU cannot do in seconds: the paper-scale network is shrunk through its own model YAML (same blocks, image size
and widths cut), epochs cut to one of 4 steps, and num_workers set to 2.
"""
import json

import pytest
import torch
import yaml

from conftest import REPO_ROOT
from hybrid_vio.checkpoint import load_checkpoint
from hybrid_vio.cli import main
from hybrid_vio.config import from_dict, load_yaml_mapping
from hybrid_vio.synthetic.config import SyntheticDatasetConfig
from hybrid_vio.synthetic.generate import generate_dataset

CONFIGS = REPO_ROOT / "configs"
SEQS = ["00", "01", "02", "04", "05", "06", "07", "08", "09"]


@pytest.fixture(scope="module")
def paper_run(tmp_path_factory):
    work = tmp_path_factory.mktemp("kitti_paper")
    ds = from_dict({"camera": {"color": True, "width": 144, "height": 48},
                    "sequences": [{"name": s, "seed": 40 + i, "duration_s": 2.5} for i, s in enumerate(SEQS)]},
                   SyntheticDatasetConfig)
    generate_dataset(work / "data", ds, progress=False)
    model = load_yaml_mapping(CONFIGS / "model" / "ema_vio_paper.yaml")
    assert model["visual"]["image_channels"] == 3
    model["visual"].update(image_height=32, image_width=96, conv_channels=[8, 8, 16, 16, 32, 32], pool_size=[1, 3],
                           feature_dim=32)
    model["inertial"]["channels"] = 16
    model["fusion"]["memory_size"] = 16
    model["regressor"]["hidden_dim"] = 32
    (work / "model.yaml").write_text(yaml.safe_dump(model))
    train = load_yaml_mapping(CONFIGS / "train" / "kitti_paper.yaml")
    assert train["image_cache"] == "disk" and train["precision"] == "bf16" and train["val_seqs"] == ["07"]
    train.update(model_config="model.yaml", epochs=1, max_steps_per_epoch=4, num_workers=2)
    (work / "train.yaml").write_text(yaml.safe_dump(train))
    return work


def train_cli(work, out, *extra):
    return main(["train", "--config", str(work / "train.yaml"), "--data", str(work / "data"), "--out",
                 str(work / out), "--no-progress", *extra])


@pytest.fixture
def one_thread():
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.mark.slow
def test_paper_config_trains_stops_resumes_and_runs_fused(paper_run, one_thread, capsys):
    work = paper_run
    assert train_cli(work, "run", "--max-steps", "2", "--device", "auto") == 0
    captured = capsys.readouterr()
    assert "precision bf16 applies on CUDA only; training in fp32 on cpu" in captured.err
    assert "stopped after step 2 (--max-steps)" in captured.out
    last = work / "run" / "checkpoints" / "last.pt"
    assert load_checkpoint(last)["global_step"] == 2 and not (last.parent / "best.pt").exists()
    assert list((work / "run" / "image_cache").glob("*.npy"))  # the disk cache of prepared frames

    assert train_cli(work, "run", "--resume") == 0
    assert train_cli(work, "straight") == 0
    a, b = load_checkpoint(last), load_checkpoint(work / "straight" / "checkpoints" / "last.pt")
    assert a["global_step"] == b["global_step"] == 4
    for key in a["model"]:
        assert torch.equal(a["model"][key], b["model"][key]), key
    best = load_checkpoint(last.parent / "best.pt")
    assert best["model_config"]["visual"]["image_channels"] == 3 and len(best["variance_scale"]) == 6

    capsys.readouterr()
    assert main(["run", "--data", str(work / "data"), "--seq", "09", "--checkpoint", str(last.parent / "best.pt"),
                 "--mode", "fused", "--out", str(work / "fused"), "--no-progress", "--device", "cpu"]) == 0
    summary = json.loads((work / "fused" / "summary.json").read_text())
    frames = summary["stats"]["frames"]
    assert summary["stats"]["measurements"] == frames - 1  # a colour measurement for every pair
    assert summary["stats"]["accepted"] + summary["stats"]["gated"] == frames - 1
    assert summary["metrics"]["ate_m"] is not None
