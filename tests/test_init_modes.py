"""benchmarks/init_modes.py's error-by-start-frame breakdown and its tilt error against closed-form cases."""
from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))

from init_modes import errors_by_start, tilt_error_deg  # noqa: E402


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
