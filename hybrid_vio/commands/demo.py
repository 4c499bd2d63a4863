"""`hybrid-vio demo`: the main job in one command, no download, no GPU.

Builds (or reuses) the small synthetic test set of `configs/synthetic/default_test.yaml`, loads the checkpoint
shipped in the package (`hybrid_vio/data/checkpoints/ema_vio_synthetic.pt`, trained on the synthetic training set
only: see README for the command that reproduces it), runs `compare` on the test sequences and prints the table
and where the plots are.
"""
from __future__ import annotations

import hashlib
import json
import logging
from pathlib import Path

from hybrid_vio.devices import add_device_argument
from hybrid_vio.resources import user_checkpoint, user_config
from hybrid_vio.threads import add_threads_argument

DEMO_CHECKPOINT = "ema_vio_synthetic.pt"  # shipped (hybrid_vio.resources)
DEMO_DATASET_CONFIG = "synthetic/default_test.yaml"


logger = logging.getLogger(__name__)


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "demo", help="the one-command demo: synthetic test set, shipped checkpoint, compare",
        description="Builds or reuses the synthetic test set, runs network / fused / IMU-only odometry with the "
                    "shipped checkpoint, prints the comparison table and writes the plots.")
    p.add_argument("--out", default="runs/demo",
                   help="work folder: test data in OUT/data, results in OUT/compare (default: %(default)s)")
    p.add_argument("--checkpoint", default=DEMO_CHECKPOINT, type=user_checkpoint,
                   help=f"network checkpoint (default: the shipped {DEMO_CHECKPOINT})")
    p.add_argument("--dataset-config", default=DEMO_DATASET_CONFIG, type=user_config,
                   help=f"synthetic test set config (default: the shipped configs/{DEMO_DATASET_CONFIG})")
    p.add_argument("--json", action="store_true", help="print exactly one JSON object (compare's)")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    add_threads_argument(p)
    add_device_argument(p)
    p.set_defaults(func=run)


def _stamp(config_path: Path) -> str:
    return hashlib.sha256(config_path.read_bytes()).hexdigest()[:16]


def ensure_dataset(config_path: str | Path, root: Path, progress: bool) -> None:
    """Generate the dataset into root unless a complete one made from the same config is already there. root is the
    demo's own folder (its .demo_stamp, written first, says so): a folder with other files is refused."""
    from hybrid_vio.config import load_config
    from hybrid_vio.errors import HybridVioError
    from hybrid_vio.io_utils import atomic_write
    from hybrid_vio.synthetic.config import SyntheticDatasetConfig
    from hybrid_vio.synthetic.generate import generate_dataset
    config_path = Path(config_path)
    stamp_file = root / ".demo_stamp"
    stamp = _stamp(config_path)
    if stamp_file.is_file() and stamp_file.read_text().strip() == stamp:
        logger.info(f"reusing the synthetic test set in {root}")
        return
    config = load_config(config_path, SyntheticDatasetConfig)  # a bad config is refused before any work
    if not stamp_file.is_file() and root.is_dir() and any(root.iterdir()):
        raise HybridVioError("holds files that demo did not make (no .demo_stamp); name another --out", path=root)
    logger.info(f"building the synthetic test set in {root} (from {config_path})")
    with atomic_write(stamp_file) as handle:  # first: the folder is demo's, and what it holds may be replaced
        handle.write("building\n")
    generate_dataset(root, config, progress=progress, source=f"hybrid-vio demo --dataset-config {config_path}",
                     overwrite=True)
    with atomic_write(stamp_file) as handle:  # last: an interrupted build (or another config) is rebuilt next time
        handle.write(stamp + "\n")


def run(args) -> int:
    from hybrid_vio.config import load_config
    from hybrid_vio.devices import resolve_device
    from hybrid_vio.errors import HybridVioError
    from hybrid_vio.reporting import compare, format_compare_table, raise_for_divergence
    from hybrid_vio.synthetic.config import SyntheticDatasetConfig
    config_path = Path(args.dataset_config)
    resolve_device(args.device)  # a device that is not there: say so before building the test set
    if not Path(args.checkpoint).is_file():
        shipped = str(args.checkpoint) == str(user_checkpoint(DEMO_CHECKPOINT))
        raise HybridVioError("checkpoint not found" + (" (the package should ship it; reinstall, or pass "
                                                       "--checkpoint)" if shipped else ""), path=args.checkpoint)
    from hybrid_vio.io_utils import check_output_dir
    out = check_output_dir(args.out)
    quiet = args.json
    ensure_dataset(config_path, out / "data", progress=not (args.no_progress or quiet))
    names = [s.name for s in load_config(config_path, SyntheticDatasetConfig).sequences]
    report = compare(out / "data", names, args.checkpoint, out=out / "compare",
                     progress=not (args.no_progress or quiet), device=args.device)
    if args.json:
        print(json.dumps(report))
    else:
        print(format_compare_table(report))
        for path in report.get("plots", []):
            print(f"plot: {path}")
        print(f"trajectories and summaries: {out / 'compare'}")
    raise_for_divergence(report, out / "compare")
    return 0
