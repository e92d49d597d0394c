"""The game's functional core and the structure that more than one part of the project needs, written once.

The core, in the style of Gymnasium's ``FuncEnv`` (pure, batched functions, with a fast scalar path
for the env): :func:`initial_state`, :func:`transition`, :func:`step` (transition and the step's
reward: THE episode rule r_k = dt·f(x_k, u_k) for k = 0..K−1, plus c(x_K) on the last step),
:func:`step_reward` (its reward alone), :func:`terminal_reward`, :func:`observation` and :func:`episode_return`
of a control sequence. The env, the rollout engine, the agents' action values and the
equilibrium replay all call it. Three paths run the same formula code: Python floats
(:func:`step_scalar`, the PettingZoo env), broadcast arrays (:func:`step`) and 1-D arrays of N games
(:func:`step_rows`, the vectorised env), the last bit-identical row for row to the scalar path.
Two reward modes (:data:`REWARD_MODES`): "sampled"
(the paper's left-point dt·f(x_k, u_k), the default) and "integrated" (∫ f over the step under the
step's constant accelerations: effort exactly, the collision term by composite Gauss–Legendre).

Shared structure:

- :func:`swap_state` / :data:`SWAP`: the cars' names swapped (the game is symmetric under it);
- :func:`symmetric_tie`: a symmetric instance (θ1 = θ2, d1 = d2, v1 = v2), where the two
  mirror-image equilibria are equally valid;
- :func:`first_to_zone`: who goes first along a trajectory, with one tie convention;
- :func:`free_value`: each car's value with the collision term off, an upper bound of every
  equilibrium value (the collision term only subtracts).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .dynamics import D1, D2, V1, V2, as_state, car_step, make_state
from .dynamics import step as _dynamics_step
from .params import DEFAULT_PARAMS, GameParams
from .rewards import (
    car_terminal_reward,
    collision_core,
    sigmoid,
    sigmoid_float,
    sigmoid_rows,
    zone_constants,
    zone_parts,
)
from .rewards import terminal_reward as _terminal_reward

__all__ = [
    "OBS_INDEX",
    "REWARD_MODES",
    "SWAP",
    "Episode",
    "StepOutcome",
    "check_reward_mode",
    "episode_return",
    "first_to_zone",
    "free_costate_core",
    "free_value",
    "initial_state",
    "observation",
    "observation_from_state",
    "observation_scalar",
    "step",
    "step_parts",
    "step_reward",
    "step_rows",
    "step_scalar",
    "swap_state",
    "symmetric_tie",
    "terminal_reward",
    "transition",
]

SWAP: tuple[int, int, int, int] = (D2, V2, D1, V1)
"""Permutation P of the joint state that swaps the cars: P(d1, v1, d2, v2) = (d2, v2, d1, v1)."""


def swap_state(x: ArrayLike) -> NDArray[np.float64]:
    """Px: the joint states (..., 4) with the cars swapped. P is a permutation and its own inverse.

    A gradient swaps the same way (∇ of V(Px) is P∇V), so co-states of shape (..., 4) use it too.
    """
    x = np.asarray(x, dtype=np.float64)
    if x.ndim == 0 or x.shape[-1] != 4:
        raise ValueError(f"joint state must have shape (..., 4) as (d1, v1, d2, v2); got shape {x.shape}")
    return x[..., list(SWAP)]


def symmetric_tie(x0: ArrayLike, theta: ArrayLike) -> NDArray[np.bool_]:
    """True where the instance is symmetric under :func:`swap_state`: θ1 = θ2, d1 = d2 and v1 = v2.

    x0 (..., 4) and theta (..., 2) broadcast; exact equality (a symmetric instance is a choice of
    input, not a numerical accident). Returns a bool array of the broadcast shape (...).
    """
    x0 = np.asarray(x0, dtype=np.float64)
    theta = np.asarray(theta, dtype=np.float64)
    return (theta[..., 0] == theta[..., 1]) & (x0[..., D1] == x0[..., D2]) & (x0[..., V1] == x0[..., V2])


def first_to_zone(t: ArrayLike, x: ArrayLike, params: GameParams = DEFAULT_PARAMS) -> NDArray[np.int64]:
    """1 or 2: whose front reaches the physical zone start R/2 − W/2 first, for trajectories (..., M, 4).

    Crossing times are linearly interpolated on ``t`` (M,) increasing; a car already at or past
    the zone start at t[0] crosses at t[0]; a car that never reaches it is infinitely late; equal
    times go to car 1. If neither car reaches it, the car further along at the last time goes
    first (car 1 on equal positions). Returns an int array of shape (...).
    """
    t = np.asarray(t, dtype=np.float64)
    x = np.asarray(x, dtype=np.float64)
    if x.ndim < 2 or x.shape[-1] != 4 or t.shape != x.shape[-2:-1]:
        raise ValueError(f"x must have shape (..., M, 4) and t shape (M,); got {x.shape} and {t.shape}")
    lo = params.physical_zone[0]

    def crossing(d: NDArray[np.float64]) -> NDArray[np.float64]:
        s = d - lo  # (..., M)
        reached = s >= 0
        k = np.argmax(reached, axis=-1)  # first index at or past the start
        km1 = np.maximum(k - 1, 0)
        s_k = np.take_along_axis(s, k[..., None], axis=-1)[..., 0]
        s_km1 = np.take_along_axis(s, km1[..., None], axis=-1)[..., 0]
        with np.errstate(divide="ignore", invalid="ignore"):
            interp = t[km1] - s_km1 * (t[k] - t[km1]) / (s_k - s_km1)
        out = np.where(k == 0, t[0], interp)
        return np.where(reached.any(axis=-1), out, np.inf)

    t1, t2 = crossing(x[..., D1]), crossing(x[..., D2])
    neither = np.isinf(t1) & np.isinf(t2)
    by_time = np.where(t1 <= t2, 1, 2)
    by_position = np.where(x[..., -1, D1] >= x[..., -1, D2], 1, 2)
    return np.where(neither, by_position, by_time).astype(np.int64)


# ----------------------------------------------------------------------------- the functional core
# Gymnasium-FuncEnv style: pure functions of (state, action, θ, params). Each function below runs on
# Python floats (the env's per-step fast path) or on broadcastable arrays (the batched API) through
# the same formula code, so the episode rule exists once.

REWARD_MODES: tuple[str, str] = ("sampled", "integrated")
"""How a step's running reward is computed: ``"sampled"`` = dt·f(x_k, u_k) (the paper's, the default);
``"integrated"`` = ∫ f over the step under the step's constant accelerations."""

_GL_PANELS, _GL_NODES = 8, 8
_gl_x, _gl_w = np.polynomial.legendre.leggauss(_GL_NODES)
_GL_FRAC = ((np.arange(_GL_PANELS)[:, None] + (_gl_x + 1.0) / 2.0) / _GL_PANELS).ravel()
"""Nodes of the composite Gauss–Legendre rule on [0, 1] (8 panels × 8 nodes)."""
_GL_WEIGHT = np.tile(_gl_w / 2.0, _GL_PANELS) / _GL_PANELS
"""Its weights (they sum to 1)."""
_GL_FRAC.setflags(write=False)
_GL_WEIGHT.setflags(write=False)


class StepOutcome(NamedTuple):
    """One step of the game: next state and the step's reward, split into its named terms [reward]."""

    next_state: Any
    """(..., 4) joint state x_{k+1} (a tuple of 4 floats on the scalar path)."""
    effort: Any
    """(..., 2) effort terms of both cars over the step: −dt·u_i² (exact in both modes)."""
    collision: Any
    """(...) collision term over the step (shared by both cars): −dt·b·C(x_k) or −b·∫C ds."""
    terminal: Any
    """(..., 2) terminal reward c_i(x_{k+1}) on the last step, else 0."""
    reward: Any
    """(..., 2) the step's reward of each car: effort_i + collision + terminal_i."""


class Episode(NamedTuple):
    """An episode of a control sequence: returns (..., 2), rewards (..., K, 2), states (..., K+1, 4)."""

    returns: NDArray[np.float64]
    rewards: NDArray[np.float64]
    states: NDArray[np.float64]


def check_reward_mode(reward_mode: str) -> str:
    """``reward_mode`` if it is one of :data:`REWARD_MODES`, else a ValueError naming the accepted ones."""
    if reward_mode not in REWARD_MODES:
        raise ValueError(f"reward_mode must be one of {REWARD_MODES}; got {reward_mode!r}")
    return reward_mode


def initial_state(
    rng: np.random.Generator, params: GameParams = DEFAULT_PARAMS, size: int | tuple[int, ...] | None = None
) -> NDArray[np.float64]:
    """Random initial joint state(s): d_i ~ U[d0_low, d0_high] independently, v_i = v0.

    One draw of ``rng.uniform`` of shape (*size, 2); returns (4,) when ``size`` is None, else (*size, 4).
    """
    shape = () if size is None else ((size,) if isinstance(size, int) else tuple(size))
    d = rng.uniform(params.d0_low, params.d0_high, size=(*shape, 2))
    v = np.full(shape, float(params.v0))
    return np.stack([d[..., 0], v, d[..., 1], v], axis=-1)


def transition(x: ArrayLike, u: ArrayLike, params: GameParams = DEFAULT_PARAMS) -> NDArray[np.float64]:
    """x_{k+1}: exact zero-order hold of the accelerations u (..., 2) over one step params.dt, x (..., 4)."""
    return _dynamics_step(x, u, params.dt)


_NEGLIGIBLE = 1e-30
"""Below this bound on C² over a step the integrated collision term is 0 (error < 1e-15·b·dt)."""


def _collision_bound(d1, v1, d2, v2, u1, u2, th1, th2, params: GameParams, sig: Callable):
    """An upper bound of C² over the step (the product of both cars' outer sigmoids, see below)."""
    dt = params.dt
    consts = zone_constants(params)
    bound = 1.0
    for d, v, u, th in ((d1, v1, u1, th1), (d2, v2, u2, th2)):
        r = abs(v) * dt + abs(u) * (0.5 * dt * dt)
        bound = bound * zone_parts(d + r, th, consts, sig)[0] * zone_parts(d - r, th, consts, sig)[1]
    return bound


def _collision_quadrature(d1, v1, d2, v2, u1, u2, th1, th2, params: GameParams):
    """−b·∫₀^dt C ds by the 64-node rule: a float-like (...) for inputs (...); one dot product per (..., 1) row."""
    dt = params.dt
    s = dt * _GL_FRAC  # (Q,)

    def path(d, v, u):
        d, v, u = (np.asarray(a, dtype=np.float64)[..., None] for a in (d, v, u))
        return car_step(d, v, u, s)[0]

    th1 = np.asarray(th1, dtype=np.float64)[..., None]
    th2 = np.asarray(th2, dtype=np.float64)[..., None]
    c = collision_core(path(d1, v1, u1), path(d2, v2, u2), th1, th2, params)
    return -params.collision_weight * dt * (c @ _GL_WEIGHT)


def _integrated_collision(d1, v1, d2, v2, u1, u2, th1, th2, params: GameParams, sig: Callable = sigmoid):
    """−b·∫₀^dt C(d1(s), d2(s)) ds with d(s) = d + v·s + u·s²/2 [reward], composite Gauss–Legendre.

    64 nodes over the step (8 panels of dt/8 = 6.25 ms, about one sigmoid edge at 18 m/s each);
    benchmarks/reward_modes.py measures the error against scipy's adaptive quadrature. A step that
    stays far from a zone is 0 without quadrature: each car is within r = |v|·dt + |u|·dt²/2 of its
    start, so g(d(s)) ≤ min(σ_in(d + r), σ_out(d − r)) ≤ √(σ_in(d + r)·σ_out(d − r)), and the
    product of both cars' four sigmoids bounds C² (Python floats skip the quadrature; arrays get 0 there).
    """
    bound = _collision_bound(d1, v1, d2, v2, u1, u2, th1, th2, params, sig)
    if sig is sigmoid_float and bound < _NEGLIGIBLE:
        return 0.0
    integral = _collision_quadrature(d1, v1, d2, v2, u1, u2, th1, th2, params)
    if sig is sigmoid_float:
        return float(integral)
    return np.where(bound < _NEGLIGIBLE, 0.0, integral)


def _integrated_collision_rows(d1, v1, d2, v2, u1, u2, th1, th2, params: GameParams):
    """:func:`_integrated_collision` of 1-D arrays (N,), row for row what the scalar path computes.

    The quadrature runs only on the rows the bound does not rule out, each row's 64 nodes summed by
    its own dot product (inputs shaped (M, 1), so ``c @ w`` is one dot per row as on the scalar
    path, not a matrix-vector product with another summation order): bit-identical to
    :func:`step_scalar`, and cheap where the cars are far from the zones.
    """
    bound = _collision_bound(d1, v1, d2, v2, u1, u2, th1, th2, params, sigmoid)
    out = np.zeros(np.shape(bound))
    rows = np.flatnonzero(~(bound < _NEGLIGIBLE))
    if rows.size:
        args = [
            np.broadcast_to(a, out.shape)[rows, None] if np.ndim(a) else a for a in (d1, v1, d2, v2, u1, u2, th1, th2)
        ]
        out[rows] = _collision_quadrature(*args, params)[:, 0]
    return out


def _step_core(
    d1, v1, d2, v2, u1, u2, th1, th2, params: GameParams, last, reward_mode: str, sig: Callable, rows: bool = False
):
    """THE episode rule, on floats or arrays: r_k = dt·f(x_k, u_k) (or ∫ f over the step), plus c(x_K) on the last.

    Returns a :class:`StepOutcome` of floats/tuples (scalar path) or of per-car components (arrays).
    ``rows``: 1-D arrays whose integrated collision term is computed row by row as on the scalar path.
    """
    dt = params.dt
    if reward_mode == "sampled":  # −dt·b·C(x_k): the collision term at the step's start, held over the step
        collision = dt * (-params.collision_weight * collision_core(d1, d2, th1, th2, params, sig))
    elif rows:
        collision = _integrated_collision_rows(d1, v1, d2, v2, u1, u2, th1, th2, params)
    else:
        collision = _integrated_collision(d1, v1, d2, v2, u1, u2, th1, th2, params, sig)
    # effort dt·(−u²) (rewards' −u·u inline: this is the env's per-step path); u is held, so exact in both modes
    effort1, effort2 = dt * -(u1 * u1), dt * -(u2 * u2)
    nd1, nv1 = car_step(d1, v1, u1, dt)
    nd2, nv2 = car_step(d2, v2, u2, dt)
    if last is True:
        term1, term2 = car_terminal_reward(nd1, nv1, params), car_terminal_reward(nd2, nv2, params)
    elif last is False:
        term1 = term2 = 0.0
    else:  # per-row last-step flags (...)
        term1 = np.where(last, car_terminal_reward(nd1, nv1, params), 0.0)
        term2 = np.where(last, car_terminal_reward(nd2, nv2, params), 0.0)
    # tuple.__new__: the NamedTuple's own constructor costs a few tenths of a µs on the env's per-step path
    return tuple.__new__(
        StepOutcome,
        (
            (nd1, nv1, nd2, nv2),
            (effort1, effort2),
            collision,
            (term1, term2),
            (effort1 + collision + term1, effort2 + collision + term2),
        ),
    )


def step_scalar(
    x: tuple[float, float, float, float],
    u1: float,
    u2: float,
    theta: tuple[float, float],
    params: GameParams = DEFAULT_PARAMS,
    last: bool = False,
    reward_mode: str = "sampled",
) -> StepOutcome:
    """:func:`step` of one state given as Python floats (the env's fast path): fields are floats and tuples.

    ``theta`` must be 2 Python floats, ``reward_mode`` valid (the env checks both once, at construction).
    """
    d1, v1, d2, v2 = x
    th1, th2 = theta
    return _step_core(d1, v1, d2, v2, u1, u2, th1, th2, params, bool(last), reward_mode, sigmoid_float)


def step_rows(
    d1: NDArray[np.float64],
    v1: NDArray[np.float64],
    d2: NDArray[np.float64],
    v2: NDArray[np.float64],
    u1: NDArray[np.float64],
    u2: NDArray[np.float64],
    theta: tuple[float, float],
    params: GameParams = DEFAULT_PARAMS,
    last: bool | NDArray[np.bool_] = False,
    reward_mode: str = "sampled",
) -> StepOutcome:
    """:func:`step` of N games given as 1-D float64 arrays (N,), each row bit-identical to :func:`step_scalar`.

    The vectorised env's path: no stacking, fields are per-car tuples of (N,) arrays like the scalar
    path's tuples of floats (``next_state`` = (d1, v1, d2, v2), ``effort``/``terminal``/``reward`` =
    (car 1, car 2), ``collision`` (N,)). ``theta`` is 2 Python floats; ``last`` a bool or (N,) bools;
    ``reward_mode`` must be valid (not checked here). Sigmoids are ``expit`` (``rewards.sigmoid_rows``), equal
    to the scalar kernel's 1/(1 + e^−z) bit for bit; the integrated term sums each row by its own dot product.
    """
    th1, th2 = theta
    return _step_core(d1, v1, d2, v2, u1, u2, th1, th2, params, last, reward_mode, sigmoid_rows, rows=True)


def step_parts(
    d1: ArrayLike,
    v1: ArrayLike,
    d2: ArrayLike,
    v2: ArrayLike,
    u1: ArrayLike,
    u2: ArrayLike,
    th1: ArrayLike,
    th2: ArrayLike,
    params: GameParams = DEFAULT_PARAMS,
    last: bool | NDArray[np.bool_] = False,
    reward_mode: str = "sampled",
) -> StepOutcome:
    """:func:`step` on its components, broadcast together and nothing stacked: positions [m], speeds [m/s],
    accelerations [m/s²] and θ of each car as arrays of any broadcastable shapes (float64).

    Fields are per-car tuples of arrays (``next_state`` = (d1, v1, d2, v2), ``reward`` = (car 1, car 2), …), the
    same numbers bit for bit as :func:`step`'s stacked ones; for callers that need a few components of many
    candidate steps (a decision's Q). ``last`` a bool or bools that broadcast; ``reward_mode`` is not checked.
    """
    return _step_core(d1, v1, d2, v2, u1, u2, th1, th2, params, last, reward_mode, sigmoid)


def step(
    x: ArrayLike,
    u: ArrayLike,
    theta: ArrayLike,
    params: GameParams = DEFAULT_PARAMS,
    last: bool | ArrayLike = False,
    reward_mode: str = "sampled",
) -> StepOutcome:
    """One step of the game, batched: transition and the step's reward r_k of both cars.

    Parameters
    ----------
    x : array (..., 4)
        Joint states x_k (d1, v1, d2, v2) [m, m/s].
    u : array (..., 2)
        Accelerations held over the step [m/s²] (not clipped here).
    theta : array (..., 2)
        (θ1, θ2) the rewards are computed under; x, u, theta broadcast together.
    params : GameParams
        Its ``dt`` is the step length [s].
    last : bool or bool array (...)
        Whether this is the episode's last step (then c(x_{k+1}) is added).
    reward_mode : "sampled" or "integrated"

    Returns
    -------
    StepOutcome
        Arrays of the broadcast shape; ``reward = effort + collision + terminal``.
    """
    check_reward_mode(reward_mode)
    x = as_state(x)
    u = np.asarray(u, dtype=np.float64)
    if u.ndim == 0 or u.shape[-1] != 2:
        raise ValueError(f"joint action must have shape (..., 2) as (u1, u2); got shape {u.shape}")
    theta = np.asarray(theta, dtype=np.float64)
    if theta.ndim == 0 or theta.shape[-1] != 2:
        raise ValueError(f"theta must have shape (..., 2) as (theta1, theta2); got shape {theta.shape}")
    if not isinstance(last, bool):
        last = np.asarray(last, dtype=bool)
    d1, v1, d2, v2 = (x[..., i] for i in range(4))
    nxt, (e1, e2), coll, (t1, t2), _ = _step_core(
        d1, v1, d2, v2, u[..., 0], u[..., 1], theta[..., 0], theta[..., 1], params, last, reward_mode, sigmoid
    )
    shape = np.broadcast_shapes(np.shape(coll), np.shape(e1), np.shape(e2), np.shape(t1), np.shape(t2))
    reward = np.stack(np.broadcast_arrays(e1 + coll + t1, e2 + coll + t2), axis=-1)
    effort = np.stack(np.broadcast_arrays(np.broadcast_to(e1, shape), e2), axis=-1)
    terminal = np.stack(np.broadcast_arrays(np.broadcast_to(np.asarray(t1, dtype=np.float64), shape), t2), axis=-1)
    return StepOutcome(make_state(*nxt), effort, np.broadcast_to(coll, shape), terminal, reward)


def step_reward(
    x: ArrayLike,
    u: ArrayLike,
    theta: ArrayLike,
    params: GameParams = DEFAULT_PARAMS,
    last: bool | ArrayLike = False,
    reward_mode: str = "sampled",
) -> NDArray[np.float64]:
    """r_k of both cars, shape (..., 2): the running reward of the step plus c(x_{k+1}) if ``last`` (:func:`step`)."""
    return step(x, u, theta, params, last, reward_mode).reward


def terminal_reward(x: ArrayLike, params: GameParams = DEFAULT_PARAMS) -> NDArray[np.float64]:
    """c_i(x_K) = α·d_i − (v_i − v_ref)² of both cars, shape (..., 2) (:mod:`intersection_env.rewards`' formula)."""
    return _terminal_reward(x, params)


def episode_return(
    x0: ArrayLike,
    u: ArrayLike,
    theta: ArrayLike,
    params: GameParams = DEFAULT_PARAMS,
    reward_mode: str = "sampled",
) -> Episode:
    """Play a control sequence from x0: the rewards of every step (terminal reward on the last) and their sum.

    x0 (..., 4); u (..., K, 2) accelerations held over each step of params.dt; theta (..., 2).
    Returns :class:`Episode` with returns (..., 2), rewards (..., K, 2), states (..., K+1, 4).
    """
    x = as_state(x0)
    u = np.asarray(u, dtype=np.float64)
    if u.ndim < 2 or u.shape[-1] != 2 or u.shape[-2] == 0:
        raise ValueError(f"control sequence must have shape (..., K, 2) with K >= 1; got shape {u.shape}")
    n = u.shape[-2]
    states, rewards = [x], []
    for k in range(n):
        out = step(x, u[..., k, :], theta, params, k == n - 1, reward_mode)
        x = out.next_state
        states.append(x)
        rewards.append(out.reward)
    rewards_arr = np.stack(np.broadcast_arrays(*rewards), axis=-2)
    states_arr = np.stack(np.broadcast_arrays(*states), axis=-2)
    return Episode(rewards_arr.sum(axis=-2), rewards_arr, states_arr)


def observation_scalar(
    x: tuple[float, float, float, float], t: float, u_prev: tuple[float, float]
) -> tuple[NDArray[np.float32], NDArray[np.float32]]:
    """:func:`observation` of one state as Python floats: (car 1's, car 2's) float32 arrays (7,)."""
    d1, v1, d2, v2 = x
    u1, u2 = u_prev
    return (
        np.array([d1, v1, d2, v2, t, u1, u2], dtype=np.float32),
        np.array([d2, v2, d1, v1, t, u2, u1], dtype=np.float32),
    )


OBS_INDEX = np.array([D1, V1, D2, V2, 4, 5, 6, *SWAP, 4, 6, 5])
"""Entries of the global state (d1, v1, d2, v2, t, u1†, u2†) in car 1's then car 2's observation."""
OBS_INDEX.setflags(write=False)


def observation_from_state(g: ArrayLike) -> NDArray[np.float32]:
    """:func:`observation` of global states g (..., 7) = (d1, v1, d2, v2, t, u1†, u2†) (the env's ``state()``).

    Returns float32 (..., 2, 7), each entry its float64 value rounded to float32 once.
    """
    g = np.asarray(g)
    if g.ndim == 0 or g.shape[-1] != 7:
        raise ValueError(f"global state must have shape (..., 7) as (d1, v1, d2, v2, t, u1, u2); got shape {g.shape}")
    return g.astype(np.float32)[..., OBS_INDEX].reshape(*g.shape[:-1], 2, 7)


def observation(x: ArrayLike, t: ArrayLike, u_prev: ArrayLike) -> NDArray[np.float32]:
    """Both cars' observations, ego first, float32 (..., 2, 7): (own d, own v, other d, other v, t, own u†, other u†).

    x (..., 4) [m, m/s], t (...) [s], u_prev (..., 2) previous applied accelerations [m/s²]; row 1 is
    car 2's view (:func:`swap_state` of the state, the accelerations swapped).
    """
    x = as_state(x)
    u_prev = np.asarray(u_prev, dtype=np.float64)
    t = np.asarray(t, dtype=np.float64)
    shape = np.broadcast_shapes(x.shape[:-1], t.shape, u_prev.shape[:-1])
    g = np.empty((*shape, 7))
    g[..., 0:4] = x
    g[..., 4] = t
    g[..., 5:7] = u_prev
    return observation_from_state(g)


# ------------------------------------------------------------------ free value (the bound)
def free_value_core(d, v, tau, params: GameParams, clip: Callable):
    """:func:`free_value` of one car on arrays of any kind: d [m], v [m/s], τ = T − t [s], broadcast together.

    ``clip(a, lo, hi)`` is the array library's clip (``np.clip``, ``torch.clamp``), so the value networks'
    bounded architecture evaluates this very formula on torch tensors and numpy arrays.
    """
    err = v - params.v_ref
    u = clip(-err / (1.0 + tau), params.u_min, params.u_max)
    return -(u * u) * tau - (err + u * tau) ** 2 + params.progress_weight * (d + v * tau + 0.5 * u * tau * tau)


def free_costate_core(v, tau, params: GameParams, clip: Callable):
    """∂V_free,i/∂vᵢ of one car (its own-speed co-state once the collision term is off), on arrays of any kind.

    With the solo optimum u = clip(−(v − v_ref)/(1 + τ)) held to T, the co-state ends at λ_v(T) = −2(v(T) − v_ref)
    and grows by α per second backwards (λ_v' = −λ_d = −α), so λ_v = −2(v − v_ref + uτ) + ατ: twice the control
    where it is not clipped. v [m/s], τ = T − t [s]; ``clip`` as in :func:`free_value_core`.
    """
    err = v - params.v_ref
    u = clip(-err / (1.0 + tau), params.u_min, params.u_max)
    return -2.0 * (err + u * tau) + params.progress_weight * tau


def free_value(x: ArrayLike, t: ArrayLike, params: GameParams = DEFAULT_PARAMS) -> NDArray[np.float64]:
    """V_free,i(x, t): each car's value with the collision term switched off, shape (..., 2).

    Alone, car i maximises −∫u² − (vᵢ(T) − v_ref)² + α·dᵢ(T). Without the α term (α = 1e-6 /m) the
    optimum over [u_min, u_max] is the constant u = clip(−(vᵢ − v_ref)/(1 + τ)), τ = T − t (for a
    fixed ∫u a constant minimises ∫u², and the objective is concave in it), which gives

        V_free,i = −u²τ − (vᵢ − v_ref + uτ)² + α·(dᵢ + vᵢτ + uτ²/2)

    (= −(vᵢ − v_ref)²/(1 + τ) + α·dᵢ(T) when the constant is not clipped). Letting α shape the control
    gains at most O(α²τ³) ≈ 1e-11, so every equilibrium value satisfies Vᵢ ≤ V_free,i up to that: the
    collision term −b·C only subtracts. x (..., 4) [m, m/s];
    t (...) [s] in [0, T].
    """
    x = np.asarray(x, dtype=np.float64)
    tau = params.horizon - np.asarray(t, dtype=np.float64)[..., None]
    return free_value_core(x[..., 0::2], x[..., 1::2], tau, params, np.clip)
