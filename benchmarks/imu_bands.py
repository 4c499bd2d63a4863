"""Which part of the real KITTI IMU does the network read that the simulated twin lacks?

The twin stands in for the held-back 09/10 IMU, so the network should meet it as it meets the real IMU. This script
takes one sequence rendered with its real IMU (a validation sequence such as 07 of `generate --kitti-motion`) and
runs the network on the same images with IMU rows that differ:
- real: the rows of the rendered folder;
- twin: the simulated IMU exactly as `generate` draws it for that sequence (world 0, with the render config of the
  folder's generation.json and the IMU clock of the sequence's calib.yaml);
- twin + a band of the real residual: the twin plus the part of (real - noise-free twin) in a frequency band, on
  some channels (--add CHANNELS:LO-HI, e.g. accel_y:0-5.5). The residual is what the real IMU reads that the
  smoothed ground truth does not give; which band of it moves the network's errors from the twin's to the real
  ones is the part of the real sensor that the twin misses.
Bands are zero-phase Butterworth splits that add up to the whole residual (`band_split`).

Per variant: the share of the errors inside the network's 95% ellipse, the scale that would put 95% inside, the
forward-error slope and the RMS error per component (camera frame, [tx ty tz rx ry rz] as in
`hybrid_vio.conventions`), as `covariance_analysis.py` computes them.

Usage: python benchmarks/imu_bands.py --checkpoint CKPT --data DIR --seq 07 [--add accel_y:0-5.5 ...] [--json]
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import tempfile
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
for path in (REPO, REPO / "benchmarks"):
    if str(path) not in sys.path:
        sys.path.insert(0, str(path))

if __name__ == "__main__":  # BLAS reads its thread count once, when numpy loads: set it from --threads first
    from hybrid_vio.threads import early_threads_from_argv
    early_threads_from_argv(sys.argv[1:])

import numpy as np  # noqa: E402

from covariance_analysis import COMPONENTS, analyse  # noqa: E402

CHANNELS = ("accel_x", "accel_y", "accel_z", "gyro_x", "gyro_y", "gyro_z")  # columns of imu/NN.mat, IMU frame
CHANNEL_GROUPS = {"accel": CHANNELS[:3], "gyro": CHANNELS[3:], "all": CHANNELS}
FILTER_ORDER = 4


def band_split(x: np.ndarray, rate_hz: float, edges_hz) -> list[np.ndarray]:
    """x (M, C) split into len(edges_hz) + 1 bands [0, e1], [e1, e2], ..., [en, Nyquist] (each (M, C)) that add up
    to x exactly: differences of zero-phase Butterworth low-passes (`scipy.signal.sosfiltfilt`) at the edges."""
    from scipy.signal import butter, sosfiltfilt
    edges = [float(e) for e in edges_hz]
    if any(not 0 < e < rate_hz / 2 for e in edges) or edges != sorted(set(edges)):
        raise ValueError(f"band edges must increase strictly within (0, {rate_hz / 2:g}) Hz, got {edges}")
    lows = [sosfiltfilt(butter(FILTER_ORDER, e, btype="low", fs=rate_hz, output="sos"), x, axis=0) for e in edges]
    return [a - b for a, b in zip(lows + [x], [np.zeros_like(x)] + lows)]


def band_of(x: np.ndarray, rate_hz: float, lo_hz: float, hi_hz: float) -> np.ndarray:
    """The part (M, C) of x in [lo_hz, hi_hz], as `band_split` makes it; lo_hz <= 0 and hi_hz at or above the Nyquist
    frequency are the open ends."""
    nyquist = rate_hz / 2
    if lo_hz >= nyquist:
        raise ValueError(f"band {lo_hz:g}-{hi_hz:g} Hz starts at or above the Nyquist frequency {nyquist:g} Hz")
    has_lo, has_hi = lo_hz > 0, hi_hz < nyquist
    bands = band_split(x, rate_hz, [lo_hz] * has_lo + [hi_hz] * has_hi)
    return bands[1] if has_lo else bands[0]


def parse_addition(text: str) -> tuple[tuple[str, ...], float, float]:
    """'accel_y,gyro_z:0-5.5' -> (channels, lo_hz, hi_hz); groups accel, gyro, all; 'inf' for the Nyquist end
    (plain decimals: the '-' separates the two)."""
    try:
        names, band = text.split(":")
        lo, hi = (float(v) for v in band.split("-"))
    except ValueError:
        raise ValueError(f"--add {text!r}: want CHANNELS:LO-HI, e.g. accel_y:0-5.5") from None
    channels = []
    for name in names.split(","):
        if name not in CHANNELS and name not in CHANNEL_GROUPS:
            raise ValueError(f"--add {text!r}: unknown channel {name!r} (one of {', '.join(CHANNELS)}, accel, gyro, "
                             f"all)")
        channels += CHANNEL_GROUPS.get(name, (name,))
    if not (np.isfinite(lo) and lo >= 0 and lo < hi):
        raise ValueError(f"--add {text!r}: want 0 <= LO < HI")
    return tuple(dict.fromkeys(channels)), lo, hi


def dataset_twin(data: Path, seq: str):
    """(KittiMotionConfig, KittiImuTiming) with which `generate --kitti-motion` made data: the config in
    data/generation.json (its defaults where that file is missing) and the IMU clock in the sequence's calib.yaml."""
    from hybrid_vio.config import from_dict
    from hybrid_vio.datasets.kitti import calib_path, read_sequence_calib
    from hybrid_vio.synthetic.config import KittiMotionConfig
    generation = data / "generation.json"
    cfg = KittiMotionConfig()
    if generation.is_file():
        header = json.loads(generation.read_text())
        if header.get("source") == "kitti-motion":
            cfg = from_dict(header["config"], KittiMotionConfig, source=str(generation))
    return cfg, read_sequence_calib(calib_path(data, seq)).imu_timing


def twin_rows(data: Path, seq: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The twin IMU rows ((N-1) * 10 + 1, 6) of sequence seq of data as `generate --kitti-motion` draws them (world
    0, `dataset_twin`), the same rows without noise, bias and scale error, and gravity (3,) in the KITTI world
    frame."""
    from hybrid_vio.datasets.kitti import kitti_calibration
    from hybrid_vio.formats import read_kitti_poses
    from hybrid_vio.synthetic.generate import simulate_kitti_imu, world_rngs
    cfg, timing = dataset_twin(data, seq)
    poses = read_kitti_poses(data / "poses" / f"{seq}.txt")
    T_cam_imu = kitti_calibration(seq).T_cam_imu
    twin, _ = simulate_kitti_imu(poses, T_cam_imu, timing, cfg.imu, world_rngs(cfg, seq, 0)[1])
    clean, gravity = simulate_kitti_imu(poses, T_cam_imu, timing, cfg.imu.without_errors(), world_rngs(cfg, seq, 0)[1])
    return twin.rows(), clean.rows(), gravity


def variant_rows(data: Path, seq: str, additions: list[str]) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """IMU rows per variant name: real, twin, and twin + each addition's (`parse_addition`) band of the real
    residual; and the twin's gravity (3,), KITTI world frame."""
    from hybrid_vio.errors import HybridVioError
    from hybrid_vio.synthetic.generate import _read_real_imu
    _, timing = dataset_twin(data, seq)
    twin, clean, gravity = twin_rows(data, seq)
    n_frames = (len(twin) - 1) // timing.rows_per_frame + 1
    real = _read_real_imu(data / "imu" / f"{seq}.mat", n_frames)
    rate = timing.rows_per_frame / timing.frame_period_s
    out = {"real": real, "twin": twin}
    for text in dict.fromkeys(additions):  # a repeated --add once
        channels, lo, hi = parse_addition(text)
        columns = [CHANNELS.index(c) for c in channels]
        try:
            band = band_of((real - clean)[:, columns], rate, lo, hi)
        except ValueError as err:
            raise HybridVioError(f"--add {text}: {err}") from None
        rows = twin.copy()
        rows[:, columns] += band
        out[f"twin + real {text.split(':')[0]} {lo:g}-{hi:g} Hz"] = rows
    return out, gravity


def _variant_folder(data: Path, seq: str, rows: np.ndarray, gravity: np.ndarray, folder: Path) -> Path:
    """A KITTI-layout folder with the rendered sequence's images, poses and times (links) and these IMU rows, as a
    simulated IMU."""
    import scipy.io
    import yaml
    from hybrid_vio.config import to_dict
    from hybrid_vio.datasets.kitti import calib_path, read_sequence_calib
    source = data / "sequences" / seq
    (folder / "poses").mkdir(parents=True)
    (folder / "imu").mkdir()
    (folder / "sequences" / seq).mkdir(parents=True)
    (folder / "poses" / f"{seq}.txt").symlink_to((data / "poses" / f"{seq}.txt").resolve())
    for entry in source.iterdir():
        if entry.name != "calib.yaml":
            (folder / "sequences" / seq / entry.name).symlink_to(entry.resolve())
    calib = dataclasses.replace(read_sequence_calib(calib_path(data, seq)), imu_source="simulated",
                                gravity_world_m_s2=tuple(float(g) for g in gravity))
    calib_path(folder, seq).write_text(yaml.safe_dump(to_dict(calib), sort_keys=False))
    scipy.io.savemat(str(folder / "imu" / f"{seq}.mat"), {"imu_data_interp": rows})
    return folder


def network_errors(net, folder: Path, seq: str) -> dict:
    """`covariance_analysis.analyse` of the network on sequence seq of folder."""
    from hybrid_vio.conventions import matrix_to_pose6
    from hybrid_vio.inference import predict_pairs
    from hybrid_vio.training import load_sequences
    [(sequence, arrays)] = load_sequences(folder, [seq], net.cfg)
    pose6, raw_var, _ = predict_pairs(net.model, arrays)
    return analyse(pose6, raw_var * net.variance_scale, matrix_to_pose6(sequence.gt.relative()))


def main(argv=None) -> int:
    from hybrid_vio.resources import user_checkpoint
    from hybrid_vio.threads import add_threads_argument, parse_args_setting_threads
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--checkpoint", required=True, type=user_checkpoint)
    parser.add_argument("--data", required=True, help="KITTI-layout folder with the sequence rendered, real IMU")
    parser.add_argument("--seq", default="07", help="a sequence of --data with its real IMU (default 07)")
    parser.add_argument("--add", nargs="+", default=[], metavar="CHANNELS:LO-HI",
                        help="variants twin + the real residual in a band, e.g. accel_y:0-5.5 accel:5.5-inf")
    parser.add_argument("--json", action="store_true")
    add_threads_argument(parser)
    args = parse_args_setting_threads(parser, argv)
    for text in args.add:
        try:
            parse_addition(text)
        except ValueError as err:
            parser.error(str(err))
    from hybrid_vio.errors import HybridVioError
    data = Path(args.data)
    try:
        return _run(data, args.seq, args.add, args)
    except HybridVioError as err:
        print(f"imu_bands: {err}", file=sys.stderr)
        return 2


def _run(data: Path, seq: str, additions, args) -> int:
    from hybrid_vio.checkpoint import load_network
    from hybrid_vio.datasets.kitti import check_sequences_exist, imu_source
    from hybrid_vio.errors import HybridVioError
    check_sequences_exist(data, [seq], path=data)
    source = imu_source(data, seq)
    if source != "real":
        raise HybridVioError(f"sequence {seq} has no real IMU here (imu_source: {source})", path=data)
    rows, gravity = variant_rows(data, seq, additions)
    net = load_network(args.checkpoint)
    report = {"real": network_errors(net, data, seq)}
    with tempfile.TemporaryDirectory() as tmp:
        for i, (name, variant) in enumerate(rows.items()):
            if name != "real":
                folder = _variant_folder(data, seq, variant, gravity, Path(tmp) / str(i))
                report[name] = network_errors(net, folder, seq)
    if args.json:
        print(json.dumps(report))
        return 0
    print(f"sequence {seq}, the same images; network errors with each IMU (camera frame; t in m, r in rad):")
    print(f"  {'IMU':44s} {'in 95%':>7s} {'scale95':>8s} {'slope':>6s}" + "".join(
        f" {'rms ' + c:>9s}" for c in COMPONENTS))
    for name, r in report.items():
        print(f"  {name:44s} {100 * r['share_in_95_ellipse']:6.1f}% {r['scale_for_95']:8.2f} "
              f"{r['forward_fit']['slope']:+6.2f}" + "".join(f" {x:9.3g}" for x in r["rms_error"]))
    return 0


if __name__ == "__main__":
    from hybrid_vio.cli import exit_code
    sys.exit(exit_code("imu_bands.py", main))
