"""The hybrid pipeline on a generated synthetic sequence: wiring of measurements, covariances, extrinsic and time
into the graph (checked with an oracle of known noise), and `run` / `compare` outputs read back with evo."""
import json

import numpy as np
import pytest
from evo.tools import file_interface

from hybrid_vio.cli import main
from hybrid_vio.config import from_dict
from hybrid_vio.datasets.kitti import load_kitti_odometry
from hybrid_vio.metrics import ate_rmse, rpe
from hybrid_vio.pipeline import OracleSource, default_graph_config, load_graph_config, run_sequence
from hybrid_vio.synthetic.config import SyntheticDatasetConfig
from hybrid_vio.synthetic.generate import generate_dataset


@pytest.fixture(scope="module")
def synthetic(tmp_path_factory):
    root = tmp_path_factory.mktemp("synthetic")
    ds = from_dict({"sequences": [{"name": "00", "seed": 11, "duration_s": 15.0},
                                  {"name": "01", "seed": 12, "duration_s": 8.0}]}, SyntheticDatasetConfig)
    generate_dataset(root, ds, progress=False)
    return root


@pytest.fixture(scope="module")
def seq(synthetic):
    return load_kitti_odometry(synthetic, "00")


@pytest.fixture(scope="module")
def graph_cfg(synthetic, seq):
    return load_graph_config(default_graph_config(seq, synthetic))


def test_fused_oracle_beats_its_measurements_and_the_imu(seq, graph_cfg):
    # Relative poses of known noise (0.03 m, 0.002 rad per frame): the fused online estimate must drift less than
    # dead reckoning of the same measurements, and far less than the IMU alone.
    network = run_sequence(seq, "network", source=OracleSource(seq, 0.03, 0.002, seed=1))
    fused = run_sequence(seq, "fused", graph_config=graph_cfg, source=OracleSource(seq, 0.03, 0.002, seed=1))
    imu = run_sequence(seq, "imu", graph_config=graph_cfg)
    ate = {name: ate_rmse(seq.gt, r.trajectory) for name, r in
           (("network", network), ("fused", fused), ("imu", imu))}
    assert ate["fused"] < 0.8 * ate["network"], ate
    assert ate["fused"] < 0.35 * ate["imu"], ate
    assert fused.stats["gated"] == 0 and fused.stats["accepted"] == len(seq) - 1
    assert ate_rmse(seq.gt, fused.smoothed) <= ate["fused"] * 1.05


def test_fused_nearly_exact_measurements_follow_the_truth(seq, graph_cfg):
    fused = run_sequence(seq, "fused", graph_config=graph_cfg, source=OracleSource(seq, 1e-4, 1e-5, seed=2))
    step = rpe(seq.gt, fused.trajectory)
    assert step.trans_m < 0.01 and step.rot_deg < 0.01
    # covariances are reported for every frame and are positive definite
    assert np.all(np.linalg.eigvalsh(fused.cov_pose_body) > 0)


def test_outliers_are_gated(seq, graph_cfg):
    rng = np.random.default_rng(3)
    bad = set(rng.choice(np.arange(5, len(seq)), size=6, replace=False).tolist())

    def corrupt(k, pose6, var):
        if k in bad:
            pose6 = pose6 + np.array([1.5, 0.0, 2.0, 0.0, 0.3, 0.0])
        return pose6, var

    fused = run_sequence(seq, "fused", graph_config=graph_cfg, source=OracleSource(seq, 0.03, 0.002, seed=4),
                         measurement_filter=corrupt)
    rejected = {int(j) for i, j, m2, ok in fused.gate_log if not ok}
    assert rejected == bad


@pytest.fixture(scope="module")
def tiny_checkpoint(synthetic, tmp_path_factory):
    from test_training import TINY_MODEL
    from hybrid_vio.training import train
    work = tmp_path_factory.mktemp("tiny")
    (work / "tiny.yaml").write_text(TINY_MODEL)
    (work / "train.yaml").write_text("model_config: tiny.yaml\ntrain_seqs: ['00']\nval_seqs: ['01']\nepochs: 1\n"
                                     "batch_size: 8\n")
    train(work / "train.yaml", synthetic, work / "run", show_progress=False)
    return work / "run" / "checkpoints" / "best.pt"


def test_run_writes_trajectories_covariances_and_summary(synthetic, tiny_checkpoint, tmp_path, capsys):
    out = tmp_path / "fused"
    assert main(["run", "--data", str(synthetic), "--seq", "01", "--checkpoint", str(tiny_checkpoint),
                 "--mode", "fused", "--out", str(out), "--no-progress"]) == 0
    seq = load_kitti_odometry(synthetic, "01")
    kitti = np.array(file_interface.read_kitti_poses_file(str(out / "trajectory_kitti.txt")).poses_se3)
    tum = file_interface.read_tum_trajectory_file(str(out / "trajectory.tum"))
    assert kitti.shape == (len(seq), 4, 4)
    np.testing.assert_allclose(np.array(tum.poses_se3), kitti, atol=1e-6)
    np.testing.assert_allclose(tum.timestamps, seq.cam_t_s, atol=1e-6)
    cov = np.load(out / "covariances.npz")
    assert cov["cov_pose_body_rot_trans"].shape == (len(seq), 6, 6)
    assert cov["network_var_pose6"].shape == (len(seq) - 1, 6)
    summary = json.loads((out / "summary.json").read_text())
    for key in ("frames_per_s", "real_time_factor", "gated", "accepted"):
        assert key in summary["stats"]
    assert summary["metrics"]["ate_m"] == pytest.approx(ate_rmse(seq.gt, _read(out / "trajectory_kitti.txt", seq)))
    assert "network_covariance" in summary


def _read(path, seq):
    from hybrid_vio.formats import read_trajectory
    return read_trajectory(path, "kitti", seq.cam_t_s)


@pytest.mark.slow  # about 7 s (CI's demo runs compare with its plots too)
def test_compare_json_and_plots(synthetic, tiny_checkpoint, tmp_path, capsys):
    assert main(["compare", "--data", str(synthetic), "--seqs", "00", "01", "--checkpoint", str(tiny_checkpoint),
                 "--out", str(tmp_path), "--json"]) == 0
    report = json.loads(capsys.readouterr().out)  # exactly one JSON object on stdout
    for mode in ("network", "fused", "imu"):
        assert set(report[mode]) >= {"t_rel_pct", "r_rel_deg_per_100m"}
        assert set(report["per_seq"]["00"][mode]) >= {"t_rel_pct", "r_rel_deg_per_100m", "ate_m", "hpe_m"}
    assert report["fused"]["ate_m"] == pytest.approx(np.mean([report["per_seq"][s]["fused"]["ate_m"]
                                                              for s in ("00", "01")]))
    for plot in report["plots"]:
        assert open(plot, "rb").read(8) == b"\x89PNG\r\n\x1a\n"


@pytest.mark.slow  # about 3.3 s: the clip in three modes
def test_run_on_euroc(euroc_clip_dir, tiny_checkpoint, tmp_path, capsys):
    out = tmp_path / "euroc"
    assert main(["run", "--data", str(euroc_clip_dir), "--checkpoint", str(tiny_checkpoint), "--mode", "fused",
                 "--out", str(out), "--no-progress"]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["stats"]["frames"] == 185 and summary["metrics"]["ate_m"] is not None
    # no devkit segment in 9 s of flight: run's line gives ATE and RPE instead of t_rel
    line = capsys.readouterr().out.splitlines()[0]
    m = summary["metrics"]
    assert "t_rel" not in line and f"ATE {m['ate_m']:.3f} m" in line and f"RPE {m['rpe_trans_m']:.4f} m" in line


def test_imu_mode_needs_no_checkpoint_and_network_mode_does(synthetic, tmp_path, capsys):
    assert main(["run", "--data", str(synthetic), "--seq", "01", "--mode", "imu", "--out", str(tmp_path / "i"),
                 "--no-progress"]) == 0
    assert main(["run", "--data", str(synthetic), "--seq", "01", "--mode", "network", "--out",
                 str(tmp_path / "n"), "--no-progress"]) == 2
    assert "needs --checkpoint" in capsys.readouterr().err
    assert main(["run", "--data", str(synthetic), "--seq", "07", "--mode", "imu", "--out", str(tmp_path / "x")]) == 2


def test_every_mode_cuts_the_networks_pairs_at_the_sequences_imu_gap_rule(seq, graph_cfg, tiny_checkpoint):
    """A given graph config with its own imu_gap_s: the network source's pairs follow the loaders' rule for the
    sequence's IMU rate in network mode as in fused mode (so that cached outputs replay as the run made them);
    network mode keeps the config as given (it has no graph)."""
    import dataclasses

    from hybrid_vio.checkpoint import load_network
    from hybrid_vio.pipeline import _graph_config_and_source
    from hybrid_vio.sanitize import imu_gap_threshold_s
    rule = imu_gap_threshold_s(seq.imu_period_s)
    own = dataclasses.replace(graph_cfg, imu_gap_s=30 * rule)
    net = load_network(tiny_checkpoint)
    for mode in ("network", "fused"):
        config, source = _graph_config_and_source(seq, mode, net, None, own)
        assert source.front.imu_gap_s == pytest.approx(rule)
        assert config is own if mode == "network" else config.imu_gap_s == pytest.approx(rule)


def test_network_mode_with_a_given_source_reads_no_graph_config(seq, monkeypatch):
    """Network mode has no graph, and a given source has its pairs already: no graph YAML is read, and both come
    back as given (before, the sequence's default config was loaded and thrown away)."""
    from hybrid_vio import pipeline

    def refuse(path):
        raise AssertionError(f"read {path}")
    monkeypatch.setattr(pipeline, "load_graph_config", refuse)
    given = object()
    assert pipeline._graph_config_and_source(seq, "network", None, given, None) == (None, given)
    with pytest.raises(AssertionError, match="read"):  # the fused mode needs the sequence's default
        pipeline._graph_config_and_source(seq, "fused", None, given, None)


def test_blinded_frames_get_no_measurement(synthetic):
    from hybrid_vio.front_end import image_has_content
    seq = load_kitti_odometry(synthetic, "00")
    frames = [seq.images.read(k) for k in range(0, len(seq), 5)]
    assert all(image_has_content(im) for im in frames)  # every rendered frame passes
    assert not image_has_content(np.zeros_like(frames[0]))
    assert not image_has_content(np.full_like(frames[0], 255))
    assert not image_has_content(np.clip(frames[0].astype(int) * 8, 0, 255).astype(np.uint8))  # overexposed
    assert not image_has_content(np.full_like(frames[0], 128))


def test_the_content_check_can_be_left_to_the_network(synthetic, tiny_checkpoint):
    """With content_check=False a black frame reaches the network (a measurement for its pairs); with the default
    check its two pairs get none."""
    from hybrid_vio import faults as F
    from hybrid_vio.pipeline import NetworkSource
    from hybrid_vio.checkpoint import load_network
    net = load_network(tiny_checkpoint)
    seq = F.blackout(load_kitti_odometry(synthetic, "00"), 1.0, 0.05)  # frame 10 only
    black = [k for k in range(len(seq)) if not seq.images.read(k).any()]
    assert black == [10]
    checked, unchecked = NetworkSource(net, seq), NetworkSource(net, seq, content_check=False)
    got_checked = [checked.measure(k) is not None for k in range(1, 13)]
    got_unchecked = [unchecked.measure(k) is not None for k in range(1, 13)]
    assert got_unchecked == [True] * 12
    assert got_checked == [k not in (10, 11) for k in range(1, 13)] and checked.blinded == 1


def test_compare_json_stays_one_object_when_frames_are_skipped(synthetic, tiny_checkpoint, tmp_path, capsys):
    import shutil
    data = tmp_path / "data"
    shutil.copytree(synthetic, data)
    for k in (10, 20, 30, 40):
        (data / "sequences" / "01" / "image_0" / f"{k:06d}.png").unlink()
    assert main(["compare", "--data", str(data), "--seqs", "01", "--checkpoint", str(tiny_checkpoint), "--json"]) == 0
    captured = capsys.readouterr()
    assert json.loads(captured.out)["per_seq"]["01"]["network"]["segments"] == 0  # stdout is only the JSON object
    # one warning for the sequence, not one per frame and mode: count and first examples
    warnings = [line for line in captured.err.splitlines() if line.startswith("warning: ") and "image" in line]
    assert len(warnings) == 1, captured.err
    assert "sequence 01: 4 frame(s) have no image file (dropped by the camera or the data set): no relative pose " \
           "spans them" in warnings[0]
    assert "000010.png, frame 10" in warnings[0] and ", ..." in warnings[0]


def test_provisional_estimates_reach_the_caller_and_not_the_trajectory(seq, graph_cfg):
    """run_sequence with on_provisional: a moving start over 4 s with provisional estimates from 1 s; every frame
    before the start gets one, in frame order, and the trajectory is that of the same run without them."""
    import dataclasses
    cfg = dataclasses.replace(graph_cfg, init=dataclasses.replace(
        graph_cfg.init, moving_window_s=4.0, moving_min_window_s=1.0, moving_max_window_s=6.0))
    plain = run_sequence(seq, "fused", graph_config=cfg, source=OracleSource(seq, 0.03, 0.002, seed=1),
                         init="moving")
    got = []
    fused = run_sequence(seq, "fused", graph_config=cfg, source=OracleSource(seq, 0.03, 0.002, seed=1),
                         init="moving", on_provisional=lambda k, est: got.append((k, est.t_s)))
    start = int(np.searchsorted(seq.cam_t_s, seq.cam_t_s[0] + 4.0 - 1e-6))
    assert got == [(k, seq.cam_t_s[k]) for k in range(start)] and start > 30
    np.testing.assert_array_equal(fused.trajectory.poses, plain.trajectory.poses)
    np.testing.assert_array_equal(fused.cov_pose_body, plain.cov_pose_body)


def test_a_graph_that_diverges_is_named_by_sequence_mode_and_frame(seq, graph_cfg):
    """With a bias limit that the graph's ordinary estimate passes (1e-4 m/s^2, for the test), run_sequence says
    which sequence, mode and frame diverged: a compare or a benchmark runs many."""
    import dataclasses
    from hybrid_vio.errors import GraphDiverged
    cfg = dataclasses.replace(graph_cfg, max_accel_bias_m_s2=1e-4)
    with pytest.raises(GraphDiverged, match=r"^frame \d+: sequence 00, fused mode: the graph diverged after a known "
                                            r"start, the estimate ran away at frame \d+ of the graph .* accelerometer "
                                            r"bias .* beyond max_accel_bias_m_s2 = 0\.0001; no later estimate"):
        run_sequence(seq, "fused", graph_config=cfg, source=OracleSource(seq, 0.03, 0.002, seed=1))


def test_a_run_that_diverges_can_keep_the_frames_before_it(seq, graph_cfg):
    """partial_on_divergence: the result holds frames 0..k-1 before the frame k that diverged, each with the
    online estimate the full run gave it up to there, and says where and why; the diverged window's frames take
    their online estimate as the smoothed one."""
    import dataclasses
    from hybrid_vio.errors import GraphDiverged
    cfg = dataclasses.replace(graph_cfg, max_accel_bias_m_s2=0.1)  # passed at frame 21
    with pytest.raises(GraphDiverged) as raised:
        run_sequence(seq, "fused", graph_config=cfg, source=OracleSource(seq, 0.03, 0.002, seed=1))
    k = raised.value.frame
    seen = {}  # frame -> the graph's online T_world_body
    part = run_sequence(seq, "fused", graph_config=cfg, source=OracleSource(seq, 0.03, 0.002, seed=1),
                        partial_on_divergence=True,
                        on_frame=lambda j, graph: seen.setdefault(j, graph.latest.T_world_body))
    d = part.stats["diverged"]
    assert d["frame"] == k and d["frames_kept"] == k == len(part.trajectory) == part.stats["frames"]
    assert d["frames_in_sequence"] == len(seq) and "beyond max_accel_bias_m_s2 = 0.1" in d["why"] and k > 10
    np.testing.assert_array_equal(part.trajectory.t_s, seq.cam_t_s[:k])
    T_body_cam = np.linalg.inv(seq.calib.T_cam_imu)
    assert sorted(seen) == list(range(k))
    np.testing.assert_allclose(part.trajectory.poses, np.stack([seen[j] for j in range(k)]) @ T_body_cam, atol=1e-6)
    assert part.net_pose6.shape == (k - 1, 6) and part.cov_pose_body.shape == (k, 6, 6)
    assert 0 < d["smoothed_from_online"] <= k and np.isfinite(part.smoothed.poses).all()  # the window's frames
    last = slice(k - d["smoothed_from_online"], k)
    np.testing.assert_array_equal(part.smoothed.poses[last], part.trajectory.poses[last])
    assert (part.gate_log[:, :2] < k).all()


def test_a_divergence_inside_a_starts_replay_keeps_the_frames_estimated_before_it(seq, graph_cfg):
    """A moving start replays its window inside a later frame's push, and the replay diverges: the run keeps the
    frames up to the first one without an estimate, not up to the push; fewer than `pipeline.MIN_ESTIMATES_KEPT` (3)
    estimates, as after a divergence at frame 2, or at frame 4 of a start made at frame 3 (frames 0-2 without
    relative poses, filled with its pose), raise the divergence itself."""
    import dataclasses
    from hybrid_vio.errors import GraphDiverged
    cfg = dataclasses.replace(graph_cfg, max_accel_bias_m_s2=0.02)  # passed at frame 5, in the replay
    part = run_sequence(seq, "fused", graph_config=cfg, source=OracleSource(seq, 0.03, 0.002, seed=1),
                        init="moving", partial_on_divergence=True)
    d = part.stats["diverged"]
    assert d["frames_kept"] == 5 < d["frame"] and "after a moving start" in d["why"]
    assert len(part.trajectory) == 5 and np.isfinite(part.trajectory.poses).all()
    cfg = dataclasses.replace(graph_cfg, max_accel_bias_m_s2=3e-3)  # passed at frame 2
    with pytest.raises(GraphDiverged, match=r"^frame 2: sequence 00, fused mode: the graph diverged"):
        run_sequence(seq, "fused", graph_config=cfg, source=OracleSource(seq, 0.03, 0.002, seed=1),
                     partial_on_divergence=True)
    cfg = dataclasses.replace(graph_cfg, max_accel_bias_m_s2=3e-4)
    with pytest.raises(GraphDiverged, match="after a moving start"):
        run_sequence(seq, "fused", graph_config=cfg, source=OracleSource(seq, 0.03, 0.002, seed=1), init="moving",
                     partial_on_divergence=True, measurement_filter=lambda k, p, v: None if k <= 3 else (p, v))


def test_run_writes_what_came_before_a_divergence_and_fails_in_one_line(synthetic, seq, tmp_path, capsys):
    """The files hold frames 0..k-1, and summary.json scores them: its ATE (a ground-truth start: no alignment)
    is the RMS of trajectory_kitti.txt's positions against the ground truth's first k."""
    from hybrid_vio.cli import main
    from hybrid_vio.formats import read_tum
    from hybrid_vio.resources import config_path
    cfg = tmp_path / "speed_limit.yaml"
    # 13.3 m/s at the start, 13.4 at frame 57 of the truth: the IMU-only estimate passes 13.4 m/s at frame 43
    cfg.write_text(config_path("graph/synthetic.yaml").read_text() + "max_speed_m_s: 13.4\n")
    out = tmp_path / "run"
    rc = main(["run", "--data", str(synthetic), "--seq", "00", "--mode", "imu", "--graph-config", str(cfg),
               "--out", str(out)])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and err[-1].startswith("hybrid-vio run: error: frame ")
    assert "beyond max_speed_m_s = 13.4" in err[-1] and f"are written to {out} (summary.json" in err[-1]
    summary = json.loads((out / "summary.json").read_text())
    k = summary["stats"]["diverged"]["frame"]
    assert summary["stats"]["diverged"]["frames_kept"] == k > 10 and f"frames 0-{k - 1} are written" in err[-1]
    assert summary["sequence"] == f"00[0:{k}]"
    positions = np.loadtxt(out / "trajectory_kitti.txt").reshape(-1, 3, 4)[:, :, 3]
    assert len(positions) == k == len(read_tum(out / "trajectory.tum")) == len(np.load(out / "covariances.npz")["t_s"])
    rms = np.sqrt(np.mean(np.sum((positions - seq.gt.poses[:k, :3, 3]) ** 2, axis=1)))
    assert summary["metrics"]["ate_m"] == pytest.approx(rms, rel=1e-6) and rms > 0


def _se3_aligned_rms(positions: np.ndarray, truth: np.ndarray) -> float:
    """RMS (m) of positions (N, 3) against truth (N, 3) after the best rotation and shift (Kabsch, by scipy)."""
    from scipy.spatial.transform import Rotation
    p, g = positions - positions.mean(axis=0), truth - truth.mean(axis=0)
    rotation, _ = Rotation.align_vectors(g, p)
    return float(np.sqrt(np.mean(np.sum((rotation.apply(p) - g) ** 2, axis=1))))


def _bias_limited(graph_cfg):
    import dataclasses
    return dataclasses.replace(graph_cfg, max_accel_bias_m_s2=0.1)  # the oracle's run passes it at frame 21


def test_a_run_with_restarts_is_split_by_world_each_on_the_truth_of_its_frames(seq, graph_cfg):
    """restart_on_divergence, at a bias limit that the oracle's graph passes again and again: world 0 is the run
    that partial_on_divergence keeps, to the bit; each later world is a moving start ('auto' after the ground-truth
    one) after the frame that diverged, up to its own divergence or the stream's end, the worlds in order and
    apart; each lies on the ground truth of its frames after an SE(3) alignment (Kabsch by scipy: within 0.5% of
    its path); stats.worlds names them all. Without a divergence, restarts change nothing; network mode has no
    graph to restart."""
    from hybrid_vio.errors import HybridVioError
    cfg = _bias_limited(graph_cfg)
    part = run_sequence(seq, "fused", graph_config=cfg, source=OracleSource(seq, 0.03, 0.002, seed=1),
                        partial_on_divergence=True)
    seen = {}  # frame -> (T_world_body, cov_pose) of the graph's online estimate, at frames it ends an update on
    first = run_sequence(seq, "fused", graph_config=cfg, source=OracleSource(seq, 0.03, 0.002, seed=1),
                         restart_on_divergence=True,
                         on_frame=lambda j, graph: seen.setdefault(j, (graph.latest.T_world_body,
                                                                       graph.latest.cov_pose)))
    oracle = OracleSource(seq, 0.03, 0.002, seed=1)
    measured = np.array([oracle.measure(k)[0] for k in range(1, len(seq))])  # drawn in the order the run drew them
    T_body_cam = np.linalg.inv(seq.calib.T_cam_imu)
    runs, worlds = [first, *first.next_worlds], first.stats["worlds"]
    assert [r.world for r in runs] == [w["world"] for w in worlds] == list(range(len(worlds))) and len(runs) >= 3
    np.testing.assert_array_equal(first.trajectory.poses, part.trajectory.poses)
    np.testing.assert_array_equal(first.smoothed.poses, part.smoothed.poses)
    for key in ("frame", "frames_kept", "smoothed_from_online"):
        assert first.stats["diverged"][key] == part.stats["diverged"][key]
    for run, world, following in zip(runs, worlds, [*worlds[1:], None]):
        a, b = world["frames"][0], world["frames"][1] + 1
        assert run.first_frame == a and run.stats["first_frame"] == a and run.stats["worlds"] == worlds
        np.testing.assert_array_equal(run.trajectory.t_s, seq.cam_t_s[a:b])
        np.testing.assert_array_equal(run.net_pose6, measured[a:b - 1])
        updates = [k for k in seen if a <= k < b]
        assert len(updates) > (b - a) // 2  # a moving start's replay ends one update over many frames
        np.testing.assert_allclose(run.trajectory.poses[[k - a for k in updates]],
                                   np.stack([seen[k][0] for k in updates]) @ T_body_cam, atol=1e-6)
        np.testing.assert_array_equal(run.cov_pose_body[[k - a for k in updates]],
                                      np.stack([seen[k][1] for k in updates]))
        assert len(run.gate_log) and run.gate_log[:, :2].max() < b - a  # frames of the world, the kept ones
        if following is None:
            assert b == len(seq) and world["ended"] is None and "diverged" not in run.stats
        else:
            assert b <= world["diverged_at_frame"] < following["frames"][0]
            assert run.stats["diverged"]["frame"] == world["diverged_at_frame"]
            assert "beyond max_accel_bias_m_s2 = 0.1" in world["ended"] == run.stats["diverged"]["why"]
        truth = seq.gt.poses[a:b, :3, 3]
        path_m = np.sum(np.linalg.norm(np.diff(truth, axis=0), axis=1))
        assert _se3_aligned_rms(run.trajectory.poses[:, :3, 3], truth) < 0.005 * path_m
        if run.world:
            assert world["start"] == "moving" == run.stats["init"]["used"] and run.stats["init"]["requested"] == "auto"
    plain = run_sequence(seq, "fused", graph_config=graph_cfg, source=OracleSource(seq, 0.03, 0.002, seed=1))
    again = run_sequence(seq, "fused", graph_config=graph_cfg, source=OracleSource(seq, 0.03, 0.002, seed=1),
                         restart_on_divergence=True)
    np.testing.assert_array_equal(plain.trajectory.poses, again.trajectory.poses)
    assert "worlds" not in again.stats and again.next_worlds == ()
    for mode in ("network", "imu"):
        with pytest.raises(HybridVioError, match="needs fused mode"):
            run_sequence(seq, mode, source=OracleSource(seq), restart_on_divergence=True)


class _CountingOracle(OracleSource):
    """The oracle, counting every pair it measures as a frame without content (as NetworkSource counts those it
    refuses): a count whose share of each world the test knows."""
    blinded = 0

    def measure(self, k: int):
        self.blinded += 1
        return super().measure(k)


def test_each_world_of_a_run_with_restarts_has_its_own_timing_and_counts(seq, graph_cfg):
    """The worlds' wall times are their own: each positive, their sum within the run's wall time as the test
    measures it, frames_per_s and real_time_factor of the world's frames over it; the source's counts are those of
    the world's frames (the counting oracle: one per pair measured, pairs k = first..last, k > 0), as a run cut
    short by a divergence has its kept frames'."""
    import time
    start = time.perf_counter()
    first = run_sequence(seq, "fused", graph_config=_bias_limited(graph_cfg), source=_CountingOracle(seq, 0.03, 0.002,
                                                                                                     seed=1),
                         restart_on_divergence=True)
    elapsed = time.perf_counter() - start
    runs = [first, *first.next_worlds]
    assert len(runs) >= 3
    walls = [run.stats["wall_s"] for run in runs]
    assert all(w > 0 for w in walls) and sum(walls) < elapsed
    for run in runs:
        a, n = run.first_frame, len(run.trajectory)
        st = run.stats
        assert st["frames_per_s"] == pytest.approx((n - 1) / st["wall_s"])
        assert st["real_time_factor"] == pytest.approx((seq.cam_t_s[a + n - 1] - seq.cam_t_s[a]) / st["wall_s"])
        assert st["frames_without_content"] == len([k for k in range(a, a + n) if k > 0])
    plain = run_sequence(seq, "fused", graph_config=graph_cfg, source=_CountingOracle(seq, 0.03, 0.002, seed=1))
    assert plain.stats["frames_without_content"] == len(seq) - 1  # a run without worlds: the whole run's
    part = run_sequence(seq, "fused", graph_config=_bias_limited(graph_cfg),
                        source=_CountingOracle(seq, 0.03, 0.002, seed=1), partial_on_divergence=True)
    assert "diverged" in part.stats and part.stats["frames_without_content"] == len(part.trajectory) - 1  # its own


def test_a_world_that_ends_in_a_replay_is_timed_to_the_step_that_made_its_estimates(seq, graph_cfg, monkeypatch):
    """The first graph diverging on its 30th frame and the second on the 3rd of its start's replay: world 1's
    estimates all come in a later frame's step than its frames'. On a clock that counts the steps (frame k's IMU
    and push), each world's wall_s runs from the end of the step before its first frame to the end of the step that
    delivered its last estimate (recorded here as each estimate is handed over), or to the run's end for the world
    that reaches the last frame; a world starts no earlier than the world before ended (world 2's first frames
    came while world 1's replay waited), so that no step counts twice."""
    import types

    from test_online_init import _failing_graph

    from hybrid_vio import pipeline
    from hybrid_vio.online import OnlineVio
    clock, delivered = [0], {}
    push_frame, emit = OnlineVio.push_frame, OnlineVio._emit
    _failing_graph(monkeypatch, {0: 30, 1: 3})

    def counted(self, *args, **kwargs):
        try:
            return push_frame(self, *args, **kwargs)
        finally:
            clock[0] += 1

    def recorded(self, est, keep=True):
        if est.initialized:
            delivered[(est.world, pipeline._frame_index(seq.cam_t_s, est.t_s))] = clock[0]
        return emit(self, est, keep)

    monkeypatch.setattr(OnlineVio, "push_frame", counted)
    monkeypatch.setattr(OnlineVio, "_emit", recorded)
    monkeypatch.setattr(pipeline, "time", types.SimpleNamespace(perf_counter=lambda: float(clock[0])))
    first = run_sequence(seq, "fused", graph_config=graph_cfg, source=OracleSource(seq, 0.03, 0.002, seed=1),
                         restart_on_divergence=True)
    runs, n, since = [first, *first.next_worlds], len(seq), 0
    assert [r.world for r in runs] == [0, 1, 2] and len(runs[1].trajectory) == 3
    for run in runs:
        a, b = run.first_frame, run.first_frame + len(run.trajectory)
        last_step = max(step for (world, k), step in delivered.items() if world == run.world and a <= k < b)
        end = n if b == n or last_step >= n else last_step + 1
        assert run.stats["wall_s"] == end - max(a, since), run.world
        since = end
    assert max(step for (world, _), step in delivered.items() if world == 1) > runs[1].first_frame + 2  # a replay
    assert sum(run.stats["wall_s"] for run in runs) <= n  # no step counted twice


def _run_with_the_oracle(monkeypatch, graph_config) -> None:
    """`run` and `compare` with the oracle (seed 1) in place of any network, and graph_config in place of any."""
    from hybrid_vio import reporting
    real = reporting.run_sequence

    def with_oracle(s, mode, **kwargs):
        return real(s, mode, **{**kwargs, "model": None, "source": OracleSource(s, 0.03, 0.002, seed=1),
                                "graph_config": graph_config})
    monkeypatch.setattr(reporting, "run_sequence", with_oracle)
    monkeypatch.setattr(reporting, "_model", lambda checkpoint, device="cpu": None)


def _graph_finalize_diverges(monkeypatch) -> None:
    """Every graph's finalize() raises EstimatorDiverged, as a smoothed estimate that runs away in the last window."""
    from graph.estimator import EstimatorDiverged, SlidingWindowEstimator

    def finalize(self):
        raise EstimatorDiverged("a smoothed estimate ran away (by the test)")
    monkeypatch.setattr(SlidingWindowEstimator, "finalize", finalize)


def test_restarts_and_a_divergence_at_the_streams_end(seq, graph_cfg, monkeypatch):
    """The last graph diverging at finalize() (restarts only log it): a run without a restart on the way keeps all
    frames as a run without restarts does, stats.diverged at the stream's end (frame None) and the last window's
    smoothed estimates its online ones; with restarts, so does the last world, and stats.worlds says so."""
    _graph_finalize_diverges(monkeypatch)
    plain = run_sequence(seq, "fused", graph_config=graph_cfg, source=OracleSource(seq, 0.03, 0.002, seed=1),
                         partial_on_divergence=True)
    asked = run_sequence(seq, "fused", graph_config=graph_cfg, source=OracleSource(seq, 0.03, 0.002, seed=1),
                         partial_on_divergence=True, restart_on_divergence=True)
    d = asked.stats["diverged"]
    assert d["frame"] is None and d["frames_kept"] == len(seq) and "(at the stream's end)" in d["why"]
    assert d["why"] == plain.stats["diverged"]["why"]
    assert d["smoothed_from_online"] == plain.stats["diverged"]["smoothed_from_online"] > 0
    np.testing.assert_array_equal(asked.smoothed.poses, plain.smoothed.poses)
    np.testing.assert_array_equal(asked.trajectory.poses, plain.trajectory.poses)
    first = run_sequence(seq, "fused", graph_config=_bias_limited(graph_cfg),
                         source=OracleSource(seq, 0.03, 0.002, seed=1), restart_on_divergence=True)
    last, entry = first.next_worlds[-1], first.stats["worlds"][-1]
    assert entry["diverged_at_frame"] is None and entry["ended"].endswith("(at the stream's end)")
    assert last.stats["diverged"]["frame"] is None and last.stats["diverged"]["why"] == entry["ended"]
    assert 0 < last.stats["diverged"]["smoothed_from_online"] <= len(last.trajectory)  # its window: all 26
    assert np.isfinite(last.smoothed.poses).all()


@pytest.mark.parametrize("refused", ["once", "always"])
def test_a_start_refused_after_a_restart_is_tried_again_with_the_next_frames(seq, graph_cfg, monkeypatch, caplog,
                                                                             refused):
    """The first restart's graph refusing its start (StartRefused at that push, as a still start's gyro bias beyond
    its limits): the run goes on, with one warning, and the next frames make a new moving start, a second
    later than without the refusal (its frames were used); refused every time, world 0 is kept, and world 1's
    entry says it had no start and why."""
    import logging
    from hybrid_vio.errors import StartRefused
    from hybrid_vio.online import OnlineVio
    cfg = _bias_limited(graph_cfg)
    unrefused = run_sequence(seq, "fused", graph_config=cfg, source=OracleSource(seq, 0.03, 0.002, seed=1),
                             restart_on_divergence=True).stats["worlds"]
    new_graph, made = OnlineVio._new_graph, []

    def refusing(self, *args, **kwargs):
        made.append(1)
        if len(made) == 2 or (refused == "always" and len(made) > 2):
            raise StartRefused("the start at t=2.2 s cannot be used: refused (by the test)")
        return new_graph(self, *args, **kwargs)
    monkeypatch.setattr(OnlineVio, "_new_graph", refusing)
    with caplog.at_level(logging.WARNING, logger="hybrid_vio.pipeline"):
        first = run_sequence(seq, "fused", graph_config=cfg, source=OracleSource(seq, 0.03, 0.002, seed=1),
                             restart_on_divergence=True)
    worlds = first.stats["worlds"]
    assert worlds[0] == unrefused[0] and first.stats["diverged"]["frames_kept"] == 21 == len(first.trajectory)
    assert caplog.text.count("world 1 waits for a start the data allows (the start at t=2.2 s cannot be used") == 1
    if refused == "once":
        assert worlds[1]["start"] == "moving" and worlds[1]["frames"][0] >= unrefused[1]["frames"][0] + 10
        assert first.next_worlds[0].first_frame == worlds[1]["frames"][0]
    else:
        assert len(made) > 10 and first.next_worlds == () and worlds[1] == {
            "world": 1, "start": None, "frames": None, "diverged_at_frame": None, "ended": None,
            "how": "the start at t=2.2 s cannot be used: refused (by the test)"}


def test_bad_input_while_a_restart_waits_for_its_start_is_raised_all_the_same(seq, graph_cfg):
    """Only a refused start lets the run go on while a world waits for its start: a measurement with a variance of
    0 at frame 27, while world 1 aligns frames 22-32, fails the run as it does in a running world."""
    from hybrid_vio.errors import HybridVioError

    def zero_variance_at(frame):
        return lambda k, pose6, var: (pose6, np.zeros(6) if k == frame else var)
    for frame in (10, 27):
        with pytest.raises(HybridVioError, match="variances must be positive"):
            run_sequence(seq, "fused", graph_config=_bias_limited(graph_cfg), restart_on_divergence=True,
                         source=OracleSource(seq, 0.03, 0.002, seed=1), measurement_filter=zero_variance_at(frame))


def test_a_run_whose_every_world_diverges_too_soon_fails_as_one_without_restarts(synthetic, graph_cfg, tmp_path,
                                                                                 monkeypatch, capsys):
    """Every graph diverging on its second frame (by the test): no world keeps 3 estimates, so `run
    --restart-on-divergence` ends as a run without restarts that diverged too soon: one line naming the first
    divergence, exit 2, and a folder used before left with that run's summary.json only."""
    from graph.estimator import EstimatorDiverged, SlidingWindowEstimator
    real_add = SlidingWindowEstimator.add_frame

    def add_frame(self, *args, **kwargs):
        self.calls_by_the_test = getattr(self, "calls_by_the_test", 0) + 1
        if self.calls_by_the_test == 2:
            raise EstimatorDiverged("the estimate ran away (by the test)")
        return real_add(self, *args, **kwargs)
    _run_with_the_oracle(monkeypatch, graph_cfg)
    out = tmp_path / "run"
    args = ["run", "--data", str(synthetic), "--seq", "00", "--out", str(out), "--no-progress", "--checkpoint", "u.pt"]
    assert main(args) == 0 and (out / "trajectory.tum").is_file()
    (out / "world_1").mkdir()
    (out / "world_1" / "trajectory.tum").write_text("")  # as an earlier run with restarts left it
    monkeypatch.setattr(SlidingWindowEstimator, "add_frame", add_frame)
    capsys.readouterr()
    assert main([*args, "--restart-on-divergence"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert any("starting again, in world 2" in line for line in err)
    assert err[-1].startswith("hybrid-vio run: error: frame 2: sequence 00, fused mode: the graph diverged after a "
                              "known start, the estimate ran away (by the test); no world of the run's ")
    assert err[-1].endswith(f"kept 3 estimates; no frames kept ({out / 'summary.json'}: stats.diverged)")
    assert sorted(p.name for p in out.iterdir()) == ["summary.json"]
    assert json.loads((out / "summary.json").read_text())["stats"]["diverged"]["frame"] == 2


def test_run_with_restarts_writes_each_world_in_its_folder(synthetic, seq, graph_cfg, tmp_path, monkeypatch, capsys):
    """`run --restart-on-divergence` (the oracle in place of the network, at the bias limit above): world 0's files
    in OUT, world N's in OUT/world_N, each summary.json scoring its own frames (its SE(3)-aligned ATE that of its
    trajectory file against those frames' ground truth, by hand) and naming every world; exit 0 and a line that
    says where each world ended. A run without restarts into the same folder removes the world folders' run files
    (a file of the user's there stays)."""
    _run_with_the_oracle(monkeypatch, _bias_limited(graph_cfg))
    out = tmp_path / "run"
    args = ["run", "--data", str(synthetic), "--seq", "00", "--out", str(out), "--no-progress"]
    assert main([*args, "--checkpoint", "unused.pt", "--restart-on-divergence"]) == 0
    printed = capsys.readouterr().out.splitlines()
    worlds = json.loads((out / "summary.json").read_text())["stats"]["worlds"]
    assert len(worlds) >= 3 and printed[-1].startswith(f"restarted {len(worlds) - 1} time(s) after a divergence: "
                                                       f"world 0 (frames 0-{worlds[0]['frames'][1]}, diverged at "
                                                       f"frame {worlds[0]['diverged_at_frame']}); world 1 (frames ")
    for world in worlds:
        folder = out if world["world"] == 0 else out / f"world_{world['world']}"
        summary = json.loads((folder / "summary.json").read_text())
        a, b = world["frames"][0], world["frames"][1] + 1
        assert summary["sequence"] == f"00[{a}:{b}]" and summary["stats"]["worlds"] == worlds
        assert f"written to {folder}" in printed
        positions = np.loadtxt(folder / "trajectory_kitti.txt").reshape(-1, 3, 4)[:, :, 3]
        assert len(positions) == b - a == len(np.load(folder / "covariances.npz")["t_s"])
        rms = _se3_aligned_rms(positions, seq.gt.poses[a:b, :3, 3])
        assert summary["metrics"]["ate_se3_m"] == pytest.approx(rms, rel=1e-6)
    (out / "world_1" / "notes.txt").write_text("mine")
    assert main(args + ["--checkpoint", "unused.pt"]) == 2  # diverges at frame 21, no restart
    assert [p.name for p in (out / "world_1").iterdir()] == ["notes.txt"] and not (out / "world_2").exists()


def test_the_run_commands_modes_and_starts_are_the_streams():
    """`hybrid-vio run` spells its choices out (its parser does not import the streaming code): they must be
    OnlineVio's."""
    from hybrid_vio.commands.run import RUN_INITS, RUN_MODES
    from hybrid_vio.online import INIT_MODES, MODES
    assert RUN_MODES == MODES and RUN_INITS == ("gt",) + INIT_MODES


def test_run_restarts_in_fused_mode_only(synthetic, tmp_path, capsys):
    """IMU-only mode could only restart from a still start, which an IMU at constant speed passes (the synthetic
    drive's IMU at 13 m/s does), and network mode has no graph: one line, exit 2, before any
    work."""
    out = tmp_path / "run"
    for mode in ("imu", "network"):
        assert main(["run", "--data", str(synthetic), "--seq", "00", "--mode", mode, "--out", str(out),
                     "--checkpoint", "x.pt", "--restart-on-divergence"]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert err == ["hybrid-vio run: error: --restart-on-divergence: restarting after a divergence needs fused "
                       "mode: network mode has no graph to diverge, and in IMU-only mode the new start could only "
                       "be a still one, which an IMU moving at constant speed passes (the new world would start at "
                       "zero velocity); fused mode's still test also asks the network's speed"]
    assert not out.exists()


@pytest.mark.slow  # about 6 s: two compares
def test_compare_goes_on_past_a_mode_that_diverges_and_fails_in_one_line(synthetic, seq, tiny_checkpoint, tmp_path,
                                                                        capsys):
    """The speed limit of the test above makes the IMU-only run diverge: compare still runs every mode, the
    network row and average are those of a compare without the limit, the IMU row scores the frames kept (its ATE
    against the ground truth by hand, as `run` writes them), its average is left out, and the command exits 2 in
    one line naming the run."""
    from hybrid_vio.cli import main
    from hybrid_vio.resources import config_path
    cfg = tmp_path / "speed_limit.yaml"
    cfg.write_text(config_path("graph/synthetic.yaml").read_text() + "max_speed_m_s: 13.4\n")
    out = tmp_path / "compare"
    rc = main(["compare", "--data", str(synthetic), "--seqs", "00", "--checkpoint", str(tiny_checkpoint),
               "--graph-config", str(cfg), "--out", str(out), "--no-progress"])
    captured = capsys.readouterr()
    report, err = json.loads((out / "compare.json").read_text()), captured.err.strip().splitlines()
    assert rc == 2 and err[-1].startswith("hybrid-vio compare: error: ")
    assert "sequence 00 imu mode, frames 0-" in err[-1]
    table = captured.out.splitlines()  # the table and its plots are printed before the error
    assert table[2].split()[5:7] == ["diverged", "-"] and table[-1].startswith("plot: ")
    assert any(line.startswith("diverged: sequence 00, imu mode: ") for line in table)
    imu = report["per_seq"]["00"]["imu"]
    k = imu["diverged"]["frames_kept"]
    assert k == imu["diverged"]["frame"] > 10 and "beyond max_speed_m_s = 13.4" in imu["diverged"]["why"]
    assert {"sequence": "00", "mode": "imu", **imu["diverged"]} in report["diverged"]
    assert report["imu"] == {**dict.fromkeys(report["network"]), "diverged_on": ["00"]}
    positions = np.loadtxt(out / "00" / "imu" / "trajectory_kitti.txt").reshape(-1, 3, 4)[:, :, 3]
    rms = np.sqrt(np.mean(np.sum((positions - seq.gt.poses[:k, :3, 3]) ** 2, axis=1)))
    assert len(positions) == k and imu["ate_m"] == pytest.approx(rms, rel=1e-6)
    assert main(["compare", "--data", str(synthetic), "--seqs", "00", "--checkpoint", str(tiny_checkpoint),
                 "--json", "--no-progress"]) == 0
    plain = json.loads(capsys.readouterr().out)
    assert plain["diverged"] == [] and "diverged" not in plain["per_seq"]["00"]["imu"]
    assert report["network"] == plain["network"]
    went_on = [m for m in ("network", "fused") if "diverged" not in report["per_seq"]["00"][m]]
    assert "network" in went_on and len(report["diverged"]) == 3 - len(went_on)
    for mode in went_on:  # the modes that did not diverge: as without the limit
        for key in ("t_rel_pct", "r_rel_deg_per_100m", "ate_m", "hpe_m", "step_error_pct", "segments"):
            assert report["per_seq"]["00"][mode][key] == plain["per_seq"]["00"][mode][key], (mode, key)
    for plot in report["plots"]:
        assert open(plot, "rb").read(8) == b"\x89PNG\r\n\x1a\n"


@pytest.mark.slow  # about 5 s: two compares
def test_compare_keeps_a_row_for_a_mode_that_diverged_with_nothing_to_keep(synthetic, tiny_checkpoint, tmp_path,
                                                                          monkeypatch):
    """A run that diverges before it has estimates enough to keep (`run_sequence` raises even with
    partial_on_divergence) gets a row without metrics that says where and why, and a folder with its summary only
    (one used again loses the earlier run's files); the other modes are scored and written as usual."""
    from hybrid_vio import reporting
    from hybrid_vio.errors import GraphDiverged
    real = reporting.run_sequence

    def imu_diverges_at_once(seq, mode, **kwargs):
        if mode == "imu":
            raise GraphDiverged("sequence 01, imu mode: the graph diverged (for the test)", frame=2)
        return real(seq, mode, **kwargs)
    out = tmp_path / "c"
    first = reporting.compare(synthetic, ["01"], str(tiny_checkpoint), out=out, progress=False)
    assert first["diverged"] == [] and (out / "01" / "imu" / "trajectory.tum").is_file()
    monkeypatch.setattr(reporting, "run_sequence", imu_diverges_at_once)
    report = reporting.compare(synthetic, ["01"], str(tiny_checkpoint), out=out, progress=False)  # the same folder
    imu = report["per_seq"]["01"]["imu"]
    assert imu["diverged"] == {"frame": 2, "frames_kept": 0, "frames_in_sequence": 81,
                               "why": "sequence 01, imu mode: the graph diverged (for the test)"}
    assert imu["t_rel_pct"] is imu["ate_m"] is None and report["imu"]["diverged_on"] == ["01"]
    # the earlier run's imu files are gone and its summary says why; the other modes are written as before
    assert sorted(p.name for p in (out / "01" / "imu").iterdir()) == ["summary.json"]
    written = json.loads((out / "01" / "imu" / "summary.json").read_text())["stats"]["diverged"]
    assert written == {**imu["diverged"], "smoothed_from_online": 0}  # the row keeps the keys a table needs
    assert report["per_seq"]["01"]["fused"]["ate_m"] == first["per_seq"]["01"]["fused"]["ate_m"] > 0
    assert "diverged" not in report["per_seq"]["01"]["fused"]
    assert json.loads((out / "compare.json").read_text())["diverged"] == report["diverged"]
    with pytest.raises(GraphDiverged, match=r"^1 run\(s\) diverged: sequence 01 imu mode, no frames of 81 kept "
                                            r"\(at frame 2\); .* \(.*compare\.json: 'diverged'\)$"):
        reporting.raise_for_divergence(report, out)
    table = reporting.format_compare_table(report).splitlines()
    assert ("diverged: sequence 01, imu mode: the graph diverged (for the test); no frames of 81 kept (at frame 2), "
            "its row has no figures, left out of the imu average") in table


def test_a_compare_stopped_half_way_leaves_no_earlier_report_beside_its_files(synthetic, tiny_checkpoint, tmp_path,
                                                                              monkeypatch):
    """compare.json is written once every run is done: a compare into a folder used before that stops half-way
    (Ctrl-C during its fused run) leaves no compare.json, where the earlier one would describe other runs than
    the network run's files just written beside it."""
    from hybrid_vio import reporting
    out = tmp_path / "c"
    reporting.compare(synthetic, ["01"], str(tiny_checkpoint), out=out, progress=False)
    assert (out / "compare.json").is_file()
    before = (out / "01" / "network" / "summary.json").stat().st_mtime_ns
    real = reporting.run_sequence

    def stopped_at_fused(seq, mode, **kwargs):
        if mode == "fused":
            raise KeyboardInterrupt
        return real(seq, mode, **kwargs)
    monkeypatch.setattr(reporting, "run_sequence", stopped_at_fused)
    with pytest.raises(KeyboardInterrupt):
        reporting.compare(synthetic, ["01"], str(tiny_checkpoint), out=out, progress=False)
    assert (out / "01" / "network" / "summary.json").stat().st_mtime_ns > before  # this run's, written
    assert not (out / "compare.json").exists()


def test_a_compare_refused_for_its_input_leaves_the_folder_as_it_was(synthetic, tiny_checkpoint, tmp_path):
    """Data that a mode cannot run on (no images for the network, no IMU for the graph modes) is refused before any
    run or file: an earlier compare's report and files stay as they were."""
    import shutil

    from hybrid_vio import reporting
    from hybrid_vio.errors import HybridVioError
    out = tmp_path / "c"
    reporting.compare(synthetic, ["01"], str(tiny_checkpoint), out=out, progress=False)
    files = {p: p.read_bytes() for p in out.rglob("*") if p.is_file()}
    for missing, refusal in (("image_0", "has no images"), ("imu", "needs IMU data")):
        data = tmp_path / f"without_{missing}"
        shutil.copytree(synthetic, data)
        shutil.rmtree(data / "sequences" / "01" / missing) if missing == "image_0" else \
            [p.unlink() for p in (data / "imu").glob("01.*")]
        with pytest.raises(HybridVioError, match=refusal):
            reporting.compare(data, ["01"], str(tiny_checkpoint), out=out, progress=False)
        assert {p: p.read_bytes() for p in out.rglob("*") if p.is_file()} == files


def test_run_into_a_folder_used_before_leaves_none_of_the_earlier_runs_files(synthetic, tiny_checkpoint, tmp_path,
                                                                             monkeypatch, capsys):
    """A network run after an imu run in one folder: no smoothed files (network mode has none), and its known start
    names no bias. A run that diverges before it has frames to keep: summary.json only, saying where and why."""
    from hybrid_vio import reporting
    from hybrid_vio.cli import main
    from hybrid_vio.errors import GraphDiverged
    out = tmp_path / "run"
    args = ["run", "--data", str(synthetic), "--seq", "01", "--out", str(out), "--no-progress"]
    assert main([*args, "--mode", "imu"]) == 0 and (out / "smoothed.tum").is_file()
    assert main([*args, "--mode", "network", "--checkpoint", str(tiny_checkpoint)]) == 0
    assert sorted(p.name for p in out.iterdir()) == ["covariances.npz", "summary.json", "trajectory.tum",
                                                     "trajectory_kitti.txt"]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["mode"] == "network" and summary["stats"]["init"]["how"] == "ground truth at frame 0"
    capsys.readouterr()

    def diverges_at_once(seq, mode, **kwargs):
        raise GraphDiverged("sequence 01, imu mode: the graph diverged (for the test)", frame=2)
    monkeypatch.setattr(reporting, "run_sequence", diverges_at_once)
    assert main([*args, "--mode", "imu"]) == 2
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert err == (f"hybrid-vio run: error: frame 2: sequence 01, imu mode: the graph diverged (for the test); no "
                   f"frames kept ({out / 'summary.json'}: stats.diverged)")
    assert [p.name for p in out.iterdir()] == ["summary.json"]
    assert json.loads((out / "summary.json").read_text())["stats"]["diverged"] == {
        "frame": 2, "frames_kept": 0, "frames_in_sequence": 81, "smoothed_from_online": 0,
        "why": "sequence 01, imu mode: the graph diverged (for the test)"}


def test_a_run_in_its_own_world_leaves_the_unaligned_ate_and_horizontal_error_out_of_its_summary(seq, graph_cfg):
    """A moving start's world is gravity-aligned with the first camera at the origin, the ground truth's is KITTI's
    camera-0 world: ATE and horizontal error without alignment compare the two worlds, so summary.json has them
    null and says why; a ground-truth start keeps them."""
    from hybrid_vio.reporting import summarize
    own = summarize(seq, run_sequence(seq, "fused", graph_config=graph_cfg, init="moving",
                                      source=OracleSource(seq, 0.03, 0.002, seed=1)))
    assert own["metrics"]["ate_m"] is None and own["metrics"]["hpe_m"] is None
    assert own["metrics_smoothed"]["ate_m"] is None and own["metrics"]["ate_se3_m"] > 0
    assert "the moving start put the estimate in a world of its own" in own["unaligned_metrics"]
    # the 4-DoF ATE aligns the moving start's z-up world with the y-down ground truth's by the two up directions:
    # never below the SE(3) one (which holds every such alignment), and near it (0.41 against 0.58 m here)
    assert own["metrics"]["ate_se3_m"] <= own["metrics"]["ate_4dof_m"] < 2 * own["metrics"]["ate_se3_m"]
    known = summarize(seq, run_sequence(seq, "fused", graph_config=graph_cfg,
                                        source=OracleSource(seq, 0.03, 0.002, seed=1)))
    assert known["metrics"]["ate_m"] > 0 and known["metrics"]["hpe_m"] > 0 and "unaligned_metrics" not in known
    k = known["metrics"]
    assert k["ate_se3_m"] <= k["ate_4dof_m"] <= k["ate_m"]  # the identity is a 4-DoF alignment
    up = -seq.gravity_world_m_s2 / np.linalg.norm(seq.gravity_world_m_s2)
    assert own["up_directions"] == {"ground_truth": up.tolist(), "estimate": [0.0, 0.0, 1.0]}
    assert known["up_directions"] == {"ground_truth": up.tolist(), "estimate": up.tolist()}
    # network mode without a known start: the first camera's world, whose up nobody knows
    network = summarize(seq, run_sequence(seq, "network", init="auto", source=OracleSource(seq, 0.03, 0.002, seed=1)))
    assert network["stats"]["init"]["used"] == "identity"
    assert network["metrics"]["ate_4dof_m"] is None and network["up_directions"]["estimate"] is None
    assert network["metrics"]["ate_se3_m"] > 0



def test_compare_with_restarts_scores_world_0_in_its_row_and_each_world_on_its_own_frames(
        synthetic, seq, graph_cfg, tiny_checkpoint, tmp_path, monkeypatch, capsys):
    """`compare --restart-on-divergence` (the oracle in place of the network's relative poses, at the bias limit
    above): the fused run is the one `run_sequence(restart_on_divergence=True)` makes. Its row scores world 0 as a
    compare without restarts scores the frames before the divergence, and says restarted; report.restarted and the
    row's worlds name every world of stats.worlds, each world's figures those of its own frames (its SE(3)-aligned
    ATE from its trajectory file, by hand), world N's files in OUT/00/fused/world_N; the fused average is left
    out, nothing counts as diverged, and the command exits 0. The same compare without restarts into the same
    folder exits 2, with the same fused row, and removes the world folders."""
    from hybrid_vio import reporting
    real = reporting.run_sequence
    cfg = _bias_limited(graph_cfg)

    def with_oracle(s, mode, **kwargs):
        return real(s, mode, **{**kwargs, "model": None, "source": OracleSource(s, 0.03, 0.002, seed=1),
                                "graph_config": cfg})
    monkeypatch.setattr(reporting, "run_sequence", with_oracle)
    from hybrid_vio import plots
    figures, save = [], plots.save_figure
    monkeypatch.setattr(plots, "save_figure", lambda fig, path: (figures.append(fig), save(fig, path)))
    out = tmp_path / "compare"
    args = ["compare", "--data", str(synthetic), "--seqs", "00", "--checkpoint", str(tiny_checkpoint),
            "--out", str(out), "--no-progress"]
    assert main(args + ["--restart-on-divergence"]) == 0
    top, per_length = figures[0].axes[:2]  # the fused run has no error-per-length curve: imu keeps its colour
    colour = {line.get_label(): line.get_color() for line in top.lines}
    assert "fused (world 0: frames 0-" in " ".join(colour) and colour["imu"] == \
        {line.get_label(): line.get_color() for line in per_length.lines}["imu"]
    table = capsys.readouterr().out.splitlines()
    report = json.loads((out / "compare.json").read_text())
    fused = report["per_seq"]["00"]["fused"]
    worlds = fused["worlds"]
    ran = real(seq, "fused", graph_config=cfg, source=OracleSource(seq, 0.03, 0.002, seed=1),
               restart_on_divergence=True)
    assert len(worlds) >= 3 and [{k: w[k] for k in ran.stats["worlds"][0]} for w in worlds] == ran.stats["worlds"]
    assert report["diverged"] == [] and report["restarted"] == [{"sequence": "00", "mode": "fused", "worlds": worlds}]
    assert report["fused"]["diverged_on"] == ["00"] and report["fused"]["t_rel_pct"] is None
    assert fused["diverged"]["frames_kept"] == worlds[0]["frames"][1] + 1
    assert table[2].split()[3:5] == ["restarted", "-"]
    assert any(line.startswith(f"sequence 00 fused restarted {len(worlds) - 1} time(s) after a divergence: "
                               f"world 0 (frames 0-{worlds[0]['frames'][1]}, diverged at frame ")
               for line in table)
    for world in worlds:
        folder = out / "00" / "fused" / ("" if world["world"] == 0 else f"world_{world['world']}")
        a, b = world["frames"][0], world["frames"][1] + 1
        positions = np.loadtxt(folder / "trajectory_kitti.txt").reshape(-1, 3, 4)[:, :, 3]
        assert len(positions) == b - a
        assert world["ate_se3_m"] == pytest.approx(_se3_aligned_rms(positions, seq.gt.poses[a:b, :3, 3]), rel=1e-6)
        assert json.loads((folder / "summary.json").read_text())["stats"]["worlds"] == ran.stats["worlds"]
        line = next(x for x in table if x.startswith(f"  world {world['world']} ({world['start']} start, frames "
                                                     f"{a}-{b - 1}): "))
        assert f"ATE {world['ate_se3_m']:.3f} m SE(3)-aligned" in line
    assert main(args) == 2  # the same compare without restarts: the fused run ends at world 0's divergence
    plain = json.loads((out / "compare.json").read_text())
    assert plain["restarted"] == [] and [d["mode"] for d in plain["diverged"]] == ["fused"]
    for key in ("t_rel_pct", "ate_m", "hpe_m", "step_error_pct"):
        assert plain["per_seq"]["00"]["fused"][key] == fused[key], key
    ended = plain["per_seq"]["00"]["fused"]["diverged"]
    assert {**ended, "why": None} == {**fused["diverged"], "why": None} and fused["diverged"]["why"] in ended["why"]
    assert not list((out / "00" / "fused").glob("world_*"))
