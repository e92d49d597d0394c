"""Command line: ``python -m training <subcommand>`` (also installed as ``intersection``).

The top-level parser is built from the static table :data:`COMMANDS` without importing
any subcommand module (so ``--help`` does not load torch). Only the module of the chosen
subcommand is imported; its ``register(subparsers)`` adds the real arguments with
``set_defaults(func=...)``, and ``func(args)`` returns the process exit code.

Errors are handled here, in one place: a :class:`training.errors.CLIError`, or a
``ValueError`` / ``OSError`` that a command raises for bad input, is printed as one line
``error: <message>`` on stderr with exit code 2. Set ``TRAINING_TRACEBACK=1`` (or run
Python in development mode, ``-X dev`` / ``PYTHONDEVMODE=1``) to get the traceback instead.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys
from collections.abc import Sequence
from types import ModuleType

from training.errors import CLIError

COMMANDS: dict[str, tuple[str, str]] = {
    "solve": ("training.dataset.generate", "solve one Nash equilibrium (BVP) from an initial state and print it"),
    "generate": ("training.dataset.generate", "generate the Nash data set (certified equilibria) of the θ pairs"),
    "gradients": ("training.dataset.gradients", "value-gradient targets (∇ₓV, not the co-states) of the equilibria"),
    "train": ("training.value_nets.fit", "train the value network of a θ pair on the Nash data set"),
    "train-costate": ("training.value_nets.costate", 'train the co-state networks (the "costate" decision rule)'),
    "train-conditioned": (
        "training.value_nets.conditioned",
        "train the θ-conditioned co-state network (every θ pair) on the lattice data set",
    ),
    "train-conditioned-value": (
        "training.value_nets.conditioned_value",
        "train the θ-conditioned value network (every θ pair) on the lattice data set",
    ),
    "conditioned-report": (
        "training.value_nets.conditioned",
        "accuracy of the θ-conditioned co-state (or --kind value) network per θ pair, against the per-pair ones",
    ),
    "value-report": ("training.value_nets.accuracy", "accuracy of the value networks on the test split"),
    "closed-loop": (
        "training.value_nets.closed_loop",
        "complete-information play (either decision rule) against the equilibria",
    ),
    "aggregate": (
        "training.dataset.aggregate",
        "rounds of roll out -> solve at visited states -> retrain the value networks",
    ),
    "visited": (
        "training.dataset.visited",
        "build the visited-state test set (certified equilibria where the agents look)",
    ),
    "study": (
        "training.evaluation.study",
        "H1/H2/H3, policy claims and closed loop over a dense space, per seed, with intervals",
    ),
    "empathy-map": (
        "training.evaluation.empathy_map",
        "(e,e) − (ne,ne) social value over (true θ*, believed θ̄) of drivers of any type, with intervals",
    ),
    "evaluate": (
        "training.evaluation.evaluate",
        "the paper's evaluation: sweep the interaction space, test H1/H2, write tables, report and pictures",
    ),
    "marl": (
        "training.marl.train",
        "train a shared driving policy by multi-agent PPO (IPPO / MAPPO) on the vector env",
    ),
    "marl-report": (
        "training.marl.yardstick",
        "learned MARL policies against the certified equilibria (the yardstick)",
    ),
}
"""{command: (module that registers it, one-line help)}."""

TRACEBACK_ENV = "TRAINING_TRACEBACK"


class _Parser(argparse.ArgumentParser):
    """An argument parser whose errors are :class:`CLIError` (one ``error:`` line from :func:`main`), not usage + exit.

    Sub-command parsers are of this class too (``add_subparsers`` makes them with the parent's class).
    """

    def error(self, message: str):  # type: ignore[override]
        raise CLIError(f"{message.removeprefix('argument ')} (see {self.prog} --help)")


def _parser() -> tuple[argparse.ArgumentParser, argparse._SubParsersAction]:
    parser = _Parser(
        prog="python -m training",
        description="Empathetic and non-empathetic agents at an uncontrolled intersection.",
        epilog=f"Bad input gives one line 'error: ...' and exit code 2; {TRACEBACK_ENV}=1 shows the traceback.",
    )
    return parser, parser.add_subparsers(dest="command", metavar="<command>")


def build_parser() -> argparse.ArgumentParser:
    """The top-level parser: every command with its one-line help, no module imported."""
    parser, sub = _parser()
    for name, (_, text) in COMMANDS.items():
        sub.add_parser(name, help=text, add_help=False)
    return parser


def command_module(command: str) -> ModuleType:
    """Import the module that defines ``command``."""
    return importlib.import_module(COMMANDS[command][0])


def command_parser(command: str) -> argparse.ArgumentParser:
    """The parser with the real arguments of ``command`` (and whatever else its module registers)."""
    parser, sub = _parser()
    command_module(command).register(sub)
    return parser


def _show_traceback() -> bool:
    return os.environ.get(TRACEBACK_ENV, "") not in ("", "0") or sys.flags.dev_mode


def main(argv: Sequence[str] | None = None) -> int:
    """Run the command line; returns the exit code."""
    argv = list(sys.argv[1:] if argv is None else argv)
    try:
        if not argv or argv[0] not in COMMANDS:
            parser = build_parser()
            parser.parse_args(argv)  # prints the help (exit 0) or raises the error
            parser.print_help()
            return 2
        args = command_parser(argv[0]).parse_args(argv)
        return int(args.func(args) or 0)
    except (CLIError, ValueError, OSError) as err:
        if _show_traceback() and not isinstance(err, CLIError):
            raise
        message = " ".join(str(err).split()) or type(err).__name__
        print(f"error: {message}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
