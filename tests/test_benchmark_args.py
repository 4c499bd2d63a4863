"""The benchmarks' command lines as README writes them (each script's main, run in-process by `run_benchmark`), and
when the benchmarks and examples set their threads."""
from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from hybrid_vio import threads

REPO = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize("script", ["covariance_analysis", "fusion_models", "init_modes", "online_memory", "faults"])
def test_benchmarks_take_the_shipped_checkpoint_names_that_readme_uses(script, tmp_path, run_benchmark):
    """README runs the benchmarks with `--checkpoint ema_vio_kitti_motion.pt` from the repository root; the name
    must resolve to the shipped file (the run then stops at the empty data folder, not at the checkpoint)."""
    args = ["--checkpoint", "ema_vio_kitti_motion.pt", "--data", tmp_path]
    if script in ("covariance_analysis", "fusion_models", "init_modes"):
        args += ["--seqs", "09"]
    done = run_benchmark(script, args, cwd=tmp_path)
    assert "checkpoint not found" not in done.stderr
    assert done.returncode == 2 and "no sequence" in done.stderr and "Traceback" not in done.stderr


def test_covariance_analysis_reads_a_train_configs_calibration_sets_and_says_what_is_missing(tmp_path,
                                                                                           run_benchmark):
    """--calibration-of names the shipped KITTI-motion train config; with an empty data folder the run stops at the
    first missing calibration sequence with a one-line error, and without --leave-one-out it is a usage error."""
    base = ["--checkpoint", "ema_vio_kitti_motion.pt", "--data", tmp_path, "--calibration-of",
            REPO / "configs" / "train" / "kitti_motion_cpu.yaml"]
    done = run_benchmark("covariance_analysis", base + ["--leave-one-out"], cwd=tmp_path)
    assert done.returncode == 2 and "calibration_seqs" in done.stderr and "Traceback" not in done.stderr
    usage = run_benchmark("covariance_analysis", base, cwd=tmp_path)
    assert usage.returncode == 2 and "needs --leave-one-out" in usage.stderr


def test_covariance_analysis_refuses_by_trajectory_without_leave_one_out_and_blocks_with_calibration_of(
        tmp_path, run_benchmark):
    script = ["--checkpoint", "ema_vio_kitti_motion.pt", "--data", tmp_path]
    config = str(REPO / "configs" / "train" / "kitti_motion_cpu.yaml")
    for extra, says in ((["--seqs", "07", "09", "--by-trajectory"], "--by-trajectory needs --leave-one-out"),
                        (["--calibration-of", config, "--leave-one-out", "--held-out-blocks", config],
                         "--held-out-blocks goes with --seqs"),
                        (["--seqs", "07", "07_w1", "--leave-one-out", "--by-trajectory"],
                         "at least two trajectories")):
        done = run_benchmark("covariance_analysis", script + extra, cwd=tmp_path)
        assert done.returncode == 2 and says in done.stderr, (extra, done.stderr)


def test_variance_refit_reads_the_calibration_sets_and_says_what_is_missing(tmp_path, run_benchmark):
    done = run_benchmark("variance_refit", ["--checkpoint", "ema_vio_kitti_motion.pt", "--data", tmp_path,
                                            "--calibration-of", REPO / "configs" / "train" / "kitti_motion_cpu.yaml"],
                         cwd=tmp_path)
    assert done.returncode == 2 and "calibration_seqs" in done.stderr and "Traceback" not in done.stderr


@pytest.mark.parametrize("script, args", [
    ("covariance_analysis", ["--checkpoint", "ema_vio_kitti_motion.pt", "--seqs", "09"]),
    ("variance_refit", ["--checkpoint", "ema_vio_kitti_motion.pt", "--calibration-of", "x.yaml"]),
    ("acceptance_kitti_motion", [])])
def test_a_thread_count_below_one_is_a_usage_error(script, args, tmp_path, run_benchmark):
    done = run_benchmark(script, ["--data", tmp_path, "--threads", "0"] + args, cwd=tmp_path)
    assert done.returncode == 2 and "--threads must be at least 1, got 0" in done.stderr
    assert "Traceback" not in done.stderr


@pytest.mark.parametrize("extra, said", [(["--rotation-smoothing", "nan"], "finite and >= 0"),
                                         (["--rotation-smoothing", "-1"], "finite and >= 0"),
                                         (["--disagreement-seqs", "09"], "not training sequences"),
                                         ([], "poses")])
def test_imu_twin_refuses_bad_widths_held_back_sequences_and_a_missing_folder_in_one_line(extra, said, tmp_path,
                                                                                           run_benchmark):
    done = run_benchmark("imu_twin", ["--data", tmp_path / "none", "--disagreement-only", "--disagreement-seqs", "07",
                                      *extra], cwd=tmp_path)
    assert done.returncode == 2 and said in done.stderr and "Traceback" not in done.stderr
    assert len(done.stderr.strip().splitlines()) == 1


@pytest.mark.parametrize("script, args, says", [
    ("ablation", ["--data", "x", "--epochs", "0", "--out", "abl"], "--epochs: must be at least 1, got 0"),
    ("ablation", ["--data", "x", "--rows", "bogus", "--out", "abl"], "invalid choice: 'bogus'"),
    ("gpu_cost", ["--iters", "0"], "--iters: must be at least 1, got 0"),
    ("gpu_cost", ["--kitti", "/nonexistent"], "/nonexistent: no poses/00.txt here"),
    ("network_speed", ["--iters", "0"], "--iters: must be at least 1, got 0"),
    ("train_speed", ["--data", "/nonexistent"], "/nonexistent: not a KITTI-layout folder"),
    ("train_speed", ["--data", "/nonexistent", "--steps", "5", "5"], "--steps A B needs A < B"),
    ("inertial_probe", ["--data", "/nonexistent"], "/nonexistent: no sequence 00 here"),
    ("pipeline", ["--data", "/nonexistent"], "/nonexistent: no such data folder"),
    ("online_memory", ["--first", "10", "--last", "5"], "0 <= first < last, got 10 and 5"),
    ("train_memory", ["--steps", "0"], "--steps: must be at least 1, got 0"),
])
def test_bad_benchmark_arguments_are_one_line_and_status_2_before_any_work(script, args, says, tmp_path,
                                                                          run_benchmark):
    done = run_benchmark(script, args, cwd=tmp_path)
    assert done.returncode == 2 and says in done.stderr and "Traceback" not in done.stderr, done.stderr
    assert not any(tmp_path.iterdir())  # nothing written (ablation wrote its train configs into --out before)


def _sets_threads(path: Path) -> bool:
    text = path.read_text()
    return any(call in text for call in ("add_threads_argument", "set_threads(", "early_threads_from_argv"))


THREADS_PROBE = r"""
import argparse, os, runpy, sys
if "numpy" in sys.modules:
    sys.exit("numpy was loaded before the script ran: the probe would see nothing")
first_numpy = []
class NoteNumpy:  # notes the environment when numpy is first imported, and imports nothing itself
    def find_spec(self, name, path=None, target=None):
        if name == "numpy" and not first_numpy:
            first_numpy.append(os.environ.get("OPENBLAS_NUM_THREADS"))
sys.meta_path.insert(0, NoteNumpy())
class Stop(BaseException):
    pass
import hybrid_vio.threads
def noted(n=None, torch=True):
    print("set_threads", n, "numpy loaded" if "numpy" in sys.modules else "numpy not loaded")
    raise Stop
hybrid_vio.threads.set_threads = noted
argparse.ArgumentParser.error = lambda self, message: None  # required arguments left out: go on to set_threads
sys.argv = [SCRIPT] + ARGS
try:
    runpy.run_path(SCRIPT, run_name="__main__")
except Stop:
    pass
print("numpy first imported with", first_numpy[0] if first_numpy else "-")
"""


@pytest.mark.parametrize("script", sorted(f"{p.parent.name}/{p.stem}" for folder in ("benchmarks", "examples")
                                           for p in (REPO / folder).glob("*.py") if _sets_threads(p)))
def test_a_script_that_sets_threads_does_so_before_numpy_loads(script, tmp_path):
    """OpenBLAS reads its thread count once, when numpy loads (the project does not need threadpoolctl, which could
    change it later): a script that sets threads must have set the environment by then, to the count it sets. In a
    fresh interpreter, each script runs until it calls `set_threads` (its argument errors ignored), with
    `--threads 3` against HYBRID_VIO_THREADS=1 where it takes the option, else with HYBRID_VIO_THREADS=2; the probe
    notes OPENBLAS_NUM_THREADS when numpy is first imported."""
    path = REPO / f"{script}.py"
    takes_option = "add_threads_argument" in path.read_text()
    args, wanted = (["--threads", "3"], "3") if takes_option else ([], "2")
    env = {k: v for k, v in os.environ.items() if k not in threads.ENV_VARS}
    env[threads.THREADS_ENV] = "1" if takes_option else "2"
    done = subprocess.run([sys.executable, "-c", f"SCRIPT = {str(path)!r}\nARGS = {args!r}\n" + THREADS_PROBE],
                          cwd=tmp_path, env=env, capture_output=True, text=True, timeout=120)
    lines = done.stdout.splitlines()
    calls = [line.split() for line in lines if line.startswith("set_threads")]
    numpy_at = [line.rsplit(" ", 1)[1] for line in lines if line.startswith("numpy first imported with")]
    assert calls and numpy_at, (lines, done.stderr[-2000:])
    assert calls[0][1] == (wanted if takes_option else "None"), calls
    assert numpy_at[0] == wanted or (calls[0][2:] == ["numpy", "not", "loaded"] and numpy_at[0] == "-"), \
        (calls, numpy_at)


def test_the_early_thread_count_takes_the_option_as_argparse_does(monkeypatch):
    """`early_threads_from_argv` reads --threads N, --threads=N and prefixes from --th on, skips a bad value (argparse
    refuses it later), and falls back on the given default, else `default_threads()`."""
    seen = []
    monkeypatch.setattr(threads, "set_env_threads", seen.append)
    monkeypatch.setattr(threads, "default_threads", lambda: 7)
    monkeypatch.delitem(sys.modules, "numpy")  # as before numpy loads (the entry comes back after the test)
    for argv, wanted in ((["--threads", "3"], 3), (["--threads=4"], 4), (["--thr", "5"], 5), (["--thread=6"], 6),
                         ([], 7), (["--threads-study"], 7), (["--t", "3"], 7), (["--threads", "0"], None),
                         (["--threads", "x"], None), (["--threads"], 7)):
        seen.clear()
        threads.early_threads_from_argv(argv)
        assert seen == ([] if wanted is None else [wanted]), argv
    seen.clear()
    threads.early_threads_from_argv([], default=1)
    assert seen == [1]
