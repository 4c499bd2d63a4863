"""Training augmentations of one window, physically consistent between images, IMU and targets.

A window (`hybrid_vio.windows.SequenceArrays.window`): images (S+1, C, H, W) float32 in [0, 1]; imu (S, n_imu, 6)
[accel m/s^2, gyro rad/s] in the IMU frame, sample j of pair k at t_k + j / (n_imu - 1) * (t_k+1 - t_k); targets
(S, 6) pose 6-vectors [t, psi] of T_ck_ck+1 (camera frame).

Time reversal (`reverse_window`): the same motion played backwards. With tau = T - t the reversed trajectory has
p'(tau) = p(t) and R'(tau) = R(t), so
- its acceleration is unchanged, p''(tau) = p''(t), and so is the specific force f = R^T (a - g) that an
  accelerometer reads: accel' (tau) = accel(t);
- its angular rate flips sign, R'^T dR'/dtau = -R^T dR/dt: gyro'(tau) = -gyro(t);
- the velocity flips sign too (the network never sees it);
- pair k' of the reversed window is pair S-1-k' backwards: its relative pose is the inverse, T_c(k+1)_ck, and its
  IMU samples are that pair's in reverse order.
A real gyro bias b becomes -b under reversal and the Earth's rate is ignored: both are far below what a pair's
samples carry at the rates of a car. So does any delay of the IMU against the camera (a causal filter's lag, a
residual time offset): a reversed window reads like an IMU that leads by as much, off by about 2 x delay x the
rate of change of the signal. The KITTI IMU timing is calibrated (`hybrid-vio calibrate`), so what remains is
the calibration's error. Reversing twice gives the images and IMU back exactly and the targets to float32
rounding (each is inverted as a matrix and back).

Photometric (`photometric`): a camera response (gamma, the same for every frame of the window), read noise and a
slight defocus blur. The network standardises each image (zero mean, unit variance), so gain and offset changes
would be no augmentation at all: gamma, noise and blur are what survive it. Targets and IMU are untouched.

Every random draw comes from a generator the caller seeds from (seed, epoch, window id), so resume, DDP and
micro-batches see the same augmented windows: `TimeReversal` and `Photometric` are the training hooks
(`hybrid_vio.train_data.Augmentation`) around the two functions.
"""
from __future__ import annotations

from dataclasses import dataclass, replace

import cv2
import numpy as np

from hybrid_vio.conventions import matrix_to_pose6, pose6_to_matrix, se3_inverse


def reverse_window(images: np.ndarray, imu: np.ndarray, targets: np.ndarray
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The window played backwards (see the module docstring). Shapes as given; returns new arrays."""
    reversed_imu = np.ascontiguousarray(imu[::-1, ::-1], dtype=imu.dtype)
    reversed_imu[..., 3:] *= -1.0
    inverse = matrix_to_pose6(se3_inverse(pose6_to_matrix(np.asarray(targets, dtype=float))))
    return (np.ascontiguousarray(images[::-1]), reversed_imu,
            np.ascontiguousarray(inverse[::-1], dtype=targets.dtype))


@dataclass(frozen=True)
class PhotometricRanges:
    """Ranges of the photometric augmentation, drawn uniformly (gamma: log-uniformly)."""

    gamma: tuple[float, float] = (0.7, 1.4)
    """Exponent of the camera response, image ** gamma."""
    noise_std: tuple[float, float] = (0.0, 0.02)
    """Standard deviation of additive Gaussian read noise, in units of full scale, per frame."""
    blur_sigma_px: tuple[float, float] = (0.0, 1.0)
    """Gaussian defocus blur, pixels (below 0.3 px: none)."""


def photometric(images: np.ndarray, rng: np.random.Generator, ranges: PhotometricRanges = PhotometricRanges()
                ) -> np.ndarray:
    """images (S+1, C, H, W) float32 in [0, 1] -> the same frames through another camera response, noise and blur."""
    gamma = float(np.exp(rng.uniform(*np.log(ranges.gamma))))
    noise = float(rng.uniform(*ranges.noise_std))
    blur = float(rng.uniform(*ranges.blur_sigma_px))
    out = np.power(np.clip(images, 0.0, 1.0), gamma, dtype=np.float32)
    if blur >= 0.3:
        for frame in out:
            for channel in frame:
                channel[:] = cv2.GaussianBlur(channel, (0, 0), blur)
    if noise > 0:
        out = out + rng.normal(0.0, noise, out.shape).astype(np.float32)
    return np.clip(out, 0.0, 1.0, out=out)


@dataclass(frozen=True)
class TimeReversal:
    """Training hook: with `probability`, the window played backwards (`reverse_window`)."""

    probability: float
    tag: int = 0x7E5

    def __call__(self, window, rng: np.random.Generator):
        if rng.random() >= self.probability:
            return window
        images, imu, targets = reverse_window(window.images, window.imu, window.targets)
        return replace(window, images=images, imu=imu, targets=targets)


@dataclass(frozen=True)
class Photometric:
    """Training hook: with `probability`, the window's images through `photometric`."""

    probability: float
    ranges: PhotometricRanges = PhotometricRanges()
    tag: int = 0xF07

    def __call__(self, window, rng: np.random.Generator):
        if rng.random() >= self.probability:
            return window
        return replace(window, images=photometric(window.images, rng, self.ranges))
