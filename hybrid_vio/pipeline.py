"""The hybrid: the network's relative poses and learned covariances as factors in the GTSAM sliding window.

`run_sequence` streams one recorded sequence, frame by frame and causally, through `hybrid_vio.online.OnlineVio`
(the one streaming core, also the public API for live use):
    image k and the IMU up to t_k arrive
    network mode : the network's relative pose of pair (k-1, k) is composed onto the previous pose
    fused mode   : the same relative pose, turned into a factor by the fusion noise model (its covariance in GTSAM's
                   tangent order), next to the CombinedImuFactor of the interval (chi-square gated)
    imu mode     : the graph with IMU factors only (dead reckoning with priors), the baseline
With `init='gt'` the world is the ground truth's world, its gravity vector from the sequence
(`Sequence.gravity_world_m_s2`); started without it (static / moving) the world is gravity-aligned, z up, the first
camera at the origin (`graph.initialization`). The IMU body is the IMU frame: T_world_body = T_world_cam @ T_cam_imu.
"""
from __future__ import annotations

import logging
import time
import weakref
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, NamedTuple

import numpy as np

from hybrid_vio.conventions import se3_inverse
from hybrid_vio.errors import GraphDiverged, HybridVioError, StartRefused
from hybrid_vio.logs import EventCounter
from hybrid_vio.online import MODES
from hybrid_vio.progress import progress_bar
from hybrid_vio.resources import config_path
from hybrid_vio.sequence import Sequence
from hybrid_vio.trajectory import Trajectory

MIN_ESTIMATES_KEPT = 3  # a run cut short by a divergence is kept from this many estimates on (an alignment needs 3)
RESTART_NEEDS_FUSED = (
    "restarting after a divergence needs fused mode: network mode has no graph to diverge, and in IMU-only mode "
    "the new start could only be a still one, which an IMU moving at constant speed passes (the new world would "
    "start at zero velocity); fused mode's still test also asks the network's speed")
UNREADABLE_SHOWN = 5  # unreadable images named one line each; more are counted into the sequence's summary
MISSING_IMAGES = "frame(s) have no image file (dropped by the camera or the data set): no relative pose spans them"

logger = logging.getLogger(__name__)


@dataclass
class RunResult:
    """What one mode produced on one sequence.

    trajectory: online estimate of T_world_cam at every frame; smoothed: after the window (fused / imu modes);
    cov_pose_body (N, 6, 6): online marginal covariance of T_world_body, GTSAM order [rot, trans] (graph modes);
    net_pose6 / net_var (N-1, 6): the network's relative poses of T_ck_ck+1 and their variances ([t, psi]; NaN where
    there was no prediction); stats: counters (gated measurements, rebuilds, ...) and timing; gate_log (M, 4):
    per gated-or-accepted measurement (frame i, frame j, squared Mahalanobis innovation, accepted 0/1).
    A run with restarts (`run_sequence(restart_on_divergence=True)`) gives one result per world it kept: its arrays
    cover frames first_frame.. of the sequence, and the gate log's frames count from there (stats' "diverged" and
    "worlds" name frames of the sequence); the first world kept holds the later ones in next_worlds.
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
    world: int = 0
    first_frame: int = 0
    next_worlds: tuple = ()


def default_graph_config(seq: Sequence, data_dir: Path | None = None) -> Path:
    """The estimator config that fits the sequence's IMU: real KITTI, EuRoC, or the synthetic MEMS IMU."""
    if data_dir is not None:
        from hybrid_vio.datasets.kitti import calib_path, read_sequence_calib
        calib = calib_path(data_dir, seq.name)
        if calib.is_file():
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
    """T_world_body (4, 4) and v_world (3,) at frame 0 from the ground truth: the loader's ground-truth velocity
    where it has one (EuRoC), else the derivative of the parabola through the first three body positions."""
    if seq.gt is None or len(seq) < 3:
        raise HybridVioError(f"sequence {seq.name}: the graph needs ground truth for its first pose (or a static "
                             "start)")
    T_world_body = seq.gt.poses @ seq.calib.T_cam_imu
    if "velocity_world_m_s" in seq.gt_states:
        return T_world_body[0], np.asarray(seq.gt_states["velocity_world_m_s"][0], float)
    p = T_world_body[:3, :3, 3]
    t = seq.cam_t_s[:3]
    h1, h2 = t[1] - t[0], t[2] - t[0]
    v0 = (-(h1 + h2) / (h1 * h2)) * p[0] + (h2 / (h1 * (h2 - h1))) * p[1] - (h1 / (h2 * (h2 - h1))) * p[2]
    return T_world_body[0], v0


def initial_bias(seq: Sequence, config) -> tuple[np.ndarray, str]:
    """The best IMU bias (6,) [acc, gyro] the data offers at frame 0, and where it came from: the loader's
    ground-truth biases (EuRoC); else, if the IMU is still over `config.init.static_window_s` before frame 0, its
    mean gyro (the accelerometer bias cannot be told from tilt at rest: 0); else 0."""
    states = seq.gt_states
    if "accel_bias_m_s2" in states and "gyro_bias_rad_s" in states:
        return np.concatenate([states["accel_bias_m_s2"][0], states["gyro_bias_rad_s"][0]]), "ground-truth bias"
    if seq.imu is not None:
        from graph.initialization import stillness
        t0 = seq.cam_t_s[0]
        sel = (seq.imu.t_s >= t0 - config.init.static_window_s) & (seq.imu.t_s <= t0)
        if sel.any() and seq.imu.t_s[sel][-1] - seq.imu.t_s[sel][0] >= config.init.static_window_s * 0.99:
            still = stillness(seq.imu.t_s[sel], seq.imu.accel_m_s2[sel], seq.imu.gyro_rad_s[sel], config.init,
                              float(np.linalg.norm(seq.gravity_world_m_s2)))
            if still.still:
                gyro = seq.imu.gyro_rad_s[sel].mean(axis=0)
                return np.concatenate([np.zeros(3), gyro]), "gyro bias from the still IMU before frame 0"
    return np.zeros(6), "zero bias"


def known_start(seq: Sequence, config):
    """The `online.KnownStart` of `--init gt`: the ground-truth pose and velocity at frame 0, in the ground truth's
    world (its gravity from the sequence), with the best bias the data offers (`initial_bias`; zero, and not named,
    without a graph config: network mode has no bias)."""
    from hybrid_vio.online import KnownStart
    T0, v0 = initial_state(seq)
    bias, how = initial_bias(seq, config) if config is not None else (np.zeros(6), None)
    return KnownStart(T0, v0, np.asarray(seq.gravity_world_m_s2, float), bias, float(seq.cam_t_s[0]),
                      "ground truth at frame 0" + (f", {how}" if how else ""))


# images store of a sequence -> frames already reported as skipped, so that running several modes on one loaded
# sequence (compare) reports them once
_REPORTED = weakref.WeakKeyDictionary()


class NetworkSource:
    """Relative-pose measurements from the network for a `Sequence`, by frame index: image k is read lazily, and
    pair (k-1, k) with its IMU goes through the network front end that `OnlineVio` uses (`front_end.NetworkFrontEnd`:
    resized for the network, causal window). A missing or unreadable image is a dropped frame (no measurement for
    its pairs, the window restarts); so is an IMU gap (the loader's, and with imu_gap_s the same rule on the
    samples, as `OnlineVio` applies it live). Missing image files (data sets drop frames on purpose) are counted and
    reported in one warning by `report`; the first unreadable images get a warning each. content_check: frames that
    fail `front_end.image_has_content` count as dropped too."""

    def __init__(self, net, seq: Sequence, content_check: bool = True, imu_gap_s: float | None = None):
        from hybrid_vio.front_end import NetworkFrontEnd
        self.front = NetworkFrontEnd(net, content_check, imu_gap_s)
        self.seq = seq
        self.skipped = EventCounter()
        self.unreadable = 0
        self._reported = _REPORTED.setdefault(seq.images, set()) if seq.images is not None else set()
        self._imu = None if seq.imu is None else (seq.imu.t_s, seq.imu.accel_m_s2, seq.imu.gyro_rad_s)
        self.front.measure(float(seq.cam_t_s[0]), self._image(0), self._imu)

    @property
    def blinded(self) -> int:
        """Frames refused as black, saturated or featureless."""
        return self.front.blinded

    @property
    def skipped_long_pairs(self) -> int:
        """Pairs not given to the network because they span frames the camera missed (`NetworkFrontEnd`)."""
        return self.front.skipped_long_pairs

    def _image(self, k: int):
        if self.seq.images is None:
            return None
        if not self.seq.images.has(k):
            if k not in self._reported:
                self._reported.add(k)
                self.skipped.add(MISSING_IMAGES, f"{self.seq.images.paths[k]}, frame {k}")
            return None
        try:
            return self.front.prepare(self.seq.images.read(k))
        except HybridVioError as err:
            if k not in self._reported:
                self._reported.add(k)
                self.unreadable += 1
                if self.unreadable <= UNREADABLE_SHOWN:
                    logger.warning(f"skipping unreadable frame: {err}")
                else:
                    self.skipped.add("more frame(s) skipped, image unreadable", str(err))
            return None

    def measure(self, k: int):
        """(pose6 (6,), variance (6,)) of T_ck-1_ck, or None."""
        return self.front.measure(float(self.seq.cam_t_s[k]), self._image(k), self._imu,
                                  bool(self.seq.imu_interval_sampled[k - 1]))  # upsampled IMU is still an input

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
                 source=None, measurement_filter=None, fusion_noise=None, init=None, on_frame=None,
                 on_provisional=None, partial_on_divergence: bool = False,
                 restart_on_divergence: bool = False) -> RunResult:
    """Stream one sequence through the chosen mode: a driver of `OnlineVio`, fed in time order (the IMU up to the
    first sample after each frame, then the frame).

    model: a LoadedNetwork, the measurement source of the network / fused modes; or `source`: any object with
    `measure(k) -> (pose6, variance) | None` for pair (k-1, k) (e.g. OracleSource, a replay of cached outputs).
    measurement_filter: optional callable (k, pose6, variance) -> (pose6, variance) | None between source and graph
    (fault injection). graph_config: an EstimatorConfig (fused / imu; default from the sequence's IMU).
    fusion_noise: the `FusionNoiseModel` that turns measurements into factors (default: the model's own, else
    per-frame). init: 'gt' (the ground-truth first state, `known_start`), 'static', 'moving', 'auto' (default:
    'gt' where the sequence has ground truth, else 'auto') or an `online.KnownStart`. Frames before the graph's
    first state (a moving start that had to skip frames) get the network's relative poses composed backwards from
    it (or its pose).
    on_frame: optional callable (k, estimator) after frame k's graph update (graph modes; diagnostics).
    on_provisional: optional callable (k, VioEstimate) given frame k's provisional estimate during a moving start
    (`OnlineVio(provisional=True)`: init 'moving' or 'auto', fused mode); the trajectory holds the lasting
    estimates only (frames before the start filled as above).
    partial_on_divergence: a graph that diverges ends the run with what came before, instead of raising
    GraphDiverged: the result then covers frames 0..k-1 before the first frame k without an estimate (the frame
    that diverged; a start's replay diverges inside a later frame's push; every frame if the stream ended first),
    if at least MIN_ESTIMATES_KEPT of them are estimates (else the divergence is raised); the frames of the
    diverged graph's window take their online estimate as the smoothed one, stats["diverged"] says where and why
    (`diverged_stats`), and the source's counts in stats are those of the frames kept.
    restart_on_divergence (fused mode, RESTART_NEEDS_FUSED): a graph that diverges is let go and the stream starts
    again in a new world (`OnlineVio(restart_on_divergence=True)`); the result is then split by world
    (`_results_by_world`).
    """
    from hybrid_vio.online import STREAM_ENDED, OnlineVio
    init = checked_request(seq, mode, model, source, init)
    if restart_on_divergence and mode != "fused":
        raise HybridVioError(RESTART_NEEDS_FUSED)
    graph_config, source = _graph_config_and_source(seq, mode, model, source, graph_config)
    if fusion_noise is None:
        from hybrid_vio.fusion_noise import for_network
        fusion_noise = for_network(model)
    start = known_start(seq, graph_config) if init == "gt" else init
    n = len(seq)
    arrays = _RunArrays.empty(seq, mode, measured=source is not None, on_provisional=on_provisional)
    vio = OnlineVio(None, T_cam_imu=seq.calib.T_cam_imu, graph_config=graph_config, init=start, mode=mode,
                    gravity_m_s2=float(np.linalg.norm(seq.gravity_world_m_s2)),
                    fusion_noise=fusion_noise, history=True, on_estimate=arrays.keep_estimate,
                    provisional=on_provisional is not None, restart_on_divergence=restart_on_divergence,
                    on_smoothed=arrays.keep_smoothed if mode != "network" else None)
    wall_start = time.perf_counter()
    bar = progress_bar(n, f"{seq.name} {mode}", unit="frame", initial=1, enabled=progress)
    diverged, refused = _stream_to_the_end(vio, seq, mode, source, measurement_filter, on_frame, bar, arrays)
    if diverged is None and vio.diverged_at_end and not vio.restarts:  # finalize only warned (restarts asked for)
        diverged = GraphDiverged(f"sequence {seq.name}, {mode} mode, at the stream's end: {vio.diverged_at_end}; "
                                 f"{STREAM_ENDED}")
    if diverged is not None and not partial_on_divergence:
        raise diverged
    if vio.restarts:  # pushes restart and finalize only warns: no divergence came out of the stream
        wall = _close(bar, source, wall_start)
        return _results_by_world(seq, mode, vio, init, (wall_start, wall_start + wall), arrays, refused)
    done = n if diverged is None else _frames_kept(diverged, n, arrays.poses)
    if _first_estimated(arrays.poses[:done]) is None:
        raise HybridVioError(f"sequence {seq.name}: no frame could be estimated ({vio.init_message or 'no start'})")
    wall = _close(bar, source, wall_start)
    graph_stats = vio.estimator.stats if vio.estimator is not None else None
    # the whole run's wall time, and the counts of the frames it keeps (all, or those before a divergence)
    timing = arrays.span_timing((0, done), (wall_start, wall_start + wall))[0]._replace(wall_s=wall)
    result, from_online = _span_result(seq, mode, (0, done), arrays, timing, init,
                                       _Start(vio.init_used, vio.init_message), graph_stats, diverged is not None)
    if diverged is not None:
        result.stats["diverged"] = diverged_stats(diverged, done, n, from_online)
    return result


def _graph_config_and_source(seq: Sequence, mode: str, model, source, graph_config):
    """(graph_config: in a graph mode the given one or the sequence's default, with the sequence's IMU-gap rule
    (`with_imu_gap_rule`); in network mode, which has no graph, as given; the measurement source: the one given,
    else the model's `NetworkSource` in the network and fused modes, else None). The network's pairs are cut at
    the graph's IMU-gap threshold in every mode, so that cached network outputs replay as `run` made them."""
    network_source = source is None and model is not None and mode != "imu"
    if mode == "network" and not network_source:  # no graph, and no pairs to cut: the rule is not needed
        return graph_config, source
    rule_applied = with_imu_gap_rule(graph_config or load_graph_config(default_graph_config(seq)), seq)
    if mode != "network":
        graph_config = rule_applied
    if network_source:
        source = NetworkSource(model, seq, imu_gap_s=rule_applied.imu_gap_s)
    return graph_config, source


def _close(bar, source, wall_start: float) -> float:
    """End the progress bar, report the frames the source skipped; the run's wall time (s)."""
    wall = time.perf_counter() - wall_start
    if bar is not None:
        bar.close()
    if hasattr(source, "report"):
        source.report()
    return wall


class _Start(NamedTuple):
    """How a run or a world started: `OnlineVio.init_used` (None: no start) and how (its init_message; without a
    start, why there was none)."""
    used: str | None
    how: str


class _Timing(NamedTuple):
    """A run's or a world's wall time and its measurement source's counts (`_source_counts`)."""
    wall_s: float
    frames_without_content: int
    pairs_across_missed_frames: int


@dataclass
class _RunArrays:
    """`run_sequence`'s per-frame arrays of a whole sequence of N frames (cam_t_s (N,) its frame times), NaN where
    nothing came: poses (N, 4, 4) T_world_cam online, worlds (N,) the world of each online estimate (-1: none),
    covs (N, 6, 6) [rot, trans] body, smoothed (N, 4, 4) T_world_cam (None in network mode), net_pose6 / net_var
    (N-1, 6) by pair, from a source of measurements if `measured`; pushed (N, 3): once frame k was pushed, the
    clock (time.perf_counter, s) and the source's two counts so far (`_source_counts`); delivered (N,): the step
    (frame k's IMU and push; N: finalize) that delivered frame k's online estimate, which for a start's replay is
    a later frame's, -1 for none; step: the step under way. `keep_estimate` and `keep_smoothed` are the stream's
    callbacks that fill them; on_provisional is given frame k's provisional estimates instead."""

    cam_t_s: np.ndarray
    poses: np.ndarray
    worlds: np.ndarray
    covs: np.ndarray | None
    smoothed: np.ndarray | None
    net_pose6: np.ndarray
    net_var: np.ndarray
    measured: bool
    pushed: np.ndarray
    delivered: np.ndarray
    on_provisional: Callable | None = None
    step: int = 0

    @classmethod
    def empty(cls, seq: Sequence, mode: str, measured: bool, on_provisional=None) -> "_RunArrays":
        n, graph = len(seq), mode != "network"
        return cls(seq.cam_t_s, np.full((n, 4, 4), np.nan), np.full(n, -1),
                   np.full((n, 6, 6), np.nan) if graph else None, np.full((n, 4, 4), np.nan) if graph else None,
                   np.full((n - 1, 6), np.nan), np.full((n - 1, 6), np.nan), measured, np.full((n, 3), np.nan),
                   np.full(n, -1), on_provisional)

    def keep_estimate(self, est) -> None:
        """`OnlineVio`'s on_estimate: a lasting estimate (a `VioEstimate`) goes into its frame's place."""
        k = _frame_index(self.cam_t_s, est.t_s)
        if not est.initialized:
            self.on_provisional(k, est)
            return
        self.poses[k], self.worlds[k], self.delivered[k] = est.T_world_cam, est.world, self.step
        if self.covs is not None and est.cov_pose_body is not None:
            self.covs[k] = est.cov_pose_body

    def keep_smoothed(self, est) -> None:
        """`OnlineVio`'s on_smoothed."""
        self.smoothed[_frame_index(self.cam_t_s, est.t_s)] = est.T_world_cam

    def span_timing(self, span: tuple[int, int], run: tuple[float, float], since: float = -np.inf
                    ) -> tuple[_Timing, float]:
        """(the _Timing, the clock at its end) of frames span = (first, stop) of a run that
        lasted run = (start, end) on the clock. The time runs from the end of the step before frame first (the
        run's start for frame 0), or from `since` where that is later (the end of the world before, whose
        start's replay may come in a step of this world's frames), to the end of the step that delivered the
        span's last estimate (a start's replay comes in a later frame's step; the run's end where the span
        reaches the last frame: finalize's smoothing is its). The counts are those of the span's own frames."""
        a, b = span
        n = len(self.pushed)
        last = max(b - 1, int(self.delivered[a:b].max()))
        before = self.pushed[a - 1] if a > 0 else np.array([run[0], 0, 0])
        end = run[1] if b == n or last >= n else self.pushed[last, 0]
        counts = self.pushed[b - 1, 1:] - before[1:]
        return _Timing(float(end - max(before[0], since)), int(counts[0]), int(counts[1])), float(end)


def _results_by_world(seq: Sequence, mode: str, vio, init, run: tuple[float, float], arrays: _RunArrays,
                      refused: str | None) -> RunResult:
    """A run with restarts, split by world (`_RunArrays.worlds`): one RunResult per world with
    MIN_ESTIMATES_KEPT estimates or more (none: the first divergence is raised, GraphDiverged), covering its
    frames (world 0 from frame 0, frames before its start filled
    as in any run; a later one from its first estimate) up to its first frame without one, the frames of a
    diverged graph's window with their online estimate as the smoothed one, its timing and the source's counts its
    own (`_RunArrays.span_timing` over run = (start, end) on the clock). Each result's stats carry its
    `world` and `first_frame`, and `worlds`: every world of the run (`_world_entry`; refused: why the stream ended
    waiting for the last world's start); the one a divergence ended carries `diverged` too. Returns the first world
    kept, with the later ones in next_worlds."""
    let_go = {w.world: w for w in vio.worlds_let_go}
    # world -> (why, frame whose update diverged | None)
    ends = {w.world: (w.why, _frame_index(seq.cam_t_s, w.t_s)) for w in vio.worlds_let_go}
    if vio.diverged_at_end:
        ends[vio.restarts] = (vio.diverged_at_end, None)
    entries, results = [], []  # results: (RunResult, frames smoothed from online)
    since = -np.inf  # the end of the last kept world's time
    for world in range(vio.restarts + 1):
        span = _world_span(arrays.worlds, world)
        if world in let_go:
            start = _Start(let_go[world].init_used, let_go[world].init_message)
        else:  # a start the graph refused may have set init_used before it failed
            start = _Start(None, refused) if refused else _Start(vio.init_used, vio.init_message)
        entries.append(_world_entry(world, span, start, ends.get(world)))
        if span is not None:
            graph_stats = let_go[world].graph_stats if world in let_go else vio.estimator.stats
            timing, since = arrays.span_timing(span, run, since)
            results.append(_world_result(seq, mode, world, span, arrays, timing,
                                         init if world == 0 else _restart_request(init), start, graph_stats))
    if not results:  # as a run without restarts that diverged too soon: the first divergence
        why, frame = ends[0]
        raise GraphDiverged(f"sequence {seq.name}, {mode} mode: {why}; no world of the run's {len(entries)} kept "
                            f"{MIN_ESTIMATES_KEPT} estimates", frame=frame)
    for result, from_online in results:
        result.stats["worlds"] = entries
        if result.world in ends:
            why, frame = ends[result.world]
            result.stats["diverged"] = diverged_stats(GraphDiverged(why, frame=frame), len(result.trajectory),
                                                       len(seq), from_online)
    first = results[0][0]
    first.next_worlds = tuple(result for result, _ in results[1:])
    return first


def _world_span(worlds: np.ndarray, world: int) -> tuple[int, int] | None:
    """Frames (first, stop) a world's result covers (world 0 from frame 0), or None for fewer than
    MIN_ESTIMATES_KEPT estimates."""
    mine = np.flatnonzero(worlds == world)
    if len(mine) < MIN_ESTIMATES_KEPT:
        return None
    other = np.flatnonzero(worlds[mine[0]:] != world)
    stop = int(mine[0] + other[0]) if len(other) else len(worlds)
    return (0 if world == 0 else int(mine[0]), stop) if stop - mine[0] >= MIN_ESTIMATES_KEPT else None


def _world_entry(world: int, span, start: _Start, end: tuple | None) -> dict:
    """stats["worlds"][world]: its start (`_Start`), the frames [first, last] of its result (None: fewer than
    MIN_ESTIMATES_KEPT estimates kept), and end = (why, frame) of its divergence: the frame whose update diverged
    (None at the stream's end), None for a world the stream ended in."""
    return {"world": world, "start": start.used, "how": start.how or None,
            "frames": None if span is None else [span[0], span[1] - 1],
            "diverged_at_frame": None if end is None else end[1], "ended": None if end is None else end[0]}


def _frame_index(cam_t_s: np.ndarray, t_s: float) -> int:
    """The index of the frame at t_s among frame times cam_t_s (N,)."""
    return int(np.searchsorted(cam_t_s, t_s - 1e-9))


def _restart_request(init) -> str:
    """The start a restart waits for (`OnlineVio._restart`): the one asked for, 'auto' after a known start."""
    return init if isinstance(init, str) and init != "gt" else "auto"


def _world_result(seq: Sequence, mode: str, world: int, span: tuple[int, int], arrays: _RunArrays, timing: _Timing,
                  init, start: _Start, graph_stats) -> tuple[RunResult, int]:
    """The RunResult of frames span = (first, stop) of one world (see `_results_by_world`; timing as
    `_span_result`'s), and how many of its frames were smoothed from online."""
    result, from_online = _span_result(seq, mode, span, arrays, timing, init, start, graph_stats, True)
    result.world = world
    result.stats.update(world=world, first_frame=span[0])
    return result, from_online


def _span_result(seq: Sequence, mode: str, span: tuple[int, int], arrays: _RunArrays, timing: _Timing, init,
                 start: _Start, graph_stats, fill_unsmoothed: bool) -> tuple[RunResult, int]:
    """The RunResult of frames span = (first, stop) of `arrays` (at least one estimated), frames before the first
    estimate filled from it (`_fill_before_start`), with fill_unsmoothed those without a smoothed estimate from
    their online one; and how many were so filled. timing: the span's (`_RunArrays.span_timing`; a run without
    restarts has the whole run's wall time, and the counts of the frames it keeps). The gate log keeps the rows
    of those frames, counted from first (the graph's last row can be the update that diverged)."""
    a, b = span
    t = seq.cam_t_s[a:b]
    poses, net_pose6 = arrays.poses[a:b].copy(), arrays.net_pose6[a:b - 1]
    first = _first_estimated(poses)
    _fill_before_start(poses, net_pose6, first)
    trajectory = _nearest_rotations(t, poses)
    smoothed = None if arrays.smoothed is None else arrays.smoothed[a:b].copy()
    smoothed, from_online = _smoothed_trajectory(smoothed, trajectory, net_pose6, first, fill_unsmoothed)
    stats, gate_log = _run_stats(t, timing, net_pose6, init, start, graph_stats, first)
    if gate_log is not None:
        gate_log = gate_log[(gate_log[:, :2] < b - a).all(axis=1)]
    measured = arrays.measured
    result = RunResult(seq.name, mode, trajectory, smoothed, None if arrays.covs is None else arrays.covs[a:b],
                       net_pose6 if measured else None, arrays.net_var[a:b - 1] if measured else None, stats,
                       gate_log, first_frame=a)
    return result, from_online


def _stream_to_the_end(vio, seq: Sequence, mode: str, source, measurement_filter, on_frame, bar,
                       arrays: _RunArrays) -> tuple[GraphDiverged | None, str | None]:
    """`_stream_frames`, then `finalize()`: the GraphDiverged that ended the stream (its frame None at the stream's
    end), or None; and why the data refused the last world's start where the stream ended waiting for it after a
    restart (`_RestartWait`: a still start asked for on the move, say), or None."""
    wait = _RestartWait(f"sequence {seq.name}, {mode} mode")
    try:
        _stream_frames(vio, seq, mode, source, measurement_filter, on_frame, bar, arrays, wait)
    except GraphDiverged as err:
        return err, None
    arrays.step = len(seq)
    try:
        wait.push(vio, vio.finalize)
    except GraphDiverged as err:
        return GraphDiverged(f"sequence {seq.name}, {mode} mode, at the stream's end: {err.what}"), None
    return None, wait.refused(vio)


class _RestartWait:
    """While a run waits for a new start after a restart, a start the data or the graph refuses (`OnlineVio` raises
    StartRefused at the end of that push, and tries again with the next frames) is noted, once per world in the log,
    and the stream goes on: a still start may come where the vehicle stops. Any other error is raised."""

    def __init__(self, run: str):
        self.run = run
        self.world, self.why = None, None  # the world of the last refusal, and why

    def push(self, vio, call, *args, **kwargs):
        try:
            return call(*args, **kwargs)
        except StartRefused as err:
            if not (vio.restarts and vio.estimator is None):
                raise
            if self.world != vio.restarts:
                logger.warning(f"{self.run}: world {vio.restarts} waits for a start the data allows ({err}); tried "
                               "again at each frame")
            self.world, self.why = vio.restarts, str(err)

    def refused(self, vio) -> str | None:
        """Why the last world's start was refused, if the stream ended before one was made."""
        return self.why if self.world == vio.restarts and vio.estimator is None else None


def _frames_kept(diverged: GraphDiverged, n: int, poses: np.ndarray) -> int:
    """How many frames a run that diverged keeps, from poses (n, 4, 4) T_world_cam (NaN where no estimate came):
    frames 0..stop-1, up to the first frame after the first estimate without one (those before the first estimate
    are filled as in any run). Fewer than MIN_ESTIMATES_KEPT estimates raise the divergence instead."""
    stop = n if diverged.frame is None else diverged.frame
    first = _first_estimated(poses[:stop])
    if first is not None:
        missing = np.flatnonzero(~np.isfinite(poses[first:stop]).all(axis=(1, 2)))
        stop = first + int(missing[0]) if len(missing) else stop
    if first is None or stop - first < MIN_ESTIMATES_KEPT:
        raise diverged
    return stop


def _smoothed_trajectory(smoothed_poses: np.ndarray | None, online: Trajectory, net_pose6: np.ndarray, first: int,
                         fill_unsmoothed: bool) -> tuple[Trajectory | None, int]:
    """The smoothed trajectory from smoothed_poses (N, 4, 4) T_world_cam, NaN where none came (None without a
    graph), frames before the start filled as the online one's; with fill_unsmoothed (a divergence: its graph's
    window was never smoothed) frames without a smoothed estimate take their online one. Returns it and how many
    frames were so filled."""
    if smoothed_poses is None:
        return None, 0
    _fill_before_start(smoothed_poses, net_pose6, first)
    unsmoothed = ~np.isfinite(smoothed_poses).all(axis=(1, 2)) if fill_unsmoothed else np.zeros(len(online), bool)
    smoothed_poses[unsmoothed] = online.poses[unsmoothed]
    return Trajectory(online.t_s, smoothed_poses), int(unsmoothed.sum())


def diverged_stats(err: GraphDiverged, done: int, n: int, smoothed_from_online: int) -> dict:
    """stats["diverged"] of a run that a divergence ended: the frame whose push found it (None at the stream's
    end; a start's replay diverges inside a later frame's push), the frames the result holds (0..done-1 of n:
    frame `done`, where done < n, is the first without an estimate; those before stats["init"]
    ["frames_before_start"] are filled as in any run), how many of them have their online estimate as the
    smoothed one, and why. The graph's counters in stats (accepted, gated, latency) include the update that
    diverged; the gate log holds the kept frames only."""
    return {"frame": err.frame, "frames_kept": done, "frames_in_sequence": n,
            "smoothed_from_online": smoothed_from_online, "why": err.what}


def checked_request(seq: Sequence, mode: str, model, source, init):
    """The start `run_sequence` is to use (its default where init is None), after checking that the sequence has
    what the mode and the start need."""
    if mode not in MODES:
        raise HybridVioError(f"unknown mode {mode!r}; allowed: {', '.join(MODES)}")
    if source is None and model is not None and mode != "imu" and seq.images is None:
        raise HybridVioError(f"sequence {seq.name} has no images (no image_0/ or image_2/ folder); mode {mode} needs "
                             "them")
    if mode != "imu" and source is None and model is None:
        raise HybridVioError(f"mode {mode} needs a network checkpoint")
    if mode != "network" and seq.imu is None:
        raise HybridVioError(f"mode {mode} needs IMU data, and sequence {seq.name} has none")
    init = init or ("gt" if seq.gt is not None else "auto")
    if init == "gt" and seq.gt is None:
        raise HybridVioError(f"--init gt needs ground truth, and sequence {seq.name} has none (use static, moving "
                             "or auto)")
    return init


def _timing_stats(t: np.ndarray, wall: float) -> dict:
    """Wall time, frames per second and real-time factor of a run over frame times t (N,) that took wall s."""
    n, duration = len(t), float(t[-1] - t[0])
    return {"wall_s": wall, "frames_per_s": (n - 1) / wall if wall > 0 else float("inf"),
            "real_time_factor": duration / wall if wall > 0 else float("inf")}


def _source_counts(source) -> tuple[int, int]:
    """The frames a measurement source refused as without content, and the pairs it skipped across missed frames
    (`NetworkSource`; 0 for a source that does neither)."""
    return int(getattr(source, "blinded", 0)), int(getattr(source, "skipped_long_pairs", 0))


def _run_stats(t: np.ndarray, timing: _Timing, net_pose6: np.ndarray, init, start: _Start, graph_stats,
               first: int) -> tuple[dict, np.ndarray | None]:
    """A run's stats (summary.json's "stats") and the graph's gate log (rows: frame i, frame j, statistic,
    accepted; frames of t), None without a graph. graph_stats: the graph's `EstimatorStats` (None: none)."""
    stats = {"frames": len(t), **_timing_stats(t, timing.wall_s),
             "measurements": int(np.isfinite(net_pose6).all(axis=1).sum()),
             "frames_without_content": timing.frames_without_content,
             "pairs_across_missed_frames": timing.pairs_across_missed_frames,
             "init": {"requested": init if isinstance(init, str) else "known", "used": start.used,
                      "how": start.how, "frames_before_start": first}}
    gate_log = None
    if graph_stats is not None:
        s = graph_stats
        stats.update(accepted=s.accepted, gated=s.gated, rebuilds=s.rebuilds, imu_gap_intervals=s.imu_gap_intervals,
                     **_latency_stats(s.latency_s))
        gate_log = np.array(s.gate_log, dtype=float).reshape(-1, 4)
        gate_log[:, :2] += first  # the graph counts frames from its first state
    return stats, gate_log


def _latency_stats(latency_s) -> dict:
    latency = np.asarray(latency_s, float) * 1e3
    return {"latency_ms_median": float(np.median(latency)) if len(latency) else None,
            "latency_ms_p99": float(np.percentile(latency, 99)) if len(latency) else None}


def _first_estimated(poses: np.ndarray) -> int | None:
    ok = np.flatnonzero(np.isfinite(poses).all(axis=(1, 2)))
    return int(ok[0]) if len(ok) else None


def _fill_before_start(poses: np.ndarray, net_pose6: np.ndarray, first: int) -> None:
    """Frames before the first estimate: the network's relative poses composed backwards from it (a pair without
    one repeats the pose)."""
    from hybrid_vio.conventions import pose6_to_matrix
    for k in range(first - 1, -1, -1):
        rel = net_pose6[k]
        poses[k] = poses[k + 1] @ se3_inverse(pose6_to_matrix(rel)) if np.isfinite(rel).all() else poses[k + 1]


def _nearest_rotations(t_s, poses) -> Trajectory:
    from hybrid_vio.trajectory import nearest_rotation
    poses = poses.copy()
    for T in poses:
        T[:3, :3] = nearest_rotation(T[:3, :3])
    return Trajectory(t_s, poses)


def _stream_frames(vio, seq: Sequence, mode: str, source, measurement_filter, on_frame, bar, arrays: _RunArrays,
                   wait: _RestartWait) -> None:
    """`run_sequence`'s feed: per frame k, the IMU up to its first sample after the frame, then the frame with its
    measurement (kept in arrays.net_pose6 / net_var by pair), each push through `wait`, the clock and the source's
    counts then kept in arrays.pushed[k]. A graph that diverges is named by sequence, mode and frame (a `compare`
    or a benchmark runs many)."""
    t = seq.cam_t_s
    fed = k = 0
    try:
        for k in range(len(seq)):
            arrays.step = k
            if seq.imu is not None:
                fed = _feed_imu(vio, seq, fed, t[k], wait)
            measurement = source.measure(k) if source is not None and k > 0 else None
            if measurement is not None and measurement_filter is not None:
                measurement = measurement_filter(k, *measurement)
            if measurement is not None:
                arrays.net_pose6[k - 1], arrays.net_var[k - 1] = measurement
            wait.push(vio, vio.push_frame, float(t[k]), measurement if mode != "imu" else None,
                      imu_valid=bool(seq.imu_interval_valid[k - 1]) if k > 0 else True)
            arrays.pushed[k] = (time.perf_counter(), *_source_counts(source))
            if on_frame is not None and vio.estimator is not None and vio.estimator.newest_t_s == t[k]:
                on_frame(k, vio.estimator)
            if bar is not None and k > 0:
                bar.update(1)
    except GraphDiverged as err:
        raise GraphDiverged(f"sequence {seq.name}, {mode} mode: {err.what}", frame=k) from None


def _feed_imu(vio, seq: Sequence, cursor: int, until_t_s: float, wait: _RestartWait) -> int:
    """Give `vio` the IMU samples after the cursor up to until_t_s (+ one past it, which preintegration needs to
    cover the interval's end), through `wait` (a refused start comes after the samples are taken). Returns the new
    cursor."""
    end = min(int(np.searchsorted(seq.imu.t_s, until_t_s, side="right")) + 1, len(seq.imu))
    if end > cursor:
        wait.push(vio, vio.push_imu, seq.imu.t_s[cursor:end], seq.imu.accel_m_s2[cursor:end],
                  seq.imu.gyro_rad_s[cursor:end])
    return max(end, cursor)
