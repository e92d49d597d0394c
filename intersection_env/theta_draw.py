"""Drivers of any type for learners: a distribution of the true θ pair, drawn per episode (domain randomisation).

A :class:`ThetaDistribution` is either a finite set of θ pairs (uniform, or with weights) or independent uniform
θ per car on an interval, rounded to :data:`intersection_env.params.THETA_RESOLUTION`. Draws come from a
``numpy.random.Generator`` the caller seeds, so an env's ``reset(seed=...)`` fixes every episode's types::

    from intersection_env import SingleCarEnv, theta_distribution
    env = SingleCarEnv(opponent, theta_distribution="lattice")  # θ1, θ2 ∈ {1, …, 5}, 25 pairs uniformly
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from .params import THETA_LATTICE, THETA_PAIRS, THETA_RANGE, THETA_RESOLUTION, parse_theta_pair, theta_pair

__all__ = ["THETA_DISTRIBUTIONS", "ThetaDistribution", "theta_distribution"]


@dataclass(frozen=True)
class ThetaDistribution:
    """The true (θ1, θ2) of an episode, car 1 first.

    Parameters
    ----------
    pairs : sequence of θ pairs, optional
        A finite set (names or any spelling :func:`~intersection_env.params.parse_theta_pair` accepts), drawn with
        ``weights`` (default uniform). Without it: each car's θ uniform on [low, high].
    weights : sequence of float, optional
        Non-negative, one per pair, normalised here.
    low, high : float
        The interval of the continuous draw, inside :data:`~intersection_env.params.THETA_RANGE`.
    """

    pairs: tuple[str, ...] | None = None
    weights: tuple[float, ...] | None = None
    low: float = THETA_RANGE[0]
    high: float = THETA_RANGE[1]

    def __post_init__(self) -> None:
        if self.pairs is not None:
            names = tuple(dict.fromkeys(parse_theta_pair(p)[0] for p in self.pairs))
            if not names:
                raise ValueError("ThetaDistribution.pairs must hold at least one θ pair")
            object.__setattr__(self, "pairs", names)
            if self.weights is not None:
                w = np.asarray(self.weights, dtype=np.float64)
                if w.shape != (len(names),) or not np.isfinite(w).all() or (w < 0).any() or w.sum() <= 0:
                    raise ValueError(
                        f"ThetaDistribution.weights must be {len(names)} non-negative numbers, not all 0 "
                        f"(got {self.weights!r})"
                    )
                object.__setattr__(self, "weights", tuple((w / w.sum()).tolist()))
        elif self.weights is not None:
            raise ValueError("ThetaDistribution.weights need pairs (the continuous draw is uniform)")
        lo, hi = float(self.low), float(self.high)
        if not (THETA_RANGE[0] <= lo <= hi <= THETA_RANGE[1]) or not (math.isfinite(lo) and math.isfinite(hi)):
            raise ValueError(
                f"ThetaDistribution.low, high must satisfy {THETA_RANGE[0]:g} <= low <= high <= {THETA_RANGE[1]:g} "
                f"(got {self.low!r}, {self.high!r})"
            )
        object.__setattr__(self, "low", lo)
        object.__setattr__(self, "high", hi)

    @property
    def values(self) -> NDArray[np.float64]:
        """(P, 2) the pairs' (θ1, θ2) (finite sets only)."""
        if self.pairs is None:
            raise ValueError("a continuous ThetaDistribution has no finite set of pairs")
        return np.array([theta_pair(p) for p in self.pairs])

    @property
    def types(self) -> tuple[float, ...]:
        """The θ values either car can take, sorted (finite sets only)."""
        return tuple(sorted(set(self.values.ravel().tolist())))

    def sample(self, rng: np.random.Generator, n: int | None = None) -> NDArray[np.float64]:
        """(2,) one draw, or (n, 2) n draws, from ``rng``."""
        size = 1 if n is None else int(n)
        if self.pairs is not None:
            idx = rng.choice(len(self.pairs), size=size, p=self.weights)
            out = self.values[idx]
        else:
            raw = rng.uniform(self.low, self.high, size=(size, 2))
            out = np.clip(np.round(raw / THETA_RESOLUTION) * THETA_RESOLUTION, self.low, self.high).round(9)
        return out[0] if n is None else out


THETA_DISTRIBUTIONS: dict[str, ThetaDistribution] = {
    "paper": ThetaDistribution(THETA_PAIRS),
    "lattice": ThetaDistribution(THETA_LATTICE),
    "uniform": ThetaDistribution(),
}
"""Named distributions: the paper's four pairs, the 25 lattice pairs of {1, …, 5}², θ uniform on [1, 5]² per car."""


def theta_distribution(spec: ThetaDistribution | str | Sequence[Any] | None) -> ThetaDistribution | None:
    """A :class:`ThetaDistribution` from itself, a name of :data:`THETA_DISTRIBUTIONS`, or a sequence of θ pairs;
    ``None`` stays ``None`` (a fixed θ)."""
    if spec is None or isinstance(spec, ThetaDistribution):
        return spec
    if isinstance(spec, str):
        if spec in THETA_DISTRIBUTIONS:
            return THETA_DISTRIBUTIONS[spec]
        raise ValueError(
            f"unknown theta distribution {spec!r}; accepted: {', '.join(THETA_DISTRIBUTIONS)}, a ThetaDistribution "
            "or a sequence of θ pairs"
        )
    return ThetaDistribution(tuple(spec))
