"""``solve`` and ``generate``: certified Nash equilibria from the command line, and the data set.

``python -m training solve --theta a_na --x0 17 18 16 18 [--json]`` solves one case.

``python -m training generate [--out data/nash] [--theta a_a ...] [--split all] [--workers 2]``
solves the data set's meshes (docs/nash.md: 4 θ pairs × (121 train + 36 test) = 628 cases) in
parallel processes. Every finished case is written atomically (``training.dataset.write_case``)
and the parent records it, with its SHA-256, in ``DIR/manifest.json`` right away, so a run
killed at any moment resumes where it stopped and ends with the same bytes. Workers die with
their parent. On resume every listed case file of the run's θ pairs and splits is verified
(checksum, or loading it when the manifest predates checksums) and a damaged or missing one
is solved again. One run writes a directory at a time (an exclusive lock on
``DIR/.generate.lock``; a second run is refused with the PID of the first). A directory made
under other game constants or other solver settings is refused.

Each case stores the returned solution resampled on t = 0, 0.01, …, T (301 points; it
contains every decision time k·dt of the environment). Cases whose candidate is not
certified are stored with ``certified: false`` (``load_split`` leaves them out by default);
cases where no guess converged have no file and are listed under ``failed``.
"""

from __future__ import annotations

import argparse
import fcntl
import json
import os
import signal
import sys
import threading
import time
from collections.abc import Iterator
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np

from intersection_env.nash import GUESSES, NashResult, SolverSettings, solve_nash
from intersection_env.params import DEFAULT_PARAMS, THETA_PAIRS, GameParams, parse_theta_pair, theta_pair
from training.dataset import (
    SPLITS,
    case_id,
    default_data_dir,
    file_sha256,
    initial_states,
    jsonable,
    load_manifest,
    new_manifest,
    read_case,
    write_case,
    write_manifest,
)
from training.errors import CLIError

__all__ = ["DATA_STEP", "LOCK_NAME", "DataDirBusy", "register", "run_generate", "solver_record"]

DATA_STEP = 0.01
"""Step of the uniform time grid the stored trajectories are resampled on [s]."""

LOCK_NAME = ".generate.lock"
"""Lock file of a data directory while a ``generate`` run writes it (holds the writer's PID)."""

_WATCHDOG_PERIOD = 0.25  # [s] how often a worker checks that its parent is alive


class DataDirBusy(RuntimeError):
    """Another process holds the data directory's write lock."""


def _software_version() -> str:
    try:
        from importlib.metadata import version

        return version("empathetic-intersection")
    except Exception:  # not installed (running from a source tree)
        return "unknown"


def solver_record(settings: SolverSettings, params: GameParams = DEFAULT_PARAMS) -> dict[str, Any]:
    """The solver settings stored in (and required to match) a data set's manifest."""
    return {"nash": settings.to_dict(), "data_step": DATA_STEP, "n_data_points": _n_points(params)}


def _n_points(params: GameParams) -> int:
    return round(params.horizon / DATA_STEP) + 1


def data_grid(params: GameParams = DEFAULT_PARAMS) -> np.ndarray:
    """t = 0, 0.01, …, T, shape (M,) [s]."""
    return np.linspace(0.0, params.horizon, _n_points(params))


def _entry(result: NashResult, theta: str, split: str, index: int, rel: str | None) -> dict[str, Any]:
    s = jsonable(result.summary())  # strict JSON: a NaN value of a failed case is stored as null
    return {
        "theta": theta,
        "split": split,
        "index": index,
        "x0": s["x0"],
        "certified": s["certified"],
        "values": s["values"],
        "gains": s["gains"],
        "tolerance": s["tolerance"],
        "guess": s["guess"],
        "first": s["first"],
        "status": s["status"],
        "message": s["message"],
        "method": s["method"],
        "seconds": s["seconds"],
        "file": rel,
    }


def _solve_case(task: tuple[str, str, str, int, list[float], str, dict, dict]) -> tuple[str, dict[str, Any]]:
    """Worker: solve one case, write its file atomically, return (case id, manifest entry)."""
    cid, theta, split, index, x0, out, params_dict, settings_dict = task
    params = GameParams.from_dict(params_dict)
    settings = SolverSettings.from_dict(settings_dict)
    cpu = time.process_time()
    result = solve_nash(np.asarray(x0), theta_pair(theta), params, settings)
    cpu = time.process_time() - cpu
    rel = None
    if result.sol is not None:
        t = data_grid(params)
        dense = result.sol(t)
        rel = write_case(out, cid, t, dense["x"], dense["costate"], dense["value"])
    entry = _entry(result, theta, split, index, rel) | {"cpu_seconds": cpu}
    if rel is not None:
        entry["sha256"] = file_sha256(Path(out) / rel)
    return cid, entry


def _worker_init(parent_pid: int) -> None:
    """Worker initializer: die with the parent (a killed ``generate`` leaves no worker behind).

    Linux: the kernel sends SIGKILL when the parent exits (``prctl(PR_SET_PDEATHSIG)``).
    Elsewhere, and as a fallback, a daemon thread exits the worker once ``os.getppid()`` is no
    longer ``parent_pid`` (checked every 0.25 s).
    """
    if sys.platform.startswith("linux"):
        try:
            import ctypes

            ctypes.CDLL(None, use_errno=True).prctl(1, int(signal.SIGKILL), 0, 0, 0)  # 1 = PR_SET_PDEATHSIG
        except (OSError, AttributeError):
            pass
    if os.getppid() != parent_pid:  # the parent died before prctl took effect
        os._exit(1)
    threading.Thread(target=_watch_parent, args=(parent_pid,), daemon=True, name="parent-watchdog").start()


def _watch_parent(parent_pid: int) -> None:
    while os.getppid() == parent_pid:
        time.sleep(_WATCHDOG_PERIOD)
    os._exit(1)


@contextmanager
def _write_lock(out: Path) -> Iterator[None]:
    """Hold the exclusive write lock of data directory ``out`` (``fcntl.flock`` on ``out/.generate.lock``).

    Raises :class:`DataDirBusy` naming the directory and the holder's PID when another process
    has it; ``ValueError`` when the directory cannot be written. The lock file is removed on exit.
    """
    path = out / LOCK_NAME
    while True:
        try:
            fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o666)
        except OSError as err:
            raise ValueError(f"cannot write to data directory {out}: {err.strerror or err}") from None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.pread(fd, 32, 0).decode(errors="replace").strip() or "unknown"
            os.close(fd)
            raise DataDirBusy(
                f"data directory {out} is being written by another `generate` run (PID {holder}); "
                "wait for it to finish or pass another --out"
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
        os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
        yield
    finally:
        try:
            os.unlink(path)
        except FileNotFoundError:
            pass
        os.close(fd)


def _check_case(out: Path, entry: dict[str, Any]) -> str | None:
    """None when the listed case file is intact, else why not. Adds ``sha256`` to an old entry."""
    if not isinstance(entry, dict) or not isinstance(entry.get("file"), str):
        return "malformed manifest entry"
    try:
        read_case(out, entry["file"], entry.get("sha256"))
    except ValueError as err:
        return str(err)
    entry.setdefault("sha256", file_sha256(out / entry["file"]))
    return None


def _remove_stale_temporaries(out: Path) -> None:
    """Delete the temporary files of atomic writes a killed run left behind (we hold the lock)."""
    for tmp in (out / "cases").rglob(".*.tmp") if (out / "cases").is_dir() else ():
        tmp.unlink(missing_ok=True)
    for tmp in out.glob(".manifest.json.*.tmp"):
        tmp.unlink(missing_ok=True)


def _tasks(thetas: list[str], splits: list[str], limit: int | None, params: GameParams):
    for theta in thetas:
        for split in splits:
            x0s = initial_states(split, params)
            n = x0s.shape[0] if limit is None else min(limit, x0s.shape[0])
            for k in range(n):
                yield case_id(theta, split, k), theta, split, k, [float(v) for v in x0s[k]]


def _open_manifest(out: Path, params: GameParams, solver: dict[str, Any]) -> dict[str, Any]:
    if not (out / "manifest.json").exists():
        return new_manifest(params, solver, _software_version()) | {"failed": {}}
    manifest = load_manifest(out, params)  # refuses other game constants
    if manifest.get("solver") != solver:
        theirs = manifest.get("solver", {})
        raise ValueError(
            f"data set at {out} was made with other solver settings; refusing to mix.\n"
            f"  theirs: {json.dumps(theirs, sort_keys=True)}\n  ours:   {json.dumps(solver, sort_keys=True)}\n"
            "pass another --out directory (or delete that one to regenerate it)"
        )
    manifest.setdefault("failed", {})
    return manifest


def run_generate(
    out: str | os.PathLike | None = None,
    thetas: list[str] | None = None,
    split: str = "all",
    workers: int = 2,
    limit: int | None = None,
    params: GameParams = DEFAULT_PARAMS,
    progress: bool = True,
    settings: SolverSettings | None = None,
) -> dict[str, Any]:
    """Generate (or resume) the data set in ``out``; returns the final manifest.

    Parameters
    ----------
    out : path, default :func:`training.dataset.default_data_dir`
        Data directory (created if missing). Raises :class:`DataDirBusy` while another run writes it.
    thetas : θ pairs in any spelling ``parse_theta_pair`` accepts, default all four
    split : "train", "test" or "all"
    workers : int
        Worker processes (≤ 1: solve in this process).
    limit : int, optional
        Only the first ``limit`` cases of each θ pair and split (quick runs).
    params : GameParams
    progress : bool
        Show a tqdm progress bar.
    settings : SolverSettings, default ``SolverSettings()``
        Recorded in the manifest; a directory made with other settings is refused.
    """
    thetas = list(dict.fromkeys(parse_theta_pair(th)[0] for th in (thetas or THETA_PAIRS)))
    if split not in (*SPLITS, "all"):
        raise ValueError(f"unknown split {split!r}; accepted: train, test, all")
    if limit is not None and limit < 1:
        raise ValueError(f"--limit must be >= 1 (got {limit})")
    splits = list(SPLITS) if split == "all" else [split]
    out = default_data_dir() if out is None else Path(out)
    settings = settings or SolverSettings()
    solver = solver_record(settings, params)
    if out.exists() and not out.is_dir():
        raise ValueError(f"data directory {out} is a file, not a directory; pass a directory to --out")
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise ValueError(f"cannot create data directory {out}: {err.strerror or err}") from None
    with _write_lock(out):
        manifest = _open_manifest(out, params, solver)
        _remove_stale_temporaries(out)
        return _generate_locked(out, manifest, thetas, splits, workers, limit, params, progress, settings)


def _generate_locked(
    out: Path,
    manifest: dict[str, Any],
    thetas: list[str],
    splits: list[str],
    workers: int,
    limit: int | None,
    params: GameParams,
    progress: bool,
    settings: SolverSettings,
) -> dict[str, Any]:
    """The body of :func:`run_generate`, run while holding the directory's write lock."""
    from tqdm import tqdm

    todo, damaged = [], []
    for cid, theta, sp, k, x0 in _tasks(thetas, splits, limit, params):
        done = manifest["cases"].get(cid)
        if done is not None:
            problem = _check_case(out, done)
            if problem is None:
                continue
            damaged.append(problem)
            del manifest["cases"][cid]  # listed no longer: a reader never gets the damaged file
        todo.append((cid, theta, sp, k, x0, str(out), params.to_dict(), settings.to_dict()))
    if damaged:
        print(f"re-solving {len(damaged)} damaged or missing case file(s) listed in {out / 'manifest.json'}:")
        for problem in damaged[:5]:
            print(f"  {problem}")
        if len(damaged) > 5:
            print(f"  ... and {len(damaged) - 5} more")
    total = len(todo)
    write_manifest(out, manifest)
    bar = tqdm(total=total, desc="Nash cases", unit="case", disable=not progress, dynamic_ncols=True)

    def record(cid: str, entry: dict[str, Any]) -> None:
        if entry["file"] is None:
            manifest["failed"][cid] = entry
        else:
            manifest["failed"].pop(cid, None)
            manifest["cases"][cid] = entry
        write_manifest(out, manifest)
        bar.update(1)
        bar.set_postfix(certified=sum(e["certified"] for e in manifest["cases"].values()))

    try:
        if workers <= 1:
            for task in todo:
                record(*_solve_case(task))
        else:
            # one BLAS thread per worker: the cores are the workers
            for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
                os.environ.setdefault(var, "1")
            import multiprocessing as mp

            with ProcessPoolExecutor(
                max_workers=workers,
                mp_context=mp.get_context("spawn"),
                initializer=_worker_init,
                initargs=(os.getpid(),),
            ) as pool:
                pending = {pool.submit(_solve_case, task) for task in todo}
                try:
                    while pending:
                        finished, pending = wait(pending, return_when=FIRST_COMPLETED)
                        for fut in finished:
                            record(*fut.result())
                except BaseException:
                    for fut in pending:
                        fut.cancel()
                    raise
    finally:
        bar.close()
    return manifest


# ------------------------------------------------------------------------- CLI
def _cmd_solve(args: argparse.Namespace) -> int:
    try:
        name, pair = parse_theta_pair(args.theta)
        result = solve_nash(np.asarray(args.x0, dtype=np.float64), pair)
    except ValueError as err:
        raise CLIError(str(err)) from None
    summary = result.summary() | {"theta_pair": name}
    if args.json:
        print(json.dumps(jsonable(summary), allow_nan=False))  # strict JSON: NaN / inf -> null
    else:
        print(f"theta {name}  x0 {summary['x0']}")
        print(f"status {result.status}: {result.message}")
        print(f"certified {result.certified}  (guess {result.guess or '-'}, {summary['mesh_nodes']} mesh nodes)")
        print(f"values V1 = {result.values[0]:.4f}  V2 = {result.values[1]:.4f}   first: car {result.first}")
        gains, tol = np.round(result.gains, 6).tolist(), np.round(result.tolerance, 4).tolist()
        print(f"best-response gains {gains}  tolerance {tol}")
        print(f"seconds {result.seconds:.2f}")
        print("candidates:")
        for c in result.candidates:
            vals = "not converged" if not c["converged"] else f"V = {np.round(c['values'], 3).tolist()}"
            extra = f" (= {c['duplicate_of']})" if "duplicate_of" in c else ""
            cert = (
                ""
                if c.get("certified") is None
                else f" certified={c['certified']} gains={np.round(c['gains'], 4).tolist()}"
            )
            print(f"  {c['guess']:>12}: {vals}{extra}{cert}")
    return 0 if result.certified else 1


def _cmd_generate(args: argparse.Namespace) -> int:
    start = time.perf_counter()
    try:
        settings = SolverSettings(guesses=tuple(args.guesses)) if args.guesses else None
        manifest = run_generate(args.out, args.theta, args.split, args.workers, args.limit, settings=settings)
    except (ValueError, OSError, DataDirBusy) as err:
        raise CLIError(str(err)) from None
    cases = manifest["cases"]
    n_cert = sum(e["certified"] for e in cases.values())
    out = args.out or default_data_dir()
    print(
        f"{len(cases)} cases in {out} ({n_cert} certified, {len(manifest['failed'])} failed); "
        f"this run {time.perf_counter() - start:.1f} s"
    )
    return 0 if n_cert == len(cases) and not manifest["failed"] else 1


_THETA_HELP = f"a name ({', '.join(THETA_PAIRS)}), two names 'a,na' or two numbers '1,5' (a = 1 aggressive, na = 5)"


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the ``solve`` and ``generate`` subcommands."""
    p = subparsers.add_parser(
        "solve",
        help="certified open-loop Nash equilibrium from one initial state",
        description="Solve the Pontryagin BVP from several guesses and certify by best responses. "
        "Exit code 0 when certified, 1 when not, 2 for bad input.",
    )
    p.add_argument("--theta", required=True, help=f"θ pair, car 1 first: {_THETA_HELP}")
    p.add_argument(
        "--x0",
        required=True,
        nargs=4,
        type=float,
        metavar=("D1", "V1", "D2", "V2"),
        help="initial state [m, m/s, m, m/s]",
    )
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=_cmd_solve)

    g = subparsers.add_parser(
        "generate",
        help="the Nash data set (docs/nash.md), resumable",
        description="Solve the data set's meshes (docs/nash.md) in parallel; each case is written atomically, "
        "the run resumes where it stopped and re-solves damaged case files. Exit code 0 when every case is "
        "certified, 2 for bad input or a directory another run is writing.",
    )
    g.add_argument("--out", default=None, help=f"data directory (default {default_data_dir()})")
    g.add_argument("--theta", nargs="+", default=None, help=f"θ pairs (default: all four), each {_THETA_HELP}")
    g.add_argument("--split", choices=(*SPLITS, "all"), default="all", help="which mesh (default all)")
    g.add_argument("--workers", type=int, default=2, help="worker processes (default 2; 1 = in this process)")
    g.add_argument("--limit", type=int, default=None, help="only the first K cases per θ pair and split")
    g.add_argument(
        "--guesses",
        nargs="+",
        default=None,
        metavar="GUESS",
        help=f"initial guesses (default all: {' '.join(GUESSES)}); recorded in the manifest",
    )
    g.set_defaults(func=_cmd_generate)
