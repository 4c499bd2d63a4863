"""The package as a user installs it: shipped configs and checkpoints found through `hybrid_vio.resources`, the
wheel's contents, and (slow) a wheel built from this checkout, installed into a fresh virtual environment and run
from a folder outside the repository."""
from __future__ import annotations

import os
import shutil
import subprocess
import sys
import sysconfig
import venv
import zipfile
from pathlib import Path

import pytest

from hybrid_vio import resources
from hybrid_vio.errors import HybridVioError

REPO = Path(__file__).resolve().parents[1]


def test_configs_and_checkpoints_resolve_in_the_checkout():
    assert resources.configs_dir() == REPO / "configs"
    assert resources.config_path("graph/kitti.yaml") == REPO / "configs" / "graph" / "kitti.yaml"
    assert resources.config_path("configs/graph/kitti.yaml") == REPO / "configs" / "graph" / "kitti.yaml"
    assert resources.checkpoint_path("ema_vio_synthetic") == \
        REPO / "hybrid_vio" / "data" / "checkpoints" / "ema_vio_synthetic.pt"
    shipped = {p.relative_to(REPO / "configs").as_posix() for p in (REPO / "configs").rglob("*.yaml")}
    assert set(resources.shipped_configs()) == shipped
    with pytest.raises(HybridVioError, match="graph/kitti.yaml"):  # the error lists what is shipped
        resources.config_path("graph/nope.yaml")


def test_readme_paths_mean_the_shipped_files_from_any_folder(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert resources.user_config("configs/graph/euroc.yaml") == str(REPO / "configs" / "graph" / "euroc.yaml")
    assert resources.user_checkpoint("hybrid_vio/data/checkpoints/ema_vio_kitti_motion.pt") == \
        str(REPO / "hybrid_vio" / "data" / "checkpoints" / "ema_vio_kitti_motion.pt")
    assert resources.user_checkpoint("ema_vio_synthetic.pt").endswith("ema_vio_synthetic.pt")
    # a file of the user's own wins over the shipped one of the same name; unknown names stay as given
    own = tmp_path / "configs" / "graph" / "euroc.yaml"
    own.parent.mkdir(parents=True)
    own.write_text("{}\n")
    assert resources.user_config("configs/graph/euroc.yaml") == "configs/graph/euroc.yaml"
    assert resources.user_config("configs/graph/mine.yaml") == "configs/graph/mine.yaml"
    assert resources.user_checkpoint("runs/x/best.pt") == "runs/x/best.pt"


def test_every_package_and_config_file_goes_into_the_wheel():
    """pyproject lists the packages (configs/ is mapped into hybrid_vio): every folder with an __init__.py, every
    folder of configs/ and of hybrid_vio/data; the package-data globs cover every file there."""
    tomllib = pytest.importorskip("tomllib")
    setup = tomllib.loads((REPO / "pyproject.toml").read_text())["tool"]["setuptools"]

    def dotted(folder: Path, base: Path = REPO, prefix: str = "") -> str:
        return prefix + folder.relative_to(base).as_posix().replace("/", ".")

    code = {dotted(p.parent) for top in ("hybrid_vio", "network", "graph") for p in (REPO / top).rglob("__init__.py")}
    configs = {dotted(d, REPO / "configs", "hybrid_vio.configs.") for d in (REPO / "configs").rglob("*") if d.is_dir()}
    data = {dotted(p.parent) for p in (REPO / "hybrid_vio" / "data").rglob("*") if p.is_file()}
    assert set(setup["packages"]) == code | configs | data | {"hybrid_vio.configs"}
    assert setup["package-dir"]["hybrid_vio.configs"] == "configs"
    assert [p for p in (REPO / "configs").rglob("*") if p.is_file() and p.suffix != ".yaml"] == []
    checkpoint_globs = setup["package-data"]["hybrid_vio.data.checkpoints"]
    assert all(any(p.match(g) for g in checkpoint_globs) for p in (REPO / "hybrid_vio" / "data").rglob("*.*"))


def _copy_checkout(dst: Path) -> Path:
    """The files a build sees, without the local venv, runs and data."""
    def ignore(folder, names):
        top = Path(folder) == REPO
        return [n for n in names if n in (".git", ".venv", "__pycache__", "build", "dist", ".pytest_cache")
                or n.endswith(".egg-info") or (top and n in ("runs", "data", "out", "tmp"))]
    shutil.copytree(REPO, dst, ignore=ignore)
    return dst


def build_wheel(out: Path) -> Path:
    """A wheel of this checkout, built offline with the running environment's setuptools."""
    src = _copy_checkout(out / "src")
    subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "--no-index",
                    "-q", "-w", str(out / "dist"), str(src)], check=True, capture_output=True, text=True)
    (wheel,) = (out / "dist").glob("hybrid_vio-*.whl")
    return wheel


def fresh_venv_with(wheel: Path, root: Path) -> Path:
    """A new venv with the wheel installed (no dependencies: they are reached through a .pth line naming this
    environment's site-packages, whose own .pth files, such as an editable install's finder, stay inactive)."""
    venv.create(root, with_pip=True)
    python = root / "bin" / "python"
    site = Path(subprocess.run([python, "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                               check=True, capture_output=True, text=True).stdout.strip())
    shared = {sysconfig.get_paths()["purelib"], sysconfig.get_paths()["platlib"]}
    (site / "shared_dependencies.pth").write_text("".join(f"{p}\n" for p in sorted(shared)))
    subprocess.run([python, "-m", "pip", "install", "-q", "--no-deps", "--no-index", str(wheel)], check=True,
                   capture_output=True, text=True)
    return root


@pytest.mark.slow
def test_wheel_in_a_fresh_venv_runs_demo_run_compare_and_calibrate(tmp_path, kitti_dir):
    wheel = build_wheel(tmp_path / "build")
    names = zipfile.ZipFile(wheel).namelist()
    assert "hybrid_vio/configs/synthetic/default_test.yaml" in names
    assert "hybrid_vio/configs/calibration/kitti_imu.yaml" in names
    assert "hybrid_vio/data/checkpoints/ema_vio_synthetic.pt" in names
    env_root = fresh_venv_with(wheel, tmp_path / "venv")
    work = tmp_path / "work"
    work.mkdir()
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV")}
    env["PATH"] = f"{env_root / 'bin'}{os.pathsep}{env.get('PATH', '')}"

    def cli(*args: str) -> subprocess.CompletedProcess:
        done = subprocess.run(["hybrid-vio", *args], cwd=work, env=env, capture_output=True, text=True)
        assert done.returncode == 0, (args, done.stderr[-3000:])
        return done

    where = subprocess.run([env_root / "bin" / "python", "-c", "import hybrid_vio; print(hybrid_vio.__file__)"],
                           cwd=work, env=env, check=True, capture_output=True, text=True).stdout.strip()
    assert Path(where).is_relative_to(env_root), where  # the wheel's package, not this checkout's
    demo = cli("demo", "--no-progress")
    assert "avg" in demo.stdout and (work / "runs" / "demo" / "compare" / "covariance_calibration.png").is_file()
    # README's command lines, with repository-relative paths, from a folder that is not the repository
    run = cli("run", "--data", "runs/demo/data", "--seq", "00", "--mode", "fused",
              "--checkpoint", "hybrid_vio/data/checkpoints/ema_vio_synthetic.pt", "--out", "out/fused00")
    assert "t_rel" in run.stdout and (work / "out" / "fused00" / "summary.json").is_file()
    cli("compare", "--data", "runs/demo/data", "--seqs", "01", "--checkpoint", "ema_vio_synthetic.pt", "--json")
    imu = cli("run", "--data", str(kitti_dir), "--seq", "04", "--mode", "imu", "--out", "out/imu04")
    assert "t_rel" in imu.stdout  # real KITTI: the shipped graph config and IMU calibration
    cli("calibrate", "--data", str(kitti_dir), "--seqs", "04", "--out", "kitti_imu.yaml")
    assert (work / "kitti_imu.yaml").is_file()
