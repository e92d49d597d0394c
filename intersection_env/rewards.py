"""Rewards of the intersection game, written once for env, solver and agents.

All functions are pure and batched: ``x`` has shape (..., 4) = (d1, v1, d2, v2),
``u`` shape (..., 2), ``theta`` shape (..., 2) = (θ1, θ2), broadcast together.
Rewards are maximised; units are "reward" per second for running terms.

Collision term (product over both cars, as the paper's data were made with)::

    C(x; θ) = g(d1; θ1) · g(d2; θ2),
    g(d; θ) = σ(γ(d − R/2 + θW/2)) · σ(−γ(d − R/2 − W/2 − L)),

with σ computed stably (``expit``: no overflow, accurate in both tails). Analytic first and second
derivatives are provided for the Pontryagin solver and its Jacobians.

The ``*_scalar`` functions take one state as Python floats (the environment's per-step fast
path); they run the same formula code as the batched functions, so there is no second copy.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.special import expit

from .dynamics import as_action, as_state, state_view
from .params import DEFAULT_PARAMS, GameParams

__all__ = [
    "SIGMOID_ONE",
    "both_in_physical_zone",
    "car_distance",
    "car_distance_scalar",
    "car_terminal_reward",
    "collision_gradient",
    "collision_hessian",
    "collision_term",
    "collision_term_scalar",
    "crossing_gap",
    "effort_reward",
    "physical_collision",
    "physical_collision_scalar",
    "running_reward",
    "running_reward_terms",
    "running_reward_terms_scalar",
    "sigmoid",
    "sigmoid_rows",
    "terminal_reward",
    "terminal_reward_gradient",
    "terminal_reward_scalar",
    "zone_factor",
]


def sigmoid(z: ArrayLike) -> NDArray[np.float64]:
    """Logistic function 1/(1 + e^−z) without overflow and accurate in both tails (``scipy.special.expit``)."""
    return expit(np.asarray(z, dtype=np.float64))


SIGMOID_ONE = 37.0
"""Above this z, 1/(1 + e^−z) rounds to exactly 1 (e^−37 < 2^−53, half an ulp of 1)."""


def sigmoid_rows(z: NDArray[np.float64]) -> NDArray[np.float64]:
    """:func:`sigmoid` of a 1-D float64 array, bit for bit, computing e^−z only where z ≤ :data:`SIGMOID_ONE`.

    The vectorised env's path: in most states one of each car's two zone sigmoids is exactly 1 for most
    games (before the zone the exit one, after it the entry one), and libm's exp is its costliest part."""
    live = ~(z > SIGMOID_ONE)  # NaN stays live (and NaN)
    if 2 * np.count_nonzero(live) > z.size:  # mostly live: indexing would cost more than it saves
        return expit(z)
    out = np.ones(z.shape)
    idx = np.flatnonzero(live)
    out[idx] = expit(z[idx])
    return out


def sigmoid_float(z: float) -> float:
    """:func:`sigmoid` of a Python float: the same formula 1/(1 + e^−z) as ``expit``, without numpy overhead."""
    try:
        return 1.0 / (1.0 + math.exp(-z))
    except OverflowError:  # e^−z > 1.8e308: the true value is below 1e-308, as expit returns
        return 0.0


def _as_theta(theta: ArrayLike) -> NDArray[np.float64]:
    theta = np.asarray(theta, dtype=np.float64)
    if theta.ndim == 0 or theta.shape[-1] != 2:
        raise ValueError(f"theta must have shape (..., 2) as (theta1, theta2); got shape {theta.shape}")
    return theta


# The formulas below are written once and run on Python floats (the *_scalar functions, the
# environment's fast path: a step costs a few µs instead of tens) or on arrays (the batched API).


def zone_constants(params: GameParams) -> tuple[float, float, float, float]:
    """(γ, R/2, W/2, R/2 + W/2 + L) read once: GameParams' derived values are properties."""
    return params.sigmoid_sharpness, params.crossing, params.car_width / 2.0, params.zone_exit


def zone_parts(d, theta, consts: tuple[float, float, float, float], sig: Callable = sigmoid):
    """The two sigmoids of g(d; θ) = σ(γ(d − R/2 + θW/2))·σ(−γ(d − R/2 − W/2 − L))."""
    gam, crossing, half_w, zone_exit = consts
    return sig(gam * (d - crossing + theta * half_w)), sig(-gam * (d - zone_exit))


def collision_core(d1, d2, theta1, theta2, params: GameParams, sig: Callable = sigmoid):
    """C = g(d1; θ1)·g(d2; θ2)."""
    consts = zone_constants(params)
    s1_in, s1_out = zone_parts(d1, theta1, consts, sig)
    s2_in, s2_out = zone_parts(d2, theta2, consts, sig)
    return (s1_in * s1_out) * (s2_in * s2_out)


def _effort(u):
    """Effort term −u² of one car."""
    return -(u * u)


def car_terminal_reward(d, v, params: GameParams = DEFAULT_PARAMS):
    """c = α·d − (v − v_ref)² of one car, floats or arrays (the formula behind :func:`terminal_reward`)."""
    dv = v - params.v_ref
    return params.progress_weight * d - dv * dv  # dv·dv, not dv**2: for floats ** is libm pow, a different rounding


def crossing_gap(d, params: GameParams, maximum: Callable):
    """Distance [m] from a car's body to the crossing square along its road; 0 while it overlaps the square."""
    half_w = params.car_width / 2.0
    front = d - params.crossing
    rear = front - params.car_length
    return maximum(0.0, maximum(rear - half_w, -half_w - front))


def body_distance(gap1, gap2, sqrt: Callable):
    """√(gap1² + gap2²) [m]: the distance between the car bodies from their :func:`crossing_gap` s (floats or arrays).

    Each square, the sum and the root are correctly rounded (IEEE 754), so floats (``math.sqrt``) and arrays
    (``np.sqrt``) give the same bits, which ``math.hypot`` and ``np.hypot`` do not; within 2 ulp of the exact
    distance (gaps are far from the overflow and underflow ranges)."""
    return sqrt(gap1 * gap1 + gap2 * gap2)


def both_in_physical_zone(d1, d2, params: GameParams):
    """Whether both cars' positions [m] lie in the physical collision box (floats or arrays)."""
    lo, hi = params.physical_zone
    return (d1 >= lo) & (d1 <= hi) & (d2 >= lo) & (d2 <= hi)


def collision_term_scalar(
    d1: float, d2: float, theta1: float, theta2: float, params: GameParams = DEFAULT_PARAMS
) -> float:
    """:func:`collision_term` of one state given as Python floats (positions [m], θ > 0)."""
    return collision_core(d1, d2, theta1, theta2, params, sigmoid_float)


def running_reward_terms_scalar(
    d1: float, d2: float, u1: float, u2: float, theta1: float, theta2: float, params: GameParams = DEFAULT_PARAMS
) -> tuple[float, float, float]:
    """:func:`running_reward_terms` of one state as Python floats: (effort1, effort2, collision) per second."""
    collision = -params.collision_weight * collision_core(d1, d2, theta1, theta2, params, sigmoid_float)
    return _effort(u1), _effort(u2), collision


def terminal_reward_scalar(
    d1: float, v1: float, d2: float, v2: float, params: GameParams = DEFAULT_PARAMS
) -> tuple[float, float]:
    """:func:`terminal_reward` of one state as Python floats: (c1, c2)."""
    return car_terminal_reward(d1, v1, params), car_terminal_reward(d2, v2, params)


def car_distance_scalar(d1: float, d2: float, params: GameParams = DEFAULT_PARAMS) -> float:
    """:func:`car_distance` of one state given as Python floats [m]."""
    return body_distance(crossing_gap(d1, params, max), crossing_gap(d2, params, max), math.sqrt)


def physical_collision_scalar(d1: float, d2: float, params: GameParams = DEFAULT_PARAMS) -> bool:
    """:func:`physical_collision` of one state given as Python floats."""
    return bool(both_in_physical_zone(d1, d2, params))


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
    s_in, s_out = zone_parts(d, theta, zone_constants(params))
    gam = params.sigmoid_sharpness
    g = s_in * s_out
    diff = s_out - s_in
    dg = gam * g * diff
    d2g = gam * gam * g * (diff * diff - s_in * (1.0 - s_in) - s_out * (1.0 - s_out))
    return g, dg, d2g


def collision_term(x: ArrayLike, theta: ArrayLike, params: GameParams = DEFAULT_PARAMS) -> NDArray[np.float64]:
    """C(x; θ) ∈ [0, 1], shape (...): both cars inside their own danger zones."""
    x = as_state(x)
    theta = _as_theta(theta)
    if x.ndim == 1 and theta.ndim == 1:  # one state: the float kernel is several times faster
        d1, _, d2, _ = x.tolist()
        return np.float64(collision_term_scalar(d1, d2, *theta.tolist(), params))
    d1, _, d2, _ = state_view(x)
    return collision_core(d1, d2, theta[..., 0], theta[..., 1], params)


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
    return _effort(as_action(u))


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
    return np.stack([car_terminal_reward(d1, v1, params), car_terminal_reward(d2, v2, params)], axis=-1)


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
    x = as_state(x)
    if x.ndim == 1:
        d1, _, d2, _ = x.tolist()
        return np.float64(car_distance_scalar(d1, d2, params))
    d1, _, d2, _ = state_view(x)
    return body_distance(crossing_gap(d1, params, np.maximum), crossing_gap(d2, params, np.maximum), np.sqrt)


def physical_collision(x: ArrayLike, params: GameParams = DEFAULT_PARAMS) -> NDArray[np.bool_]:
    """True where both fronts are inside [R/2 − W/2, R/2 + W/2 + L] at once, shape (...)."""
    x = as_state(x)
    if x.ndim == 1:
        d1, _, d2, _ = x.tolist()
        return np.bool_(physical_collision_scalar(d1, d2, params))
    d1, _, d2, _ = state_view(x)
    return both_in_physical_zone(d1, d2, params)
