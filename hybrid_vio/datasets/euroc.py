"""EuRoC MAV ASL layout loader (`mav0/cam0`, `mav0/imu0`, `mav0/state_groundtruth_estimate0`).

Frames: the body frame B is the IMU frame (imu0's T_BS is the identity in EuRoC); `cam0/sensor.yaml` T_BS is
T_body_cam. Ground truth rows are T_world_body (Vicon world, z up, gravity -z), interpolated to the image times and
moved to the camera: T_world_cam = T_world_body @ T_body_cam.

At the boundary (`hybrid_vio.sanitize`): rows of cam0/data.csv whose timestamp does not increase (a duplicated or
decreasing row) and IMU rows with a NaN or a non-increasing timestamp are dropped with one warning each; IMU gaps
are marked by the project's rule from imu0's nominal rate (`rate_hz`).
"""
from __future__ import annotations

import json
import logging
import math
from pathlib import Path

import numpy as np

from hybrid_vio.config import finite_number, load_yaml_mapping
from hybrid_vio.conventions import se3_inverse
from hybrid_vio.errors import HybridVioError
from hybrid_vio.formats import read_euroc_gt, read_table
from hybrid_vio.io_utils import ascii_digits
from hybrid_vio.sanitize import (check_imu_covers_images, clean_imu_samples, imu_interval_coverage, increasing,
                                 warn_dropped_frames)
from hybrid_vio.sequence import GRAVITY_M_S2, Calibration, CameraIntrinsics, ImageSource, ImuSamples, Sequence
from hybrid_vio.trajectory import check_transform

log = logging.getLogger(__name__)

GRAVITY_WORLD_M_S2 = np.array([0.0, 0.0, -GRAVITY_M_S2])  # the Vicon world is z up


def _mav0(path: Path) -> Path:
    path = Path(path)
    mav0 = path if path.name == "mav0" else path / "mav0"
    if not mav0.is_dir():
        raise HybridVioError("no mav0/ folder (expected the EuRoC ASL layout)", path=path)
    return mav0


def _sensor_transform(yaml_path: Path) -> np.ndarray:
    data = load_yaml_mapping(yaml_path)
    try:
        T = np.array(data["T_BS"]["data"], dtype=float).reshape(4, 4)
    except (KeyError, TypeError, ValueError):
        raise HybridVioError("T_BS must hold 16 numbers under 'data'", path=yaml_path, key="T_BS") from None
    return check_transform(T, "T_BS", path=yaml_path)


def read_T_body_sensor(yaml_path: str | Path) -> np.ndarray:
    """T_BS (4, 4) of a sensor.yaml: maps points of that sensor's frame into the body (IMU) frame."""
    return _sensor_transform(Path(yaml_path))


def read_camera_calibration(mav0: Path) -> tuple[CameraIntrinsics, np.ndarray]:
    """(intrinsics, T_body_cam) of cam0."""
    path = mav0 / "cam0" / "sensor.yaml"
    data = load_yaml_mapping(path)
    try:
        fx, fy, cx, cy = (float(v) for v in data["intrinsics"])
        width, height = (int(v) for v in data["resolution"])
        if [width, height] != list(data["resolution"]):  # 752.7 is not a pixel count
            raise ValueError(f"resolution must be two whole numbers, got {data['resolution']}")
        distortion = tuple(float(v) for v in data.get("distortion_coefficients") or ())
    except (KeyError, TypeError, ValueError) as err:
        raise HybridVioError(f"camera calibration incomplete or malformed ({err})", path=path) from None
    # no distortion_model (or an empty one): radial-tangential where there are coefficients, as EuRoC and Kalibr
    # read it
    model = data.get("distortion_model") or ""
    try:
        camera = CameraIntrinsics(fx, fy, cx, cy, width, height, distortion, str(model))
    except HybridVioError as err:
        raise HybridVioError(err.what, path=path) from None
    return camera, _sensor_transform(path)


def read_imu_csv(path: Path) -> ImuSamples:
    """imu0/data.csv: t_ns, gyro x y z (rad/s), accel x y z (m/s^2); rows with a NaN or a timestamp that does not
    increase are dropped with one warning (`sanitize.clean_imu_samples`)."""
    values, lines = read_table(path, 7, delimiter=",", finite=False)
    return clean_imu_samples(values[:, 0] * 1e-9, values[:, 1:4], values[:, 4:7], str(path), lines)[0]


def read_imu_rate_hz(path: Path) -> float | None:
    """imu0/sensor.yaml's nominal sample rate (rate_hz), None if absent."""
    value = load_yaml_mapping(path).get("rate_hz")
    try:
        rate = None if value is None else float(value)
    except (TypeError, ValueError, OverflowError):  # OverflowError: a whole number past float's range
        raise HybridVioError(f"rate_hz must be a number, got {value!r}", path=path, key="rate_hz") from None
    if rate is not None and not 0 < rate < math.inf:
        raise HybridVioError(f"rate_hz must be a finite number > 0, got {rate}", path=path, key="rate_hz")
    return rate


def read_imu_noise(path: Path) -> dict:
    """imu0/sensor.yaml's noise densities and random walks present ({key: value}, IMU_NOISE_KEYS), each a finite
    number >= 0."""
    data = load_yaml_mapping(path)
    noise = {}
    for key in (k for k in IMU_NOISE_KEYS if k in data):
        value = data[key]
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not (finite_number(value) and value >= 0):
            raise HybridVioError(f"expected a finite number >= 0, got {value!r}", path=path, key=key)
        noise[key] = float(value)
    return noise


def sequence_name(path: str | Path) -> str:
    """The name of the EuRoC sequence at path (the folder holding mav0/, or mav0/ itself): that folder's name."""
    return _mav0(Path(path)).resolve().parent.name


def load_euroc(path: str | Path, *, with_images: bool = True) -> Sequence:
    """Load a EuRoC sequence folder (the one holding mav0/, or mav0/ itself)."""
    mav0 = _mav0(Path(path))
    camera, T_body_cam = read_camera_calibration(mav0)
    T_body_imu = _sensor_transform(mav0 / "imu0" / "sensor.yaml")
    calib = Calibration(camera, se3_inverse(T_body_cam) @ T_body_imu, source=f"{mav0}/cam0/sensor.yaml")

    frames_csv = mav0 / "cam0" / "data.csv"
    table, lines = _read_image_list(frames_csv)
    cam_t_ns = np.array([t for t, _ in table], dtype=np.int64)
    keep = increasing(cam_t_ns)
    warn_dropped_frames(str(frames_csv), keep, cam_t_ns * 1e-9, lines)
    table = [row for row, k in zip(table, keep) if k]
    cam_t_s = cam_t_ns[keep] * 1e-9

    gt_path = mav0 / "state_groundtruth_estimate0" / "data.csv"
    gt, gt_states = None, {}
    if gt_path.is_file():
        body, extras = read_euroc_gt(gt_path)
        inside = _inside_ground_truth(cam_t_s, body.t_s, gt_path)
        table, cam_t_s = [row for row, k in zip(table, inside) if k], cam_t_s[inside]
        gt = body.interpolate(cam_t_s).with_frame(T_body_cam)
        gt_states = {name: np.stack([np.interp(cam_t_s, body.t_s, v[:, i]) for i in range(3)], axis=1)
                     for name, v in extras.items()}
    images = ImageSource([mav0 / "cam0" / "data" / name for _, name in table], camera.width, camera.height) \
        if with_images else None

    imu_yaml = mav0 / "imu0" / "sensor.yaml"
    imu = read_imu_csv(mav0 / "imu0" / "data.csv")
    if len(imu.t_s) < 2:
        raise HybridVioError(f"the IMU holds {len(imu.t_s)} usable sample(s)", path=mav0 / "imu0" / "data.csv")
    rate_hz = read_imu_rate_hz(imu_yaml)
    period = 1.0 / rate_hz if rate_hz else float(np.median(np.diff(imu.t_s)))
    covered = imu_interval_coverage(imu.t_s, cam_t_s, period)
    check_imu_covers_images(imu.t_s, cam_t_s, covered, mav0 / "imu0" / "data.csv")
    return Sequence(name=sequence_name(path), cam_t_s=cam_t_s, calib=calib, images=images, imu=imu, gt=gt,
                    gravity_world_m_s2=GRAVITY_WORLD_M_S2.copy(), imu_noise=read_imu_noise(imu_yaml),
                    gt_states=gt_states, imu_interval_valid=covered, imu_period_s=period)


def _inside_ground_truth(cam_t_s: np.ndarray, gt_t_s: np.ndarray, gt_path: Path) -> np.ndarray:
    """(N,) bool: the images inside the ground truth's time span. The others (the official EuRoC ground truth starts
    about a second after cam0) are left out with a warning; none inside is a HybridVioError."""
    if len(gt_t_s) < 2:
        raise HybridVioError(f"the ground truth holds {len(gt_t_s)} pose(s); interpolating it needs 2", path=gt_path)
    inside = (cam_t_s >= gt_t_s[0]) & (cam_t_s <= gt_t_s[-1])
    if not inside.any():
        raise HybridVioError(f"the ground truth ({gt_t_s[0]:.3f} to {gt_t_s[-1]:.3f} s) covers none of the images "
                             f"({cam_t_s[0]:.3f} to {cam_t_s[-1]:.3f} s)", path=gt_path)
    if not inside.all():
        log.warning("%s: %d of %d images lie outside the ground truth's time span (%.3f to %.3f s) and are left out "
                    "(%d before it, %d after it)", gt_path, int((~inside).sum()), len(inside), gt_t_s[0], gt_t_s[-1],
                    int((cam_t_s < gt_t_s[0]).sum()), int((cam_t_s > gt_t_s[-1]).sum()))
    return inside


def _read_image_list(path: Path) -> tuple[list[tuple[int, str]], np.ndarray]:
    """cam0/data.csv -> ([(t_ns, file name)], line numbers (N,)), in file order (times not yet checked)."""
    if not path.is_file():
        raise HybridVioError("file not found", path=path)
    rows, lines = [], []
    from hybrid_vio.io_utils import text_lines
    for number, text in enumerate(text_lines(path), start=1):
        text = text.strip()
        if not text or text.startswith("#"):
            continue
        fields = [f.strip() for f in text.split(",")]
        if len(fields) != 2:
            raise HybridVioError(f"expected 2 columns (timestamp, filename), found {len(fields)}",
                                 path=path, line=number)
        if not ascii_digits(fields[0]):
            raise HybridVioError(f"timestamp is not a whole number of ns: {fields[0]!r}", path=path, line=number)
        rows.append((int(fields[0]), fields[1]))
        lines.append(number)
    if not rows:
        raise HybridVioError("no images listed", path=path)
    return rows, np.array(lines)


# ---------------------------------------------------------------- writers (the same layout, read back by load_euroc)
IMU_CSV_HEADER = ("#timestamp [ns],w_RS_S_x [rad s^-1],w_RS_S_y [rad s^-1],w_RS_S_z [rad s^-1],"
                  "a_RS_S_x [m s^-2],a_RS_S_y [m s^-2],a_RS_S_z [m s^-2]")
IMU_NOISE_KEYS = ("gyroscope_noise_density", "gyroscope_random_walk", "accelerometer_noise_density",
                  "accelerometer_random_walk")


def write_imu_csv(path: Path, t_ns: np.ndarray, gyro_rad_s: np.ndarray, accel_m_s2: np.ndarray) -> None:
    """imu0/data.csv (atomic): t_ns (M,) int, gyro_rad_s (M, 3), accel_m_s2 (M, 3), values written exactly (repr)."""
    from hybrid_vio.io_utils import atomic_write
    with atomic_write(path) as handle:
        handle.write(IMU_CSV_HEADER + "\n")
        for t, w, a in zip(np.asarray(t_ns, dtype=np.int64).tolist(), np.asarray(gyro_rad_s, dtype=float).tolist(),
                           np.asarray(accel_m_s2, dtype=float).tolist()):
            handle.write(f"{t}," + ",".join(repr(v) for v in (*w, *a)) + "\n")


def write_image_list(path: Path, t_ns: np.ndarray) -> None:
    """cam0/data.csv (atomic): one row `t_ns,t_ns.png` per image, t_ns (N,) int increasing."""
    from hybrid_vio.io_utils import atomic_write
    with atomic_write(path) as handle:
        handle.write("#timestamp [ns],filename\n")
        for t in np.asarray(t_ns, dtype=np.int64).tolist():
            handle.write(f"{t},{t}.png\n")


def write_sensor_yaml(path: Path, fields: dict, T_BS: np.ndarray) -> None:
    """A sensor.yaml as EuRoC writes it (`%YAML:1.0` header, T_BS (4, 4) as rows/cols/data, one row a line), atomic.

    fields: sensor_type, comment, then the other keys in order (rate_hz, resolution, intrinsics, ...), each a scalar
    or a list of scalars; floats are written exactly (repr)."""
    from hybrid_vio.io_utils import atomic_write
    rows = np.asarray(T_BS, dtype=float).reshape(4, 4).tolist()
    matrix = ",\n         ".join(", ".join(repr(v) for v in row) for row in rows)
    lines = [f"{k}: {_yaml_value(fields[k])}" for k in ("sensor_type", "comment") if k in fields]
    lines.append(f"T_BS:\n  cols: 4\n  rows: 4\n  data: [{matrix}]")
    lines += [f"{k}: {_yaml_value(v)}" for k, v in fields.items() if k not in ("sensor_type", "comment")]
    with atomic_write(path) as handle:
        handle.write("%YAML:1.0\n" + "\n".join(lines) + "\n")


def _yaml_value(value) -> str:
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(_yaml_value(v) for v in value) + "]"
    if value is None:
        return "null"
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, (int, float, np.integer, np.floating)):
        return repr(float(value)) if isinstance(value, (float, np.floating)) else str(int(value))
    return json.dumps(str(value))  # a JSON string is a YAML double-quoted scalar
