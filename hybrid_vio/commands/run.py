"""`hybrid-vio run`: stream one sequence through the network, the fused graph, or the IMU-only graph."""
from __future__ import annotations

from pathlib import Path


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "run", help="run hybrid odometry on one sequence",
        description="Streams a sequence frame by frame: the network over its causal window of frames, its relative "
                    "poses and covariances into the GTSAM sliding window (fused), next to IMU preintegration. "
                    "Writes the trajectory (KITTI and TUM), per-frame covariances and summary.json.")
    add_data_arguments(p)
    p.add_argument("--seq", default=None, help="sequence name (KITTI layout: NN); not needed for a EuRoC folder")
    p.add_argument("--mode", choices=("network", "fused", "imu"), default="fused")
    p.add_argument("--out", required=True, help="output folder")
    p.set_defaults(func=run)


def add_data_arguments(p) -> None:
    p.add_argument("--data", required=True, help="a KITTI-layout folder (real or synthetic) or a EuRoC sequence folder")
    p.add_argument("--checkpoint", default=None, help="network checkpoint (.pt); required for network and fused")
    p.add_argument("--graph-config", default=None,
                   help="estimator YAML (default: configs/graph/synthetic.yaml for simulated IMU, kitti.yaml for "
                        "real KITTI, euroc.yaml for EuRoC)")
    p.add_argument("--imu-timing", default=None,
                   help="KITTI IMU timing calibration (default for real KITTI without calib.yaml: "
                        "configs/calibration/kitti_imu.yaml when present)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")


def run(args) -> int:
    from hybrid_vio.reporting import run_and_write
    summary = run_and_write(Path(args.data), args.seq, args.mode, args.checkpoint, args.graph_config,
                            args.imu_timing, Path(args.out), progress=not args.no_progress)
    metrics = summary.get("metrics") or {}
    line = f"{summary['sequence']} {args.mode}: {summary['stats']['frames_per_s']:.1f} frames/s " \
           f"(real-time factor {summary['stats']['real_time_factor']:.1f})"
    if metrics.get("t_rel_pct") is not None:
        line += f", t_rel {metrics['t_rel_pct']:.2f} %, r_rel {metrics['r_rel_deg_per_100m']:.2f} deg/100 m"
    print(line)
    print(f"written to {summary['out_dir']}")
    return 0
