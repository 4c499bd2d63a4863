"""`hybrid-vio fit-fusion`: fit how the network's factors enter the graph, on the checkpoint's validation sequences."""
from __future__ import annotations

import json
from pathlib import Path

from hybrid_vio.threads import add_threads_argument


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "fit-fusion", help="fit the fusion noise model of a checkpoint on its validation sequences",
        description="Runs the network once over the validation sequences, replays the fused graph from its cached "
                    "outputs under every candidate noise model (per-frame, autocorrelation inflation, a grid of "
                    "per-group scales, correlated offsets), prints the table and stores the best one in the "
                    "checkpoint, which run, compare, demo and the fault suite then use. Refuses sequences that are "
                    "not the checkpoint's validation sequences.")
    p.add_argument("--checkpoint", required=True, help="network checkpoint (.pt)")
    p.add_argument("--val-data", required=True, help="folder holding the validation sequences")
    p.add_argument("--seqs", nargs="+", default=None,
                   help="validation sequences (default: those the checkpoint records)")
    p.add_argument("--out", default=None, help="checkpoint to write (default: --checkpoint, in place)")
    p.add_argument("--grid", choices=("full", "decades"), default="full",
                   help="the candidates: full, or decades (scales 1, 10, 100, 1000, no correlated models; the "
                        "train config's fusion_grid)")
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
    best, table = fit_checkpoint(Path(args.checkpoint), Path(args.val_data), args.seqs,
                                 Path(args.out) if args.out else None, progress=not (args.no_progress or args.json),
                                 grid=GRIDS[args.grid], jobs=jobs)
    if args.json:
        print(json.dumps({"best": best.to_dict(), "table": table}))
        return 0
    print(format_table(table))
    print(f"chosen: {best.name}; written to {args.out or args.checkpoint}")
    return 0
