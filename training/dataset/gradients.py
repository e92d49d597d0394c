"""Value-gradient targets of the Nash data set: ∇ₓV along every stored equilibrium.

The data set stores Pontryagin's co-states λ_i along each equilibrium. In this game they are not the
gradient of the equilibrium value (the other car's plan reacts to the state: :mod:`intersection_env.nash.gradient`);
at the states where the cars interact ∇ₓV_i[v_i] is 0.1–0.9 of λ_i[v_i]. Decisions compare values at
neighbouring states, so the networks' gradients should be fitted to ∇ₓV. ``python -m training gradients``
computes them once per case (about 0.2 s of CPU each: the equilibrium is re-solved from its stored
trajectory and continued from eight perturbed starts) into ``<data>/gradients/<case>.npz``, next to the
case file whose SHA-256 it records; ``train --value-gradient`` fits the networks' gradients to them.
They are derived data: not committed, rebuilt by the command (resumable: done cases are skipped).
"""

from __future__ import annotations

import argparse
import io
import os
import time
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray
from tqdm.auto import tqdm

from intersection_env.nash import value_gradient
from intersection_env.params import DEFAULT_PARAMS, THETA_PAIRS, GameParams, theta_pair
from training.cli import add_config_arguments, add_theta_argument, config_from_args, option, parse_thetas, positive_int
from training.dataset.format import WORKING_DATA_DIR, TrajectoryData, load_manifest, read_case
from training.dataset.starts import start_step
from training.io import atomic_savez, write_lock
from training.pool import run_pool

__all__ = [
    "GRADIENT_DIR",
    "VALUE_TOLERANCE",
    "GradientsConfig",
    "build_gradients",
    "check_splits",
    "gradient_path",
    "load_gradients",
    "register",
]

GRADIENT_DIR = "gradients"
"""Sub-directory of the data set holding the value-gradient files."""

VALUE_TOLERANCE = 1e-3
"""A re-solved equilibrium must reproduce the stored values to this (relative to max(1, max|V|)); else the
case keeps its co-states as targets (its gradient file holds NaN)."""


def gradient_path(directory: str | os.PathLike, cid: str) -> Path:
    """``<directory>/gradients/<cid>.npz``."""
    return Path(directory) / GRADIENT_DIR / f"{cid}.npz"


def _read(path: Path) -> dict[str, NDArray] | None:
    try:
        with np.load(io.BytesIO(path.read_bytes()), allow_pickle=False) as data:
            return {k: data[k] for k in data.files}
    except Exception:  # missing, unreadable or a damaged zip member: recompute
        return None


def _gradient_task(task: tuple) -> tuple[str, dict[str, NDArray]]:
    """Worker: ∇ₓV at the stored times of one case; returns (case id, arrays to write)."""
    cid, directory, entry, params_dict = task
    params = GameParams.from_dict(params_dict)
    arrays = read_case(directory, entry["file"], entry.get("sha256"))
    t = arrays["t"].astype(np.float64)
    t0 = float(entry.get("t0", 0.0))
    shifted = params.remaining(params.n_steps - start_step(t0, params))
    x = arrays["x"].astype(np.float64)
    grad, value = value_gradient(
        x[0], theta_pair(entry["theta"]), t - t0, x, arrays["costate"].astype(np.float64), params=shifted
    )
    stored = arrays["value"].astype(np.float64)
    mismatch = float(np.abs(value - stored).max() / max(1.0, np.abs(stored).max()))
    if not np.isfinite(mismatch) or mismatch > VALUE_TOLERANCE:
        grad = np.full_like(grad, np.nan)
    return cid, {
        "gradient": grad.astype(np.float32),
        "case_sha256": np.array(entry.get("sha256", "")),
        "value_mismatch": np.array(mismatch),
    }


def _cases(manifest: dict[str, Any], thetas: Iterable[str], splits: Iterable[str] | None) -> list[tuple[str, dict]]:
    thetas, splits = set(thetas), None if splits is None else set(splits)
    return sorted(
        (cid, e)
        for cid, e in manifest["cases"].items()
        if e["certified"] and e["theta"] in thetas and (splits is None or e["split"] in splits)
    )


def build_gradients(
    directory: str | os.PathLike | None = None,
    thetas: Iterable[str] = THETA_PAIRS,
    splits: Iterable[str] | None = None,
    workers: int = 2,
    params: GameParams = DEFAULT_PARAMS,
    progress: bool = True,
) -> dict[str, int]:
    """Write the gradient file of every certified case of ``thetas`` × ``splits`` (default all splits) that has
    none, or one made from other case bytes, in the data set ``directory`` (default ``runs/nash``). Returns
    counts: ``done`` (this run), ``kept`` (already there), ``failed`` (NaN: the re-solve did not reproduce the
    case; those points keep their co-states).

    ``ValueError`` before anything is written when ``workers`` < 1, ``directory`` holds no data set, or a split
    has no certified case of ``thetas`` there (the message names the splits it has). One writer at a time: the
    data set's write lock (:func:`training.io.write_lock`, the one ``generate`` takes) is held throughout.
    """
    directory = Path(WORKING_DATA_DIR if directory is None else directory)
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise ValueError(f"--workers must be a whole number >= 1 (got {workers!r})")
    thetas = list(thetas)
    splits = None if splits is None else ([splits] if isinstance(splits, str) else list(splits))
    check_splits(load_manifest(directory, params), thetas, splits, directory)
    with write_lock(directory, "gradients"):
        return _build_locked(directory, thetas, splits, workers, params, progress)


def check_splits(
    manifest: dict[str, Any], thetas: Iterable[str], splits: Iterable[str] | None, directory: str | os.PathLike
) -> None:
    """``ValueError`` naming ``--splits`` when one of ``splits`` has no certified case of ``thetas`` in ``manifest``
    (the data set at ``directory``); the message lists the splits that have. None: every split, accepted."""
    if splits is None:
        return
    thetas = set(thetas)
    present = sorted({e["split"] for e in manifest["cases"].values() if e["certified"] and e["theta"] in thetas})
    missing = [s for s in splits if s not in present]
    if missing:
        raise ValueError(
            f"--splits {' '.join(missing)}: no certified case of {', '.join(sorted(thetas))} in the data set at "
            f"{directory}; accepted: {', '.join(present) or 'none (the data set has no certified case)'}"
        )


def _build_locked(
    directory: Path, thetas: list[str], splits: Iterable[str] | None, workers: int, params: GameParams, progress: bool
) -> dict[str, int]:
    """The body of :func:`build_gradients`, run with the data set's write lock held."""
    manifest = load_manifest(directory, params)
    todo, kept = [], 0
    for cid, entry in _cases(manifest, thetas, splits):
        old = _read(gradient_path(directory, cid))
        if old is not None and str(old.get("case_sha256")) == entry.get("sha256", ""):
            kept += 1
            continue
        todo.append((cid, str(directory), entry, params.to_dict()))
    counts = {"done": 0, "kept": kept, "failed": 0}
    bar = tqdm(total=len(todo), desc="value gradients", unit="case", disable=not progress or not todo)

    def record(cid: str, arrays: dict[str, NDArray]) -> None:
        atomic_savez(gradient_path(directory, cid), arrays)
        counts["done"] += 1
        counts["failed"] += int(np.isnan(arrays["gradient"]).any())
        bar.update()

    try:
        run_pool(_gradient_task, todo, workers, record)
    finally:
        bar.close()
    return counts


def load_gradients(directory: str | os.PathLike, data: TrajectoryData) -> NDArray[np.float32]:
    """∇ₓV (M, 2, 4) at the points of ``data`` (loaded from ``directory``), the co-states where a case's
    gradient is NaN. Raises ``ValueError`` naming the command when a case has no current gradient file."""
    manifest = load_manifest(directory, None)
    out = data.costate.copy()
    missing = []
    for k, cid in enumerate(data.case_ids):
        g = _read(gradient_path(directory, cid))
        if g is None or str(g.get("case_sha256")) != manifest["cases"][cid].get("sha256", ""):
            missing.append(cid)
            continue
        grad = g["gradient"]
        rows = np.nonzero(data.case == k)[0]
        if grad.shape != (rows.size, 2, 4):
            raise ValueError(f"gradient file of {cid} has shape {grad.shape}, the case {(rows.size, 2, 4)}")
        if np.isfinite(grad).all():
            out[rows] = grad
    if missing:
        raise ValueError(
            f"{len(missing)} case(s) have no value-gradient file in {Path(directory) / GRADIENT_DIR} (first: "
            f"{missing[0]}); run `python -m training gradients --data {directory}`"
        )
    return out


@dataclass(frozen=True)
class GradientsConfig:
    """What ``gradients`` computes and how: the settings it passes to :func:`build_gradients` (the data set,
    ``--data``, is given beside it)."""

    thetas: tuple[str, ...] = THETA_PAIRS
    """θ pair names (the ``--theta`` flag)."""
    splits: tuple[str, ...] | None = option(
        None,
        "only the cases of these splits, each with certified cases in the data set",
        metavar="SPLIT",
        shown="every split",
    )
    workers: int = option(2, "worker processes; 1 computes in this process", type=positive_int)


def _cmd_gradients(args: argparse.Namespace) -> int:
    start = time.perf_counter()
    config = config_from_args(GradientsConfig, args, thetas=parse_thetas(args.theta, any_pair=True))
    counts = build_gradients(args.data, config.thetas, config.splits, config.workers, progress=not args.no_progress)
    print(
        f"value gradients: {counts['done']} computed ({counts['failed']} kept their co-states), "
        f"{counts['kept']} already there, {time.perf_counter() - start:.0f} s"
    )
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "gradients",
        help="value-gradient targets ∇ₓV of the data set's equilibria (not their co-states)",
        description=__doc__.split("\n\n")[0],
    )
    p.add_argument(
        "--data",
        default=None,
        help=f"data set the gradient files are added to (default {WORKING_DATA_DIR}, generate's default --out; "
        "the shipped one is never written by default)",
    )
    add_theta_argument(p)
    add_config_arguments(p, GradientsConfig)
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=_cmd_gradients)
