"""Training of the EMA-VIO network: ADAM, warm-up + cosine learning rate, seeded, checkpointed, resumable, DDP.

A run folder holds:
    config.yaml           the training config and the resolved model config (what this run is)
    checkpoints/last.pt   model + optimizer + scheduler + position in the epoch + RNG, every N steps and per epoch
    checkpoints/best.pt   the weights with the best validation t_rel (validation sequences only, never test)
    metrics.csv           one row per epoch: losses, validation t_rel / r_rel, learning rate, time
    tensorboard/          the same scalars, when the tensorboard package is installed

Resume (`--resume`) restarts at the exact batch after the last checkpoint: the batch order of an epoch is a
permutation drawn from (seed, epoch), and every window's augmentation is drawn from (seed, epoch, window id), so a
run killed and resumed ends with the same weights as one that was not (on CPU, same thread count; on a GPU the
same batches, up to the nondeterminism of its convolution kernels).

Data: windows are read through a `torch.utils.data` DataLoader (`hybrid_vio.train_data`) with `num_workers`
processes, from disk, from memory or from a disk cache of prepared frames (`image_cache`). Device: `--device` (auto: the GPU when there is one);
`precision` bf16 / fp16 runs the visual encoder under autocast on CUDA (fp16 with a gradient scaler).

Data-parallel: under `torchrun --nproc_per_node N -m hybrid_vio train ...` each process takes every N-th sample of
each global batch (gloo on CPU, nccl on GPU, one GPU per process by LOCAL_RANK); gradients are averaged by
DistributedDataParallel. The paper's RMSE is not a mean over windows, so a step's objective depends on how many
chunks its batch is split into (processes x micro_batches): N processes train exactly like one process with
micro_batches N, and a run resumes only with the same product (micro_batches may change to keep it).
"""
from __future__ import annotations

import contextlib
import csv
import dataclasses
import logging
import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np
import torch
import yaml

from hybrid_vio.checkpoint import load_checkpoint, load_network, save_checkpoint
from hybrid_vio.config import load_config, to_dict
from hybrid_vio.errors import HybridVioError
from hybrid_vio.io_utils import atomic_write, check_output_dir
from hybrid_vio.train_data import (Blinding, BlockHoldout, ChunkSampler, WindowDataset, epoch_batches,
                                   make_loader, next_batch)
from hybrid_vio.windows import SequenceArrays

PRECISIONS = ("fp32", "bf16", "fp16")
VARIANCE_SCALE_LEVELS = ("pooled", "every_sequence")
HOLDOUT_SET_PREFIX = "blocks of "  # a calibration set of held-out blocks: "blocks of 00" holds those of 00, 00_w1, ...
MAX_NONFINITE_STEPS = 25
"""Steps in a row whose gradient is not finite before training stops as diverged. fp16's gradient scaler skips a few
such steps by design while it finds its scale; in fp32 / bf16 a run that has gone to NaN stays there."""
FUSION_GRIDS = ("full", "decades")  # hybrid_vio.fusion_fit.GRIDS that train may fit on (not the study grid "correlated")


@dataclass(frozen=True)
class TrainConfig:
    """`hybrid-vio train --config FILE`: what to train on and how."""

    model_config: str
    """Model YAML (configs/model/...), relative to this file's folder or to the working directory."""
    train_seqs: tuple[str, ...]
    """Sequences of --data to train on."""
    val_seqs: tuple[str, ...] = ()
    """Validation sequences: t_rel each epoch, chooses best.pt. Never the test sequences."""
    calibration_seqs: tuple[str, ...] = ()
    """Sequences of the validation folder that best.pt's variance scale is fitted on (empty: val_seqs). The
    validation trajectories rendered in more worlds (07, 07_w1, ...): how large the network's error is against
    its predicted variance depends on the scene, and a scale fitted in one scene is that scene's. Never test or
    training sequences."""
    variance_scale_level: Literal["pooled", "every_sequence"] = "pooled"
    """How the level of the variance scale is set on the calibration sequences: "pooled", 95% of all their errors
    inside the 95% ellipse; "every_sequence", at least 95% inside in each of them (the largest level any one
    needs), so that a scene harder than the average one is covered too (`scale_from_normalised_errors`)."""
    epochs: int = 10
    """Passes over the training windows."""
    batch_size: int = 8
    """Windows per optimizer step (the global batch, split over DDP processes)."""
    lr: float = 1e-3
    """Peak learning rate of ADAM."""
    lr_final_ratio: float = 0.05
    """The cosine schedule decays to lr * lr_final_ratio at the last step."""
    warmup_steps: int = 50
    """Linear warm-up steps."""
    weight_decay: float = 0.0
    """ADAM weight decay."""
    grad_clip_norm: float = 10.0
    """Gradient norm clip (0: none)."""
    seed: int = 0
    """Seed of weights and batch order."""
    window_stride: int = 1
    """Training windows start every window_stride frames."""
    checkpoint_every_steps: int = 100
    """Write checkpoints/last.pt every this many steps (and at each epoch's end)."""
    max_steps_per_epoch: int = 0
    """Cap on steps per epoch (0: all windows)."""
    imu_timing: str = ""
    """Optional KITTI IMU timing file, relative to this file's folder or to the working directory: it overrides
    each sequence's calib.yaml and, for real KITTI without one, the shipped calibration that is the default. The
    fusion fit after training reads the validation data with it too; give `run`, `compare` and `fit-fusion` the
    same file (`--imu-timing`)."""
    blind_probability: float = 0.0
    """Share of training windows in which a run of consecutive frames is blinded (all black, or overexposed by a
    gain of 4-10 and clipped), targets unchanged: the network learns that such frames carry no motion and its
    variance grows there (benchmarks/faults.py). 0: off."""
    reverse_probability: float = 0.0
    """Share of training windows played backwards, the IMU as the reversed motion reads it (gyro negated, accel
    kept, both in reverse order) and the relative poses inverted (`hybrid_vio.augment.reverse_window`). 0: off."""
    photometric_probability: float = 0.0
    """Share of training windows seen through another camera response (gamma), read noise and defocus blur
    (`hybrid_vio.augment.photometric`). 0: off."""
    variance_holdout_share: float = 0.0
    """Share of each training sequence, in blocks of holdout_block_frames frames (the same frames in every world of
    a trajectory), whose windows train only the covariance head and never the means (`train_data.BlockHoldout`).
    The means fit their training windows, so on those the errors are smaller than on motion never seen and a
    covariance head trained there learns too small a variance where the training motion was easy to fit. 0: every
    window trains both, as the paper's loss plus the NLL."""
    calibration_holdout_share: float = 0.0
    """Share of each training sequence, in blocks of holdout_block_frames frames (the same frames in every world),
    that trains nothing: after training, best.pt's variance scale is fitted on these blocks too, next to
    calibration_seqs, each training trajectory's blocks (over all its worlds) as one calibration sequence of
    variance_scale_level. The blocks bring the motion of every training trajectory, unseen by the network, to a
    scale that calibration_seqs alone would fit on one validation trajectory. 0: none (exclusive with
    variance_holdout_share, whose blocks are the same ones)."""
    holdout_block_frames: int = 200
    """Length in frames of the blocks of variance_holdout_share and calibration_holdout_share."""
    micro_batches: int = 1
    """Each process splits its share of a batch into this many chunks and averages their losses (gradient
    accumulation). The paper's RMSE is not a mean over samples, so N DDP processes train exactly like one process
    with micro_batches = N."""
    fit_fusion: bool = False
    """After training, fit the fusion noise model of best.pt on the validation sequences, as `hybrid-vio fit-fusion`
    does (its drift is measured over the devkit's 100-800 m segments, or 10-80 m on shorter sequences: one of them
    must be at least 10 m long, which is checked before training)."""
    fit_fusion_on_blocks: bool = False
    """With fit_fusion and a calibration hold-out: fit on its held-out blocks too, as `hybrid-vio fit-fusion
    --held-out-blocks` does (on KITTI motion about four times the replays of 07 alone)."""
    fusion_grid: Literal["full", "decades"] = "full"
    """The candidates of that fit (`hybrid_vio.fusion_fit.GRIDS`): "full", as `hybrid-vio fit-fusion`; "decades",
    the per-group scales 1, 10, 100, 1000 and no correlated models (66 candidates instead of 222)."""
    num_workers: int = 0
    """DataLoader worker processes that read, resize and augment windows (per training process; 0: in the
    training process itself). Each runs one torch thread."""
    image_cache: Literal["none", "memory", "disk"] = "none"
    """Where training and validation images come from. "none": read from disk (decoded, resized) when a window is
    drawn, so memory does not grow with the dataset. "memory": every prepared image held in memory, read once at
    the start: fastest for small sets (KITTI 00-08 at 192x640 colour would be about 7 GB per process). "disk": as
    "none", but each frame, once prepared, is kept as a raw array in image_cache_dir and read from there (no
    decoding and resizing after the first epoch; 00-08 at 192x640 colour: about 7 GB of disk)."""
    image_cache_dir: str = ""
    """The folder of the "disk" cache (default: OUT/image_cache); may be shared by runs of the same image size."""
    precision: Literal["fp32", "bf16", "fp16"] = "fp32"
    """Mixed precision on CUDA: bf16 or fp16 autocast of the visual encoder (fp16 with a gradient scaler); the rest
    of the network and the loss stay fp32. Off on other devices (a warning says so): fp32 there."""

    def __post_init__(self):
        if not self.train_seqs:
            raise ValueError("train_seqs must name at least one sequence")
        for name in ("epochs", "batch_size", "window_stride", "checkpoint_every_steps", "micro_batches"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.num_workers < 0:
            raise ValueError(f"num_workers must be >= 0, got {self.num_workers}")
        if self.variance_scale_level not in VARIANCE_SCALE_LEVELS:
            raise ValueError(f"variance_scale_level must be one of {', '.join(VARIANCE_SCALE_LEVELS)}, "
                             f"got {self.variance_scale_level!r}")
        if self.fusion_grid not in FUSION_GRIDS:
            raise ValueError(f"fusion_grid must be one of {', '.join(FUSION_GRIDS)}, got {self.fusion_grid!r}")
        if self.image_cache not in ("none", "memory", "disk"):
            raise ValueError(f"image_cache must be none, memory or disk, got {self.image_cache!r}")
        if self.precision not in PRECISIONS:
            raise ValueError(f"precision must be one of {', '.join(PRECISIONS)}, got {self.precision!r}")
        if not 0 <= self.seed < 2 ** 32:
            raise ValueError(f"seed must be in [0, 2**32), got {self.seed}")
        if not 0 < self.lr < 1:
            raise ValueError(f"lr must be in (0, 1), got {self.lr}")
        if not 0 < self.lr_final_ratio <= 1:
            raise ValueError(f"lr_final_ratio must be in (0, 1], got {self.lr_final_ratio}")
        for name in ("warmup_steps", "max_steps_per_epoch"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")
        for name in ("blind_probability", "reverse_probability", "photometric_probability"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"{name} must be in [0, 1], got {getattr(self, name)}")
        for name in ("variance_holdout_share", "calibration_holdout_share"):
            if not 0.0 <= getattr(self, name) <= 0.5:
                raise ValueError(f"{name} must be in [0, 0.5], got {getattr(self, name)}")
        if self.variance_holdout_share > 0 and self.calibration_holdout_share > 0:
            raise ValueError("calibration_holdout_share and variance_holdout_share cannot both be > 0: they would "
                             "hold out the same blocks")
        if not self.val_seqs and (self.fit_fusion or self.calibration_holdout_share > 0):
            # both work on best.pt after the epochs, which a run without validation does not calibrate
            raise ValueError("fit_fusion and calibration_holdout_share need val_seqs (the fusion fit and the "
                             "variance scale run on the validation data)")
        if self.fit_fusion_on_blocks and not (self.fit_fusion and self.calibration_holdout_share > 0):
            raise ValueError("fit_fusion_on_blocks needs fit_fusion: true and calibration_holdout_share > 0")
        if self.holdout_block_frames < 1:
            raise ValueError(f"holdout_block_frames must be >= 1, got {self.holdout_block_frames}")
        if self.weight_decay < 0 or self.grad_clip_norm < 0:
            raise ValueError("weight_decay and grad_clip_norm must be >= 0")


def augmentations(cfg: TrainConfig) -> tuple:
    """The per-window augmentations a config asks for, in the order they apply: the motion first (time reversal),
    then the images (blinding, photometric)."""
    from hybrid_vio.augment import Photometric, TimeReversal
    chosen = [(TimeReversal, cfg.reverse_probability), (Blinding, cfg.blind_probability),
              (Photometric, cfg.photometric_probability)]
    return tuple(kind(p) for kind, p in chosen if p > 0)


def resolve_model_config(train_config_path: Path, cfg: TrainConfig):
    from network.config import ModelConfig
    path = config_relative_file(train_config_path, cfg.model_config, "model_config", "model config")
    return load_config(path, ModelConfig), path


def config_relative_file(train_config_path: Path, name: str, key: str, what: str) -> Path:
    """The file that key `key` of a train config names: relative to the config's folder, else to the working
    directory (an absolute name stays as it is)."""
    for base in (Path(train_config_path).parent, Path.cwd()):
        path = base / name
        if path.is_file():
            return path
    raise HybridVioError(f"{what} {name!r} not found next to the file or in {Path.cwd()}",
                         path=train_config_path, key=key)


# ---------------------------------------------------------------- devices, processes, precision
RUNTIME_FIELDS = ("num_workers", "image_cache", "image_cache_dir")
"""TrainConfig fields that change how data is read, never which windows a step sees: a run may resume with others."""


@dataclass(frozen=True)
class Dist:
    rank: int = 0
    world: int = 1

    @property
    def main(self) -> bool:
        return self.rank == 0


def init_distributed(device_spec: str = "auto") -> tuple[Dist, torch.device]:
    """(this process's rank and the world size, its device). Under torchrun (WORLD_SIZE > 1) the process group is
    started with nccl when the device is a GPU (the one of LOCAL_RANK), else gloo."""
    from hybrid_vio.devices import distributed_backend, local_rank_from_env, resolve_device
    local_rank = local_rank_from_env()
    device = resolve_device(device_spec, local_rank)
    if local_rank is None:
        return Dist(), device
    import torch.distributed as dist
    if device.type == "cuda":
        torch.cuda.set_device(device)
    dist.init_process_group(backend=distributed_backend(device))
    return Dist(dist.get_rank(), dist.get_world_size()), device


def autocast_dtype(precision: str, device_type: str) -> torch.dtype | None:
    """The autocast dtype of `precision` on this device type; None: fp32 (always off the GPU)."""
    if precision == "fp32" or device_type != "cuda":
        return None
    return {"bf16": torch.bfloat16, "fp16": torch.float16}[precision]


def make_grad_scaler(dtype: torch.dtype | None):
    """A gradient scaler, active only for fp16 (bf16 has fp32's range); inactive it passes everything through."""
    enabled = dtype == torch.float16
    if hasattr(torch.amp, "GradScaler"):  # torch >= 2.3
        return torch.amp.GradScaler("cuda", enabled=enabled)
    return torch.cuda.amp.GradScaler(enabled=enabled)  # (its first positional argument is init_scale)


def fit_variance_scale(model, calibration: list, level: str = "pooled") -> np.ndarray:
    """A per-component scale (6,) of the predicted variances, fitted on calibration sets (never on test):
    [(name, [(Sequence, SequenceArrays), ...])], each set one "sequence" of level (`TrainConfig.variance_scale_level`).

    Shape: the mean squared normalised error of each component (makes E[(e / sigma)^2] = 1 there). Level: one
    more factor so that 95% of the calibration errors lie inside the 95% ellipse (chi-square, 6 dof): the errors
    have heavier tails than a Gaussian, and a mean-matched scale leaves too many of them outside.
    """
    return scale_from_normalised_errors([normalised_errors(model, members) for _, members in calibration], level)


def normalised_errors(model, members: list) -> np.ndarray:
    """(N, 6) squared normalised errors e^2 / raw variance of the network's relative poses over all the usable
    pairs of members [(Sequence, SequenceArrays)]."""
    from hybrid_vio.inference import predict_pairs
    from hybrid_vio.uncertainty import pose6_errors
    z2 = []
    for seq, arrays in members:
        pose6, var, _ = predict_pairs(model, arrays)
        err = pose6_errors(pose6, seq.gt)
        ok = np.isfinite(err).all(axis=1)
        z2.append(err[ok] ** 2 / var[ok])
    return np.concatenate(z2) if z2 else np.zeros((0, 6))


def scale_from_normalised_errors(z2_per_seq: list[np.ndarray], level: str = "pooled") -> np.ndarray:
    """The variance scale (6,) of `fit_variance_scale` from each sequence's squared normalised errors (N_i, 6) =
    e^2 / var. level "pooled": 95% of all errors inside the 95% ellipse; "every_sequence": at least 95% of each
    sequence's errors inside (the shape is the pooled one either way)."""
    from scipy.stats import chi2
    if level not in VARIANCE_SCALE_LEVELS:
        raise ValueError(f"level must be one of {', '.join(VARIANCE_SCALE_LEVELS)}, got {level!r}")
    z2_per_seq = [z for z in z2_per_seq if len(z)]
    if not z2_per_seq:
        return np.ones(6)
    shape = np.concatenate(z2_per_seq).mean(axis=0)
    groups = z2_per_seq if level == "every_sequence" else [np.concatenate(z2_per_seq)]
    needed = [float(np.quantile((z / shape).sum(axis=1), 0.95) / chi2.ppf(0.95, 6)) for z in groups]
    return shape * max(1.0, *needed)


def leave_one_set_out(z2: dict, level: str = "pooled", group_of=None) -> dict:
    """Does the variance scale carry over to a set it was not fitted on? {group: share of that group's errors
    inside the 95% ellipse with the scale fitted (`scale_from_normalised_errors`, level) on the sets of all the other
    groups}; z2: {name: (N, 6) e^2 / raw variance}, two groups or more. group_of(name) -> group (default: each set
    its own group): sets of one group leave together, e.g. a trajectory's worlds (`trajectory_of_set`), which share
    its motion and real IMU and so would otherwise calibrate each other."""
    from hybrid_vio.uncertainty import share_in_95_ellipse
    groups = group_sets(z2, group_of)
    if len(groups) < 2:
        raise ValueError(f"leaving one out needs two groups of sets or more, got {list(groups)}")
    return {group: share_in_95_ellipse(np.concatenate([z2[name] for name in names]), scale_from_normalised_errors(
                [z for name, z in z2.items() if name not in names], level))
            for group, names in groups.items()}


def group_sets(names, group_of=None) -> dict:
    """{group: [name, ...]} of the calibration set names, in the order first seen; group_of(name) -> group
    (default: each set its own group; `trajectory_of_set`: by real trajectory)."""
    groups = {}
    for name in names:
        groups.setdefault(group_of(name) if group_of else name, []).append(name)
    return groups


def trajectory_of_set(name: str) -> str:
    """The real trajectory of a calibration set: '07' for '07', '07_w3' and 'blocks of 07'."""
    from hybrid_vio.synthetic.generate import trajectory_name
    return trajectory_name(name.removeprefix(HOLDOUT_SET_PREFIX))


def config_calibration_sets(config_path: str | Path, data: str | Path, model_cfg, val_data=None) -> list:
    """The calibration sets that `train` with this train config fits best.pt's variance scale on, read again:
    [(name, [(Sequence, SequenceArrays)])], its calibration (or validation) sequences from val_data (default: data),
    then the held-out blocks of its training sequences in data (`calibration_holdout_share`), all with the images
    of model_cfg (the checkpoint's). For a diagnosis of a trained checkpoint (benchmarks/covariance_analysis.py)."""
    config_path, data = Path(config_path), Path(data)
    val_data = Path(val_data) if val_data else data
    cfg = load_config(config_path, TrainConfig)
    timing = _imu_timing(config_path, cfg)
    names = _calibration_seqs(cfg, config_path, data, val_data)
    sets = _calibration_set([], names, val_data, model_cfg, timing)
    holdout = BlockHoldout(cfg.calibration_holdout_share, cfg.holdout_block_frames)
    if holdout.share > 0:
        sets += _holdout_groups(load_sequences(data, cfg.train_seqs, model_cfg, timing), holdout)
    return sets


# ---------------------------------------------------------------- the schedule
def lr_factor(step: int, total_steps: int, warmup: int, final_ratio: float) -> float:
    """Linear warm-up to 1, then cosine decay to final_ratio at total_steps."""
    if warmup and step < warmup:
        return (step + 1) / warmup
    progress = min(1.0, (step - warmup) / max(1, total_steps - warmup))
    return final_ratio + (1 - final_ratio) * 0.5 * (1 + math.cos(math.pi * progress))


# ---------------------------------------------------------------- data
def load_sequences(data: Path, names, model_cfg, imu_timing=None, with_images=True, cache="memory", cache_dir=None):
    """[(Sequence, SequenceArrays)] of sequences `names` of a KITTI-layout folder, images in the network's
    channels; cache, cache_dir: see `SequenceArrays.build` ("memory": read now, "none" / "disk": when used).
    imu_timing: a `KittiImuTiming`, or None for the timing that `run` reads each sequence with
    (`datasets.kitti_imu_timing`), so that the network trains on the IMU timing it runs on."""
    from hybrid_vio.datasets import kitti_imu_timing
    from hybrid_vio.datasets.kitti import load_kitti_odometry
    v = model_cfg.visual
    out = []
    for name in names:
        seq = load_kitti_odometry(data, name, imu_timing=kitti_imu_timing(data, name, imu_timing),
                                  with_images=with_images, image_channels=v.image_channels)
        out.append((seq, SequenceArrays.build(seq, v.image_height, v.image_width, model_cfg.inertial.n_imu,
                                              channels=v.image_channels, cache=cache, cache_dir=cache_dir)))
    return out


def data_fingerprint(loaded) -> dict:
    """{name: digest} of sequences [(Sequence, SequenceArrays)]: a hash of the frame times, the ground truth, the IMU
    and the first image file's bytes (another world of the same motion has other images), so that --resume can tell
    that --data is the run's data even after the folder moved."""
    import hashlib
    out = {}
    for seq, _ in loaded:
        digest = hashlib.sha256(seq.cam_t_s.tobytes())
        if seq.gt is not None:
            digest.update(np.ascontiguousarray(seq.gt.poses).tobytes())
        if seq.imu is not None:
            for array in (seq.imu.t_s, seq.imu.gyro_rad_s, seq.imu.accel_m_s2):
                digest.update(np.ascontiguousarray(array).tobytes())
        first_image = next((path for path in getattr(seq.images, "paths", ()) if path.is_file()), None)
        if first_image is not None:
            digest.update(first_image.read_bytes())
        out[seq.name] = digest.hexdigest()[:16]
    return out


def run_fingerprint(train_set, val_set) -> dict:
    """{"train/NAME" or "val/NAME": digest} (`data_fingerprint`): a training and a validation sequence may share
    a name (two folders). A process of a data-parallel run other than the main one has no validation set."""
    return {f"{role}/{name}": digest for role, loaded in (("train", train_set), ("val", val_set))
            for name, digest in data_fingerprint(loaded).items()}


def _check_resumed_data(saved: dict | None, now: dict, folders: dict, out: Path) -> None:
    """Refuse to resume the run in `out` on sequences that differ from those it was trained on (`run_fingerprint`;
    folders: {"train": --data, "val": --val-data}; a checkpoint older than the fingerprint is not checked)."""
    if not saved:
        return
    for key, digest in now.items():
        if saved.get(key) not in (None, digest):
            role, name = key.split("/", 1)
            raise HybridVioError(f"--resume: {'training' if role == 'train' else 'validation'} sequence {name} of "
                                 f"{folders[role]} is not the one the run in {out} was trained on (other frame "
                                 "times, poses, IMU or images); resume with that run's --data and --val-data")


# ---------------------------------------------------------------- validation
def validate(model, val_data) -> dict:
    """Devkit t_rel / r_rel (all segments of all validation sequences together) of the network's dead-reckoned
    trajectories, and the per-frame translation RPE (m), which also exists for sequences shorter than 100 m."""
    from hybrid_vio.inference import compose_network_trajectory, predict_pairs
    from hybrid_vio.metrics import KittiSegmentErrors, kitti_relative_errors, rpe
    parts, rpes = [], []
    for seq, arrays in val_data:
        pose6, _, _ = predict_pairs(model, arrays)
        est = compose_network_trajectory(seq.cam_t_s, pose6, seq.gt.poses[0])
        parts.append(kitti_relative_errors(seq.gt, est))
        rpes.append(rpe(seq.gt, est).trans_m)
    total = KittiSegmentErrors.concatenate(parts)
    return {"val_t_rel_pct": total.t_rel_pct, "val_r_rel_deg_per_100m": total.r_rel_deg_per_100m,
            "val_rpe_trans_m": float(np.mean(rpes))}


# ---------------------------------------------------------------- the loop
METRIC_FIELDS = ["epoch", "global_step", "loss", "loss_frame", "loss_seq", "loss_nll", "val_t_rel_pct",
                 "val_r_rel_deg_per_100m", "val_rpe_trans_m", "lr", "elapsed_s"]


def train(config_path: str | Path, data: str | Path, out: str | Path, resume: bool = False,
          show_progress: bool = True, stop_after_steps: int | None = None, val_data: str | Path | None = None,
          device: str = "auto", max_steps: int | None = None) -> dict:
    """Train per the config; returns the last epoch's metrics row (or {"stopped_at_step": N}); {} in the other
    processes of a data-parallel run.

    val_data: the folder of the validation sequences (default: data). device: auto, cpu, cuda, cuda:N or mps
    (`hybrid_vio.devices`). max_steps: stop once the run has made this many optimizer steps, with
    checkpoints/last.pt written there (smoke runs; --resume continues). stop_after_steps: stop there without
    writing anything (tests of resume: a crash).
    """
    config_path, data, out = Path(config_path), Path(data), Path(out)
    val_data = data if val_data is None else Path(val_data)
    cfg = load_config(config_path, TrainConfig)
    _check_arguments(cfg, config_path, data, val_data, max_steps)
    model_cfg, model_cfg_path = resolve_model_config(config_path, cfg)
    dist, device = init_distributed(device)
    if not dist.main:  # the other processes of a data-parallel run would repeat the main one's messages
        logging.getLogger("hybrid_vio").setLevel(logging.ERROR)
    if cfg.batch_size % (dist.world * cfg.micro_batches):
        raise HybridVioError(f"batch_size {cfg.batch_size} is not divisible by {dist.world} processes x "
                             f"{cfg.micro_batches} micro-batches", path=config_path, key="batch_size")
    ckpt_dir = out / "checkpoints"
    last_path = ckpt_dir / "last.pt"
    check_output_dir(out)
    if not resume and last_path.exists():
        raise HybridVioError(f"{out} already holds a run; use --resume to continue it or choose another --out")
    chunks = dist.world * cfg.micro_batches
    resumed = _resumable(last_path, cfg, model_cfg, out, chunks) if resume else None
    from hybrid_vio.datasets.kitti import check_sequences_exist
    check_sequences_exist(data, cfg.train_seqs, "train_seqs: sequence", path=config_path, key="train_seqs")
    check_sequences_exist(val_data, cfg.val_seqs, "val_seqs: sequence", path=config_path, key="val_seqs")
    calibration_seqs = _calibration_seqs(cfg, config_path, data, val_data)

    model, optimizer, dtype, scaler = _model_and_optimizer(cfg, model_cfg, device)
    timing = _imu_timing(config_path, cfg)
    train_set, dataset, holdout_groups, val_set = _training_data(cfg, model_cfg, config_path, data, val_data, out,
                                                                 timing, dist)
    scheduler, total_steps = _scheduler(optimizer, cfg, len(dataset))

    fingerprint = run_fingerprint(train_set, val_set)
    state = {"epoch": 0, "step_in_epoch": 0, "global_step": 0, "best_val": float("inf"), "best_kind": None,
             "history": [], "model_config": to_dict(model_cfg), "data_fingerprint": fingerprint,
             "chunks_per_batch": chunks, "elapsed_s": 0.0, "nonfinite_steps": 0}
    if resume:
        _check_resumed_data(resumed.get("data_fingerprint"), fingerprint, {"train": data, "val": val_data}, out)
        state = dict(_restore(resumed, model, optimizer, scheduler, scaler), data_fingerprint=fingerprint,
                     chunks_per_batch=chunks)
        if max_steps is not None and state["global_step"] >= max_steps:  # nothing left to do: not one step more
            _finish_distributed(dist)
            return {"stopped_at_step": state["global_step"]} if dist.main else {}
    elif dist.main:
        _write_run_config(out, cfg, model_cfg, model_cfg_path)

    ddp_model = _data_parallel(model, dist, device)
    sampler = ChunkSampler(dist.rank, dist.world, cfg.micro_batches)
    loader = make_loader(dataset, sampler, cfg.num_workers, pin_memory=device.type == "cuda")
    start_time = time.time() - state["elapsed_s"]  # a resumed run's clock goes on from its last checkpoint

    def save_last():
        state["elapsed_s"] = time.time() - start_time
        _save_last(last_path, model, optimizer, scheduler, scaler, cfg, state)
    logger = _TensorBoard(out / "tensorboard") if dist.main else None
    progress = _progress(total_steps, state["global_step"], show_progress and dist.main)
    row = {}
    for epoch in range(state["epoch"], cfg.epochs):
        model.train()
        batches = epoch_batches(len(dataset), cfg.batch_size, cfg.seed, epoch, cfg.max_steps_per_epoch)
        sums, done_in_epoch = _epoch_sums_so_far(state)
        sampler.set_epoch(epoch, batches, state["step_in_epoch"])
        chunks = iter(loader)
        try:
            for step in range(state["step_in_epoch"], len(batches)):
                micro = [next_batch(chunks) for _ in range(cfg.micro_batches)]
                terms, finite = _optimizer_step(ddp_model, micro, optimizer, scheduler, scaler, dtype, device,
                                                cfg, model_cfg, dist)
                # steps in a row with a non-finite gradient, across epochs and resumes
                state["nonfinite_steps"] = _check_divergence(state["nonfinite_steps"], finite, epoch, step, state,
                                                             last_path)
                if finite:
                    for k in sums:
                        sums[k] += float(terms[k])
                    done_in_epoch += 1
                state.update(epoch=epoch, step_in_epoch=step + 1, global_step=state["global_step"] + 1,
                             epoch_sums=dict(sums), epoch_done=done_in_epoch)
                _show_step(progress, epoch, float(terms["total"]), cfg.batch_size)
                at_max = max_steps is not None and state["global_step"] >= max_steps
                if dist.main and (at_max or state["global_step"] % cfg.checkpoint_every_steps == 0):
                    save_last()
                if at_max or (stop_after_steps is not None and state["global_step"] >= stop_after_steps):
                    if progress is not None:
                        progress.close()
                    _finish_distributed(dist)
                    return {"stopped_at_step": state["global_step"]} if dist.main else {}
        finally:
            _stop_workers(chunks)
        state.update(epoch=epoch + 1, step_in_epoch=0, epoch_sums={}, epoch_done=0)
        if dist.main:
            row = _end_of_epoch(out, model, val_set, sums, done_in_epoch, epoch, state, optimizer, start_time,
                                logger)
            save_last()
        if dist.world > 1:
            torch.distributed.barrier()
    if progress is not None:
        progress.close()
    if logger is not None:
        logger.close()
    if dist.main and val_set and (ckpt_dir / "best.pt").is_file():
        calibration_set = _calibration_set(val_set, calibration_seqs, val_data, model_cfg, timing)
        _calibrate_best(ckpt_dir / "best.pt", calibration_set + holdout_groups, device, cfg.variance_scale_level)
        _record_validation(ckpt_dir / "best.pt", val_data, cfg, data)
        if cfg.fit_fusion:
            _fit_fusion_of_best(ckpt_dir / "best.pt", cfg, config_path, data, val_data, show_progress)
    _finish_distributed(dist)
    if not dist.main:  # the main process reports the run
        return {}
    return row or (state["history"][-1] if state["history"] else {})  # resumed after the last epoch: its row


def _data_parallel(model, dist: Dist, device: torch.device):
    """The model as the training steps call it: wrapped for data-parallel gradients in a run of several
    processes, itself otherwise."""
    if dist.world == 1:
        return model
    from torch.nn.parallel import DistributedDataParallel
    return DistributedDataParallel(model, device_ids=[device.index] if device.type == "cuda" else None)


def _epoch_sums_so_far(state: dict) -> tuple[dict, int]:
    """The epoch's summed loss terms and its number of finite steps: zero, or a resumed epoch's so far."""
    if state["step_in_epoch"] and state.get("epoch_sums"):
        return dict(state["epoch_sums"]), int(state["epoch_done"])
    return {k: 0.0 for k in ("total", "frame", "seq", "nll")}, 0


def _check_arguments(cfg: TrainConfig, config_path: Path, data: Path, val_data: Path, max_steps: int | None
                     ) -> None:
    for folder, flag in ((data, "--data"), (val_data, "--val-data")):
        if not folder.is_dir():
            raise HybridVioError(f"{flag}: no such folder", path=folder)
    _refuse_training_seqs(cfg, "val_seqs", config_path, data, val_data)
    if max_steps is not None and max_steps < 1:
        raise HybridVioError(f"--max-steps must be >= 1, got {max_steps}")


def _training_data(cfg: TrainConfig, model_cfg, config_path: Path, data: Path, val_data: Path, out: Path, timing,
                   dist: Dist) -> tuple[list, WindowDataset, list, list]:
    """The loaded training sequences, their windows, the held-out blocks' calibration groups and the loaded
    validation sequences (main process only: the others do not validate)."""
    cache_dir = Path(cfg.image_cache_dir) if cfg.image_cache_dir else out / "image_cache"
    train_set = load_sequences(data, cfg.train_seqs, model_cfg, timing, cache=cfg.image_cache, cache_dir=cache_dir)
    calibration_holdout = BlockHoldout(cfg.calibration_holdout_share, cfg.holdout_block_frames)
    dataset = WindowDataset([a for _, a in train_set], model_cfg.seq_len, cfg.window_stride, cfg.seed,
                            augmentations(cfg), BlockHoldout(cfg.variance_holdout_share, cfg.holdout_block_frames),
                            calibration_holdout)
    holdout_groups = _holdout_groups(train_set, calibration_holdout)
    if (cfg.variance_holdout_share > 0 and not any(dataset.variance_only)) or \
            (cfg.calibration_holdout_share > 0 and not holdout_groups):
        raise HybridVioError(f"no held-out window: blocks of {cfg.holdout_block_frames} frames hold no window of "
                             f"{model_cfg.seq_len} pairs, or no training sequence is long enough",
                             path=config_path, key="holdout_block_frames")
    val_set = load_sequences(val_data, cfg.val_seqs, model_cfg, timing, cache=cfg.image_cache,
                             cache_dir=cache_dir) if dist.main else []
    if cfg.fit_fusion and not cfg.fit_fusion_on_blocks and dist.main:  # before the epochs, not after them
        _check_fusion_fit_possible(val_set, config_path)
    return train_set, dataset, holdout_groups, val_set


def _scheduler(optimizer, cfg: TrainConfig, n_windows: int):
    """The learning-rate schedule over the whole run, and the run's number of optimizer steps."""
    steps_per_epoch = len(epoch_batches(n_windows, cfg.batch_size, cfg.seed, 0, cfg.max_steps_per_epoch))
    if steps_per_epoch == 0:
        raise HybridVioError(f"{n_windows} training windows are fewer than one batch of {cfg.batch_size}")
    total_steps = steps_per_epoch * cfg.epochs
    scheduler = torch.optim.lr_scheduler.LambdaLR(
        optimizer, lambda s: lr_factor(s, total_steps, cfg.warmup_steps, cfg.lr_final_ratio))
    return scheduler, total_steps


def _optimizer_step(ddp_model, micro: list, optimizer, scheduler, scaler, dtype, device, cfg: TrainConfig,
                    model_cfg, dist: Dist) -> tuple[dict, bool]:
    """One optimizer step over the micro-batches of a batch: the loss terms (averaged over processes) and whether
    the gradient was finite (a non-finite one is not applied)."""
    from network.loss import vio_loss
    optimizer.zero_grad(set_to_none=True)
    terms = _accumulate_gradients(ddp_model, micro, device, vio_loss, model_cfg.loss, dtype, scaler,
                                  variance_holdout=cfg.variance_holdout_share > 0)
    terms = _mean_over_processes(terms, dist)
    scaler.unscale_(optimizer)  # (inactive scaler: nothing to undo)
    # the norm of the all-reduced gradient: every rank takes the same decision on it
    # (a DistributedDataParallel's parameters are its module's)
    grad_norm = torch.nn.utils.clip_grad_norm_(ddp_model.parameters(), cfg.grad_clip_norm or math.inf)
    finite = bool(torch.isfinite(grad_norm))
    if finite or scaler.is_enabled():
        scaler.step(optimizer)  # (an active scaler skips a non-finite step itself and lowers its scale)
    scaler.update()
    scheduler.step()
    return terms, finite


def _show_step(progress, epoch: int, loss: float, batch_size: int) -> None:
    if progress is None:
        return
    rate = progress.format_dict.get("rate") or 0.0
    # refresh=False: the bar shows it at its next refresh; a refresh per step would write a log line per step off
    # a terminal
    progress.set_postfix(epoch=epoch, loss=f"{loss:.4f}", samples_s=f"{rate * batch_size:.1f}", refresh=False)
    progress.update(1)


def _fit_fusion_of_best(best: Path, cfg: TrainConfig, config_path: Path, data: Path, val_data: Path,
                        show_progress: bool) -> None:
    from hybrid_vio.fusion_fit import GRIDS, fit_checkpoint, format_table
    # in as many processes as training had threads: the cores are free now
    _, table = fit_checkpoint(best, val_data, progress=show_progress, grid=GRIDS[cfg.fusion_grid],
                              jobs=torch.get_num_threads(), blocks=cfg.fit_fusion_on_blocks, train_data=data,
                              imu_timing=_imu_timing_file(config_path, cfg))
    logging.getLogger(__name__).info("fusion noise models on the validation sequences:\n" + format_table(table))


def _check_fusion_fit_possible(val_set, config_path: Path) -> None:
    from hybrid_vio.fusion_fit import segment_lengths_of
    try:
        segment_lengths_of([seq.gt for seq, _ in val_set])
    except HybridVioError as err:
        raise HybridVioError(f"fit_fusion: {err.what}", path=config_path, key="fit_fusion") from None


def _refuse_training_seqs(cfg: TrainConfig, key: str, config_path: Path, data: Path, val_data: Path) -> None:
    """A validation-side sequence list (`key` of cfg) must not name training sequences of the same folder."""
    overlap = set(cfg.train_seqs) & set(getattr(cfg, key))
    if overlap and val_data.resolve() == data.resolve():
        raise HybridVioError(f"sequences {sorted(overlap)} of {data} are in both train_seqs and {key}",
                             path=config_path, key=key)


def _calibration_seqs(cfg: TrainConfig, config_path: Path, data: Path, val_data: Path) -> tuple[str, ...]:
    """The sequences the variance scale is fitted on (`TrainConfig.calibration_seqs`), checked before training."""
    if not cfg.calibration_seqs:
        return cfg.val_seqs
    if not cfg.val_seqs:
        raise HybridVioError("calibration_seqs needs val_seqs (there is no best.pt to calibrate without them)",
                             path=config_path, key="calibration_seqs")
    _refuse_training_seqs(cfg, "calibration_seqs", config_path, data, val_data)
    from hybrid_vio.datasets.kitti import check_sequences_exist
    check_sequences_exist(val_data, cfg.calibration_seqs, "calibration_seqs: sequence", path=config_path,
                          key="calibration_seqs")
    return cfg.calibration_seqs


def _imu_timing_file(config_path: Path, cfg: TrainConfig) -> Path | None:
    """The file of cfg.imu_timing (found as `config_relative_file` finds it), or None."""
    if not cfg.imu_timing:
        return None
    return config_relative_file(config_path, cfg.imu_timing, "imu_timing", "IMU timing file")


def _imu_timing(config_path: Path, cfg: TrainConfig):
    """The KITTI IMU timing of cfg.imu_timing, or None."""
    path = _imu_timing_file(config_path, cfg)
    from hybrid_vio.datasets.kitti import load_imu_timing
    return None if path is None else load_imu_timing(path)


def _calibration_set(val_set, names, val_data: Path, model_cfg, timing) -> list:
    """The calibration sets of `fit_variance_scale`, one per sequence of `names`, in that order: the validation
    sequences already loaded are reused, the others read from val_data."""
    loaded = {seq.name: (seq, arrays) for seq, arrays in val_set}
    missing = [name for name in names if name not in loaded]
    loaded.update((seq.name, (seq, arrays)) for seq, arrays in load_sequences(val_data, missing, model_cfg, timing))
    return [(name, [loaded[name]]) for name in names]


def _holdout_groups(train_set, holdout: BlockHoldout) -> list:
    """The calibration sets of a calibration hold-out: per training trajectory, the held-out blocks of all its worlds
    ('00', '00_w1', ... together, as 'blocks of 00'); a trajectory without a usable held-out pair has none."""
    from hybrid_vio.synthetic.generate import trajectory_name
    if holdout.share <= 0:
        return []
    groups = {}
    for seq, arrays in train_set:
        blocks = holdout.blocks_only(arrays)
        if blocks.pair_ok.any():
            groups.setdefault(HOLDOUT_SET_PREFIX + trajectory_name(seq.name), []).append((seq, blocks))
    return list(groups.items())


def _record_validation(path: Path, val_data: Path, cfg: TrainConfig, data: Path) -> None:
    """Store which sequences validated this checkpoint, and of which the calibration hold-out kept blocks out (their
    fingerprints): fit-fusion refuses any other."""
    from hybrid_vio.fusion_fit import holdout_record, validation_record
    best = load_checkpoint(path)
    best["validation"] = validation_record(val_data, cfg.val_seqs)
    if cfg.calibration_holdout_share > 0:
        best["calibration_holdout"] = holdout_record(data, cfg.train_seqs, cfg.calibration_holdout_share,
                                                     cfg.holdout_block_frames)
    save_checkpoint(path, {k: v for k, v in best.items() if k not in ("format", "version")})


def _model_and_optimizer(cfg: TrainConfig, model_cfg, device: torch.device):
    """(model on device, Adam, autocast dtype or None, gradient scaler). The weights are drawn on the CPU from the
    seed, so every device starts from the same network."""
    from network.model import build_model
    torch.manual_seed(cfg.seed)
    model = build_model(model_cfg).to(device)
    optimizer = torch.optim.Adam(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    dtype = autocast_dtype(cfg.precision, device.type)
    if cfg.precision != "fp32" and dtype is None:
        logging.getLogger(__name__).warning(f"precision {cfg.precision} applies on CUDA only; training in fp32 on "
                                            f"{device}")
    if device.type == "cuda":
        torch.backends.cudnn.benchmark = True  # fixed input sizes: let cuDNN pick its fastest kernels once
    return model, optimizer, dtype, make_grad_scaler(dtype)


def _stop_workers(chunks) -> None:
    """Shut a DataLoader iterator's worker processes down now (an early return would leave it to the GC)."""
    shutdown = getattr(chunks, "_shutdown_workers", None)
    if shutdown is not None:
        shutdown()


def _finish_distributed(dist: Dist) -> None:
    if dist.world > 1:
        torch.distributed.destroy_process_group()


def _calibrate_best(path: Path, calibration: list, device: str | torch.device = "cpu", level: str = "pooled") -> None:
    """Store the variance scale fitted on the calibration sets of `fit_variance_scale` in best.pt, with their names
    and the level rule, and log each set's share inside the 95% ellipse with it."""
    from hybrid_vio.uncertainty import share_in_95_ellipse
    best = load_checkpoint(path)
    net = load_network(path, device, expect_fusion_noise=False)
    z2 = [normalised_errors(net.model, members) for _, members in calibration]
    scale = scale_from_normalised_errors(z2, level)
    best["variance_scale"] = [float(v) for v in scale]
    best["variance_scale_seqs"] = [name for name, _ in calibration]
    best["variance_scale_level"] = level
    save_checkpoint(path, {k: v for k, v in best.items() if k not in ("format", "version")})
    shares = ", ".join(f"{name} {100 * share_in_95_ellipse(z, scale):.1f}% of {len(z)}"
                       for (name, _), z in zip(calibration, z2))
    log = logging.getLogger(__name__)
    log.info(f"variance scale {np.round(scale, 3).tolist()} ({level}); inside the 95% ellipse with it: {shares}")
    named = {name: z for (name, _), z in zip(calibration, z2)}
    if len(group_sets(named, trajectory_of_set)) > 1:
        left_out = leave_one_set_out(named, level, trajectory_of_set)
        log.info("each calibration trajectory left out in turn (all its sets), inside the 95% ellipse with the "
                 "scale fitted on the others: " + ", ".join(f"{name} {100 * share:.1f}%"
                                                            for name, share in left_out.items()))


def _accumulate_gradients(model, batches, device, loss_fn, loss_cfg, dtype=None, scaler=None,
                          variance_holdout: bool = False) -> dict:
    """Backward the mean of the micro-batch losses (batches: `train_data.Batch`es); returns the mean loss terms.
    dtype: autocast dtype of the forward pass (None: fp32); scaler: the gradient scaler; variance_holdout: the
    batches' variance_only flags split the loss (without a variance hold-out every window trains the NLL too, and
    the flags, all False, are not passed on). Under DDP the gradients are all-reduced once, after the last
    micro-batch."""
    terms_sum = {}
    n = len(batches)
    for c, batch in enumerate(batches):
        images, imu, target, variance_only = batch.to(device)
        accumulate_only = c < n - 1 and hasattr(model, "no_sync")
        with model.no_sync() if accumulate_only else contextlib.nullcontext():
            with torch.autocast(device_type=device.type, dtype=dtype) if dtype is not None else \
                    contextlib.nullcontext():  # (torch.autocast would refuse a device type it has no autocast for)
                pose, logvar = model(images, imu)
            terms = loss_fn(pose.float(), logvar.float(), target, loss_cfg,
                            variance_only if variance_holdout else None)
            loss = terms["total"] / n
            (scaler.scale(loss) if scaler is not None else loss).backward()
        for k, v in terms.items():
            terms_sum[k] = terms_sum.get(k, 0.0) + v.detach() / n
    return terms_sum


def _mean_over_processes(terms: dict, dist: Dist) -> dict:
    """The loss terms of a step averaged over the processes of a data-parallel run (each holds its shard's), so
    that metrics.csv and the best-epoch score see the whole batch; one process: terms as they are."""
    if dist.world == 1:
        return terms
    keys = sorted(terms)
    values = torch.stack([terms[k].float() for k in keys])
    torch.distributed.all_reduce(values)
    return dict(zip(keys, values / dist.world))


SCORE_KINDS = ("val_t_rel_pct", "val_rpe_trans_m", "loss")
"""What chooses best.pt, in order of preference: validation t_rel; per-frame RPE where the validation sequences are
shorter than the devkit's 100 m segments; the training loss without validation. Scores of different kinds are never
compared: an epoch whose preferred figure is not finite does not become best by a lesser one."""


def _epoch_score(row: dict) -> tuple[int, float] | None:
    """(kind, value) of an epoch's row: the first finite figure of SCORE_KINDS; None if none is."""
    return next(((k, row[key]) for k, key in enumerate(SCORE_KINDS) if np.isfinite(row[key])), None)


def _is_better(score: tuple[int, float], state: dict) -> bool:
    kind, value = score
    best_kind = state.get("best_kind")
    if best_kind is None:  # the first score (or a checkpoint from before kinds): by value
        return value < state["best_val"]
    return kind < best_kind or (kind == best_kind and value < state["best_val"])


def _end_of_epoch(out, model, val_data, sums, n, epoch, state, optimizer, start_time, logger) -> dict:
    model.eval()
    val = validate(model, val_data) if val_data else {"val_t_rel_pct": float("nan"),
                                                       "val_r_rel_deg_per_100m": float("nan"),
                                                       "val_rpe_trans_m": float("nan")}
    row = {"epoch": epoch, "global_step": state["global_step"],
           **{f"loss{'' if k == 'total' else '_' + k}": v / n if n else float("nan") for k, v in sums.items()},
           **val, "lr": optimizer.param_groups[0]["lr"], "elapsed_s": round(time.time() - start_time, 1)}
    state["history"].append(row)
    score = _epoch_score(row)
    if score is None:  # every step skipped (an fp16 scaler still finding its scale) and no validation: no best yet
        logging.getLogger(__name__).warning(f"epoch {epoch}: no finite score (every step was skipped as not finite "
                                            "and there is no validation); best.pt not updated")
    elif _is_better(score, state):
        state["best_kind"], state["best_val"] = score
        save_checkpoint(out / "checkpoints" / "best.pt", {"model": model.state_dict(),
                                                         "model_config": state["model_config"],
                                                         "epoch": epoch, "score": score[1],
                                                         "score_kind": SCORE_KINDS[score[0]]})
    _write_metrics(out / "metrics.csv", state["history"])
    if logger is not None:
        logger.log(row)
    return row


def _check_divergence(count: int, finite: bool, epoch: int, step: int, state: dict, last_path: Path) -> int:
    """The count of steps in a row with a non-finite gradient (each one skipped) after this step; stops the run
    with a HybridVioError, naming the last checkpoint's step, when it reaches MAX_NONFINITE_STEPS."""
    count = 0 if finite else count + 1
    if count >= MAX_NONFINITE_STEPS:
        kept = f"; {last_path} holds step {load_checkpoint(last_path)['global_step']}" \
            if last_path.is_file() else ""
        raise HybridVioError(f"the training diverged: the gradient was not finite for {count} steps in a row (epoch "
                             f"{epoch}, step {step}){kept}; lower lr or grad_clip_norm (then --resume from there, or "
                             "start again)")
    return count


def _save_last(path, model, optimizer, scheduler, scaler, cfg, state) -> None:
    save_checkpoint(path, {"model": model.state_dict(), "optimizer": optimizer.state_dict(),
                           "scheduler": scheduler.state_dict(), "grad_scaler": scaler.state_dict(),
                           "rng": torch.get_rng_state(), "train_config": to_dict(cfg),
                           **{k: v for k, v in state.items()}})


def same_training(saved: dict, cfg: TrainConfig, ignore: tuple[str, ...] = ()) -> bool:
    """Whether a checkpoint's train_config describes the run of cfg: RUNTIME_FIELDS and `ignore` may differ, and a
    field the checkpoint predates counts as its default."""
    defaults = {f.name: list(f.default) if isinstance(f.default, tuple) else f.default
                for f in dataclasses.fields(TrainConfig) if f.default is not dataclasses.MISSING}
    skip = set(RUNTIME_FIELDS) | set(ignore)
    return all(saved.get(k, defaults.get(k)) == v for k, v in to_dict(cfg).items() if k not in skip)


def _resumable(path: Path, cfg, model_cfg, out: Path, chunks: int) -> dict:
    """The checkpoint to resume from, checked before any work: it exists, it was made with these configs (up to
    RUNTIME_FIELDS and micro_batches), its batches were split into as many chunks (processes x micro_batches), and
    the run is not finished (a finished run is reported with its last metrics)."""
    if not path.is_file():
        raise HybridVioError(f"--resume: {out} holds no run to resume (no checkpoints/last.pt)", path=path)
    ckpt = load_checkpoint(path)
    saved = ckpt.get("train_config") or {}
    if ckpt.get("model_config") != to_dict(model_cfg) or not same_training(saved, cfg, ignore=("micro_batches",)):
        raise HybridVioError("the checkpoint was made with another training or model config; resume with the "
                             "config of that run (its config.yaml)", path=path)
    saved_chunks = ckpt.get("chunks_per_batch")  # None: a checkpoint from before it was kept (processes unknown)
    if saved_chunks is not None and saved_chunks != chunks:
        raise HybridVioError(f"the run split each batch into {saved_chunks} chunks (processes x micro_batches), "
                             f"this one into {chunks}: the loss of a step would change (the RMSE is not a mean over "
                             f"windows); resume with processes x micro_batches = {saved_chunks}", path=path)
    if ckpt.get("epoch", 0) >= cfg.epochs and not ckpt.get("step_in_epoch") and _post_training_done(path, cfg):
        last = (ckpt.get("history") or [{}])[-1]
        raise HybridVioError(f"--resume: the run in {out} is already finished ({cfg.epochs} of {cfg.epochs} "
                             f"epochs; {_metrics_line(last)}); nothing to resume")
    return ckpt


def _post_training_done(last_path: Path, cfg) -> bool:
    """Whether the steps after the last epoch (variance scale, validation record, calibration hold-out record,
    fusion noise model in best.pt) were all done: a run killed during or between them resumes to finish them."""
    best = last_path.parent / "best.pt"
    if not cfg.val_seqs or not best.is_file():
        return True
    stored = load_checkpoint(best)
    needed = ["variance_scale", "validation"] + (["calibration_holdout"] if cfg.calibration_holdout_share > 0 else []) \
        + (["fusion_noise"] if cfg.fit_fusion else [])
    return all(key in stored for key in needed)


def _metrics_line(row: dict) -> str:
    """An epoch's metrics row as words: 'metrics.csv epoch 5: loss 0.1234, validation t_rel 6.87 %, r_rel ...'."""
    def number(key, digits):
        value = row.get(key)
        return "-" if value is None or not np.isfinite(value) else f"{value:.{digits}f}"
    return (f"metrics.csv epoch {row.get('epoch', '-')}: loss {number('loss', 4)}, validation t_rel "
            f"{number('val_t_rel_pct', 2)} %, r_rel {number('val_r_rel_deg_per_100m', 2)} deg/100 m")


def _restore(ckpt: dict, model, optimizer, scheduler, scaler) -> dict:
    model.load_state_dict(ckpt["model"])
    optimizer.load_state_dict(ckpt["optimizer"])  # moves the optimizer state onto the parameters' device
    scheduler.load_state_dict(ckpt["scheduler"])
    if ckpt.get("grad_scaler"):
        scaler.load_state_dict(ckpt["grad_scaler"])
    torch.set_rng_state(ckpt["rng"])
    state = {k: ckpt[k] for k in ("epoch", "step_in_epoch", "global_step", "best_val", "history", "model_config")}
    state.update(epoch_sums=ckpt.get("epoch_sums", {}), epoch_done=ckpt.get("epoch_done", 0),
                 best_kind=ckpt.get("best_kind"), elapsed_s=float(ckpt.get("elapsed_s", 0.0)),
                 nonfinite_steps=int(ckpt.get("nonfinite_steps", 0)))
    return state


def _write_run_config(out: Path, cfg, model_cfg, model_cfg_path) -> None:
    with atomic_write(out / "config.yaml") as handle:
        yaml.safe_dump({"train": to_dict(cfg), "model_config_file": str(model_cfg_path),
                        "model": to_dict(model_cfg)}, handle, sort_keys=False)


def _write_metrics(path: Path, history: list[dict]) -> None:
    with atomic_write(path) as handle:
        writer = csv.DictWriter(handle, fieldnames=METRIC_FIELDS)
        writer.writeheader()
        for row in history:
            writer.writerow({k: row.get(k) for k in METRIC_FIELDS})


def _progress(total: int, initial: int, enabled: bool):
    from hybrid_vio.progress import progress_bar
    return progress_bar(total, "train", unit="step", initial=initial, enabled=enabled)


class _TensorBoard:
    """SummaryWriter when tensorboard is installed, else nothing (it is optional)."""

    def __init__(self, folder: Path):
        try:
            from torch.utils.tensorboard import SummaryWriter
            self.writer = SummaryWriter(str(folder))
        except ImportError:
            self.writer = None

    def log(self, row: dict) -> None:
        if self.writer is None:
            return
        for key, value in row.items():
            if key not in ("epoch", "global_step") and value is not None and np.isfinite(value):
                self.writer.add_scalar(key, value, row["global_step"])

    def close(self) -> None:
        if self.writer is not None:
            self.writer.close()
