"""The project's one exception type.

Every error that a user can cause (bad file, bad config, bad argument) is raised as `HybridVioError`,
with a message that says what was wrong and where. The CLI prints it as one line and exits with status 2.
`GraphDiverged` is the one kind that callers tell apart: a graph whose estimate ran away mid-stream, which a
replay of many fusion models takes as that model's failure rather than the run's. `StartRefused`, a start the data
or the graph refuses, is the other: the stream can go on and the start is tried again with later frames.
"""
from __future__ import annotations

from pathlib import Path


class HybridVioError(Exception):
    """A user-facing error: what was wrong, and where (file, line, frame, key)."""

    def __init__(self, what: str, *, path: str | Path | None = None, line: int | None = None,
                 frame: int | None = None, key: str | None = None):
        self.what = what
        self.path = None if path is None else str(path)
        self.line = line
        self.frame = frame
        self.key = key
        super().__init__(self._format())

    def _format(self) -> str:
        where = []
        if self.path is not None:
            where.append(self.path if self.line is None else f"{self.path}:{self.line}")
        elif self.line is not None:
            where.append(f"line {self.line}")
        if self.frame is not None:
            where.append(f"frame {self.frame}")
        if self.key is not None:
            where.append(f"key '{self.key}'")
        return f"{', '.join(where)}: {self.what}" if where else self.what


class StartRefused(HybridVioError):
    """A start that the data (a still start asked for on the move) or the graph (a bias beyond its limits) refuses:
    `OnlineVio` raises it at the end of that call, once the call's other frames are processed, unless one of them
    made a start after it (a callback's exception, or the call's own error, is raised instead, and the refusal only
    logged), and tries again with the next frames."""


class GraphDiverged(HybridVioError):
    """The graph's estimate ran away (`graph.estimator.EstimatorDiverged`): the stream has ended."""
