"""Bounded memory of `hybrid_vio.OnlineVio` over a long stream: at least 30,000 frames in fused mode.

The stream is a stretch of a KITTI-layout sequence played in a loop (default: KITTI motion 07, frames 704-1100,
where the car stands still at both ends, so that the loop's seams are a stop and a start; rendered images, real
IMU, the shipped KITTI-motion checkpoint). Each lap's times are shifted by the stretch's duration (plus one frame
period), so the times keep increasing; at each seam the images jump to another place, which the graph takes like
any other surprise. The stream goes in as a robot's loop would feed it: images read from disk one by one and given
with `push_image`, the IMU with `push_imu` up to the first sample past each frame, no history kept, no callbacks.
The start is `auto` (it is still: a still start).

Printed: resident memory (VmRSS of /proc/self/status) before the first frame, after the first 1,000 and at the end,
and the growth; the graph update's latency (`estimator.stats.last_latency_s`: preintegration, gate, iSAM2 update,
marginals) and the whole `push_image` call's (with the network), median and p99 over the first and the last 1,000
frames; what the estimator holds at the end (window frames, factor slots, IMU samples). Goal: growth under 50 MB.

Usage: python benchmarks/online_memory.py [--data DIR --seq 07 --first 704 --last 1100] [--frames 30000]
       [--checkpoint CKPT] [--json] [--threads N (default 1)]
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

THREADS = 1  # the default of --threads: 1 keeps the latencies comparable on a busy machine

if __name__ == "__main__":  # OpenMP and BLAS read their settings once, when they load: set them from --threads first
    from hybrid_vio.threads import early_threads_from_argv
    early_threads_from_argv(sys.argv[1:], default=THREADS)

import numpy as np  # noqa: E402

DEFAULT_DATA = REPO / "data" / "kitti_motion_6w"
DEFAULT_CHECKPOINT = REPO / "hybrid_vio" / "data" / "checkpoints" / "ema_vio_kitti_motion.pt"


def rss_mb() -> float:
    with open("/proc/self/status") as handle:
        for line in handle:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    return float("nan")


def _stats_ms(values_s) -> dict:
    v = 1e3 * np.asarray(values_s, float)
    return {"median": float(np.median(v)), "p99": float(np.percentile(v, 99))}


def run(data: Path, seq_name: str, first: int, last: int, frames: int, checkpoint: Path, progress: bool) -> dict:
    import cv2

    from hybrid_vio.datasets import load_sequence
    from hybrid_vio.online import OnlineVio
    from hybrid_vio.pipeline import default_graph_config, load_graph_config
    from hybrid_vio.checkpoint import load_network
    seq = load_sequence(data, seq_name, None)
    last = min(last, len(seq) - 1)
    cam_t = seq.cam_t_s[first:last + 1]
    paths = seq.images.paths[first:last + 1]
    period = float(np.median(np.diff(cam_t)))
    lap_s = float(cam_t[-1] - cam_t[0]) + period
    imu = seq.imu
    sel = (imu.t_s >= cam_t[0] - 1.5) & (imu.t_s < cam_t[0] + lap_s - 1.5)  # one lap of IMU, 1.5 s lead-in
    imu_t, imu_acc, imu_gyr = imu.t_s[sel], imu.accel_m_s2[sel], imu.gyro_rad_s[sel]
    imu_t = imu_t - cam_t[0]
    cam_rel = cam_t - cam_t[0]
    net = load_network(checkpoint)
    cfg = load_graph_config(default_graph_config(seq, data))
    vio = OnlineVio(net, T_cam_imu=seq.calib.T_cam_imu, graph_config=cfg, init="auto")
    rss = {"before_first_frame": rss_mb()}
    graph_ms, push_ms = [], []
    fed_lap, fed = 0, 0  # IMU position: lap and index within it
    start = time.perf_counter()
    for n in range(frames):
        lap, k = divmod(n, len(cam_t))
        t = lap * lap_s + cam_rel[k]
        while True:  # the IMU up to the first sample past t
            t_imu = fed_lap * lap_s + imu_t[fed]
            vio.push_imu(t_imu, imu_acc[fed], imu_gyr[fed])
            fed += 1
            if fed == len(imu_t):
                fed_lap, fed = fed_lap + 1, 0
            if t_imu >= t:
                break
        image = cv2.imread(str(paths[k]), cv2.IMREAD_GRAYSCALE)
        updates = vio.estimator.stats.updates if vio.estimator is not None else 0
        t0 = time.perf_counter()
        vio.push_image(t, image)
        push = time.perf_counter() - t0
        if vio.estimator is not None and vio.estimator.stats.updates == updates + 1:
            graph_ms.append(vio.estimator.stats.last_latency_s)
            push_ms.append(push)
        if n == 999:
            rss["after_1000_frames"] = rss_mb()
        if progress and (n + 1) % 5000 == 0:
            print(f"{n + 1} frames, {time.perf_counter() - start:.0f} s, RSS {rss_mb():.1f} MB", file=sys.stderr)
    rss["end"] = rss_mb()
    est = vio.estimator
    return {
        "stream": f"{data}/{seq_name} frames {first}-{last} in a loop, {frames} frames, {frames * period / 3600:.2f} h",
        "frames": frames, "graph_updates": len(graph_ms), "start": vio.init_used, "wall_s": time.perf_counter() - start,
        "rss_mb": rss, "growth_mb": rss["end"] - rss["before_first_frame"],
        "growth_after_1000_mb": rss["end"] - rss["after_1000_frames"],
        "graph_update_ms": {"first_1000": _stats_ms(graph_ms[:1000]), "last_1000": _stats_ms(graph_ms[-1000:])},
        "push_image_ms": {"first_1000": _stats_ms(push_ms[:1000]), "last_1000": _stats_ms(push_ms[-1000:])},
        "held_at_end": {"window_frames": len(est._live), "factor_slots": int(est._smoother.getFactors().size()),
                        "imu_samples": len(est.imu), "gated": est.stats.gated, "accepted": est.stats.accepted,
                        "rebuilds": est.stats.rebuilds},
    }


def main(argv=None) -> int:
    from hybrid_vio.resources import user_checkpoint
    from hybrid_vio.cli import positive_int
    from hybrid_vio.threads import add_threads_argument, parse_args_setting_threads
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--data", default=str(DEFAULT_DATA))
    parser.add_argument("--seq", default="07")
    parser.add_argument("--first", type=int, default=704)
    parser.add_argument("--last", type=positive_int, default=1100)
    parser.add_argument("--frames", type=positive_int, default=30000)
    parser.add_argument("--checkpoint", default=str(DEFAULT_CHECKPOINT), type=user_checkpoint)
    parser.add_argument("--json", action="store_true")
    add_threads_argument(parser, default=THREADS)
    args = parse_args_setting_threads(parser, argv)
    from hybrid_vio.errors import HybridVioError
    if not 0 <= args.first < args.last:
        parser.error(f"--first and --last must be frames 0 <= first < last, got {args.first} and {args.last}")
    try:
        out = run(Path(args.data), args.seq, args.first, args.last, args.frames, Path(args.checkpoint),
                  progress=not args.json)
    except HybridVioError as err:
        print(f"online_memory: {err}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps(out))
        return 0
    r = out["rss_mb"]
    print(f"{out['stream']}; start: {out['start']}; {out['graph_updates']} graph updates in {out['wall_s']:.0f} s")
    print(f"resident memory MB: before the first frame {r['before_first_frame']:.1f}, after 1,000 frames "
          f"{r['after_1000_frames']:.1f}, at the end {r['end']:.1f}; growth {out['growth_mb']:.1f} "
          f"(after the first 1,000: {out['growth_after_1000_mb']:.1f})")
    for name in ("graph_update_ms", "push_image_ms"):
        a, b = out[name]["first_1000"], out[name]["last_1000"]
        print(f"{name}: first 1,000 median {a['median']:.2f} p99 {a['p99']:.2f}; last 1,000 median "
              f"{b['median']:.2f} p99 {b['p99']:.2f}")
    print(f"held at the end: {out['held_at_end']}")
    return 0


if __name__ == "__main__":
    from hybrid_vio.cli import exit_code
    sys.exit(exit_code("online_memory.py", main))
