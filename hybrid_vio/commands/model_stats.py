"""`hybrid-vio model-stats --config FILE [--json] [--seq-len S] [--meta]`: the network's efficiency table.

Parameters and MACs per block (visual encoder, inertial encoder, fusion, pose regressor), per frame pair and per
window of the configured sequence length, and the totals without the visual encoder, as the paper counts them
(`network/stats.py` says how MACs are counted). JSON keys: `params_excl_visual`, `macs_excl_visual` (per window),
`macs_excl_visual_per_pair`, `params_total`, `macs_total`, `seq_len`, `blocks.<block>.{params, macs_per_window,
macs_per_pair, lstm_macs_closed_form}`.
"""
from __future__ import annotations

import json

from hybrid_vio.resources import user_config


def register(subparsers) -> None:
    parser = subparsers.add_parser("model-stats", help="parameters and MACs per network block",
                                   description=__doc__.split("\n\n")[1])
    parser.add_argument("--config", required=True, type=user_config, help="model config YAML (configs/model/*.yaml)")
    parser.add_argument("--json", action="store_true", help="print JSON instead of a table")
    parser.add_argument("--seq-len", type=int, default=None,
                        help="frame pairs per window (default: the config's seq_len)")
    parser.add_argument("--meta", action="store_true",
                        help="count on torch's meta device (shapes only; fast at paper scale)")
    parser.set_defaults(func=run)


def run(args) -> int:
    from hybrid_vio.config import load_config
    from hybrid_vio.errors import HybridVioError
    from network.config import ModelConfig
    from network.stats import format_table, model_stats

    cfg = load_config(args.config, ModelConfig)
    if args.seq_len is not None and args.seq_len < 1:
        raise HybridVioError(f"--seq-len must be >= 1, got {args.seq_len}")
    stats = model_stats(cfg, seq_len=args.seq_len, device="meta" if args.meta else "cpu")
    print(json.dumps(stats, indent=2) if args.json else format_table(stats))
    return 0
