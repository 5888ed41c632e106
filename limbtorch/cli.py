"""The ``limbtorch`` command: one sub-command per job, each registered by the module that owns it."""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence

__all__ = ["main"]

# Modules that add sub-commands: each defines ``register(subparsers)`` that adds its parsers and sets
# ``func(args) -> int`` on them.
_COMMAND_MODULES = (
    "limbtorch._cli_info",
    "limbtorch.synthetic.cli",
    "limbtorch._cli_detect",
    "limbtorch._cli_export",
    "limbtorch._cli_overlay",
)


def build_parser() -> argparse.ArgumentParser:
    """The argument parser with every registered sub-command."""
    parser = argparse.ArgumentParser(prog="limbtorch", description="3D human limb detection from multi-view video")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in _COMMAND_MODULES:
        try:
            module = importlib.import_module(name)
        except ModuleNotFoundError as err:
            if err.name != name:
                raise
            continue
        module.register(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Run the command line; returns the exit status."""
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    try:
        return int(args.func(args) or 0)
    except (ValueError, TypeError, IndexError, OSError) as err:  # bad input, files and folders
        print(f"limbtorch {args.command}: error: {err}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    raise SystemExit(main())
