"""Placeholder: subcommands are added by the issue that builds this module."""

import argparse


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add this module's subcommands (none yet)."""
