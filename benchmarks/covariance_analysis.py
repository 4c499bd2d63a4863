"""Why are the network's covariances (mis)calibrated on a sequence? Per sequence and component of the relative pose.

For each sequence: the share of the network's relative-pose errors inside its 95% ellipse; per component [t, psi]
(camera frame: x right, y down, z forward; [tx ty tz rx ry rz] as in `hybrid_vio.conventions`) the mean squared
normalised error (1 when calibrated), RMS error against RMS predicted sigma, the correlation of |error| with sigma
(does the variance follow the error?), the lag-1 autocorrelation of the error (independent from frame to frame, as
the graph assumes?); and the forward-motion fit: error of t_z = a * (true t_z) + b, with the correlation and the
spread of the true forward motion. a near -1 means the network predicts about the same forward motion whatever the
speed, so its error grows with how much the speed varies in the sequence. And by turn rate (the true rotation about the camera's
vertical axis per frame, |ry|: below 0.005 rad, 0.005-0.02, above 0.02): the share inside the ellipse and the mean
squared normalised t_z error, since a covariance head can learn from its training trajectories that turns come
with easy forward motion (slow, in town) and be wrong where a road turns at speed. The scale that would put 95% of this
sequence's errors inside the ellipse is printed too (never fit it on test sequences: it is a diagnosis).

--leave-one-out (validation sequences only, e.g. 07 in six worlds) asks instead whether a variance scale carries
over to a sequence it was not fitted on: for each sequence, the share inside the 95% ellipse with the scale fitted
(`training.fit_variance_scale`) on all the others, next to the share with the checkpoint's own scale. With
--calibration-of TRAIN_CONFIG instead of --seqs it does so over the calibration sets that `train` with that config
fitted the scale on (its calibration sequences and the held-out blocks of each training trajectory; --data holds
them all), at the config's variance_scale_level unless --level says otherwise. --by-trajectory leaves each real
trajectory out with all its worlds and held-out blocks (07, 07_w1 ... or 'blocks of 02' together): its worlds share
its motion and its real IMU, and a scale fitted on five of them says little about a road it never saw.

--held-out-blocks TRAIN_CONFIG analyses, of the --seqs that are worlds of a trajectory the train config trains on,
only the blocks it held out of training (`calibration_holdout_share`): errors on motion the network never fitted.
With a copy of --data rendered with a simulated IMU (`hybrid-vio generate --kitti-motion ... --imu-dir EMPTY_DIR`)
it tells which errors come from the real IMU and which from the motion or the images.

Usage: python benchmarks/covariance_analysis.py --checkpoint CKPT --data DIR --seqs 00 01 02
       [--held-out-blocks TRAIN_CONFIG] [--json | --leave-one-out [--by-trajectory]
       [--level pooled | every_sequence]]
       python benchmarks/covariance_analysis.py --checkpoint CKPT --data DIR --calibration-of TRAIN_CONFIG
       --leave-one-out [--by-trajectory] [--level pooled | every_sequence]
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

if __name__ == "__main__":  # BLAS reads its thread count once, when numpy loads: set it from --threads first
    from hybrid_vio.threads import early_threads_from_argv
    early_threads_from_argv(sys.argv[1:])

import numpy as np  # noqa: E402

COMPONENTS = ("tx", "ty", "tz", "rx", "ry", "rz")  # hybrid_vio.conventions pose 6-vector order
TURN_BINS_RAD = (0.005, 0.02)  # |ry| per frame: straight, bend, turn


def _corr(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.corrcoef(a, b)[0, 1]) if len(a) > 2 and a.std() > 0 and b.std() > 0 else float("nan")


def _valid_errors(pose6: np.ndarray, var: np.ndarray, gt_pose6: np.ndarray):
    """Errors, variances and true poses (K, 6) of the pairs with a prediction; angle errors wrapped."""
    from hybrid_vio.uncertainty import pose6_difference
    err = pose6_difference(pose6, gt_pose6)
    ok = np.isfinite(err).all(axis=1) & np.isfinite(var).all(axis=1)
    return err[ok], var[ok], gt_pose6[ok]


def analyse(pose6: np.ndarray, var: np.ndarray, gt_pose6: np.ndarray) -> dict:
    """pose6, var, gt_pose6 (N-1, 6) [t, psi]; pairs without a prediction (NaN) are left out."""
    from scipy.stats import chi2
    e, v, truth = _valid_errors(pose6, var, gt_pose6)
    z2 = e ** 2 / v
    nees = z2.sum(axis=1)
    threshold = chi2.ppf(0.95, 6)
    a, b = np.polyfit(truth[:, 2], e[:, 2], 1)
    return {
        "pairs": len(e),
        "share_in_95_ellipse": float(np.mean(nees <= threshold)),
        "scale_for_95": float(np.quantile(nees, 0.95) / threshold),
        "mean_z2": z2.mean(axis=0).tolist(),
        "rms_error": np.sqrt((e ** 2).mean(axis=0)).tolist(),
        "rms_sigma": np.sqrt(v.mean(axis=0)).tolist(),
        "corr_abs_error_sigma": [_corr(np.abs(e[:, i]), np.sqrt(v[:, i])) for i in range(6)],
        "lag1_autocorr": [_corr(e[:-1, i], e[1:, i]) for i in range(6)],
        "forward_fit": {"slope": float(a), "offset_m": float(b), "corr": _corr(truth[:, 2], e[:, 2]),
                        "true_forward_std_m": float(truth[:, 2].std())},
        "by_turn": by_turn(nees <= threshold, z2[:, 2], np.abs(truth[:, 4])),
    }


def by_turn(inside: np.ndarray, z2_tz: np.ndarray, turn_rad: np.ndarray) -> list[dict]:
    """Per turn-rate bin (TURN_BINS_RAD of |ry| per frame): pairs, share inside the 95% ellipse, mean z^2 of t_z.
    inside, z2_tz, turn_rad (K,)."""
    edges = (0.0,) + TURN_BINS_RAD + (np.inf,)
    out = []
    for lo, hi in zip(edges[:-1], edges[1:]):
        m = (turn_rad >= lo) & (turn_rad < hi)
        out.append({"from_rad": lo, "to_rad": hi, "pairs": int(m.sum()),
                    "share_in_95_ellipse": float(inside[m].mean()) if m.any() else float("nan"),
                    "mean_z2_tz": float(z2_tz[m].mean()) if m.any() else float("nan")})
    return out


def leave_one_out(z2: dict, own_scale: np.ndarray, level: str = "pooled", group_of=None) -> dict:
    """{group: (share with the checkpoint's scale, share with the scale fitted on the other groups)}; z2:
    {name: (N, 6) e^2 / raw variance}; level: the train config's variance_scale_level; group_of(name) -> group
    (default: each sequence or set its own; `training.trajectory_of_set`: by trajectory)."""
    from hybrid_vio.training import group_sets, leave_one_set_out
    from hybrid_vio.uncertainty import share_in_95_ellipse
    left_out = leave_one_set_out(z2, level, group_of)
    return {group: (share_in_95_ellipse(np.concatenate([z2[name] for name in names]), own_scale), left_out[group])
            for group, names in group_sets(z2, group_of).items()}


def _normalised_errors(pose6: np.ndarray, var: np.ndarray, gt_pose6: np.ndarray) -> np.ndarray:
    e, v, _ = _valid_errors(pose6, var, gt_pose6)
    return e ** 2 / v


def _print_leave_one_out(result: dict, by_trajectory: bool = False) -> None:
    others = "trajectories (each left out with all its worlds and blocks)" if by_trajectory else "sequences"
    print(f"share inside the 95% ellipse: with the checkpoint's variance scale / with the scale fitted on the "
          f"other {others}")
    for name, (own, other) in result.items():
        print(f"  {name:12s} {100 * own:5.1f}% / {100 * other:5.1f}%")


def _calibration_sets_left_out(args) -> int:
    """--leave-one-out over the calibration sets of the train config --calibration-of."""
    from hybrid_vio.checkpoint import load_network
    from hybrid_vio.config import load_config
    from hybrid_vio.errors import HybridVioError
    from hybrid_vio.training import TrainConfig, config_calibration_sets, group_sets, normalised_errors
    try:
        net = load_network(args.checkpoint)
        level = args.level or load_config(Path(args.calibration_of), TrainConfig).variance_scale_level
        sets = config_calibration_sets(args.calibration_of, args.data, net.cfg)
        z2 = {name: normalised_errors(net.model, members) for name, members in sets}
    except HybridVioError as err:
        print(f"covariance_analysis: {err}", file=sys.stderr)
        return 2
    groups = len(group_sets(z2, _group_of(args)))
    if groups < 2:
        unit = "trajectories" if args.by_trajectory else "sets"
        print(f"covariance_analysis: {args.calibration_of}: {groups} calibration {unit} to leave out; "
              "--leave-one-out needs two or more", file=sys.stderr)
        return 2
    print(f"{len(z2)} calibration sets of {args.calibration_of}, level {level}")
    _print_leave_one_out(leave_one_out(z2, net.variance_scale, level, _group_of(args)), args.by_trajectory)
    return 0


def _group_of(args):
    from hybrid_vio.training import trajectory_of_set
    return trajectory_of_set if args.by_trajectory else None


def _held_out_blocks(config_path: str, loaded: list) -> list:
    """--held-out-blocks: each of the loaded [(Sequence, SequenceArrays)] that is a world of a training trajectory
    of the train config, cut to the blocks that its calibration_holdout_share kept out of training."""
    from hybrid_vio.config import load_config
    from hybrid_vio.errors import HybridVioError
    from hybrid_vio.synthetic.generate import trajectory_name
    from hybrid_vio.train_data import BlockHoldout
    from hybrid_vio.training import TrainConfig
    cfg = load_config(Path(config_path), TrainConfig)
    if cfg.calibration_holdout_share <= 0:
        raise HybridVioError("holds out no blocks (calibration_holdout_share is 0)", path=config_path)
    holdout = BlockHoldout(cfg.calibration_holdout_share, cfg.holdout_block_frames)
    trained = {trajectory_name(name) for name in cfg.train_seqs}
    out = []
    for seq, arrays in loaded:
        if trajectory_name(seq.name) in trained:
            arrays = holdout.blocks_only(arrays)
            if not arrays.pair_ok.any():
                raise HybridVioError(f"sequence {seq.name} has no held-out pair (shorter than its first held-out "
                                     "block)", path=config_path)
        out.append((seq, arrays))
    return out


def main(argv=None) -> int:
    from hybrid_vio.resources import user_checkpoint
    from hybrid_vio.threads import add_threads_argument, parse_args_setting_threads
    from hybrid_vio.training import VARIANCE_SCALE_LEVELS
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--checkpoint", required=True, type=user_checkpoint)
    parser.add_argument("--data", required=True, help="KITTI-layout folder")
    sets = parser.add_mutually_exclusive_group(required=True)
    sets.add_argument("--seqs", nargs="+")
    sets.add_argument("--calibration-of", metavar="TRAIN_CONFIG",
                      help="--leave-one-out over the calibration sets of this train config instead of --seqs")
    mode = parser.add_mutually_exclusive_group()
    mode.add_argument("--json", action="store_true", help="print one JSON object keyed by sequence")
    mode.add_argument("--leave-one-out", action="store_true",
                      help="the share in the ellipse of each sequence with a scale fitted on the others")
    parser.add_argument("--by-trajectory", action="store_true",
                        help="--leave-one-out: leave each trajectory out with all its worlds and blocks (07, 07_w1 "
                             "... and 'blocks of 07' together), so that no twin of its motion fits the scale")
    parser.add_argument("--held-out-blocks", metavar="TRAIN_CONFIG",
                        help="with --seqs: analyse only the held-out blocks (calibration_holdout_share) of those of "
                             "--seqs that are worlds of a trajectory this train config trains on, the others whole")
    parser.add_argument("--level", choices=VARIANCE_SCALE_LEVELS,
                        help="--leave-one-out: how the scale's level is fitted on the others (the train config's "
                             "variance_scale_level; default: --calibration-of's, else pooled)")
    add_threads_argument(parser)
    args = parse_args_setting_threads(parser, argv)
    from hybrid_vio.errors import HybridVioError
    if args.by_trajectory and not args.leave_one_out:
        parser.error("--by-trajectory needs --leave-one-out")
    if args.calibration_of:
        if not args.leave_one_out:
            parser.error("--calibration-of needs --leave-one-out")
        if args.held_out_blocks:
            parser.error("--held-out-blocks goes with --seqs (--calibration-of holds out its own blocks)")
        return _calibration_sets_left_out(args)
    from hybrid_vio.training import group_sets, load_sequences
    if args.leave_one_out and len(group_sets(args.seqs, _group_of(args))) < 2:
        parser.error(f"--leave-one-out needs at least two {'trajectories' if args.by_trajectory else 'sequences'}")
    from hybrid_vio.conventions import matrix_to_pose6
    from hybrid_vio.inference import predict_pairs
    from hybrid_vio.checkpoint import load_network
    try:
        net = load_network(args.checkpoint)
        out, z2 = {}, {}
        loaded = load_sequences(Path(args.data), args.seqs, net.cfg)
        if args.held_out_blocks:
            loaded = _held_out_blocks(args.held_out_blocks, loaded)
        for seq, arrays in loaded:
            if seq.gt is None:
                raise HybridVioError(f"sequence {seq.name} has no ground truth", path=args.data)
            pose6, raw_var, _ = predict_pairs(net.model, arrays)
            gt_pose6 = matrix_to_pose6(seq.gt.relative())
            out[seq.name] = analyse(pose6, raw_var * net.variance_scale, gt_pose6)
            z2[seq.name] = _normalised_errors(pose6, raw_var, gt_pose6)
    except HybridVioError as err:
        print(f"covariance_analysis: {err}", file=sys.stderr)
        return 2
    if args.leave_one_out:
        _print_leave_one_out(leave_one_out(z2, net.variance_scale, args.level or "pooled", _group_of(args)),
                             args.by_trajectory)
        return 0
    if args.json:
        print(json.dumps(out))
        return 0
    for name, r in out.items():
        f = r["forward_fit"]
        print(f"sequence {name}: {r['pairs']} pairs, {100 * r['share_in_95_ellipse']:.1f}% inside the 95% ellipse "
              f"(scale for 95%: {r['scale_for_95']:.2f}); forward error = {f['slope']:+.2f} * true "
              f"{f['offset_m']:+.2f} m (corr {f['corr']:+.2f}, true forward std {f['true_forward_std_m']:.2f} m)")
        print(f"  {'':22s}" + "".join(f" {c:>10s}" for c in COMPONENTS))
        for key, label in (("mean_z2", "mean (e/sigma)^2"), ("rms_error", "rms error"), ("rms_sigma", "rms sigma"),
                           ("corr_abs_error_sigma", "corr(|e|, sigma)"), ("lag1_autocorr", "lag-1 autocorr")):
            print(f"  {label:22s}" + "".join(f" {x:10.4g}" for x in r[key]))
        print("  by turn rate |ry| per frame: " + "; ".join(
            f"{b['from_rad']:g}-{b['to_rad']:g} rad: {b['pairs']} pairs, {100 * b['share_in_95_ellipse']:.1f}% "
            f"inside, t_z mean z^2 {b['mean_z2_tz']:.2f}" for b in r["by_turn"]))
    return 0


if __name__ == "__main__":
    from hybrid_vio.cli import exit_code
    sys.exit(exit_code("covariance_analysis.py", main))
