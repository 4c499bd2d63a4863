"""graph.estimator at its boundary: the accelerometer bias in the midpoint rule, inputs that must be refused before
any state changes (times and transforms that are not finite or not rigid, covariances beyond double precision),
and the gate over an interval whose IMU the caller marked unreliable. Truth from gtsam's scenario."""
from __future__ import annotations

import numpy as np
import pytest

from graph.config import ImuNoiseConfig
from graph.estimator import RelativePose, SlidingWindowEstimator
from graph.imu import ImuBuffer, dead_reckon
from test_graph_estimator import GRAVITY, SIG_ROT, SIG_TRANS, T_BODY_CAM, Motion, make_estimator

COV = np.diag([SIG_ROT ** 2] * 3 + [SIG_TRANS ** 2] * 3)


def started(motion: Motion, frames: int = 9) -> SlidingWindowEstimator:
    """An estimator fed exact IMU and exact relative poses for `frames` frames."""
    est = make_estimator()
    est.add_imu(motion.t_imu, motion.acc, motion.gyr)
    t = motion.t_frames
    est.initialize(t[0], motion.T_world_body(t[0]), motion.scenario.velocity_n(t[0]))
    for k in range(1, frames):
        est.add_frame(t[k], [RelativePose(t[k - 1], motion.rel_cam(t[k - 1], t[k]), COV)])
    return est


@pytest.mark.parametrize("bias", [(0.2, -0.1, 0.05, 0, 0, 0), (1.0, 1.0, 0, 0.002, -0.001, 0.003)])
def test_dead_reckoning_with_a_known_accelerometer_bias_is_as_exact_as_without(bias):
    """The bias sits on the sensor's axes: the midpoint rotation must act on the corrected specific force."""
    m = Motion(duration_s=6.0)
    t = m.t_frames[:51]
    bias = np.array(bias, float)

    def worst_error(b):
        buf = ImuBuffer()
        buf.add(m.t_imu, m.acc + b[:3], m.gyr + b[3:])
        poses, _ = dead_reckon(ImuNoiseConfig(), GRAVITY, buf, t, m.T_world_body(0), m.scenario.velocity_n(0), b)
        return max(np.linalg.norm(poses[k, :3, 3] - m.T_world_body(t[k])[:3, 3]) for k in range(len(t)))

    unbiased = worst_error(np.zeros(6))
    assert unbiased < 1e-5
    assert worst_error(bias) < 2 * unbiased  # before the fix: 1.6 mm and 10 mm


def test_times_that_are_not_finite_are_refused_not_taken_for_the_oldest_frame():
    m = Motion(duration_s=2.0)
    est = started(m)
    t = m.t_frames
    accepted = est.stats.accepted
    with pytest.raises(ValueError, match="finite time"):
        est.window_estimate(np.nan)
    with pytest.raises(ValueError, match="finite time"):
        est.relative_covariance(np.nan, t[8])
    with pytest.raises(ValueError, match="finite time"):
        est.add_relative_pose(np.nan, t[8], m.rel_cam(t[0], t[8]), COV)
    with pytest.raises(ValueError, match="finite time"):
        est.add_frame(np.inf)
    assert est.stats.accepted == accepted and est.newest_t_s == t[8]


@pytest.mark.parametrize("T, cov, message", [
    (np.full((4, 4), np.nan), COV, "finite 4x4"),
    (None, COV + np.triu(np.full((6, 6), 1e-5), 1), "symmetric"),
    (None, np.eye(6) * 1e-40, "below 1e-18"),
])
def test_a_late_measurement_is_checked_as_a_relative_pose_is(T, cov, message):
    m = Motion(duration_s=2.0)
    est = started(m)
    t = m.t_frames
    before = est.window_estimate(t[8]).T_world_body
    with pytest.raises(ValueError, match=message):
        est.add_relative_pose(t[6], t[8], m.rel_cam(t[6], t[8]) if T is None else T, cov)
    np.testing.assert_array_equal(est.window_estimate(t[8]).T_world_body, before)  # the window still solves


def test_transforms_must_be_rigid():
    m = Motion(duration_s=1.0)
    T = m.rel_cam(m.t_frames[0], m.t_frames[1])
    scaled = T.copy()
    scaled[:3, :3] *= 1.05
    bottom = T.copy()
    bottom[3] = [1, 2, 3, 5]
    for bad in (scaled, bottom):
        with pytest.raises(ValueError, match="rigid transform"):
            RelativePose(0.0, bad, COV)
    printed = np.round(T, 6)  # a pose as a 6-digit file holds it: off by about 1e-6, taken
    RelativePose(0.0, printed, COV)
    with pytest.raises(ValueError, match="T_body_cam must be a rigid transform"):
        SlidingWindowEstimator(make_estimator().config, np.diag([2.0, 2.0, 2.0, 1.0]), GRAVITY)


@pytest.mark.parametrize("variance, ok", [(1e-16, True), (1e-40, False), (1e-60, False)])
def test_covariances_beyond_double_precision_are_refused(variance, ok):
    """At 1e-60 the smoother put the car 34 km off, without an error: such a covariance is refused at the boundary.
    1e-16 (10 nm) still solves to the truth."""
    m = Motion(duration_s=1.0)
    t = m.t_frames
    if not ok:
        with pytest.raises(ValueError, match="below 1e-18"):
            RelativePose(t[0], m.rel_cam(t[0], t[1]), np.eye(6) * variance)
        return
    est = make_estimator()
    est.add_imu(m.t_imu, m.acc, m.gyr)
    est.initialize(t[0], m.T_world_body(t[0]), m.scenario.velocity_n(t[0]))
    for k in range(1, 5):
        e = est.add_frame(t[k], [RelativePose(t[k - 1], m.rel_cam(t[k - 1], t[k]), np.eye(6) * variance)])
    assert np.linalg.norm(e.T_world_body[:3, 3] - m.T_world_body(t[4])[:3, 3]) < 1e-4


@pytest.mark.parametrize("bad", [
    dict(t_s=np.nan), dict(T_world_body=np.full((4, 4), np.nan)), dict(T_world_body=np.eye(3)),
    dict(v_world_m_s=[np.nan] * 3), dict(bias_acc_gyro=[0.0] * 5),
])
def test_a_refused_start_leaves_the_estimator_ready_for_a_good_one(bad):
    m = Motion(duration_s=1.0)
    t = m.t_frames
    est = make_estimator()
    est.add_imu(m.t_imu, m.acc, m.gyr)
    start = dict(t_s=t[0], T_world_body=m.T_world_body(t[0]), v_world_m_s=m.scenario.velocity_n(t[0]))
    with pytest.raises(ValueError):
        est.initialize(**{**start, **bad})
    assert not est.initialized
    est.initialize(**start)
    e = est.add_frame(t[1], [RelativePose(t[0], m.rel_cam(t[0], t[1]), COV)])
    assert np.linalg.norm(e.T_world_body[:3, 3] - m.T_world_body(t[1])[:3, 3]) < 1e-4


@pytest.mark.parametrize("flagged", [True, False])
def test_a_measurement_over_an_interval_marked_unreliable_is_gated_with_the_inflated_imu_noise(flagged):
    """The IMU between frames 8 and 9 is off by 2.4 m/s^2. Marked unreliable (imu_valid=False), its noise is
    inflated for the gate of an exact measurement 8 -> 10 too, which then passes (d2 about 8); unmarked, the IMU
    is believed and the measurement gated (d2 about 50). Before the fix the flag was ignored over two intervals."""
    m = Motion(duration_s=2.0)
    t = m.t_frames
    acc = m.acc.copy()
    acc[(m.t_imu > t[8]) & (m.t_imu < t[9])] += [2.0, -4 / 3, 2 / 3]
    cov = COV * 0.01  # a measurement that the IMU's prediction, not its own noise, limits
    est = make_estimator()
    est.add_imu(m.t_imu, acc, m.gyr)
    est.initialize(t[0], m.T_world_body(t[0]), m.scenario.velocity_n(t[0]))
    for k in range(1, 9):
        est.add_frame(t[k], [RelativePose(t[k - 1], m.rel_cam(t[k - 1], t[k]), cov)])
    est.add_frame(t[9], [], imu_valid=not flagged)
    est.add_frame(t[10], [RelativePose(t[8], m.rel_cam(t[8], t[10]), cov)])
    i, j, d2, accepted = est.stats.last_gate
    assert (i, j) == (8, 10) and accepted == flagged, d2


def test_the_graph_and_the_loaders_take_the_same_transforms():
    """graph/ cannot import hybrid_vio/, so the tolerance is written twice: a transform the loaders accept must not
    be refused by the graph, nor the other way round."""
    from graph.estimator import RIGID_TOLERANCE
    from hybrid_vio.trajectory import ROTATION_TOLERANCE
    assert RIGID_TOLERANCE == ROTATION_TOLERANCE
