"""Frames per second of the synthetic renderer and of the whole generator, on ONE core, against baselines measured
in the same run (half and double resolution; the machine is shared, so compare figures of one run only).

    python benchmarks/render.py                       # timings
    python benchmarks/render.py --gallery docs/images # also one picture per hard condition (PNG)

Rendering alone: `Renderer.render` of consecutive frames of a car sequence (wall-clock and process CPU time).
Whole generator: `generate_sequence` into a temporary folder (motion, world, IMU, rendering, image formation, PNG
and KITTI-layout writes), frames / elapsed seconds.
"""
from __future__ import annotations

import os
import sys

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("MKL_NUM_THREADS", "1")

import argparse  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import cv2  # noqa: E402
import numpy as np  # noqa: E402

from hybrid_vio.conventions import se3_inverse  # noqa: E402
from hybrid_vio.synthetic import conditions as cnd  # noqa: E402
from hybrid_vio.synthetic.config import (CameraConfig, ConditionsConfig, MotionConfig, SequenceConfig,  # noqa: E402
                                         SyntheticDatasetConfig, WorldConfig)
from hybrid_vio.synthetic.generate import _renderer, generate_sequence, kitti_extrinsic  # noqa: E402
from hybrid_vio.synthetic.motion import car_motion  # noqa: E402
from hybrid_vio.synthetic.render import intrinsics_from_fov  # noqa: E402
from hybrid_vio.synthetic.world import FlatGround, build_world  # noqa: E402


def one_core() -> str:
    cv2.setNumThreads(1)
    if hasattr(os, "sched_setaffinity"):
        cpu = min(os.sched_getaffinity(0))
        os.sched_setaffinity(0, {cpu})
        return f"pinned to CPU {cpu}"
    return "not pinned (no sched_setaffinity)"


def scene(seed: int = 7, duration_s: float = 60.0):
    """A car motion, the world along it and the camera poses at 10 Hz (render frame)."""
    cam_cfg = CameraConfig()
    T_body_cam = se3_inverse(kitti_extrinsic(cam_cfg.extrinsic))
    rng = np.random.default_rng(seed)
    motion = car_motion(duration_s, MotionConfig(), rng, body_height_m=cam_cfg.camera_height_m - T_body_cam[2, 3])
    path = motion.position(np.arange(motion.t_start_s, motion.t_end_s, 0.1))
    path[:, 2] = 0.0
    world = build_world(path, WorldConfig(), rng, ground=FlatGround())
    t = np.arange(0.0, duration_s, 0.1)
    return motion, world, motion.pose(t) @ T_body_cam, T_body_cam


def time_render(world, poses, width, height, cond: ConditionsConfig, frames: int) -> tuple[float, float]:
    """(frames/s wall clock, frames/s of process CPU time) of rendering `frames` consecutive poses."""
    renderer = _renderer(world, intrinsics_from_fov(width, height, 81.6), cond, 150.0, np.random.default_rng(0))
    renderer.render(poses[0])  # warm up (texture atlas is built in the constructor)
    wall, cpu = time.perf_counter(), time.process_time()
    for k in range(frames):
        renderer.render(poses[k % len(poses)])
    return frames / (time.perf_counter() - wall), frames / (time.process_time() - cpu)


def time_generator(width: int, height: int, duration_s: float) -> tuple[float, float]:
    """(frames/s wall clock, frames/s of process CPU time) of writing one clear-day car sequence."""
    ds = SyntheticDatasetConfig(sequences=(SequenceConfig(name="00", seed=5, duration_s=duration_s),),
                                camera=CameraConfig(width=width, height=height))
    with tempfile.TemporaryDirectory() as tmp:
        start, cpu = time.perf_counter(), time.process_time()
        summary = generate_sequence(tmp, ds.sequences[0], ds, progress=False)
        return summary["frames"] / (time.perf_counter() - start), summary["frames"] / (time.process_time() - cpu)


# ---------------------------------------------------------------- gallery
GALLERY = {
    "clear": ConditionsConfig(),
    "overcast": ConditionsConfig(light="overcast"),
    "low_light": ConditionsConfig(light="low_light"),
    "wet_ground": ConditionsConfig(wet_ground=True),
    "overcast_wet": ConditionsConfig(light="overcast", wet_ground=True),
    "low_texture": ConditionsConfig(low_texture=True),
    "motion_blur": ConditionsConfig(motion_blur_exposure_s=0.06),
}


def _label(image: np.ndarray, text: str, scale: int = 3) -> np.ndarray:
    big = cv2.resize(image, None, fx=scale, fy=scale, interpolation=cv2.INTER_NEAREST)
    big = cv2.cvtColor(big, cv2.COLOR_GRAY2BGR)
    (w, h), _ = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, 0.5, 1)
    cv2.rectangle(big, (0, 0), (w + 10, h + 10), (0, 0, 0), -1)
    cv2.putText(big, text, (5, h + 4), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1, cv2.LINE_AA)
    return big


def gallery(out_dir: Path, frame: int | None = None) -> list[Path]:
    """One PNG per hard condition of the same frame (and strips for flicker and dropped frames, plots for the IMU
    gaps and timestamp jitter). Returns the paths written."""
    out_dir.mkdir(parents=True, exist_ok=True)
    cam_cfg = CameraConfig()
    motion, world, poses, T_body_cam = scene(seed=3, duration_s=30.0)
    if frame is None:  # the fastest frame (motion blur shows best)
        speeds = np.linalg.norm(motion.velocity(np.arange(len(poses) - 3) * 0.1), axis=1)
        frame = int(np.argmax(speeds))
    path_xy = motion.position(np.arange(motion.t_start_s, motion.t_end_s, 0.1))
    path_xy[:, 2] = 0.0
    low_world = build_world(path_xy, WorldConfig(), np.random.default_rng(7), ground=FlatGround(), low_texture=True)
    written = []

    def render(cond, k, gain=1.0):
        r = _renderer(low_world if cond.low_texture else world, intrinsics_from_fov(cam_cfg.width, cam_cfg.height, cam_cfg.hfov_deg), cond, 150.0,
                      np.random.default_rng(1))
        tk = k * 0.1
        offsets = np.linspace(-0.5, 0.5, cond.motion_blur_samples) * cond.motion_blur_exposure_s \
            if cond.motion_blur_exposure_s > 0 else np.zeros(1)
        rad = np.mean([r.render(T) for T in motion.pose(tk + offsets) @ T_body_cam], axis=0)
        return cnd.form_image(rad.astype(np.float32), cond, np.random.default_rng(k), gain)

    for name, cond in GALLERY.items():
        path = out_dir / f"synthetic_{name}.png"
        cv2.imwrite(str(path), _label(render(cond, frame), f"{name.replace('_', ' ')} (frame {frame})"))
        written.append(path)
    # exposure flicker: three consecutive frames with their drawn gains
    gains = cnd.flicker_gains(200, 0.25, np.random.default_rng(4))[100:103]
    strip = np.concatenate([_label(render(ConditionsConfig(exposure_flicker=0.25), frame + i, g),
                                   f"flicker: frame {frame + i}, gain {g:.2f}") for i, g in enumerate(gains)], axis=0)
    written.append(out_dir / "synthetic_exposure_flicker.png")
    cv2.imwrite(str(written[-1]), strip)
    # dropped frames: the frame whose file is missing is shown crossed out
    tiles = []
    for i in range(3):
        gray = render(ConditionsConfig(), frame + i)
        if i == 1:
            gray = (gray * 0.35).astype(np.uint8)
        im = _label(gray, f"frame {frame + i}" + (" DROPPED (no image file)" if i == 1 else ""))
        if i == 1:
            cv2.line(im, (0, 0), (im.shape[1], im.shape[0]), (0, 0, 255), 3)
            cv2.line(im, (0, im.shape[0]), (im.shape[1], 0), (0, 0, 255), 3)
        tiles.append(im)
    written.append(out_dir / "synthetic_dropped_frames.png")
    cv2.imwrite(str(written[-1]), np.concatenate(tiles, axis=0))
    written += _fault_plots(out_dir)
    return written


def _fault_plots(out_dir: Path) -> list[Path]:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from hybrid_vio.synthetic.config import ImuConfig
    from hybrid_vio.synthetic.imu_sim import simulate_imu

    rng = np.random.default_rng(9)
    motion = car_motion(40.0, MotionConfig(), rng)
    n = 301
    row_t = np.arange((n - 1) * 10 + 1) * 0.01
    imu = simulate_imu(motion, row_t, np.array([0.0, 0.0, -ImuConfig().gravity_m_s2]), ImuConfig(), rng)
    valid = cnd.imu_gaps(n, 0.1, 8.0, (0.5, 2.0), np.random.default_rng(2))
    rows = cnd.fill_imu_gaps(imu.rows(), valid, 10)
    fig, ax = plt.subplots(figsize=(8, 2.6), dpi=100)
    ax.plot(row_t, imu.gyro_rad_s[:, 2], color="0.7", lw=1, label="measured (before the fault)")
    ax.plot(row_t, rows[:, 5], color="C0", lw=1, label="written to imu/NN.mat")
    for k in np.flatnonzero(valid == 0):
        ax.axvspan(k * 0.1, (k + 1) * 0.1, color="C3", alpha=0.25, lw=0)
    ax.set_xlabel("time (s)")
    ax.set_ylabel("gyro z (rad/s)")
    ax.set_title("IMU gaps: intervals with frame_valid = 0 (red), rows inside filled by a straight line")
    ax.legend(loc="upper right", fontsize=7)
    fig.tight_layout()
    paths = [out_dir / "synthetic_imu_gaps.png"]
    fig.savefig(paths[-1])
    plt.close(fig)

    t = np.arange(200) * 0.1
    j = cnd.jitter_times(t, 0.003, np.random.default_rng(3))
    fig, ax = plt.subplots(figsize=(8, 2.6), dpi=100)
    ax.plot(t[1:], np.diff(j) * 1e3, ".-", lw=0.8, ms=3, label="times.txt step (jitter 3 ms)")
    ax.axhline(100.0, color="k", lw=0.8, label="true frame period")
    ax.set_xlabel("time (s)")
    ax.set_ylabel("step (ms)")
    ax.set_title("Timestamp jitter: images at true times, times.txt jittered")
    ax.legend(loc="upper right", fontsize=7)
    fig.tight_layout()
    paths.append(out_dir / "synthetic_timestamp_jitter.png")
    fig.savefig(paths[-1])
    plt.close(fig)
    return paths


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--frames", type=int, default=300, help="frames rendered per timing")
    parser.add_argument("--generator-seconds", type=float, default=20.0, help="length of the generated sequence")
    parser.add_argument("--gallery", type=Path, help="also write one picture per hard condition here")
    parser.add_argument("--gallery-only", action="store_true", help="skip the timings")
    args = parser.parse_args(argv)
    if args.gallery_only:
        for path in gallery(args.gallery or Path("docs/images")):
            print(f"wrote {path}")
        return
    print(f"one core: {one_core()}; load average {os.getloadavg()[0]:.2f} (machine shared: compare within this run)")
    default = CameraConfig()
    _, world, poses, _ = scene()
    sizes = [(default.width // 2, default.height // 2, "half"), (default.width, default.height, "DEFAULT"),
             (default.width * 2, default.height * 2, "double")]
    print(f"{'resolution':>16} {'condition':>14} {'render fps (wall)':>18} {'render fps (cpu)':>17}")
    for w, h, tag in sizes:
        for cname, cond in (("clear", ConditionsConfig()), ("wet", ConditionsConfig(wet_ground=True))):
            wall, cpu = time_render(world, poses, w, h, cond, args.frames)
            print(f"{f'{h}x{w} {tag}':>16} {cname:>14} {wall:18.1f} {cpu:17.1f}")
    for w, h, tag in sizes[:2]:
        wall, cpu = time_generator(w, h, args.generator_seconds)
        print(f"whole generator {h}x{w} {tag}: {wall:.1f} frames/s wall, {cpu:.1f} frames/s cpu (motion, world, "
              "IMU, render, noise, PNG and KITTI files)")
    if args.gallery:
        for path in gallery(args.gallery):
            print(f"wrote {path}")


if __name__ == "__main__":
    from hybrid_vio.cli import exit_code
    sys.exit(exit_code("render.py", main))
