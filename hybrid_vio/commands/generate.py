"""`hybrid-vio generate`: write synthetic visual-inertial sequences in the KITTI odometry layout."""
from __future__ import annotations

import os
from pathlib import Path

from hybrid_vio.errors import HybridVioError
from hybrid_vio.io_utils import ascii_digits
from hybrid_vio.resources import user_config
from hybrid_vio.threads import add_threads_argument


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "generate", help="render synthetic visual-inertial sequences (KITTI layout)",
        description="Either a synthetic dataset from a config (seeded motion, rendered world, simulated IMU, hard "
                    "conditions), or images rendered along real KITTI ground truth (--kitti-motion) paired with the "
                    "real IMU of each sequence where its file exists (simulated otherwise).")
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--config", type=user_config, help="synthetic dataset config (configs/synthetic/*.yaml)")
    src.add_argument("--kitti-motion", metavar="KITTI_DIR",
                     help="folder with poses/NN.txt (and imu/NN.mat) of real KITTI")
    p.add_argument("--render-config", metavar="YAML", type=user_config,
                   help="with --kitti-motion: rendering config (a KittiMotionConfig: camera, imu, world, conditions, "
                        "seed)")
    p.add_argument("--seqs", nargs="+", metavar="NN", help="with --kitti-motion: sequences to render (e.g. 00 01)")
    p.add_argument("--imu-dir", help="with --kitti-motion: folder of the real NN.mat files (default: imu/ next to "
                                     "poses/)")
    p.add_argument("--calib", type=user_config, help="with --kitti-motion: IMU timing calibration file (default: "
                                   "configs/calibration/kitti_imu.yaml if present, else the data README's values)")
    p.add_argument("--worlds", type=int, default=1,
                   help="with --kitti-motion: render each trajectory in this many worlds (NN, NN_w1, ...: other "
                        "layout, textures, light and conditions per world, seeded; default 1)")
    p.add_argument("--max-frames", type=int, help="cut every sequence to its first N frames")
    p.add_argument("--out", required=True, help="output folder (KITTI layout)")
    p.add_argument("--overwrite", action="store_true",
                   help="replace sequences that already exist in --out (their old images are deleted first)")
    p.add_argument("--jobs", type=int, default=os.cpu_count() or 1,
                   help="sequences rendered in parallel processes (default: one per CPU core; the files do not "
                        "depend on it)")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    add_threads_argument(p, torch=False)
    p.set_defaults(func=run)


def run(args) -> int:
    from hybrid_vio.config import load_config
    from hybrid_vio.synthetic.config import KittiMotionConfig, SyntheticDatasetConfig
    from hybrid_vio.synthetic.generate import generate_dataset, generate_kitti_motion

    if args.jobs < 1:
        raise HybridVioError(f"--jobs must be at least 1, got {args.jobs}")
    if args.worlds < 1 or (args.worlds > 1 and not args.kitti_motion):
        raise HybridVioError(f"--worlds must be at least 1 and goes with --kitti-motion, got {args.worlds}")
    if args.max_frames is not None and args.max_frames < 4:
        raise HybridVioError(f"--max-frames must be at least 4, got {args.max_frames}")
    from hybrid_vio.io_utils import check_output_dir
    out = check_output_dir(args.out)
    if args.kitti_motion:
        if not args.seqs:
            raise HybridVioError("--kitti-motion needs --seqs (e.g. --seqs 00 01 02)")
        args.seqs = list(dict.fromkeys(args.seqs))  # a sequence named twice is rendered once (as calibrate does)
        for s in args.seqs:
            if not (len(s) == 2 and ascii_digits(s)):
                raise HybridVioError(f"sequence names are two digits like 00, got {s!r}")
        poses_dir = Path(args.kitti_motion) / "poses"
        missing = [s for s in args.seqs if not (poses_dir / f"{s}.txt").is_file()]
        if missing:
            raise HybridVioError(f"no ground truth for sequence(s) {' '.join(missing)}", path=poses_dir)
        if args.imu_dir is not None and not Path(args.imu_dir).is_dir():
            raise HybridVioError("IMU folder not found", path=args.imu_dir)
        cfg = load_config(args.render_config, KittiMotionConfig) if args.render_config else KittiMotionConfig()
        summaries = generate_kitti_motion(args.kitti_motion, args.seqs, out, imu_dir=args.imu_dir,
                                          calib_file=args.calib, cfg=cfg, max_frames=args.max_frames,
                                          progress=not args.no_progress, overwrite=args.overwrite,
                                          worlds=args.worlds, jobs=args.jobs)
        print(f"wrote {len(summaries)} sequence(s) to {out}")
        return 0
    if args.seqs or args.imu_dir or args.calib or args.render_config:
        raise HybridVioError("--seqs, --imu-dir, --calib and --render-config go with --kitti-motion")
    ds = load_config(args.config, SyntheticDatasetConfig)
    if args.max_frames is not None:
        import dataclasses
        import math

        from hybrid_vio.synthetic.config import DURATION_RANGE_S
        period_s, shortest_s = ds.camera.frame_period_s, DURATION_RANGE_S[0]
        duration_s = (args.max_frames - 1) * period_s
        if duration_s < shortest_s:
            raise HybridVioError(f"--max-frames {args.max_frames} is {duration_s:g} s of {period_s:g}-s frames; a "
                                 f"rendered sequence lasts at least {shortest_s:g} s (--max-frames "
                                 f"{math.ceil(shortest_s / period_s - 1e-9) + 1} or more)")
        seqs = tuple(dataclasses.replace(s, duration_s=min(s.duration_s, duration_s)) for s in ds.sequences)
        ds = dataclasses.replace(ds, sequences=seqs)
    generate_dataset(out, ds, progress=not args.no_progress, source=str(args.config), overwrite=args.overwrite,
                     jobs=args.jobs)
    print(f"wrote {len(ds.sequences)} sequence(s) to {out}")
    return 0
