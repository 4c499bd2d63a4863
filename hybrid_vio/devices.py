"""Which device the network runs on: `--device auto|cpu|cuda|cuda:N|mps` of train, run, compare and demo.

auto: the GPU when there is one (CUDA), else the CPU. MPS (Apple) only when asked for by name: nothing here has
been run on it. Under torchrun (WORLD_SIZE > 1) each process takes the GPU of its LOCAL_RANK, so `cuda:N` names no
GPU there (choose the GPUs with CUDA_VISIBLE_DEVICES instead). Asking for a device that is not there is a
HybridVioError: one line, never a fall-back that would train for days on the CPU by surprise.
"""
from __future__ import annotations

import os
import re

from hybrid_vio.errors import HybridVioError

DEVICE_HELP = ("where the network runs: auto (a CUDA GPU when there is one, else the CPU), cpu, cuda, cuda:N "
               "or mps (default: auto)")
_SPEC = re.compile(r"^(auto|cpu|mps|cuda)(?::(\d+))?$")


def add_device_argument(parser) -> None:
    parser.add_argument("--device", default="auto", help=DEVICE_HELP)


def resolve_device(spec: str = "auto", local_rank: int | None = None):
    """The torch.device that `spec` names on this machine.

    local_rank: the process's LOCAL_RANK under torchrun (None: not distributed); auto and cuda then mean
    cuda:local_rank. Raises HybridVioError for an unknown name or a device this machine does not have.
    """
    import torch
    match = _SPEC.match(str(spec).strip().lower())
    if match is None or (match.group(2) is not None and match.group(1) != "cuda"):
        raise HybridVioError(f"--device {spec!r} is not a device; use auto, cpu, cuda, cuda:N or mps")
    kind, index = match.group(1), match.group(2)
    if kind == "auto":
        if not torch.cuda.is_available():
            return torch.device("cpu")
        kind = "cuda"
    if kind == "cpu":
        return torch.device("cpu")
    if kind == "mps":
        mps = getattr(torch.backends, "mps", None)
        if mps is None or not mps.is_available():
            raise HybridVioError("--device mps: no MPS (Apple GPU) device is available here; use --device cpu")
        return torch.device("mps")
    if not torch.cuda.is_available():
        raise HybridVioError(f"--device {spec}: no CUDA device is available here (torch.cuda.is_available() is "
                             "False: no GPU, or a CPU-only PyTorch build); use --device cpu or auto")
    count = torch.cuda.device_count()
    if local_rank is not None:
        if index is not None:
            raise HybridVioError(f"--device {spec}: under torchrun every process uses the GPU of its LOCAL_RANK; "
                                 "pass --device cuda (or auto) and choose GPUs with CUDA_VISIBLE_DEVICES")
        if local_rank >= count:
            raise HybridVioError(f"LOCAL_RANK {local_rank} has no GPU: this machine has {count} CUDA device(s); "
                                 f"run at most {count} processes per node")
        return torch.device("cuda", local_rank)
    n = 0 if index is None else int(index)
    if n >= count:
        raise HybridVioError(f"--device {spec}: this machine has {count} CUDA device(s) (cuda:0..cuda:{count - 1})")
    return torch.device("cuda", n)


def local_rank_from_env() -> int | None:
    """LOCAL_RANK of a torchrun process with WORLD_SIZE > 1, else None."""
    if int(os.environ.get("WORLD_SIZE", "1")) <= 1:
        return None
    return int(os.environ.get("LOCAL_RANK", "0"))


def distributed_backend(device) -> str:
    """nccl for CUDA devices, gloo for everything else (CPU processes, as on this machine)."""
    return "nccl" if device.type == "cuda" else "gloo"
