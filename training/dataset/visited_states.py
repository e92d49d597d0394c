"""The query states of the visited-state test set: where the agents' own play takes them.

- **Rollout states.** The evaluation's interaction space (x0 on {15, …, 20}² at v = 18, priors
  "na" and "a", every true θ* pair, every empathy pair and complete information) is rolled out
  with the batched engine (:func:`agents.rollout.run_scenarios`) and the shipped networks. States
  at t = k·dt in (0, ``t_max``] at which neither car's front is past the zone exit are
  deduplicated (with the previous actions, which enter Q) and ``n_states`` of them are drawn
  without replacement.
- **Fresh initial states.** ``n_x0`` states at t = 0 with d1, d2 ~ U[d0_low, d0_high] and
  v = v0, none on the Nash data set's train or test mesh.

Randomness: ``np.random.SeedSequence(seed).spawn(2)`` gives one generator for drawing the
rollout states and one for the fresh x0. The default seed :data:`DEFAULT_SEED` = 1212 differs
from every seed of the training pipeline (the Nash data set is a deterministic grid; the value
networks' train/validation split and minibatches use ``TrainConfig.seed`` = 0).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from agents.protocols import ValueSet
from agents.q_values import candidate_actions
from intersection_env.dynamics import step
from intersection_env.params import DEFAULT_ACTION_GRID, DEFAULT_PARAMS, THETA_PAIRS, GameParams, theta_pair
from training.cli import option, positive_float, positive_int
from training.dataset.starts import initial_states
from training.evaluation.config import EvalConfig, build_scenarios

__all__ = [
    "DEFAULT_SEED",
    "GRID_TOL",
    "QueryStates",
    "VisitedConfig",
    "fresh_initial_states",
    "on_data_grid",
    "q_successors",
    "query_states",
]

DEFAULT_SEED = 1212
"""Seed of the visited-state test set; the training pipeline uses seed 0 and deterministic grids."""
GRID_TOL = 1e-6
"""[m] A fresh x0 this close (in both positions) to a point of the data set's meshes is redrawn."""


@dataclass(frozen=True)
class VisitedConfig:
    """What the visited-state test set is made of."""

    n_states: int = option(
        120, "rollout states drawn (fewer if the rollouts have fewer distinct ones)", type=positive_int
    )
    n_x0: int = option(40, "fresh random initial states at t = 0")
    n_q: int = option(16, "rollout states (the first of the drawn ones) with exact one-step Q for every grid action")
    seed: int = option(
        DEFAULT_SEED, "root of the two random streams (rollout states, fresh x0); the training pipeline uses 0"
    )
    t_max: float = option(1.5, "latest query time [s]: states are taken at t = k·dt in (0, t_max]", type=positive_float)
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
            raise ValueError(f"VisitedConfig.n_q must be <= VisitedConfig.n_states = {self.n_states} (got {self.n_q})")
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


def _streams(seed: int) -> tuple[np.random.Generator, np.random.Generator]:
    """(rollout-state generator, fresh-x0 generator) from one seed."""
    a, b = np.random.SeedSequence(seed).spawn(2)
    return np.random.default_rng(a), np.random.default_rng(b)


def on_data_grid(x0: NDArray[np.float64], params: GameParams) -> NDArray[np.bool_]:
    """True where an initial state (M, 4) lies on the Nash data set's train or test grid (positions only)."""
    grid = np.concatenate([initial_states(s, params) for s in ("train", "test")])
    close = np.abs(x0[:, None, [0, 2]] - grid[None, :, [0, 2]]) <= GRID_TOL
    return close.all(axis=-1).any(axis=-1)


def fresh_initial_states(rng: np.random.Generator, n: int, params: GameParams = DEFAULT_PARAMS) -> NDArray[np.float64]:
    """``n`` initial states (n, 4): d1, d2 ~ U[d0_low, d0_high], v = v0, none on the data set's grids."""
    out = np.empty((0, 4))
    while out.shape[0] < n:
        d = rng.uniform(params.d0_low, params.d0_high, size=(n - out.shape[0], 2))
        x0 = np.column_stack([d[:, 0], np.full(len(d), params.v0), d[:, 1], np.full(len(d), params.v0)])
        out = np.concatenate([out, x0[~on_data_grid(x0, params)]])
    return out


def query_states(
    config: VisitedConfig, value_set: ValueSet | None = None, params: GameParams = DEFAULT_PARAMS
) -> QueryStates:
    """Roll out ``config.evaluation`` with ``value_set`` (default the shipped networks) and draw the query states."""
    from agents.policies import default_value_set
    from agents.rollout import run_scenarios

    vs = default_value_set() if value_set is None else value_set
    scenarios, labels = build_scenarios(config.evaluation)
    batch = run_scenarios(
        scenarios, vs, grid=config.evaluation.action_grid, epsilon=config.evaluation.epsilon, decision_rule="value"
    )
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


def q_successors(x: NDArray, prev_u: NDArray, grid: NDArray, dt: float) -> tuple[NDArray, NDArray]:
    """Joint actions u (2, A, 2) [m/s²] and next states x⁺ (2, A, 4) from state x (4,) after previous actions
    prev_u (2,) over action grid (A,), step dt [s]: in row i car i plays grid[a], the other its previous action."""
    u = candidate_actions(prev_u, grid)
    return u, step(np.broadcast_to(x, (2, grid.size, 4)), u, dt)
