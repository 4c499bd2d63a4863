"""Efficiency table (the paper's Efficiency Analysis): parameters and MACs per block, counted on a real forward pass.

MACs come from torch's own `torch.utils.flop_counter.FlopCounterMode` (MACs = FLOPs / 2; it counts matrix
products and convolutions, not element-wise operations, biases or activations). FlopCounterMode has no formula
for `aten.lstm` on the CPU (it counts an `nn.LSTM` as 0 FLOPs there; on the meta device torch decomposes the LSTM
into matrix products, which it does count), so the MACs of every `nn.LSTM` the counter saw as 0 are added in closed
form, per time step and sample:
    sum over layers l of 4H (I_l + H)     (the four gates' input and recurrent matrix products),
with I_1 = input size, I_l = H above; tests/test_network_stats.py checks this against FlopCounterMode on an LSTM
built from `nn.Linear` layers.

The forward pass runs on the CPU (random weights and inputs; or on the meta device, shapes only), batch 1, one
window of `cfg.seq_len` frame pairs (S + 1 images). Reported per block: parameters, MACs per window and per frame
pair (window / S). The paper excludes FlowNet; here the whole visual encoder (its convs, pooling and FC to F_V)
is excluded from the `*_excl_visual` totals.
"""
from __future__ import annotations

import torch
from torch import nn
from torch.utils.flop_counter import FlopCounterMode

from network.config import ModelConfig
from network.model import VioNet

BLOCKS = ("visual_encoder", "inertial_encoder", "fusion", "pose_regressor")


def lstm_macs_per_step(lstm: nn.LSTM) -> int:
    """Closed-form MACs of one time step of one sample through a (unidirectional, no projection) `nn.LSTM`."""
    if lstm.bidirectional or lstm.proj_size:
        raise ValueError("closed form covers unidirectional LSTMs without projection only")
    H = lstm.hidden_size
    total, in_size = 0, lstm.input_size
    for _ in range(lstm.num_layers):
        total += 4 * H * (in_size + H)
        in_size = H
    return total


def count_params(module: nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())


def model_stats(cfg: ModelConfig, seq_len: int | None = None, device: str = "cpu") -> dict:
    """Parameters and MACs per block for one window of `seq_len` (default `cfg.seq_len`) pairs.

    device: "cpu" runs a real forward pass (random weights and inputs); "meta" only propagates shapes (fast at
    paper scale). On the meta device torch decomposes `nn.LSTM` into matrix products that FlopCounterMode does
    count, so the closed form is added only for LSTMs that the counter saw as 0 FLOPs (the CPU case).

    Returns {"name", "seq_len", "blocks": {block: {"params", "macs_per_window", "macs_per_pair",
    "lstm_macs_closed_form"}}, "params_total", "macs_total", "params_excl_visual", "macs_excl_visual" (per
    window), "macs_excl_visual_per_pair"}.
    """
    S = cfg.seq_len if seq_len is None else seq_len
    with torch.device(device):
        model = VioNet(cfg)
    model.eval()
    v, ic = cfg.visual, cfg.inertial
    gen = torch.Generator().manual_seed(0)
    images = torch.rand(1, S + 1, v.image_channels, v.image_height, v.image_width, generator=gen).to(device)
    imu = torch.randn(1, S, ic.n_imu, 6, generator=gen).to(device)

    lstm_closed = {}  # module name -> closed-form MACs of its calls in this forward pass
    hooks = []
    for name, module in model.named_modules():
        if isinstance(module, nn.LSTM):
            def hook(mod, inputs, output, name=name):
                x = inputs[0]  # (N, T, I), batch_first
                lstm_closed[name] = lstm_closed.get(name, 0) + x.shape[0] * x.shape[1] * lstm_macs_per_step(mod)

            hooks.append(module.register_forward_hook(hook))
    try:
        with torch.no_grad(), FlopCounterMode(display=False) as counter:
            model(images, imu)
    finally:
        for h in hooks:
            h.remove()
    counts = counter.get_flop_counts()
    lstm_macs = {b: 0 for b in BLOCKS}
    for name, macs in lstm_closed.items():
        if sum(counts.get(f"VioNet.{name}", {}).values()) == 0:  # the counter missed this LSTM
            lstm_macs[name.split(".")[0]] += macs

    blocks = {}
    for b in BLOCKS:
        flops = sum(counts.get(f"VioNet.{b}", {}).values())
        if flops % 2:
            raise RuntimeError(f"odd FLOP count {flops} for {b}: not a sum of multiply-accumulates")
        macs = flops // 2 + lstm_macs[b]
        blocks[b] = {"params": count_params(getattr(model, b)), "macs_per_window": macs,
                     "macs_per_pair": macs / S, "lstm_macs_closed_form": lstm_macs[b]}
    params_total = sum(blk["params"] for blk in blocks.values())
    macs_total = sum(blk["macs_per_window"] for blk in blocks.values())
    vis = blocks["visual_encoder"]
    return {
        "name": cfg.name, "seq_len": S, "blocks": blocks,
        "params_total": params_total, "macs_total": macs_total,
        "params_excl_visual": params_total - vis["params"],
        "macs_excl_visual": macs_total - vis["macs_per_window"],
        "macs_excl_visual_per_pair": (macs_total - vis["macs_per_window"]) / S,
    }


def format_table(stats: dict) -> str:
    """A plain-text table of `model_stats` output (M = 1e6)."""
    S = stats["seq_len"]
    lines = [f"model {stats['name']}: window of {S} frame pairs; MACs = FlopCounterMode FLOPs / 2 "
             f"(+ closed-form LSTM MACs)",
             f"{'block':<18}{'params (M)':>12}{'MACs/pair (M)':>16}{'MACs/window (M)':>18}"]
    for name, blk in stats["blocks"].items():
        lines.append(f"{name:<18}{blk['params'] / 1e6:>12.3f}{blk['macs_per_pair'] / 1e6:>16.3f}"
                     f"{blk['macs_per_window'] / 1e6:>18.3f}")
    lines.append(f"{'total excl visual':<18}{stats['params_excl_visual'] / 1e6:>12.3f}"
                 f"{stats['macs_excl_visual_per_pair'] / 1e6:>16.3f}{stats['macs_excl_visual'] / 1e6:>18.3f}")
    lines.append(f"{'total':<18}{stats['params_total'] / 1e6:>12.3f}{stats['macs_total'] / S / 1e6:>16.3f}"
                 f"{stats['macs_total'] / 1e6:>18.3f}")
    return "\n".join(lines)
