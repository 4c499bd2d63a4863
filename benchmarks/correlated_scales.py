"""The correlated fusion model at scales of your choosing, scored as `hybrid-vio fit-fusion` scores its candidates.

`fit-fusion`'s correlated candidates cross four translation scales (one for all three axes) with two rotation
scales. This asks a narrower question: does an offset state help at the scales the chosen inflated model has
(say txy10 tz100 r1000)? For each `--scale "TXY TZ R"` it builds the correlated model with the offset share and rho
fitted to the validation errors' autocorrelation over each `--lags` (as the fit does), and scores it, next to the
inflated model of the same scales, on the checkpoint's validation sequences (and, with --held-out-blocks, the
held-out blocks of its training trajectories): fused online t_rel + r_rel + step error, the 10 ms jitter replay
and the table `fit-fusion` prints. Validation data only; nothing is written.

Two knobs make the white part larger than the fit's: `--share-factor F` multiplies the fitted offset share (the
total variance stays: what leaves the offset goes to the white part), and `--offset-on t_z ...` keeps an offset on
the named pose 6-vector components only (the others white, as the inflated model has them).

    python benchmarks/correlated_scales.py --checkpoint CKPT --data DIR [--held-out-blocks] \
        [--scale "10 100 1000" ...] [--lags 50 100] [--share-factor 1 0.5 ...] [--offset-on t_z ...] [--jobs 2]
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))


COMPONENTS = ("t_x", "t_y", "t_z", "r_x", "r_y", "r_z")  # pose 6-vector order


def models_at(cached, scales, lags, share_factors=(1.0,), offset_on=COMPONENTS):
    """Per scale triple (txy, tz, r): the inflated model, then one correlated model per acf lag count and share
    factor, its fitted share times the factor on the components of `offset_on` and 0 on the others."""
    import numpy as np
    from hybrid_vio import fusion_fit as ff
    acf = ff.autocorrelation(ff.normalised_errors(cached), max(lags))
    dt = ff.frame_interval_s(cached)
    mask = np.array([c in offset_on for c in COMPONENTS], dtype=float)
    suffix = "" if len(set(offset_on)) == 6 else " on " + ",".join(c for c in COMPONENTS if c in offset_on)
    models = []
    for txy, tz, r in scales:
        models.append(ff.grid_model(txy, tz, r))
        for lag in lags:
            share, rho = ff.fit_offset_process(acf[:lag])
            for f in share_factors:
                model = ff.correlated_model(share * mask * f, rho, dt, txy, tz, r, lag)
                models.append(model.replace(label=model.label + ("" if f == 1 else f" x{f:g}") + suffix))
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


def _share_factor(text: str) -> float:
    """A factor in (0, 1] on the fitted offset share."""
    try:
        f = float(text)
    except ValueError:
        f = float("nan")
    if not 0 < f <= 1:
        raise argparse.ArgumentTypeError(f"a share factor lies in (0, 1], got {text!r}")
    return f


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
    parser.add_argument("--share-factor", type=_share_factor, nargs="+", default=[1.0])
    parser.add_argument("--offset-on", nargs="+", choices=COMPONENTS, default=list(COMPONENTS))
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
        models = models_at(cached, args.scale or [(10.0, 100.0, 1000.0)], args.lags, args.share_factor,
                           args.offset_on)
        rows = ff.ranked_scores(cached, models, progress=True, jobs=args.jobs)
    except HybridVioError as err:
        print(f"correlated_scales: {err}", file=sys.stderr)
        return 2
    print(ff.format_table(rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())
