"""Fault injection for the robustness suite (`benchmarks/faults.py`), and the boundary sanitisers that faults need.

Every fault is a pure function: it takes a `Sequence` and returns a new one (`dataclasses.replace`), never touching
files or the input. Image faults wrap the sequence's `ImageSource` (`FaultyImages`), so images stay lazy.

Faults a valid `Sequence` cannot hold (a camera timestamp that does not increase, a NaN IMU sample: the data model
refuses both) are expressed as raw streams (`CameraStream`, `RawImu`), which the sanitisers `sanitize_camera_stream`
and `sanitize_imu` turn back into a valid `Sequence` with the loaders' own boundary code (`hybrid_vio.sanitize`):
the offending frames / samples are dropped with one warning, and the IMU intervals are judged by the one IMU-gap
rule (`sanitize.imu_interval_coverage`, in the sequence's nominal IMU period).

Times are seconds on the sequence's camera clock; `start_s` is relative to the first frame.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Callable

import numpy as np

from hybrid_vio.conventions import so3_exp
from hybrid_vio.errors import HybridVioError
from hybrid_vio.sanitize import clean_imu_samples, imu_interval_coverage, increasing, warn_dropped_frames
from hybrid_vio.sequence import ImageSource, ImuSamples, Sequence
from hybrid_vio.trajectory import Trajectory


# ---------------------------------------------------------------- images
class FaultyImages(ImageSource):
    """An ImageSource over `base` in which frames marked in `dropped` (N,) bool are missing and frames marked in
    `altered` (N,) bool come back through `transform(uint8 (H, W)) -> uint8 (H, W)`."""

    def __init__(self, base: ImageSource, dropped: np.ndarray | None = None, altered: np.ndarray | None = None,
                 transform: Callable[[np.ndarray], np.ndarray] | None = None):
        super().__init__(base.paths, base.width, base.height)
        n = len(base)
        self.base = base
        self.dropped = np.zeros(n, bool) if dropped is None else np.asarray(dropped, bool).copy()
        self.altered = np.zeros(n, bool) if altered is None else np.asarray(altered, bool).copy()
        if self.dropped.shape != (n,) or self.altered.shape != (n,):
            raise ValueError(f"dropped and altered must be ({n},) masks")
        if self.altered.any() and transform is None:
            raise ValueError("altered frames need a transform")
        self.transform = transform

    def has(self, k: int) -> bool:
        return not self.dropped[k] and self.base.has(k)

    def read(self, k: int) -> np.ndarray:
        if self.dropped[k]:
            raise HybridVioError("image dropped (fault injection)", path=self.paths[k], frame=k)
        image = self.base.read(k)
        return self.transform(image) if self.altered[k] else image


def _images(seq: Sequence) -> ImageSource:
    if seq.images is None:
        raise HybridVioError(f"sequence {seq.name} has no images to inject image faults into")
    return seq.images


def _faulty(seq: Sequence, dropped=None, altered=None, transform=None) -> Sequence:
    """Combine with faults already present: the masks of an existing FaultyImages are kept."""
    base = _images(seq)
    n = len(seq)
    d = np.zeros(n, bool) if dropped is None else np.asarray(dropped, bool)
    a = np.zeros(n, bool) if altered is None else np.asarray(altered, bool)
    if isinstance(base, FaultyImages):
        if a.any() and base.altered.any():
            raise ValueError("only one image transform can be injected into a sequence")
        d = d | base.dropped
        transform = transform if a.any() else base.transform
        a = a | base.altered
        base = base.base
    return dataclasses.replace(seq, images=FaultyImages(base, d, a, transform))


def frames_between(seq: Sequence, start_s: float, duration_s: float) -> np.ndarray:
    """(N,) bool: frames with t0 + start_s <= t < t0 + start_s + duration_s (t0 = the first frame's time)."""
    t = seq.cam_t_s - seq.cam_t_s[0]
    return (t >= start_s - 1e-9) & (t < start_s + duration_s - 1e-9)


def drop_frames(seq: Sequence, frames) -> Sequence:
    """The images of `frames` (indices, or an (N,) bool mask) go missing; timestamps, IMU and truth are kept."""
    mask = _as_mask(frames, len(seq))
    return _faulty(seq, dropped=mask)


def drop_frame_burst(seq: Sequence, start_s: float, duration_s: float) -> Sequence:
    """Every image in [start_s, start_s + duration_s) goes missing (a camera outage)."""
    return drop_frames(seq, frames_between(seq, start_s, duration_s))


def single_drop_frames(n: int, fraction: float, seed: int) -> np.ndarray:
    """Indices (sorted) of round(fraction * n) isolated frames out of 1..n-2, no two adjacent (frame 0 and the last
    frame are never chosen), drawn with numpy's default_rng(seed) one at a time. Near the most that fit, ceil((n -
    2) / 2), a draw can leave no room for the rest before it has them all: a ValueError then says so, where the
    drawing would go on for ever."""
    count = int(round(fraction * n))
    if count > (n - 1) // 2:  # = ceil((n - 2) / 2): every other frame of 1..n-2
        raise ValueError(f"cannot place {count} non-adjacent dropped frames among {n} frames")
    rng = np.random.default_rng(seed)
    free = np.zeros(n, bool)
    free[1:n - 1] = True  # frames that neither are chosen nor neighbour a chosen one
    chosen = []
    while len(chosen) < count:
        if not free.any():
            raise ValueError(f"seed {seed} placed {len(chosen)} of {count} non-adjacent dropped frames among {n} "
                             "frames and left no room for the others: a lower fraction or another seed")
        k = int(rng.integers(1, n - 1))
        if free[k]:
            chosen.append(k)
            free[k - 1:k + 2] = False
    return np.array(sorted(chosen), dtype=int)


def blackout(seq: Sequence, start_s: float, duration_s: float) -> Sequence:
    """Images in [start_s, start_s + duration_s) are black (all zeros): a covered lens, a dead sensor readout."""
    return _faulty(seq, altered=frames_between(seq, start_s, duration_s), transform=_black)


def overexpose(seq: Sequence, start_s: float, duration_s: float, gain: float = 6.0) -> Sequence:
    """Images in [start_s, start_s + duration_s) multiplied by `gain` and clipped at 255 (sun in the lens)."""
    if not gain > 1:
        raise ValueError(f"overexposure needs a gain > 1, got {gain}")
    return _faulty(seq, altered=frames_between(seq, start_s, duration_s), transform=lambda im: _gain(im, gain))


def _black(image: np.ndarray) -> np.ndarray:
    return np.zeros_like(image)


def _gain(image: np.ndarray, gain: float) -> np.ndarray:
    return np.clip(image.astype(np.float32) * gain, 0, 255).astype(np.uint8)


def _as_mask(frames, n: int) -> np.ndarray:
    frames = np.asarray(frames)
    if frames.dtype == bool:
        if frames.shape != (n,):
            raise ValueError(f"a frame mask must have shape ({n},), got {frames.shape}")
        return frames.copy()
    mask = np.zeros(n, bool)
    mask[frames.astype(int)] = True
    return mask


# ---------------------------------------------------------------- IMU
def _with_imu(seq: Sequence, imu: ImuSamples) -> Sequence:
    """seq with new IMU samples; an interval keeps its flags where the new samples cover it (in the sequence's
    nominal IMU period), and is a gap elsewhere."""
    covered = imu_interval_coverage(imu.t_s, seq.cam_t_s, seq.imu_period_s)
    return dataclasses.replace(seq, imu=imu, imu_interval_valid=seq.imu_interval_valid & covered,
                               imu_interval_upsampled=seq.imu_interval_upsampled & covered)


def remove_imu(seq: Sequence, start_s: float, duration_s: float) -> Sequence:
    """An IMU gap: the samples with t0 + start_s <= t < t0 + start_s + duration_s are removed (t0 = first frame)."""
    if seq.imu is None:
        raise HybridVioError(f"sequence {seq.name} has no IMU to remove samples from")
    t0 = seq.cam_t_s[0] + start_s
    keep = ~((seq.imu.t_s >= t0 - 1e-9) & (seq.imu.t_s < t0 + duration_s - 1e-9))
    imu = ImuSamples(seq.imu.t_s[keep], seq.imu.gyro_rad_s[keep], seq.imu.accel_m_s2[keep])
    return _with_imu(seq, imu)


@dataclass(frozen=True)
class RawImu:
    """IMU samples as a driver delivered them, not yet validated: t_s (M,), gyro_rad_s (M, 3), accel_m_s2 (M, 3)
    (IMU frame); may hold non-finite values or non-increasing times."""

    t_s: np.ndarray
    gyro_rad_s: np.ndarray
    accel_m_s2: np.ndarray


def nan_imu_samples(seq: Sequence, fraction: float, seed: int) -> RawImu:
    """The sequence's IMU with round(fraction * M) randomly chosen samples set to NaN (one random channel each,
    so a row is bad when any of its six values is), drawn with default_rng(seed)."""
    if seq.imu is None:
        raise HybridVioError(f"sequence {seq.name} has no IMU")
    m = len(seq.imu)
    rng = np.random.default_rng(seed)
    rows = rng.choice(m, size=int(round(fraction * m)), replace=False)
    gyro, accel = seq.imu.gyro_rad_s.copy(), seq.imu.accel_m_s2.copy()
    channel = rng.integers(0, 6, size=len(rows))
    for r, c in zip(rows, channel):
        (gyro if c < 3 else accel)[r, c % 3] = np.nan
    return RawImu(seq.imu.t_s.copy(), gyro, accel)


def sanitize_imu(seq: Sequence, raw: RawImu) -> Sequence:
    """seq with the IMU of `raw`, after the loaders' boundary rule (`sanitize.clean_imu_samples`): samples that are
    not finite or whose time does not increase are dropped with one warning; a lone dropped sample is bridged, two
    or more in a row make the interval an IMU gap."""
    imu, _ = clean_imu_samples(raw.t_s, raw.gyro_rad_s, raw.accel_m_s2, f"sequence {seq.name}")
    return _with_imu(seq, imu)


# ---------------------------------------------------------------- camera timestamps
def jitter_timestamps(seq: Sequence, sigma_s: float, seed: int) -> Sequence:
    """Camera timestamps with Gaussian jitter (sigma_s), images and true poses unchanged: the stamps no longer say
    when the images were taken, while the IMU keeps the true clock. The jitter is clipped to a third of the smallest
    frame spacing so the stamps still increase. Ground truth is re-stamped (it stays at the same frames)."""
    if not 0 <= sigma_s:
        raise ValueError(f"sigma_s must be >= 0, got {sigma_s}")
    rng = np.random.default_rng(seed)
    limit = np.min(np.diff(seq.cam_t_s)) / 3
    t = seq.cam_t_s + np.clip(rng.normal(0.0, sigma_s, len(seq)), -limit, limit)
    gt = None if seq.gt is None else Trajectory(t, seq.gt.poses)
    covered = np.ones(len(t) - 1, bool)
    if seq.imu is not None:
        covered = imu_interval_coverage(seq.imu.t_s, t, seq.imu_period_s)
    valid = covered if seq.imu_interval_valid is None else seq.imu_interval_valid & covered
    upsampled = None if seq.imu_interval_upsampled is None else seq.imu_interval_upsampled & covered
    return dataclasses.replace(seq, cam_t_s=t, gt=gt, imu_interval_valid=valid, imu_interval_upsampled=upsampled)


@dataclass(frozen=True)
class CameraStream:
    """Camera frames as a driver delivered them, not yet validated: delivered frame i carries timestamp t_s[i] and
    shows frame source_frame[i] of `seq` (images and ground truth come from there). t_s may repeat or go back."""

    seq: Sequence
    t_s: np.ndarray
    source_frame: np.ndarray


def duplicate_frames(seq: Sequence, frames) -> CameraStream:
    """Each frame of `frames` (indices) is delivered twice in a row, with the same timestamp and image."""
    frames = set(int(k) for k in np.asarray(frames).reshape(-1))
    source = np.array([k for k in range(len(seq)) for _ in range(2 if k in frames else 1)], dtype=int)
    return CameraStream(seq, seq.cam_t_s[source], source)


def repeat_timestamps(seq: Sequence, frames) -> CameraStream:
    """A stuck clock: frame k of `frames` (indices >= 1) is delivered with the timestamp delivered with frame k-1 (so
    in a run of stuck frames every one repeats the time before the run)."""
    frames = np.asarray(frames, dtype=int).reshape(-1)
    if frames.size and frames.min() < 1:
        raise ValueError("frame 0 has no previous timestamp to repeat")
    t = seq.cam_t_s.copy()
    for k in np.unique(frames):  # in order: a stuck frame after a stuck one repeats what that one was given
        t[k] = t[k - 1]
    return CameraStream(seq, t, np.arange(len(seq)))


def sanitize_camera_stream(stream: CameraStream) -> Sequence:
    """A valid Sequence from a delivered camera stream, by the loaders' boundary rule (`sanitize.increasing`): a
    frame whose timestamp is not finite or does not exceed the last kept frame's is dropped (one warning for all).
    The kept frames bring their images and ground truth; an interval between kept frames is IMU-valid if every
    original interval inside it was and the IMU covers it."""
    seq = stream.seq
    t = np.asarray(stream.t_s, float)
    keep = increasing(t)
    warn_dropped_frames(f"sequence {seq.name}", keep, t)
    src = np.asarray(stream.source_frame, int)[keep]
    if np.any(np.diff(src) <= 0):
        raise HybridVioError(f"sequence {seq.name}: the kept frames do not show increasing source frames")
    t_kept = t[keep]
    images = None if seq.images is None else seq.images.subset(src)
    gt = None if seq.gt is None else Trajectory(t_kept, seq.gt.poses[src])
    spans = list(zip(src[:-1], src[1:]))
    valid = np.array([seq.imu_interval_valid[a:b].all() for a, b in spans], dtype=bool)
    sampled = np.array([seq.imu_interval_sampled[a:b].all() for a, b in spans], dtype=bool)
    if seq.imu is not None:
        covered = imu_interval_coverage(seq.imu.t_s, t_kept, seq.imu_period_s)
        valid, sampled = valid & covered, sampled & covered
    gt_states = {name: v[src] for name, v in seq.gt_states.items()}
    return dataclasses.replace(seq, cam_t_s=t_kept, images=images, gt=gt, imu_interval_valid=valid,
                               imu_interval_upsampled=sampled & ~valid, gt_states=gt_states)


# ---------------------------------------------------------------- measurements
def corrupt_measurement(pose6: np.ndarray, rng: np.random.Generator, trans_m: float, rot_rad: float) -> np.ndarray:
    """An outlier: the relative pose 6-vector [t (3), psi (3)] of T_ck_ck+1 with `trans_m` metres added to its
    translation along a random direction and its rotation composed with a `rot_rad` rotation about a random axis.

    The rotation part goes through `conventions` (pose6 <-> matrix), so the Euler convention is the project's.
    """
    from hybrid_vio.conventions import matrix_to_pose6, pose6_to_matrix
    T = pose6_to_matrix(np.asarray(pose6, float))
    d = rng.normal(size=3)
    a = rng.normal(size=3)
    T = T.copy()
    T[:3, 3] = T[:3, 3] + trans_m * d / np.linalg.norm(d)
    T[:3, :3] = T[:3, :3] @ so3_exp(rot_rad * a / np.linalg.norm(a))
    return matrix_to_pose6(T)


class OutlierInjector:
    """A `measurement_filter` for `pipeline.run_sequence`: each measurement (k, pose6, variance) of pair (k-1, k)
    is, with probability `fraction`, replaced by an outlier (`corrupt_measurement` with a translation error drawn
    from trans_range_m and a rotation error from rot_range_rad, uniformly), keeping the stated variance, so the
    source is confidently wrong. `corrupted` lists the k of the replaced measurements. Seeded (default_rng(seed))."""

    def __init__(self, fraction: float, seed: int, trans_range_m=(0.5, 2.0), rot_range_rad=(0.05, 0.3)):
        if not 0 <= fraction <= 1:
            raise ValueError(f"fraction must be in [0, 1], got {fraction}")
        self.fraction, self.trans_range_m, self.rot_range_rad = fraction, trans_range_m, rot_range_rad
        self.rng = np.random.default_rng(seed)
        self.corrupted: list[int] = []

    def __call__(self, k: int, pose6: np.ndarray, variance: np.ndarray):
        if self.rng.random() < self.fraction:
            self.corrupted.append(int(k))
            bad = corrupt_measurement(pose6, self.rng, self.rng.uniform(*self.trans_range_m),
                                      self.rng.uniform(*self.rot_range_rad))
            return bad, variance
        return pose6, variance
