"""KITTI odometry layout: loader and writer (real KITTI and the project's synthetic sequences share it).

Layout under a root folder:
    poses/NN.txt                    T_world_cam0 per frame (KITTI format; world = camera 0 at frame 0)
    imu/NN.mat                      `imu_data_interp` ((N-1)*10+1, 6) rows [accel xyz m/s^2, gyro xyz rad/s], IMU frame
                                    (OXTS: x forward, y left, z up); optional `frame_valid` (N-1,) uint8 (0 = IMU gap)
    sequences/NN/image_0/%06d.png   grey images, or image_2/%06d.png colour ones (KITTI's left colour camera);
                                    read as grey, or as RGB for a network with image_channels = 3
    sequences/NN/times.txt          camera times in seconds (optional: else k * frame_period_s)
    sequences/NN/calib.yaml         the project's calibration of this sequence (optional: else the constants below)

IMU timing (`KittiImuTiming`): IMU row r is at time (r - image_row_offset) * frame_period_s / rows_per_frame on the
camera clock, i.e. image k sits at row rows_per_frame * k + image_row_offset. The real KITTI files are off their
nominal clock (../shared/data/kitti/README.md); `hybrid-vio calibrate` estimates the timing from training data into
`configs/calibration/kitti_imu.yaml`. The true extrinsic of the IMU data frame is
`T_cam_imu_nominal @ [Exp(rotation_correction_rad), 0; 0, 1]`; the loader returns it in `Sequence.calib.T_cam_imu`.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import scipy.io

from hybrid_vio.config import load_config, to_dict
from hybrid_vio.conventions import make_transform, so3_exp
from hybrid_vio.errors import HybridVioError
from hybrid_vio.formats import read_kitti_poses, read_table, write_kitti_poses
from hybrid_vio.io_utils import atomic_write
from hybrid_vio.sanitize import (check_imu_covers_images, clean_imu_samples, imu_interval_coverage, increasing,
                                 intervals_touching, linearly_filled_rows, warn_dropped_frames)
from hybrid_vio.sequence import GRAVITY_M_S2, Calibration, CameraIntrinsics, ImageSource, ImuSamples, Sequence
from hybrid_vio.trajectory import Trajectory, check_transform

# ---------------------------------------------------------------- calibration constants
# Source: ../shared/notes/kitti.md, from the KITTI raw calibration files (calib_imu_to_velo.txt, calib_velo_to_cam.txt).
_R_VELO_IMU = np.array([[9.999976e-01, 7.553071e-04, -2.035826e-03],
                        [-7.854027e-04, 9.998898e-01, -1.482298e-02],
                        [2.024406e-03, 1.482454e-02, 9.998881e-01]])
_T_VELO_IMU = make_transform(_R_VELO_IMU, [-8.086759e-01, 3.195559e-01, -7.997231e-01])
_T_CAM0_VELO = {
    "2011_09_30": make_transform(np.array([[7.027555e-03, -9.999753e-01, 2.599616e-05],
                                           [-2.254837e-03, -4.184312e-05, -9.999975e-01],
                                           [9.999728e-01, 7.027479e-03, -2.255075e-03]]),
                                 [-7.137748e-03, -7.482656e-02, -3.336324e-01]),
    "2011_10_03": make_transform(np.array([[7.967514e-03, -9.999679e-01, -8.462264e-04],
                                           [-2.771053e-03, 8.241710e-04, -9.999958e-01],
                                           [9.999644e-01, 7.969825e-03, -2.764397e-03]]),
                                 [-1.377769e-02, -5.542117e-02, -2.918589e-01]),
    # 2011_09_26 (seq 03 only, which has no IMU): KITTI raw calib_velo_to_cam.txt of that date, not in the notes.
    "2011_09_26": make_transform(np.array([[7.533745e-03, -9.999714e-01, -6.166020e-04],
                                           [1.480249e-02, 7.280733e-04, -9.998902e-01],
                                           [9.998621e-01, 7.523790e-03, 1.480755e-02]]),
                                 [-4.069766e-03, -7.631618e-02, -2.717806e-01]),
}
# Left grey camera (P0 of the odometry calib.txt files) and image size, per recording date.
_CAM0 = {
    "2011_10_03": CameraIntrinsics(718.856, 718.856, 607.1928, 185.2157, 1241, 376),
    "2011_09_26": CameraIntrinsics(721.5377, 721.5377, 609.5593, 172.854, 1242, 375),
    "2011_09_30": CameraIntrinsics(707.0912, 707.0912, 601.8873, 183.1104, 1226, 370),
}
# Devkit table (notes/kitti.md): odometry sequence -> raw drive and its frame range.
DRIVES = {
    "00": ("2011_10_03", "0027", 0, 4540), "01": ("2011_10_03", "0042", 0, 1100),
    "02": ("2011_10_03", "0034", 0, 4660), "03": ("2011_09_26", "0067", 0, 800),
    "04": ("2011_09_30", "0016", 0, 270), "05": ("2011_09_30", "0018", 0, 2760),
    "06": ("2011_09_30", "0020", 0, 1100), "07": ("2011_09_30", "0027", 0, 1100),
    "08": ("2011_09_30", "0028", 1100, 5170), "09": ("2011_09_30", "0033", 0, 1590),
    "10": ("2011_09_30", "0034", 0, 1200),
}


def kitti_calibration(seq: str) -> Calibration:
    """The constants of an official odometry sequence 00-10: camera 0 intrinsics and nominal T_cam0_imu."""
    if seq not in DRIVES:
        raise HybridVioError(f"no built-in KITTI calibration for sequence {seq!r} (known: 00-10); "
                             "give the sequence a calib.yaml")
    date = DRIVES[seq][0]
    return Calibration(_CAM0[date], _T_CAM0_VELO[date] @ _T_VELO_IMU,
                       source=f"KITTI raw calibration of {date} (notes/kitti.md), odometry P0")


# ---------------------------------------------------------------- per-sequence calibration file
MAX_ROTATION_CORRECTION_RAD = 0.2
"""Per component of the residual IMU rotation (`hybrid-vio calibrate` fits within it; the KITTI one is ~0.01 rad)."""


@dataclass(frozen=True)
class KittiImuTiming:
    """Where the IMU rows of imu/NN.mat sit on the camera clock, and the residual rotation of their frame."""

    frame_period_s: float = 0.1
    """Camera frame period; one IMU row lasts frame_period_s / rows_per_frame."""
    image_row_offset: float = 0.0
    """Image k sits at IMU row rows_per_frame * k + image_row_offset."""
    rows_per_frame: int = 10
    """IMU rows per camera frame interval."""
    rotation_correction_rad: tuple[float, float, float] = (0.0, 0.0, 0.0)
    """Rotation vector w: the IMU data frame is T_cam_imu_nominal @ Exp(w)."""
    source: str = "nominal"
    """How these numbers were obtained (the command that produced them)."""
    rows_follow_frame_times: bool = False
    """True for files resampled onto the real frame times (prepare-kitti): row rows_per_frame * k + j is then at
    t_k + j / rows_per_frame * (t_k+1 - t_k) of times.txt, and frame_period_s / image_row_offset are not used."""

    def __post_init__(self):
        if not 0.01 <= self.frame_period_s <= 10.0:
            raise ValueError(f"frame_period_s must be in [0.01, 10] s, got {self.frame_period_s}")
        if self.rows_per_frame < 1:
            raise ValueError(f"rows_per_frame must be >= 1, got {self.rows_per_frame}")
        if not abs(self.image_row_offset) <= 10 * self.rows_per_frame:
            raise ValueError(f"image_row_offset must be within +-10 frames of rows, got {self.image_row_offset}")
        if not all(abs(c) <= MAX_ROTATION_CORRECTION_RAD for c in self.rotation_correction_rad):  # NaN too
            raise ValueError(f"rotation_correction_rad must be within +-{MAX_ROTATION_CORRECTION_RAD} rad per "
                             f"component, got {list(self.rotation_correction_rad)}")

    def row_times(self, n_rows: int, cam_t_s: np.ndarray | None = None) -> np.ndarray:
        """(n_rows,) times in seconds of the IMU rows (cam_t_s (N,) needed when rows follow the frame times).

        With cam_t_s, the rows must be those of N frames, (N - 1) * rows_per_frame + 1 (as every KITTI file is):
        another count means another rows_per_frame, and the rows would be put at wrong times without a word."""
        if cam_t_s is not None and n_rows != (len(cam_t_s) - 1) * self.rows_per_frame + 1:
            raise HybridVioError(f"{n_rows} IMU rows do not follow {len(cam_t_s)} frames at {self.rows_per_frame} "
                                 f"rows per frame (that makes {(len(cam_t_s) - 1) * self.rows_per_frame + 1} rows)")
        if self.rows_follow_frame_times:
            if cam_t_s is None:
                raise HybridVioError("IMU rows that follow the frame times need the frame times")
            frame_index = np.arange(len(cam_t_s))
            return np.interp(np.arange(n_rows) / self.rows_per_frame, frame_index, cam_t_s)
        return (np.arange(n_rows) - self.image_row_offset) * self.frame_period_s / self.rows_per_frame


@dataclass(frozen=True)
class SequenceCalibFile:
    """The project's `sequences/NN/calib.yaml`."""

    camera: CameraIntrinsics
    T_cam_imu: tuple[float, ...]
    """16 numbers, row-major: the nominal camera-from-IMU transform."""
    imu_timing: KittiImuTiming = KittiImuTiming()
    imu_source: str = "none"
    """'real', 'simulated' or 'none': what imu/NN.mat holds."""
    gravity_world_m_s2: tuple[float, float, float] | None = None
    """Gravity in the world frame of poses/NN.txt, when known (synthetic data); else estimated from IMU + truth."""
    graph_config: str = ""
    """The estimator config of configs/graph/ whose IMU noise model fits this IMU ('synthetic', 'kitti'); empty:
    chosen from imu_source."""
    source: str = ""
    """Where the calibration came from."""

    def __post_init__(self):
        if len(self.T_cam_imu) != 16:
            raise ValueError(f"T_cam_imu must have 16 numbers, got {len(self.T_cam_imu)}")
        try:  # here, where from_dict adds the file
            check_transform(np.reshape(self.T_cam_imu, (4, 4)), "T_cam_imu")
        except HybridVioError as err:
            raise HybridVioError(err.what, key="T_cam_imu") from None
        if self.imu_source not in ("real", "simulated", "none"):
            raise ValueError(f"imu_source must be one of 'real', 'simulated', 'none'; got {self.imu_source!r}")
        if self.gravity_world_m_s2 is not None:
            from graph.estimator import check_gravity
            check_gravity(self.gravity_world_m_s2, "gravity_world_m_s2")


def default_imu_timing_file() -> Path:
    """configs/calibration/kitti_imu.yaml (written by `hybrid-vio calibrate`): in the working directory if there,
    else the one shipped with the package. The one source of the real KITTI IMU's timing: no copy of its numbers
    lives in code."""
    from hybrid_vio.resources import default_imu_calibration
    relative = Path("configs") / "calibration" / "kitti_imu.yaml"
    return relative if relative.is_file() else default_imu_calibration()


def load_imu_timing(path: str | Path) -> KittiImuTiming:
    """Read a KITTI IMU timing calibration file (as written by `hybrid-vio calibrate`)."""
    return load_config(path, KittiImuTiming)


UNFINISHED_HINT = " (a sequence whose `hybrid-vio generate` was interrupted has none yet: run the command again)"


def calib_path(root: Path, seq: str) -> Path:
    """Where the project's calibration of sequence seq of a KITTI-layout folder lies (it may not be there)."""
    return Path(root) / "sequences" / seq / "calib.yaml"


def write_sequence_calib(root: str | Path, seq: str, calib: Calibration, timing: KittiImuTiming, imu_source: str,
                         gravity_world_m_s2=None, graph_config: str = "") -> None:
    import yaml
    entry = SequenceCalibFile(
        camera=calib.camera,
        T_cam_imu=tuple(float(v) for v in np.asarray(calib.T_cam_imu).reshape(-1)), imu_timing=timing,
        imu_source=imu_source, source=calib.source, graph_config=graph_config,
        gravity_world_m_s2=None if gravity_world_m_s2 is None else tuple(float(g) for g in gravity_world_m_s2))
    with atomic_write(calib_path(root, seq)) as handle:
        yaml.safe_dump(to_dict(entry), handle, sort_keys=False)


def read_sequence_calib(path: str | Path) -> SequenceCalibFile:
    return load_config(path, SequenceCalibFile)


# ---------------------------------------------------------------- loader
def sequence_exists(root: str | Path, seq: str) -> bool:
    """Whether a KITTI-layout folder holds sequence `seq` (poses/NN.txt or sequences/NN/)."""
    root = Path(root)
    return (root / "poses" / f"{seq}.txt").is_file() or (root / "sequences" / seq).is_dir()


def check_sequences_exist(root: str | Path, names, what: str = "sequence", **where) -> None:
    """HybridVioError naming the first of `names` that `root` does not hold (what: how the caller names the list,
    e.g. "val_seqs"; where: path / key of the HybridVioError)."""
    missing = [name for name in names if not sequence_exists(root, name)]
    if missing:
        raise HybridVioError(f"{what} {missing[0]} is not in {root} (no poses/{missing[0]}.txt, no "
                             f"sequences/{missing[0]}/)" + (f"; also missing: {' '.join(missing[1:])}"
                                                           if missing[1:] else ""), **where)


def imu_source(root: str | Path, seq: str) -> str:
    """'real', 'simulated' or 'none': the IMU `load_kitti_odometry` gives sequence seq of root (without imu_dir):
    none without imu/NN.mat, else calib.yaml's imu_source, else (a KITTI folder of its own) real."""
    root = Path(root)
    if not (root / "imu" / f"{seq}.mat").is_file():
        return "none"
    calib = calib_path(root, seq)
    return read_sequence_calib(calib).imu_source if calib.is_file() else "real"


def load_kitti_odometry(root: str | Path, seq: str, *, imu_dir: str | Path | None = None,
                        imu_timing: KittiImuTiming | None = None, with_images: bool = True,
                        image_channels: int = 1) -> Sequence:
    """Load sequence `seq` of a KITTI-layout folder.

    imu_dir: where NN.mat is (default root/imu); a missing file means a sequence without IMU.
    imu_timing: overrides the timing of calib.yaml (or, for real KITTI without calib.yaml, the nominal timing).
    with_images: False skips the image folder (trajectory + IMU only).
    Rows of times.txt whose time does not increase are dropped with their poses and images (one warning); NaN
    IMU rows are dropped (one warning); in a real IMU file without a `frame_valid` mask (the public KITTI files),
    rows the data set upsampled (`sanitize.linearly_filled_rows`) make their intervals IMU-invalid
    (`Sequence.imu_interval_upsampled`).
    image_channels: 1 reads grey images (image_0, else image_2 converted), 3 reads RGB (image_2, else image_0 with
    its grey level in all three channels).
    """
    root = Path(root)
    if not sequence_exists(root, seq):
        raise HybridVioError(f"no sequence {seq} here (no poses/{seq}.txt, no sequences/{seq}/)", path=root)
    seq_dir = root / "sequences" / seq
    calib_yaml = calib_path(root, seq)
    calib_file = read_sequence_calib(calib_yaml) if calib_yaml.is_file() else None
    timing = imu_timing or (calib_file.imu_timing if calib_file else KittiImuTiming())
    if calib_file is None:
        _check_builtin_calibration_applies(root, seq)
    calib = _calibration(seq, calib_file, timing)

    poses_path = root / "poses" / f"{seq}.txt"
    poses = read_kitti_poses(poses_path) if poses_path.is_file() else None
    times_path = seq_dir / "times.txt"
    if times_path.is_file():
        values, lines = read_table(times_path, 1)
        all_t_s = values[:, 0]
        keep = increasing(all_t_s)
        warn_dropped_frames(f"sequence {seq} ({times_path})", keep, all_t_s, lines)
    elif poses is not None:
        all_t_s = np.arange(len(poses)) * timing.frame_period_s
        keep = np.ones(len(all_t_s), bool)
    else:
        raise HybridVioError(f"sequence {seq}: neither {poses_path} nor {times_path} exists", path=root)
    if poses is not None and len(poses) != len(all_t_s):
        raise HybridVioError(f"{len(poses)} poses but {len(all_t_s)} camera times in {times_path}", path=poses_path)
    frames = np.flatnonzero(keep)  # the file rows (= frame numbers of images and poses) that are kept
    cam_t_s = all_t_s[frames]
    gt = None if poses is None else Trajectory(cam_t_s, poses[frames])

    images = _image_source(seq_dir, frames, calib.camera, image_channels) if with_images else None
    mat_path = Path(imu_dir or root / "imu") / f"{seq}.mat"
    imu, valid, upsampled = None, None, None
    if mat_path.is_file():
        real = calib_file is None or calib_file.imu_source == "real"
        imu, valid, upsampled = _load_imu(mat_path, timing, all_t_s, cam_t_s, detect_upsampled=real)
    if calib_file is not None and calib_file.gravity_world_m_s2 is not None:
        gravity = np.array(calib_file.gravity_world_m_s2)
    elif imu is not None and gt is not None:
        gravity = estimate_gravity_world(gt, imu, calib.T_cam_imu)
    else:
        gravity = np.array([0.0, GRAVITY_M_S2, 0.0])  # camera 0 (y down) roughly level at frame 0
    return Sequence(name=seq, cam_t_s=cam_t_s, calib=calib, images=images, imu=imu, gt=gt,
                    gravity_world_m_s2=gravity, imu_interval_valid=valid, imu_interval_upsampled=upsampled,
                    imu_period_s=timing.frame_period_s / timing.rows_per_frame if imu is not None else None)


def _check_builtin_calibration_applies(root: Path, seq: str) -> None:
    """Without calib.yaml only a real KITTI odometry sequence (00-10) may use the built-in calibration: not one of a
    generated folder (generation.json: its sequences always get a calib.yaml) and not one whose images have
    another size than that sequence's camera (rendered or resized images)."""
    calib = calib_path(root, seq)
    if seq not in DRIVES:
        raise HybridVioError(f"no calibration file, and no built-in KITTI calibration for sequence {seq!r} "
                             f"(known: 00-10); give the sequence a calib.yaml{UNFINISHED_HINT}", path=calib)
    if (root / "generation.json").is_file():
        raise HybridVioError("no calibration file in a generated folder (generation.json is there; generated "
                             "sequences always get one: generate the sequence again)", path=calib)
    camera = _CAM0[DRIVES[seq][0]]
    size = _first_image_size(root / "sequences" / seq)
    if size is not None and size != (camera.width, camera.height):
        raise HybridVioError(f"no calibration file, and the images are {size[0]}x{size[1]}, not the "
                             f"{camera.width}x{camera.height} of KITTI sequence {seq}'s camera: not real KITTI "
                             "images, so the built-in KITTI calibration does not apply; give the sequence a "
                             f"calib.yaml{UNFINISHED_HINT}", path=calib)


def _first_image_size(seq_dir: Path, tries: int = 10) -> tuple[int, int] | None:
    """(width, height) of the first readable of the first `tries` images of image_0/ or image_2/, else None."""
    for name in ("image_0", "image_2"):
        folder = seq_dir / name
        if folder.is_dir():
            for path in sorted(folder.glob("*.png"))[:tries]:
                image = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
                if image is not None:
                    return image.shape[1], image.shape[0]
    return None


def _calibration(seq: str, calib_file: SequenceCalibFile | None, timing: KittiImuTiming) -> Calibration:
    if calib_file is None:
        base = kitti_calibration(seq)
    else:
        base = Calibration(calib_file.camera, np.array(calib_file.T_cam_imu).reshape(4, 4),
                           source=calib_file.source or "calib.yaml")
    correction = make_transform(so3_exp(np.array(timing.rotation_correction_rad)), np.zeros(3))
    return dataclasses.replace(base, T_cam_imu=base.T_cam_imu @ correction)


IMAGE_FOLDERS = {1: ("image_0", "image_2"), 3: ("image_2", "image_0")}  # preferred first, per channel count


def _image_source(seq_dir: Path, frames: np.ndarray, camera: CameraIntrinsics, channels: int) -> ImageSource | None:
    """The images of file frames `frames` (M,) (image k is %06d.png of frame number frames[k]), read with
    `channels` (1 grey, 3 RGB) from the folder IMAGE_FOLDERS prefers for them."""
    if channels not in IMAGE_FOLDERS:
        raise HybridVioError(f"image_channels must be 1 or 3, got {channels}")
    for name in IMAGE_FOLDERS[channels]:
        folder = seq_dir / name
        if folder.is_dir():
            paths = [folder / f"{int(k):06d}.png" for k in frames]
            return ImageSource(paths, camera.width, camera.height, channels=channels)
    return None


def _load_imu(path: Path, timing: KittiImuTiming, all_t_s: np.ndarray, cam_t_s: np.ndarray,
              detect_upsampled: bool) -> tuple[ImuSamples, np.ndarray, np.ndarray]:
    """(IMU samples, imu_interval_valid (N-1,), imu_interval_upsampled (N-1,)) of an imu/NN.mat.

    all_t_s: the times of every row of times.txt (the rows follow them with rows_follow_frame_times); cam_t_s
    (N,): the kept frames' times, whose intervals are judged. detect_upsampled: flag rows filled by linear
    interpolation (a real IMU; a simulated one never is), unless the file marks its own holes (`frame_valid`, as
    prepare-kitti writes it: its rows are interpolated by design, and where the raw stream had a hole it says so)."""
    try:
        mat = scipy.io.loadmat(str(path))
    except Exception as err:  # scipy raises several types for corrupt files
        raise HybridVioError(f"cannot read MATLAB file ({err})", path=path) from None
    if "imu_data_interp" not in mat:
        raise HybridVioError("no variable 'imu_data_interp'", path=path)
    rows = _numeric_variable(mat, "imu_data_interp", path)
    if rows.ndim != 2 or rows.shape[1] != 6:
        raise HybridVioError(f"imu_data_interp must have 6 columns [accel, gyro], has shape {rows.shape}", path=path)
    try:
        t_s = timing.row_times(len(rows), all_t_s)
    except HybridVioError as err:
        raise HybridVioError(err.what, path=path) from None
    measured = np.ones(len(rows), bool)
    if "frame_valid" in mat:
        row_valid = _frame_valid(mat, len(rows), timing.rows_per_frame, path)
        # a row strictly inside an invalid row-interval was not measured
        interval = np.arange(len(rows)) // timing.rows_per_frame
        inside = np.arange(len(rows)) % timing.rows_per_frame != 0
        in_range = interval < len(row_valid)
        measured[in_range] = row_valid[interval[in_range]] | ~inside[in_range]
    imu, kept = clean_imu_samples(t_s[measured], rows[measured, 3:6], rows[measured, 0:3], str(path))
    period = timing.frame_period_s / timing.rows_per_frame
    upsampled = np.zeros(max(len(cam_t_s) - 1, 0), bool)
    if detect_upsampled and "frame_valid" not in mat:
        filled = linearly_filled_rows(rows, timing.rows_per_frame)
        upsampled = intervals_touching(t_s[measured][kept], filled[measured][kept], cam_t_s)
    covered = imu_interval_coverage(imu.t_s, cam_t_s, period)
    check_imu_covers_images(imu.t_s, cam_t_s, covered, path)
    return imu, covered & ~upsampled, covered & upsampled  # a gap stays a gap, upsampled or not


def _numeric_variable(mat: dict, name: str, path: Path) -> np.ndarray:
    """A .mat variable as a float array; a HybridVioError where it is not a real numeric array (a string, cell,
    struct or complex array would otherwise fail in numpy or lose its imaginary part unseen)."""
    value = mat[name]
    if not isinstance(value, np.ndarray) or value.dtype.kind not in "biuf":
        kind = type(value).__name__ if not isinstance(value, np.ndarray) else f"an array of dtype {value.dtype}"
        raise HybridVioError(f"{name} must be a real numeric array, got {kind}", path=path)
    return value.astype(float)


def _frame_valid(mat: dict, n_rows: int, rows_per_frame: int, path: Path) -> np.ndarray:
    """frame_valid as a bool (n_intervals,): one 0/1 per row interval of the n_rows IMU rows."""
    values = _numeric_variable(mat, "frame_valid", path).reshape(-1)
    n_intervals = -(-(n_rows - 1) // rows_per_frame)
    if len(values) != n_intervals:
        raise HybridVioError(f"frame_valid must have one entry per IMU row interval ({n_intervals} for {n_rows} rows "
                             f"of {rows_per_frame} per frame), has {len(values)}", path=path)
    if not np.all((values == 0) | (values == 1)):
        raise HybridVioError("frame_valid must hold 0 (gap) or 1 (measured) only", path=path)
    return values.astype(bool)


def estimate_gravity_world(gt: Trajectory, imu: ImuSamples, T_cam_imu: np.ndarray) -> np.ndarray:
    """Gravity (3,) in the ground-truth world frame, from truth accelerations and measured specific force.

    f = R_world_imu^T (a_world - g), so g = a_world - R_world_imu f at every camera time; the mean over the
    sequence is robust to the IMU's timing error because a_world averages out over a drive. Magnitude fixed to
    GRAVITY_M_S2.
    """
    t = gt.t_s
    inside = (t > imu.t_s[0]) & (t < imu.t_s[-1])
    inside[[0, -1]] = False
    if inside.sum() < 3:
        return np.array([0.0, GRAVITY_M_S2, 0.0])
    p = gt.positions
    dt_prev, dt_next = np.diff(t)[:-1], np.diff(t)[1:]
    accel = np.zeros_like(p)
    accel[1:-1] = 2 * ((p[2:] - p[1:-1]) / dt_next[:, None] - (p[1:-1] - p[:-2]) / dt_prev[:, None]) \
        / (dt_prev + dt_next)[:, None]
    f = np.stack([np.interp(t, imu.t_s, imu.accel_m_s2[:, i]) for i in range(3)], axis=1)
    R_world_imu = gt.poses[:, :3, :3] @ T_cam_imu[:3, :3]
    g = (accel - np.einsum("nij,nj->ni", R_world_imu, f))[inside].mean(axis=0)
    return g / np.linalg.norm(g) * GRAVITY_M_S2


# ---------------------------------------------------------------- writer
def write_kitti_image(root: str | Path, seq: str, k: int, image: np.ndarray) -> None:
    """Write image k of sequence seq atomically: grey uint8 (H, W) as sequences/NN/image_0/%06d.png, RGB uint8
    (H, W, 3) as sequences/NN/image_2/%06d.png (KITTI's folder of the left colour camera)."""
    image = np.asarray(image)
    colour = image.ndim == 3
    if colour and image.shape[2] != 3:
        raise HybridVioError(f"an image must be (H, W) grey or (H, W, 3) RGB, got shape {image.shape}", frame=k)
    ok, data = cv2.imencode(".png", cv2.cvtColor(image, cv2.COLOR_RGB2BGR) if colour else image)
    if not ok:
        raise HybridVioError("PNG encoding failed", frame=k)
    folder = "image_2" if colour else "image_0"
    with atomic_write(Path(root) / "sequences" / seq / folder / f"{k:06d}.png", "wb") as handle:
        handle.write(data.tobytes())


def write_kitti_sequence(root: str | Path, seq: str, *, cam_t_s: np.ndarray, poses_T_world_cam: np.ndarray | None,
                         calib: Calibration, imu_timing: KittiImuTiming = KittiImuTiming(),
                         imu_rows: np.ndarray | None = None, frame_valid: np.ndarray | None = None,
                         imu_source: str = "none", gravity_world_m_s2=None, images=None,
                         graph_config: str = "") -> None:
    """Write one sequence in the KITTI layout (the images optionally); all files atomic, calib.yaml last: a sequence
    without it was not finished (an interrupted `generate`), and the loader refuses it.

    cam_t_s (N,); poses_T_world_cam (N, 4, 4) or None; imu_rows ((N-1)*rows_per_frame+1, 6) [accel, gyro] in the IMU
    frame of calib.T_cam_imu (nominal: the timing's rotation correction is applied on load) or None;
    frame_valid (N-1,) of the IMU row intervals; images: optional iterable of (k, uint8 image), grey (H, W) into
    image_0/ or RGB (H, W, 3) into image_2/, None for a dropped frame (no file is written).
    """
    root = Path(root)
    seq_dir = root / "sequences" / seq
    seq_dir.mkdir(parents=True, exist_ok=True)
    with atomic_write(seq_dir / "times.txt") as handle:
        handle.writelines(f"{t:.6f}\n" for t in cam_t_s)
    if poses_T_world_cam is not None:
        write_kitti_poses(root / "poses" / f"{seq}.txt", poses_T_world_cam)
    if imu_rows is not None:
        variables = {"imu_data_interp": np.asarray(imu_rows, dtype=float)}
        if frame_valid is not None:
            variables["frame_valid"] = np.asarray(frame_valid, dtype=np.uint8).reshape(1, -1)
        with atomic_write(root / "imu" / f"{seq}.mat", "wb") as handle:
            scipy.io.savemat(handle, variables)
    for k, image in images or ():
        if image is not None:
            write_kitti_image(root, seq, k, image)
    write_sequence_calib(root, seq, calib, imu_timing, imu_source if imu_rows is not None else "none",
                         gravity_world_m_s2, graph_config)
