"""`hybrid-vio compare`: pure network vs graph-fused vs IMU-only on sequences, a table and plots."""
from __future__ import annotations

import json
from pathlib import Path


def register(subparsers) -> None:
    from hybrid_vio.commands.run import add_data_arguments
    p = subparsers.add_parser(
        "compare", help="compare network, fused and IMU-only odometry on sequences",
        description="Runs the three modes on each sequence, prints the paper-style table (t_rel, r_rel per "
                    "sequence and averaged, ATE and horizontal position error) and writes plots: top views, error "
                    "against distance, and the calibration of the learned covariances.")
    add_data_arguments(p)
    p.add_argument("--seqs", nargs="+", required=True,
                   help="sequence names: NN of a KITTI-layout folder, or a EuRoC folder's own name (V1_01_clip)")
    p.add_argument("--out", default=None, help="folder for trajectories, summaries and plots (without it: the "
                                               "table only)")
    p.add_argument("--json", action="store_true", help="print exactly one JSON object")
    p.add_argument("--restart-on-divergence", action="store_true",
                   help="the fused runs: when the graph diverges, start again in a new world (auto start) and go "
                        "on to the sequence's end; the fused row then scores world 0 (the ground-truth start's "
                        "frames up to the divergence) and is left out of the average, the lines under the table "
                        "score each world on its own frames (relative and aligned figures), world N's files go to "
                        "OUT/SEQ/fused/world_N, and such a run does not fail the command; one that ends without "
                        "a restart fails it as before, as run's does (world 0 diverging at the stream's end, or no "
                        "world keeping 3 estimates) (default: the fused run ends at the divergence, and the command "
                        "exits 2 once the table is out)")
    p.set_defaults(func=run)


def run(args) -> int:
    from hybrid_vio.errors import HybridVioError
    from hybrid_vio.reporting import compare, format_compare_table, raise_for_divergence
    if args.checkpoint is None:
        raise HybridVioError("compare needs --checkpoint (the network of the network and fused modes)")
    out = Path(args.out) if args.out else None
    report = compare(Path(args.data), args.seqs, args.checkpoint, args.graph_config, args.imu_timing, out,
                     progress=not (args.no_progress or args.json), device=args.device,
                     restart=args.restart_on_divergence)
    if args.json:
        print(json.dumps(report))
    else:
        print(format_compare_table(report))
        for path in report.get("plots", []):
            print(f"plot: {path}")
    raise_for_divergence(report, out)  # the table and files are out: a run that diverged still fails the command
    return 0
