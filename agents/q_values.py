"""Action values Q_i of both cars for every θ pair and candidate action.

    Q_i(x, t, (u_i, u_j); θ) = r_i(x, u; θ) + V̂_i(x⁺, t + dt; θ)

with r_i the step reward of the game's core (:func:`intersection_env.game.step`, "sampled":
dt·f_i(x, u; θ), plus c_i(x⁺) on the last step), x⁺ the next state, u_j the other car's action
at the previous step (0 at the first step) and V̂_i(·, T) = 0 on the last step (t + dt ≥ T − 1e-9:
the terminal reward is then part of the step reward, the network is never asked). The values
come from any :class:`agents.protocols.ValueSet`, called once for all θ pairs × candidates × both cars.
"""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np
from numpy.typing import ArrayLike, NDArray

from intersection_env import game
from intersection_env.params import DEFAULT_ACTION_GRID, THETA_PAIRS, GameParams, theta_pair

from .protocols import ValueSet

__all__ = [
    "DEFAULT_GRID",
    "action_values",
    "candidate_actions",
    "check_grid",
    "greedy_action_index",
    "pair_order",
    "resolve_params",
]

DEFAULT_GRID: tuple[float, ...] = DEFAULT_ACTION_GRID
"""The paper's acceleration grid U_d [m/s²] (:data:`intersection_env.params.DEFAULT_ACTION_GRID`)."""

_TIME_TOL = 1e-9  # t + dt within this of T counts as the last step


def resolve_params(value_set: ValueSet, params: GameParams | None) -> GameParams:
    """The game constants to use with ``value_set``: its own, or ``params`` if they describe the same game.

    ``params`` may differ from the value set's in the decision step ``dt`` only (the networks are
    continuous-time values); any other difference is a ``ValueError``.
    """
    own = getattr(value_set, "params", None)
    if params is None:
        if own is None:
            raise ValueError("value_set has no .params; pass params= explicitly")
        return own
    if own is not None and params != own:  # dataclass equality first: mismatch() is slow, and this runs per call
        diff = params.game_mismatch(own)
        if diff:
            raise ValueError(
                f"value_set was made under other game constants {diff} (ours, value set's); "
                "use value models trained for these constants"
            )
    return params


def check_grid(grid: ArrayLike, params: GameParams) -> NDArray[np.float64]:
    """Validate an acceleration grid: 1-D, non-empty, finite, distinct, inside [u_min, u_max]; float64 copy."""
    arr = np.array(grid, dtype=np.float64)
    if arr.ndim != 1 or arr.size == 0:
        raise ValueError(f"action grid must be a non-empty 1-D sequence of accelerations (got shape {arr.shape})")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"action grid must be finite (got {arr.tolist()})")
    if np.any(arr < params.u_min) or np.any(arr > params.u_max):
        raise ValueError(f"action grid must lie in [{params.u_min}, {params.u_max}] m/s² (got {arr.tolist()})")
    if np.unique(arr).size != arr.size:
        raise ValueError(f"action grid values must be distinct (got {arr.tolist()})")
    return arr


def pair_order(
    value_set: ValueSet, needed: Iterable[str] | None = None, pairs: tuple[str, ...] = THETA_PAIRS
) -> NDArray[np.intp]:
    """Indices ``o`` such that ``Q[:, o]`` has its θ-pair axis in the order of ``pairs`` (default ``THETA_PAIRS``; a
    hypothesis set's ``theta_pairs``).

    A pair the value set lacks gets index −1; that is allowed only for pairs outside ``needed``
    (default all of ``pairs``: beliefs need all of them), otherwise a ValueError names the missing pairs.
    """
    names = tuple(value_set.theta_pairs)
    missing = [p for p in (pairs if needed is None else needed) if p not in names]
    if missing:
        shown = ", ".join(repr(p) for p in missing[:8]) + (", …" if len(missing) > 8 else "")
        raise ValueError(
            f"value set lacks theta pair(s) {shown}; beliefs need all {len(pairs)} pairs of the hypothesis set, "
            "complete-information play only the true pairs (the θ-conditioned co-state network has every pair)"
        )
    return np.array([names.index(p) if p in names else -1 for p in pairs], dtype=np.intp)


def candidate_actions(prev_u: ArrayLike, grid: ArrayLike) -> NDArray[np.float64]:
    """The joint actions a one-step decision compares: ``u[..., i, a]`` = (u1, u2) [m/s²] with car i playing
    ``grid[a]`` and the other car its previous action; ``prev_u`` (..., 2), ``grid`` (A,) -> (..., 2, A, 2)."""
    prev_u = np.asarray(prev_u, dtype=np.float64)
    grid = np.asarray(grid, dtype=np.float64)
    u = np.empty((*prev_u.shape[:-1], 2, grid.size, 2))
    u[..., 0, :, 0] = grid
    u[..., 0, :, 1] = prev_u[..., 1, None]
    u[..., 1, :, 0] = prev_u[..., 0, None]
    u[..., 1, :, 1] = grid
    return u


def action_values(
    value_set: ValueSet,
    x: ArrayLike,
    t: ArrayLike,
    prev_u: ArrayLike,
    grid: ArrayLike = DEFAULT_GRID,
    params: GameParams | None = None,
) -> NDArray[np.float64]:
    """Q of both cars for every θ pair of ``value_set`` and every grid action.

    Parameters
    ----------
    value_set : ValueSet
        Values V̂(x, t; θ) for the θ pairs ``value_set.theta_pairs`` (one call is made).
    x : array (N, 4)
        Joint states (d1, v1, d2, v2) [m, m/s].
    t : array (N,)
        Times [s], in [0, T).
    prev_u : array (N, 2)
        Both cars' actions at the previous step [m/s²] (zeros at the first step); car i's
        candidates are paired with the *other* car's entry.
    grid : array (A,)
        Candidate accelerations [m/s²].
    params : GameParams, optional
        Game constants; default (and required to match) ``value_set.params``.

    Returns
    -------
    array (N, P, 2, A)
        ``Q[n, p, i, a]`` = r_i(x_n, u; θ_p) + V̂_i(x⁺, t_n + dt; θ_p) with u_i = grid[a],
        u_j = prev_u[n, j] and r_i the core's step reward (:func:`intersection_env.game.step`);
        when t_n + dt ≥ T the step reward holds c_i(x⁺) and V̂_i is 0.
    """
    params = resolve_params(value_set, params)
    x = np.asarray(x, dtype=np.float64)
    t = np.asarray(t, dtype=np.float64)
    prev_u = np.asarray(prev_u, dtype=np.float64)
    grid = np.asarray(grid, dtype=np.float64)
    if x.ndim != 2 or x.shape[1] != 4:
        raise ValueError(f"x must have shape (N, 4) as (d1, v1, d2, v2) (got {x.shape})")
    n = x.shape[0]
    if t.shape != (n,):
        raise ValueError(f"t must have shape ({n},) (got {t.shape})")
    if prev_u.shape != (n, 2):
        raise ValueError(f"prev_u must have shape ({n}, 2) (got {prev_u.shape})")
    if grid.ndim != 1 or grid.size == 0:
        raise ValueError(f"grid must be a non-empty 1-D array of accelerations (got shape {grid.shape})")
    if not (np.isfinite(x).all() and np.isfinite(t).all() and np.isfinite(prev_u).all()):
        raise ValueError("x, t and prev_u must be finite")
    dt, horizon = params.dt, params.horizon
    if n and (t.min() < -_TIME_TOL or t.max() > horizon - dt + _TIME_TOL):
        raise ValueError(f"t must lie in [0, T - dt] = [0, {horizon - dt:g}] s (got range [{t.min()}, {t.max()}])")
    n_act = grid.size
    names = tuple(value_set.theta_pairs)
    theta = _theta_array(names)  # (P, 2)
    n_pairs = theta.shape[0]

    u = candidate_actions(prev_u, grid)  # (N, 2, A, 2): car i varies, the other keeps its previous action
    x_next = game.transition(x[:, None, None, :], u, params)  # (N, 2, A, 4)

    last = t + dt >= horizon - _TIME_TOL
    n_last = int(last.sum())
    flags = True if n_last == n else (False if n_last == 0 else last[:, None, None, None])
    # the step's reward (the terminal reward included on the last step) on axes (N, P, car varied, A); car i's own
    r1, r2 = game.step_parts(
        *(x[:, None, None, None, i] for i in range(4)),
        u[:, None, ..., 0],
        u[:, None, ..., 1],
        theta[None, :, None, None, 0],
        theta[None, :, None, None, 1],
        params,
        flags,
    ).reward
    run = np.stack([r1[:, :, 0], r2[:, :, 1]], axis=2)  # (N, P, 2, A): car i's own reward

    if n_last == n:
        cont = np.zeros((n, 1, 2, n_act))
    else:
        inner = slice(None) if n_last == 0 else ~last
        xs = x_next[inner]
        m = xs.shape[0]
        xs = xs.reshape(m * 2 * n_act, 4)
        ts = np.repeat(t[inner] + dt, 2 * n_act)
        # the same candidate states for every θ pair, as fresh writable arrays (torch refuses read-only views)
        x_all = np.ascontiguousarray(np.broadcast_to(xs, (n_pairs, *xs.shape)))
        t_all = np.ascontiguousarray(np.broadcast_to(ts, (n_pairs, ts.size)))
        v = np.asarray(value_set.values(x_all, t_all), dtype=np.float64)
        if v.shape != (n_pairs, m * 2 * n_act, 2):
            raise ValueError(
                f"value_set.values returned shape {v.shape}; expected {(n_pairs, m * 2 * n_act, 2)} (P, N, 2)"
            )
        own = v.reshape(n_pairs, m, 2, n_act, 2).diagonal(axis1=2, axis2=4)  # (P, M, A, 2)
        own = own.transpose(1, 0, 3, 2)  # (M, P, 2, A)
        if n_last == 0:
            cont = own
        else:
            cont = np.empty((n, n_pairs, 2, n_act))
            cont[inner] = own
            cont[last] = 0.0
    return run + cont


_THETA_CACHE: dict[tuple[str, ...], NDArray[np.float64]] = {}


def _theta_array(names: tuple[str, ...]) -> NDArray[np.float64]:
    """(θ1, θ2) of each named pair, shape (P, 2) (cached: it runs on every decision)."""
    arr = _THETA_CACHE.get(names)
    if arr is None:
        arr = _THETA_CACHE[names] = np.array([theta_pair(p) for p in names], dtype=np.float64)
        arr.setflags(write=False)
    return arr


def greedy_action_index(q: NDArray[np.float64], planning: ArrayLike) -> NDArray[np.intp]:
    """Each car's argmax action under the θ pair it plans with (ties: first in grid order).

    Parameters
    ----------
    q : array (..., P, 2, A)
        Action values; axis -3 indexed by ``planning``.
    planning : int array (..., 2)
        θ-pair index of car 1 and car 2.

    Returns
    -------
    int array (..., 2)
        Grid index of each car's action.
    """
    q = np.asarray(q)
    plan = np.asarray(planning, dtype=np.intp)
    lead = q.shape[:-3]
    n_act = q.shape[-1]
    pick = np.broadcast_to(plan.reshape(*lead, 1, 2, 1), (*lead, 1, 2, n_act))
    chosen = np.take_along_axis(q, pick, axis=-3)[..., 0, :, :]  # (..., 2, A)
    return np.argmax(chosen, axis=-1)
