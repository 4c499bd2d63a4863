"""Atomic file output (a reader never sees a half-written file, an interrupted writer leaves the old file intact),
and reading text: its lines, and whole numbers written in it."""
from __future__ import annotations

import contextlib
import json
import os
import tempfile
from pathlib import Path
from typing import IO, Iterator

from hybrid_vio.errors import HybridVioError


def text_lines(path: str | Path) -> list[str]:
    """The lines of a UTF-8 text file (any line ends: \\n, \\r\\n, \\r; a leading byte-order mark dropped); a
    byte that is not UTF-8 is a HybridVioError naming its line."""
    import codecs
    import io
    data = Path(path).read_bytes()
    body = data[len(codecs.BOM_UTF8):] if data.startswith(codecs.BOM_UTF8) else data
    try:
        text = body.decode("utf-8")
    except UnicodeDecodeError as err:
        line = len(io.StringIO(body[:err.start].decode("utf-8", "replace"), newline=None).readlines()) or 1
        if body[:err.start].endswith((b"\n", b"\r")):
            line += 1
        raise HybridVioError("not a text file (a byte that is not UTF-8)", path=path, line=line) from None
    return io.StringIO(text, newline=None).readlines()


def ascii_digits(text: str) -> bool:
    """Whether text is one or more of the digits 0-9 (str.isdigit alone also takes '²' and others, which int()
    refuses)."""
    return text.isascii() and text.isdigit()


def current_umask() -> int:
    """The process's umask (read from /proc where possible: setting it to read it is not thread-safe)."""
    try:
        with open("/proc/self/status") as status:
            for line in status:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError, IndexError):
        pass
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


@contextlib.contextmanager
def atomic_write(path: str | Path, mode: str = "w") -> Iterator[IO]:
    """Open a temporary file next to `path`; on success fsync it, rename it over `path` and fsync the folder (so
    that the rename, too, survives a power cut).

    The file gets the mode a plain open() would give it (0666 less the umask), not mkstemp's private 0600."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, mode) as handle:
            if hasattr(os, "fchmod"):
                os.fchmod(handle.fileno(), 0o666 & ~current_umask())
            yield handle
            handle.flush()
            os.fsync(handle.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise
    _fsync_folder(path.parent)


def _fsync_folder(folder: Path) -> None:
    """fsync a folder's entry list where the system allows it (not on Windows, nor on some network file systems)."""
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        with contextlib.suppress(OSError):
            os.fsync(fd)
    finally:
        os.close(fd)


def write_json(path: str | Path, obj) -> None:
    with atomic_write(path) as handle:
        json.dump(obj, handle, indent=2, sort_keys=False)
        handle.write("\n")


def check_output_dir(path: str | Path, what: str = "--out") -> Path:
    """Refuse, before any work, an output folder that could not be written at the end: `path` or one of its
    parents is an existing file, or the nearest existing parent is not writable. Creates nothing."""
    path = Path(path)
    _check_parents(path, (path, *path.parents), what)
    return path


def check_output_file(path: str | Path, what: str = "--out") -> Path:
    """As `check_output_dir`, for an output file: `path` must not be a folder, its parents must be folders."""
    from hybrid_vio.errors import HybridVioError
    path = Path(path)
    if path.is_dir():
        raise HybridVioError(f"{what} must name a file, but it is an existing folder", path=path)
    _check_parents(path, path.parents, what)
    return path


def _check_parents(path: Path, folders, what: str) -> None:
    from hybrid_vio.errors import HybridVioError
    for folder in folders:
        if folder.exists():
            if not folder.is_dir():
                raise HybridVioError(f"{what} must name a folder, but it is an existing file" if folder == path else
                                     f"{what} lies under {folder}, which is an existing file, not a folder",
                                     path=path)
            if not os.access(folder, os.W_OK | os.X_OK):
                raise HybridVioError(f"{what}: cannot create or write files in {folder} (permission denied)",
                                     path=path)
            return
