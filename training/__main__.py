"""Command line: ``python -m training <subcommand>`` (also installed as ``intersection``).

Each module in :data:`SUBCOMMAND_MODULES` defines ``register(subparsers)``, which
adds its subcommands with ``set_defaults(func=...)``; ``func(args)`` returns the
process exit code.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence

from training.errors import CLIError

SUBCOMMAND_MODULES = (
    "training.generate_data",  # solve, generate
    "training.train_value",  # train, value-report, closed-loop
    "training.evaluate",  # evaluate
)


def build_parser() -> argparse.ArgumentParser:
    """The argument parser with every subcommand registered."""
    parser = argparse.ArgumentParser(
        prog="python -m training",
        description="Empathetic and non-empathetic agents at an uncontrolled intersection.",
    )
    sub = parser.add_subparsers(dest="command", metavar="<command>")
    for name in SUBCOMMAND_MODULES:
        importlib.import_module(name).register(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Run the command line; returns the exit code."""
    parser = build_parser()
    args = parser.parse_args(argv)
    if getattr(args, "func", None) is None:
        parser.print_help()
        return 2
    try:
        return int(args.func(args) or 0)
    except CLIError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
