"""`hybrid-vio prepare-kitti`: the 100 Hz IMU of KITTI raw, aligned by timestamp to the odometry frames.

For each odometry sequence, the devkit's drive table (`hybrid_vio.datasets.kitti.DRIVES`) names the raw drive and
the range of its synced frames that the sequence is. The frame times are the synced drive's image_00 timestamps
(its OXTS timestamps where there are no images); the IMU is the unsynced `_extract` drive's OXTS stream, resampled
by linear interpolation at rows_per_frame evenly spaced instants per frame interval. Output, in the layout that
`hybrid_vio.datasets.kitti.load_kitti_odometry` reads:

    OUT/imu/NN.mat               imu_data_interp ((N-1)*10+1, 6) [ax ay az wx wy wz], IMU frame; frame_valid (N-1,)
    OUT/sequences/NN/times.txt   frame times, seconds from the first frame
    OUT/sequences/NN/calib.yaml  camera 0 (rectified) and nominal T_cam0_imu from the raw calibration files, and the
                                 IMU timing of these rows (image k at row 10 k, period = mean frame interval)
    OUT/poses/NN.txt             the odometry ground truth, copied

Where ODOM_ROOT has the odometry's own sequences/NN/times.txt, it is compared with the frame times found here (a
check of the drive table) and the largest difference is printed; if OUT is ODOM_ROOT, that file is then replaced by
the times found here.
"""
from __future__ import annotations

import shutil
import sys
from pathlib import Path

import numpy as np

from hybrid_vio.errors import HybridVioError

NOMINAL_IMU_DT_S = 0.01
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
    p.add_argument("--gap-factor", type=float, default=1.5,
                   help="raw samples further apart than this times 10 ms make a gap (default 1.5)")
    p.set_defaults(func=run)


def prepare_sequence(raw_root: str | Path, odometry_root: str | Path, seq: str, out: str | Path, *,
                     drive: tuple[str, str, int, int] | None = None, rows_per_frame: int = 10,
                     gap_factor: float = 1.5, progress: bool = False) -> dict:
    """Prepare one sequence (see the module docstring); returns a report dict.

    drive: (date, drive number, first frame, last frame) of the synced drive; default: the devkit table entry.
    Report keys: frames, raw_samples, gaps, dropped, valid_intervals, intervals, frame_period_s.
    """
    from hybrid_vio.datasets.kitti import DRIVES, KittiImuTiming, write_kitti_sequence
    from hybrid_vio.datasets.kitti_raw import align_imu_to_frames, check_increasing_ns, find_drive
    from hybrid_vio.formats import read_kitti_poses
    from hybrid_vio.io_utils import atomic_write
    from hybrid_vio.sequence import Calibration

    if drive is None:
        if seq not in DRIVES:
            raise HybridVioError(f"sequence {seq!r} is not in the devkit drive table (known: {', '.join(DRIVES)})")
        drive = DRIVES[seq]
    date, number, first, last = drive
    raw_root, out = Path(raw_root), Path(out)

    if not 0 <= first <= last - 1:
        raise HybridVioError(f"sequence {seq}: frame range {first}-{last} must be increasing and start at >= 0")
    sync = find_drive(raw_root, date, number, "sync")
    raw_calib = sync.calibration()  # before the long OXTS read: fail early on a bad calibration file
    if sync.has_camera(0):
        frame_source = sync.path / "image_00" / "timestamps.txt"
        t_all = sync.camera_timestamps_ns(0)
    else:
        frame_source = sync.path / "oxts" / "timestamps.txt"
        t_all = sync.oxts_timestamps_ns()
        check_increasing_ns(t_all, frame_source)
    if len(t_all) <= last:
        raise HybridVioError(f"sequence {seq} is synced frames {first}-{last} of drive {number}, but this file has "
                             f"only {len(t_all)} timestamps", path=frame_source)
    frame_t_ns = t_all[first:last + 1]
    n = len(frame_t_ns)

    poses_path = Path(odometry_root) / "poses" / f"{seq}.txt"
    poses = read_kitti_poses(poses_path)
    if len(poses) != n:
        raise HybridVioError(f"{len(poses)} poses, but sequence {seq} is {n} frames ({first}-{last}) of drive "
                             f"{date}_drive_{number}", path=poses_path)

    cam_t_s = (frame_t_ns - frame_t_ns[0]) * 1e-9
    official_times = Path(odometry_root) / "sequences" / seq / "times.txt"
    times_diff_ms = None
    if official_times.is_file():  # the odometry download's own frame times: a check of the drive table
        from hybrid_vio.formats import read_table
        official = read_table(official_times, 1)[0][:, 0]
        if len(official) != n:
            raise HybridVioError(f"{len(official)} frame times, but sequence {seq} is {n} frames ({first}-{last}) "
                                 f"of drive {date}_drive_{number}", path=official_times)
        times_diff_ms = float(np.max(np.abs(official - cam_t_s)) * 1e3)

    extract = find_drive(raw_root, date, number, "extract")
    stream = extract.oxts(progress=progress)
    if len(stream.t_ns) == 0 or stream.t_ns.max() <= frame_t_ns[0] or stream.t_ns.min() >= frame_t_ns[-1]:
        raise HybridVioError(f"the OXTS stream does not overlap the {n} frames of sequence {seq} in time "
                             "(wrong drive?)", path=stream.folder / "timestamps.txt")
    aligned = align_imu_to_frames(stream.t_ns, np.concatenate([stream.accel_m_s2, stream.gyro_rad_s], axis=1),
                                  frame_t_ns, rows_per_frame, NOMINAL_IMU_DT_S, gap_factor)

    calib = Calibration(raw_calib.cam0_rect, raw_calib.T_cam0_imu,
                        source=f"KITTI raw calibration files of {date} (P_rect_00, T_cam0_velo @ T_velo_imu)")
    period = float(cam_t_s[-1] / (n - 1))
    timing = KittiImuTiming(
        frame_period_s=period, image_row_offset=0.0, rows_per_frame=rows_per_frame, rows_follow_frame_times=True,
        source=f"hybrid-vio prepare-kitti: rows resampled at the image times of {date}_drive_{number}_sync frames "
               f"{first}-{last} (period = their mean interval); rotation not calibrated")
    write_kitti_sequence(out, seq, cam_t_s=cam_t_s, poses_T_world_cam=None, calib=calib, imu_timing=timing,
                         imu_rows=aligned.rows, frame_valid=aligned.frame_valid.astype(np.uint8), imu_source="real")
    target = out / "poses" / f"{seq}.txt"
    if not (target.exists() and target.resolve() == poses_path.resolve()):
        with open(poses_path, "rb") as src, atomic_write(target, "wb") as dst:
            shutil.copyfileobj(src, dst)
    return {"frames": n, "raw_samples": len(stream.t_ns), "gaps": aligned.gaps, "dropped": aligned.dropped,
            "valid_intervals": int(aligned.frame_valid.sum()), "intervals": n - 1, "frame_period_s": period,
            "drive": f"{date}_drive_{number}", "first": first, "last": last, "times_diff_ms": times_diff_ms}


def run(args) -> int:
    if args.rows_per_frame < 1:
        raise HybridVioError(f"--rows-per-frame must be >= 1, got {args.rows_per_frame}")
    if not args.gap_factor > 1.0:
        raise HybridVioError(f"--gap-factor must be > 1, got {args.gap_factor}")
    progress = sys.stderr.isatty()
    for seq in args.seqs:
        r = prepare_sequence(args.raw, args.odometry, seq, args.out, rows_per_frame=args.rows_per_frame,
                             gap_factor=args.gap_factor, progress=progress)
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
