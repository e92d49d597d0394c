"""The gradient of the equilibrium value, which in this game is not the co-state.

Pontryagin's co-state λ_i(t) is the sensitivity of car i's payoff to the state *with both control
trajectories held* (the envelope theorem over car i's own control). The equilibrium value
V_i(x) = J_i(x; u_i*(x), u_j*(x)) also moves because the other car's equilibrium plan u_j*(x) moves
with x, and u_j enters J_i through the collision term:

    ∇ₓV_i = λ_i + ∫ (∂J_i/∂u_j(s)) ∂u_j*(s)/∂x ds,

so ∇ₓV_i = λ_i only where the other car's plan does not react (no interaction left). Decisions made
with one-step action values Q_i = r_i + V_i(x⁺) compare values at neighbouring states, i.e. they use
∇ₓV_i, not λ_i. :func:`value_gradient` computes ∇ₓV_i along an equilibrium trajectory: the equilibria
from x0 ± δ·e_k (k = 1…4) are continued from the given one (each converges in a Newton step or two),
their values and states at every time t give D(t) = ∂V(t)/∂x0 (2, 4) and S(t) = ∂x(t)/∂x0 (4, 4) by
central differences, and ∇ₓV(x(t), t) = D(t) S(t)⁻¹ (the continuation of an open-loop equilibrium
from x(t) is the equilibrium of the rest of the game, so V(t) along each neighbour is the value at
its own x(t)).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ..params import DEFAULT_PARAMS, GameParams
from .bvp import N_BVP, NashBVP, full_solution
from .solver import SolverSettings, bvp_stage, dense_mesh, solve_guess, zone_events

__all__ = ["DEFAULT_DELTA", "value_gradient"]

DEFAULT_DELTA = 0.01
"""Central-difference step in every component of x0 [m, m/s] (results agree to ~1e-3 for 0.001–0.05)."""

_MAX_NODES = 20000


def _bvp_guess(
    t: NDArray, x: NDArray, costate: NDArray, theta: tuple[float, float], settings: SolverSettings, params: GameParams
) -> tuple[NDArray, NDArray]:
    """Mesh (m,) and BVP state (8, m) interpolated from a trajectory, with dense nodes at the zone crossings."""
    own = np.stack([costate[:, 0, 0], costate[:, 0, 1], costate[:, 1, 2], costate[:, 1, 3]], axis=-1)
    rows = np.concatenate([x, own], axis=-1)  # (m, 8) in BVP order
    mesh = np.union1d(t, dense_mesh(zone_events(t, x, theta, params), settings, params))
    mesh = mesh[np.concatenate([[True], np.diff(mesh) > 1e-9])]
    y = np.stack([np.interp(mesh, t, rows[:, r]) for r in range(N_BVP)])
    return mesh, y


def value_gradient(
    x0: ArrayLike,
    theta: tuple[float, float],
    t: ArrayLike,
    x: ArrayLike,
    costate: ArrayLike,
    t_eval: ArrayLike | None = None,
    params: GameParams = DEFAULT_PARAMS,
    settings: SolverSettings | None = None,
    delta: float = DEFAULT_DELTA,
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """∇ₓV_i along the equilibrium from ``x0`` given by a trajectory of it (a :class:`NashResult` or a data case).

    Parameters
    ----------
    x0 : array (4,)
        Start state [m, m/s]; the game runs for ``params.horizon`` from it (t = 0 at x0).
    theta : (θ1, θ2)
    t : array (m,)
        Times of the trajectory [s], increasing from 0 to ``params.horizon``.
    x : array (m, 4); costate : array (m, 2, 4)
        State and co-states (row i = λ_i) of the equilibrium at ``t``: the guess it is re-solved from.
    t_eval : array (n,), optional
        Times at which to return the gradient (default ``t``).
    delta : float
        Central-difference step in each component of x0.

    Returns
    -------
    gradient : array (n, 2, 4)
        Row i = ∇ₓV_i(x(t), t) at ``t_eval``; all NaN when a BVP did not converge.
    value : array (n, 2)
        V_i of the re-solved equilibrium at ``t_eval`` (compare with the trajectory's to check that the
        same equilibrium was found).
    """
    settings = settings or SolverSettings()
    x0 = np.asarray(x0, dtype=np.float64)
    t = np.asarray(t, dtype=np.float64)
    x = np.asarray(x, dtype=np.float64)
    costate = np.asarray(costate, dtype=np.float64)
    t_eval = t if t_eval is None else np.asarray(t_eval, dtype=np.float64)
    if x0.shape != (4,) or not np.all(np.isfinite(x0)):
        raise ValueError(f"x0 must be 4 finite numbers (d1, v1, d2, v2); got {x0!r}")
    m = t.shape[0]
    if t.ndim != 1 or m < 2 or x.shape != (m, 4) or costate.shape != (m, 2, 4):
        raise ValueError(
            f"t (m,), x (m, 4), costate (m, 2, 4) with m ≥ 2 expected (got {t.shape}, {x.shape}, {costate.shape})"
        )
    if abs(t[0]) > 1e-6 or abs(t[-1] - params.horizon) > 1e-6 or np.any(np.diff(t) <= 0):
        raise ValueError(f"t must increase from 0 to the horizon {params.horizon} s (got {t[0]} … {t[-1]})")
    t = t.copy()
    t[0], t[-1] = 0.0, params.horizon  # float32 data: the ends within 1e-6
    if not (np.isfinite(delta) and delta > 0):
        raise ValueError(f"delta must be a finite number > 0 (got {delta})")
    theta = (float(theta[0]), float(theta[1]))
    n = t_eval.shape[0]
    nan = np.full((n, 2, 4), np.nan), np.full((n, 2), np.nan)
    fine = np.linspace(0.0, params.horizon, settings.n_fine)

    mesh, y = _bvp_guess(t, x, costate, theta, settings, params)
    base, _ = solve_guess(NashBVP(x0, theta, params), mesh, y, settings)
    if base is None:
        return nan

    def sample(prob: NashBVP, res) -> tuple[NDArray, NDArray]:
        full = full_solution(prob, fine, res.sol(fine))
        value = np.stack([np.interp(t_eval, fine, full["value"][:, i]) for i in range(2)], axis=-1)
        return res.sol(t_eval)[0:4].T, value

    def solve(start: NDArray) -> tuple[NDArray, NDArray] | None:
        prob = NashBVP(start, theta, params)
        res = bvp_stage(prob, base.x, base.y, settings, _MAX_NODES)  # warm start: a Newton step or two
        return sample(prob, res) if res.status == 0 else None

    centre = sample(NashBVP(x0, theta, params), base)
    d_value = np.empty((n, 2, 4))
    d_state = np.empty((n, 4, 4))
    for k in range(4):
        step = np.zeros(4)
        step[k] = delta
        plus, minus = solve(x0 + step), solve(x0 - step)
        if plus is None or minus is None:
            return nan
        d_state[:, :, k] = (plus[0] - minus[0]) / (2 * delta)
        d_value[:, :, k] = (plus[1] - minus[1]) / (2 * delta)
    return np.einsum("nik,nkj->nij", d_value, np.linalg.inv(d_state)), centre[1]
