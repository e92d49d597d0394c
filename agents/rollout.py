"""Batched rollout engine: many interaction scenarios (paper Alg. 1) stepped together.

Every scenario of a sweep advances in lock step. Per step there is one
:func:`agents.q_values.action_values` call for all scenarios (all θ pairs × candidate
actions × both cars), and the belief update, the estimates and the greedy choices are the
same batched functions the policy objects of :mod:`agents.policies` call, so an episode
here equals the env stepped with those policies (tests/test_rollout.py checks this).

Rewards use the true θ* and the game's core :func:`intersection_env.game.step` exactly as the
env: ``r_k = dt·f(x_k, u_k; θ*)`` for k = 0..K−1, plus ``c(x_K)`` on the last step ("sampled",
the rewards and values the decisions and the evaluation use), and alongside it the same episode
with "integrated" rewards (∫ f over each step; ``values_integrated``).

Other decision steps: ``params=GameParams(dt=ΔT)`` (any ΔT that divides T) lets the cars decide and
update their belief every ΔT, with Q = ΔT·f + V̂(x⁺, t + ΔT) (the networks are continuous-time
values). The sampled reward is then ΔT·f(x_k, u_k), the collision term sampled once per ΔT, so it is
not comparable across ΔT; the integrated reward is (steps longer than ``max_integration_step`` are
integrated in pieces), which is why the ΔT study (``python -m training study``) compares integrated values.

What the agents *see* is what the env's observations carry: by default the states and
previous actions that enter Q and the likelihoods are rounded to float32, as the env's
float32 observation rounds them, so a sweep here is the env stepped with the policy objects,
decision for decision (the physics and rewards use the exact float64 states, as the env
does). Pass ``observation_dtype=np.float64`` to let the agents see exact states.
Actions are applied as the exact grid values, as the env's discrete actions are; a
continuous-action env receives them as float32, which is the same number for every grid
value that float32 represents exactly (the default grid does).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray
from threadpoolctl import threadpool_limits

from agents.belief import (
    DEFAULT_EPSILON,
    action_log_likelihood,
    bayes_update,
    costate_log_likelihood,
    log_prior,
    nearest_grid_index,
    update_log_belief,
)
from agents.decision import DEFAULT_DECISION_RULE, CostateSet, check_decision_rule, costate_control, hamiltonian_grid
from agents.hypotheses import EMPATHY_MODES, PAPER_HYPOTHESES, HypothesisSet, hypothesis_set
from agents.policies import costate_table, default_costate_set, default_value_set, planning_estimate
from agents.protocols import ValueSet
from agents.q_values import DEFAULT_GRID, action_values, check_grid, greedy_action_index, pair_order, resolve_params
from intersection_env import game
from intersection_env.params import ACTION_TYPES, DEFAULT_PARAMS, GameParams
from intersection_env.rewards import car_distance, physical_collision

__all__ = ["RolloutBatch", "Scenario", "run_scenarios"]


def _pair(value: Any, accepted: tuple[str, ...], what: str, index: Any = None) -> tuple[str, str]:
    """A pair of names from ``accepted``; with ``index`` (name or value -> position), any spelling it takes."""
    error = ValueError(f"Scenario.{what} must be a pair (car 1, car 2) from {accepted} (got {value!r})")
    if isinstance(value, str) or len(value) != 2:
        raise error
    if index is None:
        if any(v not in accepted for v in value):
            raise error
        return (str(value[0]), str(value[1]))
    try:
        return (accepted[index(value[0])], accepted[index(value[1])])
    except ValueError:
        raise error from None


@dataclass
class Scenario:
    """One interaction: initial state, common prior, true β of both cars, empathy of both cars."""

    x0: tuple[float, float, float, float]
    """Initial joint state (d1, v1, d2, v2) [m, m/s]."""
    prior: str | NDArray[np.float64] = "na"
    """Common prior p0: ``"na"``, ``"a"``, another prior name of the hypothesis set or a valid (B, B) table."""
    theta: tuple[str, str] = ("na", "na")
    """True θ names (car 1, car 2), each ``"a"`` or ``"na"`` (a θ of the hypothesis set, by name or value)."""
    lam: tuple[str, str] = ("ln", "ln")
    """True λ names (car 1, car 2), each ``"n"`` or ``"ln"`` (a λ of the hypothesis set)."""
    empathy: tuple[str, str] = ("e", "e")
    """Estimation mode per car: ``"e"``, ``"ne"`` or ``"complete"``."""
    hypotheses: HypothesisSet = PAPER_HYPOTHESES
    """The types the belief ranges over (a :class:`agents.hypotheses.HypothesisSet` or its text); default the
    paper's."""
    log_p0: NDArray[np.float64] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        x0 = np.asarray(self.x0, dtype=np.float64)
        if x0.shape != (4,) or not np.all(np.isfinite(x0)):
            raise ValueError(f"Scenario.x0 must be 4 finite numbers (d1, v1, d2, v2) (got {self.x0!r})")
        self.x0 = tuple(float(v) for v in x0)
        hyp = self.hypotheses = hypothesis_set(self.hypotheses)
        self.theta = _pair(self.theta, hyp.theta_names, "theta", hyp.theta_index)
        self.lam = _pair(self.lam, hyp.lambda_names, "lam", hyp.lambda_index)
        self.empathy = _pair(self.empathy, EMPATHY_MODES, "empathy")
        self.log_p0 = log_prior(self.prior, hyp)  # validates the prior

    @property
    def prior_name(self) -> str:
        """The prior's name, or ``"custom"`` for a table."""
        return self.prior if isinstance(self.prior, str) else "custom"


@dataclass
class RolloutBatch:
    """Trajectories and outcomes of S scenarios of K steps each (axis 0 follows ``scenarios``)."""

    scenarios: list[Scenario]
    grid: NDArray[np.float64]
    """Action grid (A,) [m/s²]."""
    params: GameParams
    states: NDArray[np.float64]
    """(S, K+1, 4) joint states x_0..x_K."""
    actions: NDArray[np.float64]
    """(S, K, 2) accelerations u_0..u_{K-1} [m/s²]."""
    action_index: NDArray[np.intp]
    """(S, K, 2) grid indices of the actions (continuous actions: of the nearest grid action)."""
    beliefs: NDArray[np.float64]
    """(S, K+1, B, B) common belief p_0..p_K (p_k is the one used at step k)."""
    other_theta: NDArray[np.intp]
    """(S, K, 2) θ index (paper's set: 0 = a, 1 = na) car i attributed to the other car at step k."""
    planning: NDArray[np.intp]
    """(S, K, 2) index into ``hypotheses.theta_pairs`` (``THETA_PAIRS``) of the θ pair car i planned with."""
    rewards: NDArray[np.float64]
    """(S, K, 2) rewards under the true θ*, reward mode "sampled" (terminal reward included in the last step)."""
    values: NDArray[np.float64]
    """(S, 2) sum of each car's rewards (sampled)."""
    values_integrated: NDArray[np.float64]
    """(S, 2) each car's return of the same trajectory with "integrated" rewards (∫ f over each step)."""
    collision: NDArray[np.bool_]
    """(S,) physical collision at any of x_0..x_K."""
    min_distance: NDArray[np.float64]
    """(S,) closest approach of the car bodies over x_0..x_K [m]."""
    correct: NDArray[np.float64]
    """(S, 2) fraction of steps at which car i's estimate of the other's θ is the other's true θ."""
    decision_rule: str = "value"
    """How the cars acted (:mod:`agents.decision`)."""
    hypotheses: HypothesisSet = PAPER_HYPOTHESES
    """The types the beliefs ranged over."""

    @property
    def social_value(self) -> NDArray[np.float64]:
        """(S,) v1 + v2 (sampled)."""
        return self.values.sum(axis=-1)

    @property
    def social_value_integrated(self) -> NDArray[np.float64]:
        """(S,) v1 + v2 with integrated rewards."""
        return self.values_integrated.sum(axis=-1)


def _integrated_step_reward(
    x: NDArray[np.float64],
    u: NDArray[np.float64],
    theta: NDArray[np.float64],
    params: GameParams,
    last: bool,
    sub_params: GameParams,
    n_sub: int,
) -> NDArray[np.float64]:
    """(S, 2) ∫ f over one decision step of ``params.dt`` (plus c(x⁺) if ``last``), in ``n_sub`` pieces of
    ``sub_params.dt`` under the same held accelerations (one piece: the core's call itself)."""
    if n_sub == 1:
        return game.step_reward(x, u, theta, params, last, "integrated")
    total = np.zeros_like(x[:, :2])
    for j in range(n_sub):
        total += game.step_reward(x, u, theta, sub_params, last and j == n_sub - 1, "integrated")
        x = game.transition(x, u, sub_params)
    return total


# numpy's BLAS (OpenBLAS) splits some of the batched products differently on more threads, and their last bits then
# depend on the machine's cores: one thread makes a run the same everywhere (a knife-edge episode changed)
@threadpool_limits.wrap(limits=1, user_api="blas")
def run_scenarios(
    scenarios: list[Scenario],
    value_set: ValueSet | None = None,
    grid: ArrayLike = DEFAULT_GRID,
    epsilon: float = DEFAULT_EPSILON,
    params: GameParams | None = None,
    progress: bool = False,
    observation_dtype: type = np.float32,
    dedupe: bool = True,
    max_integration_step: float = DEFAULT_PARAMS.dt,
    decision_rule: str = DEFAULT_DECISION_RULE,
    costate_set: CostateSet | None = None,
    action_type: str = "continuous",
) -> RolloutBatch:
    """Run every scenario to T, all in lock step.

    Parameters
    ----------
    scenarios : list of Scenario
        The S interactions.
    value_set : ValueSet, optional
        Values for all θ pairs of the scenarios' hypothesis set (``"value"`` rule; the paper's four by default);
        default the shipped networks. When every scenario is
        complete-information for both cars, the scenarios' true θ pairs suffice (the belief is
        then not updated: ``beliefs`` stay p0); likewise for ``costate_set``.
    grid : array (A,)
        Action grid [m/s²] (both cars).
    epsilon : float
        Mixing weight ε of the belief update.
    params : GameParams, optional
        Game constants; default (and required to match) ``value_set.params``.
    progress : bool
        Show a tqdm bar over the K steps.
    observation_dtype : numpy float type
        Precision of the states and previous actions the agents decide on: float32 (default)
        matches the env's observations; float64 uses the exact states.
    dedupe : bool
        Evaluate Q once per distinct (state, previous actions) of a step and share it between the
        scenarios in that state (same result: Q is a function of (x, t, u†) alone).
    max_integration_step : float
        Longest piece [s] the "integrated" reward integrates in one go (default the env's 0.05 s). A
        decision step dt longer than it is split into m = ceil(dt / max_integration_step) equal sub-steps
        with the same held accelerations, each integrated by the core and summed (the integral is split,
        not approximated: the core's quadrature panels stay as short as at the env's step). At dt ≤ it
        (every default run) the step is one piece, exactly as before. The sampled rewards are never split.
    decision_rule : {"costate", "value"}
        How the cars act on the θ pair they plan with, as the policy objects' ``decision_rule``.
    costate_set : CostateSet, optional
        Co-states for all θ pairs of the hypothesis set (``"costate"`` rule); default the shipped co-state networks
        (the θ-conditioned one for a set beyond the paper's four pairs).
    action_type : {"continuous", "discrete"}
        Under ``"costate"``: play clip(λ̂[v]/2) itself (continuous; the likelihood is the truncated Gaussian) or the
        grid's Hamiltonian maximiser (discrete). The ``"value"`` rule plays grid actions either way.

    Returns
    -------
    RolloutBatch
    """
    scenarios = list(scenarios)
    if not scenarios or not all(isinstance(s, Scenario) for s in scenarios):
        raise ValueError("scenarios must be a non-empty list of Scenario")
    hyp = scenarios[0].hypotheses
    if any(s.hypotheses != hyp for s in scenarios):
        raise ValueError("all scenarios of one run must share one hypothesis set (their belief tables differ in shape)")
    lambdas = hyp.lambda_grid
    rule = check_decision_rule(decision_rule)
    if action_type not in ACTION_TYPES:
        raise ValueError(f"unknown action_type {action_type!r}; accepted: {', '.join(ACTION_TYPES)}")
    continuous = rule == "costate" and action_type == "continuous"
    if rule == "value":
        vs = default_value_set(hyp.theta_pairs) if value_set is None else value_set
        source: Any = vs
    else:
        cs = default_costate_set(hyp.theta_pairs) if costate_set is None else costate_set
        source = cs
    params = resolve_params(source, params)
    grid = check_grid(grid, params)
    # beliefs need Q under all θ pairs of the set; if no car estimates, the true pairs are enough (beliefs stay p0)
    complete_only = all(s.empathy == ("complete", "complete") for s in scenarios)
    truth = {int(hyp.pair_index(*(hyp.theta_index(th) for th in s.theta))) for s in scenarios}
    needed = [hyp.theta_pairs[k] for k in sorted(truth)]
    order = pair_order(source, needed if complete_only else None, hyp.theta_pairs)
    present = order >= 0
    update_beliefs = bool(present.all())
    seen = np.dtype(observation_dtype)
    if seen.kind != "f":
        raise ValueError(f"observation_dtype must be a float type such as np.float32 (got {observation_dtype!r})")

    def observed(a: NDArray[np.float64]) -> NDArray[np.float64]:
        return a.astype(seen).astype(np.float64)

    n, n_steps, dt = len(scenarios), params.n_steps, params.dt
    if not (isinstance(max_integration_step, (int, float)) and max_integration_step > 0):
        raise ValueError(f"max_integration_step must be a positive number of seconds (got {max_integration_step!r})")
    n_sub = max(1, math.ceil(dt / max_integration_step - 1e-9))
    sub_params = params if n_sub == 1 else replace(params, horizon=dt, dt=dt / n_sub)

    x = np.array([s.x0 for s in scenarios])
    log_p0 = np.stack([s.log_p0 for s in scenarios])
    own_beta = np.array([[hyp.beta_index(s.theta[i], s.lam[i]) for i in (0, 1)] for s in scenarios])
    true_theta = own_beta // hyp.n_lambda
    mode = np.array([[EMPATHY_MODES.index(e) for e in s.empathy] for s in scenarios])
    theta_star = hyp.theta_grid[true_theta]

    states = np.empty((n, n_steps + 1, 4))
    actions = np.empty((n, n_steps, 2))
    action_index = np.empty((n, n_steps, 2), dtype=np.intp)
    beliefs = np.empty((n, n_steps + 1, hyp.n_beta, hyp.n_beta))
    other_theta = np.empty((n, n_steps, 2), dtype=np.intp)
    planning = np.empty((n, n_steps, 2), dtype=np.intp)
    rewards = np.empty((n, n_steps, 2))
    rewards_integrated = np.empty((n, n_steps, 2))

    log_p = log_p0.copy()
    prev_u = np.zeros((n, 2))
    steps = range(n_steps)
    if progress:
        from tqdm import tqdm

        steps = tqdm(steps, desc=f"rollout ({n} scenarios)", unit="step")
    for k in steps:
        states[:, k] = x
        beliefs[:, k] = np.exp(log_p)
        for i in (0, 1):
            other_theta[:, k, i], planning[:, k, i] = planning_estimate(
                log_p, i, mode[:, i], own_beta[:, i], true_theta[:, 1 - i], hyp
            )
        seen_x, seen_u = observed(x), observed(prev_u)
        if rule == "costate":
            table = _costate_step(cs, seen_x, k * dt, dedupe, order, present, update_beliefs)  # (S, T², 2)
            own = np.stack([table[np.arange(n), planning[:, k, i], i] for i in (0, 1)], -1)  # (S, 2)
            if continuous:
                u = costate_control(own, params).astype(np.float32).astype(np.float64)  # as the env receives it
                idx = nearest_grid_index(u, grid)
            else:
                idx = np.argmax(hamiltonian_grid(own, grid, dt), axis=-1)
                u = grid[idx]
        else:
            if dedupe:
                # Q depends on (x, t, u†) only, and sweeps hold many scenarios in the same state (same x0 with
                # other priors / empathy, or trajectories that have not yet diverged): evaluate each once
                rows, inverse = np.unique(np.concatenate([seen_x, seen_u], axis=1), axis=0, return_inverse=True)
                q_rows = action_values(vs, rows[:, :4], np.full(len(rows), k * dt), rows[:, 4:], grid, params)
                q_raw = q_rows[inverse.reshape(-1)]
            else:
                q_raw = action_values(vs, seen_x, np.full(n, k * dt), seen_u, grid, params)
            table = _pair_order_table(q_raw, order, present, update_beliefs)  # (S, T², 2, A)
            idx = greedy_action_index(table, planning[:, k])
            u = grid[idx]
        action_index[:, k], actions[:, k] = idx, u
        last = k == n_steps - 1
        outcome = game.step(x, u, theta_star, params, last)
        rewards[:, k] = outcome.reward
        rewards_integrated[:, k] = _integrated_step_reward(x, u, theta_star, params, last, sub_params, n_sub)
        x = outcome.next_state
        if update_beliefs:
            if rule == "value":
                log_p = update_log_belief(log_p, log_p0, table, idx, epsilon, lambdas)
            else:
                if continuous:  # the agents see the applied actions as the env's float32 observations carry them
                    ll = costate_log_likelihood(table, observed(u), dt, params.u_min, params.u_max, lambdas)
                else:
                    ll = action_log_likelihood(hamiltonian_grid(table, grid, dt), idx, lambdas)
                log_p = bayes_update(log_p, log_p0, ll, epsilon)
        prev_u = u
    states[:, n_steps] = x
    beliefs[:, n_steps] = np.exp(log_p)

    correct = (other_theta == true_theta[:, None, ::-1]).mean(axis=1)
    return RolloutBatch(
        scenarios=scenarios,
        grid=grid,
        params=params,
        states=states,
        actions=actions,
        action_index=action_index,
        beliefs=beliefs,
        other_theta=other_theta,
        planning=planning,
        rewards=rewards,
        values=rewards.sum(axis=1),
        values_integrated=rewards_integrated.sum(axis=1),
        collision=physical_collision(states, params).any(axis=1),
        min_distance=car_distance(states, params).min(axis=1),
        correct=correct,
        decision_rule=rule,
        hypotheses=hyp,
    )


def _costate_step(
    cs: CostateSet,
    seen_x: NDArray[np.float64],
    t: float,
    dedupe: bool,
    order: NDArray[np.intp],
    present: NDArray[np.bool_],
    update_beliefs: bool,
) -> NDArray[np.float64]:
    """λ̂ᵢ[vᵢ] (S, T², 2) of every scenario's observed state at time t [s] (:func:`_pair_order_table`); each distinct
    state evaluated once with ``dedupe``."""
    if dedupe:
        rows, inverse = np.unique(seen_x, axis=0, return_inverse=True)
        raw = costate_table(cs, rows, t)[inverse.reshape(-1)]
    else:
        raw = costate_table(cs, seen_x, t)
    return _pair_order_table(raw, order, present, update_beliefs)


def _pair_order_table(
    raw: NDArray[np.float64], order: NDArray[np.intp], present: NDArray[np.bool_], complete: bool
) -> NDArray[np.float64]:
    """A table (S, P, ...) in the set's θ-pair order as (S, T², ...) in the hypothesis set's order; with only some
    pairs in the set (``complete`` false), the others NaN (no car plans with them, and they are never read)."""
    if complete:
        return raw[:, order]
    out = np.full((raw.shape[0], len(order), *raw.shape[2:]), np.nan)
    out[:, present] = raw[:, order[present]]
    return out
