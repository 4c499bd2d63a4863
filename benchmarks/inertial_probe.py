"""How much of the motion can each inertial encoder read from one frame pair's IMU samples? A probe without images.

Each encoder variant (network/inertial_encoder.py: the paper's WaveNet, WaveNet with WaveNet's output stack, with a
mean over time, both; the VINet-like LSTM) gets a linear head and is trained alone, with the same seed, steps and
batches, to regress from the n_imu samples of a frame pair (as the network sees them, `windows.imu_for_pair`)
  - the body-frame velocity change over the pair, R_bk^T (v_k+1 - v_k) (m/s): the integral of the acceleration,
    what the IMU tells about translation (the speed itself is not in one pair's samples);
  - the rotation of the pair, Log(R_bk^T R_bk+1) (rad): the integral of the gyro.
It reports the RMS error of each on the validation sequence. An encoder that cannot form these integrals hands the
fusion less about translation than the IMU holds. Truth: the KITTI-motion ground truth (`truth.npz` velocities of
the IMU origin, ground-truth poses); the IMU is the real one on training sequences.

Usage: python benchmarks/inertial_probe.py --data data/kitti_motion [--train 00 01 02 04 05 06 08] [--val 07]
       [--steps 3000] [--seeds 3] [--json]   (errors: mean over the seeds, with their spread)
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

THREADS = 1  # the default of --threads: 1 keeps runs comparable on a busy machine

if __name__ == "__main__":  # OpenMP and BLAS read their settings once, when they load: set them from --threads first
    from hybrid_vio.threads import early_threads_from_argv
    early_threads_from_argv(sys.argv[1:], default=THREADS)

import numpy as np  # noqa: E402

VARIANTS = {
    "wavenet (paper: last step)": {"kind": "wavenet"},
    "wavenet + output stack": {"kind": "wavenet", "output_stack": True},
    "wavenet + mean over time": {"kind": "wavenet", "time_reduction": "mean"},
    "wavenet + output stack + last+mean": {"kind": "wavenet", "output_stack": True, "time_reduction": "last+mean"},
    "lstm (VINet-like)": {"kind": "lstm"},
}


def pair_data(data: Path, name: str, n_imu: int) -> tuple[np.ndarray, np.ndarray]:
    """imu (N-1, n_imu, 6) and targets (N-1, 6) [body velocity change (3) m/s, body rotation vector (3) rad]."""
    from hybrid_vio.conventions import so3_log
    from hybrid_vio.datasets.kitti import load_kitti_odometry
    from hybrid_vio.windows import imu_for_pair
    seq = load_kitti_odometry(data, name, with_images=False)
    truth = np.load(data / "sequences" / name / "truth.npz")
    v_world = truth["velocity_world_m_s"]
    R_wb = (seq.gt.poses @ seq.calib.T_cam_imu)[:, :3, :3]
    keep = np.flatnonzero(seq.imu_interval_valid)
    imu = np.stack([imu_for_pair(seq.imu, seq.cam_t_s[k], seq.cam_t_s[k + 1], n_imu) for k in keep])
    dv = np.einsum("nji,nj->ni", R_wb[keep], v_world[keep + 1] - v_world[keep])
    rot = so3_log(np.swapaxes(R_wb[keep], 1, 2) @ R_wb[keep + 1])
    return imu.astype(np.float32), np.concatenate([dv, rot], axis=1).astype(np.float32)


def probe(variant: dict, train: tuple, val: tuple, steps: int, seed: int = 0) -> dict:
    import torch

    from network.config import InertialEncoderConfig
    from network.inertial_encoder import build_inertial_encoder
    torch.manual_seed(seed)
    cfg = InertialEncoderConfig(**variant)
    encoder = build_inertial_encoder(cfg)
    head = torch.nn.Linear(cfg.feature_dim, 6)
    params = list(encoder.parameters()) + list(head.parameters())
    opt = torch.optim.Adam(params, lr=1e-3)
    x, y = (torch.from_numpy(a) for a in train)
    scale = y.std(dim=0)  # each target component in units of its spread
    rng = np.random.default_rng(seed)
    start = time.perf_counter()
    for _ in range(steps):
        ids = torch.from_numpy(rng.integers(0, len(x), 256))
        loss = (((head(encoder(x[ids])) - y[ids]) / scale) ** 2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    with torch.no_grad():
        pred = head(encoder(torch.from_numpy(val[0]))).numpy()
    rms = np.sqrt(np.mean((pred - val[1]) ** 2, axis=0))
    return {"dv_rms_m_s": rms[:3].tolist(), "rot_rms_mrad": (rms[3:] * 1e3).tolist(),
            "dv_rms_norm_m_s": float(np.linalg.norm(rms[:3])), "rot_rms_norm_mrad": float(np.linalg.norm(rms[3:]) * 1e3),
            "parameters": int(sum(p.numel() for p in encoder.parameters())), "seconds": time.perf_counter() - start}


def main(argv=None) -> int:
    from hybrid_vio.threads import add_threads_argument, parse_args_setting_threads
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--data", required=True)
    parser.add_argument("--train", nargs="+", default=["00", "01", "02", "04", "05", "06", "08"])
    parser.add_argument("--val", default="07")
    parser.add_argument("--steps", type=int, default=3000)
    parser.add_argument("--n-imu", type=int, default=11)
    parser.add_argument("--seeds", type=int, default=1)
    parser.add_argument("--json", action="store_true")
    add_threads_argument(parser, default=THREADS)
    args = parse_args_setting_threads(parser, argv)
    data = Path(args.data)
    parts = [pair_data(data, n, args.n_imu) for n in args.train]
    train = (np.concatenate([p[0] for p in parts]), np.concatenate([p[1] for p in parts]))
    val = pair_data(data, args.val, args.n_imu)
    spread = val[1].std(axis=0)
    out = {"val_target_std": {"dv_m_s": spread[:3].tolist(), "rot_mrad": (spread[3:] * 1e3).tolist()},
           "variants": {name: _over_seeds([probe(v, train, val, args.steps, seed) for seed in range(args.seeds)])
                        for name, v in VARIANTS.items()}}
    if args.json:
        print(json.dumps(out))
        return 0
    print(f"validation {args.val}: spread of the targets, velocity change {np.round(spread[:3], 4)} m/s, rotation "
          f"{np.round(spread[3:] * 1e3, 2)} mrad; {len(train[0])} training pairs, {args.steps} steps of 256")
    print(f"{'encoder':<38}{'dv RMS x y z (m/s)':>28}{'rot RMS x y z (mrad)':>26}{'params':>9}"
          f"{'spread over seeds: dv, rot':>30}")
    for name, r in out["variants"].items():
        print(f"{name:<38}{' '.join(f'{v:8.4f}' for v in r['dv_rms_m_s']):>28}"
              f"{' '.join(f'{v:7.3f}' for v in r['rot_rms_mrad']):>26}{r['parameters']:>9d}"
              f"{r['dv_rms_norm_spread_m_s']:>18.4f}{r['rot_rms_norm_spread_mrad']:>12.3f}")
    return 0


def _over_seeds(runs: list[dict]) -> dict:
    """Mean of each error over the seeds; the spread (max - min) of the error norms."""
    out = {k: np.mean([r[k] for r in runs], axis=0).tolist() for k in ("dv_rms_m_s", "rot_rms_mrad")}
    for k in ("dv_rms_norm_m_s", "rot_rms_norm_mrad"):
        values = [r[k] for r in runs]
        out[k] = float(np.mean(values))
        out[k.replace("_norm_", "_norm_spread_")] = float(np.max(values) - np.min(values))
    out["parameters"] = runs[0]["parameters"]
    out["seeds"] = len(runs)
    return out


if __name__ == "__main__":
    from hybrid_vio.cli import exit_code
    sys.exit(exit_code("inertial_probe.py", main))
