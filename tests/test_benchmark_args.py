"""The benchmarks' command lines as README writes them."""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize("script", ["covariance_analysis", "fusion_models", "init_modes", "online_memory", "faults"])
def test_benchmarks_take_the_shipped_checkpoint_names_that_readme_uses(script, tmp_path):
    """README runs the benchmarks with `--checkpoint ema_vio_kitti_motion.pt` from the repository root; the name
    must resolve to the shipped file (the run then stops at the empty data folder, not at the checkpoint)."""
    args = [sys.executable, str(REPO / "benchmarks" / f"{script}.py"), "--checkpoint", "ema_vio_kitti_motion.pt",
            "--data", str(tmp_path)]
    if script in ("covariance_analysis", "fusion_models", "init_modes"):
        args += ["--seqs", "09"]
    done = subprocess.run(args, cwd=tmp_path, capture_output=True, text=True, timeout=120)
    assert "checkpoint not found" not in done.stderr
    assert done.returncode == 2 and "no sequence" in done.stderr and "Traceback" not in done.stderr


def test_covariance_analysis_reads_a_train_configs_calibration_sets_and_says_what_is_missing(tmp_path):
    """--calibration-of names the shipped KITTI-motion train config; with an empty data folder the run stops at the
    first missing calibration sequence with a one-line error, and without --leave-one-out it is a usage error."""
    base = [sys.executable, str(REPO / "benchmarks" / "covariance_analysis.py"), "--checkpoint",
            "ema_vio_kitti_motion.pt", "--data", str(tmp_path), "--calibration-of",
            str(REPO / "configs" / "train" / "kitti_motion_cpu.yaml")]
    done = subprocess.run(base + ["--leave-one-out"], cwd=tmp_path, capture_output=True, text=True, timeout=120)
    assert done.returncode == 2 and "calibration_seqs" in done.stderr and "Traceback" not in done.stderr
    usage = subprocess.run(base, cwd=tmp_path, capture_output=True, text=True, timeout=120)
    assert usage.returncode == 2 and "needs --leave-one-out" in usage.stderr


def test_covariance_analysis_refuses_by_trajectory_without_leave_one_out_and_blocks_with_calibration_of(tmp_path):
    script = [sys.executable, str(REPO / "benchmarks" / "covariance_analysis.py"), "--checkpoint",
              "ema_vio_kitti_motion.pt", "--data", str(tmp_path)]
    config = str(REPO / "configs" / "train" / "kitti_motion_cpu.yaml")
    for extra, says in ((["--seqs", "07", "09", "--by-trajectory"], "--by-trajectory needs --leave-one-out"),
                        (["--calibration-of", config, "--leave-one-out", "--held-out-blocks", config],
                         "--held-out-blocks goes with --seqs"),
                        (["--seqs", "07", "07_w1", "--leave-one-out", "--by-trajectory"],
                         "at least two trajectories")):
        done = subprocess.run(script + extra, cwd=tmp_path, capture_output=True, text=True, timeout=120)
        assert done.returncode == 2 and says in done.stderr, (extra, done.stderr)


def test_variance_refit_reads_the_calibration_sets_and_says_what_is_missing(tmp_path):
    done = subprocess.run([sys.executable, str(REPO / "benchmarks" / "variance_refit.py"), "--checkpoint",
                           "ema_vio_kitti_motion.pt", "--data", str(tmp_path), "--calibration-of",
                           str(REPO / "configs" / "train" / "kitti_motion_cpu.yaml")],
                          cwd=tmp_path, capture_output=True, text=True, timeout=120)
    assert done.returncode == 2 and "calibration_seqs" in done.stderr and "Traceback" not in done.stderr


@pytest.mark.parametrize("script, args", [
    ("covariance_analysis", ["--checkpoint", "ema_vio_kitti_motion.pt", "--seqs", "09"]),
    ("variance_refit", ["--checkpoint", "ema_vio_kitti_motion.pt", "--calibration-of", "x.yaml"]),
    ("acceptance_kitti_motion", [])])
def test_a_thread_count_below_one_is_a_usage_error(script, args, tmp_path):
    done = subprocess.run([sys.executable, str(REPO / "benchmarks" / f"{script}.py"), "--data", str(tmp_path),
                           "--threads", "0"] + args, cwd=tmp_path, capture_output=True, text=True, timeout=120)
    assert done.returncode == 2 and "--threads must be at least 1, got 0" in done.stderr
    assert "Traceback" not in done.stderr


@pytest.mark.parametrize("extra, said", [(["--rotation-smoothing", "nan"], "finite and >= 0"),
                                         (["--rotation-smoothing", "-1"], "finite and >= 0"),
                                         (["--disagreement-seqs", "09"], "not training sequences"),
                                         ([], "poses")])
def test_imu_twin_refuses_bad_widths_held_back_sequences_and_a_missing_folder_in_one_line(extra, said, tmp_path):
    done = subprocess.run([sys.executable, str(REPO / "benchmarks" / "imu_twin.py"), "--data", str(tmp_path / "none"),
                           "--disagreement-only", "--disagreement-seqs", "07", *extra],
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 2 and said in done.stderr and "Traceback" not in done.stderr
    assert len(done.stderr.strip().splitlines()) == 1
