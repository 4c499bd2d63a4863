"""graph.estimator on exact synthetic motion (gtsam.ConstantTwistScenario / ScenarioRunner): noise-free
reproduction of the truth, the chi-square gate, IMU gaps, IMU-only stretches, static initialisation and recovery
from gtsam exceptions. Truth comes from gtsam's scenario, never from the estimator."""
from __future__ import annotations

import dataclasses

import gtsam
import numpy as np
import pytest
from gtsam.symbol_shorthand import X
from scipy.stats import chi2

from graph.config import EstimatorConfig, ImuNoiseConfig
from graph.estimator import CorrelatedOffset, RelativePose, SlidingWindowEstimator
from graph.imu import ImuBuffer, dead_reckon

G = 9.81
GRAVITY = np.array([0.0, 0.0, -G])
IMU_RATE_HZ = 200.0
FRAME_DT_S = 0.1
# camera in body: camera z forward along body x, x right along -body y (a car's camera), with a lever arm
T_BODY_CAM = gtsam.Pose3(gtsam.Rot3(np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]]))
                         .compose(gtsam.Rot3.RzRyRx(0.02, -0.01, 0.03)), np.array([0.3, -0.1, 0.2])).matrix()
SIG_ROT = 0.002
SIG_TRANS = 0.03


class Motion:
    """A constant-twist drive (turning, climbing slightly) with exact IMU and camera poses from gtsam."""

    def __init__(self, duration_s=12.0, w_body=(0.02, -0.01, 0.25), v_body=(6.0, 0.0, 0.1)):
        self.scenario = gtsam.ConstantTwistScenario(np.array(w_body, float), np.array(v_body, float))
        params = gtsam.PreintegrationCombinedParams.MakeSharedU(G)
        self.runner = gtsam.ScenarioRunner(self.scenario, params, 1.0 / IMU_RATE_HZ, gtsam.imuBias.ConstantBias())
        self.t_imu = np.arange(0.0, duration_s + 0.05, 1.0 / IMU_RATE_HZ)
        self.acc = np.array([self.runner.actualSpecificForce(t) for t in self.t_imu])
        self.gyr = np.array([self.scenario.omega_b(t) for t in self.t_imu])
        # frames off the IMU grid, so that interpolation between samples is exercised
        self.t_frames = np.concatenate([[0.0], np.arange(1, int(duration_s / FRAME_DT_S)) * FRAME_DT_S + 0.0013])

    def T_world_body(self, t):
        return self.scenario.pose(float(t)).matrix()

    def T_world_cam(self, t):
        return self.T_world_body(t) @ T_BODY_CAM

    def rel_cam(self, ti, tj):
        return np.linalg.inv(self.T_world_cam(ti)) @ self.T_world_cam(tj)


def make_estimator(config=None):
    return SlidingWindowEstimator(config or EstimatorConfig(), T_BODY_CAM, GRAVITY, history=True)


def run(motion: Motion, est: SlidingWindowEstimator, *, acc=None, gyr=None, t_imu=None, measure=None,
        noise_rng=None, outlier_frames=(), cov=None):
    """Feed IMU and one measurement per frame (from the previous frame) through `est`; returns online estimates.

    measure(k) -> bool decides which frames get a measurement; outlier_frames get a grossly wrong one."""
    acc = motion.acc if acc is None else acc
    gyr = motion.gyr if gyr is None else gyr
    t_imu = motion.t_imu if t_imu is None else t_imu
    est.add_imu(t_imu, acc, gyr)
    t = motion.t_frames
    scen = motion.scenario
    est.initialize(t[0], motion.T_world_body(t[0]), scen.velocity_n(t[0]))
    cov = np.diag([SIG_ROT ** 2] * 3 + [SIG_TRANS ** 2] * 3) if cov is None else cov
    for k in range(1, len(t)):
        meas = []
        if measure is None or measure(k):
            T = motion.rel_cam(t[k - 1], t[k])
            if noise_rng is not None:
                xi = np.concatenate([noise_rng.normal(0, SIG_ROT, 3), noise_rng.normal(0, SIG_TRANS, 3)])
                T = T @ gtsam.Pose3.Expmap(xi).matrix()
            if k in outlier_frames:
                T = T @ gtsam.Pose3.Expmap(np.array([0.05, -0.08, 0.1, 0.6, -0.4, 0.5])).matrix()
            meas.append(RelativePose(t[k - 1], T, cov))
        est.add_frame(t[k], meas)
    return est.online


def position_errors(motion, estimates):
    return np.array([np.linalg.norm(e.T_world_body[:3, 3] - motion.T_world_body(e.t_s)[:3, 3]) for e in estimates])


def rotation_errors(motion, estimates):
    return np.array([np.linalg.norm(gtsam.Rot3.Logmap(gtsam.Rot3(motion.T_world_body(e.t_s)[:3, :3]).between(
        gtsam.Rot3(e.T_world_body[:3, :3])))) for e in estimates])


def relative_errors(motion, estimates, step=10):
    """RMS translation error (m) of the relative poses over `step` frames, truth from the scenario."""
    errs = []
    for a, b in zip(estimates[:-step], estimates[step:]):
        est_rel = np.linalg.inv(a.T_world_body) @ b.T_world_body
        true_rel = np.linalg.inv(motion.T_world_body(a.t_s)) @ motion.T_world_body(b.t_s)
        errs.append(np.linalg.norm(est_rel[:3, 3] - true_rel[:3, 3]))
    return float(np.sqrt(np.mean(np.square(errs))))


def noisy_imu(motion, rng, noise: ImuNoiseConfig):
    sd_a = noise.accel_noise_density * np.sqrt(IMU_RATE_HZ)
    sd_g = noise.gyro_noise_density * np.sqrt(IMU_RATE_HZ)
    return motion.acc + rng.normal(0, sd_a, motion.acc.shape), motion.gyr + rng.normal(0, sd_g, motion.gyr.shape)


# ---------------------------------------------------------------- exact motion
def test_dead_reckoning_noise_free_follows_the_scenario():
    """The preintegration (midpoint rule over interpolated samples) alone: 1 mm after 5 s at 6 m/s."""
    m = Motion(duration_s=6.0)
    buf = ImuBuffer()
    buf.add(m.t_imu, m.acc, m.gyr)
    t = m.t_frames[:51]
    poses, vels = dead_reckon(ImuNoiseConfig(), GRAVITY, buf, t, m.T_world_body(0), m.scenario.velocity_n(0))
    err = [np.linalg.norm(poses[k, :3, 3] - m.T_world_body(t[k])[:3, 3]) for k in range(len(t))]
    assert max(err) < 1e-3
    np.testing.assert_allclose(vels[-1], m.scenario.velocity_n(t[-1]), atol=1e-3)


def test_noise_free_imu_and_measurements_reproduce_truth_to_1mm():
    m = Motion()
    est = make_estimator()
    online = run(m, est, cov=np.diag([1e-8] * 3 + [1e-6] * 3))
    smoothed = est.finalize()
    assert len(online) == len(m.t_frames) and len(smoothed) == len(m.t_frames)
    assert position_errors(m, online).max() < 1e-3
    assert position_errors(m, smoothed).max() < 1e-3
    assert rotation_errors(m, online).max() < 1e-5
    for e in online[1:]:
        np.testing.assert_allclose(e.v_world_m_s, m.scenario.velocity_n(e.t_s), atol=1e-3)
    assert est.stats.gated == 0 and est.stats.accepted == len(m.t_frames) - 1
    assert est.stats.rebuilds == 0
    # the window really is 3 s: frames older than that were read out as they left it, before the end
    assert est.config.lag_s == 3.0


def test_online_covariance_is_consistent_with_the_errors():
    """Noisy IMU and measurements with the stated noise: normalised squared pose errors average about 6 (chi2_6)."""
    rng = np.random.default_rng(11)
    cfg = EstimatorConfig()
    m = Motion(duration_s=20.0)
    acc, gyr = noisy_imu(m, rng, cfg.imu)
    est = make_estimator(cfg)
    online = run(m, est, acc=acc, gyr=gyr, noise_rng=rng)
    nees = []
    for e in online[40:]:
        xi = gtsam.Pose3.Logmap(gtsam.Pose3(m.T_world_body(e.t_s)).between(gtsam.Pose3(e.T_world_body)))
        nees.append(xi @ np.linalg.solve(e.cov_pose, xi))
    # the errors of consecutive frames are correlated, so the mean converges slowly: a wide but telling band
    assert 2.0 < np.mean(nees) < 15.0


# ---------------------------------------------------------------- gate
@pytest.mark.slow  # about 1.9 s
def test_gate_rejects_outliers_and_accepts_inliers():
    rng = np.random.default_rng(12)
    cfg = EstimatorConfig()
    m = Motion(duration_s=20.0)
    acc, gyr = noisy_imu(m, rng, cfg.imu)
    outliers = set(range(15, 190, 12))
    est = make_estimator(cfg)
    online = run(m, est, acc=acc, gyr=gyr, noise_rng=rng, outlier_frames=outliers)
    log = est.stats.gate_log
    rejected = {j for (_, j, _, ok) in log if not ok}
    assert outliers <= rejected, f"outliers accepted: {sorted(outliers - rejected)}"
    inlier_d2 = np.array([d2 for (_, j, d2, _) in log if j not in outliers])
    false_rejections = len(rejected - outliers)
    # p = 0.999: about 0.2 of ~180 inliers expected; allow 2
    assert false_rejections <= 2
    assert est.stats.gated == len(rejected) and est.stats.accepted == len(log) - len(rejected)
    # the gate's covariance is right in scale: the inlier innovations follow chi2 with 6 dof
    assert np.median(inlier_d2) == pytest.approx(chi2.median(6), rel=0.35)
    assert len(online) == len(m.t_frames)
    assert est.gate_threshold == pytest.approx(chi2.ppf(0.999, 6))

    def rerun(config, outlier_frames):
        rng = np.random.default_rng(12)
        acc, gyr = noisy_imu(m, rng, cfg.imu)  # the same IMU and measurement noise as above
        other = make_estimator(config)
        return other, run(m, other, acc=acc, gyr=gyr, noise_rng=rng, outlier_frames=outlier_frames)

    # without outliers at all: the gated run is as good (its outlier frames are IMU-only states)
    _, online_clean = rerun(cfg, ())
    err_gated = relative_errors(m, online)
    assert err_gated < 1.3 * relative_errors(m, online_clean)
    # without the gate the outliers go in and damage the trajectory
    ungated, online_ungated = rerun(dataclasses.replace(cfg, gate_enabled=False), outliers)
    assert ungated.stats.gated == 0
    assert relative_errors(m, online_ungated) > 3 * err_gated


# ---------------------------------------------------------------- gaps and IMU-only frames
def test_imu_gap_is_bridged_with_inflated_noise():
    m = Motion()
    gap = (m.t_imu > 5.02) & (m.t_imu < 5.53)  # 0.5 s without IMU samples
    keep = ~gap
    cfg = EstimatorConfig()
    est = make_estimator(cfg)
    online = run(m, est, acc=m.acc[keep], gyr=m.gyr[keep], t_imu=m.t_imu[keep])
    ref = make_estimator(cfg)
    online_ref = run(m, ref)
    gap_frames = [k for k, t in enumerate(m.t_frames) if 5.0 < t < 5.6]
    assert est.stats.imu_gap_intervals == len(gap_frames) and ref.stats.imu_gap_intervals == 0
    assert len(online) == len(m.t_frames)
    # the measurements carry the state through; the IMU factors over the gap are weaker
    assert position_errors(m, online).max() < 0.05
    k = gap_frames[-1]
    assert np.trace(online[k].cov_pose) > np.trace(online_ref[k].cov_pose)
    # after the gap the estimator is back to its normal accuracy
    assert position_errors(m, online[k + 20:]).max() < 0.05


def test_imu_marked_invalid_is_treated_as_a_gap():
    m = Motion(duration_s=3.0)
    runs = []
    for valid_at_10 in (True, False):
        est = make_estimator()
        est.add_imu(m.t_imu, m.acc, m.gyr)
        est.initialize(0.0, m.T_world_body(0.0), m.scenario.velocity_n(0.0))
        for k in range(1, 12):
            est.add_frame(m.t_frames[k], imu_valid=valid_at_10 or k != 10)
        runs.append(est)
    assert runs[0].stats.imu_gap_intervals == 0 and runs[1].stats.imu_gap_intervals == 1
    # without measurements the orientation variance of frame 10 is the sum of the intervals' gyro noise: the
    # invalid interval adds (inflation^2 - 1) sigma_g^2 dt per axis (closed form)
    cfg = runs[0].config
    dt = m.t_frames[10] - m.t_frames[9]
    extra = (cfg.gap_noise_inflation ** 2 - 1) * cfg.imu.gyro_noise_density ** 2 * dt
    diff = np.diag(runs[1].online[10].cov_pose)[:3] - np.diag(runs[0].online[10].cov_pose)[:3]
    np.testing.assert_allclose(diff, extra, rtol=0.05)
    np.testing.assert_allclose(np.diag(runs[1].online[9].cov_pose), np.diag(runs[0].online[9].cov_pose), rtol=1e-6)


def test_frames_without_measurements_are_imu_only_states():
    rng = np.random.default_rng(13)
    cfg = EstimatorConfig()
    m = Motion(duration_s=15.0)
    acc, gyr = noisy_imu(m, rng, cfg.imu)
    stretch = range(50, 80)  # 3 s without any measurement
    est = make_estimator(cfg)
    online = run(m, est, acc=acc, gyr=gyr, noise_rng=rng, measure=lambda k: k not in stretch)
    assert len(online) == len(m.t_frames)
    sig = [np.sqrt(np.trace(online[k].cov_pose[3:, 3:])) for k in stretch]
    assert all(b > a for a, b in zip(sig, sig[1:])), "position uncertainty must grow without measurements"
    err = position_errors(m, [online[k] for k in stretch])
    assert np.all(err < 5 * np.array(sig))
    # measurements resume: the uncertainty shrinks again
    assert np.trace(online[100].cov_pose[3:, 3:]) < np.trace(online[79].cov_pose[3:, 3:])


def test_late_measurement_between_window_frames():
    m = Motion(duration_s=5.0)
    est = make_estimator()
    run(m, est, measure=lambda k: False)  # IMU only ...
    t = m.t_frames
    # ... then a two-frame measurement inside the window, and one from a frame that has left it
    assert est.add_relative_pose(t[-3], t[-1], m.rel_cam(t[-3], t[-1]), np.diag([1e-6] * 3 + [1e-4] * 3))
    assert not est.add_relative_pose(t[0], t[-1], m.rel_cam(t[0], t[-1]), np.eye(6) * 1e-4)
    assert est.stats.late == 1 and est.stats.accepted == 1


def test_without_history_only_the_window_is_kept_and_smoothed_estimates_are_handed_over():
    """Memory-bounded mode: the estimator holds the window's frames only, keeps no per-update statistics, and
    hands each frame's smoothed estimate to on_smoothed once, equal to what the history keeps."""
    m = Motion(duration_s=10.0)
    with_history = make_estimator()
    run(m, with_history)
    kept = with_history.finalize()
    handed = []
    bounded = SlidingWindowEstimator(EstimatorConfig(), T_BODY_CAM, GRAVITY, on_smoothed=handed.append)
    bounded.add_imu(m.t_imu, m.acc, m.gyr)
    t = m.t_frames
    bounded.initialize(t[0], m.T_world_body(t[0]), m.scenario.velocity_n(t[0]))
    cov = np.diag([SIG_ROT ** 2] * 3 + [SIG_TRANS ** 2] * 3)
    for k in range(1, len(t)):
        bounded.add_frame(t[k], [RelativePose(t[k - 1], m.rel_cam(t[k - 1], t[k]), cov)])
        assert len(bounded._estimates) == len(bounded._frame_t) <= len(bounded._live) + 1 <= 37
        np.testing.assert_array_equal(bounded.latest.T_world_body, with_history.online[k].T_world_body)
    assert bounded.finalize() is None
    assert [e.index for e in handed] == list(range(len(t)))
    # smoothed_covariance 'none' (the default): nobody asked for a smoothed covariance, none was computed
    assert all(e.cov_pose is None and e.cov_vel is None for e in handed)
    assert all(len(v) == 0 for v in bounded.stats.split_s.values()) and bounded.stats.last_split_s["gtsam_update"] > 0
    for a, b in zip(handed, kept):
        np.testing.assert_array_equal(a.T_world_body, b.T_world_body)
    assert bounded.stats.latency_s == [] and bounded.stats.gate_log == [] and bounded.stats.updates == len(t) - 1
    assert all(len(v) == 0 for v in bounded.stats.split_s.values())
    assert len(with_history.stats.latency_s) == len(t) - 1
    with pytest.raises(ValueError):
        bounded.smoothed()


# ---------------------------------------------------------------- static initialisation
def test_static_initialisation_finds_tilt_and_gyro_bias():
    rng = np.random.default_rng(14)
    R_true = gtsam.Rot3.RzRyRx(0.1, -0.2, 1.0)  # tilted, yawed
    bias_gyro = np.array([0.01, -0.02, 0.005])
    n = 400
    t = np.arange(n) / IMU_RATE_HZ
    f_body = R_true.unrotate(-GRAVITY)
    acc = f_body + rng.normal(0, 0.02, (n, 3))
    gyr = bias_gyro + rng.normal(0, 0.002, (n, 3))
    est = make_estimator()
    e0 = est.initialize_static(t, acc, gyr)
    assert e0.t_s == t[-1]
    # tilt: the estimated body sees gravity where the true body does (yaw is free)
    g_body_est = e0.T_world_body[:3, :3].T @ GRAVITY
    g_body_true = R_true.unrotate(GRAVITY)
    angle = np.arccos(np.clip(g_body_est @ g_body_true / G ** 2, -1, 1))
    assert angle < 3e-3
    np.testing.assert_allclose(e0.bias_acc_gyro[3:], bias_gyro, atol=5 * 0.002 / np.sqrt(n))
    np.testing.assert_allclose(e0.v_world_m_s, 0.0)
    # then the body keeps still: the estimate stays put
    t2 = t[-1] + np.arange(1, 201) / IMU_RATE_HZ
    est.add_imu(t2, f_body + rng.normal(0, 0.02, (200, 3)), bias_gyro + rng.normal(0, 0.002, (200, 3)))
    for k in range(1, 10):
        e = est.add_frame(t[-1] + 0.1 * k, [RelativePose(t[-1] + 0.1 * (k - 1), np.eye(4),
                                                          np.diag([1e-6] * 3 + [1e-4] * 3))])
    assert np.linalg.norm(e.T_world_body[:3, 3]) < 0.01


# ---------------------------------------------------------------- gtsam exceptions
class _BogusFactor:
    """Fault injection: on chosen updates add a factor on a key that does not exist, so gtsam itself throws."""

    def __init__(self, fail_on_calls):
        self.calls = 0
        self.fail_on = set(fail_on_calls)
        self.raised = 0

    def __call__(self, graph):
        self.calls += 1
        if self.calls in self.fail_on:
            graph.add(gtsam.BetweenFactorPose3(X(10 ** 6), X(10 ** 6 + 1), gtsam.Pose3(),
                                               gtsam.noiseModel.Isotropic.Sigma(6, 1.0)))
            self.raised += 1


def test_gtsam_exception_rebuilds_and_continues():
    m = Motion()
    est = make_estimator()
    hook = _BogusFactor({40, 80})
    est._fault_hook = hook
    online = run(m, est, cov=np.diag([1e-8] * 3 + [1e-6] * 3))
    smoothed = est.finalize()
    assert hook.raised == 2
    assert est.stats.rebuilds == 2
    assert len(online) == len(m.t_frames) and len(smoothed) == len(m.t_frames)
    assert [e.index for e in smoothed] == list(range(len(m.t_frames)))
    # the retry after a rebuild keeps the frame's measurement: the trajectory stays exact
    assert position_errors(m, online).max() < 2e-3
    assert all(e.source == "smoother" for e in online)


def test_gtsam_failing_repeatedly_falls_back_to_imu_prediction():
    m = Motion()
    est = make_estimator()
    hook = _BogusFactor({40, 41, 42})  # the update and both retries of one frame fail
    est._fault_hook = hook
    online = run(m, est, cov=np.diag([1e-8] * 3 + [1e-6] * 3))
    assert est.stats.imu_prediction_frames == 1
    assert sum(e.source == "imu_prediction" for e in online) == 1
    assert len(online) == len(m.t_frames)
    # noise-free IMU: the prediction is still right, and the run goes on from it
    assert position_errors(m, online).max() < 5e-3
    assert len(est.finalize()) == len(m.t_frames)


def test_late_measurement_dropped_by_a_gtsam_failure_is_reported_as_not_added():
    m = Motion(duration_s=5.0)
    est = make_estimator()
    run(m, est, measure=lambda k: False)
    t = m.t_frames
    est._fault_hook = _BogusFactor({1})  # the next smoother update (the measurement's) throws
    rebuilds = est.stats.rebuilds
    assert not est.add_relative_pose(t[-3], t[-1], m.rel_cam(t[-3], t[-1]), np.diag([1e-6] * 3 + [1e-4] * 3))
    assert est._fault_hook.raised == 1
    assert est.stats.dropped_on_rebuild == 1 and est.stats.rebuilds == rebuilds + 1


# ---------------------------------------------------------------- input validation
def test_bad_input_is_refused():
    est = make_estimator()
    with pytest.raises(ValueError):
        est.add_frame(0.1)  # not initialised
    est.add_imu(np.arange(0, 1, 0.005), np.tile([0, 0, G], (200, 1)), np.zeros((200, 3)))
    with pytest.raises(ValueError):
        est.add_imu([0.5], [[0, 0, G]], [[0, 0, 0]])  # time goes back
    est.initialize(0.0, np.eye(4), np.zeros(3))
    with pytest.raises(ValueError):
        est.add_frame(0.0)
    with pytest.raises(ValueError):
        est.add_frame(0.1, [RelativePose(0.0, np.eye(4), -np.eye(6))])
    with pytest.raises(ValueError):
        SlidingWindowEstimator(EstimatorConfig(), np.eye(4), np.array([0.0, 0.0, -1.0]))


# ---------------------------------------------------------------- correlated measurement errors (offset state)
def _offset(bias_cov: np.ndarray, rho: float = 0.999) -> CorrelatedOffset:
    """An offset with diagonal stationary covariance bias_cov (6, 6) [rot, trans], rho per frame interval."""
    return CorrelatedOffset(np.sqrt(bias_cov), np.full(6, rho), FRAME_DT_S)


def _offset_run(correlated: bool, offset_cam: np.ndarray, duration_s: float = 12.0, failing_updates=()):
    """Exact IMU; every measurement = truth * Exp(offset_cam) (a constant offset, camera frame, [rot, trans]).
    Correlated: white 1 cm / 0.1 mrad plus an offset state (5 cm / 1 mrad stationary, rho 0.999); else the same
    total covariance on independent factors. failing_updates: smoother updates that gtsam fails (a rebuild)."""
    m = Motion(duration_s=duration_s)
    est = make_estimator()
    est._fault_hook = _BogusFactor(failing_updates)
    est.add_imu(m.t_imu, m.acc, m.gyr)
    t = m.t_frames
    est.initialize(t[0], m.T_world_body(t[0]), m.scenario.velocity_n(t[0]))
    white = np.diag([1e-4 ** 2] * 3 + [0.01 ** 2] * 3)
    bias = np.diag([1e-3 ** 2] * 3 + [0.05 ** 2] * 3)
    for k in range(1, len(t)):
        T = m.rel_cam(t[k - 1], t[k]) @ gtsam.Pose3.Expmap(offset_cam).matrix()
        meas = RelativePose(t[k - 1], T, white, offset=_offset(bias)) if correlated \
            else RelativePose(t[k - 1], T, white + bias)
        est.add_frame(t[k], [meas])
    return m, est


def test_correlated_measurements_estimate_their_offset_and_leave_the_trajectory_alone():
    """A source that reads 4 cm per frame too far forward (camera z) and 0.5 mrad of extra pitch: the offset state
    takes it up (its estimate comes within 15% of the true offset: the IMU's noise model lets the velocity absorb
    the rest), so the trajectory stays near the exact IMU's, while independent factors with the same per-frame
    covariance pull the trajectory along (3 m after 12 s)."""
    offset = np.array([5e-4, 0.0, 0.0, 0.0, 0.0, 0.04])
    m, est = _offset_run(True, offset)
    m_ref, ref = _offset_run(False, offset)
    found = est.online[-1].measurement_offset
    np.testing.assert_allclose(found[5], 0.04, rtol=0.15)
    np.testing.assert_allclose(found[0], 5e-4, rtol=0.2)
    assert np.all(np.abs(found[[1, 2, 3, 4]]) < 0.2 * np.abs(offset).max())
    assert position_errors(m, est.online).max() < 0.15 * position_errors(m_ref, ref.online).max()
    assert est.stats.accepted == len(m.t_frames) - 1 and est.stats.rebuilds == 0
    assert ref.online[-1].measurement_offset is None


def test_a_rebuild_keeps_what_the_offset_state_learnt():
    """gtsam fails the update of frame 60 (its correlated measurement is dropped, the window rebuilt): the next
    offset starts from the last one's estimate, so the offset and the trajectory carry on as without the failure
    (starting it from zero again, as before, took the largest position error later from 0.23 m to 0.38 m)."""
    offset = np.array([5e-4, 0.0, 0.0, 0.0, 0.0, 0.04])
    m, clean = _offset_run(True, offset)
    _, failed = _offset_run(True, offset, failing_updates={60})
    assert failed.stats.rebuilds == 1 and failed.online[60].measurement_offset is None
    before, after = failed.online[59].measurement_offset[5], failed.online[61].measurement_offset[5]
    assert abs(after - before) < 0.01 * before
    assert position_errors(m, failed.online)[60:].max() < 1.05 * position_errors(m, clean.online)[60:].max()


def test_correlated_chain_bridges_frames_without_measurement():
    """A frame without a measurement (dropped, gated) does not end the offset's chain: the next offset is tied to
    the last one over the frames in between (rho^2 over two frames), so the estimated offset carries on across
    the gap instead of starting again from its prior; and noise-free measurements still reproduce the truth."""
    m = Motion(duration_s=8.0)
    offset = np.array([0.0, 0.0, 0.0, 0.0, 0.0, 0.04])
    white = np.diag([1e-4 ** 2] * 3 + [0.01 ** 2] * 3)
    bias = np.diag([1e-3 ** 2] * 3 + [0.05 ** 2] * 3)
    t = m.t_frames
    found = {}
    for kind, T_offset in (("exact", np.eye(4)), ("offset", gtsam.Pose3.Expmap(offset).matrix())):
        est = make_estimator()
        est.add_imu(m.t_imu, m.acc, m.gyr)
        est.initialize(t[0], m.T_world_body(t[0]), m.scenario.velocity_n(t[0]))
        for k in range(1, len(t)):
            meas = [] if k % 7 == 0 else [RelativePose(t[k - 1], m.rel_cam(t[k - 1], t[k]) @ T_offset, white,
                                                       offset=_offset(bias))]
            e = est.add_frame(t[k], meas)
            assert (e.measurement_offset is None) == (k % 7 == 0)
            if e.measurement_offset is not None:
                found[(kind, k)] = e.measurement_offset[5]
        if kind == "exact":
            assert position_errors(m, est.online).max() < 2e-3
    for k in range(14, len(t), 7):  # the frames right after a gap: their offset follows on from the one before
        assert abs(found[("offset", k + 1)] - found[("offset", k - 1)]) < 0.05 * found[("offset", k - 1)]


def _kalman_offsets(t_s, b, W, r, rho, rho_dt_s, restart=()):
    """The Kalman filter of n_k = a n_j + u (a = rho^(dt / rho_dt_s), var u = 1 - a^2, n stationary N(0, 1)) under
    r_k = b_k n_k + w_k (var W_k), independently per component: the filtered offsets b_k n_k|k, (K, 6). At the
    measurements `restart` the prediction keeps its mean but takes the stationary variance 1 (a rebuild's prior)."""
    m, P, out = np.zeros(6), np.ones(6), []
    for k in range(len(t_s)):
        if k > 0:
            a = rho ** ((t_s[k] - t_s[k - 1]) / rho_dt_s)
            m, P = a * m, (np.ones(6) if k in restart else a * a * P + 1.0 - a * a)
        gain = P * b[k] / (b[k] ** 2 * P + W[k])
        m, P = m + gain * (r[k] - b[k] * m), (1.0 - gain * b[k]) * P
        out.append(b[k] * m)
    return np.array(out)


def test_the_online_offset_is_the_kalman_filter_of_its_process_in_units_of_its_sigma_and_per_second():
    """With the start, the IMU and its biases known to the graph almost exactly, each online offset estimate is the
    Kalman filter's (closed form, in numpy) of the measurements' AR(1) offset process: a pair with 100x the
    variance of the others carries the same unitless state at 10x the offset; rho holds per rho_dt_s (0.05 s here)
    of elapsed time, over frame intervals that are no multiple of it (camera stamps jittered by up to 10 ms), across
    camera frames that never came (0.2 s and 0.3 s between frames) and frames without a measurement; and after a
    rebuild (gtsam fails one update, its measurement is dropped) the next offset starts from the last estimate,
    decayed, with the stationary variance."""
    rng = np.random.default_rng(11)
    m = Motion(duration_s=8.0)
    tiny = ImuNoiseConfig(accel_noise_density=1e-6, gyro_noise_density=1e-7, accel_bias_random_walk=1e-8,
                          gyro_bias_random_walk=1e-9, integration_sigma=1e-8, accel_bias_prior_sigma_m_s2=1e-8,
                          gyro_bias_prior_sigma_rad_s=1e-9)
    est = make_estimator(dataclasses.replace(EstimatorConfig(), imu=tiny, gate_enabled=False))
    est.add_imu(m.t_imu, m.acc, m.gyr)
    frames = [k for k in range(len(m.t_frames)) if k % 10 not in (3, 6, 7)]  # 0.2 s and 0.3 s without a camera
    t = m.t_frames[frames] + np.concatenate([[0.0], rng.uniform(-0.01, 0.01, len(frames) - 1)])
    est.initialize(t[0], m.T_world_body(t[0]), m.scenario.velocity_n(t[0]), cov_pose=np.eye(6) * 1e-16,
                   cov_vel=np.eye(3) * 1e-16, cov_bias=np.eye(6) * 1e-18)
    failing = 31  # the smoother update of frame 31 (one update per frame, frame 0 has none)
    est._fault_hook = _BogusFactor({failing})
    rho_dt_s = 0.05
    rho = np.sqrt([0.9, 0.95, 0.8, 0.97, 0.9, 0.85])  # per 0.05 s
    base = np.array([1e-3, 2e-3, 1e-3, 0.02, 0.03, 0.05])
    with_meas = [k for k in range(1, len(t)) if k % 8 != 0]
    f = np.where(np.array(with_meas) == with_meas[20], 10.0, 1.0)[:, None]  # one pair with 100x the variance
    b, W = base * f, (0.5 * base * f) ** 2
    n, r = np.zeros(6), []
    for q, k in enumerate(with_meas):
        a = rho ** ((t[k] - t[with_meas[q - 1]]) / rho_dt_s) if q else np.zeros(6)
        n = a * n + np.sqrt(1.0 - a * a) * rng.normal(size=6)
        r.append(b[q] * n + np.sqrt(W[q]) * rng.normal(size=6))
    found = {}
    for k in range(1, len(t)):
        meas = []
        if k in with_meas:
            q = with_meas.index(k)
            T = m.rel_cam(t[k - 1], t[k]) @ gtsam.Pose3.Expmap(r[q]).matrix()
            meas = [RelativePose(t[k - 1], T, np.diag(W[q]), offset=CorrelatedOffset(np.diag(b[q]), rho, rho_dt_s))]
        e = est.add_frame(t[k], meas)
        if e.measurement_offset is not None:
            found[k] = e.measurement_offset
    assert est.stats.rebuilds == 1 and failing in with_meas and sorted(found) == [k for k in with_meas if k != failing]
    kept = [q for q, k in enumerate(with_meas) if k != failing]  # the filter never sees the dropped measurement
    expected = _kalman_offsets(t[[with_meas[q] for q in kept]], b[kept], W[kept], np.array(r)[kept], rho, rho_dt_s,
                               restart={kept.index(with_meas.index(failing) + 1)})
    np.testing.assert_allclose(np.array([found[k] for k in sorted(found)]), expected, atol=0.02 * base.min())


def test_relative_covariance_is_the_joint_marginal_of_the_two_poses():
    """Against gtsam's batch Marginals of the same window (an independent factorisation) and a Monte Carlo of the
    relative pose drawn from that joint marginal."""
    rng = np.random.default_rng(5)
    cfg = EstimatorConfig()
    m = Motion(duration_s=6.0)
    acc, gyr = noisy_imu(m, rng, cfg.imu)
    est = make_estimator(cfg)
    run(m, est, acc=acc, gyr=gyr, noise_rng=rng)
    t = m.t_frames
    ti, tj = t[-11], t[-1]
    T_ij, cov = est.relative_covariance(ti, tj)
    smoother = est._smoother
    i, j = est._frame_index(ti), est._frame_index(tj)
    values = smoother.calculateEstimate()
    joint = gtsam.Marginals(smoother.getFactors(), values).jointMarginalCovariance([X(i), X(j)]).fullMatrix()
    np.testing.assert_allclose(T_ij, values.atPose3(X(i)).between(values.atPose3(X(j))).matrix(), atol=1e-9)
    samples = rng.multivariate_normal(np.zeros(12), 0.5 * (joint + joint.T), 4000)
    Ti, Tj = values.atPose3(X(i)), values.atPose3(X(j))
    rel = gtsam.Pose3(T_ij)
    xs = np.array([gtsam.Pose3.Logmap(rel.between(Ti.compose(gtsam.Pose3.Expmap(s[:6])).between(
        Tj.compose(gtsam.Pose3.Expmap(s[6:]))))) for s in samples])
    mc = np.cov(xs.T)
    sd = np.sqrt(np.diag(cov))
    np.testing.assert_allclose(np.sqrt(np.diag(mc)), sd, rtol=0.08)
    np.testing.assert_allclose(mc / np.outer(sd, sd), cov / np.outer(sd, sd), atol=0.08)
    with pytest.raises(ValueError):
        est.relative_covariance(t[0], tj)  # frame 0 left the window long ago


def test_a_runaway_bias_estimate_ends_the_estimator():
    """Exact relative poses against an accelerometer 4 m/s^2 off (a wrong IMU, or a wrong config): the graph
    estimates the bias, and past max_accel_bias_m_s2 add_frame raises EstimatorDiverged, as every later call does;
    with the limit above 4 m/s^2 the same run goes through (no other state is judged)."""
    from graph.estimator import EstimatorDiverged
    m = Motion(duration_s=20.0)
    offset = np.array([4.0, 0.0, 0.0])
    with pytest.raises(EstimatorDiverged, match=r"frame \d+ .*: accelerometer bias [23]\.\d+ m/s\^2, beyond "
                                                r"max_accel_bias_m_s2 = 2\.5"):
        est = make_estimator()
        run(m, est, acc=m.acc + offset)
    assert all(np.linalg.norm(e.bias_acc_gyro[:3]) <= 2.5 for e in est.online)  # the runaway one was not returned
    for call in (lambda: est.add_frame(m.t_frames[-1] + 1.0),
                 lambda: est.add_relative_pose(m.t_frames[0], m.t_frames[1], np.eye(4), np.eye(6)),
                 est.finalize, lambda: est.window_estimate(m.t_frames[1])):
        with pytest.raises(EstimatorDiverged, match="ran away at frame"):
            call()
    lenient = make_estimator(dataclasses.replace(EstimatorConfig(), max_accel_bias_m_s2=6.0))
    online = run(m, lenient, acc=m.acc + offset)
    assert abs(np.linalg.norm(online[-1].bias_acc_gyro[:3]) - 4.0) < 0.5


def test_what_counts_as_runaway():
    """Non-finite means, covariances or measurement offsets, and either bias beyond its limit; a start whose bias is
    beyond them is refused as input (ValueError), not taken for a divergence one frame later."""
    from graph.estimator import FrameEstimate, _runaway
    cfg = EstimatorConfig()
    ok = FrameEstimate(3, 0.3, np.eye(4), np.zeros(3), np.array([2.4, 0, 0, 0, 0.99, 0]), np.eye(6), np.eye(3),
                       np.eye(6), measurement_offset=np.zeros(6))
    assert _runaway(ok, cfg) == ""
    for field, value in (("T_world_body", np.full((4, 4), np.nan)), ("cov_vel", np.full((3, 3), np.inf)),
                         ("measurement_offset", np.array([np.nan] * 6)), ("v_world_m_s", np.array([np.inf, 0, 0]))):
        assert _runaway(dataclasses.replace(ok, **{field: value}), cfg) == "it is not finite", field
    assert "gyro bias 1.2 rad/s, beyond max_gyro_bias_rad_s = 1" in _runaway(
        dataclasses.replace(ok, bias_acc_gyro=np.array([0, 0, 0, 0, 1.2, 0])), cfg)
    assert "accelerometer bias 2.6" in _runaway(dataclasses.replace(ok, bias_acc_gyro=np.array([0, 2.6, 0, 0, 0, 0])),
                                                cfg)
    assert _runaway(dataclasses.replace(ok, v_world_m_s=np.array([149.0, 0, 0])), cfg) == ""
    assert "speed 151 m/s, beyond max_speed_m_s = 150" in _runaway(
        dataclasses.replace(ok, v_world_m_s=np.array([0, 151.0, 0])), cfg)
    # just beyond: as many digits as it takes not to print the limit itself
    assert "speed 150.0001 m/s, beyond max_speed_m_s = 150" in _runaway(
        dataclasses.replace(ok, v_world_m_s=np.array([0, 150.0001, 0])), cfg)
    assert "gyro bias 1.00002 rad/s, beyond max_gyro_bias_rad_s = 1" in _runaway(
        dataclasses.replace(ok, bias_acc_gyro=np.array([0, 0, 0, 0, 1.00002, 0])), cfg)
    fine = dataclasses.replace(cfg, max_speed_m_s=13.4999999)  # a limit that :g would print as 13.5
    assert "speed 13.5 m/s, beyond max_speed_m_s = 13.4999999" in _runaway(
        dataclasses.replace(ok, v_world_m_s=np.array([13.49999995, 0, 0])), fine)
    est = make_estimator()
    with pytest.raises(ValueError, match="the start's bias_acc_gyro is not a bias the graph takes: gyro bias 1.5"):
        est.initialize(0.0, np.eye(4), np.zeros(3), np.array([0, 0, 0, 1.5, 0, 0]))
    with pytest.raises(ValueError, match="the start's v_world_m_s is not a velocity the graph takes: speed 200 m/s, "
                                         "beyond max_speed_m_s = 150"):
        est.initialize(0.0, np.eye(4), np.array([0, 200.0, 0]))
    assert not est.initialized


def test_a_graph_whose_speed_runs_away_ends_before_it_is_handed_over():
    """An accelerometer reading 60 m/s^2 along x for 3 s (a wrong scale, say) and no relative poses: the IMU-only
    graph's speed passes 150 m/s, and add_frame raises there; no estimate handed over is faster."""
    from graph.estimator import EstimatorDiverged
    m = Motion(duration_s=6.0)
    est = make_estimator()
    with pytest.raises(EstimatorDiverged, match=r"speed 1[5-9]\d m/s, beyond max_speed_m_s = 150"):
        run(m, est, acc=m.acc + np.array([60.0, 0.0, 0.0]), measure=lambda k: False)
    assert est.online and all(np.linalg.norm(e.v_world_m_s) <= 150.0 for e in est.online)


def test_a_late_measurement_that_makes_the_graph_run_away_raises_before_any_smoothed_estimate_goes_out():
    """A confidently wrong late measurement (0.9 s of motion 100 times too long, 0.1 mm sigma, gate off) makes the
    newest state run away (speed and bias): add_relative_pose raises, and the smoothed estimates handed over all
    stay within the limits."""
    from graph.estimator import EstimatorDiverged
    m = Motion(duration_s=6.0)
    smoothed = []
    est = SlidingWindowEstimator(dataclasses.replace(EstimatorConfig(), lag_s=1.0, gate_enabled=False), T_BODY_CAM,
                                 GRAVITY, on_smoothed=smoothed.append)
    t = m.t_frames
    est.add_imu(m.t_imu, m.acc, m.gyr)
    est.initialize(t[0], m.T_world_body(t[0]), m.scenario.velocity_n(t[0]))
    cov = np.diag([SIG_ROT ** 2] * 3 + [SIG_TRANS ** 2] * 3)
    for k in range(1, 30):
        est.add_frame(t[k], [RelativePose(t[k - 1], m.rel_cam(t[k - 1], t[k]), cov)])
    wrong = m.rel_cam(t[20], t[29])
    wrong[:3, 3] *= 100.0
    with pytest.raises(EstimatorDiverged, match=r"speed \d+ m/s, beyond max_speed_m_s = 150"):  # (its bias too)
        est.add_relative_pose(t[20], t[29], wrong, np.eye(6) * 1e-8)
    with pytest.raises(EstimatorDiverged):
        est.add_frame(t[30], [RelativePose(t[29], m.rel_cam(t[29], t[30]), cov)])
    assert smoothed and all(np.linalg.norm(e.bias_acc_gyro[:3]) <= 2.5 for e in smoothed)
    assert all(np.linalg.norm(e.v_world_m_s) <= 150 for e in smoothed)


def test_a_correlated_measurement_dropped_on_a_rebuild_counts_once():
    """The correlated measurement of a frame whose update fails is one measurement, though it enters as two
    factors (the measurement with its offset state, and the offset's AR(1) step): the retry without it counts 1."""
    m = Motion(duration_s=4.0)
    est = make_estimator()
    est.add_imu(m.t_imu, m.acc, m.gyr)
    t = m.t_frames
    est.initialize(t[0], m.T_world_body(t[0]), m.scenario.velocity_n(t[0]))
    est._fault_hook = _BogusFactor({20})
    white, bias = np.diag([1e-4 ** 2] * 3 + [0.01 ** 2] * 3), np.diag([1e-3 ** 2] * 3 + [0.05 ** 2] * 3)
    for k in range(1, len(t)):
        est.add_frame(t[k], [RelativePose(t[k - 1], m.rel_cam(t[k - 1], t[k]), white, offset=_offset(bias))])
    assert est._fault_hook.raised == 1 and est.stats.rebuilds == 1 and est.stats.dropped_on_rebuild == 1
