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

import logging
import time
import weakref
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from hybrid_vio.conventions import se3_inverse
from hybrid_vio.errors import HybridVioError
from hybrid_vio.logs import EventCounter
from hybrid_vio.progress import progress_bar
from hybrid_vio.resources import config_path
from hybrid_vio.sequence import Sequence
from hybrid_vio.trajectory import Trajectory
from hybrid_vio.windows import imu_for_pair, prepare_image, to_channels

MODES = ("network", "fused", "imu")
UNREADABLE_SHOWN = 5  # unreadable images named one line each; more are counted into the sequence's summary

logger = logging.getLogger(__name__)


@dataclass
class RunResult:
    """What one mode produced on one sequence.

    trajectory: online estimate of T_world_cam at every frame; smoothed: after the window (fused / imu modes);
    cov_pose_body (N, 6, 6): online marginal covariance of T_world_body, GTSAM order [rot, trans] (graph modes);
    net_pose6 / net_var (N-1, 6): the network's relative poses of T_ck_ck+1 and their variances ([t, psi]; NaN where
    there was no prediction); stats: counters (gated measurements, rebuilds, ...) and timing; gate_log (M, 4):
    per gated-or-accepted measurement (frame i, frame j, squared Mahalanobis innovation, accepted 0/1).
    """

    sequence: str
    mode: str
    trajectory: Trajectory
    smoothed: Trajectory | None = None
    cov_pose_body: np.ndarray | None = None
    net_pose6: np.ndarray | None = None
    net_var: np.ndarray | None = None
    stats: dict = field(default_factory=dict)
    gate_log: np.ndarray | None = None


def default_graph_config(seq: Sequence, data_dir: Path | None = None) -> Path:
    """The estimator config that fits the sequence's IMU: real KITTI, EuRoC, or the synthetic MEMS IMU."""
    if data_dir is not None:
        calib = data_dir / "sequences" / seq.name / "calib.yaml"
        if calib.is_file():
            from hybrid_vio.datasets.kitti import read_sequence_calib
            entry = read_sequence_calib(calib)
            if entry.graph_config:
                return config_path(f"graph/{entry.graph_config}.yaml")
            if entry.imu_source == "simulated":
                return config_path("graph/synthetic.yaml")
    if seq.imu_noise:  # EuRoC's sensor.yaml
        return config_path("graph/euroc.yaml")
    return config_path("graph/kitti.yaml")


def load_graph_config(path: Path):
    """An EstimatorConfig from YAML. `imu_gap_s` may not be set there: it is derived per sequence from the IMU's
    nominal rate by the loaders' gap rule (`with_imu_gap_rule`), so that loader and graph agree on what a gap is."""
    from graph.config import EstimatorConfig
    from hybrid_vio.config import from_dict, load_yaml_mapping
    data = load_yaml_mapping(path)
    if "imu_gap_s" in data:
        raise HybridVioError("imu_gap_s is not set in a config: it follows from the IMU's nominal sample rate "
                             "(gaps are spacings above 2.5 sample periods, as the loaders mark them)", path=path,
                             key="imu_gap_s")
    return from_dict(data, EstimatorConfig, source=str(path))


def with_imu_gap_rule(graph_config, seq: Sequence):
    """graph_config with imu_gap_s set by the loaders' rule for the sequence's IMU (`sanitize.imu_gap_threshold_s`
    of `Sequence.imu_period_s`): the estimator then calls a gap exactly what the loader marked invalid."""
    import dataclasses

    from hybrid_vio.sanitize import imu_gap_threshold_s
    if seq.imu_period_s is None:
        return graph_config
    return dataclasses.replace(graph_config, imu_gap_s=imu_gap_threshold_s(seq.imu_period_s))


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


# images store of a sequence -> frames already reported as skipped, so that running several modes on one loaded
# sequence (compare) reports them once
_REPORTED = weakref.WeakKeyDictionary()


class NetworkSource:
    """Relative-pose measurements from the network: image k is read lazily (resized for the network), and pair
    (k-1, k) with its IMU goes through the causal window. A missing or unreadable image is a dropped frame (no
    measurement for its pairs, the window restarts); so is an IMU gap. Missing image files (data sets drop frames
    on purpose) are counted and reported in one warning by `report`; the first unreadable images get a warning
    each. content_check: frames that fail `image_has_content` count as dropped too."""

    def __init__(self, net, seq: Sequence, content_check: bool = True):
        from hybrid_vio.inference import StreamingPredictor
        self.predictor = StreamingPredictor(net.model, net.variance_scale)
        v = net.cfg.visual
        self.seq, self.height, self.width, self.n_imu = seq, v.image_height, v.image_width, net.cfg.inertial.n_imu
        self.channels = v.image_channels
        self.content_check = content_check
        self.blinded = 0  # frames refused as black, saturated or featureless
        self.skipped = EventCounter()
        self.unreadable = 0
        self._reported = _REPORTED.setdefault(seq.images, set()) if seq.images is not None else set()
        self.previous = self._image(0)

    def _image(self, k: int):
        if self.seq.images is None:
            return None
        if not self.seq.images.has(k):
            if k not in self._reported:
                self._reported.add(k)
                self.skipped.add("frame(s) skipped, image file missing", f"{self.seq.images.paths[k]}, frame {k}")
            return None
        try:
            image = prepare_image(self.seq.images.read(k), self.height, self.width, self.channels)
        except HybridVioError as err:
            if k not in self._reported:
                self._reported.add(k)
                self.unreadable += 1
                if self.unreadable <= UNREADABLE_SHOWN:
                    logger.warning(f"skipping unreadable frame: {err}")
                else:
                    self.skipped.add("more frame(s) skipped, image unreadable", str(err))
            return None
        if self.content_check and not image_has_content(image):
            self.blinded += 1
            return None
        return image

    def _pair_imu(self, k: int) -> np.ndarray | None:
        if self.seq.imu is None or not self.seq.imu_interval_sampled[k - 1]:  # upsampled IMU is still an input
            return None
        return imu_for_pair(self.seq.imu, self.seq.cam_t_s[k - 1], self.seq.cam_t_s[k], self.n_imu)

    def measure(self, k: int):
        """(pose6 (6,), variance (6,)) of T_ck-1_ck, or None."""
        image, imu = self._image(k), self._pair_imu(k)
        previous, self.previous = self.previous, image
        if image is None or previous is None or imu is None:
            self.predictor.reset()
            return None
        return self.predictor.push(np.stack([previous, image]), imu)

    def report(self) -> None:
        """The warning summary of the frames skipped so far (once per frame and loaded sequence)."""
        self.skipped.report(logger, f"sequence {self.seq.name}: ")


class OracleSource:
    """A stand-in for the network: the ground-truth relative pose with seeded Gaussian noise of known sigma on the
    pose 6-vector, and that variance. For tests and for isolating the graph from the network."""

    def __init__(self, seq: Sequence, sigma_t_m: float = 0.03, sigma_r_rad: float = 0.002, seed: int = 0):
        from hybrid_vio.conventions import matrix_to_pose6
        if seq.gt is None:
            raise HybridVioError(f"sequence {seq.name}: the oracle needs ground truth")
        self.truth = matrix_to_pose6(seq.gt.relative())
        self.sigma = np.array([sigma_t_m] * 3 + [sigma_r_rad] * 3)
        self.rng = np.random.default_rng(seed)

    def measure(self, k: int):
        return self.truth[k - 1] + self.rng.normal(size=6) * self.sigma, self.sigma ** 2


def run_sequence(seq: Sequence, mode: str, model=None, graph_config=None, progress: bool = False,
                 source=None, measurement_filter=None, fusion_noise=None, on_frame=None) -> RunResult:
    """Stream one sequence through the chosen mode.

    model: a LoadedNetwork, the measurement source of the network / fused modes; or `source`: any object with
    `measure(k) -> (pose6, variance) | None` for pair (k-1, k) (e.g. OracleSource). measurement_filter: optional
    callable (k, pose6, variance) -> (pose6, variance) | None between source and graph (fault injection).
    graph_config: an EstimatorConfig (fused / imu; default from the sequence's IMU). fusion_noise: the
    `FusionNoiseModel` that turns measurements into factors (default: the model's own, else per-frame).
    on_frame: optional callable (k, estimator) after frame k's graph update (graph modes; diagnostics).
    """
    if mode not in MODES:
        raise HybridVioError(f"unknown mode {mode!r}; allowed: {', '.join(MODES)}")
    if source is None and model is not None and mode != "imu" and seq.images is None:
        raise HybridVioError(f"sequence {seq.name} has no images (no image_0/ or image_2/ folder); mode {mode} needs "
                             "them")
    if source is None and model is not None and mode != "imu":
        source = NetworkSource(model, seq)
    if mode != "imu" and source is None:
        raise HybridVioError(f"mode {mode} needs a network checkpoint")
    if mode != "network" and seq.imu is None:
        raise HybridVioError(f"mode {mode} needs IMU data, and sequence {seq.name} has none")
    if fusion_noise is None:
        from hybrid_vio.fusion_noise import PER_FRAME
        fusion_noise = getattr(model, "fusion_noise", None) or PER_FRAME
    n = len(seq)
    net_pose6, net_var = np.full((n - 1, 6), np.nan), np.full((n - 1, 6), np.nan)
    estimator = _make_estimator(seq, graph_config) if mode != "network" else None
    T_body_cam = se3_inverse(seq.calib.T_cam_imu)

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
    bar = progress_bar(n, f"{seq.name} {mode}", unit="frame", initial=1, enabled=progress)
    imu_cursor = 0
    for k in range(1, n):
        if estimator is not None:
            imu_cursor = _feed_imu(estimator, seq, imu_cursor, seq.cam_t_s[k])
        measurement = source.measure(k) if source is not None else None
        if measurement is not None and measurement_filter is not None:
            measurement = measurement_filter(k, *measurement)
        if measurement is not None:
            net_pose6[k - 1], net_var[k - 1] = measurement
        if estimator is not None:
            rel = []
            if measurement is not None and mode == "fused":
                rel.append(fusion_noise.relative_pose(seq.cam_t_s[k - 1], *measurement))
            est = estimator.add_frame(float(seq.cam_t_s[k]), rel, imu_valid=bool(seq.imu_interval_valid[k - 1]))
            if on_frame is not None:
                on_frame(k, estimator)
            poses[k] = est.T_world_body @ T_body_cam
            covs[k] = est.cov_pose
        if bar is not None:
            bar.update(1)
    smoothed = None
    if estimator is None:  # network mode: dead reckoning, constant velocity over pairs without a measurement
        from hybrid_vio.inference import compose_network_trajectory
        trajectory = compose_network_trajectory(seq.cam_t_s, net_pose6, poses[0])
    else:
        trajectory = _nearest_rotations(seq.cam_t_s, poses)
        smoothed_states = estimator.finalize()
        smoothed = Trajectory(seq.cam_t_s, np.stack([s.T_world_body @ T_body_cam for s in smoothed_states]))
    wall = time.perf_counter() - start
    if bar is not None:
        bar.close()
    if hasattr(source, "report"):
        source.report()
    duration = float(seq.cam_t_s[-1] - seq.cam_t_s[0])
    stats = {"frames": n, "wall_s": wall, "frames_per_s": (n - 1) / wall if wall > 0 else float("inf"),
             "real_time_factor": duration / wall if wall > 0 else float("inf"),
             "measurements": int(np.isfinite(net_pose6).all(axis=1).sum()),
             "frames_without_content": int(getattr(source, "blinded", 0))}
    gate_log = None
    if estimator is not None:
        s = estimator.stats
        latency = np.array(s.latency_s) * 1e3
        stats.update(accepted=s.accepted, gated=s.gated, rebuilds=s.rebuilds, imu_gap_intervals=s.imu_gap_intervals,
                     latency_ms_median=float(np.median(latency)) if len(latency) else None,
                     latency_ms_p99=float(np.percentile(latency, 99)) if len(latency) else None)
        gate_log = np.array(s.gate_log, dtype=float).reshape(-1, 4)
    has_source = source is not None
    return RunResult(seq.name, mode, trajectory, smoothed, covs,
                     net_pose6 if has_source else None, net_var if has_source else None, stats, gate_log)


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
    return SlidingWindowEstimator(with_imu_gap_rule(graph_config, seq), se3_inverse(seq.calib.T_cam_imu),
                                  seq.gravity_world_m_s2)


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

