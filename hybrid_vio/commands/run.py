"""`hybrid-vio run`: stream one sequence through the network, the fused graph, or the IMU-only graph."""
from __future__ import annotations

from pathlib import Path

from hybrid_vio.devices import add_device_argument
from hybrid_vio.resources import user_checkpoint, user_config
from hybrid_vio.threads import add_threads_argument

# online.MODES and "gt" + online.INIT_MODES, spelled out so that building the parsers does not import the streaming
# code and OpenCV (a test checks that they are the same)
RUN_MODES = ("network", "fused", "imu")
RUN_INITS = ("gt", "static", "moving", "auto")


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "run", help="run hybrid odometry on one sequence",
        description="Streams a sequence frame by frame: the network over its causal window of frames, its relative "
                    "poses and covariances into the GTSAM sliding window (fused), next to IMU preintegration. "
                    "Writes the trajectory (KITTI and TUM), per-frame covariances and summary.json.")
    add_data_arguments(p)
    p.add_argument("--seq", default=None, help="sequence name (KITTI layout: NN); not needed for a EuRoC folder")
    p.add_argument("--mode", choices=RUN_MODES, default="fused",
                   help="the network alone, network and IMU fused in the graph (default), or the IMU alone")
    p.add_argument("--init", choices=RUN_INITS, default=None,
                   help="the first state: from the ground truth (gt, the default where there is one), from a still "
                        "IMU (static), from the network's first relative poses aligned with the IMU (moving), or "
                        "whichever the data allows (auto, the default without ground truth)")
    p.add_argument("--restart-on-divergence", action="store_true",
                   help="fused mode: when the graph diverges, start again in a new world (a still or moving "
                        "start, as --init asks; auto after a gt start) and go on; world N's files go to "
                        "OUT/world_N (world 0's to OUT), each scored on its own frames (default: the run ends "
                        "there, its frames before the divergence written, exit 2)")
    p.add_argument("--out", required=True, help="output folder")
    p.set_defaults(func=run)


def add_data_arguments(p) -> None:
    p.add_argument("--data", required=True, help="a KITTI-layout folder (real or synthetic) or a EuRoC sequence folder")
    p.add_argument("--checkpoint", default=None, type=user_checkpoint,
                   help="network checkpoint (.pt, or the name of a shipped one: ema_vio_synthetic.pt, "
                        "ema_vio_kitti_motion.pt); required for network and fused (imu mode checks one given, and "
                        "does not use it)")
    p.add_argument("--graph-config", default=None, type=user_config,
                   help="estimator YAML (default: configs/graph/synthetic.yaml for simulated IMU, kitti.yaml for "
                        "real KITTI, euroc.yaml for EuRoC)")
    p.add_argument("--imu-timing", default=None, type=user_config,
                   help="KITTI IMU timing calibration (default for real KITTI without calib.yaml: "
                        "configs/calibration/kitti_imu.yaml when present)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    add_threads_argument(p)
    add_device_argument(p)


def run(args) -> int:
    from hybrid_vio.reporting import run_and_write
    summary = run_and_write(Path(args.data), args.seq, args.mode, args.checkpoint, args.graph_config,
                            args.imu_timing, Path(args.out), progress=not args.no_progress, device=args.device,
                            init=args.init, restart=args.restart_on_divergence)
    for world in (summary, *summary.get("next_worlds", ())):
        print(result_line(world))
        start = world["stats"].get("init") or {}
        if start.get("used"):
            print(f"start: {start['used']} ({start['how']})")
        print(f"written to {world['out_dir']}")
    if "worlds" in summary["stats"]:
        from hybrid_vio.reporting import restarts_line
        print(restarts_line(summary["stats"]["worlds"]))
    return 0


def result_line(summary: dict) -> str:
    """Speed, then the metrics that mean something for the sequence: the devkit's t_rel / r_rel where it has
    segments of 100 m or more (KITTI-like drives), ATE and per-frame RPE always (EuRoC and short sequences have no
    devkit segments); the ATE without alignment after a known start, SE(3)- and 4-DoF-aligned after one in its own
    world."""
    stats = summary["stats"]
    world = f" (world {stats['world']})" if "world" in stats else ""
    line = f"{summary['sequence']} {summary['mode']}{world}: {stats['frames_per_s']:.1f} frames/s " \
           f"(real-time factor {stats['real_time_factor']:.1f})"
    m = summary.get("metrics")
    if not m:
        return line + ", no ground truth"
    if m.get("t_rel_pct") is not None and m.get("segments"):
        line += f", t_rel {m['t_rel_pct']:.2f} %, r_rel {m['r_rel_deg_per_100m']:.2f} deg/100 m"
    from hybrid_vio.reporting import in_ground_truth_world
    known_start = in_ground_truth_world(stats)
    if known_start and m.get("ate_m") is not None:
        line += f", ATE {m['ate_m']:.3f} m"
    elif not known_start and m.get("ate_se3_m") is not None:  # its own world: only an aligned ATE means anything
        line += f", ATE {m['ate_se3_m']:.3f} m SE(3)-aligned"
        if m.get("ate_4dof_m") is not None:  # yaw and shift only: keeps the start's tilt error (SE(3) hides it)
            line += f", {m['ate_4dof_m']:.3f} m 4-DoF"
    if m.get("rpe_trans_m") is not None:
        line += f", RPE {m['rpe_trans_m']:.4f} m / {m['rpe_rot_deg']:.4f} deg per frame"
    return line
