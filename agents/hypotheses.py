"""The hypothesis grid β = (θ, λ) of one car and the priors over both cars.

Order of one car's hypotheses (index b, fixed; ties in every estimate break by it)::

    b = 0: (a, n)    b = 1: (a, ln)    b = 2: (na, n)    b = 3: (na, ln)

so ``b = 2·θ_index + λ_index`` with θ_index 0 = a (θ = 1), 1 = na (θ = 5) and
λ_index 0 = n (λ = 0.1), 1 = ln (λ = 0.5). A joint table p(β1, β2) has shape (4, 4):
rows car 1, columns car 2. The θ pair of cell (b1, b2) is
``THETA_PAIRS[2·(b1 // 2) + b2 // 2]``, i.e. the θ-pair order ``a_a, a_na, na_a, na_na``
of :mod:`intersection_env.params`.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from intersection_env.params import LAMBDA_VALUES, THETA_PAIRS, THETA_VALUES

__all__ = [
    "BETAS",
    "BETA_NAMES",
    "EMPATHY_MODES",
    "EMPATHY_PAIRS",
    "LAMBDA_GRID",
    "LAMBDA_NAMES",
    "PRIOR_NAMES",
    "THETA_NAMES",
    "beta_index",
    "check_prior",
    "empathy_pair",
    "pair_index",
    "prior",
]

THETA_NAMES: tuple[str, str] = ("a", "na")
"""θ names by θ index (0 = aggressive, 1 = non-aggressive)."""
LAMBDA_NAMES: tuple[str, str] = ("n", "ln")
"""λ names by λ index (0 = noisy, 1 = less noisy)."""
LAMBDA_GRID: NDArray[np.float64] = np.array([LAMBDA_VALUES[n] for n in LAMBDA_NAMES])
"""λ values by λ index, (0.1, 0.5)."""
BETAS: tuple[tuple[str, str], ...] = tuple((th, lam) for th in THETA_NAMES for lam in LAMBDA_NAMES)
"""One car's hypotheses (θ name, λ name) in the fixed order (a,n), (a,ln), (na,n), (na,ln)."""
BETA_NAMES: tuple[str, ...] = tuple(f"{th},{lam}" for th, lam in BETAS)
"""``"θ,λ"`` labels of :data:`BETAS`, e.g. for table headers."""
PRIOR_NAMES: tuple[str, str] = ("na", "a")
"""Named priors: p0^na believes both cars non-aggressive, p0^a both aggressive."""

EMPATHY_MODES: tuple[str, str, str] = ("e", "ne", "complete")
"""How one car estimates: empathetic (e), non-empathetic (ne), or complete information (knows θ*)."""
EMPATHY_PAIRS: dict[str, tuple[str, str]] = {
    "e_e": ("e", "e"),
    "ne_ne": ("ne", "ne"),
    "e_ne": ("e", "ne"),
    "ne_e": ("ne", "e"),
    "complete": ("complete", "complete"),
}
"""Empathy settings of both cars by name: estimation mode of (car 1, car 2)."""

_BELIEVED = 0.8  # Pr(believed θ) of a named prior
_LESS_NOISY = 0.8  # Pr(λ = ln) of a named prior

assert set(THETA_NAMES) == set(THETA_VALUES) and set(LAMBDA_NAMES) == set(LAMBDA_VALUES)
assert tuple(f"{a}_{b}" for a in THETA_NAMES for b in THETA_NAMES) == THETA_PAIRS


def beta_index(theta: str, lam: str = "ln") -> int:
    """Index b of the hypothesis (θ name, λ name) in :data:`BETAS`."""
    if theta not in THETA_NAMES:
        raise ValueError(f"unknown theta {theta!r}; accepted: {', '.join(THETA_NAMES)}")
    if lam not in LAMBDA_NAMES:
        raise ValueError(f"unknown lambda {lam!r}; accepted: {', '.join(LAMBDA_NAMES)}")
    return 2 * THETA_NAMES.index(theta) + LAMBDA_NAMES.index(lam)


def pair_index(theta_index_1: ArrayLike, theta_index_2: ArrayLike) -> NDArray[np.intp]:
    """Index into :data:`THETA_PAIRS` of (θ index of car 1, θ index of car 2), any shape."""
    return 2 * np.asarray(theta_index_1, dtype=np.intp) + np.asarray(theta_index_2, dtype=np.intp)


def _named_prior(believed: str) -> NDArray[np.float64]:
    p_theta = np.array([_BELIEVED if th == believed else 1.0 - _BELIEVED for th in THETA_NAMES])
    p_lam = np.array([1.0 - _LESS_NOISY, _LESS_NOISY])
    per_car = np.outer(p_theta, p_lam).ravel()  # order (θ major, λ minor) = BETAS
    return np.outer(per_car, per_car)


def check_prior(table: ArrayLike) -> NDArray[np.float64]:
    """Validate a joint prior table and return it as a float64 (4, 4) copy.

    Raises
    ------
    ValueError
        Unless the table has shape (4, 4) (rows car 1, columns car 2, order :data:`BETAS`),
        is finite and non-negative, and sums to 1 within 1e-6.
    """
    hint = "pass a 4x4 non-negative table (rows car 1, columns car 2) or one of 'na', 'a'"
    try:
        arr = np.array(table, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"prior must be numeric; {hint}") from None
    if arr.shape != (4, 4):
        raise ValueError(f"prior must have shape (4, 4) (got {arr.shape}); {hint}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"prior must be finite (got NaN or inf); {hint}")
    if np.any(arr < 0):
        raise ValueError(f"prior must be non-negative (min {arr.min():.3g}); {hint}")
    total = float(arr.sum())
    if abs(total - 1.0) > 1e-6:
        raise ValueError(f"prior must sum to 1 (got {total:.6g}); {hint}")
    return arr


def prior(spec: str | ArrayLike) -> NDArray[np.float64]:
    """The joint prior p0(β1, β2) as a (4, 4) table.

    Parameters
    ----------
    spec : {"na", "a"} or array (4, 4)
        ``"na"`` (both believed non-aggressive) or ``"a"`` (both believed aggressive): the
        outer product of per-car priors with Pr(believed θ) = 0.8 and Pr(λ = ln) = 0.8.
        A table is validated by :func:`check_prior` and returned as a copy.
    """
    if isinstance(spec, str):
        if spec not in PRIOR_NAMES:
            raise ValueError(f"unknown prior {spec!r}; accepted: 'na', 'a' or a 4x4 non-negative table")
        return _named_prior(spec)
    return check_prior(spec)


def empathy_pair(spec: str | tuple[str, str] | list[str]) -> tuple[str, tuple[str, str]]:
    """An empathy setting as (name, (mode of car 1, mode of car 2)): a name of :data:`EMPATHY_PAIRS`
    or a pair of :data:`EMPATHY_MODES`; anything else is a ValueError saying what is accepted."""
    if isinstance(spec, str) and spec in EMPATHY_PAIRS:
        return spec, EMPATHY_PAIRS[spec]
    if isinstance(spec, (tuple, list)) and len(spec) == 2 and all(m in EMPATHY_MODES for m in spec):
        pair = (str(spec[0]), str(spec[1]))
        for name, modes in EMPATHY_PAIRS.items():
            if modes == pair:
                return name, pair
        return f"{pair[0]}_{pair[1]}", pair
    raise ValueError(
        f"empathy must be one of {list(EMPATHY_PAIRS)} or a pair of modes from {EMPATHY_MODES}; got {spec!r}"
    )
