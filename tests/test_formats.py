"""KITTI / TUM / EuRoC trajectory files: round trips, evo's own readers, and line-exact errors for bad input."""
import numpy as np
import pytest
from evo.tools import file_interface

from hybrid_vio.cli import main
from hybrid_vio.conventions import make_transform
from hybrid_vio.errors import HybridVioError
from hybrid_vio.formats import read_euroc_gt, read_kitti_poses, read_tum, write_euroc_gt, write_kitti_poses, write_tum
from hybrid_vio.trajectory import Trajectory
from scipy.spatial.transform import Rotation


@pytest.fixture
def traj():
    n = 40
    R = Rotation.random(n, random_state=11).as_matrix()
    p = np.random.default_rng(11).normal(0, 20, (n, 3))
    return Trajectory(1403715273.262142976 + 0.05 * np.arange(n), make_transform(R, p))


def test_kitti_round_trip_and_evo(tmp_path, traj):
    path = tmp_path / "est.txt"
    write_kitti_poses(path, traj.poses)
    np.testing.assert_allclose(read_kitti_poses(path), traj.poses, atol=1e-8)
    evo_path = file_interface.read_kitti_poses_file(str(path))
    np.testing.assert_allclose(np.array(evo_path.poses_se3), traj.poses, atol=1e-8)


def test_tum_round_trip_and_evo(tmp_path, traj):
    path = tmp_path / "est.tum"
    write_tum(path, traj)
    back = read_tum(path)
    np.testing.assert_allclose(back.t_s, traj.t_s, atol=1e-6)
    np.testing.assert_allclose(back.poses, traj.poses, atol=1e-8)
    evo_traj = file_interface.read_tum_trajectory_file(str(path))
    np.testing.assert_allclose(evo_traj.timestamps, traj.t_s, atol=1e-6)
    np.testing.assert_allclose(np.array(evo_traj.poses_se3), traj.poses, atol=1e-8)


def test_euroc_round_trip_and_evo(tmp_path, traj):
    path = tmp_path / "data.csv"
    write_euroc_gt(path, traj)
    back, extras = read_euroc_gt(path)
    assert extras == {}
    np.testing.assert_allclose(back.t_s, traj.t_s, atol=1e-9)
    np.testing.assert_allclose(back.poses, traj.poses, atol=1e-8)
    evo_traj = file_interface.read_euroc_csv_trajectory(str(path))
    np.testing.assert_allclose(np.array(evo_traj.poses_se3), traj.poses, atol=1e-8)


def test_real_euroc_ground_truth_matches_evo(euroc_clip_dir):
    path = euroc_clip_dir / "mav0" / "state_groundtruth_estimate0" / "data.csv"
    ours, extras = read_euroc_gt(path)
    theirs = file_interface.read_euroc_csv_trajectory(str(path))
    np.testing.assert_allclose(ours.t_s, theirs.timestamps)
    np.testing.assert_allclose(ours.poses, np.array(theirs.poses_se3), atol=1e-6)
    assert extras["gyro_bias_rad_s"].shape == (len(ours), 3)


def test_real_kitti_poses_match_evo(kitti_dir):
    path = kitti_dir / "poses" / "04.txt"
    np.testing.assert_allclose(read_kitti_poses(path),
                               np.array(file_interface.read_kitti_poses_file(str(path)).poses_se3), atol=1e-12)


GOOD_KITTI = "1 0 0 0 0 1 0 0 0 0 1 0\n"


@pytest.mark.parametrize("reader,text,line,message", [
    (read_kitti_poses, GOOD_KITTI + "1 0 0 0 0 1 0 0 0 0 1\n", 2, "expected 12 columns, found 11"),
    (read_kitti_poses, GOOD_KITTI * 2 + "1 0 0 x 0 1 0 0 0 0 1 0\n", 3, "not a number: 'x'"),
    (read_kitti_poses, GOOD_KITTI + "1 0 0 nan 0 1 0 0 0 0 1 0\n", 2, "NaN"),
    (read_kitti_poses, GOOD_KITTI + "2 0 0 0 0 1 0 0 0 0 1 0\n", 2, "not a rotation"),
    (read_tum, "0 0 0 0 0 0 0 1\n1 0 0 0 0 0 0 1\n0.5 0 0 0 0 0 0 1\n", 3, "does not increase"),
    (read_tum, "0 0 0 0 0 0 0 1\n1 0 0 0 0 0 0 2\n", 2, "quaternion norm"),
    (read_tum, "0 0 0 0 0 0 0 1\n1 0 0 0 0 0 0 0\n", 2, "quaternion norm is 0"),
    (read_tum, "# comment\n0 0 0 0 0 0 0 1\n1 0 0 0 0 0 1\n", 3, "expected 8 columns"),
])
def test_bad_lines_name_file_and_line(tmp_path, reader, text, line, message):
    path = tmp_path / "bad.txt"
    path.write_text(text)
    with pytest.raises(HybridVioError, match=message) as info:
        reader(path)
    assert info.value.line == line
    assert str(info.value).startswith(f"{path}:{line}: ")


def test_euroc_ground_truth_has_8_or_17_columns_and_shows_its_ns_times_in_s(tmp_path):
    from hybrid_vio.formats import read_euroc_gt
    path = tmp_path / "data.csv"
    row = "1403715273262142976,0,0,0,1,0,0,0"
    path.write_text(f"#header\n{row},5\n{row},5\n")
    with pytest.raises(HybridVioError, match="expected 8 or 17 columns .EuRoC ground truth., found 9") as info:
        read_euroc_gt(path)
    assert info.value.line == 2
    path.write_text(f"#header\n{row}\n{row.replace('273262', '273257', 1)}\n")  # 5 ms back
    with pytest.raises(HybridVioError, match="time 1403715273.257143 s does not increase after "
                                             "1403715273.262143 s") as info:
        read_euroc_gt(path)
    assert info.value.line == 3


@pytest.mark.parametrize("end", ["\n", "\r\n", "\r"])
def test_every_line_end_is_read(tmp_path, end):
    path = tmp_path / "poses.txt"
    path.write_bytes((GOOD_KITTI.strip() + end).encode() * 3)
    assert read_kitti_poses(path).shape == (3, 4, 4)
    path.write_bytes((GOOD_KITTI.strip() + end).encode() * 2 + b"# caf\xe9" + end.encode())
    with pytest.raises(HybridVioError, match="not a text file") as info:
        read_kitti_poses(path)
    assert info.value.line == 3


def test_missing_file(tmp_path):
    with pytest.raises(HybridVioError, match="file not found"):
        read_kitti_poses(tmp_path / "nope.txt")


@pytest.mark.parametrize("text,where", [
    ("1 0 0 0 0 1 0 0 0 0 1 0\n1 0 0 0 0 1 0 0 0 0\n", ":2: expected 12 columns"),
    ("1 0 0 0 0 1 0 0 0 0 1 0\n1 0 0 0 0 1 0 0 0 0 1 abc\n", ":2: not a number"),
    ("1 0 0 0 0 1 0 0 0 0 1 0\n1 0 0 0 0 1 0 0 0 0 1 nan\n", ":2: value is NaN"),
    ("1 0 0 0 0 1 0 0 0 0 1 0\n0 1 0 0 0 1 0 0 0 0 1 0\n", ":2: pose 1 is not a rotation"),
])
def test_cli_bad_trajectory_is_one_line_and_exit_2(tmp_path, capsys, text, where):
    gt = tmp_path / "gt.txt"
    gt.write_text("1 0 0 0 0 1 0 0 0 0 1 0\n1 0 0 1 0 1 0 0 0 0 1 0\n")
    est = tmp_path / "est.txt"
    est.write_text(text)
    assert main(["evaluate", "--gt", str(gt), "--est", str(est)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and str(est) + where in err and "Traceback" not in err


def test_cli_missing_file_exit_2(tmp_path, capsys):
    assert main(["evaluate", "--gt", str(tmp_path / "a.txt"), "--est", str(tmp_path / "b.txt")]) == 2
    assert "a.txt: file not found" in capsys.readouterr().err


def test_cli_non_monotonic_tum(tmp_path, capsys):
    gt = tmp_path / "gt.tum"
    gt.write_text("0 0 0 0 0 0 0 1\n1 1 0 0 0 0 0 1\n2 2 0 0 0 0 0 1\n")
    est = tmp_path / "est.tum"
    est.write_text("0 0 0 0 0 0 0 1\n2 1 0 0 0 0 0 1\n1 2 0 0 0 0 0 1\n")
    assert main(["evaluate", "--gt", str(gt), "--est", str(est), "--format", "tum"]) == 2
    assert f"{est}:3: timestamps: time 1.0 s does not increase" in capsys.readouterr().err
