"""Peak memory of a short training run against the size of the training set: streamed windows (image_cache: none)
against every image held in memory (image_cache: memory), measured in the same run.

The datasets are made cheaply from a small KITTI-layout source (default data/synthetic/val, 8 sequences): its
sequences repeated under new names through symbolic links, so a dataset of any size costs no disk. Sizes are given
in multiples of the CPU-scale training set (configs/synthetic/default_train.yaml: 96 sequences, 38,496 frames);
the default 1 2 4 trains on 1x, 2x and 4x that many frames. Each run is a fresh process training
configs/model/ema_vio_cpu.yaml with batch 16 for --steps steps, no validation, one thread for torch and BLAS; its
peak resident memory (ru_maxrss) is printed with the dataset's frames and the bytes its prepared images would take
in memory.

    python benchmarks/train_memory.py [--source data/synthetic/val] [--sizes 1 2 4] [--cached-sizes 1 2] [--steps 20]
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import yaml

REPO = Path(__file__).resolve().parents[1]
CPU_SCALE_FRAMES = 38_496  # the 96 training sequences of configs/synthetic/default_train.yaml
BYTES_PER_FRAME = 64 * 192  # a prepared 64x192 grey image

CHILD = """
import json, resource, sys, torch
torch.set_num_threads(1)
from hybrid_vio.training import train
train(sys.argv[1], sys.argv[2], sys.argv[3], show_progress=False, max_steps=int(sys.argv[4]))
print(json.dumps({"peak_rss_kb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss}))
"""


def frames_of(source: Path, name: str) -> int:
    return sum(1 for _ in open(source / "sequences" / name / "times.txt"))


def make_dataset(source: Path, target: Path, n_frames: int) -> list[str]:
    """Sequences of source repeated (symlinked) under names 000, 001, ... until n_frames; returns their names."""
    names_src = sorted(p.name for p in (source / "sequences").iterdir() if p.is_dir())
    for sub in ("sequences", "poses", "imu"):
        (target / sub).mkdir(parents=True)
    names, total, i = [], 0, 0
    while total < n_frames:
        src = names_src[i % len(names_src)]
        name = f"{i:03d}"
        os.symlink((source / "sequences" / src).resolve(), target / "sequences" / name)
        os.symlink((source / "poses" / f"{src}.txt").resolve(), target / "poses" / f"{name}.txt")
        os.symlink((source / "imu" / f"{src}.mat").resolve(), target / "imu" / f"{name}.mat")
        names.append(name)
        total += frames_of(source, src)
        i += 1
    return names


def run(work: Path, data: Path, names: list[str], cache: bool, steps: int) -> int:
    cfg = {"model_config": str(REPO / "configs" / "model" / "ema_vio_cpu.yaml"), "train_seqs": names,
           "val_seqs": [], "epochs": 1, "batch_size": 16, "window_stride": 2, "checkpoint_every_steps": 100000,
           "blind_probability": 0.2, "image_cache": "memory" if cache else "none", "num_workers": 0}
    config = work / f"train_{len(names)}_{cache}.yaml"
    config.write_text(yaml.safe_dump(cfg))
    out = work / f"run_{len(names)}_{cache}"
    from hybrid_vio.threads import ENV_VARS
    # every BLAS / OpenMP variable: an OPENBLAS_NUM_THREADS of the caller's would win over OMP_NUM_THREADS alone
    env = {**os.environ, "PYTHONPATH": str(REPO), **dict.fromkeys(ENV_VARS, "1")}
    done = subprocess.run([sys.executable, "-c", CHILD, str(config), str(data), str(out), str(steps)], env=env,
                          check=True, capture_output=True, text=True, cwd=REPO)
    return json.loads(done.stdout.strip().splitlines()[-1])["peak_rss_kb"]


def main(argv=None) -> None:
    from hybrid_vio.cli import positive_int
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--source", type=Path, default=REPO / "data" / "synthetic" / "val")
    parser.add_argument("--sizes", nargs="+", type=float, default=[1, 2, 4], help="streamed runs, x CPU scale")
    parser.add_argument("--cached-sizes", nargs="*", type=float, default=[1, 2], help="cached runs, x CPU scale")
    parser.add_argument("--steps", type=positive_int, default=20)
    args = parser.parse_args(argv)
    print(f"source {args.source}; CPU scale = {CPU_SCALE_FRAMES} frames; {args.steps} steps of 16 windows")
    print(f"{'size':>6}{'sequences':>11}{'frames':>9}{'images in memory':>18}{'loader':>9}{'peak RSS':>11}")
    with tempfile.TemporaryDirectory(prefix="train_memory_") as tmp:
        work = Path(tmp)
        runs = [(s, False) for s in args.sizes] + [(s, True) for s in args.cached_sizes]
        for size in sorted({s for s, _ in runs}):
            data = work / f"data_{size:g}"
            names = make_dataset(args.source, data, int(size * CPU_SCALE_FRAMES))
            frames = sum(frames_of(data, n) for n in names)
            for cache in (False, True):
                if (size, cache) not in runs:
                    continue
                rss_kb = run(work, data, names, cache, args.steps)
                print(f"{size:>5g}x{len(names):>11}{frames:>9}{frames * BYTES_PER_FRAME / 1e9:>15.2f} GB"
                      f"{'cached' if cache else 'streamed':>9}{rss_kb / 1e6:>8.2f} GB", flush=True)


if __name__ == "__main__":
    from hybrid_vio.cli import exit_code
    sys.exit(exit_code("train_memory.py", main))
