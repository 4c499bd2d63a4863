"""Speed of `hybrid-vio run` per mode on one sequence: frames/s and real-time factor (sequence time / wall time).

The three modes run on the same sequence in the same process, so the network-only and IMU-only runs are the
baselines of the fused one (the machine is noisy: compare figures of one run only). Images are read from disk
frame by frame, as `run` does.

--threads-study: network-mode frames/s of `hybrid-vio run` (a fresh process each, as a user starts it) with the
default thread count (`hybrid_vio.threads.default_threads()`, OMP_WAIT_POLICY=PASSIVE as the CLI sets it), the
same with OpenMP's spinning waits (OMP_WAIT_POLICY=ACTIVE, what torch does when nothing sets it), and 1 thread, each
on the machine as it is and next to --busy K busy processes (`python -c 'while True: pass'`, started and stopped
by this script). The machine's load average is printed with each figure: other users' processes count too. Its
sequence is the first --study-frames frames of the demo's test sequences (rendered into runs/threads_study/data)
unless --data is given: eight runs of the whole sequence would keep a shared machine busy for long.

Usage: python benchmarks/pipeline.py [--data DIR --seq NN] [--checkpoint CKPT] [--json]
       python benchmarks/pipeline.py --threads-study [--busy 2] [--study-frames 151] [--json]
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


STUDY = (("default", "PASSIVE"), ("default", "ACTIVE"), ("1", "PASSIVE"))  # (--threads, OMP_WAIT_POLICY)


def network_fps(data: Path, seq: str, checkpoint: str, threads: str, wait_policy: str) -> float:
    """frames/s of `hybrid-vio run --mode network` in a new process (threads 'default': no --threads)."""
    import tempfile
    env = {k: v for k, v in os.environ.items() if k not in ("OMP_NUM_THREADS", "HYBRID_VIO_THREADS")}
    env.update(OMP_WAIT_POLICY=wait_policy, PYTHONPATH=os.pathsep.join([str(REPO), env.get("PYTHONPATH", "")]))
    with tempfile.TemporaryDirectory() as out:
        cmd = [sys.executable, "-m", "hybrid_vio", "run", "--data", str(data), "--seq", seq, "--mode", "network",
               "--checkpoint", checkpoint, "--out", out, "--no-progress"]
        if threads != "default":
            cmd += ["--threads", threads]
        subprocess.run(cmd, env=env, check=True, capture_output=True, text=True)
        return json.loads((Path(out) / "summary.json").read_text())["stats"]["frames_per_s"]


def threads_study(data: Path, seq: str, checkpoint: str, busy: int) -> list[dict]:
    from hybrid_vio.threads import default_threads
    rows = []
    network_fps(data, seq, checkpoint, "1", "PASSIVE")  # warm-up: file cache
    for neighbours in (0, busy):
        procs = busy_neighbours(neighbours)
        try:
            for threads, policy in STUDY:
                fps = network_fps(data, seq, checkpoint, threads, policy)
                rows.append({"threads": default_threads() if threads == "default" else int(threads),
                             "omp_wait_policy": policy, "busy_neighbours": neighbours, "frames_per_s": fps,
                             "load_average_1min": os.getloadavg()[0]})
        finally:
            for p in procs:
                p.terminate()
            for p in procs:
                p.wait()
    return rows


def main(argv=None) -> int:
    from hybrid_vio.threads import early_threads_from_argv
    early_threads_from_argv([])  # as the CLI: thread environment before numpy and torch load

    from hybrid_vio.commands.demo import DEMO_CHECKPOINT, DEMO_DATASET_CONFIG, ensure_dataset
    from hybrid_vio.datasets import load_sequence, sequence_or_default
    from hybrid_vio.pipeline import default_graph_config, load_graph_config
    from hybrid_vio.resources import user_checkpoint, user_config
    from hybrid_vio.threads import default_threads, physical_cores, set_threads

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", default=None)
    parser.add_argument("--seq", default=None, help="sequence of --data (default: 00; a EuRoC folder's own)")
    parser.add_argument("--checkpoint", default=DEMO_CHECKPOINT, type=user_checkpoint)
    parser.add_argument("--threads-study", action="store_true",
                        help="network mode: default threads, the same with spinning OpenMP waits, 1 thread; on the "
                             "machine as it is and next to --busy neighbours")
    parser.add_argument("--busy", type=int, default=2, help="busy neighbour processes of --threads-study")
    parser.add_argument("--study-frames", type=int, default=151, help="frames of --threads-study's sequence")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args(argv)
    set_threads(None)  # what the CLI does by default
    data = Path(args.data) if args.data else REPO / "runs" / "demo" / "data"
    if args.data is None and args.threads_study:
        data = REPO / "runs" / "threads_study" / "data"
        if not (data / "poses" / f"{sequence_or_default(data, args.seq)}.txt").is_file():
            subprocess.run([sys.executable, "-m", "hybrid_vio", "generate", "--config", DEMO_DATASET_CONFIG,
                            "--max-frames", str(args.study_frames), "--out", str(data), "--no-progress"], check=True,
                           env={**os.environ, "PYTHONPATH": str(REPO)})
    elif args.data is None:
        ensure_dataset(user_config(DEMO_DATASET_CONFIG), data, progress=False)
    seq = load_sequence(data, sequence_or_default(data, args.seq), None)
    head = (f"sequence {seq.name} of {data}: {len(seq)} frames, camera "
            f"{1 / (seq.cam_t_s[1] - seq.cam_t_s[0]):.1f} Hz; {os.cpu_count()} logical CPUs, {physical_cores()} "
            f"physical cores, default threads {default_threads()}")
    if args.threads_study:
        rows = threads_study(data, seq.name, str(args.checkpoint), args.busy)
        if args.json:
            print(json.dumps(rows))
            return 0
        print(head)
        print(f"{'busy neighbours':>16}{'threads':>9}{'OMP_WAIT_POLICY':>17}{'network frames/s':>18}{'load avg':>10}")
        for row in rows:
            print(f"{row['busy_neighbours']:>16}{row['threads']:>9}{row['omp_wait_policy']:>17}"
                  f"{row['frames_per_s']:>18.1f}{row['load_average_1min']:>10.2f}")
        return 0
    from hybrid_vio.checkpoint import load_network
    rows = modes(seq, load_network(args.checkpoint), load_graph_config(default_graph_config(seq, data)))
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
    from hybrid_vio.cli import exit_code
    sys.exit(exit_code("pipeline.py", main))
