"""Dataset loaders: the KITTI odometry layout (real and synthetic), KITTI raw, EuRoC ASL."""
from __future__ import annotations

from pathlib import Path

from hybrid_vio.errors import HybridVioError


def is_euroc_folder(data: Path) -> bool:
    """Whether data is a EuRoC sequence folder (the one holding mav0/, or mav0/ itself)."""
    return (data / "mav0").is_dir() or data.name == "mav0"


def sequence_or_default(data: Path, seq: str | None, default: str = "00") -> str | None:
    """The --seq of a command that has a default sequence: seq when given, else None for a EuRoC folder (its one
    sequence) and `default` for a KITTI-layout folder."""
    if seq is not None or is_euroc_folder(data):
        return seq
    return default


def load_sequence(data: Path, seq: str | None, imu_timing: str | None, image_channels: int = 1,
                  seq_option: str = "--seq"):
    """A EuRoC folder (holding mav0/; seq None or the folder's name) or sequence `seq` of a KITTI-layout folder.

    seq_option: the command's option that named seq (`--seq`, or `--seqs` of compare), for its error messages.

    image_channels: 3 reads a KITTI-layout folder's colour images (image_2) as RGB, 1 grey (EuRoC is grey).

    imu_timing: a KITTI IMU timing file; without one, the timing of `kitti_imu_timing`.
    """
    from hybrid_vio.datasets.euroc import load_euroc, sequence_name
    from hybrid_vio.datasets.kitti import load_kitti_odometry
    data = Path(data)
    if not data.is_dir():
        raise HybridVioError("no such data folder", path=data)
    if is_euroc_folder(data):
        if imu_timing:
            raise HybridVioError("--imu-timing is the KITTI IMU's timing file; a EuRoC folder's IMU rows carry their "
                                 "own times (leave it out)", path=data)
        name = sequence_name(data)
        if seq is not None and seq != name:  # one folder, one sequence: another name would run it again
            remedy = "leave --seq out, or name that one" if seq_option == "--seq" else f"{seq_option} {name}"
            raise HybridVioError(f"a EuRoC folder holds one sequence, {name!r}: {seq_option} {seq!r} names another "
                                 f"({remedy})", path=data)
        return load_euroc(data)
    if seq is None:
        raise HybridVioError("--seq is required for a KITTI-layout folder", path=data)
    return load_kitti_odometry(data, seq, imu_timing=kitti_imu_timing(data, seq, imu_timing),
                               image_channels=image_channels)


def kitti_imu_timing(data: Path, seq: str, imu_timing=None):
    """The IMU timing that every command reads sequence seq of a KITTI-layout folder with: imu_timing (a
    `KittiImuTiming` or a timing file) when given; else None (the timing of the sequence's own calib.yaml) where
    there is one; else, for real KITTI, the shipped calibration (`kitti.default_imu_timing_file()`)."""
    from hybrid_vio.datasets.kitti import KittiImuTiming, calib_path, default_imu_timing_file, load_imu_timing
    if isinstance(imu_timing, KittiImuTiming):
        return imu_timing
    if imu_timing:
        return load_imu_timing(imu_timing)
    if calib_path(data, seq).is_file():
        return None
    return load_imu_timing(default_imu_timing_file())
