"""benchmarks/imu_bands.py: the band split that decides which part of the real IMU the twin lacks, and its inputs."""
from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "benchmarks"))

from imu_bands import band_of, band_split, parse_addition  # noqa: E402

RATE_HZ = 96.0  # the KITTI IMU's row rate: 10 rows per 0.10414 s frame


def _sines(t: np.ndarray, freqs_hz) -> np.ndarray:
    return np.stack([np.sin(2 * np.pi * f * t) for f in freqs_hz], axis=1).sum(axis=1, keepdims=True)


def test_bands_add_up_to_the_signal_and_each_holds_its_own_sine():
    t = np.arange(20000) / RATE_HZ
    x = _sines(t, [0.1, 2.0, 20.0])
    bands = band_split(x, RATE_HZ, [0.5, 8.0])
    np.testing.assert_allclose(sum(bands), x, atol=1e-12)
    middle = slice(2000, -2000)  # away from the filters' edge transients
    for band, f in zip(bands, [0.1, 2.0, 20.0]):
        np.testing.assert_allclose(band[middle], _sines(t, [f])[middle], atol=0.01)


def test_band_of_takes_open_ends_as_zero_and_nyquist():
    t = np.arange(20000) / RATE_HZ
    x = np.hstack([_sines(t, [0.1, 20.0]), _sines(t, [2.0, 40.0])])
    middle = slice(2000, -2000)
    np.testing.assert_allclose(band_of(x, RATE_HZ, 0, 5.5)[middle], np.hstack([_sines(t, [0.1]), _sines(t, [2.0])])
                               [middle], atol=0.01)
    np.testing.assert_allclose(band_of(x, RATE_HZ, 5.5, np.inf)[middle],
                               np.hstack([_sines(t, [20.0]), _sines(t, [40.0])])[middle], atol=0.01)
    np.testing.assert_allclose(band_of(x, RATE_HZ, 0, np.inf), x)
    with pytest.raises(ValueError, match="Nyquist"):
        band_of(x, RATE_HZ, 50.0, 60.0)


def test_band_edges_must_increase_inside_the_nyquist_range():
    x = np.zeros((100, 1))
    for edges in ([5.0, 1.0], [1.0, 1.0], [0.0], [48.0]):
        with pytest.raises(ValueError, match="band edges"):
            band_split(x, RATE_HZ, edges)


def test_additions_name_channels_groups_and_a_band():
    assert parse_addition("accel_y:0-5.5") == (("accel_y",), 0.0, 5.5)
    assert parse_addition("gyro,accel_x:5.5-inf") == (("gyro_x", "gyro_y", "gyro_z", "accel_x"), 5.5, np.inf)
    assert parse_addition("all,accel:0-1")[0] == ("accel_x", "accel_y", "accel_z", "gyro_x", "gyro_y", "gyro_z")
    for bad in ("accel_y", "accel_q:0-1", "accel_y:3-1", "accel_y:a-b", "accel_y:nan-1"):
        with pytest.raises(ValueError, match="--add"):
            parse_addition(bad)


def test_the_script_answers_bad_input_in_one_line(tmp_path, run_benchmark):
    script = ["--checkpoint", "ema_vio_kitti_motion.pt", "--data", tmp_path]
    usage = run_benchmark("imu_bands", script + ["--add", "accel_q:0-1"], cwd=tmp_path)
    assert usage.returncode == 2 and "unknown channel 'accel_q'" in usage.stderr
    missing = run_benchmark("imu_bands", script, cwd=tmp_path)
    assert "checkpoint not found" not in missing.stderr
    assert missing.returncode == 2 and "sequence 07 is not in" in missing.stderr
    assert len(missing.stderr.strip().splitlines()) == 1


def test_a_band_above_the_nyquist_frequency_is_one_line_before_the_network_loads(kitti_dir, tmp_path, run_benchmark):
    from hybrid_vio.synthetic.generate import generate_kitti_motion
    generate_kitti_motion(kitti_dir, ["07"], tmp_path / "data", max_frames=12, progress=False)  # its real IMU
    done = run_benchmark("imu_bands", ["--checkpoint", "no_such.pt", "--data", tmp_path / "data", "--add",
                                       "accel_y:50-60"], cwd=tmp_path)
    assert done.returncode == 2 and "--add accel_y:50-60" in done.stderr and "Nyquist" in done.stderr
    assert len(done.stderr.strip().splitlines()) == 1


@pytest.mark.slow  # a new interpreter: about 3.5 s
def test_the_script_runs_as_a_command(tmp_path):
    """One run as README's command line runs it (a new interpreter, the script's own import path set-up)."""
    import subprocess
    done = subprocess.run([sys.executable, str(REPO / "benchmarks" / "imu_bands.py"), "--checkpoint",
                           "ema_vio_kitti_motion.pt", "--data", str(tmp_path), "--add", "accel_q:0-1"],
                          cwd=tmp_path, capture_output=True, text=True, timeout=120)
    assert done.returncode == 2 and "unknown channel 'accel_q'" in done.stderr and "Traceback" not in done.stderr


def test_the_twin_variant_is_the_imu_that_generate_writes(kitti_dir, tmp_path):
    """The twin of the comparison is the simulated IMU of `generate --kitti-motion` for that sequence, row for row
    (same seed, same smoothing), and the noise-free twin differs from it by the noise and bias alone."""
    import scipy.io
    from imu_bands import twin_rows
    from hybrid_vio.synthetic.config import KittiMotionConfig, kitti_oxts_imu
    from hybrid_vio.synthetic.generate import generate_kitti_motion
    (tmp_path / "no_imu").mkdir()
    generate_kitti_motion(kitti_dir, ["07"], tmp_path / "data", imu_dir=tmp_path / "no_imu", max_frames=12,
                          progress=False)
    written = scipy.io.loadmat(str(tmp_path / "data" / "imu" / "07.mat"))["imu_data_interp"]
    twin, clean, gravity = twin_rows(tmp_path / "data", "07")
    np.testing.assert_array_equal(twin, written)
    assert KittiMotionConfig().imu == kitti_oxts_imu()
    accel_sigma = kitti_oxts_imu().accel_noise_density * np.sqrt(96.0)
    assert 0.5 * accel_sigma < np.std(twin[:, :3] - clean[:, :3]) < 2.0 * accel_sigma
    assert abs(np.linalg.norm(gravity) - 9.80665) < 1e-9
