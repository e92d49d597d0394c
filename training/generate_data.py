"""``solve`` and ``generate``: certified Nash equilibria from the command line, and the data set.

``python -m training solve --theta a_na --x0 17 18 16 18 [--json]`` solves one case.

``python -m training generate [--out data/nash] [--theta a_a ...] [--split all] [--workers 2]``
solves the SPEC §4 meshes (4 θ pairs × (121 train + 36 test) = 628 cases) in parallel
processes. Every finished case is written atomically (``training.dataset.write_case``) and the
parent records it in ``DIR/manifest.json`` right away, so a run killed at any moment resumes
where it stopped and ends with the same data set. A directory made under other game
constants or other solver settings is refused.

Each case stores the returned solution resampled on t = 0, 0.01, …, T (301 points; it
contains every decision time k·dt of the environment). Cases whose candidate is not
certified are stored with ``certified: false`` (``load_split`` leaves them out by default);
cases where no guess converged have no file and are listed under ``failed``.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from pathlib import Path
from typing import Any

import numpy as np

from intersection_env.nash import GUESSES, NashResult, SolverSettings, solve_nash
from intersection_env.params import DEFAULT_PARAMS, THETA_PAIRS, GameParams, theta_pair
from training.dataset import SPLITS, case_id, initial_states, load_manifest, new_manifest, write_case, write_manifest

__all__ = ["DATA_STEP", "register", "run_generate", "solver_record"]

DATA_STEP = 0.01
"""Step of the uniform time grid the stored trajectories are resampled on [s]."""

DEFAULT_OUT = "data/nash"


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
    s = result.summary()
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
    return cid, _entry(result, theta, split, index, rel) | {"cpu_seconds": cpu}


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
    out: str | os.PathLike = DEFAULT_OUT,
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
    out : path
        Data directory (created if missing).
    thetas : list of θ-pair names, default all four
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
    from tqdm import tqdm

    thetas = list(thetas or THETA_PAIRS)
    for th in thetas:
        theta_pair(th)  # validates the name
    if split not in (*SPLITS, "all"):
        raise ValueError(f"unknown split {split!r}; accepted: train, test, all")
    if limit is not None and limit < 1:
        raise ValueError(f"--limit must be >= 1 (got {limit})")
    splits = list(SPLITS) if split == "all" else [split]
    out = Path(out)
    settings = settings or SolverSettings()
    solver = solver_record(settings, params)
    manifest = _open_manifest(out, params, solver)
    out.mkdir(parents=True, exist_ok=True)

    todo = []
    for cid, theta, sp, k, x0 in _tasks(thetas, splits, limit, params):
        done = manifest["cases"].get(cid)
        if done is not None and (out / done["file"]).is_file():
            continue
        todo.append((cid, theta, sp, k, x0, str(out), params.to_dict(), settings.to_dict()))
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

            with ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context("spawn")) as pool:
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
        result = solve_nash(np.asarray(args.x0, dtype=np.float64), theta_pair(args.theta))
    except ValueError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    summary = result.summary() | {"theta_pair": args.theta}
    if args.json:
        print(json.dumps(summary))
    else:
        print(f"theta {args.theta}  x0 {summary['x0']}")
        print(f"status {result.status}: {result.message}")
        print(f"certified {result.certified}  (guess {result.guess or '-'}, {summary['mesh_nodes']} mesh nodes)")
        print(f"values V1 = {summary['values'][0]:.4f}  V2 = {summary['values'][1]:.4f}   first: car {result.first}")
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
    except ValueError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    cases = manifest["cases"]
    n_cert = sum(e["certified"] for e in cases.values())
    print(
        f"{len(cases)} cases in {args.out} ({n_cert} certified, {len(manifest['failed'])} failed); "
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
    p.add_argument("--theta", required=True, choices=THETA_PAIRS, help="θ pair, car 1 first (a = aggressive)")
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
        help="the Nash data set (SPEC §4), resumable",
        description="Solve the SPEC §4 meshes in parallel; each case is written atomically and the run resumes "
        "where it stopped. Exit code 0 when every case is certified.",
    )
    g.add_argument("--out", default=DEFAULT_OUT, help=f"data directory (default {DEFAULT_OUT})")
    g.add_argument("--theta", nargs="+", choices=THETA_PAIRS, default=None, help="θ pairs (default: all four)")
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
