"""Logging: every module logs through `logging.getLogger(__name__)`; the CLI decides what is shown.

`setup_cli_logging` puts one handler on the root logger that writes each record as one line to stderr
("warning: ...", "error: ...", plain text for information), so that stdout keeps exactly what a command promises
(one JSON object with `--json`). Messages of this project's packages (hybrid_vio, graph, network) are shown from
INFO up, other libraries' from WARNING up. While a progress bar is on the terminal, lines are written above it.

`EventCounter` is for events that are expected and repeat (a frame whose image the data set left out on
purpose): they are counted and reported in one line instead of one line each.
"""
from __future__ import annotations

import contextlib
import logging
import sys
from typing import Iterator

PACKAGES = ("hybrid_vio", "graph", "network")
PREFIX = {logging.DEBUG: "debug: ", logging.WARNING: "warning: ", logging.ERROR: "error: ",
          logging.CRITICAL: "error: "}


class _StderrHandler(logging.StreamHandler):
    """A stream handler bound to whatever sys.stderr is when a record arrives (tests and callers swap it)."""

    def __init__(self):
        super().__init__(sys.stderr)

    @property
    def stream(self):
        return sys.stderr

    @stream.setter
    def stream(self, _value):
        pass

    def emit(self, record: logging.LogRecord) -> None:
        tqdm = sys.modules.get("tqdm")
        if tqdm is not None and getattr(tqdm.tqdm, "_instances", None) and sys.stderr.isatty():
            with tqdm.tqdm.external_write_mode(file=sys.stderr):  # above the bar, not through it
                super().emit(record)
        else:
            super().emit(record)


class _OneLineFormatter(logging.Formatter):
    def format(self, record: logging.LogRecord) -> str:
        message = record.getMessage()
        if record.exc_info and record.exc_info[1] is not None:
            message = f"{message}: {record.exc_info[1]}"
        if record.levelno >= logging.WARNING:
            message = "; ".join(line.strip() for line in message.splitlines() if line.strip())
        return PREFIX.get(record.levelno, "") + message


def setup_cli_logging(level: int = logging.INFO) -> None:
    """Show log records on stderr, one line each (idempotent: one handler however often it is called)."""
    root = logging.getLogger()
    if not any(isinstance(h, _StderrHandler) for h in root.handlers):
        handler = _StderrHandler()
        handler.setFormatter(_OneLineFormatter())
        root.addHandler(handler)
    for name in PACKAGES:
        logging.getLogger(name).setLevel(level)


class WarningCollector(logging.Handler):
    """Collects the messages of warnings logged under logger `name` from creation to `close()` (for benchmarks
    that count them); they still reach the other handlers."""

    def __init__(self, name: str = "hybrid_vio"):
        super().__init__(logging.WARNING)
        self.messages: list[str] = []
        self._target = logging.getLogger(name)
        self._target.addHandler(self)

    def emit(self, record: logging.LogRecord) -> None:
        self.messages.append(record.getMessage())

    def close(self) -> None:
        self._target.removeHandler(self)
        super().close()


@contextlib.contextmanager
def collect_warnings(name: str = "hybrid_vio") -> Iterator[list[str]]:
    """The messages of warnings logged under logger `name` inside the block."""
    collector = WarningCollector(name)
    try:
        yield collector.messages
    finally:
        collector.close()


class EventCounter:
    """Expected, repeating events by kind, reported once: add(kind, example) per event, then `report`."""

    def __init__(self, examples: int = 3):
        self.examples = examples
        self.counts: dict[str, int] = {}
        self.first: dict[str, list[str]] = {}

    def add(self, kind: str, example: str) -> None:
        self.counts[kind] = self.counts.get(kind, 0) + 1
        shown = self.first.setdefault(kind, [])
        if len(shown) < self.examples:
            shown.append(example)

    def report(self, logger: logging.Logger, prefix: str) -> None:
        """One warning per kind: '<prefix><count> <kind> (<first examples>, ...)'."""
        for kind, count in self.counts.items():
            more = ", ..." if count > len(self.first[kind]) else ""
            logger.warning(f"{prefix}{count} {kind} ({'; '.join(self.first[kind])}{more})")
        self.counts.clear()
        self.first.clear()
