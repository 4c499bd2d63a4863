"""From sequences to network inputs: IMU resampled per frame pair, images resized, targets as pose 6-vectors.

The network sees, for frame pair k, `n_imu` IMU samples at evenly spaced instants from t_k to t_k+1 (both ends
included), linearly interpolated from the IMU at its native rate. This makes the input independent of the IMU rate
and of where the IMU rows happen to sit on the camera clock (the real KITTI rows are 66 ms off their nominal place).
"""
from __future__ import annotations

import logging
from dataclasses import dataclass

import cv2
import numpy as np

from hybrid_vio.conventions import matrix_to_pose6
from hybrid_vio.errors import HybridVioError
from hybrid_vio.sequence import ImuSamples, Sequence

logger = logging.getLogger(__name__)


def imu_for_pair(imu: ImuSamples, t0: float, t1: float, n_imu: int) -> np.ndarray:
    """(n_imu, 6) [accel xyz, gyro xyz] at n_imu evenly spaced times of [t0, t1], interpolated linearly."""
    t = np.linspace(t0, t1, n_imu)
    acc = [np.interp(t, imu.t_s, imu.accel_m_s2[:, i]) for i in range(3)]
    gyr = [np.interp(t, imu.t_s, imu.gyro_rad_s[:, i]) for i in range(3)]
    return np.stack(acc + gyr, axis=1)


def prepare_image(image: np.ndarray, height: int, width: int) -> np.ndarray:
    """uint8 grey (H0, W0) -> uint8 (height, width), area-resampled when the size differs."""
    if image.shape[:2] != (height, width):
        image = cv2.resize(image, (width, height), interpolation=cv2.INTER_AREA)
    return image


@dataclass
class SequenceArrays:
    """A sequence turned into network-ready arrays, computed once and held in memory (small at CPU scale).

    images (N, H, W) uint8 (zeros where a frame is missing), image_ok (N,) bool, imu (N-1, n_imu, 6) float32,
    pair_ok (N-1,) bool (both images and the IMU of the interval are there), targets (N-1, 6) float32 pose
    6-vectors of T_ck_ck+1 (NaN without ground truth).
    """

    name: str
    images: np.ndarray
    image_ok: np.ndarray
    imu: np.ndarray
    pair_ok: np.ndarray
    targets: np.ndarray

    @classmethod
    def build(cls, seq: Sequence, height: int, width: int, n_imu: int) -> "SequenceArrays":
        if seq.images is None:
            raise HybridVioError(f"sequence {seq.name} has no images (sequences/{seq.name}/image_0)")
        if seq.imu is None:
            raise HybridVioError(f"sequence {seq.name} has no IMU (imu/{seq.name}.mat)")
        n = len(seq)
        images = np.zeros((n, height, width), np.uint8)
        image_ok = np.zeros(n, bool)
        for k in range(n):
            if not seq.images.has(k):
                continue
            try:
                images[k] = prepare_image(seq.images.read(k), height, width)
                image_ok[k] = True
            except HybridVioError as err:  # one unreadable frame: skip it, as a dropped frame
                logger.warning(f"skipping unreadable frame: {err}")
        imu = np.stack([imu_for_pair(seq.imu, seq.cam_t_s[k], seq.cam_t_s[k + 1], n_imu) for k in range(n - 1)])
        pair_ok = image_ok[:-1] & image_ok[1:] & seq.imu_interval_sampled
        targets = (matrix_to_pose6(seq.gt.relative()) if seq.gt is not None else np.full((n - 1, 6), np.nan))
        return cls(seq.name, images, image_ok, imu.astype(np.float32), pair_ok, targets.astype(np.float32))

    def window_starts(self, seq_len: int, stride: int = 1) -> np.ndarray:
        """Start frames k of windows of seq_len pairs (k .. k+seq_len) whose pairs are all usable."""
        ok = self.pair_ok & np.isfinite(self.targets).all(axis=1)
        if len(ok) < seq_len:
            return np.zeros(0, int)
        run = np.convolve(ok.astype(int), np.ones(seq_len, int), mode="valid")
        return np.flatnonzero(run == seq_len)[::stride]

    def window(self, start: int, seq_len: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """images (S+1, 1, H, W) float32 in [0, 1], imu (S, n_imu, 6) float32, targets (S, 6) float32."""
        images = self.images[start:start + seq_len + 1, None].astype(np.float32) / 255.0
        return images, self.imu[start:start + seq_len], self.targets[start:start + seq_len]
