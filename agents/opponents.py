"""The game-theoretic opponents of single-agent training: ready-made :class:`SingleCarEnv` instances.

:class:`intersection_env.single_agent.SingleCarEnv` accepts any opponent; this module builds the
opponents of :mod:`agents.policies` consistently with the env, so that the opponent's own θ is the
true θ the env rewards it with, its action grid is the env's, and a complete-information opponent
knows the learner's true θ::

    from agents.opponents import make_single_car_env
    env = make_single_car_env("empathetic", learner="car_1", learner_theta="a", opponent_theta="na")
    obs, info = env.reset(seed=0)
"""

from __future__ import annotations

from typing import Any

from numpy.typing import ArrayLike

from intersection_env import theta_draw
from intersection_env.params import AGENTS, GameParams, parse_theta_pair
from intersection_env.single_agent import SingleCarEnv
from intersection_env.theta_draw import ThetaDistribution

from .decision import DEFAULT_DECISION_RULE, CostateSet
from .hypotheses import HypothesisSet, hypothesis_set
from .policies import CompleteInformationPolicy, EmpatheticPolicy, GamePolicy, NonEmpatheticPolicy, theta_name
from .protocols import ValueSet
from .q_values import DEFAULT_GRID

__all__ = ["OPPONENT_KINDS", "make_opponent", "make_single_car_env"]

OPPONENT_KINDS: dict[str, type[GamePolicy]] = {
    "empathetic": EmpatheticPolicy,
    "non_empathetic": NonEmpatheticPolicy,
    "complete_information": CompleteInformationPolicy,
}
"""Names accepted by :func:`make_opponent` and the policy class each builds (their
:data:`agents.hypotheses.EMPATHY_MODES` codes ``"e"``, ``"ne"``, ``"complete"`` are accepted too)."""

_KIND_BY_MODE: dict[str, str] = {cls.mode: name for name, cls in OPPONENT_KINDS.items()}


def _kind(kind: str) -> str:
    """The :data:`OPPONENT_KINDS` name of a kind name or empathy-mode code."""
    if kind in OPPONENT_KINDS:
        return kind
    if kind in _KIND_BY_MODE:
        return _KIND_BY_MODE[kind]
    raise ValueError(
        f"unknown opponent kind {kind!r}; accepted: {', '.join(OPPONENT_KINDS)} "
        f"or the empathy modes {', '.join(_KIND_BY_MODE)}"
    )


def make_opponent(
    kind: str,
    agent: str,
    theta: str | float,
    other_theta: str | float,
    *,
    lam: str = "ln",
    prior: str | ArrayLike = "na",
    value_set: ValueSet | None = None,
    action_type: str = "continuous",
    action_grid: ArrayLike = DEFAULT_GRID,
    params: GameParams | None = None,
    decision_rule: str = DEFAULT_DECISION_RULE,
    costate_set: CostateSet | None = None,
    hypotheses: HypothesisSet | str | None = None,
) -> GamePolicy:
    """A game-theoretic policy for car ``agent``.

    Parameters
    ----------
    kind : {"empathetic", "non_empathetic", "complete_information"} or {"e", "ne", "complete"}
        Which policy of :mod:`agents.policies`, by name or empathy-mode code.
    agent : {"car_1", "car_2"}
        The car it drives.
    theta, other_theta : {"a", "na"} or {1, 5}
        Its own true aggressiveness and the other car's, by name or θ value; only the
        complete-information policy is told ``other_theta``, the others estimate it.
    lam, prior, value_set, action_type, action_grid, params, decision_rule, costate_set, hypotheses
        As :class:`agents.policies.GamePolicy` (the default rule: the co-state networks' clip(λ̂[v]/2)).
    """
    kind = _kind(kind)
    hyp = hypothesis_set(hypotheses)
    other_theta = theta_name(other_theta, "other_theta", hyp)
    kwargs: dict[str, Any] = dict(
        lam=lam,
        prior=prior,
        value_set=value_set,
        action_type=action_type,
        action_grid=action_grid,
        params=params,
        decision_rule=decision_rule,
        costate_set=costate_set,
        hypotheses=hyp,
    )
    if kind == "complete_information":
        return CompleteInformationPolicy(agent, theta, other_theta=other_theta, **kwargs)
    return OPPONENT_KINDS[kind](agent, theta, **kwargs)


def make_single_car_env(
    opponent: str | Any = "empathetic",
    *,
    learner: str = "car_1",
    learner_theta: str | float | None = None,
    opponent_theta: str | float | None = None,
    opponent_lam: str = "ln",
    prior: str | ArrayLike = "na",
    value_set: ValueSet | None = None,
    action_type: str = "continuous",
    action_grid: ArrayLike | None = None,
    params: GameParams | None = None,
    render_mode: str | None = None,
    decision_rule: str = DEFAULT_DECISION_RULE,
    costate_set: CostateSet | None = None,
    theta_distribution: ThetaDistribution | str | None = None,
    hypotheses: HypothesisSet | str | None = None,
) -> SingleCarEnv:
    """A :class:`SingleCarEnv` in which ``learner`` is trained against a game-theoretic opponent.

    Parameters
    ----------
    opponent : {"empathetic", "non_empathetic", "complete_information", "e", "ne", "complete"} or policy or callable
        A kind name or empathy-mode code builds the policy with :func:`make_opponent`; anything else is passed to
        :class:`SingleCarEnv` unchanged (an object with ``act(obs)`` or a callable).
    learner : {"car_1", "car_2"}
        The learned car.
    learner_theta, opponent_theta : {"a", "na"} or {1, 5}, optional
        True aggressiveness of the two cars, by name or θ value: the env rewards both with these
        (θ = 1 for "a", 5 for "na"), and a built opponent plans with its own. Default "na" (with a
        ``theta_distribution``: its first pair, until the first reset draws).
    opponent_lam, prior, value_set
        The built opponent's true rationality, common prior p0 and value networks
        (default the shipped ones).
    action_type : {"continuous", "discrete"}
        Action type of both the env and the built opponent.
    action_grid : sequence of float, optional
        The opponent's candidate accelerations [m/s²] (default (−5, 0, 3, 7, 10)); with
        ``action_type="discrete"`` also the env's grid, so the two agree.
    params : GameParams, optional
        Game constants of the env (default the paper's); a built opponent's value set must match.
    render_mode : {None, "rgb_array", "human"}
        Passed to the env.
    decision_rule, costate_set
        The built opponent's decision rule and co-state networks (:class:`agents.policies.GamePolicy`).
    theta_distribution : ThetaDistribution, name or sequence of θ pairs, optional
        Draw both cars' true θ per episode (:class:`SingleCarEnv`); a built opponent is re-typed at every reset and
        believes over ``hypotheses``, default the distribution's types × {n, ln} (so a finite distribution is
        needed; "lattice": the θ-conditioned co-state network). ``learner_theta`` / ``opponent_theta`` are then the
        types until the first reset.
    hypotheses : HypothesisSet or str, optional
        The built opponent's type set (default the paper's, or the distribution's types).
    """
    dist = theta_draw.theta_distribution(theta_distribution)
    if dist is not None and hypotheses is None:
        if dist.pairs is not None:  # the types it draws (the built opponent's hypotheses)
            hypotheses = HypothesisSet(dist.types)
        elif isinstance(opponent, str):
            raise ValueError(
                "a game-theoretic opponent needs a finite theta_distribution (its types are the opponent's "
                "hypotheses), such as 'lattice'; or pass hypotheses= holding every type it draws"
            )
    hyp = hypothesis_set(hypotheses)
    first = ("na", "na") if dist is None or dist.pairs is None else tuple(float(v) for v in dist.values[0])
    if learner_theta is None:
        learner_theta = first[0] if learner == "car_1" else first[1]
    if opponent_theta is None:
        opponent_theta = first[1] if learner == "car_1" else first[0]
    learner_theta = theta_name(learner_theta, "learner_theta", hyp)
    opponent_theta = theta_name(opponent_theta, "opponent_theta", hyp)
    if learner not in AGENTS:
        raise ValueError(f"unknown learner {learner!r}; accepted: {', '.join(AGENTS)}")
    other = AGENTS[1 - AGENTS.index(learner)]
    by_car = {learner: hyp.thetas[hyp.theta_index(learner_theta)], other: hyp.thetas[hyp.theta_index(opponent_theta)]}
    _, theta = parse_theta_pair((by_car[AGENTS[0]], by_car[AGENTS[1]]))  # (θ1, θ2) in car order
    grid = DEFAULT_GRID if action_grid is None else action_grid
    if isinstance(opponent, str):
        opponent = make_opponent(
            opponent,
            other,
            opponent_theta,
            learner_theta,
            lam=opponent_lam,
            prior=prior,
            value_set=value_set,
            action_type=action_type,
            action_grid=grid,
            params=params,
            decision_rule=decision_rule,
            costate_set=costate_set,
            hypotheses=hyp,
        )
    env_kwargs: dict[str, Any] = dict(
        theta=theta,
        action_type=action_type,
        render_mode=render_mode,
    )
    if action_type == "discrete":
        env_kwargs["action_grid"] = tuple(float(u) for u in grid)
    if isinstance(opponent, GamePolicy):
        params = opponent.params  # the game the opponent's values were computed for
    if params is not None:
        env_kwargs["params"] = params
    return SingleCarEnv(opponent, learner=learner, theta_distribution=dist, **env_kwargs)
