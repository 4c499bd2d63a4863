"""Speed of `hybrid-vio run` per mode on one sequence: frames/s and real-time factor (sequence time / wall time).

The three modes run on the same sequence in the same process, so the network-only and IMU-only runs are the
baselines of the fused one (the machine is noisy: compare figures of one run only). Images are read from disk
frame by frame, as `run` does.

Usage: python benchmarks/pipeline.py [--data DIR --seq NN] [--checkpoint CKPT] [--json]
       (default: sequence 00 of the demo's synthetic test set in runs/demo/data, built if missing, and the
       shipped checkpoint)
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))


def main() -> int:
    from hybrid_vio.commands.demo import DEMO_CHECKPOINT, DEMO_DATASET_CONFIG, ensure_dataset
    from hybrid_vio.datasets import load_sequence
    from hybrid_vio.pipeline import MODES, default_graph_config, load_graph_config, run_sequence
    from hybrid_vio.training import load_network

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", default=None)
    parser.add_argument("--seq", default="00")
    parser.add_argument("--checkpoint", default=str(DEMO_CHECKPOINT))
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    data = Path(args.data) if args.data else REPO / "runs" / "demo" / "data"
    if args.data is None:
        ensure_dataset(DEMO_DATASET_CONFIG, data, progress=False, log=lambda m: None)
    seq = load_sequence(data, args.seq, None)
    net = load_network(args.checkpoint)
    cfg = load_graph_config(default_graph_config(seq, data))
    rows = {}
    for mode in MODES:
        r = run_sequence(seq, mode, model=net if mode != "imu" else None, graph_config=cfg if mode != "network"
                         else None, warn=lambda m: None)
        rows[mode] = {k: r.stats.get(k) for k in ("frames", "frames_per_s", "real_time_factor",
                                                   "latency_ms_median", "latency_ms_p99")}
    if args.json:
        print(json.dumps(rows))
        return 0
    print(f"sequence {seq.name} of {data}: {len(seq)} frames, camera {1 / (seq.cam_t_s[1] - seq.cam_t_s[0]):.1f} Hz")
    print(f"{'mode':<9}{'frames/s':>10}{'real-time factor':>18}{'graph update ms (median / p99)':>33}")
    for mode, row in rows.items():
        lat = "-" if row["latency_ms_median"] is None else \
            f"{row['latency_ms_median']:.2f} / {row['latency_ms_p99']:.2f}"
        print(f"{mode:<9}{row['frames_per_s']:>10.1f}{row['real_time_factor']:>18.1f}{lat:>33}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
