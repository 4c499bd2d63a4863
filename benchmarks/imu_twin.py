"""Is the simulated KITTI IMU (the twin that stands in for the held-back 09/10 IMU) the same sensor as the real OXTS?

Part 1, bias levels (training sequences with a real IMU only): the sliding-window graph fuses the real IMU with
relative poses made from the ground truth (`graph_kitti.run_kitti`, its default noise: 0.002 rad, 0.03 m per frame);
the smoothed bias estimates of the frames give, per sequence, the mean accelerometer and gyro bias (IMU frame) and
their spread within the sequence. The twin draws one initial bias per sequence: its initial-bias sigmas
(`synthetic.config.kitti_oxts_imu`) should be the RMS over sequences of those means.

Part 2, gyro scale-factor errors (training sequences with a real IMU only): per sequence, the scale error of the
real gyro against the ground truth over 10-frame windows, with the calibrated timing (`calibration.
gyro_scale_errors`); the twin's mean scale error should be their mean over sequences (weighted by windows) and its
per-sequence sigma their spread about it.

Part 3, dead reckoning on the same motion: IMU-only odometry (the graph with IMU factors only, from the true first
state, as `hybrid-vio run --mode imu`) with the real IMU, and with the twin simulated along the same ground truth
(seeds 0 .. K-1): devkit t_rel and r_rel side by side. A twin that drifts far more than the real IMU makes the IMU
look weaker than it is on 09/10.

Part 4, per-pair disagreement with the ground truth (sequences with a real IMU): per frame pair, the rotation the
gyro integrates against KITTI's ground-truth relative rotation (`calibration.pair_disagreement_mrad`), RMS per
100-pair stretch and axis; median and 90th percentile over the stretches, real against the twin for each
--rotation-smoothing width, and the correlation over the stretches (does the twin miss where the real IMU misses?).
The ground truth jitters from frame to frame and the real gyro does not follow it; a twin simulated along the raw
ground truth would.

Usage: python benchmarks/imu_twin.py --data ../shared/data/kitti [--bias-seqs 00 01 ...] [--seqs 01 04 06 07]
       [--seeds 3] [--disagreement-seqs 00 ... 08] [--rotation-smoothing 0 0.6] [--disagreement-only] [--json]
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import tempfile
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
for path in (REPO, REPO / "benchmarks"):
    if str(path) not in sys.path:
        sys.path.insert(0, str(path))

TRAINING_WITH_IMU = ("00", "01", "02", "04", "05", "06", "07", "08")


def bias_levels(data: Path, seqs) -> dict:
    """Per sequence: mean and within-sequence std (3,) of the smoothed accel (m/s^2) and gyro (rad/s) bias."""
    from graph_kitti import run_kitti
    out = {}
    for name in seqs:
        estimator = run_kitti(data, name)["_estimator"]
        bias = np.array([s.bias_acc_gyro for s in estimator.smoothed()])
        out[name] = {"accel_mean_m_s2": bias[:, :3].mean(0).tolist(), "accel_std_m_s2": bias[:, :3].std(0).tolist(),
                     "gyro_mean_rad_s": bias[:, 3:].mean(0).tolist(), "gyro_std_rad_s": bias[:, 3:].std(0).tolist()}
    return out


def scale_errors(data: Path, seqs) -> dict:
    """Per sequence: the real gyro's scale-factor error (3,) and its number of windows."""
    from hybrid_vio.calibration import gyro_scale_errors, sequence_window_data
    from hybrid_vio.synthetic.generate import resolve_kitti_timing
    timing, _ = resolve_kitti_timing(None)
    out = {}
    for name in seqs:
        windows = sequence_window_data(data, name)
        scale = gyro_scale_errors(windows, timing.frame_period_s, timing.image_row_offset,
                                  np.array(timing.rotation_correction_rad))
        out[name] = {"scale_error": scale.tolist(), "windows": len(windows.starts)}
    return out


def pooled_scale_error(per_seq: dict) -> tuple[np.ndarray, np.ndarray]:
    """Window-weighted mean (3,) over sequences of the scale errors and their weighted spread (3,) about it."""
    s = np.array([v["scale_error"] for v in per_seq.values()])
    w = np.array([v["windows"] for v in per_seq.values()], dtype=float)[:, None]
    mean = np.sum(w * s, axis=0) / w.sum()
    return mean, np.sqrt(np.sum(w * (s - mean) ** 2, axis=0) / w.sum())


def rms_over_sequences(levels: dict, key: str) -> float:
    """RMS over sequences and axes of the per-sequence means (the sigma of a per-sequence initial bias)."""
    return float(np.sqrt(np.mean(np.square([v[key] for v in levels.values()]))))


def imu_only(seq) -> tuple[float, float]:
    from hybrid_vio.metrics import kitti_relative_errors
    from hybrid_vio.pipeline import default_graph_config, load_graph_config, run_sequence
    result = run_sequence(seq, "imu", graph_config=load_graph_config(default_graph_config(seq)))
    errors = kitti_relative_errors(seq.gt, result.trajectory)
    return errors.t_rel_pct, errors.r_rel_deg_per_100m


def twin_sequence(data: Path, name: str, imu_cfg, seed: int, folder: Path):
    """Sequence `name` with the real ground truth and the twin IMU simulated along it (KITTI layout in folder)."""
    from hybrid_vio.datasets.kitti import kitti_calibration, load_kitti_odometry, write_kitti_sequence
    from hybrid_vio.formats import read_kitti_poses
    from hybrid_vio.synthetic.generate import resolve_kitti_timing, simulate_kitti_imu
    poses = read_kitti_poses(data / "poses" / f"{name}.txt")
    timing, _ = resolve_kitti_timing(None)
    calib = kitti_calibration(name)
    imu, gravity = simulate_kitti_imu(poses, calib.T_cam_imu, timing, imu_cfg, np.random.default_rng([seed, int(name)]))
    write_kitti_sequence(folder, name, cam_t_s=np.arange(len(poses)) * timing.frame_period_s,
                         poses_T_world_cam=poses, calib=calib, imu_timing=timing, imu_rows=imu.rows(),
                         imu_source="simulated", gravity_world_m_s2=gravity, graph_config="kitti")
    return load_kitti_odometry(folder, name, with_images=False)


def dead_reckoning(data: Path, seqs, seeds: int, imu_cfg) -> dict:
    from hybrid_vio.datasets import load_sequence
    out = {}
    with tempfile.TemporaryDirectory() as tmp:
        for name in seqs:
            real = dataclasses.replace(load_sequence(data, name, None), images=None)
            twin = [imu_only(twin_sequence(data, name, imu_cfg, s, Path(tmp) / str(s))) for s in range(seeds)]
            out[name] = {"real": imu_only(real), "twin_per_seed": twin,
                         "twin_mean": tuple(float(np.mean([t[i] for t in twin])) for i in range(2))}
    return out


def pair_disagreement(data: Path, seqs, widths, imu_cfg) -> dict:
    """Per sequence: the real gyro's and, per smoothing width, the twin's per-pair disagreement with the ground truth
    (median and 90th percentile over 100-pair stretches (3,), mrad) and the twin's stretch correlation (3,)."""
    from hybrid_vio.calibration import pair_disagreement_mrad
    from hybrid_vio.datasets.kitti import kitti_calibration
    from hybrid_vio.formats import read_kitti_poses
    from hybrid_vio.synthetic.generate import _read_real_imu, resolve_kitti_timing, simulate_kitti_imu
    timing, _ = resolve_kitti_timing(None)
    out = {}
    for name in seqs:
        poses = read_kitti_poses(data / "poses" / f"{name}.txt")
        T_cam_imu = kitti_calibration(name).T_cam_imu
        R_world_imu = poses[:, :3, :3] @ T_cam_imu[:3, :3]
        real_rows = _read_real_imu(data / "imu" / f"{name}.mat", len(poses))  # checks the rows against the poses
        real = pair_disagreement_mrad(R_world_imu, real_rows[:, 3:], timing)
        entry = {"real": _quantiles(real), "twin": {}}
        for width in widths:
            imu, _ = simulate_kitti_imu(poses, T_cam_imu, timing, imu_cfg, np.random.default_rng(int(name)),
                                        rotation_smoothing_frames=width)
            twin = pair_disagreement_mrad(R_world_imu, imu.gyro_rad_s, timing)
            corr = [float(np.corrcoef(real[:, i], twin[:, i])[0, 1]) if len(real) > 2 else float("nan")
                    for i in range(3)]
            entry["twin"][str(width)] = {**_quantiles(twin), "stretch_corr": corr}
        out[name] = entry
    return out


def _quantiles(per_stretch: np.ndarray) -> dict:
    return {"median_mrad": np.median(per_stretch, axis=0).tolist(),
            "p90_mrad": np.percentile(per_stretch, 90, axis=0).tolist()}


def _print_disagreement(report: dict) -> None:
    print("per-pair gyro disagreement with the ground truth, mrad, axes x / y / z (median, p90 over 100-pair "
          "stretches; corr: twin against real over the stretches):")
    fmt = lambda v: " / ".join(f"{x:.2f}" for x in v)  # noqa: E731
    for name, v in report.items():
        print(f"  {name}: real {fmt(v['real']['median_mrad'])}, p90 {fmt(v['real']['p90_mrad'])}")
        for width, t in v["twin"].items():
            print(f"      twin, rotations smoothed {width} frames: {fmt(t['median_mrad'])}, p90 {fmt(t['p90_mrad'])}, "
                  f"corr {fmt(t['stretch_corr'])}")


def main(argv=None) -> int:
    from hybrid_vio.synthetic.generate import GT_ROTATION_SMOOTHING_FRAMES
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--data", required=True, help="KITTI folder with poses/ and imu/")
    parser.add_argument("--bias-seqs", nargs="+", default=list(TRAINING_WITH_IMU))
    parser.add_argument("--seqs", nargs="+", default=["01", "04", "06", "07"], help="dead-reckoning comparison")
    parser.add_argument("--seeds", type=int, default=3)
    parser.add_argument("--disagreement-seqs", nargs="+", default=list(TRAINING_WITH_IMU),
                        help="part 4's sequences")
    parser.add_argument("--rotation-smoothing", nargs="+", type=float, default=[0.0, GT_ROTATION_SMOOTHING_FRAMES],
                        metavar="FRAMES", help="part 4: the twin's rotation-smoothing widths to compare")
    parser.add_argument("--disagreement-only", action="store_true", help="part 4 only (seconds, not minutes)")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args(argv)
    used = args.disagreement_seqs + ([] if args.disagreement_only else args.bias_seqs + args.seqs)
    held_back = sorted(set(used) - set(TRAINING_WITH_IMU))
    if held_back:
        print(f"imu_twin: {' '.join(held_back)} are not training sequences with a real IMU", file=sys.stderr)
        return 2
    if not all(np.isfinite(w) and w >= 0 for w in args.rotation_smoothing):
        print("imu_twin: --rotation-smoothing widths must be finite and >= 0 frames", file=sys.stderr)
        return 2
    from hybrid_vio.errors import HybridVioError
    try:
        return _run(Path(args.data), args)
    except HybridVioError as err:
        print(f"imu_twin: {err}", file=sys.stderr)
        return 2


def _run(data: Path, args) -> int:
    from hybrid_vio.synthetic.config import kitti_oxts_imu
    twin = kitti_oxts_imu()
    disagreement = pair_disagreement(data, args.disagreement_seqs, args.rotation_smoothing, twin)
    if args.disagreement_only:
        if args.json:
            print(json.dumps({"pair_disagreement": disagreement}))
        else:
            _print_disagreement(disagreement)
        return 0
    levels = bias_levels(data, args.bias_seqs)
    scales = scale_errors(data, args.bias_seqs)
    scale_mean, scale_spread = pooled_scale_error(scales)
    reckoning = dead_reckoning(data, args.seqs, args.seeds, twin)
    report = {"bias": levels, "accel_bias_rms_m_s2": rms_over_sequences(levels, "accel_mean_m_s2"),
              "gyro_bias_rms_rad_s": rms_over_sequences(levels, "gyro_mean_rad_s"),
              "gyro_scale_error": scales, "gyro_scale_error_mean": scale_mean.tolist(),
              "gyro_scale_error_spread": scale_spread.tolist(),
              "twin": dataclasses.asdict(twin), "dead_reckoning": reckoning, "pair_disagreement": disagreement}
    if args.json:
        print(json.dumps(report))
        return 0
    print("per-sequence bias of the real IMU (graph with ground-truth relative poses, smoothed):")
    for name, v in levels.items():
        print(f"  {name}: accel mean {np.round(v['accel_mean_m_s2'], 4)} std {np.round(v['accel_std_m_s2'], 4)} m/s^2,"
              f" gyro mean {np.round(np.array(v['gyro_mean_rad_s']) * 1e6, 1)} std "
              f"{np.round(np.array(v['gyro_std_rad_s']) * 1e6, 1)} urad/s")
    print(f"RMS of the means: accel {report['accel_bias_rms_m_s2']:.4f} m/s^2, gyro "
          f"{report['gyro_bias_rms_rad_s'] * 1e6:.1f} urad/s; twin's initial-bias sigmas: accel "
          f"{twin.accel_bias_init_sigma:.4f} m/s^2, gyro {twin.gyro_bias_init_sigma * 1e6:.1f} urad/s")
    print("gyro scale-factor error of the real IMU against the ground truth, axes x / y / z, %:")
    for name, v in scales.items():
        print(f"  {name}: {' / '.join(f'{100 * x:+.2f}' for x in v['scale_error'])}   ({v['windows']} windows)")
    print(f"mean {' / '.join(f'{100 * x:+.2f}' for x in scale_mean)}, spread "
          f"{' / '.join(f'{100 * x:.2f}' for x in scale_spread)}; twin's mean "
          f"{' / '.join(f'{100 * x:+.2f}' for x in twin.gyro_scale_error)}, sigma "
          f"{' / '.join(f'{100 * x:.2f}' for x in twin.gyro_scale_error_sigma)}")
    print(f"IMU-only t_rel % / r_rel deg/100 m, real IMU vs twin (mean of {args.seeds} seeds):")
    for name, v in reckoning.items():
        per = " ".join(f"{t:.2f}" for t, _ in v["twin_per_seed"])
        print(f"  {name}: real {v['real'][0]:.2f} / {v['real'][1]:.3f}   twin {v['twin_mean'][0]:.2f} / "
              f"{v['twin_mean'][1]:.3f}   (t_rel per seed {per})")
    _print_disagreement(disagreement)
    return 0


if __name__ == "__main__":
    from hybrid_vio.cli import exit_code
    sys.exit(exit_code("imu_twin.py", main))
