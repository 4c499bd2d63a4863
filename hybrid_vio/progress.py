"""The one progress bar helper: a tqdm bar on a terminal, a plain status line every LINE_INTERVAL_S otherwise.

Off a terminal (a log file, CI, a pipe) tqdm's carriage-return updates would pile up into one huge line; there
each refresh becomes a line of its own, the first after LINE_INTERVAL_S, then at most one every LINE_INTERVAL_S
and the final one, so that work shorter than LINE_INTERVAL_S prints nothing. Bars always go to stderr, so that
stdout keeps what a command promises.
"""
from __future__ import annotations

import sys
from typing import Iterable

LINE_INTERVAL_S = 10.0
LINE_FORMAT = "{desc}: {n_fmt}/{total_fmt} {unit} ({percentage:.0f}%) [{elapsed}<{remaining}, {rate_fmt}{postfix}]"


class _LineStream:
    """A file for tqdm off a terminal: each status tqdm writes ('\\r' + status) becomes one line on stderr."""

    def __init__(self):
        self._buffer = ""
        self._last = None

    def write(self, text: str) -> None:
        self._buffer += text

    def flush(self) -> None:
        parts = self._buffer.replace("\r", "\n").split("\n")
        self._buffer = ""
        for part in (p.strip() for p in parts):
            if part and part != self._last:
                sys.stderr.write(part + "\n")
                self._last = part
        sys.stderr.flush()


def _kwargs(total, desc, unit, initial, leave) -> dict:
    if sys.stderr.isatty():
        return dict(total=total, desc=desc, unit=unit, initial=initial, leave=leave, dynamic_ncols=True,
                    file=sys.stderr)
    line = dict(total=total, desc=desc or "progress", unit=unit, initial=initial, leave=True, file=_LineStream(),
                mininterval=LINE_INTERVAL_S, maxinterval=LINE_INTERVAL_S, delay=LINE_INTERVAL_S, ascii=True)
    if total:
        line["bar_format"] = LINE_FORMAT
    return line


def progress_bar(total: int | None, desc: str | None = None, unit: str = "it", initial: int = 0,
                 enabled: bool = True, leave: bool = True):
    """A tqdm object to update(), or None when disabled."""
    if not enabled:
        return None
    from tqdm import tqdm
    return tqdm(**_kwargs(total, desc, unit, initial, leave))


def progress_iter(iterable: Iterable, desc: str | None = None, unit: str = "it", total: int | None = None,
                  enabled: bool = True, leave: bool = True) -> Iterable:
    """The iterable wrapped in a bar (or itself when disabled)."""
    if not enabled:
        return iterable
    from tqdm import tqdm
    if total is None and hasattr(iterable, "__len__"):
        total = len(iterable)
    return tqdm(iterable, **_kwargs(total, desc, unit, 0, leave))
