"""`hybrid-vio fit-fusion`: fit how the network's factors enter the graph, on the checkpoint's validation sequences."""
from __future__ import annotations

import json
from pathlib import Path

from hybrid_vio.resources import user_config
from hybrid_vio.threads import add_threads_argument


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "fit-fusion", help="fit the fusion noise model of a checkpoint on its validation sequences",
        description="Runs the network once over the validation sequences, replays the fused graph from its cached "
                    "outputs under each candidate noise model of --grid (per-frame, autocorrelation inflation, a grid "
                    "of per-group scales, correlated offsets), prints the table and stores the best one in the "
                    "checkpoint, which run, compare, demo and the fault suite then use. Refuses sequences that are "
                    "not the checkpoint's validation sequences, and blocks of sequences it did not hold out.")
    p.add_argument("--checkpoint", required=True,
                   help="network checkpoint (.pt, or the name of a shipped one: then --out is needed, since the fit "
                        "is written into the checkpoint)")
    p.add_argument("--val-data", required=True, help="folder holding the validation sequences")
    p.add_argument("--seqs", nargs="+", default=None,
                   help="validation sequences (default: those the checkpoint records)")
    p.add_argument("--held-out-blocks", action="store_true",
                   help="fit on the held-out blocks of the checkpoint's training trajectories too (a network trained "
                        "with calibration_holdout_share never fitted them), each after 20 s of the frames before it")
    p.add_argument("--train-data", default=None,
                   help="with --held-out-blocks: folder holding the training sequences (default: the one recorded at "
                        "training)")
    p.add_argument("--train-config", default=None, type=user_config,
                   help="with --held-out-blocks, for a checkpoint that records no calibration hold-out (trained "
                        "before checkpoints recorded it): the train config it was trained with")
    p.add_argument("--imu-timing", default=None, type=user_config,
                   help="KITTI IMU timing file, as run --imu-timing (the train config's imu_timing; default: each "
                        "sequence's calib.yaml, else the shipped calibration)")
    p.add_argument("--out", default=None, help="checkpoint to write (default: --checkpoint, in place; required, and "
                                               "not the checkpoint itself, with --grid correlated)")
    p.add_argument("--grid", choices=("full", "decades", "correlated"), default="full",
                   help="the candidates: full, decades (scales 1, 10, 100, 1000, no correlated models; the "
                        "train config's fusion_grid), or correlated (the baselines and full's correlated models "
                        "alone: to study those; it picks the best of them, not of every model)")
    p.add_argument("--jobs", type=int, default=None,
                   help="replay the candidates in this many processes (default: one per CPU core)")
    p.add_argument("--json", action="store_true", help="print exactly one JSON object (the table)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    add_threads_argument(p)
    p.set_defaults(func=run)


def run(args) -> int:
    import os

    from hybrid_vio.errors import HybridVioError
    from hybrid_vio.fusion_fit import GRIDS, fit_checkpoint, format_table
    jobs = (os.cpu_count() or 1) if args.jobs is None else args.jobs
    if jobs < 1:
        raise HybridVioError(f"--jobs must be >= 1, got {jobs}")
    if (args.train_data or args.train_config) and not args.held_out_blocks:
        raise HybridVioError("--train-data and --train-config go with --held-out-blocks")
    from hybrid_vio.io_utils import check_output_file
    from hybrid_vio.resources import is_installed_file, user_checkpoint
    checkpoint = user_checkpoint(args.checkpoint)
    # in place only into a file named as it is (the repository's own shipped ones from its root), never the package's
    if args.out is None and (checkpoint != args.checkpoint or is_installed_file(checkpoint)):
        raise HybridVioError(f"--checkpoint {args.checkpoint} is the shipped {checkpoint}: the fit is written into "
                             "the checkpoint it fits, so name the fitted copy with --out")
    if args.grid == "correlated" and (args.out is None or Path(args.out).resolve() == Path(checkpoint).resolve()):
        raise HybridVioError("--grid correlated studies the correlated models alone and picks the best of them, not of "
                             "every model: name the copy to write with --out (it would replace the checkpoint's model)")
    check_output_file(args.out or checkpoint)  # before the fit, which can take an hour
    best, table = fit_checkpoint(Path(checkpoint), Path(args.val_data), args.seqs,
                                 Path(args.out) if args.out else None, progress=not (args.no_progress or args.json),
                                 grid=GRIDS[args.grid], jobs=jobs, blocks=args.held_out_blocks,
                                 train_data=Path(args.train_data) if args.train_data else None,
                                 train_config=Path(args.train_config) if args.train_config else None,
                                 imu_timing=args.imu_timing)
    if args.json:
        print(json.dumps({"best": best.to_dict(), "table": table}))
        return 0
    print(format_table(table))
    print(f"chosen: {best.name}; written to {args.out or checkpoint}")
    return 0
