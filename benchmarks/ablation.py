"""The paper's ablation (Table III) at CPU scale, equal budgets: train each of the five variants the same way on
KITTI motion (train 00 01 02 04 05 06 08, validate 07) and report the pure network's t_rel / r_rel on 07 (the best
epoch's) and on the test sequences 09 and 10.

Usage: python benchmarks/ablation.py --data data/kitti_motion [--epochs 3] [--out runs/ablation] [--json]
Each row trains with configs/train/kitti_motion_cpu.yaml's settings except the model config and the number of
epochs (one budget for all). Runs are resumable: an existing run folder is resumed, a finished one reused.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import yaml

REPO = Path(__file__).resolve().parents[1]
ROWS = [("VIO (LSTM + LSTM)", "ablation_1_vio"), ("VIO + EA", "ablation_2_ea"),
        ("VIO + WaveNet", "ablation_3_wavenet"), ("VIO + EA + MC", "ablation_4_ea_mc"),
        ("VIO + EA + WaveNet + MC (EMA-VIO)", "ablation_5_ea_wavenet_mc")]


def main() -> int:
    from hybrid_vio.datasets import load_sequence
    from hybrid_vio.metrics import kitti_relative_errors
    from hybrid_vio.pipeline import run_sequence
    from hybrid_vio.checkpoint import load_network
    from hybrid_vio.training import train

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", required=True)
    parser.add_argument("--epochs", type=int, default=3)
    parser.add_argument("--out", default=str(REPO / "runs" / "ablation"))
    parser.add_argument("--test-seqs", nargs="+", default=["09", "10"])
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    out = Path(args.out)
    from hybrid_vio.resources import config_path
    base = yaml.safe_load(config_path("train/kitti_motion_cpu.yaml").read_text())
    results = {}
    for label, name in ROWS:
        run_dir = out / name
        cfg_path = out / f"{name}.train.yaml"
        cfg = {**base, "model_config": str(config_path(f"model/{name}.yaml")), "epochs": args.epochs}
        out.mkdir(parents=True, exist_ok=True)
        cfg_path.write_text(yaml.safe_dump(cfg, sort_keys=False))
        finished = (run_dir / "metrics.csv").is_file() and \
            len((run_dir / "metrics.csv").read_text().splitlines()) == args.epochs + 1
        if not finished:
            train(cfg_path, args.data, run_dir, resume=(run_dir / "checkpoints" / "last.pt").is_file(),
                  show_progress=not args.json)
        net = load_network(run_dir / "checkpoints" / "best.pt")
        row = {}
        for seq_name in ["07", *args.test_seqs]:
            seq = load_sequence(Path(args.data), seq_name, None)
            est = run_sequence(seq, "network", model=net).trajectory
            e = kitti_relative_errors(seq.gt, est)
            row[seq_name] = {"t_rel_pct": e.t_rel_pct, "r_rel_deg_per_100m": e.r_rel_deg_per_100m}
        results[label] = row
        if not args.json:
            print(label, json.dumps(row), flush=True)
    if args.json:
        print(json.dumps(results))
        return 0
    seqs = ["07", *args.test_seqs]
    print(f"{'variant':<36}" + "".join(f"{s + ' t_rel%':>11}{s + ' r_rel':>10}" for s in seqs))
    for label, row in results.items():
        print(f"{label:<36}" + "".join(f"{row[s]['t_rel_pct']:>11.2f}{row[s]['r_rel_deg_per_100m']:>10.2f}"
                                       for s in seqs))
    return 0


if __name__ == "__main__":
    sys.exit(main())
