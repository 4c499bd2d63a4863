"""benchmarks/init_modes.py's error-by-start-frame breakdown and its tilt error against closed-form cases."""
from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))

from init_modes import errors_by_start, relative_position_error_m, tilt_error_deg  # noqa: E402


def _drive(n: int) -> np.ndarray:
    """(n, 4, 4) T_world_cam of a camera moving 1 m per frame along its z axis while it yaws 0.01 rad per frame."""
    T = np.tile(np.eye(4), (n, 1, 1))
    yaw = 0.01 * np.arange(n)
    T[:, :3, :3] = Rotation.from_euler("y", yaw[:, None]).as_matrix()
    T[:, :3, 3] = np.cumsum(T[:, :3, 2], axis=0)
    return T


def test_a_uniformly_scaled_estimate_has_that_translation_error_and_no_rotation_error():
    gt = _drive(300)
    est = gt.copy()
    est[:, :3, 3] *= 1.02
    rows = errors_by_start(gt, est, window=50, bins=(0, 100, 400))
    assert [r["frames"] for r in rows] == [[0, 100], [100, 250]]
    for r in rows:
        assert r["rot_deg"] < 1e-6
        assert abs(r["trans_pct"] - 2.0) < 1e-6


def test_a_rotation_error_at_the_start_shows_only_in_the_windows_that_span_it():
    gt = _drive(300)
    est = gt.copy()
    est[:20, :3, :3] = est[:20, :3, :3] @ Rotation.from_rotvec([0.0, 0.0, np.radians(1.0)]).as_matrix()
    rows = errors_by_start(gt, est, window=50, bins=(0, 20, 100, 300))
    assert abs(rows[0]["rot_deg"] - 1.0) < 1e-9  # every window starting in frames 0-19 starts on a tilted frame
    assert rows[1]["rot_deg"] < 1e-9 and rows[2]["rot_deg"] < 1e-9


def test_tilt_error_is_the_angle_between_the_up_directions_whatever_the_yaw_and_the_worlds():
    # ground truth in a y-down world (KITTI's camera world: gravity along +y), body tilted 0.3 deg about its x axis
    g_world_gt = np.array([0.0, 9.81, 0.0])
    R_gt_level = Rotation.from_euler("x", 90, degrees=True)  # body z -> world -y, up in the y-down world
    T_gt = np.eye(4)
    T_gt[:3, :3] = (R_gt_level * Rotation.from_euler("x", 0.3, degrees=True)).as_matrix()
    T_gt[:3, 3] = [5.0, -2.0, 7.0]
    for yaw_deg, tilt_deg in ((0.0, 0.0), (73.0, 0.0), (-20.0, 1.5)):
        T_est = np.eye(4)
        T_est[:3, :3] = (Rotation.from_euler("z", yaw_deg, degrees=True)
                         * Rotation.from_euler("y", tilt_deg, degrees=True)).as_matrix()
        expected = np.hypot(0.3, tilt_deg)  # small orthogonal tilts add in quadrature
        assert abs(tilt_error_deg(T_est, T_gt, g_world_gt) - expected) < 1e-3
    # about the same axis the sign counts; a heading change of the ground truth (about its world's up, -y) does not
    headed = T_gt.copy()
    headed[:3, :3] = Rotation.from_euler("y", 40, degrees=True).as_matrix() @ T_gt[:3, :3]
    for tilt_deg, expected in ((0.3, 0.0), (-0.3, 0.6)):
        T_est = np.eye(4)
        T_est[:3, :3] = Rotation.from_euler("x", tilt_deg, degrees=True).as_matrix()
        for truth in (T_gt, headed):
            assert abs(tilt_error_deg(T_est, truth, g_world_gt) - expected) < 1e-6


def test_the_relative_position_error_does_not_see_the_world_and_sees_an_offset_in_the_last_frame():
    gt = _drive(100)
    world = np.eye(4)
    world[:3, :3] = Rotation.from_rotvec([0.3, -0.2, 1.1]).as_matrix()
    world[:3, 3] = [5.0, -2.0, 7.0]
    est = world @ gt  # the same motion in another world
    est[:10, :3, 3] += 3.0  # frames before the first do not enter
    assert relative_position_error_m(gt, est, 10, 90) < 1e-9
    offset = np.eye(4)
    offset[:3, 3] = [0.3, 0.0, -0.4]
    est[90] = est[90] @ offset  # 0.5 m off, in frame 90's own axes
    assert abs(relative_position_error_m(gt, est, 10, 90) - 0.5) < 1e-9
    assert relative_position_error_m(gt, est, 10, 89) < 1e-9


def test_the_provisional_figures_read_only_frames_that_the_start_estimated(tmp_path, monkeypatch):
    """provisional_estimates with relative poses of known noise (OracleSource) instead of the network, on an 8-s
    sequence: no pair for frames 20-21 makes the start's run begin at frame 21 (frames before it are back-filled,
    and not compared); a 10-s window makes the start come at the stream's end (no frame update to see it by)."""
    import dataclasses

    import init_modes
    import hybrid_vio.checkpoint
    import hybrid_vio.pipeline as pipeline
    from hybrid_vio.config import from_dict
    from hybrid_vio.synthetic.config import SyntheticDatasetConfig
    from hybrid_vio.synthetic.generate import generate_dataset
    generate_dataset(tmp_path, from_dict({"sequences": [{"name": "00", "seed": 12, "duration_s": 8.0}]},
                                         SyntheticDatasetConfig), progress=False)

    class WithGap(pipeline.OracleSource):  # an IMU gap before frames 20 and 21 (a lost pair is bridged)
        def __init__(self, seq, *args, **kwargs):
            if self.gap:
                seq.imu_interval_valid[19:21] = False
            super().__init__(seq, *args, **kwargs)

    load = pipeline.load_graph_config
    monkeypatch.setattr(hybrid_vio.checkpoint, "load_network", lambda checkpoint: None)
    for window_s, gap in ((4.0, True), (10.0, False)):
        monkeypatch.setattr(pipeline, "load_graph_config", lambda path, w=window_s: dataclasses.replace(
            load(path), init=dataclasses.replace(load(path).init, moving_window_s=w, moving_min_window_s=1.0,
                                                 moving_max_window_s=w + 2.0)))
        WithGap.gap = gap
        monkeypatch.setattr(pipeline, "NetworkSource", lambda net, seq, imu_gap_s: WithGap(seq, 0.03, 0.002, seed=1))
        row = init_modes.provisional_estimates(tmp_path, ["00"], None)["00"]
        if gap:
            assert row["start_s"] == pytest.approx(2.1 + 4.0, abs=1e-6)  # frame 21 + 4 s
            assert row["live_frames"] == 60 - 31 + 1  # frames 31 (21 + 1 s) .. 60; not 10-19 of the first graph
        else:
            n = len(np.loadtxt(tmp_path / "poses" / "00.txt"))
            assert row["start_s"] is None and row["live_frames"] == n - 10  # frames 10 (1 s) .. the last
        assert 0.0 < row["position_error_m"]["final"] < 2.0 and 0.0 < row["position_error_m"]["provisional"] < 2.0
