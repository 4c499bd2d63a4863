"""README's "Live use" loop, runnable: a recorded sequence streamed through `hybrid_vio.OnlineVio` as a robot's
driver would deliver it.

IMU samples and camera images are merged by arrival time (each image arrives `--latency-s` after it was taken, as
a camera driver delivers it) and pushed one by one with `push_imu` / `push_image`; nothing of the ground truth goes
in (`init="auto"` by default: a still or a moving start). Every `--print-every`-th estimate is printed as it comes
(time since the first frame); with `--provisional`, a moving start's provisional estimates too (marked so), which
are not scored: at the end, where the sequence has ground truth, the online trajectory is scored as `hybrid-vio
evaluate` scores one (devkit t_rel where the path is long enough; ATE after SE(3) alignment, the start being in its
own world). With `--restart-on-divergence` a graph that diverges is let go and the stream starts again in a new
world (`OnlineVio(restart_on_divergence=True)`); a start refused while it waits (`StartRefused`) is tried again with
the next frames, and each world is scored on its own.

Usage:
    python examples/stream_sequence.py --data ../shared/data/euroc/V1_01_clip
    python examples/stream_sequence.py --data data/kitti_motion_6w --seq 07 --checkpoint ema_vio_kitti_motion.pt
    python examples/stream_sequence.py --data data/kitti_motion_6w --seq 07 --checkpoint ema_vio_kitti_motion.pt \
        --provisional
    python examples/stream_sequence.py --data data/kitti_motion_6w --seq 07 --checkpoint ema_vio_kitti_motion.pt \
        --lose-every 10
    python examples/stream_sequence.py --data ../shared/data/euroc/V1_01_clip --stamp-ahead 100 1000
    python examples/stream_sequence.py --data ../shared/data/euroc/V1_01_clip --checkpoint ema_vio_synthetic.pt \
        --graph-config FILE --restart-on-divergence
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

if __name__ == "__main__":  # BLAS reads its thread count once, when numpy loads: set it from --threads first
    from hybrid_vio.threads import early_threads_from_argv
    early_threads_from_argv(sys.argv[1:])

import numpy as np  # noqa: E402

from hybrid_vio import OnlineVio  # noqa: E402
from hybrid_vio.errors import HybridVioError, StartRefused  # noqa: E402


def sensor_stream(seq, latency_s: float):
    """(arrival time s, 'imu', sample index) and (arrival time s, 'image', frame index) of a loaded sequence, in
    arrival order; an IMU sample arrives at its own time, an image latency_s after its time."""
    events = [(float(t), 0, "imu", i) for i, t in enumerate(seq.imu.t_s)]
    events += [(float(t) + latency_s, 1, "image", k) for k, t in enumerate(seq.cam_t_s)]
    return [(t, kind, index) for t, _, kind, index in sorted(events)]


def stream(seq, vio: OnlineVio, latency_s: float = 0.02, lose_every: int = 0,
           stamp_ahead: tuple[int, float] | None = None) -> dict:
    """Push every event of `sensor_stream` into vio, then finalize it. An image that cannot be read, or that vio
    refuses (its time left free), is a lost frame (pushed as None), as a driver's would be and as `hybrid-vio run`
    takes it; any other refusal (a still start asked for on a moving start) ends the stream. lose_every N > 0: every
    N-th image (frames N-1, 2N-1, ...) is pushed as lost too, as by a driver that drops frames. stamp_ahead (K, S):
    image K is pushed stamped S seconds after its time, as by a camera clock that jumps once. After a restart
    (restart_on_divergence), a refused start is printed once per world and the stream goes on (`pushed`). Returns
    {world: why its start was last refused} of the worlds that waited so."""
    imu, waits = seq.imu, {}
    for _, kind, i in sensor_stream(seq, latency_s):
        if kind == "imu":
            pushed(vio, waits, vio.push_imu, imu.t_s[i], imu.accel_m_s2[i], imu.gyro_rad_s[i])
            continue
        if lose_every and i % lose_every == lose_every - 1:
            pushed(vio, waits, vio.push_image, seq.cam_t_s[i], None)
            continue
        try:
            image = seq.images.read(i) if seq.images.has(i) else None
        except HybridVioError as err:
            print(f"stream_sequence: frame {i} unreadable, pushed as lost: {err}", file=sys.stderr)
            image = None
        taken = vio.counts["frames"]
        t_s = seq.cam_t_s[i] + (stamp_ahead[1] if stamp_ahead is not None and i == stamp_ahead[0] else 0.0)
        try:
            pushed(vio, waits, vio.push_image, t_s, image)
        except HybridVioError as err:
            if vio.counts["frames"] != taken:  # the frame was taken: a refusal of the stream (its start), not of it
                raise
            print(f"stream_sequence: frame {i} refused, pushed as lost: {err}", file=sys.stderr)
            pushed(vio, waits, vio.push_image, seq.cam_t_s[i], None)
    pushed(vio, waits, vio.finalize)
    return waits


def pushed(vio, waits: dict, call, *args) -> None:
    """call(*args) (a push, or finalize); a StartRefused while a restart waits for its start is printed, once per
    world, kept in waits ({world: why}), and let pass: the next frames try again (a still start may come where
    the vehicle stops)."""
    try:
        call(*args)
    except StartRefused as err:
        if not getattr(vio, "restarts", 0) or vio.estimator is not None:
            raise
        if vio.restarts not in waits:
            print(f"stream_sequence: world {vio.restarts} waits for a start: {err}", file=sys.stderr)
        waits[vio.restarts] = str(err)


def online_trajectory(seq, history):
    """The online estimates of `history` as a Trajectory of T_world_cam at their frames' times, and those frames'
    indices (frames before the start have none)."""
    from hybrid_vio.trajectory import Trajectory
    frames = np.searchsorted(seq.cam_t_s, [e.t_s for e in history])
    return Trajectory(seq.cam_t_s[frames], np.stack([e.T_world_cam for e in history])), frames


def main(argv=None) -> int:
    from hybrid_vio.checkpoint import load_network
    from hybrid_vio.cli import non_negative_float, positive_int
    from hybrid_vio.datasets import load_sequence
    from hybrid_vio.pipeline import default_graph_config
    from hybrid_vio.resources import user_checkpoint, user_config
    from hybrid_vio.threads import add_threads_argument, parse_args_setting_threads

    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--data", required=True, help="a KITTI-layout folder or a EuRoC sequence folder")
    p.add_argument("--seq", default=None, help="sequence name (KITTI layout)")
    p.add_argument("--checkpoint", default=None, type=user_checkpoint, help="network checkpoint (none: IMU only)")
    p.add_argument("--graph-config", default=None, type=user_config,
                   help="estimator YAML (default: the one that fits the sequence's IMU, as `run` picks it)")
    p.add_argument("--init", default="auto", choices=("auto", "static", "moving"),
                   help="how the stream starts without ground truth (default auto)")
    p.add_argument("--latency-s", type=non_negative_float, default=0.02,
                   help="how long after its time an image arrives (default 0.02 s)")
    p.add_argument("--print-every", type=positive_int, default=50,
                   help="print every N-th estimate (from the first; default 50)")
    p.add_argument("--lose-every", type=int, default=0, metavar="N",
                   help="push every N-th image as lost (None), as a driver that drops frames (default 0: none)")
    p.add_argument("--stamp-ahead", nargs=2, type=float, default=None, metavar=("FRAME", "SECONDS"),
                   help="push image FRAME stamped SECONDS after its time, as a camera clock that jumps once")
    p.add_argument("--provisional", action="store_true",
                   help="estimates from a provisional graph while a moving start waits for its window")
    p.add_argument("--restart-on-divergence", action="store_true",
                   help="a graph that diverges is let go and the stream starts again, in a new world (needs "
                        "--checkpoint: as `run`, fused mode only)")
    add_threads_argument(p)
    args = parse_args_setting_threads(p, argv)
    if args.lose_every < 0:
        p.error(f"--lose-every must be >= 0, got {args.lose_every}")
    if args.restart_on_divergence and not args.checkpoint:
        from hybrid_vio.pipeline import RESTART_NEEDS_FUSED
        p.error(f"--restart-on-divergence needs --checkpoint: {RESTART_NEEDS_FUSED}")
    stamp_ahead = None
    if args.stamp_ahead is not None:
        frame, ahead_s = args.stamp_ahead
        if not (frame.is_integer() and frame >= 0 and np.isfinite(ahead_s)):
            p.error(f"--stamp-ahead takes a frame number >= 0 and a finite time in s, got {args.stamp_ahead}")
        stamp_ahead = (int(frame), ahead_s)
    try:
        net = load_network(args.checkpoint) if args.checkpoint else None
        data = Path(args.data)
        seq = load_sequence(data, args.seq, None, net.cfg.visual.image_channels if net else 1)
        if seq.imu is None or seq.images is None:
            raise HybridVioError(f"sequence {seq.name} needs IMU and images to be streamed", path=data)
        if stamp_ahead is not None and stamp_ahead[0] >= len(seq):
            p.error(f"--stamp-ahead: frame {stamp_ahead[0]} is beyond the {len(seq)} frames of {seq.name}")
        seen, provisional = [], []  # the estimates that count, and the provisional ones they supersede

        def publish(est):
            (seen if est.initialized else provisional).append(est)
            if (len(seen) + len(provisional) - 1) % args.print_every == 0:
                sigma_m = np.sqrt(np.diag(est.cov_pose)[3:]) if est.cov_pose is not None else np.full(3, np.nan)
                xyz = " ".join(f"{v:8.2f}" for v in est.T_world_cam[:3, 3])
                tag = "" if est.initialized else "  (provisional)"
                print(f"{est.t_s - seq.cam_t_s[0]:7.2f} s  camera at [{xyz}] m  +- {sigma_m.round(2)} m{tag}")

        vio = OnlineVio(net, T_cam_imu=seq.calib.T_cam_imu,
                        graph_config=args.graph_config or str(default_graph_config(seq, data)), init=args.init,
                        gravity_m_s2=float(np.linalg.norm(seq.gravity_world_m_s2)), imu_period_s=seq.imu_period_s,
                        on_estimate=publish, provisional=args.provisional,
                        restart_on_divergence=args.restart_on_divergence)
        waits = stream(seq, vio, args.latency_s, args.lose_every, stamp_ahead)
    except HybridVioError as err:
        print(f"stream_sequence: error: {err}", file=sys.stderr)
        return 2
    for ended in vio.worlds_let_go:
        print(f"world {ended.world} start: {ended.init_used} - {ended.init_message}; ended: {ended.why}")
    if not vio.restarts:
        print(f"start: {vio.init_used} - {vio.init_message}")
    else:  # the last world: started, or what kept it from starting
        print(f"world {vio.restarts} start: {vio.init_used or 'none'} - "
              f"{vio.init_message or waits.get(vio.restarts, 'the stream ended first')}")
    print(f"{len(seen)} estimates for {len(seq)} frames ({len(provisional)} provisional before the start); input "
          f"counts: {vio.counts}")
    if seq.gt is not None:
        starts = [w.init_used for w in vio.worlds_let_go] + [vio.init_used]
        for world, start in enumerate(starts):  # one world without restarts; each scored on its own
            mine = [e for e in seen if e.world == world]
            if len(mine) > 1:
                print(("" if not vio.restarts else f"world {world}: ") + score(seq, mine, start))
    return 0


def score(seq, estimates, start: str) -> str:
    """The online estimates of one world against the ground truth of their frames, after a `start` start."""
    from hybrid_vio.metrics import evaluate
    from hybrid_vio.reporting import up_directions
    from hybrid_vio.trajectory import Trajectory
    est, frames = online_trajectory(seq, estimates)
    gt = Trajectory(seq.gt.t_s[frames], seq.gt.poses[frames])
    m = evaluate(gt, est, **up_directions(seq, start))
    devkit = f"t_rel {m.t_rel_pct:.2f} %, r_rel {m.r_rel_deg_per_100m:.2f} deg/100 m, " if m.segments else ""
    four_dof = f", {m.ate_4dof_m:.3f} m 4-DoF" if np.isfinite(m.ate_4dof_m) else ""
    return f"against the ground truth: {devkit}ATE {m.ate_se3_m:.3f} m SE(3)-aligned{four_dof}"


if __name__ == "__main__":
    raise SystemExit(main())
