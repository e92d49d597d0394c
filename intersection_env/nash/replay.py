"""What the environment pays an equilibrium: its controls replayed on the env's step grid."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from ..dynamics import V1, V2
from ..game import check_reward_mode, episode_return
from ..params import DEFAULT_PARAMS, GameParams
from .bvp import controls_from_costates

__all__ = ["replay_return"]


def replay_return(
    t: NDArray,
    costate: NDArray,
    x0: NDArray,
    theta: tuple[float, float],
    params: GameParams = DEFAULT_PARAMS,
    substeps: int = 20,
    reward_mode: str = "sampled",
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """What the environment pays an equilibrium: its controls replayed on the env's step grid.

    The equilibrium control u*(t) = clip(λ_i[v_i]/2) is averaged over each env step
    [k·dt, (k+1)·dt] (``substeps`` + 1 trapezoid points, linear interpolation on ``t``), held over
    the step, and scored by the game's core exactly like the env
    (:func:`intersection_env.game.episode_return`): with ``reward_mode="sampled"``
    r_k = dt·f_i(x_k, u_k) for k = 0..n_steps−1 plus c_i(x_n). This is the like-for-like reference
    for a closed-loop return; it differs from the BVP's V_i(0) mostly by the left-point quadrature of
    the collision term, whose sigmoid edges (width 1/γ = 0.1 m, ~6 ms at 18 m/s) are far shorter
    than dt. ``reward_mode="integrated"`` integrates f over each step instead; what is left is
    the hold of the controls.

    Parameters
    ----------
    t : array (M,)
        Solution times [s], increasing, covering [0, T].
    costate : array (M, 2, 4)
        Both cars' co-states at ``t`` (row i = λ_i); the controls use λ1[v1] and λ2[v2].
    x0 : array (4,)
        Initial joint state.
    theta : (θ1, θ2)
    params : GameParams
        Its ``dt`` and ``n_steps`` define the replay grid.
    substeps : int
        Trapezoid intervals per step of the control average.
    reward_mode : "sampled" or "integrated"

    Returns
    -------
    returns : array (2,)
        Both cars' env returns (reward-to-go from t = 0).
    states : array (n_steps + 1, 4)
        The replayed states at the env's step times.
    """
    t = np.asarray(t, dtype=np.float64)
    costate = np.asarray(costate, dtype=np.float64)
    if t.ndim != 1 or costate.shape != (t.size, 2, 4):
        raise ValueError(f"t must have shape (M,) and costate (M, 2, 4); got {t.shape} and {costate.shape}")
    if np.any(np.diff(t) < 0):
        raise ValueError("t must be non-decreasing")
    if t[0] > 1e-9 or t[-1] < params.horizon - 1e-9:
        raise ValueError(f"t must cover [0, T] = [0, {params.horizon:g}] s; got [{t[0]:g}, {t[-1]:g}]")
    check_reward_mode(reward_mode)
    u_star = controls_from_costates(np.stack([costate[:, 0, V1], costate[:, 1, V2]], axis=-1), params)
    frac = np.linspace(0.0, 1.0, substeps + 1)
    weights = np.full(substeps + 1, 1.0 / substeps)
    weights[[0, -1]] *= 0.5
    ts = (np.arange(params.n_steps)[:, None] + frac) * params.dt  # (n_steps, substeps + 1)
    u = np.stack([np.interp(ts, t, u_star[:, i]) @ weights for i in range(2)], axis=-1)  # (n_steps, 2)
    episode = episode_return(
        np.asarray(x0, dtype=np.float64), u, np.asarray(theta, dtype=np.float64), params, reward_mode
    )
    return episode.returns, episode.states
