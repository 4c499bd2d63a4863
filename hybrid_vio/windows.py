"""From sequences to network inputs: IMU resampled per frame pair, images resized, targets as pose 6-vectors.

The network sees, for frame pair k, `n_imu` IMU samples at evenly spaced instants from t_k to t_k+1 (both ends
included), linearly interpolated from the IMU at its native rate. This makes the input independent of the IMU rate
and of where the IMU rows happen to sit on the camera clock (the real KITTI rows are 66 ms off their nominal place).
"""
from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from hybrid_vio.conventions import matrix_to_pose6
from hybrid_vio.errors import HybridVioError
from hybrid_vio.sequence import ImageSource, ImuSamples, Sequence

logger = logging.getLogger(__name__)


def imu_for_pair(imu: ImuSamples, t0: float, t1: float, n_imu: int) -> np.ndarray:
    """(n_imu, 6) [accel xyz, gyro xyz] at n_imu evenly spaced times of [t0, t1], interpolated linearly."""
    t = np.linspace(t0, t1, n_imu)
    acc = [np.interp(t, imu.t_s, imu.accel_m_s2[:, i]) for i in range(3)]
    gyr = [np.interp(t, imu.t_s, imu.gyro_rad_s[:, i]) for i in range(3)]
    return np.stack(acc + gyr, axis=1)


def to_channels(image: np.ndarray, channels: int) -> np.ndarray:
    """uint8 grey (H, W) or RGB (H, W, 3) -> grey (H, W) for channels = 1 (luminance, ITU-R BT.601 weights as
    OpenCV), RGB (H, W, 3) for channels = 3 (a grey image's level in all three channels)."""
    if channels == 1:
        return cv2.cvtColor(image, cv2.COLOR_RGB2GRAY) if image.ndim == 3 else image
    if channels != 3:
        raise ValueError(f"channels must be 1 or 3, got {channels}")
    return np.repeat(image[..., None], 3, axis=2) if image.ndim == 2 else image


def prepare_image(image: np.ndarray, height: int, width: int, channels: int = 1) -> np.ndarray:
    """uint8 grey (H0, W0) or RGB (H0, W0, 3) -> uint8 (height, width) grey for channels = 1 or (height, width, 3)
    RGB for channels = 3, area-resampled when the size differs."""
    if channels == 1:
        image = to_channels(image, 1)
    if image.shape[:2] != (height, width):
        image = cv2.resize(image, (width, height), interpolation=cv2.INTER_AREA)
    return to_channels(image, channels)


def png_is_complete(path: Path) -> bool:
    """False for a PNG file cut short (it must end in the IEND chunk): the cheap check of a lazily read training
    set, where decoding every image up front is what streaming avoids. Files of other types pass."""
    if path.suffix.lower() != ".png":
        return True
    try:
        with open(path, "rb") as handle:
            head = handle.read(8)
            handle.seek(-12, 2)
            tail = handle.read(12)
    except OSError:
        return False
    return head == b"\x89PNG\r\n\x1a\n" and tail[4:8] == b"IEND"


CACHE_MODES = ("memory", "none", "disk")


class LazyImages:
    """The prepared frames of an ImageSource, read from disk when indexed: `images[k]` (H, W) or (H, W, 3) uint8,
    `images[a:b]` stacked (b - a, H, W[, 3]). The frame read last is kept, and the one before it in the sequence
    if that was kept (frames read in order, as a streamed pair reads them, are each read once).

    cache_dir: where prepared frames are kept as .npy files, written atomically by whichever process first needs
    them and then read instead of decoding and resizing the source again (a full-size KITTI PNG costs tens of
    milliseconds, its 192x640 array a fraction of one). A file's name hashes the source file's path, size and
    modification time and the prepared size, so a changed source or another network size never hits a stale one.
    """

    def __init__(self, source: ImageSource, height: int, width: int, channels: int, cache_dir: Path | None = None):
        self.source, self.height, self.width, self.channels = source, height, width, channels
        self.cache_dir = None if cache_dir is None else Path(cache_dir)
        self._recent: dict[int, np.ndarray] = {}

    def __len__(self) -> int:
        return len(self.source)

    def frame(self, k: int) -> np.ndarray:
        image = self._recent.get(k)
        if image is None:
            image = self._prepared(k) if self.cache_dir is not None else self._prepare(k)
            self._recent = {j: v for j, v in self._recent.items() if j == k - 1} | {k: image}
        return image

    def _prepare(self, k: int) -> np.ndarray:
        return prepare_image(self.source.read(k), self.height, self.width, self.channels)

    def _prepared(self, k: int) -> np.ndarray:
        import hashlib

        from hybrid_vio.io_utils import atomic_write
        source = self.source.paths[k]
        try:
            stat = source.stat()
        except OSError:
            return self._prepare(k)  # the source's own error names the file
        key = f"{source.resolve()}|{stat.st_size}|{stat.st_mtime_ns}|{self.height}x{self.width}x{self.channels}"
        path = self.cache_dir / f"{hashlib.sha1(key.encode()).hexdigest()}.npy"
        if path.is_file():
            return np.load(path)
        image = self._prepare(k)
        with atomic_write(path, "wb") as handle:
            np.save(handle, image)
        return image

    def __getitem__(self, index):
        if isinstance(index, slice):
            return np.stack([self.frame(k) for k in range(*index.indices(len(self)))])
        return self.frame(int(index))


@dataclass
class SequenceArrays:
    """A sequence turned into network-ready arrays.

    images: (N, H, W) grey or (N, H, W, 3) RGB uint8 in memory (zeros where a frame is missing), or `LazyImages`
    read from disk on demand (same indexing); image_ok (N,) bool, imu (N-1, n_imu, 6) float32, pair_ok (N-1,) bool
    (both images and the IMU of the interval are there), targets (N-1, 6) float32 pose 6-vectors of T_ck_ck+1 (NaN
    without ground truth).
    """

    name: str
    images: np.ndarray | LazyImages
    image_ok: np.ndarray
    imu: np.ndarray
    pair_ok: np.ndarray
    targets: np.ndarray

    @classmethod
    def build(cls, seq: Sequence, height: int, width: int, n_imu: int, channels: int = 1,
              cache: str = "memory", cache_dir: Path | None = None) -> "SequenceArrays":
        """cache "memory": read and hold every image now (an unreadable one is skipped as a dropped frame); "none":
        images stay on disk (`LazyImages`), missing files and PNGs cut short are skipped now, any other unreadable
        image is an error when it is read; "disk": as "none", with prepared frames kept in cache_dir."""
        if cache not in CACHE_MODES:
            raise ValueError(f"cache must be one of {', '.join(CACHE_MODES)}, got {cache!r}")
        if cache == "disk" and cache_dir is None:
            raise ValueError("cache 'disk' needs a cache_dir")
        if seq.images is None:
            raise HybridVioError(f"sequence {seq.name} has no images (sequences/{seq.name}/image_0 or image_2)")
        if seq.imu is None:
            raise HybridVioError(f"sequence {seq.name} has no IMU (imu/{seq.name}.mat)")
        n = len(seq)
        if n < 2:
            raise HybridVioError(f"sequence {seq.name} has {n} frame(s): a frame pair needs 2")
        image_ok = np.zeros(n, bool)
        in_memory = cache == "memory"
        if in_memory:
            images = np.zeros((n, height, width) + ((3,) if channels == 3 else ()), np.uint8)
        else:
            images = LazyImages(seq.images, height, width, channels, cache_dir if cache == "disk" else None)
        for k in range(n):
            if not seq.images.has(k):
                continue
            try:
                if in_memory:
                    images[k] = prepare_image(seq.images.read(k), height, width, channels)
                elif not png_is_complete(seq.images.paths[k]):
                    raise HybridVioError("image file is cut short (no PNG end chunk)", path=seq.images.paths[k],
                                         frame=k)
                image_ok[k] = True
            except HybridVioError as err:  # one unreadable frame: skip it, as a dropped frame
                logger.warning(f"skipping unreadable frame: {err}")
        imu = np.stack([imu_for_pair(seq.imu, seq.cam_t_s[k], seq.cam_t_s[k + 1], n_imu) for k in range(n - 1)])
        pair_ok = image_ok[:-1] & image_ok[1:] & seq.imu_interval_sampled
        targets = (matrix_to_pose6(seq.gt.relative()) if seq.gt is not None else np.full((n - 1, 6), np.nan))
        return cls(seq.name, images, image_ok, imu.astype(np.float32), pair_ok, targets.astype(np.float32))

    def window_starts(self, seq_len: int, stride: int = 1) -> np.ndarray:
        """Start frames k of windows of seq_len pairs (k .. k+seq_len) whose pairs are all usable; with stride,
        every stride-th of these usable starts (after a gap the grid restarts at the first usable one)."""
        ok = self.pair_ok & np.isfinite(self.targets).all(axis=1)
        if len(ok) < seq_len:
            return np.zeros(0, int)
        run = np.convolve(ok.astype(int), np.ones(seq_len, int), mode="valid")
        return np.flatnonzero(run == seq_len)[::stride]

    def window(self, start: int, seq_len: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """images (S+1, C, H, W) float32 in [0, 1], imu (S, n_imu, 6) float32, targets (S, 6) float32."""
        images = channels_first(self.images[start:start + seq_len + 1]).astype(np.float32) / 255.0
        return images, self.imu[start:start + seq_len], self.targets[start:start + seq_len]


def channels_first(images: np.ndarray) -> np.ndarray:
    """(K, H, W) grey or (K, H, W, 3) RGB -> (K, C, H, W) (a view)."""
    return images[:, None] if images.ndim == 3 else images.transpose(0, 3, 1, 2)
