"""`StreamingPredictor` (what `run` and validation use) against the batch model `VioNet.forward` over a window.

The streaming form encodes each frame pair once and runs the causal fusion over the last seq_len tokens; the batch
form encodes a whole window at once. Pushed pair k must give the batch output of the window that ends at pair k:
while the window fills, the output k of the window of the first k+1 pairs, then the last output of the window of
the last seq_len pairs; after a reset, the window starts again.
"""
from __future__ import annotations

import numpy as np
import pytest
import torch

from hybrid_vio.inference import StreamingPredictor
from network.config import FusionConfig, InertialEncoderConfig, ModelConfig, RegressorConfig, VisualEncoderConfig
from network.model import VioNet


def _model(fusion: str, inertial: str, channels: int) -> VioNet:
    cfg = ModelConfig(
        seq_len=3,
        visual=VisualEncoderConfig(image_height=32, image_width=64, image_channels=channels,
                                   conv_channels=(4, 8, 8, 8, 16, 16), pool_size=(1, 2), feature_dim=16),
        inertial=InertialEncoderConfig(kind=inertial, channels=8, lstm_hidden=8),
        fusion=FusionConfig(kind=fusion, memory_size=8, lstm_hidden=24),
        regressor=RegressorConfig(hidden_dim=32))
    torch.manual_seed(3)
    return VioNet(cfg).eval()


def _stream(n_frames: int, cfg: ModelConfig, seed: int = 0):
    rng = np.random.default_rng(seed)
    images = rng.integers(0, 256, (n_frames, cfg.visual.image_height, cfg.visual.image_width), dtype=np.uint8)
    imu = rng.normal(size=(n_frames - 1, cfg.inertial.n_imu, 6)) * np.array([2.0, 2, 2, 0.2, 0.2, 0.2])
    imu[..., 2] += 9.81
    return images, imu


def _batch(model: VioNet, images: np.ndarray, imu: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """pose (S, 6), variance (S, 6) of VioNet.forward over one window of S = len(imu) pairs."""
    c = model.cfg.visual.image_channels
    x = torch.from_numpy(images.astype(np.float32) / 255.0)[None, :, None].repeat(1, 1, c, 1, 1)
    with torch.no_grad():
        pose, logvar = model(x, torch.from_numpy(imu.astype(np.float32))[None])
    return pose[0].double().numpy(), torch.exp(logvar[0]).double().numpy()


@pytest.mark.parametrize("fusion,inertial,channels", [("ema", "wavenet", 1), ("lstm", "lstm", 1),
                                                       ("ema", "wavenet", 3)])
def test_streaming_equals_the_batch_model_over_each_window(fusion, inertial, channels):
    model = _model(fusion, inertial, channels)
    S = model.cfg.seq_len
    images, imu = _stream(9, model.cfg)
    scale = np.array([1.0, 2.0, 3.0, 0.5, 0.25, 4.0])
    predictor = StreamingPredictor(model, scale)
    for k in range(len(imu)):
        pose, var = predictor.push(images[k:k + 2], imu[k])
        first = max(0, k - S + 1)
        want_pose, want_var = _batch(model, images[first:k + 2], imu[first:k + 1])
        np.testing.assert_allclose(pose, want_pose[-1], rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(var, want_var[-1] * scale, rtol=1e-5, atol=1e-12)


def test_streaming_after_reset_starts_a_new_window():
    model = _model("ema", "wavenet", 1)
    images, imu = _stream(8, model.cfg, seed=1)
    predictor = StreamingPredictor(model)
    for k in range(4):
        predictor.push(images[k:k + 2], imu[k])
    predictor.reset()
    pose, _ = predictor.push(images[5:7], imu[5])
    want_pose, _ = _batch(model, images[5:7], imu[5:6])  # a window of one pair
    np.testing.assert_allclose(pose, want_pose[0], rtol=1e-5, atol=1e-6)
    # and a window that did not restart would differ: the history is used
    full, _ = _batch(model, images[3:7], imu[3:6])
    assert np.abs(full[-1] - want_pose[0]).max() > 1e-4
