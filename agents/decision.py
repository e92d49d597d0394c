"""The decision rules: how a car turns the θ pair it plans with into an acceleration.

Two rules, one name each (:data:`DECISION_RULES`):

- ``"value"`` (the paper's): the grid action that maximises Qᵢ = dt·fᵢ(x, u) + V̂ᵢ(x⁺, t + dt), the other car
  holding its previous action (:func:`agents.q_values.action_values`). A car that compares values at neighbouring
  states values a deviation by the equilibrium re-solved from x⁺, in which the other car re-plans: ∇ₓVᵢ is not
  the co-state λᵢ, so this car does not drive the equilibrium it plans with.
- ``"costate"``: the equilibrium's own control, the maximiser of the Hamiltonian Hᵢ(u) = dt·(λ̂ᵢ[vᵢ]·u − u²)
  against the other car's plan: uᵢ = clip(λ̂ᵢ[vᵢ]/2, u_min, u_max) with continuous actions, and the grid action
  nearest to λ̂ᵢ[vᵢ]/2 (the grid's maximiser of the same Hᵢ) with discrete ones
  (:mod:`agents.costate_net` gives λ̂).

Inference follows the rule: the likelihood of an observed action is the Boltzmann model of the quantity the rule
maximises (:func:`agents.belief.action_log_likelihood` of Q or of the grid's H,
:func:`agents.belief.costate_log_likelihood` for continuous actions).
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import numpy as np
from numpy.typing import ArrayLike, NDArray

from intersection_env.params import GameParams

__all__ = [
    "DECISION_RULES",
    "DEFAULT_DECISION_RULE",
    "CostateSet",
    "check_decision_rule",
    "costate_control",
    "hamiltonian_grid",
]

DECISION_RULES: tuple[str, str] = ("value", "costate")
"""The decision rules by name."""
DEFAULT_DECISION_RULE = "costate"
"""The rule whose complete-information play is the certified equilibrium."""


def check_decision_rule(rule: str) -> str:
    """``rule`` if it is one of :data:`DECISION_RULES`, else a ``ValueError`` naming them."""
    if rule not in DECISION_RULES:
        raise ValueError(f"unknown decision rule {rule!r}; accepted: {', '.join(DECISION_RULES)}")
    return rule


@runtime_checkable
class CostateSet(Protocol):
    """Own-speed co-states λ̂ᵢ[vᵢ](x, t; θ) of both cars for several θ pairs, in one call (the ``"costate"`` rule)."""

    theta_pairs: tuple[str, ...]
    params: GameParams

    def costates(self, x: NDArray[np.float64], t: NDArray[np.float64]) -> NDArray[np.float64]:
        """x (P, N, 4) [m, m/s], t (P, N) [s] -> (P, N, 2) = (λ̂1[v1], λ̂2[v2]) under θ pair p."""
        ...


def costate_control(lam: ArrayLike, params: GameParams) -> NDArray[np.float64]:
    """The Hamiltonian maximiser clip(λ/2, u_min, u_max) [m/s²] of own-speed co-states ``lam`` (any shape)."""
    return np.clip(0.5 * np.asarray(lam, dtype=np.float64), params.u_min, params.u_max)


def hamiltonian_grid(lam: ArrayLike, grid: ArrayLike, dt: float) -> NDArray[np.float64]:
    """Hᵢ(u) = dt·(λ·u − u²) of every grid action: ``lam`` (...,), ``grid`` (A,) -> (..., A).

    Its argmax (first on ties) is the ``"costate"`` rule's discrete action; λᵢ·H is its Boltzmann exponent.
    """
    u = np.asarray(grid, dtype=np.float64)
    return dt * (np.asarray(lam, dtype=np.float64)[..., None] * u - u * u)
