"""Files that ship with the package: the YAML configs and calibration files, and the trained checkpoints.

Where they are, read through `importlib.resources` from the installed `hybrid_vio` package:
- configs: the repository's top-level `configs/` folder. A wheel installs it inside the package as
  `hybrid_vio/configs/` (pyproject.toml maps the package `hybrid_vio.configs` onto `configs/`); in a source
  checkout (editable install, or the checkout on PYTHONPATH) it is the checkout's own `configs/` next to
  `hybrid_vio/`. Names are relative to that folder: `graph/kitti.yaml`, `calibration/kitti_imu.yaml`.
- checkpoints: `hybrid_vio/data/checkpoints/NAME.pt`, each with `NAME.json` beside it (the figures it gives and
  the command that measured them).

Command-line arguments that name a config or a checkpoint go through `user_config` / `user_checkpoint`: a path
that exists is used as given; otherwise README's repository-relative paths (`configs/graph/kitti.yaml`,
`hybrid_vio/data/checkpoints/ema_vio_synthetic.pt`) mean the shipped file, so README's commands work from any
folder once the package is installed.
"""
from __future__ import annotations

import importlib.resources
from pathlib import Path, PurePosixPath

from hybrid_vio.errors import HybridVioError

CONFIGS_PREFIX = "configs/"
CHECKPOINTS_PREFIX = "hybrid_vio/data/checkpoints/"


def package_dir() -> Path:
    """The folder of the imported `hybrid_vio` package (a real folder: the package is never imported from a zip)."""
    return Path(str(importlib.resources.files("hybrid_vio")))


def configs_dir() -> Path:
    """The shipped configs folder: inside the package (wheel), else the source checkout's top-level `configs/`."""
    packaged = package_dir() / "configs"
    if packaged.is_dir():
        return packaged
    checkout = package_dir().parent
    if (checkout / "pyproject.toml").is_file() and (checkout / "configs").is_dir():
        return checkout / "configs"
    raise HybridVioError(f"the package's configs are missing (neither {packaged} nor a source checkout's "
                         "configs/); reinstall hybrid-vio")


def config_path(name: str) -> Path:
    """A shipped config by its name under configs/ (`graph/kitti.yaml`; a leading `configs/` is allowed)."""
    relative = _strip(name, CONFIGS_PREFIX)
    path = configs_dir() / relative
    if not path.is_file():
        raise HybridVioError(f"no shipped config {relative!r} (shipped: {', '.join(shipped_configs())})")
    return path


def shipped_configs() -> list[str]:
    """Names of all shipped configs, e.g. ['calibration/kitti_imu.yaml', 'graph/euroc.yaml', ...]."""
    root = configs_dir()
    return sorted(p.relative_to(root).as_posix() for p in root.rglob("*.yaml"))


def checkpoints_dir() -> Path:
    return package_dir() / "data" / "checkpoints"


def is_installed_file(path: str | Path) -> bool:
    """Whether path lies inside the imported package as a wheel installed it (not a source checkout, whose shipped
    files are the repository's own): such a file is not to be written."""
    in_checkout = (package_dir().parent / "pyproject.toml").is_file()
    return not in_checkout and Path(path).resolve().is_relative_to(package_dir().resolve())


def checkpoint_path(name: str) -> Path:
    """A shipped checkpoint by file name (`ema_vio_synthetic.pt`, the `.pt` may be left out)."""
    file = name if name.endswith(".pt") else f"{name}.pt"
    path = checkpoints_dir() / file
    if not path.is_file():
        raise HybridVioError(f"no shipped checkpoint {file!r} (shipped: {', '.join(shipped_checkpoints())})")
    return path


def shipped_checkpoints() -> list[str]:
    return sorted(p.name for p in checkpoints_dir().glob("*.pt"))


def checkpoint_figures_path(checkpoint: str | Path) -> Path:
    """The JSON file of figures that sits next to a shipped checkpoint (NAME.json for NAME.pt)."""
    return Path(checkpoint).with_suffix(".json")


def default_imu_calibration() -> Path:
    """The shipped KITTI IMU timing calibration (written by `hybrid-vio calibrate`); callers check that it exists."""
    return configs_dir() / "calibration" / "kitti_imu.yaml"


def user_config(value: str) -> str:
    """An argument naming a config file: the path itself when it exists, else the shipped config of that name
    (`configs/graph/kitti.yaml` or `graph/kitti.yaml`); else unchanged (the loader reports the missing file)."""
    if value is None or Path(value).exists() or Path(value).is_absolute():
        return value
    packaged = configs_dir() / _strip(value, CONFIGS_PREFIX)
    return str(packaged) if packaged.is_file() else value


def user_checkpoint(value: str) -> str:
    """An argument naming a checkpoint: the path itself when it exists, else the shipped checkpoint it names
    (`ema_vio_synthetic.pt` or README's `hybrid_vio/data/checkpoints/ema_vio_synthetic.pt`); else unchanged."""
    if value is None or Path(value).exists() or Path(value).is_absolute():
        return value
    relative = _strip(value, CHECKPOINTS_PREFIX)
    if "/" in relative:
        return value
    packaged = checkpoints_dir() / relative
    return str(packaged) if packaged.is_file() else value


def _strip(name: str, prefix: str) -> str:
    posix = PurePosixPath(Path(name).as_posix()).as_posix()
    if posix.startswith("./"):
        posix = posix[2:]
    return posix[len(prefix):] if posix.startswith(prefix) else posix
