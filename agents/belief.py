"""The common belief over both cars' β and the estimates drawn from it (paper Sec. III-A).

Pure, batched functions (any leading shape ``...``) used by both the policy objects
(:mod:`agents.policies`) and the batched rollout engine (:mod:`agents.rollout`), so
there is one implementation. A belief is kept in log space as a table ``log_p`` of shape
(..., 4, 4): rows car 1's β, columns car 2's β, order :data:`agents.hypotheses.BETAS` (with another
:class:`agents.hypotheses.HypothesisSet`, (..., B, B) in its order: every function reads B from the table and
takes the set's rationalities as ``lambdas``).

One step of the update (Alg. 1, line 5), after both cars took actions u at state x:

1. ε-mixing with the prior, in probability space but computed in log space:
   ``p ← (1 − ε)·p + ε·p0`` via ``logaddexp`` (so no hypothesis with p0 > 0 dies);
2. Bayes: ``p(β) ∝ p(β) · Π_i softmax_a(λ_i·Q_i(x, t, (a, u†_j); θ(β)))[u_i]``,
   with λ_i, θ(β) read from the cell's hypotheses and u†_j the other's previous action.

Q tables passed here have θ pairs along an axis in :data:`intersection_env.THETA_PAIRS`
order (see :func:`agents.q_values.reorder_pairs`). Observed actions are passed as grid
indices; an action that is not on the grid (e.g. from a continuous learner) is mapped to
the *nearest* grid action by :func:`nearest_grid_index` before it enters the likelihood.
"""

from __future__ import annotations

import math
from functools import lru_cache

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.special import log_ndtr

from .hypotheses import LAMBDA_GRID, HypothesisSet, hypothesis_set

__all__ = [
    "Belief",
    "action_log_likelihood",
    "bayes_update",
    "costate_log_likelihood",
    "empathetic_estimate",
    "joint_argmax",
    "joint_cells",
    "log_ndtr_difference",
    "log_prior",
    "marginals",
    "mix_with_prior",
    "nearest_grid_index",
    "nonempathetic_estimate",
    "normalize_log",
    "probabilities",
    "update_log_belief",
]

DEFAULT_EPSILON = 0.05
"""ε of the mixing step: the weight of the prior mixed back in before each Bayes update."""


def log_prior(spec: str | ArrayLike, hypotheses: HypothesisSet | None = None) -> NDArray[np.float64]:
    """log p0 of a prior spec (``"na"``, ``"a"`` or a valid table; any name of
    :meth:`agents.hypotheses.HypothesisSet.prior` with ``hypotheses``), shape (B, B); log 0 = −inf."""
    with np.errstate(divide="ignore"):
        return np.log(hypothesis_set(hypotheses).prior(spec))


def _check_epsilon(epsilon: float) -> float:
    epsilon = float(epsilon)
    if not 0.0 <= epsilon <= 1.0:
        raise ValueError(f"epsilon must be in [0, 1] (got {epsilon})")
    return epsilon


def normalize_log(log_p: NDArray[np.float64]) -> NDArray[np.float64]:
    """Shift a log table (..., B, B) so that its probabilities sum to 1."""
    flat = log_p.reshape(*log_p.shape[:-2], log_p.shape[-2] * log_p.shape[-1])
    m = flat.max(axis=-1, keepdims=True)
    lse = m + np.log(np.exp(flat - m).sum(axis=-1, keepdims=True))
    return (flat - lse).reshape(log_p.shape)


def probabilities(log_p: NDArray[np.float64]) -> NDArray[np.float64]:
    """Probabilities p = exp(log_p), shape (..., B, B)."""
    return np.exp(log_p)


@lru_cache(maxsize=64)
def _mix_weights(epsilon: float) -> tuple[float, float]:
    """(log(1 − ε), log ε), −inf allowed at the ends (cached: it runs on every update)."""
    epsilon = _check_epsilon(epsilon)
    with np.errstate(divide="ignore"):
        return float(np.log1p(-epsilon)), float(np.log(epsilon))


def mix_with_prior(log_p: NDArray[np.float64], log_p0: NDArray[np.float64], epsilon: float) -> NDArray[np.float64]:
    """log of ``(1 − ε)·p + ε·p0``, shape (..., B, B); ``log_p0`` broadcasts against ``log_p``."""
    keep, fresh = _mix_weights(epsilon)
    return np.logaddexp(keep + np.asarray(log_p, dtype=np.float64), fresh + np.asarray(log_p0, dtype=np.float64))


def action_log_likelihood(
    q: NDArray[np.float64], action_index: ArrayLike, lambdas: ArrayLike = LAMBDA_GRID
) -> NDArray[np.float64]:
    """log p(u1, u2 | x; β1, β2) of observed actions for every joint hypothesis.

    Parameters
    ----------
    q : array (..., T², 2, A)
        Q_i(x, t, (a, u†_j); θ) at the state where the actions were taken; axis -3 is the
        θ pair in the hypothesis set's order (``THETA_PAIRS`` for the paper's), axis -2 the car, axis -1 the
        candidate action.
    action_index : int array (..., 2)
        Grid indices of the actions the two cars took.
    lambdas : array (L,)
        The hypotheses' rationalities (default the paper's (0.1, 0.5)).

    Returns
    -------
    array (..., B, B)
        Sum of both cars' Boltzmann log-likelihoods λ_i·Q_i[u_i] − log Σ_a exp(λ_i·Q_i[a]),
        indexed (β1, β2), B = T·L.
    """
    q = np.asarray(q, dtype=np.float64)
    lam = np.asarray(lambdas, dtype=np.float64)
    lead = q.shape[:-3]
    n_act = q.shape[-1]
    n_theta = _n_theta(q.shape[-3])
    qf = q.reshape(-1, n_theta * n_theta, 2, n_act)
    n = qf.shape[0]
    idx = np.asarray(action_index, dtype=np.intp).reshape(n, 2)
    # log Σ_a exp(λ·Q) per (θ1, θ2, car, λ), shifted by the max for stability
    z = qf.reshape(n, n_theta, n_theta, 2, 1, n_act) * lam[:, None]
    m = z.max(axis=-1)
    lse = m + np.log(np.exp(z - m[..., None]).sum(axis=-1))  # (N, θ1, θ2, car, λ)
    taken = qf[np.arange(n)[:, None], :, _CARS, idx]  # (N, car, pair): Q of the action each car took
    ll = taken.reshape(n, 2, n_theta, n_theta, 1) * lam - lse.transpose(0, 3, 1, 2, 4)  # (N, car, θ1, θ2, λ)
    b = n_theta * lam.size
    return joint_cells(ll).reshape(*lead, b, b)


def _n_theta(n_pairs: int) -> int:
    """T of a table with T² θ pairs, or a ValueError."""
    n_theta = math.isqrt(n_pairs)
    if n_theta * n_theta != n_pairs:
        raise ValueError(f"a table's θ-pair axis must hold T² pairs of a hypothesis set (got {n_pairs})")
    return n_theta


def joint_cells(ll: NDArray[np.float64]) -> NDArray[np.float64]:
    """Both cars' log-likelihood terms ``ll`` (N, car, θ1, θ2, λ) as one table (N, B, B) over (β1, β2).

    Cell (b1, b2) = ((θ1, λ1), (θ2, λ2)) adds car 1's term under (θ1, θ2, λ1) and car 2's under (θ1, θ2, λ2).
    """
    n, _, n_theta, _, n_lam = ll.shape
    joint = ll[:, 0].transpose(0, 1, 3, 2)[..., None] + ll[:, 1][:, :, None]
    return joint.reshape(n, n_theta * n_lam, n_theta * n_lam)


def costate_log_likelihood(
    lam: ArrayLike, u: ArrayLike, dt: float, u_min: float, u_max: float, lambdas: ArrayLike = LAMBDA_GRID
) -> NDArray[np.float64]:
    """log p(u1, u2 | x; β1, β2) of continuous actions under the ``"costate"`` rule, for every joint hypothesis.

    The rule maximises Hᵢ(u) = dt·(λ̂ᵢ[vᵢ]·u − u²) over [u_min, u_max]; its Boltzmann model exp(λᵢ·Hᵢ(u)) is the
    Gaussian of mean λ̂ᵢ[vᵢ]/2 and variance 1/(2·λᵢ·dt) truncated to [u_min, u_max], whose log density is taken.

    Parameters
    ----------
    lam : array (..., T², 2)
        λ̂ᵢ[vᵢ] of both cars (axis -1) under each θ pair (axis -2, the hypothesis set's order) at the step's state.
    u : array (..., 2)
        The accelerations the two cars took [m/s²].
    dt : float
        Decision step [s].
    u_min, u_max : float
        Bounds of the accelerations [m/s²].
    lambdas : array (L,)
        The hypotheses' rationalities (default the paper's (0.1, 0.5)).

    Returns
    -------
    array (..., B, B)
        Sum of both cars' log densities, indexed (β1, β2).
    """
    lam = np.asarray(lam, dtype=np.float64)
    lead = lam.shape[:-2]
    n_theta = _n_theta(lam.shape[-2])
    lf = lam.reshape(-1, n_theta, n_theta, 2)  # (N, θ1, θ2, car)
    n = lf.shape[0]
    uf = np.asarray(u, dtype=np.float64).reshape(n, 1, 1, 2, 1)
    rationalities = tuple(np.asarray(lambdas, dtype=np.float64).tolist())
    sigma, log_sigma = _gaussian_widths(float(dt), rationalities)
    mean = 0.5 * lf[..., None]  # (N, θ1, θ2, car, 1)
    z = (uf - mean) / sigma
    log_z = log_ndtr_difference((u_min - mean) / sigma, (u_max - mean) / sigma)
    ll = -0.5 * z * z - log_sigma - _HALF_LOG_2PI - log_z  # (N, θ1, θ2, car, λ)
    b = n_theta * len(rationalities)
    return joint_cells(ll.transpose(0, 3, 1, 2, 4)).reshape(*lead, b, b)


_HALF_LOG_2PI = 0.5 * np.log(2.0 * np.pi)


@lru_cache(maxsize=16)
def _gaussian_widths(dt: float, lambdas: tuple[float, ...]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """σ = 1/√(2λ·dt) of each rationality λ and log σ, (λ,) each (cached: they run on every update)."""
    sigma = 1.0 / np.sqrt(2.0 * np.array(lambdas) * dt)
    return sigma, np.log(sigma)


def log_ndtr_difference(lo: NDArray[np.float64], hi: NDArray[np.float64]) -> NDArray[np.float64]:
    """log(Φ(hi) − Φ(lo)) for lo < hi, accurate in both tails (the upper tail through Φ(−lo) − Φ(−hi))."""
    upper = lo > 0
    a, b = np.where(upper, -hi, lo), np.where(upper, -lo, hi)
    lb, la = log_ndtr(b), log_ndtr(a)
    return lb + np.log1p(-np.exp(la - lb))


_CARS = np.array([[0, 1]])


def update_log_belief(
    log_p: NDArray[np.float64],
    log_p0: NDArray[np.float64],
    q: NDArray[np.float64],
    action_index: ArrayLike,
    epsilon: float = DEFAULT_EPSILON,
    lambdas: ArrayLike = LAMBDA_GRID,
) -> NDArray[np.float64]:
    """One step of the common-belief update: ε-mixing with p0, then Bayes with both likelihoods.

    Parameters
    ----------
    log_p : array (..., B, B)
        Current log belief.
    log_p0 : array (B, B) or (..., B, B)
        log prior (mixing target).
    q : array (..., T², 2, A)
        Q tables at the state where the observed actions were taken (see
        :func:`action_log_likelihood`).
    action_index : int array (..., 2)
        Grid indices of the observed actions of car 1 and car 2.
    epsilon : float
        Mixing weight ε in [0, 1].
    lambdas : array (L,)
        The hypotheses' rationalities (default the paper's).

    Returns
    -------
    array (..., B, B)
        The normalised log posterior.
    """
    return bayes_update(log_p, log_p0, action_log_likelihood(q, action_index, lambdas), epsilon)


def bayes_update(
    log_p: NDArray[np.float64], log_p0: NDArray[np.float64], ll: NDArray[np.float64], epsilon: float = DEFAULT_EPSILON
) -> NDArray[np.float64]:
    """ε-mixing with p0, then Bayes with the joint log-likelihood ``ll`` (..., B, B); the normalised log posterior."""
    mixed = mix_with_prior(log_p, log_p0, epsilon)
    # shift so the best cell's likelihood is exactly 0: huge |λQ| then costs no digits of the belief
    flat = ll.reshape(-1, ll.shape[-2] * ll.shape[-1])
    ll = (flat - flat.max(axis=-1, keepdims=True)).reshape(ll.shape)
    return normalize_log(mixed + ll)


def marginals(log_p: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Marginal beliefs over car 1's β and car 2's β, each of shape (..., B)."""
    p = np.exp(log_p)
    return p.sum(axis=-1), p.sum(axis=-2)


def joint_argmax(log_p: NDArray[np.float64]) -> NDArray[np.intp]:
    """Flat index b1·B + b2 of the first maximum of the joint table (..., B, B), shape (...)."""
    log_p = np.asarray(log_p)
    return np.argmax(log_p.reshape(*log_p.shape[:-2], log_p.shape[-2] * log_p.shape[-1]), axis=-1)


def empathetic_estimate(log_p: NDArray[np.float64]) -> NDArray[np.intp]:
    """β̂ = argmax of the joint table, shape (..., 2) as (b1, b2).

    Ties break by the fixed order: the first maximum of the row-major flattened table.
    """
    k = joint_argmax(log_p)
    b = np.shape(log_p)[-1]
    return np.stack([k // b, k % b], axis=-1)


def nonempathetic_estimate(log_p: NDArray[np.float64], agent: int, own_beta: ArrayLike) -> NDArray[np.intp]:
    """β̃_j = argmax over β_j of p(β_i*, β_j): car ``agent``'s estimate of the other car.

    Parameters
    ----------
    log_p : array (..., B, B)
        Log belief.
    agent : {0, 1}
        The estimating car (0 = car 1 conditions on its row, 1 = car 2 on its column).
    own_beta : int array (...)
        The estimating car's true β index.

    Returns
    -------
    int array (...)
        Index of the other car's estimated β; ties break by the fixed order (first maximum).
    """
    log_p = np.asarray(log_p)
    lead = log_p.shape[:-2]
    flat = log_p.reshape(-1, *log_p.shape[-2:])
    n = flat.shape[0]
    own = np.broadcast_to(np.asarray(own_beta, dtype=np.intp), lead).reshape(n)
    rows = np.arange(n)
    if agent == 0:
        cond = flat[rows, own, :]
    elif agent == 1:
        cond = flat[rows, :, own]
    else:
        raise ValueError(f"agent must be 0 (car 1) or 1 (car 2) (got {agent!r})")
    return np.argmax(cond, axis=-1).reshape(lead)


def nearest_grid_index(u: ArrayLike, grid: ArrayLike) -> NDArray[np.intp]:
    """Index of the grid action nearest to each action in ``u`` (any shape); ties go to the first."""
    u = np.asarray(u, dtype=np.float64)
    grid = np.asarray(grid, dtype=np.float64)
    return np.argmin(np.abs(u[..., None] - grid), axis=-1)


class Belief:
    """A common belief p(β1, β2) held in log space: a thin stateful wrapper over the functions above.

    Parameters
    ----------
    prior_spec : {"na", "a"}, another prior name of the set, or array (B, B)
        The prior p0 (validated).
    epsilon : float
        Mixing weight ε in [0, 1] applied before each Bayes update.
    hypotheses : HypothesisSet, optional
        The types of each car (default the paper's {a, na} × {n, ln}).
    """

    def __init__(
        self,
        prior_spec: str | ArrayLike = "na",
        epsilon: float = DEFAULT_EPSILON,
        hypotheses: HypothesisSet | None = None,
    ) -> None:
        self.epsilon = _check_epsilon(epsilon)
        self.hypotheses = hypothesis_set(hypotheses)
        self.log_p0 = log_prior(prior_spec, self.hypotheses)
        self.log_p = self.log_p0.copy()

    def reset(self) -> None:
        """Back to the prior."""
        self.log_p = self.log_p0.copy()

    def update(self, q: NDArray[np.float64], action_index: ArrayLike) -> None:
        """Mix with p0, then Bayes-update with the actions (grid indices (2,)) taken where ``q`` (T², 2, A) holds."""
        # batch of one, so that the arithmetic is exactly that of the batched engine
        self.log_p = update_log_belief(
            self.log_p[None],
            self.log_p0,
            np.asarray(q)[None],
            np.asarray(action_index)[None],
            self.epsilon,
            self.hypotheses.lambda_grid,
        )[0]

    @property
    def p(self) -> NDArray[np.float64]:
        """Probabilities, shape (B, B)."""
        return np.exp(self.log_p)

    def marginals(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Marginals over car 1's and car 2's β, each (B,)."""
        return marginals(self.log_p)

    def empathetic_estimate(self) -> tuple[int, int]:
        """(b1, b2) of the joint argmax."""
        b = empathetic_estimate(self.log_p)
        return int(b[0]), int(b[1])

    def nonempathetic_estimate(self, agent: int, own_beta: int) -> int:
        """Index of the other car's β given car ``agent``'s own true β index."""
        return int(nonempathetic_estimate(self.log_p, agent, own_beta))
