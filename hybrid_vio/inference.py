"""Running a trained network on a sequence, causally: the prediction for pair k uses frames <= k+1 only.

Each frame pair is encoded once (visual + inertial token, Eqs. 1-4); the last `seq_len` tokens go through the
fusion with its causal mask and the regressor, and the last token's output is the relative pose of the newest pair.
This is the streaming form that `hybrid-vio run` uses, and the one validation uses, so that the number chosen on
validation is the number a user gets.
"""
from __future__ import annotations

from collections import deque

import numpy as np
import torch

from hybrid_vio.trajectory import Trajectory
from hybrid_vio.windows import SequenceArrays, channels_first, to_channels


class StreamingPredictor:
    """push(pair images, imu (n_imu, 6)) -> (pose6 (6,), variance (6,)) of T_ck_ck+1, on the model's device.

    pair images: uint8 (2, H, W) grey or (2, H, W, 3) RGB at the network's size; converted to the network's
    channels where they differ (`windows.to_channels`: a grey image in all three channels, RGB to luminance).
    """

    def __init__(self, model: torch.nn.Module, variance_scale=None):
        self.model = model.eval()
        self.variance_scale = np.ones(6) if variance_scale is None else np.asarray(variance_scale, float)
        self.seq_len = model.cfg.seq_len
        self.channels = model.cfg.visual.image_channels
        self.device = next(model.parameters()).device
        self.tokens: deque[torch.Tensor] = deque(maxlen=self.seq_len)

    def reset(self) -> None:
        """Forget the window (after a gap: tokens across it would mix unrelated motion)."""
        self.tokens.clear()

    def _pair_tensor(self, pair_images: np.ndarray) -> torch.Tensor:
        """(1, 2C, H, W) float in [0, 1] on the device: [frame k; frame k+1] channel-wise."""
        pair = np.asarray(pair_images)
        if (pair.ndim == 4) != (self.channels == 3):
            pair = np.stack([to_channels(image, self.channels) for image in pair])
        images = torch.from_numpy(channels_first(pair).astype(np.float32) / 255.0)  # (2, C, H, W)
        return images.reshape(1, 2 * self.channels, *images.shape[2:]).to(self.device)

    @torch.no_grad()
    def push(self, pair_images: np.ndarray, imu: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        f_v = self.model.visual_encoder(self._pair_tensor(pair_images))
        f_i = self.model.inertial_encoder(torch.from_numpy(np.asarray(imu, np.float32))[None].to(self.device))
        self.tokens.append(torch.cat([f_v, f_i], dim=-1)[0])
        fused = self.model.fusion(torch.stack(list(self.tokens))[None], causal=True)
        pose, logvar = self.model.pose_regressor(fused[0, -1])
        # to the host first: MPS has no float64
        return pose.cpu().double().numpy(), torch.exp(logvar).cpu().double().numpy() * self.variance_scale


def predict_pairs(model: torch.nn.Module, arrays: SequenceArrays,
                  variance_scale=None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Stream a whole sequence. Returns pose6 (N-1, 6), variance (N-1, 6), predicted (N-1,) bool.

    Unusable pairs (a missing image or an IMU gap) get no prediction (NaN) and restart the window.
    """
    predictor = StreamingPredictor(model, variance_scale)
    n_pairs = len(arrays.pair_ok)
    poses = np.full((n_pairs, 6), np.nan)
    variances = np.full((n_pairs, 6), np.nan)
    for k in range(n_pairs):
        if not arrays.pair_ok[k]:
            predictor.reset()
            continue
        poses[k], variances[k] = predictor.push(arrays.images[k:k + 2], arrays.imu[k])
    return poses, variances, arrays.pair_ok.copy()


def compose_network_trajectory(t_s: np.ndarray, pose6: np.ndarray, first_T_world_cam: np.ndarray) -> Trajectory:
    """Dead-reckon the network's relative poses from the first pose; a pair without a prediction repeats the last
    predicted motion (constant velocity), so the trajectory has a pose at every frame."""
    from hybrid_vio.conventions import pose6_to_matrix
    filled = pose6.copy()
    last = np.zeros(6)
    for k in range(len(filled)):
        if np.isfinite(filled[k]).all():
            last = filled[k]
        else:
            filled[k] = last
    return Trajectory.from_relative(t_s, pose6_to_matrix(filled), first_T_world_cam)
