"""The `hybrid-vio` command line: sub-commands live in `hybrid_vio/commands/`, one module each.

A `HybridVioError` (bad input) becomes one line on stderr and exit status 2, never a traceback. Log records
(warnings, progress notes) go to stderr one line each (`hybrid_vio.logs`); `--threads` is applied before the
command runs (`hybrid_vio.threads`).
"""
from __future__ import annotations

import argparse
import importlib
import math
import pkgutil
import sys
from typing import Callable

import hybrid_vio.commands
from hybrid_vio import __version__
from hybrid_vio.errors import HybridVioError

EXIT_BAD_INPUT = 2


class OneLineParser(argparse.ArgumentParser):
    """An argument parser whose usage errors are one line and exit status 2, as a HybridVioError is (argparse
    would print the whole usage block first); `--help` shows the usage. Sub-command parsers are of this class too
    (`add_subparsers` makes them of the parent's)."""

    def error(self, message: str):
        self.exit(EXIT_BAD_INPUT, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def build_parser() -> argparse.ArgumentParser:
    parser = OneLineParser(
        prog="hybrid-vio",
        description="EMA-VIO learned visual-inertial odometry, fused with a GTSAM iSAM2 sliding window.")
    parser.add_argument("--version", action="version", version=f"hybrid-vio {__version__}")
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND")
    for info in sorted(pkgutil.iter_modules(hybrid_vio.commands.__path__), key=lambda m: m.name):
        module = importlib.import_module(f"hybrid_vio.commands.{info.name}")
        module.register(subparsers)
    return parser


def main(argv: list[str] | None = None) -> int:
    from hybrid_vio.logs import setup_cli_logging
    from hybrid_vio.threads import early_threads_from_argv, set_threads
    argv = sys.argv[1:] if argv is None else list(argv)
    early_threads_from_argv(argv)  # before the commands import numpy
    parser = build_parser()
    args, unknown = parser.parse_known_args(argv)
    before_command = argv[:argv.index(args.command)] if getattr(args, "command", None) in argv else argv
    if unknown and before_command:  # the top level's own (it takes no option with a value)
        parser.error(f"unrecognized arguments: {' '.join(before_command)}")
    if getattr(args, "func", None) is None:  # no command: a usage error, as argparse's own
        parser.print_help(sys.stderr)
        return EXIT_BAD_INPUT
    if unknown:  # named by the command they were given to, as its other usage errors are
        _command_parser(parser, args.command).error(f"unrecognized arguments: {' '.join(unknown)}")
    setup_cli_logging()

    def command() -> int:
        if hasattr(args, "threads"):
            set_threads(args.threads, torch=args.threads_torch)
        return int(args.func(args) or 0)
    return exit_code(f"hybrid-vio {args.command}", command)


def _command_parser(parser: argparse.ArgumentParser, command: str) -> argparse.ArgumentParser:
    subparsers = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    return subparsers.choices[command]


def positive_int(text: str) -> int:
    """argparse type of a count that must be at least 1 (steps, iterations, frames, threads)."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be at least 1, got {value}")
    return value


def non_negative_float(text: str) -> float:
    """argparse type of a finite number that must be at least 0 (tolerances, times)."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not (math.isfinite(value) and value >= 0):
        raise argparse.ArgumentTypeError(f"must be a finite number >= 0, got {text}")
    return value


def exit_code(name: str, command: Callable[[], int | None]) -> int:
    """command()'s exit status, as a command called `name` reports it: a HybridVioError as one line on stderr and
    status 2, Ctrl-C as status 130, a closed output pipe as success. The CLI and the benchmark scripts use it."""
    try:
        return int(command() or 0)
    except HybridVioError as err:
        print(f"{name}: error: {err}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except KeyboardInterrupt:
        print(f"{name}: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:  # output piped into `head` and the like: not an error of ours
        import os
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0


if __name__ == "__main__":
    sys.exit(main())
