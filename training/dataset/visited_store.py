"""The visited-state test set's solves and files: what is solved, the solve cache, the per-θ-pair arrays.

Ground truth: dynamics and rewards do not depend on t, so V(x, t; T) = V(x, 0; T − t) and likewise
the co-states; the equilibrium at (x, t = k·dt) is a :func:`intersection_env.nash.solve_nash` solve
from x with horizon T − k·dt. Each query state gets one solve per θ pair; V1, V2 and λ1, λ2 at its
start are stored with the certificate flag. Uncertified solves are recorded but never used as
ground truth.

Exact one-step Q at the first ``n_q`` rollout states, for every θ pair, car i and grid action a:
Q_i = dt·f_i(x, u; θ) + V_i(x⁺, t + dt), u_i = grid[a], u_j = the other car's previous action,
x⁺ = step(x, u), V_i from a certified solve at x⁺ with horizon T − t − dt (c_i when t + dt = T).

A set's directory holds ``<theta>.npz`` per θ pair (:func:`load_visited`), ``manifest.json`` and
``cache/``: one JSON record per solve, keyed by its content (:func:`item_key`), and
``cache/settings.json``, the game constants and solver settings every record was made with.
"""

from __future__ import annotations

import hashlib
import json
import os
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from agents.protocols import ValueSet
from intersection_env.nash import SolverSettings, solve_nash
from intersection_env.params import THETA_PAIRS, GameParams, theta_pair
from intersection_env.rewards import running_reward, terminal_reward, terminal_reward_gradient
from training.dataset.format import MANIFEST, default_data_dir, manifest_format
from training.dataset.visited_states import QueryStates, VisitedConfig, q_successors
from training.io import atomic_savez

__all__ = [
    "CACHE_DIR",
    "FORMAT_NAME",
    "FORMAT_VERSION",
    "PROTECTED",
    "SETTINGS_STAMP",
    "VISITED_KIND",
    "is_visited_set",
    "item_key",
    "load_visited",
    "load_visited_sets",
    "n_certified",
    "read_cache",
    "shipped_visited_dir",
    "solve_item",
    "solve_plan",
    "value_set_record",
    "write_sets",
]

FORMAT_NAME = "intersection-visited-states"
FORMAT_VERSION = 1
VISITED_KIND = "a visited-state set"
"""What a visited-state set's directory holds, as :func:`training.io.claim_output_dir`'s messages say it."""
CACHE_DIR = "cache"
SETTINGS_STAMP = f"{CACHE_DIR}/settings.json"
"""The game constants and solver settings of the cached solves (a directory of other ones is refused)."""
PROTECTED = (MANIFEST, CACHE_DIR, *(f"{theta}.npz" for theta in THETA_PAIRS))
"""What writing a visited-state set into a directory of another kind would replace: refused even with
``--force`` (so a Nash data set's manifest is never replaced by a visited set's)."""


def shipped_visited_dir() -> Path:
    """The visited-state test set shipped beside the Nash data set (``data/visited`` in the repository)."""
    return default_data_dir().parent / "visited"


def is_visited_set(directory: str | os.PathLike) -> bool:
    """Whether ``directory`` holds a visited-state set (the recogniser :func:`training.io.claim_output_dir` is
    given): its ``manifest.json`` is of this format, or it has no manifest yet but the solve cache's settings
    stamp, next to nothing but the cache and ``<theta>.npz`` files (a run killed before its end)."""
    directory = Path(directory)
    if (directory / MANIFEST).exists():
        return manifest_format(directory / MANIFEST) == FORMAT_NAME
    if not (directory / SETTINGS_STAMP).is_file():
        return False
    allowed = {CACHE_DIR, *(f"{theta}.npz" for theta in THETA_PAIRS)}
    return all(p.name in allowed for p in directory.iterdir() if not p.name.startswith("."))


def item_key(x: ArrayLike, steps: int, theta: str) -> str:
    """Content key of one solve: the exact state (float hex), remaining steps and θ pair."""
    text = json.dumps([theta, int(steps), [float(v).hex() for v in np.asarray(x, dtype=np.float64)]])
    return hashlib.sha256(text.encode()).hexdigest()[:24]


def solve_item(task: tuple) -> tuple[str, dict[str, Any]]:
    """Worker: one certified equilibrium from x with ``steps`` decision steps left; returns (key, record)."""
    key, x, steps, theta, params_dict, settings_dict, solver = task
    params = GameParams.from_dict(params_dict)
    item = {"x": [float(v) for v in x], "steps": int(steps), "theta": theta}
    x = np.asarray(x, dtype=np.float64)
    if steps == 0:  # at T the value is the terminal reward itself
        return key, item | {
            "values": terminal_reward(x, params).tolist(),
            "costate": terminal_reward_gradient(x, params).tolist(),
            "certified": True,
            "status": 0,
            "message": "terminal reward (no time left)",
            "guess": "",
            "seconds": 0.0,
            "cpu_seconds": 0.0,
        }
    shifted = params.remaining(steps)
    cpu = time.process_time()
    settings = SolverSettings.from_dict(settings_dict)
    result = (solver or solve_nash)(x, theta_pair(theta), params=shifted, settings=settings)
    cpu = time.process_time() - cpu
    has = result.costate.shape[0] > 0
    return key, item | {
        "values": [float(v) for v in result.values],
        "costate": result.costate[0].tolist() if has else np.full((2, 4), np.nan).tolist(),
        "certified": bool(result.certified),
        "status": int(result.status),
        "message": str(result.message),
        "guess": str(result.guess),
        "seconds": float(result.seconds),
        "cpu_seconds": float(cpu),
    }


def solve_plan(q: QueryStates, config: VisitedConfig, params: GameParams) -> dict[str, tuple[list[float], int, str]]:
    """Every solve the test set needs, {key: (x, remaining steps, θ pair)} (duplicates share a key)."""
    grid = np.asarray(config.grid, dtype=np.float64)
    plan: dict[str, tuple[list[float], int, str]] = {}

    def add(x: NDArray, steps: int, theta: str) -> None:
        plan.setdefault(item_key(x, steps, theta), ([float(v) for v in x], int(steps), theta))

    for theta in config.theta_pairs:
        for j in range(q.x.shape[0]):
            add(q.x[j], params.n_steps - int(q.k[j]), theta)
        for x0 in q.x0:
            add(x0, params.n_steps, theta)
        for j in range(min(config.n_q, q.x.shape[0])):
            _, x_next = q_successors(q.x[j], q.prev_u[j], grid, params.dt)
            for xn in x_next.reshape(-1, 4):
                add(xn, params.n_steps - int(q.k[j]) - 1, theta)
    return plan


def read_cache(path: Path) -> dict[str, Any] | None:
    """The JSON record at ``path``; None when it is missing or not JSON (the solve is done again)."""
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):  # missing or (never, with atomic writes) damaged: solve again
        return None


def value_set_record(vs: ValueSet) -> dict[str, Any]:
    """What the manifest records of the networks the rollouts were played with: θ pairs and weight digests."""
    models = getattr(vs, "models", {})
    return {
        "theta_pairs": list(vs.theta_pairs),
        "weights_sha256": {n: getattr(m, "metadata", {}).get("weights_sha256") for n, m in models.items()},
    }


def n_certified(cache: dict[str, dict[str, Any]], plan: dict) -> int:
    """How many of the solves in ``plan`` (:func:`solve_plan`) are certified in ``cache`` ({key: record})."""
    return sum(bool(cache[k]["certified"]) for k in plan)


def _lookup(cache: dict[str, dict[str, Any]], x: NDArray, steps: int, theta: str) -> dict[str, Any]:
    return cache[item_key(x, steps, theta)]


def _gather(cache: dict[str, dict[str, Any]], xs: NDArray, steps: NDArray, theta: str) -> tuple[NDArray, ...]:
    """Values (N, 2), co-states (N, 2, 4) and certificate flags (N,) of the solves at states xs (N, 4)."""
    recs = [_lookup(cache, x, int(s), theta) for x, s in zip(xs, steps, strict=True)]
    return (
        np.array([r["values"] for r in recs], dtype=np.float64).reshape(-1, 2),
        np.array([r["costate"] for r in recs], dtype=np.float64).reshape(-1, 2, 4),
        np.array([r["certified"] for r in recs], dtype=bool),
    )


def write_sets(
    out: Path, q: QueryStates, config: VisitedConfig, params: GameParams, cache: dict[str, dict[str, Any]]
) -> dict[str, Any]:
    """Write ``out/<theta>.npz`` of every θ pair of ``config`` (atomically) from the solve records ``cache``
    ({:func:`item_key`: record}, every solve of :func:`solve_plan` done); returns the counts for the manifest."""
    grid = np.asarray(config.grid, dtype=np.float64)
    n, m, n_q = q.x.shape[0], q.x0.shape[0], min(config.n_q, q.x.shape[0])
    counts: dict[str, Any] = {"n_states": n, "n_x0": m, "n_q": n_q, "certified": {}}
    for theta in config.theta_pairs:
        th = np.asarray(theta_pair(theta))
        value, costate, cert = _gather(cache, q.x, params.n_steps - q.k, theta)
        x0_value, x0_costate, x0_cert = _gather(cache, q.x0, np.full(m, params.n_steps), theta)
        qv = np.full((n_q, 2, grid.size), np.nan)
        q_cert = np.zeros((n_q, 2, grid.size), dtype=bool)
        for j in range(n_q):
            u, x_next = q_successors(q.x[j], q.prev_u[j], grid, params.dt)
            steps = params.n_steps - int(q.k[j]) - 1
            run = running_reward(np.broadcast_to(q.x[j], (2, grid.size, 4)), u, th, params)  # (2, A, 2)
            for i in (0, 1):
                for a in range(grid.size):
                    rec = _lookup(cache, x_next[i, a], steps, theta)
                    qv[j, i, a] = params.dt * run[i, a, i] + rec["values"][i]
                    q_cert[j, i, a] = rec["certified"]
        arrays = {
            "theta": th,
            "grid": grid,
            "x": q.x,
            "t": q.k * params.dt,
            "k": q.k,
            "prev_u": q.prev_u,
            "source": q.source,
            "value": value,
            "costate": costate,
            "certified": cert,
            "x0": q.x0,
            "x0_value": x0_value,
            "x0_costate": x0_costate,
            "x0_certified": x0_cert,
            "q_rows": np.arange(n_q, dtype=np.int64),
            "q": qv,
            "q_certified": q_cert,
        }
        atomic_savez(out / f"{theta}.npz", arrays)
        counts["certified"][theta] = {
            "states": int(cert.sum()),
            "x0": int(x0_cert.sum()),
            "q_triples": int(q_cert.all(axis=-1).sum()),
        }
    return counts


def load_visited(data_dir: str | os.PathLike, theta: str) -> dict[str, NDArray]:
    """Arrays of ``<data_dir>/<theta>.npz``.

    Keys: theta (2,); grid (A,) [m/s²]; x (N, 4), t (N,) [s], k (N,), prev_u (N, 2), source (N,);
    value (N, 2), costate (N, 2, 4) (row i = λᵢ at the state), certified (N,); x0 (M, 4),
    x0_value (M, 2), x0_costate (M, 2, 4), x0_certified (M,); q_rows (K,) rows of x with exact Q,
    q (K, 2, A) exact Q_i per grid action, q_certified (K, 2, A) whether the solve at x⁺ certified.
    """
    path = Path(data_dir) / f"{theta}.npz"
    if not path.is_file():
        raise FileNotFoundError(
            f"no visited-state set for {theta} at {path} (build it with `python -m training visited`)"
        )
    with np.load(path, allow_pickle=False) as data:
        return {k: data[k] for k in data.files}


def load_visited_sets(data_dirs: Sequence[str | os.PathLike], theta: str) -> dict[str, NDArray]:
    """The arrays of :func:`load_visited` of several visited-state sets, concatenated (``q_rows`` re-indexed
    into the concatenated ``x``): one pooled test set, plus ``q_set`` (K,), the position in ``data_dirs`` of
    the set each exact-Q row came from. The sets must share θ and the action grid; a mismatch is a
    ``ValueError`` naming both sets."""
    if isinstance(data_dirs, (str, os.PathLike)):
        data_dirs = [data_dirs]
    if not data_dirs:
        raise ValueError("no visited-state set given")
    sets = [load_visited(d, theta) for d in data_dirs]
    first = sets[0]
    for d, other in zip(data_dirs[1:], sets[1:], strict=True):
        for key in ("theta", "grid"):
            if other[key].shape != first[key].shape or not np.allclose(other[key], first[key]):
                raise ValueError(
                    f"visited-state sets {data_dirs[0]} and {d} differ in {key} for {theta}: "
                    f"{first[key].tolist()} against {other[key].tolist()}; pool only sets of the same grid"
                )
    offsets = np.cumsum([0] + [len(d["x"]) for d in sets[:-1]])
    out = {key: first[key] for key in ("theta", "grid")}
    for key in first:
        if key in out:
            continue
        parts = [d[key] + off if key == "q_rows" else d[key] for d, off in zip(sets, offsets, strict=True)]
        out[key] = np.concatenate(parts)
    out["q_set"] = np.concatenate([np.full(len(d["q_rows"]), k) for k, d in enumerate(sets)])
    return out
