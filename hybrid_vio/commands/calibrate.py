"""`hybrid-vio calibrate`: fit the KITTI IMU timing and residual rotation on training sequences, write the file.

The file (`configs/calibration/kitti_imu.yaml` for the real KITTI IMU) holds the fields of
`hybrid_vio.datasets.kitti.KittiImuTiming` and is read by `load_imu_timing`; the fit is described in
`hybrid_vio.calibration`.
"""
from __future__ import annotations

import datetime
import math
from pathlib import Path

from hybrid_vio.errors import HybridVioError
from hybrid_vio.threads import add_threads_argument

TEST_SEQUENCES = ("09", "10")  # the paper's KITTI test split: its IMU is for acceptance tests only


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "calibrate", help="fit the KITTI IMU frame period, image row offset and residual rotation",
        description="Match integrated gyro against ground-truth relative rotation over windows of frames on "
                    "training sequences, fit the IMU's frame period, the row at which each image sits and the "
                    "residual rotation of the IMU data frame, print the error before and after, and write the "
                    "calibration file (KittiImuTiming fields).")
    p.add_argument("--data", required=True, metavar="DIR", help="KITTI odometry layout folder (poses/, imu/)")
    p.add_argument("--seqs", required=True, nargs="+", metavar="NN", help="training sequences to fit on")
    p.add_argument("--out", required=True, metavar="FILE", help="calibration YAML to write")
    p.add_argument("--imu-dir", metavar="DIR", help="folder with NN.mat (default DIR/imu)")
    p.add_argument("--rows-per-frame", type=int, default=10, help="IMU rows per frame interval (default 10)")
    p.add_argument("--window-frames", type=int, default=10,
                   help="frames per window of gyro-vs-ground-truth comparison (default 10)")
    p.add_argument("--max-offset-rows", type=float, default=20.0,
                   help="search the image row offset in +-this many rows (default 20; at most 10 frames of rows)")
    p.add_argument("--allow-test-seqs", action="store_true",
                   help=f"allow fitting on the test sequences {' and '.join(TEST_SEQUENCES)} (not for results)")
    add_threads_argument(p, torch=False)
    p.set_defaults(func=run)


def _axes(v) -> str:
    return " / ".join(f"{x:.2f}" for x in v)


def run(args) -> int:
    import numpy as np
    import yaml

    from hybrid_vio.calibration import fit_timing, residual_stats_mrad, sequence_window_data
    from hybrid_vio.config import to_dict
    from hybrid_vio.datasets.kitti import KittiImuTiming
    from hybrid_vio.io_utils import atomic_write, check_output_file

    check_output_file(args.out)
    seqs = list(dict.fromkeys(args.seqs))
    test = [s for s in seqs if s in TEST_SEQUENCES]
    if test and not args.allow_test_seqs:
        raise HybridVioError(f"sequence(s) {', '.join(test)} are the test split: fit on training sequences only "
                             "(--allow-test-seqs overrides)")
    if args.rows_per_frame < 1 or args.window_frames < 1 or not 0 < args.max_offset_rows < math.inf:
        raise HybridVioError("--rows-per-frame and --window-frames must be >= 1 and --max-offset-rows a finite "
                             "number > 0")
    if args.max_offset_rows > 10 * args.rows_per_frame:  # KittiImuTiming's bound: a fit there could not be stored
        raise HybridVioError(f"--max-offset-rows must be at most 10 frames of rows ({10 * args.rows_per_frame}), got "
                             f"{args.max_offset_rows:g}")

    data = [sequence_window_data(args.data, s, imu_dir=args.imu_dir, rows_per_frame=args.rows_per_frame,
                                 window_frames=args.window_frames, max_offset_rows=args.max_offset_rows)
            for s in seqs]
    fit = fit_timing(data, max_offset_rows=args.max_offset_rows)
    command = (f"hybrid-vio calibrate --data {args.data} --seqs {' '.join(seqs)} --out {args.out}"
               + (f" --imu-dir {args.imu_dir}" if args.imu_dir else "")
               + (f" --rows-per-frame {args.rows_per_frame}" if args.rows_per_frame != 10 else "")
               + (f" --window-frames {args.window_frames}" if args.window_frames != 10 else "")
               + (f" --max-offset-rows {args.max_offset_rows:g}" if args.max_offset_rows != 20.0 else ""))
    try:
        timing = KittiImuTiming(frame_period_s=fit.frame_period_s, image_row_offset=fit.image_row_offset,
                                rows_per_frame=fit.rows_per_frame,
                                rotation_correction_rad=tuple(float(v) for v in fit.rotation_correction_rad),
                                source=command)
    except ValueError as err:
        raise HybridVioError(f"the fit gave values outside the calibration's ranges: {err}") from None

    w = args.window_frames
    lines = [f"IMU timing fitted on sequence(s) {' '.join(seqs)} "
             f"({', '.join(f'{k}: {v}' for k, v in fit.windows.items())} windows of {w} frames)",
             f"  frame period       {fit.frame_period_s:.6f} s (row {1e3 * fit.frame_period_s / fit.rows_per_frame:.4f}"
             f" ms; nominal {0.1:.6f} s)",
             f"  image row offset   {fit.image_row_offset:.3f} rows (image k at row {fit.rows_per_frame} k + offset)",
             f"  rotation correction {_axes(1e3 * fit.rotation_correction_rad)} mrad (rotation vector, IMU data "
             f"frame = T_cam_imu_nominal @ Exp(c))",
             f"gyro vs ground truth, per {w}-frame window, axes x / y / z of the IMU (fwd / left / up), mrad:",
             f"  {'':8s} {'RMS before':>22s} {'RMS after':>22s} {'mean |.| before':>22s} {'mean |.| after':>22s}"]
    nominal = (0.1, 0.0, np.zeros(3))
    fitted = (fit.frame_period_s, fit.image_row_offset, fit.rotation_correction_rad)
    for d in data + [None]:
        group = data if d is None else [d]
        rb, mb = residual_stats_mrad(group, *nominal)
        ra, ma = residual_stats_mrad(group, *fitted)
        lines.append(f"  {'all' if d is None else 'seq ' + d.name:8s} {_axes(rb):>22s} {_axes(ra):>22s} "
                     f"{_axes(mb):>22s} {_axes(ma):>22s}")
    report = "\n".join(lines)
    print(report)

    out = Path(args.out)
    header = [f"# KITTI IMU timing calibration, written by hybrid-vio calibrate on "
              f"{datetime.datetime.now().astimezone().isoformat(timespec='seconds')}.",
              f"# Command: {command}", "# Fit report:"] + [f"#   {line}" for line in lines]
    with atomic_write(out) as handle:
        handle.write("\n".join(header) + "\n")
        yaml.safe_dump(to_dict(timing), handle, sort_keys=False)
    print(f"wrote {out}")
    return 0
