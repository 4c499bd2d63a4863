"""The paper's ablation (Table III) at CPU scale, equal budgets, several seeds: train each variant the same way on
KITTI motion (the training sequences of the base config, validate on 07) and report the pure network's t_rel /
r_rel on 07 (the best epoch's) and on the test sequences 09 and 10, per seed and as mean and spread (max - min).

Usage: python benchmarks/ablation.py --data data/kitti_motion [--epochs 2] [--seeds 0 1]
           [--train-seqs 00 01 02 04 05 06 08] [--out runs/ablation] [--json]
Each run trains with configs/train/kitti_motion_cpu.yaml's settings except the model config, the seed, the
number of epochs and the training sequences (one budget for all). The five rows of the paper come first; the sixth
is the project's EMA-VIO with WaveNet's output stack (configs/model/ema_vio_cpu_stack.yaml). Runs are resumable:
an existing run folder is resumed, a finished one reused.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

if __name__ == "__main__":  # BLAS reads its thread count once, when numpy loads: set it first
    from hybrid_vio.threads import early_threads_from_argv
    early_threads_from_argv(sys.argv[1:])

import numpy as np  # noqa: E402
import yaml  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
ROWS = [("VIO (LSTM + LSTM)", "ablation_1_vio"), ("VIO + EA", "ablation_2_ea"),
        ("VIO + WaveNet", "ablation_3_wavenet"), ("VIO + EA + MC", "ablation_4_ea_mc"),
        ("VIO + EA + WaveNet + MC (EMA-VIO)", "ablation_5_ea_wavenet_mc"),
        ("EMA-VIO, WaveNet output stack", "ema_vio_cpu_stack")]
PAPER_TRAIN_SEQS = ["00", "01", "02", "04", "05", "06", "08"]


def train_variant(model_name: str, seed: int, args, base: dict) -> Path:
    """Train (or resume, or reuse) one variant with one seed; returns its run folder."""
    from hybrid_vio.resources import config_path
    from hybrid_vio.training import train

    out = Path(args.out)
    run_dir = out / f"{model_name}_seed{seed}"
    cfg_path = out / f"{model_name}_seed{seed}.train.yaml"
    cfg = {**base, "model_config": str(config_path(f"model/{model_name}.yaml")), "epochs": args.epochs,
           "seed": seed, "train_seqs": list(args.train_seqs), "fit_fusion": False,
           "calibration_seqs": []}  # the ablation compares t_rel and r_rel only: no variance scale over 07's worlds
    out.mkdir(parents=True, exist_ok=True)
    cfg_path.write_text(yaml.safe_dump(cfg, sort_keys=False))
    metrics = run_dir / "metrics.csv"
    finished = metrics.is_file() and len(metrics.read_text().splitlines()) == args.epochs + 1
    if not finished:
        train(cfg_path, args.data, run_dir, resume=(run_dir / "checkpoints" / "last.pt").is_file(),
              show_progress=not args.json)
    return run_dir


def network_errors(run_dir: Path, data: Path, seq_names: list[str]) -> dict:
    """Pure-network t_rel % and r_rel deg/100 m of best.pt on each sequence."""
    from hybrid_vio.checkpoint import load_network
    from hybrid_vio.datasets import load_sequence
    from hybrid_vio.metrics import kitti_relative_errors
    from hybrid_vio.pipeline import run_sequence

    net = load_network(run_dir / "checkpoints" / "best.pt")
    row = {}
    for seq_name in seq_names:
        seq = load_sequence(data, seq_name, None)
        e = kitti_relative_errors(seq.gt, run_sequence(seq, "network", model=net).trajectory)
        row[seq_name] = {"t_rel_pct": e.t_rel_pct, "r_rel_deg_per_100m": e.r_rel_deg_per_100m}
    return row


def summarize(per_seed: list[dict], seq_names: list[str]) -> dict:
    """Mean and spread (max - min) over seeds of each sequence's t_rel and r_rel."""
    out = {}
    for s in seq_names:
        for key in ("t_rel_pct", "r_rel_deg_per_100m"):
            values = np.array([row[s][key] for row in per_seed])
            out.setdefault(s, {})[key] = {"mean": float(values.mean()), "spread": float(np.ptp(values))}
    return out


def main(argv=None) -> int:
    from hybrid_vio.resources import config_path
    from hybrid_vio.threads import set_threads

    from hybrid_vio.cli import positive_int
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", required=True)
    parser.add_argument("--epochs", type=positive_int, default=2)
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1])
    parser.add_argument("--train-seqs", nargs="+", default=PAPER_TRAIN_SEQS)
    parser.add_argument("--rows", nargs="+", default=[name for _, name in ROWS], choices=[name for _, name in ROWS],
                        help="model configs to run (default: all six)")
    parser.add_argument("--out", default=str(REPO / "runs" / "ablation"))
    parser.add_argument("--test-seqs", nargs="+", default=["09", "10"])
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args(argv)
    set_threads(None)
    base = yaml.safe_load(config_path("train/kitti_motion_cpu.yaml").read_text())
    seq_names = ["07", *args.test_seqs]
    results = {}
    for label, name in ROWS:
        if name not in args.rows:
            continue
        per_seed = []
        for seed in args.seeds:
            per_seed.append(network_errors(train_variant(name, seed, args, base), Path(args.data), seq_names))
            if not args.json:
                print(label, f"seed {seed}", json.dumps(per_seed[-1]), flush=True)
        results[label] = {"seeds": dict(zip(map(str, args.seeds), per_seed)),
                          "summary": summarize(per_seed, seq_names)}
    if args.json:
        print(json.dumps(results))
        return 0
    print(f"mean (spread) over seeds {' '.join(map(str, args.seeds))}, t_rel % / r_rel deg/100 m")
    print(f"{'variant':<36}" + "".join(f"{s:>28}" for s in seq_names))
    for label, res in results.items():
        cells = []
        for s in seq_names:
            t, r = res["summary"][s]["t_rel_pct"], res["summary"][s]["r_rel_deg_per_100m"]
            cells.append(f"{t['mean']:.2f} ({t['spread']:.2f}) / {r['mean']:.2f} ({r['spread']:.2f})")
        print(f"{label:<36}" + "".join(f"{c:>28}" for c in cells))
    return 0


if __name__ == "__main__":
    from hybrid_vio.cli import exit_code
    sys.exit(exit_code("ablation.py", main))
