"""Output people can read: progress bars only on a terminal, warnings one line each on stderr, expected events
summarised, file modes from the umask, and --threads applied to torch, OpenCV and the environment of BLAS."""
from __future__ import annotations

import io
import logging
import os
import stat

import pytest

from hybrid_vio import progress, threads
from hybrid_vio.cli import main
from hybrid_vio.io_utils import atomic_write, write_json
from hybrid_vio.logs import EventCounter, collect_warnings, setup_cli_logging


class _Terminal(io.StringIO):
    def isatty(self) -> bool:
        return True


def test_progress_off_a_terminal_is_a_line_per_interval_without_carriage_returns(capsys, monkeypatch):
    monkeypatch.setattr(progress, "LINE_INTERVAL_S", 0.0)
    bar = progress.progress_bar(50, "seq 00 fused", unit="frame")
    for _ in range(50):
        bar.update(1)
    bar.close()
    err = capsys.readouterr().err
    assert "\r" not in err
    lines = err.splitlines()
    assert len(lines) == len(set(lines)) >= 2  # each status once, one per line
    assert all(line.startswith("seq 00 fused: ") for line in lines)
    assert lines[-1].startswith("seq 00 fused: 50/50 frame (100%)")


def test_progress_off_a_terminal_is_silent_for_work_shorter_than_the_interval(capsys):
    for _ in progress.progress_iter(range(2000), "render", unit="frame"):
        pass
    assert capsys.readouterr().err == ""  # the default interval is seconds


def test_progress_on_a_terminal_is_tqdm(monkeypatch):
    terminal = _Terminal()
    monkeypatch.setattr("sys.stderr", terminal)
    bar = progress.progress_bar(3, "x", unit="frame")
    bar.update(3)
    bar.close()
    assert "\r" in terminal.getvalue()
    assert progress.progress_bar(3, enabled=False) is None
    assert list(progress.progress_iter([1, 2], enabled=False)) == [1, 2]


def test_cli_logging_is_one_prefixed_line_on_stderr(capsys):
    setup_cli_logging()
    setup_cli_logging()  # idempotent: still one line per record
    log = logging.getLogger("hybrid_vio.test")
    log.warning("first line\nsecond line")
    log.info("a note")
    captured = capsys.readouterr()
    assert captured.out == ""
    assert captured.err.splitlines() == ["warning: first line; second line", "a note"]


def test_event_counter_reports_one_line_per_kind():
    counter = EventCounter(examples=2)
    for k in (3, 8, 13, 21):
        counter.add("frame(s) skipped, image file missing", f"frame {k}")
    counter.add("other", "x")
    with collect_warnings() as got:
        counter.report(logging.getLogger("hybrid_vio.test"), "sequence 02: ")
    assert got == ["sequence 02: 4 frame(s) skipped, image file missing (frame 3; frame 8, ...)",
                   "sequence 02: 1 other (x)"]


@pytest.mark.parametrize("umask", [0o022, 0o077, 0o002])
def test_atomic_write_gives_the_umask_mode(tmp_path, umask):
    old = os.umask(umask)
    try:
        write_json(tmp_path / "a.json", {"x": 1})
        with atomic_write(tmp_path / "b.bin", "wb") as handle:
            handle.write(b"x")
        plain = tmp_path / "plain"
        plain.write_text("x")
    finally:
        os.umask(old)
    expected = stat.S_IMODE(plain.stat().st_mode)
    assert expected == 0o666 & ~umask
    assert stat.S_IMODE((tmp_path / "a.json").stat().st_mode) == expected
    assert stat.S_IMODE((tmp_path / "b.bin").stat().st_mode) == expected


def test_set_threads_reaches_torch_opencv_and_blas_environment(monkeypatch):
    import cv2
    import torch
    for var in threads.ENV_VARS:
        monkeypatch.delenv(var, raising=False)
    before = torch.get_num_threads(), cv2.getNumThreads()
    try:
        assert threads.set_threads(1) == 1
        assert torch.get_num_threads() == 1 and cv2.getNumThreads() == 1
        assert all(os.environ[var] == "1" for var in threads.ENV_VARS)
    finally:
        torch.set_num_threads(before[0])
        cv2.setNumThreads(before[1])


def test_default_threads_are_physical_cores_shared_by_parallel_processes(monkeypatch):
    cores = threads.physical_cores()
    assert 1 <= cores <= len(threads.available_cpus())
    for var in ("LOCAL_WORLD_SIZE", threads.THREADS_ENV):
        monkeypatch.delenv(var, raising=False)
    monkeypatch.setattr(threads, "OMP_AT_START", None)
    assert threads.default_threads() == cores
    monkeypatch.setenv("LOCAL_WORLD_SIZE", str(2 * cores))  # torchrun with more processes than cores
    assert threads.default_threads() == 1
    monkeypatch.setattr(threads, "OMP_AT_START", "2")  # the user's (or torchrun's) OMP_NUM_THREADS
    assert threads.default_threads() == 2
    monkeypatch.setenv(threads.THREADS_ENV, "3")  # the project's own setting wins
    assert threads.default_threads() == 3


def test_threads_below_one_is_a_one_line_error(tmp_path, capsys):
    assert main(["run", "--data", str(tmp_path), "--seq", "00", "--mode", "imu", "--out", str(tmp_path / "o"),
                 "--threads", "0"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--threads must be at least 1" in err[0]
