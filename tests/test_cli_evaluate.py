"""`hybrid-vio evaluate` end to end: JSON keys, values against the library, the plot, the console script."""
import json
import subprocess
import sys

import numpy as np
import pytest

from hybrid_vio.cli import main
from hybrid_vio.conventions import make_transform, so3_exp
from hybrid_vio.formats import read_kitti_poses, write_kitti_poses, write_tum
from hybrid_vio.metrics import kitti_relative_errors
from hybrid_vio.trajectory import Trajectory

KEYS = {"t_rel_pct", "r_rel_deg_per_100m", "ate_m", "rpe_trans_m", "rpe_rot_deg", "hpe_m", "segments"}


def perturbed(poses, seed=0):
    gt = Trajectory(np.arange(len(poses), dtype=float), poses)
    rng = np.random.default_rng(seed)
    rel = [r @ make_transform(so3_exp(rng.normal(0, 0.002, 3)), rng.normal(0, 0.03, 3)) for r in gt.relative()]
    return gt, Trajectory.from_relative(gt.t_s, np.array(rel), gt.poses[0])


def test_evaluate_perturbed_kitti_ground_truth(kitti_dir, tmp_path, capsys):
    gt, est = perturbed(read_kitti_poses(kitti_dir / "poses" / "04.txt"))
    est_path = tmp_path / "04_est.txt"
    write_kitti_poses(est_path, est.poses)
    plot = tmp_path / "04.png"
    assert main(["evaluate", "--gt", str(kitti_dir / "poses" / "04.txt"), "--est", str(est_path), "--json",
                 "--plot", str(plot)]) == 0
    out = capsys.readouterr().out
    result = json.loads(out)  # exactly one JSON object
    assert KEYS <= set(result)
    expected = kitti_relative_errors(gt, Trajectory(gt.t_s, read_kitti_poses(est_path)))
    assert result["t_rel_pct"] == pytest.approx(expected.t_rel_pct)
    assert result["segments"] == expected.segments
    assert 0.3 < result["t_rel_pct"] < 10 and result["rpe_trans_m"] == pytest.approx(np.sqrt(3) * 0.03, rel=0.3)
    assert plot.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_evaluate_tum_associates_by_time(tmp_path, capsys):
    n = 400
    t = np.arange(n) * 0.1
    p = np.stack([np.zeros(n), np.zeros(n), t * 5.0], axis=1)
    gt = Trajectory(t, make_transform(np.tile(np.eye(3), (n, 1, 1)), p))
    est = Trajectory(t[::2] + 0.001, make_transform(np.tile(np.eye(3), (n // 2, 1, 1)), p[::2] * 1.01))
    write_tum(tmp_path / "gt.tum", gt)
    write_tum(tmp_path / "est.tum", est)
    assert main(["evaluate", "--gt", str(tmp_path / "gt.tum"), "--est", str(tmp_path / "est.tum"),
                 "--format", "tum", "--json"]) == 0
    result = json.loads(capsys.readouterr().out)
    # every other ground-truth pose has a match; straight line, 1% scale error, steps of 1 m
    assert result["t_rel_pct"] == pytest.approx(1.0, rel=0.02)


def test_console_script_prints_a_table(kitti_dir, tmp_path):
    gt_path = kitti_dir / "poses" / "04.txt"
    _, est = perturbed(read_kitti_poses(gt_path), seed=3)
    write_kitti_poses(tmp_path / "est.txt", est.poses)
    out = subprocess.run([sys.executable, "-m", "hybrid_vio", "evaluate", "--gt", str(gt_path), "--est",
                          str(tmp_path / "est.txt")], capture_output=True, text=True, check=True).stdout
    assert "t_rel (KITTI devkit)" in out and "per segment length" in out


def test_dense_ground_truth_pairs_each_estimate_with_the_nearest_truth_pose(tmp_path, capsys):
    """200 Hz truth, 20 Hz estimate on the truth's own timestamps, 10 m/s: an exact estimate has no error only if
    each estimate is paired with the truth pose at its own time (not the first one within --max-time-diff)."""
    t = 100.0 + np.arange(2000) * 0.005
    p = np.stack([t * 10.0, np.zeros_like(t), np.zeros_like(t)], axis=1)
    gt = Trajectory(t, make_transform(np.tile(np.eye(3), (len(t), 1, 1)), p))
    write_tum(tmp_path / "gt.tum", gt)
    write_tum(tmp_path / "est.tum", gt.subset(np.arange(0, len(t), 10)))
    assert main(["evaluate", "--gt", str(tmp_path / "gt.tum"), "--est", str(tmp_path / "est.tum"), "--format", "tum",
                 "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["ate_m"] < 1e-6


def test_euroc_ground_truth_against_a_camera_trajectory_in_tum(euroc_clip_dir, tmp_path, capsys):
    """--gt-format euroc --est-format tum, as for run's trajectory.tum: the loader's camera-0 ground truth written
    as TUM matches the EuRoC body ground truth moved to cam0 by --gt-sensor; without it the lever arm (T_BS
    translation, 6.9 cm) is the error."""
    from hybrid_vio.datasets.euroc import load_euroc, read_T_body_sensor
    seq = load_euroc(euroc_clip_dir, with_images=False)
    write_tum(tmp_path / "cam0.tum", seq.gt)
    gt = euroc_clip_dir / "mav0" / "state_groundtruth_estimate0" / "data.csv"
    sensor = euroc_clip_dir / "mav0" / "cam0" / "sensor.yaml"
    args = ["evaluate", "--gt", str(gt), "--gt-format", "euroc", "--est", str(tmp_path / "cam0.tum"),
            "--est-format", "tum", "--json"]
    assert main(args + ["--gt-sensor", str(sensor)]) == 0
    moved = json.loads(capsys.readouterr().out)
    assert moved["ate_m"] < 1e-4 and moved["rpe_rot_deg"] < 1e-3
    assert main(args) == 0
    body = json.loads(capsys.readouterr().out)
    assert body["ate_m"] == pytest.approx(np.linalg.norm(read_T_body_sensor(sensor)[:3, 3]), rel=1e-3)


def test_a_path_shorter_than_the_devkits_segments_prints_no_nan(euroc_clip_dir, tmp_path, capsys):
    from hybrid_vio.datasets.euroc import load_euroc
    seq = load_euroc(euroc_clip_dir, with_images=False)
    write_tum(tmp_path / "cam0.tum", seq.gt)
    gt = euroc_clip_dir / "mav0" / "state_groundtruth_estimate0" / "data.csv"
    assert main(["evaluate", "--gt", str(gt), "--gt-format", "euroc", "--est", str(tmp_path / "cam0.tum"),
                 "--est-format", "tum", "--gt-sensor", str(euroc_clip_dir / "mav0" / "cam0" / "sensor.yaml")]) == 0
    out = capsys.readouterr().out
    length = seq.gt.path_length()[-1]
    assert f"none: the path ({length:.1f} m) holds no 100-m segment" in out and "nan" not in out.lower()


def test_a_one_pose_trajectory_is_refused_naming_its_file(kitti_dir, tmp_path, capsys):
    est = tmp_path / "one.txt"
    est.write_text((kitti_dir / "poses" / "09.txt").read_text().splitlines()[0] + "\n")
    assert main(["evaluate", "--gt", str(kitti_dir / "poses" / "09.txt"), "--est", str(est)]) == 2
    assert f"{est}: a trajectory needs at least 3 poses to evaluate (the aligned ATE), this one has 1" in \
        capsys.readouterr().err


def _tum(path, rows):
    path.write_text("".join(f"{t} {x} 0 0 0 0 0 1\n" for t, x in rows))
    return path


def one_line_error(capsys, *args):
    code = main(["evaluate", *args])
    err = capsys.readouterr().err
    assert code == 2 and err.count("\n") == 1 and "Traceback" not in err, err
    return err


def test_bad_evaluate_input_is_one_line_naming_the_file(tmp_path, capsys):
    gt = _tum(tmp_path / "gt.tum", [(t, t) for t in range(10)])
    latin = tmp_path / "latin.tum"
    latin.write_bytes(b"# caf\xe9\n0 0 0 0 0 0 0 1\n")
    assert f"{latin}:1: not a text file" in one_line_error(capsys, "--gt", str(gt), "--est", str(latin), "--format",
                                                               "tum")
    two = _tum(tmp_path / "two.tum", [(0, 0), (1, 1)])
    assert f"{two}: a trajectory needs at least 3 poses" in one_line_error(
        capsys, "--gt", str(gt), "--est", str(two), "--format", "tum")
    far = _tum(tmp_path / "far.tum", [(0, 0), (1, 1), (20, 2), (21, 3)])
    assert f"{far} against {gt}: only 2 poses of the estimate lie within 0.01 s of a ground-truth pose (3 needed)" in \
        one_line_error(capsys, "--gt", str(gt), "--est", str(far), "--format", "tum")
    assert "is a folder, not a file" in one_line_error(capsys, "--gt", str(gt), "--est", str(tmp_path),
                                                       "--format", "tum")
    kitti = tmp_path / "gt_kitti.txt"
    write_kitti_poses(kitti, np.tile(np.eye(4), (10, 1, 1)))
    assert f"{gt}:1: expected 12 columns, found 8 (read as kitti; --format names the file's format: kitti, tum or " \
        "euroc)" in one_line_error(capsys, "--gt", str(gt), "--est", str(kitti))  # the TUM file read as KITTI
    assert "found 12 (read as tum; --est-format names" in one_line_error(
        capsys, "--gt", str(gt), "--est", str(kitti), "--format", "tum", "--est-format", "tum")
    underscored = tmp_path / "underscored.tum"
    underscored.write_text("0 0 0 0 0 0 0 1\n1_0 1 0 0 0 0 0 1\n")
    assert f"{underscored}:2: not a number: '1_0'" in one_line_error(
        capsys, "--gt", str(gt), "--est", str(underscored), "--format", "tum")


@pytest.mark.parametrize("args, says", [
    (["--plot", "out.xyz"], "--plot: cannot write a figure as .xyz"),
    (["--max-time-diff", "-1"], "argument --max-time-diff: must be a finite number >= 0, got -1"),
    (["--max-time-diff", "nan"], "argument --max-time-diff: must be a finite number >= 0, got nan"),
    (["--est-up", "0", "0", "0"], "--est-up must be a nonzero 3-vector, got [0.0, 0.0, 0.0]"),
    (["--gt-up", "nan", "0", "1"], "--gt-up must be a nonzero 3-vector, got [nan, 0.0, 1.0]"),
    (["--gt-format", "kitti", "--gt-sensor", "sensor.yaml"], "--gt-sensor moves a ground truth of the body (IMU) "
                                                             "frame into a sensor's frame; a KITTI pose file is"),
])
def test_bad_evaluate_options_are_refused_before_any_file_is_read(tmp_path, capsys, monkeypatch, args, says):
    import hybrid_vio.commands.evaluate as command
    monkeypatch.setattr(command, "read_trajectory", lambda *a, **k: pytest.fail("a file was read"))
    monkeypatch.chdir(tmp_path)
    try:
        code = main(["evaluate", "--gt", "gt.tum", "--est", "est.tum", "--format", "tum", *args])
    except SystemExit as usage_error:  # argparse's own: usage, then the one error line
        code = usage_error.code
    err = capsys.readouterr().err
    assert code == 2 and says in err.splitlines()[-1] and "Traceback" not in err, err
    assert not any(tmp_path.iterdir())


def test_an_estimate_that_does_not_move_has_no_sim3_ate_and_no_warning(tmp_path, capsys):
    import warnings
    gt = _tum(tmp_path / "gt.tum", [(t, t) for t in range(10)])
    still = _tum(tmp_path / "still.tum", [(t, 0) for t in range(10)])
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert main(["evaluate", "--gt", str(gt), "--est", str(still), "--format", "tum"]) == 0
        out = capsys.readouterr().out
        assert main(["evaluate", "--gt", str(gt), "--est", str(still), "--format", "tum", "--json"]) == 0
        result = json.loads(capsys.readouterr().out)
    assert "ATE RMSE, Sim(3) aligned     none: the estimate's positions do not spread" in out
    assert result["ate_sim3_m"] is None
    assert result["ate_m"] == pytest.approx(np.sqrt(np.mean(np.arange(10.0) ** 2)))
    assert result["ate_se3_m"] == pytest.approx(np.std(np.arange(10.0)))  # the best shift: the mean


def test_the_4dof_ate_aligns_yaw_and_shift_across_worlds_and_keeps_a_tilt(tmp_path, capsys):
    """A z-up ground truth, and the same drive in a y-down world (KITTI's camera axes), yawed and shifted: with
    --est-up 0 -1 0 the 4-DoF ATE is 0 where the unaligned one is not; pitched by 3 deg it is not 0, while the
    SE(3)-aligned ATE still is (it rotates the tilt away)."""
    t = np.arange(60.0)
    p_zup = np.stack([5.0 * t, 20.0 * np.sin(t / 10.0), 0.02 * t], axis=1)
    gt = Trajectory(t, make_transform(np.tile(np.eye(3), (60, 1, 1)), p_zup))
    M = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])  # z-up (x fwd, y left) -> y-down world
    results = {}
    for name, tilt in (("level", 0.0), ("tilted", np.radians(3.0))):
        R = so3_exp(np.array([0.0, 0.7, 0.0])) @ M @ so3_exp(np.array([0.0, tilt, 0.0]))  # pitched, yawed about y
        est = Trajectory(t, make_transform(np.tile(R, (60, 1, 1)), p_zup @ R.T + [3.0, 1.0, -8.0]))
        write_tum(tmp_path / "gt.tum", gt)
        write_tum(tmp_path / f"{name}.tum", est)
        assert main(["evaluate", "--gt", str(tmp_path / "gt.tum"), "--est", str(tmp_path / f"{name}.tum"),
                     "--format", "tum", "--est-up", "0", "-1", "0", "--json"]) == 0
        results[name] = json.loads(capsys.readouterr().out)
    assert results["level"]["ate_4dof_m"] < 1e-9 < 1.0 < results["level"]["ate_m"]
    assert results["tilted"]["ate_se3_m"] < 1e-9 < 1.0 < results["tilted"]["ate_4dof_m"]


def test_the_4dof_ate_of_a_kitti_file_takes_its_up_as_minus_y(tmp_path, capsys):
    """KITTI files: the ground truth's up defaults to 0 -1 0 (camera y down), so a z-up estimate of the same drive,
    yawed and shifted, scores 0 with --est-up 0 0 1 alone, and --vertical-axis 1 keeps that sign; another axis has no
    sign to go with --est-up (refused in one line), and without --est-up the same up in both worlds needs none."""
    t = np.arange(60.0)
    p_zup = np.stack([5.0 * t, 20.0 * np.sin(t / 10.0), 0.02 * t], axis=1)
    M = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])  # z-up (x fwd, y left) -> KITTI's y down
    gt = make_transform(np.tile(M, (60, 1, 1)), p_zup @ M.T)
    R = so3_exp(np.array([0.0, 0.0, 0.9]))  # the estimate's world: z up, yawed
    est = make_transform(np.tile(R, (60, 1, 1)), p_zup @ R.T + [2.0, -4.0, 1.0])
    write_kitti_poses(tmp_path / "gt.txt", gt)
    write_kitti_poses(tmp_path / "est.txt", est)
    files = ["evaluate", "--gt", str(tmp_path / "gt.txt"), "--est", str(tmp_path / "est.txt"), "--json"]
    for extra in ([], ["--vertical-axis", "1"]):
        assert main(files + ["--est-up", "0", "0", "1"] + extra) == 0
        assert json.loads(capsys.readouterr().out)["ate_4dof_m"] < 1e-6  # the file's digits
    assert main(files + ["--est-up", "0", "0", "1", "--vertical-axis", "2"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "--vertical-axis 2 is not the kitti format's up axis" in err
    assert main(files + ["--vertical-axis", "2"]) == 0
    assert json.loads(capsys.readouterr().out)["ate_4dof_m"] > 1.0  # two worlds, one up axis assumed for both


def test_the_table_says_none_for_a_4dof_ate_without_an_up_direction():
    from hybrid_vio.commands.evaluate import format_table
    from hybrid_vio.errors import HybridVioError
    from hybrid_vio.metrics import evaluate
    t = np.arange(10.0)
    gt = Trajectory(t, make_transform(np.tile(np.eye(3), (10, 1, 1)), np.stack([t, 0 * t, 0 * t], axis=1)))
    summary = evaluate(gt, gt, up_gt=np.array([0.0, 0.0, 1.0]), up_est=np.full(3, np.nan))
    assert summary.as_dict()["ate_4dof_m"] is None
    assert "ATE RMSE, 4-DoF aligned      none: the estimate's world has no known up direction" in format_table(summary)
    with pytest.raises(HybridVioError, match="an estimate's up direction needs the ground truth's"):
        evaluate(gt, gt, up_est=np.array([0.0, 0.0, 1.0]))
