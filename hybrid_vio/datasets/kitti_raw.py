"""KITTI raw drives: OXTS packets, timestamps, camera image lists and the per-date calibration files.

Layout under a raw root (as the KITTI raw downloads unpack):
    <date>/calib_imu_to_velo.txt, calib_velo_to_cam.txt, calib_cam_to_cam.txt
    <date>/<date>_drive_<NNNN>_sync/      rectified images and 10 Hz OXTS, one OXTS packet per image
    <date>/<date>_drive_<NNNN>_extract/   raw images and the ~100 Hz OXTS stream (has holes and glitches)
      oxts/timestamps.txt                 one line per packet: 2011-09-30 12:40:42.123456789
      oxts/data/0000000000.txt            one line of 30 numbers, OXTS_FIELDS
      image_00 .. image_03/timestamps.txt, image_0X/data/*.png

Timestamps are kept as integer nanoseconds on KITTI's clock (read as UTC): float seconds since 1970 would lose
the sub-microsecond digits. OXTS frame (KITTI raw `dataformat.txt`): ax..az and wx..wz are in the IMU body frame,
x forward, y left, z up; accelerations are specific force (about +9.8 m/s^2 on z at rest).

Every parse error raises `HybridVioError` naming the file and the 1-based line.
"""
from __future__ import annotations

import datetime as _dt
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from hybrid_vio.conventions import make_transform
from hybrid_vio.errors import HybridVioError
from hybrid_vio.formats import read_table
from hybrid_vio.io_utils import ascii_digits, text_lines
from hybrid_vio.sanitize import imu_gap_threshold_s
from hybrid_vio.sequence import CameraIntrinsics
from hybrid_vio.trajectory import check_rotations

OXTS_FIELDS = ("lat", "lon", "alt", "roll", "pitch", "yaw", "vn", "ve", "vf", "vl", "vu",
               "ax", "ay", "az", "af", "al", "au", "wx", "wy", "wz", "wf", "wl", "wu",
               "pos_accuracy", "vel_accuracy", "navstat", "numsats", "posmode", "velmode", "orimode")
OXTS_ACCEL_COLUMNS = (11, 12, 13)  # ax, ay, az: m/s^2, IMU frame
OXTS_GYRO_COLUMNS = (17, 18, 19)  # wx, wy, wz: rad/s, IMU frame
CALIB_FILES = ("calib_imu_to_velo.txt", "calib_velo_to_cam.txt", "calib_cam_to_cam.txt")
_EPOCH = _dt.datetime(1970, 1, 1)


# ---------------------------------------------------------------- timestamps
def parse_timestamp_ns(text: str, path: str | Path | None = None, line: int | None = None) -> int:
    """'2011-09-30 12:40:42.123456789' -> integer nanoseconds since 1970-01-01 (the fraction may have 0-9 digits)."""
    text = text.strip()
    stamp, _, fraction = text.partition(".")
    try:
        whole = _dt.datetime.strptime(stamp, "%Y-%m-%d %H:%M:%S")
        if len(fraction) > 9 or (fraction and not ascii_digits(fraction)):
            raise ValueError
    except ValueError:
        raise HybridVioError(f"not a timestamp of the form 'YYYY-MM-DD HH:MM:SS.fffffffff': {text!r}",
                             path=path, line=line) from None
    seconds = (whole - _EPOCH) // _dt.timedelta(seconds=1)
    return seconds * 1_000_000_000 + int(fraction.ljust(9, "0") or 0)


def read_timestamps(path: str | Path) -> np.ndarray:
    """A KITTI timestamps.txt -> (N,) int64 ns, one per line. Trailing empty lines are allowed, inner ones are not."""
    path = Path(path)
    if not path.is_file():
        raise HybridVioError("file not found", path=path)
    lines = [text.rstrip("\n") for text in text_lines(path)]
    while lines and not lines[-1].strip():
        lines.pop()
    if not lines:
        raise HybridVioError("file holds no timestamps", path=path)
    out = np.empty(len(lines), dtype=np.int64)
    for k, text in enumerate(lines):
        if not text.strip():
            raise HybridVioError("empty line", path=path, line=k + 1)
        out[k] = parse_timestamp_ns(text, path, k + 1)
    return out


def check_increasing_ns(t_ns: np.ndarray, path: str | Path) -> None:
    """Raise a HybridVioError naming path:line at the first timestamp of t_ns (N,) that does not increase."""
    bad = np.flatnonzero(np.diff(t_ns) <= 0)
    if bad.size:
        k = int(bad[0]) + 1
        raise HybridVioError(f"timestamp does not increase ({(t_ns[k] - t_ns[k - 1]) * 1e-9:+.9f} s after the "
                             f"line before)", path=path, line=k + 1)


# ---------------------------------------------------------------- OXTS
@dataclass(frozen=True)
class OxtsStream:
    """OXTS packets of one drive: t_ns (M,) int64 as recorded (may repeat or go backwards in _extract drives),
    packets (M, 30) in OXTS_FIELDS order; folder: the drive's oxts/ folder."""

    t_ns: np.ndarray
    packets: np.ndarray
    folder: Path

    @property
    def accel_m_s2(self) -> np.ndarray:
        """(M, 3) specific force [ax, ay, az], IMU frame (x forward, y left, z up)."""
        return self.packets[:, list(OXTS_ACCEL_COLUMNS)]

    @property
    def gyro_rad_s(self) -> np.ndarray:
        """(M, 3) angular rate [wx, wy, wz], IMU frame (x forward, y left, z up)."""
        return self.packets[:, list(OXTS_GYRO_COLUMNS)]


def read_oxts_packet(path: str | Path) -> np.ndarray:
    """One oxts/data/NNNNNNNNNN.txt -> (30,) values in OXTS_FIELDS order."""
    values, lines = read_table(path, len(OXTS_FIELDS))
    if len(values) != 1:
        raise HybridVioError(f"an OXTS packet file holds one line of {len(OXTS_FIELDS)} numbers, found "
                             f"{len(values)} lines", path=path, line=int(lines[1]))
    return values[0]


def read_oxts(oxts_folder: str | Path, progress: bool = False) -> OxtsStream:
    """A drive's oxts/ folder (timestamps.txt + data/*.txt) -> OxtsStream.

    The packet files are the sorted data/*.txt; there must be exactly one per timestamp line.
    progress: show a tqdm bar while reading the packet files (an _extract drive has tens of thousands).
    """
    folder = Path(oxts_folder)
    t_ns = read_timestamps(folder / "timestamps.txt")
    data = folder / "data"
    if not data.is_dir():
        raise HybridVioError("folder of OXTS packets not found", path=data)
    files = sorted(data.glob("*.txt"))
    if len(files) != len(t_ns):
        raise HybridVioError(f"{len(files)} packet files in {data} but {len(t_ns)} timestamps",
                             path=folder / "timestamps.txt")
    from hybrid_vio.progress import progress_iter
    files_iter = progress_iter(files, desc=f"OXTS {folder.parent.name}", unit="packet", enabled=progress, leave=False)
    packets = np.stack([read_oxts_packet(p) for p in files_iter]) if files else np.zeros((0, len(OXTS_FIELDS)))
    return OxtsStream(t_ns, packets, folder)


# ---------------------------------------------------------------- calibration files
def read_calib_file(path: str | Path) -> dict[str, np.ndarray | str]:
    """A KITTI raw calib_*.txt -> {key: (n,) float array}; `calib_time` stays a string."""
    path = Path(path)
    if not path.is_file():
        raise HybridVioError("calibration file not found", path=path)
    out: dict[str, np.ndarray | str] = {}
    for number, text in enumerate(text_lines(path), start=1):
        if not text.strip():
            continue
        key, sep, rest = text.partition(":")
        key = key.strip()
        if not sep or not key:
            raise HybridVioError("expected 'key: values'", path=path, line=number)
        if key == "calib_time":
            out[key] = rest.strip()
            continue
        try:
            values = np.array([float(v) for v in rest.split()])
        except ValueError:
            bad = next(v for v in rest.split() if not _is_float(v))
            raise HybridVioError(f"key {key!r}: not a number: {bad!r}", path=path, line=number) from None
        if not np.all(np.isfinite(values)):
            raise HybridVioError(f"key {key!r}: value is NaN or infinite", path=path, line=number)
        out[key] = values
    return out


def _is_float(text: str) -> bool:
    try:
        float(text)
        return True
    except ValueError:
        return False


def _get(calib: dict, key: str, size: int, path: Path) -> np.ndarray:
    if key not in calib:
        raise HybridVioError(f"key {key!r} is missing", path=path)
    value = calib[key]
    if isinstance(value, str) or value.size != size:
        raise HybridVioError(f"key {key!r} must hold {size} numbers, holds "
                             f"{0 if isinstance(value, str) else value.size}", path=path)
    return value


def _rigid(calib: dict, path: Path) -> np.ndarray:
    R = _get(calib, "R", 9, path).reshape(3, 3)
    check_rotations(R[None], "the 'R' matrix", path=path)
    return make_transform(R, _get(calib, "T", 3, path))


@dataclass(frozen=True)
class RawCalibration:
    """Calibration of one recording date from its three files.

    T_velo_imu, T_cam0_velo (4, 4): map IMU / Velodyne points into the Velodyne / unrectified camera 0 frame;
    R_rect_00 (3, 3): rectifying rotation of camera 0; cam0_rect: intrinsics and size of rectified camera 0
    (P_rect_00, S_rect_00: what the odometry images are); files: the three paths read.
    """

    T_velo_imu: np.ndarray
    T_cam0_velo: np.ndarray
    R_rect_00: np.ndarray
    cam0_rect: CameraIntrinsics
    files: tuple[Path, ...] = field(default=())

    @property
    def T_cam0_imu(self) -> np.ndarray:
        """(4, 4) T_cam0_velo @ T_velo_imu; the rectification rotation (about 0.5 deg) is left out, as in
        notes/kitti.md and the project's odometry constants."""
        return self.T_cam0_velo @ self.T_velo_imu


def read_raw_calibration(date_folder: str | Path) -> RawCalibration:
    """<raw root>/<date>/ -> RawCalibration from calib_imu_to_velo.txt, calib_velo_to_cam.txt, calib_cam_to_cam.txt."""
    folder = Path(date_folder)
    paths = tuple(folder / name for name in CALIB_FILES)
    imu_velo, velo_cam, cam_cam = (read_calib_file(p) for p in paths)
    P = _get(cam_cam, "P_rect_00", 12, paths[2]).reshape(3, 4)
    size = _get(cam_cam, "S_rect_00", 2, paths[2])
    R_rect = _get(cam_cam, "R_rect_00", 9, paths[2]).reshape(3, 3)
    check_rotations(R_rect[None], "the 'R_rect_00' matrix", path=paths[2])
    camera = CameraIntrinsics(float(P[0, 0]), float(P[1, 1]), float(P[0, 2]), float(P[1, 2]),
                              int(round(size[0])), int(round(size[1])))
    return RawCalibration(_rigid(imu_velo, paths[0]), _rigid(velo_cam, paths[1]), R_rect, camera, paths)


# ---------------------------------------------------------------- drives
@dataclass(frozen=True)
class RawDrive:
    """One drive folder: root (the raw root), date ('2011_09_30'), drive ('0018'), kind ('sync' or 'extract')."""

    root: Path
    date: str
    drive: str
    kind: str

    @property
    def path(self) -> Path:
        return self.root / self.date / f"{self.date}_drive_{self.drive}_{self.kind}"

    def oxts(self, progress: bool = False) -> OxtsStream:
        return read_oxts(self.path / "oxts", progress)

    def oxts_timestamps_ns(self) -> np.ndarray:
        return read_timestamps(self.path / "oxts" / "timestamps.txt")

    def camera_timestamps_ns(self, camera: int = 0) -> np.ndarray:
        """(N,) int64 ns of image_0<camera>/timestamps.txt, checked to increase."""
        path = self.path / f"image_{camera:02d}" / "timestamps.txt"
        t_ns = read_timestamps(path)
        check_increasing_ns(t_ns, path)
        return t_ns

    def has_camera(self, camera: int = 0) -> bool:
        return (self.path / f"image_{camera:02d}" / "timestamps.txt").is_file()

    def image_paths(self, camera: int = 0) -> list[Path]:
        """The image_0<camera>/data/*.png files, sorted (one per timestamp line)."""
        return sorted((self.path / f"image_{camera:02d}" / "data").glob("*.png"))

    def calibration(self) -> RawCalibration:
        return read_raw_calibration(self.root / self.date)


def find_drive(raw_root: str | Path, date: str, drive: str, kind: str) -> RawDrive:
    """The drive folder <raw_root>/<date>/<date>_drive_<drive>_<kind>/, which must exist."""
    if kind not in ("sync", "extract"):
        raise HybridVioError(f"drive kind must be 'sync' or 'extract', got {kind!r}")
    found = RawDrive(Path(raw_root), date, drive, kind)
    if not found.path.is_dir():
        raise HybridVioError(f"KITTI raw drive folder not found (download the '{kind}' data of drive {drive})",
                             path=found.path)
    return found


# ---------------------------------------------------------------- resampling onto camera frames
@dataclass(frozen=True)
class AlignedImu:
    """IMU resampled onto camera frame intervals.

    rows ((N-1)*rows_per_frame + 1, 6) [ax ay az wx wy wz]: row rows_per_frame*i + k is at
    t_i + k/rows_per_frame * (t_i+1 - t_i); frame_valid (N-1,) bool: False where the raw stream has a gap inside
    (or does not cover) the interval; rows there are still filled (linear across the gap, or held at the ends).
    gaps: raw-stream gap events found (spacing above the limit, or a run of non-increasing timestamps);
    dropped: raw samples dropped because their timestamp did not increase.
    """

    rows: np.ndarray
    frame_valid: np.ndarray
    gaps: int
    dropped: int


def align_imu_to_frames(raw_t_ns: np.ndarray, raw_values: np.ndarray, frame_t_ns: np.ndarray,
                        rows_per_frame: int = 10, nominal_dt_s: float = 0.01) -> AlignedImu:
    """Resample a raw IMU stream onto camera frames by timestamp (linear interpolation per column).

    raw_t_ns (M,) int64 as recorded; raw_values (M, C); frame_t_ns (N,) strictly increasing.
    A raw sample whose time does not exceed every earlier one is dropped (the stream is kept monotonic); kept samples
    further apart than the loaders' rule allows (`hybrid_vio.sanitize.imu_gap_threshold_s`: 2.5 nominal periods, so
    a lone dropped sample is bridged, two in a row make a gap) are a gap.
    A frame interval [t_i, t_i+1] is invalid when it overlaps a gap or reaches outside the stream.
    """
    raw_t_ns = np.asarray(raw_t_ns, dtype=np.int64)
    frame_t_ns = np.asarray(frame_t_ns, dtype=np.int64)
    values = np.asarray(raw_values, dtype=float)
    if len(frame_t_ns) < 2:
        raise HybridVioError(f"need at least 2 camera frames, got {len(frame_t_ns)}")
    if len(raw_t_ns) < 2:
        raise HybridVioError(f"need at least 2 IMU samples, got {len(raw_t_ns)}")
    t0 = frame_t_ns[0]
    running_max = np.maximum.accumulate(raw_t_ns)
    keep = np.concatenate([[True], raw_t_ns[1:] > running_max[:-1]])
    kept = np.flatnonzero(keep)
    t = (raw_t_ns[kept] - t0) * 1e-9
    v = values[kept]
    gap_pair = np.diff(t) > imu_gap_threshold_s(nominal_dt_s)

    tf = (frame_t_ns - t0) * 1e-9
    frac = np.arange(rows_per_frame) / rows_per_frame
    t_rows = np.concatenate([(tf[:-1, None] + frac[None, :] * np.diff(tf)[:, None]).ravel(), tf[-1:]])
    rows = np.stack([np.interp(t_rows, t, v[:, c]) for c in range(v.shape[1])], axis=1)

    n_int = len(tf) - 1
    bad = np.zeros(n_int + 1, dtype=int)  # difference array over intervals
    for j in np.flatnonzero(gap_pair):
        lo = max(int(np.searchsorted(tf, t[j], side="right")) - 1, 0)  # first interval with t_i+1 > t_a
        hi = min(int(np.searchsorted(tf, t[j + 1], side="left")), n_int)  # intervals i < hi have t_i < t_b
        if hi > lo:
            bad[lo] += 1
            bad[hi] -= 1
    valid = np.cumsum(bad[:-1]) == 0
    valid &= (tf[:-1] >= t[0]) & (tf[1:] <= t[-1])
    return AlignedImu(rows, valid, int(gap_pair.sum()), int((~keep).sum()))


# ---------------------------------------------------------------- raw drive -> odometry layout
NOMINAL_IMU_DT_S = 0.01  # the OXTS stream's nominal sample period


def devkit_drive(seq: str) -> tuple[str, str, int, int]:
    """The devkit drive table's (date, drive number, first frame, last frame) of odometry sequence seq."""
    from hybrid_vio.datasets.kitti import DRIVES
    if seq not in DRIVES:
        raise HybridVioError(f"sequence {seq!r} is not in the devkit drive table (known: {', '.join(DRIVES)})")
    return DRIVES[seq]


def prepare_sequence(raw_root: str | Path, odometry_root: str | Path, seq: str, out: str | Path, *,
                     drive: tuple[str, str, int, int] | None = None, rows_per_frame: int = 10,
                     progress: bool = False) -> dict:
    """The 100 Hz IMU of KITTI raw, aligned by timestamp to the frames of odometry sequence `seq`, written to `out`
    in the layout that `hybrid_vio.datasets.kitti.load_kitti_odometry` reads; returns a report dict.

    The devkit's drive table (`kitti.DRIVES`, or `drive`: (date, drive number, first frame, last frame)) names the
    raw drive and the range of its synced frames that the sequence is. The frame times are the synced drive's
    image_00 timestamps (its OXTS timestamps where there are no images); the IMU is the unsynced `_extract`
    drive's OXTS stream, resampled by linear interpolation at rows_per_frame evenly spaced instants per frame
    interval (raw samples further apart than 2.5 x 10 ms make a gap: the loaders' rule). Written:

        OUT/imu/NN.mat               imu_data_interp ((N-1)*10+1, 6) [ax ay az wx wy wz], IMU frame; frame_valid (N-1,)
        OUT/sequences/NN/times.txt   frame times, seconds from the first frame
        OUT/sequences/NN/calib.yaml  camera 0 (rectified) and nominal T_cam0_imu from the raw calibration files,
                                     and the IMU timing of these rows (image k at row 10 k, rows follow the frames)
        OUT/poses/NN.txt             the odometry ground truth, copied

    Where odometry_root has the odometry's own sequences/NN/times.txt, it is compared with the frame times found
    here (a check of the drive table: report key times_diff_ms); if out is odometry_root, that file is then
    replaced by the times found here. Report keys: frames, raw_samples, gaps, dropped, valid_intervals, intervals,
    frame_period_s, drive, first, last, times_diff_ms.
    """
    import shutil

    from hybrid_vio.datasets.kitti import KittiImuTiming, write_kitti_sequence
    from hybrid_vio.formats import read_kitti_poses
    from hybrid_vio.io_utils import atomic_write
    from hybrid_vio.sequence import Calibration

    if drive is None:
        drive = devkit_drive(seq)
    date, number, first, last = drive
    raw_root, out = Path(raw_root), Path(out)

    if not 0 <= first <= last - 1:
        raise HybridVioError(f"sequence {seq}: frame range {first}-{last} must be increasing and start at >= 0")
    sync = find_drive(raw_root, date, number, "sync")
    raw_calib = sync.calibration()  # before the long OXTS read: fail early on a bad calibration file
    if sync.has_camera(0):
        frame_source = sync.path / "image_00" / "timestamps.txt"
        t_all = sync.camera_timestamps_ns(0)
    else:
        frame_source = sync.path / "oxts" / "timestamps.txt"
        t_all = sync.oxts_timestamps_ns()
        check_increasing_ns(t_all, frame_source)
    if len(t_all) <= last:
        raise HybridVioError(f"sequence {seq} is synced frames {first}-{last} of drive {number}, but this file has "
                             f"only {len(t_all)} timestamps", path=frame_source)
    frame_t_ns = t_all[first:last + 1]
    n = len(frame_t_ns)

    poses_path = Path(odometry_root) / "poses" / f"{seq}.txt"
    poses = read_kitti_poses(poses_path)
    if len(poses) != n:
        raise HybridVioError(f"{len(poses)} poses, but sequence {seq} is {n} frames ({first}-{last}) of drive "
                             f"{date}_drive_{number}", path=poses_path)

    cam_t_s = (frame_t_ns - frame_t_ns[0]) * 1e-9
    official_times = Path(odometry_root) / "sequences" / seq / "times.txt"
    times_diff_ms = None
    if official_times.is_file():  # the odometry download's own frame times: a check of the drive table
        official = read_table(official_times, 1)[0][:, 0]
        if len(official) != n:
            raise HybridVioError(f"{len(official)} frame times, but sequence {seq} is {n} frames ({first}-{last}) "
                                 f"of drive {date}_drive_{number}", path=official_times)
        times_diff_ms = float(np.max(np.abs(official - cam_t_s)) * 1e3)

    extract = find_drive(raw_root, date, number, "extract")
    stream = extract.oxts(progress=progress)
    if len(stream.t_ns) == 0 or stream.t_ns.max() <= frame_t_ns[0] or stream.t_ns.min() >= frame_t_ns[-1]:
        raise HybridVioError(f"the OXTS stream does not overlap the {n} frames of sequence {seq} in time "
                             "(wrong drive?)", path=stream.folder / "timestamps.txt")
    aligned = align_imu_to_frames(stream.t_ns, np.concatenate([stream.accel_m_s2, stream.gyro_rad_s], axis=1),
                                  frame_t_ns, rows_per_frame, NOMINAL_IMU_DT_S)

    calib = Calibration(raw_calib.cam0_rect, raw_calib.T_cam0_imu,
                        source=f"KITTI raw calibration files of {date} (P_rect_00, T_cam0_velo @ T_velo_imu)")
    period = float(cam_t_s[-1] / (n - 1))
    timing = KittiImuTiming(
        frame_period_s=period, image_row_offset=0.0, rows_per_frame=rows_per_frame, rows_follow_frame_times=True,
        source=f"hybrid-vio prepare-kitti: rows resampled at the image times of {date}_drive_{number}_sync frames "
               f"{first}-{last} (period = their mean interval); rotation not calibrated")
    write_kitti_sequence(out, seq, cam_t_s=cam_t_s, poses_T_world_cam=None, calib=calib, imu_timing=timing,
                         imu_rows=aligned.rows, frame_valid=aligned.frame_valid.astype(np.uint8), imu_source="real")
    target = out / "poses" / f"{seq}.txt"
    if not (target.exists() and target.resolve() == poses_path.resolve()):
        with open(poses_path, "rb") as src, atomic_write(target, "wb") as dst:
            shutil.copyfileobj(src, dst)
    return {"frames": n, "raw_samples": len(stream.t_ns), "gaps": aligned.gaps, "dropped": aligned.dropped,
            "valid_intervals": int(aligned.frame_valid.sum()), "intervals": n - 1, "frame_period_s": period,
            "drive": f"{date}_drive_{number}", "first": first, "last": last, "times_diff_ms": times_diff_ms}
