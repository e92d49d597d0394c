"""Atomic file replacement, the one implementation the library and the pipelines share.

``agents`` saves models with it; :mod:`training.io` builds its text, JSON and ``.npz`` writers on it (the
pipelines import the library, never the other way round).
"""

from __future__ import annotations

import os
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import Any, BinaryIO

__all__ = ["atomic_write"]


def _umask() -> int:
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def atomic_write(path: str | os.PathLike, data: bytes | Callable[[BinaryIO], Any]) -> None:
    """Replace ``path`` by ``data`` atomically: after a crash at any moment it holds the old bytes or the new ones.

    ``data``: the bytes, or a function that writes them to the binary file object it is given. The bytes go to a
    hidden temporary file unique to this call in the same directory (created when missing), are flushed to disk and
    renamed over ``path`` with the mode a plain ``open(path, "w")`` would give; on failure the temporary file is
    removed and ``path`` is untouched. Two writers never share a temporary name.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as fh:
            if callable(data):
                data(fh)
            else:
                fh.write(data)
            fh.flush()
            os.fchmod(fh.fileno(), 0o666 & ~_umask())  # mkstemp creates 0600
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
