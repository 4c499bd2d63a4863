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

Usage: python benchmarks/imu_twin.py --data ../shared/data/kitti [--bias-seqs 00 01 ...] [--seqs 01 04 06 07]
       [--seeds 3] [--json]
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


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--data", required=True, help="KITTI folder with poses/ and imu/")
    parser.add_argument("--bias-seqs", nargs="+", default=list(TRAINING_WITH_IMU))
    parser.add_argument("--seqs", nargs="+", default=["01", "04", "06", "07"], help="dead-reckoning comparison")
    parser.add_argument("--seeds", type=int, default=3)
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args(argv)
    from hybrid_vio.synthetic.config import kitti_oxts_imu
    held_back = sorted(set(args.bias_seqs + args.seqs) - set(TRAINING_WITH_IMU))
    if held_back:
        print(f"imu_twin: {' '.join(held_back)} are not training sequences with a real IMU", file=sys.stderr)
        return 2
    data = Path(args.data)
    levels = bias_levels(data, args.bias_seqs)
    scales = scale_errors(data, args.bias_seqs)
    scale_mean, scale_spread = pooled_scale_error(scales)
    twin = kitti_oxts_imu()
    reckoning = dead_reckoning(data, args.seqs, args.seeds, twin)
    report = {"bias": levels, "accel_bias_rms_m_s2": rms_over_sequences(levels, "accel_mean_m_s2"),
              "gyro_bias_rms_rad_s": rms_over_sequences(levels, "gyro_mean_rad_s"),
              "gyro_scale_error": scales, "gyro_scale_error_mean": scale_mean.tolist(),
              "gyro_scale_error_spread": scale_spread.tolist(),
              "twin": dataclasses.asdict(twin), "dead_reckoning": reckoning}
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
    return 0


if __name__ == "__main__":
    sys.exit(main())
