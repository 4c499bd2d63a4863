"""The EMA-VIO network (Fig. 1 of the paper) and its ablation variants, assembled from a `ModelConfig`.

    F_V = FlowNet([P_k; P_k+1])          (Eq. 1, network/visual_encoder.py)
    F_I = WaveNet(I_k..k+1) or LSTM      (Eqs. 2-3, network/inertial_encoder.py)
    F_att = Attention([F_V; F_I]) or LSTM over the window's pairs   (Eqs. 4-9, network/fusion.py)
    (t, psi), logvar = f_pose(F_att)     (Eq. 10, network/pose_regressor.py)

Inputs:
- images (B, S+1, C, H, W) float in [0, 1] (centred inside the visual encoder), H x W as in the config;
- imu (B, S, n_imu, 6): for pair k the n_imu samples from frame k to frame k+1 (both ends included), channels
  [accel x, y, z (m/s^2), gyro x, y, z (rad/s)] in the IMU frame (scaled inside the inertial encoder).
Outputs: pose (B, S, 6) [tx, ty, tz, rx, ry, rz] of T_ck_ck+1 and logvar (B, S, 6) in the same order. With the
default causal fusion, output k depends on pairs <= k only. S may differ from `cfg.seq_len` at run time.

Mixed precision: under `torch.autocast` only the visual encoder (more than 99% of the MACs at paper scale) runs in
the lower precision; the inertial encoder, the fusion and the regressor always run in float32, because the pose
and its log-variance need more than bf16's 8-bit mantissa (a 1 m step to 4 mm) and they cost next to nothing.
"""
from __future__ import annotations

import contextlib

import torch
from torch import nn

from network.config import ModelConfig
from network.fusion import build_fusion
from network.inertial_encoder import build_inertial_encoder
from network.pose_regressor import PoseRegressor
from network.visual_encoder import VisualEncoder, stack_pairs


class VioNet(nn.Module):
    """Shape: forward(images (B, S+1, C, H, W), imu (B, S, n_imu, 6)) -> (pose (B, S, 6), logvar (B, S, 6))."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.cfg = cfg
        self.visual_encoder = VisualEncoder(cfg.visual)
        self.inertial_encoder = build_inertial_encoder(cfg.inertial)
        token_dim = cfg.visual.feature_dim + cfg.inertial.feature_dim
        self.fusion, fused_dim = build_fusion(cfg.fusion, token_dim)
        self.pose_regressor = PoseRegressor(fused_dim, cfg.regressor)

    def forward(self, images: torch.Tensor, imu: torch.Tensor,
                causal: bool = True) -> tuple[torch.Tensor, torch.Tensor]:
        B, n_img = images.shape[:2]
        S = n_img - 1
        v, ic = self.cfg.visual, self.cfg.inertial
        if S < 1 or images.shape[2:] != (v.image_channels, v.image_height, v.image_width):
            raise ValueError(f"images must be (B, S+1>=2, {v.image_channels}, {v.image_height}, {v.image_width}), "
                             f"got {tuple(images.shape)}")
        if imu.shape != (B, S, ic.n_imu, 6):
            raise ValueError(f"imu must be (B={B}, S={S}, n_imu={ic.n_imu}, 6), got {tuple(imu.shape)}")
        f_v = self.visual_encoder(stack_pairs(images)).reshape(B, S, -1)
        with full_precision(images.device.type):
            f_i = self.inertial_encoder(imu.float().reshape(B * S, ic.n_imu, 6)).reshape(B, S, -1)
            fused = self.fusion(torch.cat([f_v.float(), f_i], dim=-1), causal=causal)
            return self.pose_regressor(fused)


def full_precision(device_type: str):
    """A context in which autocast is off on this device type (nothing to switch off on others, e.g. meta or mps,
    where this project never turns it on and older torch releases have no autocast)."""
    if device_type in ("cpu", "cuda"):
        return torch.autocast(device_type=device_type, enabled=False)
    return contextlib.nullcontext()


def build_model(cfg: ModelConfig) -> VioNet:
    return VioNet(cfg)
