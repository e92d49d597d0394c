"""``visited``: a test set of the states the agents actually query, with certified equilibrium values.

The value networks are trained and tested on equilibrium trajectories from a grid of initial
states. The agents, however, query V̂ at the states their own (approximate) play reaches, for
all four θ pairs. This module builds a test set at those states (``python -m training visited``)
and measures the networks there (:func:`visited_accuracy`).

Query states:

- **Rollout states.** The evaluation's interaction space (docs/evaluation.md: x0 on {15, …, 20}²
  at v = 18, priors "na" and "a", every true θ* pair, every empathy pair and complete
  information) is rolled out with the batched engine (:func:`agents.rollout.run_scenarios`)
  and the shipped networks. States at t = k·dt in (0, ``t_max``] at which neither car's front is
  past the zone exit are deduplicated (with the previous actions, which enter Q) and
  ``n_states`` of them are drawn without replacement.
- **Fresh initial states.** ``n_x0`` states at t = 0 with d1, d2 ~ U[d0_low, d0_high] and
  v = v0, none on the data set's train or test grid (docs/nash.md).

Randomness: ``np.random.SeedSequence(seed).spawn(2)`` gives one generator for drawing the
rollout states and one for the fresh x0. The default seed :data:`DEFAULT_SEED` = 1212 differs
from every seed of the training pipeline (the Nash data set is a deterministic grid; the value
networks' train/validation split and minibatches use ``TrainConfig.seed`` = 0).

Ground truth (docs/nash.md, "time shift"): dynamics and rewards do not depend on t, so
V(x, t; T) = V(x, 0; T − t) and likewise the co-states; the equilibrium at (x, t = k·dt) is a
:func:`intersection_env.nash.solve_nash` solve from x with horizon T − k·dt. Each state gets
one solve per θ pair; V1, V2 and λ1, λ2 at its start are stored with the certificate flag.
Uncertified solves are recorded but never used as ground truth.

Exact one-step Q at the first ``n_q`` rollout states, for every θ pair, car i and grid action a:
Q_i = dt·f_i(x, u; θ) + V_i(x⁺, t + dt), u_i = grid[a], u_j = the other car's previous action,
x⁺ = step(x, u), V_i from a certified solve at x⁺ with horizon T − t − dt (c_i when t + dt = T).

Output (``--out``, default ``data/visited``): ``<theta>.npz`` per θ pair (see :func:`load_visited`)
and ``manifest.json``; every solve is cached in ``cache/<key>.json`` (atomic writes), so a killed
run resumes without re-solving what is done and ends with the same files.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
import os
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from agents.protocols import ValueSet
from agents.q_values import action_values, candidate_actions
from intersection_env.dynamics import step
from intersection_env.game import free_value
from intersection_env.nash import SolverSettings, solve_nash
from intersection_env.params import DEFAULT_ACTION_GRID, DEFAULT_PARAMS, THETA_PAIRS, GameParams, theta_pair
from intersection_env.rewards import running_reward, terminal_reward, terminal_reward_gradient
from training.dataset.format import initial_states
from training.dataset.generate import run_pool
from training.errors import CLIError
from training.evaluation.config import EvalConfig, build_scenarios
from training.io import atomic_savez, atomic_write_json

__all__ = [
    "DEFAULT_OUT",
    "DEFAULT_SEED",
    "FORMAT_NAME",
    "FORMAT_VERSION",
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

FORMAT_NAME = "intersection-visited-states"
FORMAT_VERSION = 1
DEFAULT_OUT = "data/visited"
DEFAULT_SEED = 1212
"""Seed of the visited-state test set; the training pipeline uses seed 0 and deterministic grids."""
Q_GAP = 0.1
"""Q agreement counts only triples whose exact best and second-best Q differ by more than this."""
_GRID_TOL = 1e-6  # a fresh x0 this close (in both coordinates) to a data-set grid point is redrawn


@dataclass(frozen=True)
class VisitedConfig:
    """What the visited-state test set is made of."""

    n_states: int = 120
    """Rollout states drawn (fewer if the rollouts have fewer distinct ones)."""
    n_x0: int = 40
    """Fresh random initial states at t = 0."""
    n_q: int = 16
    """Rollout states (the first of the drawn ones) with exact one-step Q for every grid action."""
    seed: int = DEFAULT_SEED
    """Root of the two generator streams (rollout states, fresh x0)."""
    t_max: float = 1.5
    """Latest query time [s]; states are taken at t = k·dt in (0, t_max]."""
    evaluation: EvalConfig = field(default_factory=lambda: EvalConfig(thetas=THETA_PAIRS, plots=False))
    """The interaction space rolled out (default: the evaluation's, with every true θ* pair)."""
    theta_pairs: tuple[str, ...] = THETA_PAIRS
    """θ pairs solved at every state."""
    grid: tuple[float, ...] = DEFAULT_ACTION_GRID
    """Action grid of the exact Q [m/s²]."""

    def __post_init__(self) -> None:
        for name in ("n_states", "n_x0", "n_q"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 0:
                raise ValueError(f"VisitedConfig.{name} must be an integer >= 0 (got {value!r})")
        if self.n_states < 1:
            raise ValueError(f"VisitedConfig.n_states must be >= 1 (got {self.n_states})")
        if self.n_q > self.n_states:
            raise ValueError(f"VisitedConfig.n_q must be <= n_states = {self.n_states} (got {self.n_q})")
        if isinstance(self.seed, bool) or not isinstance(self.seed, (int, np.integer)) or self.seed < 0:
            raise ValueError(f"VisitedConfig.seed must be a non-negative integer (got {self.seed!r})")
        if not (math.isfinite(self.t_max) and self.t_max > 0):
            raise ValueError(f"VisitedConfig.t_max must be a positive time [s] (got {self.t_max!r})")
        for th in self.theta_pairs:
            theta_pair(th)

    def to_dict(self) -> dict[str, Any]:
        """JSON-serialisable description (recorded in the manifest)."""
        ev = self.evaluation
        return {
            "n_states": int(self.n_states),
            "n_x0": int(self.n_x0),
            "n_q": int(self.n_q),
            "seed": int(self.seed),
            "t_max": float(self.t_max),
            "theta_pairs": list(self.theta_pairs),
            "grid": [float(u) for u in self.grid],
            "evaluation": {
                "d_values": list(ev.d_values),
                "v0": ev.v0,
                "priors": list(ev.priors),
                "thetas": list(ev.thetas),
                "empathy": list(ev.empathy),
                "lam": list(ev.lam),
                "epsilon": ev.epsilon,
                "models": ev.models,
            },
        }


@dataclass(frozen=True)
class QueryStates:
    """The query states of the test set (before solving).

    Attributes: x (N, 4) rollout states; k (N,) their step index (t = k·dt); prev_u (N, 2) both
    cars' previous actions [m/s²]; source (N,) the first scenario that reached each state
    ("theta/prior/empathy/d1/d2"); x0 (M, 4) fresh initial states; n_candidates: distinct rollout
    states the draw was made from. The first ``n_q`` rollout states carry the exact Q.
    """

    x: NDArray[np.float64]
    k: NDArray[np.int64]
    prev_u: NDArray[np.float64]
    source: NDArray[np.str_]
    x0: NDArray[np.float64]
    n_candidates: int


# ------------------------------------------------------------------------ query states
def _streams(seed: int) -> tuple[np.random.Generator, np.random.Generator]:
    """(rollout-state generator, fresh-x0 generator) from one seed."""
    a, b = np.random.SeedSequence(seed).spawn(2)
    return np.random.default_rng(a), np.random.default_rng(b)


def _on_data_grid(x0: NDArray[np.float64], params: GameParams) -> NDArray[np.bool_]:
    """True where an initial state (M, 4) lies on the Nash data set's train or test grid (positions only)."""
    grid = np.concatenate([initial_states(s, params) for s in ("train", "test")])
    close = np.abs(x0[:, None, [0, 2]] - grid[None, :, [0, 2]]) <= _GRID_TOL
    return close.all(axis=-1).any(axis=-1)


def fresh_initial_states(rng: np.random.Generator, n: int, params: GameParams = DEFAULT_PARAMS) -> NDArray[np.float64]:
    """``n`` initial states (n, 4): d1, d2 ~ U[d0_low, d0_high], v = v0, none on the data set's grids."""
    out = np.empty((0, 4))
    while out.shape[0] < n:
        d = rng.uniform(params.d0_low, params.d0_high, size=(n - out.shape[0], 2))
        x0 = np.column_stack([d[:, 0], np.full(len(d), params.v0), d[:, 1], np.full(len(d), params.v0)])
        out = np.concatenate([out, x0[~_on_data_grid(x0, params)]])
    return out


def query_states(
    config: VisitedConfig, value_set: ValueSet | None = None, params: GameParams = DEFAULT_PARAMS
) -> QueryStates:
    """Roll out ``config.evaluation`` with ``value_set`` (default the shipped networks) and draw the query states."""
    from agents.policies import default_value_set
    from agents.rollout import run_scenarios

    vs = default_value_set() if value_set is None else value_set
    scenarios, labels = build_scenarios(config.evaluation)
    batch = run_scenarios(scenarios, vs, grid=config.evaluation.action_grid, epsilon=config.evaluation.epsilon)
    k_max = min(round(config.t_max / params.dt + 1e-9), params.n_steps - 1)
    ks = np.arange(1, k_max + 1)
    x = batch.states[:, ks]  # (S, K, 4)
    prev = batch.actions[:, ks - 1]  # (S, K, 2): the actions of step k − 1
    inside = (x[..., 0] <= params.zone_exit) & (x[..., 2] <= params.zone_exit)
    s_idx, k_idx = np.nonzero(inside)  # scenario-major order: the first occurrence names the source
    rows = np.column_stack([ks[k_idx], x[s_idx, k_idx], prev[s_idx, k_idx]])
    if rows.shape[0] == 0:
        raise ValueError(f"no rollout state at t in (0, {config.t_max}] s before a car left the zone")
    unique, first = np.unique(rows, axis=0, return_index=True)
    rng_states, rng_x0 = _streams(config.seed)
    pick = rng_states.choice(unique.shape[0], size=min(config.n_states, unique.shape[0]), replace=False)
    chosen = unique[pick]
    src = [labels[s_idx[first[j]]] for j in pick]
    source = np.array([f"{lb['theta']}/{lb['prior']}/{lb['empathy']}/{lb['d1']:g}/{lb['d2']:g}" for lb in src])
    return QueryStates(
        x=chosen[:, 1:5].copy(),
        k=chosen[:, 0].astype(np.int64),
        prev_u=chosen[:, 5:7].copy(),
        source=source,
        x0=fresh_initial_states(rng_x0, config.n_x0, params),
        n_candidates=int(unique.shape[0]),
    )


def _q_successors(x: NDArray, prev_u: NDArray, grid: NDArray, dt: float) -> tuple[NDArray, NDArray]:
    """Joint actions u (2, A, 2) and next states x⁺ (2, A, 4): car i plays grid[a], the other its previous action."""
    u = candidate_actions(prev_u, grid)
    return u, step(np.broadcast_to(x, (2, grid.size, 4)), u, dt)


# ------------------------------------------------------------------------------ solving
def _item_key(x: ArrayLike, steps: int, theta: str) -> str:
    """Content key of one solve: the exact state (float hex), remaining steps and θ pair."""
    text = json.dumps([theta, int(steps), [float(v).hex() for v in np.asarray(x, dtype=np.float64)]])
    return hashlib.sha256(text.encode()).hexdigest()[:24]


def _solve_item(task: tuple) -> tuple[str, dict[str, Any]]:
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
        plan.setdefault(_item_key(x, steps, theta), ([float(v) for v in x], int(steps), theta))

    for theta in config.theta_pairs:
        for j in range(q.x.shape[0]):
            add(q.x[j], params.n_steps - int(q.k[j]), theta)
        for x0 in q.x0:
            add(x0, params.n_steps, theta)
        for j in range(min(config.n_q, q.x.shape[0])):
            _, x_next = _q_successors(q.x[j], q.prev_u[j], grid, params.dt)
            for xn in x_next.reshape(-1, 4):
                add(xn, params.n_steps - int(q.k[j]) - 1, theta)
    return plan


def _read_cache(path: Path) -> dict[str, Any] | None:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):  # missing or (never, with atomic writes) damaged: solve again
        return None


def _write_json(path: Path, data: dict[str, Any]) -> None:
    atomic_write_json(path, data, sort_keys=True)


def _write_npz(path: Path, arrays: dict[str, NDArray]) -> None:
    """Atomic, byte-reproducible .npz (numpy stamps every member 1980-01-01), readable by ``np.load``."""
    atomic_savez(path, arrays)


def _value_set_record(vs: ValueSet) -> dict[str, Any]:
    models = getattr(vs, "models", {})
    return {
        "theta_pairs": list(vs.theta_pairs),
        "weights_sha256": {n: getattr(m, "metadata", {}).get("weights_sha256") for n, m in models.items()},
    }


def build_visited(
    out: str | os.PathLike = DEFAULT_OUT,
    config: VisitedConfig | None = None,
    workers: int = 2,
    params: GameParams = DEFAULT_PARAMS,
    settings: SolverSettings | None = None,
    value_set: ValueSet | None = None,
    progress: bool = True,
    solver: Callable[..., Any] | None = None,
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
    """
    from tqdm import tqdm

    from agents.policies import default_value_set

    wall = time.perf_counter()
    config = config or VisitedConfig()
    settings = settings or SolverSettings()
    out = Path(out)
    record = {"game_params": params.to_dict(), "solver": settings.to_dict()}
    stamp = out / "cache" / "settings.json"
    if stamp.is_file():
        theirs = _read_cache(stamp)
        if theirs != record:
            raise ValueError(
                f"visited-state cache in {out} was made with other game constants or solver settings; refusing to "
                "mix (pass another --out, or delete that directory to rebuild)"
            )
    else:
        _write_json(stamp, record)

    vs = default_value_set() if value_set is None else value_set
    t0 = time.perf_counter()
    q = query_states(config, vs, params)
    rollout_seconds = time.perf_counter() - t0

    plan = solve_plan(q, config, params)
    cache = {key: _read_cache(out / "cache" / f"{key}.json") for key in plan}
    todo = [
        (key, x, steps, theta, params.to_dict(), settings.to_dict(), solver)
        for key, (x, steps, theta) in plan.items()
        if cache[key] is None
    ]
    bar = tqdm(total=len(todo), desc="visited-state solves", unit="solve", disable=not progress, dynamic_ncols=True)

    def done(key: str, rec: dict[str, Any]) -> None:
        _write_json(out / "cache" / f"{key}.json", rec)
        cache[key] = rec
        bar.update(1)

    t0 = time.perf_counter()
    try:
        run_pool(_solve_item, todo, workers, done)
    finally:
        bar.close()
    solve_wall = time.perf_counter() - t0

    counts = _write_outputs(out, q, config, params, cache)
    solve_cpu = [cache[k]["cpu_seconds"] for k in plan if plan[k][1] > 0]
    manifest = {
        "format": FORMAT_NAME,
        "format_version": FORMAT_VERSION,
        "seed": int(config.seed),
        "config": config.to_dict(),
        "game_params": params.to_dict(),
        "solver": settings.to_dict(),
        "value_set": _value_set_record(vs),
        "counts": counts
        | {"n_candidates": q.n_candidates, "n_solves": len(plan), "n_certified_solves": _n_certified(cache, plan)},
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
    _write_json(out / "manifest.json", manifest)
    return manifest


def _n_certified(cache: dict[str, dict[str, Any]], plan: dict) -> int:
    return sum(bool(cache[k]["certified"]) for k in plan)


def _lookup(cache: dict[str, dict[str, Any]], x: NDArray, steps: int, theta: str) -> dict[str, Any]:
    return cache[_item_key(x, steps, theta)]


def _gather(cache: dict[str, dict[str, Any]], xs: NDArray, steps: NDArray, theta: str) -> tuple[NDArray, ...]:
    """Values (N, 2), co-states (N, 2, 4) and certificate flags (N,) of the solves at states xs (N, 4)."""
    recs = [_lookup(cache, x, int(s), theta) for x, s in zip(xs, steps, strict=True)]
    return (
        np.array([r["values"] for r in recs], dtype=np.float64).reshape(-1, 2),
        np.array([r["costate"] for r in recs], dtype=np.float64).reshape(-1, 2, 4),
        np.array([r["certified"] for r in recs], dtype=bool),
    )


def _write_outputs(
    out: Path, q: QueryStates, config: VisitedConfig, params: GameParams, cache: dict[str, dict[str, Any]]
) -> dict[str, Any]:
    """Assemble ``<theta>.npz`` per θ pair from the solve records; returns the counts."""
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
            u, x_next = _q_successors(q.x[j], q.prev_u[j], grid, params.dt)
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
        _write_npz(out / f"{theta}.npz", arrays)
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


# ------------------------------------------------------------------------------ accuracy
def _costates(value_set: ValueSet, theta: str, x: NDArray, t: NDArray) -> NDArray[np.float64]:
    """∇ₓV̂ of θ pair ``theta`` (N, 2, 4) by the value model's autograd API; NaN if the set has none."""
    try:
        model = value_set[theta]  # type: ignore[index]
        return np.asarray(model.costate(x, t), dtype=np.float64)
    except (TypeError, KeyError, AttributeError):
        return np.full((x.shape[0], 2, 4), np.nan)


def _pair_values(value_set: ValueSet, p: int, x: NDArray, t: NDArray) -> NDArray[np.float64]:
    """V̂ (N, 2) of the value set's θ pair number ``p`` at states x (N, 4), times t (N,) (one batched call)."""
    n_pairs = len(value_set.theta_pairs)
    x_all = np.ascontiguousarray(np.broadcast_to(x, (n_pairs, *x.shape)))
    t_all = np.ascontiguousarray(np.broadcast_to(t, (n_pairs, *t.shape)))
    return np.asarray(value_set.values(x_all, t_all), dtype=np.float64)[p]


def _rel(err: float, norm: float) -> float:
    return err / norm if norm > 0 else math.nan


def visited_accuracy(
    value_set: ValueSet,
    data_dir: str | os.PathLike | Sequence[str | os.PathLike] = DEFAULT_OUT,
    params: GameParams | None = None,
) -> dict[str, dict[str, float]]:
    """Errors of ``value_set`` on the visited-state test set in ``data_dir``, keyed by θ pair; with several
    directories, on their pooled states and triples (:func:`load_visited_sets`), and each set's Q agreement
    beside (``visited_q_agreement_by_set``, ``n_q_triples_by_set``, keyed by directory name, or by path when
    two names coincide).

    Per θ pair (only certified solves are ground truth):

    - ``visited_value_rel_mae``: mean|V̂ − V| / mean|V| at the rollout states, pooled over both cars;
    - ``visited_costate_rel_err``: mean‖∇ₓV̂ − λ‖ / mean‖λ‖ there (NaN without a co-state API);
    - ``visited_free_value_violations``: share of (rollout state, car) pairs with V̂ᵢ > V_free,i
      (:func:`intersection_env.game.free_value`; no equilibrium value exceeds it);
    - ``visited_q_agreement``: share of (state, car) pairs whose network argmax over the grid
      (:func:`agents.q_values.action_values`) equals the exact argmax, over pairs with every
      exact Q certified and exact best − second best > :data:`Q_GAP`;
    - ``visited_q_regret_mean`` / ``visited_q_regret_max``: exact Q lost by the network's choice,
      Q(exact argmax) − Q(network argmax), over the same pairs (0 where they agree);
    - ``x0_value_rel_mae``: value relative MAE at the fresh initial states (t = 0);
    - counts ``n_states``, ``n_x0``, ``n_q_triples``.
    """
    params = params or value_set.params
    names = tuple(value_set.theta_pairs)
    dirs = [data_dir] if isinstance(data_dir, (str, os.PathLike)) else list(data_dir)
    unique = len({Path(d).name for d in dirs}) == len(dirs)
    set_names = [Path(d).name if unique else str(d) for d in dirs]
    out: dict[str, dict[str, Any]] = {}
    for theta in THETA_PAIRS:
        if theta not in names or not all((Path(d) / f"{theta}.npz").is_file() for d in dirs):
            continue
        d = load_visited_sets(dirs, theta)
        p = names.index(theta)
        x, t, ok = d["x"], d["t"], d["certified"]
        v_hat = _pair_values(value_set, p, x, t)
        lam_hat = _costates(value_set, theta, x[ok], t[ok])
        lam = d["costate"][ok]
        x0, ok0 = d["x0"][d["x0_certified"]], d["x0_certified"]
        v0_hat = _pair_values(value_set, p, x0, np.zeros(len(x0))) if len(x0) else np.zeros((0, 2))

        rows = d["q_rows"]
        exact = d["q"]
        usable = d["q_certified"].all(axis=-1)  # (K, 2)
        srt = np.sort(exact, axis=-1)
        usable &= (srt[..., -1] - srt[..., -2]) > Q_GAP
        if rows.size:
            q_hat = action_values(value_set, x[rows], t[rows], d["prev_u"][rows], d["grid"], params)[:, p]
            chosen = np.argmax(q_hat, axis=-1)
            agree = chosen == np.argmax(exact, axis=-1)
            regret = exact.max(axis=-1) - np.take_along_axis(exact, chosen[..., None], axis=-1)[..., 0]
        else:
            agree = np.zeros((0, 2), dtype=bool)
            regret = np.zeros((0, 2))
        out[theta] = {
            "visited_value_rel_mae": _rel(
                float(np.abs(v_hat[ok] - d["value"][ok]).sum()), float(np.abs(d["value"][ok]).sum())
            ),
            "visited_costate_rel_err": _rel(
                float(np.linalg.norm(lam_hat - lam, axis=-1).sum()), float(np.linalg.norm(lam, axis=-1).sum())
            ),
            "visited_free_value_violations": float((v_hat > free_value(x, t, params)).mean()),
            "visited_q_agreement": float(agree[usable].mean()) if usable.any() else math.nan,
            "visited_q_regret_mean": float(regret[usable].mean()) if usable.any() else math.nan,
            "visited_q_regret_max": float(regret[usable].max()) if usable.any() else math.nan,
            "x0_value_rel_mae": _rel(
                float(np.abs(v0_hat - d["x0_value"][ok0]).sum()), float(np.abs(d["x0_value"][ok0]).sum())
            ),
            "n_states": int(ok.sum()),
            "n_x0": int(ok0.sum()),
            "n_q_triples": int(usable.sum()),
        }
        if len(dirs) > 1:
            in_set = [usable & (d["q_set"] == k)[:, None] for k in range(len(dirs))]
            out[theta]["visited_q_agreement_by_set"] = {
                name: float(agree[m].mean()) if m.any() else math.nan for name, m in zip(set_names, in_set, strict=True)
            }
            out[theta]["n_q_triples_by_set"] = {name: int(m.sum()) for name, m in zip(set_names, in_set, strict=True)}
    return out


# ----------------------------------------------------------------------------------- CLI
def _cmd_visited(args: argparse.Namespace) -> int:
    if args.workers < 1:
        raise CLIError(f"--workers must be >= 1 (got {args.workers})")
    for flag, value, low in (("--n-states", args.n_states, 1), ("--n-x0", args.n_x0, 0), ("--n-q", args.n_q, 0)):
        if value < low:
            raise CLIError(f"{flag} must be >= {low} (got {value})")
    if args.n_q > args.n_states:
        raise CLIError(f"--n-q must be <= --n-states = {args.n_states} (got {args.n_q})")
    if args.seed < 0:
        raise CLIError(f"--seed must be a non-negative integer (got {args.seed})")
    config = VisitedConfig(n_states=args.n_states, n_x0=args.n_x0, n_q=args.n_q, seed=args.seed)
    manifest = build_visited(args.out, config, workers=args.workers, progress=not args.no_progress)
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
    p.add_argument("--out", default=DEFAULT_OUT, help=f"output directory (default {DEFAULT_OUT})")
    p.add_argument("--n-states", dest="n_states", type=int, default=VisitedConfig.n_states, help="rollout states")
    p.add_argument("--n-x0", dest="n_x0", type=int, default=VisitedConfig.n_x0, help="fresh random x0 at t = 0")
    p.add_argument("--n-q", dest="n_q", type=int, default=VisitedConfig.n_q, help="rollout states with exact Q")
    p.add_argument("--workers", type=int, default=2, help="worker processes (default 2; 1 = in this process)")
    p.add_argument("--seed", type=int, default=DEFAULT_SEED, help=f"seed (default {DEFAULT_SEED}; training uses 0)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=_cmd_visited)
