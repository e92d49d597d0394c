"""The game's structure that more than one part of the project needs, written once.

- :func:`swap_state` / :data:`SWAP`: the cars' names swapped (the game is symmetric under it);
- :func:`symmetric_tie`: a symmetric instance (θ1 = θ2, d1 = d2, v1 = v2), where the two
  mirror-image equilibria are equally valid;
- :func:`first_to_zone`: who goes first along a trajectory, with one tie convention.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .dynamics import D1, D2, V1, V2
from .params import DEFAULT_PARAMS, GameParams

__all__ = ["SWAP", "first_to_zone", "swap_state", "symmetric_tie"]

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
