"""Training throughput (windows/s) of `hybrid-vio train` at CPU scale, per data-loading setting, in one run.

Trains configs/model/ema_vio_cpu.yaml with the settings of configs/train/synthetic_cpu.yaml (batch 16, blinding
0.2) on the sequences of --data, without validation, twice per setting: for --steps A and for --steps B optimizer
steps, each from scratch. The figure is 16 (B - A) / (t_B - t_A): the loop's own speed, without start-up and
data-loading time (which both runs share); once with wall-clock time, once with the training process's CPU time
(steadier on a shared machine, but without the work of worker processes). Settings (where the code has them; the script also runs on code without
them, then only as `default`):
    cached      image_cache: memory, num_workers: 0   (every prepared image held in memory, as before streaming)
    streamed    image_cache: none,   num_workers: 0   (windows read from disk in the training process)
    workers2    image_cache: none,   num_workers: 2   (two DataLoader worker processes read them)

    python benchmarks/train_speed.py --data data/synthetic/val [--steps 10 60] [--threads 1] [--settings ...]
"""
from __future__ import annotations

import argparse
import dataclasses
import sys
import tempfile
import time
from pathlib import Path

THREADS = 1  # the default of --threads, the training process's: 1 keeps runs comparable on a busy machine

if __name__ == "__main__":  # OpenMP and BLAS read their settings once, when they load: set them from --threads first
    from hybrid_vio.threads import early_threads_from_argv
    early_threads_from_argv(sys.argv[1:], default=THREADS)

import yaml  # noqa: E402

from hybrid_vio.training import TrainConfig, train  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
SETTINGS = {"cached": {"image_cache": "memory", "num_workers": 0},
            "streamed": {"image_cache": "none", "num_workers": 0},
            "workers2": {"image_cache": "none", "num_workers": 2}}
BATCH = 16


def _config(work: Path, seqs: list[str], extra: dict) -> Path:
    cfg = {"model_config": str(REPO / "configs" / "model" / "ema_vio_cpu.yaml"), "train_seqs": seqs,
           "val_seqs": [], "epochs": 1, "batch_size": BATCH, "lr": 1.0e-3, "warmup_steps": 100,
           "window_stride": 1, "checkpoint_every_steps": 100000, "blind_probability": 0.2, "seed": 0, **extra}
    path = work / "train.yaml"
    path.write_text(yaml.safe_dump(cfg))
    return path


def _timed_run(config: Path, data: Path, out: Path, steps: int) -> tuple[float, float]:
    """(wall-clock s, CPU s of this process) of a run of `steps` steps."""
    wall, cpu = time.perf_counter(), time.process_time()
    train(config, data, out, show_progress=False, stop_after_steps=steps)
    return time.perf_counter() - wall, time.process_time() - cpu


def main(argv=None) -> None:
    from hybrid_vio.cli import positive_int
    from hybrid_vio.threads import add_threads_argument, parse_args_setting_threads
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--data", required=True, type=Path, help="KITTI-layout folder (e.g. data/synthetic/val)")
    parser.add_argument("--seqs", nargs="+", default=None, help="sequences (default: all under sequences/)")
    parser.add_argument("--steps", nargs=2, type=positive_int, default=(10, 60), metavar=("A", "B"))
    add_threads_argument(parser, default=THREADS)
    parser.add_argument("--settings", nargs="+", default=list(SETTINGS), choices=list(SETTINGS))
    args = parse_args_setting_threads(parser, argv)
    from hybrid_vio.errors import HybridVioError
    if args.steps[0] >= args.steps[1]:
        raise HybridVioError(f"--steps A B needs A < B, got {args.steps[0]} {args.steps[1]}")
    if not (args.data / "sequences").is_dir():
        raise HybridVioError("not a KITTI-layout folder (no sequences/)", path=args.data)
    seqs = args.seqs or sorted(p.name for p in (args.data / "sequences").iterdir() if p.is_dir())
    known = {f.name for f in dataclasses.fields(TrainConfig)}
    settings = {name: SETTINGS[name] for name in args.settings} if {"image_cache", "num_workers"} <= known \
        else {"default": {}}
    a, b = args.steps
    print(f"data {args.data} ({len(seqs)} sequences), batch {BATCH}, steps {a} and {b}, {args.threads} thread(s)")
    for name, extra in settings.items():
        with tempfile.TemporaryDirectory(prefix="train_speed_") as tmp:
            work = Path(tmp)
            config = _config(work, seqs, extra)
            (w_a, c_a), (w_b, c_b) = _timed_run(config, args.data, work / "a", a), \
                _timed_run(config, args.data, work / "b", b)
        print(f"{name:<10} {BATCH * (b - a) / (w_b - w_a):7.1f} windows/s wall, {BATCH * (b - a) / (c_b - c_a):7.1f} "
              f"per CPU second   (runs of {a} / {b} steps: {w_a:.1f} / {w_b:.1f} s wall)")


if __name__ == "__main__":
    from hybrid_vio.cli import exit_code
    sys.exit(exit_code("train_speed.py", main))
