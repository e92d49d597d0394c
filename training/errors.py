"""The command line's one error type: what a user did wrong, said in one line.

A subcommand raises :class:`CLIError` (or lets a ``ValueError`` / ``OSError`` with a clear
message escape); :func:`training.__main__.main` prints ``error: <message>`` to stderr and
returns exit code 2. No traceback reaches the user for bad input.
"""

from __future__ import annotations

__all__ = ["CLIError"]


class CLIError(Exception):
    """Bad input to a command: the message names the flag or file and what is accepted."""
