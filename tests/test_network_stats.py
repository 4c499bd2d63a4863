"""network/stats.py and `hybrid-vio model-stats`: closed forms vs torch's FlopCounterMode, the paper's numbers."""
from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch
from torch import nn
from torch.utils.flop_counter import FlopCounterMode

from hybrid_vio.cli import main
from hybrid_vio.config import load_config
from network.config import FusionConfig, InertialEncoderConfig, ModelConfig, RegressorConfig, VisualEncoderConfig
from network.stats import lstm_macs_per_step, model_stats

CONFIGS = Path(__file__).resolve().parents[1] / "configs" / "model"


class LinearLstm(nn.Module):
    """A stacked LSTM written from nn.Linear layers (gate order i, f, g, o, as nn.LSTM), batch first."""

    def __init__(self, ref: nn.LSTM):
        super().__init__()
        self.H = ref.hidden_size
        self.ih = nn.ModuleList()
        self.hh = nn.ModuleList()
        for layer in range(ref.num_layers):
            ih = nn.Linear(ref.input_size if layer == 0 else self.H, 4 * self.H)
            hh = nn.Linear(self.H, 4 * self.H)
            with torch.no_grad():
                ih.weight.copy_(getattr(ref, f"weight_ih_l{layer}"))
                ih.bias.copy_(getattr(ref, f"bias_ih_l{layer}"))
                hh.weight.copy_(getattr(ref, f"weight_hh_l{layer}"))
                hh.bias.copy_(getattr(ref, f"bias_hh_l{layer}"))
            self.ih.append(ih)
            self.hh.append(hh)

    def forward(self, x):
        for ih, hh in zip(self.ih, self.hh):
            h = x.new_zeros(x.shape[0], self.H)
            c = x.new_zeros(x.shape[0], self.H)
            outs = []
            for t in range(x.shape[1]):
                i, f, g, o = (ih(x[:, t]) + hh(h)).chunk(4, dim=-1)
                c = torch.sigmoid(f) * c + torch.sigmoid(i) * torch.tanh(g)
                h = torch.sigmoid(o) * torch.tanh(c)
                outs.append(h)
            x = torch.stack(outs, dim=1)
        return x


@pytest.mark.parametrize("I,H,L,N,T", [(6, 16, 2, 3, 11), (40, 24, 1, 2, 5), (10, 8, 3, 1, 4)])
def test_lstm_closed_form_matches_flop_counter_on_a_linear_lstm(I, H, L, N, T):
    torch.manual_seed(0)
    ref = nn.LSTM(I, H, L, batch_first=True)
    lin = LinearLstm(ref)
    x = torch.randn(N, T, I)
    with torch.no_grad():
        torch.testing.assert_close(lin(x), ref(x)[0], atol=1e-5, rtol=1e-5)  # it is the same LSTM
        with FlopCounterMode(display=False) as counter:
            lin(x)
    assert counter.get_total_flops() == 2 * N * T * lstm_macs_per_step(ref)


def test_flop_counter_misses_nn_lstm_on_cpu_so_the_closed_form_is_needed():
    with torch.no_grad(), FlopCounterMode(display=False) as counter:
        nn.LSTM(6, 16, 2, batch_first=True)(torch.randn(2, 11, 6))
    assert counter.get_total_flops() == 0


def _tiny(inertial="wavenet", fusion="ema") -> ModelConfig:
    vis = VisualEncoderConfig(image_height=32, image_width=64, conv_channels=(4, 8, 8, 8, 16, 16),
                              pool_size=(1, 2), feature_dim=16)
    return ModelConfig(seq_len=5, visual=vis,
                       inertial=InertialEncoderConfig(kind=inertial, channels=8, lstm_hidden=12, lstm_layers=2),
                       fusion=FusionConfig(kind=fusion, memory_size=7, lstm_hidden=20, lstm_layers=2),
                       regressor=RegressorConfig(hidden_dim=32))


def test_ema_wavenet_macs_and_params_match_hand_counts():
    cfg = _tiny()
    s = model_stats(cfg)
    S, T, C, k = cfg.seq_len, cfg.inertial.n_imu, cfg.inertial.channels, cfg.inertial.kernel_size
    d, m, h = 16 + C, cfg.fusion.memory_size, cfg.regressor.hidden_dim
    n_layers = len(cfg.inertial.dilations)
    # WaveNet per pair: 1x1 input conv, per layer the 2C dilated conv and the skip 1x1, residual 1x1 but the last
    wave_macs = T * (6 * C + n_layers * (2 * C * C * k + C * C) + (n_layers - 1) * C * C)
    wave_params = (6 * C + C) + n_layers * (2 * C * C * k + 2 * C + C * C + C) + (n_layers - 1) * (C * C + C)
    assert s["blocks"]["inertial_encoder"]["macs_per_window"] == S * wave_macs
    assert s["blocks"]["inertial_encoder"]["params"] == wave_params
    # EMA per window: W_q, W_k, W_v, W_alpha (d x d), four memories (m x d), Q_att K_att^T and A V (S^2 d each)
    ema_macs = S * (4 * d * d + 4 * m * d) + 2 * S * S * d
    assert s["blocks"]["fusion"]["macs_per_window"] == ema_macs
    assert s["blocks"]["fusion"]["params"] == 4 * (d * d + d) + 4 * m * d
    assert s["blocks"]["pose_regressor"]["macs_per_window"] == S * (d * h + h * 12)
    assert s["macs_excl_visual"] == S * wave_macs + ema_macs + S * (d * h + h * 12)
    assert s["macs_excl_visual_per_pair"] == pytest.approx(s["macs_excl_visual"] / S)


def test_lstm_variant_cpu_count_equals_meta_device_count():
    # on the meta device torch decomposes nn.LSTM into matmuls the counter sees: an independent count
    cfg = _tiny("lstm", "lstm")
    cpu, meta = model_stats(cfg, device="cpu"), model_stats(cfg, device="meta")
    assert cpu["blocks"]["fusion"]["lstm_macs_closed_form"] > 0
    assert meta["blocks"]["fusion"]["lstm_macs_closed_form"] == 0
    for b in cpu["blocks"]:
        assert cpu["blocks"][b]["macs_per_window"] == meta["blocks"][b]["macs_per_window"], b
    S, H, I = cfg.seq_len, 20, 16 + 12
    assert cpu["blocks"]["fusion"]["macs_per_window"] == S * (4 * H * (I + H) + 4 * H * (2 * H))


@pytest.mark.parametrize("path,params_m,macs_m", [("ema_vio_paper.yaml", 1.868, 11.631),
                                                  ("vinet_paper.yaml", 35.695, 219.406)])
def test_paper_configs_land_within_10_percent_of_the_paper(path, params_m, macs_m):
    s = model_stats(load_config(CONFIGS / path, ModelConfig), device="meta")
    assert s["params_excl_visual"] / 1e6 == pytest.approx(params_m, rel=0.10)
    assert s["macs_excl_visual"] / 1e6 == pytest.approx(macs_m, rel=0.10)


def test_model_stats_cli_json(capsys):
    assert main(["model-stats", "--config", str(CONFIGS / "ema_vio_cpu.yaml"), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert {"params_excl_visual", "macs_excl_visual", "blocks"} <= set(out)
    assert set(out["blocks"]) == {"visual_encoder", "inertial_encoder", "fusion", "pose_regressor"}
    total = sum(b["params"] for n, b in out["blocks"].items() if n != "visual_encoder")
    assert out["params_excl_visual"] == total
    cfg = load_config(CONFIGS / "ema_vio_cpu.yaml", ModelConfig)
    from network.model import VioNet
    model = VioNet(cfg)
    assert out["params_excl_visual"] == sum(p.numel() for p in model.parameters()) - sum(
        p.numel() for p in model.visual_encoder.parameters())


def test_model_stats_cli_bad_config_is_one_line_exit_2(tmp_path, capsys):
    bad = tmp_path / "m.yaml"
    bad.write_text("seq_len: 0\n")
    assert main(["model-stats", "--config", str(bad)]) == 2
    err = capsys.readouterr().err.strip()
    assert "seq_len" in err and len(err.splitlines()) == 1
