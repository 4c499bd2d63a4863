"""The correlated fusion model at scales of your choosing, scored as `hybrid-vio fit-fusion` scores its candidates.

`fit-fusion`'s correlated candidates cross four translation scales (one for all three axes) with two rotation
scales. This asks a narrower question: does an offset state help at the scales the chosen inflated model has
(say txy10 tz100 r1000)? For each `--scale "TXY TZ R"` it builds the correlated model with the offset share and rho
fitted to the validation errors' autocorrelation over each `--lags` (as the fit does), and scores it, next to the
inflated model of the same scales, on the checkpoint's validation sequences (and, with --held-out-blocks, the
held-out blocks of its training trajectories): fused online t_rel + r_rel + step error, the 10 ms jitter replay
and the table `fit-fusion` prints. Validation data only; nothing is written.

    python benchmarks/correlated_scales.py --checkpoint CKPT --data DIR [--held-out-blocks] \
        [--scale "10 100 1000" ...] [--lags 50 100] [--jobs 2]
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))


def models_at(cached, scales, lags):
    """Per scale triple (txy, tz, r): the inflated model, then one correlated model per acf lag count."""
    from hybrid_vio import fusion_fit as ff
    acf = ff.autocorrelation(ff.normalised_errors(cached), max(lags))
    dt = ff.frame_interval_s(cached)
    models = []
    for txy, tz, r in scales:
        models.append(ff.grid_model(txy, tz, r))
        for lag in lags:
            share, rho = ff.fit_offset_process(acf[:lag])
            models.append(ff.correlated_model(share, rho, dt, txy, tz, r, lag))
    return models


def _scale(text: str) -> tuple[float, float, float]:
    """'TXY TZ R': three variance scales in (0, 1e8], as FusionNoiseModel takes them."""
    import math
    try:
        values = tuple(float(p) for p in text.split())
    except ValueError:
        values = ()
    if len(values) != 3 or not all(math.isfinite(v) and 0 < v <= 1e8 for v in values):
        raise argparse.ArgumentTypeError(f"a scale is three numbers in (0, 1e8], 'TXY TZ R', got {text!r}")
    return values


def _lag(text: str) -> int:
    """An acf lag count: the offset process is fitted over lags 1..N, which needs two of them."""
    from hybrid_vio.cli import positive_int
    lag = positive_int(text)
    if lag < 2:
        raise argparse.ArgumentTypeError(f"a lag count must be at least 2, got {lag}")
    return lag


def main(argv=None) -> int:
    from hybrid_vio.resources import user_checkpoint
    from hybrid_vio.threads import add_threads_argument, parse_args_setting_threads
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--checkpoint", required=True, type=user_checkpoint)
    parser.add_argument("--data", required=True, help="the folder of the checkpoint's validation sequences")
    parser.add_argument("--held-out-blocks", action="store_true")
    parser.add_argument("--scale", action="append", type=_scale, metavar="'TXY TZ R'")
    parser.add_argument("--lags", type=_lag, nargs="+", default=[50, 100])
    parser.add_argument("--jobs", type=int, default=2)
    add_threads_argument(parser)
    args = parse_args_setting_threads(parser, argv)
    from hybrid_vio import fusion_fit as ff
    from hybrid_vio.checkpoint import load_checkpoint, load_network
    from hybrid_vio.errors import HybridVioError
    try:
        ckpt = load_checkpoint(args.checkpoint)
        record = ckpt.get("validation")
        if not record:
            raise HybridVioError("the checkpoint records no validation sequences", path=args.checkpoint)
        seqs = list(record["sequences"])
        ff.check_validation(record, Path(args.data), seqs)
        net = load_network(args.checkpoint, expect_fusion_noise=False)
        cached = ff.cache_network_outputs(net, Path(args.data), seqs, progress=True)
        if args.held_out_blocks:
            cached += ff.cache_held_out_blocks(net, ff.held_out_blocks(ckpt.get("calibration_holdout")), progress=True)
        models = models_at(cached, args.scale or [(10.0, 100.0, 1000.0)], args.lags)
        rows = ff.ranked_scores(cached, models, progress=True, jobs=args.jobs)
    except HybridVioError as err:
        print(f"correlated_scales: {err}", file=sys.stderr)
        return 2
    print(ff.format_table(rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())
