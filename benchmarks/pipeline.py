"""Speed of `hybrid-vio run` per mode on one sequence: frames/s and real-time factor (sequence time / wall time).

The three modes run on the same sequence in the same process, so the network-only and IMU-only runs are the
baselines of the fused one (the machine is noisy: compare figures of one run only). Images are read from disk
frame by frame, as `run` does.

--threads-study: network mode with the default thread count (`hybrid_vio.threads.default_threads()`) and with 1
thread, each on a quiet machine and next to --busy K busy processes (`python -c 'while True: pass'`, started and
stopped by this script), one after the other in this process.

Usage: python benchmarks/pipeline.py [--data DIR --seq NN] [--checkpoint CKPT] [--json]
       python benchmarks/pipeline.py --threads-study [--busy 2] [--json]
       (default: sequence 00 of the demo's synthetic test set in runs/demo/data, built if missing, and the
       shipped checkpoint)
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

STATS = ("frames", "frames_per_s", "real_time_factor", "latency_ms_median", "latency_ms_p99")


def modes(seq, net, cfg) -> dict:
    from hybrid_vio.pipeline import MODES, run_sequence
    rows = {}
    for mode in MODES:
        r = run_sequence(seq, mode, model=net if mode != "imu" else None, graph_config=cfg if mode != "network"
                         else None)
        rows[mode] = {k: r.stats.get(k) for k in STATS}
    return rows


def busy_neighbours(k: int) -> list[subprocess.Popen]:
    procs = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(k)]
    time.sleep(1.0)  # let the scheduler see them as busy
    return procs


def threads_study(seq, net, busy: int) -> list[dict]:
    """Network-mode frames/s for (threads, neighbours) in default/1 x 0/busy."""
    from hybrid_vio.pipeline import run_sequence
    from hybrid_vio.threads import default_threads, set_threads
    rows = []
    run_sequence(seq, "network", model=net)  # warm-up: file cache, lazy initialisation
    for neighbours in (0, busy):
        procs = busy_neighbours(neighbours)
        try:
            for threads in (default_threads(), 1):
                set_threads(threads)
                r = run_sequence(seq, "network", model=net)
                rows.append({"threads": threads, "busy_neighbours": neighbours,
                             "frames_per_s": r.stats["frames_per_s"], "load_average_1min": os.getloadavg()[0]})
        finally:
            for p in procs:
                p.terminate()
            for p in procs:
                p.wait()
    set_threads(default_threads())
    return rows


def main() -> int:
    from hybrid_vio.commands.demo import DEMO_CHECKPOINT, DEMO_DATASET_CONFIG, ensure_dataset
    from hybrid_vio.datasets import load_sequence
    from hybrid_vio.pipeline import default_graph_config, load_graph_config
    from hybrid_vio.resources import user_checkpoint, user_config
    from hybrid_vio.threads import default_threads, physical_cores, set_threads
    from hybrid_vio.training import load_network

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", default=None)
    parser.add_argument("--seq", default="00")
    parser.add_argument("--checkpoint", default=DEMO_CHECKPOINT, type=user_checkpoint)
    parser.add_argument("--threads-study", action="store_true",
                        help="network mode, default threads vs 1 thread, quiet vs --busy neighbours")
    parser.add_argument("--busy", type=int, default=2, help="busy neighbour processes of --threads-study")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    set_threads(None)  # what the CLI does by default
    data = Path(args.data) if args.data else REPO / "runs" / "demo" / "data"
    if args.data is None:
        ensure_dataset(user_config(DEMO_DATASET_CONFIG), data, progress=False)
    seq = load_sequence(data, args.seq, None)
    net = load_network(args.checkpoint)
    head = (f"sequence {seq.name} of {data}: {len(seq)} frames, camera "
            f"{1 / (seq.cam_t_s[1] - seq.cam_t_s[0]):.1f} Hz; {os.cpu_count()} logical CPUs, {physical_cores()} "
            f"physical cores, default threads {default_threads()}")
    if args.threads_study:
        rows = threads_study(seq, net, args.busy)
        if args.json:
            print(json.dumps(rows))
            return 0
        print(head)
        print(f"{'busy neighbours':>16}{'threads':>9}{'network frames/s':>18}{'load avg':>10}")
        for row in rows:
            print(f"{row['busy_neighbours']:>16}{row['threads']:>9}{row['frames_per_s']:>18.1f}"
                  f"{row['load_average_1min']:>10.2f}")
        return 0
    rows = modes(seq, net, load_graph_config(default_graph_config(seq, data)))
    if args.json:
        print(json.dumps(rows))
        return 0
    print(head)
    print(f"{'mode':<9}{'frames/s':>10}{'real-time factor':>18}{'graph update ms (median / p99)':>33}")
    for mode, row in rows.items():
        lat = "-" if row["latency_ms_median"] is None else \
            f"{row['latency_ms_median']:.2f} / {row['latency_ms_p99']:.2f}"
        print(f"{mode:<9}{row['frames_per_s']:>10.1f}{row['real_time_factor']:>18.1f}{lat:>33}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
