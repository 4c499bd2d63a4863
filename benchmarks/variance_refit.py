"""Would a refit of the network's variances on features seen at inference carry over to a trajectory it never saw?

The shipped variance scale is one factor per component; the trajectories need very different ones (`python
benchmarks/covariance_analysis.py ... --calibration-of TRAIN_CONFIG --leave-one-out --by-trajectory`). A refit
var' = var * exp(w_k . phi) per component k, with features phi of each pair that the network has at inference,
could follow those differences if the features tell the hard stretches from the easy ones. Fitted here on the
calibration sets of a train config (its calibration sequences and held-out blocks, never the test sequences) by the
Gaussian negative log-likelihood of the errors, then lifted by the config's variance_scale_level rule, each real
trajectory left out in turn (all its worlds and blocks together). Feature sets:

- scale: none (w_k is the log of a per-component scale: the shipped rule, as a baseline);
- imu: per IMU channel (accel xyz, gyro xyz) of the pair's samples, log standard deviation and log mean absolute
  second difference (vibration: a rough road shakes the IMU);
- hidden: the first 16 principal components (whitened, fitted on the other trajectories too) of the pose
  regressor's hidden layer, the network's own summary of the pair and its window.

The output is a table: for each feature set, each trajectory's share inside the 95% ellipse with the refit fitted on
the others, and how many land in 93-97%. A diagnosis; nothing here changes a checkpoint.

Usage: python benchmarks/variance_refit.py --checkpoint CKPT --data DIR --calibration-of TRAIN_CONFIG
       [--level pooled | every_sequence]
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

if __name__ == "__main__":  # BLAS reads its thread count once, when numpy loads: set it from --threads first
    from hybrid_vio.threads import early_threads_from_argv
    early_threads_from_argv(sys.argv[1:])

import numpy as np  # noqa: E402

FEATURE_SETS = ("scale", "imu", "hidden")
HIDDEN_COMPONENTS = 16
RIDGE = 1e-2  # per pair, on the standardised features; 1e-3 ... 1e-1 moved the shares by under a point


def imu_features(imu: np.ndarray) -> np.ndarray:
    """(K, 12) log std and log mean |second difference| per channel of the pairs' IMU samples imu (K, n_imu, 6)."""
    std = imu.std(axis=1) + 1e-4
    rough = np.abs(np.diff(imu, 2, axis=1)).mean(axis=1) + 1e-5
    return np.log(np.hstack([std, rough]))


def fit_log_linear(z2: np.ndarray, phi: np.ndarray, ridge: float = RIDGE, iterations: int = 60):
    """The multiplier exp(w0_k + w_k . x) of each component's variance that minimises the Gaussian NLL of
    squared normalised errors z2 (N, 6) (e^2 / var) with features phi (N, F), x = phi standardised. Returns
    predict(phi) -> (N, 6) multipliers. Newton's method with step halving on the convex NLL
    sum(x.w + z2 exp(-x.w)); ridge * N on the feature weights (not the offset)."""
    mean, std = phi.mean(axis=0), phi.std(axis=0) + 1e-12
    design = lambda p: np.hstack([np.ones((len(p), 1)), (p - mean) / std])  # noqa: E731
    x = design(phi)
    penalty = ridge * len(x) * np.diag([0.0] + [1.0] * phi.shape[1])
    weights = np.stack([_newton(x, z2[:, k], penalty, iterations) for k in range(z2.shape[1])], axis=1)
    return lambda p: np.exp(design(p) @ weights)


def _newton(x: np.ndarray, z2: np.ndarray, penalty: np.ndarray, iterations: int) -> np.ndarray:
    exponent = lambda w: np.exp(np.clip(-x @ w, -50.0, 50.0))  # noqa: E731  (no overflow far from the optimum)
    objective = lambda w: float(np.sum(x @ w + z2 * exponent(w)) + 0.5 * w @ penalty @ w)  # noqa: E731
    w = np.zeros(x.shape[1])
    w[0] = np.log(z2.mean())
    for _ in range(iterations):
        q = z2 * exponent(w)
        step = np.linalg.solve((x * q[:, None]).T @ x + penalty, x.T @ (1.0 - q) + penalty @ w)
        before, t = objective(w), 1.0
        while objective(w - t * step) > before and t > 1e-6:
            t /= 2
        w = w - t * step
        if np.abs(t * step).max() < 1e-9:
            break
    return w


def refit_left_out(sets: dict, level: str, reduce=None) -> dict:
    """{trajectory: share of its errors inside the 95% ellipse with the refit fitted on the other trajectories};
    sets: {name: (z2 (N, 6), phi (N, F))}; the level rule of `training.scale_from_normalised_errors` on the refit
    errors. reduce(phi of the others) -> a map of phi (e.g. `whitening`), fitted on the others too."""
    from hybrid_vio.training import group_sets, scale_from_normalised_errors, trajectory_of_set
    from hybrid_vio.uncertainty import share_in_95_ellipse
    out = {}
    for trajectory, names in group_sets(sets, trajectory_of_set).items():
        others = [v for name, v in sets.items() if name not in names]
        mine = [sets[name] for name in names]
        train_phi = np.concatenate([p for _, p in others])
        features = reduce(train_phi) if reduce else (lambda p: p)
        predict = fit_log_linear(np.concatenate([z for z, _ in others]), features(train_phi))
        level_scale = scale_from_normalised_errors([z / predict(features(p)) for z, p in others], level)
        z, p = (np.concatenate(parts) for parts in zip(*mine))
        out[trajectory] = share_in_95_ellipse(z / predict(features(p)), level_scale)
    return out


def whitening(hidden: np.ndarray, components: int = HIDDEN_COMPONENTS):
    """A map of hidden (N, H) onto its first `components` principal components, each of unit variance; components
    with (numerically) no variance, such as those of ReLUs that never fire, are left out."""
    mean = hidden.mean(axis=0)
    _, s, vt = np.linalg.svd(hidden - mean, full_matrices=False)
    keep = np.flatnonzero(s[:components] > 1e-9 * s[0])
    basis = vt[keep].T / (s[keep] / np.sqrt(len(hidden)))
    return lambda h: (h - mean) @ basis


def _pairs(model, members: list, hidden: list) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """z2 (K, 6), IMU features (K, 12), hidden-layer outputs (K, H) of the usable pairs of members."""
    from hybrid_vio.inference import predict_pairs
    from hybrid_vio.uncertainty import pose6_errors
    z2, imu, hid = [], [], []
    for seq, arrays in members:
        hidden.clear()
        pose6, var, pushed = predict_pairs(model, arrays)
        h = np.full((len(pose6), model.pose_regressor.fc1.out_features), np.nan)
        if hidden:
            h[pushed] = np.stack(hidden)  # the regressor ran once per pushed pair, in order
        err = pose6_errors(pose6, seq.gt)
        ok = np.isfinite(err).all(axis=1)
        z2.append(err[ok] ** 2 / var[ok])
        imu.append(imu_features(arrays.imu[ok].astype(float)))
        hid.append(h[ok])
    return np.concatenate(z2), np.concatenate(imu), np.concatenate(hid)


def main(argv=None) -> int:
    from hybrid_vio.resources import user_checkpoint
    from hybrid_vio.threads import add_threads_argument, parse_args_setting_threads
    from hybrid_vio.training import VARIANCE_SCALE_LEVELS
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--checkpoint", required=True, type=user_checkpoint)
    parser.add_argument("--data", required=True, help="KITTI-layout folder with the config's calibration sets")
    parser.add_argument("--calibration-of", required=True, metavar="TRAIN_CONFIG")
    parser.add_argument("--level", choices=VARIANCE_SCALE_LEVELS,
                        help="the level rule on the refit errors (default: the train config's variance_scale_level)")
    add_threads_argument(parser)
    args = parse_args_setting_threads(parser, argv)
    from hybrid_vio.errors import HybridVioError
    from hybrid_vio.checkpoint import load_network
    from hybrid_vio.config import load_config
    from hybrid_vio.training import TrainConfig, config_calibration_sets, group_sets, trajectory_of_set
    try:
        net = load_network(args.checkpoint)
        level = args.level or load_config(Path(args.calibration_of), TrainConfig).variance_scale_level
        sets = config_calibration_sets(args.calibration_of, args.data, net.cfg)
    except HybridVioError as err:
        print(f"variance_refit: {err}", file=sys.stderr)
        return 2
    if len(group_sets([name for name, _ in sets], trajectory_of_set)) < 2:
        print(f"variance_refit: {args.calibration_of}: fewer than two calibration trajectories", file=sys.stderr)
        return 2
    hidden: list = []
    import torch
    net.model.pose_regressor.fc1.register_forward_hook(
        lambda module, inputs, output: hidden.append(torch.relu(output).double().cpu().numpy()))
    pairs = {name: _pairs(net.model, members, hidden) for name, members in sets}
    columns = {"scale": lambda z, imu, h: np.zeros((len(z), 0)), "imu": lambda z, imu, h: imu,
               "hidden": lambda z, imu, h: h}
    print(f"{len(sets)} calibration sets of {args.calibration_of}, level {level}; share inside the 95% ellipse of "
          "each trajectory with the refit fitted on the others")
    for feature_set in FEATURE_SETS:
        chosen = {name: (v[0], columns[feature_set](*v)) for name, v in pairs.items()}
        shares = refit_left_out(chosen, level, whitening if feature_set == "hidden" else None)
        in_band = sum(0.93 <= s <= 0.97 for s in shares.values())
        print(f"  {feature_set:7s} " + "  ".join(f"{t} {100 * s:5.1f}%" for t, s in shares.items()) +
              f"   in 93-97%: {in_band} of {len(shares)}")
    return 0


if __name__ == "__main__":
    from hybrid_vio.cli import exit_code
    sys.exit(exit_code("variance_refit.py", main))
