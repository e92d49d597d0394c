"""Empathetic, non-empathetic and complete-information driving policies (paper Alg. 1).

Each policy object drives one car from the environment's 7-float observation alone:

=====  ===========================================================
index  entry
=====  ===========================================================
0, 1   own position d [m], own speed v [m/s]
2, 3   other car's position d [m], speed v [m/s]
4      time t [s]
5      own previous applied acceleration [m/s²] (0 at t = 0)
6      other car's previous applied acceleration [m/s²] (0 at t = 0)
=====  ===========================================================

Per call of :meth:`GamePolicy.act` at step k (t = k·dt):

1. if k > 0, update the common belief with the actions just taken, u_{k-1}, read from the
   observation, using the Q table the policy computed at x_{k-1} (ε-mixing, then Bayes
   with both cars' Boltzmann likelihoods; :func:`agents.belief.update_log_belief`);
2. estimate the other car's θ (empathetic: joint argmax; non-empathetic: argmax of the
   row/column of the car's own true β; complete information: the other's true θ);
3. compute Q at x_k with u† = u_{k-1} for all θ pairs and both cars (one value call) and
   play the argmax of the own car's Q under (own true θ, estimated θ of the other); ties go
   to the first grid action.

Every policy keeps its own copy of the common belief; two policies that see the same
observations hold the same table. Observed actions that are not on the grid are mapped to
the nearest grid action for the likelihood (and a policy warns, once per episode, when the env
applied an action other than the one it chose: e.g. a discrete env with another action grid).

Time is the policy's own step count: step k is the k-th call since the episode began, and the
values are evaluated at t = k·dt exactly, whatever the float32 observation's t rounds to. The
observation's t is only checked against k·dt, with a tolerance for float32 rounding: a new
episode is detected when t returns to 0 (calling :meth:`GamePolicy.reset` does the same
explicitly); a call whose t is another step than the one after the previous call raises,
because the kept Q table would not match (the message names the policy's dt and the step the
observations advanced by, so an env built with another dt is told apart).

A policy object is one car in one episode at a time: a call of :meth:`GamePolicy.act` while
another thread is inside it raises a RuntimeError (it never waits, so two threads can not
interleave two episodes into one belief); give each thread its own policy,
:meth:`GamePolicy.clone`.
"""

from __future__ import annotations

import importlib
import threading
import warnings
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from intersection_env.params import ACTION_TYPES, AGENTS, THETA_PAIRS, GameParams

from .belief import (
    DEFAULT_EPSILON,
    Belief,
    action_log_likelihood,
    bayes_update,
    costate_log_likelihood,
    joint_argmax,
    nearest_grid_index,
    nonempathetic_estimate,
)
from .decision import DEFAULT_DECISION_RULE, CostateSet, check_decision_rule, costate_control, hamiltonian_grid
from .hypotheses import EMPATHY_MODES, PAPER_HYPOTHESES, HypothesisSet, hypothesis_set
from .protocols import ValueSet
from .q_values import DEFAULT_GRID, action_values, check_grid, pair_order, resolve_params

__all__ = [
    "CompleteInformationPolicy",
    "EmpatheticPolicy",
    "GamePolicy",
    "NonEmpatheticPolicy",
    "StepRecord",
    "default_costate_set",
    "default_value_set",
    "planning_estimate",
]

_F32_REL = 2.0**-21
"""Relative tolerance of an observation's t against k·dt: 8 float32 ulps (float32 rounds t by ≤ 2^-24·t)."""

_SHIPPED_SETS: dict[tuple[str, tuple[str, ...] | None], Any] = {}
"""The shipped network sets loaded so far, by (rule, θ pairs of a conditioned set or None)."""
_SHIPPED_LOADERS = {
    "value": (".value_net", "load_value_models", "load_conditioned_value_model", "value models", "value_set"),
    "costate": (
        ".costate_net",
        "load_costate_models",
        "load_conditioned_costate_model",
        "co-state networks",
        "costate_set",
    ),
}


def _shipped_set(rule: str, theta_pairs: tuple[str, ...] | None) -> Any:
    """The shipped networks of ``rule``, loaded once on first use: the per-pair networks of the paper's four pairs
    when ``theta_pairs`` is among them (default), else the θ-conditioned network as a set of ``theta_pairs``."""
    key = None if theta_pairs is None or set(theta_pairs) <= set(THETA_PAIRS) else tuple(theta_pairs)
    if (rule, key) not in _SHIPPED_SETS:
        module, per_pair, conditioned, what, arg = _SHIPPED_LOADERS[rule]
        try:  # lazy: torch and the weights only when needed
            loaders = importlib.import_module(module, __package__)
        except ImportError as err:
            raise ValueError(f"no {arg} given and the shipped {what} are not available ({err}); pass {arg}=") from err
        found = getattr(loaders, per_pair)() if key is None else getattr(loaders, conditioned)(theta_pairs=key)
        _SHIPPED_SETS[rule, key] = found
    return _SHIPPED_SETS[rule, key]


def default_value_set(theta_pairs: tuple[str, ...] | None = None) -> ValueSet:
    """The shipped value networks (``agents.value_net.load_value_models()``; beyond the paper's pairs the θ-conditioned
    ``load_conditioned_value_model(theta_pairs=...)``), loaded once on first use."""
    return _shipped_set("value", theta_pairs)


def default_costate_set(theta_pairs: tuple[str, ...] | None = None) -> CostateSet:
    """The shipped co-state networks (``agents.costate_net.load_costate_models()``; beyond the paper's pairs the
    θ-conditioned ``load_conditioned_costate_model(theta_pairs=...)``), loaded once on first use."""
    return _shipped_set("costate", theta_pairs)


def costate_table(costate_set: CostateSet, x: NDArray[np.float64], t: float | NDArray[np.float64]) -> NDArray:
    """λ̂ᵢ[vᵢ] of both cars under every θ pair of ``costate_set`` at states x (N, 4) [m, m/s] and times t [s]:
    (N, P, 2), θ pairs in the set's order (one call)."""
    n, p = x.shape[0], len(costate_set.theta_pairs)
    # one state twice: BLAS multiplies a single row with another kernel, whose last bits differ (not for a set whose
    # pairs share one matmul)
    m = n if getattr(costate_set, "pools_pairs", False) else max(n, 2)
    xs, ts = np.empty((p, m, 4)), np.empty((p, m))
    xs[:] = x
    ts[:] = t
    lam = np.asarray(costate_set.costates(xs, ts), dtype=np.float64)
    if lam.shape != (p, m, 2):
        raise ValueError(f"costate_set.costates returned shape {lam.shape}; expected {(p, m, 2)} (P, N, 2)")
    return lam[:, :n].transpose(1, 0, 2)


def planning_estimate(
    log_p: NDArray[np.float64],
    agent: int,
    mode: ArrayLike,
    own_beta: ArrayLike,
    other_theta: ArrayLike,
    hypotheses: HypothesisSet = PAPER_HYPOTHESES,
) -> tuple[NDArray[np.intp], NDArray[np.intp]]:
    """Car ``agent``'s estimate of the other's θ and the θ pair it plans with (batched).

    Parameters
    ----------
    log_p : array (..., B, B)
        Current log common belief.
    agent : {0, 1}
        The planning car.
    mode : int array (...)
        Index into :data:`agents.hypotheses.EMPATHY_MODES` (0 empathetic, 1 non-empathetic, 2 complete).
    own_beta : int array (...)
        The car's true β index (its θ is planned with; its λ conditions the non-empathetic estimate).
    other_theta : int array (...)
        The other car's true θ index (used by the complete-information mode only).
    hypotheses : HypothesisSet
        The types of the belief's cells (default the paper's).

    Returns
    -------
    other_estimate : int array (...)
        θ index (paper's set: 0 = a, 1 = na) the car attributes to the other car.
    pair : int array (...)
        Index into ``hypotheses.theta_pairs`` of (own true θ, estimated θ of the other) in car order.
    """
    mode = np.asarray(mode, dtype=np.intp)
    own_beta = np.asarray(own_beta, dtype=np.intp)
    lead = np.shape(log_p)[:-2]
    n_beta, n_lam = hypotheses.n_beta, hypotheses.n_lambda
    if mode.ndim == 0:  # one mode for the whole batch (a policy object): compute only that estimate
        if mode == 0:
            k = joint_argmax(log_p)
            est = (k % n_beta if agent == 0 else k // n_beta) // n_lam
        elif mode == 1:
            est = nonempathetic_estimate(log_p, agent, own_beta) // n_lam
        else:
            est = np.broadcast_to(np.asarray(other_theta, dtype=np.intp), lead)
    else:
        k = joint_argmax(log_p)
        emp = (k % n_beta if agent == 0 else k // n_beta) // n_lam
        non = nonempathetic_estimate(log_p, agent, own_beta) // n_lam
        est = np.where(mode == 0, emp, np.where(mode == 1, non, np.asarray(other_theta, dtype=np.intp)))
    own_theta = own_beta // n_lam
    pair = hypotheses.pair_index(own_theta, est) if agent == 0 else hypotheses.pair_index(est, own_theta)
    return est, pair


@dataclass(frozen=True)
class StepRecord:
    """What a policy decided at one step."""

    k: int
    """Step index (t = k·dt)."""
    other_theta: str
    """θ name the car attributed to the other car (a name of the hypothesis set's ``theta_names``)."""
    planning: str
    """θ pair (car 1 first) the car planned with."""
    action: float
    """Chosen acceleration [m/s²]."""


class GamePolicy:
    """Common base of the three policies: belief tracking, Q evaluation and greedy choice.

    Parameters
    ----------
    agent : {"car_1", "car_2"}
        Which car this policy drives.
    theta : {"a", "na"} or {1, 5}
        The car's own true aggressiveness, by name or θ value (any θ of ``hypotheses``).
    lam : {"n", "ln"}
        The car's own true rationality (default ``"ln"``); it selects the row/column the
        non-empathetic estimate conditions on.
    prior : {"na", "a"}, another prior name of the set, or array (B, B)
        Common prior p0(β1, β2) (validated; :meth:`agents.hypotheses.HypothesisSet.prior`).
    hypotheses : HypothesisSet or str, optional
        The types the belief ranges over (:func:`agents.hypotheses.hypothesis_set`); default the paper's
        {a, na} × {n, ln}. A set beyond the paper's four θ pairs takes the θ-conditioned co-state network by default.
    value_set : ValueSet, optional
        Value approximator for all θ pairs of the set (``"value"`` rule); default the shipped networks, loaded on
        first use.
    decision_rule : {"costate", "value"}
        How the car acts on the θ pair it plans with (:mod:`agents.decision`): ``"costate"`` (default), the
        Hamiltonian maximiser clip(λ̂[v]/2) of the co-state networks, whose complete-information play is the
        equilibrium; ``"value"``, the paper's argmax over the grid of dt·f + V̂(x⁺). The belief's likelihood is the
        Boltzmann model of what the rule maximises.
    costate_set : CostateSet, optional
        Co-state approximator for all θ pairs of the set (``"costate"`` rule); default the shipped co-state networks.
    action_grid : sequence of float
        Candidate accelerations [m/s²] inside [u_min, u_max], distinct; the env's discrete grid
        must be the same when ``action_type="discrete"``.
    action_type : {"continuous", "discrete"}
        Return ``np.array([u], float32)`` or the int index of u in ``action_grid``. Under ``"costate"`` a continuous
        car plays clip(λ̂[v]/2) itself and a discrete one the grid's Hamiltonian maximiser.
    epsilon : float
        Mixing weight ε of the belief update.
    params : GameParams, optional
        Game constants; default (and required to match) ``value_set.params``.
    """

    mode: str = "e"

    def __init__(
        self,
        agent: str,
        theta: str,
        lam: str = "ln",
        prior: str | ArrayLike = "na",
        value_set: ValueSet | None = None,
        action_grid: ArrayLike = DEFAULT_GRID,
        action_type: str = "continuous",
        epsilon: float = DEFAULT_EPSILON,
        params: GameParams | None = None,
        decision_rule: str = DEFAULT_DECISION_RULE,
        costate_set: CostateSet | None = None,
        hypotheses: HypothesisSet | str | None = None,
    ) -> None:
        if agent not in AGENTS:
            raise ValueError(f"unknown agent {agent!r}; accepted: {', '.join(AGENTS)}")
        if action_type not in ACTION_TYPES:
            raise ValueError(f"unknown action_type {action_type!r}; accepted: {', '.join(ACTION_TYPES)}")
        self.hypotheses = hyp = hypothesis_set(hypotheses)
        theta = theta_name(theta, hypotheses=hyp)
        self.agent = agent
        self.index = AGENTS.index(agent)
        self.own_beta = hyp.beta_index(theta, lam)
        self.theta, self.lam = theta, hyp.lambda_names[hyp.lambda_index(lam)]
        self._busy = threading.Lock()  # held during act()/reset(): concurrent use is refused, never interleaved
        self.decision_rule = check_decision_rule(decision_rule)
        if self.decision_rule == "value":
            self.value_set = default_value_set(hyp.theta_pairs) if value_set is None else value_set
            self.costate_set = None
            source: Any = self.value_set
        else:
            self.costate_set = default_costate_set(hyp.theta_pairs) if costate_set is None else costate_set
            self.value_set = value_set
            source = self.costate_set
        self.params = resolve_params(source, params)
        self.grid = check_grid(action_grid, self.params)
        self.action_type = action_type
        self._order = pair_order(source, pairs=hyp.theta_pairs)
        self._belief = Belief(prior, epsilon, hyp)
        self._mode_code = EMPATHY_MODES.index(self.mode)
        self._other_theta = 0  # overridden by the complete-information policy
        self.reset()

    # ------------------------------------------------------------------ state
    def reset(self) -> None:
        """Start a new episode: belief back to the prior, log and kept Q table cleared."""
        with self._exclusive():
            self._clear()

    def _clear(self) -> None:
        self._belief.reset()
        self._q: NDArray[np.float64] | None = None
        self._k: int | None = None
        self._t_obs = 0.0  # the observation's t at step _k (the step the env's observations advance by)
        self._warned = False
        self.log: list[StepRecord] = []
        """Per-step decisions of the current episode."""

    def _exclusive(self) -> _Exclusive:
        return _Exclusive(self)

    def clone(self) -> GamePolicy:
        """An independent copy in the same state (belief, log, step), sharing the read-only value set and grid.

        Cheap (no value-set copy): the way to drive the same policy from several threads, one clone each.
        """
        with self._exclusive():
            new = object.__new__(type(self))
            new.__dict__.update(self.__dict__)
            new._busy = threading.Lock()
            new._belief = Belief.__new__(Belief)
            new._belief.__dict__.update(self._belief.__dict__)
            new._belief.log_p = self._belief.log_p.copy()
            new.log = list(self.log)  # StepRecords are frozen
            return new

    __copy__ = clone  # copy.copy(policy) is a clone too (a plain shallow copy would share the belief and log)

    def __getstate__(self) -> dict[str, Any]:
        state = self.__dict__.copy()
        del state["_busy"]  # a lock does not pickle or copy; a copy gets its own
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__dict__.update(state)
        self._busy = threading.Lock()

    @property
    def belief(self) -> NDArray[np.float64]:
        """Current common belief p(β1, β2), shape (B, B) (rows car 1, columns car 2)."""
        return self._belief.p

    @property
    def log_belief(self) -> NDArray[np.float64]:
        """Current log common belief, shape (B, B)."""
        return self._belief.log_p.copy()

    @property
    def estimate(self) -> str | None:
        """θ pair the car planned with at its latest step (``None`` before the first step)."""
        return self.log[-1].planning if self.log else None

    @property
    def last_q(self) -> NDArray[np.float64] | None:
        """The latest step's table the likelihood reads, θ pairs in the hypothesis set's order (``THETA_PAIRS``
        for the paper's): Q (T², 2, A) under ``"value"``, λ̂ᵢ[vᵢ] (T², 2) under ``"costate"``."""
        return None if self._q is None else self._q.copy()

    def retype(self, theta: str | float, other_theta: str | float | None = None) -> None:
        """Make this car of type ``theta`` (a θ of the hypothesis set, by name or value) from a new episode on, keeping
        its λ; a complete-information policy is also told the other's ``other_theta``, the others ignore it.

        What :class:`intersection_env.single_agent.SingleCarEnv` calls when it draws the types per episode."""
        hyp = self.hypotheses
        name = theta_name(theta, hypotheses=hyp)
        other = (
            None
            if other_theta is None or self.mode != "complete"
            else hyp.theta_index(theta_name(other_theta, "other_theta", hyp))
        )
        with self._exclusive():
            self.theta, self.own_beta = name, hyp.beta_index(name, self.lam)
            if other is not None:
                self._other_theta = other
            self._clear()

    # ------------------------------------------------------------------- act
    def _parse(self, observation: ArrayLike) -> tuple[NDArray[np.float64], int, NDArray[np.float64], float]:
        """(x (4,), step k, previous actions (2,) in car order, observed t) of an observation, or an error."""
        obs = np.asarray(observation, dtype=np.float64).reshape(-1)
        if obs.shape != (7,) or not np.isfinite(obs).all():
            raise ValueError(
                f"{self.agent}: observation must be 7 finite floats (own d, v, other d, v, t, own and other "
                f"previous acceleration); got {np.asarray(observation).tolist()!r}"
            )
        own_d, own_v, other_d, other_v, t, own_u, other_u = obs.tolist()
        k = 0 if self._k is None or _near(t, 0.0, self.params.dt) else self._k + 1
        if not _near(t, k * self.params.dt, self.params.dt):
            self._refuse_time(t, k)
        if self.index == 0:
            x = np.array([own_d, own_v, other_d, other_v])
            prev_u = np.array([own_u, other_u])
        else:
            x = np.array([other_d, other_v, own_d, own_v])
            prev_u = np.array([other_u, own_u])
        return x, k, prev_u, t

    def _refuse_time(self, t: float, k: int) -> None:
        """Raise for an observation whose t is not this policy's step k (a skipped step or another dt)."""
        p = self.params
        last = "no step yet" if self._k is None else f"step {self._k}"
        advanced = "" if self._k is None else f"; the observations advanced by {t - self._t_obs:.6g} s since then"
        hint = (
            f"{advanced}. A policy must see every step of an episode from t = 0 (call reset() between episodes) "
            f"and decide at the env's dt: this policy's dt is {p.dt:g} s, so build it with "
            f"params=env.params (or GameParams(dt=<the env's dt>))"
        )
        k_obs = round(t / p.dt)
        if not (_near(t, k_obs * p.dt, p.dt) and 0 <= k_obs < p.n_steps):
            raise ValueError(
                f"{self.agent}: observation time {t:.9g} s is not a decision time k·dt < T = {p.horizon:g} s "
                f"of this policy (dt = {p.dt:g} s); the policy's last step was {last}{hint}"
            )
        raise RuntimeError(
            f"{self.agent}: observation at step {k_obs} (t = {t:.9g} s at dt = {p.dt:g} s) but the policy's "
            f"last step was {last}{hint}"
        )

    def act(self, observation: ArrayLike) -> NDArray[np.float32] | int:
        """Update the belief with the last actions, estimate, and choose this step's action.

        Parameters
        ----------
        observation : array (7,)
            The env's observation for this car (see the module docstring).

        Returns
        -------
        ``np.array([u], dtype=float32)`` (continuous) or the grid index of u (discrete).
        """
        with self._exclusive():
            return self._act(observation)

    def _act(self, observation: ArrayLike) -> NDArray[np.float32] | int:
        x, k, prev_u, t_obs = self._parse(observation)
        belief = self._belief
        if k == 0:
            log_p = belief.log_p0  # a new episode (t back to 0) starts from the prior
        else:
            own_applied = prev_u[self.index]
            if abs(own_applied - self.log[-1].action) > 1e-4 and not self._warned:
                self._warned = True  # once per episode: an override or a mismatched env grid
                warnings.warn(
                    f"{self.agent}: the env applied {own_applied:g} m/s² but the policy chose "
                    f"{self.log[-1].action:g}; if the env is discrete its action_grid must be the policy's "
                    f"{self.grid.tolist()} (the belief uses the applied action)",
                    stacklevel=2,
                )
            # the same batched update the engine runs, on a batch of one
            log_p = bayes_update(belief.log_p[None], belief.log_p0, self._likelihood(prev_u), belief.epsilon)[0]
        est, pair = planning_estimate(
            log_p[None], self.index, self._mode_code, self.own_beta, self._other_theta, self.hypotheses
        )
        pair_i = int(pair[0])
        t = k * self.params.dt
        if self.decision_rule == "value":
            q = action_values(self.value_set, x[None], np.array([t]), prev_u[None], self.grid, self.params)[0]
            q = q[self._order]
            a = int(np.argmax(q[pair_i, self.index]))
            u = float(self.grid[a])
        else:
            q = costate_table(self.costate_set, x[None], t)[0][self._order]  # (T², 2)
            lam = q[pair_i, self.index]
            if self.action_type == "discrete":
                a = int(np.argmax(hamiltonian_grid(lam, self.grid, self.params.dt)))
                u = float(self.grid[a])
            else:
                a, u = -1, float(np.float32(costate_control(lam, self.params)))
        # commit only now: a call that raised above has left the policy as it was
        if k == 0:
            self._clear()
        belief.log_p = log_p if k else belief.log_p0.copy()
        self._q, self._k, self._t_obs = q, k, t_obs
        self.log.append(StepRecord(k, self.hypotheses.theta_names[int(est[0])], self.hypotheses.theta_pairs[pair_i], u))
        if self.action_type == "discrete":
            return a
        return np.array([u], dtype=np.float32)

    def _likelihood(self, prev_u: NDArray[np.float64]) -> NDArray[np.float64]:
        """Joint log-likelihood (1, B, B) of the observed previous actions under the kept table (see the rule)."""
        lambdas = self.hypotheses.lambda_grid
        if self.decision_rule == "costate" and self.action_type == "continuous":
            p = self.params
            return costate_log_likelihood(self._q[None], prev_u[None], p.dt, p.u_min, p.u_max, lambdas)
        table = self._q if self.decision_rule == "value" else hamiltonian_grid(self._q, self.grid, self.params.dt)
        return action_log_likelihood(table[None], nearest_grid_index(prev_u, self.grid)[None], lambdas)

    def __repr__(self) -> str:
        return f"{type(self).__name__}(agent={self.agent!r}, beta={(self.theta, self.lam)})"


class EmpatheticPolicy(GamePolicy):
    """Plans with (own true θ, other's θ from the joint argmax β̂ of the common belief)."""

    mode = "e"


class NonEmpatheticPolicy(GamePolicy):
    """Plans with (own true θ, argmax over the other's β of p(own true β, ·)): assumes its own β is known."""

    mode = "ne"


class CompleteInformationPolicy(GamePolicy):
    """Baseline that plans with the true θ of both cars (still tracks the common belief for inspection).

    Parameters
    ----------
    other_theta : {"a", "na"} or {1, 5}
        The other car's true aggressiveness (keyword-only), by name or θ value (any θ of the hypothesis set).
    **kwargs
        As :class:`GamePolicy`.
    """

    mode = "complete"

    def __init__(self, agent: str, theta: str | float, *, other_theta: str | float, **kwargs: Any) -> None:
        hyp = hypothesis_set(kwargs.get("hypotheses"))
        other_theta = theta_name(other_theta, "other_theta", hyp)
        super().__init__(agent, theta, **kwargs)
        self._other_theta = hyp.theta_index(other_theta)


def theta_name(value: str | float, what: str = "theta", hypotheses: HypothesisSet = PAPER_HYPOTHESES) -> str:
    """One car's θ as its name in ``hypotheses`` (paper's: ``"a"``/``"na"``) from a name or a θ value (1, 5)."""
    try:
        return hypotheses.theta_names[hypotheses.theta_index(value)]
    except ValueError:
        values = ", ".join(f"{v:g} ({n})" for v, n in zip(hypotheses.thetas, hypotheses.theta_names, strict=True))
        raise ValueError(
            f"unknown {what} {value!r}; accepted: {', '.join(hypotheses.theta_names)} or the θ values {values}"
        ) from None


def _near(t: float, t_k: float, dt: float) -> bool:
    """Whether an observed time t [s] is the decision time t_k, up to float32 rounding (and 1e-3·dt)."""
    return abs(t - t_k) <= max(1e-3 * dt, _F32_REL * max(abs(t), abs(t_k)))


class _Exclusive:
    """Context manager: hold a policy's lock without waiting, or raise naming the policy (concurrent use)."""

    __slots__ = ("_policy",)

    def __init__(self, policy: GamePolicy) -> None:
        self._policy = policy

    def __enter__(self) -> None:
        if not self._policy._busy.acquire(blocking=False):
            raise RuntimeError(
                f"{self._policy!r} is being used from two threads at once; give each thread its own policy "
                "(policy.clone() or copy.copy(policy))"
            )

    def __exit__(self, *exc: object) -> None:
        self._policy._busy.release()
