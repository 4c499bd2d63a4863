"""Bad files through the CLI: one-line errors naming the file (and line or frame) with exit status 2, before any
work is done, or, for a single unreadable frame inside a sequence, a duplicated or non-increasing camera time or a
NaN IMU sample, a skip with one warning that names the file; outputs written atomically. (README's list "Robustness:
faults and bad input", row by row.)

The loaders' own messages are tested in test_formats / test_kitti_loader / test_euroc_loader; here the whole chain
`hybrid-vio run` -> loader -> pipeline -> CLI is exercised, and what the pipeline does with a bad frame is checked
against the frames that were broken (which measurements are missing).
"""
import contextlib
import json
import logging
import shutil

import cv2
import numpy as np
import pytest
import yaml

from hybrid_vio import formats
from hybrid_vio.cli import main
from hybrid_vio.config import from_dict, to_dict
from hybrid_vio.trajectory import Trajectory
from test_training import TINY_MODEL, write_dataset

N = 12


@pytest.fixture(autouse=True)
def one_torch_thread():
    """The tiny network on a shared 2-core machine: more threads only contend."""
    import torch
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture
def kitti(tmp_path):
    """A KITTI-layout folder with sequence 00 (12 frames of 64x32) and a tiny untrained checkpoint."""
    from network.config import ModelConfig
    from network.model import build_model
    from hybrid_vio.checkpoint import save_checkpoint
    data = tmp_path / "data"
    write_dataset(data, names=("00",), n=N)
    cfg = from_dict(yaml.safe_load(TINY_MODEL), ModelConfig)
    save_checkpoint(tmp_path / "tiny.pt", {"model": build_model(cfg).state_dict(), "model_config": to_dict(cfg)})
    return data, tmp_path / "tiny.pt", tmp_path / "out"


def run(args, capsys):
    rc = main(["run", *map(str, args), "--no-progress"])
    captured = capsys.readouterr()
    return rc, captured.out, captured.err


def assert_one_line_error(rc, err, *needles, command="run"):
    assert rc == 2
    lines = [line for line in err.strip().splitlines() if not line.startswith("warning: ")]  # logged before it
    assert len(lines) == 1 and lines[0].startswith(f"hybrid-vio {command}: error: "), err
    for needle in needles:
        assert needle in lines[0], (needle, lines[0])


@pytest.fixture
def no_work(monkeypatch):
    """Makes any start of the real work (streaming a sequence, building training windows) fail the test: the
    errors below must come before it."""
    def refuse(*args, **kwargs):
        raise AssertionError("work started before the input was checked")
    import hybrid_vio.reporting
    import hybrid_vio.training
    monkeypatch.setattr(hybrid_vio.reporting, "run_sequence", refuse)
    monkeypatch.setattr(hybrid_vio.training, "load_sequences", refuse)


@pytest.fixture
def boundary_warnings(caplog):
    caplog.set_level(logging.WARNING, logger="hybrid_vio.sanitize")
    return lambda: [r.getMessage() for r in caplog.records if r.name == "hybrid_vio.sanitize"]


def network_run(data, ckpt, out, capsys, seq="00"):
    return run(["--data", data, "--seq", seq, "--mode", "network", "--checkpoint", ckpt, "--out", out], capsys)


def measured_pairs(out) -> np.ndarray:
    with np.load(out / "covariances.npz") as z:
        return np.isfinite(z["network_pose6"]).all(axis=1)


def image_path(data, k):
    return data / "sequences" / "00" / "image_0" / f"{k:06d}.png"


# ---------------------------------------------------------------- single bad frames: skipped with a warning
def test_truncated_image_is_skipped_with_a_warning_naming_it(kitti, capsys):
    data, ckpt, out = kitti
    path = image_path(data, 5)
    path.write_bytes(path.read_bytes()[:60])
    rc, stdout, err = network_run(data, ckpt, out, capsys)
    assert rc == 0, err
    warning = [line for line in err.splitlines() if "skipping unreadable frame" in line]  # warnings: stderr
    assert len(warning) == 1 and f"{path}, frame 5: image cannot be decoded" in warning[0]
    # the two pairs that use frame 5 have no measurement, every other pair has one
    expected = np.ones(N - 1, bool)
    expected[[4, 5]] = False
    np.testing.assert_array_equal(measured_pairs(out), expected)
    assert len(formats.read_kitti_poses(out / "trajectory_kitti.txt")) == N


def test_wrong_size_image_is_skipped_with_a_warning_naming_it(kitti, capsys):
    data, ckpt, out = kitti
    path = image_path(data, 3)
    cv2.imwrite(str(path), np.zeros((20, 40), np.uint8))
    rc, stdout, err = network_run(data, ckpt, out, capsys)
    assert rc == 0, err
    assert f"{path}, frame 3: image is 40x20, calibration says 64x32" in err
    expected = np.ones(N - 1, bool)
    expected[[2, 3]] = False
    np.testing.assert_array_equal(measured_pairs(out), expected)


def test_missing_image_inside_a_sequence_is_skipped_with_a_warning(kitti, capsys):
    data, ckpt, out = kitti
    path = image_path(data, 7)
    path.unlink()
    rc, stdout, err = network_run(data, ckpt, out, capsys)
    assert rc == 0, err
    expected = np.ones(N - 1, bool)
    expected[[6, 7]] = False
    np.testing.assert_array_equal(measured_pairs(out), expected)
    assert str(path) in err


def test_sequence_without_images_is_refused_by_network_modes(kitti, capsys):
    data, ckpt, out = kitti
    shutil.rmtree(data / "sequences" / "00" / "image_0")
    rc, _, err = network_run(data, ckpt, out, capsys)
    assert_one_line_error(rc, err, "00", "no images")


# ---------------------------------------------------------------- bad files: one line, exit 2
def test_nan_in_the_pose_file_names_file_and_line(kitti, capsys):
    data, _, out = kitti
    poses = data / "poses" / "00.txt"
    lines = poses.read_text().splitlines()
    lines[3] = " ".join(["nan"] + lines[3].split()[1:])
    poses.write_text("\n".join(lines) + "\n")
    rc, _, err = run(["--data", data, "--seq", "00", "--mode", "imu", "--out", out], capsys)
    assert_one_line_error(rc, err, f"{poses}:4", "NaN")
    assert not out.exists()


def test_wrong_column_count_in_times_names_file_and_line(kitti, capsys):
    data, _, out = kitti
    times = data / "sequences" / "00" / "times.txt"
    lines = times.read_text().splitlines()
    lines[6] += " 0.5"
    times.write_text("\n".join(lines) + "\n")
    rc, _, err = run(["--data", data, "--seq", "00", "--mode", "imu", "--out", out], capsys)
    assert_one_line_error(rc, err, f"{times}:7", "expected 1 columns, found 2")


def test_repeated_timestamp_in_times_is_dropped_with_its_pose_and_image(kitti, capsys, boundary_warnings):
    data, _, out = kitti
    times = data / "sequences" / "00" / "times.txt"
    lines = times.read_text().splitlines()
    lines[5] = lines[4]
    times.write_text("\n".join(lines) + "\n")
    rc, _, err = run(["--data", data, "--seq", "00", "--mode", "imu", "--out", out], capsys)
    assert rc == 0, err
    (warning,) = boundary_warnings()
    assert f"{times}" in warning and "dropped 1 of 12 camera frames" in warning and "first: line 6" in warning
    written = formats.read_tum(out / "trajectory.tum")
    expected_t = np.delete(np.array([float(v) for v in lines]), 5)
    np.testing.assert_allclose(written.t_s, expected_t, atol=1e-9)
    # the poses kept are those of the kept rows: the imu-mode estimate starts at frame 0's true pose
    truth = formats.read_kitti_poses(data / "poses" / "00.txt")
    np.testing.assert_allclose(written.poses[0], truth[0], atol=1e-6)
    assert json.loads((out / "summary.json").read_text())["stats"]["frames"] == N - 1


@pytest.mark.parametrize("nan_rows, gaps", [((33, 34), 1), ((33,), 0)])
def test_nan_rows_in_the_kitti_imu_file_make_an_imu_gap_unless_alone(kitti, capsys, boundary_warnings, nan_rows,
                                                                      gaps):
    """Two NaN rows in a row inside interval 3 (rows 30-40) make it an IMU gap; a lone one is bridged; one warning."""
    import scipy.io
    data, _, out = kitti
    mat = data / "imu" / "00.mat"
    rows = scipy.io.loadmat(mat)["imu_data_interp"]
    rows[list(nan_rows), 2] = np.nan
    scipy.io.savemat(mat, {"imu_data_interp": rows})
    rc, _, err = run(["--data", data, "--seq", "00", "--mode", "imu", "--out", out], capsys)
    assert rc == 0, err
    (warning,) = boundary_warnings()
    assert f"{mat}: dropped {len(nan_rows)} of 111 IMU samples" in warning
    summary = json.loads((out / "summary.json").read_text())
    assert summary["stats"]["imu_gap_intervals"] == gaps
    assert len(formats.read_kitti_poses(out / "trajectory_kitti.txt")) == N


def test_unknown_kitti_sequence_without_calibration_is_refused(kitti, capsys):
    data, _, out = kitti
    shutil.copytree(data / "sequences" / "00", data / "sequences" / "77")
    shutil.copy(data / "poses" / "00.txt", data / "poses" / "77.txt")
    (data / "sequences" / "77" / "calib.yaml").unlink()
    rc, _, err = run(["--data", data, "--seq", "77", "--mode", "imu", "--out", out], capsys)
    assert_one_line_error(rc, err, "no built-in KITTI calibration for sequence '77'", "calib.yaml")


def test_unknown_kitti_sequence_error_names_the_missing_calibration_file(kitti, capsys):
    data, _, out = kitti
    shutil.copytree(data / "sequences" / "00", data / "sequences" / "77")
    shutil.copy(data / "poses" / "00.txt", data / "poses" / "77.txt")
    (data / "sequences" / "77" / "calib.yaml").unlink()
    rc, _, err = run(["--data", data, "--seq", "77", "--mode", "imu", "--out", out], capsys)
    assert_one_line_error(rc, err, str(data / "sequences" / "77" / "calib.yaml"))


@pytest.fixture
def euroc(tmp_path, euroc_clip_copy):
    """A copy of the real EuRoC clip's text files (conftest's `euroc_clip_copy`) and an output folder."""
    return euroc_clip_copy, tmp_path / "out"


def _edit_line(path, index, edit):
    lines = path.read_text().splitlines()
    lines[index] = edit(lines[index])
    path.write_text("\n".join(lines) + "\n")


def test_euroc_imu_csv_line_with_a_missing_column(euroc, capsys):
    data, out = euroc
    csv = data / "mav0" / "imu0" / "data.csv"
    _edit_line(csv, 9, lambda s: s.rsplit(",", 1)[0])
    rc, _, err = run(["--data", data, "--mode", "imu", "--out", out], capsys)
    assert_one_line_error(rc, err, f"{csv}:10", "expected 7 columns, found 6")


def test_euroc_image_list_line_with_an_extra_column(euroc, capsys):
    data, out = euroc
    csv = data / "mav0" / "cam0" / "data.csv"
    _edit_line(csv, 4, lambda s: s + ",extra")
    rc, _, err = run(["--data", data, "--mode", "imu", "--out", out], capsys)
    assert_one_line_error(rc, err, f"{csv}:5", "expected 2 columns")


def test_euroc_ground_truth_with_nan(euroc, capsys):
    data, out = euroc
    csv = data / "mav0" / "state_groundtruth_estimate0" / "data.csv"
    _edit_line(csv, 20, lambda s: ",".join(s.split(",")[:2] + ["nan"] + s.split(",")[3:]))
    rc, _, err = run(["--data", data, "--mode", "imu", "--out", out], capsys)
    assert_one_line_error(rc, err, f"{csv}:21", "NaN")


@pytest.mark.parametrize("edit, kind", [
    (lambda s: ",".join(s.split(",")[:4] + ["nan"] + s.split(",")[5:]), "1 not finite"),
    (lambda s: ",".join([str(int(s.split(",")[0]) - 10_000_000)] + s.split(",")[1:]), "1 whose time does not"),
])
def test_euroc_imu_csv_with_nan_or_a_time_going_back_is_dropped_with_a_warning(euroc, capsys, boundary_warnings,
                                                                                edit, kind):
    data, out = euroc
    csv = data / "mav0" / "imu0" / "data.csv"
    _edit_line(csv, 30, edit)
    rc, _, err = run(["--data", data, "--mode", "imu", "--out", out], capsys)
    assert rc == 0, err
    (warning,) = boundary_warnings()
    assert f"{csv}: dropped 1 of 29120 IMU samples" in warning and kind in warning and "first: line 31" in warning
    summary = json.loads((out / "summary.json").read_text())
    assert summary["stats"]["frames"] == 185 and summary["stats"]["imu_gap_intervals"] == 0  # a lone one: bridged


def test_euroc_duplicated_image_row_is_dropped_with_a_warning(euroc, capsys, boundary_warnings):
    data, out = euroc
    csv = data / "mav0" / "cam0" / "data.csv"
    lines = csv.read_text().splitlines()
    lines.insert(8, lines[7])
    csv.write_text("\n".join(lines) + "\n")
    rc, _, err = run(["--data", data, "--mode", "imu", "--out", out], capsys)
    assert rc == 0, err
    (warning,) = boundary_warnings()
    assert f"{csv}: dropped 1 of 186 camera frames" in warning and "first: line 9" in warning
    assert len(formats.read_tum(out / "trajectory.tum")) == 185


@pytest.mark.parametrize("sensor", ["cam0", "imu0"])
def test_euroc_missing_sensor_calibration(euroc, capsys, sensor):
    data, out = euroc
    path = data / "mav0" / sensor / "sensor.yaml"
    path.unlink()
    rc, _, err = run(["--data", data, "--mode", "imu", "--out", out], capsys)
    assert_one_line_error(rc, err, f"{path}: file not found")


def test_euroc_intrinsics_that_cannot_be_a_camera_name_their_file(euroc, capsys):
    data, out = euroc
    path = data / "mav0" / "cam0" / "sensor.yaml"
    path.write_text(path.read_text().replace("intrinsics: [", "intrinsics: [-"))
    rc, _, err = run(["--data", data, "--mode", "imu", "--out", out], capsys)
    assert_one_line_error(rc, err, f"{path}: camera intrinsics must be finite with focal lengths > 0")


def test_euroc_missing_image_list(euroc, capsys):
    data, out = euroc
    path = data / "mav0" / "cam0" / "data.csv"
    path.unlink()
    rc, _, err = run(["--data", data, "--mode", "imu", "--out", out], capsys)
    assert_one_line_error(rc, err, f"{path}: file not found")


# ---------------------------------------------------------------- refused before any work
def test_generated_sequence_without_calibration_is_refused(kitti, capsys, no_work):
    """64x32 rendered images in a folder whose sequence 00 lost its calib.yaml: the built-in calibration of real
    KITTI 00 (1241x376) must not stand in (before: 0 network measurements, exit 0)."""
    data, ckpt, out = kitti
    calib = data / "sequences" / "00" / "calib.yaml"
    calib.unlink()
    rc, _, err = network_run(data, ckpt, out, capsys)
    assert_one_line_error(rc, err, f"{calib}: no calibration file, and the images are 64x32, not the 1241x376")
    shutil.rmtree(data / "sequences" / "00" / "image_0")
    (data / "generation.json").write_text("{}")
    rc, _, err = run(["--data", data, "--seq", "00", "--mode", "imu", "--out", out], capsys)
    assert_one_line_error(rc, err, f"{calib}: no calibration file in a generated folder")
    assert not out.exists()


def test_gravity_in_g_units_in_calib_yaml_is_refused_naming_the_file(kitti, capsys, no_work):
    data, _, out = kitti
    calib = data / "sequences" / "00" / "calib.yaml"
    fields = yaml.safe_load(calib.read_text())
    fields["gravity_world_m_s2"] = [0.0, 1.0, 0.0]
    calib.write_text(yaml.safe_dump(fields))
    rc, _, err = run(["--data", data, "--seq", "00", "--mode", "imu", "--init", "gt", "--out", out], capsys)
    assert_one_line_error(rc, err, str(calib), "gravity_world_m_s2 must have Earth's magnitude", "|g| = 1.000")


def test_a_euroc_folder_refuses_another_sequence_name(euroc, capsys, no_work):
    data, out = euroc
    rc, _, err = run(["--data", data, "--seq", "77", "--mode", "imu", "--out", out], capsys)
    assert_one_line_error(rc, err, f"a EuRoC folder holds one sequence, {data.name!r}: --seq '77' names another "
                                   "(leave --seq out, or name that one)")
    assert not out.exists()
    rc = main(["compare", "--data", str(data), "--seqs", "77", "--checkpoint", "ema_vio_synthetic.pt", "--out",
               str(out)])  # compare has no --seq to leave out
    assert_one_line_error(rc, capsys.readouterr().err, f"--seqs '77' names another (--seqs {data.name})",
                          command="compare")
    assert not out.exists()


def test_imu_mode_refuses_a_checkpoint_that_is_not_one_though_it_runs_no_network(euroc, tmp_path, capsys, no_work):
    """A --checkpoint given in imu mode is not used, but a wrong one is still a user's mistake: said, not ignored."""
    data, out = euroc
    rc, _, err = run(["--data", data, "--mode", "imu", "--checkpoint", tmp_path / "nosuch.pt", "--out", out], capsys)
    assert_one_line_error(rc, err, f"{tmp_path / 'nosuch.pt'}: checkpoint not found")
    not_one = tmp_path / "graph.yaml"
    not_one.write_text("max_speed_m_s: 10\n")
    rc, _, err = run(["--data", data, "--mode", "imu", "--checkpoint", not_one, "--out", out], capsys)
    assert_one_line_error(rc, err, f"{not_one}: not a readable checkpoint")
    assert not out.exists()


def test_demo_refuses_a_missing_checkpoint_and_a_bad_config_before_any_work(tmp_path, capsys, caplog):
    rc = main(["demo", "--checkpoint", str(tmp_path / "nope.pt"), "--out", str(tmp_path / "d")])
    assert_one_line_error(rc, capsys.readouterr().err, f"{tmp_path / 'nope.pt'}: checkpoint not found", command="demo")
    bad = tmp_path / "bad.yaml"
    bad.write_text("sequences:\n  - name: a\n    seeed: 1\n")
    with caplog.at_level(logging.INFO):
        rc = main(["demo", "--dataset-config", str(bad), "--out", str(tmp_path / "d")])
    assert_one_line_error(rc, capsys.readouterr().err, "key 'sequences[0].seeed': unknown key", command="demo")
    assert not any("building" in r.getMessage() for r in caplog.records)
    assert not (tmp_path / "d" / "data").exists()


def test_out_naming_an_existing_file_is_refused(kitti, capsys, no_work, tmp_path):
    data, ckpt, _ = kitti
    out = tmp_path / "taken.txt"
    out.write_text("keep me\n")
    rc, _, err = network_run(data, ckpt, out, capsys)
    assert_one_line_error(rc, err, f"{out}: --out must name a folder, but it is an existing file")
    rc, _, err = run(["--data", data, "--seq", "00", "--mode", "imu", "--out", out / "sub"], capsys)
    assert_one_line_error(rc, err, f"--out lies under {out}, which is an existing file, not a folder")
    assert out.read_text() == "keep me\n"
    assert main(["compare", "--data", str(data), "--seqs", "00", "--checkpoint", str(ckpt), "--out", str(out),
                 "--no-progress"]) == 2
    assert_one_line_error(2, capsys.readouterr().err, "--out must name a folder", command="compare")
    assert main(["generate", "--config", "configs/synthetic/default_test.yaml", "--out", str(out)]) == 2
    assert_one_line_error(2, capsys.readouterr().err, "--out must name a folder", command="generate")
    assert main(["calibrate", "--data", str(data), "--seqs", "00", "--out", str(tmp_path)]) == 2
    assert_one_line_error(2, capsys.readouterr().err, f"{tmp_path}: --out must name a file, but it is an existing "
                                                      "folder", command="calibrate")


def test_checkpoint_whose_config_does_not_fit_its_weights_is_one_line(kitti, capsys, no_work):
    from hybrid_vio.checkpoint import load_checkpoint, save_checkpoint
    data, ckpt, out = kitti
    payload = load_checkpoint(ckpt)
    payload["model_config"]["visual"]["feature_dim"] = 24  # the weights were made with 16
    save_checkpoint(ckpt, {k: v for k, v in payload.items() if k not in ("format", "version")})
    rc, _, err = network_run(data, ckpt, out, capsys)
    assert_one_line_error(rc, err, f"{ckpt}: the weights do not fit the model config stored with them: tensor "
                                   "'visual_encoder.fc.weight' is (16, 16) in the checkpoint, the config builds "
                                   "(24, 16)", "more tensors differ")


def test_graph_config_errors_name_file_and_key(kitti, capsys, no_work, tmp_path):
    data, _, out = kitti
    cfg = tmp_path / "graph.yaml"
    cfg.write_text("lag_s: 3.0\nimu_gap_s: 0.03\n")
    rc, _, err = run(["--data", data, "--seq", "00", "--mode", "imu", "--graph-config", cfg, "--out", out], capsys)
    assert_one_line_error(rc, err, f"{cfg}, key 'imu_gap_s': imu_gap_s is not set in a config")
    cfg.write_text("lag_s: [3.0\n")  # malformed YAML
    rc, _, err = run(["--data", data, "--seq", "00", "--mode", "imu", "--graph-config", cfg, "--out", out], capsys)
    assert_one_line_error(rc, err, f"{cfg}:", "not valid YAML")
    cfg.write_text("lag_seconds: 3.0\n")
    rc, _, err = run(["--data", data, "--seq", "00", "--mode", "imu", "--graph-config", cfg, "--out", out], capsys)
    assert_one_line_error(rc, err, f"{cfg}, key 'lag_seconds': unknown key")


@pytest.fixture
def training_run(tmp_path):
    from test_training import TINY_MODEL
    data = tmp_path / "train_data"
    write_dataset(data, names=("00", "01"), n=N)
    (tmp_path / "tiny.yaml").write_text(TINY_MODEL)
    cfg = tmp_path / "train.yaml"
    cfg.write_text("model_config: tiny.yaml\ntrain_seqs: ['00']\nval_seqs: ['01']\nepochs: 1\nbatch_size: 4\n"
                   "lr: 0.003\nwarmup_steps: 1\ncheckpoint_every_steps: 50\nseed: 5\n")
    return cfg, data, tmp_path / "run"


def train_cli(cfg, data, out, capsys, *extra):
    rc = main(["train", "--config", str(cfg), "--data", str(data), "--out", str(out), "--no-progress", *extra])
    captured = capsys.readouterr()
    return rc, captured.out, captured.err


@pytest.mark.slow  # about 4.5 s: 29 training steps
def test_a_diverging_training_stops_with_one_line_and_keeps_its_last_checkpoint(training_run, capsys, monkeypatch):
    """From step 5 on the loss is NaN: those steps change nothing, and 25 of them in a row end the run."""
    import network.loss
    loss, calls = network.loss.vio_loss, []

    def diverging(*args, **kwargs):
        calls.append(1)
        terms = loss(*args, **kwargs)
        return {k: v * float("nan") for k, v in terms.items()} if len(calls) > 4 else terms

    monkeypatch.setattr(network.loss, "vio_loss", diverging)
    cfg, data, out = training_run
    text = cfg.read_text()
    for old, new in (("epochs: 1", "epochs: 40"), ("batch_size: 4", "batch_size: 1"),
                     ("checkpoint_every_steps: 50", "checkpoint_every_steps: 2")):
        text = text.replace(old, new)
    cfg.write_text(text)
    rc, _, err = train_cli(cfg, data, out, capsys)
    assert_one_line_error(rc, err, "the training diverged: the gradient was not finite for 25 steps in a row",
                          f"{out / 'checkpoints' / 'last.pt'} holds step", command="train")
    assert len(calls) == 29
    import torch

    from hybrid_vio.checkpoint import load_checkpoint
    saved = load_checkpoint(out / "checkpoints" / "last.pt")
    assert all(torch.isfinite(v).all() for v in saved["model"].values() if v.is_floating_point())


@pytest.mark.slow  # about 4 s: the training's data are read first
def test_a_one_frame_training_sequence_is_refused_in_one_line(training_run, capsys):
    cfg, data, out = training_run
    write_dataset(data, names=("02",), n=1)
    cfg.write_text(cfg.read_text().replace("train_seqs: ['00']", "train_seqs: ['00', '02']"))
    rc, _, err = train_cli(cfg, data, out, capsys)
    assert_one_line_error(rc, err, "sequence 02 has 1 frame(s): a frame pair needs 2", command="train")


@pytest.mark.parametrize("key", ["fit_fusion: true", "calibration_holdout_share: 0.2"])
def test_steps_after_training_that_need_validation_are_refused_without_it(training_run, capsys, no_work, key):
    cfg, data, out = training_run
    cfg.write_text(cfg.read_text().replace("val_seqs: ['01']\n", "") + key + "\n")
    rc, _, err = train_cli(cfg, data, out, capsys)
    assert_one_line_error(rc, err, str(cfg), "fit_fusion and calibration_holdout_share need val_seqs", command="train")


@pytest.mark.slow  # about 2.6 s
def test_resuming_a_run_at_its_max_steps_takes_no_step_more(training_run, capsys):
    from hybrid_vio.checkpoint import load_checkpoint
    cfg, data, out = training_run
    assert train_cli(cfg, data, out, capsys, "--max-steps", "2")[0] == 0
    rc, stdout, _ = train_cli(cfg, data, out, capsys, "--resume", "--max-steps", "2")
    assert rc == 0 and "stopped after step 2 (--max-steps)" in stdout
    assert load_checkpoint(out / "checkpoints" / "last.pt")["global_step"] == 2


def test_resume_tells_training_from_validation_sequences_of_the_same_name(tmp_path):
    """The synthetic config trains on 00-95 of one folder and validates on 00-07 of another: each 00 is checked
    against its own, and a data-parallel process without the validation set resumes."""
    from types import SimpleNamespace

    from hybrid_vio.errors import HybridVioError
    from hybrid_vio.training import _check_resumed_data, run_fingerprint

    def seq(offset):
        return SimpleNamespace(name="00", cam_t_s=np.arange(5.0) + offset, gt=None, imu=None, images=None), None
    saved = run_fingerprint([seq(0.0)], [seq(0.5)])
    assert len(saved) == 2
    folders = {"train": tmp_path / "train", "val": tmp_path / "val"}
    _check_resumed_data(saved, run_fingerprint([seq(0.0)], [seq(0.5)]), folders, tmp_path)
    _check_resumed_data(saved, run_fingerprint([seq(0.0)], []), folders, tmp_path)  # another DDP process
    for now, says in ((run_fingerprint([seq(0.1)], [seq(0.5)]), f"training sequence 00 of {folders['train']}"),
                      (run_fingerprint([seq(0.0)], [seq(0.1)]), f"validation sequence 00 of {folders['val']}")):
        with pytest.raises(HybridVioError, match=says):
            _check_resumed_data(saved, now, folders, tmp_path)


@pytest.mark.slow  # about 3 s: three short trainings
def test_resume_on_other_data_is_refused_and_on_a_moved_copy_goes_on(training_run, capsys):
    cfg, data, out = training_run
    assert train_cli(cfg, data, out, capsys, "--max-steps", "1")[0] == 0
    other = data.parent / "other_data"
    write_dataset(other, names=("00", "01"), n=N, seed=9)  # the same names, other images and IMU
    rc, _, err = train_cli(cfg, other, out, capsys, "--resume", "--max-steps", "2")
    assert_one_line_error(rc, err, f"--resume: training sequence 00 of {other} is not the one the run in {out} was "
                                   "trained on", command="train")
    moved = data.parent / "moved_data"
    shutil.copytree(data, moved)
    rc, stdout, err = train_cli(cfg, moved, out, capsys, "--resume", "--max-steps", "2")
    assert rc == 0 and "stopped after step 2 (--max-steps)" in stdout, err


def test_imu_timing_is_found_next_to_the_train_config(training_run, capsys, monkeypatch, tmp_path):
    from hybrid_vio.config import load_config
    from hybrid_vio.training import TrainConfig, _imu_timing
    cfg, data, out = training_run
    (cfg.parent / "timing.yaml").write_text("frame_period_s: 0.25\n")
    cfg.write_text(cfg.read_text() + "imu_timing: timing.yaml\n")
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    monkeypatch.chdir(elsewhere)
    assert _imu_timing(cfg, load_config(cfg, TrainConfig)).frame_period_s == 0.25
    cfg.write_text(cfg.read_text().replace("timing.yaml", "missing.yaml"))
    monkeypatch.setattr("hybrid_vio.training.load_sequences", lambda *a, **k: pytest.fail("work started"))
    rc, _, err = train_cli(cfg, data, out, capsys)
    assert_one_line_error(rc, err, f"{cfg}, key 'imu_timing': IMU timing file 'missing.yaml' not found next to the "
                                   f"file or in {elsewhere}", command="train")


def test_val_seqs_naming_a_missing_sequence_says_so(training_run, capsys, no_work):
    cfg, data, out = training_run
    cfg.write_text(cfg.read_text().replace("val_seqs: ['01']", "val_seqs: ['01', '07']"))
    rc, _, err = train_cli(cfg, data, out, capsys)
    assert_one_line_error(rc, err, f"{cfg}, key 'val_seqs': val_seqs: sequence 07 is not in {data}",
                          command="train")
    assert "calib" not in err


@pytest.mark.parametrize("lines, message", [
    ("calibration_seqs: ['01', '07']\n", "key 'calibration_seqs': calibration_seqs: sequence 07 is not in"),
    ("calibration_seqs: ['00']\n", "key 'calibration_seqs': sequences ['00'] of"),
])
def test_calibration_seqs_are_checked_before_training(training_run, capsys, no_work, lines, message):
    cfg, data, out = training_run
    cfg.write_text(cfg.read_text() + lines)
    rc, _, err = train_cli(cfg, data, out, capsys)
    assert_one_line_error(rc, err, f"{cfg}, {message}", command="train")


def test_calibration_seqs_without_val_seqs_are_refused(training_run, capsys, no_work):
    cfg, data, out = training_run
    cfg.write_text(cfg.read_text().replace("val_seqs: ['01']", "val_seqs: []") + "calibration_seqs: ['01']\n")
    rc, _, err = train_cli(cfg, data, out, capsys)
    assert_one_line_error(rc, err, f"{cfg}, key 'calibration_seqs': calibration_seqs needs val_seqs",
                          command="train")


def test_fit_fusion_on_validation_too_short_for_a_drift_is_refused_before_training(tmp_path, capsys, monkeypatch):
    from test_training import TINY_MODEL
    import hybrid_vio.training
    data = tmp_path / "train_data"
    write_dataset(data, names=("00", "01"), n=9)  # 01 moves 1 m per frame: 8 m
    (tmp_path / "tiny.yaml").write_text(TINY_MODEL)
    cfg = tmp_path / "train.yaml"
    cfg.write_text("model_config: tiny.yaml\ntrain_seqs: ['00']\nval_seqs: ['01']\nepochs: 1\nbatch_size: 2\n"
                   "fit_fusion: true\n")
    monkeypatch.setattr(hybrid_vio.training, "_accumulate_gradients", lambda *a, **k: pytest.fail("training began"))
    rc, _, err = train_cli(cfg, data, tmp_path / "run", capsys)
    assert_one_line_error(rc, err, f"{cfg}, key 'fit_fusion': fit_fusion: the validation sequences are too short "
                                   "for a relative error over 10 m", command="train")


def test_resume_of_a_finished_run_says_it_is_finished_with_its_metrics(training_run, capsys, monkeypatch):
    cfg, data, out = training_run
    rc, stdout, err = train_cli(cfg, data, out, capsys)
    assert rc == 0, err
    import hybrid_vio.training
    monkeypatch.setattr(hybrid_vio.training, "load_sequences", lambda *a, **k: pytest.fail("work started"))
    rc, _, err = train_cli(cfg, data, out, capsys, "--resume")
    last = (out / "metrics.csv").read_text().splitlines()[-1].split(",")
    assert_one_line_error(rc, err, f"the run in {out} is already finished (1 of 1 epochs; metrics.csv epoch 0: "
                                   f"loss {float(last[2]):.4f}, validation t_rel", "nothing to resume",
                          command="train")
    rc, _, err = train_cli(cfg, data, out.parent / "never_started", capsys, "--resume")
    assert_one_line_error(rc, err, "holds no run to resume", command="train")


@pytest.mark.parametrize("missing", ["variance_scale", "validation"])
def test_resume_finishes_a_run_killed_after_its_last_epoch(training_run, capsys, missing):
    """Killed while the variance scale was fitted (best.pt without it), or after that and before the validation
    record was written: --resume does what was left, no epoch, and says so."""
    from hybrid_vio.checkpoint import load_checkpoint, save_checkpoint
    cfg, data, out = training_run
    rc, done, _ = train_cli(cfg, data, out, capsys)
    assert rc == 0 and done.startswith("done: epoch 0")
    best = out / "checkpoints" / "best.pt"
    stored = load_checkpoint(best)
    kept = stored.pop(missing)
    save_checkpoint(best, {k: v for k, v in stored.items() if k not in ("format", "version")})
    before = (out / "metrics.csv").read_text()
    rc, resumed, err = train_cli(cfg, data, out, capsys, "--resume")
    assert rc == 0, err
    assert (out / "metrics.csv").read_text() == before
    assert load_checkpoint(best)[missing] == kept
    assert resumed == done  # the run's last epoch, reported again


# ---------------------------------------------------------------- atomic outputs
class _FailingHandle:
    """A file handle that raises `error` on its `fail_at`-th write, after passing the earlier ones through."""

    def __init__(self, handle, fail_at, error):
        self.handle, self.fail_at, self.error, self.writes = handle, fail_at, error, 0

    def write(self, text):
        self.writes += 1
        if self.writes == self.fail_at:
            raise self.error
        return self.handle.write(text)

    def __getattr__(self, name):
        return getattr(self.handle, name)


def _interrupt_writes(monkeypatch, fail_at, error):
    real = formats.atomic_write

    @contextlib.contextmanager
    def failing(path, mode="w"):
        with real(path, mode) as handle:
            yield _FailingHandle(handle, fail_at, error)
    monkeypatch.setattr(formats, "atomic_write", failing)


def _poses(n, offset):
    T = np.tile(np.eye(4), (n, 1, 1))
    T[:, 0, 3] = np.arange(n) + offset
    return T


@pytest.mark.parametrize("error", [OSError("disk full"), KeyboardInterrupt()])
def test_interrupted_trajectory_write_keeps_the_previous_file(tmp_path, monkeypatch, error):
    path = tmp_path / "trajectory_kitti.txt"
    formats.write_kitti_poses(path, _poses(50, 0.0))
    before = path.read_bytes()
    _interrupt_writes(monkeypatch, 20, error)
    with pytest.raises(type(error)):
        formats.write_kitti_poses(path, _poses(50, 100.0))
    assert path.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["trajectory_kitti.txt"]  # no temp file left
    np.testing.assert_array_equal(formats.read_kitti_poses(path), _poses(50, 0.0))


def test_interrupted_first_write_leaves_no_file(tmp_path, monkeypatch):
    _interrupt_writes(monkeypatch, 3, OSError("disk full"))
    traj = Trajectory(0.1 * np.arange(10), _poses(10, 0.0))
    with pytest.raises(OSError):
        formats.write_tum(tmp_path / "trajectory.tum", traj)
    assert list(tmp_path.iterdir()) == []


# ---------------------------------------------------------------- command-line input that argparse or a folder refuses
def cli(capsys, *argv):
    try:
        rc = main(list(argv))
    except SystemExit as stop:  # argparse's usage errors exit from inside parse_args
        rc = stop.code
    captured = capsys.readouterr()
    return rc, captured.out, captured.err


@pytest.mark.parametrize("command, argv, says", [
    ("run", ["--mode", "bogus"], "argument --mode: invalid choice: 'bogus'"),
    ("run", ["--threads", "abc"], "argument --threads: invalid int value: 'abc'"),
    ("evaluate", ["--gt", "a", "--est", "b", "--max-time-diff", "-1"], "must be a finite number >= 0, got -1"),
    ("evaluate", ["--gt", "a", "--est", "b", "--format", "bogus"], "argument --format: invalid choice"),
    ("evaluate", ["--gt", "a", "--est", "b", "--bogus"], "unrecognized arguments: --bogus"),  # the command's own
    ("run", ["--data", "d", "--out", "o", "extra"], "unrecognized arguments: extra"),
])
def test_usage_errors_are_one_line_too(capsys, command, argv, says):
    rc, _, err = cli(capsys, command, *argv)
    assert_one_line_error(rc, err, says, f"(see hybrid-vio {command} --help)", command=command)


def test_no_command_is_a_usage_error(capsys):
    rc, out, err = cli(capsys)
    assert rc == 2 and out == "" and "usage: hybrid-vio" in err


@pytest.mark.parametrize("argv", [["--bogus"], ["--bogus", "run", "--data", "d", "--out", "o"]])
def test_an_unknown_option_before_the_command_is_the_top_levels(capsys, argv):
    rc, _, err = cli(capsys, *argv)
    assert rc == 2 and err.strip() == "hybrid-vio: error: unrecognized arguments: --bogus (see hybrid-vio --help)"


def test_a_data_folder_that_is_not_there_is_named_as_such(tmp_path, capsys):
    missing = tmp_path / "nowhere"
    rc, _, err = cli(capsys, "run", "--data", str(missing), "--mode", "imu", "--out", str(tmp_path / "r"))
    assert_one_line_error(rc, err, f"{missing}: no such data folder")
    rc, _, err = cli(capsys, "train", "--config", "configs/train/synthetic_cpu.yaml", "--data", str(missing), "--out",
                     str(tmp_path / "t"))
    assert_one_line_error(rc, err, f"{missing}: --data: no such folder", command="train")
    assert not (tmp_path / "r").exists() and not (tmp_path / "t").exists()


def test_options_an_imu_only_run_on_euroc_cannot_use_are_refused(euroc_clip_dir, tmp_path, capsys):
    base = ["run", "--data", str(euroc_clip_dir), "--mode", "imu", "--out", str(tmp_path / "r")]
    rc, _, err = cli(capsys, *base, "--device", "bogus")
    assert_one_line_error(rc, err, "--device 'bogus' is not a device")
    rc, _, err = cli(capsys, *base, "--imu-timing", "configs/calibration/kitti_imu.yaml")
    assert_one_line_error(rc, err, "--imu-timing is the KITTI IMU's timing file; a EuRoC folder's IMU rows carry")
    assert not (tmp_path / "r").exists()


def test_generate_max_frames_shorter_than_a_rendered_sequence_is_one_line(tmp_path, capsys):
    rc, _, err = cli(capsys, "generate", "--config", "configs/synthetic/default_val.yaml", "--max-frames", "10",
                     "--out", str(tmp_path / "g"))
    assert_one_line_error(rc, err, "--max-frames 10 is 0.9 s of 0.1-s frames", "(--max-frames 11 or more)",
                          command="generate")


def test_fit_fusion_names_a_shipped_checkpoint_but_does_not_write_into_it(tmp_path, capsys, monkeypatch):
    from hybrid_vio.resources import checkpoints_dir
    monkeypatch.chdir(tmp_path)  # where no file of that name is
    rc, _, err = cli(capsys, "fit-fusion", "--checkpoint", "ema_vio_synthetic.pt", "--val-data", str(tmp_path))
    assert_one_line_error(rc, err, f"--checkpoint ema_vio_synthetic.pt is the shipped "
                                   f"{checkpoints_dir() / 'ema_vio_synthetic.pt'}", "--out", command="fit-fusion")


def test_fit_fusion_does_not_write_into_an_installed_package(tmp_path, capsys, monkeypatch):
    """A wheel's package folder has no pyproject.toml beside it: its shipped checkpoint, named by its full path, is
    not fitted in place either (a source checkout's is: README's recipes refit the repository's own)."""
    import shutil
    import hybrid_vio.resources as resources
    site = tmp_path / "site-packages" / "hybrid_vio"
    (site / "data" / "checkpoints").mkdir(parents=True)
    installed = site / "data" / "checkpoints" / "ema_vio_synthetic.pt"
    shutil.copy(resources.checkpoints_dir() / "ema_vio_synthetic.pt", installed)
    monkeypatch.setattr(resources, "package_dir", lambda: site)
    assert resources.is_installed_file(installed) and not resources.is_installed_file(tmp_path / "mine.pt")
    rc, _, err = cli(capsys, "fit-fusion", "--checkpoint", str(installed), "--val-data", str(tmp_path))
    assert_one_line_error(rc, err, "is the shipped", "--out", command="fit-fusion")
