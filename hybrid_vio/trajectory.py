"""Trajectories: timestamps + SE(3) poses, validated at construction, never changed in place.

`Trajectory.poses[k]` is `T_world_frame` at time `t_s[k]`: it maps points of the tracked frame (a camera or the IMU
body, as the owner names it) into the world frame. Methods return new objects (evo's in-place `align()` style is
avoided on purpose).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from hybrid_vio.conventions import make_transform, se3_inverse
from hybrid_vio.errors import HybridVioError

ROTATION_TOLERANCE = 1e-4  # |R^T R - I|_max and |det R - 1|; KITTI files print 6-7 significant digits


def check_rotations(R: np.ndarray, what: str = "pose", path=None, first_line: int | None = None) -> None:
    """Raise HybridVioError naming the first matrix of R (N, 3, 3) that is not a rotation."""
    err, det, bad = _rotation_errors(R)
    bad = np.flatnonzero(bad)
    if bad.size:
        k = int(bad[0])
        line = None if first_line is None else first_line + k
        raise HybridVioError(
            f"{what} {k} is not a rotation (|R^T R - I| = {err[k]:.2g}, det = {det[k]:.4g})",
            path=path, line=line, frame=None if line is not None else k)


def _rotation_errors(R: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """|R^T R - I| (max entry), det and whether each matrix of R (N, 3, 3) is not a rotation, (N,) each."""
    err = np.abs(np.einsum("nji,njk->nik", R, R) - np.eye(3)).max(axis=(1, 2))
    det = np.linalg.det(R)
    return err, det, (err > ROTATION_TOLERANCE) | (np.abs(det - 1.0) > ROTATION_TOLERANCE) | ~np.isfinite(err)


def check_transform(T, what: str = "transform", path=None) -> np.ndarray:
    """T as a float (4, 4) rigid transform; HybridVioError naming `what` when it is not one (shape, finite values,
    bottom row [0, 0, 0, 1], rotation block)."""
    try:
        T = np.asarray(T, dtype=float)
    except (TypeError, ValueError):
        raise HybridVioError(f"{what} must be a 4x4 matrix of numbers", path=path) from None
    if T.shape != (4, 4):
        raise HybridVioError(f"{what} must be a 4x4 matrix, got shape {T.shape}", path=path)
    if not np.all(np.isfinite(T)):
        raise HybridVioError(f"{what} has a value that is NaN or infinite", path=path)
    if np.abs(T[3] - [0.0, 0.0, 0.0, 1.0]).max() > ROTATION_TOLERANCE:
        raise HybridVioError(f"{what} must have the bottom row [0, 0, 0, 1], got {T[3].tolist()}", path=path)
    err, det, bad = _rotation_errors(T[None, :3, :3])
    if bad[0]:
        raise HybridVioError(f"{what}'s rotation block is not a rotation (|R^T R - I| = {err[0]:.2g}, det = "
                             f"{det[0]:.4g})", path=path)
    return T


def check_timestamps(t_s: np.ndarray, what: str = "timestamps", path=None, first_line: int | None = None,
                     strict: bool = True, unit: str = "s") -> None:
    """Raise HybridVioError at the first non-finite or non-increasing timestamp of t_s (N,), given in `unit`
    ('s', or 'ns' for the integers of EuRoC files, shown in s)."""
    bad = np.flatnonzero(~np.isfinite(t_s))
    if bad.size:
        k = int(bad[0])
        raise HybridVioError(f"{what}: value {k} is not finite", path=path,
                             line=None if first_line is None else first_line + k, frame=k if first_line is None else None)
    step = np.diff(t_s)
    bad = np.flatnonzero(step <= 0 if strict else step < 0)
    if bad.size:
        k = int(bad[0]) + 1
        def show(t):  # a time in ns as seconds: a float64 holds 1.4e18 ns to only 256 ns, and seconds read better
            return f"{float(t) * 1e-9:.6f} s" if unit == "ns" else f"{float(t)!r} {unit}"
        raise HybridVioError(f"{what}: time {show(t_s[k])} does not increase after {show(t_s[k - 1])}", path=path,
                             line=None if first_line is None else first_line + k, frame=k if first_line is None else None)


def nearest_rotation(M: np.ndarray) -> np.ndarray:
    """The rotation closest to a 3x3 matrix M in the Frobenius norm."""
    U, _, Vt = np.linalg.svd(M)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    return U @ D @ Vt


@dataclass(frozen=True)
class Trajectory:
    """t_s (N,) strictly increasing seconds; poses (N, 4, 4) T_world_frame."""

    t_s: np.ndarray
    poses: np.ndarray

    def __post_init__(self):
        t_s = np.asarray(self.t_s, dtype=float)
        poses = np.asarray(self.poses, dtype=float)
        if t_s.ndim != 1:
            raise HybridVioError(f"trajectory timestamps must be 1-D, got shape {t_s.shape}")
        if poses.shape != (len(t_s), 4, 4):
            raise HybridVioError(f"trajectory poses must have shape ({len(t_s)}, 4, 4), got {poses.shape}")
        if not np.all(np.isfinite(poses)):
            k = int(np.flatnonzero(~np.isfinite(poses).all(axis=(1, 2)))[0])
            raise HybridVioError("pose has a non-finite value", frame=k)
        if not np.allclose(poses[:, 3, :], [0.0, 0.0, 0.0, 1.0]):
            raise HybridVioError("the last row of every pose must be [0 0 0 1]")
        check_timestamps(t_s, "trajectory timestamps")
        check_rotations(poses[:, :3, :3])
        t_s.setflags(write=False)
        poses.setflags(write=False)
        object.__setattr__(self, "t_s", t_s)
        object.__setattr__(self, "poses", poses)

    def __len__(self) -> int:
        return len(self.t_s)

    @property
    def positions(self) -> np.ndarray:
        """(N, 3) positions of the frame in the world."""
        return self.poses[:, :3, 3]

    @classmethod
    def from_relative(cls, t_s: np.ndarray, relative: np.ndarray, first: np.ndarray | None = None) -> "Trajectory":
        """Compose relative poses (N-1, 4, 4) `T_k_k+1` from `first` (default identity) into N poses.

        Each product is projected back onto SO(3): rounding in thousands of products (and file precision of the
        inputs) would otherwise drift out of the rotation tolerance.
        """
        poses = np.empty((len(relative) + 1, 4, 4))
        poses[0] = np.eye(4) if first is None else first
        for k, rel in enumerate(relative):
            poses[k + 1] = poses[k] @ rel
            poses[k + 1, :3, :3] = nearest_rotation(poses[k + 1, :3, :3])
        return cls(t_s, poses)

    def relative(self, step: int = 1) -> np.ndarray:
        """(N - step, 4, 4) relative poses T_k_k+step = T_world_k^-1 T_world_k+step."""
        return se3_inverse(self.poses[:-step]) @ self.poses[step:]

    def path_length(self) -> np.ndarray:
        """(N,) cumulative distance travelled, 0 at the first pose, metres."""
        steps = np.linalg.norm(np.diff(self.positions, axis=0), axis=1)
        return np.concatenate([[0.0], np.cumsum(steps)])

    def interpolate(self, t_query: np.ndarray) -> "Trajectory":
        """Poses at t_query (M,) inside [t_0, t_N-1]: slerp on rotation, linear on position."""
        t_query = np.asarray(t_query, dtype=float)
        if len(self) < 2:
            raise HybridVioError("cannot interpolate a trajectory of fewer than 2 poses")
        outside = (t_query < self.t_s[0] - 1e-9) | (t_query > self.t_s[-1] + 1e-9)
        if outside.any():
            k = int(np.flatnonzero(outside)[0])
            raise HybridVioError(f"time {float(t_query[k])!r} is outside the trajectory [{float(self.t_s[0])!r}, {float(self.t_s[-1])!r}]")
        t_clip = np.clip(t_query, self.t_s[0], self.t_s[-1])
        R = Slerp(self.t_s, Rotation.from_matrix(self.poses[:, :3, :3]))(t_clip).as_matrix()
        p = np.stack([np.interp(t_clip, self.t_s, self.positions[:, i]) for i in range(3)], axis=1)
        return Trajectory(t_query, make_transform(R, p))

    def transformed(self, T_new_world: np.ndarray) -> "Trajectory":
        """The same motion expressed in another world frame: poses T_new_world @ T_world_frame."""
        return Trajectory(self.t_s, np.asarray(T_new_world) @ self.poses)

    def with_frame(self, T_frame_other: np.ndarray) -> "Trajectory":
        """The trajectory of another rigidly attached frame: poses T_world_frame @ T_frame_other."""
        return Trajectory(self.t_s, self.poses @ np.asarray(T_frame_other))

    def subset(self, index) -> "Trajectory":
        return Trajectory(self.t_s[index], self.poses[index])
