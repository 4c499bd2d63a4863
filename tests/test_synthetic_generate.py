"""End to end: `hybrid-vio generate` writes KITTI-layout sequences that the project's loader reads back, whose IMU
agrees with their ground-truth poses, and whose faults are where the truth file says."""
import textwrap

import numpy as np
import pytest
import scipy.io
from scipy.spatial.transform import Rotation

from hybrid_vio.cli import main
from hybrid_vio.errors import HybridVioError
from hybrid_vio.datasets.kitti import load_kitti_odometry, read_sequence_calib
from hybrid_vio.formats import read_kitti_poses
from hybrid_vio.datasets.kitti import default_imu_timing_file


def _write(tmp_path, text):
    path = tmp_path / "ds.yaml"
    path.write_text(textwrap.dedent(text))
    return path


def _gyro_rotation(imu, t0, t1):
    """Rotation integrated from the gyro samples with t0 <= t <= t1 (midpoint rule)."""
    keep = (imu.t_s >= t0 - 1e-9) & (imu.t_s <= t1 + 1e-9)
    t, w = imu.t_s[keep], imu.gyro_rad_s[keep]
    R = Rotation.identity()
    for k in range(len(t) - 1):
        R = R * Rotation.from_rotvec(0.5 * (w[k] + w[k + 1]) * (t[k + 1] - t[k]))
    return R


@pytest.fixture(scope="module")
def faulty_dataset(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("synthetic")
    cfg = _write(tmp, """\
        sequences:
          - name: "00"
            seed: 12
            duration_s: 8.0
            conditions: {light: overcast, wet_ground: true, dropped_frame_probability: 0.1,
                         imu_gaps_per_minute: 20.0, imu_gap_duration_s: [0.3, 0.6], timestamp_jitter_s: 0.002,
                         exposure_flicker: 0.1}
          - {name: "01", seed: 13, duration_s: 4.0, motion: {kind: free, max_speed_m_s: 1.5}}
        """)
    out = tmp / "out"
    assert main(["generate", "--config", str(cfg), "--out", str(out), "--no-progress"]) == 0
    return out


def test_generated_sequence_has_its_faults_where_the_truth_says(faulty_dataset):
    seq = load_kitti_odometry(faulty_dataset, "00")
    truth = np.load(faulty_dataset / "sequences" / "00" / "truth.npz")
    assert len(seq) == 81 and np.allclose(seq.gt.poses[0], np.eye(4))
    assert read_sequence_calib(faulty_dataset / "sequences" / "00" / "calib.yaml").imu_source == "simulated"
    dropped = truth["dropped"]
    assert 0 < dropped.sum() < 30
    assert [not seq.images.has(k) for k in range(len(seq))] == dropped.tolist()
    kept = np.flatnonzero(~dropped)
    image = seq.images.read(int(kept[-1]))
    assert image.shape == (64, 192) and image.std() > 3
    jitter = seq.cam_t_s - truth["t_true_s"]
    assert 0 < np.abs(jitter).max() < 0.03 and np.allclose(truth["t_true_s"], np.arange(81) * 0.1)
    # the IMU gaps: the loader marks every interval the generator marked; with jittered image times it may also
    # mark a neighbour whose recorded (not true) end lies in the gap
    valid = truth["frame_valid"].astype(bool)
    assert not valid.all()
    loaded = seq.imu_interval_valid
    assert not loaded[~valid].any()
    extra = np.flatnonzero(~loaded & valid)
    bad = np.flatnonzero(~valid)
    assert all(np.abs(bad - k).min() == 1 for k in extra)


@pytest.mark.parametrize("name", ["00", "01"])
def test_generated_imu_agrees_with_the_written_poses(faulty_dataset, name):
    seq = load_kitti_odometry(faulty_dataset, name)
    truth = np.load(faulty_dataset / "sequences" / name / "truth.npz")
    t = truth["t_true_s"]
    R_world_imu = seq.gt.poses[:, :3, :3] @ seq.calib.T_cam_imu[:3, :3]
    valid = seq.imu_interval_valid
    errors = []
    for k in np.flatnonzero(valid):
        R_gt = Rotation.from_matrix(R_world_imu[k].T @ R_world_imu[k + 1])
        errors.append(np.rad2deg((_gyro_rotation(seq.imu, t[k], t[k + 1]).inv() * R_gt).magnitude()))
    assert np.max(errors) < 0.05  # MEMS noise and bias over 0.1 s are far below this
    # accelerometer: 1 s of dead reckoning from the true state, with the true biases removed
    T_world_imu = seq.gt.poses @ seq.calib.T_cam_imu
    v_imu = truth["velocity_world_m_s"]
    g = seq.gravity_world_m_s2
    imu_t = truth["imu_t_s"]
    acc_true = np.asarray(scipy.io.loadmat(faulty_dataset / "imu" / f"{name}.mat")["imu_data_interp"])[:, :3] \
        - truth["accel_bias_m_s2"]
    gyr_true = np.asarray(scipy.io.loadmat(faulty_dataset / "imu" / f"{name}.mat")["imu_data_interp"])[:, 3:] \
        - truth["gyro_bias_rad_s"]
    for k in range(0, len(seq) - 11, 10):
        if not valid[k:k + 10].all():
            continue
        R, v, p = T_world_imu[k, :3, :3], v_imu[k], T_world_imu[k, :3, 3]
        for r in range(10 * k, 10 * (k + 10)):
            dt = imu_t[r + 1] - imu_t[r]
            w = 0.5 * (gyr_true[r] + gyr_true[r + 1])
            R_next = R @ Rotation.from_rotvec(w * dt).as_matrix()
            a = 0.5 * (R @ acc_true[r] + R_next @ acc_true[r + 1]) + g
            p = p + v * dt + 0.5 * a * dt**2
            v = v + a * dt
            R = R_next
        assert np.linalg.norm(p - T_world_imu[k + 10, :3, 3]) < 0.02
        assert np.linalg.norm(v - v_imu[k + 10]) < 0.05


def test_bad_config_is_one_line_and_exit_2(tmp_path, capsys):
    cfg = _write(tmp_path, """\
        sequences:
          - {name: "00", seed: 1, duration_s: 2.0, conditions: {fog: true}}
        """)
    assert main(["generate", "--config", str(cfg), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "conditions.fog" in err[0]
    cfg = _write(tmp_path, """\
        sequences:
          - {name: "00", seed: 1, duration_s: 2.0, conditions: {dropped_frame_probability: 0.9}}
        """)
    assert main(["generate", "--config", str(cfg), "--out", str(tmp_path / "o")]) == 2
    assert "dropped_frame_probability" in capsys.readouterr().err


def test_default_configs_load():
    from conftest import REPO_ROOT
    from hybrid_vio.config import load_config
    from hybrid_vio.synthetic.config import SyntheticDatasetConfig

    total = 0
    for name in ("default_train", "default_val", "default_test"):
        ds = load_config(REPO_ROOT / "configs" / "synthetic" / f"{name}.yaml", SyntheticDatasetConfig)
        total += sum(int(round(s.duration_s / ds.camera.frame_period_s)) + 1 for s in ds.sequences)
    assert 2000 <= total <= 50000  # 43,207 frames: the training set took 4.2 min to build here (2 processes)


@pytest.mark.slow  # about 3 s of rendering
def test_kitti_motion_pairs_real_imu_where_it_exists_and_simulates_elsewhere(kitti_dir, tmp_path, capsys):
    out = tmp_path / "km"
    assert main(["generate", "--kitti-motion", str(kitti_dir), "--seqs", "04", "03", "--max-frames", "30",
                 "--out", str(out), "--no-progress"]) == 0
    said = capsys.readouterr().err  # what it did per sequence: log lines on stderr
    assert "sequence 04: real IMU" in said and "sequence 03: no" in said and "simulated IMU" in said
    from hybrid_vio.datasets.kitti import load_imu_timing
    expected = load_imu_timing(default_imu_timing_file())  # the one source of the real IMU's timing
    c04 = read_sequence_calib(out / "sequences" / "04" / "calib.yaml")
    c03 = read_sequence_calib(out / "sequences" / "03" / "calib.yaml")
    assert c04.imu_source == "real" and c03.imu_source == "simulated" and c03.gravity_world_m_s2 is not None
    # the simulated IMU is on the real IMU's clock and in its data frame: the network sees one kind of sensor
    for c in (c04, c03):
        assert c.imu_timing.frame_period_s == pytest.approx(expected.frame_period_s)
        assert c.imu_timing.image_row_offset == pytest.approx(expected.image_row_offset)
        np.testing.assert_allclose(c.imu_timing.rotation_correction_rad, expected.rotation_correction_rad)
    real = scipy.io.loadmat(kitti_dir / "imu" / "04.mat")["imu_data_interp"]
    written = scipy.io.loadmat(out / "imu" / "04.mat")["imu_data_interp"]
    assert np.array_equal(written, real[:29 * 10 + 1])
    for name in ("04", "03"):
        gt = read_kitti_poses(kitti_dir / "poses" / f"{name}.txt")[:30]
        seq = load_kitti_odometry(out, name)
        assert np.allclose(seq.gt.poses, gt, atol=1e-6)
        images = [seq.images.read(k) for k in range(30)]
        assert all(im.std() > 5 and im[32:].std() > 2 for im in images)  # texture in every frame, ground too
        assert not np.array_equal(images[0], images[-1])
    # the simulated IMU of 03 agrees with its ground truth no worse than the real KITTI IMU does with its own (0.10
    # deg per frame on average, data README); it does not follow the ground truth's frame-to-frame jitter either
    # (tests/test_kitti_twin.py)
    seq = load_kitti_odometry(out, "03")
    R_world_imu = seq.gt.poses[:, :3, :3] @ seq.calib.T_cam_imu[:3, :3]
    errors = []
    for k in range(29):
        R_gt = Rotation.from_matrix(R_world_imu[k].T @ R_world_imu[k + 1])
        R_imu = _gyro_rotation(seq.imu, seq.cam_t_s[k], seq.cam_t_s[k + 1])
        errors.append(np.rad2deg((R_imu.inv() * R_gt).magnitude()))
    assert np.mean(errors) < 0.05 and np.max(errors) < 0.2


def test_kitti_motion_with_an_empty_imu_dir_simulates_and_a_missing_calib_file_is_an_error(kitti_dir, tmp_path,
                                                                                          capsys):
    empty = tmp_path / "no_imu"
    empty.mkdir()
    assert main(["generate", "--kitti-motion", str(kitti_dir), "--seqs", "04", "--max-frames", "6",
                 "--imu-dir", str(empty), "--out", str(tmp_path / "a"), "--no-progress"]) == 0
    assert read_sequence_calib(tmp_path / "a" / "sequences" / "04" / "calib.yaml").imu_source == "simulated"
    capsys.readouterr()
    assert main(["generate", "--kitti-motion", str(kitti_dir), "--seqs", "04", "--max-frames", "6",
                 "--calib", str(tmp_path / "nope.yaml"), "--out", str(tmp_path / "b"), "--no-progress"]) == 2
    assert "nope.yaml" in capsys.readouterr().err
    assert main(["generate", "--kitti-motion", str(kitti_dir), "--seqs", "42", "--out", str(tmp_path / "c")]) == 2


def test_existing_sequences_need_overwrite_which_leaves_no_stale_images(tmp_path, capsys):
    out = tmp_path / "o"
    clean = _write(tmp_path, """\
        sequences:
          - {name: "00", seed: 3, duration_s: 2.0}
        """)
    assert main(["generate", "--config", str(clean), "--out", str(out), "--no-progress"]) == 0
    assert len(list((out / "sequences" / "00" / "image_0").glob("*.png"))) == 21
    assert main(["generate", "--config", str(clean), "--out", str(out), "--no-progress"]) == 2
    assert "--overwrite" in capsys.readouterr().err
    faulty = _write(tmp_path, """\
        sequences:
          - {name: "00", seed: 3, duration_s: 2.0, conditions: {dropped_frame_probability: 0.4}}
        """)
    assert main(["generate", "--config", str(faulty), "--out", str(out), "--no-progress", "--overwrite"]) == 0
    dropped = np.load(out / "sequences" / "00" / "truth.npz")["dropped"]
    present = [(out / "sequences" / "00" / "image_0" / f"{k:06d}.png").is_file() for k in range(21)]
    assert dropped.any() and present == (~dropped).tolist()


def _interrupt_at_image(monkeypatch, k_stop: int):
    """Make writing image k_stop raise KeyboardInterrupt (Ctrl-C in the middle of a sequence); returns the undo."""
    import hybrid_vio.datasets.kitti as kitti
    write_image = kitti.write_kitti_image

    def interrupted(root, seq, k, image):
        if k == k_stop:
            raise KeyboardInterrupt
        write_image(root, seq, k, image)

    monkeypatch.setattr(kitti, "write_kitti_image", interrupted)
    return lambda: monkeypatch.setattr(kitti, "write_kitti_image", write_image)


def test_an_interrupted_generate_leaves_a_sequence_nobody_trusts_and_a_rerun_finishes_it(tmp_path, capsys,
                                                                                       monkeypatch):
    """Interrupted after 5 of 21 images: the sequence has no calib.yaml (written last), so loading it is refused with
    a hint; the same command again renders it whole without --overwrite."""
    out = tmp_path / "o"
    cfg = _write(tmp_path, """\
        sequences:
          - {name: "00", seed: 3, duration_s: 2.0}
        """)
    finish = _interrupt_at_image(monkeypatch, 5)
    assert main(["generate", "--config", str(cfg), "--out", str(out), "--no-progress"]) == 130  # as for Ctrl-C
    assert len(list((out / "sequences" / "00" / "image_0").glob("*.png"))) == 5
    assert not (out / "sequences" / "00" / "calib.yaml").exists()
    capsys.readouterr()
    assert main(["run", "--data", str(out), "--seq", "00", "--mode", "imu", "--out", str(tmp_path / "r")]) == 2
    assert "was interrupted has none yet: run the command again" in capsys.readouterr().err
    finish()
    assert main(["generate", "--config", str(cfg), "--out", str(out), "--no-progress"]) == 0
    assert len(load_kitti_odometry(out, "00").images) == 21
    assert len(list((out / "sequences" / "00" / "image_0").glob("*.png"))) == 21
    # an interrupted --overwrite leaves the sequence unfinished too (its old calib.yaml goes first)
    finish = _interrupt_at_image(monkeypatch, 5)
    assert main(["generate", "--config", str(cfg), "--out", str(out), "--no-progress", "--overwrite"]) == 130
    assert not (out / "sequences" / "00" / "calib.yaml").exists()
    finish()
    assert main(["generate", "--config", str(cfg), "--out", str(out), "--no-progress"]) == 0
    # a sequence without calib.yaml that generation did not start (real KITTI's layout) is not touched
    (out / "sequences" / "00" / "calib.yaml").unlink()
    (out / "sequences" / "00" / "truth.npz").unlink()
    assert main(["generate", "--config", str(cfg), "--out", str(out), "--no-progress"]) == 2
    assert "already exist; pass --overwrite" in capsys.readouterr().err
    assert len(list((out / "sequences" / "00" / "image_0").glob("*.png"))) == 21


def test_the_demo_rebuilds_a_test_set_left_unfinished_or_made_from_another_config(tmp_path, monkeypatch):
    from hybrid_vio.commands.demo import ensure_dataset
    root = tmp_path / "demo" / "data"
    first = _write(tmp_path, """\
        sequences:
          - {name: "00", seed: 3, duration_s: 1.0}
        """)
    finish = _interrupt_at_image(monkeypatch, 3)
    with pytest.raises(KeyboardInterrupt):
        ensure_dataset(first, root, progress=False)
    finish()
    ensure_dataset(first, root, progress=False)
    assert len(load_kitti_odometry(root, "00").images) == 11 and (root / ".demo_stamp").is_file()
    poses = read_kitti_poses(root / "poses" / "00.txt")
    other = tmp_path / "other.yaml"
    other.write_text(first.read_text().replace("seed: 3", "seed: 4"))
    ensure_dataset(other, root, progress=False)
    assert not np.allclose(read_kitti_poses(root / "poses" / "00.txt"), poses)
    (root / ".demo_stamp").unlink()  # a folder that demo did not make is not touched
    with pytest.raises(HybridVioError, match="holds files that demo did not make"):
        ensure_dataset(first, root, progress=False)
    assert len(list((root / "sequences" / "00" / "image_0").glob("*.png"))) == 11


@pytest.mark.slow  # renders in two processes: about 9 s
def test_parallel_generation_writes_the_same_sequences_as_one_process(tmp_path):
    cfg = _write(tmp_path, """\
        sequences:
          - {name: "00", seed: 21, duration_s: 2.0, conditions: {dropped_frame_probability: 0.2}}
          - {name: "01", seed: 22, duration_s: 2.0, conditions: {imu_gaps_per_minute: 30.0, light: overcast}}
          - {name: "02", seed: 23, duration_s: 2.0, motion: {kind: free, max_speed_m_s: 1.5}}
        """)
    one, two = tmp_path / "one", tmp_path / "two"
    assert main(["generate", "--config", str(cfg), "--out", str(one), "--no-progress", "--jobs", "1"]) == 0
    assert main(["generate", "--config", str(cfg), "--out", str(two), "--no-progress", "--jobs", "2"]) == 0
    for name in ("00", "01", "02"):
        images = sorted(p.name for p in (one / "sequences" / name / "image_0").glob("*.png"))
        assert images and images == sorted(p.name for p in (two / "sequences" / name / "image_0").glob("*.png"))
        for rel in [f"sequences/{name}/image_0/{i}" for i in images] + [f"poses/{name}.txt",
                                                                        f"sequences/{name}/times.txt"]:
            assert (one / rel).read_bytes() == (two / rel).read_bytes(), rel
        a, b = np.load(one / "sequences" / name / "truth.npz"), np.load(two / "sequences" / name / "truth.npz")
        assert all(np.array_equal(a[k], b[k]) for k in a.files)
        imu_a, imu_b = scipy.io.loadmat(one / "imu" / f"{name}.mat"), scipy.io.loadmat(two / "imu" / f"{name}.mat")
        assert np.array_equal(imu_a["imu_data_interp"], imu_b["imu_data_interp"])


def test_jobs_must_be_positive(tmp_path, capsys):
    cfg = _write(tmp_path, """\
        sequences:
          - {name: "00", seed: 1, duration_s: 2.0}
        """)
    assert main(["generate", "--config", str(cfg), "--out", str(tmp_path / "o"), "--jobs", "0"]) == 2
    assert "--jobs" in capsys.readouterr().err


@pytest.mark.slow  # about 4 s of rendering
def test_kitti_motion_in_several_worlds_keeps_motion_and_imu_and_varies_the_scene(kitti_dir, tmp_path):
    """--worlds 3: 04, 04_w1, 04_w2 share poses and IMU; world 0 is the single-world rendering; the others differ
    in their images and say which conditions they drew; two processes write the same files as one."""
    import hashlib
    import json
    one, two, single = tmp_path / "one", tmp_path / "two", tmp_path / "single"
    common = ["generate", "--kitti-motion", str(kitti_dir), "--seqs", "04", "--max-frames", "8", "--no-progress"]
    assert main(common + ["--worlds", "3", "--jobs", "1", "--out", str(one)]) == 0
    assert main(common + ["--worlds", "3", "--jobs", "2", "--out", str(two)]) == 0
    assert main(common + ["--out", str(single)]) == 0

    def digest(root, name):  # file bytes; the .mat by content (its header holds its creation time)
        files = sorted(p for p in (root / "sequences" / name).rglob("*") if p.is_file()) + [root / "poses" /
                                                                                          f"{name}.txt"]
        out = {p.relative_to(root).as_posix(): hashlib.md5(p.read_bytes()).hexdigest() for p in files}
        out["imu"] = hashlib.md5(scipy.io.loadmat(root / "imu" / f"{name}.mat")["imu_data_interp"].tobytes()).digest()
        return out

    for name in ("04", "04_w1", "04_w2"):
        assert digest(one, name) == digest(two, name)
    assert digest(one, "04") == digest(single, "04")
    worlds = [load_kitti_odometry(one, name) for name in ("04", "04_w1", "04_w2")]
    for w in worlds[1:]:
        np.testing.assert_array_equal(w.gt.poses, worlds[0].gt.poses)
        np.testing.assert_array_equal(w.imu.accel_m_s2, worlds[0].imu.accel_m_s2)
        assert not np.array_equal(w.images.read(4), worlds[0].images.read(4))
    summary = {s["name"]: s for s in json.loads((one / "generation.json").read_text())["sequences"]}
    assert set(summary) == {"04", "04_w1", "04_w2"} and summary["04_w2"]["trajectory"] == "04"
    assert summary["04_w1"]["world_settings"] != summary["04_w2"]["world_settings"]
