"""Whole sequences and datasets in the KITTI odometry layout (`hybrid_vio.datasets.kitti.write_kitti_sequence`).

Synthetic sequences: seeded motion of the IMU body in a z-up world, a world built along its path, images rendered
at the camera poses `T_world_body @ T_body_cam` at t_k = k * frame_period_s, IMU rows at r * frame_period_s / 10
(10 rows per frame, image k at row 10 k: nominal timing, exact by construction). Poses are written as KITTI does:
T_cam0_0^-1 T_world_cam_k (world = camera 0 at frame 0), with gravity in that frame in calib.yaml.

KITTI motion: images rendered at the real ground-truth poses of camera 0 (poses/NN.txt, written back unchanged),
paired with the real IMU file of the sequence when there is one, else with a simulated IMU on the real IMU's clock
and in its data frame (both get the real timing and rotation correction in calib.yaml).

Also written: `sequences/NN/truth.npz` (t_true_s (N,) true camera times; velocity_world_m_s (N, 3) of the IMU origin
in the world frame of poses/NN.txt; imu_t_s (M,), accel_bias_m_s2, gyro_bias_rad_s (M, 3) of the simulated IMU rows,
empty for a real IMU; dropped (N,) bool; frame_valid (N-1,) uint8) and `generation.json` at the root (configs and a
summary per sequence).
"""
from __future__ import annotations

import dataclasses
import logging
import time
from pathlib import Path
from typing import Callable, Iterator

import numpy as np
import scipy.io
from scipy.ndimage import gaussian_filter1d
from scipy.spatial.transform import Rotation

from hybrid_vio.config import to_dict
from hybrid_vio.conventions import make_transform, se3_inverse, so3_exp
from hybrid_vio.io_utils import ascii_digits
from hybrid_vio.datasets.kitti import (KittiImuTiming, calib_path, default_imu_timing_file, kitti_calibration,
                                       load_imu_timing, write_kitti_sequence)
from hybrid_vio.errors import HybridVioError
from hybrid_vio.formats import read_kitti_poses
from hybrid_vio.io_utils import atomic_write, write_json
from hybrid_vio.progress import progress_bar, progress_iter
from hybrid_vio.sequence import Calibration, CameraIntrinsics
from hybrid_vio.synthetic import conditions as cnd
from hybrid_vio.synthetic.config import (ConditionsConfig, ImuConfig, KittiMotionConfig, SequenceConfig,
                                         SyntheticDatasetConfig, WorldConfig)
from hybrid_vio.synthetic.imu_sim import SimulatedImu, simulate_imu
from hybrid_vio.synthetic.motion import generate_motion, trajectory_motion
from hybrid_vio.synthetic.render import Renderer, intrinsics_from_fov, scale_intrinsics
from hybrid_vio.synthetic.world import FlatGround, PathGround, build_world

ROWS_PER_FRAME = 10
# render frame (x forward, y left, z up) from the KITTI world = camera 0 at frame 0 (x right, y down, z forward)
R_RENDER_KITTI = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
T_RENDER_KITTI = make_transform(R_RENDER_KITTI, np.zeros(3))
KITTI_CAMERA_HEIGHT_M = 1.65
GT_POSITION_SMOOTHING_FRAMES = 1.0  # see _imu_body_motion
GT_ROTATION_SMOOTHING_FRAMES = 0.6  # see _imu_body_motion
_EXTRINSIC_SEQ = {"kitti_2011_09_30": "05", "kitti_2011_10_03": "00"}

logger = logging.getLogger(__name__)


def kitti_extrinsic(name: str) -> np.ndarray:
    """T_cam_imu (4, 4) of KITTI camera 0 and the OXTS IMU for the recording date in `name`."""
    return kitti_calibration(_EXTRINSIC_SEQ[name]).T_cam_imu


def prepare_output(root: str | Path, names: list[str], overwrite: bool) -> None:
    """Refuse to write into sequences that already exist under root, unless overwrite: then their old images go
    (a stale image would stand in for a frame that is dropped this time). A sequence that generation left unfinished
    (its truth.npz, written first, without calib.yaml, written last: an interrupted run) is cleaned and written again
    without overwrite; any other sequence, real KITTI's included, is only touched with overwrite."""
    import shutil

    root = Path(root)
    existing = [n for n in names if (root / "sequences" / n).exists() or (root / "poses" / f"{n}.txt").exists()]
    unfinished = [n for n in existing if (root / "sequences" / n / "truth.npz").is_file()
                  and not calib_path(root, n).is_file()]
    finished = [n for n in existing if n not in unfinished]
    if finished and not overwrite:
        raise HybridVioError(f"sequence(s) {' '.join(finished)} already exist; pass --overwrite to replace them",
                             path=root)
    if unfinished:
        logger.info("sequence(s) %s were left unfinished (no calib.yaml): writing them again", " ".join(unfinished))
    for n in existing:
        for folder in ("image_0", "image_2"):
            shutil.rmtree(root / "sequences" / n / folder, ignore_errors=True)
        (root / "imu" / f"{n}.mat").unlink(missing_ok=True)
        for name in ("calib.yaml", "truth.npz"):  # so that a run interrupted now leaves it unfinished, as above
            (root / "sequences" / n / name).unlink(missing_ok=True)


def _seeds(seed: int, n: int) -> list[np.random.Generator]:
    return [np.random.default_rng(s) for s in np.random.SeedSequence(seed).spawn(n)]


def _frames(renderer: Renderer, T_render_cam: Callable[[np.ndarray], np.ndarray], t_s: np.ndarray,
            cond: ConditionsConfig, dropped: np.ndarray, gains: np.ndarray, rng: np.random.Generator,
            progress: str | None, color: bool = False) -> Iterator[tuple[int, np.ndarray | None]]:
    """(k, uint8 image or None) for every frame, grey (H, W) or with color RGB (H, W, 3); motion blur averages
    renders over the exposure around t_k."""
    blur = cond.motion_blur_exposure_s > 0
    offsets = (np.linspace(-0.5, 0.5, cond.motion_blur_samples) * cond.motion_blur_exposure_s) if blur else [0.0]
    for k in progress_iter(range(len(t_s)), desc=progress, unit="frame", enabled=progress is not None):
        if dropped[k]:
            yield k, None
            continue
        poses = T_render_cam(t_s[k] + np.asarray(offsets))
        render = renderer.render_color if color else renderer.render
        radiance = render(poses[0])
        for T in poses[1:]:
            radiance = radiance + render(T)
        radiance = radiance * np.float32(1.0 / len(poses))
        yield k, cnd.form_image(radiance, cond, rng, float(gains[k]))


def _renderer(world, cam: CameraIntrinsics, cond: ConditionsConfig, max_range_m: float, rng) -> Renderer:
    return Renderer(world, cam, light=cond.light, wet=cond.wet_ground, wet_reflectivity=cond.wet_reflectivity,
                    texture_contrast=cond.low_texture_contrast if cond.low_texture else 1.0,
                    max_range_m=max_range_m, sun_azimuth_rad=float(rng.uniform(-np.pi, np.pi)))


def generate_sequence(root: str | Path, seq: SequenceConfig, ds: SyntheticDatasetConfig,
                      progress: bool = True) -> dict:
    """Write synthetic sequence `seq` of dataset `ds` under root; returns a summary dict."""
    start = time.perf_counter()
    r_motion, r_world, r_imu, r_faults, r_image = _seeds(seq.seed, 5)
    cam_cfg, cond = ds.camera, seq.conditions
    T_cam_imu = kitti_extrinsic(cam_cfg.extrinsic)
    T_body_cam = se3_inverse(T_cam_imu)  # body = IMU
    body_height = cam_cfg.camera_height_m - T_body_cam[2, 3]
    motion = generate_motion(seq.duration_s, seq.motion, r_motion, body_height_m=body_height)
    period = cam_cfg.frame_period_s
    n = int(round(seq.duration_s / period)) + 1
    t_s = np.arange(n) * period

    track_t = np.arange(motion.t_start_s, motion.t_end_s, 0.1)
    path = motion.position(track_t)
    path[:, 2] = 0.0
    world = build_world(path, ds.world, r_world, ground=FlatGround(), low_texture=cond.low_texture)
    cam = intrinsics_from_fov(cam_cfg.width, cam_cfg.height, cam_cfg.hfov_deg)
    renderer = _renderer(world, cam, cond, ds.world.max_range_m, r_world)

    def T_world_cam(t):
        return motion.pose(t) @ T_body_cam

    T_wc = T_world_cam(t_s)
    T_c0_w = se3_inverse(T_wc[0])
    poses = T_c0_w @ T_wc
    g_world = np.array([0.0, 0.0, -ds.imu.gravity_m_s2])
    gravity_c0 = T_c0_w[:3, :3] @ g_world

    row_t = np.arange((n - 1) * ROWS_PER_FRAME + 1) * (period / ROWS_PER_FRAME)
    imu = simulate_imu(motion, row_t, g_world, ds.imu, r_imu)
    frame_valid = cnd.imu_gaps(n, period, cond.imu_gaps_per_minute, cond.imu_gap_duration_s, r_faults)
    rows = cnd.fill_imu_gaps(imu.rows(), frame_valid, ROWS_PER_FRAME)
    dropped = cnd.dropped_frames(n, cond.dropped_frame_probability, r_faults)
    times = cnd.jitter_times(t_s, cond.timestamp_jitter_s, r_faults)
    gains = cnd.flicker_gains(n, cond.exposure_flicker, r_faults)

    calib = Calibration(cam, T_cam_imu, source=f"synthetic ({cam_cfg.extrinsic} extrinsic, pinhole "
                                               f"{cam_cfg.width}x{cam_cfg.height}, hfov {cam_cfg.hfov_deg} deg"
                                               f"{', colour' if cam_cfg.color else ''})")
    timing = KittiImuTiming(frame_period_s=period, image_row_offset=0.0, rows_per_frame=ROWS_PER_FRAME,
                            source="synthetic: exact nominal timing")
    images = _frames(renderer, T_world_cam, t_s, cond, dropped, gains, r_image,
                     f"seq {seq.name}" if progress else None, color=cam_cfg.color)
    velocity_c0 = motion.velocity(t_s) @ T_c0_w[:3, :3].T  # of the IMU body origin, in the poses' world frame
    _write_truth(root, seq.name, t_s, velocity_c0, imu, dropped, frame_valid)  # first: see prepare_output
    write_kitti_sequence(root, seq.name, cam_t_s=times, poses_T_world_cam=poses, calib=calib, imu_timing=timing,
                         imu_rows=rows, frame_valid=frame_valid if cond.imu_gaps_per_minute > 0 else None,
                         imu_source="simulated", gravity_world_m_s2=gravity_c0, images=images,
                         graph_config="synthetic")
    length = float(np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1).sum())
    return {"name": seq.name, "seed": seq.seed, "frames": n, "dropped_frames": int(dropped.sum()),
            "imu_gap_intervals": int((frame_valid == 0).sum()), "path_length_m": round(length, 1),
            "motion": seq.motion.kind, "conditions": cnd.describe(cond), "imu_source": "simulated",
            "seconds": round(time.perf_counter() - start, 2)}


def _write_truth(root, name, t_true_s, velocity, imu, dropped, frame_valid) -> None:
    path = Path(root) / "sequences" / name / "truth.npz"
    with atomic_write(path, "wb") as handle:
        np.savez_compressed(handle, t_true_s=t_true_s, velocity_world_m_s=velocity,
                            imu_t_s=imu.t_s if imu is not None else np.zeros(0),
                            accel_bias_m_s2=imu.accel_bias_m_s2 if imu is not None else np.zeros((0, 3)),
                            gyro_bias_rad_s=imu.gyro_bias_rad_s if imu is not None else np.zeros((0, 3)),
                            dropped=dropped, frame_valid=frame_valid)


def generate_dataset(root: str | Path, ds: SyntheticDatasetConfig, progress: bool = True,
                     source: str = "", overwrite: bool = False,
                     jobs: int = 1) -> list[dict]:
    """Write every sequence of ds under root, then root/generation.json; returns the per-sequence summaries.

    Sequences that exist under root already are an error unless overwrite (see `prepare_output`). With jobs > 1 the
    sequences are rendered in that many processes; every sequence draws only from its own seed, so the files hold
    the same data as with one process (imu/NN.mat's header and generation.json carry the time they were written)."""
    root = Path(root)
    prepare_output(root, [s.name for s in ds.sequences], overwrite)
    if jobs > 1 and len(ds.sequences) > 1:
        tasks = [(generate_sequence, (root, seq, ds, False), {}) for seq in ds.sequences]
        summaries = _in_processes(tasks, min(jobs, len(ds.sequences)), progress, _describe)
    else:
        summaries = []
        for seq in ds.sequences:
            summaries.append(generate_sequence(root, seq, ds, progress=progress))
            logger.info(_describe(summaries[-1]))
    write_json(root / "generation.json", {"source": source, "config": to_dict(ds), "sequences": summaries})
    return summaries


def _describe(s: dict) -> str:
    return (f"sequence {s['name']}: {s['frames']} frames ({s['dropped_frames']} dropped), {s['path_length_m']} m "
            f"{s['motion']} motion, {s['conditions']}, simulated IMU; {s['seconds']} s")


def _in_processes(tasks: list[tuple[Callable, tuple, dict]], jobs: int, progress: bool,
                  describe: Callable[[dict], str]) -> list[dict]:
    """The summaries of tasks (function, args, kwargs) run in `jobs` processes of one thread each, in task order;
    one progress bar over them (per-frame bars of parallel workers would mix), each summary logged as it comes."""
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor, as_completed

    from hybrid_vio.threads import limit_worker_threads, one_thread_environment

    # spawn, not fork: a forked child would inherit the parent's thread pools (torch, BLAS) in whatever state
    with one_thread_environment(), ProcessPoolExecutor(jobs, mp_context=multiprocessing.get_context("spawn"),
                                                       initializer=limit_worker_threads) as pool:
        futures = {pool.submit(fn, *args, **kwargs): i for i, (fn, args, kwargs) in enumerate(tasks)}
        summaries: list[dict | None] = [None] * len(futures)
        bar = progress_bar(len(futures), desc=f"sequences ({jobs} processes)", unit="seq", enabled=progress)
        for done in as_completed(futures):
            summaries[futures[done]] = summary = done.result()
            logger.info(describe(summary))
            if bar is not None:
                bar.update()
        if bar is not None:
            bar.close()
    return summaries


# ---------------------------------------------------------------- KITTI ground-truth motion
def resolve_kitti_timing(calib_file: str | Path | None) -> tuple[KittiImuTiming, str]:
    """The timing of the real KITTI IMU: from calib_file, else the shipped calibration file (the one source of
    these numbers). Returns (timing, where it came from)."""
    path = Path(calib_file) if calib_file is not None else default_imu_timing_file()
    if not path.is_file():
        raise HybridVioError("IMU calibration file not found", path=path)
    return load_imu_timing(path), str(path)


def _mat_variables(path: Path) -> list:
    import scipy.io
    try:
        return scipy.io.whosmat(str(path))
    except Exception as err:  # scipy raises several types for corrupt files
        raise HybridVioError(f"cannot read MATLAB file ({err})", path=path) from None


def _check_twin_inputs(kitti_root: Path, imu_dir: Path, seqs, timing: KittiImuTiming, timing_from: str) -> None:
    """What the twin can take, refused before any work otherwise: the public KITTI layout, whose IMU files hold
    ROWS_PER_FRAME rows per frame on the IMU's own clock (timed by the calibration file), not a folder whose
    sequences carry their own timing and gaps (prepare-kitti's output, or generate's)."""
    if timing.rows_per_frame != ROWS_PER_FRAME or timing.rows_follow_frame_times:
        raise HybridVioError(f"the IMU timing of {timing_from} has rows_per_frame {timing.rows_per_frame} and "
                             f"rows_follow_frame_times {timing.rows_follow_frame_times}; the twin reads and writes "
                             f"{ROWS_PER_FRAME} rows per frame on the IMU's own clock")
    for seq in seqs:
        calib = calib_path(kitti_root, seq)
        if calib.is_file():
            raise HybridVioError("this sequence has its own calib.yaml (prepare-kitti's or generate's output: IMU "
                                 "rows at its frame times, gaps in frame_valid), which the twin would not honour; "
                                 "give --kitti-motion the public KITTI layout (poses/NN.txt, imu/NN.mat)", path=calib)
        mat = imu_dir / f"{seq}.mat"
        if mat.is_file() and "frame_valid" in {name for name, _, _ in _mat_variables(mat)}:
            raise HybridVioError("this IMU file marks gaps (frame_valid: prepare-kitti's output, its rows at the "
                                 "frame times), which the twin would not honour; give --kitti-motion the public "
                                 "KITTI IMU files", path=mat)


def world_name(seq: str, world: int) -> str:
    """The sequence name of world `world` of KITTI sequence `seq` ('07' for world 0, '07_w2' for world 2)."""
    return seq if world == 0 else f"{seq}_w{world}"


def trajectory_name(name: str) -> str:
    """The inverse of `world_name` for the trajectory: '07' for '07' and for '07_w1', '07_w2', ..."""
    stem, _, world = name.rpartition("_w")
    return stem if stem and ascii_digits(world) else name


def world_conditions(cfg: KittiMotionConfig, rng: np.random.Generator) -> tuple[ConditionsConfig, WorldConfig]:
    """The conditions and scene settings of one extra world, drawn with `cfg.world_variation`'s probabilities."""
    v = cfg.world_variation
    u = rng.random()
    light = "overcast" if u < v.overcast_probability else (
        "low_light" if u < v.overcast_probability + v.low_light_probability else "day")
    blur = float(rng.uniform(*v.motion_blur_exposure_s)) if rng.random() < v.motion_blur_probability else 0.0
    flicker = float(rng.uniform(*v.flicker_std)) if rng.random() < v.flicker_probability else 0.0
    cond = dataclasses.replace(cfg.conditions, light=light, wet_ground=bool(rng.random() < v.wet_ground_probability),
                               low_texture=bool(rng.random() < v.low_texture_probability),
                               motion_blur_exposure_s=blur, exposure_flicker=flicker)
    world = dataclasses.replace(cfg.world, building_probability=float(rng.uniform(*v.building_probability)),
                                objects_per_100m=float(rng.uniform(*v.objects_per_100m)),
                                poles_per_100m=float(rng.uniform(*v.poles_per_100m)))
    return cond, world


def generate_kitti_motion(kitti_root: str | Path, seqs: list[str], out: str | Path, *,
                          imu_dir: str | Path | None = None, calib_file: str | Path | None = None,
                          cfg: KittiMotionConfig = KittiMotionConfig(), max_frames: int | None = None,
                          progress: bool = True, overwrite: bool = False, worlds: int = 1,
                          jobs: int = 1) -> list[dict]:
    """Render images along real KITTI ground truth and pair them with the real IMU where a file exists.

    kitti_root holds poses/NN.txt; imu_dir (default kitti_root/imu) holds NN.mat; max_frames cuts each sequence
    (tests). worlds: each trajectory is rendered in that many worlds (`world_name`: NN, NN_w1, ...; world 0 is
    the configured one, the others drawn by `world_conditions`), each with the same motion and IMU. jobs: render
    in that many processes (the files' data do not depend on it). Writes out/{poses,imu,sequences}/... and
    out/generation.json (entries of other sequences already there are kept); returns the summaries.
    """
    kitti_root = Path(kitti_root)
    imu_dir = Path(imu_dir) if imu_dir is not None else kitti_root / "imu"
    items = [(seq, w) for seq in seqs for w in range(worlds)]
    timing, timing_from = resolve_kitti_timing(calib_file)
    _check_twin_inputs(kitti_root, imu_dir, seqs, timing, timing_from)
    prepare_output(out, [world_name(seq, w) for seq, w in items], overwrite)
    logger.info(f"KITTI IMU timing from {timing_from}: frame period {timing.frame_period_s:.6f} s, image k at row "
                f"10 k + {timing.image_row_offset:.3f}, rotation correction "
                f"{np.round(np.array(timing.rotation_correction_rad) * 1e3, 2).tolist()} mrad")
    job = dict(kitti_root=kitti_root, out=Path(out), imu_dir=imu_dir, timing=timing, cfg=cfg, max_frames=max_frames)
    if jobs > 1 and len(items) > 1:
        tasks = [(kitti_motion_sequence, (seq, w), dict(progress=False, **job)) for seq, w in items]
        summaries = _in_processes(tasks, min(jobs, len(items)), progress, _describe_kitti_motion)
    else:
        summaries = []
        for seq, w in items:
            summaries.append(kitti_motion_sequence(seq, w, progress=progress, **job))
            logger.info(_describe_kitti_motion(summaries[-1]))
    _update_generation_json(Path(out) / "generation.json", summaries,
                            {"source": "kitti-motion", "kitti_root": str(kitti_root), "imu_dir": str(imu_dir),
                             "config": to_dict(cfg)})
    return summaries


def _describe_kitti_motion(s: dict) -> str:
    imu = f"real IMU from {s['imu_file']}" if s["imu_source"] == "real" else \
        f"no {s['imu_file']}: simulated IMU on the real IMU's clock and data frame"
    return f"sequence {s['name']}: {imu}; {s['frames']} frames, {s['conditions']}; {s['seconds']} s"


def _update_generation_json(path: Path, summaries: list[dict], header: dict) -> None:
    """Write generation.json with these summaries replacing entries of the same names (others are kept)."""
    import json
    previous = []
    if path.is_file():
        try:
            previous = json.loads(path.read_text()).get("sequences", [])
        except (ValueError, AttributeError):
            previous = []
    names = {s["name"] for s in summaries}
    kept = [s for s in previous if isinstance(s, dict) and s.get("name") not in names]
    write_json(path, {**header, "sequences": sorted(kept + summaries, key=lambda s: s["name"])})


def world_rngs(cfg: KittiMotionConfig, seq: str, world: int) -> list[np.random.Generator]:
    """The random generators of world `world` of KITTI sequence `seq`, in the order scene, IMU, faults, image noise,
    light (and, for world > 0, the world's variation): world 0 draws from seed + int(seq) exactly as a single-world
    dataset does, world w > 0 from (seed + int(seq), w)."""
    if world == 0:
        return _seeds(cfg.seed + int(seq), 5)
    return [np.random.default_rng(s) for s in np.random.SeedSequence([cfg.seed + int(seq), world]).spawn(6)]


def kitti_motion_sequence(seq: str, world: int, *, kitti_root: Path, out: Path, imu_dir: Path,
                          timing: KittiImuTiming, cfg: KittiMotionConfig, max_frames: int | None,
                          progress: bool) -> dict:
    """Render world `world` of KITTI sequence `seq` into out (as `world_name(seq, world)`); returns its summary.

    Its random draws come from `world_rngs`; a world w > 0 has the conditions and scene settings of
    `world_conditions`."""
    start = time.perf_counter()
    name = world_name(seq, world)
    poses_path = kitti_root / "poses" / f"{seq}.txt"
    poses = read_kitti_poses(poses_path)
    n_full = len(poses)
    n = n_full if max_frames is None else min(n_full, max_frames)
    if n < 4:
        raise HybridVioError(f"sequence {seq} needs at least 4 frames, has {n}", path=poses_path)
    poses = poses[:n]
    r_world, r_imu, r_faults, r_image, r_light, *r_variation = world_rngs(cfg, seq, world)
    if world == 0:
        cond, world_cfg = cfg.conditions, cfg.world
    else:
        cond, world_cfg = world_conditions(cfg, r_variation[0])
    base = kitti_calibration(seq)
    T_cam_imu = base.T_cam_imu
    mat_path = imu_dir / f"{seq}.mat"
    frame_valid, gravity, imu_truth = None, None, None
    period = timing.frame_period_s
    t_s = np.arange(n) * period
    # A simulated IMU gets the real one's clock and data frame too: the network learns the IMU's timing and
    # mounting implicitly, so a stand-in on another clock is a different sensor to it.
    if mat_path.is_file():
        rows = _read_real_imu(mat_path, n_full)[:(n - 1) * ROWS_PER_FRAME + 1]
        imu_source = "real"
    else:
        imu_source = "simulated"
        imu_truth, gravity = simulate_kitti_imu(poses, T_cam_imu, timing, cfg.imu, r_imu)
        frame_valid = cnd.imu_gaps(n, period, cond.imu_gaps_per_minute, cond.imu_gap_duration_s, r_faults)
        rows = cnd.fill_imu_gaps(imu_truth.rows(), frame_valid, ROWS_PER_FRAME)
    T_render_cam = T_RENDER_KITTI @ poses
    cam_motion = trajectory_motion(t_s, T_render_cam)
    nominal_body = trajectory_motion(t_s, T_render_cam @ T_cam_imu)  # for the velocity truth

    road = T_render_cam[:, :3, 3] - np.array([0.0, 0.0, KITTI_CAMERA_HEIGHT_M])
    world_model = build_world(road, world_cfg, r_world, ground=PathGround(road), low_texture=cond.low_texture)
    cam = scale_intrinsics(base.camera, cfg.camera.width, cfg.camera.height)
    renderer = _renderer(world_model, cam, cond, world_cfg.max_range_m, r_light)
    dropped = cnd.dropped_frames(n, cond.dropped_frame_probability, r_faults)
    times = cnd.jitter_times(t_s, cond.timestamp_jitter_s, r_faults)
    gains = cnd.flicker_gains(n, cond.exposure_flicker, r_faults)
    calib = Calibration(cam, T_cam_imu, source=f"{base.source}; intrinsics scaled to {cam.width}x{cam.height}")
    images = _frames(renderer, lambda t: cam_motion.pose(np.clip(t, t_s[0], t_s[-1])), t_s, cond, dropped,
                     gains, r_image, f"seq {name}" if progress else None, color=cfg.camera.color)
    velocity = nominal_body.velocity(t_s) @ R_RENDER_KITTI  # of the IMU origin, in the KITTI world frame
    _write_truth(out, name, t_s, velocity, imu_truth, dropped,   # first: see prepare_output
                 frame_valid if frame_valid is not None else np.ones(n - 1, np.uint8))
    write_kitti_sequence(out, name, cam_t_s=times, poses_T_world_cam=poses, calib=calib, imu_timing=timing,
                         imu_rows=rows, frame_valid=frame_valid if frame_valid is not None and
                         cond.imu_gaps_per_minute > 0 else None, imu_source=imu_source,
                         gravity_world_m_s2=gravity, images=images, graph_config="kitti")
    return {"name": name, "trajectory": seq, "world": world, "frames": n, "imu_source": imu_source,
            "imu_file": str(mat_path), "imu_timing": to_dict(timing),
            "dropped_frames": int(dropped.sum()), "conditions": cnd.describe(cond),
            "world_settings": {k: getattr(world_cfg, k) for k in ("building_probability", "objects_per_100m",
                                                                   "poles_per_100m")},
            "seconds": round(time.perf_counter() - start, 2)}


def simulate_kitti_imu(poses_T_world_cam: np.ndarray, T_cam_imu: np.ndarray, timing: KittiImuTiming, imu: ImuConfig,
                       rng: np.random.Generator, rotation_smoothing_frames: float = GT_ROTATION_SMOOTHING_FRAMES,
                       ) -> tuple[SimulatedImu, np.ndarray]:
    """The simulated twin of the KITTI OXTS along ground-truth camera-0 poses (N, 4, 4) (KITTI world): the rows of
    imu/NN.mat ((N-1) * 10 + 1) on the real IMU's clock (`timing`) and in its data frame (T_cam_imu with the timing's
    rotation correction). Returns the simulated IMU (times on the camera clock, from the first row) and gravity (3,)
    in the KITTI world frame. rotation_smoothing_frames: see `_imu_body_motion` (0: the raw ground-truth rotations,
    for comparisons)."""
    n = len(poses_T_world_cam)
    period = timing.frame_period_s
    t_s = np.arange(n) * period
    T_cam_imu_data = T_cam_imu @ make_transform(so3_exp(np.array(timing.rotation_correction_rad)), np.zeros(3))
    row_t = (np.arange((n - 1) * ROWS_PER_FRAME + 1) - timing.image_row_offset) * (period / ROWS_PER_FRAME)
    body = _imu_body_motion(t_s, T_RENDER_KITTI @ poses_T_world_cam @ T_cam_imu_data, row_t[0],
                            rotation_smoothing_frames, t_last_s=row_t[-1])
    g_render = np.array([0.0, 0.0, -imu.gravity_m_s2])
    return simulate_imu(body, row_t, g_render, imu, rng), R_RENDER_KITTI.T @ g_render


def _imu_body_motion(t_s: np.ndarray, T_world_body: np.ndarray, t_first_s: float, rotation_smoothing_frames: float,
                     t_last_s: float | None = None):
    """The motion a simulated IMU follows through ground-truth body poses (K, 4, 4) at t_s, from t_first_s <= t_s[0]
    (IMU rows before the first image: the first frame interval's motion repeated backwards) to t_last_s (default
    t_s[-1]; rows after the last image, as a negative image_row_offset puts them, the last interval's motion
    repeated forwards).

    KITTI's 10 Hz ground truth jitters from frame to frame, and a real IMU does not read that jitter, so the poses
    are smoothed first (both widths matched the real IMU of the training sequences: docs/experiments.md):
    - positions by a Gaussian of GT_POSITION_SMOOTHING_FRAMES frames: a spline through the raw positions turns
      their centimetre jitter into a zigzag acceleration;
    - rotations by a Gaussian of rotation_smoothing_frames (GT_ROTATION_SMOOTHING_FRAMES in the twin;
      `smooth_rotations`): the real gyro disagrees with the raw ground truth by a few tenths of a mrad per frame
      in roll and pitch, however many frames it integrates over.
    Both filters run over poses extrapolated past the ends, so that a sequence's first and last frames (or a cut of
    it) are smoothed as the others are.
    """
    period = t_s[1] - t_s[0]
    back = max(0, int(np.ceil((t_s[0] - t_first_s) / period)))
    # (with a tolerance: rows ending on the last frame's time must not add a frame by float round-off)
    ahead = 0 if t_last_s is None else max(0, int(np.ceil((t_last_s - t_s[-1]) / period - 1e-9)))
    # both filters' radius of extrapolated poses at each end, so that neither sees an edge inside the rows
    edge = _gaussian_radius(max(GT_POSITION_SMOOTHING_FRAMES, rotation_smoothing_frames))
    T = _extrapolate(np.array(T_world_body, dtype=float), back + edge, ahead + edge)
    T[:, :3, 3] = gaussian_filter1d(T[:, :3, 3], GT_POSITION_SMOOTHING_FRAMES, axis=0, mode="nearest")
    T[:, :3, :3] = smooth_rotations(T[:, :3, :3], rotation_smoothing_frames)
    return trajectory_motion(t_s[0] + period * np.arange(-back, len(t_s) + ahead), T[edge:len(T) - edge])


def _extrapolate(T: np.ndarray, before: int, after: int) -> np.ndarray:
    """Poses (K, 4, 4) with `before` poses prepended and `after` appended, each end's interval repeated (in the body
    frame) as constant motion."""
    step_back = se3_inverse(T[1]) @ T[0]  # T_b1_b0: one interval backwards
    step_on = se3_inverse(T[-2]) @ T[-1]
    head, tail = [T[0]], [T[-1]]
    for _ in range(before):
        head.insert(0, head[0] @ step_back)
    for _ in range(after):
        tail.append(tail[-1] @ step_on)
    return np.concatenate([np.array(head[:-1]).reshape(-1, 4, 4), T, np.array(tail[1:]).reshape(-1, 4, 4)])


def _gaussian_radius(sigma: float, truncate: float = 4.0) -> int:
    """Samples on each side of a Gaussian kernel of std sigma, as scipy's `gaussian_filter1d` cuts it (its default
    truncate)."""
    return int(truncate * sigma + 0.5)


def smooth_rotations(R: np.ndarray, sigma_frames: float, truncate: float = 4.0) -> np.ndarray:
    """Rotations (K, 3, 3) smoothed by a Gaussian of sigma_frames samples in each rotation's tangent space:
    R_k Exp(sum_j w_j Log(R_k^T R_{k+j})), with scipy's `gaussian_filter1d` weights and radius and its "nearest"
    edges (sigma_frames 0: unchanged). About one fixed axis this is that filter applied to the angle; a
    constant-rate rotation is unchanged away from the ends."""
    R = np.asarray(R, dtype=float)
    if not (np.isfinite(sigma_frames) and sigma_frames >= 0):
        raise ValueError(f"sigma_frames must be finite and >= 0, got {sigma_frames}")
    if sigma_frames == 0:
        return R.copy()
    radius = _gaussian_radius(sigma_frames, truncate)
    offsets = np.arange(-radius, radius + 1)
    weights = np.exp(-0.5 * (offsets / sigma_frames) ** 2)
    weights /= weights.sum()
    k = np.arange(len(R))
    mean_step = np.zeros((len(R), 3))
    for offset, weight in zip(offsets, weights):
        other = R[np.clip(k + offset, 0, len(R) - 1)]
        mean_step += weight * Rotation.from_matrix(np.swapaxes(R, 1, 2) @ other).as_rotvec()
    return R @ Rotation.from_rotvec(mean_step).as_matrix()


def _read_real_imu(path: Path, n_frames: int) -> np.ndarray:
    try:
        rows = np.asarray(scipy.io.loadmat(str(path))["imu_data_interp"], dtype=float)
    except KeyError:
        raise HybridVioError("no variable 'imu_data_interp'", path=path) from None
    except Exception as err:  # scipy raises several types for corrupt files
        raise HybridVioError(f"cannot read MATLAB file ({err})", path=path) from None
    want = ((n_frames - 1) * ROWS_PER_FRAME + 1, 6)
    if rows.shape != want:
        raise HybridVioError(f"imu_data_interp has shape {rows.shape}, the {n_frames} ground-truth poses need {want}",
                             path=path)
    return rows
