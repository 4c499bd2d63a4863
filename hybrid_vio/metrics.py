"""Trajectory metrics: KITTI devkit t_rel / r_rel, ATE (none / SE(3) / Sim(3) / 4-DoF alignment), RPE, horizontal error.

All functions take ground truth and estimate as `Trajectory` objects of the same frame at the same times
(the caller associates them). Nothing here changes its inputs.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from hybrid_vio.conventions import rotation_angle, se3_inverse, so3_exp
from hybrid_vio.errors import HybridVioError
from hybrid_vio.trajectory import Trajectory

DEVKIT_LENGTHS_M = (100.0, 200.0, 300.0, 400.0, 500.0, 600.0, 700.0, 800.0)
DEVKIT_STEP_FRAMES = 10


@dataclass(frozen=True)
class KittiSegmentErrors:
    """Devkit segments: first_frame (S,), length_m (S,), t_err (S,) m/m, r_err (S,) rad/m, all float32 as the devkit."""

    first_frame: np.ndarray
    length_m: np.ndarray
    t_err: np.ndarray
    r_err: np.ndarray

    @property
    def segments(self) -> int:
        return len(self.t_err)

    @property
    def t_rel_pct(self) -> float:
        """Mean translation error over all segments, percent (nan without segments)."""
        return float(_devkit_mean(self.t_err) * 100.0)

    @property
    def r_rel_deg_per_100m(self) -> float:
        """Mean rotation error over all segments, degrees per 100 m."""
        return float(np.degrees(_devkit_mean(self.r_err)) * 100.0)

    def per_length(self) -> dict[float, dict[str, float]]:
        """Length (m) -> {"t_rel_pct", "r_rel_deg_per_100m", "segments"} for lengths that have segments."""
        out = {}
        for length in DEVKIT_LENGTHS_M:
            sel = self.length_m == np.float32(length)
            if sel.any():
                part = KittiSegmentErrors(self.first_frame[sel], self.length_m[sel], self.t_err[sel], self.r_err[sel])
                out[length] = {"t_rel_pct": part.t_rel_pct, "r_rel_deg_per_100m": part.r_rel_deg_per_100m,
                               "segments": part.segments}
        return out

    @staticmethod
    def concatenate(parts: list["KittiSegmentErrors"]) -> "KittiSegmentErrors":
        """All segments of several sequences together, as the devkit averages them."""
        return KittiSegmentErrors(*(np.concatenate([getattr(p, f) for p in parts]) for f in
                                    ("first_frame", "length_m", "t_err", "r_err")))


def _devkit_mean(values: np.ndarray) -> np.float32:
    if len(values) == 0:
        return np.float32(np.nan)
    total = np.cumsum(values.astype(np.float32), dtype=np.float32)[-1]  # sequential float sum, as the devkit
    return np.float32(total / np.float32(len(values)))


def _devkit_distances(positions: np.ndarray) -> np.ndarray:
    """Cumulative path length (N,) accumulated in single precision, as the devkit's trajectoryDistances."""
    step = np.diff(positions, axis=0).astype(np.float32)
    lengths = np.sqrt((step * step).sum(axis=1, dtype=np.float32), dtype=np.float32)
    return np.concatenate([[np.float32(0.0)], np.cumsum(lengths, dtype=np.float32)])


def kitti_relative_errors(gt: Trajectory, est: Trajectory, lengths_m=DEVKIT_LENGTHS_M,
                          step_frames: int = DEVKIT_STEP_FRAMES) -> KittiSegmentErrors:
    """The KITTI odometry devkit's segment errors (evaluate_odometry.cpp, notes/kitti.md), no alignment.

    For first frames i = 0, step, 2 step, ... and each length L: j = the first frame whose ground-truth path length
    from i exceeds L (the pair is skipped when there is none); E = (EST_i^-1 EST_j)^-1 (GT_i^-1 GT_j);
    t_err = |t(E)| / L, r_err = angle(E) / L.
    """
    _check_same_length(gt, est)
    dist = _devkit_distances(gt.positions)
    firsts, lens, t_errs, r_errs = [], [], [], []
    for i in range(0, len(gt), step_frames):
        for length in lengths_m:
            length32 = np.float32(length)
            j = int(np.searchsorted(dist, np.float32(dist[i] + length32), side="right"))
            if j >= len(dist):
                continue
            # the devkit's general inverse (Matrix::inv), not the rigid one: poses read from files are orthonormal
            # to 1e-7 only, and the devkit's arccos turns the difference into a rotation error of its own
            delta_gt = np.linalg.inv(gt.poses[i]) @ gt.poses[j]
            delta_est = np.linalg.inv(est.poses[i]) @ est.poses[j]
            E = np.linalg.inv(delta_est) @ delta_gt
            firsts.append(i)
            lens.append(length32)
            t_errs.append(np.float32(np.linalg.norm(E[:3, 3].astype(np.float32))) / length32)
            r_errs.append(_devkit_rotation_error(E) / length32)
    return KittiSegmentErrors(np.array(firsts, dtype=int), np.array(lens, dtype=np.float32),
                              np.array(t_errs, dtype=np.float32), np.array(r_errs, dtype=np.float32))


def _devkit_rotation_error(E: np.ndarray) -> np.float32:
    trace = np.float32(E[0, 0]) + np.float32(E[1, 1]) + np.float32(E[2, 2])
    d = np.float32(0.5 * (float(trace) - 1.0))
    return np.float32(np.arccos(np.clip(d, np.float32(-1.0), np.float32(1.0))))


# ---------------------------------------------------------------- alignment and ATE
def umeyama_alignment(source: np.ndarray, target: np.ndarray, with_scale: bool) -> tuple[np.ndarray, np.ndarray, float]:
    """Least-squares (R, t, s) with target ~ s R source + t (Umeyama 1991). source, target (N, 3). With scale and
    source positions that do not spread (all the same), s is NaN."""
    if len(source) < 3:
        raise HybridVioError("alignment needs at least 3 positions")
    mu_s, mu_t = source.mean(axis=0), target.mean(axis=0)
    xs, xt = source - mu_s, target - mu_t
    cov = xt.T @ xs / len(source)
    U, d, Vt = np.linalg.svd(cov)
    S = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        S[2, 2] = -1.0
    R = U @ S @ Vt
    spread = (xs * xs).sum(axis=1).mean()
    if with_scale and not spread > 0:  # every source position the same: no scale to fit
        return R, mu_t - mu_s, float("nan")
    scale = float(np.trace(np.diag(d) @ S) / spread) if with_scale else 1.0
    t = mu_t - scale * R @ mu_s
    return R, t, scale


def unit_vector(v, what: str) -> np.ndarray:
    """v (3,) scaled to length 1; a HybridVioError naming `what` for anything else (zero, non-finite, not 3)."""
    v = np.asarray(v, dtype=float).reshape(-1)
    n = np.linalg.norm(v) if v.shape == (3,) and np.isfinite(v).all() else 0.0
    if not n > 0:
        raise HybridVioError(f"{what} must be a nonzero 3-vector, got {v.tolist()}")
    return v / n


def four_dof_alignment(source: np.ndarray, target: np.ndarray, up_source, up_target) -> tuple[np.ndarray, np.ndarray]:
    """Least-squares (R, t) with target ~ R source + t among the rotations that take up_source to up_target (the
    direction against gravity in each world): VIO's yaw-and-translation alignment, which keeps a tilt error in the
    score, where SE(3) alignment would rotate it away. source, target (N, 3). Closed form: R = Rot(u, theta) R0,
    R0 the smallest rotation from up_source to up_target, u = up_target, and
    theta = atan2(sum (u x a_i) . b_i, sum a_i . b_i - (a_i . u)(b_i . u)) over the centred positions
    a_i = R0 (x_i - mean x), b_i = y_i - mean y."""
    from graph.initialization import rotation_between
    if len(source) < 2:
        raise HybridVioError("a 4-DoF alignment needs at least 2 positions")
    u = unit_vector(up_target, "up_target")
    R0 = rotation_between(unit_vector(up_source, "up_source"), u)
    mu_s, mu_t = source.mean(axis=0), target.mean(axis=0)
    a, b = (source - mu_s) @ R0.T, target - mu_t
    sin_part = float(np.sum(np.cross(u, a) * b))
    cos_part = float(np.sum(a * b) - np.sum((a @ u) * (b @ u)))
    R = so3_exp(u * np.arctan2(sin_part, cos_part)) @ R0
    return R, mu_t - R @ mu_s


def ate_rmse(gt: Trajectory, est: Trajectory, align: str = "none", up_gt=None, up_est=None) -> float:
    """RMSE (m) of position errors after alignment 'none', 'se3', 'sim3' or '4dof' of the estimate onto the truth;
    '4dof' needs the up direction (against gravity) of each world, up_gt and up_est (3,) (`four_dof_alignment`)."""
    _check_same_length(gt, est)
    p_est = est.positions
    if align in ("se3", "sim3"):
        R, t, s = umeyama_alignment(p_est, gt.positions, with_scale=align == "sim3")
        p_est = s * p_est @ R.T + t
    elif align == "4dof":
        if up_gt is None or up_est is None:
            raise HybridVioError("the 4-DoF ATE needs the up direction of both worlds (up_gt, up_est)")
        R, t = four_dof_alignment(p_est, gt.positions, up_est, up_gt)
        p_est = p_est @ R.T + t
    elif align != "none":
        raise HybridVioError(f"unknown alignment {align!r}; allowed: none, se3, sim3, 4dof")
    return float(np.sqrt(np.mean(np.sum((p_est - gt.positions) ** 2, axis=1))))


@dataclass(frozen=True)
class RpeResult:
    """RMSE of relative pose errors over the pairs used: translation (m) and rotation (deg)."""

    trans_m: float
    rot_deg: float
    pairs: int


def rpe(gt: Trajectory, est: Trajectory, delta: float = 1, unit: str = "frames", all_pairs: bool = False) -> RpeResult:
    """Relative pose error E = (GT_i^-1 GT_j)^-1 (EST_i^-1 EST_j) over pairs (i, j).

    unit 'frames': j = i + delta; unit 'm': j = the first frame whose ground-truth path length from i reaches delta.
    all_pairs False steps i by delta frames (unit 'frames') or starts the next pair at j (unit 'm'), as evo does
    with pairs taken along the reference (`pairs_from_reference=True`; evo's default walks the estimate's path).
    """
    _check_same_length(gt, est)
    pairs = _rpe_pairs(gt, delta, unit, all_pairs)
    if not pairs:
        raise HybridVioError(f"no pose pairs {delta} {unit} apart in a trajectory of {len(gt)} poses")
    i, j = np.array(pairs).T
    E = se3_inverse(se3_inverse(gt.poses[i]) @ gt.poses[j]) @ (se3_inverse(est.poses[i]) @ est.poses[j])
    trans = np.linalg.norm(E[:, :3, 3], axis=1)
    rot = np.degrees(rotation_angle(E[:, :3, :3]))
    return RpeResult(float(np.sqrt(np.mean(trans ** 2))), float(np.sqrt(np.mean(rot ** 2))), len(pairs))


def frame_step_errors(gt: Trajectory, est: Trajectory) -> tuple[np.ndarray, np.ndarray]:
    """Per consecutive frame pair (N-1,): the translation error (m) of the estimate's relative pose, as `rpe` over
    one frame, and the ground-truth distance (m) between the two frames. NaN where either pose is missing."""
    _check_same_length(gt, est)
    E = se3_inverse(gt.relative()) @ est.relative()
    return np.linalg.norm(E[:, :3, 3], axis=1), np.linalg.norm(np.diff(gt.positions, axis=0), axis=1)


def step_error_pct(errors_m: np.ndarray, distances_m: np.ndarray) -> float:
    """The local counterpart of t_rel: RMS of per-frame translation errors (m) over the mean distance per frame, in
    %, pairs with a finite error only (pool several trajectories by concatenating their `frame_step_errors`)."""
    ok = np.isfinite(errors_m) & np.isfinite(distances_m)
    if not ok.any() or distances_m[ok].mean() <= 0:
        return float("nan")
    return float(100.0 * np.sqrt(np.mean(errors_m[ok] ** 2)) / distances_m[ok].mean())


def rotation_around_pairs(gt: Trajectory, frames: int) -> np.ndarray:
    """Per consecutive frame pair k (N-1,): the angle (rad) of the ground truth's rotation between frames
    k - frames // 2 and k + 1 + frames // 2 (cut at the ends): how much the vehicle turns in the `frames` around the
    pair, to split per-frame errors into straight stretches, gentle curves and turns."""
    if frames < 0:
        raise HybridVioError(f"a window of frames must be >= 0, got {frames}")
    n, half = len(gt), frames // 2
    k = np.arange(n - 1)
    first, last = np.maximum(0, k - half), np.minimum(n - 1, k + 1 + half)
    R = gt.poses[:, :3, :3]
    return rotation_angle(np.swapaxes(R[first], -1, -2) @ R[last])


def _rpe_pairs(gt: Trajectory, delta: float, unit: str, all_pairs: bool) -> list[tuple[int, int]]:
    n = len(gt)
    if unit == "frames":
        step = int(delta)
        if step < 1 or step != delta:
            raise HybridVioError(f"a frame delta must be a whole number >= 1, got {delta}")
        starts = range(0, n - step) if all_pairs else range(0, n - step, step)
        return [(i, i + step) for i in starts]
    if unit == "m":
        if not (np.isfinite(delta) and delta > 0):
            raise HybridVioError(f"a distance delta must be a length > 0 m, got {delta}")
        dist = gt.path_length()
        pairs, i = [], 0
        while i < n:
            j = int(np.searchsorted(dist, dist[i] + delta, side="left"))
            if j >= n:
                break
            pairs.append((i, j))
            i = i + 1 if all_pairs else j
        return pairs
    raise HybridVioError(f"unknown RPE unit {unit!r}; allowed: frames, m")


def horizontal_position_error(gt: Trajectory, est: Trajectory, vertical_axis: int = 2) -> float:
    """The paper's horizontal position error: RMS of |p_xy - p_xy_gt| (m), the plane normal to `vertical_axis`.
    No alignment: it means something only for an estimate in the ground truth's world (started from it).

    vertical_axis: 2 for z-up worlds (EuRoC, TUM files), 1 for the KITTI camera-0 world (y down).
    """
    _check_same_length(gt, est)
    plane = [a for a in range(3) if a != vertical_axis]
    diff = est.positions[:, plane] - gt.positions[:, plane]
    return float(np.sqrt(np.mean(np.sum(diff ** 2, axis=1))))


@dataclass(frozen=True)
class EvaluationSummary:
    """Everything `hybrid-vio evaluate` reports for one trajectory pair."""

    t_rel_pct: float
    r_rel_deg_per_100m: float
    segments: int
    ate_m: float
    ate_se3_m: float
    ate_sim3_m: float
    ate_4dof_m: float
    rpe_trans_m: float
    rpe_rot_deg: float
    step_error_pct: float
    hpe_m: float
    path_length_m: float
    per_length: dict = field(default_factory=dict)

    def as_dict(self) -> dict:
        d = dict(self.__dict__)
        d["per_length"] = {f"{int(k)}": v for k, v in self.per_length.items()}
        return {k: (None if isinstance(v, float) and not np.isfinite(v) else v) for k, v in d.items()}


def evaluate(gt: Trajectory, est: Trajectory, vertical_axis: int = 2, up_gt=None, up_est=None) -> EvaluationSummary:
    """All metrics of one trajectory pair; ATE without alignment is `ate_m` (odometry starts at the truth). The
    4-DoF ATE takes the up directions (3,) of the two worlds (`four_dof_ups`; NaN without a known up)."""
    kitti = kitti_relative_errors(gt, est)
    step = rpe(gt, est, 1, "frames")
    up_gt, up_est = four_dof_ups(vertical_axis, up_gt, up_est)
    ate_4dof = ate_rmse(gt, est, "4dof", up_gt, up_est) if np.isfinite(up_est).all() else float("nan")
    return EvaluationSummary(
        t_rel_pct=kitti.t_rel_pct, r_rel_deg_per_100m=kitti.r_rel_deg_per_100m, segments=kitti.segments,
        ate_m=ate_rmse(gt, est, "none"), ate_se3_m=ate_rmse(gt, est, "se3"), ate_sim3_m=ate_rmse(gt, est, "sim3"),
        ate_4dof_m=ate_4dof,
        rpe_trans_m=step.trans_m, rpe_rot_deg=step.rot_deg, step_error_pct=step_error_pct(*frame_step_errors(gt, est)),
        hpe_m=horizontal_position_error(gt, est, vertical_axis),
        path_length_m=float(gt.path_length()[-1]), per_length=kitti.per_length())


def four_dof_ups(vertical_axis: int, up_gt=None, up_est=None) -> tuple[np.ndarray, np.ndarray]:
    """The up directions (3,) of the ground truth's world and the estimate's that the 4-DoF ATE takes. up_gt
    default: +axis `vertical_axis`, whose sign does not matter while both worlds share it, so an up_est needs an
    explicit up_gt; up_est default: up_gt (the estimate in the ground truth's world). An up_est of NaN stands for a
    world without a known up (network mode's camera world: no 4-DoF ATE)."""
    if up_gt is None and up_est is not None:
        raise HybridVioError("an estimate's up direction needs the ground truth's (up_gt): an axis has no sign")
    up_gt = np.eye(3)[vertical_axis] if up_gt is None else np.asarray(up_gt, dtype=float)
    return up_gt, up_gt if up_est is None else np.asarray(up_est, dtype=float)


def _check_same_length(gt: Trajectory, est: Trajectory) -> None:
    if len(gt) != len(est):
        raise HybridVioError(f"ground truth has {len(gt)} poses, the estimate {len(est)}: associate them first")
