"""The sequence data model: camera frames (read lazily), IMU at its native rate, ground truth, calibration.

Frames and units:
- `Sequence.gt.poses[k]` is `T_world_cam` of camera frame k (world = the dataset's ground-truth frame).
- `ImuSamples` are in the IMU frame; `Calibration.T_cam_imu` maps IMU-frame points into the camera frame.
- `gravity_world_m_s2` is the gravity vector (m/s^2) in the ground-truth world frame; where the data do not state
  its magnitude (real KITTI, EuRoC), it is GRAVITY_M_S2, the project's one value.
"""
from __future__ import annotations

from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Callable

import cv2
import numpy as np

from hybrid_vio.errors import HybridVioError
from hybrid_vio.trajectory import Trajectory, check_timestamps, check_transform

GRAVITY_M_S2 = 9.81
"""Magnitude of gravity (m/s^2) for real data that do not state it: every loader, the graph and the benchmarks use
it. Local gravity at the data sets' sites rounded (Karlsruhe about 9.8095, Zurich about 9.808 by the normal-gravity
formula); generated sequences state their own (calib.yaml gravity_world_m_s2)."""


@dataclass(frozen=True)
class ImuSamples:
    """t_s (M,) strictly increasing; gyro_rad_s (M, 3); accel_m_s2 (M, 3) specific force; all in the IMU frame."""

    t_s: np.ndarray
    gyro_rad_s: np.ndarray
    accel_m_s2: np.ndarray

    def __post_init__(self):
        t_s = np.asarray(self.t_s, dtype=float)
        gyro = np.asarray(self.gyro_rad_s, dtype=float)
        accel = np.asarray(self.accel_m_s2, dtype=float)
        if t_s.ndim != 1 or gyro.shape != (len(t_s), 3) or accel.shape != (len(t_s), 3):
            raise HybridVioError(f"IMU arrays must be (M,), (M, 3), (M, 3); got {t_s.shape}, {gyro.shape}, "
                                 f"{accel.shape}")
        check_timestamps(t_s, "IMU timestamps")
        for name, values in (("gyro", gyro), ("accel", accel)):
            bad = np.flatnonzero(~np.isfinite(values).all(axis=1))
            if bad.size:
                raise HybridVioError(f"IMU {name} sample {int(bad[0])} is not finite")
        for a in (t_s, gyro, accel):
            a.setflags(write=False)
        object.__setattr__(self, "t_s", t_s)
        object.__setattr__(self, "gyro_rad_s", gyro)
        object.__setattr__(self, "accel_m_s2", accel)

    def __len__(self) -> int:
        return len(self.t_s)

    def between(self, t0: float, t1: float) -> "ImuSamples":
        """The samples with t0 <= t <= t1."""
        keep = (self.t_s >= t0) & (self.t_s <= t1)
        return ImuSamples(self.t_s[keep], self.gyro_rad_s[keep], self.accel_m_s2[keep])

    @property
    def rate_hz(self) -> float:
        return float(1.0 / np.median(np.diff(self.t_s))) if len(self) > 1 else float("nan")


def check_intrinsics(fx, fy, cx, cy, distortion=(), what: str = "camera intrinsics") -> None:
    """HybridVioError unless the focal lengths are finite and > 0 and the centre and distortion finite (px)."""
    values = [fx, fy, cx, cy, *distortion]
    if not all(np.isfinite(values)) or not (fx > 0 and fy > 0):
        raise HybridVioError(f"{what} must be finite with focal lengths > 0, got fx {fx:g}, fy {fy:g}, cx {cx:g}, "
                             f"cy {cy:g}, distortion {list(distortion)}")


# distortion model (EuRoC / Kalibr names) -> the numbers of coefficients it takes
DISTORTION_COEFFICIENTS = {"none": (0,), "radial-tangential": (4, 5), "equidistant": (4,),
                           "rational_polynomial": (8,)}
DISTORTION_ALIASES = {"radtan": "radial-tangential", "plumb_bob": "radial-tangential", "fisheye": "equidistant"}


def check_distortion(model: str, coefficients, what: str = "camera intrinsics") -> str:
    """The model's EuRoC name (aliases such as Kalibr's 'radtan' resolved); HybridVioError for an unknown model or a
    number of coefficients it does not take (radial-tangential k1 k2 p1 p2 [k3], equidistant k1..k4, rational
    polynomial k1 k2 p1 p2 k3..k6). No coefficients, or all zero, fit any known model: no distortion."""
    name = DISTORTION_ALIASES.get(str(model), str(model))
    if name not in DISTORTION_COEFFICIENTS:
        raise HybridVioError(f"{what}: unknown distortion model {model!r} (known: "
                             f"{', '.join(DISTORTION_COEFFICIENTS)}, {', '.join(DISTORTION_ALIASES)})")
    if not any(coefficients):
        return name
    if len(coefficients) not in DISTORTION_COEFFICIENTS[name]:
        counts = " or ".join(str(n) for n in DISTORTION_COEFFICIENTS[name])
        raise HybridVioError(f"{what}: distortion model {name!r} takes {counts} coefficients, got "
                             f"{len(coefficients)}")
    return name


@dataclass(frozen=True)
class CameraIntrinsics:
    """Pinhole intrinsics in pixels, image size, and the lens distortion the images were recorded with.

    The network reads images as recorded (it never undistorts them), so the distortion is carried for the user
    and for tools that need it; `distortion_model` says how to read the coefficients.
    """

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int
    distortion: tuple[float, ...] = ()
    """Coefficients in the order of `distortion_model`; empty for rectified or synthetic images."""
    distortion_model: str = ""
    """A key of DISTORTION_COEFFICIENTS: 'radial-tangential' is OpenCV's k1 k2 p1 p2 [k3], 'equidistant' k1..k4;
    left empty, radial-tangential where there are coefficients (as EuRoC and Kalibr read a file without a model)
    and 'none' where there are none."""

    def __post_init__(self):
        check_intrinsics(self.fx, self.fy, self.cx, self.cy, self.distortion)
        object.__setattr__(self, "distortion", tuple(float(v) for v in self.distortion))  # (an array is taken too)
        model = self.distortion_model or ("radial-tangential" if self.distortion else "none")
        object.__setattr__(self, "distortion_model", check_distortion(model, self.distortion))
        if self.width < 1 or self.height < 1:
            raise HybridVioError(f"image size must be positive, got {self.width}x{self.height}")

    @property
    def K(self) -> np.ndarray:
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])


@dataclass(frozen=True)
class Calibration:
    """camera intrinsics and the camera-IMU extrinsic T_cam_imu (4, 4); `source` says where the numbers came from."""

    camera: CameraIntrinsics
    T_cam_imu: np.ndarray
    source: str = ""

    def __post_init__(self):
        object.__setattr__(self, "T_cam_imu", check_transform(self.T_cam_imu, "T_cam_imu"))


def read_grey(path: Path) -> np.ndarray | None:
    """uint8 (H, W) grey (a colour file is converted by OpenCV), None when the file cannot be decoded."""
    return cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)


def read_rgb(path: Path) -> np.ndarray | None:
    """uint8 (H, W, 3) in RGB order (a grey file gives three equal channels), None when it cannot be decoded."""
    image = cv2.imread(str(path), cv2.IMREAD_COLOR)
    return None if image is None else cv2.cvtColor(image, cv2.COLOR_BGR2RGB)


class ImageSource:
    """Lazy access to the N camera images of a sequence: nothing is read until `read(k)`.

    `paths[k]` may be missing on disk (a dropped frame): `has(k)` tells, `read(k)` raises a HybridVioError naming
    the file and frame. Images come back as uint8 (H, W) grey with channels = 1, (H, W, 3) RGB with channels = 3,
    and must have the size of the calibration.
    """

    def __init__(self, paths: list[Path], width: int | None = None, height: int | None = None,
                 reader: Callable[[Path], np.ndarray | None] | None = None, channels: int = 1):
        if channels not in (1, 3):
            raise ValueError(f"channels must be 1 or 3, got {channels}")
        self.paths = [Path(p) for p in paths]
        self.width, self.height = width, height
        self.channels = channels
        self._reader = reader or (read_grey if channels == 1 else read_rgb)

    def __len__(self) -> int:
        return len(self.paths)

    def has(self, k: int) -> bool:
        return self.paths[k].is_file()

    def read(self, k: int) -> np.ndarray:
        path = self.paths[k]
        if not path.is_file():
            raise HybridVioError("image file is missing", path=path, frame=k)
        image = self._reader(path)
        if image is None:
            raise HybridVioError("image cannot be decoded (truncated or not an image)", path=path, frame=k)
        if self.width is not None and (image.shape[1], image.shape[0]) != (self.width, self.height):
            raise HybridVioError(f"image is {image.shape[1]}x{image.shape[0]}, calibration says "
                                 f"{self.width}x{self.height}", path=path, frame=k)
        return image

    def subset(self, index) -> "ImageSource":
        """Images index (M,) as a source of their own, renumbered 0..M-1 (its errors name the frames of this one)."""
        return _SubsetImages(self, index)


class _SubsetImages(ImageSource):
    """Frames `index` (M,) of another image source, whatever kind it is (file-backed, faulty), renumbered 0..M-1."""

    def __init__(self, base: ImageSource, index):
        self.base, self.index = base, np.asarray(index, int)
        self.paths = [base.paths[k] for k in self.index]
        self.width, self.height, self.channels = base.width, base.height, base.channels

    def has(self, k: int) -> bool:
        return self.base.has(int(self.index[k]))

    def read(self, k: int) -> np.ndarray:
        return self.base.read(int(self.index[k]))


@dataclass(frozen=True)
class Sequence:
    """One recording: camera timestamps cam_t_s (N,), optional lazy images, IMU, ground truth at camera times.

    imu_interval_valid (N-1,) bool: True where the IMU between frames k and k+1 was measured without a gap
    (`hybrid_vio.sanitize.imu_interval_coverage`); False over a gap (its samples are then absent from `imu`) and
    where the data set filled the samples in (`imu_interval_upsampled`). imu_interval_upsampled (N-1,) bool: the
    interval's samples are there but were interpolated by the data set, not measured. imu_period_s: the IMU's
    nominal sample period (s), from its calibration where the loader knows it, else the median spacing; the
    IMU-gap rule counts in it. gt.t_s equals cam_t_s where gt is given.
    """

    name: str
    cam_t_s: np.ndarray
    calib: Calibration
    images: ImageSource | None = None
    imu: ImuSamples | None = None
    gt: Trajectory | None = None
    gravity_world_m_s2: np.ndarray = field(default_factory=lambda: np.array([0.0, 0.0, -GRAVITY_M_S2]))
    imu_interval_valid: np.ndarray | None = None
    imu_noise: dict | None = None
    gt_states: dict = field(default_factory=dict)
    """Extra ground-truth states at camera times where the dataset has them (EuRoC: velocity_world_m_s,
    gyro_bias_rad_s, accel_bias_m_s2, each (N, 3))."""
    imu_interval_upsampled: np.ndarray | None = None
    imu_period_s: float | None = None

    def __post_init__(self):
        cam_t_s = np.asarray(self.cam_t_s, dtype=float)
        check_timestamps(cam_t_s, f"sequence {self.name} camera timestamps")
        object.__setattr__(self, "cam_t_s", cam_t_s)
        n = len(cam_t_s)
        if self.images is not None and len(self.images) != n:
            raise HybridVioError(f"sequence {self.name}: {len(self.images)} images for {n} camera timestamps")
        if self.gt is not None and (len(self.gt) != n or not np.allclose(self.gt.t_s, cam_t_s)):
            raise HybridVioError(f"sequence {self.name}: ground truth must be given at the {n} camera times")
        if self.imu_interval_valid is None:
            object.__setattr__(self, "imu_interval_valid", np.full(max(n - 1, 0), self.imu is not None))
        elif len(self.imu_interval_valid) != max(n - 1, 0):
            raise HybridVioError(f"sequence {self.name}: imu_interval_valid must have {n - 1} entries")
        if self.imu_interval_upsampled is None:
            object.__setattr__(self, "imu_interval_upsampled", np.zeros(max(n - 1, 0), bool))
        elif len(self.imu_interval_upsampled) != max(n - 1, 0):
            raise HybridVioError(f"sequence {self.name}: imu_interval_upsampled must have {n - 1} entries")
        object.__setattr__(self, "imu_interval_valid", np.asarray(self.imu_interval_valid, bool))
        object.__setattr__(self, "imu_interval_upsampled", np.asarray(self.imu_interval_upsampled, bool))
        if self.imu_period_s is None and self.imu is not None and len(self.imu) > 1:
            object.__setattr__(self, "imu_period_s", float(np.median(np.diff(self.imu.t_s))))

    def __len__(self) -> int:
        return len(self.cam_t_s)

    def frames(self, start: int, stop: int, imu_margin_s: float = 1.0) -> "Sequence":
        """Frames start..stop-1 as a sequence of their own (named 'NAME[start:stop]'): their images, ground truth
        and IMU intervals, and the IMU samples from imu_margin_s before the first frame to imu_margin_s after the
        last (the samples around each frame that a network window or a graph start reads)."""
        if not 0 <= start < stop - 1 < len(self):
            raise HybridVioError(f"sequence {self.name}: frames {start}..{stop - 1} are not two or more of its "
                                 f"{len(self)} frames")
        t = self.cam_t_s[start:stop]
        imu = None if self.imu is None else self.imu.between(t[0] - imu_margin_s, t[-1] + imu_margin_s)
        return replace(self, name=f"{self.name}[{start}:{stop}]", cam_t_s=t,
                       images=None if self.images is None else self.images.subset(np.arange(start, stop)), imu=imu,
                       gt=None if self.gt is None else self.gt.subset(slice(start, stop)),
                       imu_interval_valid=self.imu_interval_valid[start:stop - 1],
                       imu_interval_upsampled=self.imu_interval_upsampled[start:stop - 1],
                       gt_states={k: v[start:stop] for k, v in self.gt_states.items()})

    @property
    def imu_interval_sampled(self) -> np.ndarray:
        """(N-1,) bool: IMU samples cover the interval (measured, or filled in by the data set): the network's
        input can be built there, while the graph trusts only `imu_interval_valid`."""
        return self.imu_interval_valid | self.imu_interval_upsampled
