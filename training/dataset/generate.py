"""``solve`` and ``generate``: certified Nash equilibria from the command line, and the data set.

``python -m training solve --theta a_na --x0 17 18 16 18 [--json]`` solves one case.

``python -m training generate [--out runs/nash] [--theta a_a ...] [--split all] [--workers 2]
[--backend local|ray [--address ADDR]]`` solves the data set's splits: the meshes
"train" (121) and "test" (36), the seeded random "wide" split (200 per θ pair, start times
t0 = k·dt in [0, 1.5] s) and any start set stored in the directory, for 4 θ pairs. The solves
run in worker processes (``local``) or as Ray tasks (``ray``); either way this process writes
every finished case atomically (``training.dataset.format.write_case``) and records it, with its
SHA-256, in ``DIR/manifest.json`` right away, so a run killed at any moment resumes where it
stopped and ends with the same bytes. Local workers die with their parent. On resume every
listed case file of the run's θ pairs and splits is verified (checksum, or loading it when the
manifest predates checksums) and a damaged or missing one is solved again. One run writes a
directory at a time (an exclusive lock on ``DIR/.lock``; a second run is refused with
the PID of the first). A directory made under other game constants or other solver settings is
refused, and so is a listed case whose split now gives it another start; a non-empty directory
that holds no data set is refused unless ``--force`` (which never replaces another kind's manifest).

``--other-order SPLIT [--switch-radius R]`` then also solves SPLIT's cases near the "who goes
first" switch with the other car first (:func:`write_other_order_starts`, start set
``SPLIT_other``): the equilibria the game does not select there, for networks with one head per order.

Each case stores the returned solution resampled on the 0.01 s grid from its start time t0 to T
(301 points when t0 = 0; the grid contains every decision time k·dt of the environment). Cases
whose candidate is not certified are stored with ``certified: false`` (``load_split`` leaves them
out by default); cases where no guess converged have no file and are listed under ``failed``.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from intersection_env.nash import GUESSES, NashResult, SolverSettings, solve_nash
from intersection_env.params import DEFAULT_PARAMS, THETA_PAIRS, GameParams, parse_theta_pair, theta_pair
from training.cli import (
    add_config_arguments,
    add_theta_argument,
    config_from_args,
    option,
    parse_thetas,
    positive_float,
    positive_int,
)
from training.dataset.format import (
    BUILTIN_SPLITS,
    DATA_KIND,
    PROTECTED,
    WORKING_DATA_DIR,
    case_id,
    check_split_name,
    file_sha256,
    is_nash_data_dir,
    load_manifest,
    new_manifest,
    read_case,
    write_case,
    write_manifest,
)
from training.dataset.starts import (
    OTHER_ORDER_SUFFIX,
    other_order_starts,
    split_starts_ordered,
    start_step,
    stored_start_sets,
    write_starts,
)
from training.errors import CLIError
from training.io import LOCK_NAME, DirectoryBusy, claim_output_dir, jsonable, write_lock
from training.pool import BACKENDS, check_ray_address, import_ray, run_pool

__all__ = [
    "BACKENDS",
    "DATA_STEP",
    "LOCK_NAME",
    "DataDirBusy",
    "GenerateConfig",
    "register",
    "resolve_splits",
    "run_generate",
    "solve_case",
    "solver_record",
    "write_other_order_starts",
]

DATA_STEP = 0.01
"""Step of the uniform time grid the stored trajectories are resampled on [s]."""

DataDirBusy = DirectoryBusy
"""Another process holds the data directory's write lock (the shared :class:`training.io.DirectoryBusy`)."""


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


def _entry(result: NashResult, theta: str, split: str, index: int, t0: float, rel: str | None) -> dict[str, Any]:
    s = jsonable(result.summary())  # strict JSON: a NaN value of a failed case is stored as null
    return {
        "theta": theta,
        "split": split,
        "index": index,
        "x0": s["x0"],
        "t0": t0,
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


Task = tuple[str, str, str, int, list[float], float, int, dict, dict]
"""(case id, θ pair, split, index, x0, t0, order, params dict, solver settings dict): one case to solve (order 0:
the game's selection, 1 / 2: only equilibria with that car first, :data:`training.dataset.starts.ORDERS`)."""


def solve_case(task: Task) -> tuple[str, dict[str, Any], dict[str, np.ndarray] | None]:
    """Solve one case; returns (case id, manifest entry without ``file``/``sha256``, arrays or None).

    A case starting at t0 = k·dt is the equilibrium of the remaining game: the solve runs from x0
    with horizon T − t0 (dynamics and rewards do not depend on t, so V(x, t; T) = V(x, 0; T − t)),
    and the arrays (``write_case``'s ``t, x, costate, value``) hold the true times t0, t0 + 0.01, …, T.
    Runs anywhere (a worker process, a Ray worker): it writes nothing; the caller writes the file.
    """
    cid, theta, split, index, x0, t0, order, params_dict, settings_dict = task
    params = GameParams.from_dict(params_dict)
    settings = SolverSettings.from_dict(settings_dict)
    k = start_step(t0, params)
    shifted = params.remaining(params.n_steps - k)
    cpu = time.process_time()
    result = solve_nash(np.asarray(x0), theta_pair(theta), shifted, settings, first=order or None)
    cpu = time.process_time() - cpu
    arrays = None
    if result.sol is not None:
        t = data_grid(params)[_data_index(t0, params) :]
        dense = result.sol(t - t0)
        arrays = {"t": t, "x": dense["x"], "costate": dense["costate"], "value": dense["value"]}
    entry = _entry(result, theta, split, index, t0, None) | {"cpu_seconds": cpu}
    if order:
        entry["order"] = order  # not the game's selection: the equilibrium with car `order` first
    return cid, entry, arrays


def _data_index(t0: float, params: GameParams) -> int:
    """Index of t0 on :func:`data_grid` (t0 = k·dt is a multiple of DATA_STEP)."""
    j = round(t0 / DATA_STEP)
    if abs(j * DATA_STEP - t0) > 1e-9:
        raise ValueError(f"start time t0={t0} is not on the data grid (step {DATA_STEP} s)")
    return j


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


def resolve_splits(split: str | Iterable[str], theta: str, out: Path) -> list[str]:
    """Split names a run covers for θ pair ``theta``.

    "all" = the built-in splits plus the start sets stored in ``out`` for ``theta``.
    """
    names = [split] if isinstance(split, str) else list(split)
    if not names:
        raise ValueError("no split given; accepted: " + ", ".join(BUILTIN_SPLITS) + ", a start-set name or all")
    chosen: list[str] = []
    for name in names:
        if name == "all":
            chosen += [*BUILTIN_SPLITS, *stored_start_sets(out, theta)]
        else:
            chosen.append(check_split_name(name))
    return list(dict.fromkeys(chosen))


def _tasks(
    thetas: list[str], split: str | Iterable[str], limit: int | None, params: GameParams, out: Path
) -> list[tuple[str, str, str, int, list[float], float, int]]:
    """Every case of the run, (case id, θ pair, split, index, x0, t0, order); ``ValueError`` for a split without
    starts."""
    tasks = []
    for theta in thetas:
        for sp in resolve_splits(split, theta, out):
            x0s, t0s, orders = split_starts_ordered(sp, theta, params, out)
            n = x0s.shape[0] if limit is None else min(limit, x0s.shape[0])
            for k in range(n):
                start_step(t0s[k], params)
                x0 = [float(v) for v in x0s[k]]
                tasks.append((case_id(theta, sp, k), theta, sp, k, x0, float(t0s[k]), int(orders[k])))
    return tasks


def _same_start(entry: dict[str, Any], x0: list[float], t0: float, order: int) -> bool:
    return entry.get("x0") == x0 and float(entry.get("t0", 0.0)) == t0 and int(entry.get("order", 0)) == order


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
    split: str | Iterable[str] = "all",
    workers: int = 2,
    limit: int | None = None,
    params: GameParams = DEFAULT_PARAMS,
    progress: bool = True,
    settings: SolverSettings | None = None,
    backend: str = "local",
    address: str | None = None,
    force: bool = False,
) -> dict[str, Any]:
    """Generate (or resume) the data set in ``out``; returns the final manifest.

    Parameters
    ----------
    out : path, default :data:`training.dataset.format.WORKING_DATA_DIR` (``runs/nash`` under the working directory)
        Data directory (created if missing). Raises :class:`DataDirBusy` while another run writes it.
    thetas : θ pairs in any spelling ``parse_theta_pair`` accepts, default all four
    split : a split name, a list of them, or "all"
        "train", "test", "wide" (:data:`training.dataset.format.BUILTIN_SPLITS`) or a start set stored in
        ``out`` (:func:`training.dataset.starts.write_starts`); "all" = the built-in splits plus every start
        set stored for the θ pair. A named split without starts for a θ pair is a ``ValueError``.
    workers : int
        Worker processes (local, ≤ 1: solve in this process), or the CPUs of a local Ray instance.
    limit : int, optional
        Only the first ``limit`` cases of each θ pair and split (quick runs).
    params : GameParams
    progress : bool
        Show a tqdm progress bar.
    settings : SolverSettings, default ``SolverSettings()``
        Recorded in the manifest; a directory made with other settings is refused.
    backend : "local" or "ray"
        ``ray``: solves run as Ray tasks; this process writes every case file and the manifest as
        results arrive (same bytes as ``local``, resumable the same way). With no ``address`` a local
        Ray instance with ``num_cpus=workers`` is started and shut down at the end (an instance this
        process already started is used as it is).
    address : str, optional
        Address of a running Ray cluster (``ray.init(address=...)``), e.g. ``"auto"`` or ``"ray://host:10001"``.
    force : bool
        Write into a non-empty ``out`` that holds no data set (``FileExistsError`` without it); a manifest or
        ``cases/`` of another kind there is refused even so (:data:`training.dataset.format.PROTECTED`).
    """
    thetas = list(dict.fromkeys(parse_theta_pair(th)[0] for th in (thetas or THETA_PAIRS)))
    if backend not in BACKENDS:
        raise ValueError(f"unknown backend {backend!r}; accepted: {', '.join(BACKENDS)}")
    if address is not None and backend != "ray":
        raise ValueError("--address is a Ray cluster's address: pass it with --backend ray")
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise ValueError(f"--workers must be a whole number >= 1 (got {workers!r})")
    if backend == "ray":
        import_ray()  # a missing Ray is one error line before anything is touched
        if address is not None:
            check_ray_address(address)  # nothing answers there: one error line now, not minutes of retries
    for name in [split] if isinstance(split, str) else list(split):
        if name != "all":
            check_split_name(name)
    if limit is not None and limit < 1:
        raise ValueError(f"--limit must be >= 1 (got {limit})")
    out = Path(WORKING_DATA_DIR if out is None else out)
    settings = settings or SolverSettings()
    solver = solver_record(settings, params)
    claim_output_dir(out, DATA_KIND, is_nash_data_dir, force=force, flag="--out", protect=PROTECTED)
    with write_lock(out, "generate"):
        manifest = _open_manifest(out, params, solver)
        tasks = _tasks(thetas, split, limit, params, out)
        _remove_stale_temporaries(out)
        return _generate_locked(out, manifest, tasks, workers, params, progress, settings, backend, address)


def write_other_order_starts(
    out: str | os.PathLike | None,
    thetas: list[str] | None,
    split: str = "train",
    radius: float = 1.0,
    params: GameParams = DEFAULT_PARAMS,
) -> dict[str, int]:
    """Store the start set ``<split>_other`` of every θ pair (:func:`training.dataset.starts.other_order_starts`: the
    solved cases of ``split`` within ``radius`` of the other order, to be solved with the other car first);
    returns θ pair → its number of starts (θ pairs with none get no start set). ``split`` must be solved."""
    out = Path(WORKING_DATA_DIR if out is None else out)
    counts = {}
    for theta in dict.fromkeys(parse_theta_pair(th)[0] for th in (thetas or THETA_PAIRS)):
        x0, t0, first = other_order_starts(out, theta, split, radius, params)
        if len(t0):
            write_starts(out, theta, split + OTHER_ORDER_SUFFIX, x0, t0, params, first=first)
        counts[theta] = len(t0)
    return counts


def _generate_locked(
    out: Path,
    manifest: dict[str, Any],
    tasks: list[tuple[str, str, str, int, list[float], float, int]],
    workers: int,
    params: GameParams,
    progress: bool,
    settings: SolverSettings,
    backend: str,
    address: str | None,
) -> dict[str, Any]:
    """The body of :func:`run_generate`, run while holding the directory's write lock."""
    from tqdm import tqdm

    for cid, _, _, _, x0, t0, order in tasks:
        done = manifest["cases"].get(cid)
        if done is not None and isinstance(done, dict) and not _same_start(done, x0, t0, order):
            raise ValueError(
                f"case {cid} in {out / 'manifest.json'} was solved from x0={done.get('x0')}, t0={done.get('t0', 0.0)}, "
                f"order {done.get('order', 0)}, but its split now starts it at x0={x0}, t0={t0}, order {order}; "
                "refusing to mix (pass another --out)"
            )
    todo: list[Task] = []
    damaged = []
    for cid, theta, sp, k, x0, t0, order in tasks:
        done = manifest["cases"].get(cid)
        if done is not None:
            problem = _check_case(out, done)
            if problem is None:
                continue
            damaged.append(problem)
            del manifest["cases"][cid]  # listed no longer: a reader never gets the damaged file
        todo.append((cid, theta, sp, k, x0, t0, order, params.to_dict(), settings.to_dict()))
    if damaged:
        print(f"re-solving {len(damaged)} damaged or missing case file(s) listed in {out / 'manifest.json'}:")
        for problem in damaged[:5]:
            print(f"  {problem}")
        if len(damaged) > 5:
            print(f"  ... and {len(damaged) - 5} more")
    write_manifest(out, manifest)
    bar = tqdm(total=len(todo), desc="Nash cases", unit="case", disable=not progress, dynamic_ncols=True)

    def record(cid: str, entry: dict[str, Any], arrays: dict[str, np.ndarray] | None) -> None:
        """Write one finished case (file first, then its manifest entry): the parent is the only writer."""
        if arrays is None:
            manifest["failed"][cid] = entry
        else:
            entry["file"] = write_case(out, cid, **arrays)
            entry["sha256"] = file_sha256(out / entry["file"])
            manifest["failed"].pop(cid, None)
            manifest["cases"][cid] = entry
        write_manifest(out, manifest)
        bar.update(1)
        bar.set_postfix(certified=sum(e["certified"] for e in manifest["cases"].values()))

    try:
        run_pool(solve_case, todo, workers, record, backend=backend, address=address)
    finally:
        bar.close()
    return manifest


# ------------------------------------------------------------------------- CLI
@dataclass(frozen=True)
class GenerateConfig:
    """What ``generate`` solves and how: the settings it passes to :func:`run_generate` (and, with ``other_order``,
    to :func:`write_other_order_starts`). The data directory (``--out``) and ``--force`` are given beside it."""

    thetas: tuple[str, ...] = THETA_PAIRS
    """θ pair names (the ``--theta`` flag)."""
    split: tuple[str, ...] = option(
        ("all",),
        f"splits: {', '.join(BUILTIN_SPLITS)}, a start set stored in --out, or all = the built-in splits and every "
        "stored start set",
        metavar="NAME",
    )
    workers: int = option(
        2, "worker processes, or the CPUs of a local Ray instance; 1 solves in this process", type=positive_int
    )
    backend: str = option("local", "where the solves run: local worker processes or Ray tasks", choices=BACKENDS)
    address: str | None = option(
        None, "a running Ray cluster's address, with --backend ray", metavar="ADDR", shown="a local Ray instance"
    )
    limit: int | None = option(
        None, "solve only the first K cases per θ pair and split", type=positive_int, metavar="K", shown="every case"
    )
    other_order: str | None = option(
        None,
        "then also solve SPLIT's cases near the 'who goes first' switch with the other car first, as the start set "
        f"SPLIT{OTHER_ORDER_SUFFIX}: the equilibria the game does not select there",
        metavar="SPLIT",
    )
    switch_radius: float = option(
        1.0,
        "with --other-order: a case qualifies when a case of the other order lies within R [m, m/s]",
        type=positive_float,
        metavar="R",
    )
    guesses: tuple[str, ...] = option(
        GUESSES, "initial guesses of the solver; recorded in the manifest", metavar="GUESS"
    )

    def solver_settings(self) -> SolverSettings:
        """The solver settings of the run (``ValueError`` naming ``--guesses`` for an unknown guess)."""
        try:
            return SolverSettings(guesses=self.guesses)
        except ValueError as err:
            raise ValueError(f"--guesses: {err}") from None


def _cmd_solve(args: argparse.Namespace) -> int:
    (name,) = parse_thetas(args.theta, any_pair=True)
    try:
        result = solve_nash(np.asarray(args.x0, dtype=np.float64), theta_pair(name))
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
    config = config_from_args(GenerateConfig, args, thetas=parse_thetas(args.theta, any_pair=True))
    try:
        settings = config.solver_settings()
        manifest = run_generate(
            args.out,
            list(config.thetas),
            config.split,
            config.workers,
            config.limit,
            settings=settings,
            backend=config.backend,
            address=config.address,
            force=args.force,
        )
        if config.other_order:
            counts = write_other_order_starts(args.out, list(config.thetas), config.other_order, config.switch_radius)
            print(
                f"other-order starts ({config.other_order}{OTHER_ORDER_SUFFIX}, within {config.switch_radius} of the "
                "switch): " + ", ".join(f"{th} {n}" for th, n in counts.items())
            )
            if any(counts.values()):
                manifest = run_generate(
                    args.out,
                    [th for th, n in counts.items() if n],
                    config.other_order + OTHER_ORDER_SUFFIX,
                    config.workers,
                    config.limit,
                    settings=settings,
                    backend=config.backend,
                    address=config.address,
                )
    except (ValueError, OSError, DataDirBusy) as err:
        raise CLIError(str(err)) from None
    cases = manifest["cases"]
    n_cert = sum(e["certified"] for e in cases.values())
    out = args.out or WORKING_DATA_DIR
    print(
        f"{len(cases)} cases in {out} ({n_cert} certified, {len(manifest['failed'])} failed); "
        f"this run {time.perf_counter() - start:.1f} s"
    )
    return 0 if n_cert == len(cases) and not manifest["failed"] else 1


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the ``solve`` and ``generate`` subcommands."""
    p = subparsers.add_parser(
        "solve",
        help="certified open-loop Nash equilibrium from one initial state",
        description="Solve the Pontryagin BVP from several guesses and certify by best responses. "
        "Exit code 0 when certified, 1 when not, 2 for bad input.",
    )
    add_theta_argument(p, many=False, required=True)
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
        help="the Nash data set (certified equilibria from every start of the splits), resumable",
        description="Solve the data set's splits (the train and test meshes, the wide split, stored start sets) in "
        "parallel; each case is written atomically, the run resumes where it stopped and re-solves damaged case "
        "files. A directory that holds anything but a data set is refused without --force. Exit code 0 when every "
        "case is certified, 2 for bad input or a directory another run is writing.",
    )
    g.add_argument(
        "--out",
        default=None,
        help=f"data directory (default {WORKING_DATA_DIR} under the working directory; the shipped data set is "
        "never written by default)",
    )
    add_theta_argument(
        g,
        help="θ pairs, car 1 first (any two θ in [1, 5], such as 2,3), or the sets lattice (the 15 pairs θ1 <= θ2 "
        "of {1, …, 5}²) and held-out",
    )
    add_config_arguments(g, GenerateConfig)
    g.add_argument(
        "--force",
        action="store_true",
        help="write into a non-empty directory that holds no data set (never replacing another kind's "
        "manifest.json or cases/)",
    )
    g.set_defaults(func=_cmd_generate)
