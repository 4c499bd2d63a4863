"""How long the moving start's alignment (`graph.initialization.align_moving`) takes for N relative poses.

The start aligns the last `init.moving_window_s` of frames with the IMU (KITTI: 20 s, about 200 frames) once, in
the push that makes the start; a refused alignment is tried again later over the grown run. The figure to hold it
against is the frame period: an alignment longer than it stalls a live stream. The motion is exact (a gtsam
constant-twist drive at 6 m/s, turning, 200 Hz IMU, frames at 10 Hz), so nothing is read from disk; each figure is
the median over the repeats, after one warm-up. The QR that dominates runs in numpy's BLAS, whose threads
`--threads` sets (as every command's; numpy is imported only after that): with a busy neighbour, two BLAS threads
on two cores can be many times slower than one.

    python benchmarks/alignment_speed.py [--frames 20 50 100 200] [--repeats 5] [--threads N]
"""
from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

FRAME_PERIOD_S = 0.1
IMU_RATE_HZ = 200.0
GRAVITY_M_S2 = 9.81


def drive(duration_s: float):
    """Frame times (K,), IMU buffer, camera-into-body T_body_cam (4, 4) and a T_world_cam(t) of an exact drive."""
    import gtsam
    import numpy as np

    from graph.imu import ImuBuffer
    T_body_cam = gtsam.Pose3(gtsam.Rot3(np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])),
                             np.array([0.3, -0.1, 0.2])).matrix()
    scenario = gtsam.ConstantTwistScenario(np.array([0.02, -0.01, 0.25]), np.array([6.0, 0.0, 0.1]))
    runner = gtsam.ScenarioRunner(scenario, gtsam.PreintegrationCombinedParams.MakeSharedU(GRAVITY_M_S2),
                                  1.0 / IMU_RATE_HZ, gtsam.imuBias.ConstantBias())
    t_imu = np.arange(0.0, duration_s + 0.1, 1.0 / IMU_RATE_HZ)
    imu = ImuBuffer()
    imu.add(t_imu, np.array([runner.actualSpecificForce(t) for t in t_imu]),
            np.array([scenario.omega_b(t) for t in t_imu]))
    frames = 0.0013 + np.arange(int(duration_s / FRAME_PERIOD_S)) * FRAME_PERIOD_S
    return frames, imu, T_body_cam, lambda t: scenario.pose(float(t)).matrix() @ T_body_cam


def time_alignment(n: int, repeats: int) -> float:
    """Median seconds of one alignment of n relative poses."""
    import numpy as np

    from graph.config import EstimatorConfig
    from graph.initialization import align_moving
    frames, imu, T_body_cam, T_world_cam = drive((n + 2) * FRAME_PERIOD_S)
    t = frames[:n + 1]
    rel = np.stack([np.linalg.inv(T_world_cam(a)) @ T_world_cam(b) for a, b in zip(t[:-1], t[1:])])
    cov = np.tile(np.eye(3) * 0.03 ** 2, (n, 1, 1))
    config = EstimatorConfig()
    times = []
    for _ in range(repeats + 1):
        start = time.perf_counter()
        if align_moving(t, rel, cov, imu, T_body_cam, config, GRAVITY_M_S2).start is None:
            raise RuntimeError("the exact drive's alignment was refused")
        times.append(time.perf_counter() - start)
    return statistics.median(times[1:])


def main(argv=None) -> int:
    from hybrid_vio.cli import positive_int
    from hybrid_vio.threads import add_threads_argument, default_threads, parse_args_setting_threads
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--frames", type=positive_int, nargs="+", default=[20, 50, 100, 200],
                        help="numbers of relative poses to align")
    parser.add_argument("--repeats", type=positive_int, default=5)
    add_threads_argument(parser, torch=False)
    args = parse_args_setting_threads(parser, argv)
    threads = args.threads or default_threads()
    print(f"align_moving, exact drive, median of {args.repeats}, {threads} BLAS thread(s); frame period "
          f"{1000 * FRAME_PERIOD_S:.0f} ms")
    for n in args.frames:
        s = time_alignment(n, args.repeats)
        print(f"  {n:>4} relative poses ({n * FRAME_PERIOD_S:5.1f} s): {1000 * s:7.1f} ms = "
              f"{s / FRAME_PERIOD_S:.2f} frame periods")
    return 0


if __name__ == "__main__":
    from hybrid_vio.cli import exit_code
    sys.exit(exit_code("alignment_speed.py", main))
