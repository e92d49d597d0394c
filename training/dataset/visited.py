"""``visited``: a test set of the states the agents actually query, with certified equilibrium values.

The value networks are trained and tested on equilibrium trajectories from a grid of initial
states. The agents, however, query V̂ at the states their own (approximate) play reaches, for
all four θ pairs. ``python -m training visited`` builds a test set at those states
(:func:`build_visited`) and :func:`visited_accuracy` measures the networks there. Its parts:

- :mod:`training.dataset.visited_states`: which states (rollout states of the evaluation's
  interaction space, fresh initial states), drawn with seed :data:`DEFAULT_SEED`;
- :mod:`training.dataset.visited_store`: the solves (time-shifted equilibria, exact one-step Q),
  their cache and the files of a set (:func:`load_visited`, :func:`load_visited_sets`);
- :mod:`training.dataset.visited_metrics`: the networks' errors there (:func:`visited_accuracy`).

Output (``--out``, default ``runs/visited`` under the current directory; the shipped sets in
``data/`` are only written when named): ``<theta>.npz`` per θ pair and ``manifest.json``; every
solve is cached in ``cache/<key>.json`` (atomic writes), so a killed run resumes without
re-solving what is done and ends with the same files. A directory that holds something other
than a visited-state set is refused unless ``--force``, and even then a file of another kind
(a Nash data set's ``manifest.json``) is never replaced; a visited-state set made with other
settings (sizes, seed, networks) is refused unless ``--force``, which rebuilds it (the cached
solves stay valid: they are keyed by their content). One run writes a directory at a time.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from agents.protocols import ValueSet
from intersection_env.nash import SolverSettings
from intersection_env.params import DEFAULT_PARAMS, GameParams
from training.cli import add_config_arguments, config_from_args, positive_int
from training.dataset.format import MANIFEST
from training.dataset.visited_metrics import Q_GAP, visited_accuracy
from training.dataset.visited_states import DEFAULT_SEED, QueryStates, VisitedConfig, query_states
from training.dataset.visited_store import (
    CACHE_DIR,
    FORMAT_NAME,
    FORMAT_VERSION,
    PROTECTED,
    SETTINGS_STAMP,
    VISITED_KIND,
    is_visited_set,
    load_visited,
    load_visited_sets,
    n_certified,
    read_cache,
    solve_item,
    solve_plan,
    value_set_record,
    write_sets,
)
from training.io import atomic_write_json, claim_output_dir, jsonable, write_lock
from training.pool import run_pool

__all__ = [
    "DEFAULT_OUT",
    "DEFAULT_SEED",
    "FORMAT_NAME",
    "FORMAT_VERSION",
    "Q_GAP",
    "QueryStates",
    "VisitedConfig",
    "build_visited",
    "load_visited",
    "load_visited_sets",
    "query_states",
    "register",
    "solve_plan",
    "visited_accuracy",
]

DEFAULT_OUT = "runs/visited"
"""Default output directory, relative to the current directory (never a shipped set)."""


def _settings_of(manifest: dict[str, Any]) -> dict[str, Any]:
    """What makes a set what it is: its configuration and the networks its rollouts were played with."""
    return {"config": manifest.get("config"), "value_set": manifest.get("value_set")}


def _differences(old: dict[str, Any], new: dict[str, Any]) -> list[str]:
    """``key old -> new`` for each top-level setting that differs (nested ones by their key only)."""
    out = []
    for group in ("config", "value_set"):
        a, b = old.get(group) or {}, new.get(group) or {}
        for key in sorted(set(a) | set(b)):
            if a.get(key) != b.get(key):
                simple = all(isinstance(v, (int, float, str, type(None))) for v in (a.get(key), b.get(key)))
                name = "networks' " + key if group == "value_set" else key
                out.append(f"{name} {a.get(key)} -> {b.get(key)}" if simple else f"{name} differ")
    return out


def _check_existing(out: Path, record: dict[str, Any], settings: dict[str, Any], force: bool) -> None:
    """Refuse a cache of other game constants / solver settings, and (unless ``force``) a finished set of other
    settings; called with the directory's write lock held, before anything is written."""
    stamp = out / SETTINGS_STAMP
    if stamp.is_file() and read_cache(stamp) != record:
        raise ValueError(
            f"visited-state cache in {out} was made with other game constants or solver settings; refusing to "
            "mix (pass another --out, or delete that directory to rebuild)"
        )
    old = read_cache(out / MANIFEST) if (out / MANIFEST).is_file() else None
    if old is None or force:
        return
    diff = _differences(_settings_of(old), settings)
    if diff:
        raise ValueError(
            f"--out {out} holds a visited-state set made with other settings ({'; '.join(diff)}); "
            "pass --force to rebuild it with these, or choose another --out"
        )


def build_visited(
    out: str | os.PathLike = DEFAULT_OUT,
    config: VisitedConfig | None = None,
    workers: int = 2,
    params: GameParams = DEFAULT_PARAMS,
    settings: SolverSettings | None = None,
    value_set: ValueSet | None = None,
    progress: bool = True,
    solver: Callable[..., Any] | None = None,
    force: bool = False,
) -> dict[str, Any]:
    """Build (or resume) the visited-state test set in ``out``; returns the manifest.

    Parameters
    ----------
    out : path
        Output directory: ``<theta>.npz`` per θ pair, ``manifest.json``, ``cache/`` (one JSON per solve).
    config : VisitedConfig, default ``VisitedConfig()``
    workers : int
        Worker processes (≤ 1: solve in this process).
    params : GameParams
    settings : SolverSettings, default ``SolverSettings()``
        A directory whose cache was made with other settings or constants is refused.
    value_set : ValueSet, optional
        Networks the rollouts are played with (default the shipped ones).
    progress : bool
        tqdm bar over the solves.
    solver : callable, optional
        Stand-in for :func:`~intersection_env.nash.solve_nash` with its signature (tests); must be
        picklable when ``workers`` > 1.
    force : bool
        Write into a non-empty directory that holds no visited-state set (never replacing a file of another
        kind, :data:`training.dataset.visited_store.PROTECTED`), and rebuild a set made with other settings.
        Without it both are refused (``FileExistsError`` / ``ValueError``) before anything is written.
    """
    from tqdm import tqdm

    from agents.policies import default_value_set

    wall = time.perf_counter()
    config = config or VisitedConfig()
    settings = settings or SolverSettings()
    out = Path(out)
    claim_output_dir(out, VISITED_KIND, is_visited_set, force=force, flag="--out", protect=PROTECTED)
    vs = default_value_set() if value_set is None else value_set
    record = {"game_params": params.to_dict(), "solver": settings.to_dict()}
    ours = json.loads(json.dumps(jsonable({"config": config.to_dict(), "value_set": value_set_record(vs)})))
    with write_lock(out, "visited"):
        _check_existing(out, record, ours, force)
        if not (out / SETTINGS_STAMP).is_file():
            atomic_write_json(out / SETTINGS_STAMP, record, sort_keys=True)

        t0 = time.perf_counter()
        q = query_states(config, vs, params)
        rollout_seconds = time.perf_counter() - t0

        plan = solve_plan(q, config, params)
        cache = {key: read_cache(out / CACHE_DIR / f"{key}.json") for key in plan}
        todo = [
            (key, x, steps, theta, params.to_dict(), settings.to_dict(), solver)
            for key, (x, steps, theta) in plan.items()
            if cache[key] is None
        ]
        bar = tqdm(total=len(todo), desc="visited-state solves", unit="solve", disable=not progress, dynamic_ncols=True)

        def done(key: str, rec: dict[str, Any]) -> None:
            atomic_write_json(out / CACHE_DIR / f"{key}.json", rec, sort_keys=True)
            cache[key] = rec
            bar.update(1)

        t0 = time.perf_counter()
        try:
            run_pool(solve_item, todo, workers, done)
        finally:
            bar.close()
        solve_wall = time.perf_counter() - t0

        counts = write_sets(out, q, config, params, cache)
        solve_cpu = [cache[k]["cpu_seconds"] for k in plan if plan[k][1] > 0]
        manifest = {
            "format": FORMAT_NAME,
            "format_version": FORMAT_VERSION,
            "seed": int(config.seed),
            "config": config.to_dict(),
            "game_params": params.to_dict(),
            "solver": settings.to_dict(),
            "value_set": value_set_record(vs),
            "counts": counts
            | {"n_candidates": q.n_candidates, "n_solves": len(plan), "n_certified_solves": n_certified(cache, plan)},
            "times": {  # measured, so not reproducible; everything else in the manifest is the same for a resumed run
                "solve_cpu_seconds": {  # over every solve of the set (cached ones included)
                    "total": float(sum(solve_cpu)),
                    "mean": float(np.mean(solve_cpu)) if solve_cpu else math.nan,
                    "max": float(max(solve_cpu, default=math.nan)),
                },
                # this run only:
                "rollout_seconds": rollout_seconds,
                "solve_wall_seconds": solve_wall,
                "solved_this_run": len(todo),
                "workers": int(workers),
                "wall_seconds": time.perf_counter() - wall,
            },
        }
        atomic_write_json(out / MANIFEST, manifest, sort_keys=True)
    return manifest


# ----------------------------------------------------------------------------------- CLI
def _cmd_visited(args: argparse.Namespace) -> int:
    config = config_from_args(VisitedConfig, args)
    manifest = build_visited(args.out, config, args.workers, progress=not args.no_progress, force=args.force)
    c = manifest["counts"]
    times = manifest["times"]
    print(
        f"{c['n_states']} rollout states (of {c['n_candidates']} distinct), {c['n_x0']} fresh x0, {c['n_q']} with "
        f"exact Q in {args.out}: {c['n_certified_solves']}/{c['n_solves']} solves certified; this run solved "
        f"{times['solved_this_run']} in {times['wall_seconds']:.1f} s"
    )
    return 0 if c["n_certified_solves"] == c["n_solves"] else 1


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the ``visited`` subcommand."""
    p = subparsers.add_parser(
        "visited",
        help="test set of the states the agents reach, with certified equilibrium values (resumable)",
        description="Roll out the evaluation with the shipped networks, draw states the agents query, solve certified "
        "equilibria from them for all four θ pairs (time-shifted horizon) and exact one-step Q at a subset. "
        "Each solve is cached, so a killed run resumes. Exit code 0 when every solve certified.",
    )
    p.add_argument(
        "--out",
        default=DEFAULT_OUT,
        help=f"output directory (default {DEFAULT_OUT} under the current directory); a directory holding anything "
        "but a visited-state set, or one made with other settings, is refused without --force",
    )
    add_config_arguments(p, VisitedConfig)
    p.add_argument(
        "--workers", type=positive_int, default=2, help="worker processes; 1 solves in this process (default: 2)"
    )
    p.add_argument(
        "--force",
        action="store_true",
        help="write into a non-empty directory that holds no visited-state set (never replacing another kind's "
        "files, such as a Nash data set's manifest.json), or rebuild a set made with other settings",
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=_cmd_visited)
