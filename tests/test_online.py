"""hybrid_vio.OnlineVio, the streaming core: a sequence streamed by hand (IMU in chunks, images late, of another
size, in colour) gives `run`'s trajectory; input out of order, repeated or not finite is dropped with a warning and
changes nothing; images of any size and kind reach the network as the loader's would; without history the memory
stays that of the window."""
from __future__ import annotations

import json
import logging
from pathlib import Path

import cv2
import gtsam
import numpy as np
import pytest

from graph.config import EstimatorConfig
from graph.estimator import RelativePose
from hybrid_vio import OnlineVio
from hybrid_vio.config import from_dict
from hybrid_vio.datasets.kitti import load_kitti_odometry
from hybrid_vio.errors import HybridVioError
from hybrid_vio.front_end import NetworkFrontEnd, camera_image
from hybrid_vio.online import KnownStart
from hybrid_vio.pipeline import default_graph_config, known_start, load_graph_config, run_sequence, with_imu_gap_rule
from hybrid_vio.synthetic.config import SyntheticDatasetConfig
from hybrid_vio.synthetic.generate import generate_dataset
from hybrid_vio.checkpoint import load_network

CHECKPOINT = "hybrid_vio/data/checkpoints/ema_vio_synthetic.pt"


@pytest.fixture(scope="module")
def synthetic(tmp_path_factory):
    root = tmp_path_factory.mktemp("synthetic")
    ds = from_dict({"sequences": [{"name": "00", "seed": 21, "duration_s": 8.0}]}, SyntheticDatasetConfig)
    generate_dataset(root, ds, progress=False)
    return root


@pytest.fixture(scope="module")
def seq(synthetic):
    return load_kitti_odometry(synthetic, "00")


@pytest.fixture(scope="module")
def graph_cfg(synthetic, seq):
    return load_graph_config(default_graph_config(seq, synthetic))


@pytest.fixture(scope="module")
def net():
    import torch
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield load_network(Path(__file__).resolve().parents[1] / CHECKPOINT)
    torch.set_num_threads(threads)


def _stream_by_hand(seq, vio, rng, alter_image=None):
    """Events in arrival order: IMU in chunks of 1-40 samples (each arriving at its last sample's time), each image
    0-30 ms after its time; returns nothing, the estimates are in vio.history."""
    imu = seq.imu
    events, i = [], 0
    while i < len(imu):
        j = min(len(imu), i + int(rng.integers(1, 41)))
        events.append((imu.t_s[j - 1], 0, i, j))
        i = j
    for k in range(len(seq)):
        events.append((seq.cam_t_s[k] + rng.uniform(0.0, 0.03), 1, k, k))
    for _, kind, a, b in sorted(events):
        if kind == 0:
            vio.push_imu(imu.t_s[a:b], imu.accel_m_s2[a:b], imu.gyro_rad_s[a:b])
        else:
            image = seq.images.read(a)
            vio.push_image(seq.cam_t_s[a], alter_image(a, image) if alter_image else image)
    vio.finalize()


def _bigger_in_colour(k, image):
    """Every third image twice the size and as BGR colour, every third one as RGB: the network must see the same."""
    if k % 3 == 0:
        return image
    big = cv2.resize(image, None, fx=2, fy=2, interpolation=cv2.INTER_NEAREST)
    colour = cv2.cvtColor(big, cv2.COLOR_GRAY2BGR)
    return colour if k % 3 == 1 else colour[:, :, ::-1]


@pytest.mark.slow  # about 2.7 s
def test_streaming_by_hand_gives_the_trajectory_of_run(synthetic, seq, graph_cfg, net):
    run = run_sequence(seq, "fused", model=net, graph_config=graph_cfg)
    # the config as a file, as a live user gives it: the IMU-gap threshold then follows from the IMU's rate
    vio = OnlineVio(net, T_cam_imu=seq.calib.T_cam_imu, graph_config=default_graph_config(seq, synthetic),
                    init=known_start(seq, graph_cfg), history=True, smoothed=True)
    _stream_by_hand(seq, vio, np.random.default_rng(0), _bigger_in_colour)
    assert [e.t_s for e in vio.history] == list(seq.cam_t_s)
    online = np.stack([e.T_world_cam for e in vio.history])
    assert np.abs(online[:, :3, 3] - run.trajectory.poses[:, :3, 3]).max() < 1e-3
    assert np.abs(online[:, :3, :3] - run.trajectory.poses[:, :3, :3]).max() < 1e-6
    smoothed = np.stack([e.T_world_cam for e in sorted(vio.finalize(), key=lambda e: e.t_s)])
    assert np.abs(smoothed[:, :3, 3] - run.smoothed.poses[:, :3, 3]).max() < 1e-3
    # the graph used the network's measurements, so the test is not one of dead reckoning alone
    assert run.stats["accepted"] > 0.9 * (len(seq) - 1)
    assert vio.config.imu_gap_s == pytest.approx(with_imu_gap_rule(graph_cfg, seq).imu_gap_s, rel=1e-9)
    # the camera covariance is the body's moved through the extrinsic (same frame of the perturbation: camera)
    e = vio.history[-1]
    A = gtsam.Pose3(seq.calib.T_cam_imu).AdjointMap()
    np.testing.assert_allclose(e.cov_pose, A @ e.cov_pose_body @ A.T, rtol=1e-9, atol=1e-15)
    np.testing.assert_allclose(e.cov_pose_body, run.cov_pose_body[-1], rtol=1e-6, atol=1e-12)


def test_the_streaming_example_loses_every_nth_image_when_asked():
    """stream_sequence.py --lose-every N: images N-1, 2N-1, ... are pushed as None, the others as read, each after
    the IMU samples before it."""
    import runpy
    from types import SimpleNamespace
    example = runpy.run_path(str(Path(__file__).resolve().parents[1] / "examples" / "stream_sequence.py"))
    cam_t = np.arange(7) * 0.1
    imu_t = np.arange(0, 0.7, 0.01)
    images = SimpleNamespace(has=lambda k: True, read=lambda k: np.full((4, 4), k, np.uint8))
    seq = SimpleNamespace(cam_t_s=cam_t, images=images, imu=SimpleNamespace(
        t_s=imu_t, accel_m_s2=np.zeros((len(imu_t), 3)), gyro_rad_s=np.zeros((len(imu_t), 3))))
    pushed = []
    vio = SimpleNamespace(
        counts={"frames": 0}, finalize=lambda: None, push_imu=lambda t, a, g: pushed.append(("imu", float(t))),
        push_image=lambda t, image: pushed.append(("image", None if image is None else int(image[0, 0]))))
    example["stream"](seq, vio, 0.0, lose_every=3)
    assert [v for kind, v in pushed if kind == "image"] == [0, 1, None, 3, 4, None, 6]
    assert pushed.index(("image", None)) > pushed.index(("imu", imu_t[20]))  # frame 2 after the IMU up to it
    # --stamp-ahead K S: image K (and only it) with its time S s later, pushed where its true time is
    times = []
    vio.push_image = lambda t, image: times.append((round(float(t), 6), int(image[0, 0])))
    example["stream"](seq, vio, 0.0, stamp_ahead=(4, 1000.0))
    assert times == [(round(t, 6), k) for k, t in enumerate(cam_t)][:4] + [(1000.4, 4), (0.5, 5), (0.6, 6)]


@pytest.mark.parametrize("stamp_ahead, says", [(["1.5", "3"], "a frame number >= 0"),
                                               (["-1", "3"], "a frame number >= 0"),
                                               (["2", "nan"], "a finite time in s"),
                                               (["5000", "3"], "frame 5000 is beyond the")])
def test_the_streaming_example_refuses_a_stamp_ahead_it_cannot_do(synthetic, capsys, stamp_ahead, says):
    import runpy
    example = runpy.run_path(str(Path(__file__).resolve().parents[1] / "examples" / "stream_sequence.py"))
    with pytest.raises(SystemExit) as stop:
        example["main"](["--data", str(synthetic), "--seq", "00", "--stamp-ahead", *stamp_ahead, "--threads", "1"])
    assert stop.value.code == 2 and says in capsys.readouterr().err


@pytest.mark.slow  # about 3 s
def test_the_streaming_example_gives_the_trajectory_of_run_without_ground_truth(synthetic, seq, graph_cfg, capsys):
    """examples/stream_sequence.py (README's live loop, runnable): images pushed 20 ms late among the IMU samples,
    `init="auto"`; its score is that of `run --init auto` over the same frames."""
    import re
    import runpy

    from hybrid_vio.metrics import ate_rmse
    from hybrid_vio.trajectory import Trajectory
    example = runpy.run_path(str(Path(__file__).resolve().parents[1] / "examples" / "stream_sequence.py"))
    assert example["main"](["--data", str(synthetic), "--seq", "00", "--checkpoint", CHECKPOINT, "--threads", "1"]) == 0
    out = capsys.readouterr().out
    n = int(re.search(r"(\d+) estimates for (\d+) frames", out).group(1))
    ate = float(re.search(r"ATE ([\d.]+) m SE\(3\)-aligned", out).group(1))
    run = run_sequence(seq, "fused", model=load_network(Path(__file__).resolve().parents[1] / CHECKPOINT),
                       graph_config=graph_cfg, init="auto")
    assert run.stats["init"]["used"] in out and run.stats["init"]["frames_before_start"] == len(seq) - n
    frames = slice(len(seq) - n, None)
    expected = ate_rmse(Trajectory(seq.cam_t_s[frames], seq.gt.poses[frames]),
                        Trajectory(seq.cam_t_s[frames], run.trajectory.poses[frames]), "se3")
    assert ate == pytest.approx(expected, abs=1.5e-3) and ate > 0.01


def test_the_streaming_example_lets_a_refused_start_pass_only_while_a_restart_waits(capsys):
    """stream_sequence.py's pushes (IMU, images, lost images, finalize) go through `pushed`: a StartRefused while a
    world waits for its start after a restart is printed once per world and the stream goes on, its reason kept;
    before any restart, or with a graph running, it ends the stream."""
    import runpy
    from types import SimpleNamespace

    from hybrid_vio.errors import StartRefused
    example = runpy.run_path(str(Path(__file__).resolve().parents[1] / "examples" / "stream_sequence.py"))
    cam_t, imu_t = np.arange(7) * 0.1, np.arange(0, 0.7, 0.01)
    images = SimpleNamespace(has=lambda k: True, read=lambda k: np.full((4, 4), k, np.uint8))
    seq = SimpleNamespace(cam_t_s=cam_t, images=images, imu=SimpleNamespace(
        t_s=imu_t, accel_m_s2=np.zeros((len(imu_t), 3)), gyro_rad_s=np.zeros((len(imu_t), 3))))
    calls = []

    def refuse(*args):
        calls.append(args)
        vio.counts["frames"] += len(args) == 2  # an image push: the frame was taken
        raise StartRefused(f"not still at call {len(calls)}")
    vio = SimpleNamespace(counts={"frames": 0}, restarts=2, estimator=None, finalize=refuse, push_imu=refuse,
                          push_image=refuse)
    waits = example["stream"](seq, vio, 0.0, lose_every=3)
    assert len(calls) == len(imu_t) + len(cam_t) + 1 and waits == {2: f"not still at call {len(calls)}"}
    assert capsys.readouterr().err == "stream_sequence: world 2 waits for a start: not still at call 1\n"
    for restarts, estimator in ((0, None), (1, object())):
        vio.restarts, vio.estimator = restarts, estimator
        with pytest.raises(StartRefused):
            example["stream"](seq, vio, 0.0)


@pytest.mark.slow  # about 15 s
def test_the_streaming_example_restarts_as_run_does(euroc_clip_dir, tmp_path, capsys):
    """stream_sequence.py --restart-on-divergence on the EuRoC clip past a speed limit of 1 m/s: the stream goes on
    in new worlds, and the worlds after the first (whose start differs: auto here, the ground truth in `run`) score
    as `run --restart-on-divergence` scores them."""
    import re
    import runpy

    from hybrid_vio.resources import config_path
    cfg = tmp_path / "speed_limit.yaml"
    cfg.write_text(config_path("graph/euroc.yaml").read_text() + "max_speed_m_s: 1.0\n")
    example = runpy.run_path(str(Path(__file__).resolve().parents[1] / "examples" / "stream_sequence.py"))
    args = ["--data", str(euroc_clip_dir), "--checkpoint", CHECKPOINT, "--graph-config", str(cfg)]
    assert example["main"]([*args, "--restart-on-divergence", "--threads", "1"]) == 0
    out = capsys.readouterr().out
    streamed = {int(w): float(a) for w, a in re.findall(r"^world (\d+): against the ground truth: ATE ([\d.]+) m",
                                                        out, re.M)}
    assert "ended: the graph diverged after a moving start" in out and len(streamed) >= 3
    assert "world 0: against the ground truth: ATE 1.098 m SE(3)-aligned" in out  # README's figure
    from hybrid_vio.cli import main
    assert main(["run", "--mode", "fused", *args, "--restart-on-divergence", "--out", str(tmp_path / "run"),
                 "--no-progress", "--threads", "1"]) == 0
    worlds = json.loads((tmp_path / "run" / "summary.json").read_text())["stats"]["worlds"]
    assert sorted(streamed) == [w["world"] for w in worlds if w["frames"]]  # the same worlds kept
    for world in (w for w in worlds[1:] if w["frames"]):
        summary = json.loads((tmp_path / "run" / f"world_{world['world']}" / "summary.json").read_text())
        assert streamed[world["world"]] == pytest.approx(summary["metrics"]["ate_se3_m"], abs=1e-3)


def _imu_only_stream(seq, cfg, faulty: bool):
    vio = OnlineVio(None, T_cam_imu=seq.calib.T_cam_imu, graph_config=cfg, init=known_start(seq, cfg), history=True)
    imu = seq.imu
    cut = np.linspace(0, len(imu), 60).astype(int)
    for n, (a, b) in enumerate(zip(cut[:-1], cut[1:])):
        t, acc, gyr = imu.t_s[a:b], imu.accel_m_s2[a:b], imu.gyro_rad_s[a:b]
        if faulty and n % 5 == 2:  # the chunk again, an old sample inside a new chunk, and a NaN sample between two
            vio.push_imu(t, acc, gyr)
            mid = (t[0] + t[1]) / 2
            t = np.concatenate([[t[0], mid], t[1:], [t[0] - 0.5]])
            acc = np.concatenate([[acc[0], [np.nan] * 3], acc[1:], [acc[0]]])
            gyr = np.concatenate([[gyr[0], gyr[0]], gyr[1:], [gyr[0]]])
        vio.push_imu(t, acc, gyr)
        for k in np.flatnonzero((seq.cam_t_s <= imu.t_s[b - 1]) & (seq.cam_t_s > (imu.t_s[a - 1] if a else -1))):
            vio.push_frame(seq.cam_t_s[k])
            if faulty and k % 7 == 3:
                vio.push_frame(seq.cam_t_s[k])                 # the same frame again
                vio.push_frame(seq.cam_t_s[k] - 0.05)          # a frame from the past
    vio.finalize()
    return vio


def test_a_glitched_imu_sample_is_dropped_not_integrated(seq, graph_cfg, caplog):
    """One accelerometer sample at 1e3 m/s^2 (past any vehicle IMU's range) in an IMU-only stream from a known
    start: dropped and counted, and the trajectory is that of the stream without that sample (a lone missing
    sample is bridged), not one that jumps by metres."""
    imu = seq.imu
    k = len(imu) // 3
    spiked = imu.accel_m_s2.copy()
    spiked[k] = [1e3, 0.0, 0.0]

    def stream(t, acc, gyr):
        vio = OnlineVio(None, T_cam_imu=seq.calib.T_cam_imu, graph_config=graph_cfg, init=known_start(seq, graph_cfg),
                        history=True)
        vio.push_imu(t, acc, gyr)
        for tf in seq.cam_t_s:
            vio.push_frame(tf)
        vio.finalize()
        return vio
    with caplog.at_level(logging.WARNING, logger="hybrid_vio.online"):
        glitched = stream(imu.t_s, spiked, imu.gyro_rad_s)
    assert glitched.counts["imu_dropped_out_of_range"] == 1 and "1 beyond 490 m/s^2 / 35 rad/s" in caplog.text
    keep = np.arange(len(imu)) != k
    without = stream(imu.t_s[keep], imu.accel_m_s2[keep], imu.gyro_rad_s[keep])
    a = np.stack([e.T_world_body for e in glitched.history])
    b = np.stack([e.T_world_body for e in without.history])
    np.testing.assert_allclose(a, b, atol=1e-9)


def test_out_of_order_repeated_and_nan_input_is_dropped_with_a_warning(seq, graph_cfg, caplog):
    clean = _imu_only_stream(seq, graph_cfg, faulty=False)
    with caplog.at_level(logging.WARNING, logger="hybrid_vio.online"):
        faulty = _imu_only_stream(seq, graph_cfg, faulty=True)
    messages = [r.getMessage() for r in caplog.records]
    assert any("not finite" in m for m in messages) and any("repeats the previous frame" in m for m in messages)
    assert any("is before the previous frame" in m for m in messages)
    c = faulty.counts
    assert c["imu_dropped_not_finite"] > 0 and c["imu_dropped_out_of_order"] > 0
    assert c["frames_dropped_out_of_order"] == 2 * len([k for k in range(len(seq)) if k % 7 == 3])
    a = np.stack([e.T_world_body for e in clean.history])
    b = np.stack([e.T_world_body for e in faulty.history])
    assert a.shape == b.shape == (len(seq), 4, 4)
    np.testing.assert_array_equal(a, b)


def test_images_of_any_size_and_kind_reach_the_network_as_the_loaders(seq, net):
    front = NetworkFrontEnd(net)
    image = seq.images.read(5)
    expected = front.prepare(image)
    assert expected.shape == (net.cfg.visual.image_height, net.cfg.visual.image_width)
    big = cv2.resize(image, None, fx=3, fy=3, interpolation=cv2.INTER_NEAREST)
    bgr = cv2.cvtColor(big, cv2.COLOR_GRAY2BGR)
    for variant in (big, big[:, :, None], bgr, np.ascontiguousarray(bgr[:, :, ::-1]),
                    cv2.cvtColor(bgr, cv2.COLOR_BGR2BGRA), big.astype(np.uint16) * 257, big / 255.0):
        np.testing.assert_array_equal(front.prepare(variant), expected)
    # colour order matters where the channels differ: the standard weights 0.299 R + 0.587 G + 0.114 B
    rgb = np.zeros((4, 4, 3), np.uint8)
    rgb[..., 0] = 200
    from hybrid_vio.windows import to_channels
    assert abs(int(to_channels(camera_image(rgb, "rgb"), 1)[0, 0]) - round(0.299 * 200)) <= 1
    assert abs(int(to_channels(camera_image(rgb, "bgr"), 1)[0, 0]) - round(0.114 * 200)) <= 1
    with pytest.raises(HybridVioError):
        camera_image(np.zeros((4, 4, 2), np.uint8))


def test_a_pair_across_frames_the_camera_missed_gets_no_measurement(seq, net):
    """Frames every 0.1 s, then frames 20-29 missing without a word (the EuRoC clip has such a cut): the pair that
    spans the hole is not given to the network; the pairs before and after it are, and the window restarts."""
    front = NetworkFrontEnd(net)
    imu = (seq.imu.t_s, seq.imu.accel_m_s2, seq.imu.gyro_rad_s)
    kept = [k for k in range(40) if not 20 <= k < 30]
    got = {k: front.measure(seq.cam_t_s[k], front.prepare(seq.images.read(k)), imu) for k in kept}
    missing = [k for k, m in got.items() if m is None]
    assert missing == [0, 30] and front.skipped_long_pairs == 1  # the first frame has no pair; 19 -> 30 spans 1.1 s
    # a camera whose rate drops for good (0.1 -> 0.3 s) is followed once its new spacing is half the history
    again = NetworkFrontEnd(net)
    times = [0.1 * k for k in range(10)] + [0.9 + 0.3 * j for j in range(1, 21)]
    skipped = [again.measure(t, again.prepare(seq.images.read(k % len(seq))), imu) is None
               for k, t in enumerate(times)]
    assert skipped[0] and not any(skipped[1:10])
    assert all(skipped[10:19]) and not any(skipped[19:]) and again.skipped_long_pairs == 9


class _Drive:
    """A constant-twist drive with exact IMU (gtsam's scenario) and exact relative camera poses."""

    T_BODY_CAM = gtsam.Pose3(gtsam.Rot3(np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])),
                             np.array([0.3, -0.1, 0.2])).matrix()

    def __init__(self, duration_s: float, rate_hz: float = 200.0):
        self.scenario = gtsam.ConstantTwistScenario(np.array([0.0, 0.0, 0.2]), np.array([8.0, 0.0, 0.0]))
        runner = gtsam.ScenarioRunner(self.scenario, gtsam.PreintegrationCombinedParams.MakeSharedU(9.81),
                                      1.0 / rate_hz, gtsam.imuBias.ConstantBias())
        self.t_imu = np.arange(0.0, duration_s + 0.2, 1.0 / rate_hz)
        self.acc = np.array([runner.actualSpecificForce(t) for t in self.t_imu])
        self.gyr = np.array([self.scenario.omega_b(t) for t in self.t_imu])
        self.t_frames = np.arange(1, int(duration_s * 10)) * 0.1 + 0.003

    def rel(self, ti, tj):
        a = self.scenario.pose(ti).matrix() @ self.T_BODY_CAM
        b = self.scenario.pose(tj).matrix() @ self.T_BODY_CAM
        return np.linalg.inv(a) @ b


def _stream_drive(drive: _Drive, vio: OnlineVio, probe=None):
    cov = np.diag([1e-6] * 3 + [1e-4] * 3)
    fed = 0
    for k, t in enumerate(drive.t_frames):
        upto = int(np.searchsorted(drive.t_imu, t)) + 1
        vio.push_imu(drive.t_imu[fed:upto], drive.acc[fed:upto], drive.gyr[fed:upto])
        fed = upto
        m = RelativePose(drive.t_frames[k - 1], drive.rel(drive.t_frames[k - 1], t), cov) if k else None
        vio.push_frame(t, m)
        if probe is not None:
            probe(k, vio)


@pytest.mark.slow  # about 2.4 s
def test_without_history_the_memory_stays_that_of_the_window():
    """Fused mode, 60 s at 10 Hz: what the core and its graph hold does not grow with the frames."""
    drive = _Drive(60.0)
    cfg = EstimatorConfig()
    start = KnownStart(drive.scenario.pose(drive.t_frames[0]).matrix(), drive.scenario.velocity_n(drive.t_frames[0]),
                       np.array([0.0, 0.0, -9.81]))
    seen = []
    vio = OnlineVio(None, T_cam_imu=np.linalg.inv(drive.T_BODY_CAM), graph_config=cfg, init=start, mode="fused",
                    on_estimate=seen.append)

    sizes = {}

    def probe(k, v):
        if k in (300, 590):
            est = v.estimator
            sizes[k] = (len(est._estimates), len(est._frame_t), len(est.imu), len(v._imu),
                        est._smoother.getFactors().size(), len(est._smoother.timestamps()))

    _stream_drive(drive, vio, probe)
    est = vio.estimator
    assert np.all(np.abs(np.subtract(sizes[300], sizes[590])) <= 2), sizes
    assert sizes[590][0] <= 37 and sizes[590][2] <= 3.7 * 200  # the window (3-3.5 s), its IMU
    assert vio.history is None and vio.finalize() is None
    assert est.stats.latency_s == [] and est.stats.gate_log == [] and est._smoothed == {}
    assert est.stats.updates == len(drive.t_frames) - 1 and np.isfinite(est.stats.last_latency_s)
    with pytest.raises(ValueError):
        est.online
    # and it still estimates: the callback saw every frame, on the truth
    assert len(seen) == len(drive.t_frames)
    err = np.linalg.norm(seen[-1].T_world_body[:3, 3] - drive.scenario.pose(drive.t_frames[-1]).translation())
    assert err < 0.05


def test_bad_construction_is_refused():
    with pytest.raises(HybridVioError):
        OnlineVio(None, T_cam_imu=np.eye(3))
    with pytest.raises(HybridVioError):
        OnlineVio(None, T_cam_imu=np.eye(4), init="gt")  # 'gt' is the CLI's; the API takes a KnownStart
    with pytest.raises(HybridVioError):
        OnlineVio(None, T_cam_imu=np.eye(4), init="moving")  # IMU-only has no relative poses to align
    with pytest.raises(HybridVioError):
        OnlineVio(None, T_cam_imu=np.eye(4)).push_imu([0.0, 0.1], np.zeros((3, 3)), np.zeros((2, 3)))


def test_shipped_checkpoint_and_config_by_name_from_any_folder(tmp_path, monkeypatch):
    """README's live example names the shipped files as the CLI does, so it works from an installed wheel too."""
    from hybrid_vio.resources import checkpoint_path, config_path
    monkeypatch.chdir(tmp_path)
    vio = OnlineVio("ema_vio_kitti_motion.pt", T_cam_imu=np.eye(4), graph_config="graph/kitti.yaml")
    assert vio.config == load_graph_config(config_path("graph/kitti.yaml"))
    shipped = load_network(checkpoint_path("ema_vio_kitti_motion.pt"))
    assert vio.mode == "fused" and vio.fusion_noise == shipped.fusion_noise
    assert (vio._front.height, vio._front.width) == (shipped.cfg.visual.image_height, shipped.cfg.visual.image_width)
