"""Training of the EMA-VIO network: ADAM, warm-up + cosine learning rate, seeded, checkpointed, resumable, DDP.

A run folder holds:
    config.yaml           the training config and the resolved model config (what this run is)
    checkpoints/last.pt   model + optimizer + scheduler + position in the epoch + RNG, every N steps and per epoch
    checkpoints/best.pt   the weights with the best validation t_rel (validation sequences only, never test)
    metrics.csv           one row per epoch: losses, validation t_rel / r_rel, learning rate, time
    tensorboard/          the same scalars, when the tensorboard package is installed

Resume (`--resume`) restarts at the exact batch after the last checkpoint: the batch order of an epoch is a
permutation drawn from (seed, epoch), so a run killed and resumed ends with the same weights as one that was not
(on CPU, same thread count).

Data-parallel: under `torchrun --nproc_per_node N -m hybrid_vio train ...` each process takes every N-th sample of
each global batch (gloo on CPU, nccl on GPU); gradients are averaged by DistributedDataParallel, so N processes
train the same model as one process with the same global batch.
"""
from __future__ import annotations

import csv
import dataclasses
import io
import logging
import math
import os
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import yaml

from hybrid_vio.config import from_dict, load_config, to_dict
from hybrid_vio.errors import HybridVioError
from hybrid_vio.io_utils import atomic_write, check_output_dir
from hybrid_vio.windows import SequenceArrays

CHECKPOINT_FORMAT = "hybrid-vio-checkpoint"
CHECKPOINT_VERSION = 1


@dataclass(frozen=True)
class TrainConfig:
    """`hybrid-vio train --config FILE`: what to train on and how."""

    model_config: str
    """Model YAML (configs/model/...), relative to this file's folder or to the working directory."""
    train_seqs: tuple[str, ...]
    """Sequences of --data to train on."""
    val_seqs: tuple[str, ...] = ()
    """Validation sequences: t_rel each epoch, chooses best.pt. Never the test sequences."""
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
    """Optional KITTI IMU timing file for data without calib.yaml (real KITTI)."""
    blind_probability: float = 0.0
    """Share of training windows in which a run of consecutive frames is blinded (all black, or overexposed by a
    gain of 4-10 and clipped), targets unchanged: the network learns that such frames carry no motion and its
    variance grows there (benchmarks/faults.py). 0: off."""
    micro_batches: int = 1
    """Each process splits its share of a batch into this many chunks and averages their losses (gradient
    accumulation). The paper's RMSE is not a mean over samples, so N DDP processes train exactly like one process
    with micro_batches = N."""
    fit_fusion: bool = False
    """After training, fit the fusion noise model of best.pt on the validation sequences, as `hybrid-vio
    fit-fusion` does (needs val_seqs of at least 100 m together)."""

    def __post_init__(self):
        if not self.train_seqs:
            raise ValueError("train_seqs must name at least one sequence")
        for name in ("epochs", "batch_size", "window_stride", "checkpoint_every_steps", "micro_batches"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if not 0 <= self.seed < 2 ** 32:
            raise ValueError(f"seed must be in [0, 2**32), got {self.seed}")
        if not 0 < self.lr < 1:
            raise ValueError(f"lr must be in (0, 1), got {self.lr}")
        if not 0 < self.lr_final_ratio <= 1:
            raise ValueError(f"lr_final_ratio must be in (0, 1], got {self.lr_final_ratio}")
        for name in ("warmup_steps", "max_steps_per_epoch"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")
        if not 0.0 <= self.blind_probability <= 1.0:
            raise ValueError(f"blind_probability must be in [0, 1], got {self.blind_probability}")
        if self.weight_decay < 0 or self.grad_clip_norm < 0:
            raise ValueError("weight_decay and grad_clip_norm must be >= 0")


def resolve_model_config(train_config_path: Path, cfg: TrainConfig):
    from network.config import ModelConfig
    for base in (train_config_path.parent, Path.cwd()):
        path = (base / cfg.model_config)
        if path.is_file():
            return load_config(path, ModelConfig), path
    raise HybridVioError(f"model config {cfg.model_config!r} not found next to the file or in {Path.cwd()}",
                         path=train_config_path, key="model_config")


# ---------------------------------------------------------------- distributed helpers
@dataclass(frozen=True)
class Dist:
    rank: int = 0
    world: int = 1

    @property
    def main(self) -> bool:
        return self.rank == 0


def init_distributed() -> Dist:
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return Dist()
    import torch.distributed as dist
    backend = "nccl" if torch.cuda.is_available() else "gloo"
    dist.init_process_group(backend=backend)
    return Dist(dist.get_rank(), dist.get_world_size())


# ---------------------------------------------------------------- checkpoints
def save_checkpoint(path: Path, payload: dict) -> None:
    buffer = io.BytesIO()
    torch.save({"format": CHECKPOINT_FORMAT, "version": CHECKPOINT_VERSION, **payload}, buffer)
    with atomic_write(path, "wb") as handle:
        handle.write(buffer.getvalue())


def load_checkpoint(path: str | Path) -> dict:
    """Read a checkpoint; a corrupt file or one that is not ours is refused with a HybridVioError."""
    path = Path(path)
    if not path.is_file():
        raise HybridVioError("checkpoint not found", path=path)
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:  # torch raises many types for truncated / foreign pickles
        raise HybridVioError(f"not a readable checkpoint (corrupt or truncated file?): {type(err).__name__}",
                             path=path) from None
    if not isinstance(ckpt, dict) or ckpt.get("format") != CHECKPOINT_FORMAT:
        raise HybridVioError("not a hybrid-vio checkpoint (foreign file: no 'format: hybrid-vio-checkpoint')",
                             path=path)
    if ckpt.get("version") != CHECKPOINT_VERSION:
        raise HybridVioError(f"checkpoint version {ckpt.get('version')} is not supported "
                             f"(this code reads version {CHECKPOINT_VERSION})", path=path)
    return ckpt


def model_from_checkpoint(path: str | Path):
    """(model in eval mode, ModelConfig) from a checkpoint file."""
    net = load_network(path)
    return net.model, net.cfg


@dataclass
class LoadedNetwork:
    """A trained network ready for inference.

    variance_scale (6,): multiplies the predicted variances ([t, psi] order); fitted on the validation sequences
    after training (the NLL is trained on training windows, where the network's errors are smaller than on unseen
    data), 1 where no validation was run.
    """

    model: torch.nn.Module
    cfg: object
    variance_scale: np.ndarray
    fusion_noise: object = None
    """The `FusionNoiseModel` fitted on the validation sequences (`hybrid-vio fit-fusion`); per-frame when the
    checkpoint has none."""


def load_network(path: str | Path) -> LoadedNetwork:
    from network.config import ModelConfig
    from network.model import build_model
    ckpt = load_checkpoint(path)
    cfg = from_dict(ckpt["model_config"], ModelConfig, source=f"{path} (model_config)")
    model = build_model(cfg)
    mismatch = state_dict_mismatch(model.state_dict(), ckpt["model"])
    if mismatch:
        raise HybridVioError(f"the weights do not fit the model config stored with them: {mismatch}", path=path)
    model.load_state_dict(ckpt["model"])
    scale = np.asarray(ckpt.get("variance_scale", np.ones(6)), dtype=float).reshape(6)
    return LoadedNetwork(model.eval(), cfg, scale, _fusion_noise(ckpt, path))


def _fusion_noise(ckpt: dict, path):
    from hybrid_vio.fusion_noise import PER_FRAME, FusionNoiseModel
    if "fusion_noise" not in ckpt:
        logging.getLogger(__name__).warning(
            f"{path}: no fusion noise model (made before `hybrid-vio fit-fusion`); its factors enter the graph "
            "with the per-frame variances")
        return PER_FRAME
    return FusionNoiseModel.from_dict(ckpt["fusion_noise"], source=str(path))


def state_dict_mismatch(expected: dict, found: dict) -> str:
    """One line on the first difference between a model's state dict (what its config builds) and a checkpoint's
    weights: a tensor of another shape, then a missing one, then an unexpected one (and how many more); "" if they
    fit."""
    def shape(tensor) -> str:
        return "(" + ", ".join(str(int(d)) for d in tensor.shape) + ")"
    wrong = [k for k in expected if k in found and tuple(expected[k].shape) != tuple(found[k].shape)]
    missing = [k for k in expected if k not in found]
    unexpected = [k for k in found if k not in expected]
    problems = len(wrong) + len(missing) + len(unexpected)
    if not problems:
        return ""
    if wrong:
        k = wrong[0]
        first = f"tensor '{k}' is {shape(found[k])} in the checkpoint, the config builds {shape(expected[k])}"
    elif missing:
        first = f"tensor '{missing[0]}' of the config's model is not in the checkpoint"
    else:
        first = f"the checkpoint holds tensor '{unexpected[0]}', which the config's model has not"
    return first + (f" ({problems - 1} more tensors differ)" if problems > 1 else "")


def fit_variance_scale(model, val_data) -> np.ndarray:
    """A per-component scale (6,) of the predicted variances, fitted on the validation sequences (never on test).

    Shape: the mean squared normalised error of each component (makes E[(e / sigma)^2] = 1 there). Level: one
    more factor so that 95% of the validation errors lie inside the 95% ellipse (chi-square, 6 dof): the errors
    have heavier tails than a Gaussian, and a mean-matched scale leaves too many of them outside.
    """
    from scipy.stats import chi2

    from hybrid_vio.inference import predict_pairs
    from hybrid_vio.uncertainty import pose6_errors
    z2 = []
    for seq, arrays in val_data:
        pose6, var, _ = predict_pairs(model, arrays)
        err = pose6_errors(pose6, seq.gt)
        ok = np.isfinite(err).all(axis=1)
        z2.append(err[ok] ** 2 / var[ok])
    z2 = np.concatenate(z2)
    if not len(z2):
        return np.ones(6)
    shape = z2.mean(axis=0)
    nees = (z2 / shape).sum(axis=1)
    return shape * max(1.0, float(np.quantile(nees, 0.95) / chi2.ppf(0.95, 6)))


# ---------------------------------------------------------------- the schedule
def lr_factor(step: int, total_steps: int, warmup: int, final_ratio: float) -> float:
    """Linear warm-up to 1, then cosine decay to final_ratio at total_steps."""
    if warmup and step < warmup:
        return (step + 1) / warmup
    progress = min(1.0, (step - warmup) / max(1, total_steps - warmup))
    return final_ratio + (1 - final_ratio) * 0.5 * (1 + math.cos(math.pi * progress))


# ---------------------------------------------------------------- data
def load_sequences(data: Path, names, model_cfg, imu_timing=None, with_images=True):
    from hybrid_vio.datasets.kitti import load_kitti_odometry
    out = []
    for name in names:
        seq = load_kitti_odometry(data, name, imu_timing=imu_timing, with_images=with_images)
        out.append((seq, SequenceArrays.build(seq, model_cfg.visual.image_height, model_cfg.visual.image_width,
                                              model_cfg.inertial.n_imu)))
    return out


class WindowSet:
    """All training windows of several sequences, addressable by one index."""

    def __init__(self, arrays: list[SequenceArrays], seq_len: int, stride: int):
        self.arrays = arrays
        self.seq_len = seq_len
        self.index = [(i, int(s)) for i, a in enumerate(arrays) for s in a.window_starts(seq_len, stride)]
        if not self.index:
            raise HybridVioError(f"no training window of {seq_len} usable frame pairs in "
                                 f"{', '.join(a.name for a in arrays)}")

    def __len__(self) -> int:
        return len(self.index)

    def batch(self, ids: np.ndarray, channels: int):
        parts = [self.arrays[i].window(s, self.seq_len) for i, s in (self.index[j] for j in ids)]
        images = torch.from_numpy(np.stack([p[0] for p in parts]))
        if channels != 1:
            images = images.repeat(1, 1, channels, 1, 1)
        return images, torch.from_numpy(np.stack([p[1] for p in parts])), torch.from_numpy(np.stack([p[2] for p in parts]))


def epoch_batches(n_windows: int, batch_size: int, seed: int, epoch: int, max_steps: int) -> list[np.ndarray]:
    """The global batches of an epoch: a permutation drawn from (seed, epoch), incomplete last batch dropped."""
    order = np.random.default_rng([seed, epoch]).permutation(n_windows)
    steps = n_windows // batch_size
    if max_steps:
        steps = min(steps, max_steps)
    return [order[i * batch_size:(i + 1) * batch_size] for i in range(steps)]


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
          show_progress: bool = True, stop_after_steps: int | None = None, val_data: str | Path | None = None) -> dict:
    """Train per the config; returns the last epoch's metrics row.

    val_data: the folder of the validation sequences (default: data). stop_after_steps: for tests of resume.
    """
    from network.loss import vio_loss
    from network.model import build_model

    config_path, data, out = Path(config_path), Path(data), Path(out)
    val_data = data if val_data is None else Path(val_data)
    cfg = load_config(config_path, TrainConfig)
    overlap = set(cfg.train_seqs) & set(cfg.val_seqs)
    if overlap and val_data.resolve() == data.resolve():
        raise HybridVioError(f"sequences {sorted(overlap)} of {data} are in both train_seqs and val_seqs",
                             path=config_path, key="val_seqs")
    model_cfg, model_cfg_path = resolve_model_config(config_path, cfg)
    dist = init_distributed()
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
    resumed = _resumable(last_path, cfg, model_cfg, out) if resume else None
    from hybrid_vio.datasets.kitti import check_sequences_exist
    check_sequences_exist(data, cfg.train_seqs, "train_seqs: sequence", path=config_path, key="train_seqs")
    check_sequences_exist(val_data, cfg.val_seqs, "val_seqs: sequence", path=config_path, key="val_seqs")

    torch.manual_seed(cfg.seed)
    model = build_model(model_cfg)
    optimizer = torch.optim.Adam(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    timing = None
    if cfg.imu_timing:
        from hybrid_vio.datasets.kitti import load_imu_timing
        timing = load_imu_timing(cfg.imu_timing)
    train_arrays = [a for _, a in load_sequences(data, cfg.train_seqs, model_cfg, timing)]
    windows = WindowSet(train_arrays, model_cfg.seq_len, cfg.window_stride)
    val_set = load_sequences(val_data, cfg.val_seqs, model_cfg, timing) if dist.main else []
    steps_per_epoch = len(epoch_batches(len(windows), cfg.batch_size, cfg.seed, 0, cfg.max_steps_per_epoch))
    if steps_per_epoch == 0:
        raise HybridVioError(f"{len(windows)} training windows are fewer than one batch of {cfg.batch_size}")
    total_steps = steps_per_epoch * cfg.epochs
    scheduler = torch.optim.lr_scheduler.LambdaLR(
        optimizer, lambda s: lr_factor(s, total_steps, cfg.warmup_steps, cfg.lr_final_ratio))

    state = {"epoch": 0, "step_in_epoch": 0, "global_step": 0, "best_val": float("inf"), "history": [],
             "model_config": to_dict(model_cfg)}
    if resume:
        state = _restore(resumed, model, optimizer, scheduler)
    elif dist.main:
        _write_run_config(out, cfg, model_cfg, model_cfg_path)

    ddp_model = model
    if dist.world > 1:
        from torch.nn.parallel import DistributedDataParallel
        ddp_model = DistributedDataParallel(model)
    logger = _TensorBoard(out / "tensorboard") if dist.main else None
    progress = _progress(total_steps, state["global_step"], show_progress and dist.main)
    start_time = time.time()
    row = {}
    for epoch in range(state["epoch"], cfg.epochs):
        model.train()
        batches = epoch_batches(len(windows), cfg.batch_size, cfg.seed, epoch, cfg.max_steps_per_epoch)
        sums = {k: 0.0 for k in ("total", "frame", "seq", "nll")}
        done_in_epoch = 0
        if state["step_in_epoch"] and state.get("epoch_sums"):  # resumed mid-epoch: the epoch's loss so far
            sums, done_in_epoch = dict(state["epoch_sums"]), int(state["epoch_done"])
        for step in range(state["step_in_epoch"], len(batches)):
            optimizer.zero_grad(set_to_none=True)
            terms = _accumulate_gradients(ddp_model, windows, batches[step][dist.rank::dist.world],
                                          cfg.micro_batches, model_cfg, vio_loss,
                                          lambda images, ids: blind_windows(images, ids, cfg.blind_probability,
                                                                            cfg.seed, epoch))
            if cfg.grad_clip_norm:
                torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.grad_clip_norm)
            optimizer.step()
            scheduler.step()
            for k in sums:
                sums[k] += float(terms[k])
            done_in_epoch += 1
            state.update(epoch=epoch, step_in_epoch=step + 1, global_step=state["global_step"] + 1,
                         epoch_sums=dict(sums), epoch_done=done_in_epoch)
            if progress is not None:
                progress.update(1)
                rate = progress.format_dict.get("rate") or 0.0
                progress.set_postfix(epoch=epoch, loss=f"{float(terms['total']):.4f}",
                                     samples_s=f"{rate * cfg.batch_size:.1f}")
            if dist.main and state["global_step"] % cfg.checkpoint_every_steps == 0:
                _save_last(last_path, model, optimizer, scheduler, cfg, model_cfg, state)
            if stop_after_steps is not None and state["global_step"] >= stop_after_steps:
                if progress is not None:
                    progress.close()
                return {"stopped_at_step": state["global_step"]}
        state.update(epoch=epoch + 1, step_in_epoch=0, epoch_sums={}, epoch_done=0)
        if dist.main:
            row = _end_of_epoch(out, model, val_set, sums, done_in_epoch, epoch, state, optimizer, start_time,
                                logger)
            _save_last(last_path, model, optimizer, scheduler, cfg, model_cfg, state)
        if dist.world > 1:
            torch.distributed.barrier()
    if progress is not None:
        progress.close()
    if logger is not None:
        logger.close()
    if dist.main and val_set and (ckpt_dir / "best.pt").is_file():
        _calibrate_best(ckpt_dir / "best.pt", val_set)
        _record_validation(ckpt_dir / "best.pt", val_data, cfg.val_seqs)
        if cfg.fit_fusion:
            from hybrid_vio.fusion_fit import fit_checkpoint, format_table
            _, table = fit_checkpoint(ckpt_dir / "best.pt", val_data, progress=show_progress)
            logging.getLogger(__name__).info("fusion noise models on the validation sequences:\n"
                                             + format_table(table))
    if dist.world > 1:
        torch.distributed.destroy_process_group()
    return row


def _record_validation(path: Path, val_data: Path, val_seqs) -> None:
    """Store which sequences validated this checkpoint (their fingerprints): fit-fusion refuses any other."""
    from hybrid_vio.fusion_fit import validation_record
    best = load_checkpoint(path)
    best["validation"] = validation_record(val_data, val_seqs)
    save_checkpoint(path, {k: v for k, v in best.items() if k not in ("format", "version")})


def _calibrate_best(path: Path, val_data) -> None:
    """Store the validation-fitted variance scale in best.pt."""
    best = load_checkpoint(path)
    net = load_network(path)
    scale = fit_variance_scale(net.model, val_data)
    best["variance_scale"] = [float(v) for v in scale]
    save_checkpoint(path, {k: v for k, v in best.items() if k not in ("format", "version")})


def blind_windows(images: torch.Tensor, ids: np.ndarray, probability: float, seed: int, epoch: int) -> torch.Tensor:
    """Blinding augmentation, in place: images (B, S+1, C, H, W) in [0, 1] of the windows ids (B,). Each window is
    blinded with `probability`: a run of 1..S+1 consecutive frames becomes black, or is overexposed (gain 4-10,
    clipped). Drawn from (seed, epoch, window id) only, so resume, DDP and micro-batches see the same frames."""
    if probability <= 0.0:
        return images
    for b, window_id in enumerate(ids):
        rng = np.random.default_rng([seed, epoch, int(window_id), 0xB1])
        if rng.random() >= probability:
            continue
        n = images.shape[1]
        length = int(rng.integers(1, n + 1))
        start = int(rng.integers(0, n - length + 1))
        run = images[b, start:start + length]
        if rng.random() < 0.5:
            run.zero_()
        else:
            run.mul_(float(rng.uniform(4.0, 10.0))).clamp_(max=1.0)
    return images


def _accumulate_gradients(model, windows, ids, micro_batches, model_cfg, loss_fn, augment=None) -> dict:
    """Backward the mean of the chunk losses of ids[c::micro_batches]; returns the mean loss terms.
    augment(images, ids) -> images, if given, changes a chunk's images before the forward pass."""
    terms_sum = {}
    for c in range(micro_batches):
        images, imu, target = windows.batch(ids[c::micro_batches], model_cfg.visual.image_channels)
        if augment is not None:
            images = augment(images, ids[c::micro_batches])
        pose, logvar = model(images, imu)
        terms = loss_fn(pose, logvar, target, model_cfg.loss)
        (terms["total"] / micro_batches).backward()
        for k, v in terms.items():
            terms_sum[k] = terms_sum.get(k, 0.0) + v.detach() / micro_batches
    return terms_sum


def _end_of_epoch(out, model, val_data, sums, n, epoch, state, optimizer, start_time, logger) -> dict:
    model.eval()
    val = validate(model, val_data) if val_data else {"val_t_rel_pct": float("nan"),
                                                       "val_r_rel_deg_per_100m": float("nan"),
                                                       "val_rpe_trans_m": float("nan")}
    row = {"epoch": epoch, "global_step": state["global_step"],
           **{f"loss{'' if k == 'total' else '_' + k}": v / max(n, 1) for k, v in sums.items()},
           **val, "lr": optimizer.param_groups[0]["lr"], "elapsed_s": round(time.time() - start_time, 1)}
    state["history"].append(row)
    # best by validation t_rel; sequences shorter than 100 m have none: per-frame RPE; no validation: training loss
    score = next((v for v in (val["val_t_rel_pct"], val["val_rpe_trans_m"], row["loss"]) if np.isfinite(v)))
    if score < state["best_val"]:
        state["best_val"] = score
        save_checkpoint(out / "checkpoints" / "best.pt", {"model": model.state_dict(),
                                                         "model_config": state["model_config"],
                                                         "epoch": epoch, "score": score})
    _write_metrics(out / "metrics.csv", state["history"])
    if logger is not None:
        logger.log(row)
    return row


def _save_last(path, model, optimizer, scheduler, cfg, model_cfg, state) -> None:
    save_checkpoint(path, {"model": model.state_dict(), "optimizer": optimizer.state_dict(),
                           "scheduler": scheduler.state_dict(), "rng": torch.get_rng_state(),
                           "train_config": to_dict(cfg), **{k: v for k, v in state.items()}})


def _resumable(path: Path, cfg, model_cfg, out: Path) -> dict:
    """The checkpoint to resume from, checked before any work: it exists, it was made with these configs, and the
    run is not finished (a finished run is reported with its last metrics)."""
    if not path.is_file():
        raise HybridVioError(f"--resume: {out} holds no run to resume (no checkpoints/last.pt)", path=path)
    ckpt = load_checkpoint(path)
    if ckpt.get("model_config") != to_dict(model_cfg) or ckpt.get("train_config") != to_dict(cfg):
        raise HybridVioError("the checkpoint was made with another training or model config; resume with the "
                             "config of that run (its config.yaml)", path=path)
    if ckpt.get("epoch", 0) >= cfg.epochs and not ckpt.get("step_in_epoch") and _post_training_done(path, cfg):
        last = (ckpt.get("history") or [{}])[-1]
        raise HybridVioError(f"--resume: the run in {out} is already finished ({cfg.epochs} of {cfg.epochs} "
                             f"epochs; {_metrics_line(last)}); nothing to resume")
    return ckpt


def _post_training_done(last_path: Path, cfg) -> bool:
    """Whether the steps after the last epoch (variance scale, fusion noise model in best.pt) were done: a run killed
    during them resumes to finish them."""
    best = last_path.parent / "best.pt"
    if not cfg.val_seqs or not best.is_file():
        return True
    stored = load_checkpoint(best)
    return "variance_scale" in stored and (not cfg.fit_fusion or "fusion_noise" in stored)


def _metrics_line(row: dict) -> str:
    """An epoch's metrics row as words: 'metrics.csv epoch 5: loss 0.1234, validation t_rel 6.87 %, r_rel ...'."""
    def number(key, digits):
        value = row.get(key)
        return "-" if value is None or not np.isfinite(value) else f"{value:.{digits}f}"
    return (f"metrics.csv epoch {row.get('epoch', '-')}: loss {number('loss', 4)}, validation t_rel "
            f"{number('val_t_rel_pct', 2)} %, r_rel {number('val_r_rel_deg_per_100m', 2)} deg/100 m")


def _restore(ckpt: dict, model, optimizer, scheduler) -> dict:
    model.load_state_dict(ckpt["model"])
    optimizer.load_state_dict(ckpt["optimizer"])
    scheduler.load_state_dict(ckpt["scheduler"])
    torch.set_rng_state(ckpt["rng"])
    state = {k: ckpt[k] for k in ("epoch", "step_in_epoch", "global_step", "best_val", "history", "model_config")}
    state.update(epoch_sums=ckpt.get("epoch_sums", {}), epoch_done=ckpt.get("epoch_done", 0))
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


def recalibrate(checkpoint: str | Path, data: str | Path, val_seqs, imu_timing=None) -> np.ndarray:
    """Refit the variance scale of a checkpoint on validation sequences of `data` and store it in the file."""
    net = load_network(checkpoint)
    val_set = load_sequences(Path(data), val_seqs, net.cfg, imu_timing)
    _calibrate_best(Path(checkpoint), val_set)
    return load_network(checkpoint).variance_scale
