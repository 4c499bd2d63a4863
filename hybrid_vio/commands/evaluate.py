"""`hybrid-vio evaluate`: the paper's metrics of an estimated trajectory against ground truth."""
from __future__ import annotations

import json
import math

from hybrid_vio.cli import non_negative_float
from hybrid_vio.errors import HybridVioError
from hybrid_vio.formats import read_trajectory
from hybrid_vio.sync import associate

UP = {"kitti": (0.0, -1.0, 0.0), "tum": (0.0, 0.0, 1.0), "euroc": (0.0, 0.0, 1.0)}  # against gravity, per format
VERTICAL_AXIS = {fmt: max(range(3), key=lambda a: abs(up[a])) for fmt, up in UP.items()}
MIN_POSES = 3  # the SE(3) / Sim(3) alignment of the ATE needs three positions


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "evaluate", help="metrics of an estimated trajectory against ground truth",
        description="KITTI devkit t_rel / r_rel (with the per-length breakdown), ATE RMSE (no, SE(3), Sim(3), "
                    "4-DoF alignment), RPE per frame and the horizontal position error. Two timestamped files (TUM, "
                    "EuRoC) are matched by timestamp; otherwise line by line.")
    p.add_argument("--gt", required=True, help="ground-truth trajectory file")
    p.add_argument("--est", required=True, help="estimated trajectory file")
    p.add_argument("--format", choices=sorted(VERTICAL_AXIS), default="kitti",
                   help="file format of both files (default kitti), unless --gt-format / --est-format say otherwise")
    p.add_argument("--gt-format", choices=sorted(VERTICAL_AXIS), default=None,
                   help="format of the ground truth (default: --format), e.g. euroc for "
                        "mav0/state_groundtruth_estimate0/data.csv")
    p.add_argument("--est-format", choices=sorted(VERTICAL_AXIS), default=None,
                   help="format of the estimate (default: --format), e.g. tum for run's trajectory.tum")
    p.add_argument("--gt-sensor", metavar="SENSOR_YAML", default=None,
                   help="move the ground truth from the body (IMU) frame to this sensor's frame with its T_BS, e.g. "
                        "mav0/cam0/sensor.yaml: EuRoC ground truth is the body's pose, run writes camera 0's")
    p.add_argument("--vertical-axis", type=int, choices=(0, 1, 2), default=None,
                   help="world axis normal to the ground for the horizontal error (default from the ground truth's "
                        "format: 1 for kitti (camera y down), 2 for tum/euroc)")
    p.add_argument("--gt-up", type=float, nargs=3, metavar=("X", "Y", "Z"), default=None,
                   help="the ground truth world's up direction (against gravity) for the 4-DoF ATE (default from its "
                        "format: 0 -1 0 for kitti (camera y down), 0 0 1 for tum/euroc; along --vertical-axis where "
                        "that is another axis; run's summary.json says the one it took, from the sequence's gravity)")
    p.add_argument("--est-up", type=float, nargs=3, metavar=("X", "Y", "Z"), default=None,
                   help="the estimate's world's up direction (default: the ground truth's), e.g. 0 0 1 for a run "
                        "started without ground truth (its world is gravity-aligned, z up) against a KITTI file")
    p.add_argument("--max-time-diff", type=non_negative_float, default=0.01,
                   help="largest timestamp difference (s) that matches a TUM/EuRoC pose to a ground-truth pose")
    p.add_argument("--json", action="store_true", help="print exactly one JSON object")
    p.add_argument("--plot", metavar="OUT.png", help="write a top view and the error per segment length")
    p.set_defaults(func=run)


def run(args) -> int:
    from hybrid_vio.metrics import evaluate

    gt_format = args.gt_format or args.format
    est_format = args.est_format or args.format
    if args.plot:
        from hybrid_vio.plots import check_plot_path
        check_plot_path(args.plot)
    if args.gt_sensor and gt_format == "kitti":
        raise HybridVioError("--gt-sensor moves a ground truth of the body (IMU) frame into a sensor's frame; a KITTI "
                             "pose file is camera 0's already (a EuRoC or TUM ground truth needs --gt-format)")
    up_gt, up_est = _up_directions(args, gt_format)
    gt = _read(args.gt, gt_format, "--gt-format" if args.gt_format else "--format")
    est = _read(args.est, est_format, "--est-format" if args.est_format else "--format")
    for path, traj in ((args.gt, gt), (args.est, est)):
        if len(traj) < MIN_POSES:
            raise HybridVioError(f"a trajectory needs at least {MIN_POSES} poses to evaluate (the aligned ATE), "
                                 f"this one has {len(traj)}", path=path)
    if args.gt_sensor:
        from hybrid_vio.datasets.euroc import read_T_body_sensor
        gt = gt.with_frame(read_T_body_sensor(args.gt_sensor))
    if "kitti" in (gt_format, est_format):  # a KITTI file has no timestamps: pose k is frame k
        if len(gt) != len(est):
            raise HybridVioError(f"{len(est)} poses, but the ground truth {args.gt} has {len(gt)} (a KITTI file is "
                                 "matched line by line)", path=args.est)
    else:
        gt, est = associate(gt, est, args.max_time_diff, min_pairs=MIN_POSES, what=f"{args.est} against {args.gt}")
    vertical = VERTICAL_AXIS[gt_format] if args.vertical_axis is None else args.vertical_axis
    summary = evaluate(gt, est, vertical_axis=vertical, up_gt=up_gt, up_est=up_est)
    if args.plot:
        from hybrid_vio.plots import evaluation_figure
        evaluation_figure(args.plot, gt, {"estimate": est}, {"estimate": summary.per_length}, vertical,
                          title=f"{args.est} vs {args.gt}")
    if args.json:
        print(json.dumps(summary.as_dict()))
    else:
        print(format_table(summary))
        if args.plot:
            print(f"plot written to {args.plot}")
    return 0


def _read(path: str, fmt: str, flag: str):
    """read_trajectory, with a hint at the format option where the file's columns are not the format's."""
    try:
        return read_trajectory(path, fmt)
    except HybridVioError as err:
        if "columns" not in err.what:
            raise
        raise HybridVioError(f"{err.what} (read as {fmt}; {flag} names the file's format: kitti, tum or euroc)",
                             path=err.path, line=err.line) from None


def _up_directions(args, gt_format: str):
    """`metrics.evaluate`'s up_gt and up_est (3,) for the 4-DoF ATE (None: its defaults)."""
    if args.gt_up is not None:
        up_gt = args.gt_up
    elif args.vertical_axis is None or UP[gt_format][args.vertical_axis] != 0:
        up_gt = UP[gt_format]  # the format's up, signed (its axis is --vertical-axis, if given)
    elif args.est_up is not None:  # an axis is no direction: against another world's up its sign matters
        raise HybridVioError(f"--vertical-axis {args.vertical_axis} is not the {gt_format} format's up axis: name the "
                             "ground truth's up direction with --gt-up for --est-up")
    else:  # the same up in both worlds: metrics' default, a rotation about the axis whichever way it points
        return None, None
    from hybrid_vio.metrics import unit_vector
    return unit_vector(up_gt, "--gt-up"), None if args.est_up is None else unit_vector(args.est_up, "--est-up")


def format_table(summary) -> str:
    if summary.segments:
        devkit = [("t_rel (KITTI devkit)", f"{summary.t_rel_pct:.3f} %"),
                  ("r_rel (KITTI devkit)", f"{summary.r_rel_deg_per_100m:.3f} deg/100 m")]
    else:  # shorter than the devkit's 100 m: no t_rel, rather than a NaN
        devkit = [("t_rel, r_rel (KITTI devkit)", f"none: the path ({summary.path_length_m:.1f} m) holds no 100-m "
                                                  "segment")]
    rows = [
        *devkit,
        ("devkit segments", f"{summary.segments}"),
        ("ATE RMSE, no alignment", f"{summary.ate_m:.3f} m"),
        ("ATE RMSE, SE(3) aligned", f"{summary.ate_se3_m:.3f} m"),
        ("ATE RMSE, Sim(3) aligned", f"{summary.ate_sim3_m:.3f} m" if math.isfinite(summary.ate_sim3_m) else
         "none: the estimate's positions do not spread (no scale to fit)"),
        ("ATE RMSE, 4-DoF aligned", f"{summary.ate_4dof_m:.3f} m (yaw and translation)"
         if math.isfinite(summary.ate_4dof_m) else "none: the estimate's world has no known up direction"),
        ("RPE per frame, translation", f"{summary.rpe_trans_m:.4f} m"),
        ("RPE per frame, rotation", f"{summary.rpe_rot_deg:.4f} deg"),
        ("step error", f"{summary.step_error_pct:.2f} % (RPE per frame / distance per frame)"),
        ("horizontal position error", f"{summary.hpe_m:.3f} m"),
        ("path length", f"{summary.path_length_m:.1f} m"),
    ]
    lines = [f"{name:<28} {value}" for name, value in rows]
    if summary.per_length:
        lines.append("per segment length:   length   t_rel %   r_rel deg/100m   segments")
        for length, v in summary.per_length.items():
            lines.append(f"{'':<22}{length:>7.0f} {v['t_rel_pct']:>9.3f} {v['r_rel_deg_per_100m']:>16.3f} "
                         f"{v['segments']:>10d}")
    return "\n".join(lines)
