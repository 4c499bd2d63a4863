"""The network between frames, as `online.OnlineVio` and `pipeline.NetworkSource` use it: camera images turned into
what the network takes (`camera_image`, grey or RGB uint8, resized), frames without content refused
(`image_has_content`), and each pair of frames with its IMU given to the network's causal window
(`NetworkFrontEnd`)."""
from __future__ import annotations

from collections import deque

import numpy as np

from hybrid_vio.errors import HybridVioError
from hybrid_vio.sanitize import imu_gap_threshold_s
from hybrid_vio.windows import to_channels


def camera_image(image: np.ndarray, color_order: str = "rgb") -> np.ndarray:
    """A camera image as the project's images are: uint8 grey (H, W) or RGB (H, W, 3). Takes grey (H, W) or
    (H, W, 1), colour (H, W, 3) in `color_order` ('rgb', the project's order, or 'bgr' as OpenCV reads) or (H, W, 4)
    with alpha; uint8, uint16 (full range) or float in [0, 1]."""
    image = np.asarray(image)
    check_image_kind(image)
    if image.ndim == 3 and image.shape[2] == 1:
        image = image[:, :, 0]
    if image.dtype == np.uint16:
        image = (image // 257).astype(np.uint8)
    elif np.issubdtype(image.dtype, np.floating):
        image = (np.clip(_unit_range(image), 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)
    if image.ndim == 3:  # (H, W, 3) or (H, W, 4)
        image = image[:, :, :3]
        if color_order == "bgr":
            image = image[:, :, ::-1]
        return np.ascontiguousarray(image)
    return image


def check_image_kind(image) -> None:
    """HybridVioError unless image (an array) has a shape and dtype `camera_image` takes (checked without
    converting it: IMU-only mode checks images it never reads)."""
    image = np.asarray(image)
    if image.ndim not in (2, 3) or min(image.shape[:2], default=0) < 1 or \
            (image.ndim == 3 and image.shape[2] not in (1, 3, 4)):
        raise HybridVioError(f"an image must be (H, W), (H, W, 1), (H, W, 3) or (H, W, 4), got shape {image.shape}")
    if image.dtype not in (np.uint8, np.uint16) and not np.issubdtype(image.dtype, np.floating):
        raise HybridVioError(f"image dtype {image.dtype} is not supported (uint8, uint16 or float in [0, 1])")


FLOAT_IMAGE_SLACK = 0.25
"""How far outside [0, 1] a float image may reach before it is refused (what is within is clipped): resampling
overshoots (bicubic by 2% and more), while 0-255 values given as float, which would otherwise be clipped to a white,
'blinded' frame without a word, reach far beyond it unless the image is black anyway."""


def _unit_range(image: np.ndarray) -> np.ndarray:
    if not np.all(np.isfinite(image)):
        raise HybridVioError("a float image has values that are not finite")
    low, high = float(image.min()), float(image.max())
    if low < -FLOAT_IMAGE_SLACK or high > 1.0 + FLOAT_IMAGE_SLACK:
        raise HybridVioError(f"a float image must be in [0, 1], got values from {low:.4g} to {high:.4g} (0-255 "
                             "values: pass uint8)")
    return image


def image_has_content(image: np.ndarray, min_std: float = 2.0, max_clipped: float = 0.6) -> bool:
    """False for a frame that carries no motion information: black or saturated (more than max_clipped of the
    pixels at 0 or 255; at most 16% in any frame of the synthetic data) or uniform (grey-level std below min_std).
    They get no measurement (the graph bridges them with the IMU, as over a dropped frame) unless the source is made
    with content_check=False; a network trained with blinding (`TrainConfig.blind_probability`) then says itself
    that they carry no motion, by a larger variance (benchmarks/faults.py shows both).
    image: uint8 (H, W) grey or (H, W, 3) RGB; a colour image is judged by its luminance (`windows.to_channels`),
    so a pixel counts as clipped only when all three channels are (within rounding) black or white, and a colour
    frame gets the verdict of its grey version."""
    image = to_channels(image, 1)
    clipped = np.mean((image <= 0) | (image >= 255))
    return bool(clipped <= max_clipped and image.std() >= min_std)


def pair_imu(t_s: np.ndarray, accel: np.ndarray, gyro: np.ndarray, t0: float, t1: float, n_imu: int) -> np.ndarray:
    """The network's IMU input (n_imu, 6) [accel, gyro] of pair [t0, t1]: n_imu evenly spaced instants, both ends
    included, linearly interpolated (`hybrid_vio.windows.imu_for_pair` on arrays)."""
    t = np.linspace(t0, t1, n_imu)
    return np.stack([np.interp(t, t_s, accel[:, i]) for i in range(3)]
                    + [np.interp(t, t_s, gyro[:, i]) for i in range(3)], axis=1)


FRAME_SPACING_HISTORY = 50
MIN_FRAME_SPACINGS = 5


class NetworkFrontEnd:
    """The network between frames: per frame, its grey image resized for the network (or None: a dropped,
    unreadable or blinded frame); per pair (previous frame, this frame) with both images, IMU samples covering it
    and no IMU gap, the relative pose and its variance through the causal window of `StreamingPredictor`. Anything
    else gives no measurement and restarts the window.

    content_check: frames failing `image_has_content` count as dropped (counted in `blinded`).
    imu_gap_s: with a value, a pair whose IMU has a gap longer than that (`graph.imu.max_gap`, the graph's rule)
    gets no measurement; None: only the caller's imu_valid flag counts.
    A pair that spans more than the IMU-gap rule's 2.5 frame periods (the median spacing of the last
    FRAME_SPACING_HISTORY frames, once there are MIN_FRAME_SPACINGS) gets none either: the camera missed frames
    without saying so, and the network was never shown pairs that far apart (`skipped_long_pairs` counts them)."""

    def __init__(self, net, content_check: bool = True, imu_gap_s: float | None = None, color_order: str = "rgb"):
        from hybrid_vio.inference import StreamingPredictor
        self.predictor = StreamingPredictor(net.model, net.variance_scale)
        v = net.cfg.visual
        self.height, self.width, self.n_imu = v.image_height, v.image_width, net.cfg.inertial.n_imu
        self.channels = v.image_channels
        self.content_check, self.imu_gap_s, self.color_order = content_check, imu_gap_s, color_order
        self.blinded = 0
        self.skipped_long_pairs = 0
        self.previous: tuple[float, np.ndarray | None] | None = None
        self._spacings: deque[float] = deque(maxlen=FRAME_SPACING_HISTORY)

    def prepare(self, image: np.ndarray | None) -> np.ndarray | None:
        """uint8 (height, width) grey or (height, width, 3) RGB, as the network takes it, or None (no image, or no
        content)."""
        from hybrid_vio.windows import prepare_image
        if image is None:
            return None
        image = prepare_image(camera_image(image, self.color_order), self.height, self.width, self.channels)
        if self.content_check and not image_has_content(image):
            self.blinded += 1
            return None
        return image

    def skip(self, t_s: float) -> None:
        """A frame without image at t_s: no pair spans it."""
        if self.previous is not None:
            self._spacing_ok(float(t_s) - self.previous[0])
        self.previous = (float(t_s), None)
        self.predictor.reset()

    def _spacing_ok(self, spacing_s: float) -> bool:
        """Whether a pair this long is within the frames' usual spacing (see the class docstring); the spacing
        joins the history either way, so that a camera whose rate changes for good is followed."""
        spacings = self._spacings
        ok = len(spacings) < MIN_FRAME_SPACINGS or \
            spacing_s <= imu_gap_threshold_s(float(np.median(spacings)))
        spacings.append(spacing_s)
        return ok

    def measure(self, t_s: float, prepared: np.ndarray | None, imu, imu_valid: bool = True):
        """(pose6 (6,), variance (6,)) of T_c(prev)_c(this), or None. imu: (t_s (M,), accel (M, 3), gyro (M, 3))
        covering the pair, or None."""
        from graph.imu import max_gap
        previous, self.previous = self.previous, (float(t_s), prepared)
        usable = prepared is not None and previous is not None and previous[1] is not None and imu_valid \
            and imu is not None and len(imu[0]) > 0
        if usable and self.imu_gap_s is not None:
            usable = max_gap(imu[0], previous[0], t_s, self.imu_gap_s) == 0.0
        if previous is not None and not self._spacing_ok(float(t_s) - previous[0]):
            usable = False
            self.skipped_long_pairs += 1
        if not usable:
            self.predictor.reset()
            return None
        inputs = pair_imu(imu[0], imu[1], imu[2], previous[0], float(t_s), self.n_imu)
        return self.predictor.push(np.stack([previous[1], prepared]), inputs)
