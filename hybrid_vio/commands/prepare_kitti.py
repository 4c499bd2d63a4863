"""`hybrid-vio prepare-kitti`: the 100 Hz IMU of KITTI raw, aligned by timestamp to the odometry frames
(`hybrid_vio.datasets.kitti_raw.prepare_sequence` does the work; this module parses arguments and reports).
"""
from __future__ import annotations

from pathlib import Path

from hybrid_vio.errors import HybridVioError

TIMES_WARN_MS = 5.0  # odometry times.txt vs the synced drive's image times: more than this means a wrong mapping


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "prepare-kitti", help="build the odometry-aligned 100 Hz IMU of KITTI raw, with a gap mask",
        description="For each odometry sequence, find its raw drive (devkit table), take the frame times from the "
                    "synced drive and resample the unsynced (extract) 100 Hz OXTS stream onto the frames by "
                    "timestamp. Writes OUT/imu/NN.mat (imu_data_interp, frame_valid), OUT/sequences/NN/times.txt, "
                    "OUT/sequences/NN/calib.yaml and OUT/poses/NN.txt.")
    p.add_argument("--raw", required=True, metavar="RAW_ROOT",
                   help="KITTI raw root holding <date>/ folders with the calib files and the _sync and _extract drives")
    p.add_argument("--odometry", required=True, metavar="ODOM_ROOT", help="KITTI odometry root holding poses/NN.txt")
    p.add_argument("--seqs", required=True, nargs="+", metavar="NN", help="odometry sequences, e.g. 00 01 02")
    p.add_argument("--out", required=True, metavar="DIR", help="output folder (KITTI odometry layout)")
    p.add_argument("--rows-per-frame", type=int, default=10, help="IMU rows per frame interval (default 10)")
    p.set_defaults(func=run)


def run(args) -> int:
    from hybrid_vio.datasets.kitti_raw import devkit_drive, prepare_sequence
    from hybrid_vio.io_utils import check_output_dir
    if args.rows_per_frame < 1:
        raise HybridVioError(f"--rows-per-frame must be >= 1, got {args.rows_per_frame}")
    check_output_dir(args.out)  # before the OXTS reads, which take a while per drive
    for seq in args.seqs:  # every one before the first, not after the ones before it
        devkit_drive(seq)
    progress = True  # a bar on a terminal, a line every few seconds otherwise (hybrid_vio.progress)
    for seq in args.seqs:
        r = prepare_sequence(args.raw, args.odometry, seq, args.out, rows_per_frame=args.rows_per_frame,
                             progress=progress)
        share = r["valid_intervals"] / r["intervals"]
        print(f"seq {seq}: {r['frames']} frames ({r['drive']} sync frames {r['first']}-{r['last']}, mean period "
              f"{r['frame_period_s'] * 1e3:.3f} ms), {r['raw_samples']} raw IMU samples, {r['gaps']} gaps found "
              f"({r['dropped']} samples with non-increasing time dropped), {r['valid_intervals']}/{r['intervals']} "
              f"intervals valid ({100 * share:.1f}%)")
        if r["times_diff_ms"] is not None:
            flag = "  WARNING: check the drive table" if r["times_diff_ms"] > TIMES_WARN_MS else ""
            print(f"  odometry sequences/{seq}/times.txt differs from these frame times by at most "
                  f"{r['times_diff_ms']:.3f} ms{flag}")
    print(f"wrote {Path(args.out) / 'imu'} and {Path(args.out) / 'sequences'}")
    return 0
