"""Double-integrator dynamics of the two cars, batched over any leading shape.

Joint state ``x = (d1, v1, d2, v2)`` (positions [m] along each car's own road,
speeds [m/s]); joint action ``u = (u1, u2)`` (accelerations [m/s²]).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .params import DEFAULT_PARAMS, GameParams

__all__ = [
    "D1",
    "D2",
    "V1",
    "V2",
    "StateView",
    "car_step",
    "car_trajectory",
    "clip_action",
    "clip_scalar",
    "make_state",
    "state_view",
    "step",
]

D1, V1, D2, V2 = 0, 1, 2, 3
"""Indices of the joint state vector."""


class StateView(NamedTuple):
    """Named views of a joint state array of shape (..., 4)."""

    d1: NDArray[np.float64]
    v1: NDArray[np.float64]
    d2: NDArray[np.float64]
    v2: NDArray[np.float64]


def as_state(x: ArrayLike) -> NDArray[np.float64]:
    """``x`` as a float64 joint state (..., 4), or a ``ValueError`` naming the shape expected."""
    x = np.asarray(x, dtype=np.float64)
    if x.ndim == 0 or x.shape[-1] != 4:
        raise ValueError(f"joint state must have shape (..., 4) as (d1, v1, d2, v2); got shape {x.shape}")
    return x


def as_action(u: ArrayLike) -> NDArray[np.float64]:
    """``u`` as float64 joint accelerations (..., 2), or a ``ValueError`` naming the shape expected."""
    u = np.asarray(u, dtype=np.float64)
    if u.ndim == 0 or u.shape[-1] != 2:
        raise ValueError(f"joint action must have shape (..., 2) as (u1, u2); got shape {u.shape}")
    return u


def state_view(x: ArrayLike) -> StateView:
    """Split ``x`` of shape (..., 4) into named views ``(d1, v1, d2, v2)`` of shape (...)."""
    x = as_state(x)
    return StateView(x[..., D1], x[..., V1], x[..., D2], x[..., V2])


def make_state(d1: ArrayLike, v1: ArrayLike, d2: ArrayLike, v2: ArrayLike) -> NDArray[np.float64]:
    """Stack broadcastable components into a joint state of shape (..., 4)."""
    return np.stack(np.broadcast_arrays(*(np.asarray(a, dtype=np.float64) for a in (d1, v1, d2, v2))), axis=-1)


def clip_action(u: ArrayLike, params: GameParams = DEFAULT_PARAMS) -> NDArray[np.float64]:
    """Project accelerations onto the admissible set [u_min, u_max] (any shape) [m/s²]; NaN stays NaN."""
    u = np.asarray(u, dtype=np.float64)
    if u.ndim == 1 and u.shape[0] <= 4:  # one joint action: Python floats are a few times faster than np.clip
        return np.array([clip_scalar(a, params) for a in u.tolist()])
    return np.clip(u, params.u_min, params.u_max)


def clip_scalar(u: float, params: GameParams = DEFAULT_PARAMS) -> float:
    """:func:`clip_action` of one acceleration given as a Python float [m/s²]; NaN stays NaN."""
    return min(max(u, params.u_min), params.u_max)


def step(x: ArrayLike, u: ArrayLike, dt: float) -> NDArray[np.float64]:
    """Exact zero-order-hold step of both cars.

    Parameters
    ----------
    x : array (..., 4)
        Joint state (d1, v1, d2, v2) [m, m/s].
    u : array (..., 2)
        Accelerations (u1, u2) held constant over the step [m/s²]; broadcast against ``x``.
    dt : float
        Step length [s].

    Returns
    -------
    array (..., 4)
        ``d' = d + v·dt + u·dt²/2``, ``v' = v + u·dt``.
    """
    x = as_state(x)
    u = as_action(u)
    if x.ndim == 1 and u.ndim == 1:  # one joint state: Python floats avoid ~10 numpy calls on 2-vectors
        d1, v1, d2, v2 = x.tolist()
        u1, u2 = u.tolist()
        return np.array([*car_step(d1, v1, u1, dt), *car_step(d2, v2, u2, dt)])
    d1, v1, d2, v2 = state_view(x)
    nd1, nv1 = car_step(d1, v1, u[..., 0], dt)
    nd2, nv2 = car_step(d2, v2, u[..., 1], dt)
    return make_state(nd1, nv1, nd2, nv2)


def car_step(d, v, u, dt: float):
    """Exact zero-order-hold step of one car: ``(d + v·dt + u·dt²/2, v + u·dt)``.

    The one formula behind :func:`step`; takes Python floats (the environment's fast path,
    no numpy overhead) or broadcastable arrays [m, m/s, m/s², s].
    """
    return d + v * dt + u * (0.5 * dt * dt), v + u * dt


def car_trajectory(
    d0: float, v0: float, u: ArrayLike, dt: ArrayLike
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Exact zero-order-hold trajectory of one car under a control sequence (:func:`car_step`, accumulated).

    Parameters
    ----------
    d0, v0 : float
        Initial position [m] and speed [m/s].
    u : array (N,)
        Accelerations held over the N steps [m/s²].
    dt : float or array (N,)
        Step lengths [s] (a non-uniform grid is allowed).

    Returns
    -------
    d, v : arrays (N + 1,)
        Positions and speeds at the N + 1 grid times.
    """
    u = np.asarray(u, dtype=np.float64)
    if u.ndim != 1:
        raise ValueError(f"u must be a 1-D control sequence (N,); got shape {u.shape}")
    dt = np.broadcast_to(np.asarray(dt, dtype=np.float64), u.shape)
    _, dv = car_step(0.0, 0.0, u, dt)
    v = v0 + np.concatenate([[0.0], np.cumsum(dv)])
    dd, _ = car_step(0.0, v[:-1], u, dt)
    return d0 + np.concatenate([[0.0], np.cumsum(dd)]), v
