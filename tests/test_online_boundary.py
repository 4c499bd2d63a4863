"""OnlineVio at its boundary: bad input is refused with a HybridVioError (never a bare numpy, OpenCV or gtsam error)
and costs nothing (the same frame can be pushed again, later frames are estimated as without it); the IMU-gap rule
follows the IMU's rate however the start is made."""
from __future__ import annotations

import logging

import numpy as np
import pytest

from graph.config import EstimatorConfig
from graph.estimator import RelativePose
from hybrid_vio import OnlineVio
from hybrid_vio.conventions import matrix_to_pose6
from hybrid_vio.errors import HybridVioError
from hybrid_vio.front_end import camera_image
from hybrid_vio.online import KnownStart
from hybrid_vio.sanitize import imu_gap_threshold_s
from test_online import _Drive

GRAVITY = np.array([0.0, 0.0, -9.81])


def _start(drive: _Drive) -> KnownStart:
    t0 = drive.t_frames[0]
    return KnownStart(drive.scenario.pose(t0).matrix(), drive.scenario.velocity_n(t0), GRAVITY, t_s=t0)


def _known_vio(drive: _Drive, mode: str, **kwargs) -> OnlineVio:
    """An OnlineVio started from the drive's true state at its first frame."""
    return OnlineVio(None, T_cam_imu=np.linalg.inv(drive.T_BODY_CAM), graph_config=EstimatorConfig(),
                     init=_start(drive), mode=mode, **kwargs)


def _frames_upto(drive: _Drive, vio: OnlineVio, n: int) -> int:
    """Frames 0..n-1 without measurements, each after the IMU up to it; returns the IMU samples fed."""
    fed = 0
    for k in range(n):
        fed = _imu_upto(drive, vio, drive.t_frames[k], fed)
        vio.push_frame(drive.t_frames[k])
    return fed


def _imu_upto(drive: _Drive, vio: OnlineVio, t: float, fed: int) -> int:
    upto = int(np.searchsorted(drive.t_imu, t)) + 1
    vio.push_imu(drive.t_imu[fed:upto], drive.acc[fed:upto], drive.gyr[fed:upto])
    return upto


def _pair(drive: _Drive, k: int, var=(1e-4,) * 3 + (1e-6,) * 3):
    """The exact (pose6, variance) of the pair ending at frame k."""
    return matrix_to_pose6(drive.rel(drive.t_frames[k - 1], drive.t_frames[k])), np.array(var)


def _stream(drive: _Drive, mode: str, bad_at: int | None = None, bad=None, n: int = 20):
    """Frames 0..n-1 with exact (pose6, var) pairs; at frame bad_at a bad measurement is pushed first (refused),
    then the right one. Returns the online poses T_world_cam (n, 4, 4)."""
    vio = _known_vio(drive, mode, history=True)
    fed = 0
    for k in range(n):
        t = drive.t_frames[k]
        fed = _imu_upto(drive, vio, t, fed)
        if k == bad_at:
            with pytest.raises(HybridVioError):
                vio.push_frame(t, bad)
        vio.push_frame(t, _pair(drive, k) if k else None)
    return np.stack([e.T_world_cam for e in vio.history])


@pytest.mark.parametrize("mode", ["network", "fused"])
@pytest.mark.parametrize("bad", [(np.full(6, np.nan), np.ones(6)), (np.zeros(5), np.ones(6)),
                                 (np.zeros(6), -np.ones(6)), (np.zeros(6), np.full(6, np.nan)), 3.0])
def test_a_refused_measurement_changes_nothing(mode, bad):
    drive = _Drive(3.0)
    clean = _stream(drive, mode)
    faulty = _stream(drive, mode, bad_at=6, bad=bad)
    assert clean.shape == faulty.shape == (20, 4, 4)
    np.testing.assert_array_equal(clean, faulty)
    if mode == "network":  # and network mode composes the exact pairs: the truth
        truth = drive.scenario.pose(drive.t_frames[19]).matrix() @ drive.T_BODY_CAM
        np.testing.assert_allclose(clean[-1], truth, atol=1e-9)


def _refusing(*args, **kwargs):
    raise ValueError("must be refused")


def test_a_pair_whose_first_frame_failed_in_the_graph_is_not_attached_to_the_frame_before(caplog):
    """Frame 5 fails inside the graph (made to here) and is not in it; frame 6's (pose6, var) pair starts at frame 5,
    so it must not become a factor over frames 4 -> 6. A pair that the fusion noise model cannot turn into a factor
    (frame 7, made to fail) is dropped too, and the frame stays, IMU-only."""
    drive = _Drive(3.0)
    vio = _known_vio(drive, "fused", history=True)
    fed = 0
    for k in range(9):
        fed = _imu_upto(drive, vio, drive.t_frames[k], fed)
        m = _pair(drive, k) if k else None
        if k == 5:
            add_frame, vio.estimator.add_frame = vio.estimator.add_frame, _refusing
            with pytest.raises(ValueError):
                vio.push_frame(drive.t_frames[k], m)
            vio.estimator.add_frame = add_frame
        elif k == 7:
            model = vio.fusion_noise
            vio.fusion_noise = type("Refusing", (), {"relative_pose": staticmethod(_refusing)})()
            vio.push_frame(drive.t_frames[k], m)
            vio.fusion_noise = model
        else:
            vio.push_frame(drive.t_frames[k], m)
    messages = [r.getMessage() for r in caplog.records]
    assert sum("is not in the graph" in m for m in messages) == 1
    assert sum("must be refused" in m for m in messages) == 1
    assert vio.estimator.stats.accepted == 5  # the pairs ending at frames 1-4 and 8
    assert [e.t_s for e in vio.history] == [drive.t_frames[k] for k in (0, 1, 2, 3, 4, 6, 7, 8)]
    truth = drive.scenario.pose(drive.t_frames[8]).translation()
    assert np.linalg.norm(vio.latest.T_world_body[:3, 3] - truth) < 0.01


def test_relative_pose_is_checked_when_made():
    T, cov = np.eye(4), np.eye(6) * 1e-4
    RelativePose(0.0, T, cov)
    for args in [(np.nan, T, cov), (0.0, np.full((4, 4), np.nan), cov), (0.0, T, -cov), (0.0, T, np.eye(5)),
                 (0.0, T, cov + np.triu(np.ones((6, 6)), 1) * 1e-5)]:
        with pytest.raises(ValueError):
            RelativePose(*args)
    from graph.estimator import CorrelatedOffset
    with pytest.raises(ValueError, match="must be a CorrelatedOffset"):
        RelativePose(0.0, T, cov, offset=cov)
    for scale, rho, dt in ((np.eye(6), np.ones(6), 0.1), (np.eye(5), np.zeros(6), 0.1),
                           (np.full((6, 6), np.nan), np.zeros(6), 0.1), (np.eye(6), np.zeros(6), 0.0)):
        with pytest.raises(ValueError, match="a correlated offset's"):
            CorrelatedOffset(scale, rho, dt)


def test_a_refused_image_leaves_its_time_free():
    from hybrid_vio.checkpoint import load_network
    from pathlib import Path
    net = load_network(Path(__file__).resolve().parents[1] / "hybrid_vio/data/checkpoints/ema_vio_synthetic.pt")
    vio = OnlineVio(net, T_cam_imu=np.eye(4), init="static")
    image = (np.random.default_rng(0).random((64, 192)) * 255).astype(np.uint8)
    for bad in (image.astype(np.int32), np.zeros((0, 160, 3), np.uint8), image * 1.0, np.full((64, 192), np.nan)):
        with pytest.raises(HybridVioError):
            vio.push_image(0.1, bad)
    vio.push_image(0.1, image)
    assert vio.counts["frames"] == 1 and vio.counts["frames_dropped_out_of_order"] == 0


def test_float_images_must_be_in_the_unit_range():
    ramp = np.linspace(0.0, 1.0, 12).reshape(3, 4)
    np.testing.assert_array_equal(camera_image(ramp), np.round(ramp * 255).astype(np.uint8))
    overshoot = ramp * 1.043 - 0.022    # -0.022 to 1.021, as bicubic resampling of a [0, 1] image gives: clipped
    np.testing.assert_array_equal(camera_image(overshoot), camera_image(np.clip(overshoot, 0, 1)))
    with pytest.raises(HybridVioError, match="0-255"):
        camera_image(ramp * 255.0)


def test_imu_arrays_of_the_wrong_shape_are_refused_not_reshaped():
    vio = OnlineVio(None, T_cam_imu=np.eye(4), init="static")
    t = np.arange(20) * 0.01
    acc, gyr = np.tile([0.0, 0.0, 9.81], (20, 1)), np.zeros((20, 3))
    for args in [(t, acc.T, gyr), (t, acc, gyr.T), (t[:, None], acc, gyr), (t, acc[:, :2], gyr),
                 (t.astype(str).astype(object) + "s", acc, gyr), (t, [["a", "b", "c"]] * 20, gyr)]:
        with pytest.raises(HybridVioError):
            vio.push_imu(*args)
    assert vio.counts["imu_samples"] == 0
    vio.push_imu(0.5, [0.0, 0.0, 9.81], [0.0, 0.0, 0.0])     # one sample as (3,) vectors
    vio.push_imu(t + 1.0, acc, gyr)
    assert vio.counts["imu_samples"] == 21


def test_bad_extrinsics_starts_and_gravity_are_refused():
    for T in (np.diag([2.0, 2.0, 2.0, 1.0]), np.vstack([np.eye(4)[:3], [0.0, 0.0, 1.0, 1.0]])):
        with pytest.raises(HybridVioError):
            OnlineVio(None, T_cam_imu=T)
    good = dict(T_world_body=np.eye(4), v_world_m_s=np.zeros(3), gravity_world_m_s2=GRAVITY)
    KnownStart(**good)
    for change in [dict(T_world_body=np.eye(3)), dict(T_world_body=np.diag([2.0, 1.0, 1.0, 1.0])),
                   dict(v_world_m_s=np.zeros(2)), dict(gravity_world_m_s2=GRAVITY / 9.81),
                   dict(gravity_world_m_s2=np.zeros(3)), dict(bias_acc_gyro=np.zeros(3)), dict(t_s=np.nan)]:
        with pytest.raises(HybridVioError):
            KnownStart(**{**good, **change})
    with pytest.raises(HybridVioError):
        OnlineVio(None, T_cam_imu=np.eye(4), gravity_m_s2=1.0)
    with pytest.raises(HybridVioError):
        OnlineVio(None, T_cam_imu=np.eye(4), imu_period_s=0.0)


@pytest.mark.parametrize("rate_hz", [15.0, 400.0])
@pytest.mark.parametrize("given_period", [False, True])
def test_the_imu_gap_rule_follows_the_rate_with_a_known_start(rate_hz, given_period):
    """imu_period_s given, or learnt from the first 20 samples after a known start has begun the graph: either way
    the graph's gap threshold is the loaders' rule for that rate, and a steady IMU has no gaps."""
    drive = _Drive(4.0, rate_hz=rate_hz)
    vio = OnlineVio(None, T_cam_imu=np.linalg.inv(drive.T_BODY_CAM), init=_start(drive), mode="fused",
                    imu_period_s=1.0 / rate_hz if given_period else None)
    fed = 0
    for k in range(len(drive.t_frames)):
        fed = _imu_upto(drive, vio, drive.t_frames[k], fed)
        vio.push_frame(drive.t_frames[k], _pair(drive, k) if k else None)
    expected = imu_gap_threshold_s(1.0 / rate_hz)
    assert vio.config.imu_gap_s == pytest.approx(expected) and vio.estimator.config.imu_gap_s == pytest.approx(expected)
    # the intervals before 20 samples had come (a 15 Hz IMU: the first 2 s) may count as gaps; none after
    early = 0 if given_period else int(np.ceil(20 / rate_hz / 0.1)) + 1
    assert vio.estimator.stats.imu_gap_intervals <= early
    truth = drive.scenario.pose(drive.t_frames[-1]).translation()
    assert np.linalg.norm(vio.latest.T_world_body[:3, 3] - truth) < 0.05


def test_network_mode_honours_the_known_start_time():
    drive = _Drive(3.0)
    start = _start(drive)
    later = KnownStart(drive.scenario.pose(drive.t_frames[4]).matrix(), start.v_world_m_s, GRAVITY,
                       t_s=drive.t_frames[4])
    vio = OnlineVio(None, T_cam_imu=np.linalg.inv(drive.T_BODY_CAM), init=later, mode="network", history=True)
    for k in range(10):
        vio.push_frame(drive.t_frames[k], _pair(drive, k) if k else None)
    assert [e.t_s for e in vio.history] == list(drive.t_frames[4:10])
    assert vio.counts["frames_before_start"] == 4
    truth = drive.scenario.pose(drive.t_frames[9]).matrix() @ drive.T_BODY_CAM
    np.testing.assert_allclose(vio.history[-1].T_world_cam, truth, atol=1e-9)


def test_frames_that_cannot_wait_for_an_imu_that_has_not_come_are_dropped_not_crashed(caplog):
    """A known start, then an IMU driver 2 s late: the frames that wait longer than max_pending_frames, and those
    still waiting at finalize, are dropped (counted, one warning) until IMU comes; later ones are estimated."""
    drive = _Drive(4.0)
    vio = _known_vio(drive, "imu", max_pending_frames=4, history=True)
    late = drive.t_frames[0] + 2.0
    for t in drive.t_frames[drive.t_frames < late]:
        vio.push_frame(t)
    assert vio.counts["frames_dropped_no_imu"] > 0 and "no IMU sample has arrived" in caplog.text
    n_before = len(vio.history)
    _imu_upto(drive, vio, drive.t_frames[-1], int(np.searchsorted(drive.t_imu, late)))
    for t in drive.t_frames[drive.t_frames >= late]:
        vio.push_frame(t)
    vio.finalize()
    assert len(vio.history) > n_before + 10
    dropped = vio.counts["frames_dropped_no_imu"]
    assert n_before + dropped + (len(vio.history) - n_before) == len(drive.t_frames)

    idle = _known_vio(drive, "imu")
    for t in drive.t_frames[:3]:
        idle.push_frame(t)
    idle.finalize()  # the frames waiting for an IMU that never came: dropped, no error
    assert idle.counts["frames_dropped_no_imu"] == 2


def test_a_known_start_no_frame_reaches_is_refused_when_the_later_frame_is_pushed():
    drive = _Drive(3.0)
    vio = _known_vio(drive, "fused")
    with pytest.raises(HybridVioError, match=r"no frame came at that time and this one is at"):
        vio.push_frame(drive.t_frames[1])  # the start's frame (t_frames[0]) never came
    _imu_upto(drive, vio, drive.t_frames[2], 0)
    assert vio.counts["imu_samples"] > 0 and vio.counts["frames"] == 0  # refused before anything was taken


@pytest.mark.parametrize("kwargs, message", [
    (dict(max_pending_frames=None), "max_pending_frames .* must be a whole number >= 1"),
    (dict(max_pending_frames=0), "max_pending_frames .* must be a whole number >= 1"),
    (dict(max_pending_frames=2.5), "max_pending_frames .* must be a whole number >= 1"),
    (dict(max_pending_frames=float("inf")), "max_pending_frames .* must be a whole number >= 1"),
    (dict(imu_period_s=np.inf), "imu_period_s must be a positive time"),
    (dict(gravity_m_s2="abc"), "gravity_m_s2 must be a number, got 'abc'"),
    (dict(imu_period_s="abc"), "imu_period_s must be a number, got 'abc'"),
    (dict(imu_period_s=-1.0, graph_config=EstimatorConfig()), "imu_period_s must be a positive time"),
    (dict(init="static", mode="network"), "init 'static' starts the graph, and network mode has none"),
    (dict(init="moving", mode="network"), "init 'moving' starts the graph"),
])
def test_constructor_arguments_that_cannot_be_used_are_refused(kwargs, message):
    with pytest.raises(HybridVioError, match=message):
        OnlineVio(None, **{"T_cam_imu": np.eye(4), **kwargs})


@pytest.mark.parametrize("pending", [16, np.int64(16), np.array(16), 16.0])
def test_whole_numbers_of_any_numeric_type_are_taken(pending):
    assert OnlineVio(None, T_cam_imu=np.eye(4), max_pending_frames=pending).max_pending_frames == 16


@pytest.mark.parametrize("period", [0.005, np.float32(0.005), np.array(0.005), np.array([0.005]), [0.005]])
def test_an_imu_period_of_any_numeric_form_sets_the_gap_rule(period):
    vio = OnlineVio(None, T_cam_imu=np.eye(4), imu_period_s=period)
    assert vio.config.imu_gap_s == pytest.approx(imu_gap_threshold_s(0.005))


@pytest.mark.parametrize("t_s", [None, "x", np.array([1.0, 2.0])])
def test_a_frame_time_that_is_not_a_number_is_refused(t_s):
    vio = OnlineVio(None, T_cam_imu=np.eye(4), graph_config=EstimatorConfig())
    with pytest.raises(HybridVioError, match="a frame's t_s must be a number"):
        vio.push_frame(t_s)
    with pytest.raises(HybridVioError, match="a frame's t_s must be a number"):
        vio.push_image(t_s, None)
    assert vio.counts["frames"] == 0


def test_an_image_in_imu_only_mode_must_still_be_an_image():
    vio = OnlineVio(None, T_cam_imu=np.eye(4), graph_config=EstimatorConfig())
    with pytest.raises(HybridVioError, match="an image must be"):
        vio.push_image(0.1, "not an image")
    vio.push_image(0.1, np.zeros((4, 6), np.uint8))  # taken (and not used)
    assert vio.counts["frames"] == 1


def test_frames_processed_before_an_imu_that_lags_are_counted_and_warned_once(caplog):
    """A known start, then an IMU driver whose samples come 1 s after the frames, with 4 frames allowed to wait:
    the frames that cannot wait are processed before their IMU (as documented), and now counted, with one
    warning; an IMU on time counts none."""
    drive = _Drive(4.0)

    def run(lag_s):
        vio = _known_vio(drive, "imu", max_pending_frames=4)
        fed = _imu_upto(drive, vio, drive.t_frames[0], 0)
        for t in drive.t_frames:
            vio.push_frame(t)
            fed = _imu_upto(drive, vio, t - lag_s, fed)
        vio.finalize()
        return vio
    assert run(0.0).counts["frames_before_their_imu"] == 0
    with caplog.at_level(logging.WARNING, logger="hybrid_vio.online"):
        late = run(1.0)
    n = late.counts["frames_before_their_imu"]
    assert n > 10
    assert caplog.text.count("is processed before its IMU (the newest sample is") == 1


def test_an_image_without_content_is_counted_and_warned_once(caplog):
    from hybrid_vio.checkpoint import load_network
    from pathlib import Path
    net = load_network(Path(__file__).resolve().parents[1] / "hybrid_vio/data/checkpoints/ema_vio_synthetic.pt")
    vio = OnlineVio(net, T_cam_imu=np.eye(4), init="static")
    image = (np.random.default_rng(0).random((64, 192)) * 255).astype(np.uint8)
    with caplog.at_level(logging.WARNING, logger="hybrid_vio.online"):
        vio.push_image(0.1, image)
        vio.push_image(0.2, np.zeros_like(image))  # black: the content check's
        vio.push_image(0.3, np.full_like(image, 255))  # saturated
    assert vio.counts["frames_without_content"] == 2 and vio.counts["frames"] == 3
    assert caplog.text.count("has no content the network can use") == 1


@pytest.mark.parametrize("push", [
    lambda vio: vio.push_imu(np.float32([1.4e9, 1.4e9 + 0.005]), np.zeros((2, 3)), np.zeros((2, 3))),
    lambda vio: vio.push_imu([np.float32(1.4e9), np.float32(1.4e9 + 0.005)], np.zeros((2, 3)), np.zeros((2, 3))),
    lambda vio: vio.push_frame(np.float32(1.4e9)),
])
def test_times_narrower_than_float64_are_refused(push):
    """float32 rounds epoch seconds to 128 s: every sample after the first would repeat a time and be dropped."""
    vio = OnlineVio(None, T_cam_imu=np.eye(4), init="static")
    with pytest.raises(HybridVioError, match="must be float64 .* got float32"):
        push(vio)


def test_times_of_every_float64_or_integer_kind_are_taken_and_a_bool_is_not():
    vio = OnlineVio(None, T_cam_imu=np.eye(4), init="static")  # no IMU yet: the frames wait, taken
    for t in (1, 2.0, np.float64(3.0), np.int64(4), np.uint32(5)):
        vio.push_frame(t)
    assert vio.counts["frames"] == 5
    vio = OnlineVio(None, T_cam_imu=np.eye(4), init="static")
    vio.push_imu(np.arange(3), np.zeros((3, 3)), np.zeros((3, 3)))  # integer times
    assert vio.counts["imu_samples"] == 3
    with pytest.raises(HybridVioError, match="a frame's t_s must be a number, got True"):
        vio.push_frame(True)


def test_imu_times_given_as_text_are_refused():
    vio = OnlineVio(None, T_cam_imu=np.eye(4), init="static")
    for t in ("0.03", ["0.03", "0.04"]):
        with pytest.raises(HybridVioError, match="IMU samples must be numbers"):
            vio.push_imu(t, np.zeros((np.size(t), 3)), np.zeros((np.size(t), 3)))
    assert vio.counts["imu_samples"] == 0


def _frames_with_a_wrong_stamp(drive: _Drive, wrong_after: int | None, ahead_s: float, n: int = 20):
    """Frames 0..n-1 with exact pairs, the IMU pushed up to each before it; after frame wrong_after one frame
    stamped ahead_s after it (its IMU never comes). Returns the OnlineVio, after finalize()."""
    vio = _known_vio(drive, "fused", history=True)
    fed = 0
    for k in range(n):
        t = drive.t_frames[k]
        fed = _imu_upto(drive, vio, t, fed)
        measured = k and not (wrong_after is None and k == 11)  # without the stamp: frame 11 has no pair
        vio.push_frame(t, _pair(drive, k) if measured else None)
        if k == wrong_after:
            assert vio.push_frame(t + ahead_s, _pair(drive, k + 1)) is None  # waits for its IMU
    vio.finalize()
    return vio


def test_a_frame_stamped_far_ahead_is_dropped_once_two_later_frames_come_before_it(caplog):
    """A frame 1000 s ahead (a clock glitch) would make every later frame 'before the previous frame': two frames
    between it and the frame before it drop it instead, and the stream goes on as one without that frame. The
    first of them pairs with the dropped frame (push order), so its pair is not used (by a start too: see
    test_online_init)."""
    drive = _Drive(3.0)
    clean = _frames_with_a_wrong_stamp(drive, None, 0.0)
    with caplog.at_level(logging.WARNING, logger="hybrid_vio.online"):
        glitched = _frames_with_a_wrong_stamp(drive, 10, 1000.0)
    assert "taken for a wrong stamp" in caplog.text
    assert "left out the relative pose given with the frame at t=1.203000 s" in caplog.text
    assert glitched.counts["frames_dropped_out_of_order"] == 1 and glitched.counts["frames"] == 20
    np.testing.assert_array_equal([e.t_s for e in glitched.history], drive.t_frames[:20])
    np.testing.assert_allclose(np.stack([e.T_world_body for e in glitched.history]),
                               np.stack([e.T_world_body for e in clean.history]), atol=1e-9)


def test_a_frame_that_came_early_still_drops_the_one_frame_before_it():
    """Two frames swapped (k+1, then k) while k+1 waits for its IMU: k alone does not outvote k+1, so k is dropped
    when k+2 comes, as an out-of-order frame always was; a processed frame is never outvoted."""
    drive = _Drive(3.0)
    vio = _known_vio(drive, "fused", history=True)
    t = drive.t_frames
    fed = _frames_upto(drive, vio, 5)
    vio.push_frame(t[6])
    vio.push_frame(t[5])  # held behind frame 6
    fed = _imu_upto(drive, vio, t[7], fed)  # frame 6 is processed: it holds, and frame 5 goes
    assert vio.counts["frames_dropped_out_of_order"] == 1
    vio.push_frame(t[7])  # processed at once: its IMU is in
    vio.push_frame(t[6] + 0.01)  # between frames 6 and 7, which holds: dropped, not held
    vio.push_frame(t[6] + 0.02)
    assert vio.counts["frames_dropped_out_of_order"] == 3
    np.testing.assert_array_equal([e.t_s for e in vio.history], [*t[:5], t[6], t[7]])


@pytest.mark.parametrize("push", [lambda v: v.push_imu(9.0, np.zeros(3), np.zeros(3)),
                                  lambda v: v.push_frame(9.0), lambda v: v.push_image(9.0, None)])
def test_a_push_after_finalize_is_refused_and_finalize_again_returns_the_same(push):
    drive = _Drive(1.0)
    vio = _known_vio(drive, "fused", smoothed=True)
    _frames_upto(drive, vio, 5)
    first = vio.finalize()
    with pytest.raises(HybridVioError, match=r"after finalize\(\): finalize\(\) ended the stream"):
        push(vio)
    assert len(first) == 5 and vio.finalize() == first


def test_a_refused_push_does_not_cost_a_held_frame():
    drive = _Drive(3.0)
    vio = _known_vio(drive, "fused", history=True)
    t = drive.t_frames
    fed = _frames_upto(drive, vio, 3)
    vio.push_frame(t[2] + 1000.0)  # waits for its IMU
    fed = _imu_upto(drive, vio, t[3], fed)
    vio.push_frame(t[3])  # held
    with pytest.raises(HybridVioError):
        vio.push_image(t[2] + 2000.0, "not an image")
    fed = _imu_upto(drive, vio, t[4], fed)
    assert vio.push_frame(t[4]) is not None  # outvotes the wrong stamp with the frame still held
    assert vio.counts["frames_dropped_out_of_order"] == 1
    np.testing.assert_array_equal([e.t_s for e in vio.history], t[:5])


def test_a_callback_may_not_push_into_the_stream_it_is_called_from():
    drive = _Drive(1.0)
    inner = []

    def callback(est):
        try:
            vio.push_imu(est.t_s + 5.0, np.zeros(3), np.zeros(3))
        except HybridVioError as err:
            inner.append(str(err))
            raise
    vio = _known_vio(drive, "fused", on_estimate=callback)
    fed = _imu_upto(drive, vio, drive.t_frames[0], 0)
    with pytest.raises(HybridVioError, match="push_imu from inside a callback: OnlineVio is not re-entrant"):
        vio.push_frame(drive.t_frames[0])
    assert len(inner) == 1 and vio.latest.t_s == drive.t_frames[0]
    assert vio.counts["imu_samples"] == fed  # the nested push took nothing


def test_a_finalize_cut_short_can_be_called_again():
    """An exception out of finalize() (here a KeyboardInterrupt in a callback, which is not held back) leaves the
    stream open: finalize() again does the rest."""
    drive = _Drive(1.0)
    stop = []

    def callback(est):
        if stop:
            stop.pop()
            raise KeyboardInterrupt
    vio = _known_vio(drive, "fused", smoothed=True, history=True, on_smoothed=callback)
    _frames_upto(drive, vio, 5)
    stop.append(True)
    with pytest.raises(KeyboardInterrupt):
        vio.finalize()
    assert [e.t_s for e in vio.finalize()] == list(drive.t_frames[:5])
    with pytest.raises(HybridVioError, match="after finalize"):
        vio.push_frame(9.0)


def test_an_imu_thread_and_a_camera_thread_give_the_stream_of_one_loop():
    """The calls of two driver threads are serialized: frames wait for their IMU (max_pending_frames above the
    stream's length), so the estimates are those of one loop that pushes each frame after its IMU."""
    import sys
    import threading
    drive = _Drive(4.0)
    n = len(drive.t_frames)
    one_loop = _known_vio(drive, "fused", history=True)
    fed = 0
    for k in range(n):
        fed = _imu_upto(drive, one_loop, drive.t_frames[k], fed)
        one_loop.push_frame(drive.t_frames[k], _pair(drive, k) if k else None)
    end = _imu_upto(drive, one_loop, drive.t_frames[-1] + 0.05, fed)
    threaded = _known_vio(drive, "fused", history=True, max_pending_frames=10 * n)

    errors = []

    def imu_driver():
        for a in range(0, end, 3):
            threaded.push_imu(drive.t_imu[a:min(a + 3, end)], drive.acc[a:min(a + 3, end)],
                              drive.gyr[a:min(a + 3, end)])

    def camera_driver():
        for k in range(n):
            threaded.push_frame(drive.t_frames[k], _pair(drive, k) if k else None)

    def catching(driver):
        try:
            driver()
        except Exception as err:  # a thread's error would otherwise only be printed
            errors.append(err)
    switch = sys.getswitchinterval()
    sys.setswitchinterval(1e-6)  # switch often: without the lock 11 of 20 runs failed here
    try:
        drivers = [threading.Thread(target=catching, args=(d,)) for d in (imu_driver, camera_driver)]
        for d in drivers:
            d.start()
        for d in drivers:
            d.join()
    finally:
        sys.setswitchinterval(switch)
    assert errors == []
    threaded.finalize()
    one_loop.finalize()
    assert [e.t_s for e in threaded.history] == list(drive.t_frames)
    np.testing.assert_allclose(np.stack([e.T_world_body for e in threaded.history]),
                               np.stack([e.T_world_body for e in one_loop.history]), atol=1e-9)


def test_a_copy_made_before_the_start_has_a_lock_of_its_own_and_streams_as_the_original():
    import copy
    import pickle
    drive = _Drive(1.0)
    vio = _known_vio(drive, "fused", history=True)
    _imu_upto(drive, vio, drive.t_frames[0], 0)
    copies = [copy.deepcopy(vio), pickle.loads(pickle.dumps(vio))]  # no graph yet: nothing of gtsam to copy
    for v in [vio, *copies]:
        _frames_upto(drive, v, 5)
    assert all(c._lock is not vio._lock for c in copies)
    for c in copies:
        np.testing.assert_array_equal(np.stack([e.T_world_body for e in c.history]),
                                      np.stack([e.T_world_body for e in vio.history]))
