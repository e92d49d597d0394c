"""Certified complete-information open-loop Nash equilibria of the intersection game.

- :mod:`.bvp`: the Pontryagin boundary-value problem with analytic Jacobians;
- :mod:`.certificate`: best responses by direct transcription (the certificate);
- :mod:`.solver`: :func:`solve_nash`, guesses, staged meshes, selection, :class:`NashResult`;
- :mod:`.replay`: :func:`replay_return`, what the env pays an equilibrium's controls;
- :mod:`.gradient`: :func:`value_gradient`, ∇ₓV of an equilibrium (not its co-state: the other car reacts);
- :mod:`.receding`: :func:`receding_nash_rollout`, the exact reference car (the equilibrium re-solved every step).
"""

from ..game import first_to_zone  # re-exported: "who goes first" has its home in intersection_env.game
from .bvp import NashBVP, full_solution
from .certificate import CertificateResult, CertificateSettings, best_response, certify, grid_objective
from .gradient import value_gradient
from .receding import RecedingNashPolicy, RecedingPlanner, RecedingResult, receding_nash_rollout
from .replay import replay_return
from .solver import (
    GUESSES,
    SYMMETRIC_TIES,
    NashResult,
    SolverSettings,
    initial_guess,
    solve_nash,
    swap_cars,
)

__all__ = [
    "GUESSES",
    "SYMMETRIC_TIES",
    "CertificateResult",
    "CertificateSettings",
    "NashBVP",
    "NashResult",
    "RecedingNashPolicy",
    "RecedingPlanner",
    "RecedingResult",
    "SolverSettings",
    "best_response",
    "certify",
    "first_to_zone",
    "full_solution",
    "grid_objective",
    "initial_guess",
    "receding_nash_rollout",
    "replay_return",
    "solve_nash",
    "swap_cars",
    "value_gradient",
]
