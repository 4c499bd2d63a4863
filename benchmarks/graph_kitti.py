"""Benchmark of the sliding-window backend (graph/) on a real KITTI sequence with its real IMU.

The relative-pose measurements stand in for the network: made from the ground truth with seeded noise of known
covariance, xi ~ N(0, diag(sr^2 I3, st^2 I3)) in T_meas = T_true * Exp(xi) (gtsam order [rot, trans], camera 0
frame), default sr = 0.002 rad, st = 0.03 m per frame. The estimator is told the covariance times --cov-scale
(0.25: stated 4 times too small; 4: 4 times too large). --outliers p replaces that fraction of measurements by
T_true * Exp(xi_out) with a rotation of 0.05-0.3 rad and a translation of 0.5-2 m about / along random axes.

Navigation frame: the ground-truth world (camera 0 at frame 0) with gravity estimated from ground-truth
accelerations and the measured specific force over the whole sequence (the loader's `estimate_gravity_world`);
the first state is the true first pose (body = IMU frame, T_world_body = T_world_cam0 T_cam_imu) and the velocity
from a second-order difference of the true positions. The IMU samples are fed up to the first sample at or after
each frame time (as a real front end waits for them). The loader's IMU-invalid intervals (gaps, and rows the data
set filled by linear interpolation from 10 Hz: holes in 00, 02, 05, 06) are passed as `imu_valid=False`, and the
graph's gap threshold follows the loader's rule (`pipeline.with_imu_gap_rule`), exactly as in `hybrid-vio run`.

The fused estimates come from `hybrid_vio.OnlineVio` (a known start; each measurement given with `push_frame` as a
`graph.estimator.RelativePose`), the streaming core that `run` uses.

Estimates reported (KITTI devkit t_rel %, r_rel deg/100 m, camera 0 poses):
    imu_only        dead reckoning from the true first state, bias 0, same preintegration as the estimator
    vo_only         the measurements composed from the true first pose
    fused           the estimator's online estimate of each frame, as returned when the frame was added
    fused_smoothed  the estimate of each frame as it left the 3 s window
Latency: wall time of each graph update (`add_frame`: preintegration, gate, iSAM2 update, marginals), ms, with its
split: gtsam_update (the smoother's own `update`, the floor), online_marginals (the new state's estimate and
covariance), smoothed_marginals (the leaving state's smoothed estimate, and its covariance if the graph config
asks for one); and the same figures in thread CPU time (less disturbed by other processes on a shared machine).
Creep: median of the last 500 updates / median of the first 500.

Usage: python benchmarks/graph_kitti.py --data ../shared/data/kitti --seq 08 [--imu-dir DIR] [--json]
       [--cov-scale 0.25|4] [--outliers 0.05] [--calib TIMING.yaml] [--frames N]
       [--seed S] [--seeds K]   (K > 1: t_rel / r_rel averaged over the noise seeds S .. S+K-1, per seed listed)
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from hybrid_vio import resources  # noqa: E402

DEFAULT_CONFIG = resources.config_path("graph/kitti.yaml")


def _pose_exp(xi: np.ndarray) -> np.ndarray:
    import gtsam
    return gtsam.Pose3.Expmap(np.asarray(xi, dtype=float)).matrix()


def make_measurements(gt_poses: np.ndarray, sigma_rot_rad: float, sigma_trans_m: float, outlier_fraction: float,
                      seed: int, noise_free: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """Noisy relative poses T_c(k-1)_c(k) (N-1, 4, 4) from ground-truth T_world_cam (N, 4, 4), and the outlier
    mask (N-1,) bool. Seeded; noise as in the module docstring (none if noise_free, outliers still injected)."""
    rng = np.random.default_rng(seed)
    n = len(gt_poses) - 1
    true_rel = np.linalg.inv(gt_poses[:-1]) @ gt_poses[1:]
    xi = np.concatenate([rng.normal(0, sigma_rot_rad, (n, 3)), rng.normal(0, sigma_trans_m, (n, 3))], axis=1)
    if noise_free:
        xi[:] = 0.0
    outlier = rng.random(n) < outlier_fraction
    for k in np.flatnonzero(outlier):
        axis_r = rng.normal(size=3)
        axis_t = rng.normal(size=3)
        xi[k, :3] = axis_r / np.linalg.norm(axis_r) * rng.uniform(0.05, 0.3)
        xi[k, 3:] = axis_t / np.linalg.norm(axis_t) * rng.uniform(0.5, 2.0)
    meas = np.stack([true_rel[k] @ _pose_exp(xi[k]) for k in range(n)])
    return meas, outlier


def initial_velocity(t_s: np.ndarray, positions: np.ndarray) -> np.ndarray:
    """Velocity (3,) at t_s[0] from the first three positions (second-order one-sided difference)."""
    h1, h2 = t_s[1] - t_s[0], t_s[2] - t_s[0]
    # derivative at 0 of the parabola through (0, p0), (h1, p1), (h2, p2)
    c0 = -(h1 + h2) / (h1 * h2)
    c1 = h2 / (h1 * (h2 - h1))
    c2 = -h1 / (h2 * (h2 - h1))
    return c0 * positions[0] + c1 * positions[1] + c2 * positions[2]


def run_kitti(data: str | Path, seq: str, *, imu_dir=None, calib: str | Path | None = None, frames: int | None = None,
              sigma_rot_rad: float = 0.002, sigma_trans_m: float = 0.03, cov_scale: float = 1.0,
              outliers: float = 0.0, seed: int = 0, config_path: str | Path = DEFAULT_CONFIG,
              config=None, noise_free: bool = False, progress: bool = False) -> dict:
    """Run all four estimates on one sequence; returns the result dict (see `main`) plus trajectories under
    '_traj' (camera-0 Trajectory objects: gt, imu_only, vo_only, fused, fused_smoothed) and '_estimator'.
    config: an EstimatorConfig to use instead of the file config_path. noise_free: exact measurements, still stated
    with the covariance of sigma_rot_rad, sigma_trans_m (times cov_scale)."""
    from graph.estimator import RelativePose
    from graph.imu import ImuBuffer, dead_reckon
    from hybrid_vio.conventions import se3_inverse
    from hybrid_vio.datasets.kitti import default_imu_timing_file, load_imu_timing, load_kitti_odometry
    from hybrid_vio.errors import HybridVioError
    from hybrid_vio.metrics import kitti_relative_errors
    from hybrid_vio.online import KnownStart, OnlineVio
    from hybrid_vio.pipeline import load_graph_config, with_imu_gap_rule
    from hybrid_vio.trajectory import Trajectory

    if config is None:
        config = load_graph_config(Path(config_path))
    timing = load_imu_timing(calib if calib is not None else default_imu_timing_file())
    sequence = load_kitti_odometry(data, seq, imu_dir=imu_dir, imu_timing=timing, with_images=False)
    config = with_imu_gap_rule(config, sequence)
    if sequence.imu is None or sequence.gt is None:
        raise HybridVioError(f"sequence {seq} needs ground truth and IMU", path=data)
    n = len(sequence) if frames is None else min(int(frames), len(sequence))
    if n < 3:
        raise HybridVioError(f"need at least 3 frames, got {n}")
    t = sequence.cam_t_s[:n]
    gt_cam = sequence.gt.poses[:n]
    T_cam_imu = sequence.calib.T_cam_imu
    T_body_cam = se3_inverse(T_cam_imu)
    gt_body = gt_cam @ T_cam_imu
    g = np.asarray(sequence.gravity_world_m_s2, dtype=float)
    v0 = initial_velocity(t, gt_body[:, :3, 3])
    imu = sequence.imu

    imu_valid = sequence.imu_interval_valid[:n - 1]  # gaps and upsampled stretches, marked by the loader
    upsampled = sequence.imu_interval_upsampled[:n - 1]

    meas, outlier = make_measurements(gt_cam, sigma_rot_rad, sigma_trans_m, outliers, seed, noise_free)
    stated_cov = np.diag([sigma_rot_rad ** 2] * 3 + [sigma_trans_m ** 2] * 3) * cov_scale

    # IMU-only: dead reckoning with the same preintegration
    buffer = ImuBuffer()
    buffer.add(imu.t_s, imu.accel_m_s2, imu.gyro_rad_s)
    imu_body, _ = dead_reckon(config.imu, g, buffer, t, gt_body[0], v0, gap_s=config.imu_gap_s)

    # measurements only
    vo_cam = np.empty_like(gt_cam)
    vo_cam[0] = gt_cam[0]
    for k in range(1, n):
        vo_cam[k] = vo_cam[k - 1] @ meas[k - 1]

    cpu_s = []
    vio = OnlineVio(None, T_cam_imu=T_cam_imu, graph_config=config, init=KnownStart(gt_body[0], v0, g, t_s=t[0]),
                    mode="fused", history=True, smoothed=True)
    fed = int(np.searchsorted(imu.t_s, t[0], side="left")) + 1  # samples up to the first one at/after t[0]
    vio.push_imu(imu.t_s[:fed], imu.accel_m_s2[:fed], imu.gyro_rad_s[:fed])
    vio.push_frame(t[0])
    from hybrid_vio.progress import progress_iter
    iterator = progress_iter(range(1, n), desc=f"KITTI {seq}", unit="frame", enabled=progress)
    for k in iterator:
        upto = min(int(np.searchsorted(imu.t_s, t[k], side="left")) + 1, len(imu.t_s))
        if upto > fed:
            vio.push_imu(imu.t_s[fed:upto], imu.accel_m_s2[fed:upto], imu.gyro_rad_s[fed:upto])
            fed = upto
        cpu = time.thread_time()
        vio.push_frame(t[k], RelativePose(t[k - 1], meas[k - 1], stated_cov), imu_valid=bool(imu_valid[k - 1]))
        cpu_s.append(time.thread_time() - cpu)
    vio.finalize()
    est = vio.estimator
    smoothed = est.smoothed()

    fused_body = np.stack([e.T_world_body for e in est.online])
    smooth_body = np.stack([e.T_world_body for e in smoothed])
    traj = {"gt": Trajectory(t, gt_cam), "imu_only": Trajectory(t, imu_body @ T_body_cam[None]),
            "vo_only": Trajectory(t, vo_cam), "fused": Trajectory(t, fused_body @ T_body_cam[None]),
            "fused_smoothed": Trajectory(t, smooth_body @ T_body_cam[None])}
    result = {"sequence": seq, "frames": n, "imu_timing": timing.source,
              "noise": {"sigma_rot_rad": sigma_rot_rad, "sigma_trans_m": sigma_trans_m, "cov_scale": cov_scale,
                        "outlier_fraction": outliers, "seed": seed,
                        "noise_free": noise_free}}
    per_length = {}
    for name in ("imu_only", "vo_only", "fused", "fused_smoothed"):
        err = kitti_relative_errors(traj["gt"], traj[name])
        result[name] = {"t_rel_pct": err.t_rel_pct, "r_rel_deg_per_100m": err.r_rel_deg_per_100m,
                        "segments": err.segments}
        per_length[name] = err.per_length()
    result["_per_length"] = per_length
    lat_ms = 1e3 * np.asarray(est.stats.latency_s)
    split = {name: _percentiles(1e3 * np.asarray(v)) for name, v in est.stats.split_s.items()}
    result["latency_split_ms"] = split
    result["cpu_ms"] = _percentiles(1e3 * np.asarray(cpu_s))
    rejected = np.zeros(n - 1, bool)  # measurement k-1 ends at frame k
    for (_, j, _, accepted) in est.stats.gate_log:
        rejected[j - 1] = not accepted
    result.update({
        "latency_ms_median": float(np.median(lat_ms)), "latency_ms_p99": float(np.percentile(lat_ms, 99)),
        "latency_ms_max": float(np.max(lat_ms)), "updates": int(len(lat_ms)),
        "creep_ratio": (float(np.median(lat_ms[-500:]) / np.median(lat_ms[:500])) if len(lat_ms) >= 1000
                        else None),
        "gated": est.stats.gated, "gate_forced": est.stats.gate_forced,
        "gate_max_consecutive": config.gate_max_consecutive, "accepted": est.stats.accepted,
        "outliers_injected": int(outlier.sum()),
        "outliers_gated": int(np.sum(rejected & outlier)), "inliers_gated": int(np.sum(rejected & ~outlier)),
        "rebuilds": est.stats.rebuilds, "imu_gap_intervals": est.stats.imu_gap_intervals,
        "imu_upsampled_intervals": int(upsampled.sum()),
        "final_position_error_m": float(np.linalg.norm(traj["fused"].positions[-1] - traj["gt"].positions[-1])),
    })
    result["_traj"] = traj
    result["_estimator"] = est
    return result


ESTIMATES = ("imu_only", "vo_only", "fused", "fused_smoothed")


def _percentiles(values_ms: np.ndarray) -> dict:
    if not len(values_ms):
        return {"median": None, "p99": None}
    return {"median": float(np.median(values_ms)), "p99": float(np.percentile(values_ms, 99))}


def run_kitti_seeds(data: str | Path, seq: str, seeds, **kwargs) -> dict:
    """`run_kitti` once per measurement-noise seed; each estimate's t_rel / r_rel is the mean over the seeds (the
    noise is one draw per seed: on a short sequence one draw decides a lot, see README), with the per-seed values
    under "per_seed". Latency and gate counts are those of the first seed's run."""
    runs = [run_kitti(data, seq, seed=int(s), **kwargs) for s in seeds]
    out = {k: v for k, v in runs[0].items() if not k.startswith("_")}
    out["seeds"] = [int(s) for s in seeds]
    out["per_seed"] = {name: [{m: r[name][m] for m in ("t_rel_pct", "r_rel_deg_per_100m")} for r in runs]
                       for name in ESTIMATES}
    for name in ESTIMATES:
        out[name] = {m: float(np.mean([r[name][m] for r in runs])) for m in ("t_rel_pct", "r_rel_deg_per_100m")}
        out[name]["segments"] = runs[0][name]["segments"]
    out["gated"] = [r["gated"] for r in runs]
    return out


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--data", required=True, help="KITTI folder holding poses/ and imu/")
    parser.add_argument("--seq", required=True, help="sequence, e.g. 08")
    parser.add_argument("--imu-dir", default=None, help="folder of NN.mat (default DATA/imu)")
    parser.add_argument("--calib", default=None, help="IMU timing calibration YAML (default: the shipped "
                        "configs/calibration/kitti_imu.yaml)")
    parser.add_argument("--config", default=str(DEFAULT_CONFIG), help="estimator config YAML")
    parser.add_argument("--cov-scale", type=float, default=1.0, help="stated / true measurement covariance")
    parser.add_argument("--outliers", type=float, default=0.0, help="fraction of measurements made outliers")
    parser.add_argument("--sigma-rot", type=float, default=0.002, help="measurement noise, rad per frame")
    parser.add_argument("--sigma-trans", type=float, default=0.03, help="measurement noise, m per frame")
    parser.add_argument("--frames", type=int, default=None, help="use only the first N frames")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--seeds", type=int, default=1, help="average over this many noise seeds, from --seed on")
    parser.add_argument("--noise-free", action="store_true", help="exact measurements (stated covariance as set)")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.add_argument("--plot", default=None, help="write a figure (top view, error per segment length) here")
    args = parser.parse_args(argv)
    from hybrid_vio.errors import HybridVioError
    if not 0.0 <= args.outliers < 1.0 or args.cov_scale <= 0 or args.seeds < 1:
        print("graph_kitti: --outliers must be in [0, 1), --cov-scale > 0 and --seeds >= 1", file=sys.stderr)
        return 2
    kwargs = dict(imu_dir=args.imu_dir, calib=args.calib, frames=args.frames, sigma_rot_rad=args.sigma_rot,
                  sigma_trans_m=args.sigma_trans, cov_scale=args.cov_scale, outliers=args.outliers,
                  config_path=args.config, noise_free=args.noise_free)
    try:
        if args.seeds > 1:
            return _print_seeds(run_kitti_seeds(args.data, args.seq, range(args.seed, args.seed + args.seeds),
                                                **kwargs), args.json)
        res = run_kitti(args.data, args.seq, seed=args.seed, progress=not args.json, **kwargs)
    except HybridVioError as err:
        print(f"graph_kitti: {err}", file=sys.stderr)
        return 2
    out = {k: v for k, v in res.items() if not k.startswith("_")}
    if args.plot:
        from hybrid_vio.plots import evaluation_figure
        traj = res["_traj"]
        # IMU-only dead reckoning leaves the map on long sequences: shown in the error curves, not the top view
        evaluation_figure(args.plot, traj["gt"], {k: traj[k] for k in ("vo_only", "fused", "fused_smoothed")},
                          res["_per_length"], vertical_axis=1,
                          title=f"KITTI {args.seq}: graph backend, real IMU, GT-derived measurements")
    if args.json:
        print(json.dumps(out))
        return 0
    print(f"KITTI {out['sequence']}: {out['frames']} frames, IMU timing: {out['imu_timing']}")
    print(f"{'estimate':16s} {'t_rel %':>8s} {'r_rel deg/100m':>15s}")
    for name in ("imu_only", "vo_only", "fused", "fused_smoothed"):
        print(f"{name:16s} {out[name]['t_rel_pct']:8.3f} {out[name]['r_rel_deg_per_100m']:15.3f}")
    print(f"gated {out['gated']} of {out['gated'] + out['accepted']} (outliers injected {out['outliers_injected']}, "
          f"gated {out['outliers_gated']}; inliers gated {out['inliers_gated']}; accepted after "
          f"{out['gate_max_consecutive']} rejections in a row {out['gate_forced']}); rebuilds {out['rebuilds']}; "
          f"IMU-gap intervals {out['imu_gap_intervals']} (of them upsampled by the data set "
          f"{out['imu_upsampled_intervals']})")
    creep = "n/a (< 1000 updates)" if out["creep_ratio"] is None else f"{out['creep_ratio']:.3f}"
    print(f"latency ms: median {out['latency_ms_median']:.2f}, p99 {out['latency_ms_p99']:.2f}, "
          f"max {out['latency_ms_max']:.1f} over {out['updates']} updates; creep (last/first 500 median) {creep}")
    split = out["latency_split_ms"]
    print("  of it, median / p99 ms: " + ", ".join(f"{name} {v['median']:.2f} / {v['p99']:.2f}"
                                                 for name, v in split.items()))
    print(f"  thread CPU time per frame ms: median {out['cpu_ms']['median']:.2f}, p99 {out['cpu_ms']['p99']:.2f}")
    return 0


def _print_seeds(out: dict, as_json: bool) -> int:
    if as_json:
        print(json.dumps(out))
        return 0
    print(f"KITTI {out['sequence']}: {out['frames']} frames, mean over noise seeds {out['seeds']}")
    print(f"{'estimate':16s} {'t_rel %':>8s} {'r_rel deg/100m':>15s}   t_rel % per seed")
    for name in ESTIMATES:
        per = " ".join(f"{r['t_rel_pct']:.3f}" for r in out["per_seed"][name])
        print(f"{name:16s} {out[name]['t_rel_pct']:8.3f} {out[name]['r_rel_deg_per_100m']:15.3f}   {per}")
    best = min(out["imu_only"]["t_rel_pct"], out["vo_only"]["t_rel_pct"])
    print(f"fused / better single source: {out['fused']['t_rel_pct'] / best:.3f}; gated per seed {out['gated']}")
    return 0


if __name__ == "__main__":
    from hybrid_vio.cli import exit_code
    sys.exit(exit_code("graph_kitti.py", main))
