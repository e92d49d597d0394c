"""A second writer for the tests of "one writer per output directory": another process that holds a lock."""

from __future__ import annotations

import os
import subprocess
import sys
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


@contextmanager
def held_by_another_process(directory: str | os.PathLike) -> Iterator[int]:
    """Another process holds ``training.io.write_lock(directory)`` until the ``with`` ends; yields its PID."""
    code = (
        "import sys; from training.io import write_lock\n"
        "with write_lock(sys.argv[1], 'the other writer'):\n"
        "    print('held', flush=True)\n"
        "    sys.stdin.read()\n"  # until the test closes our stdin
    )
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    proc = subprocess.Popen(
        [sys.executable, "-c", code, str(directory)],
        env=env,
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        assert proc.stdout is not None and proc.stdout.readline().strip() == "held"
        yield proc.pid
    finally:
        assert proc.stdin is not None
        proc.stdin.close()
        proc.wait(timeout=30)
