"""Starting without ground truth: the still start and its refusal of a moving one, the moving start (linear
visual-inertial alignment) on exact synthetic motion with a closed-form answer (gtsam's scenarios) and on the real
EuRoC flight, `auto` choosing between them, the bias start of `--init gt`, and `run --init` through the CLI."""
from __future__ import annotations

import json
import logging

import gtsam
import numpy as np
import pytest

from graph.config import EstimatorConfig
from graph.imu import ImuBuffer
from graph.initialization import align_moving, stillness
from hybrid_vio.cli import main
from hybrid_vio.conventions import matrix_to_pose6
from hybrid_vio.errors import HybridVioError
from hybrid_vio.online import OnlineVio

G = 9.81
RATE_HZ = 200.0
# camera in body: optical axis along body x (forward), image x right (-body y), a lever arm
T_BODY_CAM = gtsam.Pose3(gtsam.Rot3(np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]]))
                         .compose(gtsam.Rot3.RzRyRx(0.02, -0.01, 0.03)), np.array([0.3, -0.1, 0.2])).matrix()
TILTED = gtsam.Pose3(gtsam.Rot3.RzRyRx(0.1, -0.15, 0.7), np.array([1.0, 2.0, 3.0]))


class Scenario:
    """Exact IMU (specific force and rate, 200 Hz) and exact relative camera poses of a gtsam scenario."""

    def __init__(self, scenario, duration_s: float, frame_dt_s: float = 0.1, t_frame0: float = 0.0013):
        self.scenario = scenario
        runner = gtsam.ScenarioRunner(scenario, gtsam.PreintegrationCombinedParams.MakeSharedU(G), 1.0 / RATE_HZ,
                                      gtsam.imuBias.ConstantBias())
        self.t_imu = np.arange(0.0, duration_s + 0.1, 1.0 / RATE_HZ)
        self.acc = np.array([runner.actualSpecificForce(t) for t in self.t_imu])
        self.gyr = np.array([scenario.omega_b(t) for t in self.t_imu])
        self.t_frames = t_frame0 + np.arange(int(duration_s / frame_dt_s)) * frame_dt_s

    def T_world_cam(self, t):
        return self.scenario.pose(float(t)).matrix() @ T_BODY_CAM

    def rel(self, ti, tj):
        return np.linalg.inv(self.T_world_cam(ti)) @ self.T_world_cam(tj)

    def gravity_in_body(self, t):
        return self.scenario.pose(float(t)).rotation().unrotate(np.array([0.0, 0.0, -G]))

    def velocity_in_body(self, t):
        return self.scenario.pose(float(t)).rotation().unrotate(self.scenario.velocity_n(float(t)))


def drive():
    """Turning and climbing at constant twist from a tilted, yawed start."""
    return Scenario(gtsam.ConstantTwistScenario(np.array([0.02, -0.01, 0.25]), np.array([6.0, 0.0, 0.1]), TILTED),
                    8.0)


def stream(s: Scenario, vio: OnlineVio, measurements: bool = True, acc=None, gyr=None, missing=(), imu_gaps=()):
    """IMU up to the first sample after each frame, then the frame with the exact relative pose as (pose6, var)
    (none for the frames in `missing`; the IMU marked invalid since the previous frame for those in `imu_gaps`)."""
    acc = s.acc if acc is None else acc
    gyr = s.gyr if gyr is None else gyr
    var = np.array([1e-4] * 3 + [1e-6] * 3)
    fed = 0
    for k, t in enumerate(s.t_frames):
        upto = int(np.searchsorted(s.t_imu, t)) + 1
        vio.push_imu(s.t_imu[fed:upto], acc[fed:upto], gyr[fed:upto])
        fed = upto
        m = (matrix_to_pose6(s.rel(s.t_frames[k - 1], t)), var) if k and measurements and k not in missing else None
        vio.push_frame(t, m, imu_valid=k not in imu_gaps)
    vio.finalize()


def _angle(a, b):
    return float(np.arccos(np.clip(a @ b / np.linalg.norm(a) / np.linalg.norm(b), -1.0, 1.0)))


def test_alignment_recovers_gravity_and_velocity_exactly_on_exact_motion():
    s = drive()
    buf = ImuBuffer()
    buf.add(s.t_imu, s.acc, s.gyr)
    tf = s.t_frames[:11]
    rel = np.stack([s.rel(a, b) for a, b in zip(tf[:-1], tf[1:])])
    r = align_moving(tf, rel, np.tile(np.eye(3) * 1e-4, (10, 1, 1)), buf, T_BODY_CAM, EstimatorConfig(), G)
    assert abs(r.gravity_norm_m_s2 - G) < 1e-5
    R = r.start.T_world_body[:3, :3]
    assert _angle(R.T @ np.array([0.0, 0.0, -G]), s.gravity_in_body(tf[0])) < 1e-6
    np.testing.assert_allclose(R.T @ r.start.v_world_m_s, s.velocity_in_body(tf[0]), atol=1e-5)
    # every frame's velocity, not only the first
    for k in (3, 10):
        R_k = R @ s.scenario.pose(tf[0]).rotation().between(s.scenario.pose(tf[k]).rotation()).matrix()
        np.testing.assert_allclose(R_k.T @ r.velocities_world_m_s[k], s.velocity_in_body(tf[k]), atol=1e-4)
    # the world: gravity along -z, the first camera at the origin looking along +x (projected)
    T_world_cam = r.start.T_world_body @ T_BODY_CAM
    np.testing.assert_allclose(T_world_cam[:3, 3], 0.0, atol=1e-12)
    axis = T_world_cam[:3, :3] @ np.array([0.0, 0.0, 1.0])
    assert abs(axis[1]) < 1e-9 and axis[0] > 0
    # pairs without a relative pose (NaN) are bridged by the IMU's velocity rows: the same solution on exact
    # motion; fewer than two measured is refused
    gaps = rel.copy()
    gaps[[2, 3, 7]] = np.nan
    bridged = align_moving(tf, gaps, np.tile(np.eye(3) * 1e-4, (10, 1, 1)), buf, T_BODY_CAM, EstimatorConfig(), G)
    np.testing.assert_allclose(bridged.velocities_world_m_s, r.velocities_world_m_s, atol=1e-5)
    assert "7 relative poses over 1.00 s (3 pairs without one bridged by the IMU)" in bridged.start.how
    covs = np.tile(np.eye(3) * 1e-4, (10, 1, 1))
    covs[[2, 3, 7]] = np.nan  # a finite pose with a NaN covariance counts as none
    with_nan_cov = align_moving(tf, np.where(np.isnan(gaps), rel, gaps), covs, buf, T_BODY_CAM, EstimatorConfig(), G)
    np.testing.assert_allclose(with_nan_cov.velocities_world_m_s, bridged.velocities_world_m_s, atol=1e-12)
    gaps[1:] = np.nan
    with pytest.raises(ValueError, match="needs N >= 2 relative poses for N\\+1 frames, got 1 measured of 10"):
        align_moving(tf, gaps, np.tile(np.eye(3) * 1e-4, (10, 1, 1)), buf, T_BODY_CAM, EstimatorConfig(), G)
    # shapes that do not fit
    for bad_covs, times in ((np.ones((10, 3)), tf), (np.tile(np.eye(3), (10, 1, 1)), tf[:-1])):
        with pytest.raises(ValueError, match="needs N >= 2 relative poses for N\\+1 frames"):
            align_moving(times, rel, bad_covs, buf, T_BODY_CAM, EstimatorConfig(), G)


def test_moving_start_streams_on_the_truth():
    s = drive()
    vio = OnlineVio(None, T_cam_imu=np.linalg.inv(T_BODY_CAM), graph_config=EstimatorConfig(), init="moving",
                    mode="fused", history=True)
    stream(s, vio)
    assert vio.init_used == "moving"
    first = vio.history[0]
    assert first.t_s == s.t_frames[0] and len(vio.history) == len(s.t_frames)  # the aligned frames replayed
    R0 = first.T_world_body[:3, :3]
    assert _angle(R0.T @ np.array([0.0, 0.0, -G]), s.gravity_in_body(s.t_frames[0])) < 1e-5
    np.testing.assert_allclose(R0.T @ first.v_world_m_s, s.velocity_in_body(s.t_frames[0]), atol=1e-4)
    # the motion since the start, in the first body frame, follows the truth
    last = vio.history[-1]
    est = np.linalg.inv(first.T_world_body) @ last.T_world_body
    true = np.linalg.inv(s.scenario.pose(s.t_frames[0]).matrix()) @ s.scenario.pose(s.t_frames[-1]).matrix()
    assert np.linalg.norm(est[:3, 3] - true[:3, 3]) < 0.01


def test_a_stream_shorter_than_the_moving_window_starts_at_its_end(caplog):
    """8 s of driving against a 20-s window: finalize aligns the 8 s it has, and every frame gets its estimate."""
    import dataclasses
    s = drive()
    cfg = EstimatorConfig()
    cfg = dataclasses.replace(cfg, init=dataclasses.replace(cfg.init, moving_window_s=20.0, moving_max_window_s=25.0))
    vio = OnlineVio(None, T_cam_imu=np.linalg.inv(T_BODY_CAM), graph_config=cfg, init="moving", mode="fused",
                    history=True)
    with caplog.at_level(logging.WARNING, logger="hybrid_vio.online"):
        stream(s, vio)
    assert "into the moving start's window of 20 s: aligning what it has" in caplog.text
    assert vio.init_used == "moving" and [e.t_s for e in vio.history] == list(s.t_frames)
    assert "at the stream's end" in vio.init_message
    R0 = vio.history[0].T_world_body[:3, :3]
    assert _angle(R0.T @ np.array([0.0, 0.0, -G]), s.gravity_in_body(s.t_frames[0])) < 1e-5


def test_a_stream_shorter_than_the_moving_minimum_gets_no_start_and_says_why(caplog):
    import dataclasses
    s = drive()
    cfg = EstimatorConfig()
    cfg = dataclasses.replace(cfg, init=dataclasses.replace(cfg.init, moving_window_s=20.0, moving_min_window_s=10.0,
                                                            moving_max_window_s=25.0))
    vio = OnlineVio(None, T_cam_imu=np.linalg.inv(T_BODY_CAM), graph_config=cfg, init="moving", mode="fused",
                    history=True)
    with caplog.at_level(logging.WARNING, logger="hybrid_vio.online"):
        stream(s, vio)
    assert not vio.initialized and not vio.history
    assert "under the moving start's minimum of 10 s" in vio.init_message and "no moving start" in caplog.text


def _still_imu(seconds: float, rng, tilt=TILTED.rotation(), bias_gyro=(0.01, -0.02, 0.005)):
    t = np.arange(0.0, seconds, 1.0 / RATE_HZ)
    acc = tilt.unrotate(np.array([0.0, 0.0, G])) + rng.normal(0, 0.02, (len(t), 3))
    gyr = np.asarray(bias_gyro) + rng.normal(0, 0.002, (len(t), 3))
    return t, acc, gyr


def test_still_start_finds_tilt_and_gyro_bias_and_replays_the_frames_it_waited_for(caplog):
    rng = np.random.default_rng(3)
    t, acc, gyr = _still_imu(4.0, rng)
    vio = OnlineVio(None, T_cam_imu=np.linalg.inv(T_BODY_CAM), graph_config=EstimatorConfig(), init="auto",
                    history=True)
    frames = np.arange(0.0, 3.5, 0.1) + 0.002  # the IMU starts with the frames: the start waits for 1 s of it
    fed = 0
    returned = []
    with caplog.at_level(logging.INFO, logger="hybrid_vio.online"):
        for tf in frames:
            upto = int(np.searchsorted(t, tf)) + 1
            vio.push_imu(t[fed:upto], acc[fed:upto], gyr[fed:upto])
            fed = upto
            returned.append(vio.push_frame(tf))
    assert vio.init_used == "static" and "auto chose a still start" in caplog.text
    assert returned[0] is None and returned[-1] is not None  # None while it waited for a still second
    assert [e.t_s for e in vio.history] == list(frames)
    first = vio.history[0]
    g_est = first.T_world_body[:3, :3].T @ np.array([0.0, 0.0, -G])
    assert _angle(g_est, TILTED.rotation().unrotate(np.array([0.0, 0.0, -G]))) < 3e-3
    np.testing.assert_allclose(first.bias_acc_gyro[3:], [0.01, -0.02, 0.005], atol=1e-3)
    np.testing.assert_allclose(first.T_world_cam[:3, 3], 0.0, atol=1e-9)
    assert max(np.linalg.norm(e.T_world_cam[:3, 3]) for e in vio.history) < 0.02  # and it stays put


def test_still_start_refuses_a_moving_start():
    # accelerating and turning (the IMU reads steady but not still), as a car leaving with 0.1 s of IMU before it
    s = Scenario(gtsam.AcceleratingScenario(gtsam.Rot3.Rz(0.3), np.zeros(3), np.array([2.0, 0.0, 0.0]),
                                            np.array([1.5, 0.3, 0.0]), np.array([0.0, 0.0, 0.3])), 3.0,
                 t_frame0=0.1)
    vio = OnlineVio(None, T_cam_imu=np.linalg.inv(T_BODY_CAM), graph_config=EstimatorConfig(), init="static")
    from hybrid_vio.errors import StartRefused
    with pytest.raises(StartRefused, match="not still"):  # a HybridVioError that a restart's wait goes on past
        stream(s, vio, measurements=False)
    # IMU only, without a known start, only a still start is possible: auto says so
    with pytest.raises(StartRefused, match="only a still start"):
        stream(s, OnlineVio(None, T_cam_imu=np.linalg.inv(T_BODY_CAM), graph_config=EstimatorConfig(), init="auto"),
               measurements=False)


def _stopping_imu(rng):
    """IMU only, 5 s: the still IMU of `_still_imu` with a 1-Hz swing of 0.5 m/s^2 along x for the first 2 s."""
    t, acc, gyr = _still_imu(5.0, rng)
    return t, acc + np.where(t < 2.0, np.sin(2 * np.pi * t), 0.0)[:, None] * np.array([0.5, 0.0, 0.0]), gyr


def _through_refusals(call, *args):
    """call(*args), a StartRefused taken as a refusal to go on past (as a restart's wait does): 'refused', or what
    the call returned."""
    from hybrid_vio.errors import StartRefused
    try:
        return call(*args)
    except StartRefused:
        return "refused"


def _frames_accounted(vio: OnlineVio, estimated: int) -> bool:
    """Every frame taken has an estimate (in `history`), came before a start (or none), diverged, or was left when
    a divergence ended the stream (`counts`)."""
    c = vio.counts
    return c["frames"] == estimated + c["frames_before_start"] + c["frames_dropped_no_imu"] + c["frames_diverged"] \
        + c["frames_left_at_divergence"]


def test_a_push_that_completes_many_frames_processes_them_all_past_a_refused_start():
    """A still start asked for while the IMU still swings, then stops: frames pushed one by one after their IMU are
    refused until the IMU is still, then start. The same frames pushed ahead of the IMU, which then comes in one
    push: that push processes every frame it completes, the refused ones and the start (a refusal raises only at
    the end of a call, and not when a later frame of the call made the start), so both feeds give the same
    estimates, as the module promises of any interleaving; every frame is accounted for in both."""
    t, acc, gyr = _stopping_imu(np.random.default_rng(3))
    frames = np.arange(0.0, 4.9, 0.1) + 0.002
    feeds = {}
    for feed in ("frame by frame", "imu last"):
        vio = OnlineVio(None, T_cam_imu=np.linalg.inv(T_BODY_CAM), graph_config=EstimatorConfig(), init="static",
                        mode="imu", history=True, max_pending_frames=len(frames))
        answers = []
        if feed == "frame by frame":
            fed = 0
            for tf in frames:
                upto = int(np.searchsorted(t, tf)) + 1
                answers.append(_through_refusals(vio.push_imu, t[fed:upto], acc[fed:upto], gyr[fed:upto]))
                fed = upto
                answers.append(_through_refusals(vio.push_frame, tf))
        else:
            answers = [_through_refusals(vio.push_frame, tf) for tf in frames]
            answers.append(_through_refusals(vio.push_imu, t, acc, gyr))
        answers.append(_through_refusals(vio.finalize))
        feeds[feed] = vio, answers.count("refused")
        assert vio.init_used == "static" and _frames_accounted(vio, len(vio.history))
    (one, refused_one), (last, refused_last) = feeds["frame by frame"], feeds["imu last"]
    assert refused_one > 5 and refused_last == 0  # the one push made the start after its refused frames
    assert 1.5 < one.history[0].t_s < 2.5 and one.counts["frames_before_start"] > 5
    assert [e.t_s for e in last.history] == [e.t_s for e in one.history]
    for a, b in zip(one.history, last.history):
        np.testing.assert_allclose(b.T_world_body, a.T_world_body, atol=1e-12)


def test_a_divergence_that_ends_the_stream_leaves_the_frames_after_it_counted(monkeypatch):
    """Without restarts, the graph failing on its 5th frame, inside the still start's replay of one IMU push that
    completes all 49 frames: the push raises GraphDiverged, and the rest of the replay and the frames still waiting
    are counted as left (`frames_left_at_divergence`), so that every frame is accounted for."""
    from hybrid_vio.errors import GraphDiverged
    _failing_graph(monkeypatch, 5)
    t, acc, gyr = _still_imu(5.0, np.random.default_rng(1))
    frames = np.arange(0.0, 4.9, 0.1) + 0.002
    vio = OnlineVio(None, T_cam_imu=np.linalg.inv(T_BODY_CAM), graph_config=EstimatorConfig(), init="static",
                    mode="imu", history=True, max_pending_frames=len(frames))
    for tf in frames:
        vio.push_frame(tf)
    with pytest.raises(GraphDiverged, match="by the test"):
        vio.push_imu(t, acc, gyr)
    c = vio.counts
    assert len(vio.history) == 5 and c["frames_diverged"] == 1 and c["frames"] == len(frames)
    assert c["frames_left_at_divergence"] > 30 and _frames_accounted(vio, len(vio.history))


def test_a_start_refused_in_a_replay_lets_the_rest_of_the_replay_wait_for_the_next(monkeypatch):
    """An IMU that lags: 30 frames are processed before their IMU (max_pending_frames 1), so the still start waits
    and then replays them all. The first graph diverges on its 3rd frame of that replay (restart_on_divergence),
    and the next start, made inside the replay, is refused by its graph: the rest of the replay waits for a new
    start as any later frame would (it comes at the next frame, in world 1, and every frame after it has an
    estimate there), instead of being lost; every frame is accounted for."""
    from hybrid_vio.errors import StartRefused
    made = _failing_graph(monkeypatch, 3)
    failing_new_graph = OnlineVio._new_graph
    refused_at = []

    def refusing_the_second(self, t0, *args, **kwargs):
        if len(made) == 1 and not refused_at:
            refused_at.append(t0)
            raise StartRefused(f"the start at t={t0:.6f} s cannot be used (by the test)")
        return failing_new_graph(self, t0, *args, **kwargs)

    monkeypatch.setattr(OnlineVio, "_new_graph", refusing_the_second)
    t, acc, gyr = _still_imu(5.0, np.random.default_rng(4))
    seen = []
    vio = OnlineVio(None, T_cam_imu=np.linalg.inv(T_BODY_CAM), graph_config=EstimatorConfig(), init="static",
                    mode="imu", on_estimate=seen.append, max_pending_frames=1, restart_on_divergence=True)
    early = int(np.searchsorted(t, 0.5))
    vio.push_imu(t[:early], acc[:early], gyr[:early])
    frames = np.arange(0.0, 4.5, 0.1) + 0.002
    for tf in frames[:30]:
        vio.push_frame(tf)
    answers = [_through_refusals(vio.push_imu, t[early:], acc[early:], gyr[early:])]
    answers += [_through_refusals(vio.push_frame, tf) for tf in frames[30:]] + [_through_refusals(vio.finalize)]
    assert "refused" not in answers and refused_at and refused_at[0] < frames[29]  # refused inside the replay
    assert vio.restarts == 1 and len(made) == 2 and vio.counts["frames_diverged"] == 1
    world_1 = [e.t_s for e in seen if e.world == 1]
    assert refused_at[0] < world_1[0] < frames[29]  # world 1 started inside the replay, after the refusal
    assert world_1 == [tf for tf in frames if tf >= world_1[0]]  # and every frame from there on has an estimate
    assert _frames_accounted(vio, len(seen))


def test_a_callbacks_exception_wins_over_a_start_refused_in_the_same_call(monkeypatch, caplog):
    """One IMU push completes every frame: a still start, estimates (the callback raises at the first), the graph
    diverging on its 20th frame (restart_on_divergence), then frames refused a still start (the IMU swings from
    2.5 s on). The push raises the callback's exception, the user's error, not the refusal, which the log names;
    the stream goes on."""
    from hybrid_vio.errors import StartRefused
    _failing_graph(monkeypatch, 20)
    t, acc, gyr = _still_imu(5.0, np.random.default_rng(5))
    acc = acc + np.where(t > 2.5, np.sin(2 * np.pi * t), 0.0)[:, None] * np.array([0.5, 0.0, 0.0])

    def on_estimate(est):
        if not raised:
            raised.append(est.t_s)
            raise RuntimeError("the user's callback failed")

    raised = []
    frames = np.arange(0.0, 4.9, 0.1) + 0.002
    vio = OnlineVio(None, T_cam_imu=np.linalg.inv(T_BODY_CAM), graph_config=EstimatorConfig(), init="static",
                    mode="imu", on_estimate=on_estimate, max_pending_frames=len(frames), restart_on_divergence=True)
    for tf in frames:
        vio.push_frame(tf)
    with caplog.at_level(logging.WARNING, logger="hybrid_vio.online"), \
            pytest.raises(RuntimeError, match="the user's callback failed"):
        vio.push_imu(t, acc, gyr)
    assert vio.restarts == 1 and not vio.initialized and raised
    assert "a still start was asked for, but the data is not still" in caplog.text
    assert "which is raised instead" in caplog.text
    with pytest.raises(StartRefused, match="not still"):  # the stream goes on: the next frame is refused in turn
        vio.push_frame(frames[-1] + 0.1)


def test_auto_aligns_a_moving_start_and_says_so(caplog):
    vio = OnlineVio(None, T_cam_imu=np.linalg.inv(T_BODY_CAM), graph_config=EstimatorConfig(), init="auto",
                    mode="fused")
    with caplog.at_level(logging.INFO, logger="hybrid_vio.online"):
        stream(drive(), vio)
    assert vio.init_used == "moving" and "auto found the start moving" in caplog.text
    assert "moving start" in vio.init_message


def test_stillness_blocks_average_out_vibration():
    """A still body whose IMU vibrates at 80 Hz with 1 m/s^2 (rotors): still; the same with a 0.5 m/s^2 swing over
    a second: not."""
    rng = np.random.default_rng(0)
    t, acc, gyr = _still_imu(1.0, rng)
    cfg = EstimatorConfig().init
    vib = np.sin(2 * np.pi * 80 * t)[:, None] * np.array([1.0, 0.5, 0.8])
    assert not np.linalg.norm((acc + vib).std(axis=0)) < cfg.static_accel_spread_m_s2  # raw samples look moving
    assert stillness(t, acc + vib, gyr, cfg, G).still
    swing = np.sin(2 * np.pi * t)[:, None] * np.array([0.5, 0.0, 0.0])
    assert not stillness(t, acc + swing, gyr, cfg, G).still


def test_a_still_start_waits_for_imu_that_covers_its_window():
    """Frames whose IMU lags by more than max_pending_frames (processed before their samples came) are not judged
    on the samples there are: a still start waits for IMU that covers its window, and then starts still (it used
    to call still data 'not still' on an empty window, or, in auto, switch to a moving start for good)."""
    rng = np.random.default_rng(5)
    t, acc, gyr = _still_imu(6.0, rng)
    cfg = EstimatorConfig().init
    empty = stillness(t[:0], acc[:0], gyr[:0], cfg, G)
    assert not empty.still and empty.duration_s == 0.0
    for init in ("static", "auto"):
        vio = OnlineVio(None, T_cam_imu=np.linalg.inv(T_BODY_CAM), graph_config=EstimatorConfig(), init=init,
                        history=True)
        early = t < 0.1
        vio.push_imu(t[early], acc[early], gyr[early])
        for tf in np.arange(1.0, 4.0, 0.1) + 0.002:  # 30 frames, the IMU 0.1 s long: 14 are processed without it
            vio.push_frame(tf)
        assert vio.estimator is None and not vio.history
        vio.push_imu(t[~early], acc[~early], gyr[~early])
        assert vio.init_used == "static", init
        assert vio.history and vio.history[-1].t_s == pytest.approx(3.902)


def test_a_moving_start_bridges_lost_relative_poses_with_the_imu():
    """No relative pose for every 8th pair (a lost image every 0.8 s) against a 1-s moving window: the alignment
    leaves those pairs' position rows out and keeps their IMU velocity rows, so the start comes at 1 s as without
    the losses, and its estimates lie on the truth (exact motion)."""
    s = drive()
    missing = {k for k in range(len(s.t_frames)) if k % 8 == 0}
    runs = {}
    for name, lost in (("all", set()), ("lost", missing)):
        vio = OnlineVio(None, T_cam_imu=np.linalg.inv(T_BODY_CAM), graph_config=EstimatorConfig(), init="moving",
                        mode="fused", history=True)
        stream(s, vio, missing=lost)
        vio.finalize()
        runs[name] = vio
    assert runs["lost"].init_used == "moving" and "(1 pair without one bridged by the IMU)" in runs["lost"].init_message
    t_all, t_lost = [e.t_s for e in runs["all"].history], [e.t_s for e in runs["lost"].history]
    assert t_lost == t_all and len(t_lost) == len(s.t_frames)
    # the start's world is its own (gravity-aligned, its yaw the first camera's): against the run without losses,
    # which starts in the same way, and against the truth after the 4-DoF alignment
    from hybrid_vio.metrics import four_dof_alignment
    p_lost = np.array([e.T_world_cam[:3, 3] for e in runs["lost"].history])
    p_all = np.array([e.T_world_cam[:3, 3] for e in runs["all"].history])
    p_true = np.array([s.T_world_cam(t)[:3, 3] for t in t_lost])
    R, t = four_dof_alignment(p_lost, p_true, [0, 0, 1], [0, 0, 1])
    rms = np.sqrt(np.mean(np.sum((p_lost @ R.T + t - p_true) ** 2, axis=1)))
    assert rms < 1e-3 and np.abs(p_lost - p_all).max() < 1e-6  # exact data: 4e-7 m and 2e-9 m over 40 m


def test_a_blind_camera_is_not_bridged_and_not_held():
    """No relative pose for the first 6 s (a camera blind, or covered), then exact ones: a stretch that long
    (beyond a quarter of the 1-s window) breaks the run, so the start is aligned over relative poses after it, not
    over two of them at the end of 6 s of IMU, and the frames of the blind stretch are not held meanwhile."""
    s = drive()
    held = []
    vio = OnlineVio(None, T_cam_imu=np.linalg.inv(T_BODY_CAM), graph_config=EstimatorConfig(), init="moving",
                    mode="fused", history=True, on_estimate=lambda e: held.append(len(vio._start_frames)))
    blind = set(range(61))
    fed, var = 0, np.array([1e-4] * 3 + [1e-6] * 3)
    for k, t in enumerate(s.t_frames):
        upto = int(np.searchsorted(s.t_imu, t)) + 1
        vio.push_imu(s.t_imu[fed:upto], s.acc[fed:upto], s.gyr[fed:upto])
        fed = upto
        if k < 61:
            assert len(vio._start_frames) <= 4  # the blind frames are let go
        vio.push_frame(t, None if k in blind else (matrix_to_pose6(s.rel(s.t_frames[k - 1], t)), var))
    vio.finalize()
    assert vio.init_used == "moving" and vio.history[0].t_s == pytest.approx(s.t_frames[60])
    p_est = np.array([e.T_world_cam[:3, 3] for e in vio.history])
    p_true = np.array([s.T_world_cam(e.t_s)[:3, 3] for e in vio.history])
    from hybrid_vio.metrics import four_dof_alignment
    R, t = four_dof_alignment(p_est, p_true, [0, 0, 1], [0, 0, 1])
    assert np.sqrt(np.mean(np.sum((p_est @ R.T + t - p_true) ** 2, axis=1))) < 1e-3


def test_an_imu_gap_the_caller_did_not_flag_breaks_the_run_too():
    """No IMU samples from 0.3 to 0.8 s, not marked (imu_valid stays True): the run the 1-s moving start aligns
    begins after the hole, as with a marked one, not across 0.5 s without IMU."""
    s = drive()
    hole = (s.t_imu > 0.3) & (s.t_imu < 0.8)
    vio = OnlineVio(None, T_cam_imu=np.linalg.inv(T_BODY_CAM), graph_config=EstimatorConfig(), init="moving",
                    mode="fused", history=True)
    stream(s, vio, acc=np.where(hole[:, None], np.nan, s.acc))  # NaN samples: dropped, not flagged
    vio.finalize()
    assert vio.init_used == "moving" and vio.history[0].t_s > 0.8


def test_a_run_with_fewer_than_two_relative_poses_says_so_at_the_streams_end():
    s = drive()
    vio = OnlineVio(None, T_cam_imu=np.linalg.inv(T_BODY_CAM), graph_config=EstimatorConfig(), init="moving",
                    mode="fused")
    stream(s, vio, measurements=False)
    vio.finalize()
    assert vio.estimator is None and vio.init_message.startswith(
        "the stream ended with 0 relative pose(s) since the last break (an IMU gap, or more than 0.25 s without "
        "relative poses); the moving start needs 2 or more")


@pytest.mark.parametrize("provisional", [False, True])
def test_a_moving_start_faster_than_the_speed_limit_is_refused_as_an_alignment(provisional):
    """A drive at 160 m/s (beyond max_speed_m_s = 150): the alignment is refused (the graph would call its first
    state diverged), tried again as any refused one, and no push raises."""
    s = Scenario(gtsam.ConstantTwistScenario(np.zeros(3), np.array([160.0, 0.0, 0.0]), TILTED), 3.0)
    vio = OnlineVio(None, T_cam_imu=np.linalg.inv(T_BODY_CAM), graph_config=EstimatorConfig(), init="moving",
                    mode="fused", provisional=provisional)
    stream(s, vio)
    vio.finalize()
    assert vio.estimator is None and "speed 160 m/s, beyond max_speed_m_s = 150" in vio.init_message


def test_a_still_start_judges_an_imu_with_holes_on_the_samples_there_are():
    """A still IMU with a 0.1-s hole every 0.8 s (a lossy link): the still start comes, judged over the samples
    there are, as before the check that it waits for an IMU that lags."""
    rng = np.random.default_rng(7)
    t, acc, gyr = _still_imu(4.0, rng)
    keep = (t % 0.8) > 0.1
    vio = OnlineVio(None, T_cam_imu=np.linalg.inv(T_BODY_CAM), graph_config=EstimatorConfig(), init="static",
                    history=True)
    fed = 0
    t, acc, gyr = t[keep], acc[keep], gyr[keep]
    for tf in np.arange(0.0, 3.5, 0.1) + 0.002:
        upto = int(np.searchsorted(t, tf)) + 1
        vio.push_imu(t[fed:upto], acc[fed:upto], gyr[fed:upto])
        fed = upto
        vio.push_frame(tf)
    assert vio.init_used == "static" and vio.history


def test_a_moving_start_whose_imu_breaks_too_often_names_the_longest_run():
    """An IMU gap every 0.8 s against a moving start that needs 1 s of valid IMU: no start, and the message says
    how long the longest run was, not only the last run's length."""
    s = drive()
    vio = OnlineVio(None, T_cam_imu=np.linalg.inv(T_BODY_CAM), graph_config=EstimatorConfig(), init="moving",
                    mode="fused")
    gaps = {k for k in range(len(s.t_frames)) if k % 8 == 0} | {len(s.t_frames) - 3}  # the last run short
    stream(s, vio, imu_gaps=gaps)
    vio.finalize()
    assert vio.estimator is None
    assert vio.init_message == ("the stream ended with 0.20 s of frames since the last break (an IMU gap, or more "
                                "than 0.25 s without relative poses), under the moving start's minimum of 1 s; the "
                                "longest run between breaks was 0.70 s")


# ---------------------------------------------------------------- real data
@pytest.fixture(scope="module")
def clip(euroc_clip_dir):
    from hybrid_vio.datasets.euroc import load_euroc
    return load_euroc(euroc_clip_dir, with_images=False)


def test_alignment_on_the_real_euroc_flight(clip):
    """Relative poses from the ground truth with 2 mrad / 5 mm noise over the flight's first second: gravity and
    velocity against the Vicon ground truth (its world is gravity-aligned). The unmodelled accelerometer bias
    (0.066 m/s^2) alone tilts gravity by about 0.4 deg."""
    from hybrid_vio.pipeline import load_graph_config
    from hybrid_vio.resources import config_path
    cfg = load_graph_config(config_path("graph/euroc.yaml"))
    buf = ImuBuffer()
    buf.add(clip.imu.t_s, clip.imu.accel_m_s2, clip.imu.gyro_rad_s)
    a = int(np.argmax(np.diff(clip.cam_t_s))) + 1  # the flight's first image
    rng = np.random.default_rng(5)
    for start in (a, a + 20, a + 40):
        P = clip.gt.poses[start:start + 21]
        rel = np.stack([T @ gtsam.Pose3.Expmap(np.concatenate([rng.normal(0, 0.002, 3),
                                                               rng.normal(0, 0.005, 3)])).matrix()
                        for T in np.linalg.inv(P[:-1]) @ P[1:]])
        r = align_moving(clip.cam_t_s[start:start + 21], rel, np.tile(np.eye(3) * 0.005 ** 2, (20, 1, 1)), buf,
                         np.linalg.inv(clip.calib.T_cam_imu), cfg, float(np.linalg.norm(clip.gravity_world_m_s2)),
                         gyro_bias_rad_s=clip.gt_states["gyro_bias_rad_s"][start])
        R_true = (P[0] @ clip.calib.T_cam_imu)[:3, :3]
        R = r.start.T_world_body[:3, :3]
        assert np.degrees(_angle(R.T @ np.array([0.0, 0.0, -G]), R_true.T @ np.array([0.0, 0.0, -G]))) < 2.0
        v_true = R_true.T @ clip.gt_states["velocity_world_m_s"][start]
        assert np.linalg.norm(R.T @ r.start.v_world_m_s - v_true) < 0.15


def _clip_without_ground_truth(euroc_clip_dir, tmp_path):
    mav0 = tmp_path / "clip" / "mav0"
    mav0.mkdir(parents=True)
    for name in ("cam0", "imu0"):
        (mav0 / name).symlink_to(euroc_clip_dir / "mav0" / name)
    return mav0.parent


@pytest.mark.slow  # about 4 s
def test_euroc_clip_without_ground_truth_runs_through_a_still_start(euroc_clip_dir, tmp_path, capsys):
    data = _clip_without_ground_truth(euroc_clip_dir, tmp_path)
    out = tmp_path / "imu"
    assert main(["run", "--data", str(data), "--mode", "imu", "--out", str(out), "--no-progress"]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["stats"]["init"]["requested"] == "auto" and summary["stats"]["init"]["used"] == "static"
    assert summary["stats"]["init"]["frames_before_start"] == 0
    assert main(["run", "--data", str(data), "--mode", "imu", "--init", "static", "--out", str(tmp_path / "s"),
                 "--no-progress"]) == 0
    assert main(["run", "--data", str(data), "--mode", "imu", "--init", "gt", "--out", str(tmp_path / "g"),
                 "--no-progress"]) == 2
    assert "needs ground truth" in capsys.readouterr().err


def test_gt_start_takes_the_loaders_ground_truth_bias(euroc_clip_dir, tmp_path, capsys):
    out = tmp_path / "gt"
    assert main(["run", "--data", str(euroc_clip_dir), "--mode", "imu", "--out", str(out), "--no-progress"]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["stats"]["init"]["used"] == "known" and "ground-truth bias" in summary["stats"]["init"]["how"]
    line = capsys.readouterr().out.splitlines()[0]
    assert f"ATE {summary['metrics']['ate_m']:.3f} m," in line and "aligned" not in line


def test_a_start_in_its_own_world_reports_the_aligned_ate_only(euroc_clip_dir, tmp_path, capsys):
    """--init static puts the clip in a world of its own: an ATE without alignment would compare two worlds."""
    out = tmp_path / "s"
    assert main(["run", "--data", str(euroc_clip_dir), "--mode", "imu", "--init", "static", "--out", str(out),
                 "--no-progress"]) == 0
    metrics = json.loads((out / "summary.json").read_text())["metrics"]
    line = capsys.readouterr().out.splitlines()[0]
    assert f"ATE {metrics['ate_se3_m']:.3f} m SE(3)-aligned, {metrics['ate_4dof_m']:.3f} m 4-DoF" in line
    assert metrics["ate_m"] is None
    assert metrics["ate_se3_m"] <= metrics["ate_4dof_m"]  # SE(3) holds every yaw-and-shift alignment


def test_real_kitti_moving_start_is_refused_as_still(kitti_dir, tmp_path, capsys):
    """KITTI 07 starts driving off with 0.07 s of IMU before frame 0: `--init static` refuses it in one line."""
    assert main(["run", "--data", str(kitti_dir), "--seq", "07", "--mode", "imu", "--init", "static", "--out",
                 str(tmp_path / "s"), "--no-progress"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "not still" in err[0]


def test_a_refused_still_start_is_tried_again_over_each_new_window():
    """2 s of swinging, then still: each frame of the swing is refused, and the start comes once a whole window is
    still, with the frames and IMU of the refused stretch let go (not judged again and again, not held)."""
    rng = np.random.default_rng(0)
    t = np.arange(0.0, 8.0, 1.0 / RATE_HZ)
    acc = np.tile(TILTED.rotation().unrotate(np.array([0.0, 0.0, G])), (len(t), 1)) + rng.normal(0, 0.02, (len(t), 3))
    gyr = np.array([0.01, -0.02, 0.005]) + rng.normal(0, 0.002, (len(t), 3))
    moving = t < 2.0
    acc[moving, 0] += 2.0 * np.sin(2 * np.pi * t[moving])
    vio = OnlineVio(None, T_cam_imu=np.linalg.inv(T_BODY_CAM), graph_config=EstimatorConfig(), init="static")
    window = vio.config.init.static_window_s
    fed, refused, started = 0, [], None
    for tf in np.arange(0.0, 8.0, 0.1) + 0.002:
        upto = int(np.searchsorted(t, tf)) + 1
        vio.push_imu(t[fed:upto], acc[fed:upto], gyr[fed:upto])
        fed = upto
        try:
            if vio.push_frame(tf) is not None and started is None:
                started = tf
        except HybridVioError:
            refused.append(tf)
    assert refused and max(refused) < 2.0 + window + 0.15  # the swing, and the windows that reach into it
    assert started is not None and started < 2.0 + window + 0.25  # the first frame whose window is all still
    assert vio.estimator.stats is not None and len(vio._imu) < 0.5 * window * RATE_HZ  # nothing of the swing held


def _moving_windows(window_s: float, min_window_s: float, max_window_s: float) -> EstimatorConfig:
    import dataclasses
    cfg = EstimatorConfig()
    return dataclasses.replace(cfg, init=dataclasses.replace(cfg.init, moving_window_s=window_s,
                                                             moving_min_window_s=min_window_s,
                                                             moving_max_window_s=max_window_s))


@pytest.mark.parametrize("window_s, n_provisional", [(6.0, 60), (20.0, 80)])
def test_provisional_estimates_come_before_the_moving_start_and_leave_it_alone(window_s, n_provisional):
    """A moving start over window_s (6 s: at frame 60; 20 s: at the 8-s stream's end) with provisional estimates
    from a 1.5-s alignment: every frame before the start gets one (those of the first 1.5 s when it aligns), on the
    truth as the start's own are, and the start's estimates are those of a run without them, to the bit."""
    s = drive()
    cfg = _moving_windows(window_s, 1.5, window_s + 2.0)
    plain = OnlineVio(None, T_cam_imu=np.linalg.inv(T_BODY_CAM), graph_config=cfg, init="moving", mode="fused",
                      history=True)
    stream(s, plain)
    seen, held_after_start = [], []

    def on_estimate(e):
        seen.append(e)
        if e.initialized:  # the provisional graph is let go when the start is made, not held on to
            held_after_start.append(vio._provisional is not None)

    vio = OnlineVio(None, T_cam_imu=np.linalg.inv(T_BODY_CAM), graph_config=cfg, init="moving", mode="fused",
                    history=True, provisional=True, on_estimate=on_estimate)
    stream(s, vio)
    assert held_after_start and not any(held_after_start) and vio._provisional is None
    provisional = [e for e in seen if not e.initialized]
    assert [e.t_s for e in provisional] == list(s.t_frames[:n_provisional])
    assert all(a is b for a, b in zip(seen, provisional))  # all of them before the start's first estimate
    assert vio.counts["provisional_estimates"] == n_provisional and vio.init_used == "moving"
    assert len(vio.history) == len(plain.history) == len(s.t_frames) and all(e.initialized for e in vio.history)
    for a, b in zip(vio.history, plain.history):
        assert a.t_s == b.t_s
        np.testing.assert_array_equal(a.T_world_body, b.T_world_body)
        np.testing.assert_array_equal(a.cov_pose_body, b.cov_pose_body)
    final = {e.t_s: e for e in vio.history}
    for e in provisional:  # exact motion: the short alignment is exact too, in the same world
        assert _angle(e.T_world_body[:3, :3].T @ np.array([0.0, 0.0, -G]), s.gravity_in_body(e.t_s)) < 1e-4
        np.testing.assert_allclose(e.T_world_cam[:3, 3], final[e.t_s].T_world_cam[:3, 3], atol=0.01)
        assert e.cov_pose is not None and e.v_world_m_s is not None


def test_a_break_in_the_run_starts_the_provisional_graph_again_with_the_run():
    """An IMU gap before frames 30 and 31: the run the start aligns begins at frame 31, and so does the second
    provisional graph (one world with the start's); frames 0-29 keep their provisional estimates only, and frame 30
    (one interval short of any run) gets none. A stream that ends before the 6-s window starts at its end."""
    s = drive()
    seen = []
    vio = OnlineVio(None, T_cam_imu=np.linalg.inv(T_BODY_CAM), graph_config=_moving_windows(6.0, 1.5, 8.0),
                    init="moving", mode="fused", history=True, provisional=True, on_estimate=seen.append)
    stream(s, vio, imu_gaps={30, 31})
    t = list(s.t_frames)
    provisional = {e.t_s: e for e in seen if not e.initialized}
    assert sorted(provisional) == t[:30] + t[31:] and [e.t_s for e in vio.history] == t[31:]
    for e in vio.history:  # exact motion: the same frame as origin, the same world
        np.testing.assert_allclose(provisional[e.t_s].T_world_cam[:3, 3], e.T_world_cam[:3, 3], atol=0.01)
    np.testing.assert_allclose(vio.history[0].T_world_cam[:3, 3], 0.0, atol=1e-9)
    assert np.linalg.norm(provisional[t[29]].T_world_cam[:3, 3]) > 10.0  # the first graph's world, 3 s of driving
    assert vio.counts["frames_before_start"] == 31 and _frames_accounted(vio, len(vio.history))  # provisional aside


def test_a_refused_provisional_alignment_is_tried_again_once_the_run_has_grown_by_the_minimum(monkeypatch):
    """Alignments of the run are refused below 2.9 s: the provisional graph's is tried at 1.5 s and 3.0 s (each one
    costs a least-squares problem over the whole run), not at every frame between; then the start's at 6 s."""
    from graph.initialization import Alignment
    spans = []
    align = OnlineVio._align_run

    def refusing_short_runs(self):
        span = self._start_frames.span_s()
        spans.append(round(span, 6))
        return Alignment(None, 0.0, None, 0.0, "refused by the test") if span < 2.9 else align(self)

    monkeypatch.setattr(OnlineVio, "_align_run", refusing_short_runs)
    s = drive()
    seen = []
    vio = OnlineVio(None, T_cam_imu=np.linalg.inv(T_BODY_CAM), graph_config=_moving_windows(6.0, 1.5, 8.0),
                    init="moving", mode="fused", provisional=True, on_estimate=seen.append)
    stream(s, vio)
    assert spans == [1.5, 3.0, 6.0]
    assert [e.t_s for e in seen if not e.initialized] == list(s.t_frames[:60])


def test_a_refused_moving_alignment_is_tried_again_once_the_minimum_has_come_over_at_most_the_longest_run(
        monkeypatch):
    """Every alignment refused, window 2 s, minimum 1 s, longest 4 s: tries at frames 20, 30, 40, 50, 60 and 70
    (not at each of the 60 frames from 20 on: each costs a least-squares problem over the whole run), the run kept
    within 4 s by the next try (10 frames let go at each try from 40 on), one more at the stream's end (frame 79,
    9 frames let go), and no start: every frame counted before the start, the 49 let go on the way and the 31 the
    stream ended with."""
    from graph.initialization import Alignment
    tries = []

    def refusing(self):
        tries.append((round(self._start_frames.last.t_s - 0.0013, 6), round(self._start_frames.span_s(), 6)))
        return Alignment(None, 12.0, None, 0.0, "gravity magnitude 12.00 m/s^2 (by the test)")

    monkeypatch.setattr(OnlineVio, "_align_run", refusing)
    vio = OnlineVio(None, T_cam_imu=np.linalg.inv(T_BODY_CAM), graph_config=_moving_windows(2.0, 1.0, 4.0),
                    init="moving", mode="fused")
    stream(drive(), vio)
    assert tries == [(2.0, 2.0), (3.0, 3.0), (4.0, 4.0), (5.0, 4.0), (6.0, 4.0), (7.0, 4.0), (7.9, 3.9)]
    assert not vio.initialized and vio.counts["frames_before_start"] == vio.counts["frames"] == 80
    assert vio.init_message == "the alignment of 3.90 s from t=4.001 s: gravity magnitude 12.00 m/s^2 (by the test)"


def test_provisional_estimates_need_a_moving_start():
    from hybrid_vio.online import KnownStart
    known = KnownStart(np.eye(4), np.zeros(3), np.array([0.0, 0.0, -G]))
    for mode, init in (("imu", "auto"), ("network", "auto"), ("fused", "static"), ("fused", known)):
        with pytest.raises(HybridVioError, match="provisional estimates .* fused mode with init 'moving' or 'auto'"):
            OnlineVio(None, T_cam_imu=np.linalg.inv(T_BODY_CAM), graph_config=EstimatorConfig(), init=init,
                      mode=mode, provisional=True)


def _corrupted_first_pairs(s: Scenario, n: int = 20, scale: float = 10.0):
    """The stream's measurements with the translation of the first n pairs scaled (at the stream's 1-cm sigma)."""
    def measure(k, t):
        pose6 = matrix_to_pose6(s.rel(s.t_frames[k - 1], t))
        if k < n:
            pose6[:3] *= scale
        return pose6, np.array([1e-4] * 3 + [1e-6] * 3)
    return measure


def test_a_graph_that_diverges_ends_the_stream_in_one_line():
    """A moving start over 13.4 s whose first 2 s of relative poses are ten times too long (confidently wrong):
    the alignment passes its gravity test, and the graph's accelerometer bias then runs away; the push that finds it
    raises GraphDiverged (a HybridVioError), and so does every later push, with the same message. Nothing beyond the
    limits was handed over, online or smoothed."""
    from hybrid_vio.errors import GraphDiverged
    s = Scenario(drive().scenario, 19.5)
    seen, smoothed = [], []
    import dataclasses
    cfg = dataclasses.replace(_moving_windows(13.4, 2.0, 25.0), lag_s=1.0)  # frames leave the window: smoothed ones
    vio = OnlineVio(None, T_cam_imu=np.linalg.inv(T_BODY_CAM), graph_config=cfg, init="moving", mode="fused",
                    on_estimate=seen.append, on_smoothed=smoothed.append)
    measure = _corrupted_first_pairs(s)
    fed = 0
    with pytest.raises(GraphDiverged, match="the graph diverged after a moving start, the estimate ran away at "
                                            "frame .* accelerometer bias") as err:
        for k, t in enumerate(s.t_frames):
            upto = int(np.searchsorted(s.t_imu, t)) + 1
            vio.push_imu(s.t_imu[fed:upto], s.acc[fed:upto], s.gyr[fed:upto])
            fed = upto
            vio.push_frame(t, measure(k, t) if k else None)
    assert isinstance(err.value, HybridVioError) and seen and smoothed
    limit = vio.config.max_accel_bias_m_s2
    for e in seen + smoothed:
        assert np.isfinite(e.T_world_body).all() and np.linalg.norm(e.bias_acc_gyro[:3]) <= limit
    for push in (lambda: vio.push_imu(s.t_imu[fed], s.acc[fed], s.gyr[fed]), lambda: vio.push_frame(t + 1.0)):
        with pytest.raises(GraphDiverged) as again:
            push()
        assert str(again.value) == str(err.value)
    n_smoothed = len(smoothed)
    assert vio.finalize() is None and len(smoothed) == n_smoothed  # nothing more handed over


def test_restart_on_divergence_lets_the_graph_go_and_starts_again_in_a_new_world(caplog):
    """The diverging start above, on a 40-s drive, with restart_on_divergence: the stream goes on; the frames after
    the divergence wait for a new moving start (13.4 s of correct relative poses), whose estimates carry world 1
    and lie on the truth (4-DoF-aligned: a world of its own, gravity-aligned), while the diverged graph's estimates
    carry world 0; nothing beyond the bias limits is handed over, and the log says what happened."""
    import dataclasses
    import logging
    from hybrid_vio.metrics import four_dof_alignment
    s = Scenario(drive().scenario, 40.0)
    seen, smoothed = [], []
    cfg = dataclasses.replace(_moving_windows(13.4, 2.0, 25.0), lag_s=1.0)
    vio = OnlineVio(None, T_cam_imu=np.linalg.inv(T_BODY_CAM), graph_config=cfg, init="moving", mode="fused",
                    on_estimate=seen.append, on_smoothed=smoothed.append, restart_on_divergence=True)
    measure = _corrupted_first_pairs(s)
    fed = 0
    with caplog.at_level(logging.WARNING, logger="hybrid_vio.online"):
        for k, t in enumerate(s.t_frames):
            upto = int(np.searchsorted(s.t_imu, t)) + 1
            vio.push_imu(s.t_imu[fed:upto], s.acc[fed:upto], s.gyr[fed:upto])
            fed = upto
            vio.push_frame(t, measure(k, t) if k else None)
        vio.finalize()
    assert vio.restarts == 1 and vio.init_used == "moving" and vio.initialized
    assert "the graph diverged after a moving start, the estimate ran away at frame" in caplog.text
    (ended,) = vio.worlds_let_go  # what the first world started from, where and why it ended
    assert (ended.world, ended.init_used) == (0, "moving") and ended.why in caplog.text
    assert "accelerometer bias" in ended.why and ended.graph_stats.updates > 0 and ended.t_s in s.t_frames
    assert "starting again, in world 1" in caplog.text
    limit = vio.config.max_accel_bias_m_s2
    assert all(np.isfinite(e.T_world_body).all() and np.linalg.norm(e.bias_acc_gyro[:3]) <= limit for e in seen)
    worlds = [e.world for e in seen]
    assert worlds == sorted(worlds) and set(worlds) == {0, 1}
    second = [e for e in seen if e.world == 1]
    t_first = second[0].t_s
    assert t_first > seen[[e.world for e in seen].index(1) - 1].t_s  # the new world starts after the old one ended
    p_est = np.array([e.T_world_cam[:3, 3] for e in second])
    p_true = np.array([s.T_world_cam(e.t_s)[:3, 3] for e in second])
    R, t = four_dof_alignment(p_est, p_true, [0, 0, 1], [0, 0, 1])
    assert np.sqrt(np.mean(np.sum((p_est @ R.T + t - p_true) ** 2, axis=1))) < 1e-3  # exact data: 5e-7 m
    assert len(second) == len(s.t_frames) - 25  # every frame from the one after the divergence on (2.5 s)
    assert vio.counts["frames_diverged"] == 1 and _frames_accounted(vio, len(seen))
    # smoothed: world 0 for the frames that left the 1-s window before the divergence, none for its window, then
    # every frame of world 1
    assert [e.t_s for e in smoothed if e.world == 0] == list(s.t_frames[:10])
    assert [e.t_s for e in smoothed if e.world == 1] == [e.t_s for e in second]


def _failing_graph(monkeypatch, on_call, which=lambda made: not made):
    """OnlineVio's graphs, the first of them (or those `which` picks by how many came before) raising
    EstimatorDiverged on their add_frame call number on_call (as a runaway graph does), or with on_call a dict
    {graphs made before: call number}, those it names on theirs; returns the list of graphs made."""
    from graph.estimator import EstimatorDiverged
    new_graph, made = OnlineVio._new_graph, []

    def failing(self, *args, **kwargs):
        graph, first = new_graph(self, *args, **kwargs)
        fail_at = on_call.get(len(made)) if isinstance(on_call, dict) else on_call if which(made) else None
        if fail_at is not None:
            add_frame, calls = graph.add_frame, []

            def add(*a, **kw):
                calls.append(1)
                if len(calls) == fail_at:
                    raise EstimatorDiverged(f"the estimate ran away at frame {fail_at} of the graph (by the test)")
                return add_frame(*a, **kw)
            graph.add_frame = add
        made.append(graph)
        return graph, first

    monkeypatch.setattr(OnlineVio, "_new_graph", failing)
    return made


def test_a_fused_restart_after_a_known_start_aligns_a_moving_one(monkeypatch):
    """Fused, a known start on the 8-s drive, the graph failing on its 10th frame: 'auto' finds the drive moving
    and aligns the next 2 s (the window here), in world 1, on the truth after a 4-DoF alignment."""
    from hybrid_vio.metrics import four_dof_alignment
    from hybrid_vio.online import KnownStart
    made = _failing_graph(monkeypatch, 10)
    s = drive()
    t0 = s.t_frames[0]
    known = KnownStart(s.scenario.pose(t0).matrix(), s.scenario.velocity_n(t0), np.array([0.0, 0.0, -G]), None, t0)
    seen = []
    vio = OnlineVio(None, T_cam_imu=np.linalg.inv(T_BODY_CAM), graph_config=_moving_windows(2.0, 1.0, 4.0),
                    init=known, mode="fused", on_estimate=seen.append, restart_on_divergence=True)
    stream(s, vio)
    assert vio.restarts == 1 and vio.init_used == "moving" and len(made) == 2
    second = [e for e in seen if e.world == 1]
    p_est = np.array([e.T_world_cam[:3, 3] for e in second])
    p_true = np.array([s.T_world_cam(e.t_s)[:3, 3] for e in second])
    R, t = four_dof_alignment(p_est, p_true, [0, 0, 1], [0, 0, 1])
    assert len(second) == len(s.t_frames) - 11  # frames 0-9 in world 0, frame 10 diverged
    assert np.abs(p_est @ R.T + t - p_true).max() < 1e-3


def test_a_divergence_at_the_streams_end_with_restarts_only_warns(caplog):
    """As in the test below, the last window's smoothed estimates run away at finalize(); with
    restart_on_divergence it logs that and returns the smoothed estimates handed over before: no restart (no
    frame is left to start from), no new world counted."""
    import dataclasses
    s = drive()
    vio = OnlineVio(None, T_cam_imu=np.linalg.inv(T_BODY_CAM), graph_config=EstimatorConfig(), init="moving",
                    mode="fused", smoothed=True, restart_on_divergence=True)
    fed, var = 0, np.array([1e-4] * 3 + [1e-6] * 3)
    for k, t in enumerate(s.t_frames):
        upto = int(np.searchsorted(s.t_imu, t)) + 1
        vio.push_imu(s.t_imu[fed:upto], s.acc[fed:upto], s.gyr[fed:upto])
        fed = upto
        vio.push_frame(t, (matrix_to_pose6(s.rel(s.t_frames[k - 1], t)), var) if k else None)
    vio.estimator.config = dataclasses.replace(vio.estimator.config, max_accel_bias_m_s2=1e-12)
    with caplog.at_level(logging.WARNING, logger="hybrid_vio.online"):
        out = vio.finalize()
    assert vio.diverged_at_end.startswith("the graph diverged after a moving start, ")
    assert vio.diverged_at_end.endswith("(at the stream's end)") and vio.diverged_at_end in caplog.text
    assert "starting again" not in caplog.text
    assert vio.restarts == 0 and out and all(e.world == 0 for e in out) and len(out) < len(s.t_frames)


def test_a_restart_after_a_known_start_makes_its_own_start(monkeypatch, caplog):
    """IMU only, still IMU, a known start at a pose 5 m away; the graph fails on its 10th frame (as a runaway one
    does): the known pose is of the past, so the restart waits for a still start ('auto'), whose world has the first
    camera at the origin and gravity along -z (the IMU's tilt found again), and whose estimates carry world 1."""
    from hybrid_vio.online import KnownStart
    made = _failing_graph(monkeypatch, 10)
    rng = np.random.default_rng(4)
    t, acc, gyr = _still_imu(5.0, rng)
    T0 = TILTED.matrix() @ np.array([[1.0, 0, 0, 5.0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]])
    known = KnownStart(T0, np.zeros(3), np.array([0.0, 0.0, -G]), np.array([0, 0, 0, 0.01, -0.02, 0.005]), 0.002,
                       how="test start")
    seen = []
    vio = OnlineVio(None, T_cam_imu=np.linalg.inv(T_BODY_CAM), graph_config=EstimatorConfig(), init=known,
                    mode="imu", on_estimate=seen.append, restart_on_divergence=True)
    fed = 0
    with caplog.at_level(logging.WARNING, logger="hybrid_vio.online"):
        for tf in np.arange(0.0, 4.5, 0.1) + 0.002:
            upto = int(np.searchsorted(t, tf)) + 1
            vio.push_imu(t[fed:upto], acc[fed:upto], gyr[fed:upto])
            fed = upto
            vio.push_frame(tf)
    assert "the graph diverged after a known start" in caplog.text and "starting again, in world 1" in caplog.text
    assert vio.restarts == 1 and vio.init_used == "static" and len(made) == 2
    first_world, second_world = [e for e in seen if e.world == 0], [e for e in seen if e.world == 1]
    assert len(first_world) == 10 and np.linalg.norm(first_world[0].T_world_body[:3, 3] - T0[:3, 3]) < 1e-6
    w1 = second_world[0]
    np.testing.assert_allclose(w1.T_world_cam[:3, 3], 0.0, atol=1e-9)
    g_body = w1.T_world_body[:3, :3].T @ np.array([0.0, 0.0, -G])
    assert _angle(g_body, TILTED.rotation().unrotate(np.array([0.0, 0.0, -G]))) < 3e-3


def test_a_known_start_with_a_bias_the_graph_would_call_diverged_is_refused_at_once():
    from hybrid_vio.online import KnownStart
    s = drive()
    start = KnownStart(s.scenario.pose(s.t_frames[0]).matrix(), s.scenario.velocity_n(s.t_frames[0]),
                       np.array([0.0, 0.0, -G]), np.array([3.0, 0.0, 0.0, 0.0, 0.0, 0.0]), how="test start")
    with pytest.raises(HybridVioError, match=r"KnownStart.bias_acc_gyro is not a bias the graph takes: accelerometer "
                                             r"bias 3 m/s\^2, beyond max_accel_bias_m_s2 = 2\.5"):
        OnlineVio(None, T_cam_imu=np.linalg.inv(T_BODY_CAM), graph_config=EstimatorConfig(), init=start, mode="imu")


def test_a_start_the_graph_refuses_is_a_start_refused_and_names_no_start():
    """A still start whose gyro bias (0.02 rad/s on one axis) is beyond the graph's limit: StartRefused at that push
    (a HybridVioError; a restart's wait goes on past it), no start named, and the stream still open."""
    import dataclasses

    from hybrid_vio.errors import StartRefused
    t, acc, gyr = _still_imu(3.0, np.random.default_rng(3))
    cfg = dataclasses.replace(EstimatorConfig(), max_gyro_bias_rad_s=0.015)
    vio = OnlineVio(None, T_cam_imu=np.linalg.inv(T_BODY_CAM), graph_config=cfg, init="static", mode="imu")
    vio.push_imu(t, acc, gyr)
    with pytest.raises(StartRefused, match=r"the start at t=.* cannot be used: .*gyro bias .* beyond "
                                           r"max_gyro_bias_rad_s = 0\.015"):
        for tf in np.arange(0.0, 2.9, 0.1) + 0.002:
            vio.push_frame(tf)
    assert vio.init_used is None and vio.init_message == "" and not vio.initialized
    with pytest.raises(StartRefused, match="cannot be used"):  # tried again with the next frame
        vio.push_frame(tf + 0.1)


def test_a_provisional_graph_that_diverges_is_let_go_and_started_again(monkeypatch, caplog):
    """The first provisional graph fails on its 5th frame after the replay (as a runaway one does): the stream goes
    on, the provisional graph starts again once the run has grown by the minimum, and the start is untouched."""
    from graph.estimator import EstimatorDiverged
    new_graph = OnlineVio._new_graph
    made = []

    def failing_first(self, *args, provisional=False, **kwargs):
        graph, first = new_graph(self, *args, provisional=provisional, **kwargs)
        if provisional and not made:
            add_frame, calls = graph.add_frame, []

            def add(*a, **kw):
                calls.append(1)
                if len(calls) > 15 + 5:  # the replay of the run's 15 frames, then 5 live ones
                    raise EstimatorDiverged("the estimate ran away at frame 21 of the graph (by the test)")
                return add_frame(*a, **kw)
            graph.add_frame = add
        made.append(provisional)
        return graph, first

    monkeypatch.setattr(OnlineVio, "_new_graph", failing_first)
    s = drive()
    seen = []
    vio = OnlineVio(None, T_cam_imu=np.linalg.inv(T_BODY_CAM), graph_config=_moving_windows(6.0, 1.5, 8.0),
                    init="moving", mode="fused", history=True, provisional=True, on_estimate=seen.append)
    with caplog.at_level(logging.WARNING, logger="hybrid_vio.online"):
        stream(s, vio)
    assert "provisional estimates: the estimate ran away" in caplog.text and made == [True, True, False]
    times = [e.t_s for e in seen if not e.initialized]
    t = list(s.t_frames)
    # frames 0-20 from the first graph, which fails at frame 21 (2.1 s of run); the second is due at 2.1 + 1.5 s,
    # so frames 22-35 get none, and at frame 36 it replays the run from frame 0; then frames 37-59 live
    assert times == t[:21] + t[:60]
    assert [e.t_s for e in vio.history] == t


def test_the_streams_end_tries_a_refused_alignment_once_more_with_the_frames_since_the_last_try(monkeypatch):
    """Alignments of runs that end before 7.5 s are refused (tries every 1 s), the stream ends at 7.9 s: its end
    aligns the run once more, with the 0.9 s of frames since the last try, and starts there."""
    align = OnlineVio._align_run

    def refusing_early(self):
        if self._start_frames.last.t_s < 7.5:
            from graph.initialization import Alignment
            return Alignment(None, 12.0, None, 0.0, "refused by the test")
        return align(self)

    monkeypatch.setattr(OnlineVio, "_align_run", refusing_early)
    vio = OnlineVio(None, T_cam_imu=np.linalg.inv(T_BODY_CAM), graph_config=_moving_windows(2.0, 1.0, 4.0),
                    init="moving", mode="fused", history=True)
    stream(drive(), vio)
    assert vio.init_used == "moving" and vio.history[-1].t_s == drive().t_frames[-1]


def test_a_smoothed_estimate_that_runs_away_at_the_streams_end_ends_it_as_any_other():
    """The last window's smoothed estimates are checked as the online ones are: with the limit lowered below the
    graph's bias estimate just before the end (as if the smoothed one had run away), finalize raises GraphDiverged
    and hands nothing over; a second finalize returns what it had, and every push refuses."""
    import dataclasses
    from hybrid_vio.errors import GraphDiverged
    s = drive()
    smoothed = []
    vio = OnlineVio(None, T_cam_imu=np.linalg.inv(T_BODY_CAM), graph_config=EstimatorConfig(), init="moving",
                    mode="fused", smoothed=True, on_smoothed=smoothed.append)
    stream_without_end = [(k, t) for k, t in enumerate(s.t_frames)]
    fed = 0
    var = np.array([1e-4] * 3 + [1e-6] * 3)
    for k, t in stream_without_end:
        upto = int(np.searchsorted(s.t_imu, t)) + 1
        vio.push_imu(s.t_imu[fed:upto], s.acc[fed:upto], s.gyr[fed:upto])
        fed = upto
        vio.push_frame(t, (matrix_to_pose6(s.rel(s.t_frames[k - 1], t)), var) if k else None)
    handed = len(smoothed)
    vio.estimator.config = dataclasses.replace(vio.estimator.config, max_accel_bias_m_s2=1e-12)
    with pytest.raises(GraphDiverged, match=r"accelerometer bias .* beyond max_accel_bias_m_s2 = 1e-12 \(at the "
                                            r"stream's end\)"):
        vio.finalize()
    assert len(smoothed) == handed and vio.finalize() == smoothed
    with pytest.raises(GraphDiverged):
        vio.push_frame(s.t_frames[-1] + 1.0)


class _CallbackFailed(Exception):
    pass


def test_a_callback_that_raises_during_the_starts_replay_loses_no_estimate():
    """on_estimate raises at the start's first estimate: the push that started the graph raises it once its
    replay is done, every replayed frame still reaches the callback and history, and the stream goes on as
    without the failure."""
    s = drive()

    def run(fail_once: bool):
        seen, failed = [], []

        def callback(est):
            seen.append(est.t_s)
            if fail_once and not failed:
                failed.append(est.t_s)
                raise _CallbackFailed("the caller's own error")
        vio = OnlineVio(None, T_cam_imu=np.linalg.inv(T_BODY_CAM), graph_config=EstimatorConfig(), init="moving",
                        mode="fused", history=True, on_estimate=callback)
        var = np.array([1e-4] * 3 + [1e-6] * 3)
        fed, raised_at = 0, []
        for k, t in enumerate(s.t_frames):
            upto = int(np.searchsorted(s.t_imu, t)) + 1
            vio.push_imu(s.t_imu[fed:upto], s.acc[fed:upto], s.gyr[fed:upto])
            fed = upto
            try:
                vio.push_frame(t, (matrix_to_pose6(s.rel(s.t_frames[k - 1], t)), var) if k else None)
            except _CallbackFailed:
                raised_at.append(k)
                assert vio.latest is not None and vio.latest.t_s == t  # the push's own estimate, made
        vio.finalize()
        return vio, seen, raised_at
    clean, seen_clean, _ = run(False)
    failing, seen_failing, raised_at = run(True)
    assert len(raised_at) == 1 and clean.history[0].t_s == s.t_frames[0]
    assert len(clean.history) > raised_at[0] + 1  # the start replayed frames before the push that made it
    assert seen_failing == seen_clean == [e.t_s for e in clean.history]
    np.testing.assert_array_equal(np.stack([e.T_world_body for e in failing.history]),
                                  np.stack([e.T_world_body for e in clean.history]))


@pytest.mark.parametrize("kind", ["pose6", "relative_pose"])
def test_a_moving_start_leaves_out_the_pair_that_starts_at_a_dropped_wrong_stamp(kind):
    """Frame 5 comes stamped 1000 s late and is outvoted; frame 6's pair (5 -> 6, given with it: as (pose6, var),
    which pairs with the frame pushed before, or as a RelativePose from frame 5's stamp) must not be taken for
    4 -> 6 by the alignment: the start is that of the stream without frame 5, frame 6 without a pair."""
    from graph.estimator import RelativePose
    s = drive()
    var = np.array([1e-4] * 3 + [1e-6] * 3)
    cov = np.diag([1e-6] * 3 + [1e-4] * 3)  # GTSAM's order: rotation, translation

    def pair(t_prev_true: float, t_prev_stamp: float, t: float):
        rel = s.rel(t_prev_true, t)
        return (matrix_to_pose6(rel), var) if kind == "pose6" else RelativePose(t_prev_stamp, rel, cov)

    def run(glitch: bool):
        vio = OnlineVio(None, T_cam_imu=np.linalg.inv(T_BODY_CAM), graph_config=EstimatorConfig(), init="moving",
                        mode="fused", history=True)
        fed, tf = 0, s.t_frames
        for k, t in enumerate(tf):
            upto = int(np.searchsorted(s.t_imu, t)) + 1
            vio.push_imu(s.t_imu[fed:upto], s.acc[fed:upto], s.gyr[fed:upto])
            fed = upto
            if k == 5:
                if glitch:
                    vio.push_frame(t + 1000.0, pair(tf[4], tf[4], t))
                continue
            if k == 0 or (k == 6 and not glitch):
                vio.push_frame(t)
            else:
                vio.push_frame(t, pair(tf[k - 1], tf[k - 1] + (1000.0 if k == 6 else 0.0), t))
        vio.finalize()
        return vio
    clean, glitched = run(False), run(True)
    assert glitched.counts["frames_dropped_out_of_order"] == 1 and glitched.init_message == clean.init_message
    np.testing.assert_allclose(np.stack([e.T_world_body for e in glitched.history]),
                               np.stack([e.T_world_body for e in clean.history]), atol=1e-9)
