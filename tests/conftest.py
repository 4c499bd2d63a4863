"""Shared fixtures.

Real data (KITTI ground truth and IMU, the EuRoC clip) is found through ONE setting: the environment variable
HYBRID_VIO_DATA, default `../shared/data` next to the repository root. Tests that need it are skipped, with the
reason, when it is absent; under CI (CI=true) a missing data folder is an error instead, since CI has the data.
"""
from __future__ import annotations

import dataclasses
import importlib
import os
from pathlib import Path

import pytest

REPO_ROOT = Path(__file__).resolve().parents[1]

# One thread per library unless the caller says otherwise: the suite's models are tiny, and on a shared 2-core
# machine more threads than free cores spin-wait on each other (README, "Threads"). The CLI reads it too.
os.environ.setdefault("HYBRID_VIO_THREADS", "1")
DEFAULT_DATA = REPO_ROOT.parent / "shared" / "data"


def shared_data_dir() -> Path:
    return Path(os.environ.get("HYBRID_VIO_DATA", str(DEFAULT_DATA)))


def _require(path: Path) -> Path:
    if not path.exists():
        reason = f"real data not found at {path} (set HYBRID_VIO_DATA to the folder holding kitti/ and euroc/)"
        if os.environ.get("CI", "").lower() == "true":
            pytest.fail(reason)
        pytest.skip(reason)
    return path


@pytest.fixture(scope="session")
def kitti_dir() -> Path:
    """The folder with `poses/NN.txt` and `imu/NN.mat` of real KITTI."""
    return _require(shared_data_dir() / "kitti")


@pytest.fixture(scope="session")
def euroc_clip_dir() -> Path:
    """The real EuRoC V1_01 clip in the ASL layout (holds `mav0/`)."""
    return _require(shared_data_dir() / "euroc" / "V1_01_clip")


@pytest.fixture
def euroc_clip_copy(tmp_path, euroc_clip_dir) -> Path:
    """A copy of the real EuRoC clip's text files, for editing (the image folders linked, not copied)."""
    import shutil
    src, dst = euroc_clip_dir / "mav0", tmp_path / "clip" / "mav0"
    for sub in ("cam0", "imu0", "state_groundtruth_estimate0"):
        shutil.copytree(src / sub, dst / sub, ignore=shutil.ignore_patterns("data"))
        if (src / sub / "data").is_dir():
            (dst / sub / "data").symlink_to(src / sub / "data")
    return dst.parent


def pytest_configure(config):
    from hybrid_vio.threads import default_threads, set_threads
    set_threads(default_threads(), torch=True)


@dataclasses.dataclass
class ScriptRun:
    returncode: int
    stdout: str
    stderr: str


@pytest.fixture
def run_benchmark(monkeypatch, capsys, caplog):
    """Run benchmarks/NAME.py's main(args) in this process from folder cwd, as `python benchmarks/NAME.py ARGS` would
    run there: its exit status (argparse's usage errors included) and what it printed, with the warnings and the
    log records of WARNING and above that a terminal would show added to stderr. A new interpreter per call would
    spend seconds importing torch for what the tests check, the scripts' argument handling. An exception the
    script does not catch fails the test, as a traceback would. The thread settings that a script makes (torch's
    and the environment's) are undone afterwards."""
    import logging
    import warnings

    import torch

    from hybrid_vio.cli import exit_code
    threads, environ = torch.get_num_threads(), dict(os.environ)

    def run(name: str, args: list[str], cwd: Path) -> ScriptRun:
        monkeypatch.chdir(cwd)
        monkeypatch.syspath_prepend(str(REPO_ROOT / "benchmarks"))
        module = importlib.import_module(name)
        capsys.readouterr()
        caplog.clear()
        message = ""
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            try:  # as the script's `__main__` runs it: a HybridVioError is one line and status 2
                code = exit_code(f"{name}.py", lambda: module.main([str(a) for a in args]))
            except SystemExit as done:  # sys.exit(message) prints the message and exits with 1
                plain = done.code is None or isinstance(done.code, int)
                code, message = (done.code, "") if plain else (1, f"{done.code}\n")
        out = capsys.readouterr()
        shown = [f"{r.levelname}: {r.getMessage()}" for r in caplog.records if r.levelno >= logging.WARNING]
        shown += [f"{w.category.__name__}: {w.message}" for w in caught]
        return ScriptRun(code or 0, out.out, out.err + message + "".join(line + "\n" for line in shown))

    yield run
    torch.set_num_threads(threads)
    os.environ.clear()
    os.environ.update(environ)
