"""Device selection (`--device`), process-group backend and mixed-precision settings: what this CPU machine picks,
and, with torch.cuda faked, what a GPU machine and a torchrun process would pick."""
import pytest
import torch

from conftest import REPO_ROOT
from hybrid_vio.cli import main
from hybrid_vio.devices import distributed_backend, local_rank_from_env, resolve_device
from hybrid_vio.errors import HybridVioError
from hybrid_vio.training import autocast_dtype, init_distributed, make_grad_scaler


@pytest.fixture
def two_gpus(monkeypatch):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 2)


def test_this_machine_picks_the_cpu_and_refuses_cuda():
    if torch.cuda.is_available():
        pytest.skip("this machine has a GPU")
    assert resolve_device("auto") == torch.device("cpu")
    assert resolve_device("cpu") == torch.device("cpu")
    for spec in ("cuda", "cuda:0", "CUDA:1"):
        with pytest.raises(HybridVioError, match="no CUDA device is available here") as err:
            resolve_device(spec)
        assert "\n" not in str(err.value)


def test_unknown_names_are_refused():
    for spec in ("gpu", "cuda:x", "cpu:0", "mps:1", ""):
        with pytest.raises(HybridVioError, match="is not a device; use auto, cpu, cuda, cuda:N or mps"):
            resolve_device(spec)


def test_mps_only_where_there_is_one(monkeypatch):
    monkeypatch.setattr(torch.backends.mps, "is_available", lambda: False)
    with pytest.raises(HybridVioError, match="no MPS"):
        resolve_device("mps")
    monkeypatch.setattr(torch.backends.mps, "is_available", lambda: True)
    assert resolve_device("mps") == torch.device("mps")
    if not torch.cuda.is_available():
        assert resolve_device("auto") == torch.device("cpu")  # auto never picks MPS


def test_a_gpu_machine_picks_its_gpus(two_gpus):
    assert resolve_device("auto") == torch.device("cuda", 0)
    assert resolve_device("cuda") == torch.device("cuda", 0)
    assert resolve_device("cuda:1") == torch.device("cuda", 1)
    assert resolve_device("cpu") == torch.device("cpu")
    with pytest.raises(HybridVioError, match="has 2 CUDA device"):
        resolve_device("cuda:2")


def test_under_torchrun_each_process_takes_the_gpu_of_its_local_rank(two_gpus, monkeypatch):
    assert resolve_device("auto", local_rank=1) == torch.device("cuda", 1)
    assert resolve_device("cuda", local_rank=0) == torch.device("cuda", 0)
    assert resolve_device("cpu", local_rank=1) == torch.device("cpu")  # CPU processes, as the DDP test runs
    with pytest.raises(HybridVioError, match="CUDA_VISIBLE_DEVICES"):
        resolve_device("cuda:1", local_rank=1)
    with pytest.raises(HybridVioError, match="LOCAL_RANK 2 has no GPU"):
        resolve_device("auto", local_rank=2)
    monkeypatch.setenv("WORLD_SIZE", "4")
    monkeypatch.setenv("LOCAL_RANK", "3")
    assert local_rank_from_env() == 3
    monkeypatch.setenv("WORLD_SIZE", "1")
    assert local_rank_from_env() is None


def test_backend_follows_the_device():
    assert distributed_backend(torch.device("cuda", 1)) == "nccl"
    assert distributed_backend(torch.device("cpu")) == "gloo"
    assert distributed_backend(torch.device("mps")) == "gloo"


def test_one_process_needs_no_process_group(monkeypatch):
    monkeypatch.delenv("WORLD_SIZE", raising=False)
    dist, device = init_distributed("cpu")
    assert (dist.rank, dist.world, device) == (0, 1, torch.device("cpu"))
    assert not torch.distributed.is_initialized()


def test_mixed_precision_only_on_cuda():
    assert autocast_dtype("bf16", "cuda") == torch.bfloat16
    assert autocast_dtype("fp16", "cuda") == torch.float16
    assert autocast_dtype("fp32", "cuda") is None
    for device_type in ("cpu", "mps"):
        assert autocast_dtype("bf16", device_type) is None and autocast_dtype("fp16", device_type) is None
    scaler = make_grad_scaler(None)  # fp32 / bf16: the scaler passes the loss and the step through
    assert not scaler.is_enabled()
    loss = torch.tensor(3.0)
    assert scaler.scale(loss) is loss


@pytest.mark.parametrize("command", ["train", "run", "compare", "demo"])
def test_cli_refuses_cuda_here_in_one_line(command, tmp_path, capsys):
    if torch.cuda.is_available():
        pytest.skip("this machine has a GPU")
    ckpt = tmp_path / "x.pt"
    ckpt.write_bytes(b"")
    args = {"train": ["train", "--config", str(REPO_ROOT / "configs" / "train" / "kitti_paper.yaml"), "--data", str(tmp_path),
                      "--out", str(tmp_path / "run")],
            "run": ["run", "--data", str(tmp_path), "--seq", "00", "--checkpoint", str(ckpt), "--mode", "network",
                    "--out", str(tmp_path / "o")],
            "compare": ["compare", "--data", str(tmp_path), "--seqs", "00", "--checkpoint", str(ckpt)],
            "demo": ["demo", "--out", str(tmp_path / "demo"), "--checkpoint", str(ckpt)]}[command]
    assert main([*args, "--device", "cuda"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "--device cuda: no CUDA device is available here" in err, err
