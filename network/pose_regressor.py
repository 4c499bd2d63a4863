"""Pose regressor, Eq. 10: (t, psi) = f_pose(F_att), two linear layers with a ReLU between, plus a covariance head.

The second linear layer has 12 outputs: the pose 6-vector [tx, ty, tz, rx, ry, rz] (metres, radians, Euler
convention of `network/geometry.py`) of T_ck_ck+1, and 6 raw values that become the diagonal log-variances of
that pose vector, same [t, psi] order, bounded to [logvar_min, logvar_max] by a scaled tanh:
    logvar = logvar_min + (logvar_max - logvar_min) * (tanh(u) + 1) / 2.
Sharing the hidden layer keeps Eq. 10's two-layer form; the bound keeps exp(-logvar) finite in the NLL and the
covariances handed to the factor graph in a sane range.
"""
from __future__ import annotations

import torch
from torch import nn

from network.config import RegressorConfig


class PoseRegressor(nn.Module):
    """Shape: forward(F_att (..., d)) -> (pose (..., 6), logvar (..., 6))."""

    def __init__(self, dim: int, cfg: RegressorConfig):
        super().__init__()
        self.cfg = cfg
        self.fc1 = nn.Linear(dim, cfg.hidden_dim)
        self.fc2 = nn.Linear(cfg.hidden_dim, 12)

    def forward(self, feats: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        out = self.fc2(torch.relu(self.fc1(feats)))
        pose, raw = out[..., :6], out[..., 6:]
        lo, hi = self.cfg.logvar_min, self.cfg.logvar_max
        logvar = lo + (hi - lo) * 0.5 * (torch.tanh(raw) + 1.0)
        return pose, logvar
