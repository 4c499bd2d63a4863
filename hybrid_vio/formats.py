"""THE module that owns trajectory file formats; each has a round-trip test and a test against evo's readers.

- KITTI: one line per pose, the 3x4 [R | t] of T_world_frame row-major, 12 numbers, no timestamps.
- TUM: `t x y z qx qy qz qw` (seconds; quaternion x, y, z, w), space separated, `#` comments.
- EuRoC ground truth csv: `t_ns, p x y z, q w x y z[, v x y z, b_w x y z, b_a x y z]`, `#` header.

Readers validate every line (column count, numbers, finite values, increasing time, rotations) and raise a
`HybridVioError` naming the file and line. Writers are atomic.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from hybrid_vio.conventions import make_transform, matrix_to_quat_xyzw, quat_wxyz_to_xyzw, quat_xyzw_to_matrix
from hybrid_vio.errors import HybridVioError
from hybrid_vio.io_utils import atomic_write, text_lines
from hybrid_vio.trajectory import Trajectory, check_rotations, check_timestamps

FORMATS = ("kitti", "tum", "euroc")


def read_table(path: str | Path, columns: int | tuple[int, int], delimiter: str | None = None,
               comment: str = "#", finite: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """Parse a numeric text table. columns: an exact count, or (min, max). Returns (values (N, C), line numbers (N,)).

    Every row must have the same number of columns; each bad line is reported with its 1-based line number.
    finite: a NaN or infinite value is an error (False: kept, for samples the caller drops at its boundary).
    """
    path = Path(path)
    if path.is_dir():
        raise HybridVioError("is a folder, not a file", path=path)
    if not path.is_file():
        raise HybridVioError("file not found", path=path)
    lo, hi = (columns, columns) if isinstance(columns, int) else columns
    rows, lines = [], []
    for number, text in enumerate(text_lines(path), start=1):
        text = text.strip()
        if not text or text.startswith(comment):
            continue
        fields = [f for f in (text.split(delimiter) if delimiter else text.split())]
        fields = [f.strip() for f in fields]
        if not lo <= len(fields) <= hi or (rows and len(fields) != len(rows[0])):
            want = f"{lo}" if lo == hi else f"{lo} to {hi}" if not rows else f"{len(rows[0])}"
            raise HybridVioError(f"expected {want} columns, found {len(fields)}", path=path, line=number)
        try:
            values = [_number(f) for f in fields]
        except ValueError:
            bad = next(f for f in fields if not _is_number(f))
            raise HybridVioError(f"not a number: {bad!r}", path=path, line=number) from None
        if finite and not all(np.isfinite(values)):
            raise HybridVioError("value is NaN or infinite", path=path, line=number)
        rows.append(values)
        lines.append(number)
    if not rows:
        raise HybridVioError("file holds no data lines", path=path)
    return np.array(rows), np.array(lines)


def _number(text: str) -> float:
    """float(text), without the digit separators Python's float takes and no file format has ('1_0' is not 10)."""
    if "_" in text:
        raise ValueError(text)
    return float(text)


def _is_number(text: str) -> bool:
    try:
        _number(text)
        return True
    except ValueError:
        return False


def check_rows(path, lines, t_s=None, R=None, time_unit: str = "s"):
    """Re-raise construction checks with the file line of the first offending row; time_unit names t_s's unit."""
    try:
        if t_s is not None:
            check_timestamps(t_s, "timestamps", path=path, first_line=0, unit=time_unit)
        if R is not None:
            check_rotations(R, "pose", path=path, first_line=0)
    except HybridVioError as err:
        line = None if err.line is None else int(lines[err.line])
        raise HybridVioError(err.what, path=path, line=line) from None


# ---------------------------------------------------------------- KITTI
def read_kitti_poses(path: str | Path) -> np.ndarray:
    """KITTI pose file -> (N, 4, 4) poses T_world_frame."""
    values, lines = read_table(path, 12)
    poses = np.tile(np.eye(4), (len(values), 1, 1))
    poses[:, :3, :] = values.reshape(-1, 3, 4)
    check_rows(path, lines, R=poses[:, :3, :3])
    return poses


def write_kitti_poses(path: str | Path, poses: np.ndarray) -> None:
    """(N, 4, 4) poses -> KITTI pose file (atomic)."""
    poses = np.asarray(poses, dtype=float)
    with atomic_write(path) as handle:
        for T in poses:
            handle.write(" ".join(f"{v:.9e}" for v in T[:3, :].reshape(-1)) + "\n")


# ---------------------------------------------------------------- TUM
def read_tum(path: str | Path) -> Trajectory:
    """TUM file -> Trajectory (t_s, T_world_frame)."""
    values, lines = read_table(path, 8)
    _check_quaternion_norms(path, lines, values[:, 4:8])  # before the conversion, which refuses zero norms bare
    R = quat_xyzw_to_matrix(values[:, 4:8])
    check_rows(path, lines, t_s=values[:, 0])
    return Trajectory(values[:, 0], make_transform(R, values[:, 1:4]))


def write_tum(path: str | Path, traj: Trajectory) -> None:
    q = matrix_to_quat_xyzw(traj.poses[:, :3, :3])
    with atomic_write(path) as handle:
        for t, p, qq in zip(traj.t_s, traj.positions, q):
            handle.write(f"{t:.9f} " + " ".join(f"{v:.9f}" for v in (*p, *qq)) + "\n")


def _check_quaternion_norms(path, lines, q: np.ndarray, tol: float = 1e-3) -> None:
    bad = np.flatnonzero(np.abs(np.linalg.norm(q, axis=1) - 1.0) > tol)
    if bad.size:
        k = int(bad[0])
        raise HybridVioError(f"quaternion norm is {np.linalg.norm(q[k]):.6g}, not 1", path=path, line=int(lines[k]))


# ---------------------------------------------------------------- EuRoC
def read_euroc_gt(path: str | Path) -> tuple[Trajectory, dict[str, np.ndarray]]:
    """EuRoC ground-truth csv -> (Trajectory of T_world_body with t_s = t_ns * 1e-9, extra states).

    t_ns * 1e-9 is the conversion of the EuRoC loader's camera and IMU times, so that equal ns give equal seconds
    (at 1.4e9 s, t_ns / 1e9 differs from it by one float step, 0.24 us, and an image at the last pose's time would
    fall outside the ground truth).

    The extras, where the file has the 17 columns: "velocity_world_m_s" (N, 3), "gyro_bias_rad_s" (N, 3),
    "accel_bias_m_s2" (N, 3).
    """
    values, lines = read_table(path, (8, 17), delimiter=",")
    if values.shape[1] not in (8, 17):
        raise HybridVioError(f"expected 8 or 17 columns (EuRoC ground truth), found {values.shape[1]}", path=path,
                             line=int(lines[0]))
    t_ns = values[:, 0]
    check_rows(path, lines, t_s=t_ns, time_unit="ns")
    q = values[:, 4:8]
    _check_quaternion_norms(path, lines, q)
    R = quat_xyzw_to_matrix(quat_wxyz_to_xyzw(q))
    extras = {}
    if values.shape[1] == 17:
        extras = {"velocity_world_m_s": values[:, 8:11], "gyro_bias_rad_s": values[:, 11:14],
                  "accel_bias_m_s2": values[:, 14:17]}
    return Trajectory(t_ns * 1e-9, make_transform(R, values[:, 1:4])), extras


def write_euroc_gt(path: str | Path, traj: Trajectory) -> None:
    """Trajectory -> EuRoC ground-truth csv with the 8 pose columns (t_ns, p, q_wxyz)."""
    q = matrix_to_quat_xyzw(traj.poses[:, :3, :3])[:, [3, 0, 1, 2]]
    with atomic_write(path) as handle:
        handle.write("#timestamp [ns], p_RS_R_x [m], p_RS_R_y [m], p_RS_R_z [m], q_RS_w [], q_RS_x [], q_RS_y [], "
                     "q_RS_z []\n")
        for t, p, qq in zip(traj.t_s, traj.positions, q):
            handle.write(f"{int(round(t * 1e9))}," + ",".join(f"{v:.9f}" for v in (*p, *qq)) + "\n")


def write_euroc_gt_rows(path: str | Path, t_ns: np.ndarray, p_world_m: np.ndarray, q_wxyz: np.ndarray) -> None:
    """EuRoC ground-truth csv with the 8 pose columns from raw rows (atomic): t_ns (N,) int (kept exact, unlike a
    float seconds round trip), p_world_m (N, 3), q_wxyz (N, 4) written exactly (repr) as given."""
    with atomic_write(path) as handle:
        handle.write("#timestamp [ns], p_RS_R_x [m], p_RS_R_y [m], p_RS_R_z [m], q_RS_w [], q_RS_x [], q_RS_y [], "
                     "q_RS_z []\n")
        for t, p, q in zip(np.asarray(t_ns, dtype=np.int64).tolist(), np.asarray(p_world_m, dtype=float).tolist(),
                           np.asarray(q_wxyz, dtype=float).tolist()):
            handle.write(f"{t}," + ",".join(repr(v) for v in (*p, *q)) + "\n")


# ---------------------------------------------------------------- dispatch
def read_trajectory(path: str | Path, fmt: str, t_s: np.ndarray | None = None) -> Trajectory:
    """Read any supported format. KITTI files carry no time: t_s (N,) is used, else the frame index."""
    if fmt == "kitti":
        poses = read_kitti_poses(path)
        if t_s is None:
            t_s = np.arange(len(poses), dtype=float)
        elif len(t_s) != len(poses):
            raise HybridVioError(f"{len(poses)} poses but {len(t_s)} timestamps", path=path)
        return Trajectory(t_s, poses)
    if fmt == "tum":
        return read_tum(path)
    if fmt == "euroc":
        return read_euroc_gt(path)[0]
    raise HybridVioError(f"unknown trajectory format {fmt!r}; allowed: {', '.join(FORMATS)}")


def write_trajectory(path: str | Path, traj: Trajectory, fmt: str) -> None:
    if fmt == "kitti":
        write_kitti_poses(path, traj.poses)
    elif fmt == "tum":
        write_tum(path, traj)
    elif fmt == "euroc":
        write_euroc_gt(path, traj)
    else:
        raise HybridVioError(f"unknown trajectory format {fmt!r}; allowed: {', '.join(FORMATS)}")
