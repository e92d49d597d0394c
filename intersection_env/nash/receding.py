"""The exact reference car: the open-loop Nash equilibrium re-solved from the current state at every step.

:func:`receding_nash_rollout` plays an episode with complete information in which, at every decision time
t_k = k·dt, both cars solve the certified open-loop equilibrium of the game that is left (from (x_k, t_k) over
[t_k, T], :meth:`~intersection_env.params.GameParams.remaining`) and apply its first control u*(t_k), clipped to
[u_min, u_max] and held over the step through the game's core (:func:`intersection_env.game.step`, the env's
transition and reward). It is the yardstick of every decision rule: what exact play pays on the env's step.

Choices (and why):

- **Warm start.** Each solve starts from the previous solution shifted by the steps since it was made (its
  mesh and its state and own co-states, ``solve_nash(warm_start=...)``); the named guesses are only tried when
  that does not converge to a certified equilibrium.
- **One branch.** Equilibria are not unique (who goes first). The first solve makes the game's selection; every
  later solve asks for the equilibrium with the same first car (``solve_nash(first=...)``) while both cars are
  still before the zone start R/2 − W/2, so the selection cannot flip mid-episode. Once a car has reached it the
  order is decided and the solves are free (the first-car rule would then call a tie for car 1).
- **Failures.** A step whose solve is not certified applies the last certified solution's control at t_k
  (``fallback``); if the very first solve is not certified its best candidate is played (and counts as a
  fallback, and is what later failures fall back on); with no candidate at all there is nothing to play and a
  RuntimeError says so.

:class:`RecedingNashPolicy` is the same rule as a PettingZoo policy object: one car, driven from the env's
7-float observation (own d, own v, other d, other v, t, own and other previous acceleration; car 2 sees itself
first). :meth:`RecedingNashPolicy.pair` makes both cars' policies share one :class:`RecedingPlanner`, so each
step is solved once.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .. import game
from ..dynamics import D1, D2, V1, V2
from ..environment import check_theta
from ..params import AGENTS, DEFAULT_PARAMS, GameParams
from .bvp import N_BVP, P1D, P1V, P2D, P2V
from .solver import NashResult, SolverSettings, solve_nash

__all__ = ["RecedingNashPolicy", "RecedingPlanner", "RecedingResult", "receding_nash_rollout"]

MIN_WARM_NODES = 16
"""Fewest mesh nodes of a shifted warm start (near T the shifted mesh is topped up with uniform nodes)."""
HOLDS = ("first", "mean")
"""Which control of a solve is held over the step: u*(t_k), or its mean over [t_k, t_k + dt]."""
MEAN_SUBSTEPS = 20
"""Trapezoid intervals of the step mean (as :func:`~intersection_env.nash.replay_return`)."""


@dataclass(frozen=True)
class RecedingResult:
    """One receding-horizon episode of K = params.n_steps steps (from :func:`receding_nash_rollout`)."""

    x0: NDArray[np.float64]
    """(4,) initial joint state (d1, v1, d2, v2) [m, m/s]."""
    theta: tuple[float, float]
    params: GameParams
    states: NDArray[np.float64]
    """(K+1, 4) joint states x_0..x_K."""
    actions: NDArray[np.float64]
    """(K, 2) applied accelerations u_0..u_{K−1} [m/s²] (clipped, held over each step)."""
    rewards: NDArray[np.float64]
    """(K, 2) the env's rewards (``game.step``, "sampled"; terminal reward in the last step)."""
    rewards_integrated: NDArray[np.float64]
    """(K, 2) the same steps paid with "integrated" rewards (∫ f over each step)."""
    certified: NDArray[np.bool_]
    """(K,) whether the solve at step k is a certified equilibrium."""
    fallback: NDArray[np.bool_]
    """(K,) whether step k applied the last certified solution's control instead of its own solve's."""
    seconds: NDArray[np.float64]
    """(K,) wall time of the solve at step k [s] (0 where a shared planner had it cached)."""
    guess: tuple[str, ...]
    """(K,) the guess each step's solution came from ("warm_start", a name of ``GUESSES``, "" if none)."""
    branch: int
    """1 or 2: the first car of the equilibrium solved from x0 (the branch kept)."""
    first: int
    """1 or 2: who reaches the zone start first along ``states`` (:func:`~intersection_env.game.first_to_zone`)."""
    equilibrium_values: NDArray[np.float64]
    """(2,) V_i(0) of the equilibrium solved from x0."""

    @property
    def returns(self) -> NDArray[np.float64]:
        """(2,) each car's env return (sampled rewards)."""
        return self.rewards.sum(axis=0)

    @property
    def returns_integrated(self) -> NDArray[np.float64]:
        """(2,) each car's return with integrated rewards."""
        return self.rewards_integrated.sum(axis=0)

    @property
    def social_value(self) -> float:
        """v1 + v2 (sampled)."""
        return float(self.returns.sum())

    @property
    def social_value_integrated(self) -> float:
        """v1 + v2 (integrated)."""
        return float(self.returns_integrated.sum())

    @property
    def n_fallbacks(self) -> int:
        """Steps that applied a previous solution's control."""
        return int(self.fallback.sum())

    @property
    def success(self) -> bool:
        """Every step's solve certified."""
        return bool(self.certified.all())


@dataclass(frozen=True)
class _Decision:
    u: NDArray[np.float64]
    certified: bool
    fallback: bool
    seconds: float
    guess: str


def _check_x0(x0: ArrayLike) -> NDArray[np.float64]:
    """x0 as a float array (4,), or a ValueError saying what is accepted."""
    try:
        x = np.asarray(x0, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"x0 must be 4 finite numbers (d1, v1, d2, v2) [m, m/s]; got {x0!r}") from None
    if x.shape != (4,) or not np.isfinite(x).all():
        raise ValueError(f"x0 must be 4 finite numbers (d1, v1, d2, v2) [m, m/s]; got {x0!r}")
    return x


def _shifted_guess(result: NashResult, shift: float, horizon: float) -> tuple[NDArray, NDArray]:
    """(mesh, BVP state (8, m)) of ``result`` from ``shift`` on, re-timed to start at 0 and end at ``horizon``."""
    mesh = result.t[result.t > shift + 1e-9] - shift
    mesh = np.concatenate([[0.0], mesh])
    mesh[-1] = horizon
    if mesh.size < MIN_WARM_NODES:
        mesh = np.union1d(mesh, np.linspace(0.0, horizon, MIN_WARM_NODES))
    mesh = mesh[np.concatenate([[True], np.diff(mesh) > 1e-9])]
    mesh[-1] = horizon
    dense = result.sol(np.minimum(mesh + shift, result.t[-1]))
    y = np.empty((N_BVP, mesh.size))
    y[0:4] = dense["x"].T
    y[P1D], y[P1V] = dense["costate"][:, 0, D1], dense["costate"][:, 0, V1]
    y[P2D], y[P2V] = dense["costate"][:, 1, D2], dense["costate"][:, 1, V2]
    return mesh, y


class RecedingPlanner:
    """The receding-horizon rule of one episode at a time: the decisions u(x_k, k) of both cars.

    Keeps the last certified solution (for the warm start and the fallback), the branch (first car) chosen at
    step 0, and a cache of this episode's decisions keyed on (k, x), so that two policies sharing a planner
    solve each step once. A call at k = 0 starts a new episode unless it is the second car's call of step 0.

    Parameters
    ----------
    theta : (θ1, θ2) or a θ-pair name
        Both cars' true aggressiveness (complete information).
    params : GameParams
        The game; its ``dt`` is the decision step [s].
    settings : SolverSettings, optional
        Settings of every solve.
    warm_start : bool
        Start each solve from the previous solution (else only from the named guesses).
    hold : {"first", "mean"}
        Hold the solve's first control u*(t_k) over the step, or its mean over [t_k, t_k + dt].
    """

    def __init__(
        self,
        theta: Any,
        params: GameParams = DEFAULT_PARAMS,
        settings: SolverSettings | None = None,
        warm_start: bool = True,
        hold: str = "first",
    ) -> None:
        self.theta = check_theta(theta, "theta")
        if not isinstance(params, GameParams):
            raise ValueError(f"params must be a GameParams; got {type(params).__name__}")
        if hold not in HOLDS:
            raise ValueError(f"hold must be one of {HOLDS}; got {hold!r}")
        self.params = params
        self.settings = SolverSettings() if settings is None else settings
        self.warm_start = bool(warm_start)
        self.hold = hold
        self.reset()

    def reset(self) -> None:
        """Forget the episode: no previous solution, no branch, empty cache."""
        self.last: NashResult | None = None
        self.last_k = 0
        self.branch = 0
        self.equilibrium_values = np.full(2, np.nan)
        self.step = 0
        """The latest step decided in this episode."""
        self._cache: dict[tuple[int, bytes], _Decision] = {}

    def decide(self, x: ArrayLike, k: int) -> _Decision:
        """The decision at step k (t = k·dt) from joint state x (4,): both cars' controls (2,) and its record."""
        x = _check_x0(x)
        if not (isinstance(k, (int, np.integer)) and 0 <= k < self.params.n_steps):
            raise ValueError(f"k must be a step index in [0, {self.params.n_steps}); got {k!r}")
        k = int(k)
        key = (k, x.tobytes())
        if k == 0 and (self.step > 0 or key not in self._cache):
            self.reset()  # a new episode
        if key in self._cache:
            return replace(self._cache[key], seconds=0.0)
        if k < self.step:
            raise ValueError(
                f"step {k} comes after step {self.step} of the same episode from another state; call reset() "
                "between episodes"
            )
        decision = self._solve(x, k)
        self._cache[key] = decision
        self.step = k
        return decision

    def _solve(self, x: NDArray[np.float64], k: int) -> _Decision:
        p = self.params
        lo = p.physical_zone[0]
        order_open = x[D1] < lo and x[D2] < lo
        first = self.branch if (self.branch and order_open) else None
        left = p.remaining(p.n_steps - k)
        warm = None
        if self.warm_start and self.last is not None:
            warm = _shifted_guess(self.last, (k - self.last_k) * p.dt, left.horizon)
        start = time.perf_counter()
        result = solve_nash(x, self.theta, left, self.settings, first=first, warm_start=warm)
        seconds = time.perf_counter() - start
        if result.certified or (self.last is None and result.sol is not None):
            if not self.branch:
                self.branch = int(result.first)
                self.equilibrium_values = result.values.copy()
            self.last, self.last_k = result, k
            u = self._control(result, 0.0)
            fallback = not result.certified
        elif self.last is not None:
            u = self._control(self.last, (k - self.last_k) * p.dt)
            fallback = True
        else:
            raise RuntimeError(f"no equilibrium to play from x = {x.tolist()} at t = {k * p.dt:g} s: {result.message}")
        u = np.clip(u, p.u_min, p.u_max)
        return _Decision(u, bool(result.certified), fallback, seconds, result.guess)

    def _control(self, result: NashResult, s: float) -> NDArray[np.float64]:
        """(2,) the control of ``result`` held over the step from its local time s [s] (``hold``)."""
        if self.hold == "first":
            return result.sol(np.array([s]))["control"][0]
        ts = np.minimum(s + np.linspace(0.0, self.params.dt, MEAN_SUBSTEPS + 1), result.t[-1])
        w = np.full(MEAN_SUBSTEPS + 1, 1.0 / MEAN_SUBSTEPS)
        w[[0, -1]] *= 0.5
        return w @ result.sol(ts)["control"]


def _integrated_reward(
    x: NDArray, u: NDArray, theta: NDArray, params: GameParams, last: bool, max_step: float
) -> NDArray[np.float64]:
    """(2,) ∫ f over one decision step (plus c(x⁺) if ``last``) by the game's core, in pieces of at most
    ``max_step`` [s] under the same held accelerations (the rollout engine's rule)."""
    n_sub = max(1, math.ceil(params.dt / max_step - 1e-9))
    if n_sub == 1:
        return game.step_reward(x, u, theta, params, last, "integrated")
    sub = replace(params, horizon=params.dt, dt=params.dt / n_sub)
    total = np.zeros(2)
    for j in range(n_sub):
        total += game.step_reward(x, u, theta, sub, last and j == n_sub - 1, "integrated")
        x = game.transition(x, u, sub)
    return total


def receding_nash_rollout(
    x0: ArrayLike,
    theta: Any,
    params: GameParams = DEFAULT_PARAMS,
    settings: SolverSettings | None = None,
    warm_start: bool = True,
    hold: str = "first",
    progress: bool = False,
    max_integration_step: float = DEFAULT_PARAMS.dt,
) -> RecedingResult:
    """One episode of receding-horizon open-loop Nash play from x0 at t = 0 (module docstring).

    Parameters
    ----------
    x0 : array (4,)
        Initial joint state (d1, v1, d2, v2) [m, m/s], finite.
    theta : (θ1, θ2) or a θ-pair name
        Two finite positive numbers, or a named pair such as ``"a_na"`` / ``("a", "na")``.
    params : GameParams
        The game; the cars re-solve every ``params.dt`` [s] (any dt that divides T).
    settings : SolverSettings, optional
        Settings of every solve (default ``SolverSettings()``, the data set's).
    warm_start : bool
        Start each solve from the previous solution shifted (False: the named guesses only, a cold start).
    hold : {"first", "mean"}
        What is held over each step: the solve's first control u*(t_k) (default), or its mean over
        [t_k, t_k + dt] (a second-order hold of the plan; the first control's left-point error decays only
        like dt, and cm-scale position errors move the collision term, whose edges are 0.1 m wide).
    progress : bool
        Show a tqdm bar over the steps.
    max_integration_step : float
        Longest piece [s] the integrated reward integrates in one go (a longer step is split, as in the
        rollout engine).

    Returns
    -------
    RecedingResult
        A step whose solve fails applies the last certified solution's control (``fallback``).
    """
    x = _check_x0(x0)
    if not (isinstance(max_integration_step, (int, float)) and max_integration_step > 0):
        raise ValueError(f"max_integration_step must be a positive number of seconds; got {max_integration_step!r}")
    planner = RecedingPlanner(theta, params, settings, warm_start, hold)
    th = np.asarray(planner.theta, dtype=np.float64)
    n = params.n_steps
    states, actions = np.empty((n + 1, 4)), np.empty((n, 2))
    rewards, rewards_int = np.empty((n, 2)), np.empty((n, 2))
    certified, fallback, seconds = np.zeros(n, bool), np.zeros(n, bool), np.zeros(n)
    guesses: list[str] = []
    steps: Any = range(n)
    if progress:
        from tqdm.auto import tqdm

        steps = tqdm(steps, desc="receding Nash", unit="solve")
    states[0] = x
    for k in steps:
        d = planner.decide(x, k)
        last = k == n - 1
        outcome = game.step(x, d.u, th, params, last)
        rewards[k] = outcome.reward
        rewards_int[k] = _integrated_reward(x, d.u, th, params, last, max_integration_step)
        actions[k], certified[k], fallback[k], seconds[k] = d.u, d.certified, d.fallback, d.seconds
        guesses.append(d.guess)
        x = np.asarray(outcome.next_state, dtype=np.float64)
        states[k + 1] = x
    times = np.arange(n + 1) * params.dt
    return RecedingResult(
        x0=states[0].copy(),
        theta=planner.theta,
        params=params,
        states=states,
        actions=actions,
        rewards=rewards,
        rewards_integrated=rewards_int,
        certified=certified,
        fallback=fallback,
        seconds=seconds,
        guess=tuple(guesses),
        branch=planner.branch,
        first=int(game.first_to_zone(times, states, params)),
        equilibrium_values=planner.equilibrium_values.copy(),
    )


class RecedingNashPolicy:
    """Drives one car by the receding-horizon Nash rule from the env's observation (module docstring).

    Parameters
    ----------
    agent : {"car_1", "car_2"}
    theta : (θ1, θ2) or a θ-pair name
        Both cars' true aggressiveness, car 1 first (complete information).
    params : GameParams
        Must be the env's (its dt is the decision step).
    settings : SolverSettings, optional
    planner : RecedingPlanner, optional
        Shared with the other car's policy to solve each step once (:meth:`pair`); default a planner of its own.

    :meth:`act` returns ``np.array([u], float32)``, the env's continuous action. The step is read from the
    observation's t (k = round(t / dt)); t = 0 starts a new episode. One episode at a time per planner.
    """

    def __init__(
        self,
        agent: str,
        theta: Any,
        params: GameParams = DEFAULT_PARAMS,
        settings: SolverSettings | None = None,
        planner: RecedingPlanner | None = None,
    ) -> None:
        if agent not in AGENTS:
            raise ValueError(f"unknown agent {agent!r}; accepted: {', '.join(AGENTS)}")
        self.agent = agent
        self.index = AGENTS.index(agent)
        self.planner = RecedingPlanner(theta, params, settings) if planner is None else planner
        if planner is not None and planner.theta != check_theta(theta, "theta"):
            raise ValueError(f"the shared planner plays θ {planner.theta}, not {theta!r}")
        self.params = self.planner.params

    @classmethod
    def pair(
        cls, theta: Any, params: GameParams = DEFAULT_PARAMS, settings: SolverSettings | None = None
    ) -> tuple[RecedingNashPolicy, RecedingNashPolicy]:
        """Policies of car 1 and car 2 sharing one planner."""
        planner = RecedingPlanner(theta, params, settings)
        return cls(AGENTS[0], theta, params, settings, planner), cls(AGENTS[1], theta, params, settings, planner)

    def reset(self) -> None:
        """Start a new episode (also done by an observation at t = 0)."""
        self.planner.reset()

    def act(self, observation: ArrayLike) -> NDArray[np.float32]:
        """This car's acceleration for the observation (7,), as ``np.array([u], float32)`` [m/s²]."""
        obs = np.asarray(observation, dtype=np.float64).reshape(-1)
        if obs.shape != (7,) or not np.isfinite(obs).all():
            raise ValueError(
                f"{self.agent}: observation must be 7 finite floats (own d, v, other d, v, t, own and other "
                f"previous acceleration); got {np.asarray(observation).tolist()!r}"
            )
        p = self.params
        k = round(obs[4] / p.dt)
        if abs(obs[4] - k * p.dt) > 1e-4 * p.dt or not 0 <= k < p.n_steps:
            raise ValueError(
                f"{self.agent}: observation time {obs[4]:.9g} s is not a decision time k·dt < T = {p.horizon:g} s "
                f"(dt = {p.dt:g} s); build the policy with the env's params"
            )
        own, other = obs[0:2], obs[2:4]
        x = np.concatenate([own, other] if self.index == 0 else [other, own])
        u = self.planner.decide(x, k).u[self.index]
        return np.array([u], dtype=np.float32)

    def __repr__(self) -> str:
        return f"{type(self).__name__}(agent={self.agent!r}, theta={self.planner.theta})"
