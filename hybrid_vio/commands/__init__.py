"""CLI sub-commands, one module each.

Each module defines `register(subparsers)`, which adds its sub-parser and sets `func=callable(args) -> int`
with `parser.set_defaults(func=...)`. `hybrid_vio.cli` finds the modules of this package by itself, so adding a
command is adding a file here.
"""
