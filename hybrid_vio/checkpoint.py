"""The checkpoint file format and loading a trained network from it.

A checkpoint is one `torch.save`d dict, written atomically:
    format, version       "hybrid-vio-checkpoint", CHECKPOINT_VERSION: anything else is refused on load
    model                 the network's state_dict
    model_config          the ModelConfig as a plain dict (the weights are rebuilt from it)
    variance_scale        optional (6,): validation-fitted factors of the predicted variances ([t, psi] order)
    variance_scale_seqs   optional: the names of the calibration sets variance_scale was fitted on (a sequence's
                          name, or "blocks of NN": the held-out blocks of training trajectory NN in all its worlds)
    variance_scale_level  optional: its level rule, "pooled" or "every_sequence" (`training.fit_variance_scale`)
    fusion_noise          optional: the FusionNoiseModel fitted on the validation sequences (`hybrid-vio fit-fusion`)
    validation            optional: which sequences validated the checkpoint (their fingerprints, `fusion_fit`)
  and, in training checkpoints (checkpoints/last.pt), what `--resume` needs: optimizer, scheduler, grad_scaler,
  rng, train_config, epoch, step_in_epoch, global_step, best_val, history, epoch_sums, epoch_done.

Every tensor is stored on the CPU, and files are read onto the CPU (`map_location="cpu"`), so a checkpoint written
on a GPU loads on a CPU-only machine and the other way round; `load_network(path, device)` then moves the model.
Files are read with `weights_only=True`: a checkpoint cannot run code.
"""
from __future__ import annotations

import io
import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from hybrid_vio.config import from_dict
from hybrid_vio.errors import HybridVioError
from hybrid_vio.io_utils import atomic_write

CHECKPOINT_FORMAT = "hybrid-vio-checkpoint"
CHECKPOINT_VERSION = 1


def to_cpu(value):
    """value with every tensor inside (dicts, lists, tuples) moved to the CPU."""
    if isinstance(value, torch.Tensor):
        return value.detach().cpu()
    if isinstance(value, dict):
        return {k: to_cpu(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return type(value)(to_cpu(v) for v in value)
    return value


def save_checkpoint(path: str | Path, payload: dict) -> None:
    """Write payload (a dict of the entries in the module docstring) atomically, tensors on the CPU."""
    buffer = io.BytesIO()
    torch.save({"format": CHECKPOINT_FORMAT, "version": CHECKPOINT_VERSION, **to_cpu(payload)}, buffer)
    with atomic_write(Path(path), "wb") as handle:
        handle.write(buffer.getvalue())


def load_checkpoint(path: str | Path) -> dict:
    """Read a checkpoint onto the CPU; a corrupt file or one that is not ours is refused with a HybridVioError."""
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


@dataclass
class LoadedNetwork:
    """A trained network ready for inference, in eval mode on its device.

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

    @property
    def device(self) -> torch.device:
        return next(self.model.parameters()).device


def load_network(path: str | Path, device: str | torch.device = "cpu", *,
                 expect_fusion_noise: bool = True) -> LoadedNetwork:
    """The network of a checkpoint file (best.pt or last.pt), on `device` (a torch.device or its name).
    expect_fusion_noise: warn when the checkpoint has no fusion noise model (False where none can be there yet:
    the training that is making it, the fit that is choosing it)."""
    from network.config import ModelConfig
    from network.model import build_model
    ckpt = load_checkpoint(path)
    if "model" not in ckpt or "model_config" not in ckpt:
        raise HybridVioError("checkpoint holds no network (no 'model' / 'model_config' entry)", path=path)
    cfg = from_dict(ckpt["model_config"], ModelConfig, source=f"{path} (model_config)")
    model = build_model(cfg)
    mismatch = state_dict_mismatch(model.state_dict(), ckpt["model"])
    if mismatch:
        raise HybridVioError(f"the weights do not fit the model config stored with them: {mismatch}", path=path)
    model.load_state_dict(ckpt["model"])
    scale = np.asarray(ckpt.get("variance_scale", np.ones(6)), dtype=float)
    if scale.shape != (6,) or not np.all(np.isfinite(scale) & (scale > 0)):
        raise HybridVioError(f"the variance scale must be 6 finite numbers > 0, got {scale.tolist()}", path=path)
    return LoadedNetwork(model.to(device).eval(), cfg, scale, _fusion_noise(ckpt, path, expect_fusion_noise))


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


def _fusion_noise(ckpt: dict, path, warn: bool = True):
    from hybrid_vio.fusion_noise import PER_FRAME, FusionNoiseModel
    if "fusion_noise" not in ckpt:
        if warn:
            logging.getLogger(__name__).warning(
                f"{path}: no fusion noise model (made before `hybrid-vio fit-fusion`); its factors enter the graph "
                "with the per-frame variances")
        return PER_FRAME
    return FusionNoiseModel.from_dict(ckpt["fusion_noise"], source=str(path))


def model_from_checkpoint(path: str | Path, device: str | torch.device = "cpu"):
    """(model in eval mode, ModelConfig) from a checkpoint file."""
    net = load_network(path, device)
    return net.model, net.cfg
