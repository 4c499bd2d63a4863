"""Starting without ground truth, against starting from it: fused t_rel with `--init moving` beside `--init gt`, and
the IMU-bias start on the EuRoC clip.

KITTI layout (`--data`, default the project's KITTI motion 07 09 10 with the shipped KITTI-motion checkpoint): per
sequence `run --mode fused` twice, from the ground-truth first state (`--init gt`) and from a moving start (the
network's first relative poses aligned with the IMU, `--init moving`; its world is gravity-aligned with the first
camera at the origin, which the devkit's relative metrics do not see), plus what `--init auto` chose. Figures:
devkit t_rel % and r_rel deg/100 m, the ratio moving / gt, and how the moving start went (frames before the start,
its message); where the two differ (`--by-start`): the mean rotation error (deg) and translation error (% of the
distance) of the 50-frame relative motions, by the frame they start at; and how long the alignment must be
(`--align-windows S ...`): the tilt error of the alignment's start (deg, against the ground truth's gravity) and
the tilt sigma it states, for alignments of S seconds from several start frames. `--provisional`: a moving start
with provisional estimates (`OnlineVio(provisional=True)`): when the first estimate comes with them and without,
and, over the frames before the start, the tilt error (deg) of the provisional estimates as they came (live, not
the replayed burst of the first) against that of the estimates that supersede them, and the position error (m) of
each at the last provisional frame, relative to the first frame.

EuRoC (`--euroc CLIP`): IMU-only runs from frame 0, the drone standing still for its first 4.7 s:
    zero_bias   the ground-truth pose, velocity from the ground-truth positions, bias 0 (the start before the bias
                start was fixed)
    gt          `--init gt` now: ground-truth pose and velocity, the loader's ground-truth biases
    static      without ground truth (`--init static`): tilt and gyro bias from the still IMU, accelerometer bias 0
Figures: the drift over the still stretch (translation of (GT_0^-1 GT_k)^-1 (EST_0^-1 EST_k), k the last frame before the image gap, m) and the ATE
over the clip (m; no alignment for the ground-truth world, SE(3)- and 4-DoF-aligned for all).

Usage: python benchmarks/init_modes.py [--data DIR --seqs 07 09 10 --checkpoint CKPT] [--euroc CLIP] [--json]
       [--skip-kitti] [--by-start] [--align-windows 2 10 20] [--provisional]
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

THREADS = 1  # the default of --threads: 1 keeps runs comparable on a busy machine

if __name__ == "__main__":  # OpenMP and BLAS read their settings once, when they load: set them from --threads first
    from hybrid_vio.threads import early_threads_from_argv
    early_threads_from_argv(sys.argv[1:], default=THREADS)

import numpy as np  # noqa: E402

DEFAULT_DATA = REPO / "data" / "kitti_motion_6w"
DEFAULT_CHECKPOINT = REPO / "hybrid_vio" / "data" / "checkpoints" / "ema_vio_kitti_motion.pt"
BY_START_WINDOW = 50
BY_START_BINS = (0, 50, 100, 200, 400, 800, 1600, 6400)
ALIGN_STARTS = (0, 150, 300, 450, 600, 750)  # start frames of the alignment study


def errors_by_start(gt_poses: np.ndarray, est_poses: np.ndarray, window: int = BY_START_WINDOW,
                    bins=BY_START_BINS) -> list[dict]:
    """Per bin [a, b) of start frames: mean rotation error (deg) and translation error (% of the true distance,
    at least 1 m) of the relative motions T_k^-1 T_k+window, estimate (N, 4, 4) against ground truth (N, 4, 4)."""
    from scipy.spatial.transform import Rotation
    n = len(gt_poses) - window
    rel_gt = np.linalg.inv(gt_poses[:n]) @ gt_poses[window:window + n]
    rel_est = np.linalg.inv(est_poses[:n]) @ est_poses[window:window + n]
    d = np.linalg.inv(rel_gt) @ rel_est
    rot = np.degrees(np.linalg.norm(Rotation.from_matrix(d[:, :3, :3]).as_rotvec(), axis=1))
    trans = 100 * np.linalg.norm(d[:, :3, 3], axis=1) / np.maximum(np.linalg.norm(rel_gt[:, :3, 3], axis=1), 1.0)
    return [{"frames": [a, min(b, n)], "rot_deg": float(rot[a:b].mean()), "trans_pct": float(trans[a:b].mean())}
            for a, b in zip(bins[:-1], bins[1:]) if a < n]


def kitti_modes(data: Path, seqs, checkpoint) -> dict:
    from hybrid_vio.datasets import load_sequence
    from hybrid_vio.metrics import evaluate
    from hybrid_vio.pipeline import default_graph_config, load_graph_config, run_sequence
    from hybrid_vio.checkpoint import load_network
    from hybrid_vio.reporting import up_directions
    net = load_network(checkpoint)
    out = {}
    for name in seqs:
        seq = load_sequence(data, name, None)
        cfg = load_graph_config(default_graph_config(seq, data))
        row = {}
        for init in ("gt", "moving", "auto"):
            r = run_sequence(seq, "fused", model=net, graph_config=cfg, init=init)
            m = evaluate(seq.gt, r.trajectory, **up_directions(seq, r.stats["init"]["used"]))
            row[init] = {"t_rel_pct": m.t_rel_pct, "r_rel_deg_per_100m": m.r_rel_deg_per_100m,
                         "ate_4dof_m": m.ate_4dof_m, "init": r.stats["init"],
                         "by_start": errors_by_start(seq.gt.poses, r.trajectory.poses)}
        row["moving_over_gt"] = row["moving"]["t_rel_pct"] / row["gt"]["t_rel_pct"]
        out[name] = row
    return out


def tilt_error_deg(T_world_body: np.ndarray, T_world_body_gt: np.ndarray, gravity_world_gt: np.ndarray) -> float:
    """Angle (deg) between the up direction (-gravity) seen in the body frame by an estimate in the z-up world of
    `graph.initialization` and by the ground truth in its own world; yaw and position do not enter."""
    up_est = T_world_body[:3, :3].T @ np.array([0.0, 0.0, 1.0])
    up_gt = T_world_body_gt[:3, :3].T @ (-np.asarray(gravity_world_gt, float))
    cos = up_est @ up_gt / np.linalg.norm(up_gt)
    return float(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))))


def alignment_tilts(data: Path, seqs, checkpoint, windows_s, starts=ALIGN_STARTS) -> dict:
    """Per sequence and start frame: the tilt error and stated tilt sigma (deg) of `align_moving` over each window
    (s) of the network's relative poses, weighted as `OnlineVio` weights them (the checkpoint's fusion model)."""
    import dataclasses as dc

    from graph.imu import ImuBuffer
    from graph.initialization import _tangent_basis, align_moving
    from hybrid_vio.checkpoint import load_network
    from hybrid_vio.conventions import pose6_to_matrix, se3_inverse
    from hybrid_vio.datasets import load_sequence
    from hybrid_vio.fusion_noise import for_network
    from hybrid_vio.pipeline import default_graph_config, load_graph_config, run_sequence
    net = load_network(checkpoint)
    model = for_network(net)
    out = {}
    for name in seqs:
        seq = load_sequence(data, name, None)
        cfg = load_graph_config(default_graph_config(seq, data))
        cfg = dc.replace(cfg, init=dc.replace(cfg.init, moving_min_tilt_sigma_rad=1e-9))  # the sigma as computed
        net_run = run_sequence(seq, "network", model=net)
        imu = ImuBuffer(len(seq.imu.t_s) + 1)
        imu.add(seq.imu.t_s, seq.imu.accel_m_s2, seq.imu.gyro_rad_s)
        T_body_cam = se3_inverse(seq.calib.T_cam_imu)
        gravity = float(np.linalg.norm(seq.gravity_world_m_s2))
        period = float(np.median(np.diff(seq.cam_t_s)))
        rows = []
        for start in starts:
            for w in windows_s:
                idx = np.arange(start, start + max(int(round(w / period)), 2) + 1)
                pairs = idx[:-1]  # pair k: frame k -> k + 1
                if idx[-1] >= len(seq.cam_t_s):
                    continue
                row = {"start_frame": int(start), "window_s": float(w)}
                if not (np.isfinite(net_run.net_pose6[pairs]).all() and seq.imu_interval_valid[pairs].all()):
                    rows.append({**row, "skipped": "a pair without a measurement or with an IMU gap"})
                    continue
                rel = np.stack([pose6_to_matrix(net_run.net_pose6[k]) for k in pairs])
                cov = np.stack([np.diag(model.marginal_variance(net_run.net_var[k])[:3]) for k in pairs])
                a = align_moving(seq.cam_t_s[idx], rel, cov, imu, T_body_cam, cfg, gravity)
                if a.start is None:
                    rows.append({**row, "skipped": a.reason})
                    continue
                up = a.start.T_world_body[:3, :3].T @ np.array([0.0, 0.0, 1.0])
                B = _tangent_basis(up)  # the two tilt axes (the yaw prior is separate)
                sigma = np.degrees(np.sqrt(np.linalg.eigvalsh(B.T @ a.start.cov_pose[:3, :3] @ B)[-1]))
                rows.append({**row, "tilt_error_deg": tilt_error_deg(
                    a.start.T_world_body, seq.gt.poses[start] @ seq.calib.T_cam_imu, seq.gravity_world_m_s2),
                    "tilt_sigma_deg": float(sigma)})
        out[name] = rows
    return out


class _PushedFrame:
    """A measurement source that remembers the last frame it was asked for: the frame being pushed."""

    def __init__(self, source):
        self.source, self.k = source, -1

    def measure(self, k: int):
        self.k = k
        return self.source.measure(k)

    def __getattr__(self, name):  # the rest (report, counts) is the source's
        return getattr(self.source, name)


def relative_position_error_m(gt_poses: np.ndarray, est_poses: np.ndarray, first: int, k: int) -> float:
    """Position error (m) of the motion from frame first to frame k (poses (N, 4, 4), each in its own world)."""
    rel_gt = np.linalg.inv(gt_poses[first]) @ gt_poses[k]
    rel_est = np.linalg.inv(est_poses[first]) @ est_poses[k]
    return float(np.linalg.norm((np.linalg.inv(rel_gt) @ rel_est)[:3, 3]))


def provisional_estimates(data: Path, seqs, checkpoint) -> dict:
    """Per sequence, a fused run with a moving start and provisional estimates (see the module docstring)."""
    from hybrid_vio.checkpoint import load_network
    from hybrid_vio.datasets import load_sequence
    from hybrid_vio.pipeline import NetworkSource, default_graph_config, load_graph_config, run_sequence, \
        with_imu_gap_rule
    net = load_network(checkpoint)
    out = {}
    for name in seqs:
        seq = load_sequence(data, name, None)
        cfg = with_imu_gap_rule(load_graph_config(default_graph_config(seq, data)), seq)
        source = _PushedFrame(NetworkSource(net, seq, imu_gap_s=cfg.imu_gap_s))
        every, live, started, first_push = {}, set(), [], []

        def on_provisional(k, est, source=source, every=every, live=live, first_push=first_push):
            first_push[:] = first_push or [source.k]
            every[k] = est.T_world_body  # the last provisional estimate of frame k
            if k == source.k:
                live.add(k)

        r = run_sequence(seq, "fused", graph_config=cfg, source=source, init="moving", on_provisional=on_provisional,
                         on_frame=lambda k, _: started.append(k) if not started else None)
        lasting = r.stats["init"]["frames_before_start"]  # the start's first frame (those before it: back-filled)
        frames = sorted(k for k in live if k >= lasting)
        if not frames:
            out[name] = {"skipped": "no provisional estimate came live in the run the start aligned"}
            continue
        t = seq.cam_t_s
        gt_body = seq.gt.poses @ seq.calib.T_cam_imu
        final_body = r.trajectory.poses @ seq.calib.T_cam_imu
        prov_body = np.array(final_body)  # frames without a provisional estimate are not read
        prov_body[list(every)] = np.stack(list(every.values()))
        first, last = max(min(every), lasting), frames[-1]

        def tilts(poses):
            return [tilt_error_deg(poses[k], gt_body[k], seq.gravity_world_m_s2) for k in frames]

        start_s = float(t[started[0]] - t[0]) if started else None  # None: made at the stream's end
        out[name] = {"first_estimate_s": float(t[first_push[0]] - t[0]), "start_s": start_s,
                     "live_frames": len(frames), "distance_m": float(np.linalg.norm(
                         (np.linalg.inv(seq.gt.poses[first]) @ seq.gt.poses[last])[:3, 3])),
                     "tilt_deg": {"provisional": tilts(prov_body), "final": tilts(final_body)},
                     "position_error_m": {kind: relative_position_error_m(gt_body, poses, first, last)
                                          for kind, poses in (("provisional", prov_body), ("final", final_body))}}
    return out


def euroc_bias(clip: Path) -> dict:
    from hybrid_vio.datasets.euroc import load_euroc
    from hybrid_vio.metrics import evaluate
    from hybrid_vio.online import KnownStart
    from hybrid_vio.pipeline import default_graph_config, load_graph_config, run_sequence
    from hybrid_vio.reporting import up_directions
    seq = load_euroc(clip, with_images=False)
    cfg = load_graph_config(default_graph_config(seq))
    without_gt = dataclasses.replace(seq, gt=None, gt_states={})
    still_end = int(np.argmax(np.diff(seq.cam_t_s)))  # the last frame before the image gap
    T0 = seq.gt.poses[0] @ seq.calib.T_cam_imu
    p = (seq.gt.poses[:3] @ seq.calib.T_cam_imu)[:, :3, 3]
    t = seq.cam_t_s[:3]
    h1, h2 = t[1] - t[0], t[2] - t[0]
    v_parabola = (-(h1 + h2) / (h1 * h2)) * p[0] + (h2 / (h1 * (h2 - h1))) * p[1] - (h1 / (h2 * (h2 - h1))) * p[2]
    zero = KnownStart(T0, v_parabola, seq.gravity_world_m_s2, np.zeros(6), float(seq.cam_t_s[0]),
                      "ground-truth pose, velocity from positions, bias 0")
    runs = {"zero_bias": (seq, zero), "gt": (seq, "gt"), "static": (without_gt, "static")}
    out = {}
    for name, (s, init) in runs.items():
        r = run_sequence(s, "imu", graph_config=cfg, init=init)
        m = evaluate(seq.gt, r.trajectory, 2, **up_directions(seq, r.stats["init"]["used"])).as_dict()
        E = np.linalg.inv(np.linalg.inv(seq.gt.poses[0]) @ seq.gt.poses[still_end]) @ (
            np.linalg.inv(r.trajectory.poses[0]) @ r.trajectory.poses[still_end])
        out[name] = {"still_drift_m": float(np.linalg.norm(E[:3, 3])),
                     "still_s": float(seq.cam_t_s[still_end] - seq.cam_t_s[0]),
                     "ate_m": m["ate_m"] if s.gt is not None else None,
                     "ate_se3_m": m["ate_se3_m"], "ate_4dof_m": m["ate_4dof_m"], "init": r.stats["init"]}
    return out


def main(argv=None) -> int:
    from hybrid_vio.resources import user_checkpoint
    from hybrid_vio.threads import add_threads_argument, parse_args_setting_threads
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--data", default=str(DEFAULT_DATA), help="KITTI-layout folder (default: data/kitti_motion_6w)")
    parser.add_argument("--seqs", nargs="+", default=["07", "09", "10"])
    parser.add_argument("--checkpoint", default=str(DEFAULT_CHECKPOINT), type=user_checkpoint)
    parser.add_argument("--euroc", default=None, help="a EuRoC clip (e.g. ../shared/data/euroc/V1_01_clip)")
    parser.add_argument("--skip-kitti", action="store_true", help="only the EuRoC part")
    parser.add_argument("--by-start", action="store_true", help="also the errors by start frame, gt and moving")
    parser.add_argument("--align-windows", nargs="+", type=float, default=None, metavar="S",
                        help="only the alignment's tilt error for windows of S seconds (no runs, no --by-start)")
    parser.add_argument("--provisional", action="store_true",
                        help="only the moving start's provisional estimates (one run per sequence)")
    parser.add_argument("--json", action="store_true")
    add_threads_argument(parser, default=THREADS)
    args = parse_args_setting_threads(parser, argv)
    logging.basicConfig(level=logging.ERROR)
    from hybrid_vio.errors import HybridVioError
    report = {}
    try:
        if args.align_windows:
            report["alignment"] = alignment_tilts(Path(args.data), args.seqs, args.checkpoint, args.align_windows)
        elif args.skip_kitti:
            pass
        elif args.provisional:
            report["provisional"] = provisional_estimates(Path(args.data), args.seqs, args.checkpoint)
        else:
            report["kitti"] = kitti_modes(Path(args.data), args.seqs, args.checkpoint)
        if args.euroc:
            report["euroc"] = euroc_bias(Path(args.euroc))
    except HybridVioError as err:
        print(f"init_modes: {err}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps(report))
        return 0
    if "kitti" in report:
        print(f"fused, {args.data}: t_rel % / r_rel deg/100 m / 4-DoF ATE m")
        print(f"{'seq':<5}{'--init gt':>24}{'--init moving':>24}{'moving/gt':>11}  moving start; auto chose")
        for name, row in report["kitti"].items():
            g, m = row["gt"], row["moving"]
            print(f"{name:<5}{g['t_rel_pct']:>10.2f} / {g['r_rel_deg_per_100m']:.2f} / {g['ate_4dof_m']:<5.2f}"
                  f"{m['t_rel_pct']:>10.2f} / {m['r_rel_deg_per_100m']:.2f} / {m['ate_4dof_m']:<5.2f}"
                  f"{row['moving_over_gt']:>11.2f}  "
                  f"{m['init']['frames_before_start']} frames before it, {m['init']['how']}; "
                  f"auto: {row['auto']['init']['used']}")
        ratios = [row["moving_over_gt"] for row in report["kitti"].values()]
        print(f"mean t_rel: gt {np.mean([r['gt']['t_rel_pct'] for r in report['kitti'].values()]):.2f}, moving "
              f"{np.mean([r['moving']['t_rel_pct'] for r in report['kitti'].values()]):.2f}; worst ratio "
              f"{max(ratios):.2f}")
        if args.by_start:
            print(f"{BY_START_WINDOW}-frame relative motions by start frame: rotation error deg / translation error %")
            for name, row in report["kitti"].items():
                for g, m in zip(row["gt"]["by_start"], row["moving"]["by_start"]):
                    print(f"  {name} frames {g['frames'][0]:>4}-{g['frames'][1]:<4}  gt {g['rot_deg']:.2f} / "
                          f"{g['trans_pct']:.2f}   moving {m['rot_deg']:.2f} / {m['trans_pct']:.2f}")
    if "alignment" in report:
        print("moving-start alignment: tilt error deg (stated tilt sigma deg) by window, per start frame")
        for name, rows in report["alignment"].items():
            for start in dict.fromkeys(r["start_frame"] for r in rows):
                cells = "  ".join(f"{r['window_s']:g} s " + (
                    "skipped" if "skipped" in r else f"{r['tilt_error_deg']:.2f} ({r['tilt_sigma_deg']:.2f})")
                    for r in rows if r["start_frame"] == start)
                print(f"  {name} frame {start:>4}  {cells}")
    if "provisional" in report:
        print("moving start with provisional estimates: first estimate (s into the stream), tilt error deg mean / max"
              " over the live provisional frames, position error m at the last one (motion from the first "
              "provisional frame); provisional vs the estimates that supersede them")
        for name, row in report["provisional"].items():
            if "skipped" in row:
                print(f"  {name}: skipped, {row['skipped']}")
                continue
            tilt, pos = row["tilt_deg"], row["position_error_m"]
            start = "at the stream's end" if row["start_s"] is None else f"{row['start_s']:.1f} s"
            print(f"  {name}  first estimate {row['first_estimate_s']:.1f} s (start {start}), "
                  f"{row['live_frames']} live frames; tilt provisional {np.mean(tilt['provisional']):.2f} / "
                  f"{np.max(tilt['provisional']):.2f}, final {np.mean(tilt['final']):.2f} / "
                  f"{np.max(tilt['final']):.2f}; position error over {row['distance_m']:.0f} m: provisional "
                  f"{pos['provisional']:.2f}, final {pos['final']:.2f}")
    if "euroc" in report:
        print(f"EuRoC {args.euroc}: drift over the still stretch and ATE")
        for name, row in report["euroc"].items():
            ate = "-" if row["ate_m"] is None else f"{row['ate_m']:.2f}"
            print(f"  {name:<13} drift {row['still_drift_m']:7.3f} m in {row['still_s']:.1f} s, ATE {ate:>7} m, "
                  f"ATE SE(3)-aligned {row['ate_se3_m']:.2f} m, 4-DoF {row['ate_4dof_m']:.2f} m  "
                  f"({row['init']['how']})")
    return 0


if __name__ == "__main__":
    from hybrid_vio.cli import exit_code
    sys.exit(exit_code("init_modes.py", main))
