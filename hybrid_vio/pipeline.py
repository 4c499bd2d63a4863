"""The hybrid: the network's relative poses and learned covariances as factors in the GTSAM sliding window.

One streaming loop per sequence, frame by frame, causal:
    image k and the IMU up to t_k arrive
    network mode : the network's relative pose of pair (k-1, k) is composed onto the previous pose
    fused mode   : the same relative pose, with its covariance moved into GTSAM's tangent order, becomes a
                   BetweenFactorPose3 next to the CombinedImuFactor of the interval (chi-square gated)
    imu mode     : the graph with IMU factors only (dead reckoning with priors), the baseline
The world is the ground truth's world; its gravity vector comes with the sequence (`Sequence.gravity_world_m_s2`),
so no rotation to a z-up frame is needed. The IMU body is the IMU frame: T_world_body = T_world_cam @ T_cam_imu.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from hybrid_vio.conventions import pose6_cov_to_tangent_cov, pose6_to_matrix, se3_inverse
from hybrid_vio.errors import HybridVioError
from hybrid_vio.sequence import Sequence
from hybrid_vio.trajectory import Trajectory
from hybrid_vio.windows import imu_for_pair, prepare_image

MODES = ("network", "fused", "imu")
REPO_CONFIGS = Path(__file__).resolve().parents[1] / "configs"


@dataclass
class RunResult:
    """What one mode produced on one sequence.

    trajectory: online estimate of T_world_cam at every frame; smoothed: after the window (fused / imu modes);
    cov_pose_body (N, 6, 6): online marginal covariance of T_world_body, GTSAM order [rot, trans] (graph modes);
    net_pose6 / net_var (N-1, 6): the network's relative poses of T_ck_ck+1 and their variances ([t, psi]; NaN where
    there was no prediction); stats: counters (gated measurements, rebuilds, ...) and timing.
    """

    sequence: str
    mode: str
    trajectory: Trajectory
    smoothed: Trajectory | None = None
    cov_pose_body: np.ndarray | None = None
    net_pose6: np.ndarray | None = None
    net_var: np.ndarray | None = None
    stats: dict = field(default_factory=dict)


def default_graph_config(seq: Sequence, data_dir: Path | None = None) -> Path:
    """The estimator config that fits the sequence's IMU: real KITTI, EuRoC, or the synthetic MEMS IMU."""
    source = "real"
    if data_dir is not None:
        calib = data_dir / "sequences" / seq.name / "calib.yaml"
        if calib.is_file():
            from hybrid_vio.datasets.kitti import read_sequence_calib
            source = read_sequence_calib(calib).imu_source
            if source == "simulated":
                return REPO_CONFIGS / "graph" / "synthetic.yaml"
    if seq.imu_noise:  # EuRoC's sensor.yaml
        return REPO_CONFIGS / "graph" / "euroc.yaml"
    return REPO_CONFIGS / "graph" / "kitti.yaml"


def load_graph_config(path: Path):
    from graph.config import EstimatorConfig
    from hybrid_vio.config import load_config
    return load_config(path, EstimatorConfig)


def initial_state(seq: Sequence) -> tuple[np.ndarray, np.ndarray]:
    """T_world_body (4, 4) and v_world (3,) at frame 0 from the ground truth (second-order forward difference)."""
    if seq.gt is None or len(seq) < 3:
        raise HybridVioError(f"sequence {seq.name}: the graph needs ground truth for its first pose (or a static "
                             "start)")
    T_world_body = seq.gt.poses @ seq.calib.T_cam_imu
    p = T_world_body[:3, :3, 3]
    t = seq.cam_t_s[:3]
    # derivative at t0 of the parabola through the first three body positions
    h1, h2 = t[1] - t[0], t[2] - t[0]
    v0 = (-(h1 + h2) / (h1 * h2)) * p[0] + (h2 / (h1 * (h2 - h1))) * p[1] - (h1 / (h2 * (h2 - h1))) * p[2]
    return T_world_body[0], v0


class _FrameStream:
    """Reads image k lazily, resized for the network, and the IMU of each pair; a missing or unreadable image is
    a dropped frame (a warning, no prediction for its pairs)."""

    def __init__(self, seq: Sequence, height: int, width: int, n_imu: int, warn):
        self.seq, self.height, self.width, self.n_imu, self.warn = seq, height, width, n_imu, warn
        self.previous = None

    def image(self, k: int):
        if self.seq.images is None or not self.seq.images.has(k):
            return None
        try:
            return prepare_image(self.seq.images.read(k), self.height, self.width)
        except HybridVioError as err:
            self.warn(f"skipping unreadable frame: {err}")
            return None

    def pair_imu(self, k: int) -> np.ndarray | None:
        """IMU of pair (k-1, k), or None over an IMU gap."""
        if self.seq.imu is None or not self.seq.imu_interval_valid[k - 1]:
            return None
        return imu_for_pair(self.seq.imu, self.seq.cam_t_s[k - 1], self.seq.cam_t_s[k], self.n_imu)


def run_sequence(seq: Sequence, mode: str, model=None, graph_config=None, progress: bool = False,
                 warn=print) -> RunResult:
    """Stream one sequence through the chosen mode. model: a LoadedNetwork (network / fused); graph_config: an
    EstimatorConfig (fused / imu)."""
    if mode not in MODES:
        raise HybridVioError(f"unknown mode {mode!r}; allowed: {', '.join(MODES)}")
    if mode != "imu" and model is None:
        raise HybridVioError(f"mode {mode} needs a network checkpoint")
    if mode != "network" and seq.imu is None:
        raise HybridVioError(f"mode {mode} needs IMU data, and sequence {seq.name} has none")
    n = len(seq)
    net_pose6, net_var = np.full((n - 1, 6), np.nan), np.full((n - 1, 6), np.nan)
    predictor = stream = None
    if model is not None:
        from hybrid_vio.inference import StreamingPredictor
        predictor = StreamingPredictor(model.model, model.variance_scale)
        v = model.cfg.visual
        stream = _FrameStream(seq, v.image_height, v.image_width, model.cfg.inertial.n_imu, warn)
    estimator = _make_estimator(seq, graph_config) if mode != "network" else None
    T_cam_imu = seq.calib.T_cam_imu
    T_body_cam = se3_inverse(T_cam_imu)

    poses = np.empty((n, 4, 4))
    covs = np.full((n, 6, 6), np.nan) if estimator is not None else None
    T0_body, v0 = initial_state(seq) if seq.gt is not None else (None, None)
    start = time.perf_counter()
    if estimator is not None:
        first = _initialize(estimator, seq, T0_body, v0)
        poses[0] = first.T_world_body @ T_body_cam
        covs[0] = first.cov_pose
    else:
        poses[0] = seq.gt.poses[0] if seq.gt is not None else np.eye(4)
    previous_image = stream.image(0) if stream is not None else None
    bar = _bar(n, progress, f"{seq.name} {mode}")
    imu_cursor = 0
    last_motion = np.eye(4)
    for k in range(1, n):
        if estimator is not None:
            imu_cursor = _feed_imu(estimator, seq, imu_cursor, seq.cam_t_s[k])
        measurement = None
        if stream is not None:
            image = stream.image(k)
            imu = stream.pair_imu(k)
            if image is None or previous_image is None or imu is None:
                predictor.reset()
            else:
                net_pose6[k - 1], net_var[k - 1] = predictor.push(np.stack([previous_image, image]), imu)
                measurement = net_pose6[k - 1]
            previous_image = image
        if estimator is None:
            if measurement is not None:
                last_motion = pose6_to_matrix(measurement)
            poses[k] = poses[k - 1] @ last_motion  # no prediction: constant velocity
        else:
            rel = []
            if measurement is not None and mode == "fused":
                from graph.estimator import RelativePose
                cov = pose6_cov_to_tangent_cov(measurement, np.diag(net_var[k - 1]))
                rel.append(RelativePose(float(seq.cam_t_s[k - 1]), pose6_to_matrix(measurement), cov))
            est = estimator.add_frame(float(seq.cam_t_s[k]), rel)
            poses[k] = est.T_world_body @ T_body_cam
            covs[k] = est.cov_pose
        if bar is not None:
            bar.update(1)
    smoothed = None
    if estimator is not None:
        smoothed_states = estimator.finalize()
        smoothed = Trajectory(seq.cam_t_s, np.stack([s.T_world_body @ T_body_cam for s in smoothed_states]))
    wall = time.perf_counter() - start
    if bar is not None:
        bar.close()
    duration = float(seq.cam_t_s[-1] - seq.cam_t_s[0])
    stats = {"frames": n, "wall_s": wall, "frames_per_s": (n - 1) / wall if wall > 0 else float("inf"),
             "real_time_factor": duration / wall if wall > 0 else float("inf"),
             "network_predictions": int(np.isfinite(net_pose6).all(axis=1).sum())}
    if estimator is not None:
        s = estimator.stats
        latency = np.array(s.latency_s) * 1e3
        stats.update(accepted=s.accepted, gated=s.gated, rebuilds=s.rebuilds, imu_gap_intervals=s.imu_gap_intervals,
                     latency_ms_median=float(np.median(latency)) if len(latency) else None,
                     latency_ms_p99=float(np.percentile(latency, 99)) if len(latency) else None)
    return RunResult(seq.name, mode, _nearest_rotations(seq.cam_t_s, poses), smoothed, covs,
                     net_pose6 if model is not None else None, net_var if model is not None else None, stats)


def _nearest_rotations(t_s, poses) -> Trajectory:
    from hybrid_vio.trajectory import nearest_rotation
    poses = poses.copy()
    for T in poses:
        T[:3, :3] = nearest_rotation(T[:3, :3])
    return Trajectory(t_s, poses)


def _make_estimator(seq: Sequence, graph_config):
    from graph.estimator import SlidingWindowEstimator
    if graph_config is None:
        graph_config = load_graph_config(default_graph_config(seq))
    return SlidingWindowEstimator(graph_config, se3_inverse(seq.calib.T_cam_imu), seq.gravity_world_m_s2)


def _initialize(estimator, seq: Sequence, T0_body, v0):
    t0 = float(seq.cam_t_s[0])
    upto = int(np.searchsorted(seq.imu.t_s, t0, side="right"))
    if T0_body is None:  # no ground truth: a static start on the IMU samples before frame 0
        if upto < 10:
            raise HybridVioError(f"sequence {seq.name}: no ground truth and under 10 IMU samples before frame 0 "
                                 "for a static initialisation")
        return estimator.initialize_static(seq.imu.t_s[:upto], seq.imu.accel_m_s2[:upto], seq.imu.gyro_rad_s[:upto])
    if upto:
        estimator.add_imu(seq.imu.t_s[:upto], seq.imu.accel_m_s2[:upto], seq.imu.gyro_rad_s[:upto])
    return estimator.initialize(t0, T0_body, v0)


def _feed_imu(estimator, seq: Sequence, cursor: int, until_t_s: float) -> int:
    """Give the estimator the IMU samples after the cursor up to until_t_s (+ one past it, which preintegration
    needs to cover the interval's end). Returns the new cursor."""
    end = min(int(np.searchsorted(seq.imu.t_s, until_t_s, side="right")) + 1, len(seq.imu))
    start = max(cursor, int(np.searchsorted(seq.imu.t_s, seq.cam_t_s[0], side="right")))
    if end > start:
        estimator.add_imu(seq.imu.t_s[start:end], seq.imu.accel_m_s2[start:end], seq.imu.gyro_rad_s[start:end])
    return max(end, cursor)


def _bar(total: int, enabled: bool, desc: str):
    if not enabled:
        return None
    from tqdm import tqdm
    return tqdm(total=total, initial=1, desc=desc, unit="frame", dynamic_ncols=True)
