"""network/ blocks and the assembled model: brute-force references, causality, bounds, a tiny overfit."""
from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest
import torch

from hybrid_vio.config import load_config
from hybrid_vio.errors import HybridVioError
from network.config import (FusionConfig, InertialEncoderConfig, ModelConfig, RegressorConfig,
                            VisualEncoderConfig)
from network.fusion import ExternalMemoryAttention
from network.inertial_encoder import WaveNetEncoder
from network.loss import vio_loss
from network.model import VioNet

CONFIGS = Path(__file__).resolve().parents[1] / "configs" / "model"
TINY_VISUAL = VisualEncoderConfig(image_height=32, image_width=64, image_channels=1,
                                  conv_channels=(4, 8, 8, 8, 16, 16), pool_size=(1, 2), feature_dim=16)


def _tiny(inertial="wavenet", fusion="ema", **kw) -> ModelConfig:
    return ModelConfig(seq_len=3, visual=TINY_VISUAL,
                       inertial=InertialEncoderConfig(kind=inertial, channels=8, lstm_hidden=8),
                       fusion=FusionConfig(kind=fusion, memory_size=8, lstm_hidden=24),
                       regressor=RegressorConfig(hidden_dim=32), **kw)


def _inputs(cfg: ModelConfig, B: int, S: int, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    v = cfg.visual
    images = torch.rand(B, S + 1, v.image_channels, v.image_height, v.image_width, generator=g)
    imu = torch.randn(B, S, cfg.inertial.n_imu, 6, generator=g) * torch.tensor([2.0, 2, 2, 0.2, 0.2, 0.2])
    imu[..., 2] += 9.81
    return images, imu


@pytest.mark.parametrize("path", sorted(p.name for p in CONFIGS.glob("*_cpu.yaml"))
                         + sorted(p.name for p in CONFIGS.glob("ablation_*.yaml")))
def test_cpu_configs_load_and_give_bounded_outputs(path):
    cfg = load_config(CONFIGS / path, ModelConfig)
    torch.manual_seed(0)
    model = VioNet(cfg).eval()
    images, imu = _inputs(cfg, B=2, S=cfg.seq_len)
    with torch.no_grad():
        pose, logvar = model(images, imu)
    assert pose.shape == logvar.shape == (2, cfg.seq_len, 6)
    assert torch.isfinite(pose).all()
    assert (logvar >= cfg.regressor.logvar_min).all() and (logvar <= cfg.regressor.logvar_max).all()


def test_ablation_configs_are_the_five_rows_of_table_iii():
    rows = {}
    for p in sorted(CONFIGS.glob("ablation_*.yaml")):
        c = load_config(p, ModelConfig)
        rows[p.stem] = (c.fusion.kind, c.inertial.kind, c.loss.kind)
    assert sorted(rows.values()) == sorted([("lstm", "lstm", "frame"), ("ema", "lstm", "frame"),
                                            ("lstm", "wavenet", "frame"), ("ema", "lstm", "frame+seq"),
                                            ("ema", "wavenet", "frame+seq")])
    # equal budgets: the ablation differs only in the three switches
    strip = [dataclasses.replace(load_config(p, ModelConfig), name="x", fusion=FusionConfig(),
                                 inertial=InertialEncoderConfig(), loss=dataclasses.replace(
                                     load_config(p, ModelConfig).loss, kind="frame"))
             for p in sorted(CONFIGS.glob("ablation_*.yaml"))]
    assert all(s == strip[0] for s in strip)


@pytest.mark.parametrize("fusion", ["ema", "lstm"])
@pytest.mark.parametrize("inertial", ["wavenet", "lstm"])
def test_output_k_depends_on_pairs_up_to_k_only(fusion, inertial):
    cfg = _tiny(inertial, fusion)
    torch.manual_seed(1)
    model = VioNet(cfg).eval()
    S, k0 = 5, 3  # change pairs >= k0: images k0+1.. and IMU of pairs k0..
    images, imu = _inputs(cfg, B=2, S=S)
    images2, imu2 = images.clone(), imu.clone()
    images2[:, k0 + 1:] = torch.rand_like(images2[:, k0 + 1:])
    imu2[:, k0:] += 1.0
    with torch.no_grad():
        pose, logvar = model(images, imu)
        pose2, logvar2 = model(images2, imu2)
    assert torch.equal(pose[:, :k0], pose2[:, :k0]) and torch.equal(logvar[:, :k0], logvar2[:, :k0])
    assert not torch.allclose(pose[:, k0:], pose2[:, k0:])
    if fusion == "ema":  # without the mask the attention does look ahead
        with torch.no_grad():
            a = model(images, imu, causal=False)[0]
            b = model(images2, imu2, causal=False)[0]
        assert not torch.allclose(a[:, :k0], b[:, :k0])


@pytest.mark.parametrize("fusion", ["ema", "lstm"])
def test_a_window_prefix_gives_the_same_outputs_as_the_full_window(fusion):
    # what streaming relies on: running pairs 0..k alone equals outputs 0..k of a longer window
    cfg = _tiny("wavenet", fusion)
    torch.manual_seed(7)
    model = VioNet(cfg).eval()
    images, imu = _inputs(cfg, B=2, S=6)
    with torch.no_grad():
        full_pose, full_logvar = model(images, imu)
        for k in (0, 2, 4):
            pose, logvar = model(images[:, :k + 2], imu[:, :k + 1])
            torch.testing.assert_close(pose, full_pose[:, :k + 1], atol=1e-6, rtol=1e-5)
            torch.testing.assert_close(logvar, full_logvar[:, :k + 1], atol=1e-6, rtol=1e-5)


def test_external_memory_attention_matches_per_token_numpy_reference():
    torch.manual_seed(2)
    d, m, S = 10, 6, 5
    ema = ExternalMemoryAttention(d, m).double()
    F = torch.randn(2, S, d, dtype=torch.float64)
    with torch.no_grad():
        got = ema(F).numpy()
    W = {n: p.detach().numpy() for n, p in ema.named_parameters()}

    def lin(x, name, bias=True):
        return x @ W[f"{name}.weight"].T + (W[f"{name}.bias"] if bias else 0.0)

    def softmax(x):
        e = np.exp(x - x.max())
        return e / e.sum()

    for b in range(2):
        f = F[b].numpy()
        Q, K, V = lin(f, "q"), lin(f, "k"), lin(f, "v")                      # Eq. 5
        Qa = np.stack([softmax(q @ W["mem_q1.weight"].T) @ W["mem_q2.weight"].T for q in Q])  # Eq. 7
        Ka = np.stack([softmax(k @ W["mem_k1.weight"].T) @ W["mem_k2.weight"].T for k in K])  # Eq. 8
        for t in range(S):                                                   # Eq. 6, tokens <= t
            w = softmax(np.array([Qa[t] @ Ka[j] for j in range(t + 1)]) / math.sqrt(d))
            A = w @ V[: t + 1]
            np.testing.assert_allclose(got[b, t], lin(A, "alpha") + f[t], atol=1e-12)  # Eq. 9


@pytest.mark.parametrize("residual_1x1", [True, False])
def test_wavenet_matches_brute_force_dilated_causal_convolutions(residual_1x1):
    cfg = InertialEncoderConfig(channels=5, kernel_size=2, dilations=(1, 2, 4, 8), residual_1x1=residual_1x1)
    torch.manual_seed(3)
    net = WaveNetEncoder(cfg).double()
    imu = torch.randn(3, cfg.n_imu, 6, dtype=torch.float64)
    with torch.no_grad():
        got = net(imu).numpy()
    P = {n: p.detach().numpy() for n, p in net.named_parameters()}
    scale = np.array([9.81] * 3 + [1.0] * 3)
    sig = lambda x: 1.0 / (1.0 + np.exp(-x))  # noqa: E731
    for n in range(3):
        x = (imu[n].numpy() / scale) @ P["input.weight"][:, :, 0].T + P["input.bias"]   # (T, C)
        T, C = x.shape
        skip_sum = np.zeros((T, C))
        for li, dil in enumerate(cfg.dilations):
            W, bias = P[f"layers.{li}.conv.weight"], P[f"layers.{li}.conv.bias"]    # (2C, C, 2)
            y = np.zeros((T, 2 * C))
            for t in range(T):   # causal: tap 1 at t, tap 0 at t - dil (zero before the start)
                y[t] = W[:, :, 1] @ x[t] + bias + (W[:, :, 0] @ x[t - dil] if t - dil >= 0 else 0.0)
            z = np.tanh(y[:, :C]) * sig(y[:, C:])                                    # Eq. 2
            if residual_1x1:
                last = li == len(cfg.dilations) - 1   # no residual conv after the last layer
                res = 0.0 if last else z @ P[f"layers.{li}.res.weight"][:, :, 0].T + P[f"layers.{li}.res.bias"]
                skip = z @ P[f"layers.{li}.skip.weight"][:, :, 0].T + P[f"layers.{li}.skip.bias"]
            else:
                res, skip = z, z
            x = x + res
            skip_sum += skip                                                         # Eq. 3
        np.testing.assert_allclose(got[n], skip_sum[-1], atol=1e-12)


def test_model_rejects_wrong_input_shapes():
    cfg = _tiny()
    model = VioNet(cfg)
    images, imu = _inputs(cfg, B=1, S=3)
    with pytest.raises(ValueError, match="imu must be"):
        model(images, imu[:, :2])
    with pytest.raises(ValueError, match="images must be"):
        model(images[..., :-1], imu)


def test_config_errors_name_the_key(tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text("fusion:\n  kind: transformer\n")
    with pytest.raises(HybridVioError, match="fusion.kind"):
        load_config(bad, ModelConfig)
    bad.write_text("visual:\n  conv_channels: [8, 16]\n")
    with pytest.raises(HybridVioError, match="six conv layers"):
        load_config(bad, ModelConfig)
    bad.write_text("regressor:\n  logvar_min: 3.0\n  logvar_max: 1.0\n")
    with pytest.raises(HybridVioError, match="logvar_min"):
        load_config(bad, ModelConfig)


def test_configs_made_in_python_refuse_choices_the_builders_do_not_know():
    """YAML loading checks these; a dataclass made in code must not fall through to a builder's default branch."""
    from network.config import LossConfig
    for make, key in ((lambda: FusionConfig(kind="attention"), "kind"), (lambda: LossConfig(kind="frame+sequence"),
                      "kind"), (lambda: InertialEncoderConfig(time_reduction="max"), "time_reduction")):
        with pytest.raises(ValueError, match=f"{key} must be one of"):
            make()


def test_a_wavenet_reduced_to_its_last_step_must_see_every_sample_of_the_pair():
    """1 + (kernel - 1) x sum(dilations) = 16 samples: n_imu = 21 (200 Hz IMU, 10 Hz camera) would leave the
    first 5 out of F_I, so it is refused; 16 is the most, and with mean pooling every sample is reduced anyway."""
    with pytest.raises(ValueError, match="sees 16 samples .* fewer than n_imu = 21"):
        InertialEncoderConfig(n_imu=21)
    net = WaveNetEncoder(InertialEncoderConfig(channels=8, n_imu=16)).double()
    x = torch.randn(2, 16, 6, dtype=torch.float64)
    nudged = x.clone()
    nudged[:, 0] += 1.0
    assert not torch.allclose(net(x), net(nudged))  # the first sample reaches F_I
    InertialEncoderConfig(n_imu=21, time_reduction="mean")
    InertialEncoderConfig(n_imu=21, dilations=(1, 2, 4, 8, 16))


@pytest.mark.parametrize("inertial,fusion,loss", [("wavenet", "ema", "frame+seq"), ("lstm", "lstm", "frame")])
def test_tiny_overfit_reduces_the_loss_and_reaches_every_parameter(inertial, fusion, loss):
    torch.manual_seed(4)
    cfg = _tiny(inertial, fusion)
    cfg = dataclasses.replace(cfg, loss=dataclasses.replace(cfg.loss, kind=loss, lambda_1=10.0, lambda_2=10.0))
    model = VioNet(cfg)
    images, imu = _inputs(cfg, B=4, S=3, seed=5)
    g = torch.Generator().manual_seed(6)
    gt = torch.randn(4, 3, 6, generator=g) * torch.tensor([0.05, 0.05, 0.5, 0.01, 0.01, 0.01])
    opt = torch.optim.Adam(model.parameters(), lr=3e-3)
    losses = []
    for step in range(40):
        opt.zero_grad()
        terms = vio_loss(*model(images, imu), gt, cfg.loss)
        terms["total"].backward()
        if step == 0:
            silent = [n for n, p in model.named_parameters() if p.grad is None or not p.grad.abs().sum() > 0]
            assert not silent, f"no gradient reaches {silent}"
            nll0 = terms["nll"].item()
        losses.append((terms["frame"] + terms["seq"]).item())
        opt.step()
    assert losses[-1] < 0.5 * losses[0], losses
    assert terms["nll"].item() < nll0
