"""Rewards of the intersection game (SPEC §2), written once for env, solver and agents.

All functions are pure and batched: ``x`` has shape (..., 4) = (d1, v1, d2, v2),
``u`` shape (..., 2), ``theta`` shape (..., 2) = (θ1, θ2), broadcast together.
Rewards are maximised; units are "reward" per second for running terms.

Collision term (product over both cars, as the paper's data were made with)::

    C(x; θ) = g(d1; θ1) · g(d2; θ2),
    g(d; θ) = σ(γ(d − R/2 + θW/2)) · σ(−γ(d − R/2 − W/2 − L)),

with σ computed stably (``expit``: no overflow, accurate in both tails). Analytic first and second
derivatives are provided for the Pontryagin solver and its Jacobians.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.special import expit

from .dynamics import _as_action, state_view
from .params import DEFAULT_PARAMS, GameParams

__all__ = [
    "car_distance",
    "collision_gradient",
    "collision_hessian",
    "collision_term",
    "effort_reward",
    "physical_collision",
    "running_reward",
    "running_reward_terms",
    "sigmoid",
    "terminal_reward",
    "terminal_reward_gradient",
    "zone_factor",
]


def sigmoid(z: ArrayLike) -> NDArray[np.float64]:
    """Logistic function 1/(1 + e^−z) without overflow and accurate in both tails (``scipy.special.expit``)."""
    return expit(np.asarray(z, dtype=np.float64))


def _as_theta(theta: ArrayLike) -> NDArray[np.float64]:
    theta = np.asarray(theta, dtype=np.float64)
    if theta.ndim == 0 or theta.shape[-1] != 2:
        raise ValueError(f"theta must have shape (..., 2) as (theta1, theta2); got shape {theta.shape}")
    return theta


def _zone_parts(d: NDArray, theta: NDArray, params: GameParams) -> tuple[NDArray, NDArray]:
    g = params.sigmoid_sharpness
    s_in = sigmoid(g * (d - params.crossing + theta * params.car_width / 2.0))
    s_out = sigmoid(-g * (d - params.zone_exit))
    return s_in, s_out


def zone_factor(
    d: ArrayLike, theta: ArrayLike, params: GameParams = DEFAULT_PARAMS
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """One car's factor g(d; θ) of the collision term and its first two derivatives in d.

    Parameters
    ----------
    d : array (...)
        Front position of the car [m].
    theta : array (...)
        Its aggressiveness θ (> 0).

    Returns
    -------
    g, dg/dd [1/m], d²g/dd² [1/m²], each of shape (...).
    """
    d = np.asarray(d, dtype=np.float64)
    theta = np.asarray(theta, dtype=np.float64)
    s_in, s_out = _zone_parts(d, theta, params)
    gam = params.sigmoid_sharpness
    g = s_in * s_out
    diff = s_out - s_in
    dg = gam * g * diff
    d2g = gam * gam * g * (diff * diff - s_in * (1.0 - s_in) - s_out * (1.0 - s_out))
    return g, dg, d2g


def collision_term(x: ArrayLike, theta: ArrayLike, params: GameParams = DEFAULT_PARAMS) -> NDArray[np.float64]:
    """C(x; θ) ∈ (0, 1), shape (...): both cars inside their own danger zones."""
    d1, _, d2, _ = state_view(x)
    theta = _as_theta(theta)
    g1 = zone_factor(d1, theta[..., 0], params)[0]
    g2 = zone_factor(d2, theta[..., 1], params)[0]
    return g1 * g2


def collision_gradient(x: ArrayLike, theta: ArrayLike, params: GameParams = DEFAULT_PARAMS) -> NDArray[np.float64]:
    """∇ₓC(x; θ), shape (..., 4) [1/m]; the speed entries are zero."""
    d1, _, d2, _ = state_view(x)
    theta = _as_theta(theta)
    g1, dg1, _ = zone_factor(d1, theta[..., 0], params)
    g2, dg2, _ = zone_factor(d2, theta[..., 1], params)
    zero = np.zeros(np.broadcast_shapes(g1.shape, g2.shape))
    return np.stack(np.broadcast_arrays(dg1 * g2, zero, g1 * dg2, zero), axis=-1)


def collision_hessian(x: ArrayLike, theta: ArrayLike, params: GameParams = DEFAULT_PARAMS) -> NDArray[np.float64]:
    """∇ₓ²C(x; θ), shape (..., 4, 4) [1/m²]; only the (d1, d2) block is non-zero."""
    d1, _, d2, _ = state_view(x)
    theta = _as_theta(theta)
    g1, dg1, d2g1 = zone_factor(d1, theta[..., 0], params)
    g2, dg2, d2g2 = zone_factor(d2, theta[..., 1], params)
    shape = np.broadcast_shapes(g1.shape, g2.shape)
    hess = np.zeros((*shape, 4, 4))
    hess[..., 0, 0] = d2g1 * g2
    hess[..., 0, 2] = hess[..., 2, 0] = dg1 * dg2
    hess[..., 2, 2] = g1 * d2g2
    return hess


def effort_reward(u: ArrayLike) -> NDArray[np.float64]:
    """Effort term −uᵢ² of each car, shape (..., 2) [reward/s]."""
    u = _as_action(u)
    return -(u * u)


def running_reward_terms(
    x: ArrayLike, u: ArrayLike, theta: ArrayLike, params: GameParams = DEFAULT_PARAMS
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """The two named terms of f: effort (..., 2) and collision (...) = −b·C, per second."""
    return effort_reward(u), -params.collision_weight * collision_term(x, theta, params)


def running_reward(
    x: ArrayLike, u: ArrayLike, theta: ArrayLike, params: GameParams = DEFAULT_PARAMS
) -> NDArray[np.float64]:
    """fᵢ(x, u; θ) = −uᵢ² − b·C(x; θ) of both cars, shape (..., 2) [reward/s]."""
    effort, collision = running_reward_terms(x, u, theta, params)
    return effort + collision[..., None]


def terminal_reward(x: ArrayLike, params: GameParams = DEFAULT_PARAMS) -> NDArray[np.float64]:
    """cᵢ(x) = α·dᵢ − (vᵢ − v_ref)² of both cars, shape (..., 2)."""
    d1, v1, d2, v2 = state_view(x)
    a, vr = params.progress_weight, params.v_ref
    return np.stack([a * d1 - (v1 - vr) ** 2, a * d2 - (v2 - vr) ** 2], axis=-1)


def terminal_reward_gradient(x: ArrayLike, params: GameParams = DEFAULT_PARAMS) -> NDArray[np.float64]:
    """∇ₓcᵢ(x), shape (..., 2, 4): row i is car i's terminal co-state λᵢ(T)."""
    d1, v1, _, v2 = state_view(x)
    shape = d1.shape
    grad = np.zeros((*shape, 2, 4))
    grad[..., 0, 0] = params.progress_weight
    grad[..., 0, 1] = -2.0 * (v1 - params.v_ref)
    grad[..., 1, 2] = params.progress_weight
    grad[..., 1, 3] = -2.0 * (v2 - params.v_ref)
    return grad


def car_distance(x: ArrayLike, params: GameParams = DEFAULT_PARAMS) -> NDArray[np.float64]:
    """Euclidean distance between the two car bodies, shape (...) [m]; 0 when they overlap.

    Car 1 drives along the x axis and car 2 along the y axis, the crossing square
    [−W/2, W/2]² at the origin; a car with front at d occupies [d − R/2 − L, d − R/2]
    along its road and [−W/2, W/2] across it.
    """
    d1, _, d2, _ = state_view(x)
    half_w = params.car_width / 2.0

    def gap(d: NDArray) -> NDArray:
        front = d - params.crossing
        rear = front - params.car_length
        return np.maximum(0.0, np.maximum(rear - half_w, -half_w - front))

    return np.hypot(gap(d1), gap(d2))


def physical_collision(x: ArrayLike, params: GameParams = DEFAULT_PARAMS) -> NDArray[np.bool_]:
    """True where both fronts are inside [R/2 − W/2, R/2 + W/2 + L] at once, shape (...)."""
    d1, _, d2, _ = state_view(x)
    lo, hi = params.physical_zone
    return (d1 >= lo) & (d1 <= hi) & (d2 >= lo) & (d2 <= hi)
