"""Inertial feature encoders, Eqs. 2-3: F_I = WaveNet(I), and the VINet-like LSTM of the ablation baseline.

Input of both: the n_imu IMU samples between frame k and frame k+1 (both ends included), channels
[accel x, y, z (m/s^2), gyro x, y, z (rad/s)] in the IMU frame, scaled inside by `accel_scale_m_s2` and
`gyro_scale_rad_s` so that both channel groups are O(1).

WaveNet (the paper, Fig. 4): four dilated causal 1-D conv layers with 64 kernels, dilations 1, 2, 4, 8, each
followed by the gated activation z = tanh(W_f,k * x) . sigmoid(W_g,k * x) (Eq. 2), residual and skip connections,
F_I = sum of the layers' (skip) outputs. Choices where the paper is vague:
- A 1x1 input convolution lifts the 6 IMU channels to the 64 residual channels (WaveNet's own input layer), so that
  every one of the four gated layers has an identity residual path.
- Kernel size 2 (WaveNet's): the receptive field 1 + (2 - 1)(1 + 2 + 4 + 8) = 16 samples covers the 11 of a
  KITTI frame pair, so the last time step sees the whole interval.
- With `residual_1x1` (default, as in WaveNet) the residual and skip paths are 1x1 convolutions of z; without it
  they are z itself. The last layer has no residual 1x1 convolution: only skip outputs are summed (Eq. 3), so
  its residual output would feed nothing (and never get a gradient).
- Reduction over time (`time_reduction`): by default the LAST time step of the summed skip outputs. With causal
  convolutions it is the only step whose receptive field holds every sample of the interval (earlier steps see
  zero padding), and it mirrors the LSTM variant, which also hands on its last hidden state. `mean` averages the
  steps (an average of accelerations is what a velocity change is made of); `last+mean` adds both.
- `output_stack`: WaveNet's ReLU -> 1x1 -> ReLU -> 1x1 after the skip sum (the paper passes the sum on directly).
"""
from __future__ import annotations

import torch
from torch import nn
from torch.nn import functional as F

from network.config import InertialEncoderConfig


class _GatedCausalLayer(nn.Module):
    """One WaveNet layer: dilated causal conv -> tanh * sigmoid gate (Eq. 2) -> residual and skip outputs."""

    def __init__(self, channels: int, kernel_size: int, dilation: int, residual_1x1: bool, last: bool):
        super().__init__()
        self.left_pad = (kernel_size - 1) * dilation
        # filter W_f and gate W_g as one conv with 2C outputs (split below): same maths, one kernel launch
        self.conv = nn.Conv1d(channels, 2 * channels, kernel_size, dilation=dilation)
        self.residual_1x1 = residual_1x1
        self.res = nn.Conv1d(channels, channels, 1) if residual_1x1 and not last else None
        self.skip = nn.Conv1d(channels, channels, 1) if residual_1x1 else None

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """x (N, C, T) -> (residual output (N, C, T), or None after the last layer; skip output (N, C, T))."""
        filt, gate = self.conv(F.pad(x, (self.left_pad, 0))).chunk(2, dim=1)
        z = torch.tanh(filt) * torch.sigmoid(gate)
        if not self.residual_1x1:
            return x + z, z
        return (None if self.res is None else x + self.res(z)), self.skip(z)


class WaveNetEncoder(nn.Module):
    """WaveNet inertial encoder (Eqs. 2-3).

    Shape: forward(imu (N, n_imu, 6) [accel m/s^2, gyro rad/s]) -> F_I (N, channels).
    """

    def __init__(self, cfg: InertialEncoderConfig):
        super().__init__()
        self.cfg = cfg
        self.register_buffer("scale", _imu_scale(cfg), persistent=False)
        self.input = nn.Conv1d(6, cfg.channels, 1)
        n = len(cfg.dilations)
        self.layers = nn.ModuleList(_GatedCausalLayer(cfg.channels, cfg.kernel_size, d, cfg.residual_1x1, i == n - 1)
                                    for i, d in enumerate(cfg.dilations))
        self.output = nn.Sequential(nn.ReLU(), nn.Conv1d(cfg.channels, cfg.channels, 1), nn.ReLU(),
                                    nn.Conv1d(cfg.channels, cfg.channels, 1)) if cfg.output_stack else None

    def forward(self, imu: torch.Tensor) -> torch.Tensor:
        x = self.input((imu / self.scale).transpose(1, 2))
        skip_sum = 0.0
        for layer in self.layers:
            x, skip = layer(x)
            skip_sum = skip_sum + skip
        if self.output is not None:
            skip_sum = self.output(skip_sum)
        reduction = self.cfg.time_reduction
        if reduction == "last":
            return skip_sum[:, :, -1]
        if reduction == "mean":
            return skip_sum.mean(dim=2)
        return skip_sum[:, :, -1] + skip_sum.mean(dim=2)


class LstmInertialEncoder(nn.Module):
    """VINet-like inertial encoder: a stacked LSTM over the pair's IMU samples, last hidden state as F_I.

    Shape: forward(imu (N, n_imu, 6)) -> F_I (N, lstm_hidden).
    """

    def __init__(self, cfg: InertialEncoderConfig):
        super().__init__()
        self.cfg = cfg
        self.register_buffer("scale", _imu_scale(cfg), persistent=False)
        self.lstm = nn.LSTM(6, cfg.lstm_hidden, cfg.lstm_layers, batch_first=True)

    def forward(self, imu: torch.Tensor) -> torch.Tensor:
        out, _ = self.lstm(imu / self.scale)
        return out[:, -1]


def build_inertial_encoder(cfg: InertialEncoderConfig) -> nn.Module:
    return WaveNetEncoder(cfg) if cfg.kind == "wavenet" else LstmInertialEncoder(cfg)


def _imu_scale(cfg: InertialEncoderConfig) -> torch.Tensor:
    return torch.tensor([cfg.accel_scale_m_s2] * 3 + [cfg.gyro_scale_rad_s] * 3, dtype=torch.float32)
