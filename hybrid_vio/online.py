"""`OnlineVio`: the one streaming core of hybrid-vio, for a robot's loop, a bag, or a recorded sequence.

Push IMU samples and camera images by time, in any interleaving, from a plain loop, or from driver threads (the
calls are serialized: one waits while another runs):

    vio = OnlineVio("ema_vio.pt", T_cam_imu=T_cam_imu, graph_config="configs/graph/euroc.yaml", init="auto")
    vio.push_imu(t_s, accel_m_s2, gyro_rad_s)        # one sample, or arrays (M,), (M, 3), (M, 3)
    estimate = vio.push_image(t_s, image)              # a VioEstimate, or None while initialising

What happens to a frame: its image is converted to what the network takes (grey or RGB) and resized; once the IMU has
reached the frame's time (a sample at or after it: preintegration and the network both need the interval's end),
the network predicts the relative pose of the pair (previous frame, this frame) with its variance, the fusion
noise model turns it into a graph factor, and the sliding-window graph adds the frame's state next to the IMU
preintegration of the interval. A frame whose IMU has not arrived waits (its estimate then comes from the
`push_imu` call that completes it, and through `on_estimate`). Input that goes back in time or repeats a time is
dropped with a warning; so are IMU samples that are not finite. One exception: the newest frame, while it waits for
its IMU, is itself dropped once FRAMES_TO_OUTVOTE frames have come with times between it and the frame before it
(a stamp far ahead of the stream would otherwise drop every later frame until the IMU reached it).

Modes: 'fused' (network + graph; the default with a checkpoint), 'imu' (the graph with IMU factors only; the
default without one), 'network' (the network's relative poses composed, no graph).

Initialisation (`init`): a `KnownStart` (ground truth or an external fix, in its own world), or without one the
world is gravity-aligned, z up, with the first camera at the origin (`graph.initialization`):
    'static'  the IMU over `init.static_window_s` up to the deciding frame must be still (spreads of
              `init.static_block_s` means below the graph config's thresholds, and the network's speed if
              measured); refused with a StartRefused otherwise, and the next frames are judged over their own
              window (frames and IMU older than it are let go). Gravity direction and gyro bias from the still
              stretch.
    'moving'  the network's first relative poses (metric) over `init.moving_window_s` aligned with IMU
              preintegration (VINS-Mono's linear alignment with the scale known): gravity direction and velocity;
              a pair without a relative pose (a lost or blinded image) is bridged by the IMU, an IMU gap starts
              the run again; a stream that ends sooner is aligned at its end over what it has (at least
              `init.moving_min_window_s`).
    'auto'    'static' if the data is still, else 'moving' (fused mode), and says which (`init_used`,
              `init_message`, an INFO log line).
Network mode composes the network's relative poses from the first camera at the origin (or from a `KnownStart`);
it has no graph to start, so 'static' and 'moving' are refused there and 'auto' means that.
Frames seen while initialising are replayed into the graph once it starts, so they get estimates too (through
`on_estimate` and `history`); the graph's first state is the first frame of the still or aligned stretch.
Provisional estimates (`provisional=True`, fused mode): a moving start waits for `init.moving_window_s` of
relative poses (20 s on KITTI), and meanwhile gives nothing. With provisional estimates, a provisional graph starts
from the alignment of the first `init.moving_min_window_s` of the run instead (if that is refused, of the run once
it has grown by as much again, and so on) and estimates each frame until the start is made. Those estimates have
`initialized=False`, go to the caller and `on_estimate` but not to `history`, and the start's replay of the run
gives the same frames their lasting estimates. A break in the run (an IMU gap, or a stretch without relative
poses longer than MAX_BRIDGED_SHARE of the window) restarts it, and the provisional graph starts again with it, so
that both begin at the same frame; frames before a break, frames a refused alignment lets go past
`init.moving_max_window_s`, and every frame of a stream that never starts keep only their provisional estimate
(the frames kept for the start: `hybrid_vio.start_buffer`). The provisional graph does not touch the graph that
stays: with or without it, the estimates that count are the same. (Where `init.moving_min_window_s` is the window
itself, as in the EuRoC and synthetic configs, there is nothing to fill.)

Memory: bounded by the window; history only where asked (`history=True`: every online estimate in `history`;
`smoothed=True`: every smoothed estimate, returned by `finalize()`; or the `on_estimate` / `on_smoothed`
callbacks).

Calls, callbacks and threads: the public calls may come from several threads; they run one at a time. Callbacks
run in the thread whose call made the estimate. An exception raised by a callback is raised again by the push (or
`finalize()`) that made the estimate, once that call has done its work, so the stream stays whole (the frames of
a start's replay all get their estimates) and can go on; what the call would have returned is lost, its newest
estimate is in `latest` (and `history`, if kept). A start refused during a call (StartRefused) is raised the same
way, at the end of the call, unless a later frame of the call made the start: every frame the call completes is
processed first (a callback's exception wins over it). A callback may not push into the stream (HybridVioError),
nor wait for another thread's push (which waits for it). Attributes read from another thread (`latest`,
`history`, `counts`) may show a call half-way. `finalize()` ends the stream: a later push is refused. An
OnlineVio can be copied (copy.deepcopy, pickle) only before its graph starts (gtsam's smoother cannot be copied).
"""
from __future__ import annotations

import functools
import logging
import threading
from collections import deque
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Callable

import numpy as np

from hybrid_vio.conventions import adjoint, pose6_to_matrix, se3_inverse
from hybrid_vio.errors import GraphDiverged, HybridVioError, StartRefused
from hybrid_vio.front_end import NetworkFrontEnd, check_image_kind
from hybrid_vio.sanitize import MAX_ACCEL_M_S2, MAX_GYRO_RAD_S, imu_gap_threshold_s
from hybrid_vio.start_buffer import TIME_TOLERANCE_S, StartBuffer, reaches
from hybrid_vio.stream_input import (checked_measurement, earth_gravity, finite_vector, frame_time, imu_arrays,
                                     imu_samples_kept, number, whole_number)

log = logging.getLogger(__name__)

MODES = ("network", "fused", "imu")  # the network alone, fused with the IMU, the IMU alone (compare's columns)
INIT_MODES = ("static", "moving", "auto")
FRAMES_TO_OUTVOTE = 2  # frames between the newest frame (waiting for its IMU) and the one before it that drop it
MAX_BRIDGED_SHARE = 0.25
"""A moving start's run bridges a stretch without relative poses up to this share of its window (5 s on KITTI,
0.25 s on EuRoC): the alignment of a 1-s window of exact motion with 1 cm of noise on its relative poses, over 300
seeds, had a median tilt error of 0.77 deg with all 10 pairs measured, 1.15 with the first and last only, and 10.3-
10.8 with two neighbouring pairs only (half of those alignments refused)."""


@dataclass(frozen=True)
class KnownStart:
    """A known first state: T_world_body (4, 4) (body = IMU frame), v_world_m_s (3,), gravity_world_m_s2 (3,) the
    gravity vector in that world, bias_acc_gyro (6,) [acc m/s^2, gyro rad/s] (None: zero), t_s the time it holds at
    (None: the first frame; earlier frames are dropped)."""

    T_world_body: np.ndarray
    v_world_m_s: np.ndarray
    gravity_world_m_s2: np.ndarray
    bias_acc_gyro: np.ndarray | None = None
    t_s: float | None = None
    how: str = "known start"

    def __post_init__(self):
        from hybrid_vio.trajectory import check_transform
        object.__setattr__(self, "T_world_body", check_transform(self.T_world_body, "KnownStart.T_world_body"))
        object.__setattr__(self, "v_world_m_s", finite_vector(self.v_world_m_s, 3, "KnownStart.v_world_m_s"))
        object.__setattr__(self, "gravity_world_m_s2", earth_gravity(self.gravity_world_m_s2,
                                                                      "KnownStart.gravity_world_m_s2"))
        if self.bias_acc_gyro is not None:
            object.__setattr__(self, "bias_acc_gyro", finite_vector(self.bias_acc_gyro, 6, "KnownStart.bias_acc_gyro"))
        if self.t_s is not None and not np.isfinite(self.t_s):
            raise HybridVioError(f"KnownStart.t_s must be a finite time or None, got {self.t_s!r}")


STREAM_ENDED = "no later estimate can be trusted, so the stream has ended"  # a GraphDiverged's last words


@dataclass(frozen=True)
class WorldLetGo:
    """A world that a divergence ended (`OnlineVio(restart_on_divergence=True)`): its number (`VioEstimate.world`),
    its start (`OnlineVio.init_used`, `init_message`), the time of the frame whose update diverged, why, and its
    graph's counters (`graph.estimator.EstimatorStats`)."""

    world: int
    init_used: str | None
    init_message: str
    t_s: float
    why: str
    graph_stats: object


@dataclass(frozen=True)
class VioEstimate:
    """The estimate of one frame.

    t_s: frame time; T_world_cam (4, 4): the camera in the world; cov_pose (6, 6): covariance of xi in
    `T_world_cam * Exp(xi)` (right perturbation, camera frame), order [rotation rad, translation m] (GTSAM's);
    T_world_body, cov_pose_body: the same for the IMU body; v_world_m_s (3,) world frame; bias_acc_gyro (6,)
    [accelerometer m/s^2, gyro rad/s]; initialized: the graph (or, in network mode, the composition) is running;
    False for a provisional estimate (see the module docstring: made before the start, whose replay gives the
    frames of the run it aligns their lasting estimates); mode: 'fused', 'imu' or 'network'; source: 'smoother',
    'imu_prediction' (the smoother failed on this frame and the IMU carried it), 'network' (network mode);
    smoothed: a smoothed estimate (after the frame left the window) rather than an online one; measurement_offset
    (6,) [rot, trans] camera frame: the graph's estimate of the slowly varying error of the relative pose that
    ended at this frame (correlated fusion noise models only); world: which start's world the pose is in (0 for
    the first; each restart after a divergence, `restart_on_divergence`, begins the next).
    In network mode the covariances, velocity and biases are None.
    """

    t_s: float
    T_world_cam: np.ndarray
    cov_pose: np.ndarray | None
    T_world_body: np.ndarray
    cov_pose_body: np.ndarray | None
    v_world_m_s: np.ndarray | None
    bias_acc_gyro: np.ndarray | None
    initialized: bool
    mode: str
    source: str
    smoothed: bool = False
    measurement_offset: np.ndarray | None = None
    world: int = 0


@dataclass
class _Frame:
    t_s: float
    image: np.ndarray | None         # prepared for the network
    measurement: object | None       # given from outside: (pose6, var) or graph.estimator.RelativePose
    external: bool
    imu_valid: bool
    prev_t_s: float = -np.inf        # the frame pushed before this one: a (pose6, var) measurement's pair starts there
    imu_gap: bool = False            # in a start's run: the IMU has a gap since the run's previous frame


def _serialized_call(method):
    """A public call of OnlineVio (see the module docstring): one at a time, from any thread (a lock); refused from
    a callback in the call's own thread (it would change the stream half-way through the call); a callback's
    exception, or a start refused, during it is raised once the call has done its work (`_DeferredErrors`)."""
    @functools.wraps(method)
    def call(self, *args, **kwargs):
        if self._call_thread == threading.get_ident():  # from a callback: the stream is half-way through a call
            raise HybridVioError(f"{method.__name__} from inside a callback: OnlineVio is not re-entrant; keep what "
                                 "the callback is given and push after the call has returned")
        with self._lock:  # another thread's call waits for this one
            self._call_thread = threading.get_ident()
            try:
                result = method(self, *args, **kwargs)
            except BaseException:
                self._deferred.forget()
                raise
            finally:
                self._call_thread = None
            self._deferred.raise_pending()
            return result
    return call


class _DeferredErrors:
    """What a public call keeps for its end (`_serialized_call`): the first exception a callback raised during it,
    and the last start refused (StartRefused) unless a start was made after it. A callback's exception wins over a
    refusal; an error of the call's own wins over both, which are then only logged."""

    def __init__(self):
        self.callback: Exception | None = None
        self.refusal: StartRefused | None = None

    def callback_raised(self, err: Exception, t_s: float) -> None:
        if self.callback is None:
            self.callback = err
        else:
            log.warning("a callback raised again in the same call, at t=%.6f s: %r (the first is raised)", t_s, err)

    def start_refused(self, err: StartRefused) -> None:
        self.refusal = err

    def start_made(self) -> None:
        self.refusal = None

    def raise_pending(self) -> None:
        """At the end of a call that did its work: the callback's exception, else the refusal, if any."""
        err, refusal = self.callback, self.refusal
        self.callback, self.refusal = None, None
        if err is not None:
            if refusal is not None:
                log.warning("%s; a callback raised %r in the same call, which is raised instead", refusal, err)
            raise err
        if refusal is not None:
            raise refusal

    def forget(self) -> None:
        """The call raised an error of its own: that one is raised, what was kept only logged."""
        if self.callback is not None:
            log.warning("a callback raised %r; the call raised an error of its own, which is raised instead",
                        self.callback)
        if self.refusal is not None:
            log.warning("%s; the call then raised an error of its own, which is raised instead", self.refusal)
        self.callback, self.refusal = None, None


class OnlineVio:
    """The streaming estimator (see the module docstring).

    checkpoint: a network checkpoint path (loaded on `device`) or a loaded network (`hybrid_vio.checkpoint.
    LoadedNetwork`), or None.
    T_cam_imu (4, 4): IMU-frame points into the camera frame. graph_config: an `EstimatorConfig`, a YAML path, or
    None (the defaults of `graph.config`, a MEMS IMU). init: 'static', 'moving', 'auto' or a `KnownStart`.
    mode: 'fused', 'imu' or 'network' (default: fused with a checkpoint, imu without). fusion_noise: the
    `FusionNoiseModel` of the network's factors (default: the checkpoint's, else per-frame).
    history / smoothed: keep every online / smoothed estimate (`history`, `finalize()`; history also keeps the
    graph's per-update statistics, `estimator.stats`: latency, its split, gate decisions); on_estimate /
    on_smoothed: callables given each VioEstimate as it is made. content_check: refuse black, saturated or
    featureless images. color_order: of colour images, 'rgb' (the project's) or 'bgr' (OpenCV's).
    max_pending_frames: frames waiting for their IMU beyond this many are processed with what there is (the graph
    treats missing IMU as a gap).
    gravity_m_s2: gravity's magnitude in a world started without a known start (default
    `hybrid_vio.sequence.GRAVITY_M_S2`). imu_period_s: the IMU's nominal sample period; the graph's IMU-gap
    threshold follows from it by the loaders' rule (`hybrid_vio.sanitize.imu_gap_threshold_s`); without it, from the
    median spacing of the first 20 samples. A graph config given as an `EstimatorConfig` keeps its own imu_gap_s.
    provisional: estimate frames during a moving start from a provisional graph (see the module docstring);
    fused mode, init 'moving' or 'auto' only.
    restart_on_divergence: a graph that diverges is let go and the stream starts again, in a new world, as
    VINS-Mono's failure detection does. The next frames wait for a new start as at the stream's beginning: a still
    or moving start as `init` asks, 'auto' after a known start (whose pose is of the past). A start that the data
    or the graph refuses raises StartRefused at the end of that call, unless a later frame of the call made the
    start, and is tried again with the next frames. In IMU mode only a still start is possible, which an IMU at
    constant speed passes: `run` restarts in fused mode only. The new world's estimates carry the next `world`
    number, `restarts` counts them, `worlds_let_go` says what each ended world started from and why it ended
    (`WorldLetGo`), and `estimator` is the new world's graph. The frame that diverged, the frames before the new
    start and the diverged graph's window get no (smoothed) estimate; `latest` is None until the new start. A
    divergence at `finalize()` only logs a warning (and `diverged_at_end` says why). Without it (the default) a
    divergence ends the stream (GraphDiverged at that push and every later one).
    """

    def __init__(self, checkpoint=None, *, T_cam_imu: np.ndarray, graph_config=None, init="auto",
                 mode: str | None = None, fusion_noise=None, history: bool = False, smoothed: bool = False,
                 on_estimate: Callable[[VioEstimate], None] | None = None,
                 on_smoothed: Callable[[VioEstimate], None] | None = None, content_check: bool = True,
                 color_order: str = "rgb", max_pending_frames: int = 16, gravity_m_s2: float | None = None,
                 imu_period_s: float | None = None, provisional: bool = False, device: str = "cpu",
                 restart_on_divergence: bool = False):
        net = _load_network(checkpoint, device)
        self.mode = mode or ("fused" if net is not None else "imu")
        _check_choices(self.mode, init, color_order, provisional)
        from hybrid_vio.trajectory import check_transform
        T = check_transform(T_cam_imu, "T_cam_imu")
        self.T_cam_imu = T
        self.T_body_cam = se3_inverse(T)
        self._Ad_cam_body = adjoint(T)
        from hybrid_vio.sequence import GRAVITY_M_S2
        self.gravity_m_s2 = number(GRAVITY_M_S2 if gravity_m_s2 is None else gravity_m_s2, "gravity_m_s2")
        earth_gravity([0.0, 0.0, self.gravity_m_s2], "gravity_m_s2")
        period = _imu_period(imu_period_s)
        max_pending_frames = whole_number(max_pending_frames, "max_pending_frames (frames that wait for their IMU)")
        self.config = _graph_config(graph_config)
        self.init_requested = init if isinstance(init, str) else "known"
        self._known = init if isinstance(init, KnownStart) else None
        if self._known is not None and self._known.bias_acc_gyro is not None:
            from graph.estimator import bias_beyond_limits
            why = bias_beyond_limits(self._known.bias_acc_gyro, self.config)
            if why:  # the graph would call its first frame diverged
                raise HybridVioError(f"KnownStart.bias_acc_gyro is not a bias the graph takes: {why}")
        if self.mode == "imu" and init == "moving":
            raise HybridVioError("a moving start needs relative poses (a network or measurements): not in IMU-only "
                                 "mode; use init 'static' or a known start")
        if fusion_noise is None:
            from hybrid_vio.fusion_noise import for_network
            fusion_noise = for_network(net)
        self.fusion_noise = fusion_noise
        self._front = (NetworkFrontEnd(net, content_check, self.config.imu_gap_s, color_order)
                       if net is not None and self.mode != "imu" else None)
        self.history: list[VioEstimate] | None = [] if history else None
        self._smoothed: list[VioEstimate] | None = [] if smoothed else None
        self._on_estimate, self._on_smoothed = on_estimate, on_smoothed
        self.max_pending_frames = max_pending_frames
        self.restart_on_divergence = bool(restart_on_divergence)
        self._want_provisional = bool(provisional)
        self.imu_lookback_s = 60.0  # IMU kept before the first frame arrives (samples may run ahead of images)
        self._lock = threading.Lock()  # one public call at a time, from any thread
        self._call_thread: int | None = None  # the thread of the call under way (its callbacks may not make another)
        self._empty_stream_state()
        self._new_start_search(init if isinstance(init, str) else None)
        # the IMU-gap threshold follows the IMU's rate (the loaders' rule) unless the config object says otherwise
        self._gap_from_rate = not _is_config_object(graph_config)
        if self._gap_from_rate and period is not None:
            self._apply_gap_rule(period)

    def __getstate__(self) -> dict:  # a copy (copy.deepcopy, pickle) gets a lock of its own
        state = dict(self.__dict__)
        del state["_lock"]
        return state

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state, _lock=threading.Lock(), _call_thread=None, _deferred=_DeferredErrors())

    def _empty_stream_state(self) -> None:
        """What the stream builds up as it goes, empty (once, from __init__: a stream is not started again)."""
        self._first_imu_t: list[float] = []  # the first samples' times, for the rate when imu_period_s is not given
        self.estimator = None
        self._diverged = ""  # why the graph diverged: the stream has ended
        self.restarts = 0  # graphs let go after a divergence (restart_on_divergence): the world of the estimates
        self.worlds_let_go: list[WorldLetGo] = []  # those graphs' worlds, in order
        self.diverged_at_end = ""  # why the last graph diverged at finalize() (restart_on_divergence: only logged)
        from graph.imu import ImuBuffer
        self._imu = ImuBuffer()             # raw samples: the network's pairs, the start, the replay
        self._pending: deque[_Frame] = deque()
        self._last_frame_t = -np.inf
        self._net_pose: np.ndarray | None = None   # network mode: the composed camera pose
        self._net_last = np.zeros(6)
        self.counts = {"imu_samples": 0, "imu_dropped_not_finite": 0, "imu_dropped_out_of_range": 0,
                       "imu_dropped_out_of_order": 0,
                       "frames": 0, "frames_dropped_out_of_order": 0, "frames_before_start": 0,
                       "frames_dropped_no_imu": 0, "frames_before_their_imu": 0, "frames_without_content": 0,
                       "frames_diverged": 0, "frames_left_at_divergence": 0, "provisional_estimates": 0}
        self._skipped_before_imu = False
        self._behind: list[_Frame] = []  # frames older than the newest one, which waits: they may outvote it
        self._finalized = False
        self._deferred = _DeferredErrors()  # what the call under way raises at its end
        self._latest: VioEstimate | None = None

    def _new_start_search(self, mode: str | None) -> None:
        """The search for a start as at the stream's beginning (from __init__, and after a restart): no start made
        or named, no refusal or retry pending. mode: 'static', 'moving' or 'auto' (None: a known start)."""
        self._start_mode = mode  # 'auto' turns into 'moving' once the data is found moving
        self.init_used: str | None = None
        self.init_message = ""
        self._provisional = None  # the provisional graph while a moving start waits (provisional=True)
        self._provisional_retry_t_s = -np.inf  # after a refused (or diverged) provisional graph: its next try
        self._moving_retry_t_s = -np.inf  # after a refused moving alignment: the frame time of the next try
        self._start_failure = ""  # why the last moving alignment was refused
        self._still_refused = False  # a still start was refused (and the caller may push on)
        self._start_frames = StartBuffer(self.counts)  # the frames seen since the search began

    # ------------------------------------------------------------------ input
    @_serialized_call
    def push_imu(self, t_s, accel_m_s2, gyro_rad_s) -> list[VioEstimate]:
        """IMU samples in the IMU frame: t_s scalar or (M,) s, accel_m_s2 (3,) or (M, 3) specific force, gyro_rad_s
        (3,) or (M, 3). Returns the estimates of frames that were waiting for these samples (usually none)."""
        self._check_open("push_imu")
        t, acc, gyr = imu_arrays(t_s, accel_m_s2, gyro_rad_s)
        ordered, n_nan, n_range, n_order = imu_samples_kept(t, acc, gyr, self._imu.last_t_s)
        if n_nan or n_range or n_order:
            self.counts["imu_dropped_not_finite"] += n_nan
            self.counts["imu_dropped_out_of_range"] += n_range
            self.counts["imu_dropped_out_of_order"] += n_order
            log.warning("dropped %d of %d IMU samples (%d not finite, %d beyond %g m/s^2 / %g rad/s, %d not after the "
                        "previous sample)", n_nan + n_range + n_order, len(t), n_nan, n_range, MAX_ACCEL_M_S2,
                        MAX_GYRO_RAD_S, n_order)
        if ordered.any():
            t, acc, gyr = t[ordered], acc[ordered], gyr[ordered]
            self._imu.add(t, acc, gyr)
            if self._gap_from_rate:
                self._learn_imu_rate(t)
            self.counts["imu_samples"] += len(t)
            for graph in (self.estimator, self._provisional):
                if graph is not None:
                    graph.add_imu(t, acc, gyr)
            self._trim_imu()
        return self._drain()

    @_serialized_call
    def push_image(self, t_s: float, image: np.ndarray | None, imu_valid: bool = True) -> VioEstimate | None:
        """A camera image (any size; grey or colour, see `front_end.camera_image`) taken at t_s, or None for a frame
        whose image was lost. imu_valid=False marks the IMU since the previous frame as unreliable (an IMU gap).
        Returns this frame's estimate, or None while initialising (a provisional one, initialized=False, if asked
        for) or while its IMU has not arrived. An image it cannot take raises HybridVioError, and t_s stays free for
        the frame to be pushed again. Without a network (IMU-only mode) the image is not used, but it must still be
        an image or None."""
        self._check_open("push_image")
        t = frame_time(t_s)
        order = self._place_frame(t)
        if order is None:
            return None
        self._check_known_start_ahead(t)
        if self._front is not None:
            prepared = self._front.prepare(image)  # refuses a bad image
            if prepared is None and image is not None:
                self._count_without_content(t)
        else:
            prepared = None
            if image is not None:
                check_image_kind(image)  # not read without a network, but still an image or None
        return self._admit(order, _Frame(t, prepared, None, False, bool(imu_valid)))

    @_serialized_call
    def push_frame(self, t_s: float, measurement=None, imu_valid: bool = True) -> VioEstimate | None:
        """A frame at t_s with a relative pose from outside instead of an image: measurement is the pair (previous
        frame, this frame) as (pose6 (6,), variance (6,)) of T_c(prev)_c(this) in the network's convention (turned
        into a factor by the fusion noise model), or a `graph.estimator.RelativePose`, or None (a state with the IMU
        only). Returns as `push_image`."""
        self._check_open("push_frame")
        t = frame_time(t_s)
        order = self._place_frame(t)
        if order is None:
            return None
        self._check_known_start_ahead(t)
        measurement = checked_measurement(measurement, t)
        return self._admit(order, _Frame(t, None, measurement, True, bool(imu_valid)))

    @_serialized_call
    def finalize(self) -> list[VioEstimate] | None:
        """End the stream: process the frames still waiting for IMU, start a moving start that the stream ended
        short of, hand over the smoothed estimates of the frames still in the window, and return every smoothed
        estimate if made with smoothed=True (else None). After the graph diverged, or called again: only that
        list, as it stood. A StartRefused out of it says why the stream ended without the start it waited for (the
        stream has ended all the same)."""
        if self._diverged or self._finalized:
            return list(self._smoothed) if self._smoothed is not None else None
        self._drop_held_frames()
        while self._pending:
            self._unless_refused(self._process, self._pending.popleft())
        if self.estimator is None and self._start_mode == "moving" and self._start_frames:
            self._unless_refused(self._start_at_stream_end)
        if self.estimator is not None:
            from graph.estimator import EstimatorDiverged
            try:
                self.estimator.finalize()
            except EstimatorDiverged as err:  # a smoothed estimate of the last window ran away
                if not self.restart_on_divergence:
                    raise self._end_stream(err, " (at the stream's end)") from None
                self.diverged_at_end = self._divergence(err, " (at the stream's end)")
                log.warning("%s; the smoothed estimates of its last window are not handed over", self.diverged_at_end)
        self._provisional = None  # a stream that never started: its provisional graph is let go
        if self.estimator is None:  # frames still waiting for a start the stream ended before
            self._start_frames.let_go()
        self._finalized = True  # only now: a finalize() cut short (an exception) can be called again
        return list(self._smoothed) if self._smoothed is not None else None

    def _check_open(self, call: str) -> None:
        if self._diverged:
            raise GraphDiverged(self._diverged)
        if self._finalized:
            raise HybridVioError(f"{call} after finalize(): finalize() ended the stream; a new stream needs a new "
                                 "OnlineVio")

    def _restart(self, err, t_s: float) -> None:
        """restart_on_divergence: let the diverged graph go (kept in `worlds_let_go`) and wait for a new start, in
        the next world; t_s: the frame whose update diverged."""
        why = self._divergence(err)
        self.worlds_let_go.append(WorldLetGo(self.restarts, self.init_used, self.init_message, t_s, why,
                                             self.estimator.stats))
        self.restarts += 1
        log.warning("%s; starting again, in world %d", why, self.restarts)
        self.estimator, self._known, self._latest = None, None, None
        self._new_start_search(self.init_requested if self.init_requested != "known" else "auto")

    def _end_stream(self, err, where: str = "") -> GraphDiverged:
        """The error to raise for the graph's EstimatorDiverged err; every later push raises it again. The frames
        still waiting are left unprocessed (counted)."""
        self.counts["frames_left_at_divergence"] += len(self._pending)
        self._diverged = f"{self._divergence(err, where)}; {STREAM_ENDED}"
        return GraphDiverged(self._diverged)

    def _divergence(self, err, where: str = "") -> str:
        return f"the graph diverged after a {self.init_used} start, {err}{where}"

    @property
    def initialized(self) -> bool:
        return self.estimator is not None or self._net_pose is not None

    @property
    def latest(self) -> VioEstimate | None:
        """The newest frame's online estimate."""
        return self._latest

    def _apply_gap_rule(self, period_s: float) -> None:
        import dataclasses

        self.config = dataclasses.replace(self.config, imu_gap_s=imu_gap_threshold_s(period_s))
        if self._front is not None:
            self._front.imu_gap_s = self.config.imu_gap_s
        for graph in (self.estimator, self._provisional):  # a known start can come before 20 samples have
            if graph is not None:
                graph.set_imu_gap_s(self.config.imu_gap_s)
        self._gap_from_rate = False

    def _learn_imu_rate(self, t: np.ndarray) -> None:
        """The IMU's period from the median spacing of its first 20 samples."""
        self._first_imu_t.extend(t[: 20 - len(self._first_imu_t)].tolist())
        if len(self._first_imu_t) >= 20:
            self._apply_gap_rule(float(np.median(np.diff(self._first_imu_t))))

    # ------------------------------------------------------------------ frames
    def _place_frame(self, t: float) -> str | None:
        """Where a frame at t goes: 'next' (after the newest frame), 'behind' (before the newest frame, which waits
        for its IMU, and after the frames before it: it may outvote it, see `_admit`), or None: dropped, with a
        warning and counted."""
        if not np.isfinite(t):
            log.warning("dropped a frame with time %r (not finite)", t)
            self.counts["frames_dropped_out_of_order"] += 1
            return None
        if t > self._last_frame_t:
            return "next"
        if t < self._last_frame_t and self._may_outvote(t):
            return "behind"
        self._drop_frame(t, "repeats" if t == self._last_frame_t else "is before", self._last_frame_t)
        return None

    def _may_outvote(self, t: float) -> bool:
        """Whether a frame at t, before the newest frame, is after every frame before that one, while the newest
        frame still waits for its IMU (one that was processed holds)."""
        newest = self._pending[-1] if self._pending else None  # the newest frame, if it still waits
        # its IMU has come only if a drain was cut short (an error out of it): it is processed next, and holds
        if newest is None or not self._needs_imu(newest) or self._imu.last_t_s >= newest.t_s:
            return False
        return t > (self._behind[-1].t_s if self._behind else newest.prev_t_s)

    def _drop_frame(self, t: float, what: str, previous_t: float) -> None:
        log.warning("dropped the frame at t=%.6f s: it %s the previous frame's time %.6f s", t, what, previous_t)
        self.counts["frames_dropped_out_of_order"] += 1

    def _drop_held_frames(self) -> None:
        """The frames held behind the newest frame go: it holds (it was processed, a later frame came, or the
        stream ended)."""
        for frame in self._behind:
            self._drop_frame(frame.t_s, "is before", self._last_frame_t)
        self._behind = []

    def _admit(self, order: str, frame: _Frame) -> VioEstimate | None:
        """Take a frame that `_place_frame` placed. A frame behind the newest one is held; once FRAMES_TO_OUTVOTE
        are, the newest frame's time is taken for a wrong stamp: it is dropped and the held frames come in its
        place. A measurement given with the first held frame (push_frame) pairs it with the frame pushed before it,
        the dropped one, and is not used; a network front end pairs images itself, and the dropped frame's image
        never reached it."""
        if order == "next":
            self._drop_held_frames()  # the newest frame holds: the frames behind it go
            frame.prev_t_s = self._take_frame_time(frame.t_s)
            return self._push(frame)
        frame.prev_t_s = self._behind[-1].t_s if self._behind else self._pending[-1].prev_t_s
        self._behind.append(frame)
        if len(self._behind) < FRAMES_TO_OUTVOTE:
            return None
        wrong = self._pending.pop()
        self._behind[0] = _without_measurement_from(self._behind[0], wrong)
        log.warning("dropped the frame at t=%.6f s: %d frames after it came with times between it and the frame "
                    "before it (t=%.6f s), so its time is taken for a wrong stamp", wrong.t_s, len(self._behind),
                    wrong.prev_t_s)
        self.counts["frames_dropped_out_of_order"] += 1
        self.counts["frames"] += len(self._behind) - 1
        held, self._behind = self._behind, []
        self._last_frame_t = held[-1].t_s
        return self._push(*held)

    def _check_known_start_ahead(self, t: float) -> None:
        """A frame later than a known start's time, while no frame at that time has come: the start can never be
        made (it holds at a frame), so the frame is refused before anything is taken from it."""
        k = self._known
        if k is None or k.t_s is None or self.initialized:
            return
        tol = self.config.frame_time_tolerance_s
        if t > k.t_s + tol and not any(abs(f.t_s - k.t_s) <= tol for f in self._pending):
            raise HybridVioError(f"the known start is at t={k.t_s:.6f} s, but no frame came at that time and this "
                                 f"one is at t={t:.6f} s: a known start must hold at a frame's time (within "
                                 f"{tol:g} s); start again with another KnownStart.t_s, or none (the first frame)")

    def _take_frame_time(self, t: float) -> float:
        """Make t the newest frame time; returns the one before (-inf for the first frame)."""
        previous, self._last_frame_t = self._last_frame_t, t
        self.counts["frames"] += 1
        return previous

    def _push(self, *frames: _Frame) -> VioEstimate | None:
        """Queue frames (in time order) and process what can be; the last frame's estimate if it was made now."""
        self._pending.extend(frames)
        done = self._drain()
        return done[-1] if done and done[-1].t_s == frames[-1].t_s else None

    def _needs_imu(self, frame: _Frame) -> bool:
        return self.mode != "network" or not frame.external

    def _drain(self) -> list[VioEstimate]:
        out = []
        while self._pending:
            frame = self._pending[0]
            if self._needs_imu(frame) and self._imu.last_t_s < frame.t_s:
                if len(self._pending) <= self.max_pending_frames:
                    break
                self._count_processed_before_imu(frame)
            self._pending.popleft()
            if frame.t_s == self._last_frame_t:  # the newest frame is processed: it holds
                self._drop_held_frames()
            est = self._unless_refused(self._process, frame)
            if est is not None:
                out.append(est)
        return out

    def _count_without_content(self, t_s: float) -> None:
        """An image the content check refused (black, saturated, featureless): no pair spans it; one warning."""
        if not self.counts["frames_without_content"]:
            log.warning("the image at t=%.3f s has no content the network can use (black, saturated or featureless): "
                        "no relative pose spans it (counts['frames_without_content'])", t_s)
        self.counts["frames_without_content"] += 1

    def _count_processed_before_imu(self, frame: _Frame) -> None:
        """A frame processed before its IMU came (more than max_pending_frames waited): counted, with one warning
        for the stream, since the samples that come later for its interval are not used."""
        if not self.counts["frames_before_their_imu"]:
            newest = f"the newest sample is {frame.t_s - self._imu.last_t_s:.3f} s older" if len(self._imu) else \
                "no sample has come yet"
            log.warning("the frame at t=%.3f s is processed before its IMU (%s; %d frames wait at most, "
                        "max_pending_frames): an IMU that lags this much loses the samples that come later "
                        "(counts['frames_before_their_imu'])", frame.t_s, newest, self.max_pending_frames)
        self.counts["frames_before_their_imu"] += 1

    def _process(self, frame: _Frame) -> VioEstimate | None:
        if frame.external:
            measurement = frame.measurement
            if self._front is not None:
                self._front.skip(frame.t_s)  # a frame without image: the network's next pair must not span it
        elif self._front is not None:
            measurement = self._front.measure(frame.t_s, frame.image, self._imu.arrays() if len(self._imu) else None,
                                              frame.imu_valid)
        else:
            measurement = None
        if self._known is not None and not self.initialized and self._skip_before_known_start(frame.t_s):
            return None
        if self.mode == "network":
            return self._network_step(frame.t_s, measurement)
        if self.estimator is None:
            return self._start_step(frame, measurement)
        return self._graph_step(frame, measurement)

    def _graph_step(self, frame: _Frame, measurement) -> VioEstimate | None:
        est = self._graph_update(self.estimator, frame, measurement)
        return None if est is None else self._deliver(est)

    def _graph_update(self, graph, frame: _Frame, measurement):
        """Add a frame to `graph` (the graph that stays, or the provisional one): its FrameEstimate, or None. A
        graph that diverges ends the stream (HybridVioError, now and at every later push), or with
        restart_on_divergence is let go for a new start; a provisional one is let go, and started again once the
        run has grown by `init.moving_min_window_s`."""
        from graph.estimator import EstimatorDiverged
        if len(self._imu) == 0:  # a known start before any IMU sample, and this frame could not wait any longer
            if not self.counts["frames_dropped_no_imu"]:
                log.warning("dropped the frame at t=%.6f s: no IMU sample has arrived since the known start (frames "
                            "that cannot wait for it are dropped until one does)", frame.t_s)
            self.counts["frames_dropped_no_imu"] += 1
            return None
        rel = self._graph_measurements(graph, frame, measurement) \
            if measurement is not None and self.mode == "fused" else []
        try:
            est = graph.add_frame(frame.t_s, rel, imu_valid=frame.imu_valid)
        except EstimatorDiverged as err:
            if graph is self._provisional:
                log.warning("provisional estimates: %s; the provisional graph starts again later", err)
                self._provisional = None
                self._provisional_retry_t_s = frame.t_s + self.config.init.moving_min_window_s
                return None
            self.counts["frames_diverged"] += 1  # its update ran away: it gets no estimate
            if not self.restart_on_divergence:
                raise self._end_stream(err) from None
            self._restart(err, frame.t_s)
            return None
        self._trim_imu()
        return est

    def _graph_measurements(self, graph, frame: _Frame, measurement) -> list:
        """[the RelativePose] of a frame's measurement, or [] when it cannot be one (the frame is then IMU-only, as
        a gated one would be). A (pose6, var) pair starts at the frame pushed before this one, which must be the
        graph's newest; a RelativePose names its own first frame (t_i_s), and the graph checks that one."""
        from graph.estimator import RelativePose
        if isinstance(measurement, RelativePose):
            return [measurement]
        t_prev = graph.newest_t_s
        if frame.prev_t_s != t_prev:  # the frame before failed and is not in the graph: the pair would span two
            log.warning("dropped the relative pose of the pair ending at t=%.6f s: its first frame (t=%.6f s) is not "
                        "in the graph", frame.t_s, frame.prev_t_s)
            return []
        pose6, var = measurement
        try:
            return [self.fusion_noise.relative_pose(t_prev, pose6, var)]
        except ValueError as err:  # e.g. variances so small that the tangent covariance underflows
            log.warning("dropped the relative pose of the pair ending at t=%.6f s: %s", frame.t_s, err)
            return []

    def _network_step(self, t_s: float, measurement) -> VioEstimate:
        """Dead reckoning of the network: a pair without a measurement repeats the last one (constant velocity),
        as `inference.compose_network_trajectory`."""
        from hybrid_vio.trajectory import nearest_rotation
        if self._net_pose is None:
            self._net_pose = (self._known.T_world_body @ self.T_body_cam) if self._known is not None else np.eye(4)
            self.init_used, self.init_message = ("known", self._known.how) if self._known is not None else \
                ("identity", "network mode: the first camera at the world origin")
        else:
            step = self._net_last if measurement is None else _pose6(measurement)
            pose = self._net_pose @ pose6_to_matrix(step)
            pose[:3, :3] = nearest_rotation(pose[:3, :3])
            self._net_pose, self._net_last = pose, step
        est = VioEstimate(t_s, self._net_pose.copy(), None, self._net_pose @ self.T_cam_imu, None, None, None, True,
                          "network", "network")
        return self._emit(est)

    # ------------------------------------------------------------------ start
    def _start_step(self, frame: _Frame, measurement) -> VioEstimate | None:
        if self._known is not None:
            return self._known_step(frame, measurement)
        if len(self._imu) == 0 or frame.t_s < self._imu.first_t_s:
            if not self._skipped_before_imu:
                log.warning("frames before the first IMU sample are skipped (the start needs the IMU)")
                self._skipped_before_imu = True
            self.counts["frames_before_start"] += 1
            return None
        # measured: the image is not needed; an IMU gap since the run's previous frame breaks the run, flagged or not
        self._start_frames.append(replace(frame, image=None, imu_gap=self._imu_gap_since_last_start_frame(frame.t_s)),
                                  measurement)
        est = self._try_static() if self._start_mode in ("static", "auto") else self._try_moving()
        if est is None and self._want_provisional and self._start_mode == "moving":
            return self._provisional_step(frame, measurement)
        return est

    def _skip_before_known_start(self, t_s: float) -> bool:
        """Whether a frame at t_s comes before the known start's time: it is then dropped (and counted). (A frame
        after that time never gets here first: `_check_known_start_ahead` refused it.)"""
        k = self._known
        if k.t_s is not None and t_s < k.t_s - self.config.frame_time_tolerance_s:
            self.counts["frames_before_start"] += 1
            return True
        return False

    def _known_step(self, frame: _Frame, measurement) -> VioEstimate | None:
        k = self._known
        self.init_used, self.init_message = "known", k.how
        return self._start_graph(frame.t_s, k.T_world_body, k.v_world_m_s, k.bias_acc_gyro, None,
                                 k.gravity_world_m_s2, [])

    def _try_static(self) -> VioEstimate | None:
        """Decide on a still start once the IMU covers the window; in 'auto' the moving start takes over where
        there are relative poses (fused mode), and without them a start that is not still is refused."""
        from graph.initialization import static_start
        if self._still_refused:  # the next frames are judged over their own window, not the stretch refused
            self._start_frames.keep_within(self.config.init.static_window_s)
        window = self._still_window()
        if window is None:
            return None
        still, why = self._still_verdict(window)
        tk = self._start_frames.last.t_s
        if still:
            start = static_start(window[1], window[2], self.T_body_cam, self.config, self.gravity_m_s2)
            self.init_used = "static"
            self.init_message = f"{start.how}; {why}"
            if self.init_requested == "auto":
                log.info("initialisation: auto chose a still start (%s)", why)
            return self._start_from(start)
        if self._start_mode == "static":
            self._still_refused = True
            raise StartRefused(f"a still start was asked for, but the data is not still at t={tk:.3f} s: {why}")
        if self.mode != "fused":
            self._still_refused = True
            raise StartRefused(f"no known start and the IMU is not still at t={tk:.3f} s ({why}): without "
                                 "relative poses only a still start is possible (or a known one, --init gt)")
        log.info("initialisation: auto found the start moving (%s); aligning the first relative poses with the IMU",
                 why)
        self._start_mode = "moving"
        return self._try_moving()

    def _still_window(self) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
        """The IMU (t (M,), accel (M, 3), gyro (M, 3)) of the still start's window: `init.static_window_s` up to the
        start buffer's newest frame, from its first frame where that is earlier. None while the IMU does not cover
        the window: its first sample came less than the window before the newest frame, or it has not reached that
        frame yet (unknown, not "moving"); the buffer then keeps what a later still or moving start can use."""
        cfg = self.config.init
        t0, tk = self._start_frames.first.t_s, self._start_frames.last.t_s
        if self._imu.first_t_s > tk - cfg.static_window_s + TIME_TOLERANCE_S or not self._imu_reaches(tk):
            self._start_frames.keep_within(cfg.static_window_s + cfg.moving_max_window_s)
            return None
        t, acc, gyr = self._imu.arrays()
        sel = (t >= min(t0, tk - cfg.static_window_s) - TIME_TOLERANCE_S) & (t <= tk + TIME_TOLERANCE_S)
        return t[sel], acc[sel], gyr[sel]

    def _still_verdict(self, window) -> tuple[bool, str]:
        """Whether the IMU window (`_still_window`) is still, and the relative poses' median speed (where there
        are any) below `init.static_max_speed_m_s`: an IMU cannot tell rest from constant velocity; and why."""
        from graph.initialization import stillness
        cfg = self.config.init
        still = stillness(*window, cfg, self.gravity_m_s2)
        speed = self._median_speed()
        why = still.describe(cfg)
        if speed is not None:
            why += f", relative poses' median speed {speed:.3g} m/s (still if below {cfg.static_max_speed_m_s:g})"
        return still.still and (speed is None or speed < cfg.static_max_speed_m_s), why

    def _imu_reaches(self, t_s: float) -> bool:
        """Whether the IMU has reached t_s: a frame processed before its IMU (the IMU lags past max_pending_frames)
        has not the samples to judge stillness by, and a still start judged on less would call still data moving.
        (Holes inside the window are judged on the samples there are, as the block means do.)"""
        return len(self._imu) > 0 and reaches(self._imu.last_t_s, t_s)

    def _median_speed(self) -> float | None:
        speeds = []
        for a, b, m in self._start_frames.pairs():
            T_rel = self._measurement_matrix(m)
            if T_rel is not None:
                speeds.append(np.linalg.norm(T_rel[0][:3, 3]) / (b.t_s - a.t_s))
        return float(np.median(speeds)) if speeds else None

    def _measurement_matrix(self, m):
        """(T_ci_cj (4, 4), covariance of its translation (3, 3)) of a measurement, or None."""
        from graph.estimator import RelativePose
        if m is None:
            return None
        if isinstance(m, RelativePose):
            R = m.T_ci_cj[:3, :3]
            cov = m.marginal_cov
            return m.T_ci_cj, R @ cov[3:, 3:] @ R.T
        pose6, var = m
        var = self.fusion_noise.marginal_variance(var)
        return pose6_to_matrix(pose6), np.diag(np.asarray(var, float)[:3])

    def _start_at_stream_end(self) -> None:
        """A stream that ended before a moving start: align what it has once more (a run as long as the window
        that has frames since its last refused try; a shorter one if it spans at least `init.moving_min_window_s`)
        rather than nothing, and say why where it cannot."""
        cfg = self.config.init
        self._keep_measured_run()  # the run _try_moving would align
        span = self._start_frames.span_s()
        last_tried_t = self._moving_retry_t_s - cfg.moving_min_window_s
        if reaches(span, cfg.moving_window_s) and self._start_frames.last.t_s > last_tried_t + TIME_TOLERANCE_S:
            self._try_moving(min_span_s=cfg.moving_window_s)  # frames came since the last refused try: once more
        if self.estimator is not None:
            return
        since = (f"since the last break (an IMU gap, or more than "
                 f"{MAX_BRIDGED_SHARE * cfg.moving_window_s:g} s without relative poses)")
        pairs = self._start_frames.measured_pairs()
        if pairs < 2:
            self.init_message = (f"the stream ended with {pairs} relative pose(s) {since}; the moving start needs 2 "
                                 "or more")
        elif reaches(span, cfg.moving_window_s):
            self.init_message = self._start_failure or "the moving start's alignment was never consistent"
        elif not reaches(span, cfg.moving_min_window_s):
            self.init_message = (f"the stream ended with {span:.2f} s of frames {since}, under the moving start's "
                                 f"minimum of {cfg.moving_min_window_s:g} s")
        else:
            log.warning("the stream ended %.2f s into the moving start's window of %g s: aligning what it has",
                        span, cfg.moving_window_s)
            self._try_moving(min_span_s=0.0)
            if self.estimator is not None:
                self.init_message += f" (at the stream's end, short of the {cfg.moving_window_s:g}-s window)"
            else:
                self.init_message = self._start_failure
        if self.estimator is None:
            longest = self._start_frames.longest_broken_run_s
            if longest > span:  # a moving start needs one unbroken run
                self.init_message += f"; the longest run between breaks was {longest:.2f} s"
            log.warning("no moving start: %s", self.init_message)

    def _try_moving(self, min_span_s: float | None = None) -> VioEstimate | None:
        """Align the start buffer's last run (`StartBuffer.run_start`), once it spans min_span_s (default: the
        config's moving window; given: the stream's end, the last try). A refused alignment is tried again once
        `init.moving_min_window_s` more of frames have come, not at every frame: it costs a least-squares problem
        over the whole run (about 0.1 s for KITTI's 200 frames here), and the run is kept within
        `init.moving_max_window_s` by dropping its oldest frames."""
        cfg = self.config.init
        self._keep_measured_run()
        buffer = self._start_frames
        span = buffer.span_s()
        last_try = min_span_s is not None
        min_span_s = cfg.moving_window_s if min_span_s is None else min_span_s
        if not reaches(span, min_span_s) or buffer.measured_pairs() < 2:
            return None
        if not last_try and not reaches(buffer.last.t_s, self._moving_retry_t_s):
            return None
        alignment = self._align_run()
        if alignment.start is None:
            self._start_failure = f"the alignment of {span:.2f} s from t={buffer.first.t_s:.3f} s: {alignment.reason}"
            self._moving_retry_t_s = buffer.last.t_s + cfg.moving_min_window_s
            keep_s = cfg.moving_max_window_s - cfg.moving_min_window_s  # the longest run, by the next try
            drop = min(buffer.older_than(keep_s), len(buffer) - 3)
            log.info("moving start: %s; trying again in %g s%s", self._start_failure, cfg.moving_min_window_s,
                     f", without the oldest {drop} frames" if drop > 0 else "")
            buffer.drop_oldest(drop)
            return None
        self.init_used = "moving"
        self.init_message = alignment.start.how
        if self.init_requested == "auto":
            log.info("initialisation: %s", alignment.start.how)
        return self._start_from(alignment.start)

    def _align_run(self):
        """`graph.initialization.align_moving` of the frames in the start buffer (a run with valid IMU; a pair
        without a relative pose is bridged by the IMU)."""
        from graph.initialization import align_moving
        missing = (np.full((4, 4), np.nan), np.full((3, 3), np.nan))
        mats = [self._measurement_matrix(m) or missing for _, _, m in self._start_frames.pairs()]
        return align_moving(np.array(self._start_frames.times_s()), np.stack([m[0] for m in mats]),
                            np.stack([m[1] for m in mats]), self._imu, self.T_body_cam, self.config,
                            self.gravity_m_s2)

    def _provisional_step(self, frame: _Frame, measurement) -> VioEstimate | None:
        """While a moving start waits for its window: the frame's estimate from the provisional graph, which starts
        once the run of frames (valid IMU) spans `init.moving_min_window_s` and aligns (its frames replayed)."""
        if self._provisional is not None:
            est = self._graph_update(self._provisional, frame, measurement)
            return None if est is None else self._deliver(est, provisional=True)
        cfg = self.config.init
        span = self._start_frames.span_s()
        if not reaches(span, cfg.moving_min_window_s) or reaches(span, cfg.moving_window_s) \
                or self._start_frames.measured_pairs() < 2 or not reaches(frame.t_s, self._provisional_retry_t_s):
            return None  # too short yet, as long as the start's own alignment (which was refused), or refused lately
        alignment = self._align_run()
        if alignment.start is None:  # tried again once the run has grown by the minimum again, not at every frame
            self._provisional_retry_t_s = frame.t_s + cfg.moving_min_window_s
            return None
        (f0, _), *replay = self._start_frames
        log.info("provisional estimates from t=%.3f s until the start: %s", f0.t_s, alignment.start.how)
        start = alignment.start
        self._provisional, first = self._new_graph(f0.t_s, start.T_world_body, start.v_world_m_s,
                                                   start.bias_acc_gyro, (start.cov_pose, start.cov_vel,
                                                                         start.cov_bias),
                                                   start.gravity_world_m_s2, provisional=True)
        est = self._deliver(first, provisional=True)
        for f, m in replay:
            if self._provisional is None:  # it diverged on the way
                return None
            est = self._graph_update(self._provisional, f, m)
            if est is not None:
                est = self._deliver(est, provisional=True)
        return est

    def _imu_gap_since_last_start_frame(self, t_s: float) -> bool:
        from graph.imu import max_gap
        if not self._start_frames or len(self._imu) == 0:
            return False
        return max_gap(self._imu.arrays()[0], self._start_frames.last.t_s, t_s, self.config.imu_gap_s) > 0.0

    def _keep_measured_run(self) -> None:
        """Keep in the start buffer only its last run (`StartBuffer.run_start`: after the last IMU gap and the last
        stretch without relative poses longer than MAX_BRIDGED_SHARE of the moving window; a blind camera is not
        bridged: two relative poses at one end of a long run would give a confident tilt from nothing), at most
        `init.moving_max_window_s` long."""
        cfg = self.config.init
        if self._start_frames.keep_last_run(MAX_BRIDGED_SHARE * cfg.moving_window_s, cfg.moving_max_window_s):
            self._provisional, self._provisional_retry_t_s = None, -np.inf  # it starts again with the new run

    def _start_from(self, start) -> VioEstimate:
        frames = self._start_frames.take()
        f0 = frames[0][0]
        try:
            return self._start_graph(f0.t_s, start.T_world_body, start.v_world_m_s, start.bias_acc_gyro,
                                     (start.cov_pose, start.cov_vel, start.cov_bias), start.gravity_world_m_s2,
                                     frames[1:])
        except StartRefused:  # the graph refused the start: its frames are let go with it
            self.counts["frames_before_start"] += len(frames)
            raise

    def _start_graph(self, t0: float, T_world_body, v_world, bias, covs, gravity, replay) -> VioEstimate:
        self._provisional = None  # superseded: its frames are replayed here
        self.estimator, first = self._new_graph(t0, T_world_body, v_world, bias, covs, gravity)
        self._deferred.start_made()
        est = self._deliver(first)
        for i, (frame, measurement) in enumerate(replay):  # after a restart on the way, the rest waits for a start
            try:
                est = self._graph_step(frame, measurement) if self.estimator is not None else \
                    self._unless_refused(self._start_step, frame, measurement)
            except GraphDiverged:  # the stream has ended: the rest of the replay is left with it
                self.counts["frames_left_at_divergence"] += len(replay) - i - 1
                raise
        return est

    def _new_graph(self, t0: float, T_world_body, v_world, bias, covs, gravity, provisional: bool = False):
        """A sliding-window graph started at t0 with the IMU held so far: (the graph, its first FrameEstimate). A
        provisional graph keeps no history and hands over no smoothed estimates."""
        from graph.estimator import SlidingWindowEstimator
        smoothed_hook = self._smoothed is not None or self._on_smoothed is not None
        graph = SlidingWindowEstimator(
            self.config, self.T_body_cam, np.asarray(gravity, float),
            history=self.history is not None and not provisional,
            on_smoothed=self._smoothed_hook if smoothed_hook and not provisional else None)
        t, acc, gyr = self._imu.arrays()
        if len(t):
            graph.add_imu(t.copy(), acc.copy(), gyr.copy())
        kwargs = {} if covs is None else dict(zip(("cov_pose", "cov_vel", "cov_bias"), covs))
        try:
            return graph, graph.initialize(t0, T_world_body, v_world, bias, **kwargs)
        except ValueError as err:  # a start the graph refuses (a still start's gyro bias beyond its limits, say)
            refused = StartRefused(f"the start at t={t0:.6f} s ({self.init_message or self.init_used}) cannot be "
                                   f"used: {err}")
            self.init_used, self.init_message = None, ""  # no start was made
            raise refused from None

    # ------------------------------------------------------------------ output
    def _trim_imu(self) -> None:
        """Keep the raw IMU that the network's next pair and the start still need: after the start, from the newest
        frame on; before it, from a still window before the first frame waiting (or, before any frame, the last
        `imu_lookback_s`)."""
        if self.estimator is not None or self._net_pose is not None:
            newest = self.estimator.newest_t_s if self.estimator is not None else self._latest.t_s
            self._imu.discard_before(newest)
            return
        cfg = self.config.init
        if self._start_frames:
            first = self._start_frames.first.t_s
        elif self._pending:
            first = self._pending[0].t_s
        else:
            first = self._imu.last_t_s - max(self.imu_lookback_s, cfg.static_window_s)
        self._imu.discard_before(first - cfg.static_window_s - cfg.static_block_s)

    def _deliver(self, est, provisional: bool = False) -> VioEstimate:
        if provisional:
            self.counts["provisional_estimates"] += 1
        return self._emit(self._to_vio(est, smoothed=False, initialized=not provisional), keep=not provisional)

    def _to_vio(self, est, smoothed: bool, initialized: bool = True) -> VioEstimate:
        cov_cam = None
        if est.cov_pose is not None:
            cov_cam = self._Ad_cam_body @ est.cov_pose @ self._Ad_cam_body.T
            cov_cam = 0.5 * (cov_cam + cov_cam.T)
        return VioEstimate(est.t_s, est.T_world_body @ self.T_body_cam, cov_cam, est.T_world_body, est.cov_pose,
                           est.v_world_m_s, est.bias_acc_gyro, initialized, self.mode, est.source, smoothed,
                           est.measurement_offset, self.restarts)

    def _emit(self, est: VioEstimate, keep: bool = True) -> VioEstimate:
        """Hand an estimate over (latest, on_estimate) and keep it in history if asked and `keep`."""
        self._latest = est
        if self.history is not None and keep:
            self.history.append(est)
        if self._on_estimate is not None:
            self._run_callback(self._on_estimate, est)
        return est

    def _smoothed_hook(self, est) -> None:
        vio = self._to_vio(est, smoothed=True)
        if self._smoothed is not None:
            self._smoothed.append(vio)
        if self._on_smoothed is not None:
            self._run_callback(self._on_smoothed, vio)

    def _run_callback(self, callback, est: VioEstimate) -> None:
        """Call on_estimate / on_smoothed; what it raises waits for the end of the call (`_serialized_call`), so that
        the graph and the start's replay are not left half-done. Only the first exception of a call is kept."""
        try:
            callback(est)
        except Exception as err:
            self._deferred.callback_raised(err, est.t_s)

    def _unless_refused(self, step, *args):
        """step(*args), a StartRefused out of it kept for the end of the call (`_DeferredErrors`) instead of
        raised at once: the frames after it in the same call (those one push_imu completes, finalize()'s, the rest
        of a replay that diverged) are still processed, and one of them may make the start."""
        try:
            return step(*args)
        except StartRefused as err:
            self._deferred.start_refused(err)
            return None


def _pose6(measurement) -> np.ndarray:
    """The pose 6-vector (6,) of a (pose6, var) pair or of a `graph.estimator.RelativePose`."""
    from graph.estimator import RelativePose
    if isinstance(measurement, RelativePose):
        from hybrid_vio.conventions import matrix_to_pose6
        return matrix_to_pose6(np.asarray(measurement.T_ci_cj, float))
    return np.asarray(measurement[0], float)


def _without_measurement_from(frame: _Frame, dropped: _Frame) -> _Frame:
    """frame, its measurement left out where it was given from outside and pairs it with `dropped` (a (pose6, var)
    pairs with the frame pushed before, a RelativePose names its first frame)."""
    from graph.estimator import RelativePose
    m = frame.measurement
    pairs_with_dropped = isinstance(m, tuple) or (isinstance(m, RelativePose) and m.t_i_s == dropped.t_s)
    if not frame.external or not pairs_with_dropped:
        return frame
    log.warning("left out the relative pose given with the frame at t=%.6f s: it pairs the frame with the one "
                "dropped at t=%.6f s", frame.t_s, dropped.t_s)
    return replace(frame, measurement=None)


def _check_choices(mode: str, init, color_order: str, provisional: bool) -> None:
    """OnlineVio's mode, init, color_order and provisional, alone and together (HybridVioError)."""
    if mode not in MODES:
        raise HybridVioError(f"unknown mode {mode!r}; allowed: {', '.join(MODES)}")
    if isinstance(init, str) and init not in INIT_MODES:
        raise HybridVioError(f"unknown initialisation {init!r}; allowed: {', '.join(INIT_MODES)} or a KnownStart"
                             " (the CLI's 'gt')")
    if not isinstance(init, (str, KnownStart)):
        raise HybridVioError(f"init must be one of {', '.join(INIT_MODES)} or a KnownStart, got {init!r}")
    if color_order not in ("bgr", "rgb"):
        raise HybridVioError(f"color_order must be 'bgr' or 'rgb', got {color_order!r}")
    if mode == "network" and init in ("static", "moving"):
        raise HybridVioError(f"init {init!r} starts the graph, and network mode has none: it composes the "
                             "relative poses from the first camera at the origin (init 'auto'), or from a "
                             "KnownStart")
    if provisional and (mode != "fused" or init not in ("moving", "auto")):
        raise HybridVioError(f"provisional estimates are made while a moving start waits for its window: fused "
                             f"mode with init 'moving' or 'auto' only, not mode {mode!r} with init "
                             f"{init if isinstance(init, str) else 'KnownStart'!r}")


def _imu_period(imu_period_s) -> float | None:
    if imu_period_s is None:
        return None
    period = number(imu_period_s, "imu_period_s")
    if not (np.isfinite(period) and period > 0):
        raise HybridVioError(f"imu_period_s must be a positive time in s, got {imu_period_s!r}")
    return period


def _load_network(checkpoint, device):
    if checkpoint is None:
        return None
    if isinstance(checkpoint, (str, Path)):  # a path, or a shipped checkpoint's name (as the CLI takes them)
        from hybrid_vio.checkpoint import load_network
        from hybrid_vio.resources import user_checkpoint
        return load_network(user_checkpoint(str(checkpoint)), device)
    return checkpoint


def _is_config_object(graph_config) -> bool:
    from graph.config import EstimatorConfig
    return isinstance(graph_config, EstimatorConfig)


def _graph_config(graph_config):
    from graph.config import EstimatorConfig
    if graph_config is None:
        return EstimatorConfig()
    if isinstance(graph_config, EstimatorConfig):
        return graph_config
    from hybrid_vio.pipeline import load_graph_config
    from hybrid_vio.resources import user_config
    return load_graph_config(Path(user_config(str(graph_config))))
