"""One home for how the pipelines write: atomic files, strict JSON, the writer lock, output-directory claims.

- :func:`atomic_write` / :func:`atomic_write_text` / :func:`atomic_write_json` / :func:`atomic_savez`: a file is
  replaced whole or not at all (a uniquely named hidden temporary file in the same directory, fsync, then
  ``os.replace``), with the mode a plain ``open(path, "w")`` would give. Two writers never share a temporary name.
  :func:`atomic_write` itself is :func:`agents.atomic.atomic_write`, shared with the library's model files.
- :func:`jsonable` / :func:`strict_json`: JSON as RFC 8259 has it (NaN and ±inf become ``null``).
- :func:`write_lock`: one writer per output directory (``fcntl.flock`` on ``DIR/.lock``); a second writer is refused
  at once with :class:`DirectoryBusy`, naming the directory and the holder's PID. The process holding it may take it
  again (a command that calls another writer on the same directory).
- :func:`claim_output_dir`: whether a directory may receive a command's output. A path that does not exist, an empty
  directory, or one whose marker file says this kind wrote it is accepted; anything else (a foreign directory, a
  data set of another kind) is refused unless ``force``, and ``force`` never replaces a file of another kind.
"""

from __future__ import annotations

import fcntl
import io
import json
import math
import os
from collections.abc import Callable, Iterable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from agents.atomic import atomic_write

__all__ = [
    "LOCK_NAME",
    "DirectoryBusy",
    "atomic_savez",
    "atomic_write",
    "atomic_write_json",
    "atomic_write_text",
    "claim_output_dir",
    "jsonable",
    "npz_bytes",
    "strict_json",
    "train_into",
    "write_lock",
]

LOCK_NAME = ".lock"
"""The writer lock's file in an output directory (held with ``fcntl.flock``; removed when released)."""


class DirectoryBusy(OSError):
    """Another process holds the output directory's write lock (an ``OSError``: commands report it in one line)."""


_HELD: dict[str, int] = {}
"""Real paths of the directories whose write lock this process holds -> the PID that took it."""


def atomic_write_text(path: str | os.PathLike, text: str) -> None:
    """:func:`atomic_write` of ``text`` encoded as UTF-8."""
    atomic_write(path, text.encode())


def jsonable(obj: Any) -> Any:
    """``obj`` with every non-finite float (NaN, ±inf) replaced by ``None``, for strict JSON.

    Recurses into dicts, lists and tuples (tuples become lists); numpy arrays and scalars become Python values.
    """
    if isinstance(obj, dict):
        return {k: jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return jsonable(obj.tolist())
    if isinstance(obj, np.generic):
        obj = obj.item()
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj


def strict_json(obj: Any, indent: int | None = 1, sort_keys: bool = False) -> str:
    """``obj`` as strict JSON (RFC 8259): NaN and ±inf become ``null``, never the invalid ``NaN``."""
    return json.dumps(jsonable(obj), indent=indent, sort_keys=sort_keys, allow_nan=False)


def atomic_write_json(path: str | os.PathLike, obj: Any, sort_keys: bool = False) -> None:
    """:func:`atomic_write` of ``obj`` as strict JSON (indent 1) with a final newline."""
    atomic_write_text(path, strict_json(obj, sort_keys=sort_keys) + "\n")


def npz_bytes(arrays: dict[str, NDArray]) -> bytes:
    """``np.savez_compressed`` into memory (numpy stamps members 1980-01-01: same arrays, same bytes)."""
    buf = io.BytesIO()
    np.savez_compressed(buf, **arrays)
    return buf.getvalue()


def atomic_savez(path: str | os.PathLike, arrays: dict[str, NDArray]) -> None:
    """:func:`atomic_write` of ``arrays`` as a compressed ``.npz``."""
    atomic_write(path, npz_bytes(arrays))


@contextmanager
def write_lock(out: str | os.PathLike, command: str = "another run") -> Iterator[None]:
    """Hold the exclusive write lock of output directory ``out`` (``fcntl.flock`` on ``out/.lock``).

    Creates ``out`` when missing. Raises :class:`DirectoryBusy` naming the directory and the holder's PID
    when another process holds it, ``ValueError`` when the directory cannot be written (checked here, before
    any work). The lock file is removed on exit; the kernel releases the lock when the holder dies. Taken
    again by the process that holds it (nested), it is held on until the outermost ``with`` ends.
    """
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise NotADirectoryError(f"{out} is a file, not a directory")
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise ValueError(f"cannot create output directory {out}: {err.strerror or err}") from None
    key = os.path.realpath(out)
    if _HELD.get(key) == os.getpid():  # this process is the writer already
        yield
        return
    path = out / LOCK_NAME
    while True:
        try:
            fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o666)
        except OSError as err:
            raise ValueError(f"cannot write to output directory {out}: {err.strerror or err}") from None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.pread(fd, 32, 0).decode(errors="replace").strip() or "unknown"
            os.close(fd)
            raise DirectoryBusy(
                f"output directory {out} is being written by {holder}; "
                "wait for it to finish or choose another directory"
            ) from None
        try:
            current = os.stat(path).st_ino == os.fstat(fd).st_ino
        except FileNotFoundError:
            current = False
        if current:
            break
        os.close(fd)  # the previous holder removed the file between our open and flock: take the new one
    try:
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"`{command}` (PID {os.getpid()})\n".encode(), 0)
        _HELD[key] = os.getpid()
        yield
    finally:
        _HELD.pop(key, None)
        try:
            os.unlink(path)
        except FileNotFoundError:
            pass
        os.close(fd)


def claim_output_dir(
    out: str | os.PathLike,
    kind: str,
    recognise: Callable[[Path], bool],
    force: bool = False,
    flag: str = "--out",
    protect: Iterable[str] = (),
) -> bool:
    """Check that ``out`` may receive output of ``kind``; return whether it already holds such output.

    Accepted: a path that does not exist, an empty directory (hidden files such as the lock are ignored), or a
    directory for which ``recognise(out)`` is true (an earlier output of this kind). Anything else is refused
    with ``FileExistsError`` naming ``flag``, the directory and what it is not, unless ``force``. ``protect``:
    the names (relative to ``out``) this kind writes, such as its manifest; in a directory not of this kind
    one of them that exists is refused even with ``force`` (``force`` never replaces another kind's file). A
    path that is a file is always refused (``NotADirectoryError``).
    """
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise NotADirectoryError(f"{flag} {out} is a file, not a directory; give a new directory or {kind}")
    if not out.exists() or not any(p for p in out.iterdir() if not p.name.startswith(".")):
        return False
    try:
        ours = bool(recognise(out))
    except (OSError, ValueError):
        ours = False
    if ours:
        return True
    if force:
        taken = [name for name in protect if (out / name).exists()]
        if taken:
            raise FileExistsError(
                f"{flag} {out} does not hold {kind} but has {', '.join(taken)}, which writing {kind} there would "
                "replace; --force never replaces another kind's file: choose another directory"
            )
        return False
    raise FileExistsError(
        f"{flag} {out} is a non-empty directory that does not hold {kind}; "
        "choose another directory or pass --force to write into it"
    )


def train_into(out: str, file_name: str, command: str, force: bool, train: Callable[[], tuple[Any, dict]], save):
    """The run of a ``train-conditioned*`` command: ``out`` must be a directory (made if missing), held with its
    lock while ``train()`` -> (network, metrics) runs and ``save(network, path, meta)`` writes ``out/file_name``;
    an existing file is replaced only with ``force``. Returns (path, metrics); errors are a CLIError."""
    from training.errors import CLIError

    directory = Path(out)
    if directory.exists() and not directory.is_dir():
        raise CLIError(f"--out {directory} is a file; give a directory for {file_name}")
    directory.mkdir(parents=True, exist_ok=True)
    path = directory / file_name
    with write_lock(directory, command):
        if path.exists() and not force:
            raise CLIError(f"{path} already holds a network; pass --force to replace it")
        try:
            net, metrics = train()
        except (ValueError, FileNotFoundError) as exc:
            raise CLIError(str(exc)) from None
        save(net, path, metrics)
    return path, metrics
